"""What differs between single particles and subtomograms in the one refinement loop.

A kind of data (:class:`ParticleData`) prepares chunks of particles for scoring (spectra
and weights) and inserts them with poses for the M-step. Single particles: 2D
images masked by a soft disc, weighted by their CTFs, inserted as central sections.
Subtomograms: 3D volumes masked by a soft sphere, weighted by their Fourier weights
(binary wedge or tilt-sampled 3D CTF, from ``rlnCtfImage``), inserted as volumes. With
``wedge_aware`` (default) each score runs over ``Omega = W_particle ∩ R W_reference``
(the particle's measured region and the rotated reference's, from the summed insertion
weights of its average, :mod:`cryoalign.align.coverage`) with both sides normalised over
``Omega``: the constrained correlation of Förster et al. 2008 in its Fourier form (Xu,
Beck & Alber 2012). ``wedge_aware=False`` takes the reference as measured everywhere and
normalises it over the whole of Fourier space (the plain correlation, kept for comparison).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from cryoalign.fourier.filters import particle_sphere, soft_sphere_mask
from cryoalign.fourier.transforms import phase_shift, rfft_centered
from cryoalign.optics.ctf import ctf_2d, measured_ctf
from cryoalign.reconstruct.backproject import Accumulator, insert_volumes
from cryoalign.reconstruct.pipeline import ReconstructConfig, accumulate_images
from cryoalign.refinement.estep import PreparedChunk
from cryoalign.types import ParticleSet, WeightedPoses

Loader = Callable[[np.ndarray], np.ndarray]


def noise_groups(particles: ParticleSet) -> np.ndarray:
    """``(N,)`` the noise model of each particle: its optics group (``rlnOpticsGroup``),
    numbered 0, 1, ... in the order of the group numbers present; all 0 without groups.
    Row ``g`` of a noise model ``(G, D//2 + 1)`` (:mod:`cryoalign.refinement.noise_model`) is group
    ``g``'s, as RELION keeps one ``sigma2_noise`` spectrum per optics group."""
    if particles.optics_group is None:
        return np.zeros(len(particles), np.int64)
    return np.unique(np.asarray(particles.optics_group), return_inverse=True)[1].astype(np.int64).ravel()


@dataclass(frozen=True)
class NoiseChunk(PreparedChunk):
    """A prepared chunk that also says how to whiten it: ``noise_group`` ``(B,)`` each
    particle's row of the noise model (:func:`noise_groups`), and ``noise_power``
    ``(B, *grid)`` each coefficient's noise power relative to ``sigma^2`` (``c^2`` for
    CTF-premultiplied images, 1 for the others; ``None``: 1 everywhere)."""

    noise_group: np.ndarray | None = None
    noise_power: np.ndarray | None = None


class ParticleData(Protocol):
    """What the refinement needs of a kind of data (the one interface a new kind meets).

    ``particles``: the metadata; ``ndim``: 2 (images) or 3 (subtomograms);
    ``uses_coverage``: scores run over where the reference is measured (its coverage);
    ``noise_sample``: particles that estimate the noise per shell. ``prepare(indices)``
    gives a chunk's spectra and weights for scoring (``max_frequency``, cycles per pixel:
    images' CTFs may be 0 past it, where nothing is scored); ``accumulate(indices, poses,
    config)`` inserts the particles at their weighted poses for the M-step."""

    particles: ParticleSet
    ndim: int
    uses_coverage: bool
    noise_sample: int
    mask: np.ndarray                 # the real-space window applied before scoring
    load: Loader                     # indices -> images or volumes

    def prepare(self, chunk: np.ndarray, max_frequency: float = 1.0) -> PreparedChunk: ...

    def accumulate(self, indices: np.ndarray, poses: WeightedPoses, config: ReconstructConfig
                   ) -> Accumulator: ...


def image_window(box_size: int, pixel_size_angstrom: float,
                 diameter_angstrom: float | None = None) -> np.ndarray:
    """The soft disc ``(D, D)`` that multiplies the images before scoring (3-px cosine edge).

    ``None`` (the default): the box's inscribed disc (1 within ``D/2`` px; only the corners
    taper, to 0 at ``D/2 + 3``), not a particle-sized disc. The CTF spreads a particle's signal at
    resolution ``d`` over a distance ``lambda defocus / d`` (about 100 Å at 3 µm and 6 Å,
    300 kV), so a disc at the particle's diameter cuts the high-resolution signal that the
    prediction ``c Y`` holds outside it. A diameter in Å restricts the window, e.g. to keep
    neighbouring particles out of a crowded box."""
    diameter_px = box_size if diameter_angstrom is None else diameter_angstrom / pixel_size_angstrom
    return soft_sphere_mask(box_size, 0.5 * diameter_px, 3.0, ndim=2)


class SingleParticleData:
    """2D particle images with CTFs (see the module docstring).

    The data weight of a chunk is the CTF the images carry, as in RELION's E-step
    (:func:`~cryoalign.optics.ctf.measured_ctf`): ``c``, ``|c|`` for phase-flipped images
    (``rlnCtfDataArePhaseFlipped``), ``c^2`` for CTF-premultiplied ones
    (``rlnCtfDataAreCtfPremultiplied``); the norm term is its square (``c^2`` for flipped
    images, as the model side is unchanged by the flip). The noise model's residuals
    (:mod:`cryoalign.refinement.noise_model`) use the same weight; a chunk also carries each
    particle's noise group (:func:`noise_groups`) and, for premultiplied images, their noise
    power ``c^2`` per coefficient (:class:`NoiseChunk`)."""

    ndim = 2
    uses_coverage = False            # references are taken as measured everywhere
    noise_sample = 1000              # particles that estimate the noise per shell

    def __init__(self, particles: ParticleSet, load_images: Loader,
                 mask_diameter_angstrom: float | None = None, apply_ctf: bool = True):
        self.particles, self.load, self.apply_ctf = particles, load_images, apply_ctf
        d, pixel = particles.box_size, particles.pixel_size_angstrom
        self.mask = image_window(d, pixel, mask_diameter_angstrom)
        self.groups = noise_groups(particles)

    def prepare(self, chunk: np.ndarray, max_frequency: float = 1.0) -> PreparedChunk:
        d, p = self.particles.box_size, self.particles
        spectra = rfft_centered((self.load(chunk) * self.mask).astype(np.float32), 2)
        ctf = power = None
        if self.apply_ctf:
            flipped, pre = (None if f is None else np.asarray(f)[chunk]
                            for f in (p.ctf_phase_flipped, p.ctf_premultiplied))
            ctf = measured_ctf(ctf_2d(p.ctf.take(chunk), d, p.pixel_size_angstrom, max_frequency),
                               flipped, pre)
            if pre is not None and np.any(pre):     # premultiplied: noise c^2 sigma^2, and ctf = c^2
                power = np.where(np.asarray(pre, bool)[:, None, None], ctf, np.float32(1.0))
        return NoiseChunk(spectra, ctf, noise_group=self.groups[chunk], noise_power=power)

    def accumulate(self, indices: np.ndarray, poses: WeightedPoses, config: ReconstructConfig
                   ) -> Accumulator:
        return accumulate_images(self.particles, self.load, indices, config, poses=poses)


#: Memory for a chunk of subtomograms in insertion: padded volume, spectrum, weights and
#: their products take about 24 bytes per padded voxel per particle.
INSERT_BYTES = 2 ** 28


class SubtomogramData:
    """3D subtomograms with per-particle Fourier weights (see the module docstring).

    ``load_weights(indices)`` gives the weights on the rfft grid ``(n, D, D, D//2 + 1)``.
    """

    ndim = 3
    noise_sample = 300

    def __init__(self, particles: ParticleSet, load_volumes: Loader, load_weights: Loader,
                 diameter_angstrom: float, wedge_aware: bool = True):
        self.particles, self.load, self.load_weights = particles, load_volumes, load_weights
        self.wedge_aware = wedge_aware
        self.uses_coverage = wedge_aware    # score over W_particle ∩ R W_reference
        d, pixel = particles.box_size, particles.pixel_size_angstrom
        self.mask = particle_sphere(d, pixel, diameter_angstrom)
        self.groups = noise_groups(particles)

    def prepare(self, chunk: np.ndarray, max_frequency: float = 1.0) -> PreparedChunk:
        spectra = rfft_centered((self.load(chunk) * self.mask).astype(np.float32), 3)
        weights = self.load_weights(chunk).astype(np.float32)
        norm = None if self.wedge_aware else np.ones((1,) + weights.shape[1:], np.float32)
        return NoiseChunk(spectra, weights, norm, noise_group=self.groups[chunk])

    def accumulate(self, indices: np.ndarray, poses: WeightedPoses, config: ReconstructConfig
                   ) -> Accumulator:
        """Wedge-compensated insertion: each particle, zero-padded to the accumulator's box,
        re-centred and weighted by its Fourier weight ``W``, goes in with weight ``W^2``.
        Particles go in at most ``INSERT_BYTES`` of padded volumes and spectra at a time."""
        d = self.particles.box_size
        dp = config.pad * d
        lo = dp // 2 - d // 2
        acc = Accumulator.empty(d, config.pad, config.threads)
        step = max(1, min(config.chunk_size, INSERT_BYTES // (24 * dp ** 3)))
        for start in range(0, len(indices), step):
            sl = slice(start, start + step)
            chunk = indices[sl]
            padded = np.zeros((len(chunk), dp, dp, dp), np.float32)
            padded[:, lo:lo + d, lo:lo + d, lo:lo + d] = self.load(chunk)
            spectra = rfft_centered(padded, 3)
            weights = _upsample_rfft_weights(self.load_weights(chunk), d, config.pad)
            for m in range(poses.weights.shape[1]):
                spec = phase_shift(spectra, poses.origins_px[sl, m]) * weights
                pw = poses.weights[sl, m][:, None, None, None]
                insert_volumes(acc, poses.rotations[sl, m], spec * pw, weights ** 2 * pw)
        return acc


def _upsample_rfft_weights(weights: np.ndarray, box_size: int, pad: int) -> np.ndarray:
    """Weights on a ``D^3`` rfft grid ``(n, D, D, D//2+1)`` resampled (nearest frequency)
    onto the ``pad D`` rfft grid ``(n, Dp, Dp, Dp//2+1)``."""
    dp = pad * box_size
    f = np.fft.fftfreq(dp) * dp / pad                         # padded frequency in unpadded units
    full_index = np.rint(f).astype(int) % box_size            # fft-order index on the D grid
    half = np.rint(np.arange(dp // 2 + 1) / pad).astype(int)
    half = np.minimum(half, box_size // 2)
    return weights[:, full_index][:, :, full_index][:, :, :, half]

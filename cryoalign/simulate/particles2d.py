"""Single-particle images: projection, CTF, shift and noise, with the true poses kept.

``image = F^-1[ CTF(k) * exp(+2 pi i k . origin_px) * V^(A^T k) ] + noise``: the projection
of the map along the particle's z axis, CTF-modulated, and translated by **minus** the
RELION origin (``rlnOriginXAngst/YAngst``), as RELION's ``relion_project --ang`` makes it,
by Fourier slicing of the map padded :data:`SIMULATION_PAD` times (a compact grid).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Sequence

import numpy as np

from cryoalign.errors import InputError
from cryoalign.fourier.compact_slicing import compact_slices, compact_transform
from cryoalign.fourier.transforms import shifted_real
from cryoalign.geometry.rotations import euler_to_matrix
from cryoalign.optics.ctf import ctf_2d
from cryoalign.optics.noise import add_noise_at_snr, noise_sigma_for_snr
from cryoalign.simulate.poses import (
    check_dataset_size_and_snr,
    random_ctf,
    random_euler_deg,
    random_origins_angstrom,
)
from cryoalign.types import ParticleSet

#: The projector's padding for simulated images. Trilinear slices of a 3x padded map are
#: within 1% of exact line integrals (``benchmarks/bench_projection.py``: 0.81% median on the
#: compact grid, 0.76% on the complex64 one), where pad 2, RELION's projector (and the
#: refinement's), is at 1.7%; the compact grid (:mod:`cryoalign.fourier.compact_slicing`)
#: makes pad 3 about as cheap as a full pad-2 grid.
SIMULATION_PAD = 3


@dataclass(frozen=True)
class SPAConfig:
    """Parameters of a simulated single-particle dataset (units in the names)."""

    n_particles: int = 1000
    snr: float | None = 0.05
    max_shift_px: float = 3.0
    defocus_range_angstrom: tuple[float, float] = (10000.0, 30000.0)
    astigmatism_angstrom: float = 500.0
    voltage_kv: float = 300.0
    cs_mm: float = 2.7
    amplitude_contrast: float = 0.1
    bfactor_angstrom2: float = 0.0
    apply_ctf: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        check_dataset_size_and_snr(self.n_particles, self.snr)
        if self.max_shift_px < 0:
            raise InputError(f"max_shift_px {self.max_shift_px}: expected >= 0")


def random_particle_set(config: SPAConfig, box_size: int, pixel_size_angstrom: float,
                        rng: np.random.Generator, stack_name: str = "particles.mrcs") -> ParticleSet:
    """Uniform random poses, shifts and per-particle CTFs for ``config.n_particles`` images."""
    n = config.n_particles
    euler = random_euler_deg(n, rng)
    origins = random_origins_angstrom(n, 2, config.max_shift_px, pixel_size_angstrom, rng)
    ctf = random_ctf(n, rng, config.defocus_range_angstrom, config.astigmatism_angstrom,
                     config.voltage_kv, config.cs_mm, config.amplitude_contrast,
                     config.bfactor_angstrom2)
    names = tuple(f"{i + 1:06d}@{stack_name}" for i in range(n))
    return ParticleSet(image_names=names, euler_deg=euler, origins_angstrom=origins, ctf=ctf,
                       pixel_size_angstrom=pixel_size_angstrom, box_size=box_size)


def clean_image_chunks(volume: np.ndarray, particles: ParticleSet, apply_ctf: bool = True,
                       pad: int = SIMULATION_PAD, chunk_size: int = 512
                       ) -> Iterator[tuple[slice, np.ndarray]]:
    """Noise-free particle images, ``chunk_size`` at a time: ``(slice of particles, images
    (n, D, D) float32)`` for the poses, origins and CTFs given."""
    sources = np.zeros(len(particles), dtype=np.int64)
    yield from source_image_chunks([volume], sources, particles, apply_ctf, pad, chunk_size)


def source_image_chunks(volumes: Sequence[np.ndarray], sources: np.ndarray, particles: ParticleSet,
                        apply_ctf: bool = True, pad: int = SIMULATION_PAD, chunk_size: int = 512
                        ) -> Iterator[tuple[slice, np.ndarray]]:
    """Noise-free images of a mixture, ``chunk_size`` at a time (:func:`clean_image_chunks`):
    particle ``i`` is a projection of ``volumes[sources[i]]`` ``(D, D, D)``, or an empty
    box (zeros) where ``sources[i] < 0``."""
    d = particles.box_size
    sources = np.asarray(sources)
    transforms = [compact_transform(v, pad) for v in volumes]
    rotations = euler_to_matrix(particles.euler_deg)
    for start in range(0, len(particles), chunk_size):
        sl = slice(start, min(start + chunk_size, len(particles)))
        ctf = ctf_2d(particles.ctf.take(sl), d, particles.pixel_size_angstrom) if apply_ctf else None
        shift_px = -particles.origins_angstrom[sl, :2] / particles.pixel_size_angstrom
        images = np.zeros((sl.stop - start, d, d), dtype=np.float32)
        for k, transform in enumerate(transforms):
            rows = np.flatnonzero(sources[sl] == k)
            if len(rows) == len(images):          # the whole chunk from one map: no copies
                images = shifted_real(compact_slices(transform, rotations[sl]), shift_px, ctf)
            elif len(rows):
                images[rows] = shifted_real(compact_slices(transform, rotations[sl][rows]),
                                            shift_px[rows], None if ctf is None else ctf[rows])
        yield sl, images


def clean_images(volume: np.ndarray, particles: ParticleSet, apply_ctf: bool = True,
                 pad: int = SIMULATION_PAD, chunk_size: int = 512) -> np.ndarray:
    """Noise-free particle images ``(N, D, D)`` float32 (:func:`clean_image_chunks`)."""
    d = volume.shape[0]
    out = np.empty((len(particles), d, d), dtype=np.float32)
    for sl, images in clean_image_chunks(volume, particles, apply_ctf, pad, chunk_size):
        out[sl] = images
    return out


def simulate_images(volume: np.ndarray, particles: ParticleSet, snr: float | None,
                    rng: np.random.Generator, apply_ctf: bool = True) -> tuple[np.ndarray, float]:
    """Particle images for ``particles`` and the noise sigma used (0 without noise).

    ``snr`` follows :mod:`cryoalign.optics.noise`; ``None`` gives noise-free images.
    """
    clean = clean_images(volume, particles, apply_ctf)
    if snr is None:
        return clean, 0.0
    sigma = noise_sigma_for_snr(clean, snr)
    return add_noise_at_snr(clean, sigma, rng), sigma

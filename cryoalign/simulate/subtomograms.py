"""Subtomograms: rotated, shifted maps seen through a missing wedge (optionally a 3D CTF).

``subtomo = F^-1[ W(k) * exp(+2 pi i k . origin_px) * V^(A^T k) ] + noise`` with ``W`` the
particle's Fourier weight: the binary wedge of its tomogram's tilt range, or the
tilt-sampled 3D CTF (:func:`cryoalign.optics.wedge.ctf_3d`). The noise is white Gaussian
noise restricted to the measured region (the tomogram only holds what was measured),
scaled so that its variance over the box is the signal variance over ``snr``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cryoalign.errors import InputError
from cryoalign.fourier.frequencies import rfft_frequencies
from cryoalign.fourier.slicing import prepare_transform, rotated_spectra
from cryoalign.fourier.transforms import irfft_centered, rfft_centered, shifted_real
from cryoalign.geometry.rotations import euler_to_matrix
from cryoalign.optics.noise import noise_sigma_for_snr
from cryoalign.optics.wedge import fourier_weights
from cryoalign.simulate.poses import (
    check_dataset_size_and_snr,
    random_ctf,
    random_euler_deg,
    random_origins_angstrom,
)
from cryoalign.types import ParticleSet, TiltGeometry


@dataclass(frozen=True)
class SubtomoConfig:
    """Parameters of a simulated subtomogram dataset; particles are spread evenly
    (round-robin) over the tomograms, each with its own tilt geometry."""

    n_particles: int = 300
    snr: float | None = 0.1
    max_shift_px: float = 2.0
    tomograms: tuple[TiltGeometry, ...] = field(
        default_factory=lambda: (TiltGeometry(-60.0, 60.0), TiltGeometry(-45.0, 65.0)))
    ctf_3d: bool = False
    defocus_range_angstrom: tuple[float, float] = (20000.0, 40000.0)
    voltage_kv: float = 300.0
    cs_mm: float = 2.7
    amplitude_contrast: float = 0.1
    seed: int = 0

    def __post_init__(self) -> None:
        check_dataset_size_and_snr(self.n_particles, self.snr)
        if not self.tomograms:
            raise InputError("tomograms: expected at least one tilt geometry")


def random_subtomo_set(config: SubtomoConfig, box_size: int, pixel_size_angstrom: float,
                       rng: np.random.Generator) -> tuple[ParticleSet, np.ndarray]:
    """Random 3D poses, shifts and CTFs, and each particle's tomogram index ``(N,)``."""
    n = config.n_particles
    euler = random_euler_deg(n, rng)
    origins = random_origins_angstrom(n, 3, config.max_shift_px, pixel_size_angstrom, rng)
    ctf = random_ctf(n, rng, config.defocus_range_angstrom, 0.0, config.voltage_kv,
                     config.cs_mm, config.amplitude_contrast, 0.0)
    tomogram = np.arange(n) % len(config.tomograms)
    names = tuple(f"subtomograms/particle_{i + 1:06d}.mrc" for i in range(n))
    particles = ParticleSet(image_names=names, euler_deg=euler, origins_angstrom=origins,
                            ctf=ctf, pixel_size_angstrom=pixel_size_angstrom,
                            box_size=box_size, dimensionality=3,
                            extra={"rlnMicrographName": np.array(
                                [f"tomo{t + 1}" for t in tomogram])})
    return particles, tomogram


def simulate_subtomograms(volume: np.ndarray, particles: ParticleSet, tilts: list[TiltGeometry],
                          snr: float | None, rng: np.random.Generator, with_ctf: bool = False,
                          pad: int = 2) -> tuple[np.ndarray, np.ndarray, float]:
    """Subtomograms ``(N, D, D, D)`` float32, their rfft-grid weights ``(N, D, D, D//2+1)``,
    and the noise sigma used (0 without noise)."""
    d = volume.shape[0]
    shape = (d, d, d)
    freqs = rfft_frequencies(shape)
    transform = prepare_transform(volume, pad)
    weights = fourier_weights(freqs, particles, tilts, with_ctf)
    rotations = euler_to_matrix(particles.euler_deg)
    clean = np.empty((len(particles),) + shape, dtype=np.float32)
    for i in range(len(particles)):
        spectrum = rotated_spectra(transform, rotations[i:i + 1])
        shift_px = -particles.origins_angstrom[i:i + 1] / particles.pixel_size_angstrom
        clean[i] = shifted_real(spectrum, shift_px, weights[i:i + 1])[0]
    if snr is None:
        return clean, weights, 0.0
    sigma = noise_sigma_for_snr(clean, snr)
    noisy = np.empty_like(clean)
    for i in range(len(particles)):
        measured = weights[i] != 0
        white = rfft_centered(rng.standard_normal(shape), 3) * measured
        noise = irfft_centered(white, shape)
        noisy[i] = clean[i] + sigma * noise / noise.std()
    return noisy, weights, sigma

"""Single-particle images: projection, CTF, shift and noise, with the true poses kept.

``image = F^-1[ CTF(k) * exp(+2 pi i k . origin_px) * V^(A^T k) ] + noise``: the projection
of the map along the particle's z axis, CTF-modulated, and translated by **minus** the
RELION origin (``rlnOriginXAngst/YAngst``), as RELION's ``relion_project --ang`` makes it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cryoalign.errors import InputError
from cryoalign.fourier.slicing import extract_slices, prepare_transform
from cryoalign.fourier.transforms import irfft_centered, phase_shift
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


def clean_images(volume: np.ndarray, particles: ParticleSet, apply_ctf: bool = True,
                 pad: int = 2, chunk_size: int = 512) -> np.ndarray:
    """Noise-free particle images ``(N, D, D)`` float32 for the poses, origins and CTFs given."""
    d = volume.shape[0]
    transform = prepare_transform(volume, pad)
    out = np.empty((len(particles), d, d), dtype=np.float32)
    rotations = euler_to_matrix(particles.euler_deg)
    for start in range(0, len(particles), chunk_size):
        sl = slice(start, min(start + chunk_size, len(particles)))
        spectra = extract_slices(transform, rotations[sl])
        if apply_ctf:
            spectra = spectra * ctf_2d(particles.ctf.take(sl), d, particles.pixel_size_angstrom)
        shift_px = -particles.origins_angstrom[sl, :2] / particles.pixel_size_angstrom
        out[sl] = irfft_centered(phase_shift(spectra, shift_px), (d, d))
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

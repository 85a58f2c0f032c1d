"""Random poses, shifts and defocus values drawn from one seeded generator."""

from __future__ import annotations

import numpy as np

from cryoalign.errors import InputError
from cryoalign.geometry.rotations import matrix_to_euler, random_rotations
from cryoalign.types import CTFParams


def random_euler_deg(n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, 3)`` RELION Euler angles (degrees) of uniformly (Haar) distributed rotations."""
    return matrix_to_euler(random_rotations(n, rng))


def random_origins_angstrom(n: int, ndim: int, max_shift_px: float, pixel_size_angstrom: float,
                            rng: np.random.Generator) -> np.ndarray:
    """``(n, ndim)`` origins (Å) uniform in ``[-max_shift_px, max_shift_px]`` pixels per axis."""
    return rng.uniform(-max_shift_px, max_shift_px, size=(n, ndim)) * pixel_size_angstrom


def random_ctf(n: int, rng: np.random.Generator, defocus_range_angstrom: tuple[float, float],
               astigmatism_angstrom: float, voltage_kv: float, cs_mm: float,
               amplitude_contrast: float, bfactor_angstrom2: float) -> CTFParams:
    """Per-particle CTFs: mean defocus uniform in the range, astigmatism ``U - V`` uniform in
    ``[0, astigmatism_angstrom]``, astigmatism angle uniform in ``[0, 180)`` degrees."""
    lo, hi = defocus_range_angstrom
    if not 0 <= lo <= hi:
        raise InputError(f"defocus range {defocus_range_angstrom} Å: expected 0 <= min <= max")
    mean = rng.uniform(lo, hi, n)
    delta = rng.uniform(0.0, astigmatism_angstrom, n)
    base = CTFParams.constant(n, voltage_kv=voltage_kv, cs_mm=cs_mm,
                              amplitude_contrast=amplitude_contrast,
                              bfactor_angstrom2=bfactor_angstrom2)
    return CTFParams(**{**base.__dict__, "defocus_u_angstrom": mean + delta / 2,
                        "defocus_v_angstrom": mean - delta / 2,
                        "defocus_angle_deg": rng.uniform(0.0, 180.0, n)})


def check_dataset_size_and_snr(n_particles: int, snr: float | None) -> None:
    """Refuse a dataset of no particles or a non-positive SNR (``None``: no noise)."""
    if n_particles < 1:
        raise InputError(f"n_particles {n_particles}: expected >= 1")
    if snr is not None and not (np.isfinite(snr) and snr > 0):
        raise InputError(f"snr {snr}: expected a positive number (or None for no noise)")

"""The noise model: the noise power per shell that whitens the scores (``1/sigma^2``).

The first estimate is the particles' mean power (:func:`mean_power_whitening`); after
each iteration it is re-estimated from the particles' residuals against the new
references at their new poses (:func:`residual_whitening`, pooled over both halves by
:func:`residual_noise`).
"""

from __future__ import annotations

import numpy as np

from cryoalign.fourier.filters import shell_average
from cryoalign.fourier.frequencies import shell_index
from cryoalign.fourier.slicing import PaddedTransform, extract_slices, prepare_transform, rotated_spectra
from cryoalign.fourier.transforms import phase_shift
from cryoalign.refinement.config import RefineConfig
from cryoalign.refinement.particle_data import ParticleData


def mean_power_whitening(model: ParticleData, chunk_size: int) -> np.ndarray:
    """The first noise model: ``1/sigma^2`` per shell from the mean power of the measured
    coefficients of the first ``model.noise_sample`` particles (at cryo-EM SNRs the
    particles' power is mostly noise; :func:`residual_whitening` replaces it later)."""
    indices = np.arange(min(model.noise_sample, len(model.particles)))
    d = model.particles.box_size
    shape = (d,) * model.ndim
    power = np.zeros(shape[:-1] + (d // 2 + 1,))
    count = np.zeros_like(power)
    for start in range(0, len(indices), chunk_size):
        chunk = model.prepare(indices[start:start + chunk_size])
        measured = np.ones(chunk.spectra.shape) if chunk.weights is None else chunk.weights != 0
        power += (np.abs(chunk.spectra) ** 2 * measured).sum(0)
        count += measured.sum(0)
    # the mean over each shell's measured coefficients: a subtomogram's missing wedge is
    # no coefficient of noise, not one of zero power (all measured: the fraction is 1)
    fraction = shell_average((count > 0).astype(np.float64), shape)
    sigma2 = shell_average(power / np.maximum(count, 1), shape) / np.maximum(fraction, 1e-12)
    return 1.0 / np.maximum(sigma2, 1e-12 * sigma2.max())


def residual_whitening(model: ParticleData, indices: np.ndarray, transform: PaddedTransform,
                       rotations: np.ndarray, origins_px: np.ndarray, chunk_size: int) -> np.ndarray:
    """``1/sigma^2`` per shell from the particles' residuals against a reference at their poses.

    For the particles ``indices`` (poses ``rotations`` ``(n, 3, 3)``, RELION origins
    ``origins_px`` ``(n, ndim)``), with ``X`` the re-centred spectrum, ``c`` the data weight
    (CTF, wedge) and ``Y`` the reference seen at the pose, the noise power of shell ``s``
    is the residual after the least-squares scale ``a_s`` of the prediction::

        sigma^2_s = ( sum |X|^2 - (sum Re conj(X) c Y)^2 / sum |c Y|^2 ) / n_s

    over the shell's ``n_s`` measured coefficients (RELION's ``sigma2_noise`` from the
    difference between image and projection, with a per-shell scale so that a reference on
    another scale, or Wiener-attenuated, is fitted rather than subtracted wrongly). Unlike
    the mean power (:func:`mean_power_whitening`), it does not count the signal
    as noise, which at low frequencies is most of the power.
    """
    d, ndim = model.particles.box_size, model.ndim
    shells = shell_index((d,) * ndim)
    n_shells = d // 2 + 1
    keep = shells < n_shells
    sums = np.zeros((4, n_shells))              # sum |X|^2, sum Re conj(X) cY, sum |cY|^2, count
    section = extract_slices if ndim == 2 else rotated_spectra
    for start in range(0, len(indices), chunk_size):
        sl = slice(start, start + chunk_size)
        chunk = model.prepare(indices[sl])
        x = phase_shift(chunk.spectra, origins_px[sl])
        y = section(transform, rotations[sl])
        weights = np.ones(x.shape[1:], np.float32) if chunk.weights is None else chunk.weights
        measured = np.broadcast_to(weights != 0, x.shape)
        cy = weights * y
        for row, values in enumerate((np.abs(x) ** 2, (np.conj(x) * cy).real, np.abs(cy) ** 2,
                                      measured)):
            per_grid = (values * measured).sum(0)
            sums[row] += np.bincount(shells[keep], per_grid[keep], minlength=n_shells)
    xx, xy, yy, count = sums
    fitted = np.divide(xy ** 2, yy, out=np.zeros(n_shells), where=yy > 0)
    sigma2 = np.maximum(xx - fitted, 0.0) / np.maximum(count, 1)
    return 1.0 / np.maximum(sigma2, 1e-12 * sigma2.max())


def residual_noise(model: ParticleData, subsets: np.ndarray, references: np.ndarray, rotations: np.ndarray,
                   origins_px: np.ndarray, config: RefineConfig, max_frequency: float = 0.5) -> np.ndarray:
    """The next iteration's ``1/sigma^2`` per shell: the first ``model.noise_sample / 2``
    particles of each half against that half's next reference ``references[h - 1]`` at
    their new poses (:func:`residual_whitening`); the two halves'
    noise powers are averaged (a pooled 1D spectrum, shared as the FSC is). The references
    are read out to ``max_frequency`` (cycles per pixel; what they were reconstructed to):
    beyond it they are taken as zero, and the noise is the particles' power."""
    sigma2 = []
    for h in (1, 2):
        idx = np.nonzero(subsets == h)[0][:max(1, model.noise_sample // 2)]
        transform = prepare_transform(references[h - 1], config.pad, max_frequency)
        sigma2.append(1.0 / residual_whitening(model, idx, transform, rotations[idx],
                                               origins_px[idx], config.chunk_size))
        del transform                   # before the other half's (a whole padded grid at Nyquist)
    return 1.0 / np.mean(sigma2, axis=0)

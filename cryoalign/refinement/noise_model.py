"""The noise model: the noise power per shell that whitens the scores (``1/sigma^2``), one
spectrum per noise group (the particles' optics groups, RELION's one model per group).

The first estimate is the particles' mean power (:func:`mean_power_whitening`,
:func:`group_mean_power_whitening`); after each iteration it is re-estimated from the
particles' residuals against the new references at their new poses
(:func:`residual_whitening`, per group and pooled over both halves by
:func:`residual_noise`). Each estimate takes its particles evenly spaced over all rows of
the stack (of the group, of the half: :func:`spread_sample`), not the first rows: RELION
STAR files are sorted by micrograph, so the first rows are one session's first micrographs.

CTF-premultiplied images (RELION 4's ``rlnCtfDataAreCtfPremultiplied``) carry the noise
multiplied by the CTF too: a coefficient's noise power is ``c^2 sigma^2``. Their residual
(and mean) power is divided by the summed ``c^2`` of the coefficients rather than by their
number (the chunk's ``noise_power``), so that ``sigma^2`` is the detector noise the other
images' model holds.
"""

from __future__ import annotations

import numpy as np

from cryoalign.fourier.filters import shell_average
from cryoalign.fourier.frequencies import shell_index
from cryoalign.fourier.slicing import PaddedTransform, extract_slices, prepare_transform, rotated_spectra
from cryoalign.fourier.transforms import phase_shift
from cryoalign.refinement.config import RefineConfig
from cryoalign.refinement.particle_data import ParticleData, noise_groups


def spread_sample(indices: np.ndarray, size: int) -> np.ndarray:
    """At most ``size`` of ``indices``, evenly spaced over all of them (the first, then every
    ``len / size``-th; all of them if there are no more than ``size``): a sample of the whole
    stack that needs no random draw, so it is the same in every run and on every backend."""
    indices = np.asarray(indices)
    n = len(indices)
    if n <= size:
        return indices
    return indices[(np.arange(size) * n) // size]


def group_samples(model: ParticleData, indices: np.ndarray, size: int) -> list[np.ndarray]:
    """For each noise group ``g`` (:func:`~cryoalign.refinement.particle_data.noise_groups`),
    at most ``size`` of its particles among ``indices``, spread over them."""
    groups = noise_groups(model.particles)
    n_groups = int(groups.max()) + 1 if len(groups) else 1
    indices = np.asarray(indices)
    return [spread_sample(indices[groups[indices] == g], size) for g in range(n_groups)]


def _noise_weight(chunk, measured: np.ndarray) -> np.ndarray:
    """What one coefficient's noise power is relative to ``sigma^2``: 1 where measured (0
    where not), ``c^2`` for CTF-premultiplied images (the chunk's ``noise_power``)."""
    power = getattr(chunk, "noise_power", None)
    return measured if power is None else measured * power


def _mean_power_sigma2(model: ParticleData, indices: np.ndarray, chunk_size: int) -> np.ndarray:
    """``sigma^2`` per shell from the mean power of the measured coefficients of ``indices``."""
    d = model.particles.box_size
    shape = (d,) * model.ndim
    power = np.zeros(shape[:-1] + (d // 2 + 1,))
    count = np.zeros_like(power)
    noise = np.zeros_like(power)
    for start in range(0, len(indices), chunk_size):
        chunk = model.prepare(indices[start:start + chunk_size])
        measured = np.ones(chunk.spectra.shape) if chunk.weights is None else chunk.weights != 0
        power += (np.abs(chunk.spectra) ** 2 * measured).sum(0)
        count += measured.sum(0)
        noise += _noise_weight(chunk, measured).sum(0)
    # the mean over each shell's measured coefficients: a subtomogram's missing wedge is
    # no coefficient of noise, not one of zero power (all measured: the fraction is 1)
    fraction = shell_average((count > 0).astype(np.float64), shape)
    return shell_average(power / np.maximum(noise, 1e-30) * (noise > 0), shape) / np.maximum(fraction, 1e-12)


def _inverse(sigma2: np.ndarray) -> np.ndarray:
    return 1.0 / np.maximum(sigma2, 1e-12 * sigma2.max())


def insertion_weights(particles, inv_sigma2: np.ndarray) -> np.ndarray | None:
    """Each particle's weight in the insertion ``(N,)``: its noise group's mean ``1/sigma^2``
    over the shells 1 to Nyquist - 1, over the mean of the particles' (RELION weights each
    image's insertion by ``1/sigma^2`` of its group, so that a noisier session counts less);
    ``None`` for a single noise model, whose weight, common to all, would change nothing."""
    inv = np.atleast_2d(np.asarray(inv_sigma2, np.float64))
    if len(inv) == 1:
        return None
    level = inv[:, 1:-1].mean(axis=1)[noise_groups(particles)]
    return level / level.mean()


def mean_power_whitening(model: ParticleData, chunk_size: int) -> np.ndarray:
    """The first noise model of the whole stack, one spectrum ``(D//2 + 1,)``: ``1/sigma^2``
    per shell from the mean power of the measured coefficients of ``model.noise_sample``
    particles spread over all rows (:func:`spread_sample`; at cryo-EM SNRs the particles'
    power is mostly noise; :func:`residual_whitening` replaces it later). One model per
    noise group: :func:`group_mean_power_whitening`."""
    indices = spread_sample(np.arange(len(model.particles)), model.noise_sample)
    return _inverse(_mean_power_sigma2(model, indices, chunk_size))


def group_mean_power_whitening(model: ParticleData, chunk_size: int) -> np.ndarray:
    """The first noise model of each noise group ``(G, D//2 + 1)`` (row ``g``: group ``g`` of
    :func:`~cryoalign.refinement.particle_data.noise_groups`), each from up to
    ``model.noise_sample`` of its particles spread over its rows (as
    :func:`mean_power_whitening`, which one group gives, row for row)."""
    samples = group_samples(model, np.arange(len(model.particles)), model.noise_sample)
    return np.stack([_inverse(_mean_power_sigma2(model, idx, chunk_size)) for idx in samples])


def _residual_sums(model: ParticleData, indices: np.ndarray, transform: PaddedTransform,
                   rotations: np.ndarray, origins_px: np.ndarray, chunk_size: int) -> np.ndarray:
    """``(4, D//2 + 1)`` per-shell sums of :func:`residual_whitening`: ``|X|^2``,
    ``Re conj(X) c Y``, ``|c Y|^2`` and the coefficients' noise weight (their number, or
    their summed ``c^2`` for premultiplied images)."""
    d, ndim = model.particles.box_size, model.ndim
    shells = shell_index((d,) * ndim)
    n_shells = d // 2 + 1
    keep = shells < n_shells
    sums = np.zeros((4, n_shells))              # sum |X|^2, sum Re conj(X) cY, sum |cY|^2, noise weight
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
                                      _noise_weight(chunk, np.ones(x.shape)))):
            per_grid = (values * measured).sum(0)
            sums[row] += np.bincount(shells[keep], per_grid[keep], minlength=n_shells)
    return sums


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
    as noise, which at low frequencies is most of the power. For CTF-premultiplied images
    (noise power ``c^2 sigma^2`` per coefficient) ``n_s`` is their summed ``c^2``: the
    expected residual power is ``sigma^2 sum c^2``.
    """
    xx, xy, yy, count = _residual_sums(model, indices, transform, rotations, origins_px, chunk_size)
    fitted = np.divide(xy ** 2, yy, out=np.zeros(len(xx)), where=yy > 0)
    sigma2 = np.maximum(xx - fitted, 0.0) / np.maximum(count, 1)
    return _inverse(sigma2)


def residual_noise(model: ParticleData, subsets: np.ndarray, references: np.ndarray, rotations: np.ndarray,
                   origins_px: np.ndarray, config: RefineConfig, max_frequency: float = 0.5) -> np.ndarray:
    """The next iteration's ``1/sigma^2`` per noise group and shell ``(G, D//2 + 1)``: in each
    group, up to ``model.noise_sample / 2`` particles of each half (spread over its rows,
    :func:`spread_sample`) against that half's next reference ``references[h - 1]`` at their
    new poses (:func:`residual_whitening`); the two halves' noise powers are averaged (a
    pooled 1D spectrum per group, shared as the FSC is). The references are read out to
    ``max_frequency`` (cycles per pixel; what they were reconstructed to): beyond it they
    are taken as zero, and the noise is the particles' power."""
    size = max(1, model.noise_sample // 2)
    sums = []
    for h in (1, 2):
        samples = group_samples(model, np.nonzero(subsets == h)[0], size)
        transform = prepare_transform(references[h - 1], config.pad, max_frequency)
        sums.append([_residual_sums(model, idx, transform, rotations[idx], origins_px[idx], config.chunk_size)
                     if len(idx) else None for idx in samples])
        del transform                   # before the other half's (a whole padded grid at Nyquist)
    out = []
    for halves in zip(*sums):
        sigma2 = []
        for s in halves:
            if s is None:               # a group with no particle in this half
                continue
            xx, xy, yy, count = s
            fitted = np.divide(xy ** 2, yy, out=np.zeros(len(xx)), where=yy > 0)
            sigma2.append(1.0 / _inverse(np.maximum(xx - fitted, 0.0) / np.maximum(count, 1)))
        out.append(1.0 / np.mean(sigma2, axis=0))
    return np.stack(out)

"""Where a reference is measured in Fourier space, for the constrained correlation.

A subtomogram average (or any map made from wedge-limited data) is known only where its
summed insertion weights are large enough; elsewhere its coefficients are a guess
(zero or regularised). The constrained correlation scores a particle over
``Omega = W_particle ∩ R W_reference``, so the reference's coverage is rotated with it.

Coverage is kept as a boolean on the padded reference's half grid ``(Dp, Dp, Dp//2 + 1)``
``[z, y, x >= 0]`` (zero frequency at ``Dp//2`` on the z and y axes, as the insertion
accumulators) and sampled at rotated frequencies like the reference itself.
"""

from __future__ import annotations

import numpy as np

from cryoalign.fourier.slicing import PaddedTransform, sample_rotated

#: A padded-grid frequency counts as measured when its summed weight is at least this
#: fraction of its shell's mean weight.
MEASURED_FRACTION = 0.1


def coverage_from_weights(weight_half: np.ndarray, fraction: float = MEASURED_FRACTION) -> np.ndarray:
    """Boolean coverage ``(Dp, Dp, Dp//2+1)`` from summed insertion weights on the padded
    half grid: measured where the weight is positive and reaches ``fraction`` of its
    shell's mean."""
    dp = weight_half.shape[0]
    kz = (np.arange(dp) - dp // 2)[:, None, None]
    ky = (np.arange(dp) - dp // 2)[None, :, None]
    kx = np.arange(dp // 2 + 1)[None, None, :]
    shell = np.rint(np.sqrt(kz ** 2 + ky ** 2 + kx ** 2)).astype(int)
    sums = np.bincount(shell.ravel(), weight_half.ravel())
    counts = np.bincount(shell.ravel())
    mean = sums / np.maximum(counts, 1)
    return (weight_half > 0) & (weight_half >= fraction * mean[shell])


def coverage_from_centered_volume(weight: np.ndarray, pad: int) -> np.ndarray:
    """Boolean padded-half-grid coverage of a Fourier weight given as a full ``(D, D, D)``
    box with zero frequency at ``D//2`` (the ``rlnCtfImage`` layout): measured where the
    weight is non-zero, resampled to the padded grid by nearest frequency."""
    d = weight.shape[0]
    dp = pad * d
    full = np.rint((np.arange(dp) - dp // 2) / pad).astype(int) + d // 2       # padded -> D index
    full = np.clip(full, 0, d - 1)
    half = np.clip(np.rint(np.arange(dp // 2 + 1) / pad).astype(int) + d // 2, 0, d - 1)
    return (weight[full][:, full][:, :, half] != 0)


def coverage_transform(coverage: np.ndarray, pad: int) -> PaddedTransform:
    """The coverage ``(Dp, Dp, Dp//2+1)`` expanded to the full padded grid (Friedel
    symmetric) in :class:`PaddedTransform` form, for :func:`sample_coverage`."""
    dp = coverage.shape[0]
    full = np.zeros((dp, dp, dp), np.complex64)
    full[:, :, dp // 2:] = coverage[:, :, :dp // 2]
    mirror = (dp - np.arange(dp)) % dp                       # index of -k on a centred axis
    full[:, :, dp // 2 - 1::-1] = coverage[mirror][:, mirror][:, :, 1:dp // 2 + 1]
    return PaddedTransform(full, dp // pad, pad)


def sample_coverage(transform: PaddedTransform, rotations: np.ndarray, points: np.ndarray
                    ) -> np.ndarray:
    """``(M, P)`` float32 0/1: whether the reference is measured at particle-frame
    frequencies ``points`` ``(P, 3)`` for each pose ``(M, 3, 3)`` (trilinear, then >= 0.5);
    ``(B, K, P)`` for grouped poses ``(B, K, 3, 3)`` (:func:`~cryoalign.fourier.slicing.sample_rotated`)."""
    return (sample_rotated(transform, rotations, points).real >= 0.5).astype(np.float32)

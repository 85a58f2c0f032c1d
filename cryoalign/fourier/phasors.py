"""Unit phasors ``exp(-2 pi i t)`` and the sine they are made of, without library calls.

numba's ``np.sin``/``np.exp`` call libm one value at a time; this sine (range reduction and
a Taylor polynomial) vectorises, about ten times faster, within ``1e-15 + 2e-16 |x|`` of
``np.sin``. The phasors re-centre particles and translate spectra by their origins.
"""

from __future__ import annotations

import numba
import numpy as np

#: Taylor coefficients of ``sin`` up to ``x^19``: error below 1e-15 on ``[-pi/2, pi/2]``.
_SIN_TAYLOR = tuple((-1) ** k / float(np.prod(np.arange(1.0, 2 * k + 2))) for k in range(10))


@numba.njit(inline="always", fastmath=True)
def sine(angle):
    """``sin(angle)`` (radians, float64) by range reduction and a polynomial: within
    ``1e-15 + |angle| 2e-16`` of ``np.sin``, and vectorisable (no library call)."""
    c1, c3, c5, c7, c9, c11, c13, c15, c17, c19 = _SIN_TAYLOR
    r = angle - 2 * np.pi * np.round(angle * (0.5 / np.pi))        # [-pi, pi]
    r = np.pi - r if r > 0.5 * np.pi else (-np.pi - r if r < -0.5 * np.pi else r)
    r2 = r * r
    high = c11 + r2 * (c13 + r2 * (c15 + r2 * (c17 + r2 * c19)))
    return r * (c1 + r2 * (c3 + r2 * (c5 + r2 * (c7 + r2 * (c9 + r2 * high)))))


@numba.njit(parallel=True, fastmath=True, cache=True, nogil=True)
def _phasors(turns, out):
    for i in numba.prange(turns.size):
        angle = -2 * np.pi * (turns[i] - np.round(turns[i]))          # [-pi, pi]
        out[i] = np.complex64(complex(sine(angle + 0.5 * np.pi), sine(angle)))


def phasors(turns: np.ndarray) -> np.ndarray:
    """``exp(-2 pi i turns)`` complex64, of ``turns``' shape (float64 turns: ``k . r`` with
    ``k`` in cycles per pixel and ``r`` in pixels)."""
    t = np.ascontiguousarray(turns, dtype=np.float64)
    out = np.empty(t.shape, np.complex64)
    _phasors(t.reshape(-1), out.reshape(-1))
    return out

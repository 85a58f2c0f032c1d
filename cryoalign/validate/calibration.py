"""Are per-particle pose sigmas calibrated? Errors against the truth compared with the law
that the sigmas predict.

A Gaussian error of per-axis sigma in ``d`` dimensions has a norm ``sigma chi_d``: for a
rotation (``d = 3``, Maxwell) P(error <= sigma) = 0.199, P(<= 2 sigma) = 0.739 and the
median is 1.538 sigma; for a 2D origin (``d = 2``, Rayleigh) 0.393, 0.865 and 1.177 sigma.
"""

from __future__ import annotations

import numpy as np
from scipy import stats

#: Quartiles of sigma whose errors are checked separately (a sigma calibrated on average can
#: be too small for the sharp particles and too large for the wide ones).
QUARTILES = 4


def sigma_law(dim: int):
    """The law of the error norm in units of the per-axis sigma: scipy's ``chi(dim)``."""
    return stats.chi(dim)


def predicted_median(sigmas: np.ndarray, dim: int) -> float:
    """The predicted median error: the law's median times the median sigma (1.538 sigma for
    rotations)."""
    return float(sigma_law(dim).median() * np.median(sigmas))


def error_calibration(errors: np.ndarray, sigmas: np.ndarray, dim: int) -> dict:
    """Measured errors ``(N,)`` against sigmas ``(N,)`` (same units) under the ``chi(dim)``
    law: the fractions within 1 and 2 sigma beside the law's, the predicted and measured
    median error, and the same fractions in each quartile of sigma (with their standard
    errors under the law)."""
    errors, sigmas = np.asarray(errors, float), np.asarray(sigmas, float)
    law = sigma_law(dim)
    ratio = errors / sigmas
    edges = np.quantile(sigmas, np.linspace(0, 1, QUARTILES + 1))
    which = np.clip(np.searchsorted(edges[1:-1], sigmas, side="right"), 0, QUARTILES - 1)
    quartiles = []
    for q in range(QUARTILES):
        r = ratio[which == q]
        n = len(r)
        quartiles.append({"sigma_from": float(edges[q]), "sigma_to": float(edges[q + 1]), "n": n,
                          "within_1_sigma": float(np.mean(r <= 1)) if n else float("nan"),
                          "within_2_sigma": float(np.mean(r <= 2)) if n else float("nan"),
                          "law_standard_error_1_sigma": _standard_error(law.cdf(1), n),
                          "law_standard_error_2_sigma": _standard_error(law.cdf(2), n)})
    return {"n": int(len(errors)), "dim": dim,
            "within_1_sigma": float(np.mean(ratio <= 1)), "law_within_1_sigma": float(law.cdf(1)),
            "within_2_sigma": float(np.mean(ratio <= 2)), "law_within_2_sigma": float(law.cdf(2)),
            "predicted_median_error": predicted_median(sigmas, dim),
            "measured_median_error": float(np.median(errors)),
            "median_sigma": float(np.median(sigmas)), "quartiles": quartiles}


def _standard_error(p: float, n: int) -> float:
    return float(np.sqrt(p * (1 - p) / n)) if n else float("nan")


def describe_calibration(calibration: dict) -> str:
    """One line of :func:`error_calibration`'s figures."""
    c = calibration
    quartiles = ", ".join(f"{q['within_1_sigma']:.2f}/{q['within_2_sigma']:.2f}" for q in c["quartiles"])
    return (f"predicted median error {c['predicted_median_error']:.3g}, measured "
            f"{c['measured_median_error']:.3g}; within 1 sigma {c['within_1_sigma']:.3f} (law "
            f"{c['law_within_1_sigma']:.3f}), within 2 sigma {c['within_2_sigma']:.3f} (law "
            f"{c['law_within_2_sigma']:.3f}); per quartile of sigma {quartiles}")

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


#: Bins of the other-mode probability whose particles' measured far fraction is reported.
MODE_BINS = (0.0, 0.01, 0.1, 0.3, 0.5, 0.8, 1.0)


def mode_calibration(errors_deg: np.ndarray, other_mode: np.ndarray, near_deg: float) -> dict:
    """The other-mode probabilities ``(N,)`` (``rlnCryoalignOtherModeProbability``) against
    the measured errors ``(N,)``: in each bin of :data:`MODE_BINS`, the number of particles,
    their mean probability and the fraction whose error exceeds ``near_deg`` (what a
    calibrated probability predicts); overall, the mean probability and that fraction."""
    errors_deg, other_mode = np.asarray(errors_deg, float), np.asarray(other_mode, float)
    far = errors_deg > near_deg
    bins = []
    for lo, hi in zip(MODE_BINS[:-1], MODE_BINS[1:]):
        m = (other_mode >= lo) & ((other_mode < hi) | (hi == MODE_BINS[-1]))
        bins.append({"from": lo, "to": hi, "n": int(m.sum()),
                     "mean_probability": float(other_mode[m].mean()) if m.any() else float("nan"),
                     "far_fraction": float(far[m].mean()) if m.any() else float("nan")})
    return {"near_deg": near_deg, "mean_probability": float(other_mode.mean()),
            "far_fraction": float(far.mean()), "bins": bins}


def _standard_error(p: float, n: int) -> float:
    return float(np.sqrt(p * (1 - p) / n)) if n else float("nan")


def describe_calibration(calibration: dict) -> str:
    """One line of :func:`error_calibration`'s or :func:`mode_calibration`'s figures."""
    c = calibration
    if "bins" in c:
        bins = ", ".join(f"[{b['from']:g}, {b['to']:g}): {b['n']} at {b['mean_probability']:.3f} -> "
                         f"{b['far_fraction']:.3f}" for b in c["bins"] if b["n"])
        return (f"mean probability {c['mean_probability']:.3f}, measured fraction over {c['near_deg']:g}° "
                f"{c['far_fraction']:.3f}; per bin (n at mean probability -> measured) {bins}")
    quartiles = ", ".join(f"{q['within_1_sigma']:.2f}/{q['within_2_sigma']:.2f}" for q in c["quartiles"])
    return (f"predicted median error {c['predicted_median_error']:.3g}, measured "
            f"{c['measured_median_error']:.3g}; within 1 sigma {c['within_1_sigma']:.3f} (law "
            f"{c['law_within_1_sigma']:.3f}), within 2 sigma {c['within_2_sigma']:.3f} (law "
            f"{c['law_within_2_sigma']:.3f}); per quartile of sigma {quartiles}")

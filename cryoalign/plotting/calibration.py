"""The calibration plot: measured pose errors against the sigmas that predicted them."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from cryoalign.validate.calibration import QUARTILES, sigma_law


def calibration_figure(errors_deg: np.ndarray, sigmas_deg: np.ndarray, title: str = "") -> Figure:
    """Left: the cumulative distribution of error / sigma beside the Maxwell law (what
    calibrated sigmas give). Right: the median error in each decile of sigma against the
    predicted 1.538 sigma."""
    fig = Figure(figsize=(9, 3.6))
    ax, bx = fig.subplots(1, 2)
    law = sigma_law(3)
    ratio = np.sort(np.asarray(errors_deg) / np.asarray(sigmas_deg))
    x = np.linspace(0, max(4.0, float(np.percentile(ratio, 95))), 200)
    ax.plot(ratio, np.arange(1, len(ratio) + 1) / len(ratio), label="measured")
    ax.plot(x, law.cdf(x), "k--", label="Maxwell law")
    ax.set_xlim(0, x[-1])
    ax.set_xlabel("angular error / sigma")
    ax.set_ylabel("fraction of particles")
    ax.legend(loc="lower right")
    edges = np.quantile(sigmas_deg, np.linspace(0, 1, 2 * QUARTILES + 3))
    which = np.clip(np.searchsorted(edges[1:-1], sigmas_deg, side="right"), 0, len(edges) - 2)
    centre = [np.median(sigmas_deg[which == i]) for i in range(len(edges) - 1) if np.any(which == i)]
    measured = [np.median(errors_deg[which == i]) for i in range(len(edges) - 1) if np.any(which == i)]
    bx.plot(centre, measured, "o-", label="measured median error")
    bx.plot(centre, law.median() * np.asarray(centre), "k--", label="predicted (1.538 sigma)")
    bx.set_xlabel("sigma (°), deciles")
    bx.set_ylabel("median angular error (°)")
    bx.legend(loc="upper left")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def sigma_histogram_figure(sigmas_deg: np.ndarray, title: str = "") -> Figure:
    """Histogram of the per-particle angular sigmas, with the predicted median error."""
    fig = Figure(figsize=(5, 3.4))
    ax = fig.subplots()
    s = np.asarray(sigmas_deg)
    top = max(float(np.percentile(s, 99)), 1e-3)
    ax.hist(np.minimum(s, top), bins=50, color="tab:blue")
    median = float(np.median(s))
    ax.axvline(median, color="k", ls="--", label=f"median sigma {median:.2f}°")
    clipped = f"; over {top:.1f}° at the right edge" if s.max() > top else ""
    ax.set_xlabel("angular sigma per axis (°)" + clipped)
    ax.set_ylabel("particles")
    ax.set_title(title or f"predicted median error {sigma_law(3).median() * median:.2f}°, "
                          f"{np.mean(s > 5):.1%} with sigma > 5°", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig

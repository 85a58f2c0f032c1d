"""Figures of a run evaluated against the truth."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

#: Errors above this many degrees are drawn in the last bin.
ERROR_CLIP_DEG = 20.0


def angular_error_figure(errors_deg: np.ndarray, median_deg: float) -> Figure:
    """Histogram of the per-particle angular errors ``(N,)`` in degrees (80 bins over
    0 .. 20°, larger errors in the last bin), with a dashed line at ``median_deg``."""
    fig = Figure(figsize=(5, 3.2))
    ax = fig.add_subplot(1, 1, 1)
    ax.hist(np.clip(errors_deg, 0, ERROR_CLIP_DEG), bins=80, range=(0, ERROR_CLIP_DEG))
    ax.axvline(median_deg, color="k", ls="--", lw=1, label="median")
    ax.set_xlabel(f"angular error (deg; > {ERROR_CLIP_DEG:g} shown at {ERROR_CLIP_DEG:g})")
    ax.set_ylabel("particles")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig

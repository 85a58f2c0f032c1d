"""Figures of a post-processing run: the Guinier plot with its fit, and the local
resolution (histogram inside the mask, central slices coloured by resolution)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from cryoalign.plotting.fsc import fsc_figure
from cryoalign.plotting.gallery import central_slices
from cryoalign.plotting.maps import draw_slices
from cryoalign.types import FSCCurve
from cryoalign.validate.local_resolution import LocalResolution
from cryoalign.validate.sharpening import Sharpened


def guinier_figure(sharpened: Sharpened) -> Figure:
    """``ln|F|`` against ``1/d^2`` before weighting, after MTF division and FSC weighting,
    and after sharpening, with the fitted line over its range (when B was fitted)."""
    fig = Figure(figsize=(6.0, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    s2 = sharpened.s2_per_angstrom2
    for values, label in ((sharpened.guinier_original, "original"),
                          (sharpened.guinier_weighted, "MTF-corrected, FSC-weighted"),
                          (sharpened.guinier_sharpened, f"sharpened (B = {sharpened.bfactor:.0f} Å²)")):
        ax.plot(s2[1:], values[1:], lw=1.3, label=label)
    fit = sharpened.fit
    if fit is not None:
        x = np.array([1.0 / fit.low_resolution_angstrom ** 2, 1.0 / fit.high_resolution_angstrom ** 2])
        x[1] = min(x[1], s2[-1])
        ax.plot(x, fit.intercept + fit.slope * x, "k--", lw=1,
                label=f"fit {fit.low_resolution_angstrom:.1f}-{fit.high_resolution_angstrom:.1f} Å "
                      f"(r² {fit.r_squared:.2f})")
    ax.set_xlabel("1 / resolution² (1/Å²)")
    ax.set_ylabel("ln(mean amplitude)")
    ax.legend(fontsize=8)
    ax.set_title("Guinier plot", fontsize=9)
    fig.tight_layout()
    return fig


def local_resolution_figure(local: LocalResolution, mask: np.ndarray) -> Figure:
    """The histogram of the local resolution of the voxels inside ``mask`` (> 0.5), with its
    median, beside the central slices of the local resolution map inside the mask."""
    fig = Figure(figsize=(11.0, 3.4))
    inside = (mask > 0.5) & (local.volume > 0)
    values = local.volume[inside]
    ax = fig.add_subplot(1, 4, 1)
    ax.hist(values, bins=40)
    median = float(np.median(values)) if values.size else float("nan")
    ax.axvline(median, color="k", ls="--", lw=1, label=f"median {median:.1f} Å")
    ax.set_xlabel("local resolution (Å)")
    ax.set_ylabel("voxels in the mask")
    ax.legend(fontsize=8)
    shown = np.where(inside, local.volume, np.nan)
    slices = central_slices(shown[None])[0]
    lo, hi = (np.nanpercentile(values, [2, 98]) if values.size else (0.0, 1.0))
    im = draw_slices(fig, slices, 1, 4, "viridis_r", lo, hi)
    fig.colorbar(im, ax=fig.axes[1:], shrink=0.8, label="local resolution (Å)")
    fig.suptitle(f"local resolution: {local.description}", fontsize=9)
    fig.subplots_adjust(bottom=0.16)
    return fig


def save_postprocess_figures(out: str | os.PathLike, curves: dict[str, FSCCurve], sharpened: Sharpened,
                             local: LocalResolution | None, mask: np.ndarray) -> None:
    """``fsc.png``, ``guinier.png`` and (with ``local``) ``local_resolution.png`` in ``out``,
    each written atomically."""
    from cryoalign.io.mrc import atomic_target
    figures = {"fsc.png": fsc_figure(curves, title="FSC of the half maps"),
               "guinier.png": guinier_figure(sharpened)}
    if local is not None:
        figures["local_resolution.png"] = local_resolution_figure(local, mask)
    for name, figure in figures.items():
        with atomic_target(Path(out) / name) as tmp:
            figure.savefig(tmp, dpi=150, format="png")

"""Figures of a 3D classification: each class map's central slices, and the class sizes
over the iterations."""

from __future__ import annotations

from typing import Sequence

import numpy as np
from matplotlib.figure import Figure

from cryoalign.plotting.gallery import central_slices
from cryoalign.plotting.maps import SLICE_NAMES


def class_slices_figure(maps: Sequence[np.ndarray], counts: Sequence[int], title: str = "") -> Figure:
    """One row per class map ``(D, D, D)``: its three central slices (each row on its own
    grey scale), labelled with the class number and its particle count."""
    slices = central_slices(np.stack(maps))
    k = len(slices)
    fig = Figure(figsize=(6.6, 2.2 * k))
    for c in range(k):
        lo, hi = float(slices[c].min()), float(slices[c].max())
        for i in range(3):
            ax = fig.add_subplot(k, 3, 3 * c + i + 1)
            ax.imshow(slices[c, i], cmap="gray", origin="lower", vmin=lo, vmax=hi)
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_title(SLICE_NAMES[i], fontsize=8)
            if i == 0:
                ax.set_ylabel(f"class {c + 1}\n{counts[c]} particles", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    return fig


def class_sizes_figure(sizes: np.ndarray, junk: Sequence[int] | None = None,
                       ylabel: str = "particles (summed posteriors)") -> Figure:
    """Each class's soft size (summed posteriors, or what ``ylabel`` says) per iteration,
    ``sizes`` ``(iterations, K)``, and the particles flagged as junk per iteration (``junk``,
    if given)."""
    sizes = np.atleast_2d(np.asarray(sizes, np.float64))
    its = np.arange(1, len(sizes) + 1)
    fig = Figure(figsize=(5.5, 3.4))
    ax = fig.add_subplot(1, 1, 1)
    for c in range(sizes.shape[1]):
        ax.plot(its, sizes[:, c], marker="o", ms=3, label=f"class {c + 1}")
    if junk is not None:
        ax.plot(its, junk, "k--", marker="x", ms=3, label="junk")
    ax.set_xlabel("iteration")
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig

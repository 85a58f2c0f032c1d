"""Galleries of particle images and central slices of subtomograms."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure


def image_gallery(images: np.ndarray, titles: list[str] | None = None, n_columns: int = 4,
                  suptitle: str = "") -> Figure:
    """A grid of 2D images ``(n, D, D)`` (``[y, x]``, y up), each with its own grey scale."""
    n = len(images)
    rows = int(np.ceil(n / n_columns))
    fig = Figure(figsize=(2.2 * n_columns, 2.3 * rows + (0.4 if suptitle else 0)))
    for i in range(rows * n_columns):
        ax = fig.add_subplot(rows, n_columns, i + 1)
        ax.set_axis_off()
        if i < n:
            ax.imshow(images[i], cmap="gray", origin="lower")
            if titles:
                ax.set_title(titles[i], fontsize=7)
    if suptitle:
        fig.suptitle(suptitle, fontsize=9)
    fig.tight_layout()
    return fig


def central_slices(volumes: np.ndarray) -> np.ndarray:
    """``(n, 3, D, D)``: the central xy, xz and yz sections of each ``(D, D, D)`` volume."""
    c = volumes.shape[-1] // 2
    return np.stack([volumes[:, c], volumes[:, :, c], volumes[:, :, :, c]], axis=1)


def subtomogram_gallery(volumes: np.ndarray, labels: list[str] | None = None,
                        suptitle: str = "") -> Figure:
    """Central xy / xz / yz sections of subtomograms, one row each."""
    slices = central_slices(volumes)
    names = ["xy (z = D/2)", "xz (y = D/2)", "yz (x = D/2)"]
    titles = [f"{labels[i] if labels else i}: {names[j]}"
              for i in range(len(volumes)) for j in range(3)]
    return image_gallery(slices.reshape(-1, *slices.shape[-2:]), titles, n_columns=3,
                         suptitle=suptitle)


def class_gallery(classes: np.ndarray, counts: np.ndarray, n_columns: int = 10,
                  suptitle: str = "") -> Figure:
    """2D class averages ``(K, D, D)`` sorted by class size, largest first, each titled with
    its class number (1-based) and particle count ``counts`` ``(K,)``."""
    order = np.argsort(-np.asarray(counts), kind="stable")
    titles = [f"class {k + 1}: {int(counts[k])}" for k in order]
    return image_gallery(np.asarray(classes)[order], titles, min(n_columns, len(order)), suptitle)

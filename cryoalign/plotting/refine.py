"""Refinement plots: angular distribution of viewing directions, per-iteration progress."""

from __future__ import annotations

from typing import Sequence

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from cryoalign.geometry.directions import viewing_directions
from cryoalign.refinement.state import IterationRecord


def angular_distribution_figure(rotations: np.ndarray, title: str = "") -> Figure:
    """Mollweide histogram of the viewing directions
    (:func:`cryoalign.geometry.directions.viewing_directions`) of the poses ``(N, 3, 3)``."""
    view = viewing_directions(rotations)
    lon = np.arctan2(view[:, 1], view[:, 0])                   # = rot
    lat = np.arcsin(np.clip(view[:, 2], -1, 1))                # = 90° - tilt
    fig = Figure(figsize=(7.0, 4.0))
    ax = fig.add_subplot(1, 1, 1, projection="mollweide")
    h, xe, ye = np.histogram2d(lon, lat, bins=(36, 18), range=[[-np.pi, np.pi], [-np.pi / 2, np.pi / 2]])
    area = np.cos(0.5 * (ye[1:] + ye[:-1]))[None, :]           # per-bin solid angle (up to a constant)
    mesh = ax.pcolormesh(xe, ye, (h / area).T, cmap="viridis", shading="flat")
    fig.colorbar(mesh, ax=ax, shrink=0.7, label="particles per unit solid angle (a.u.)")
    ax.set_xlabel("rot (deg)")
    ax.set_ylabel("90 - tilt (deg)")
    ax.grid(True, alpha=0.3)
    ax.set_title(title or f"viewing directions of {len(rotations)} particles", fontsize=9)
    fig.tight_layout()
    return fig


def progress_figure(history: Sequence[IterationRecord]) -> Figure:
    """Resolution and pose change (median, 90th percentile) against iteration."""
    it = [h.iteration for h in history]
    fig = Figure(figsize=(7.0, 3.2))
    ax1 = fig.add_subplot(1, 2, 1)
    ax1.plot(it, [h.resolution_angstrom for h in history], "o-")
    ax1.set_xlabel("iteration")
    ax1.set_ylabel("half-map FSC 0.143 (Å)")
    ax2 = fig.add_subplot(1, 2, 2)
    for key, label in (("median_angular_change_deg", "median"), ("p90_angular_change_deg", "90th pct")):
        pts = [(h.iteration, getattr(h, key)) for h in history if getattr(h, key) is not None]
        if pts:
            ax2.plot(*zip(*pts), "o-", label=label)
    ax2.set_xlabel("iteration")
    ax2.set_ylabel("pose change from previous (deg)")
    for ax in (ax1, ax2):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    if any(h.median_angular_change_deg is not None for h in history):
        ax2.set_yscale("log")
        ax2.legend(fontsize=8)
    fig.tight_layout()
    return fig


def coverage_figure(weights: np.ndarray, title: str = "") -> Figure:
    """Central sections (``k_y = 0``: x-z; ``k_z = 0``: x-y) of summed Fourier weights on a
    half grid ``[z, y, x >= 0]`` (zero frequency at index ``Dp//2`` on z and y), as
    ``log10(1 + weight)``: holes show the frequencies the average lacks (a missing wedge
    common to all particles, or missing views)."""
    c = weights.shape[0] // 2
    fig = Figure(figsize=(7.0, 3.4))
    for i, (plane, label) in enumerate(((weights[:, c, :], "k_y = 0: rows k_z, columns k_x"),
                                        (weights[c, :, :], "k_z = 0: rows k_y, columns k_x"))):
        ax = fig.add_subplot(1, 2, i + 1)
        im = ax.imshow(np.log10(1.0 + plane), origin="lower", cmap="magma", aspect="equal",
                       extent=(0, plane.shape[1], -c, plane.shape[0] - c))
        ax.set_title(label, fontsize=8)
        fig.colorbar(im, ax=ax, shrink=0.8, label="log10(1 + summed weight)")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig

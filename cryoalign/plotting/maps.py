"""Figures of 3D maps: central slices (also saved as a PNG), projections, power spectrum,
FSC of two maps and viewing directions on a sphere.

Arrays are ``[z, y, x]`` with the centre at ``D//2`` (the package's convention); images
are drawn with y up (``origin="lower"``).
"""

from __future__ import annotations

import os

import numpy as np
from matplotlib.figure import Figure

from cryoalign.geometry.directions import viewing_directions
from cryoalign.plotting.gallery import central_slices, image_gallery

SLICE_NAMES = ("xy (z = D/2)", "xz (y = D/2)", "yz (x = D/2)")


def map_slices_figure(volume: np.ndarray, title: str = "") -> Figure:
    """The three orthogonal central slices of a ``(D, D, D)`` map, ``volume[D//2]``,
    ``volume[:, D//2]`` and ``volume[:, :, D//2]`` (:func:`central_slices`), one grey
    scale for all three so their densities compare."""
    slices = central_slices(np.asarray(volume)[None])[0]
    fig = Figure(figsize=(9.0, 3.4))
    im = draw_slices(fig, slices, 0, 3, "gray", float(slices.min()), float(slices.max()))
    fig.colorbar(im, ax=fig.axes, shrink=0.8, label="density")
    if title:
        fig.suptitle(title, fontsize=9)
    return fig


def draw_slices(fig: Figure, slices: np.ndarray, skip: int, columns: int, cmap: str, lo: float, hi: float):
    """Draw the three central ``slices`` ``(3, D, D)`` on ``fig``'s subplots ``skip + 1 ..
    skip + 3`` of one row of ``columns``, on one colour scale ``lo .. hi``; return the last
    image (for a colour bar)."""
    for i in range(3):
        ax = fig.add_subplot(1, columns, skip + i + 1)
        im = ax.imshow(slices[i], cmap=cmap, origin="lower", vmin=lo, vmax=hi)
        ax.set_title(SLICE_NAMES[i], fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    return im


def central_slices_png(volume: np.ndarray, path: str | os.PathLike, title: str = "") -> None:
    """Save :func:`map_slices_figure` of a ``(D, D, D)`` map as a PNG at ``path`` (120 dpi),
    atomically (a temporary file renamed into place)."""
    from cryoalign.io.mrc import atomic_target
    with atomic_target(path) as tmp:
        map_slices_figure(volume, title).savefig(tmp, dpi=120, format="png", bbox_inches="tight")


def projections_figure(volume: np.ndarray, euler_deg: np.ndarray | None = None,
                       n_columns: int = 4, title: str = "") -> Figure:
    """Projections of a map (:func:`cryoalign.fourier.slicing.project`) at RELION ZYZ
    angles ``(N, 3)`` (rot, tilt, psi in degrees); default: along z, y and x and one
    oblique view."""
    from cryoalign.fourier.slicing import project
    from cryoalign.geometry.rotations import euler_to_matrix
    if euler_deg is None:
        euler_deg = np.array([[0.0, 0.0, 0.0], [90.0, 90.0, 0.0], [0.0, 90.0, 0.0],
                              [30.0, 45.0, 60.0]])
    euler_deg = np.atleast_2d(np.asarray(euler_deg, dtype=np.float64))
    images = project(np.asarray(volume, dtype=np.float32), euler_to_matrix(euler_deg))
    titles = [f"rot {e[0]:.0f} tilt {e[1]:.0f} psi {e[2]:.0f}" for e in euler_deg]
    return image_gallery(images, titles, n_columns=min(n_columns, len(images)), suptitle=title)


def power_spectrum_figure(maps: dict[str, np.ndarray], pixel_size_angstrom: float,
                          title: str = "") -> Figure:
    """``log10`` rotationally averaged power spectra
    (:func:`cryoalign.fourier.spectra.power_spectrum`) of each labelled map against
    spatial frequency (1/Å)."""
    from cryoalign.fourier.spectra import power_spectrum
    fig = Figure(figsize=(6.0, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    for label, volume in maps.items():
        p = power_spectrum(volume)
        freq = np.arange(len(p)) / (volume.shape[0] * pixel_size_angstrom)
        ax.semilogy(freq[1:], p[1:], lw=1.5, label=label)
    ax.set_xlabel("spatial frequency (1/Å)")
    ax.set_ylabel("rotationally averaged power")
    ax.legend(fontsize=8)
    ax.set_title(title or "power spectrum", fontsize=9)
    fig.tight_layout()
    return fig


def map_fsc_figure(map1: np.ndarray, map2: np.ndarray, pixel_size_angstrom: float,
                   label: str = "map 1 vs map 2", title: str = "") -> Figure:
    """The FSC of two maps (:func:`cryoalign.validate.fsc.fsc`) drawn by
    :func:`cryoalign.plotting.fsc.fsc_figure`."""
    from cryoalign.plotting.fsc import fsc_figure
    from cryoalign.validate.fsc import fsc
    return fsc_figure({label: fsc(map1, map2, pixel_size_angstrom)}, title=title)


def orientation_sphere_figure(rotations: np.ndarray, title: str = "") -> Figure:
    """Viewing directions (:func:`cryoalign.geometry.directions.viewing_directions`) of the
    poses ``(N, 3, 3)`` as points on the unit sphere, seen from two opposite sides, over a
    wire-frame sphere."""
    v = viewing_directions(rotations)
    fig = Figure(figsize=(8.0, 4.0))
    u, w = np.meshgrid(np.linspace(0, 2 * np.pi, 25), np.linspace(0, np.pi, 13))
    for i, azim in enumerate((-60.0, 120.0)):
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        ax.plot_wireframe(np.cos(u) * np.sin(w), np.sin(u) * np.sin(w), np.cos(w),
                          color="0.85", lw=0.5)
        ax.scatter(v[:, 0], v[:, 1], v[:, 2], s=4, c=v[:, 2], cmap="viridis", vmin=-1, vmax=1,
                   depthshade=False)
        ax.view_init(elev=20.0, azim=azim)
        ax.set_box_aspect((1, 1, 1))
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_zlabel("z")
        ax.set_xlim(-1, 1)
        ax.set_ylim(-1, 1)
        ax.set_zlim(-1, 1)
    fig.suptitle(title or f"viewing directions of {len(v)} particles", fontsize=9)
    return fig

"""Plot helpers, each returning a :class:`matplotlib.figure.Figure` (never shown; save it
with ``fig.savefig(path)`` or let a notebook display it). Importing this package imports
matplotlib's ``Figure`` only: no pyplot, no backend is chosen.

The functions live in its submodules and are re-exported here:

- maps (:mod:`cryoalign.plotting.maps`): ``map_slices_figure`` (central xy / xz / yz
  slices) and ``central_slices_png`` (the same, saved as a PNG), ``projections_figure``,
  ``power_spectrum_figure`` (rotationally averaged), ``map_fsc_figure`` (FSC between two
  maps), ``orientation_sphere_figure`` (viewing directions on a sphere);
- refinement (:mod:`cryoalign.plotting.refine`): ``angular_distribution_figure``
  (Mollweide histogram), ``progress_figure``, ``coverage_figure`` (central sections of
  Fourier weights, e.g. :func:`cryoalign.reconstruct.pose_coverage.fourier_coverage`);
- evaluation against the truth (:mod:`cryoalign.plotting.evaluation`):
  ``angular_error_figure``;
- parameter sweeps (:mod:`cryoalign.plotting.sweep`): ``sweep_figure``;
- FSC curves (:mod:`cryoalign.plotting.fsc`): ``fsc_figure``;
- galleries (:mod:`cryoalign.plotting.gallery`): ``image_gallery``, ``class_gallery`` (2D
  classes by size), ``subtomogram_gallery``, ``central_slices`` (the arrays).

The numerics they draw live below: :func:`cryoalign.fourier.spectra.power_spectrum`,
:func:`cryoalign.geometry.directions.viewing_directions` and
:func:`cryoalign.reconstruct.pose_coverage.fourier_coverage`.
"""

from __future__ import annotations

from cryoalign.plotting.evaluation import angular_error_figure
from cryoalign.plotting.fsc import fsc_figure
from cryoalign.plotting.gallery import central_slices, class_gallery, image_gallery, subtomogram_gallery
from cryoalign.plotting.maps import (
    central_slices_png,
    map_fsc_figure,
    map_slices_figure,
    orientation_sphere_figure,
    power_spectrum_figure,
    projections_figure,
)
from cryoalign.plotting.refine import angular_distribution_figure, coverage_figure, progress_figure
from cryoalign.plotting.sweep import sweep_figure

__all__ = ["angular_distribution_figure", "angular_error_figure", "central_slices", "class_gallery",
           "central_slices_png", "coverage_figure", "fsc_figure", "image_gallery",
           "map_fsc_figure", "map_slices_figure", "orientation_sphere_figure",
           "power_spectrum_figure", "progress_figure", "projections_figure",
           "subtomogram_gallery", "sweep_figure"]

"""Plot helpers, each returning a :class:`matplotlib.figure.Figure` (never shown; save it
with ``fig.savefig(path)`` or let a notebook display it).

The public face of :mod:`cryoalign.plotting`; the functions live in its submodules:

- maps (:mod:`cryoalign.plotting.maps`): ``map_slices_figure`` (central xy / xz / yz
  slices), ``projections_figure``, ``power_spectrum`` / ``power_spectrum_figure``
  (rotationally averaged), ``map_fsc_figure`` (FSC between two maps),
  ``orientation_sphere_figure`` (viewing directions on a sphere), ``fourier_coverage``
  (summed central-section weights of a set of poses) with ``coverage_figure`` (its
  central slices);
- refinement (:mod:`cryoalign.plotting.refine`): ``angular_distribution_figure``
  (Mollweide histogram), ``progress_figure``, ``coverage_figure``;
- FSC curves (:mod:`cryoalign.plotting.fsc`): ``fsc_figure``;
- galleries (:mod:`cryoalign.plotting.gallery`): ``image_gallery``,
  ``subtomogram_gallery``, ``central_slices`` (the arrays).
"""

from __future__ import annotations

from cryoalign.plotting.fsc import fsc_figure
from cryoalign.plotting.gallery import central_slices, image_gallery, subtomogram_gallery
from cryoalign.plotting.maps import (fourier_coverage, map_fsc_figure, map_slices_figure,
                                     orientation_sphere_figure, power_spectrum,
                                     power_spectrum_figure, projections_figure,
                                     viewing_directions)
from cryoalign.plotting.refine import (angular_distribution_figure, coverage_figure,
                                       progress_figure)

__all__ = ["angular_distribution_figure", "central_slices", "coverage_figure", "fourier_coverage",
           "fsc_figure", "image_gallery", "map_fsc_figure", "map_slices_figure",
           "orientation_sphere_figure", "power_spectrum", "power_spectrum_figure",
           "progress_figure", "projections_figure", "subtomogram_gallery", "viewing_directions"]

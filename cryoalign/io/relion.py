"""RELION particle tables (STAR 3.0 and 3.1+) <-> :class:`~cryoalign.types.ParticleSet`:
the one import for the rest of the package, re-exporting the modules that do each job.

- :mod:`cryoalign.io.relion_table`: one STAR block's validated columns, and the labels
  cryoalign reads and writes;
- :mod:`cryoalign.io.relion_read`: :func:`read_particles`, :func:`read_poses`;
- :mod:`cryoalign.io.relion_paths`: where the named images are (:func:`locate`) and how a
  STAR file written now names them (:func:`written_name`);
- :mod:`cryoalign.io.relion_write`: :func:`write_particles` (the optics table as read, the
  stale-column rule);
- :mod:`cryoalign.io.particle_images`: loading and checking the image files
  (:func:`load_particle_images`, :func:`check_particle_files`, :func:`load_fourier_weights`).
"""

from __future__ import annotations

from .particle_images import check_particle_files, load_fourier_weights, load_particle_images
from .relion_paths import (
    locate,
    names_root,
    resolve_image_path,
    split_image_name,
    written_name,
    written_names,
)
from .relion_read import read_particles, read_poses
from .relion_write import write_particles

__all__ = ["check_particle_files", "load_fourier_weights", "load_particle_images", "locate",
           "names_root", "resolve_image_path", "split_image_name", "written_name",
           "written_names", "read_particles", "read_poses", "write_particles"]

"""The shipped default density: CFTR (PDB 6MSM) at 64 px, 3 Å per pixel.

Built from ``synthetic/6msm.pdb`` by ``synthetic/make_phantom.py`` (electron scattering
factors, centroid at ``D//2``) and shipped inside the package so that ``cryoalign demo``
runs from an installed wheel.
"""

from __future__ import annotations

from importlib import resources

import mrcfile
import numpy as np

PHANTOM_FILE = "6msm_64px_3A.mrc"


def load_phantom() -> tuple[np.ndarray, float]:
    """The shipped phantom map ``(64, 64, 64)`` float32 and its pixel size in Å."""
    with resources.as_file(resources.files("cryoalign.data") / PHANTOM_FILE) as path:
        with mrcfile.open(path, permissive=False) as mrc:
            return np.array(mrc.data, dtype=np.float32), float(mrc.voxel_size.x)

"""The shipped densities: CFTR (PDB 6MSM) at 64 px, 3 Å per pixel (the default density), a
second conformation of it (NBD2, residues A:1202-1450, turned 25° about its hinge axis) and
NBD1 (A:389-645) alone, centred (a smaller protein: the demo mixture's junk).

Built from ``synthetic/6msm.pdb`` by ``synthetic/make_phantom.py`` (electron scattering
factors, centroid at ``D//2``; the second conformation in the first's frame) and shipped
inside the package so that ``cryoalign demo`` runs from an installed wheel.
"""

from __future__ import annotations

from importlib import resources

import mrcfile
import numpy as np

PHANTOM_FILE = "6msm_64px_3A.mrc"
SECOND_STATE_FILE = "6msm_nbd2_turned25_64px_3A.mrc"
JUNK_PROTEIN_FILE = "6msm_nbd1_64px_3A.mrc"


def load_phantom(name: str = PHANTOM_FILE) -> tuple[np.ndarray, float]:
    """A shipped map ``(64, 64, 64)`` float32 (default: the phantom; or
    :data:`SECOND_STATE_FILE`, :data:`JUNK_PROTEIN_FILE`) and its pixel size in Å."""
    with resources.as_file(resources.files("cryoalign.data") / name) as path:
        with mrcfile.open(path, permissive=False) as mrc:
            return np.array(mrc.data, dtype=np.float32), float(mrc.voxel_size.x)

"""Rebuild the shipped phantom ``cryoalign/data/6msm_64px_3A.mrc`` from ``6msm.pdb``.

Run from the repository root: ``python synthetic/make_phantom.py``.
6MSM: phosphorylated, ATP-bound human CFTR (~140 kDa, one chain), PDB archive data (CC0).
"""

from pathlib import Path

from cryoalign.density.atomic import density_from_model
from cryoalign.io.mrc import write_map

BOX_SIZE = 64
PIXEL_SIZE_ANGSTROM = 3.0

if __name__ == "__main__":
    here = Path(__file__).resolve().parent
    volume = density_from_model(here / "6msm.pdb", BOX_SIZE, PIXEL_SIZE_ANGSTROM, method="electron")
    out = here.parent / "cryoalign" / "data" / "6msm_64px_3A.mrc"
    write_map(out, volume, PIXEL_SIZE_ANGSTROM)
    print(f"wrote {out}: {volume.shape}, {PIXEL_SIZE_ANGSTROM} Å/px")

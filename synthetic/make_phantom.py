"""Rebuild the shipped maps in ``cryoalign/data/`` from ``6msm.pdb``.

Run from the repository root: ``python synthetic/make_phantom.py``.
6MSM: phosphorylated, ATP-bound human CFTR (~140 kDa, one chain), PDB archive data (CC0).

- ``6msm_64px_3A.mrc``: the phantom (the default density);
- ``6msm_nbd2_turned25_64px_3A.mrc``: a second conformation, NBD2 (A:1202-1450) turned 25°
  about its hinge axis (``cryoalign simulate map --turn-domain A:1202-1450 --turn-deg 25``);
- ``6msm_nbd1_64px_3A.mrc``: NBD1 (A:389-645) alone, centred: a smaller protein, the demo
  mixture's junk (``cryoalign simulate map --only-domain A:389-645``).
"""

from pathlib import Path

from cryoalign.density.conformations import DomainSelection, conformation_map
from cryoalign.io.mrc import write_map

BOX_SIZE = 64
PIXEL_SIZE_ANGSTROM = 3.0
MAPS = {"6msm_64px_3A.mrc": {},
        "6msm_nbd2_turned25_64px_3A.mrc": {"domain": DomainSelection.parse("A:1202-1450"), "angle_deg": 25.0},
        "6msm_nbd1_64px_3A.mrc": {"domain": DomainSelection.parse("A:389-645"), "alone": True}}

if __name__ == "__main__":
    here = Path(__file__).resolve().parent
    for name, options in MAPS.items():
        volume = conformation_map(here / "6msm.pdb", BOX_SIZE, PIXEL_SIZE_ANGSTROM, **options)
        out = here.parent / "cryoalign" / "data" / name
        write_map(out, volume, PIXEL_SIZE_ANGSTROM)
        print(f"wrote {out}: {volume.shape}, {PIXEL_SIZE_ANGSTROM} Å/px")

"""Two maps from disjoint halves must agree: the alignment (rotation, shift, hand) and the FSC."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from cryoalign.align.map_alignment import mirror_z, rotate_map
from cryoalign.validate.agreement import map_agreement
from cryoalign.validate.fsc import fsc


def test_a_turned_shifted_mirrored_copy_agrees_and_another_structure_does_not(phantom_48):
    """A copy of the phantom turned by 40°, shifted 1.5 px and mirrored (as an ab initio run
    from the other half may come out) is found mirrored and agrees to within 1.5 Nyquist once
    aligned (9 Å at 4 Å/px), its FSC that of the returned aligned map; a different structure
    of the same size does not reach 30 Å (53 Å)."""
    from conftest import blob_phantom
    pixel = 4.0
    axis = np.array([0.3, 0.8, 0.52]) / np.linalg.norm([0.3, 0.8, 0.52])
    turn = Rotation.from_rotvec(np.radians(40) * axis)
    copy = mirror_z(rotate_map(phantom_48, turn.as_matrix(), np.array([1.5, 0.0, -1.0])))
    same = map_agreement(phantom_48, copy, pixel)
    assert same.mirrored
    assert same.resolution_angstrom < 3 * pixel
    assert fsc(phantom_48, same.aligned, pixel).resolution_angstrom(0.5) == same.resolution_angstrom
    different = map_agreement(phantom_48, blob_phantom(48, seed=123), pixel)
    assert different.resolution_angstrom > 30.0

"""Do two maps made independently from disjoint halves of the particles agree?

Two ab initio runs each sit in a frame and hand of their own, so the second map is first
turned, shifted and, if that fits better, mirrored onto the first
(:func:`cryoalign.align.map_alignment.hand_test`); their FSC at 0.5 then says how far they
agree. A map the data support is found again from either half; a blob that fits noise
boxes better than noise (any blob of the right size does) is not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cryoalign.validate.fsc import fsc


@dataclass(frozen=True)
class MapAgreement:
    """The FSC 0.5 resolution (Å) of the two maps after the alignment, whether the second
    was mirrored, and the second map aligned onto the first ``(D, D, D)``."""

    resolution_angstrom: float
    mirrored: bool
    aligned: np.ndarray


def aligned_onto(volume: np.ndarray, reference: np.ndarray, pixel_size_angstrom: float
                 ) -> tuple[np.ndarray, bool]:
    """``volume`` rotated, shifted and, if that fits better, mirrored onto ``reference``
    (:func:`cryoalign.align.map_alignment.hand_test`), and whether it was mirrored."""
    from cryoalign.align.map_alignment import hand_test, mirror_z, rotate_map
    test = hand_test(volume, reference, pixel_size_angstrom)
    mirrored = bool(test.flipped.correlation > test.original.correlation)
    best = test.flipped if mirrored else test.original
    return rotate_map(mirror_z(volume) if mirrored else volume, best.rotation, best.shift_px), mirrored


def map_agreement(first: np.ndarray, second: np.ndarray, pixel_size_angstrom: float) -> MapAgreement:
    """How far ``second`` agrees with ``first`` (both ``(D, D, D)``) after turning, shifting
    and (if better) mirroring it onto ``first`` (:func:`aligned_onto`)."""
    aligned, mirrored = aligned_onto(second, first, pixel_size_angstrom)
    return MapAgreement(fsc(first, aligned, pixel_size_angstrom).resolution_angstrom(0.5), mirrored,
                        np.asarray(aligned, np.float32))

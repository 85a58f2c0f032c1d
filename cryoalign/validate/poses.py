"""Pose accuracy against the truth, after the best global rotation (and optionally a hand flip).

For a symmetric specimen each pose counts as its nearest symmetry mate.

A refined pose set is defined up to a rotation of the map frame (and, without a
reference, its handedness): :func:`cryoalign.geometry.rotations.align_rotation_sets`
finds it, then each particle's geodesic error, its out-of-plane part (angle between the
viewing directions, the third rows of ``A``) and the origin error (Å) are reported.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cryoalign.errors import InputError
from cryoalign.geometry.rotations import (
    align_rotation_sets,
    euler_to_matrix,
    geodesic_distance_deg,
)
from cryoalign.geometry.symmetry import align_symmetric_rotation_sets, point_group
from cryoalign.types import ParticleSet


@dataclass(frozen=True)
class PoseEvaluation:
    """Per-particle errors ``(N,)`` and the global alignment used."""

    angular_error_deg: np.ndarray
    out_of_plane_error_deg: np.ndarray
    shift_error_angstrom: np.ndarray
    global_rotation: np.ndarray
    flipped: bool

    def summary(self) -> dict:
        """Median, mean, 90th percentile and fractions within 2° / 5°, plus shift errors."""
        e = self.angular_error_deg
        return {"n_particles": int(len(e)), "median_angular_error_deg": float(np.median(e)),
                "mean_angular_error_deg": float(np.mean(e)),
                "p90_angular_error_deg": float(np.percentile(e, 90)),
                "fraction_within_2deg": float(np.mean(e <= 2)),
                "fraction_within_5deg": float(np.mean(e <= 5)),
                "median_out_of_plane_error_deg": float(np.median(self.out_of_plane_error_deg)),
                "median_shift_error_angstrom": float(np.median(self.shift_error_angstrom)),
                "p90_shift_error_angstrom": float(np.percentile(self.shift_error_angstrom, 90)),
                "global_rotation_deg": float(geodesic_distance_deg(self.global_rotation, np.eye(3))),
                "handedness_flipped": bool(self.flipped)}


def evaluate_poses(estimated: ParticleSet, truth: ParticleSet, allow_flip: bool = False,
                   symmetry: str = "C1", free_rotation: bool = True) -> PoseEvaluation:
    """Errors of ``estimated`` poses and origins against ``truth`` (same particles, same order).

    ``symmetry``: the specimen's point group; each pose's error is that of its nearest
    symmetry mate (:func:`~cryoalign.geometry.symmetry.align_symmetric_rotation_sets`), and
    ``free_rotation=False`` (a run refined with that symmetry) restricts the global rotation
    to those that commute with the group."""
    if len(estimated) != len(truth):
        raise InputError(f"{len(estimated)} estimated poses but {len(truth)} true ones: "
                         "expected the same particles in the same order")
    est, true = euler_to_matrix(estimated.euler_deg), euler_to_matrix(truth.euler_deg)
    group = point_group(symmetry)
    if group.is_trivial:
        g, flipped, aligned = align_rotation_sets(est, true, allow_flip=allow_flip)
    else:
        g, flipped, aligned = align_symmetric_rotation_sets(est, true, group, free_rotation, allow_flip)
    views = np.clip(np.einsum("ni,ni->n", aligned[:, 2, :], true[:, 2, :]), -1.0, 1.0)
    ndim = min(estimated.origins_angstrom.shape[1], truth.origins_angstrom.shape[1])
    shift = np.linalg.norm(estimated.origins_angstrom[:, :ndim] - truth.origins_angstrom[:, :ndim], axis=1)
    return PoseEvaluation(geodesic_distance_deg(aligned, true), np.degrees(np.arccos(views)),
                          shift, g, flipped)

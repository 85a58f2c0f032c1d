"""Pose accuracy against the truth, after the best global rotation (and optionally a hand flip).

For a symmetric specimen each pose counts as its nearest symmetry mate.

A refined pose set is defined up to a rotation of the map frame (and, without a
reference, its handedness): :func:`cryoalign.geometry.rotations.align_rotation_sets`
finds it, then each particle's geodesic error, its out-of-plane part (angle between the
viewing directions, the third rows of ``A``) and the origin error (Å) are reported.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cryoalign.errors import InputError
from cryoalign.geometry.rotations import (
    HANDEDNESS_FLIP,
    align_rotation_sets,
    euler_to_matrix,
    geodesic_distance_deg,
)
from cryoalign.geometry.symmetry import align_symmetric_rotation_sets, nearest_mates, point_group
from cryoalign.types import ParticleSet


@dataclass(frozen=True)
class PoseEvaluation:
    """Per-particle errors ``(N,)`` and the global alignment used: the rotation, the hand
    and the map's offset (Å, :func:`map_offset`) taken out of the origin errors."""

    angular_error_deg: np.ndarray
    out_of_plane_error_deg: np.ndarray
    shift_error_angstrom: np.ndarray
    global_rotation: np.ndarray
    flipped: bool
    map_offset_angstrom: np.ndarray = field(default_factory=lambda: np.zeros(3))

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
                "map_offset_angstrom": float(np.linalg.norm(self.map_offset_angstrom)),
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
    errors = geodesic_distance_deg(aligned, true)
    ndim = min(estimated.origins_angstrom.shape[1], truth.origins_angstrom.shape[1])
    difference = estimated.origins_angstrom[:, :ndim] - truth.origins_angstrom[:, :ndim]
    offset = map_offset(difference, est, errors <= SHIFT_INLIER_DEG)
    shift = np.linalg.norm(difference - np.einsum("nij,j->ni", est[:, :ndim], offset), axis=1)
    return PoseEvaluation(errors, np.degrees(np.arccos(views)), shift, g, flipped, offset)


#: The map's offset is fitted on the particles whose orientation is within this of the truth.
SHIFT_INLIER_DEG = 10.0


def map_offset(origin_differences: np.ndarray, rotations: np.ndarray, inliers: np.ndarray) -> np.ndarray:
    """The 3D offset ``t`` (Å, in the map's frame) of a refined map from the true one that
    best explains the origin differences ``(N, ndim)`` (estimated minus true) as ``A_i t``
    seen in each particle (the first ``ndim`` rows of its rotation ``A_i`` ``(N, 3, 3)``),
    by least squares on the ``inliers`` ``(N,)``: a map made without a reference sits at an
    arbitrary place in its box, which moves every origin (zeros: fewer than 3 inliers)."""
    ndim = origin_differences.shape[1]
    if inliers.sum() < 3:
        return np.zeros(3)
    a = rotations[inliers][:, :ndim].reshape(-1, 3)
    return np.linalg.lstsq(a, origin_differences[inliers].reshape(-1), rcond=None)[0]


@dataclass(frozen=True)
class HalfFrames:
    """The frame of each half set's poses against the truth, and how far apart they are.

    ``rotations`` ``(2, 3, 3)``: for half ``h``, the global rotation ``G_h`` that best maps
    its estimated poses onto the true ones (``estimated_i @ G_h ≈ truth_i``, fitted on the
    particles within :data:`FRAME_INLIER_DEG` of the first fit); its angle is how far the
    half's map has turned from the truth's frame (for a run started from a reference made
    from the truth: from the reference's frame). ``between_deg``: the angle of
    ``G_1 G_2^T``, how far the two half maps are turned from each other. ``precision_deg``:
    the bootstrap standard deviation of ``between_deg`` (200 resamples of each half's
    inliers): differences below it are not measured."""

    rotations: np.ndarray
    to_truth_deg: tuple[float, float]
    between_deg: float
    precision_deg: float
    inliers: tuple[int, int]

    def summary(self) -> dict:
        return {"frame_half1_to_truth_deg": self.to_truth_deg[0],
                "frame_half2_to_truth_deg": self.to_truth_deg[1],
                "frame_between_halves_deg": self.between_deg,
                "frame_precision_deg": self.precision_deg}


#: Particles farther than this (deg) from the truth after the first fit of a half's frame
#: are left out of its final fit: a few far-off poses would pull the least-squares frame.
FRAME_INLIER_DEG = 10.0


def _frame(est: np.ndarray, true: np.ndarray, group, free_rotation: bool) -> np.ndarray:
    if group.is_trivial:
        return align_rotation_sets(est, true)[0]
    return align_symmetric_rotation_sets(est, true, group, free_rotation)[0]


def half_frames(estimated: ParticleSet, truth: ParticleSet, subsets: np.ndarray | None = None,
                symmetry: str = "C1", free_rotation: bool = True, seed: int = 0,
                flipped: bool = False) -> HalfFrames:
    """The frames of the two half sets (:class:`HalfFrames`); ``subsets`` ``(N,)`` 1/2
    (default: ``estimated.random_subset``). ``symmetry`` / ``free_rotation`` as in
    :func:`evaluate_poses` (a run refined with a point group can only turn about the
    rotations that commute with it); a turn by a group element is no turn (angles are to
    the nearest one). ``flipped``: the run's hand is the mirror of the truth's (as
    :func:`evaluate_poses` found it): the poses are mirrored (``J A J``) first."""
    subsets = estimated.random_subset if subsets is None else subsets
    if subsets is None or np.shape(subsets) != (len(estimated),):
        raise InputError("half_frames: expected the half-set labels (rlnRandomSubset) of every particle")
    subsets = np.asarray(subsets)
    est, true = euler_to_matrix(estimated.euler_deg), euler_to_matrix(truth.euler_deg)
    if flipped:
        est = HANDEDNESS_FLIP @ est @ HANDEDNESS_FLIP
    group = point_group(symmetry)
    rng = np.random.default_rng(seed)
    frames, counts, members = [], [], []
    for h in (1, 2):
        e, t = est[subsets == h], true[subsets == h]
        g = _frame(e, t, group, free_rotation)
        aligned = e @ g if group.is_trivial else nearest_mates(e, t @ g.T, group) @ g
        keep = geodesic_distance_deg(aligned, t) <= FRAME_INLIER_DEG
        if keep.sum() >= 3:
            e, t = e[keep], t[keep]
            g = _frame(e, t, group, free_rotation)
        frames.append(g)
        counts.append(len(e))
        members.append((e if group.is_trivial else nearest_mates(e, t @ g.T, group), t))
    ops = group.operators

    def turn_deg(g: np.ndarray) -> float:        # a frame turned by a group element is the same frame
        return float(np.min(geodesic_distance_deg(g[None], ops)))

    between = turn_deg(frames[0] @ frames[1].T)
    boot = []
    for _ in range(200):            # each half's inliers resampled; mates fixed at the fit's
        fits = [align_rotation_sets(m[pick], t[pick])[0]
             for m, t in members for pick in [rng.integers(0, len(m), len(m))]]
        boot.append(turn_deg(fits[0] @ fits[1].T))
    to_truth = tuple(turn_deg(g) for g in frames)
    return HalfFrames(np.stack(frames), (to_truth[0], to_truth[1]), between, float(np.std(boot)),
                      (counts[0], counts[1]))

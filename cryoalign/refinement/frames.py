"""Each half held in the starting reference's frame.

The likelihood does not change when a map and all its poses turn together, so nothing in
the data holds a half set to the frame of the reference it started from: a half whose
first global search came back near random recovers in a frame of its own, and a model
docked in the user's reference no longer fits. :func:`frame_correction` measures how far
a set of poses has turned from a reference map: the one rotation ``C`` for which the
particles, seen at their poses ``A_i C^T``, score best against it, summed over (a sample
of) them, found on shrinking balls about the identity, with its uncertainty.
:func:`turned_back` applies it. The refinement turns each half onto the mean of the two
half references and then both onto the starting reference
(:func:`cryoalign.refinement.iteration.held_in_frame`). Registering a half *map* onto the
reference instead was 1.6-2.6° off on 150 subtomograms of a 27-kDa protein
(docs/refine.md).
"""

from __future__ import annotations

import numpy as np

from cryoalign.align.scoring import frequency_set, particle_terms
from cryoalign.align.search import candidate_scores, log_likelihood
from cryoalign.fourier.slicing import PaddedTransform
from cryoalign.geometry.rotations import geodesic_distance_deg, rotvec_to_matrix
from cryoalign.geometry.so3_grids import local_grid
from cryoalign.geometry.symmetry import point_group
from cryoalign.refinement.particle_data import ParticleData

#: A half is turned back only when its turn exceeds this many times the turn's own
#: uncertainty (per-axis sigma): a turn within the measurement's scatter is no evidence.
FRAME_SIGNIFICANCE = 3.0

#: The step (deg) of the finite differences that measure the turn's posterior curvature.
FRAME_CURVATURE_STEP_DEG = 0.25

#: How far (deg) a half may have turned from the starting reference and still be found.
FRAME_SEARCH_DEG = 15.0

#: How far (deg) the two halves may have turned apart and still be found.
HALVES_SEARCH_DEG = 5.0

#: The search stops when its step is below this (deg).
FRAME_PRECISION_DEG = 0.05

#: Particles of a half that measure its frame at most (evenly spaced through the half).
FRAME_PARTICLES = 600


def frame_can_turn(symmetry: str) -> bool:
    """Whether a map symmetrised under ``symmetry`` can turn at all: C1 freely, C n about its
    axis; the other point groups' symmetrisation holds every axis."""
    return point_group(symmetry).name.startswith("C")


def frame_turns(center: np.ndarray, half_width_deg: float, step_deg: float, symmetry: str) -> np.ndarray:
    """Candidate frame rotations ``(K, 3, 3)`` within ``half_width_deg`` of ``center`` on a
    ``step_deg`` lattice, the ones a symmetrised map can take: any for C1
    (:func:`~cryoalign.geometry.so3_grids.local_grid`), those about z for C n, only
    ``center`` for the other point groups (their symmetrisation holds every axis)."""
    if point_group(symmetry).is_trivial:
        return local_grid(center, half_width_deg, step_deg)
    if not frame_can_turn(symmetry):
        return np.asarray(center, np.float64)[None]
    n = int(np.floor(half_width_deg / step_deg + 1e-9))
    angles = np.radians(np.arange(-n, n + 1) * step_deg)
    return np.einsum("ij,kjl->kil", center, rotvec_to_matrix(np.outer(angles, [0.0, 0.0, 1.0])))


def frame_correction(data: ParticleData, indices: np.ndarray, rotations: np.ndarray, origins_px: np.ndarray,
                     reference: PaddedTransform, radius_shells: float, inv_sigma2: np.ndarray,
                     symmetry: str = "C1", likelihood_scale: float = 1.0,
                     search_deg: float = FRAME_SEARCH_DEG) -> tuple[np.ndarray, float]:
    """The rotation ``C`` ``(3, 3)`` that turns a half's poses back onto the starting
    reference's frame (see the module), and its uncertainty (deg, per axis): the particles
    ``indices`` (at most :data:`FRAME_PARTICLES` of them are used) at poses ``rotations``
    ``(n, 3, 3)`` and origins ``origins_px`` ``(n, ndim)`` score best against ``reference``
    (a prepared transform of the starting map) at ``A_i C^T``, over the coefficients within
    ``radius_shells``, whitened by ``inv_sigma2``, within ``search_deg``. The uncertainty is
    the Laplace width of the turn's log-posterior ``sum_i beta s_i^2 / 2`` (``beta``:
    ``likelihood_scale``): the root-mean-square over the free axes of ``1 / sqrt(curvature)``,
    from central differences of :data:`FRAME_CURVATURE_STEP_DEG` about ``C`` (``inf`` where
    it is not a maximum)."""
    pick = np.unique(np.linspace(0, len(indices) - 1, min(len(indices), FRAME_PARTICLES)).astype(int))
    box = data.particles.box_size
    freqs = frequency_set(box, radius_shells, data.ndim)
    chunk = data.prepare(np.asarray(indices)[pick], freqs.reach)
    terms = particle_terms(chunk.spectra, chunk.weights, inv_sigma2, freqs, chunk.norm_weights,
                           getattr(chunk, "noise_group", None))
    poses, origins = np.asarray(rotations)[pick], np.asarray(origins_px)[pick]

    def scores_at(candidates: np.ndarray) -> np.ndarray:                    # (n, K)
        return candidate_scores(terms, reference, freqs, np.einsum("nij,kjl->nkil", poses, candidates),
                                origins, np.zeros((1, data.ndim)))[:, 0, :]

    turn, half = np.eye(3), float(search_deg)
    while True:            # a ball of 33 turns (5 about the axis of C n), halved about the best
        step = half / 2
        candidates = frame_turns(turn, half, step, symmetry)               # T = C^T: A_i @ T
        log_post = log_likelihood(scores_at(candidates), likelihood_scale).sum(axis=0)
        turn = candidates[int(np.argmax(log_post))]
        if step <= FRAME_PRECISION_DEG or len(candidates) == 1:
            break
        half = half / 2
    if len(candidates) == 1:
        return turn.T, float("inf")
    axes = np.eye(3) if point_group(symmetry).is_trivial else np.eye(3)[2:]
    h = np.radians(FRAME_CURVATURE_STEP_DEG)
    steps = rotvec_to_matrix(np.concatenate([h * axes, -h * axes]))           # (2a, 3, 3)
    probes = np.concatenate([turn[None], np.einsum("ij,kjl->kil", turn, steps)])
    log_post = log_likelihood(scores_at(probes), likelihood_scale).sum(axis=0)
    a = len(axes)
    curvature = (2 * log_post[0] - log_post[1:1 + a] - log_post[1 + a:]) / FRAME_CURVATURE_STEP_DEG ** 2
    if np.any(curvature <= 0):
        return turn.T, float("inf")
    return turn.T, float(np.sqrt(np.mean(1.0 / curvature)))


def turned_back(rotations: np.ndarray, correction: np.ndarray) -> np.ndarray:
    """Poses ``A`` ``(..., 3, 3)`` of a map that ``correction`` turns onto the reference, as
    poses of the reference's frame: ``A @ C^T`` (the map ``V(x) = ref(C x)`` seen at ``A`` is
    the reference seen at ``A C^T``)."""
    return np.asarray(rotations) @ np.asarray(correction).T


def correction_angle_deg(correction: np.ndarray) -> float:
    """The angle (deg) of a frame correction."""
    return float(geodesic_distance_deg(correction, np.eye(3)))

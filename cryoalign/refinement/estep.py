"""The E-step of one half set: coarse-to-fine pose search for every particle, chunk by chunk.

What is searched comes from the iteration's :class:`~cryoalign.refinement.plan.SearchPlan`:
:func:`prepare_search` makes what every chunk shares (the global grid's projections, the
turned local lattices), :func:`search_chunk` searches one chunk (a pure function, so
chunks can run anywhere), :func:`merge_chunks` joins them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from cryoalign.align.coverage import sample_coverage
from cryoalign.align.modes import near_log_mass, other_mode_probability
from cryoalign.align.oversampling import (
    OversampledLattice,
    oversampled_lattice,
    oversampled_posterior_mean,
)
from cryoalign.align.pose_uncertainty import whole_posterior_sigma
from cryoalign.align.scoring import (
    FrequencySet,
    ParticleTerms,
    frequency_set,
    particle_terms,
    reference_block,
    shift_phases,
)
from cryoalign.align.search import (
    PoseEstimate,
    global_search,
    local_search,
    log_likelihood,
    log_posterior,
    project_set,
    shift_grid,
)
from cryoalign.fourier.slicing import PaddedTransform
from cryoalign.geometry.rotations import euler_to_matrix, rotvec_to_matrix
from cryoalign.geometry.so3_grids import healpix_grid, local_grid
from cryoalign.geometry.symmetry import asymmetric_unit, point_group
from cryoalign.refinement.plan import SearchPlan
from cryoalign.types import WeightedPoses


@dataclass
class HalfResult:
    """Poses found for the particles of one half (arrays over those particles), and how
    many (particle x orientation x origin) scores and GEMM FLOPs the search took."""

    rotations: np.ndarray
    origins_px: np.ndarray
    scores: np.ndarray
    scores_evaluated: float = 0.0
    gemm_flop: float = 0.0
    candidates: WeightedPoses | None = None
    sigmas: np.ndarray | None = None


def posterior_weights(scores: np.ndarray, likelihood_scale: float = 1.0) -> np.ndarray:
    """Normalised weights ``exp(beta s^2/2)`` of candidate scores ``(B, M)``
    (:func:`~cryoalign.align.search.log_likelihood`)."""
    ll = log_likelihood(scores, likelihood_scale)
    w = np.exp(ll - ll.max(axis=1, keepdims=True))
    return w / w.sum(axis=1, keepdims=True)


def score_cost(n_particles: int, n_origins: int, n_orientations: int, n_coefficients: int
               ) -> tuple[float, float]:
    """(scores, GEMM FLOPs) of scoring: ``2 (N S)(2P) M`` for the cross terms plus
    ``2 N P M`` for the norms."""
    scores = float(n_particles) * n_origins * n_orientations
    return scores, 2.0 * scores * 2 * n_coefficients + 2.0 * n_particles * n_coefficients * n_orientations


def perturbation(rng: np.random.Generator, max_angle_deg: float) -> np.ndarray:
    """A random rotation about a uniform axis by an angle uniform in ``[0, max_angle_deg]``."""
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    return rotvec_to_matrix(axis * np.radians(rng.uniform(0.0, max_angle_deg)))


@dataclass(frozen=True)
class PreparedChunk:
    """Particles of a chunk ready for scoring: rfft spectra ``(B, *grid)``, the weights
    that multiply the data (CTF, wedge or 3D CTF; ``None``: none) and, if different, the
    weights of the reference-norm term (``None``: the squared data weights)."""

    spectra: np.ndarray
    weights: np.ndarray | None
    norm_weights: np.ndarray | None = None


@dataclass(frozen=True)
class SearchSetup:
    """What every chunk of one half's E-step shares: the reference, the plan, the scoring
    frequencies, the global grid with its reference projections (``None``: local only)
    and the randomly turned local lattices (drawn once per pass, :func:`prepare_search`):
    ``offsets`` for the passes that keep the best poses and, when the plan ends with
    posterior-mean poses, the last pass's ``posterior`` lattice
    (:mod:`cryoalign.align.oversampling`). ``origin_inv_var``: ``1 / sigma^2`` (px^-2) of the
    Gaussian prior on each particle's origin around the one it came with (0: none).
    ``polish``: the posterior-mean pass returns the modes of its Laplace fits
    (:func:`~cryoalign.align.oversampling.polished_poses`) in place of the lattice means.
    For :func:`spread_chunk`, ``grid_likelihood_scale`` is ``beta`` at the grid's
    frequencies, ``mode_near_deg`` how far from the pose the grid still counts as its mode
    and ``mode_ball`` the finer rotations that sample the pose's own mode there
    (:func:`~cryoalign.align.modes.near_ball`; None: the grid's points).

    A chunk's poses are a pure function of this setup and the chunk's data: the random
    draws are made once, before any chunk, so the poses do not depend on which worker
    searches which chunk or on the number of workers (:mod:`cryoalign.refinement.backend`)."""

    ndim: int
    transform: PaddedTransform
    plan: SearchPlan
    freqs: FrequencySet
    grid: tuple | None
    offsets: tuple
    inv_sigma2: np.ndarray
    marginal_poses: int = 1
    coverage: PaddedTransform | None = None
    kernel: str = "numpy"
    likelihood_scale: float = 1.0
    posterior: OversampledLattice | None = None
    origin_inv_var: float = 0.0
    polish: bool = False
    grid_likelihood_scale: float = 1.0
    mode_near_deg: float = 0.0
    mode_ball: tuple[np.ndarray, float] | None = None


@dataclass(frozen=True)
class ChunkStart:
    """Where a chunk's search starts: its particles' current rotations ``(B, 3, 3)`` (any,
    before a global pass), origins ``(B, ndim)`` px (the centres of every origin search) and
    scores ``(B,)``, and the origins they came with ``(B, ndim)`` px (the centres of the
    origin prior)."""

    rotations: np.ndarray
    origins_px: np.ndarray
    scores: np.ndarray
    input_origins_px: np.ndarray


@dataclass
class ChunkResult:
    """Poses of one chunk (:func:`search_chunk`): best rotations, origins and scores,
    the weighted candidates (``marginal_poses > 1``) and the search's cost."""

    rotations: np.ndarray
    origins_px: np.ndarray
    scores: np.ndarray
    candidates: WeightedPoses | None
    scores_evaluated: float
    gemm_flop: float
    sigmas: np.ndarray | None = None


def global_grid(ndim: int, box_size: int, transform: PaddedTransform, order: int, radius_shells: float,
                max_shift_px: float, shift_step_px: float, symmetry: str = "C1",
                coverage: PaddedTransform | None = None) -> tuple:
    """The global pass's grid: (the scoring frequencies within ``radius_shells``, the
    rotations ``(M, 3, 3)`` of HEALPix ``order`` in the asymmetric unit of ``symmetry``,
    their reference projections as a block (each weighted by where ``coverage`` measured
    it, for subtomograms), the origin offsets within ``max_shift_px`` at ``shift_step_px``),
    as :func:`~cryoalign.align.search.global_search` takes them."""
    freqs = frequency_set(box_size, radius_shells, ndim)
    rotations = asymmetric_unit(euler_to_matrix(healpix_grid(order)[0]), point_group(symmetry))
    seen = None if coverage is None else sample_coverage(coverage, rotations, freqs.points)
    return (freqs, rotations, reference_block(project_set(transform, rotations, freqs), seen),
            shift_grid(max_shift_px, shift_step_px, ndim))


def prepare_search(ndim: int, box_size: int, transform: PaddedTransform, plan: SearchPlan,
                   inv_sigma2: np.ndarray, rng: np.random.Generator, marginal_poses: int = 1,
                   coverage: PaddedTransform | None = None, local_only_ok: bool = True,
                   kernel: str = "numpy") -> SearchSetup:
    """The shared part of one half's E-step (see :class:`SearchSetup`): the global grid's
    reference projections and one random lattice perturbation per local pass from ``rng``
    (the only random draws of the E-step). Its ``likelihood_scale`` is 1; the loop sets the
    measured one (:mod:`cryoalign.refinement.calibration`)."""
    freqs = frequency_set(box_size, plan.radius_shells, ndim)
    grid = None
    if plan.global_order is not None:
        grid = global_grid(ndim, box_size, transform, plan.global_order, plan.global_radius_shells,
                           plan.global_max_shift_px, plan.global_shift_step_px, plan.symmetry, coverage)
    elif not local_only_ok:
        raise ValueError("a local-only search needs previous poses")
    turns = [perturbation(rng, 0.5 * p.step_deg) for p in plan.local_passes]
    offsets = tuple((turn @ local_grid(np.eye(3), p.half_width_deg, p.step_deg),
                     shift_grid(p.shift_radius_px, p.shift_step_px, ndim))
                    for turn, p in zip(turns, plan.local_passes))
    posterior = None
    if plan.posterior_mean and plan.local_passes:
        last = plan.local_passes[-1]
        posterior = oversampled_lattice(turns[-1], last.step_deg, last.half_width_deg, last.shift_step_px,
                                        last.shift_radius_px, ndim)
        offsets = offsets[:-1]
    return SearchSetup(ndim, transform, plan, freqs, grid, offsets, inv_sigma2, marginal_poses,
                       coverage, kernel, posterior=posterior)


def search_chunk(setup: SearchSetup, data: PreparedChunk, start: ChunkStart) -> ChunkResult:
    """Search the poses of one prepared chunk against ``setup`` (a pure function) from
    ``start``: every origin search (the global one included) is centred on the particle's
    current origin, as RELION's ``--offset_range``; a local-only search also starts from its
    current rotation."""
    ndim, plan, freqs, grid, offsets = setup.ndim, setup.plan, setup.freqs, setup.grid, setup.offsets
    transform, coverage, marginal_poses = setup.transform, setup.coverage, setup.marginal_poses
    n = len(data.spectra)
    candidates = None
    if marginal_poses > 1:
        candidates = WeightedPoses(np.empty((n, marginal_poses, 3, 3)),
                                   np.empty((n, marginal_poses, ndim)), np.empty((n, marginal_poses)))
    origin_prior = _origin_prior(setup, start)

    def terms_at(f: FrequencySet) -> ParticleTerms:
        return _terms(setup, data, f)

    terms = terms_at(freqs)
    if grid is not None:
        gfreqs, grid_rot, grid_proj, origins = grid
        centred = terms_at(gfreqs).recentred(shift_phases(gfreqs, start.origins_px))
        cand = global_search(centred, grid_rot, grid_proj, origins, gfreqs, plan.top_k, kernel=setup.kernel)
        k = plan.top_k
        rep = terms.repeat(k)
        rot_off, shift_off = offsets[0] if offsets else (np.eye(3)[None], np.zeros((1, ndim)))
        found_origins = start.origins_px[:, None, :] + cand.origins_px
        rep_prior = None if origin_prior is None else (np.repeat(origin_prior[0], k, axis=0), origin_prior[1])
        est = local_search(rep, transform, freqs, cand.rotations.reshape(-1, 3, 3),
                           found_origins.reshape(-1, ndim), rot_off, shift_off,
                           coverage=coverage, kernel=setup.kernel, likelihood_scale=setup.likelihood_scale,
                           origin_prior=rep_prior)
        rank = (est.scores if rep_prior is None else
                log_posterior(est.scores[:, None, None], est.rotations[:, None], None, setup.likelihood_scale,
                              est.origins_px[:, None, :], rep_prior)[:, 0, 0])
        pick = np.argmax(rank.reshape(-1, k), axis=1)
        flat = np.arange(n) * k + pick
        rot, org, score = est.rotations[flat], est.origins_px[flat], est.scores[flat]
        remaining = offsets[1:]
    else:
        rot, org, score = start.rotations, start.origins_px, start.scores
        remaining = offsets
    prior = None if grid is not None else _rotation_prior(plan, rot)
    posterior = setup.posterior
    for i, (rot_off, shift_off) in enumerate(remaining):
        keep = marginal_poses if i == len(remaining) - 1 and posterior is None else 1
        est = local_search(terms, transform, freqs, rot, org, rot_off, shift_off, keep, coverage,
                           prior=prior, likelihood_scale=setup.likelihood_scale, kernel=setup.kernel,
                           origin_prior=origin_prior)
        if keep > 1:
            assert candidates is not None            # keep > 1 only with marginal_poses > 1
            candidates.rotations[:] = est.rotations
            candidates.origins_px[:] = est.origins_px
            candidates.weights[:] = posterior_weights(est.scores, setup.likelihood_scale)
            est = PoseEstimate(est.rotations[:, 0], est.origins_px[:, 0], est.scores[:, 0])
        rot, org, score = est.rotations, est.origins_px, est.scores
    p = len(freqs.flat_index)
    costs = [score_cost(n, len(sh), len(ro), p) for ro, sh in remaining]
    if posterior is not None:
        mean = oversampled_posterior_mean(terms, transform, freqs, rot, org, posterior, coverage=coverage,
                                          prior=prior, likelihood_scale=setup.likelihood_scale,
                                          kernel=setup.kernel, origin_prior=origin_prior,
                                          polish=setup.polish)
        rot, org, score = mean.estimate.rotations, mean.estimate.origins_px, mean.estimate.scores
        costs += [score_cost(b, s, k, p) for b, s, k in mean.blocks]
    if candidates is not None and (not remaining or posterior is not None):   # one pose per particle
        candidates.rotations[:] = rot[:, None]
        candidates.origins_px[:] = org[:, None]
        candidates.weights[:] = np.eye(marginal_poses)[0]
    if grid is not None:
        first = offsets[0] if offsets else (np.eye(3)[None], np.zeros((1, ndim)))
        costs.append(score_cost(n * plan.top_k, len(first[1]), len(first[0]), p))
        costs.append(score_cost(n, len(grid[3]), len(grid[1]), len(grid[0].flat_index)))
    return ChunkResult(rot, org, score, candidates, sum(c[0] for c in costs),
                       sum(c[1] for c in costs))


#: A posterior wider than the final lattice can tell is measured again on the lattice
#: scaled by each of these in turn (steps and radii: 3.76°, then 7.5° and 15° radii by default).
SPREAD_SCALES = (1, 2, 4)


def spread_chunk(setup: SearchSetup, data: PreparedChunk, start: ChunkStart) -> ChunkResult:
    """The posterior of each particle of a chunk on ``setup``'s posterior-mean lattice
    (:mod:`cryoalign.align.oversampling`), centred on its pose in ``start``, against
    ``setup``'s reference: the other half's, which the particle did not go into (its own
    half's posterior is made too narrow by the particle's own contribution). Where the
    posterior is wider than the lattice can tell (its ``measured`` flag), it is measured
    again on the lattice scaled by the next of :data:`SPREAD_SCALES`. The result's
    ``sigmas`` ``(B, 4)`` are: the whole posterior's angular sigma (degrees,
    :func:`~cryoalign.align.pose_uncertainty.whole_posterior_sigma`), the Laplace fit's
    origin sigma (px), the probability of another mode on ``setup.grid``
    (:func:`~cryoalign.align.modes.other_mode_probability`; NaN without a grid) and the
    Laplace fit's angular sigma of the local mode (degrees,
    :mod:`cryoalign.align.pose_uncertainty`); its poses are that posterior's mean."""
    if setup.posterior is None or not setup.plan.local_passes:
        raise ValueError("a pose spread needs the final iteration's posterior-mean lattice")
    p = len(setup.freqs.flat_index)
    terms = _terms(setup, data, setup.freqs)
    last = setup.plan.local_passes[-1]
    turn = setup.posterior.rotations[0]
    n = len(start.rotations)
    sigmas = np.full((n, 4), np.nan)
    out = ChunkResult(start.rotations.copy(), start.origins_px.copy(), start.scores.copy(), None, 0.0, 0.0,
                      sigmas)
    todo = np.arange(n)
    for scale in SPREAD_SCALES:
        lattice = (setup.posterior if scale == 1 else
                   oversampled_lattice(turn, scale * last.step_deg, scale * last.half_width_deg,
                                       scale * last.shift_step_px, scale * last.shift_radius_px, setup.ndim))
        part = replace(start, rotations=start.rotations[todo], origins_px=start.origins_px[todo],
                       input_origins_px=start.input_origins_px[todo])
        mean = oversampled_posterior_mean(terms.take(todo), setup.transform, setup.freqs,
                                          part.rotations, part.origins_px, lattice, coverage=setup.coverage,
                                          prior=_rotation_prior(setup.plan, part.rotations),
                                          likelihood_scale=setup.likelihood_scale, kernel=setup.kernel,
                                          origin_prior=_origin_prior(setup, part))
        out.rotations[todo], out.origins_px[todo] = mean.estimate.rotations, mean.estimate.origins_px
        out.scores[todo] = mean.estimate.scores
        sigmas[todo, 3], sigmas[todo, 1] = mean.sigmas[:, 0], mean.sigmas[:, 1]
        for b, s, k in mean.blocks:
            cost = score_cost(b, s, k, p)
            out.scores_evaluated += cost[0]
            out.gemm_flop += cost[1]
        todo = todo[~mean.measured]
        if not len(todo):
            break
    sigmas[:, 0] = sigmas[:, 3]
    if setup.grid is not None:
        sigmas[:, 2], far_deg = _other_mode(setup, data, start)
        sigmas[:, 0] = whole_posterior_sigma(sigmas[:, 3], sigmas[:, 2], far_deg)
    return out


def _other_mode(setup: SearchSetup, data: PreparedChunk, start: ChunkStart) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~cryoalign.align.modes.other_mode_probability` of a chunk's poses on
    ``setup.grid``, with the origin search centred on each particle's origin, and the mass
    near each pose from ``setup.mode_ball`` (:func:`~cryoalign.align.modes.near_log_mass`)."""
    assert setup.grid is not None
    gfreqs, grid_rotations, grid_projections, origins = setup.grid
    terms = _terms(setup, data, gfreqs)
    near = (None if setup.mode_ball is None else
            near_log_mass(terms, setup.transform, gfreqs, start.rotations, start.origins_px, origins,
                          setup.mode_ball, setup.grid_likelihood_scale, setup.coverage, setup.kernel))
    centred = terms.recentred(shift_phases(gfreqs, start.origins_px))
    return other_mode_probability(centred, grid_rotations, grid_projections, origins, gfreqs, start.rotations,
                                  setup.grid_likelihood_scale, setup.mode_near_deg,
                                  point_group(setup.plan.symmetry).operators, near_log_mass=near)


def _terms(setup: SearchSetup, data: PreparedChunk, freqs: FrequencySet) -> ParticleTerms:
    return particle_terms(data.spectra, data.weights, setup.inv_sigma2, freqs, data.norm_weights,
                          getattr(data, "noise_group", None))      # each particle's noise model


def _origin_prior(setup: SearchSetup, start: ChunkStart) -> tuple[np.ndarray, float] | None:
    return ((np.asarray(start.input_origins_px, np.float64), setup.origin_inv_var)
            if setup.origin_inv_var > 0 else None)


def _rotation_prior(plan: SearchPlan, rotations: np.ndarray) -> tuple[np.ndarray, float] | None:
    """A local-only search's prior around the previous iteration's pose (none: width 0)."""
    if plan.prior_width_deg <= 0:
        return None
    return (np.array(rotations), 1.0 / np.radians(plan.prior_width_deg) ** 2)


def chunk_slices(n: int, chunk_size: int) -> list[slice]:
    """The E-step's chunks of ``n`` particles (fixed by ``chunk_size`` alone)."""
    return [slice(start, start + chunk_size) for start in range(0, n, chunk_size)]


def merge_chunks(results: list[ChunkResult], ndim: int, marginal_poses: int = 1) -> HalfResult:
    """One half's :class:`HalfResult` from its chunks' results, in chunk order."""
    n = sum(len(r.scores) for r in results)
    out = HalfResult(np.empty((n, 3, 3)), np.empty((n, ndim)), np.empty(n))
    joined = None
    if marginal_poses > 1:
        joined = out.candidates = WeightedPoses(np.empty((n, marginal_poses, 3, 3)),
                                                np.empty((n, marginal_poses, ndim)),
                                                np.empty((n, marginal_poses)))
    start = 0
    for r in results:
        sl = slice(start, start + len(r.scores))
        out.rotations[sl], out.origins_px[sl], out.scores[sl] = r.rotations, r.origins_px, r.scores
        if joined is not None and r.candidates is not None:
            joined.rotations[sl] = r.candidates.rotations
            joined.origins_px[sl] = r.candidates.origins_px
            joined.weights[sl] = r.candidates.weights
        if r.sigmas is not None:
            if out.sigmas is None:
                out.sigmas = np.full((n, r.sigmas.shape[1]), np.nan)
            out.sigmas[sl] = r.sigmas
        out.scores_evaluated += r.scores_evaluated
        out.gemm_flop += r.gemm_flop
        start = sl.stop
    return out

"""One gold-standard projection-matching iteration, in its named steps.

:func:`iterate` runs, for iteration ``state.iteration + 1``:

1. :func:`e_step`: the pose search of each half against its own reference
   (:mod:`cryoalign.refinement.estep`, planned by :mod:`cryoalign.refinement.plan`);
2. :func:`m_step`: Fourier insertion of each half with its new poses (and CTFs) out to
   the plan's insertion radius, the raw half maps and their masked FSC, whose 0.143
   crossing is the new resolution;
3. :func:`next_references`: the halves, Wiener-filtered by their FSC and masked, become
   the next references, and their coverage is updated;
4. the noise per shell is re-estimated at the new poses and references
   (:func:`~cryoalign.refinement.noise_model.residual_noise`; not after the final iteration);

and records the iteration (:class:`~cryoalign.refinement.state.IterationRecord`). The
halves are split once (``rlnRandomSubset`` if present, else seeded) and never see each
other's particles; only the FSC between them (and the noise spectrum) is shared. The
final iteration (``final=True``, as RELION auto-refine's last one) still aligns each half
against its own reference, with posterior-mean poses; its half-map FSC is the run's
gold-standard resolution. When to search globally and when to stop:
:mod:`cryoalign.refinement.schedule`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from cryoalign.align.coverage import (
    coverage_from_centered_volume,
    coverage_from_weights,
    coverage_transform,
)
from cryoalign.align.modes import near_ball
from cryoalign.errors import InputError
from cryoalign.fourier.filters import lowpass, particle_sphere
from cryoalign.fourier.slicing import PaddedTransform, prepare_transform
from cryoalign.geometry.rotations import euler_to_matrix, geodesic_distance_deg, matrix_to_euler
from cryoalign.geometry.symmetry import nearest_mates, point_group
from cryoalign.reconstruct.backproject import Accumulator, combine, reconstruct_map, symmetrised
from cryoalign.reconstruct.halves import join_radius_shells, joined_at_low_resolution
from cryoalign.reconstruct.masks import dynamic_mask
from cryoalign.reconstruct.pipeline import ReconstructConfig, half_subsets
from cryoalign.refinement.backend import Backend, SerialBackend, estep_task, groups, mstep_task, spread_task
from cryoalign.refinement.calibration import likelihood_scale
from cryoalign.refinement.config import RefineConfig
from cryoalign.refinement.estep import ChunkStart, chunk_slices, global_grid, merge_chunks, prepare_search
from cryoalign.refinement.frames import (
    FRAME_SEARCH_DEG,
    FRAME_SIGNIFICANCE,
    HALVES_SEARCH_DEG,
    correction_angle_deg,
    frame_can_turn,
    frame_correction,
    turned_back,
)
from cryoalign.refinement.noise_model import (
    group_mean_power_whitening,
    insertion_weights,
    residual_noise,
    spread_sample,
)
from cryoalign.refinement.origins import input_origins_px, offset_sigma_px
from cryoalign.refinement.particle_data import ParticleData
from cryoalign.refinement.plan import SearchPlan, healpix_order, other_mode_near_deg, plan_iteration
from cryoalign.refinement.state import IterationMaps, IterationRecord, RefineState
from cryoalign.types import FSCCurve, ParticleSet, WeightedPoses
from cryoalign.validate.fsc import fsc, ssnr_from_half_fsc

ProgressFactory = Callable[[str, int], Callable[[int], None]]


def particle_mask(box_size: int, pixel: float, config: RefineConfig) -> np.ndarray:
    """The soft spherical mask of ``config.diameter_angstrom`` (3-px cosine edge)."""
    return particle_sphere(box_size, pixel, config.diameter_angstrom)


def initial_state(data: ParticleData, reference: np.ndarray, config: RefineConfig,
                  reference_weight: np.ndarray | None = None) -> RefineState:
    """Iteration 0: the low-passed, masked reference for both halves, the half split, the
    noise model of ``data`` (:mod:`cryoalign.refinement.noise_model`).

    ``reference_weight`` (full ``(D, D, D)`` box, zero frequency at ``D//2``) says where the
    starting reference is measured (e.g. the missing wedge of an earlier average); with a
    wedge-aware model it restricts the first iteration's scores to that region."""
    particles = data.particles
    d, pixel = particles.box_size, particles.pixel_size_angstrom
    if reference.shape != (d, d, d):
        raise InputError(f"reference box {reference.shape}: expected the particles' {(d, d, d)}")
    sphere = particle_mask(d, pixel, config)
    start = lowpass(reference, config.start_lowpass_angstrom, pixel) * sphere
    n = len(particles)
    check_start_poses(particles, config)
    # the STAR's origins are the first centres of every origin search (RELION's way)
    origins = input_origins_px(particles, data.ndim)
    rotations = (euler_to_matrix(particles.euler_deg) if config.global_iterations == 0  # local refinement
                 else np.tile(np.eye(3), (n, 1, 1)))
    frame = (np.asarray(reference * sphere, np.float32) if config.keep_reference_frame
             else np.zeros(0, np.float32))
    return RefineState(iteration=0, rotations=rotations, origins_px=origins, scores=np.zeros(n),
                       subsets=half_subsets(particles, config.seed),
                       references=np.stack([start, start]).astype(np.float32),
                       resolution_angstrom=config.start_lowpass_angstrom,
                       inv_sigma2=group_mean_power_whitening(data, config.chunk_size),
                       reference_coverage=_start_coverage(data, reference_weight, config.pad),
                       offset_sigma_px=config.max_shift_px if config.offset_prior else 0.0,
                       frame_reference=frame)


def check_start_poses(particles: ParticleSet, config: RefineConfig) -> None:
    """Refuse ``global_iterations=0`` (a local refinement of the particles' own poses) for
    particles that carry no poses (:class:`~cryoalign.errors.InputError`)."""
    if config.global_iterations == 0 and not np.any(particles.euler_deg):
        raise InputError("global_iterations=0 refines the particles' own poses locally, but "
                         "their rlnAngleRot/Tilt/Psi are missing (all zero); use >= 1")


def _start_coverage(data: ParticleData, reference_weight: np.ndarray | None, pad: int) -> np.ndarray:
    if reference_weight is None or not data.uses_coverage:
        return np.zeros(0, bool)
    if reference_weight.shape != (data.particles.box_size,) * 3:
        raise InputError(f"reference weight box {reference_weight.shape}: expected the "
                         f"particles' {(data.particles.box_size,) * 3}")
    return np.stack([coverage_from_centered_volume(reference_weight, pad)] * 2)


def _coverage(state: RefineState, half: int, pad: int) -> PaddedTransform | None:
    """Where half ``half``'s reference is measured (``None``: everywhere)."""
    cov = state.reference_coverage
    if not cov.size:
        return None
    return coverage_transform(cov[half - 1], pad)


def with_poses(particles: ParticleSet, state: RefineState) -> ParticleSet:
    """The particle set carrying the state's poses, origins (2D or 3D) and half assignment."""
    return particles.replace(euler_deg=matrix_to_euler(state.rotations),
                             origins_angstrom=state.origins_px * particles.pixel_size_angstrom,
                             random_subset=state.subsets)


@dataclass(frozen=True)
class EStepResult:
    """Every particle's new pose (arrays over all particles), each half's weighted
    candidates for the M-step (``None``: the best pose only), each half's likelihood scale,
    and the search's cost (scores evaluated, GEMM FLOPs)."""

    rotations: np.ndarray
    origins_px: np.ndarray
    scores: np.ndarray
    candidates: dict[int, WeightedPoses | None]
    likelihood_scales: tuple[float, float]
    scores_evaluated: float
    gemm_flop: float
    sigmas: np.ndarray | None = None


def e_step(state: RefineState, data: ParticleData, shared_data, config: RefineConfig,
           plan: SearchPlan, backend: Backend, has_previous: bool,
           progress: ProgressFactory | None = None) -> EStepResult:
    """Search each half against its own reference, where that reference is measured
    (:func:`class_e_step` with one class)."""
    return class_e_step((state,), data, shared_data, config, plan, backend, has_previous, progress)[0]


def class_e_step(states: tuple[RefineState, ...], data: ParticleData, shared_data, config: RefineConfig,
                 plan: SearchPlan, backend: Backend, has_previous: bool,
                 progress: ProgressFactory | None = None) -> list[EStepResult]:
    """Search each half against its own reference in every class: ``states`` holds one
    :class:`RefineState` per class (its references and every particle's pose in that class;
    the half split and the noise model of the first, which all share). Each chunk's images
    are prepared once and scored against every class (:func:`estep_task`).

    Both halves' chunks are queued on ``backend`` before any is gathered. The random draws
    (lattice turns, the likelihood-scale sample) are seeded by ``(seed, iteration, half)``
    (and the class, from the second on), so the poses do not depend on the backend or its
    number of workers. ``shared_data`` is ``data`` as ``backend.share`` returned it."""
    first = states[0]
    it = first.iteration + 1
    d = data.particles.box_size
    serial = isinstance(backend, SerialBackend)
    poses = [(s.rotations.copy(), s.origins_px.copy(), s.scores.copy()) for s in states]
    evaluated = [0.0] * len(states)
    flop = [0.0] * len(states)
    candidates: list[dict[int, WeightedPoses | None]] = [{} for _ in states]
    start_origins = input_origins_px(data.particles, data.ndim)
    scales: list[list[float]] = [[] for _ in states]
    pending = []
    for h in (1, 2):
        idx = np.nonzero(first.subsets == h)[0]
        setups = []
        for k, s in enumerate(states):
            seed = [config.seed, it, h] + ([k] if k else [])
            transform = prepare_transform(s.references[h - 1], config.pad, plan.radius_shells / d)
            setup = prepare_search(data.ndim, d, transform, plan, first.inv_sigma2,
                                   np.random.default_rng(seed), config.marginal_poses,
                                   _coverage(s, h, config.pad), local_only_ok=has_previous,
                                   kernel=config.kernel)
            sample = spread_sample(idx, data.noise_sample)      # over all rows, not the first
            scales[k].append(likelihood_scale(data, setup.transform, setup.freqs, first.inv_sigma2,
                                              poses[k][0][sample], sample,
                                              np.random.default_rng(seed + [1]), setup.coverage))
            setups.append(replace(setup, likelihood_scale=scales[k][-1], polish=config.polish,
                                  origin_inv_var=(1.0 / s.offset_sigma_px ** 2 if s.offset_sigma_px > 0
                                                  else 0.0)))
        items, sizes = chunk_items(idx, poses, start_origins, config.chunk_size)
        bar = progress(f"iteration {it} E-step half {h}", len(idx)) if progress and serial else None
        shared_setups = backend.share(tuple(setups))
        pending.append((idx, shared_setups, sizes,
                        backend.map(estep_task, items, shared_data, shared_setups,
                                    progress=bar, sizes=sizes), tuple(setups)))
    bar = (progress(f"iteration {it} E-step ({backend.describe()})", len(first.rotations))
           if progress and not serial else None)
    spread = plan.posterior_mean and config.pose_sigmas
    for h, (idx, shared_setups, sizes, handles, _) in zip((1, 2), pending):
        chunks = backend.results(handles, bar, sizes)
        if not serial:
            backend.forget(shared_setups)
        for k, (rotations, origins, scores) in enumerate(poses):
            found = merge_chunks([c[k] for c in chunks], data.ndim, config.marginal_poses)
            rotations[idx], origins[idx], scores[idx] = found.rotations, found.origins_px, found.scores
            evaluated[k] += found.scores_evaluated
            flop[k] += found.gemm_flop
            candidates[k][h] = found.candidates
    sigmas: list[np.ndarray | None] = [None for _ in states]
    if spread:
        for k, spent in enumerate(cross_half_sigmas(poses, start_origins, pending, data, shared_data,
                                                    first.inv_sigma2, config, backend, progress, it)):
            sigmas[k], cost = spent
            evaluated[k] += cost[0]
            flop[k] += cost[1]
    return [EStepResult(r, o, sc, candidates[k], (scales[k][0], scales[k][1]), evaluated[k], flop[k],
                        sigmas[k])
            for k, (r, o, sc) in enumerate(poses)]


def chunk_items(idx: np.ndarray, poses: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                start_origins: np.ndarray, chunk_size: int) -> tuple[list, list[int]]:
    """The E-step's work items for the particles ``idx`` of one half, one per chunk: (its
    indices, one :class:`~cryoalign.refinement.estep.ChunkStart` per class from ``poses``),
    and the chunks' sizes."""
    slices = chunk_slices(len(idx), chunk_size)
    items = [(idx[sl], tuple(ChunkStart(r[idx[sl]], o[idx[sl]], sc[idx[sl]], start_origins[idx[sl]])
                             for r, o, sc in poses))
             for sl in slices]
    return items, [len(idx[sl]) for sl in slices]


def cross_half_sigmas(poses: list[tuple[np.ndarray, np.ndarray, np.ndarray]], start_origins: np.ndarray,
                      pending: list, data: ParticleData, shared_data, inv_sigma2: np.ndarray,
                      config: RefineConfig, backend: Backend, progress: ProgressFactory | None, it: int
                      ) -> list[tuple[np.ndarray, tuple[float, float]]]:
    """Each particle's pose uncertainty ``(N, 4)`` in every class, from its posterior around
    its new pose against the *other* half's reference: its whole posterior's angular sigma
    (degrees), its origin sigma (px), the probability that its orientation lies in another
    mode of that posterior on the global grid, and its mode's own angular sigma (degrees)
    (:func:`~cryoalign.refinement.estep.spread_chunk`); and their
    cost (scores, GEMM FLOPs). ``pending``: each half's ``(indices, shared setups, chunk
    sizes, handles, setups)``. Against the particle's own half the posterior is narrower than
    its errors (its own image is in that reference); against the other half the Laplace
    sigma is calibrated (``docs/uncertainty.md``)."""
    n = len(poses[0][0])
    d = data.particles.box_size
    out = [(np.full((n, 4), np.nan), [0.0, 0.0]) for _ in poses]
    serial = isinstance(backend, SerialBackend)
    order = healpix_order(config.global_step_deg)
    near_deg = other_mode_near_deg(config.global_step_deg)
    ball = near_ball(order, near_deg)                    # the same for every half and class
    handles = []
    for h, (idx, _, sizes, _, _) in zip((1, 2), pending):
        setups = []
        for k, setup in enumerate(pending[2 - h][4]):         # the other half's, per class
            grid = global_grid(data.ndim, d, setup.transform, order, setup.plan.global_radius_shells,
                               config.max_shift_px, config.shift_step_px, config.symmetry, setup.coverage)
            sample = spread_sample(idx, data.noise_sample)
            scale = likelihood_scale(data, setup.transform, grid[0], inv_sigma2, poses[k][0][sample], sample,
                                     np.random.default_rng([config.seed, it, h, k, 2]), setup.coverage)
            setups.append(replace(setup, grid=grid, grid_likelihood_scale=scale, mode_near_deg=near_deg,
                                  mode_ball=ball))
        items, _ = chunk_items(idx, poses, start_origins, config.chunk_size)
        bar = (progress(f"iteration {it} pose sigmas half {h}", len(idx)) if progress and serial else None)
        shared = backend.share(tuple(setups))
        handles.append((idx, sizes, shared, backend.map(spread_task, items, shared_data, shared, progress=bar,
                                                        sizes=sizes)))
    for idx, sizes, shared, hs in handles:
        chunks = backend.results(hs, None, sizes)
        if not serial:
            backend.forget(shared)
        for k, (sig, cost) in enumerate(out):
            found = merge_chunks([c[k] for c in chunks], poses[k][1].shape[1])
            assert found.sigmas is not None
            sig[idx] = found.sigmas
            cost[0] += found.scores_evaluated
            cost[1] += found.gemm_flop
    return [(sig, (cost[0], cost[1])) for sig, cost in out]


@dataclass(frozen=True)
class MStepResult:
    """Each half's accumulator (joined with the other's below the join resolution: what the
    next references are made from), its raw (unfiltered, unmasked, independent) map, their
    FSC inside the particle's sphere ``mask`` (0 past ``max_frequency``), and the highest
    frequency inserted (cycles per pixel)."""

    halves: tuple[Accumulator, Accumulator]
    raw: tuple[np.ndarray, np.ndarray]
    half_fsc: FSCCurve
    mask: np.ndarray
    max_frequency: float = 0.5


def m_step(data: ParticleData, shared_data, subsets: np.ndarray, found: EStepResult,
           config: RefineConfig, backend: Backend, max_frequency: float = 0.5,
           particle_weights: np.ndarray | None = None, include: np.ndarray | None = None) -> MStepResult:
    """Insert each half's particles at their new (weighted) poses out to ``max_frequency``
    (cycles per pixel), in groups that ``backend`` sums in a fixed tree; reconstruct both
    halves and their masked FSC, which is 0 past the shells inserted whole (the mask's
    spread of the inner shells is no measurement there). The FSC is that of the independent
    halves; the accumulators returned are joined below ``config.low_resolution_join_angstrom``
    (:mod:`cryoalign.reconstruct.halves`). ``particle_weights`` ``(N,)`` scale each particle's
    insertion (its noise group's :func:`~cryoalign.refinement.noise_model.insertion_weights`);
    ``include`` ``(N,)`` bool: the particles inserted (default all; a class's members)."""
    d, pixel = data.particles.box_size, data.particles.pixel_size_angstrom
    rconf = ReconstructConfig(apply_ctf=config.apply_ctf, pad=config.pad, threads=config.threads,
                              chunk_size=config.chunk_size, max_frequency=max_frequency,
                              kernel=config.kernel)
    group = backend.mstep_group_size(config.chunk_size)
    partial = []
    for h in (1, 2):
        idx = np.nonzero(subsets == h)[0]
        poses = found.candidates[h] or WeightedPoses(found.rotations[idx, None],
                                                     found.origins_px[idx, None],
                                                     np.ones((len(idx), 1)))
        if include is not None:
            keep = np.asarray(include, bool)[idx]
            idx, poses = idx[keep], WeightedPoses(poses.rotations[keep], poses.origins_px[keep],
                                                  poses.weights[keep])
        weights = poses.weights if particle_weights is None else poses.weights * particle_weights[idx, None]
        items = [(idx[sl], WeightedPoses(poses.rotations[sl], poses.origins_px[sl], weights[sl]))
                 for sl in groups(idx, group)]
        partial.append(backend.map(mstep_task, items, shared_data, rconf))
    operators = point_group(config.symmetry).operators
    halves = [symmetrised(backend.sum_accumulators(handles), operators) for handles in partial]
    mask = particle_mask(d, pixel, config)
    raw = [reconstruct_map(a, r_max=max_frequency) for a in halves]
    half_fsc = fsc(raw[0], raw[1], pixel, mask)
    measured = np.arange(len(half_fsc.values)) <= np.floor(max_frequency * d)
    half_fsc = replace(half_fsc, values=np.where(measured, half_fsc.values, 0.0))
    joined = joined_at_low_resolution(halves[0], halves[1],
                                      join_radius_shells(d, pixel, config.low_resolution_join_angstrom))
    return MStepResult(joined, (raw[0], raw[1]), half_fsc, mask, max_frequency)


@dataclass(frozen=True)
class NextReferences:
    """The next iteration's half references ``(2, D, D, D)``, the maps this iteration
    delivers, and where each reference is measured."""

    references: np.ndarray
    maps: IterationMaps
    coverage: np.ndarray


def next_references(data: ParticleData, built: MStepResult, config: RefineConfig,
                    solvent_mask: np.ndarray | None = None) -> NextReferences:
    """Each half Wiener-filtered by the half-map FSC and masked by the sphere, then (with
    ``config.dynamic_mask`` or a ``solvent_mask``) by its own envelope or the user's mask;
    the combined map; each half's coverage."""
    pixel = data.particles.pixel_size_angstrom
    halves, raw, mask = built.halves, built.raw, built.mask
    r_max = built.max_frequency
    half_ssnr = ssnr_from_half_fsc(built.half_fsc.values, full_map=False)
    filtered = np.stack([reconstruct_map(a, half_ssnr, r_max=r_max) * mask
                         for a in halves]).astype(np.float32)
    both = combine(*halves)
    full = reconstruct_map(both, ssnr_from_half_fsc(built.half_fsc.values), r_max=r_max) * mask
    both_weight = both.summed_weight()
    del both
    refs, solvent = filtered, None
    if solvent_mask is not None or config.dynamic_mask:
        # each half masked by its own map's envelope (the halves stay apart), or by the user's
        masks = np.stack([(dynamic_mask(r, pixel) if solvent_mask is None else solvent_mask) * mask
                          for r in filtered])
        solvent = masks.max(axis=0)
        # a masked reference holds the noise of the mask's volume only: its Wiener filter
        # takes the SNR from the FSC inside the mask (shared by both halves, as the FSC is)
        inside = fsc(raw[0], raw[1], pixel, solvent).values
        refs = np.stack([reconstruct_map(a, ssnr_from_half_fsc(inside, full_map=False), r_max=r_max) * m
                         for a, m in zip(halves, masks)]).astype(np.float32)
    coverage = (np.stack([coverage_from_weights(a.summed_weight()) for a in halves])
                if data.uses_coverage else np.zeros(0, bool))
    maps = IterationMaps(full, filtered[0], filtered[1], built.half_fsc, both_weight, solvent,
                         np.stack(raw).astype(np.float32))
    return NextReferences(refs, maps, coverage)


def held_in_frame(found: EStepResult, state: RefineState, data: ParticleData, config: RefineConfig,
                  radius_shells: float) -> tuple[EStepResult, tuple[float, float, float]]:
    """The E-step's poses turned into one frame, the starting reference's
    (:func:`~cryoalign.refinement.frames.frame_correction`), in two steps, each turn made
    only when it exceeds :data:`~cryoalign.refinement.frames.FRAME_SIGNIFICANCE` times its
    own uncertainty:

    1. each half onto the mean of the two half references it was just searched against
       (within :data:`~cryoalign.refinement.frames.HALVES_SEARCH_DEG`), at the E-step's
       radius ``radius_shells`` but at most twice the start's resolution (3 numbers per half
       shared between the halves, where RELION's low-resolution join shares every
       coefficient below 40 Å);
    2. both halves together onto the starting reference at the start's resolution.

    Returns the poses and the turns made (deg): half 1 and half 2 in step 1, both in step 2."""
    d = data.particles.box_size
    rotations = found.rotations.copy()
    candidates = dict(found.candidates)
    turns = []

    def turn(idx: np.ndarray, halves: tuple[int, ...], reference: np.ndarray, radius: float,
             search_deg: float) -> float:
        transform = prepare_transform(reference, config.pad, min(0.5, (radius + 2) / d))
        scale = float(np.mean([found.likelihood_scales[h - 1] for h in halves]))
        correction, sigma = frame_correction(data, idx, rotations[idx], found.origins_px[idx], transform,
                                             radius, state.inv_sigma2, config.symmetry, scale, search_deg)
        angle = correction_angle_deg(correction)
        if angle <= FRAME_SIGNIFICANCE * sigma:          # within its own scatter: no evidence
            return 0.0
        rotations[idx] = turned_back(rotations[idx], correction)
        for h in halves:
            weighted = candidates[h]
            if weighted is not None:
                candidates[h] = WeightedPoses(turned_back(weighted.rotations, correction),
                                              weighted.origins_px, weighted.weights)
        return angle

    start_radius = d * data.particles.pixel_size_angstrom / config.start_lowpass_angstrom
    joint, radius = state.references.mean(axis=0), min(radius_shells, 2 * start_radius)
    for h in (1, 2):
        turns.append(turn(np.nonzero(state.subsets == h)[0], (h,), joint, radius, HALVES_SEARCH_DEG))
    turns.append(turn(np.arange(len(rotations)), (1, 2), state.frame_reference, start_radius,
                      FRAME_SEARCH_DEG))
    return replace(found, rotations=rotations, candidates=candidates), (turns[0], turns[1], turns[2])


def iteration_record(state: RefineState, found: EStepResult, plan: SearchPlan, config: RefineConfig,
                     resolution: float, global_now: bool, has_previous: bool, final: bool,
                     estep_seconds: float, mstep_seconds: float) -> IterationRecord:
    """The history entry of iteration ``state.iteration + 1`` (``state``: the one before)."""
    change = (geodesic_distance_deg(found.rotations, nearest_mates(state.rotations, found.rotations,
                                                                   point_group(config.symmetry)))
              if has_previous else np.full(len(found.rotations), np.nan))
    far = 2.0 * 60.0 / 2 ** healpix_order(config.global_step_deg)   # two global steps (deg)
    shift_change = np.linalg.norm(found.origins_px - state.origins_px, axis=1)
    return IterationRecord(
        iteration=state.iteration + 1, resolution_angstrom=resolution, final_iteration=final,
        search=plan.describe() + ("; final iteration" if final else ""),
        global_search=global_now, radius_shells=plan.radius_shells,
        far_move_fraction=float(np.mean(change > far)) if has_previous else None,
        median_angular_change_deg=float(np.nanmedian(change)) if has_previous else None,
        p90_angular_change_deg=float(np.nanpercentile(change, 90)) if has_previous else None,
        median_shift_change_px=float(np.median(shift_change)) if has_previous else None,
        mean_score=float(np.mean(found.scores)), likelihood_scale=found.likelihood_scales,
        estep_seconds=estep_seconds, mstep_seconds=mstep_seconds,
        scores_evaluated=found.scores_evaluated, estep_flop=found.gemm_flop)


def iterate(state: RefineState, data: ParticleData, config: RefineConfig, global_now: bool,
            progress: ProgressFactory | None = None, backend: Backend | None = None,
            solvent_mask: np.ndarray | None = None,
            final: bool = False) -> tuple[RefineState, IterationMaps]:
    """Run iteration ``state.iteration + 1`` on ``data``; return the new state and its maps.

    ``global_now``: start with the exhaustive search
    (:func:`~cryoalign.refinement.schedule.global_search_next`). ``backend``
    (:mod:`cryoalign.refinement.backend`; ``None``: in process) runs the E-step chunks and
    the M-step insertions. ``solvent_mask`` ``(D, D, D)`` in [0, 1] masks both next
    references in place of ``config.dynamic_mask``. ``final`` makes it the run's final
    iteration: each half is still searched against its own reference and reconstructed
    from its own particles, and the last local pass returns posterior-mean poses."""
    particles = data.particles
    d, pixel = particles.box_size, particles.pixel_size_angstrom
    plan = plan_iteration(config, global_now, state.resolution_angstrom, d, pixel, posterior_mean=final)
    t0 = time.perf_counter()
    backend = SerialBackend() if backend is None else backend
    has_previous = state.iteration + 1 > 1 or config.global_iterations == 0
    shared_data = backend.share(data)
    found = e_step(state, data, shared_data, config, plan, backend, has_previous, progress)
    corrections: tuple[float, ...] = ()
    if (config.keep_reference_frame and state.frame_reference.size and not final
            and frame_can_turn(config.symmetry)):
        found, corrections = held_in_frame(found, state, data, config, plan.radius_shells)
    t1 = time.perf_counter()
    built = m_step(data, shared_data, state.subsets, found, config, backend, plan.insertion_frequency(d),
                   insertion_weights(particles, state.inv_sigma2))
    resolution = built.half_fsc.resolution_angstrom(0.143)
    nxt = next_references(data, built, config, solvent_mask)
    r_max = built.max_frequency
    del built                       # the accumulators: the noise estimate needs room at Nyquist
    # the noise at the new poses and references (no iteration follows the final one)
    inv_sigma2 = (residual_noise(data, state.subsets, nxt.references, found.rotations, found.origins_px,
                                 config, r_max)
                  if config.noise_from_residuals and not final else state.inv_sigma2)
    t2 = time.perf_counter()
    record = replace(iteration_record(state, found, plan, config, resolution, global_now, has_previous,
                                      final, t1 - t0, t2 - t1),
                     frame_correction_deg=corrections, offset_sigma_px=state.offset_sigma_px)
    sigma = (offset_sigma_px(found.origins_px, input_origins_px(particles, data.ndim), config.shift_step_px)
             if config.offset_prior else 0.0)
    new = RefineState(iteration=state.iteration + 1, rotations=found.rotations,
                      origins_px=found.origins_px, scores=found.scores, subsets=state.subsets,
                      references=nxt.references, resolution_angstrom=resolution,
                      inv_sigma2=inv_sigma2, reference_coverage=nxt.coverage,
                      history=state.history + (record,), offset_sigma_px=sigma,
                      frame_reference=state.frame_reference,
                      pose_sigmas=(np.zeros((0, 4)) if found.sigmas is None else found.sigmas))
    return new, nxt.maps

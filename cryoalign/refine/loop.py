"""Gold-standard projection-matching refinement: the iteration state and one iteration.

Each iteration: E-step (pose search of each half against its own reference,
:mod:`cryoalign.refine.estep`), M-step (Fourier insertion of each half with its new poses
and CTFs), control (masked half-map FSC at 0.143 sets the next resolution and so the next
search radius; the halves, Wiener-filtered by their FSC and masked, are the next
references). The halves are split once (``rlnRandomSubset`` if present, else seeded) and
never see each other's particles; only the FSC between them (and the noise spectrum) is
shared. When the stop rule (:func:`converged`) is met, one final iteration
(``config.final_iteration``, as RELION auto-refine's last one) still aligns each half
against its own reference, with posterior-mean poses; its halves are as independent as
every other iteration's, so its half-map FSC is the run's gold-standard resolution.
:func:`finished` says when the run is over.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from cryoalign.align.coverage import (
    coverage_from_centered_volume,
    coverage_from_weights,
    coverage_transform,
)
from cryoalign.errors import InputError
from cryoalign.fourier.filters import lowpass, soft_sphere_mask
from cryoalign.fourier.slicing import PaddedTransform, prepare_transform
from cryoalign.geometry.rotations import (
    euler_to_matrix,
    geodesic_distance_deg,
    matrix_to_euler,
)
from cryoalign.reconstruct.backproject import combine, reconstruct_map
from cryoalign.reconstruct.masks import dynamic_mask
from cryoalign.reconstruct.pipeline import (
    ReconstructConfig,
    WeightedPoses,
    half_subsets,
)
from cryoalign.refine.backend import SerialBackend, estep_task, groups, mstep_task
from cryoalign.refine.calibration import likelihood_scale
from cryoalign.refine.config import RefineConfig
from cryoalign.refine.estep import (
    chunk_slices,
    healpix_order,
    merge_chunks,
    plan_iteration,
    prepare_search,
)
from cryoalign.refine.models import mean_power_whitening, residual_whitening
from cryoalign.types import ParticleSet
from cryoalign.validate.fsc import FSCCurve, fsc, ssnr_from_half_fsc

ProgressFactory = Callable[[str, int], Callable[[int], None]]


@dataclass
class RefineState:
    """Everything needed to continue a run after ``iteration`` finished iterations."""

    iteration: int
    rotations: np.ndarray          # (N, 3, 3) poses A (map -> particle)
    origins_px: np.ndarray         # (N, 2) RELION origins in pixels
    scores: np.ndarray             # (N,)
    subsets: np.ndarray            # (N,) 1 or 2
    references: np.ndarray         # (2, D, D, D) the next iteration's half references
    resolution_angstrom: float     # half-map FSC 0.143 (the initial low-pass before iter 1)
    inv_sigma2: np.ndarray         # (D//2 + 1,) whitening per shell for the next iteration
    reference_coverage: np.ndarray  # (2, Dp, Dp, Dp//2+1) bool where each half reference is
    #                                 measured (constrained correlation); size 0: everywhere
    history: list = field(default_factory=list)


@dataclass(frozen=True)
class IterationMaps:
    """Maps and FSC of a finished iteration, and the Fourier coverage of the combined map
    (summed insertion weights on the padded half grid, ``[z, y, x >= 0]``)."""

    full: np.ndarray
    half1: np.ndarray
    half2: np.ndarray
    half_fsc: FSCCurve
    coverage: np.ndarray
    solvent_mask: np.ndarray | None = None     # the references' masks (union of the halves')


def particle_mask(box_size: int, pixel: float, config: RefineConfig) -> np.ndarray:
    """The soft spherical mask of ``config.diameter_angstrom`` (3-px cosine edge)."""
    return soft_sphere_mask(box_size, 0.5 * config.diameter_angstrom / pixel, 3.0)


def initial_state(model, reference: np.ndarray, config: RefineConfig,
                  reference_weight: np.ndarray | None = None) -> RefineState:
    """Iteration 0: the low-passed, masked reference for both halves, the half split, the
    noise model of the data ``model`` (:mod:`cryoalign.refine.models`).

    ``reference_weight`` (full ``(D, D, D)`` box, zero frequency at ``D//2``) says where the
    starting reference is measured (e.g. the missing wedge of an earlier average); with a
    wedge-aware model it restricts the first iteration's scores to that region."""
    particles = model.particles
    d, pixel = particles.box_size, particles.pixel_size_angstrom
    if reference.shape != (d, d, d):
        raise ValueError(f"reference box {reference.shape} differs from the particles' {d}")
    start = lowpass(reference, config.initial_lowpass_angstrom, pixel) * particle_mask(d, pixel, config)
    n = len(particles)
    rotations, origins = np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, model.ndim))
    check_start_poses(particles, config)
    if config.global_iterations == 0:             # local refinement of the input poses
        rotations = euler_to_matrix(particles.euler_deg)
        origins = np.asarray(particles.origins_angstrom, dtype=np.float64) / pixel
    return RefineState(iteration=0, rotations=rotations, origins_px=origins, scores=np.zeros(n),
                       subsets=half_subsets(particles, config.seed),
                       references=np.stack([start, start]).astype(np.float32),
                       resolution_angstrom=config.initial_lowpass_angstrom,
                       inv_sigma2=mean_power_whitening(model, config.chunk_size),
                       reference_coverage=_start_coverage(model, reference_weight, config.pad))


def check_start_poses(particles: ParticleSet, config: RefineConfig) -> None:
    """Refuse ``global_iterations=0`` (a local refinement of the particles' own poses) for
    particles that carry no poses (:class:`~cryoalign.errors.InputError`)."""
    if config.global_iterations == 0 and not np.any(particles.euler_deg):
        raise InputError("global_iterations=0 refines the particles' own poses locally, but "
                         "their rlnAngleRot/Tilt/Psi are missing (all zero); use >= 1")


def _start_coverage(model, reference_weight: np.ndarray | None, pad: int) -> np.ndarray:
    if reference_weight is None or not model.uses_coverage:
        return np.zeros(0, bool)
    if reference_weight.shape != (model.particles.box_size,) * 3:
        raise ValueError(f"reference weight box {reference_weight.shape} differs from the "
                         f"particles' {model.particles.box_size}")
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


def iterate(state: RefineState, model, config: RefineConfig,
            progress: ProgressFactory | None = None, backend=None,
            solvent_mask: np.ndarray | None = None,
            final: bool = False) -> tuple[RefineState, IterationMaps]:
    """Run iteration ``state.iteration + 1`` on the data ``model``; return the new state
    and its maps. ``backend`` (:mod:`cryoalign.refine.backend`; ``None``: in process)
    runs the E-step chunks and the M-step insertions. ``solvent_mask`` ``(D, D, D)`` in
    [0, 1] masks both next references in place of ``config.dynamic_mask``. ``final``
    makes it the run's final iteration: each half is still searched against its own
    reference and reconstructed from its own particles, and the last local pass returns
    posterior-mean poses (RELION auto-refine's last iteration keeps its halves apart too)."""
    particles = model.particles
    it = state.iteration + 1
    d, pixel = particles.box_size, particles.pixel_size_angstrom
    global_now = global_search_next(state, config)
    plan = plan_iteration(global_now, state.resolution_angstrom, d, pixel,
                          config.global_step_deg, config.finest_step_deg, config.max_shift_px,
                          config.shift_step_px, config.top_k, config.resolution_margin_shells,
                          config.diameter_angstrom, config.prior_width_deg, posterior_mean=final)
    t0 = time.perf_counter()
    backend = SerialBackend() if backend is None else backend
    serial = isinstance(backend, SerialBackend)
    rotations, origins, scores = state.rotations.copy(), state.origins_px.copy(), state.scores.copy()
    has_previous = it > 1 or config.global_iterations == 0
    evaluated = flop = 0.0
    candidates = {}
    shared_model = backend.share(model)
    pending = []
    # each half against its own reference, where that reference is measured (final too)
    transforms = [prepare_transform(r, config.pad) for r in state.references]
    coverages = [_coverage(state, h, config.pad) for h in (1, 2)]
    scales = []
    for h in (1, 2):                # both halves' chunks are queued before any is gathered
        idx = np.nonzero(state.subsets == h)[0]
        setup = prepare_search(model.ndim, d, transforms[h - 1],
                               plan, state.inv_sigma2, np.random.default_rng([config.seed, it, h]),
                               config.marginal_poses, coverages[h - 1],
                               local_only_ok=has_previous,
                               kernel=config.kernel)
        sample = idx[:model.noise_sample]
        scales.append(likelihood_scale(model, setup.transform, setup.freqs, state.inv_sigma2,
                                       rotations[sample], sample,
                                       np.random.default_rng([config.seed, it, h, 1]), setup.coverage))
        setup = replace(setup, likelihood_scale=scales[-1])
        slices = chunk_slices(len(idx), config.chunk_size)
        items = [(idx[sl], None if plan.global_order is not None
                  else (rotations[idx[sl]], origins[idx[sl]], scores[idx[sl]]))
                 for sl in slices]
        sizes = [len(idx[sl]) for sl in slices]
        bar = progress(f"iteration {it} E-step half {h}", len(idx)) if progress and serial else None
        pending.append((idx, setup, sizes,
                        backend.map(estep_task, items, shared_model, backend.share(setup),
                                    progress=bar, sizes=sizes)))
    bar = (progress(f"iteration {it} E-step ({backend.describe()})", len(rotations))
           if progress and not serial else None)
    for h, (idx, setup, sizes, handles) in zip((1, 2), pending):
        found = merge_chunks(backend.results(handles, bar, sizes), model.ndim, config.marginal_poses)
        if not serial:
            backend.forget(setup)
        rotations[idx], origins[idx], scores[idx] = found.rotations, found.origins_px, found.scores
        evaluated, flop = evaluated + found.scores_evaluated, flop + found.gemm_flop
        candidates[h] = found.candidates
    t1 = time.perf_counter()
    rconf = ReconstructConfig(apply_ctf=config.apply_ctf, pad=config.pad, threads=config.threads,
                              chunk_size=config.chunk_size)
    group = backend.mstep_group_size(config.chunk_size)
    partial = []
    for h in (1, 2):
        idx = np.nonzero(state.subsets == h)[0]
        poses = candidates[h] or WeightedPoses(rotations[idx, None], origins[idx, None],
                                               np.ones((len(idx), 1)))
        items = [(idx[sl], WeightedPoses(poses.rotations[sl], poses.origins_px[sl], poses.weights[sl]))
                 for sl in groups(idx, group)]
        partial.append(backend.map(mstep_task, items, shared_model, rconf))
    halves = [backend.sum_accumulators(handles) for handles in partial]
    mask = particle_mask(d, pixel, config)
    raw = [reconstruct_map(a) for a in halves]
    half_fsc = fsc(raw[0], raw[1], pixel, mask)
    resolution = half_fsc.resolution_angstrom(0.143)
    half_ssnr = ssnr_from_half_fsc(half_fsc.values, full_map=False)
    filtered = np.stack([reconstruct_map(a, half_ssnr) * mask for a in halves]).astype(np.float32)
    both = combine(*halves)
    full = reconstruct_map(both, ssnr_from_half_fsc(half_fsc.values)) * mask
    refs, solvent = filtered, None
    if solvent_mask is not None or config.dynamic_mask:
        # each half masked by its own map's envelope (the halves stay apart), or by the user's
        masks = np.stack([(dynamic_mask(r, pixel) if solvent_mask is None else solvent_mask) * mask
                          for r in filtered])
        solvent = masks.max(axis=0)
        # a masked reference holds the noise of the mask's volume only: its Wiener filter
        # takes the SNR from the FSC inside the mask (shared by both halves, as the FSC is)
        inside = fsc(raw[0], raw[1], pixel, solvent).values
        refs = np.stack([reconstruct_map(a, ssnr_from_half_fsc(inside, full_map=False)) * m
                         for a, m in zip(halves, masks)]).astype(np.float32)
    coverage = (np.stack([coverage_from_weights(a.summed()[1]) for a in halves])
                if model.uses_coverage else np.zeros(0, bool))
    inv_sigma2 = (residual_noise(model, state.subsets, refs, rotations, origins, config)
                  if config.noise_from_residuals else state.inv_sigma2)
    t2 = time.perf_counter()
    change = (geodesic_distance_deg(rotations, state.rotations) if has_previous
              else np.full(len(rotations), np.nan))
    search = plan.describe() + ("; final iteration" if final else "")
    far = 2.0 * 60.0 / 2 ** healpix_order(config.global_step_deg)   # two global steps (deg)
    record = {"iteration": it, "resolution_angstrom": resolution, "final_iteration": final,
              "search": search, "global_search": global_now, "radius_shells": plan.radius_shells,
              "far_move_fraction": float(np.mean(change > far)) if has_previous else None,
              "median_angular_change_deg": float(np.nanmedian(change)) if has_previous else None,
              "p90_angular_change_deg": float(np.nanpercentile(change, 90)) if has_previous else None,
              "median_shift_change_px": float(np.median(np.linalg.norm(origins - state.origins_px, axis=1)))
              if has_previous else None,
              "mean_score": float(np.mean(scores)), "likelihood_scale": scales,
              "estep_seconds": t1 - t0, "mstep_seconds": t2 - t1,
              "scores_evaluated": evaluated, "estep_flop": flop}
    new = RefineState(iteration=it, rotations=rotations, origins_px=origins, scores=scores,
                      subsets=state.subsets, references=refs, resolution_angstrom=resolution,
                      inv_sigma2=inv_sigma2, reference_coverage=coverage,
                      history=state.history + [record])
    return new, IterationMaps(full, filtered[0], filtered[1], half_fsc, both.summed()[1],
                              solvent)


def residual_noise(model, subsets: np.ndarray, references: np.ndarray, rotations: np.ndarray,
                   origins_px: np.ndarray, config: RefineConfig) -> np.ndarray:
    """The next iteration's ``1/sigma^2`` per shell: the first ``model.noise_sample / 2``
    particles of each half against that half's next reference ``references[h - 1]`` at
    their new poses (:func:`~cryoalign.refine.models.residual_whitening`); the two halves'
    noise powers are averaged (a pooled 1D spectrum, shared as the FSC is)."""
    sigma2 = []
    for h in (1, 2):
        idx = np.nonzero(subsets == h)[0][:max(1, model.noise_sample // 2)]
        transform = prepare_transform(references[h - 1], config.pad)
        sigma2.append(1.0 / residual_whitening(model, idx, transform, rotations[idx],
                                               origins_px[idx], config.chunk_size))
    return 1.0 / np.mean(sigma2, axis=0)


def global_search_next(state: RefineState, config: RefineConfig) -> bool:
    """Whether the next iteration starts with the exhaustive search: within the first
    ``config.global_iterations``, and after them, up to ``config.max_global_iterations`` in
    all, while the last iteration was global and moved more than
    ``config.global_settled_fraction`` of the particles by more than two global steps
    (``far_move_fraction`` in its record: the global assignment has not settled)."""
    it = state.iteration + 1
    if it <= config.global_iterations:
        return True
    if it > config.max_global_iterations or not state.history:
        return False
    last = state.history[-1]
    far = last.get("far_move_fraction") or 0.0
    return bool(last.get("global_search")) and far > config.global_settled_fraction


def converged(state: RefineState, config: RefineConfig) -> bool:
    """Stop rule: after a local-only iteration, the resolution improved by less than
    ``converge_resolution_fraction`` and the median pose change is below
    ``converge_change_deg`` or the finest local step, whichever is larger (the randomly
    turned lattice moves a settled pose by up to about one finest step)."""
    if len(state.history) < 2 or state.history[-1].get("global_search", True):
        return False
    last, before = state.history[-1], state.history[-2]
    gain = (before["resolution_angstrom"] - last["resolution_angstrom"]) / before["resolution_angstrom"]
    change = last["median_angular_change_deg"]
    settled = max(config.converge_change_deg, config.finest_step_deg)
    return gain < config.converge_resolution_fraction and change is not None and change < settled


def finished(state: RefineState, config: RefineConfig) -> bool:
    """The run is over: after the final iteration, at ``max_iter``, or when
    :func:`converged` holds and ``config.final_iteration`` is off. (Converged with
    ``final_iteration``: the final iteration remains.)"""
    if state.history and state.history[-1].get("final_iteration"):
        return True
    return state.iteration >= config.max_iter or (converged(state, config) and not config.final_iteration)


def gold_standard_resolution(history: list[dict]) -> float | None:
    """The half-map FSC 0.143 resolution (Å) of the last iteration in ``history``, the one
    whose half maps the run delivers: every iteration, the final one included, refines its
    halves apart, so it is a gold-standard figure. ``None`` before the first iteration."""
    return history[-1]["resolution_angstrom"] if history else None

"""One iteration of a K-class refinement (3D classification): the refinement's own loop,
with K references per half.

:func:`iterate_classes` runs, for iteration ``state.iteration + 1``:

1. half 2's classes are matched one-to-one to half 1's
   (:func:`~cryoalign.refinement.classes.matched_half_order`), so that class ``k`` means
   one state in both halves before any per-class FSC;
2. :func:`~cryoalign.refinement.iteration.class_e_step`: every chunk's images are prepared
   once and searched against every class, each half against its own references, all
   classes on one plan (the finest class's resolution), so that their evidences compare;
3. the class posteriors (:mod:`cryoalign.refinement.classes`): the class fractions times
   the tempered evidence; in the first iteration from one reference copied K times, a
   random class per particle (RELION's); then a class that fell below
   ``min_class_fraction`` of ``N / K`` is re-seeded;
4. per class, :func:`~cryoalign.refinement.iteration.m_step` and
   :func:`~cryoalign.refinement.iteration.next_references` with each particle weighted by
   its posterior (classes below ``prune_posterior`` skipped), and a half-map FSC per class;
5. the noise per shell, pooled over the classes (each particle against its best class).

With ``k = 1`` this is :func:`~cryoalign.refinement.iteration.iterate`'s iteration (without
a final iteration), bit for bit: every class step is the identity on one class.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from cryoalign.align.scoring import frequency_set, particle_terms, shift_phases
from cryoalign.align.search import project_set
from cryoalign.errors import InputError
from cryoalign.fourier.slicing import prepare_transform
from cryoalign.refinement.backend import Backend, SerialBackend
from cryoalign.refinement.calibration import likelihood_scale
from cryoalign.refinement.classes import (
    class_log_evidence,
    class_posteriors,
    matched_half_order,
    max_value_probability,
    random_assignment,
    reseeded,
    similarity_at,
)
from cryoalign.refinement.config import RefineConfig
from cryoalign.refinement.estep import SearchSetup, prepare_search
from cryoalign.refinement.frames import frame_can_turn
from cryoalign.refinement.iteration import (
    EStepResult,
    ProgressFactory,
    class_e_step,
    held_in_frame,
    initial_state,
    iteration_record,
    m_step,
    next_references,
    particle_mask,
)
from cryoalign.refinement.junk import NOISE_BOXES, junk_flags, noise_best_scores, null_z
from cryoalign.refinement.noise_model import insertion_weights, residual_noise, spread_sample
from cryoalign.refinement.origins import input_origins_px, offset_sigma_px
from cryoalign.refinement.particle_data import ParticleData
from cryoalign.refinement.plan import plan_iteration
from cryoalign.refinement.schedule import global_search_next
from cryoalign.refinement.state import IterationMaps, RefineState


@dataclass(frozen=True)
class ClassConfig:
    """A classification: ``k`` classes refined with ``refine`` (the refinement's own
    settings), for ``refine.max_iter`` iterations (no final iteration).

    ``class_similarity``: the first iteration's class similarity (the evidence counts
    ``1 - s`` times), annealed linearly to 0 over ``anneal_iterations``;
    ``min_class_fraction``: a class holding less than this share of ``N / k`` is re-seeded;
    ``prune_posterior``: a particle goes into no class map below this posterior.
    ``skip_align``: the poses and origins stay those of the particles STAR (RELION's
    ``--skip_align``: classification after a consensus refinement); no pose search, no junk
    test (the junk flags the state came with are kept). ``consensus_iterations``: from one
    map (no ``skip_align``), :func:`cryoalign.classify3d` first refines one class (with the
    junk test) this many iterations and classifies at its poses with ``skip_align`` (0:
    the classes search their own poses from the start).
    ``learn_class_fractions``: the class prior is the last iteration's class fractions
    (RELION's ``pdf_class``; a minority state needs it); off, a uniform prior (on a 32-px
    two-state mixture from one consensus map the classes drifted apart in size either way:
    444 : 194 learnt, 435 : 155 uniform, after 3 iterations).
    ``flag_junk``: from iteration ``junk_from_iteration`` on, a particle whose best score
    over the classes is less than ``junk_floor_z`` noise standard deviations above the noise
    boxes' mean or than ``junk_median_fraction`` of the particles' median (in those units;
    :mod:`cryoalign.refinement.junk`) is junk: in no map, no class fraction, no noise estimate."""

    k: int = 2
    refine: RefineConfig = field(default_factory=lambda: RefineConfig(final_iteration=False, max_iter=25))
    class_similarity: float = 0.5
    anneal_iterations: int = 4
    min_class_fraction: float = 0.2
    prune_posterior: float = 1e-3
    flag_junk: bool = True
    skip_align: bool = False
    consensus_iterations: int = 5
    learn_class_fractions: bool = True
    junk_floor_z: float = 3.0
    junk_median_fraction: float = 0.5
    junk_from_iteration: int = 2

    def __post_init__(self) -> None:
        if self.k < 1:
            raise InputError(f"k {self.k}: expected >= 1 classes")
        if not 0.0 <= self.class_similarity <= 1.0:
            raise InputError(f"class_similarity {self.class_similarity}: expected a value in [0, 1]")
        if self.refine.final_iteration:
            raise InputError("a classification runs max_iter iterations and no final one: "
                             "expected refine.final_iteration False")

    def to_dict(self) -> dict:
        """The JSON form (``metrics.json``'s ``config``): the refinement's fields and the
        classification's, side by side (so that a resumed run may change ``max_iter``)."""
        return dict(self.refine.to_dict(), **{k: v for k, v in asdict(self).items() if k != "refine"})


@dataclass(frozen=True)
class ClassRecord:
    """One finished classification iteration: each class's soft size (summed posteriors
    over the particles not flagged as junk) and hard count (best class), the fraction of
    particles whose best class changed, the class similarity used, the classes re-seeded,
    half 2's class order before the iteration (identity: no label switch), each class's
    half-map FSC 0.143 resolution (Å), the particles flagged as junk, the noise boxes'
    best-score mean and standard deviation (the junk test's null; 0: no test) and the
    iteration's wall time (s)."""

    iteration: int
    class_sizes: tuple[float, ...]
    class_counts: tuple[int, ...]
    changed_fraction: float | None
    similarity: float
    reseeded: tuple[int, ...]
    half_order: tuple[int, ...]
    resolutions_angstrom: tuple[float, ...]
    junk_count: int
    noise_score_mean: float
    noise_score_std: float
    seconds: float

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, record: dict) -> ClassRecord:
        values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in record.items()}
        return cls(**values)


@dataclass(frozen=True)
class ClassState:
    """Everything needed to continue a classification: one
    :class:`~cryoalign.refinement.state.RefineState` per class (its half references, every
    particle's pose in that class, its history), the class posteriors ``(N, K)`` and the
    class-level history. ``random_start``: the first iteration assigns a random class per
    particle (one reference copied K times). ``max_value_probability`` ``(N,)``: RELION's
    ``rlnMaxValueProbDistribution`` (the largest posterior over class x orientation x
    origin; :func:`~cryoalign.refinement.classes.max_value_probability`). ``junk`` ``(N,)``
    bool: the particles flagged as junk; ``junk_z`` ``(N,)``: each particle's best score in
    units of the noise boxes' (:func:`~cryoalign.refinement.junk.null_z`; 0: not measured);
    ``half_fsc`` ``(K, S)``: each class's last half-map FSC per shell, clipped to [0, 1]
    (size 0 before the first iteration)."""

    classes: tuple[RefineState, ...]
    posteriors: np.ndarray
    history: tuple[ClassRecord, ...] = ()
    random_start: bool = False
    max_value_probability: np.ndarray = field(default_factory=lambda: np.zeros(0))
    junk: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    junk_z: np.ndarray = field(default_factory=lambda: np.zeros(0))
    half_fsc: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))

    @property
    def iteration(self) -> int:
        return self.classes[0].iteration

    @property
    def best_class(self) -> np.ndarray:
        """Each particle's most probable class ``(N,)``, 0-based."""
        return np.argmax(self.posteriors, axis=1)

    def to_arrays(self) -> dict[str, np.ndarray]:
        out = {f"class{k}_{name}": value for k, c in enumerate(self.classes)
               for name, value in c.to_arrays().items()}
        out.update(posteriors=self.posteriors, random_start=np.asarray(self.random_start),
                   max_value_probability=self.max_value_probability, junk=self.junk, junk_z=self.junk_z,
                   half_fsc=self.half_fsc,
                   n_classes=np.asarray(len(self.classes)),
                   class_history_json=np.asarray(json.dumps([r.to_dict() for r in self.history])))
        return out

    @classmethod
    def from_arrays(cls, arrays, source: str = "") -> ClassState:
        k = int(arrays["n_classes"])
        classes = []
        for c in range(k):
            prefix = f"class{c}_"
            classes.append(RefineState.from_arrays({n[len(prefix):]: arrays[n] for n in arrays
                                                    if n.startswith(prefix)}, source))
        history = tuple(ClassRecord.from_dict(r) for r in json.loads(str(arrays["class_history_json"])))
        return cls(tuple(classes), np.asarray(arrays["posteriors"]), history, bool(arrays["random_start"]),
                   np.asarray(arrays["max_value_probability"]), np.asarray(arrays["junk"], bool),
                   np.asarray(arrays["junk_z"]), np.asarray(arrays["half_fsc"]))


def initial_class_state(data: ParticleData, references: list[np.ndarray], config: ClassConfig,
                        reference_weight: np.ndarray | None = None,
                        junk: np.ndarray | None = None, junk_z: np.ndarray | None = None) -> ClassState:
    """Iteration 0: each class from its own reference (``k`` references), or ``k`` copies of
    one reference with a random class per particle for the first iteration (seeded by
    ``config.refine.seed``); uniform posteriors otherwise. ``junk`` ``(N,)`` bool: particles
    already flagged (e.g. by a consensus refinement; kept with ``skip_align``), with their
    ``junk_z`` ``(N,)`` (0: not measured)."""
    if len(references) not in (1, config.k):
        raise InputError(f"{len(references)} references for {config.k} classes: expected 1 or {config.k}")
    n = len(data.particles)
    flagged = np.zeros(n, bool) if junk is None else np.asarray(junk, bool)
    z = np.zeros(n) if junk_z is None else np.asarray(junk_z, float)
    copies = references * config.k if len(references) == 1 else references
    # with skip_align every class starts (and stays) at the STAR's poses
    start = replace(config.refine, global_iterations=0) if config.skip_align else config.refine
    classes = tuple(initial_state(data, r, start, reference_weight) for r in copies)
    if len(references) == 1 and config.k > 1:
        rng = np.random.default_rng([config.refine.seed, 0, 7])
        return ClassState(classes, random_assignment(n, config.k, rng), random_start=True,
                          junk=flagged, junk_z=z)
    return ClassState(classes, np.full((n, config.k), 1.0 / config.k), junk=flagged, junk_z=z)


def _matched(state: ClassState, order: np.ndarray) -> ClassState:
    """``state`` with half 2's class ``order[k]`` moved to class ``k`` (its references,
    coverage and its particles' poses and posteriors)."""
    if np.array_equal(order, np.arange(len(order))):
        return state
    half2 = state.classes[0].subsets == 2
    posteriors = state.posteriors.copy()
    posteriors[half2] = state.posteriors[half2][:, order]
    classes = []
    for k, c in enumerate(state.classes):
        other = state.classes[order[k]]
        refs = np.stack([c.references[0], other.references[1]])
        coverage = (c.reference_coverage if not c.reference_coverage.size
                    else np.stack([c.reference_coverage[0], other.reference_coverage[1]]))
        rot, org, score = c.rotations.copy(), c.origins_px.copy(), c.scores.copy()
        rot[half2], org[half2] = other.rotations[half2], other.origins_px[half2]
        score[half2] = other.scores[half2]
        classes.append(replace(c, references=refs, reference_coverage=coverage, rotations=rot,
                               origins_px=org, scores=score))
    return replace(state, classes=tuple(classes), posteriors=posteriors)


def cross_half_terms(classes: list[RefineState], found: list[EStepResult], data: ParticleData,
                     config: RefineConfig, radius_shells: float, iteration: int,
                     signal_fraction: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each particle against the *other* half's reference of each class, at its pose in that
    class, out to ``radius_shells``: the whitened cross term ``Re sum x c y / sigma^2`` and the
    energy of the prediction's signal ``sum f c^2 |y|^2 / sigma^2``, both ``(N, K)``, where
    ``signal_fraction`` ``(K, S)`` per shell is the share of a class reference's power that is
    signal (its half-map FSC; default 1), so that a class map's own noise, larger in a
    class of fewer particles, does not count against it; and the likelihood
    scale ``beta`` of each particle's half ``(N,)`` (measured on noise,
    :func:`~cryoalign.refinement.calibration.likelihood_scale`). No particle is in the map it
    is scored against, so a class cannot keep its particles by their own noise (those of a
    random first assignment would otherwise stay where they were put). 2D particles."""
    d = data.particles.box_size
    freqs = frequency_set(d, radius_shells, data.ndim)
    subsets = classes[0].subsets
    inv_sigma2 = classes[0].inv_sigma2
    cross, energy, beta = np.zeros((len(subsets), len(classes))), np.zeros((len(subsets), len(classes))), \
        np.zeros(len(subsets))
    for h in (1, 2):
        idx = np.nonzero(subsets == h)[0]
        reach = min(0.5, (radius_shells + 2) / d)
        transforms = [prepare_transform(c.references[2 - h], config.pad, reach) for c in classes]
        sample = spread_sample(idx, data.noise_sample)
        beta[idx] = likelihood_scale(data, transforms[0], freqs, inv_sigma2, found[0].rotations[sample],
                                     sample, np.random.default_rng([config.seed, iteration, h, 11]))
        for start in range(0, len(idx), config.chunk_size):
            chunk = idx[start:start + config.chunk_size]
            prepared = data.prepare(chunk, freqs.reach)
            terms = particle_terms(prepared.spectra, prepared.weights, inv_sigma2, freqs,
                                   prepared.norm_weights, getattr(prepared, "noise_group", None))
            for k, (f, transform) in enumerate(zip(found, transforms)):
                y = project_set(transform, f.rotations[chunk][:, None], freqs)[:, 0]
                centred = terms.data * shift_phases(freqs, f.origins_px[chunk])
                cross[chunk, k] = np.einsum("bp,bp->b", centred, np.conj(y)).real
                share = 1.0 if signal_fraction is None else signal_fraction[k][np.minimum(
                    freqs.shell, signal_fraction.shape[1] - 1)][None]
                energy[chunk, k] = np.einsum("bp,bp->b", terms.ctf2 * share, np.abs(y) ** 2)
    return cross, energy, beta


def top_weights(found: list[EStepResult], subsets: np.ndarray) -> np.ndarray:
    """Each class's best candidate's weight within the class ``(N, K)`` (1 with one candidate)."""
    tops = np.ones((len(subsets), len(found)))
    for h in (1, 2):
        idx = np.nonzero(subsets == h)[0]
        for c, f in enumerate(found):
            weighted = f.candidates[h]
            if weighted is not None:
                tops[idx, c] = weighted.weights.max(axis=1)
    return tops


def pooled_noise(data: ParticleData, classes: list[RefineState], best: np.ndarray, subsets: np.ndarray,
                 config: RefineConfig, max_frequency: float) -> np.ndarray:
    """The next noise model ``(G, S)``: each class's residual noise
    (:func:`~cryoalign.refinement.noise_model.residual_noise`) over the particles whose best
    class it is, their noise powers averaged weighted by those counts (one class: its own)."""
    if len(classes) == 1:
        c = classes[0]
        return residual_noise(data, subsets, c.references, c.rotations, c.origins_px, config, max_frequency)
    powers, counts = [], []
    for k, c in enumerate(classes):
        members = np.where(best == k, subsets, 0)
        if min(np.sum(members == 1), np.sum(members == 2)) == 0:
            continue
        powers.append(1.0 / residual_noise(data, members, c.references, c.rotations, c.origins_px, config,
                                           max_frequency))
        counts.append(np.sum(members > 0))
    return 1.0 / np.average(np.stack(powers), axis=0, weights=np.asarray(counts, np.float64))


def junk_z_scores(classes: list[RefineState], found: list[EStepResult], data: ParticleData,
                  config: RefineConfig, resolution: float, iteration: int) -> tuple[np.ndarray, float, float]:
    """Each particle's best score over the classes in units of the noise boxes'
    (:func:`~cryoalign.refinement.junk.noise_best_scores`: searched over the whole grid and
    every class of its half at ``resolution``), and the null's mean and standard deviation."""
    d, pixel = data.particles.box_size, data.particles.pixel_size_angstrom
    plan = plan_iteration(config, True, resolution, d, pixel)
    first = classes[0]
    def setup(c: RefineState, h: int) -> SearchSetup:
        transform = prepare_transform(c.references[h - 1], config.pad, plan.radius_shells / d)
        return prepare_search(data.ndim, d, transform, plan, first.inv_sigma2,
                              np.random.default_rng([config.seed, iteration, h, 9]), kernel=config.kernel)

    setups = (tuple(setup(c, 1) for c in classes), tuple(setup(c, 2) for c in classes))
    noise = noise_best_scores(data, setups, first.subsets, first.inv_sigma2, NOISE_BOXES,
                              np.random.default_rng([config.seed, iteration, 10]), config.chunk_size)
    best = np.max([f.scores for f in found], axis=0)
    return null_z(best, noise), float(np.mean(noise)), float(np.std(noise))


def iterate_classes(state: ClassState, data: ParticleData, config: ClassConfig,
                    progress: ProgressFactory | None = None, backend: Backend | None = None,
                    solvent_mask: np.ndarray | None = None) -> tuple[ClassState, list[IterationMaps]]:
    """Run iteration ``state.iteration + 1`` of the classification (see the module
    docstring); return the new state and each class's maps."""
    rc = config.refine
    t0 = time.perf_counter()
    particles = data.particles
    d, pixel = particles.box_size, particles.pixel_size_angstrom
    first = state.classes[0]
    it = state.iteration + 1
    subsets = first.subsets
    order = np.arange(config.k)
    if config.k > 1:
        order = matched_half_order(np.stack([c.references[0] for c in state.classes]),
                                   np.stack([c.references[1] for c in state.classes]),
                                   particle_mask(d, pixel, rc))
        state = _matched(state, order)
    classes = list(state.classes)
    global_now = any(global_search_next(c, rc) for c in classes)
    resolution = min(c.resolution_angstrom for c in classes)
    plan = plan_iteration(rc, global_now, resolution, d, pixel)
    backend = SerialBackend() if backend is None else backend
    has_previous = it > 1 or rc.global_iterations == 0
    shared_data = backend.share(data)
    corrections: list[tuple[float, ...]] = [()] * config.k
    if config.skip_align:           # the poses the particles came with, in every class
        found = [EStepResult(c.rotations, c.origins_px, c.scores, {1: None, 2: None}, (1.0, 1.0), 0.0, 0.0)
                 for c in classes]
    else:
        found = class_e_step(tuple(classes), data, shared_data, rc, plan, backend, has_previous, progress)
    if rc.keep_reference_frame and frame_can_turn(rc.symmetry) and not config.skip_align:
        for k, c in enumerate(classes):
            if c.frame_reference.size:
                found[k], corrections[k] = held_in_frame(found[k], c, data, rc, plan.radius_shells)
    similarity = similarity_at(it, config.class_similarity, config.anneal_iterations)
    n = len(subsets)
    junk, junk_z, null = np.zeros(n, bool), np.zeros(n), (0.0, 0.0)
    if config.skip_align:              # no search, no junk test: the flags it came with
        junk, junk_z = state.junk.copy(), state.junk_z.copy()
    if config.flag_junk and not config.skip_align:
        junk_z, *stats = junk_z_scores(classes, found, data, rc, resolution, it)
        null = (stats[0], stats[1])
        if it >= config.junk_from_iteration:
            junk = junk_flags(junk_z, config.junk_floor_z, config.junk_median_fraction)
    good = ~junk
    tops = top_weights(found, subsets)
    if state.random_start and it == 1 or config.k == 1:
        posteriors = state.posteriors
    else:
        # the coarsest class's resolution, but never below the start's (a class that lost
        # its particles has none)
        coarsest = d * pixel / min(max(c.resolution_angstrom for c in classes), rc.start_lowpass_angstrom)
        radius = min(plan.radius_shells, coarsest)
        cross, energy, beta = cross_half_terms(classes, found, data, rc, radius, it,
                                               state.half_fsc if state.half_fsc.size else None)
        evidence = class_log_evidence(cross, energy, beta, state.posteriors * ~state.junk[:, None], subsets)
        fractions = (state.posteriors[~state.junk].mean(axis=0) if config.learn_class_fractions
                     else np.full(config.k, 1.0 / config.k))
        posteriors = class_posteriors(evidence, fractions, similarity)
    again: list[int] = []
    if config.k > 1 and it > 1:
        posteriors, again = reseeded(posteriors, config.min_class_fraction,
                                     np.random.default_rng([rc.seed, it, 8]), good)
    t1 = time.perf_counter()
    base_weights = insertion_weights(particles, first.inv_sigma2)
    r_max = plan.insertion_frequency(d)
    new_classes, all_maps, resolutions = [], [], []
    for k, (c, f) in enumerate(zip(classes, found)):
        weights = posteriors[:, k] if base_weights is None else posteriors[:, k] * base_weights
        built = m_step(data, shared_data, subsets, f, rc, backend, r_max, weights,
                       (posteriors[:, k] >= config.prune_posterior) & good)
        res = built.half_fsc.resolution_angstrom(0.143)
        nxt = next_references(data, built, rc, solvent_mask)
        del built
        resolutions.append(res)
        all_maps.append(nxt.maps)
        new_classes.append((c, f, nxt, res))
    best = np.argmax(posteriors, axis=1)
    next_noise = (pooled_noise(data, [replace(c, references=nxt.references, rotations=f.rotations,
                                              origins_px=f.origins_px) for c, f, nxt, _ in new_classes],
                               best, np.where(good, subsets, 0), rc, r_max)
                  if rc.noise_from_residuals else first.inv_sigma2)
    t2 = time.perf_counter()
    out = []
    for k, (c, f, nxt, res) in enumerate(new_classes):
        record = replace(iteration_record(c, f, plan, rc, res, global_now, has_previous, False,
                                          t1 - t0, t2 - t1),
                         frame_correction_deg=corrections[k], offset_sigma_px=c.offset_sigma_px)
        sigma = (offset_sigma_px(f.origins_px, input_origins_px(particles, data.ndim), rc.shift_step_px)
                 if rc.offset_prior else 0.0)
        out.append(RefineState(iteration=it, rotations=f.rotations, origins_px=f.origins_px, scores=f.scores,
                               subsets=subsets, references=nxt.references, resolution_angstrom=res,
                               inv_sigma2=next_noise, reference_coverage=nxt.coverage,
                               history=c.history + (record,), offset_sigma_px=sigma,
                               frame_reference=c.frame_reference))
    previous = None if it == 1 else state.best_class
    summary = ClassRecord(
        iteration=it, class_sizes=tuple(float(x) for x in posteriors[good].sum(axis=0)),
        class_counts=tuple(int(x) for x in np.bincount(best[good], minlength=config.k)),
        changed_fraction=None if previous is None else float(np.mean(previous != best)),
        similarity=similarity, reseeded=tuple(again), half_order=tuple(int(o) for o in order),
        resolutions_angstrom=tuple(resolutions), junk_count=int(junk.sum()), noise_score_mean=null[0],
        noise_score_std=null[1], seconds=time.perf_counter() - t0)
    new = ClassState(tuple(out), posteriors, state.history + (summary,), state.random_start,
                     max_value_probability(posteriors, tops), junk, junk_z,
                     np.clip(np.stack([m.half_fsc.values for m in all_maps]), 0.0, 1.0))
    return new, all_maps


def run_class_iterations(state: ClassState, data: ParticleData, config: ClassConfig,
                         progress: ProgressFactory | None = None, backend: Backend | None = None,
                         solvent_mask: np.ndarray | None = None, on_iteration=None
                         ) -> tuple[ClassState, list[IterationMaps] | None]:
    """Iterate from ``state`` to ``config.refine.max_iter``; ``on_iteration(state, maps)``
    after each. Returns the last state and its maps (``None``: nothing left to run)."""
    maps = None
    while state.iteration < config.refine.max_iter:
        state, maps = iterate_classes(state, data, config, progress, backend, solvent_mask)
        if on_iteration:
            on_iteration(state, maps)
    return state, maps

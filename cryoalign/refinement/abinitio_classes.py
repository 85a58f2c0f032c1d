"""K-class ab initio: K initial maps from the particles alone (cryoSPARC's multi-class ab
initio, in the expectation-maximisation form of :mod:`cryoalign.refinement.abinitio`).

Every iteration takes a random minibatch of the particles not held out, searches each
particle over the whole grid against every class's current map (its ``candidates`` best
poses per class), and gives it class posteriors: the class fractions times
``exp((1 - s) L_ik)``, where ``L_ik`` is the log of the particle's summed pose likelihood
``beta s^2 / 2`` over its candidates in class ``k`` (one likelihood scale ``beta`` for all
classes, the mean of theirs, so that the evidences compare) and ``s`` the class
similarity, annealed from ``class_similarity`` to 0 over ``anneal_iterations``, so that
the first blobs cannot pull every particle into one class
(:func:`cryoalign.refinement.classes.class_posteriors`). Each class's running sums take
the minibatch at its candidate poses, weighted by pose posterior times class posterior
(a particle below ``prune_posterior`` in a class goes in not at all), blended as in one
class (``S <- memory * S + S_batch``); the class fractions are blended the same way. A
class whose minibatch share falls below ``min_class_fraction`` of ``1 / K`` is re-seeded
with a random half of the largest class's particles
(:func:`cryoalign.refinement.classes.reseeded`). The classes start from K random blobs:
each a reconstruction of its own random subset at random poses. There is one start: the
resolution stays at ``initial_resolution_angstrom`` for ``start_iterations``, then marches
over ``iterations`` as in one class (``starts`` is not used).

At the end the held-out particles (never in a minibatch) are classified (similarity 0)
and each class is scored on them: its share, and a signal test of its held-out members
against as many noise boxes, with their masks and CTFs, searched against its map
(:class:`~cryoalign.refinement.abinitio.SignalTest`). A class whose members fit it no
better than noise boxes do (``z`` below the test's threshold, or fewer than
:data:`MIN_MEMBERS` members) is labelled junk; a particle in it is junk unless its best
score in the classes that hold structure passes classify3d's junk test
(:func:`particle_classes`). Each class's hand (and frame) is its own.

Every random draw is seeded by ``(seed, iteration)``, so a continued run
(:class:`ClassAbinitioState`) repeats the uninterrupted one.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from cryoalign.align.scoring import frequency_set, particle_terms, shift_phases
from cryoalign.align.search import project_set
from cryoalign.errors import InputError
from cryoalign.fourier.filters import particle_sphere
from cryoalign.fourier.slicing import prepare_transform
from cryoalign.reconstruct.backproject import Accumulator, on_grid
from cryoalign.refinement.abinitio import (
    AbinitioConfig,
    SignalTest,
    compared_to_noise,
    held_out_split,
    noise_search_scores,
    reconstruct_config,
    running_map,
    schedule,
    search_map,
    state_arrays,
    state_from_arrays,
)
from cryoalign.refinement.class_iteration import ClassConfig
from cryoalign.refinement.classes import class_log_evidence, class_posteriors, reseeded, similarity_at
from cryoalign.refinement.estep import posterior_weights
from cryoalign.refinement.junk import junk_flags, null_z
from cryoalign.refinement.noise_model import mean_power_whitening
from cryoalign.refinement.particle_data import ParticleData
from cryoalign.types import WeightedPoses

#: A class with fewer held-out members than this cannot be scored: it is labelled junk.
MIN_MEMBERS = 5
#: classify3d's junk rule (its defaults): below both this z and this share of the median z.
JUNK_FLOOR_Z, JUNK_MEDIAN_FRACTION = ClassConfig.junk_floor_z, ClassConfig.junk_median_fraction


@dataclass(frozen=True)
class ClassAbinitioConfig:
    """A K-class ab initio run (see the module docstring): ``k`` classes with the options of
    ``abinitio`` (its ``starts`` unused); ``class_similarity`` annealed to 0 over
    ``anneal_iterations``; ``min_class_fraction`` of ``1 / k``: a smaller class is
    re-seeded; ``prune_posterior``: a particle enters no class below this posterior.
    Junk is left to the classes: noise boxes and other small proteins gather in a class of
    their own, which the held-out scoring labels (a per-particle junk test inside the
    iterations, classify3d's rule, flagged 12% of the good particles of the demo mixture
    and split its classes; measured)."""

    k: int = 2
    abinitio: AbinitioConfig = AbinitioConfig()
    class_similarity: float = 0.5
    anneal_iterations: int = 12
    min_class_fraction: float = 0.2
    prune_posterior: float = 1e-3

    def __post_init__(self) -> None:
        checks = {"k": self.k >= 2, "class_similarity": 0.0 <= self.class_similarity <= 1.0,
                  "anneal_iterations": self.anneal_iterations >= 0,
                  "min_class_fraction": 0.0 <= self.min_class_fraction < 1.0,
                  "prune_posterior": 0.0 <= self.prune_posterior < 1.0}
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise InputError(f"abinitio option {bad[0]}={getattr(self, bad[0])!r} is out of range "
                             "(k: 2 or more classes; one class is plain abinitio)")
        if self.abinitio.batch_size < 10 * self.k:
            raise InputError(f"abinitio: batch_size {self.abinitio.batch_size} for {self.k} classes: "
                             f"expected at least {10 * self.k}")

    @property
    def steps(self) -> int:
        """Iterations in all: those at the initial resolution, then the marching ones."""
        return self.abinitio.start_iterations + self.abinitio.iterations

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class ClassAbinitioRecord:
    """One iteration: resolution, HEALPix order, minibatch size, class similarity, the
    minibatch's class shares ``(K,)``, the classes re-seeded, its mean best score (over the
    classes) and likelihood scale."""

    iteration: int
    resolution_angstrom: float
    healpix_order: int
    batch: int
    similarity: float
    class_shares: tuple[float, ...]
    reseeded: tuple[int, ...]
    mean_score: float
    likelihood_scale: float
    seconds: float

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, record: dict) -> ClassAbinitioRecord:
        values = {f.name: record[f.name] for f in fields(cls)}
        values["class_shares"], values["reseeded"] = tuple(values["class_shares"]), tuple(values["reseeded"])
        return cls(**values)


@dataclass(frozen=True)
class ClassAbinitioState:
    """Everything needed to continue after ``iteration`` finished iterations: every class's
    running sums ``(K, ...)`` and map ``(K, D, D, D)``, the class fractions ``(K,)`` and the
    history."""

    iteration: int
    data: np.ndarray
    weight: np.ndarray
    volumes: np.ndarray
    fractions: np.ndarray
    history: tuple[ClassAbinitioRecord, ...] = ()

    def to_arrays(self) -> dict[str, np.ndarray]:
        return state_arrays(self)

    @classmethod
    def from_arrays(cls, arrays, source: str = "") -> ClassAbinitioState:
        return state_from_arrays(cls, ClassAbinitioRecord, arrays, {"iteration": int})


def initial_class_abinitio_state(data: ParticleData, config: ClassAbinitioConfig) -> ClassAbinitioState:
    """Before the first iteration (whose K blobs start the classes)."""
    d, k = data.particles.box_size, config.k
    dp = config.abinitio.pad * d
    empty = np.zeros((k, dp, dp, dp // 2 + 1))
    return ClassAbinitioState(0, empty.astype(np.complex128), empty, np.zeros((k, d, d, d), np.float32),
                              np.full(k, 1.0 / k))


def _class_search(data: ParticleData, volumes: np.ndarray, indices: np.ndarray, resolution: float,
                  config: AbinitioConfig, inv_sigma2: np.ndarray, top_k: int, rng: np.random.Generator,
                  prior: np.ndarray) -> tuple[list[WeightedPoses], np.ndarray, np.ndarray, float, int]:
    """Every particle of ``indices`` against every class map: (its candidate poses per class,
    weighted by the common likelihood scale; the log evidence ``L`` ``(B, K)`` of its best
    pose per class at one amplitude per class (:func:`class_evidence`; ``prior`` ``(K,)``
    the class fractions its weights start from); the best score per class ``(B, K)``; that
    scale; the HEALPix order)."""
    found = [search_map(data, v, indices, resolution, config, inv_sigma2, top_k, rng) for v in volumes]
    beta = float(np.mean([f[2] for f in found]))
    poses = [WeightedPoses(f[0].rotations, f[0].origins_px, posterior_weights(f[1], beta)) for f in found]
    cross, energy = best_pose_terms(data, volumes, poses, indices, resolution, config, inv_sigma2)
    best = np.stack([f[1][:, 0] for f in found], axis=1)
    return poses, class_evidence(cross, energy, beta, prior), best, beta, found[0][3]


def best_pose_terms(data: ParticleData, volumes: np.ndarray, poses: list[WeightedPoses], indices: np.ndarray,
                    resolution: float, config: AbinitioConfig, inv_sigma2: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Each particle of ``indices`` against each class map at its best pose in that class, to
    ``resolution``: the whitened cross term ``Re sum x c y / sigma^2`` and the prediction's
    energy ``sum c^2 |y|^2 / sigma^2``, both ``(B, K)``."""
    d = data.particles.box_size
    freqs = frequency_set(d, min(d // 2, d * data.particles.pixel_size_angstrom / resolution), data.ndim)
    transforms = [prepare_transform(v, config.pad, min(0.5, (freqs.reach + 2) / d)) for v in volumes]
    cross, energy = np.zeros((len(indices), len(volumes))), np.zeros((len(indices), len(volumes)))
    for start in range(0, len(indices), config.chunk_size):
        rows = slice(start, start + config.chunk_size)
        chunk = data.prepare(indices[rows])
        terms = particle_terms(chunk.spectra, chunk.weights, inv_sigma2, freqs, chunk.norm_weights)
        for c, (p, transform) in enumerate(zip(poses, transforms)):
            y = project_set(transform, p.rotations[rows, :1], freqs)[:, 0]
            centred = terms.data * shift_phases(freqs, p.origins_px[rows, 0])
            cross[rows, c] = np.einsum("bp,bp->b", centred, np.conj(y)).real
            energy[rows, c] = np.einsum("bp,bp->b", terms.ctf2, np.abs(y) ** 2)
    return cross, energy


def class_evidence(cross: np.ndarray, energy: np.ndarray, beta: float, prior: np.ndarray,
                   rounds: int = 3) -> np.ndarray:
    """``L`` ``(B, K)``: :func:`~cryoalign.refinement.classes.class_log_evidence` of the
    cross terms and energies ``(B, K)`` at likelihood scale ``beta``, its per-class amplitude
    fitted over the particles weighted by their class posteriors, which start at ``prior``
    ``(K,)`` and are refined ``rounds`` times (a fixed point: the amplitude of a class is
    that of the particles it explains). One amplitude per class, not one per particle
    (``beta s^2 / 2``, the score being a normalised correlation): with that, a map of more
    particles is less noisy and wins every particle on that alone (measured on 2,400
    particles at SNR 0.05, 64 px: three classes collapsed into one, 98% of the held-out),
    and noise boxes, which no amplitude fits, find no class of their own. Measured against
    it, on the true maps of two different proteins at 32 px (18 Å): 60% of one protein's
    particles in its class here, 95% with per-particle amplitudes."""
    betas = np.full(len(cross), beta)
    ones = np.ones(len(cross), int)
    weights = np.tile(np.asarray(prior, np.float64), (len(cross), 1))
    for _ in range(rounds):
        evidence = class_log_evidence(cross, energy, betas, weights, ones)
        weights = class_posteriors(evidence, prior)
    return evidence


def class_abinitio_step(state: ClassAbinitioState, data: ParticleData, config: ClassAbinitioConfig,
                        inv_sigma2: np.ndarray) -> ClassAbinitioState:
    """Iteration ``state.iteration + 1`` (see the module docstring)."""
    t0 = time.perf_counter()
    ac = config.abinitio
    d, pixel = data.particles.box_size, data.particles.pixel_size_angstrom
    mask = particle_sphere(d, pixel, ac.diameter_angstrom)
    _, pool = held_out_split(len(data.particles), ac)
    it = state.iteration
    _, resolution, batch, memory = schedule(replace(ac, starts=1), it)
    rng = np.random.default_rng([ac.seed, 101, it])
    rconf = reconstruct_config(ac, d, pixel, resolution)
    sums = [Accumulator(state.data[c], state.weight[c], d, ac.pad, ac.threads) for c in range(config.k)]
    volumes = np.array(state.volumes)
    if it == 0:                                           # K random blobs from disjoint subsets
        subsets = np.array_split(rng.permutation(pool)[:min(len(pool), config.k * batch)], config.k)
        for c, idx in enumerate(subsets):
            idx = np.sort(idx)
            blob = WeightedPoses(_random_rotations(len(idx), rng)[:, None],
                                 np.zeros((len(idx), 1, data.ndim)), np.ones((len(idx), 1)))
            sums[c] = data.accumulate(idx, blob, rconf)
            volumes[c] = running_map(sums[c], resolution, mask, pixel, ac.symmetry)
    idx = np.sort(rng.choice(pool, min(batch, len(pool)), replace=False))
    poses, evidence, best, beta, order = _class_search(data, volumes, idx, resolution, ac, inv_sigma2,
                                                       ac.candidates, rng, state.fractions)
    similarity = similarity_at(it + 1, config.class_similarity, config.anneal_iterations)
    posteriors = class_posteriors(evidence, state.fractions, similarity)
    posteriors, moved = reseeded(posteriors, config.min_class_fraction, rng)
    shares = posteriors.mean(axis=0)
    fractions = memory * np.asarray(state.fractions) + (1 - memory) * shares
    size = 0
    new_sums = []
    for c in range(config.k):
        keep = posteriors[:, c] >= config.prune_posterior
        p = poses[c]
        weighted = WeightedPoses(p.rotations[keep], p.origins_px[keep],
                                 p.weights[keep] * posteriors[keep, c, None])
        new = (data.accumulate(idx[keep], weighted, rconf) if keep.any()
               else Accumulator.empty(d, ac.pad, ac.threads))
        new_sums.append(new)
        size = max(size, sums[c].data.shape[0], new.data.shape[0])
    for c in range(config.k):
        old, new = on_grid(sums[c], size), on_grid(new_sums[c], size)
        sums[c] = Accumulator(memory * old.data + new.data, memory * old.weight + new.weight, d, ac.pad,
                              ac.threads)
        volumes[c] = running_map(sums[c], resolution, mask, pixel, ac.symmetry)
    record = ClassAbinitioRecord(it + 1, resolution, order, len(idx), similarity,
                                 tuple(float(x) for x in shares), tuple(moved),
                                 float(np.mean(best.max(axis=1))), beta, time.perf_counter() - t0)
    return ClassAbinitioState(it + 1, np.stack([s.data for s in sums]), np.stack([s.weight for s in sums]),
                              volumes, fractions / fractions.sum(), state.history + (record,))


def _random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    return Rotation.random(n, random_state=rng).as_matrix()


def run_class_abinitio(data: ParticleData, config: ClassAbinitioConfig,
                       state: ClassAbinitioState | None = None, on_iteration=None,
                       progress=None, inv_sigma2: np.ndarray | None = None) -> ClassAbinitioState:
    """Run (or continue ``state``) to the last iteration; the maps are ``state.volumes``
    (``inv_sigma2``: the whitening, default the particles' mean power)."""
    state = initial_class_abinitio_state(data, config) if state is None else state
    inv_sigma2 = mean_power_whitening(data, config.abinitio.chunk_size) if inv_sigma2 is None else inv_sigma2
    while state.iteration < config.steps:
        state = class_abinitio_step(state, data, config, inv_sigma2)
        if on_iteration:
            on_iteration(state)
        if progress:
            progress(1)
    return state


@dataclass(frozen=True)
class ClassAssignment:
    """Particles against the final class maps: class posteriors ``(n, K)`` (similarity 0,
    the learnt class fractions), and in each class the best pose (rotations
    ``(n, K, 3, 3)``, origins ``(n, K, ndim)`` px), its score ``(n, K)`` and its weight
    among the class's candidates ``(n, K)``."""

    posteriors: np.ndarray
    rotations: np.ndarray
    origins_px: np.ndarray
    scores: np.ndarray
    top_weights: np.ndarray

    @property
    def best_class(self) -> np.ndarray:
        """``(n,)``, 0-based."""
        return np.argmax(self.posteriors, axis=1)


def assign_classes(data: ParticleData, state: ClassAbinitioState, config: ClassAbinitioConfig,
                   indices: np.ndarray, rng: np.random.Generator, inv_sigma2: np.ndarray) -> ClassAssignment:
    """:class:`ClassAssignment` of the particles ``indices`` (each searched over the whole
    grid against every class map at the run's last resolution, whitened by ``inv_sigma2``,
    :func:`~cryoalign.refinement.noise_model.mean_power_whitening`)."""
    ac = config.abinitio
    poses, evidence, best, _, _ = _class_search(data, state.volumes, indices,
                                                state.history[-1].resolution_angstrom, ac, inv_sigma2,
                                                ac.candidates, rng, state.fractions)
    return ClassAssignment(class_posteriors(evidence, state.fractions),
                           np.stack([p.rotations[:, 0] for p in poses], axis=1),
                           np.stack([p.origins_px[:, 0] for p in poses], axis=1), best,
                           np.stack([p.weights[:, 0] for p in poses], axis=1))


@dataclass(frozen=True)
class ClassScores:
    """The classes scored on the held-out particles: each one's share ``(K,)`` and member
    count (hard assignment), its members' signal test, whether it is labelled junk; and the
    noise boxes' best scores in each class ``(M, K)`` (the null of every junk test)."""

    shares: np.ndarray
    signals: tuple[SignalTest, ...]
    members: np.ndarray
    noise_scores: np.ndarray

    @property
    def junk(self) -> np.ndarray:
        """``(K,)`` bool: a class its held-out members fit no better than noise, or too few."""
        return np.array([m < MIN_MEMBERS or not s.structure_found
                         for m, s in zip(self.members, self.signals)])

    def to_dicts(self) -> list[dict]:
        return [{"class": c + 1, "held_out_share": float(self.shares[c]),
                 "held_out_members": int(self.members[c]), **asdict(self.signals[c]),
                 "junk": bool(self.junk[c])}
                for c in range(len(self.shares))]


def score_classes(data: ParticleData, state: ClassAbinitioState, config: ClassAbinitioConfig,
                  inv_sigma2: np.ndarray) -> ClassScores:
    """:class:`ClassScores` of the final maps (see the module docstring; seeded by the seed;
    ``inv_sigma2`` as :func:`assign_classes`)."""
    ac = config.abinitio
    held, _ = held_out_split(len(data.particles), ac)
    rng = np.random.default_rng([ac.seed, 103])
    assigned = assign_classes(data, state, config, held, rng, inv_sigma2)
    noise = noise_search_scores(data, state.volumes, held, state.history[-1].resolution_angstrom, ac,
                                inv_sigma2, rng)
    members = np.bincount(assigned.best_class, minlength=config.k)
    unscored = [SignalTest(float("nan"), float(np.mean(noise[:, c])), float("nan")) for c in range(config.k)]
    signals = tuple(compared_to_noise(assigned.scores[assigned.best_class == c, c], noise[:, c])
                    if members[c] >= 2 else unscored[c] for c in range(config.k))
    return ClassScores(members / len(held), signals, members, noise)


@dataclass(frozen=True)
class ParticleClasses:
    """Every particle's final class ``(n,)`` (0-based), whether it is junk ``(n,)`` and its
    best score over the classes that hold structure in units of the noise boxes' ``(n,)``."""

    best_class: np.ndarray
    junk: np.ndarray
    junk_z: np.ndarray


def particle_classes(assigned: ClassAssignment, scores: ClassScores, floor_z: float = JUNK_FLOOR_Z,
                     median_fraction: float = JUNK_MEDIAN_FRACTION) -> ParticleClasses:
    """:class:`ParticleClasses`: a particle whose most probable class is labelled junk is
    junk only if it also fails classify3d's test against the classes that hold structure
    (:func:`cryoalign.refinement.junk.junk_flags`: its best score there, in units of the noise
    boxes', below ``floor_z`` and below ``median_fraction`` of the median); one that passes
    goes to its most probable class among those. A junk class's map is a weak blob that
    also draws the faintest good images: by its label alone, 8.3% of the good particles of a
    2,400-image mixture were junk, 0.45% with the test (98% of the noise boxes and 84% of the
    NBD1 images still junk, against 99% and 99%; measured)."""
    structure = ~scores.junk
    if not structure.any():
        return ParticleClasses(assigned.best_class, np.ones(len(assigned.best_class), bool),
                               np.full(len(assigned.best_class), np.nan))
    z = null_z(assigned.scores[:, structure].max(axis=1), scores.noise_scores[:, structure].max(axis=1))
    in_junk_class = scores.junk[assigned.best_class]
    junk = in_junk_class & junk_flags(z, floor_z, median_fraction)
    best_structure = np.flatnonzero(structure)[np.argmax(assigned.posteriors[:, structure], axis=1)]
    return ParticleClasses(np.where(in_junk_class & ~junk, best_structure, assigned.best_class), junk, z)

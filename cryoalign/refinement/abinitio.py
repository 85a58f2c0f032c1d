"""Ab initio: an initial map from the particles alone, by minibatch EM with frequency marching.

The method is cryoSPARC's (Punjani et al. 2017) in its expectation-maximisation form
(online EM on the reconstruction's sufficient statistics, Cappé & Moulines 2009) rather
than a gradient step: each iteration takes a random minibatch of particles, searches every
particle over the whole HEALPix grid against the current map at the current resolution,
keeps its ``candidates`` best poses with their posterior weights (the GEMM kernel of the
global search, :func:`cryoalign.align.search.global_search`), inserts them, and blends the
minibatch's Fourier sums into the running ones, ``S <- memory * S + S_batch``; the map is
their Wiener-floored ratio, low-passed to the current resolution and masked by the
particle's sphere. A start is a reconstruction of a random subset at random poses (a
featureless blob that differs from start to start); ``starts`` of them run
``start_iterations`` at the initial resolution, and the one whose map best explains the
held-out particles (mean best score) goes on, marching to ``max_resolution_angstrom`` while
the minibatch grows. The angular step follows the resolution (the finest HEALPix order
whose step is at least ``resolution / radius``), the origin step too (resolution / 4,
between 1 and 2 px).

Every random draw is seeded by ``(seed, start, iteration)``, so a run continued from any
step (:class:`AbinitioState`) repeats the uninterrupted one. The map's hand is arbitrary
(projections cannot tell it): ``cryoalign hand`` decides it against a reference.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, fields, replace
from typing import Callable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from cryoalign.align.scoring import particle_terms, shift_phases
from cryoalign.align.search import global_search
from cryoalign.errors import InputError
from cryoalign.fourier.filters import lowpass, particle_sphere
from cryoalign.fourier.slicing import prepare_transform
from cryoalign.geometry.symmetry import point_group
from cryoalign.reconstruct.backproject import Accumulator, on_grid, reconstruct_map, symmetrised
from cryoalign.reconstruct.pipeline import ReconstructConfig
from cryoalign.refinement.calibration import likelihood_scale
from cryoalign.refinement.config import RefineConfig
from cryoalign.refinement.estep import global_grid, posterior_weights
from cryoalign.refinement.noise_model import mean_power_whitening
from cryoalign.refinement.origins import input_origins_px
from cryoalign.refinement.particle_data import ParticleData
from cryoalign.types import WeightedPoses


@dataclass(frozen=True)
class AbinitioConfig:
    """Options of an ab initio run (see the module docstring; units in the names).

    ``batch_size`` particles per iteration at first, growing linearly to
    ``max_batch_size`` over the first two thirds of the ``iterations`` after the starts,
    while the resolution marches (linearly in 1/d) from ``initial_resolution_angstrom`` to
    ``max_resolution_angstrom``. ``held_out`` particles never enter a minibatch: they score
    the starts. ``candidates``: poses per particle inserted with their posterior weights.
    ``memory``: the weight of the running sums at each iteration after the starts (0.5
    during them). ``symmetry``: a point group (RELION's names and axes): each search covers
    its asymmetric unit and each map is symmetrised (the sums before the division), so the
    model comes out with its symmetry axes where ``refine --sym`` expects them."""

    diameter_angstrom: float = 160.0
    seed: int = 0
    initial_resolution_angstrom: float = 40.0
    max_resolution_angstrom: float = 15.0
    starts: int = 3
    start_iterations: int = 8
    iterations: int = 18
    batch_size: int = 300
    max_batch_size: int = 700
    held_out: int = 100
    candidates: int = 10
    max_shift_px: float = 4.0
    memory: float = 0.7
    apply_ctf: bool = True
    chunk_size: int = 128
    threads: int = 1
    pad: int = 2
    kernel: str = "numpy"
    symmetry: str = "C1"

    def __post_init__(self) -> None:
        object.__setattr__(self, "symmetry", point_group(self.symmetry).name)   # refuses unknown ones
        checks = {"diameter_angstrom": self.diameter_angstrom > 0,
                  "initial_resolution_angstrom": self.initial_resolution_angstrom > 0,
                  "max_resolution_angstrom":
                      0 < self.max_resolution_angstrom <= self.initial_resolution_angstrom,
                  "starts": self.starts >= 1, "start_iterations": self.start_iterations >= 1,
                  "iterations": self.iterations >= 1, "batch_size": self.batch_size >= 10,
                  "max_batch_size": self.max_batch_size >= self.batch_size,
                  "held_out": self.held_out >= 10, "candidates": self.candidates >= 1,
                  "max_shift_px": self.max_shift_px >= 0, "memory": 0 <= self.memory < 1,
                  "chunk_size": self.chunk_size >= 1, "threads": self.threads >= 1}
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise InputError(f"abinitio option {bad[0]}={getattr(self, bad[0])!r} is out of range")
        if self.kernel not in ("numpy", "jax"):
            raise InputError(f"abinitio option kernel={self.kernel!r}: expected 'numpy' or 'jax'")

    @classmethod
    def from_refine(cls, refine: RefineConfig, subtomograms: bool = False, base: AbinitioConfig | None = None,
                    **changes) -> AbinitioConfig:
        """``base`` (default: the defaults, :meth:`for_subtomograms`' for 3D data) with every
        field the refinement's ``refine`` also has (diameter, seed, origin range, CTF use,
        chunk, threads, padding, kernel, symmetry) taken from it, by name, then ``changes``."""
        if base is None:
            base = cls.for_subtomograms() if subtomograms else cls()
        shared = {f.name for f in fields(cls)} & {f.name for f in fields(RefineConfig)}
        return replace(base, **{name: getattr(refine, name) for name in shared}, **changes)

    @classmethod
    def for_subtomograms(cls, **changes) -> AbinitioConfig:
        """The defaults for subtomograms (:data:`SUBTOMOGRAM_ABINITIO_DEFAULTS`), with ``changes``."""
        return cls(**{**SUBTOMOGRAM_ABINITIO_DEFAULTS, **changes})

    @property
    def steps(self) -> int:
        """Iterations in all: each start's, then the chosen start's."""
        return self.starts * self.start_iterations + self.iterations

    def to_dict(self) -> dict:
        return asdict(self)


#: Where subtomograms differ from the single-particle defaults: a subtomogram holds every
#: view of its particle outside the wedge, so a few hundred of them fix the map that
#: thousands of images do. Smaller minibatches (100 -> 200) and held-out set (50) suit
#: the few hundred of a typical tomogram's set; two starts of six iterations and twelve
#: iterations to 20 Å (a start for refinement, which low-passes it to 40 Å); three
#: candidates per particle (each 3D insertion costs a padded volume); the origin search of
#: ``sta`` (+-2 px); no 2D CTF (the Fourier weights carry the wedge and any 3D CTF).
SUBTOMOGRAM_ABINITIO_DEFAULTS = {"starts": 2, "start_iterations": 6, "iterations": 12,
                                 "max_resolution_angstrom": 20.0, "batch_size": 100,
                                 "max_batch_size": 200, "held_out": 50, "candidates": 3,
                                 "max_shift_px": 2.0, "apply_ctf": False}


@dataclass(frozen=True)
class AbinitioRecord:
    """One ab initio iteration: which start (``-1``: the chosen one, going on), at what
    resolution, HEALPix order and minibatch size; the minibatch's mean best score and
    likelihood scale; the start's held-out score when it was its last iteration."""

    iteration: int
    start: int
    resolution_angstrom: float
    healpix_order: int
    batch: int
    mean_score: float
    likelihood_scale: float
    held_out_score: float | None
    seconds: float

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, record: dict) -> AbinitioRecord:
        return cls(**{f.name: record[f.name] for f in fields(cls)})


@dataclass(frozen=True)
class AbinitioState:
    """Everything needed to continue after ``iteration`` finished iterations: the running
    sums and map of the start in progress (or of the chosen one), the best start so far
    (its index, held-out score, sums and map; ``-1`` before any start is scored), and
    the history."""

    iteration: int
    data: np.ndarray                # running sums of the current start (Accumulator.data)
    weight: np.ndarray
    volume: np.ndarray              # (D, D, D) its current map
    best_start: int
    best_score: float
    best_data: np.ndarray
    best_weight: np.ndarray
    best_volume: np.ndarray
    history: tuple[AbinitioRecord, ...] = ()

    def to_arrays(self) -> dict[str, np.ndarray]:
        return state_arrays(self)

    @classmethod
    def from_arrays(cls, arrays, source: str = "") -> AbinitioState:
        return state_from_arrays(cls, AbinitioRecord, arrays,
                                 {"iteration": int, "best_start": int, "best_score": float})


def state_arrays(state) -> dict[str, np.ndarray]:
    """An ab initio state (a dataclass with a ``history`` of records) as ``.npz`` arrays:
    every field but the history as an array, the history as JSON."""
    out = {f.name: np.asarray(getattr(state, f.name)) for f in fields(state) if f.name != "history"}
    out["history_json"] = np.asarray(json.dumps([r.to_dict() for r in state.history]))
    return out


def state_from_arrays(cls, record, arrays, scalars: dict):
    """The state of class ``cls`` from :func:`state_arrays`' arrays; ``scalars``: the fields
    to convert back (name -> type); ``record``: the history's record class (``from_dict``)."""
    values = {f.name: (scalars[f.name](arrays[f.name]) if f.name in scalars else arrays[f.name])
              for f in fields(cls) if f.name != "history"}
    history = tuple(record.from_dict(r) for r in json.loads(str(arrays["history_json"])))
    return cls(**values, history=history)


def healpix_order_for(resolution_angstrom: float, diameter_angstrom: float) -> int:
    """The finest HEALPix order (1 to 3) whose step is at least the angle that
    ``resolution_angstrom`` subtends at the particle's radius."""
    step = np.degrees(resolution_angstrom / (0.5 * diameter_angstrom))
    return int(np.clip(np.floor(np.log2(60.0 / step)), 1, 3))


def schedule(config: AbinitioConfig, iteration: int) -> tuple[int, float, int, float]:
    """(start, resolution Å, minibatch size, memory) of 0-based ``iteration``; start ``-1``
    is the chosen start going on."""
    per_start = config.start_iterations
    if iteration < config.starts * per_start:
        return iteration // per_start, config.initial_resolution_angstrom, config.batch_size, 0.5
    i = iteration - config.starts * per_start
    progress = min(1.0, i / max(1.0, (2 * config.iterations) / 3))
    inverse = (1 / config.initial_resolution_angstrom
               + progress * (1 / config.max_resolution_angstrom - 1 / config.initial_resolution_angstrom))
    batch = int(round(config.batch_size + progress * (config.max_batch_size - config.batch_size)))
    return -1, 1.0 / inverse, batch, config.memory


def search_map(data: ParticleData, volume: np.ndarray, indices: np.ndarray, resolution: float,
               config: AbinitioConfig, inv_sigma2: np.ndarray, top_k: int,
               rng: np.random.Generator) -> tuple[WeightedPoses, np.ndarray, float, int]:
    """Every particle of ``indices`` over the whole grid against ``volume`` at
    ``resolution``, its origins within ``config.max_shift_px`` of those in the STAR: (its
    ``top_k`` poses with posterior weights, their scores ``(B, top_k)``, best first, the
    likelihood scale, the HEALPix order). The grid is the refinement's global pass
    (:func:`cryoalign.refinement.estep.global_grid`) at ab initio's steps: the HEALPix order
    of :func:`healpix_order_for`, origins every ``resolution / 4`` (1-2 px)."""
    particles = data.particles
    d, pixel = particles.box_size, particles.pixel_size_angstrom
    order = healpix_order_for(resolution, config.diameter_angstrom)
    transform = prepare_transform(volume, config.pad)
    radius = min(d // 2, d * pixel / resolution)
    origin_step = float(np.clip(resolution / (4 * pixel), 1.0, 2.0))
    freqs, grid, block, shifts = global_grid(data.ndim, d, transform, order, radius, config.max_shift_px,
                                             origin_step, config.symmetry)
    centres = input_origins_px(particles, data.ndim)
    found = []
    for start in range(0, len(indices), config.chunk_size):
        idx = indices[start:start + config.chunk_size]
        chunk = data.prepare(idx)
        terms = particle_terms(chunk.spectra, chunk.weights, inv_sigma2, freqs, chunk.norm_weights)
        est = global_search(terms.recentred(shift_phases(freqs, centres[idx])), grid, block, shifts, freqs,
                            top_k=min(top_k, len(grid)), kernel=config.kernel)
        found.append((est.rotations, centres[idx, None, :] + est.origins_px, est.scores))
    rotations, origins, scores = (np.concatenate(x) for x in zip(*found))
    sample = slice(0, min(len(indices), data.noise_sample))
    beta = likelihood_scale(data, transform, freqs, inv_sigma2, rotations[sample, 0], indices[sample], rng)
    return WeightedPoses(rotations, origins, posterior_weights(scores, beta)), scores, beta, order


def running_map(acc: Accumulator, resolution: float, mask: np.ndarray, pixel: float,
                symmetry: str) -> np.ndarray:
    """The running sums' map, symmetrised under ``symmetry``, low-passed to ``resolution``
    and masked."""
    symmetric = symmetrised(acc, point_group(symmetry).operators)
    return (lowpass(reconstruct_map(symmetric), resolution, pixel) * mask).astype(np.float32)


def reconstruct_config(config: AbinitioConfig, box: int, pixel: float,
                       resolution: float) -> ReconstructConfig:
    """The insertion's options at ``resolution`` (Å): out to it and two shells more."""
    return ReconstructConfig(apply_ctf=config.apply_ctf, pad=config.pad, threads=config.threads,
                             chunk_size=config.chunk_size,
                             max_frequency=min(0.5, pixel / resolution + 2.0 / box), kernel=config.kernel)


def held_out_split(n: int, config: AbinitioConfig) -> tuple[np.ndarray, np.ndarray]:
    """(held-out particles, the pool minibatches are drawn from), fixed by the seed."""
    if n < config.held_out + config.batch_size:
        raise InputError(f"abinitio: {n} particles: expected at least held_out + batch_size = "
                         f"{config.held_out + config.batch_size}")
    order = np.random.default_rng([config.seed, 7]).permutation(n)
    return np.sort(order[:config.held_out]), np.sort(order[config.held_out:])


def initial_abinitio_state(data: ParticleData, config: AbinitioConfig) -> AbinitioState:
    """Before the first iteration: nothing yet (the first start's blob is made by its
    first iteration)."""
    d = data.particles.box_size
    dp = config.pad * d
    empty = np.zeros((dp, dp, dp // 2 + 1))
    volume = np.zeros((d, d, d), np.float32)
    return AbinitioState(0, empty.astype(np.complex128), empty, volume, -1, -np.inf,
                         empty.astype(np.complex128), empty, volume)


def abinitio_step(state: AbinitioState, data: ParticleData, config: AbinitioConfig,
                  inv_sigma2: np.ndarray) -> AbinitioState:
    """Iteration ``state.iteration + 1`` (see the module docstring)."""
    t0 = time.perf_counter()
    particles = data.particles
    d, pixel = particles.box_size, particles.pixel_size_angstrom
    mask = particle_sphere(d, pixel, config.diameter_angstrom)
    held, pool = held_out_split(len(particles), config)
    it = state.iteration
    start, resolution, batch, memory = schedule(config, it)
    rng = np.random.default_rng([config.seed, start + 1, it])
    rconf = reconstruct_config(config, d, pixel, resolution)
    acc = Accumulator(state.data, state.weight, d, config.pad, config.threads)
    volume = state.volume
    if start >= 0 and it % config.start_iterations == 0:          # a new start: a random blob
        idx = np.sort(rng.choice(pool, batch, replace=False))
        blob = WeightedPoses(Rotation.random(batch, random_state=rng).as_matrix()[:, None],
                             np.zeros((batch, 1, data.ndim)), np.ones((batch, 1)))
        acc = data.accumulate(idx, blob, rconf)
        volume = running_map(acc, resolution, mask, pixel, config.symmetry)
    if start < 0 and state.best_start >= 0 and it == config.starts * config.start_iterations:
        acc = Accumulator(state.best_data, state.best_weight, d, config.pad, config.threads)  # chosen start
        volume = state.best_volume
    idx = np.sort(rng.choice(pool, min(batch, len(pool)), replace=False))
    poses, scores, beta, order = search_map(data, volume, idx, resolution, config, inv_sigma2,
                                            config.candidates, rng)
    new = data.accumulate(idx, poses, rconf)          # raw sums (over threads), blended
    size = max(acc.data.shape[0], new.data.shape[0])  # the grid grows with the resolution
    acc, new = on_grid(acc, size), on_grid(new, size)
    acc = Accumulator(memory * acc.data + new.data, memory * acc.weight + new.weight, d, config.pad,
                      config.threads)
    volume = running_map(acc, resolution, mask, pixel, config.symmetry)
    held_score = None
    best_state = (state.best_start, state.best_score, state.best_data, state.best_weight, state.best_volume)
    if start >= 0 and (it + 1) % config.start_iterations == 0:     # the start's last iteration
        _, held_scores, _, _ = search_map(data, volume, held, resolution, config, inv_sigma2, 1, rng)
        held_score = float(np.mean(held_scores))
        if held_score > state.best_score:
            best_state = (start, held_score, acc.data, acc.weight, volume)
    record = AbinitioRecord(it + 1, start, resolution, order, len(idx), float(np.mean(scores[:, 0])), beta,
                            held_score, time.perf_counter() - t0)
    return AbinitioState(it + 1, acc.data, acc.weight, volume, *best_state,
                         history=state.history + (record,))


def run_abinitio(data: ParticleData, config: AbinitioConfig, state: AbinitioState | None = None,
                 on_iteration: Callable[[AbinitioState], None] | None = None,
                 progress: Callable[[int], None] | None = None) -> AbinitioState:
    """Run (or continue ``state``) to the last iteration; the map is ``state.volume``."""
    state = initial_abinitio_state(data, config) if state is None else state
    inv_sigma2 = mean_power_whitening(data, config.chunk_size)
    while state.iteration < config.steps:
        state = abinitio_step(state, data, config, inv_sigma2)
        if on_iteration:
            on_iteration(state)
        if progress:
            progress(1)
    return state


@dataclass(frozen=True)
class SignalTest:
    """Whether the map explains the particles better than noise: the held-out particles'
    mean best score against it, that of as many noise boxes with the particles' noise
    spectrum, masks and CTFs searched the same way, and their difference in standard
    errors ``z``. A map that the data support has ``z`` in the tens (22 for 1,000 particles
    at SNR 0.05); pure noise gives about 1."""

    data_score: float
    noise_score: float
    z: float

    #: ``z`` below this: no structure found (5 standard errors)
    THRESHOLD = 5.0

    @property
    def structure_found(self) -> bool:
        return self.z >= self.THRESHOLD


def noise_search_scores(data: ParticleData, volumes: Sequence[np.ndarray] | np.ndarray, indices: np.ndarray,
                        resolution: float, config: AbinitioConfig, inv_sigma2: np.ndarray,
                        rng: np.random.Generator) -> np.ndarray:
    """Best scores ``(n, K)`` of ``n = len(indices)`` noise boxes with the particles' noise
    spectrum (``inv_sigma2``), box ``i`` searched as :func:`search_map` searches particle
    ``indices[i]`` (its mask, CTF and origin) against each of the ``K`` ``volumes``."""
    import copy

    from cryoalign.refinement.calibration import noise_like_particles
    boxes = noise_like_particles(data.particles.box_size, data.ndim, data.mask, inv_sigma2, len(indices), rng)
    row = {int(i): k for k, i in enumerate(indices)}
    noise = copy.copy(data)
    noise.load = lambda idx: boxes[[row[int(i)] for i in idx]]
    return np.stack([search_map(noise, v, indices, resolution, config, inv_sigma2, 1, rng)[1][:, 0]
                     for v in volumes], axis=1)


def compared_to_noise(data_scores: np.ndarray, noise_scores: np.ndarray) -> SignalTest:
    """:class:`SignalTest` of particles' best scores ``(n,)`` against noise boxes' ``(m,)``."""
    error = np.sqrt(np.var(data_scores) / len(data_scores) + np.var(noise_scores) / len(noise_scores))
    return SignalTest(float(np.mean(data_scores)), float(np.mean(noise_scores)),
                      float((np.mean(data_scores) - np.mean(noise_scores)) / max(error, 1e-12)))


def signal_test(data: ParticleData, volume: np.ndarray, config: AbinitioConfig,
                resolution_angstrom: float) -> SignalTest:
    """:class:`SignalTest` of ``volume`` at ``resolution_angstrom`` on the held-out particles
    (seeded by ``config.seed``)."""
    held, _ = held_out_split(len(data.particles), config)
    inv_sigma2 = mean_power_whitening(data, config.chunk_size)
    rng = np.random.default_rng([config.seed, 11])
    real = search_map(data, volume, held, resolution_angstrom, config, inv_sigma2, 1, rng)[1][:, 0]
    return compared_to_noise(real, noise_search_scores(data, [volume], held, resolution_angstrom, config,
                                                       inv_sigma2, rng)[:, 0])


def with_options(config: AbinitioConfig, **changes) -> AbinitioConfig:
    """``config`` with ``changes``; an unknown name is an :class:`InputError`."""
    unknown = sorted(set(changes) - {f.name for f in fields(AbinitioConfig)})
    if unknown:
        raise InputError(f"abinitio option {unknown[0]}: expected one of AbinitioConfig's fields")
    return replace(config, **changes)

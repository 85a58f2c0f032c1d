"""Reference-free 2D classification: EM over K classes x in-plane rotations x origins.

As RELION's Class2D (``ml_optimiser.cpp``), with its anchors (T = 2, psi step 6 degrees,
origins 5 px at 1 px, 25 iterations):

- **Start.** Each class is the CTF-corrected average of a random subset of the particles
  (each particle in one class, drawn with the recorded seed), at the origins they came with.
- **E-step.** The Gaussian log-likelihood of every image under every class's prediction
  (:mod:`cryoalign.align.class_search`), whitened by the noise power per shell, scored out
  to the current resolution only. A coarse grid (twice the psi and origin steps; origins
  about each particle's current origin, the STAR's origins first, as refine's) is scored
  in one GEMM per chunk; each class's posterior is the log-sum-exp over its cells times its
  prior ``pi_k``; for the particle's most probable classes the best cell is refined on the
  fine grid (psi step, origin step). A Gaussian prior of the offset range holds the origins
  near those the particles came with.
- **M-step.** Each particle goes into each of its most probable classes (posterior at
  least ``MIN_POSTERIOR``, at most ``MAX_CLASSES_PER_PARTICLE``, renormalised), at its
  refined pose in that class: re-centred, CTF-weighted and turned into the class's frame.
  The class is the Wiener average ``sum w c X / (sum w c^2 + sigma^2 / (T tau^2))`` with
  ``tau^2`` the class's signal power per shell (measured from the same sums), masked by the
  particle's disc. ``pi_k`` are the soft class sizes; the noise power per shell is
  re-estimated from the residuals at the best poses.
- **Inactive classes** (soft size below ``inactivity_threshold / K`` of the particles,
  RELION's ``--class_inactivity_threshold``) are re-seeded from a random half of the largest
  class's particles, which splits it.
- **Resolution.** The scored radius follows the classes' spectral SNR
  ``T tau^2 sum c^2 / sigma^2`` (pooled by class size): the last shell where it is >= 1,
  plus ``MARGIN_SHELLS`` (RELION's current image size follows the same rule).

Pure functions on arrays; the particles come through a
:class:`~cryoalign.refinement.particle_data.SingleParticleData`.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from cryoalign.align.class_search import class_evidence, refine_cells
from cryoalign.align.inplane import rotate_images, rotated_spectra
from cryoalign.align.scoring import (
    frequency_set,
    particle_terms,
    reference_block,
    shift_phases,
    shifted_particles,
)
from cryoalign.align.search import shift_grid
from cryoalign.errors import InputError
from cryoalign.fourier.filters import particle_sphere
from cryoalign.fourier.frequencies import shell_index
from cryoalign.fourier.transforms import irfft_centered, rfft_centered, shifted_real
from cryoalign.optics.ctf import ctf_2d, insertion_ctf
from cryoalign.refinement.noise_model import mean_power_whitening
from cryoalign.refinement.origins import input_origins_px
from cryoalign.refinement.particle_data import SingleParticleData

#: A particle goes into at most this many classes in the M-step, each with posterior >= this.
MAX_CLASSES_PER_PARTICLE = 3
MIN_POSTERIOR = 0.01
#: Shells scored beyond the last with spectral SNR >= 1, and the fewest scored.
MARGIN_SHELLS = 3
MIN_RADIUS_SHELLS = 5


@dataclass(frozen=True)
class Classify2DConfig:
    """Options of a 2D classification. ``n_classes`` K (1..200); ``diameter_angstrom``: the
    particle's disc (images and class averages are masked by it); steps and ranges as
    RELION's ``--psi_step``, ``--offset_range``, ``--offset_step`` (px); ``tau2_fudge`` T."""

    n_classes: int
    diameter_angstrom: float
    max_iter: int = 25
    seed: int = 0
    threads: int = 2
    psi_step_deg: float = 6.0
    offset_range_px: float = 5.0
    offset_step_px: float = 1.0
    tau2_fudge: float = 2.0
    inactivity_threshold: float = 0.1
    chunk_size: int = 256
    apply_ctf: bool = True

    def __post_init__(self) -> None:
        checks = [("n_classes", 1 <= self.n_classes <= 200, "an integer from 1 to 200"),
                  ("max_iter", self.max_iter >= 1, ">= 1"),
                  ("psi_step_deg", 0 < self.psi_step_deg <= 45, "in (0, 45] degrees"),
                  ("offset_step_px", self.offset_step_px > 0, "> 0 px"),
                  ("offset_range_px", self.offset_range_px >= 0, ">= 0 px"),
                  ("diameter_angstrom", self.diameter_angstrom > 0, "> 0 Å"),
                  ("tau2_fudge", self.tau2_fudge > 0, "> 0")]
        for name, ok, expected in checks:
            if not ok:
                raise InputError(f"{name} = {getattr(self, name)}: expected {expected}")

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def fine_rotations(self) -> int:
        """Rotations of the fine psi grid (even: the coarse grid takes every other one)."""
        n = int(np.ceil(360.0 / self.psi_step_deg - 1e-9))
        return n + n % 2


@dataclass(frozen=True)
class Classify2DState:
    """After ``iteration``: the class averages ``(K, D, D)`` (CTF-corrected, masked), their
    priors ``(K,)``, the noise model ``1/sigma^2`` ``(D//2 + 1,)``, the scored radius
    (shells), and per particle its class (0-based), psi (degrees), RELION origin (px,
    ``(N, 2)``), ``max_probability`` (RELION's rlnMaxValueProbDistribution, on the coarse
    grid) and the class's posterior; ``history``: one record (dict) per iteration."""

    iteration: int
    classes: np.ndarray
    class_prior: np.ndarray
    inv_sigma2: np.ndarray
    radius_shells: float
    class_number: np.ndarray
    psi_deg: np.ndarray
    origins_px: np.ndarray
    max_probability: np.ndarray
    class_posterior: np.ndarray
    history: tuple[dict, ...] = field(default=())

    def to_arrays(self) -> dict[str, np.ndarray]:
        arrays = {k: np.asarray(v) for k, v in self.__dict__.items() if k != "history"}
        arrays["history"] = np.array(json.dumps(list(self.history)))
        return arrays

    @classmethod
    def from_arrays(cls, arrays, source: str = "") -> Classify2DState:
        values = {k: arrays[k] for k in cls.__dataclass_fields__ if k != "history"}
        values["iteration"] = int(values["iteration"])
        values["radius_shells"] = float(values["radius_shells"])
        return cls(**values, history=tuple(json.loads(str(arrays["history"]))))


@dataclass
class ClassSums:
    """The M-step's sums per class: ``data`` ``(K, D, D)`` real-space sum of the weighted,
    aligned, CTF-multiplied images; ``weight`` ``(K, D, D//2 + 1)`` ``sum w c^2`` in the
    class frame; ``size`` ``(K,)`` summed weights."""

    data: np.ndarray
    weight: np.ndarray
    size: np.ndarray

    @staticmethod
    def empty(k: int, d: int) -> ClassSums:
        return ClassSums(np.zeros((k, d, d)), np.zeros((k, d, d // 2 + 1)), np.zeros(k))


def accumulate(sums: ClassSums, data: SingleParticleData, indices: np.ndarray, cls: np.ndarray,
               psi_deg: np.ndarray, origins_px: np.ndarray, weights: np.ndarray,
               spectra: np.ndarray | None = None, ctf_grid: np.ndarray | None = None) -> None:
    """Add samples ``j`` (particle ``indices[j]`` into class ``cls[j]`` at ``psi_deg[j]``,
    RELION origin ``origins_px[j]`` (px), weight ``weights[j]``) to ``sums``: each image
    re-centred (translated by its origin), multiplied by its CTF (as RELION inserts it:
    :func:`~cryoalign.optics.ctf.insertion_ctf`), turned into the class frame; its ``c^2``
    is the CTF with the defocus angle turned by ``psi``. ``spectra``, ``ctf_grid``: the
    particles' prepared spectra and their CTFs ``(J, D, D//2 + 1)`` (default: made here)."""
    p, d = data.particles, data.particles.box_size
    if spectra is None:
        spectra = data.prepare(indices).spectra
    ctf = p.ctf.take(indices)
    flags = [None if f is None else np.asarray(f)[indices]
             for f in (p.ctf_phase_flipped, p.ctf_premultiplied)]
    if data.apply_ctf:
        grid = ctf_2d(ctf, d, p.pixel_size_angstrom) if ctf_grid is None else ctf_grid
        factor = insertion_ctf(grid, *flags)[0]
        turned = replace(ctf, defocus_angle_deg=ctf.defocus_angle_deg + psi_deg)
        weight = insertion_ctf(ctf_2d(turned, d, p.pixel_size_angstrom), *flags)[1]
    else:
        factor, weight = None, np.ones((len(indices), d, d // 2 + 1), np.float32)
    images = rotate_images(shifted_real(spectra, origins_px, factor), psi_deg)
    spread = np.zeros((len(sums.size), len(indices)), np.float32)     # class x sample weights
    spread[cls, np.arange(len(indices))] = weights
    sums.data += (spread @ images.reshape(len(indices), -1)).reshape(sums.data.shape)
    sums.weight += (spread @ weight.reshape(len(indices), -1)).reshape(sums.weight.shape)
    sums.size += spread.sum(axis=1)


def class_averages(sums: ClassSums, inv_sigma2: np.ndarray, tau2_fudge: float, mask: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The Wiener class averages ``(K, D, D)`` (masked) and their spectral SNR per shell
    ``(K, D//2 + 1)`` (``T tau^2 <sum w c^2> / sigma^2``; ``tau^2`` from the sums:
    ``(<|S|^2> - sigma^2 <W>) / <W^2>`` per shell, at least 0)."""
    k, d = sums.data.shape[:2]
    shells = shell_index((d, d))
    n = d // 2 + 1
    keep = shells < n
    sigma2 = 1.0 / np.asarray(inv_sigma2, np.float64)
    corner = np.minimum(shells, n - 1)          # past Nyquist (the corners): Nyquist's values
    s = rfft_centered(sums.data, 2)
    w = sums.weight
    classes = np.zeros((k, d, d), np.float32)
    ssnr = np.zeros((k, n))
    for i in range(k):
        def mean(values, i=i):
            return (np.bincount(shells[keep], values[keep], minlength=n)
                    / np.maximum(np.bincount(shells[keep], minlength=n), 1))
        signal = mean(np.abs(s[i]) ** 2 - sigma2[corner] * w[i])
        tau2 = np.maximum(signal / np.maximum(mean(w[i] ** 2), 1e-30), 0)
        ssnr[i] = tau2_fudge * tau2 * mean(w[i]) / sigma2
        with np.errstate(divide="ignore"):
            prior = np.where(tau2[corner] > 0, sigma2[corner] / (tau2_fudge * tau2[corner]), np.inf)
        spectrum = np.where(np.isfinite(prior), s[i] / (w[i] + prior), 0)
        classes[i] = irfft_centered(spectrum, (d, d)) * mask
    return classes, ssnr


def scored_radius(ssnr: np.ndarray, sizes: np.ndarray, box_size: int) -> tuple[float, int]:
    """(the next scored radius in shells, the resolution shell): the last shell before the
    size-weighted mean spectral SNR first drops below 1, plus ``MARGIN_SHELLS``, within
    ``MIN_RADIUS_SHELLS .. D/2 - 1``."""
    share = np.asarray(sizes, np.float64) / max(float(np.sum(sizes)), 1e-30)
    pooled = share @ ssnr
    below = np.nonzero(pooled[1:] < 1.0)[0]
    shell = int(below[0]) if below.size else len(pooled) - 1
    return float(np.clip(shell + MARGIN_SHELLS, MIN_RADIUS_SHELLS, box_size // 2 - 1)), shell


def _reseed(sums: ClassSums, data: SingleParticleData, config: Classify2DConfig, state_arrays: dict,
            rng: np.random.Generator) -> list[int]:
    """Re-seed the inactive classes of ``sums`` (in place) from random halves of the largest
    class's particles at their poses; return the classes re-seeded (0-based)."""
    n, k = len(data.particles), config.n_classes
    inactive = [i for i in np.argsort(sums.size) if sums.size[i] < config.inactivity_threshold * n / k]
    done = []
    cls = state_arrays["class_number"]
    for i in inactive:
        largest = int(np.argmax(sums.size))
        members = np.flatnonzero(cls == largest)
        if largest == i or len(members) < 2:
            break
        half = np.sort(rng.choice(members, len(members) // 2, replace=False))
        sums.data[i] = 0
        sums.weight[i] = 0
        sums.size[i] = 0
        for start in range(0, len(half), config.chunk_size):
            idx = half[start:start + config.chunk_size]
            accumulate(sums, data, idx, np.full(len(idx), i), state_arrays["psi_deg"][idx],
                       state_arrays["origins_px"][idx], np.ones(len(idx)))
        cls[half] = i
        sums.size[largest] -= sums.size[i]
        done.append(int(i))
    return done


def initial_state(data: SingleParticleData, config: Classify2DConfig) -> Classify2DState:
    """Iteration 0: every particle in one random class (seeded), the classes their averages
    at the particles' own origins; the noise model from the particles' mean power."""
    p = data.particles
    n, k, d = len(p), config.n_classes, p.box_size
    if n < k:
        raise InputError(f"particles: {n}: expected at least as many as the classes ({k})")
    rng = np.random.default_rng(config.seed)
    cls = rng.permutation(np.arange(n) % k)
    inv_sigma2 = mean_power_whitening(data, config.chunk_size)
    origins = input_origins_px(p, 2)
    sums = ClassSums.empty(k, d)
    for start in range(0, n, config.chunk_size):
        idx = np.arange(start, min(n, start + config.chunk_size))
        accumulate(sums, data, idx, cls[idx], np.zeros(len(idx)), origins[idx], np.ones(len(idx)))
    mask = particle_sphere(d, p.pixel_size_angstrom, config.diameter_angstrom, ndim=2)
    classes, ssnr = class_averages(sums, inv_sigma2, config.tau2_fudge, mask)
    radius, _ = scored_radius(ssnr, sums.size, d)
    return Classify2DState(0, classes, sums.size / n, inv_sigma2, radius, cls, np.zeros(n), origins,
                           np.zeros(n), np.ones(n))


def _noise_sums(spectra: np.ndarray, ctf: np.ndarray | None, freqs, phases: np.ndarray,
                predicted: np.ndarray, shells: np.ndarray, n: int) -> np.ndarray:
    """``(4, n)`` per-shell sums for the residual noise power (as
    :func:`~cryoalign.refinement.noise_model.residual_whitening`): ``|X|^2`` over the whole
    grid, and over the scored points ``|X|^2``, ``Re conj(X) c Y``, ``|c Y|^2``."""
    b = len(spectra)
    power = np.abs(spectra.reshape(b, -1)) ** 2
    out = np.zeros((4, n))
    out[0] = np.bincount(shells.ravel(), power.sum(0), minlength=n)[:n]
    x = spectra.reshape(b, -1)[:, freqs.flat_index] * phases
    cy = predicted if ctf is None else ctf.reshape(b, -1)[:, freqs.flat_index] * predicted
    for row, values in ((1, np.abs(x) ** 2), (2, (np.conj(x) * cy).real), (3, np.abs(cy) ** 2)):
        out[row] = np.bincount(freqs.shell, values.sum(0), minlength=n)[:n]
    return out


def _noise_model(sums: np.ndarray, counts: np.ndarray, freq_counts: np.ndarray) -> np.ndarray:
    """``1/sigma^2`` per shell: the residual after the per-shell scale of the prediction on
    the scored shells, the particles' power beyond them."""
    total, xx, xy, yy = sums
    fitted = np.divide(xy ** 2, yy, out=np.zeros(len(xx)), where=yy > 0)
    scored = freq_counts > 0
    sigma2 = np.where(scored, (xx - fitted) / np.maximum(freq_counts, 1), total / np.maximum(counts, 1))
    sigma2 = np.maximum(sigma2, 1e-12 * sigma2.max())
    return 1.0 / sigma2


def iterate(data: SingleParticleData, config: Classify2DConfig, state: Classify2DState,
            progress=None) -> Classify2DState:
    """One EM iteration (see the module docstring); ``progress(n)`` is told of each chunk."""
    t0 = time.perf_counter()
    p = data.particles
    n, k, d = len(p), config.n_classes, p.box_size
    rng = np.random.default_rng([config.seed, state.iteration + 1])
    freqs = frequency_set(d, state.radius_shells)
    r_fine = config.fine_rotations
    angles = np.arange(r_fine) * (360.0 / r_fine)
    refs = rotated_spectra(state.classes, angles, freqs.points)                  # (K, R, P)
    block = reference_block(refs[:, ::2].reshape(k * (r_fine // 2), -1))
    offsets = shift_grid(config.offset_range_px, 2 * config.offset_step_px)     # coarse, relative
    sigma_offset = max(config.offset_range_px, config.offset_step_px)
    log_prior = np.log(np.maximum(state.class_prior, 1e-30))
    inputs = input_origins_px(p, 2)
    shells = shell_index((d, d))
    n_shells = d // 2 + 1
    out = {"class_number": np.empty(n, np.int64), "psi_deg": np.empty(n),
           "origins_px": np.empty((n, 2)), "max_probability": np.empty(n),
           "class_posterior": np.empty(n)}
    sums = ClassSums.empty(k, d)
    noise = np.zeros((4, n_shells))
    for start in range(0, n, config.chunk_size):
        idx = np.arange(start, min(n, start + config.chunk_size))
        b = len(idx)
        chunk = data.prepare(idx)
        ctf_grid = None if chunk.weights is None else ctf_2d(p.ctf.take(idx), d, p.pixel_size_angstrom)
        terms = particle_terms(chunk.spectra, chunk.weights, state.inv_sigma2, freqs)
        centre = state.origins_px[idx]
        terms = terms.recentred(shift_phases(freqs, centre))
        cross = block.stacked @ shifted_particles(terms, shift_phases(freqs, offsets)).T
        norms = block.power @ terms.ctf2.T
        prior_from = centre - inputs[idx]
        log_offset = -np.sum((prior_from[:, None, :] + offsets[None]) ** 2, axis=2) / (2 * sigma_offset ** 2)
        evidence = class_evidence(cross, norms, k, log_prior, log_offset)
        del cross
        total = np.logaddexp.reduce(evidence.log_evidence, axis=1)
        posterior = np.exp(evidence.log_evidence - total[:, None])
        order = np.argsort(-posterior, axis=1)[:, :MAX_CLASSES_PER_PARTICLE]
        keep = np.take_along_axis(posterior, order, 1) >= MIN_POSTERIOR
        keep[:, 0] = True
        rows_b, rows_j = np.nonzero(keep)
        rows_k = order[rows_b, rows_j]
        cell = evidence.best_cell[rows_b, rows_k]
        refined = refine_cells(terms.data, terms.ctf2, freqs.points, refs, rows_b, rows_k,
                               2 * (cell // len(offsets)), offsets[cell % len(offsets)],
                               config.offset_step_px, log_prior, prior_from, sigma_offset)
        weights = posterior[rows_b, rows_k]
        weights = weights / np.bincount(rows_b, weights, minlength=b)[rows_b]
        psi = angles[refined.rotation]
        origins = centre[rows_b] + refined.offset_px
        accumulate(sums, data, idx[rows_b], rows_k, psi, origins, weights, chunk.spectra[rows_b],
                   None if ctf_grid is None else ctf_grid[rows_b])
        first = rows_j == 0
        out["class_number"][idx] = rows_k[first]
        out["psi_deg"][idx] = psi[first]
        out["origins_px"][idx] = origins[first]
        out["class_posterior"][idx] = posterior[np.arange(b), rows_k[first]]
        out["max_probability"][idx] = np.exp(evidence.top - total)
        best_refs = refs[rows_k[first], refined.rotation[first]]
        noise += _noise_sums(chunk.spectra, chunk.weights, freqs, shift_phases(freqs, origins[first]),
                             best_refs, shells, n_shells)
        if progress:
            progress(b)
    reseeded = _reseed(sums, data, config, out, rng)
    mask = particle_sphere(d, p.pixel_size_angstrom, config.diameter_angstrom, ndim=2)
    inv_sigma2 = _noise_model(noise, n * np.bincount(shells.ravel(), minlength=n_shells)[:n_shells],
                              n * np.bincount(freqs.shell, minlength=n_shells)[:n_shells])
    classes, ssnr = class_averages(sums, inv_sigma2, config.tau2_fudge, mask)
    radius, resolution_shell = scored_radius(ssnr, sums.size, d)
    changed = float(np.mean(out["class_number"] != state.class_number)) if state.iteration else 1.0
    record = {"iteration": state.iteration + 1, "class_sizes": sums.size.round(3).tolist(),
              "class_counts": np.bincount(out["class_number"], minlength=k).tolist(),
              "fraction_changed_class": changed, "reseeded_classes": [c + 1 for c in reseeded],
              "scored_radius_shells": state.radius_shells,
              "resolution_angstrom": d * p.pixel_size_angstrom / max(resolution_shell, 1),
              "mean_max_probability": float(np.mean(out["max_probability"])),
              "seconds": time.perf_counter() - t0}
    return Classify2DState(state.iteration + 1, classes, np.maximum(sums.size, 1e-9) / n, inv_sigma2, radius,
                           history=state.history + (record,), **out)


def run_classify2d(data: SingleParticleData, config: Classify2DConfig, state: Classify2DState | None = None,
                   checkpoint=None, progress=None) -> Classify2DState:
    """Classify ``data`` from ``state`` (default :func:`initial_state`) to
    ``config.max_iter`` iterations; ``checkpoint(state)`` after each, ``progress(n)`` per
    chunk of particles."""
    import numba
    numba.set_num_threads(max(1, min(config.threads, numba.config.NUMBA_NUM_THREADS)))  # type: ignore[attr-defined]
    state = initial_state(data, config) if state is None else state
    while state.iteration < config.max_iter:
        state = iterate(data, config, state, progress)
        if checkpoint:
            checkpoint(state)
    return state

"""``cryoalign.refine`` / ``cryoalign.sta``: a refinement from files or arrays, in memory or
into a run folder.

Inputs are checked before any heavy work. Without ``out`` the run stays in memory (a
notebook's use): nothing is written, and the :class:`RefineResult` holds the maps, the
refined particles, the FSC and the history. With ``out`` the run folder
(:mod:`cryoalign.io.rundir`) is claimed, every iteration is checkpointed atomically with
its maps, particles STAR (poses, origins, scores, ``rlnRandomSubset``), FSC,
``metrics.json``, plots and report, and ``resume=True`` continues from the last finished
iteration.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cryoalign import __version__
from cryoalign.errors import InputError
from cryoalign.io.fsc_table import read_fsc_csv, write_fsc_csv
from cryoalign.io.mrc import read_map, write_map
from cryoalign.io.relion import (
    check_particle_files,
    read_particles,
    write_particles,
)
from cryoalign.io.relion_write import ANGULAR_SIGMA, MODE_SIGMA, ORIGIN_SIGMA, OTHER_MODE
from cryoalign.io.rundir import RunDirectory, load_state, save_state, write_json
from cryoalign.io.tomograms import Tilts, particle_tilts, tilts_record
from cryoalign.reconstruct.pipeline import check_usable
from cryoalign.refinement.backend import Backend
from cryoalign.refinement.config import RefineConfig
from cryoalign.refinement.iteration import ProgressFactory, check_start_poses, initial_state, with_poses
from cryoalign.refinement.memory import chunk_size_for_budget
from cryoalign.refinement.particle_data import ParticleData
from cryoalign.refinement.schedule import (
    describe_resolution,
    gold_standard_resolution,
    insertion_limited,
    run_iterations,
    status,
)
from cryoalign.refinement.state import IterationMaps, IterationRecord, RefineState, history_to_json
from cryoalign.runs.inputs import (
    PathLike,
    check_diameter,
    input_identity,
    particle_data,
    read_solvent_mask,
    read_volume,
)
from cryoalign.types import FSCCurve, ParticleSet

if TYPE_CHECKING:
    from cryoalign.refinement.abinitio import SignalTest

UNFILTERED_HALVES = ("half1_unfil.mrc", "half2_unfil.mrc")   # RELION's run_half1_class001_unfil.mrc


@dataclass(frozen=True)
class RefineResult:
    """What a refinement delivers.

    ``map`` ``(D, D, D)``: both halves combined, Wiener-filtered by their FSC and masked;
    ``half_maps`` ``(2, D, D, D)``: each half filtered and masked (the next references);
    ``half_fsc``: FSC of the raw half maps inside the particle's sphere; ``particles``:
    the input particles with the refined poses, origins, half sets (``rlnRandomSubset``)
    and scores (``rlnCryoalignScore``); ``history``: one record per iteration;
    ``status``: ``"converged"`` or ``"max_iter"``; ``out``: the run folder (``None``: in
    memory); ``unfiltered_half_maps`` ``(2, D, D, D)``: the halves unfiltered and
    unmasked (but for the box's inscribed sphere), what ``cryoalign postprocess`` takes."""

    map: np.ndarray
    half_maps: np.ndarray
    half_fsc: FSCCurve
    particles: ParticleSet
    history: tuple[IterationRecord, ...]
    status: str
    config: RefineConfig
    out: Path | None = None
    solvent_mask: np.ndarray | None = None
    unfiltered_half_maps: np.ndarray | None = None

    @property
    def resolution_angstrom(self) -> float | None:
        """The gold-standard half-map FSC 0.143 resolution (Å) of the last iteration."""
        return gold_standard_resolution(self.history)

    @property
    def resolution_is_bound(self) -> bool:
        """Whether :attr:`resolution_angstrom` is only where the last iteration stopped
        inserting (:func:`~cryoalign.refinement.schedule.insertion_limited`; e.g. a run
        stopped by ``max_iter``): a bound, not a measurement."""
        return insertion_limited(self.half_fsc)

    @property
    def pixel_size_angstrom(self) -> float:
        return self.particles.pixel_size_angstrom

    @property
    def iterations(self) -> int:
        return len(self.history)


#: The particle columns a refinement sets beside the poses (write_particles' stale-column rule).
SET_COLUMNS = ("rlnCryoalignScore", ANGULAR_SIGMA, ORIGIN_SIGMA, OTHER_MODE, MODE_SIGMA)


def refined_particles(particles: ParticleSet, state: RefineState) -> ParticleSet:
    """The particles with the state's poses and scores; their image names stay relative to
    the input STAR's folder, so writing them elsewhere re-expresses the names from there."""
    posed = with_poses(particles, state)
    extra = dict(posed.extra, rlnCryoalignScore=state.scores)
    if len(state.pose_sigmas):
        extra[ANGULAR_SIGMA] = state.pose_sigmas[:, 0]
        extra[ORIGIN_SIGMA] = state.pose_sigmas[:, 1] * particles.pixel_size_angstrom
        extra[OTHER_MODE] = state.pose_sigmas[:, 2]
        if state.pose_sigmas.shape[1] > 3:            # a checkpoint from before the mode's own
            extra[MODE_SIGMA] = state.pose_sigmas[:, 3]
    return posed.replace(extra=extra)


def checked_particles(source: ParticleSet | PathLike, dimensionality: int, config: RefineConfig,
               images: np.ndarray | None, ctf_flags: tuple[bool, bool] = (False, False)
               ) -> tuple[ParticleSet, str]:
    """The particles (read from a STAR path, or given) checked for this refinement (their
    image files are checked once the reference is); ``ctf_flags`` (phase-flipped,
    premultiplied) declares every image so (:meth:`~cryoalign.types.ParticleSet.with_ctf_flags`)."""
    particles = source if isinstance(source, ParticleSet) else read_particles(source)
    name = "particles" if isinstance(source, ParticleSet) else str(source)
    particles = particles.with_ctf_flags(*ctf_flags, source=name)
    if particles.dimensionality != dimensionality:
        other = "`cryoalign sta`" if particles.dimensionality == 3 else "`cryoalign refine`"
        raise InputError(f"{name}: rlnImageDimensionality {particles.dimensionality}: "
                         f"expected {dimensionality} (these particles are for {other})")
    check_usable(particles, config.seed, config.apply_ctf, name)
    try:
        check_start_poses(particles, config)
    except InputError as err:
        raise InputError(f"{name}: {err}") from None
    if images is not None and images.shape != (len(particles),) + (particles.box_size,) * dimensionality:
        raise InputError(f"images: shape {images.shape}: expected {len(particles)} boxes of "
                         f"{particles.box_size} px in {dimensionality}D")
    return particles, name


def _write_iteration(folder: Path, state: RefineState, maps: IterationMaps, particles: ParticleSet) -> None:
    pixel = particles.pixel_size_angstrom
    save_state(folder / "state.npz", state)
    write_map(folder / "map.mrc", maps.full, pixel)
    write_map(folder / "half1.mrc", maps.half1, pixel)
    write_map(folder / "half2.mrc", maps.half2, pixel)
    if maps.solvent_mask is not None:
        write_map(folder / "mask.mrc", maps.solvent_mask, pixel)
    if maps.unfiltered is not None:
        for h, volume in zip(UNFILTERED_HALVES, maps.unfiltered):
            write_map(folder / h, volume, pixel)
    write_fsc_csv(folder / "fsc.csv", {"half maps": maps.half_fsc})
    write_particles(folder / "particles.star", refined_particles(particles, state),
                    refined_columns=SET_COLUMNS)


def resolution_record(history: tuple[IterationRecord, ...], half_fsc: FSCCurve | None) -> dict:
    """``metrics.json``'s ``resolution``: the gold-standard figure, whether it is bounded by
    the insertion radius (:func:`~cryoalign.refinement.schedule.insertion_limited`) and the
    sentence saying so."""
    bound = half_fsc is not None and insertion_limited(half_fsc)
    return {"gold_standard_angstrom": gold_standard_resolution(history), "insertion_limited": bound,
            "summary": describe_resolution(history, half_fsc)}


def _write_summary(run: RunDirectory, state: RefineState, particles: ParticleSet,
                   config: RefineConfig, half_fsc: FSCCurve | None) -> None:
    """The top-level particles.star and metrics.json of the state's iteration (with
    :func:`resolution_record` of its ``half_fsc``)."""
    write_particles(run.path / "particles.star", refined_particles(particles, state),
                    refined_columns=SET_COLUMNS)
    write_json(run.path / "metrics.json", {"seed": config.seed, "config": config.to_dict(),
                                           "iterations": history_to_json(state.history),
                                           "resolution": resolution_record(state.history, half_fsc)})


def describe_pose_sigmas(angular_deg: np.ndarray, origin_angstrom: np.ndarray,
                         other_mode: np.ndarray | None = None) -> str:
    """One line on the final iteration's pose sigmas (:mod:`cryoalign.validate.calibration`)
    and, given, the other-mode probabilities."""
    from cryoalign.validate.calibration import predicted_median
    line = (f"pose sigmas: median {np.median(angular_deg):.2f}° per axis (predicted median error "
            f"{predicted_median(angular_deg, 3):.2f}°; {np.mean(angular_deg > 5):.1%} over 5°), origins "
            f"{np.median(origin_angstrom):.2f} Å (predicted median error "
            f"{predicted_median(origin_angstrom, 2):.2f} Å)")
    if other_mode is not None and np.isfinite(other_mode).any():
        q = other_mode[np.isfinite(other_mode)]
        line += (f"; other modes: {np.mean(q):.1%} of the mass, {np.mean(q > 0.5):.1%} of the particles "
                 "more likely in one")
    return line


def _plots(run: RunDirectory, state: RefineState, maps: IterationMaps) -> None:
    """The run's PNG plots (each written atomically), then its report."""
    from cryoalign.io.mrc import atomic_target
    from cryoalign.plotting.fsc import fsc_figure
    from cryoalign.plotting.maps import central_slices_png
    from cryoalign.plotting.refine import angular_distribution_figure, coverage_figure, progress_figure
    from cryoalign.report.html import write_report
    figures = {"fsc.png": fsc_figure({"half maps": maps.half_fsc}, title=f"iteration {state.iteration}"),
               "angular_distribution.png": angular_distribution_figure(state.rotations),
               "pose_change.png": progress_figure(state.history),
               "coverage.png": coverage_figure(maps.coverage,
                                               title=f"Fourier coverage, iteration {state.iteration}")}
    if len(state.pose_sigmas):
        from cryoalign.plotting.calibration import sigma_histogram_figure
        figures["pose_sigmas.png"] = sigma_histogram_figure(state.pose_sigmas[:, 0])
    for name, figure in figures.items():
        with atomic_target(run.path / name) as tmp:
            figure.savefig(tmp, dpi=150, format="png")
    central_slices_png(maps.full, run.path / "central_slices.png", f"map, iteration {state.iteration}")
    write_report(run.path)                     # report.html: after the plots it shows


class _LoggedRun(RunDirectory):
    def log(self, line: str) -> None:
        super().log(line)
        logging.getLogger("cryoalign.refine").info(line)


def _maps_from_folder(run: RunDirectory) -> IterationMaps:
    """A finished run's delivered maps, read back (a resumed run with nothing left to do)."""
    maps = {name: read_map(run.path / f"{name}.mrc")[0] for name in ("map", "half1", "half2")}
    mask = run.path / "mask.mrc"
    unfiltered = [run.path / h for h in UNFILTERED_HALVES]
    return IterationMaps(maps["map"], maps["half1"], maps["half2"],
                         read_fsc_csv(run.path / "fsc.csv")["half maps"], np.zeros(0),
                         read_map(mask)[0] if mask.exists() else None,
                         np.stack([read_map(u)[0] for u in unfiltered])
                         if all(u.exists() for u in unfiltered) else None)


def _run(particles_source: ParticleSet | PathLike, reference, out: PathLike | None,
         config: RefineConfig, dimensionality: int, *, resume: bool = False,
         progress: ProgressFactory | None = None, backend: Backend | None = None,
         memory_budget_bytes: float | None = None, solvent_mask=None,
         images: np.ndarray | None = None, wedge_aware: bool = True, tilts: Tilts | None = None,
         tilts_source: str = "", weights: np.ndarray | None = None,
         reference_weight=None, skip_signal_test: bool = False,
         ctf_flags: tuple[bool, bool] = (False, False)) -> RefineResult:
    particles, particles_name = checked_particles(particles_source, dimensionality, config, images, ctf_flags)
    d, pixel = particles.box_size, particles.pixel_size_angstrom
    defaults = RefineConfig() if dimensionality == 2 else RefineConfig.for_subtomograms()
    check_diameter(config.diameter_angstrom, d, pixel, particles_name,
                   config.diameter_angstrom == defaults.diameter_angstrom)
    reference_name = str(reference) if isinstance(reference, (str, Path)) else "reference"
    boxes = "the particles'"
    volume = (None if reference is None else
              read_volume(reference, "the starting map", d, reference_name, boxes, pixel)[0])
    if images is None:
        check_particle_files(particles)     # every file, image number, box, pixel size, value
    if memory_budget_bytes is not None:
        config = replace(config, chunk_size=chunk_size_for_budget(memory_budget_bytes, config, d, pixel,
                                                                  dimensionality))
    weight = (None if reference_weight is None else
              read_volume(reference_weight, "a Fourier weight, zero frequency at D//2", d,
                           str(reference_weight) if isinstance(reference_weight, (str, Path))
                           else "reference weight", boxes, pixel)[0])
    mask = read_solvent_mask(solvent_mask, d, boxes, pixel)
    per_particle = None if tilts is None else particle_tilts(particles, tilts, tilts_source)
    data = particle_data(particles, config, wedge_aware, per_particle, images, weights)

    def subset(indices: np.ndarray) -> ParticleData:
        """The data of the particles ``indices`` alone (each half's ab initio)."""
        return particle_data(particles.take(indices), config, wedge_aware,
                             None if per_particle is None else [per_particle[i] for i in indices],
                             None if images is None else images[indices],
                             None if weights is None else weights[indices])

    def signal_line() -> str:
        """The given reference's signal test (refused when it fails), as a run.log line."""
        if skip_signal_test:
            return "signal test of the reference skipped (skip_signal_test, --skip-signal-test)"
        assert volume is not None
        return "signal test of the reference: " + check_reference_signal(data, volume, config,
                                                                          reference_name)

    if out is None:
        if volume is None:
            volume = abinitio_start_map(data, None, config, inputs={}, progress=progress, subset=subset)
        else:
            signal_line()
        state = initial_state(data, volume, config, weight)
        state, maps = run_iterations(state, data, config, progress, backend, mask)
        assert maps is not None                  # a new state always has an iteration to run
        return _result(state, maps, particles, config, None)
    run = _LoggedRun(out)             # run.log lines also to the logger (--verbose)
    inputs = {"particles": input_identity(particles_source),
              "reference": "abinitio/" if reference is None else input_identity(reference),
              "wedges": "weights" if weights is not None else tilts_record(tilts, tilts_source),
              "reference_weight": input_identity(reference_weight),
              "solvent_mask": input_identity(solvent_mask)}
    if images is not None:
        inputs["images"] = input_identity(images)
    identity = {"inputs": inputs, "config": dict(config.to_dict(), wedge_aware=wedge_aware),
                "seed": config.seed, "cryoalign_version": __version__, "command": sys.argv}
    signal = None
    if volume is not None and not resume:
        # a new run's signal test comes before its folder is claimed (a refusal writes
        # nothing), after the folder is known to be free (a taken one is refused first)
        if run.path.exists() and any(run.path.iterdir()):
            run.start(identity, resume)             # raises: the folder holds a run or files
        signal = signal_line()
    done = run.start(identity, resume)
    if done:
        state = load_state(run.iteration_dir(done) / "state.npz")
        fsc_file = run.path / "fsc.csv"
        _write_summary(run, state, particles, config,    # in case the kill came just after `latest`
                       read_fsc_csv(fsc_file)["half maps"] if fsc_file.exists() else None)
        run.log(f"continuing after iteration {done}")
    else:
        if volume is not None and signal is None:
            signal = signal_line()                  # --continue of a run with no iteration yet
        if volume is None:
            run.log("no reference: an ab initio map from the particles (abinitio/), low-passed to "
                    f"{config.start_lowpass_angstrom:g} Å for both halves")
            volume = abinitio_start_map(data, run.path / "abinitio", config, inputs, progress, subset,
                                        run.log)
        state = initial_state(data, volume, config, weight)
        run.log(f"cryoalign {__version__}: {len(particles)} particles, box {d}, {pixel} Å/px, "
                f"seed {config.seed}")
        if config.start_lowpass_angstrom < config.initial_lowpass_angstrom:
            run.log(f"starting reference low-passed to {config.start_lowpass_angstrom:.3g} Å, not "
                    f"--ini-lowpass {config.initial_lowpass_angstrom:g} Å: a quarter of the "
                    f"{config.diameter_angstrom:g}-Å diameter, so that it still holds the orientation")
        if signal is not None:
            run.log(signal)
    if memory_budget_bytes is not None:
        run.log(f"memory budget {memory_budget_bytes / 2 ** 30:.2f} GiB: chunks of "
                f"{config.chunk_size} particles")
    if backend is not None:
        run.log(f"E-step and M-step on {backend.describe()}")

    def checkpoint(new: RefineState, maps: IterationMaps) -> None:
        # particles.star names its stacks relative to its own folder: written at each level
        run.commit_iteration(new.iteration, lambda folder: _write_iteration(folder, new, maps, particles),
                             keep_in_iteration=("state.npz", "particles.star"))
        _write_summary(run, new, particles, config, maps.half_fsc)
        h = new.history[-1]
        run.log(f"iteration {new.iteration}: {h.search}; resolution {h.resolution_angstrom:.2f} Å; "
                f"median pose change {h.median_angular_change_deg}; {h.seconds:.1f} s")
        if len(new.pose_sigmas):
            run.log(describe_pose_sigmas(new.pose_sigmas[:, 0],
                                         new.pose_sigmas[:, 1] * particles.pixel_size_angstrom,
                                         new.pose_sigmas[:, 2]))
        _plots(run, new, maps)                  # after the log line, which the report shows

    state, maps = run_iterations(state, data, config, progress, backend, mask, checkpoint, run.log)
    maps = maps if maps is not None else _maps_from_folder(run)
    run.log(f"finished after iteration {state.iteration}: "
            f"{describe_resolution(state.history, maps.half_fsc)}")
    if (run.path / "report.html").exists():
        from cryoalign.report.html import write_report
        write_report(run.path)                    # its log tail now ends with "finished"
    return _result(state, maps, particles, config, run.path)


#: The given reference's signal test scores this many particles at most (and as many noise
#: boxes): enough for z in the tens on data that support a map (17 for 300 particles at SNR
#: 0.02 and 32 px), at a fraction of one global iteration's time.
SIGNAL_TEST_PARTICLES = 300
#: Fewer particles than this and the signal test cannot run (10 scored, 10 spare).
SIGNAL_TEST_MIN_PARTICLES = 20


def reference_signal_test(data: ParticleData, reference: np.ndarray, config: RefineConfig) -> SignalTest:
    """:class:`~cryoalign.refinement.abinitio.SignalTest` of a given starting ``reference``:
    up to :data:`SIGNAL_TEST_PARTICLES` particles (a seeded random subset; the reference is
    independent of them, so any may be used) and as many noise boxes with their noise
    spectrum, masks and CTFs are each searched over the whole grid against the reference as
    the first iteration sees it (low-passed to ``config.start_lowpass_angstrom`` and
    masked by the particle's sphere), origins within ``config.max_shift_px`` of the STAR's; ``z``
    compares their mean best scores. Refuses fewer than :data:`SIGNAL_TEST_MIN_PARTICLES`."""
    from cryoalign.fourier.filters import lowpass
    from cryoalign.refinement.abinitio import AbinitioConfig, signal_test
    from cryoalign.refinement.iteration import particle_mask
    n = len(data.particles)
    if n < SIGNAL_TEST_MIN_PARTICLES:
        raise InputError(f"{n} particles: the reference's signal test needs at least "
                         f"{SIGNAL_TEST_MIN_PARTICLES}; pass skip_signal_test=True "
                         "(--skip-signal-test) to refine them without it")
    d, pixel = data.particles.box_size, data.particles.pixel_size_angstrom
    resolution = max(config.start_lowpass_angstrom, 2.0 * pixel)
    start = lowpass(reference, resolution, pixel) * particle_mask(d, pixel, config)
    held = min(n - 10, SIGNAL_TEST_PARTICLES)
    test_config = AbinitioConfig.from_refine(config, initial_resolution_angstrom=resolution,
                                             max_resolution_angstrom=resolution, held_out=held, batch_size=10,
                                             max_batch_size=10)
    return signal_test(data, start, test_config, resolution)


def check_reference_signal(data: ParticleData, reference: np.ndarray, config: RefineConfig,
                           name: str) -> str:
    """Refuse a starting reference the particles fit no better than noise
    (:func:`reference_signal_test`): refining noise against a shared start reports a
    gold-standard FSC of its own (about 29 Å at 32 px, 6 Å/px, measured). Returns the
    passed test's line."""
    from cryoalign.runs.abinitio_run import describe_signal
    signal = reference_signal_test(data, reference, config)
    line = f"{name}: {describe_signal(signal).replace('held-out particles', 'particles')}"
    if not signal.structure_found:
        raise InputError(f"{line}; a refinement would fit noise to the reference and report a "
                         "resolution the data do not support. Check the particles (centred? the "
                         "right --diameter, pixel size, CTF?) and the reference, or pass "
                         "--skip-signal-test to refine anyway")
    return line


def abinitio_start_map(data: ParticleData, out: Path | None, config: RefineConfig, inputs: dict,
                       progress: ProgressFactory | None,
                       subset: Callable[[np.ndarray], ParticleData] | None = None,
                       log: Callable[[str], None] | None = None) -> np.ndarray:
    """The starting map of a run without a reference, from ab initio runs
    (:func:`cryoalign.runs.abinitio_run.abinitio_from_data`, with the subtomogram defaults
    for 3D data) with every option they share with the refinement taken from ``config``
    (:meth:`~cryoalign.refinement.abinitio.AbinitioConfig.from_refine`: diameter, seed, CTF
    use, origin range around the STAR's origins...); continued if ``out`` holds them.

    With ``config.abinitio_agreement_angstrom`` (and ``subset``: the data of some of the
    particles), one run on each half of the particles (the refinement's own split, into
    ``out/half1`` and ``out/half2``): the two maps, aligned (rotation, shift, hand), must
    agree to that FSC 0.5 resolution, and their mean is the start
    (:func:`cryoalign.validate.agreement.map_agreement`). Otherwise one run on all the
    particles. A map that explains its particles no better than noise is refused
    (:class:`~cryoalign.refinement.abinitio.SignalTest`), and so are two that disagree: a
    blob of the right size beats noise boxes too."""
    from cryoalign.reconstruct.pipeline import half_subsets
    from cryoalign.refinement.abinitio import AbinitioConfig
    from cryoalign.runs.abinitio_run import abinitio_from_data, describe_signal
    from cryoalign.validate.agreement import map_agreement
    abinitio_config = AbinitioConfig.from_refine(config, subtomograms=data.ndim == 3)

    def one_run(run_data: ParticleData, folder: Path | None, what: str) -> np.ndarray:
        resume = folder is not None and (folder / "run.json").exists()
        result = abinitio_from_data(run_data, folder, abinitio_config, inputs, resume, progress)
        if not result.signal.structure_found:
            # refining noise against a shared start only returns the start ("Einstein from
            # noise"), with a gold-standard FSC the data do not support: refuse instead
            where = "" if folder is None else f" ({folder})"
            raise InputError(f"ab initio{where}{what}: {describe_signal(result.signal)}; a refinement "
                             "from it would fit noise to its own start. Check the particles (centred? "
                             "the right --diameter?) or give --reference")
        return result.map

    threshold = config.abinitio_agreement_angstrom
    halves = half_subsets(data.particles, config.seed)
    least = abinitio_config.held_out + abinitio_config.batch_size
    if subset is None or threshold <= 0:
        return one_run(data, out, "")
    if min(np.sum(halves == 1), np.sum(halves == 2)) < least:
        if log is not None:
            log(f"ab initio agreement not checked: a half of {min(np.sum(halves == 1), np.sum(halves == 2))} "
                f"particles is too few for its own ab initio run (at least {least}); one run on all")
        return one_run(data, out, "")
    maps = [one_run(subset(np.flatnonzero(halves == h)), None if out is None else out / f"half{h}",
                    f" of half {h}") for h in (1, 2)]
    agreement = map_agreement(maps[0], maps[1], data.particles.pixel_size_angstrom)
    line = (f"ab initio maps of the two halves agree to {agreement.resolution_angstrom:.1f} Å (FSC 0.5, "
            f"after alignment{', mirrored' if agreement.mirrored else ''}; required: {threshold:g} Å)")
    if agreement.resolution_angstrom > threshold:
        raise InputError(f"{line}: the particles do not determine one structure at this noise level, and "
                         "a map refined from either would be confident and wrong. More particles, or "
                         "--reference (a map from elsewhere), or --abinitio-agreement 0 to refine anyway")
    if log is not None:
        log(line)
    return 0.5 * (maps[0] + agreement.aligned)


def _result(state: RefineState, maps: IterationMaps, particles: ParticleSet, config: RefineConfig,
            out: Path | None) -> RefineResult:
    return RefineResult(map=maps.full, half_maps=np.stack([maps.half1, maps.half2]),
                        half_fsc=maps.half_fsc, particles=refined_particles(particles, state),
                        history=state.history, status=status(state, config), config=config, out=out,
                        solvent_mask=maps.solvent_mask, unfiltered_half_maps=maps.unfiltered)


def _config(config: RefineConfig | None, defaults: RefineConfig, options: dict) -> RefineConfig:
    base = defaults if config is None else config
    unknown = sorted(set(options) - {f.name for f in fields(RefineConfig)})
    if unknown:
        raise InputError(f"refine option {unknown[0]}: expected one of RefineConfig's fields")
    return replace(base, **options)


def refine(particles: ParticleSet | PathLike, reference: np.ndarray | PathLike | None = None,
           out: PathLike | None = None, *, config: RefineConfig | None = None,
           images: np.ndarray | None = None, resume: bool = False,
           progress: ProgressFactory | None = None, backend: Backend | None = None,
           memory_budget_bytes: float | None = None, solvent_mask: np.ndarray | PathLike | None = None,
           skip_signal_test: bool = False, phase_flipped: bool = False, ctf_premultiplied: bool = False,
           **options) -> RefineResult:
    """Refine single-particle poses and the map (gold-standard halves) until converged.

    ``particles``: a RELION particles STAR (path) or a :class:`~cryoalign.types.ParticleSet`;
    ``reference``: the starting map, an MRC path or a ``(D, D, D)`` array (low-passed to
    ``config.initial_lowpass_angstrom`` first); ``None``: an ab initio map from the particles
    (:func:`cryoalign.runs.abinitio_run.abinitio`, in ``out/abinitio/`` with a run folder),
    low-passed to ``config.initial_lowpass_angstrom`` (40 Å: coarse enough that the noise of
    the particles it came from does not reach both halves). ``images`` ``(N, D, D)``: the particle images
    in memory (default: read from the files the STAR names). ``out``: a run folder to write
    and checkpoint (``None``: in memory, nothing written); ``resume`` continues the run in
    it. ``config`` (default :class:`~cryoalign.refinement.config.RefineConfig`) with
    ``options`` replacing its fields, e.g. ``max_iter=4``. ``backend`` runs the E-step and
    M-step tasks (:func:`~cryoalign.refinement.backend.make_backend`; ``None``: in process;
    not part of the run's identity). ``memory_budget_bytes`` sizes the chunks to it
    (:mod:`cryoalign.refinement.memory`). ``solvent_mask`` (values in [0, 1]) masks the
    references in place of the dynamic mask. ``phase_flipped`` / ``ctf_premultiplied``
    declare every image phase-flipped / CTF-premultiplied, for a STAR file that carries no
    ``rlnCtfDataArePhaseFlipped`` / ``rlnCtfDataAreCtfPremultiplied`` (refused if it says
    otherwise).

    Refused before any iteration (:class:`~cryoalign.errors.InputError`): a diameter larger
    than the box; a reference, solvent mask or reference weight file whose voxel size is 0
    or off the particles' by over 1%; a given reference that the particles fit no better
    than noise (:func:`check_reference_signal`; ``skip_signal_test=True`` refines anyway)."""
    return _run(particles, reference, out, _config(config, RefineConfig(), options), 2,
                resume=resume, progress=progress, backend=backend,
                memory_budget_bytes=memory_budget_bytes, solvent_mask=solvent_mask, images=images,
                skip_signal_test=skip_signal_test, ctf_flags=(phase_flipped, ctf_premultiplied))


def sta(particles: ParticleSet | PathLike, reference: np.ndarray | PathLike | None = None,
        out: PathLike | None = None, *, config: RefineConfig | None = None,
        volumes: np.ndarray | None = None, weights: np.ndarray | None = None,
        tilts: Tilts | None = None, tilts_source: str = "", wedge_aware: bool = True,
        reference_weight: np.ndarray | PathLike | None = None, resume: bool = False,
        progress: ProgressFactory | None = None, backend: Backend | None = None,
        memory_budget_bytes: float | None = None, solvent_mask: np.ndarray | PathLike | None = None,
        skip_signal_test: bool = False, phase_flipped: bool = False, ctf_premultiplied: bool = False,
        **options) -> RefineResult:
    """Subtomogram averaging: :func:`refine` for 3D particles with missing wedges, with the
    subtomogram defaults (:meth:`~cryoalign.refinement.config.RefineConfig.for_subtomograms`).

    The wedges come from ``weights`` (``(N, D, D, D//2 + 1)``, rfft grid), else ``tilts``
    (one :class:`~cryoalign.types.TiltGeometry` for all, or ``{tomogram name: geometry}``
    read from ``tilts_source``), else the STAR's ``rlnCtfImage`` volumes. ``volumes``
    ``(N, D, D, D)``: the subtomograms in memory. ``wedge_aware=False`` scores with the
    plain correlation (for comparison). ``reference_weight`` (the ``rlnCtfImage`` layout)
    says where the starting reference is measured. ``reference=None``: an ab initio map from
    the subtomograms (:func:`cryoalign.runs.abinitio_run.abinitio` with the subtomogram
    defaults, in ``out/abinitio/``), low-passed to ``config.initial_lowpass_angstrom``.
    Other arguments as :func:`refine`."""
    return _run(particles, reference, out, _config(config, RefineConfig.for_subtomograms(), options), 3,
                resume=resume, progress=progress, backend=backend,
                memory_budget_bytes=memory_budget_bytes, solvent_mask=solvent_mask, images=volumes,
                wedge_aware=wedge_aware, tilts=tilts, tilts_source=tilts_source, weights=weights,
                reference_weight=reference_weight, skip_signal_test=skip_signal_test,
                ctf_flags=(phase_flipped, ctf_premultiplied))

"""Run a refinement into a run folder: inputs checked, every iteration checkpointed.

The file-facing driver shared by ``cryoalign refine`` and batch workflows: it validates
the inputs before any heavy work, claims the run folder (:mod:`cryoalign.io.rundir`),
resumes from the last finished iteration with ``resume=True``, and after every iteration
writes the maps, the particles STAR (poses, origins, scores, ``rlnRandomSubset``), the
FSC, ``metrics.json`` and the plots.
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from cryoalign import __version__
from cryoalign.fourier.frequencies import rfft_frequencies
from cryoalign.io.errors import InputError
from cryoalign.io.fsc_table import write_fsc_csv
from cryoalign.io.mrc import read_map, write_map
from cryoalign.io.relion import (check_particle_files, load_fourier_weights, load_particle_images,
                                 read_particles, write_particles)
from cryoalign.io.tomograms import particle_tilts
from cryoalign.reconstruct.pipeline import check_usable
from cryoalign.io.rundir import RunDirectory, file_identity, load_state, save_state, write_json
from cryoalign.refine.config import RefineConfig
from cryoalign.refine.loop import (RefineState, check_start_poses, converged, finished,
                                   gold_standard_resolution, initial_state, iterate, with_poses)
from cryoalign.refine.memory import chunk_size_for_budget
from cryoalign.refine.models import SingleParticleModel, SubtomogramModel
from cryoalign.simulate.subtomograms import fourier_weights
from cryoalign.types import TiltGeometry


def _check_inputs(particles_star: Path, reference_path: Path, dimensionality: int,
                  config: RefineConfig):
    particles = read_particles(particles_star)
    if particles.dimensionality != dimensionality:
        other = "`cryoalign sta`" if particles.dimensionality == 3 else "`cryoalign refine`"
        raise InputError(f"{particles_star}: rlnImageDimensionality {particles.dimensionality}: "
                         f"expected {dimensionality} (these particles are for {other})")
    check_usable(particles, config.seed, config.apply_ctf, str(particles_star))
    try:
        check_start_poses(particles, config)
    except InputError as err:
        raise InputError(f"{particles_star}: {err}") from None
    reference, voxel = read_map(reference_path)
    if reference.shape[0] != particles.box_size:
        raise InputError(f"{reference_path}: box {reference.shape[0]} px: expected the particles' "
                         f"{particles.box_size} px ({particles_star})")
    if voxel > 0 and abs(voxel - particles.pixel_size_angstrom) > 0.01 * particles.pixel_size_angstrom:
        raise InputError(f"{reference_path}: pixel size {voxel} Å: expected the particles' "
                         f"{particles.pixel_size_angstrom} Å ({particles_star})")
    check_particle_files(particles)     # every file, image number, box, pixel size, value
    return particles, reference


def _write_iteration(folder: Path, state: RefineState, maps, particles, pixel: float) -> None:
    save_state(folder / "state.npz", state)
    write_map(folder / "map.mrc", maps.full, pixel)
    write_map(folder / "half1.mrc", maps.half1, pixel)
    write_map(folder / "half2.mrc", maps.half2, pixel)
    if maps.solvent_mask is not None:
        write_map(folder / "mask.mrc", maps.solvent_mask, pixel)
    write_fsc_csv(folder / "fsc.csv", {"half maps": maps.half_fsc})
    write_particles(folder / "particles.star", refined_particles(particles, state))


class _LoggedRun(RunDirectory):
    def log(self, line: str) -> None:
        super().log(line)
        logging.getLogger("cryoalign.refine").info(line)


def _write_summary(run: RunDirectory, state: RefineState, particles, config: RefineConfig) -> None:
    """The top-level particles.star and metrics.json of the state's iteration."""
    write_particles(run.path / "particles.star", refined_particles(particles, state))
    write_json(run.path / "metrics.json", {"seed": config.seed, "config": config.to_dict(),
                                           "iterations": state.history})


def refined_particles(particles, state: RefineState):
    """The particles with the state's poses and scores; their image names stay relative to
    the input STAR's folder, so writing them elsewhere re-expresses the names from there."""
    posed = with_poses(particles, state)
    return posed.replace(extra=dict(posed.extra, rlnCryoalignScore=state.scores))


def _plots(run: RunDirectory, state: RefineState, maps) -> None:
    """The run's PNG plots (each written atomically), then its report."""
    from cryoalign.io.mrc import atomic_target
    from cryoalign.plotting.fsc import fsc_figure
    from cryoalign.plotting.refine import (angular_distribution_figure, coverage_figure,
                                           progress_figure)
    figures = {"fsc.png": fsc_figure({"half maps": maps.half_fsc}, title=f"iteration {state.iteration}"),
               "angular_distribution.png": angular_distribution_figure(state.rotations),
               "pose_change.png": progress_figure(state.history),
               "coverage.png": coverage_figure(maps.coverage,
                                               title=f"Fourier coverage, iteration {state.iteration}")}
    for name, figure in figures.items():
        with atomic_target(run.path / name) as tmp:
            figure.savefig(tmp, dpi=150, format="png")
    from cryoalign.report.html import central_slices_png, write_report
    central_slices_png(maps.full, run.path / "central_slices.png", f"map, iteration {state.iteration}")
    write_report(run.path)                     # report.html: after the plots it shows


def _read_reference_weight(path, box_size: int) -> np.ndarray | None:
    if path is None:
        return None
    weight, _ = read_map(path)
    if weight.shape != (box_size,) * 3:
        raise InputError(f"{path}: box {weight.shape}: expected the particles' {box_size}^3 "
                         "(a Fourier weight, zero frequency at D//2)")
    return weight


def _read_solvent_mask(path, box_size: int) -> np.ndarray | None:
    if path is None:
        return None
    mask, _ = read_map(path)
    if mask.shape != (box_size,) * 3:
        raise InputError(f"{path}: box {mask.shape}: expected the particles' {box_size}^3 (a solvent mask)")
    if not np.all(np.isfinite(mask)) or mask.min() < -1e-3 or mask.max() > 1 + 1e-3 or mask.max() <= 0:
        raise InputError(f"{path}: values {mask.min():g}..{mask.max():g}: expected a solvent mask "
                         "with values in [0, 1], not all zero")
    return np.clip(mask, 0.0, 1.0)


def _describe_tilts(tilts, source: str):
    """The run identity's record of where the wedges come from."""
    if tilts is None:
        return "rlnCtfImage"
    if isinstance(tilts, TiltGeometry):
        return asdict(tilts)
    return {"table": source, "tomograms": {k: asdict(v) for k, v in tilts.items()}}


def data_model(particles, config: RefineConfig, wedge_aware: bool = True,
               tilts: list[TiltGeometry] | None = None):
    """The data model of the particles: 2D images with CTFs, or subtomograms with their
    ``rlnCtfImage`` Fourier weights, or with the wedges of ``tilts`` (one per particle) in
    place of weight volumes (:mod:`cryoalign.refine.models`)."""
    load = lambda idx: load_particle_images(particles, idx)          # noqa: E731
    if particles.dimensionality == 3:
        if tilts is not None:
            grid = rfft_frequencies((particles.box_size,) * 3)
            weights = lambda idx: fourier_weights(grid, particles, [tilts[i] for i in idx],  # noqa: E731
                                                  with_ctf=False)
        elif particles.ctf_image_names is None:
            raise InputError(f"{particles.root}: column rlnCtfImage: expected each subtomogram's "
                             "Fourier weight (missing wedge) volume, or a tilt range "
                             "(--tilt-range or --tomograms)")
        else:
            weights = lambda idx: load_fourier_weights(particles, idx)   # noqa: E731
        return SubtomogramModel(particles, load, weights, config.diameter_angstrom, wedge_aware)
    return SingleParticleModel(particles, load, config.image_mask_diameter_angstrom, config.apply_ctf)


def run_refinement(particles_star: str | Path, reference_path: str | Path, out_dir: str | Path,
                   config: RefineConfig, resume: bool = False, progress=None,
                   dimensionality: int = 2, wedge_aware: bool = True,
                   tilts: dict[str, TiltGeometry] | TiltGeometry | None = None,
                   tilts_source: str = "", reference_weight_path: str | Path | None = None,
                   backend=None, memory_budget_bytes: float | None = None,
                   solvent_mask_path: str | Path | None = None) -> RefineState:
    """Refine until :func:`~cryoalign.refine.loop.finished` (converged, then the final
    iteration, or ``config.max_iter``); return the final state.

    ``dimensionality`` 2 refines particle images, 3 subtomograms (``wedge_aware=False``
    switches to the plain correlation, for comparison). Subtomograms take their missing
    wedges from ``tilts`` when given (one geometry for all, or ``{tomogram name:
    geometry}`` read from ``tilts_source``), else from their ``rlnCtfImage`` volumes.
    ``reference_weight_path`` (an MRC in the ``rlnCtfImage`` layout) says where the
    starting reference is measured, for the wedge-aware score's first iteration.
    ``backend`` (:mod:`cryoalign.refine.backend`; ``None``: in process) runs the E-step
    chunks and M-step insertions; it is not part of the run's identity, so a run may be
    continued on another number of workers. ``memory_budget_bytes`` replaces
    ``config.chunk_size`` by the largest chunk that keeps the peak under it
    (:mod:`cryoalign.refine.memory`). ``solvent_mask_path`` (an MRC with values in [0, 1])
    masks every iteration's references in place of the dynamic mask."""
    particles_star, reference_path = Path(particles_star), Path(reference_path)
    particles, reference = _check_inputs(particles_star, reference_path, dimensionality,
                                         config)
    if memory_budget_bytes is not None:
        chunk = chunk_size_for_budget(memory_budget_bytes, config, particles.box_size,
                                      particles.pixel_size_angstrom, dimensionality)
        config = replace(config, chunk_size=chunk)
    per_particle = None if tilts is None else particle_tilts(particles, tilts, tilts_source)
    reference_weight = _read_reference_weight(reference_weight_path, particles.box_size)
    solvent_mask = _read_solvent_mask(solvent_mask_path, particles.box_size)
    run = _LoggedRun(out_dir)             # run.log lines also to the logger (--verbose)
    identity = {"inputs": {"particles": file_identity(particles_star),
                           "reference": file_identity(reference_path),
                           "wedges": _describe_tilts(tilts, tilts_source),
                           "reference_weight": None if reference_weight_path is None
                           else file_identity(Path(reference_weight_path)),
                           "solvent_mask": None if solvent_mask_path is None
                           else file_identity(Path(solvent_mask_path))},
                "config": dict(config.to_dict(), wedge_aware=wedge_aware), "seed": config.seed,
                "cryoalign_version": __version__, "command": sys.argv}
    model = data_model(particles, config, wedge_aware, per_particle)    # refuses before run.json
    done = run.start(identity, resume)
    pixel = particles.pixel_size_angstrom
    if done:
        state = load_state(run.iteration_dir(done) / "state.npz")
        _write_summary(run, state, particles, config)     # in case the kill came just after `latest`
        run.log(f"continuing after iteration {done}")
    else:
        state = initial_state(model, reference, config, reference_weight)
        run.log(f"cryoalign {__version__}: {len(particles)} particles, box {particles.box_size}, "
                f"{pixel} Å/px, seed {config.seed}")
    if memory_budget_bytes is not None:
        run.log(f"memory budget {memory_budget_bytes / 2 ** 30:.2f} GiB: chunks of "
                f"{config.chunk_size} particles")
    if backend is not None:
        run.log(f"E-step and M-step on {backend.describe()}")
    while not finished(state, config):
        t = time.perf_counter()
        last = converged(state, config)            # the stop rule holds: the final iteration
        if last:
            run.log(f"converged after iteration {state.iteration}: a final iteration with "
                    "posterior-mean poses, each half against its own reference")
        state, maps = iterate(state, model, config, progress, backend, solvent_mask, last)
        # particles.star names its stacks relative to its own folder: written at each level
        run.commit_iteration(state.iteration,
                             lambda folder: _write_iteration(folder, state, maps, particles, pixel),
                             keep_in_iteration=("state.npz", "particles.star"))
        _write_summary(run, state, particles, config)
        h = state.history[-1]
        run.log(f"iteration {state.iteration}: {h['search']}; resolution "
                f"{h['resolution_angstrom']:.2f} Å; median pose change "
                f"{h['median_angular_change_deg']}; {time.perf_counter() - t:.1f} s")
        _plots(run, state, maps)                  # after the log line, which the report shows
    gold = gold_standard_resolution(state.history)
    run.log(f"finished after iteration {state.iteration}: gold-standard resolution {gold:.2f} Å")
    if (run.path / "report.html").exists():
        from cryoalign.report.html import write_report
        write_report(run.path)                    # its log tail now ends with "finished"
    return state

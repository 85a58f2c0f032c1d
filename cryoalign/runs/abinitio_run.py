"""``cryoalign.abinitio``: an initial map from the particles alone, in memory or into a run
folder (:mod:`cryoalign.refinement.abinitio` does the work).

A run folder holds ``run.json`` (inputs, options, seed), ``iterations/it_NNN/`` (the state
and map of every iteration, written atomically, so ``resume=True`` continues from the last
one), ``metrics.json`` (one record per iteration), ``map.mrc`` (the latest map),
``initial_model.mrc`` (the final map, voxel size in the header; written last),
``central_slices.png``, ``abinitio_progress.png``, ``report.html`` (the signal test's
verdict, the iterations, the figures) and ``run.log``.
"""

from __future__ import annotations

import sys
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cryoalign import __version__
from cryoalign.errors import InputError
from cryoalign.io.mrc import atomic_target, write_map
from cryoalign.io.relion import check_particle_files, read_particles
from cryoalign.io.rundir import RunDirectory, load_state, save_state, write_json
from cryoalign.io.tomograms import Tilts, particle_tilts, tilts_record
from cryoalign.refinement.abinitio import (
    AbinitioConfig,
    AbinitioRecord,
    AbinitioState,
    SignalTest,
    run_abinitio,
    signal_test,
    with_options,
)
from cryoalign.refinement.config import RefineConfig
from cryoalign.refinement.particle_data import ParticleData
from cryoalign.report.html import write_report
from cryoalign.runs.inputs import PathLike, check_diameter, input_identity, particle_data
from cryoalign.types import ParticleSet

if TYPE_CHECKING:
    from cryoalign.runs.class_abinitio_run import ClassAbinitioResult

#: The figures and report are redrawn every this many iterations (and after each start and
#: at the end): drawing them after every iteration cost a fifth of a 1,000-particle run.
FIGURE_EVERY = 5


@dataclass(frozen=True)
class AbinitioResult:
    """The initial map ``(D, D, D)`` (low-passed to the run's last resolution, masked; its
    hand is arbitrary), the history, the chosen start, whether the map explains the
    held-out particles better than noise (``signal``) and the run folder (``None``: in
    memory)."""

    map: np.ndarray
    pixel_size_angstrom: float
    history: tuple[AbinitioRecord, ...]
    chosen_start: int
    config: AbinitioConfig
    signal: SignalTest
    out: Path | None = None

    @property
    def resolution_angstrom(self) -> float:
        """The resolution the map was low-passed to (not a measured one: ab initio has no
        independent halves)."""
        return self.history[-1].resolution_angstrom


def _figures(folder: Path, state: AbinitioState, pixel: float) -> None:
    from matplotlib.figure import Figure

    from cryoalign.plotting.maps import central_slices_png
    central_slices_png(state.volume, folder / "central_slices.png", f"ab initio, iteration {state.iteration}")
    fig = Figure(figsize=(7.0, 3.0))
    ax1, ax2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    it = [h.iteration for h in state.history]
    ax1.plot(it, [h.resolution_angstrom for h in state.history], "-")
    ax1.set_xlabel("iteration")
    ax1.set_ylabel("resolution in use (Å)")
    ax2.plot(it, [h.mean_score for h in state.history], ".")
    ax2.set_xlabel("iteration")
    ax2.set_ylabel("minibatch mean best score")
    fig.tight_layout()
    with atomic_target(folder / "abinitio_progress.png") as tmp:
        fig.savefig(tmp, dpi=120, format="png")


def abinitio(particles: ParticleSet | PathLike, out: PathLike | None = None, *,
             config: AbinitioConfig | None = None, images: np.ndarray | None = None,
             weights: np.ndarray | None = None, tilts: Tilts | None = None, tilts_source: str = "",
             resume: bool = False, progress=None, k: int = 1,
             **options) -> AbinitioResult | ClassAbinitioResult:
    """An initial map from ``particles`` (a RELION STAR path or a ParticleSet: 2D images, or
    subtomograms) alone. ``images`` ``(N, D, D[, D])``: the images or subtomograms in
    memory (default: from the STAR's files). Subtomograms take their wedges as
    :func:`cryoalign.sta` does (``weights``, else ``tilts``, else the ``rlnCtfImage``
    volumes). ``config`` (default :class:`~cryoalign.refinement.abinitio.AbinitioConfig`,
    or its :meth:`~cryoalign.refinement.abinitio.AbinitioConfig.for_subtomograms`) with
    ``options`` replacing its fields, e.g. ``seed=3``, ``max_resolution_angstrom=12``.
    ``out``: a run folder (``None``: in memory); ``resume`` continues it. ``progress``:
    a factory ``progress(label, total) -> update(n)`` (progress bars). Returns an
    :class:`AbinitioResult`.

    ``k`` > 1: K classes (:mod:`cryoalign.refinement.abinitio_classes`; 2D particles only),
    scored on the held-out particles, a class its particles fit no better than noise
    labelled junk; ``options`` may also set the fields of
    :class:`~cryoalign.refinement.abinitio_classes.ClassAbinitioConfig` (e.g.
    ``class_similarity=0.3``). Returns a
    :class:`~cryoalign.runs.class_abinitio_run.ClassAbinitioResult`."""
    from cryoalign.refinement.abinitio_classes import ClassAbinitioConfig
    own = {f.name for f in fields(ClassAbinitioConfig)} - {"k", "abinitio"}
    class_options = {name: options.pop(name) for name in list(options) if name in own}
    if class_options and k == 1:
        raise InputError(f"abinitio option {sorted(class_options)[0]}: only with k > 1 classes")
    source = particles
    particles = source if isinstance(source, ParticleSet) else read_particles(source)
    subtomograms = particles.dimensionality == 3
    defaults = AbinitioConfig.for_subtomograms() if subtomograms else AbinitioConfig()
    config = with_options(defaults if config is None else config, **options)
    check_diameter(config.diameter_angstrom, particles.box_size, particles.pixel_size_angstrom,
                   "particles" if isinstance(source, ParticleSet) else str(source),
                   config.diameter_angstrom == defaults.diameter_angstrom)
    if images is None:
        check_particle_files(particles)
    refine_defaults = RefineConfig.for_subtomograms() if subtomograms else RefineConfig()
    per_particle = None if tilts is None else particle_tilts(particles, tilts, tilts_source)
    data = particle_data(particles, replace(refine_defaults, diameter_angstrom=config.diameter_angstrom,
                                            apply_ctf=config.apply_ctf),
                         tilts=per_particle, images=images, weights=weights)
    inputs: dict[str, object] = {"particles": input_identity(source), "images": input_identity(images)}
    if subtomograms:
        inputs["wedges"] = (input_identity(weights) if weights is not None
                            else tilts_record(tilts, tilts_source))
    if k != 1:
        from cryoalign.runs.class_abinitio_run import class_abinitio_from_data
        if subtomograms:
            raise InputError(f"{source}: abinitio with k={k} classes takes 2D particles; these are "
                             "subtomograms (one class only)")
        return class_abinitio_from_data(data, out, ClassAbinitioConfig(k=k, abinitio=config, **class_options),
                                        inputs, resume, progress)
    return abinitio_from_data(data, out, config, inputs, resume, progress)


def abinitio_from_data(data: ParticleData, out: PathLike | None, config: AbinitioConfig,
                       inputs: dict, resume: bool = False, progress=None) -> AbinitioResult:
    """:func:`abinitio` on particles as the refinement sees them (``data``); ``inputs``:
    their identity, recorded in the run folder (a run is continued only on the same)."""
    pixel = data.particles.pixel_size_angstrom
    bar = progress("ab initio", config.steps) if progress else None
    if out is None:
        done_in_memory = run_abinitio(data, config, progress=bar)
        return AbinitioResult(done_in_memory.volume, pixel, done_in_memory.history, done_in_memory.best_start,
                              config, signal_test(data, done_in_memory.volume, config,
                                                  done_in_memory.history[-1].resolution_angstrom))
    run = RunDirectory(out)
    identity = {"inputs": inputs, "config": config.to_dict(), "seed": config.seed,
                "cryoalign_version": __version__, "command": sys.argv}
    done = run.start(identity, resume)
    state: AbinitioState | None = (load_state(run.iteration_dir(done) / "state.npz", AbinitioState)
                                   if done else None)
    if bar and done:
        bar(done)

    def checkpoint(new: AbinitioState) -> None:
        def write(folder: Path) -> None:
            save_state(folder / "state.npz", new)
            write_map(folder / "map.mrc", new.volume, pixel)
        run.commit_iteration(new.iteration, write)
        write_json(run.path / "metrics.json", {"seed": config.seed, "config": config.to_dict(),
                                               "iterations": [h.to_dict() for h in new.history]})
        h = new.history[-1]
        held = "" if h.held_out_score is None else f"; start {h.start} held-out score {h.held_out_score:.3f}"
        run.log(f"iteration {new.iteration}: {h.batch} particles at {h.resolution_angstrom:.1f} Å, "
                f"HEALPix order {h.healpix_order}; mean score {h.mean_score:.3f}{held}; {h.seconds:.1f} s")
        if new.iteration % FIGURE_EVERY == 0 or h.held_out_score is not None:
            _figures(run.path, new, pixel)
            write_report(run.path, kind="abinitio")

    state = run_abinitio(data, config, state, checkpoint, bar)
    _figures(run.path, state, pixel)
    signal = signal_test(data, state.volume, config, state.history[-1].resolution_angstrom)
    signal_record = dict(asdict(signal), structure_found=signal.structure_found)
    write_json(run.path / "metrics.json", {"seed": config.seed, "config": config.to_dict(),
                                           "iterations": [h.to_dict() for h in state.history],
                                           "signal": signal_record})
    write_map(run.path / "initial_model.mrc", state.volume, pixel)
    run.log(f"finished: start {state.best_start} chosen; initial_model.mrc low-passed to "
            f"{state.history[-1].resolution_angstrom:.1f} Å (its hand is arbitrary)")
    run.log(describe_signal(signal))
    write_report(run.path, kind="abinitio")            # with the verdict and the log's last lines
    return AbinitioResult(state.volume, pixel, state.history, state.best_start, config, signal, run.path)


def describe_signal(signal: SignalTest) -> str:
    """One line on whether the map explains the particles better than noise."""
    verdict = ("structure found" if signal.structure_found else
               f"NO STRUCTURE FOUND (z < {signal.THRESHOLD:g}): the particles fit this map no better "
               "than noise does")
    return (f"held-out particles score {signal.data_score:.3f} against {signal.noise_score:.3f} for "
            f"noise (z = {signal.z:.1f}): {verdict}")

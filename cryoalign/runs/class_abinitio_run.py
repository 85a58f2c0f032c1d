"""``cryoalign.abinitio(..., k=K)``: K initial maps from the particles alone
(:mod:`cryoalign.refinement.abinitio_classes` does the work), in memory or into a run folder.

A run folder holds ``run.json`` (inputs, options, seed), ``iterations/it_NNN/`` (the state
and class maps of every iteration, written atomically, so ``resume=True`` continues from the
last one), ``metrics.json`` (one record per iteration, then the classes scored on the
held-out particles), ``class_NNN.mrc`` (the final maps; each hand arbitrary),
``particles.star`` (every particle in its most probable class: ``rlnClassNumber``, the class
posteriors, the pose in that class, ``rlnCryoalignJunk`` 1 in a class labelled junk
unless it passes classify3d's junk test, ``rlnCryoalignJunkZ`` its best score in units of the
noise boxes'),
``class_slices.png``, ``class_sizes.png``, ``report.html`` and ``run.log``.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cryoalign import __version__
from cryoalign.geometry.rotations import matrix_to_euler
from cryoalign.io.mrc import atomic_target, write_map
from cryoalign.io.relion import write_particles
from cryoalign.io.rundir import RunDirectory, load_state, save_state, write_json
from cryoalign.refinement.abinitio_classes import (
    ClassAbinitioConfig,
    ClassAbinitioRecord,
    ClassAbinitioState,
    ClassAssignment,
    ClassScores,
    ParticleClasses,
    assign_classes,
    particle_classes,
    run_class_abinitio,
    score_classes,
)
from cryoalign.refinement.noise_model import mean_power_whitening
from cryoalign.refinement.particle_data import ParticleData
from cryoalign.runs.classify3d_run import PROBABILITY_COLUMN
from cryoalign.runs.inputs import PathLike
from cryoalign.types import ParticleSet

#: The particle columns a K-class ab initio sets beside the poses.
CLASS_COLUMNS = ("rlnClassNumber", "rlnMaxValueProbDistribution", "rlnCryoalignClassPosterior",
                 "rlnCryoalignScore", "rlnCryoalignJunk", "rlnCryoalignJunkZ")


@dataclass(frozen=True)
class ClassAbinitioResult:
    """K initial maps ``(K, D, D, D)`` (each low-passed to the last resolution, masked, its
    hand arbitrary), the history, the classes scored on the held-out particles (``scores``:
    shares, signal tests, junk labels), every particle in its most probable class, and the
    run folder (``None``: in memory)."""

    maps: np.ndarray
    pixel_size_angstrom: float
    history: tuple[ClassAbinitioRecord, ...]
    config: ClassAbinitioConfig
    scores: ClassScores
    particles: ParticleSet
    out: Path | None = None

    @property
    def resolution_angstrom(self) -> float:
        """The resolution the maps were low-passed to (not a measured one)."""
        return self.history[-1].resolution_angstrom


def classified_particles(particles: ParticleSet, assigned: ClassAssignment,
                         final: ParticleClasses) -> ParticleSet:
    """The particles with the pose of their final class and the class columns
    (:data:`CLASS_COLUMNS`, one probability column per class; ``final``:
    :func:`~cryoalign.refinement.abinitio_classes.particle_classes`): ``rlnCryoalignJunk`` 1
    for a junk particle, ``rlnCryoalignJunkZ`` its best score in units of the noise boxes'."""
    best = final.best_class
    rows = np.arange(len(best))
    extra = {name: value for name, value in particles.extra.items()
             if not name.startswith(PROBABILITY_COLUMN[:-7])}
    extra.update({"rlnClassNumber": best + 1,
                  "rlnMaxValueProbDistribution": np.max(assigned.posteriors * assigned.top_weights, axis=1),
                  "rlnCryoalignClassPosterior": assigned.posteriors[rows, best],
                  "rlnCryoalignScore": assigned.scores[rows, best],
                  "rlnCryoalignJunk": final.junk.astype(int), "rlnCryoalignJunkZ": final.junk_z})
    extra.update({PROBABILITY_COLUMN.format(c + 1): assigned.posteriors[:, c]
                  for c in range(assigned.posteriors.shape[1])})
    return particles.replace(euler_deg=matrix_to_euler(assigned.rotations[rows, best]),
                             origins_angstrom=assigned.origins_px[rows, best] * particles.pixel_size_angstrom,
                             extra=extra)


def _figures(folder: Path, state: ClassAbinitioState, counts: list[int]) -> None:
    from cryoalign.plotting.classes import class_sizes_figure, class_slices_figure
    from cryoalign.report.html import write_report
    shares = np.array([r.class_shares for r in state.history])
    figures = {"class_slices.png": class_slices_figure(list(state.volumes), counts,
                                                       f"ab initio classes, iteration {state.iteration}"),
               "class_sizes.png": class_sizes_figure(shares, ylabel="share of the minibatch")}
    for name, figure in figures.items():
        with atomic_target(folder / name) as tmp:
            figure.savefig(tmp, dpi=120, format="png")
    write_report(folder, "abinitio_classes")


def _metrics(config: ClassAbinitioConfig, state: ClassAbinitioState,
             scores: ClassScores | None = None) -> dict:
    out = {"seed": config.abinitio.seed, "config": config.to_dict(),
           "iterations": [h.to_dict() for h in state.history]}
    if scores is not None:
        out["classes"] = scores.to_dicts()
    return out


def describe_classes(scores: ClassScores) -> list[str]:
    """One line per class: its held-out share and signal test, and whether it is junk."""
    junk = " -> JUNK (its particles fit it no better than noise)"
    return [f"class {c + 1}: {100 * scores.shares[c]:.1f}% of the held-out particles, z = {s.z:.1f} against "
            f"noise boxes" + (junk if scores.junk[c] else "") for c, s in enumerate(scores.signals)]


def class_abinitio_from_data(data: ParticleData, out: PathLike | None, config: ClassAbinitioConfig,
                             inputs: dict, resume: bool = False, progress=None) -> ClassAbinitioResult:
    """A K-class ab initio run on particles as the refinement sees them (``data``);
    ``inputs``: their identity, recorded in the run folder (a run is continued only on the
    same). ``progress``: a factory ``progress(label, total) -> update(n)``."""
    particles = data.particles
    pixel = particles.pixel_size_angstrom
    bar = progress(f"ab initio, {config.k} classes", config.steps) if progress else None
    run = None if out is None else RunDirectory(out)
    state: ClassAbinitioState | None = None
    on_iteration = None
    if run is not None:
        identity = {"inputs": inputs, "config": config.to_dict(), "seed": config.abinitio.seed,
                    "cryoalign_version": __version__, "command": sys.argv}
        done = run.start(identity, resume)
        if done:
            state = load_state(run.iteration_dir(done) / "state.npz", ClassAbinitioState)
            run.log(f"continuing after iteration {done}")
            if bar:
                bar(done)
        else:
            run.log(f"cryoalign {__version__}: {len(particles)} particles, box {particles.box_size}, "
                    f"{pixel} Å/px, {config.k} ab initio classes, seed {config.abinitio.seed}")

        def on_iteration(new: ClassAbinitioState) -> None:
            def write(folder: Path) -> None:
                save_state(folder / "state.npz", new)
                for c, volume in enumerate(new.volumes, start=1):
                    write_map(folder / f"class_{c:03d}.mrc", volume, pixel)
            run.commit_iteration(new.iteration, write)
            write_json(run.path / "metrics.json", _metrics(config, new))
            h = new.history[-1]
            run.log(f"iteration {h.iteration}: {h.batch} particles at {h.resolution_angstrom:.1f} Å, "
                    f"similarity {h.similarity:.2f}, class shares "
                    f"{', '.join(f'{x:.2f}' for x in h.class_shares)}"
                    + (f", re-seeded {', '.join(str(c + 1) for c in h.reseeded)}" if h.reseeded else "")
                    + f"; {h.seconds:.1f} s")

    inv_sigma2 = mean_power_whitening(data, config.abinitio.chunk_size)     # once for the three
    state = run_class_abinitio(data, config, state, on_iteration, bar, inv_sigma2)
    scores = score_classes(data, state, config, inv_sigma2)
    assigned = assign_classes(data, state, config, np.arange(len(particles)),
                              np.random.default_rng([config.abinitio.seed, 104]), inv_sigma2)
    final = particle_classes(assigned, scores)
    classified = classified_particles(particles, assigned, final)
    if run is not None:
        for c, volume in enumerate(state.volumes, start=1):
            write_map(run.path / f"class_{c:03d}.mrc", volume, pixel)
        write_particles(run.path / "particles.star", classified,
                        refined_columns=CLASS_COLUMNS + tuple(PROBABILITY_COLUMN.format(c + 1)
                                                              for c in range(config.k)))
        write_json(run.path / "metrics.json", _metrics(config, state, scores))
        for line in describe_classes(scores):
            run.log(line)
        _figures(run.path, state, np.bincount(final.best_class, minlength=config.k).tolist())
    return ClassAbinitioResult(state.volumes, pixel, state.history, config, scores, classified,
                               None if run is None else run.path)

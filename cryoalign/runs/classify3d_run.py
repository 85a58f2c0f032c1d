"""``cryoalign.classify3d``: a 3D classification from files or arrays, in memory or into a
run folder.

K classes are refined together (:mod:`cryoalign.refinement.class_iteration`) from one
reference copied K times with a random first assignment (RELION's), from K references
(one per class), or, with none, from an ab initio map of the particles. With ``out``
every iteration is checkpointed atomically (``iterations/it_NNN/``) with each class's map,
half maps and FSC, the particles STAR (the pose in the best class, the class posteriors)
and ``metrics.json``; ``resume=True`` continues from the last finished iteration.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from cryoalign import __version__
from cryoalign.errors import InputError
from cryoalign.io.fsc_table import write_fsc_csv
from cryoalign.io.mrc import write_map
from cryoalign.io.relion import check_particle_files, write_particles
from cryoalign.io.rundir import RunDirectory, load_state, save_state, write_json
from cryoalign.refinement.backend import Backend
from cryoalign.refinement.class_iteration import (
    ClassConfig,
    ClassState,
    initial_class_state,
    run_class_iterations,
)
from cryoalign.refinement.config import RefineConfig
from cryoalign.refinement.iteration import ProgressFactory, with_poses
from cryoalign.refinement.state import IterationMaps, history_to_json
from cryoalign.runs.inputs import (
    PathLike,
    check_diameter,
    input_identity,
    particle_data,
    read_solvent_mask,
    read_volume,
)
from cryoalign.runs.refine_run import abinitio_start_map, check_reference_signal, checked_particles
from cryoalign.types import FSCCurve, ParticleSet

#: The particle columns a classification sets beside the poses (write_particles' stale-column rule).
CLASS_COLUMNS = ("rlnClassNumber", "rlnMaxValueProbDistribution", "rlnCryoalignClassPosterior",
                 "rlnCryoalignScore", "rlnCryoalignJunk", "rlnCryoalignJunkZ")
PROBABILITY_COLUMN = "rlnCryoalignClassProbability{:03d}"


@dataclass(frozen=True)
class ClassifyResult:
    """What a classification delivers: each class's map ``(K, D, D, D)`` (both halves,
    Wiener-filtered and masked), half maps ``(K, 2, D, D, D)`` and half-map FSC; the
    particles with their best class (``rlnClassNumber``, 1-based), posteriors and pose in
    that class; the final state (every class's poses and history); the run folder."""

    maps: np.ndarray
    half_maps: np.ndarray
    half_fsc: tuple[FSCCurve, ...]
    particles: ParticleSet
    state: ClassState
    config: ClassConfig
    out: Path | None = None

    @property
    def classes(self) -> np.ndarray:
        """Each particle's class ``(N,)``, 1-based."""
        return self.state.best_class + 1


def classified_particles(particles: ParticleSet, state: ClassState) -> ParticleSet:
    """The particles with the pose of their best class and the class columns
    (:data:`CLASS_COLUMNS`, one :data:`PROBABILITY_COLUMN` per class): ``rlnCryoalignJunk``
    1 for an image no class explains (in no map), ``rlnCryoalignJunkZ`` its best score in
    units of the noise boxes' (:mod:`cryoalign.refinement.junk`)."""
    best = state.best_class
    n = len(particles)
    rows = np.arange(n)
    k = len(state.classes)
    rotations = np.stack([c.rotations for c in state.classes])[best, rows]
    origins = np.stack([c.origins_px for c in state.classes])[best, rows]
    scores = np.stack([c.scores for c in state.classes])[best, rows]
    posed = with_poses(particles, replace(state.classes[0], rotations=rotations, origins_px=origins))
    extra = {name: value for name, value in posed.extra.items()
             if not name.startswith(PROBABILITY_COLUMN[:-7])}
    extra.update({"rlnClassNumber": best + 1,
                  "rlnMaxValueProbDistribution": state.max_value_probability,
                  "rlnCryoalignClassPosterior": state.posteriors[rows, best],
                  "rlnCryoalignScore": scores,
                  "rlnCryoalignJunk": state.junk.astype(int), "rlnCryoalignJunkZ": state.junk_z})
    extra.update({PROBABILITY_COLUMN.format(c + 1): state.posteriors[:, c] for c in range(k)})
    return posed.replace(extra=extra)


def _class_files(folder: Path, state: ClassState, maps: list[IterationMaps], particles: ParticleSet) -> None:
    pixel = particles.pixel_size_angstrom
    save_state(folder / "state.npz", state)
    for c, m in enumerate(maps, start=1):
        write_map(folder / f"class_{c:03d}.mrc", m.full, pixel)
        write_map(folder / f"class_{c:03d}_half1.mrc", m.half1, pixel)
        write_map(folder / f"class_{c:03d}_half2.mrc", m.half2, pixel)
    write_fsc_csv(folder / "fsc.csv", {f"class {c}": m.half_fsc for c, m in enumerate(maps, start=1)})
    write_particles(folder / "particles.star", classified_particles(particles, state),
                    refined_columns=CLASS_COLUMNS + tuple(PROBABILITY_COLUMN.format(c + 1)
                                                          for c in range(len(maps))))


def _metrics(state: ClassState, config: ClassConfig) -> dict:
    return {"seed": config.refine.seed, "config": config.to_dict(),
            "classes": [r.to_dict() for r in state.history],
            "class_iterations": [history_to_json(c.history) for c in state.classes]}


def _plots(run: RunDirectory, state: ClassState, maps: list[IterationMaps]) -> None:
    from cryoalign.io.mrc import atomic_target
    from cryoalign.plotting.classes import class_sizes_figure, class_slices_figure
    from cryoalign.report.html import write_report
    counts = np.bincount(state.best_class, minlength=len(maps))
    figures = {"class_slices.png": class_slices_figure([m.full for m in maps], counts.tolist(),
                                                       f"classes, iteration {state.iteration}"),
               "class_sizes.png": class_sizes_figure(np.array([r.class_sizes for r in state.history]),
                                                     [r.junk_count for r in state.history])}
    for name, figure in figures.items():
        with atomic_target(run.path / name) as tmp:
            figure.savefig(tmp, dpi=120, format="png")
    write_report(run.path, "classify3d")


def classify3d(particles: ParticleSet | PathLike, references: list | np.ndarray | PathLike | None = None,
               out: PathLike | None = None, *, k: int = 2, config: ClassConfig | None = None,
               images: np.ndarray | None = None, resume: bool = False,
               progress: ProgressFactory | None = None, backend: Backend | None = None,
               skip_signal_test: bool = False, solvent_mask: np.ndarray | PathLike | None = None,
               focus_mask: np.ndarray | PathLike | None = None, phase_flipped: bool = False,
               ctf_premultiplied: bool = False, **options) -> ClassifyResult:
    """Classify single particles into ``k`` 3D classes, refining each class's map and every
    particle's pose in it (gold-standard halves per class).

    ``references``: one starting map (MRC path or ``(D, D, D)`` array; copied ``k`` times,
    each particle in a random class in the first iteration), a list of ``k`` of them (one per
    class), or ``None`` (an ab initio map of the particles, in ``out/abinitio/``). ``config``
    (default :class:`~cryoalign.refinement.class_iteration.ClassConfig` with ``k``); ``options``
    replace its fields (e.g. ``skip_align=True``) or those of its ``refine``
    (:class:`~cryoalign.refinement.config.RefineConfig`, e.g. ``max_iter=10``,
    ``diameter_angstrom=150``). ``out``, ``resume``, ``progress``,
    ``backend``, ``images`` as :func:`cryoalign.refine`. The starting references are refused
    if the particles fit them no better than noise (``skip_signal_test=True``: classify anyway).
    ``solvent_mask``, ``phase_flipped``, ``ctf_premultiplied`` as :func:`cryoalign.refine`.
    ``focus_mask`` (values in [0, 1]; RELION's Class3D ``--mask``): a focused classification,
    whose class references are masked by it in place of the solvent mask, so that the
    classes differ only inside it (the consensus refinement, if any, keeps the solvent mask;
    the class maps written are whole, as RELION's)."""
    base = ClassConfig(k=k) if config is None else config
    own = {f.name for f in fields(ClassConfig)} - {"k", "refine"}
    unknown = sorted(set(options) - own - {f.name for f in fields(RefineConfig)})
    if unknown:
        raise InputError(f"classify3d option {unknown[0]}: expected a field of ClassConfig or RefineConfig")
    config = replace(base, refine=replace(base.refine, **{n: v for n, v in options.items() if n not in own}),
                     **{n: v for n, v in options.items() if n in own})
    rc = config.refine
    parts, name = checked_particles(particles, 2, rc, images, (phase_flipped, ctf_premultiplied))
    d, pixel = parts.box_size, parts.pixel_size_angstrom
    check_diameter(rc.diameter_angstrom, d, pixel, name,
                   rc.diameter_angstrom == RefineConfig().diameter_angstrom)
    given = ([] if references is None else list(references) if isinstance(references, (list, tuple))
             else [references])
    volumes = [read_volume(r, "a starting map", d, str(r) if isinstance(r, (str, Path)) else "reference",
                           "the particles'", pixel)[0] for r in given]
    if len(volumes) not in (0, 1, config.k):
        raise InputError(f"{len(volumes)} references for {config.k} classes: expected 1, {config.k} or none")
    mask = read_solvent_mask(solvent_mask, d, "the particles'", pixel)
    focus = read_solvent_mask(focus_mask, d, "the particles'", pixel, "focus mask")
    if images is None:
        check_particle_files(parts)
    data = particle_data(parts, rc, images=images)
    run = None if out is None else RunDirectory(out)
    done = 0
    if run is not None:
        identity = {"inputs": {"particles": input_identity(particles),
                               "references": [input_identity(r) for r in given] or "abinitio/",
                               "solvent_mask": input_identity(solvent_mask),
                               # only when given, so that runs from before --mask continue
                               **({} if focus_mask is None else {"focus_mask": input_identity(focus_mask)})},
                    "config": config.to_dict(), "seed": rc.seed, "cryoalign_version": __version__,
                    "command": sys.argv}
        done = run.start(identity, resume)
    # one map: a consensus refinement (one class, the junk test) first, then the classes at
    # its poses (RELION's Class3D --skip_align after a refinement)
    consensus_first = (config.k > 1 and not config.skip_align and config.consensus_iterations > 0
                       and len(volumes) <= 1)
    main_config = replace(config, skip_align=True) if consensus_first else config
    if done:
        assert run is not None
        state = load_state(run.iteration_dir(done) / "state.npz", ClassState)
        run.log(f"continuing after iteration {done}")
    else:
        if not volumes:
            volumes = [abinitio_start_map(data, None if run is None else run.path / "abinitio", rc,
                                          {}, progress)]
        elif not skip_signal_test:
            for i, v in enumerate(volumes):
                line = check_reference_signal(data, v, rc, str(given[i]) if isinstance(given[i], (str, Path))
                                              else f"reference {i + 1}")
                if run is not None:
                    run.log("signal test of the reference: " + line)
        junk = junk_z = None
        if consensus_first:
            folder = None if run is None else run.path / "consensus"
            first = classify3d(parts, volumes[0], folder, k=1, images=images, progress=progress,
                               backend=backend,
                               resume=folder is not None and (folder / "run.json").exists(),
                               config=replace(config, k=1, consensus_iterations=0,
                                              refine=replace(rc, max_iter=config.consensus_iterations)),
                               skip_signal_test=True, solvent_mask=solvent_mask)
            if run is not None:
                run.log(f"consensus refinement ({folder}): {first.state.iteration} iterations, "
                        f"{int(first.state.junk.sum())} particles flagged as junk; the {config.k} classes "
                        "start at its poses, which they keep")
            data = particle_data(first.particles, rc, images=images)
            junk, junk_z = first.state.junk, first.state.junk_z
        starts = volumes if focus is None else [(v * focus).astype(np.float32) for v in volumes]
        state = initial_class_state(data, starts, main_config, junk=junk, junk_z=junk_z)
        if run is not None:
            run.log(f"cryoalign {__version__}: {len(parts)} particles, box {d}, {pixel} Å/px, "
                    f"{config.k} class{'es' if config.k > 1 else ''}, seed {rc.seed}")

    def checkpoint(new: ClassState, maps: list[IterationMaps]) -> None:
        assert run is not None
        run.commit_iteration(new.iteration, lambda folder: _class_files(folder, new, maps, parts),
                             keep_in_iteration=("state.npz",))
        write_json(run.path / "metrics.json", _metrics(new, config))
        r = new.history[-1]
        run.log(f"iteration {new.iteration}: class sizes {', '.join(f'{s:.0f}' for s in r.class_sizes)}; "
                f"resolutions {', '.join(f'{x:.1f}' for x in r.resolutions_angstrom)} Å; "
                f"changed class {r.changed_fraction}; similarity {r.similarity:.2f}; {r.seconds:.1f} s")
        _plots(run, new, maps)

    state, maps = run_class_iterations(state, data, main_config, progress, backend,
                                       mask if focus is None else focus,
                                       None if run is None else checkpoint)
    if maps is None:
        raise InputError(f"{out}: the classification had finished ({state.iteration} iterations); "
                         "raise max_iter to go on")
    return ClassifyResult(np.stack([m.full for m in maps]), np.stack([[m.half1, m.half2] for m in maps]),
                          tuple(m.half_fsc for m in maps), classified_particles(parts, state), state, config,
                          None if run is None else run.path)

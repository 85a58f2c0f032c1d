"""``cryoalign.classify2d``: reference-free 2D classes of a particle stack, in memory or into
a run folder (:mod:`cryoalign.refinement.classify2d` does the work).

A run folder holds ``run.json`` (inputs, options, seed), ``iterations/it_NNN/`` (the state,
``classes.mrcs`` and ``particles.star`` of every iteration, written atomically, so
``resume=True`` continues from the last one), ``metrics.json`` (the seed, the options and
one record per iteration: class sizes, the fraction that changed class, seconds),
``classes.mrcs`` and ``particles.star`` (the latest), ``gallery.png`` (the classes by size,
with their counts) and ``run.log``.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from cryoalign import __version__
from cryoalign.errors import InputError
from cryoalign.io.mrc import atomic_target, write_stack
from cryoalign.io.relion import check_particle_files, load_particle_images, read_particles, write_particles
from cryoalign.io.rundir import RunDirectory, load_state, save_state, write_json
from cryoalign.refinement.classify2d import Classify2DConfig, Classify2DState, run_classify2d
from cryoalign.refinement.particle_data import SingleParticleData
from cryoalign.runs.inputs import PathLike, check_diameter, input_identity
from cryoalign.types import ParticleSet

#: The columns a classification sets beside the pose (psi and origins).
CLASS_COLUMNS = ("rlnClassNumber", "rlnMaxValueProbDistribution", "rlnCryoalignClassPosterior")


@dataclass(frozen=True)
class Classify2DResult:
    """The class averages ``(K, D, D)`` (CTF-corrected), the particles with their classes and
    poses, the final state, the options and the run folder (``None``: in memory)."""

    classes: np.ndarray
    particles: ParticleSet
    state: Classify2DState
    config: Classify2DConfig
    out: Path | None = None

    @property
    def class_counts(self) -> np.ndarray:
        """Particles per class (argmax), ``(K,)``."""
        return np.bincount(self.state.class_number, minlength=self.config.n_classes)


def classified_particles(particles: ParticleSet, state: Classify2DState) -> ParticleSet:
    """``particles`` with their classes (1-based), in-plane angles (rot = tilt = 0) and
    origins (Å) from ``state``, and the posterior columns of :data:`CLASS_COLUMNS`."""
    euler = np.zeros((len(particles), 3))
    euler[:, 2] = state.psi_deg
    extra = dict(particles.extra, rlnClassNumber=state.class_number + 1,
                 rlnMaxValueProbDistribution=state.max_probability,
                 rlnCryoalignClassPosterior=state.class_posterior)
    origins = state.origins_px * particles.pixel_size_angstrom
    return particles.replace(euler_deg=euler, origins_angstrom=origins, extra=extra)


def _gallery(path: Path, state: Classify2DState) -> None:
    from cryoalign.plotting.gallery import class_gallery
    counts = np.bincount(state.class_number, minlength=len(state.classes))
    fig = class_gallery(state.classes, counts, suptitle=f"2D classes, iteration {state.iteration}")
    with atomic_target(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")


def _checked(source: ParticleSet | PathLike, config: Classify2DConfig, images: np.ndarray | None
             ) -> ParticleSet:
    particles = source if isinstance(source, ParticleSet) else read_particles(source)
    name = "particles" if isinstance(source, ParticleSet) else str(source)
    if particles.dimensionality != 2:
        raise InputError(f"{name}: rlnImageDimensionality {particles.dimensionality}: expected 2 "
                         "(classify2d classifies images)")
    check_diameter(config.diameter_angstrom, particles.box_size, particles.pixel_size_angstrom, name, False)
    if len(particles) < config.n_classes:
        raise InputError(f"{name}: {len(particles)} particles: expected at least --k "
                         f"{config.n_classes} (one per class)")
    if images is None:
        check_particle_files(particles)
    elif images.shape != (len(particles), particles.box_size, particles.box_size):
        raise InputError(f"images: shape {images.shape}: expected {len(particles)} images of "
                         f"{particles.box_size} px")
    return particles


def classify2d(particles: ParticleSet | PathLike, out: PathLike | None = None, *, n_classes: int,
               diameter_angstrom: float | None = None, images: np.ndarray | None = None,
               resume: bool = False, progress=None, **options) -> Classify2DResult:
    """Reference-free 2D classes of ``particles`` (a RELION STAR path or a ParticleSet of
    images) into ``n_classes`` classes. ``diameter_angstrom``: the particle's disc (default
    90% of the box); ``options``: other fields of
    :class:`~cryoalign.refinement.classify2d.Classify2DConfig` (``max_iter``, ``seed``,
    ``psi_step_deg``, ``offset_range_px``, ...). ``images`` ``(N, D, D)``: the images in
    memory (default: the STAR's files). ``out``: a run folder (``None``: in memory);
    ``resume`` continues it. ``progress``: a factory ``progress(label, total) -> update(n)``."""
    source = particles
    head = source if isinstance(source, ParticleSet) else read_particles(source)
    if diameter_angstrom is None:
        diameter_angstrom = 0.9 * head.box_size * head.pixel_size_angstrom
    known = {f.name for f in fields(Classify2DConfig)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise TypeError(f"classify2d: unknown options {unknown}")
    config = Classify2DConfig(n_classes=n_classes, diameter_angstrom=diameter_angstrom, **options)
    particles = _checked(head, config, images)
    load = (lambda idx: load_particle_images(particles, idx)) if images is None else (lambda idx: images[idx])
    data = SingleParticleData(particles, load, config.diameter_angstrom, config.apply_ctf)
    bar = progress("classify2d", config.max_iter * len(particles)) if progress else None
    if out is None:
        state = run_classify2d(data, config, progress=bar)
        return Classify2DResult(state.classes, classified_particles(particles, state), state, config)
    run = RunDirectory(out)
    identity = {"inputs": {"particles": input_identity(source), "images": input_identity(images)},
                "config": config.to_dict(), "seed": config.seed, "cryoalign_version": __version__,
                "command": sys.argv}
    done = run.start(identity, resume)
    start: Classify2DState | None = (load_state(run.iteration_dir(done) / "state.npz", Classify2DState)
                                     if done else None)
    if bar and done:
        bar(done * len(particles))
    pixel = particles.pixel_size_angstrom

    def checkpoint(new: Classify2DState) -> None:
        def write(folder: Path) -> None:
            save_state(folder / "state.npz", new)
            write_stack(folder / "classes.mrcs", new.classes, pixel)
            write_particles(folder / "particles.star", classified_particles(particles, new))
        run.commit_iteration(new.iteration, write)
        write_json(run.path / "metrics.json", {"seed": config.seed, "config": config.to_dict(),
                                               "iterations": list(new.history)})
        h = new.history[-1]
        run.log(f"iteration {new.iteration}: {h['fraction_changed_class']:.3f} changed class, scored to "
                f"{h['scored_radius_shells']:g} shells, resolution {h['resolution_angstrom']:.1f} Å, "
                f"re-seeded {h['reseeded_classes']}; {h['seconds']:.1f} s")

    state = run_classify2d(data, config, start, checkpoint, bar)
    _gallery(run.path / "gallery.png", state)
    return Classify2DResult(state.classes, classified_particles(particles, state), state, config, run.path)

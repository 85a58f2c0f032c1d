"""The oracle classifier of a simulated mixture folder (``cryoalign simulate mixture``):
its good particles scored against every true map at their true poses
(:func:`cryoalign.validate.classes.oracle_classes`), under the white noise it was made with."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cryoalign.errors import InputError
from cryoalign.fourier.slicing import prepare_transform
from cryoalign.geometry.rotations import euler_to_matrix
from cryoalign.io.mrc import read_map
from cryoalign.io.relion import load_particle_images, read_particles
from cryoalign.refinement.particle_data import SingleParticleData
from cryoalign.simulate.mixture import TRUE_STATE
from cryoalign.validate.classes import (
    ClassMatch,
    OracleResult,
    matched_assignment,
    oracle_classes,
    white_inv_sigma2,
)


@dataclass(frozen=True)
class MixtureOracle:
    """The oracle on a mixture's good particles: ``indices`` ``(N,)`` (rows of
    ``particles.star``), its ``result`` and its ``match`` against the true states."""

    indices: np.ndarray
    result: OracleResult
    match: ClassMatch


def mixture_oracle(folder: str | os.PathLike, known_amplitude: bool = True) -> MixtureOracle:
    """The oracle classifier of the mixture in ``folder`` (its ``particles.star``,
    ``simulation.json`` and truth maps; the noise: ``simulation.json``'s white
    ``noise_sigma``)."""
    folder = Path(folder)
    record_path = folder / "simulation.json"
    if not record_path.is_file():
        raise InputError(f"{record_path}: not found; expected a folder of cryoalign simulate mixture")
    record = json.loads(record_path.read_text())
    if record.get("kind") != "spa_mixture" or not record.get("noise_sigma"):
        raise InputError(f"{record_path}: kind {record.get('kind')!r}, noise_sigma "
                         f"{record.get('noise_sigma')!r}: expected a noisy spa_mixture")
    particles = read_particles(folder / "particles.star")
    if TRUE_STATE not in particles.extra:
        raise InputError(f"{folder / 'particles.star'}: column {TRUE_STATE}: expected the "
                         "simulated truth (particles.star, not picked.star)")
    true = np.asarray(particles.extra[TRUE_STATE]).astype(np.int64)
    good = np.flatnonzero(true > 0)
    transforms = [prepare_transform(read_map(folder / name)[0]) for name in record["truth_maps"]]
    data = SingleParticleData(particles, lambda idx: load_particle_images(particles, idx),
                              apply_ctf=record["config"]["apply_ctf"])
    rotations = euler_to_matrix(particles.euler_deg[good])
    origins = particles.origins_angstrom[good] / particles.pixel_size_angstrom
    result = oracle_classes(data.prepare, good, rotations, origins, transforms,
                            white_inv_sigma2(record["noise_sigma"], particles.box_size),
                            known_amplitude=known_amplitude)
    return MixtureOracle(good, result, matched_assignment(result.states, true[good]))


def fsc_to_truth(volume: np.ndarray, truth: np.ndarray, pixel_size_angstrom: float) -> float:
    """FSC 0.5 resolution (Å) of ``volume`` against ``truth`` after the best rotation, shift
    and hand (:func:`cryoalign.runs.evaluation.aligned_to`: a map made without a reference
    sits in a frame and hand of its own)."""
    from cryoalign.runs.evaluation import aligned_to
    from cryoalign.validate.fsc import fsc
    return fsc(aligned_to(volume, truth, pixel_size_angstrom), truth,
               pixel_size_angstrom).resolution_angstrom(0.5)


def classification_against_truth(folder: str | os.PathLike, run: str | os.PathLike) -> dict:
    """The classification in the run folder ``run`` (its ``particles.star`` and
    ``class_NNN.mrc``) against the truth of the mixture ``folder``: the share of the good
    particles in their state's class (best one-to-one match, a junk-flagged particle in no
    class), each state's recall, the confusion (rows: the states; columns: junk, then the
    classes), the class counts, the junk error rates per kind
    (:func:`~cryoalign.validate.classes.junk_error_rates`) and, per state, its class and that
    class map's FSC 0.5 against the state's true map (:func:`fsc_to_truth`)."""
    from cryoalign.simulate.mixture import JUNK_KIND
    from cryoalign.validate.classes import junk_error_rates
    folder, run = Path(folder), Path(run)
    truth = read_particles(folder / "particles.star")
    state = np.asarray(truth.extra[TRUE_STATE]).astype(int)
    kind = np.asarray(truth.extra[JUNK_KIND]).astype(str)
    found = read_particles(run / "particles.star")
    classes = np.asarray(found.extra["rlnClassNumber"]).astype(int)
    junk = (np.asarray(found.extra["rlnCryoalignJunk"]).astype(int) > 0 if "rlnCryoalignJunk" in found.extra
            else np.zeros(len(classes), bool))
    k = int(classes.max())
    match = matched_assignment(np.where(junk, 0, classes), state, include=state > 0)
    report = {"accuracy": match.accuracy, "recall": match.recall, "confusion": match.confusion.tolist(),
              "class_counts": np.bincount(classes, minlength=k + 1)[1:].tolist()}
    if (kind != "none").any() or junk.any():
        report["junk"] = junk_error_rates(junk, kind)
    record = json.loads((folder / "simulation.json").read_text())
    for s, name in enumerate(record["truth_maps"], 1):
        c = match.mapping.get(s)
        if not c:
            continue
        report[f"state{s}_class"] = c
        found_map, true_map = read_map(run / f"class_{c:03d}.mrc")[0], read_map(folder / name)[0]
        report[f"state{s}_fsc05_angstrom"] = fsc_to_truth(found_map, true_map, truth.pixel_size_angstrom)
    return report

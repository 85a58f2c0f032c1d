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

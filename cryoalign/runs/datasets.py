"""Write simulated datasets to disk: MRC stacks, a RELION 3.1 STAR file and a record.

The record ``simulation.json`` holds everything needed to reproduce the dataset (seed,
SNR and the noise sigma it gave, configuration, map source) and the SNR definition;
``truth.mrc`` is the map the particles were projected from (symmetrised or assembled, when
asked), for evaluation; ``particles.star`` holds the true poses, and ``picked.star`` the same
particles without angles or origins, as a picker hands them over (what a refinement is
given: it takes a STAR's origins as its first centres). A
dataset is self-contained: its STAR file names its images relative to its own folder, so
the folder can be moved or copied whole (RELION reads it run from inside that folder).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict
from pathlib import Path
from typing import Iterable

import numba
import numpy as np

from cryoalign import __version__
from cryoalign.errors import InputError
from cryoalign.fourier.frequencies import centered_frequencies
from cryoalign.io.mrc import atomic_target, float32_pieces, write_map
from cryoalign.io.relion import write_particles
from cryoalign.io.tomograms import write_tomogram_table
from cryoalign.optics.noise import (
    NOISE_BLOCK_VALUES,
    add_noise_block,
    item_variances,
    noise_streams,
    sigma_for_snr,
)
from cryoalign.optics.wedge import fourier_weights
from cryoalign.simulate.particles2d import SIMULATION_PAD, SPAConfig, clean_image_chunks, random_particle_set
from cryoalign.simulate.subtomograms import SubtomoConfig, random_subtomo_set, simulate_subtomograms
from cryoalign.types import ParticleSet

SNR_DEFINITION = ("variance of the noise-free particle (CTF/wedge applied) over the whole box, "
                  "averaged over particles, divided by the noise variance")


#: The map the particles were simulated from (after any --sym / --assemble), beside them.
TRUTH_MAP = "truth.mrc"


def write_record(out_dir: Path, record: dict) -> None:
    """Write a dataset's record ``out_dir/simulation.json`` atomically."""
    with atomic_target(out_dir / "simulation.json") as tmp:
        Path(tmp).write_text(json.dumps(record, indent=2, default=str) + "\n")


#: The particles as a picker hands them over, beside the truth's STAR: the same images with no
#: angles and no origins (boxes cut at the picked centres; the simulated shifts are the
#: picking error). What a refinement of simulated data should be given.
PICKED_STAR = "picked.star"


def as_picked(particles: ParticleSet) -> ParticleSet:
    """``particles`` without their poses: zero angles and origins (:data:`PICKED_STAR`)."""
    return particles.replace(euler_deg=np.zeros_like(particles.euler_deg),
                             origins_angstrom=np.zeros_like(particles.origins_angstrom))


def write_tables(out: Path, particles: ParticleSet, picked: ParticleSet | None = None) -> None:
    """``out/particles.star`` (the truth) and ``out/`` :data:`PICKED_STAR` (``picked``,
    default :func:`as_picked` of the particles), their images named relative to ``out``."""
    picked = as_picked(particles) if picked is None else picked
    write_particles(out / "particles.star", particles.replace(root=str(out)), project=out)
    write_particles(out / PICKED_STAR, picked.replace(root=str(out)), project=out)


def write_noisy_stack(path: Path, chunks: Iterable[tuple[slice, np.ndarray]], shape: tuple[int, int, int],
                      pixel_size_angstrom: float, snr: float | None, rng: np.random.Generator,
                      signal: np.ndarray | None = None) -> float:
    """Write the clean images ``chunks`` yields (``(slice, images (n, D, D))``, in order) as
    an MRC stack ``shape`` ``(N, D, D)``, then add white Gaussian noise (drawn from ``rng``'s
    :func:`~cryoalign.optics.noise.noise_streams`) of the sigma that gives ``snr`` for the
    mean variance of the rows ``signal`` ``(N,)`` bool (default all: the good particles of
    a mixture set the noise of its junk too). Returns the sigma (0 for ``snr=None``)."""
    n, d = shape[0], shape[1]
    keep = np.ones(n, dtype=bool) if signal is None else np.asarray(signal, dtype=bool)
    sigma = 0.0
    with float32_pieces(path, shape, pixel_size_angstrom, stack=True) as stack:
        variances = []
        for sl, images in chunks:
            stack.write(sl.start, images)           # to disk in a thread (no GIL), memory flat in N
            if snr is not None:
                variances.extend(item_variances(images[keep[sl]]).tolist())
        if snr is not None:
            if not variances:
                raise InputError(f"{path}: no particle carries signal; the SNR needs some")
            sigma = sigma_for_snr(math.fsum(variances) / len(variances), snr)
            streams = noise_streams(rng, n * d * d)
            stack.update_blocks(lambda i, values: add_noise_block(values, sigma, streams[i]),
                                NOISE_BLOCK_VALUES, numba.get_num_threads())
    return sigma


def write_spa_dataset(out_dir: str | os.PathLike, volume: np.ndarray, pixel_size_angstrom: float,
                      config: SPAConfig, particles: ParticleSet | None = None,
                      map_source: str = "") -> dict:
    """Simulate single-particle images and write ``particles.mrcs``, ``particles.star``
    (true poses, origins and CTFs) and ``simulation.json`` into ``out_dir``.

    ``particles`` fixes the poses, origins and CTFs (as ``relion_project --ang`` does);
    without it they are drawn from ``config`` with ``config.seed``. Returns the record.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(config.seed)
    d = volume.shape[0]
    if particles is None:
        particles = random_particle_set(config, d, pixel_size_angstrom, rng)
    else:
        names = tuple(f"{i + 1:06d}@particles.mrcs" for i in range(len(particles)))
        particles = particles.replace(image_names=names, root=str(out),
                                      pixel_size_angstrom=pixel_size_angstrom, box_size=d)
    # the tables first: formatted in a thread beside the image kernels, they would hold the
    # GIL the kernels' Python glue waits for (10^5 particles: 14 s instead of 11 s)
    write_map(out / TRUTH_MAP, volume, pixel_size_angstrom)
    write_tables(out, particles)
    sigma = write_noisy_stack(out / "particles.mrcs", clean_image_chunks(volume, particles, config.apply_ctf),
                              (len(particles), d, d), pixel_size_angstrom, config.snr, rng)
    record = {"kind": "spa", "cryoalign_version": __version__, "seed": config.seed,
              "snr": config.snr, "snr_definition": SNR_DEFINITION, "noise_sigma": sigma,
              "n_particles": len(particles), "box_size": d,
              "pixel_size_angstrom": pixel_size_angstrom, "map_source": map_source,
              "truth_map": TRUTH_MAP, "projector": {"interpolation": "trilinear", "pad": SIMULATION_PAD},
              "config": asdict(config)}
    write_record(out, record)
    return record


def write_subtomo_dataset(out_dir: str | os.PathLike, volume: np.ndarray,
                          pixel_size_angstrom: float, config: SubtomoConfig,
                          map_source: str = "") -> dict:
    """Simulate subtomograms and write one MRC per particle (``subtomograms/``), its
    Fourier weight as a full-box, ``fftshift``-ed MRC (``weights/``, zero frequency at
    ``D//2``, referenced by ``rlnCtfImage``), ``particles.star``, the tilt range of each
    tomogram in ``tomograms.star`` (:mod:`cryoalign.io.tomograms`) and ``simulation.json``."""
    out = Path(out_dir)
    (out / "subtomograms").mkdir(parents=True, exist_ok=True)
    (out / "weights").mkdir(exist_ok=True)
    rng = np.random.default_rng(config.seed)
    d = volume.shape[0]
    particles, tomogram = random_subtomo_set(config, d, pixel_size_angstrom, rng)
    tilts = [config.tomograms[t] for t in tomogram]
    subtomos, _, sigma = simulate_subtomograms(volume, particles, tilts, config.snr, rng,
                                               with_ctf=config.ctf_3d)
    full = fourier_weights(centered_frequencies((d, d, d)), particles, tilts, config.ctf_3d)
    ctf_names = []
    for i, name in enumerate(particles.image_names):
        write_map(out / name, subtomos[i], pixel_size_angstrom)
        # a wedge is shared by a tomogram's particles; a 3D CTF is the particle's own
        weight_name = (f"weights/particle_{i + 1:06d}_ctf3d.mrc" if config.ctf_3d
                       else f"weights/tomo{tomogram[i] + 1}_wedge.mrc")
        if config.ctf_3d or weight_name not in ctf_names:
            write_map(out / weight_name, full[i], pixel_size_angstrom)
        ctf_names.append(weight_name)
    particles = particles.replace(ctf_image_names=tuple(ctf_names), root=str(out))
    write_particles(out / "particles.star", particles, project=out)
    write_map(out / TRUTH_MAP, volume, pixel_size_angstrom)
    write_tomogram_table(out / "tomograms.star",
                         {f"tomo{t + 1}": g for t, g in enumerate(config.tomograms)})
    record = {"kind": "subtomo", "cryoalign_version": __version__, "seed": config.seed,
              "snr": config.snr, "snr_definition": SNR_DEFINITION, "noise_sigma": sigma,
              "n_particles": len(particles), "box_size": d,
              "pixel_size_angstrom": pixel_size_angstrom, "map_source": map_source,
              "tomograms": {f"tomo{t + 1}": asdict(g) for t, g in enumerate(config.tomograms)},
              "truth_map": TRUTH_MAP, "config": asdict(config)}
    write_record(out, record)
    return record

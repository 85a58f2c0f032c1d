"""Write a simulated mixture (:mod:`cryoalign.simulate.mixture`): one shuffled stack of the
states' particles and junk, the truth beside it, the picks without it.

Files: ``particles.mrcs``; ``particles.star`` (true poses, origins, CTFs and the truth
columns :data:`~cryoalign.simulate.mixture.TRUE_STATE` /
:data:`~cryoalign.simulate.mixture.JUNK_KIND`); ``picked.star`` (no poses, no origins, no
truth: what a classification is given); ``truth_001.mrc`` ... one map per state,
``junk_protein.mrc`` (when there is junk protein) and ``simulation.json``.

The noise: one sigma for every image, set from the good particles' SNR (the variance of
their noise-free images, CTF applied, averaged over the good particles alone); noise boxes
and junk protein get that same sigma, as junk on a micrograph shares its noise.
The seed's generator draws, in order: every image's pose, origin and CTF
(:func:`~cryoalign.simulate.particles2d.random_particle_set`), the shuffle, the default
junk protein (:func:`~cryoalign.simulate.mixture.junk_blobs`), then the noise.
"""

from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path

import numpy as np

from cryoalign import __version__
from cryoalign.errors import InputError
from cryoalign.io.mrc import write_map
from cryoalign.runs.datasets import (
    SNR_DEFINITION,
    as_picked,
    write_noisy_stack,
    write_record,
    write_tables,
)
from cryoalign.simulate.mixture import TRUTH_COLUMNS, MixtureConfig, junk_blobs, truth_columns
from cryoalign.simulate.particles2d import SIMULATION_PAD, SPAConfig, random_particle_set, source_image_chunks

#: The noise of a mixture: the good particles' SNR sets one sigma for all.
MIXTURE_SNR_DEFINITION = (SNR_DEFINITION + ", over the good particles (states) only; noise "
                          "boxes and junk protein get the same noise sigma")
JUNK_MAP = "junk_protein.mrc"


def truth_map_name(state: int) -> str:
    """``truth_001.mrc`` for state 1 (1-based, as :data:`~cryoalign.simulate.mixture.TRUE_STATE`)."""
    return f"truth_{state:03d}.mrc"


def _check_maps(volumes: list[np.ndarray], names: list[str]) -> None:
    shape = volumes[0].shape
    for volume, name in zip(volumes, names):
        if volume.ndim != 3 or volume.shape != shape or shape[0] != shape[1] or shape[0] % 2:
            raise InputError(f"{name}: map shape {volume.shape}: expected the even cubic box of "
                             f"the first state, {shape}")


def write_mixture_dataset(out_dir: str | os.PathLike, states: list[np.ndarray],
                          pixel_size_angstrom: float, mixture: MixtureConfig, config: SPAConfig,
                          junk_volume: np.ndarray | None = None,
                          map_sources: list[str] | None = None, junk_source: str = "") -> dict:
    """Simulate the mixture ``mixture`` of the maps ``states`` ``(D, D, D)`` (one per state)
    and write it into ``out_dir`` (module docstring); ``config`` sets the CTFs, shifts,
    SNR and seed (its ``n_particles`` must be ``mixture.total``). ``junk_volume``: the
    junk protein (default: :func:`~cryoalign.simulate.mixture.junk_blobs`). Returns the
    record (``simulation.json``)."""
    sources_text = list(map_sources or [f"state {k + 1}" for k in range(len(states))])
    if len(states) != len(mixture.state_counts) or len(sources_text) != len(states):
        raise InputError(f"{len(states)} maps for {len(mixture.state_counts)} state counts: "
                         "expected one count per map")
    if config.n_particles != mixture.total:
        raise ValueError(f"config.n_particles {config.n_particles}: expected the mixture's "
                         f"{mixture.total}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(config.seed)
    volumes = [np.asarray(v, dtype=np.float32) for v in states]
    d = volumes[0].shape[0]
    particles = random_particle_set(config, d, pixel_size_angstrom, rng)
    sources = mixture.sources(rng)
    if mixture.junk_protein:
        if junk_volume is None:
            junk_volume, junk_source = junk_blobs(volumes, rng), "blobs (junk_blobs)"
        _check_maps(volumes + [np.asarray(junk_volume)], sources_text + [junk_source or "junk map"])
        volumes.append(np.asarray(junk_volume, dtype=np.float32))
        write_map(out / JUNK_MAP, volumes[-1], pixel_size_angstrom)
    else:
        _check_maps(volumes, sources_text)
    truth = truth_columns(sources, len(states))
    particles = particles.replace(extra={**particles.extra, **truth})
    picked = as_picked(particles)
    picked = picked.replace(extra={k: v for k, v in picked.extra.items() if k not in TRUTH_COLUMNS})
    for k, volume in enumerate(volumes[:len(states)]):
        write_map(out / truth_map_name(k + 1), volume, pixel_size_angstrom)
    write_tables(out, particles, picked)
    good = (sources >= 0) & (sources < len(states))
    sigma = write_noisy_stack(out / "particles.mrcs",
                              source_image_chunks(volumes, sources, particles, config.apply_ctf),
                              (len(particles), d, d), pixel_size_angstrom, config.snr, rng, good)
    record = {"kind": "spa_mixture", "cryoalign_version": __version__, "seed": config.seed,
              "snr": config.snr, "snr_definition": MIXTURE_SNR_DEFINITION, "noise_sigma": sigma,
              "n_particles": len(particles), "state_counts": list(mixture.state_counts),
              "junk_noise": mixture.junk_noise, "junk_protein": mixture.junk_protein,
              "box_size": d, "pixel_size_angstrom": pixel_size_angstrom,
              "truth_maps": [truth_map_name(k + 1) for k in range(len(states))],
              "map_sources": sources_text,
              "junk_map": JUNK_MAP if mixture.junk_protein else None,
              "junk_source": junk_source if mixture.junk_protein else None,
              "truth_columns": list(TRUTH_COLUMNS),
              "projector": {"interpolation": "trilinear", "pad": SIMULATION_PAD},
              "config": asdict(config)}
    write_record(out, record)
    return record

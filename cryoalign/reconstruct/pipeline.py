"""Reconstruction from known poses: gold-standard half maps, their FSC, a Wiener-filtered map.

Particles are streamed in chunks through a loader (``indices -> images``), so peak memory
is the accumulators plus one chunk, whatever the number of particles. The half sets come
from ``rlnRandomSubset`` when the STAR file has it, otherwise from a seeded split
that shares every tomogram / micrograph (``rlnTomoName``, else ``rlnMicrographName``)
between the halves.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from cryoalign.errors import InputError
from cryoalign.fourier.filters import soft_sphere_mask
from cryoalign.fourier.transforms import rfft_centered
from cryoalign.geometry.rotations import euler_to_matrix
from cryoalign.geometry.symmetry import point_group
from cryoalign.optics.ctf import ctf_values, insertion_ctf
from cryoalign.reconstruct.backproject import (
    Accumulator,
    central_section,
    combine,
    insert_sections,
    reconstruct_map,
    symmetrised,
)
from cryoalign.types import FSCCurve, ParticleSet, WeightedPoses
from cryoalign.validate.fsc import fsc, ssnr_from_half_fsc

ImageLoader = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class ReconstructConfig:
    """Options of a reconstruction from known poses.

    ``wiener``: filter with the SSNR from the half-map FSC (RELION's auto-refine rule);
    otherwise divide by the weights with a 1e-3 floor (``relion_reconstruct``'s default).
    ``mask_diameter_angstrom``: soft spherical mask for the FSC and the output maps.
    ``max_frequency``: image coefficients beyond this frequency (cycles per pixel) are not
    inserted, and the accumulators hold only the padded grid's block it needs (0.5: all;
    e.g. the current resolution of a refinement iteration, to insert only what is used).
    ``symmetry``: a point group (RELION's name, :func:`~cryoalign.geometry.symmetry.point_group`);
    each half's accumulator is summed over it before the division (RELION's ``--sym``).
    ``kernel``: the insertion kernel of 2D images, ``"numpy"`` (numba) or ``"jax"``
    (:func:`~cryoalign.reconstruct.backproject.insert_spectra`).
    """

    apply_ctf: bool = True
    pad: int = 2
    threads: int = 1
    chunk_size: int = 256
    wiener: bool = True
    mask_diameter_angstrom: float | None = None
    seed: int = 0
    max_frequency: float = 0.5
    symmetry: str = "C1"
    kernel: str = "numpy"


@dataclass(frozen=True)
class Reconstruction:
    """Result: the combined map, both half maps, their FSC and the half assignment (1/2)."""

    full: np.ndarray
    half1: np.ndarray
    half2: np.ndarray
    half_fsc: FSCCurve
    subsets: np.ndarray
    pixel_size_angstrom: float


def image_copies(particles: ParticleSet) -> np.ndarray:
    """``(N,)`` the image each particle row shows: equal labels for rows that name the same
    image (``rlnImageName``, ``000007@a.mrcs`` and ``7@a.mrcs`` alike), e.g. the symmetry
    mates of ``cryoalign expand``; labels number the images in order of first appearance."""
    keys = []
    for name in particles.image_names:
        head, at, rest = name.partition("@")
        keys.append(f"{int(head)}@{rest}" if at and head.strip().isdigit() else name)
    _, first, inverse = np.unique(np.asarray(keys, dtype=object), return_index=True,
                                  return_inverse=True)
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    return rank[inverse.reshape(-1)]


def _check_copies_in_one_half(particles: ParticleSet, subsets: np.ndarray, copies: np.ndarray) -> None:
    """Refuse a given ``rlnRandomSubset`` that puts copies of one image in both halves."""
    for h in (1, 2):
        seen = np.zeros(copies.max() + 1, dtype=bool)
        seen[copies[subsets == h]] = True
        if h == 1:
            in_one = seen
            continue
        both = np.flatnonzero(in_one & seen)
        if both.size:
            rows = np.flatnonzero(copies == both[0])
            halves = ", ".join(f"particle {r + 1} in half {subsets[r]}" for r in rows[:4])
            raise InputError(
                f"column rlnRandomSubset: expected every copy of an image in one half set, got "
                f"image {particles.image_names[rows[0]]!r} (rlnImageName) in both ({halves}; "
                f"{both.size} images in all): the half maps would share its noise and the FSC "
                "would overstate the resolution. Give each image's copies one rlnRandomSubset "
                "(expand a STAR file that has the column) or drop the column for a seeded split")


def half_subsets(particles: ParticleSet, seed: int) -> np.ndarray:
    """``(N,)`` half-set labels 1/2: ``rlnRandomSubset`` if set, else a seeded split of
    every tomogram (``rlnTomoName``) or micrograph (``rlnMicrographName``) between the halves.

    The seeded split shuffles the particles within each micrograph, puts the micrographs
    in a seeded order and deals the particles out alternately, so the halves differ by at
    most one particle overall and in each micrograph: both halves see every micrograph's
    defocus and every tomogram's wedge (a split keeping micrographs whole leaves two
    tomograms in one half each, and 28/1/1 particles as 29 against 1). Raises
    :class:`~cryoalign.errors.InputError` for a set that has no two halves: fewer than two
    particles, or ``rlnRandomSubset`` values other than 1 and 2, or one of them missing.

    Rows that show the same image (:func:`image_copies`: the same ``rlnImageName``, as the
    symmetry mates ``cryoalign expand`` writes) share one noise: the seeded split deals out
    images, every copy of an image to the same half, and a given ``rlnRandomSubset`` that
    puts copies of one image in both halves is refused (an InputError naming the image)."""
    n = len(particles)
    copies = image_copies(particles)
    if particles.random_subset is not None:
        subsets = np.asarray(particles.random_subset, dtype=np.int64)
        bad = ~np.isin(subsets, (1, 2))
        if bad.any():
            raise InputError(f"column rlnRandomSubset: expected 1 or 2, got {subsets[bad][0]} "
                             f"(particle {np.nonzero(bad)[0][0] + 1})")
        missing = [h for h in (1, 2) if not np.any(subsets == h)]
        if missing:
            raise InputError(f"column rlnRandomSubset: expected particles in both half sets 1 "
                             f"and 2, got none in half {missing[0]} ({n} particles; drop the "
                             "column for a seeded split)")
        _check_copies_in_one_half(particles, subsets, copies)
        return subsets
    if copies.max() + 1 < n:                   # deal out images; each copy goes with its image
        first = np.unique(copies, return_index=True)[1]
        return half_subsets(particles.take(first), seed)[copies]
    if n < 2:
        raise InputError(f"particles: expected at least 2 for two half sets, got {n}")
    rng = np.random.default_rng(seed)
    groups = next((particles.extra[c] for c in ("rlnTomoName", "rlnMicrographName")
                   if c in particles.extra), None)
    if groups is None:
        return rng.permutation(np.arange(n) % 2) + 1
    labels = np.unique(np.asarray(groups).astype(str), return_inverse=True)[1].reshape(-1)
    order = rng.permutation(n)                              # shuffled within each group
    group_rank = rng.permutation(labels.max() + 1)          # groups in a seeded order
    order = order[np.argsort(group_rank[labels[order]], kind="stable")]
    subsets = np.empty(n, dtype=np.int64)
    subsets[order] = (np.arange(n) + rng.integers(2)) % 2 + 1
    return subsets


def check_usable(particles: ParticleSet, seed: int, apply_ctf: bool,
                 source: str = "") -> np.ndarray:
    """Refuse, before any work, a particle set that cannot be reconstructed as asked: 2D
    images without defocus while ``apply_ctf``, or a set with no two half sets; return its
    half split (:func:`half_subsets`). The :class:`~cryoalign.errors.InputError` starts
    with ``source`` (the STAR file), when given."""
    prefix = f"{source}: " if source else ""
    if particles.dimensionality == 2 and apply_ctf and not np.any(particles.ctf.defocus_u_angstrom):
        raise InputError(f"{prefix}column rlnDefocusU: expected each particle's defocus (missing "
                         "or all 0: no CTF to correct); use --no-ctf for images without a CTF")
    try:
        return half_subsets(particles, seed)
    except InputError as err:
        raise InputError(f"{prefix}{err}") from None


def accumulate_images(particles: ParticleSet, load_images: ImageLoader, indices: np.ndarray,
                      config: ReconstructConfig, progress: Callable[[int], None] | None = None,
                      poses: WeightedPoses | None = None) -> Accumulator:
    """Insert the 2D particles ``indices`` with their CTFs, at their STAR poses and origins
    or, with ``poses`` (indexed like ``indices``), at each candidate pose of positive weight.
    Phase-flipped images go in times ``|CTF|``, CTF-premultiplied ones as they are, each
    with weight ``CTF^2`` (RELION's ``reconstructor.cpp``, :func:`~cryoalign.optics.ctf.insertion_ctf`)."""
    d, pixel = particles.box_size, particles.pixel_size_angstrom
    if poses is None:
        poses = WeightedPoses(euler_to_matrix(particles.euler_deg[indices])[:, None],
                              particles.origins_angstrom[indices, None, :2] / pixel,
                              np.ones((len(indices), 1)))
    acc = Accumulator.empty(d, config.pad, config.threads, config.max_frequency)
    # only the coefficients inserted are kept, shifted and CTF-weighted
    section = central_section(d, min(config.max_frequency, acc.max_frequency))
    for start in range(0, len(indices), config.chunk_size):
        sl = slice(start, start + config.chunk_size)
        chunk = indices[sl]
        coefficients = rfft_centered(load_images(chunk).astype(np.float32), 2).reshape(len(chunk), -1)
        coefficients = coefficients[:, section.index]
        ctf = data_ctf = None
        if config.apply_ctf:       # RELION's weighting of flipped / premultiplied images
            ctf, data_ctf = ctf_values(section.points[:, 0] / pixel, section.points[:, 1] / pixel,
                                       particles.ctf.take(chunk), np.float32), None
            flipped, pre = (None if f is None else np.asarray(f)[chunk]
                            for f in (particles.ctf_phase_flipped, particles.ctf_premultiplied))
            if np.any(flipped) or np.any(pre):
                data_ctf = insertion_ctf(ctf, flipped, pre)[0]
        # candidates of zero posterior weight add nothing: only the others are inserted, each
        # particle's candidates in a row (nearby planes, whose grid voxels are still in cache)
        pairs = np.argwhere(poses.weights[sl] > 0)                      # (particle, candidate)
        for first in range(0, len(pairs), config.chunk_size):
            row, m = pairs[first:first + config.chunk_size].T
            insert_sections(acc, poses.rotations[sl][row, m], section, coefficients[row],
                            None if ctf is None else ctf[row], poses.weights[sl][row, m],
                            poses.origins_px[sl][row, m], config.kernel,
                            None if data_ctf is None else data_ctf[row])
        if progress is not None:
            progress(len(chunk))
    return acc


def reconstruct_particles(particles: ParticleSet, load_images: ImageLoader,
                          config: ReconstructConfig = ReconstructConfig(),
                          progress: Callable[[int], None] | None = None) -> Reconstruction:
    """Half maps, their FSC and the combined map of 2D particles with known poses (symmetric
    under ``config.symmetry``)."""
    if particles.dimensionality != 2:
        raise InputError("particles: expected 2D images for reconstruct_particles; "
                         "subtomograms are averaged by `cryoalign sta`")
    subsets = check_usable(particles, config.seed, config.apply_ctf)
    operators = point_group(config.symmetry).operators
    halves = [symmetrised(accumulate_images(particles, load_images, np.nonzero(subsets == h)[0], config,
                                            progress), operators) for h in (1, 2)]
    d, pixel = particles.box_size, particles.pixel_size_angstrom
    mask = None
    if config.mask_diameter_angstrom:
        mask = soft_sphere_mask(d, 0.5 * config.mask_diameter_angstrom / pixel)
    raw = [reconstruct_map(a) for a in halves]
    half_fsc = fsc(raw[0], raw[1], pixel, mask)
    if config.wiener:
        half_ssnr = ssnr_from_half_fsc(half_fsc.values, full_map=False)
        maps = [reconstruct_map(a, half_ssnr) for a in halves]
        full = reconstruct_map(combine(*halves), ssnr_from_half_fsc(half_fsc.values))
    else:
        maps, full = raw, reconstruct_map(combine(*halves))
    if mask is not None:
        maps, full = [m * mask for m in maps], full * mask
    return Reconstruction(full=full, half1=maps[0], half2=maps[1], half_fsc=half_fsc,
                          subsets=subsets, pixel_size_angstrom=pixel)

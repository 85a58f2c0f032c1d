"""Reading and checking the image files a particle set names: 2D stacks, 3D subtomograms and
their ``rlnCtfImage`` Fourier weights. Every refusal is an :class:`InputError` naming the
file, the field, the particle and what was expected."""

from __future__ import annotations

import os

import numpy as np

from ..types import ParticleSet
from .errors import InputError
from .mrc import open_stack, read_from_stack, read_map
from .relion_paths import locate, resolve_image_path


def check_header(f: str, particles: ParticleSet, shape: tuple, voxel: float) -> None:
    d = particles.box_size
    if tuple(shape) != (d,) * len(shape):
        raise InputError.at(f, "box size", f"{d} pixels (particles.box_size)",
                            got=tuple(shape))
    ps = particles.pixel_size_angstrom
    if voxel > 0 and abs(voxel - ps) > 0.01 * ps:
        raise InputError.at(f, "header voxel size", f"{ps:g} Å within 1% (pixel size of the "
                            f"particles in {particles.root})", got=round(voxel, 6))


def load_particle_images(particles: ParticleSet, indices) -> np.ndarray:
    """Images of particles ``indices``: float32 (n, D, D), or (n, D, D, D) for 3D.

    Reads are grouped by file, contiguous image runs as slices. Raises
    :class:`InputError` for a missing file, an image number past the stack end, a box
    other than ``particles.box_size`` or a header pixel size off by more than 1%.
    """
    idx = np.asarray(indices, dtype=np.int64).reshape(-1)
    d, dim = particles.box_size, particles.dimensionality
    out = np.empty((idx.size,) + (d,) * dim, dtype=np.float32)
    by_file: dict[str, list[tuple[int, int | None, int]]] = {}
    for pos, i in enumerate(idx):
        f, k = resolve_image_path(particles, int(i))
        by_file.setdefault(f, []).append((pos, k, int(i)))
    for f, items in by_file.items():
        if not os.path.isfile(f):
            raise InputError.at(f, "file", "an existing image file",
                                where=f"not found; rlnImageName of particle {items[0][2]}: "
                                f"{particles.image_names[items[0][2]]!r}")
        if dim == 3:
            vol, voxel = read_map(f)
            check_header(f, particles, vol.shape, voxel)
            for pos, _, _ in items:
                out[pos] = vol
            continue
        with open_stack(f) as s:
            check_header(f, particles, s.shape[1:], s.voxel_size_angstrom)
            ks = np.array([0 if k is None else k for _, k, _ in items], dtype=np.int64)
            past = np.flatnonzero(ks >= len(s))
            if past.size:
                j = items[int(past[0])][2]
                raise InputError.at(f, "image index", f"an image number <= stack length "
                                    f"{len(s)}", got=particles.image_names[j],
                                    where=f"particle {j}")
            images = read_from_stack(s, ks)
            check_finite(f, images, [(k, j) for (_, k, j) in items], particles)
            out[[pos for pos, _, _ in items]] = images
    return out


def check_finite(f: str, images: np.ndarray, labels, particles: ParticleSet) -> None:
    """InputError naming the file, image and particle of the first image with NaN/Inf."""
    ok = np.isfinite(images.reshape(len(images), -1)).all(axis=1)
    if not ok.all():
        k, j = labels[int(np.flatnonzero(~ok)[0])]
        raise InputError.at(f, "pixel values", "finite numbers (no NaN or Inf)",
                            where=f"image {1 if k is None else k + 1}, particle {j + 1}: "
                            f"{particles.image_names[j]!r}")


def check_particle_files(particles: ParticleSet, scan_values: bool = True,
                         chunk_images: int = 1024) -> None:
    """Check every file the particles name before any heavy work: each image file exists,
    is a complete MRC of the data set's box and pixel size (within 1%), every image number
    is within its stack, every ``rlnCtfImage`` volume is readable and of the same box;
    with ``scan_values`` also that every referenced image is finite (one read of the data,
    ``chunk_images`` images at a time). Raises :class:`InputError` naming the file, the
    field, the particle and what was expected."""
    by_file: dict[str, list[tuple[int, int | None]]] = {}
    for i in range(len(particles)):
        f, k = resolve_image_path(particles, i)
        by_file.setdefault(f, []).append((i, k))
    for f, items in by_file.items():
        first = items[0][0]
        if not os.path.isfile(f):
            raise InputError.at(f, "file", "an existing image file",
                                where=f"not found; rlnImageName of particle {first + 1}: "
                                f"{particles.image_names[first]!r}")
        if particles.dimensionality == 3:
            vol, voxel = read_map(f)              # read_map checks the values are finite
            check_header(f, particles, vol.shape, voxel)
            continue
        with open_stack(f) as s:
            check_header(f, particles, s.shape[1:], s.voxel_size_angstrom)
            ks = np.array([0 if k is None else k for _, k in items], dtype=np.int64)
            past = np.flatnonzero(ks >= len(s))
            if past.size:
                j = items[int(past[0])][0]
                raise InputError.at(f, "image index", f"an image number <= stack length "
                                    f"{len(s)}", got=particles.image_names[j],
                                    where=f"rlnImageName of particle {j + 1}")
        if not scan_values:
            continue
        order = np.argsort(ks, kind="stable")
        for a in range(0, len(order), chunk_images):
            sel = order[a:a + chunk_images]
            with open_stack(f) as s:      # mapped per chunk: the pages read do not pile up in RSS
                images = read_from_stack(s, ks[sel])
            check_finite(f, images, [(int(ks[m]), items[m][0]) for m in sel], particles)
    if particles.ctf_image_names is not None:
        for name in dict.fromkeys(particles.ctf_image_names):
            path = locate(particles.root, name)
            volume, voxel = read_map(path)
            check_header(path, particles, volume.shape, voxel)


def load_fourier_weights(particles: ParticleSet, indices) -> np.ndarray:
    """The ``rlnCtfImage`` Fourier weights (wedge or 3D CTF, full box with zero frequency at
    ``D//2``) of 3D particles ``indices`` on the rfft grid: float32 ``(n, D, D, D//2 + 1)``.
    A file shared by many particles (one wedge per tomogram) is read once."""
    from cryoalign.fourier.transforms import centered_full_to_rfft
    if particles.ctf_image_names is None:
        raise InputError(f"{particles.root}: column rlnCtfImage: expected a Fourier weight "
                         "volume per subtomogram")
    cache: dict[str, np.ndarray] = {}
    out = []
    for i in np.asarray(indices):
        name = particles.ctf_image_names[i]
        if name not in cache:
            path = locate(particles.root, name)
            volume, voxel = read_map(path)
            check_header(path, particles, volume.shape, voxel)
            cache[name] = centered_full_to_rfft(volume).astype(np.float32)
        out.append(cache[name])
    return np.stack(out)

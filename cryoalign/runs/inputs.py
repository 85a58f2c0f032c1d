"""What the library's runs take as input: the particles as the refinement sees them, and
the identity of each input that a run folder records (to refuse continuing another run)."""

from __future__ import annotations

import hashlib
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np

from cryoalign.errors import InputError
from cryoalign.fourier.frequencies import rfft_frequencies
from cryoalign.io.mrc import read_map
from cryoalign.io.relion import load_fourier_weights, load_particle_images
from cryoalign.io.rundir import file_identity
from cryoalign.optics.wedge import fourier_weights
from cryoalign.refinement.config import RefineConfig
from cryoalign.refinement.particle_data import ParticleData, SingleParticleData, SubtomogramData
from cryoalign.types import ParticleSet, TiltGeometry

PathLike = str | Path


def particle_data(particles: ParticleSet, config: RefineConfig, wedge_aware: bool = True,
                  tilts: list[TiltGeometry] | None = None, images: np.ndarray | None = None,
                  weights: np.ndarray | None = None) -> ParticleData:
    """The particles as the refinement sees them: 2D images with CTFs, or subtomograms with
    their Fourier weights (``weights``, ``(N, D, D, D//2 + 1)`` on the rfft grid, else the
    wedges of ``tilts``, one per particle, else the ``rlnCtfImage`` volumes). The images or
    volumes come from ``images`` ``(N, D, D[, D])`` when given, else from the files the
    STAR names (:mod:`cryoalign.refinement.particle_data`)."""
    load = ((lambda idx: load_particle_images(particles, idx)) if images is None
            else (lambda idx: images[idx]))
    if particles.dimensionality == 3:
        if weights is not None:
            load_weights = lambda idx: weights[idx]                        # noqa: E731
        elif tilts is not None:
            grid = rfft_frequencies((particles.box_size,) * 3)
            load_weights = lambda idx: fourier_weights(grid, particles,    # noqa: E731
                                                       [tilts[i] for i in idx], with_ctf=False)
        elif particles.ctf_image_names is None:
            raise InputError(f"{particles.root}: column rlnCtfImage: expected each subtomogram's "
                             "Fourier weight (missing wedge) volume, or a tilt range "
                             "(--tilt-range or --tomograms)")
        else:
            load_weights = lambda idx: load_fourier_weights(particles, idx)  # noqa: E731
        return SubtomogramData(particles, load, load_weights, config.diameter_angstrom, wedge_aware)
    return SingleParticleData(particles, load, config.image_mask_diameter_angstrom, config.apply_ctf)


def input_identity(source) -> dict | None:
    """A run input's identity: a file's path, size and SHA-256, or an array's shape and
    SHA-256 (``None``: not given)."""
    if source is None:
        return None
    if isinstance(source, (str, Path)):
        return file_identity(Path(source))
    digest = hashlib.sha256()
    if isinstance(source, ParticleSet):
        table = {f.name: getattr(source, f.name) for f in fields(source) if f.name != "ctf"}
        for name, value in sorted({**table, **asdict(source.ctf), **source.extra}.items()):
            digest.update(name.encode())
            digest.update(np.ascontiguousarray(value).tobytes() if isinstance(value, np.ndarray)
                          else repr(value).encode())
        return {"particle_set": len(source), "sha256": digest.hexdigest()}
    array = np.ascontiguousarray(source)
    digest.update(array.tobytes())
    return {"array": list(array.shape), "sha256": digest.hexdigest()}


def read_volume(source, what: str, box_size: int, name: str, boxes: str = "the particles'",
                pixel_size_angstrom: float | None = None) -> tuple[np.ndarray, float]:
    """A volume given as an MRC path or an array, checked to be ``box_size``^3 (the box of
    ``boxes``, for the message); its voxel size (Å; 0 for an array).

    With ``pixel_size_angstrom`` (that of ``boxes``) a file's header voxel size must be
    within 1% of it: a header of 0 (unset) is refused as well, since the map's scale is then
    unknown (an array has no header: it is taken to be on the particles' grid)."""
    volume, voxel = read_map(source) if isinstance(source, (str, Path)) else (np.asarray(source), 0.0)
    if volume.shape != (box_size,) * 3:
        box = f"{volume.shape[0]} px" if len(set(volume.shape)) == 1 else str(volume.shape)
        raise InputError(f"{name}: box {box}: expected {boxes} {box_size} px ({what})")
    if pixel_size_angstrom is not None and isinstance(source, (str, Path)):
        check_voxel_size(voxel, pixel_size_angstrom, name, boxes)
    return volume, voxel


def check_voxel_size(voxel: float, pixel_size_angstrom: float, name: str,
                     boxes: str = "the particles'") -> None:
    """Refuse a map file whose header voxel size (``voxel``, Å) is 0 (unset) or differs from
    ``pixel_size_angstrom`` (that of ``boxes``) by more than 1%, naming both and the file."""
    if voxel == 0:
        raise InputError(f"{name}: header voxel size (cella / mx): 0 Å (unset): expected {boxes} "
                         f"{pixel_size_angstrom:g} Å; set the header (e.g. relion_image_handler "
                         f"--i {Path(name).name} --o fixed.mrc --angpix {pixel_size_angstrom:g})")
    if abs(voxel - pixel_size_angstrom) > 0.01 * pixel_size_angstrom:
        raise InputError(f"{name}: pixel size {voxel} Å: expected {boxes} "
                         f"{pixel_size_angstrom} Å within 1%")


def read_solvent_mask(source, box_size: int, boxes: str = "the particles'",
                      pixel_size_angstrom: float | None = None,
                      what: str = "solvent mask") -> np.ndarray | None:
    """A mask (``what``: a solvent mask, a focus mask; MRC path or array, ``None``: none) of
    ``box_size``^3, values in [0, 1]; a file's voxel size checked against
    ``pixel_size_angstrom`` (:func:`read_volume`)."""
    if source is None:
        return None
    name = str(source) if isinstance(source, (str, Path)) else what
    mask, _ = read_volume(source, f"a {what}", box_size, name, boxes, pixel_size_angstrom)
    if not np.all(np.isfinite(mask)) or mask.min() < -1e-3 or mask.max() > 1 + 1e-3 or mask.max() <= 0:
        raise InputError(f"{name}: values {mask.min():g}..{mask.max():g}: expected a {what} "
                         "with values in [0, 1], not all zero")
    return np.clip(mask, 0.0, 1.0)


def check_diameter(diameter_angstrom: float, box_size: int, pixel_size_angstrom: float, name: str,
                   is_default: bool, option: str = "diameter_angstrom (--diameter)") -> None:
    """Refuse a particle diameter larger than the box (``box_size`` x the pixel size): it
    sets the reference's sphere, the FSC's and the search radius, none of which can reach
    past the box. ``is_default``: the value is the options' default (said in the message)."""
    box = box_size * pixel_size_angstrom
    if diameter_angstrom > box:
        default = " (the default)" if is_default else ""
        raise InputError(f"{option} = {diameter_angstrom:g} Å{default}: larger than the box of {name}, "
                         f"{box_size} px x {pixel_size_angstrom:g} Å = {box:g} Å: expected the "
                         "particle's diameter, at most the box")


def read_map_pair(first: PathLike, second: PathLike, angpix: float | None = None
                  ) -> tuple[np.ndarray, np.ndarray, float]:
    """Two maps of the same box and pixel size, and that pixel size (Å): ``angpix`` if
    given, else the first map's header (the second's must agree within 1%)."""
    a, pa = read_map(first)
    b, pb = read_map(second)
    if a.shape != b.shape:
        raise InputError(f"{second}: box {b.shape} differs from {first}'s {a.shape}")
    pixel = angpix or pa
    if not pixel > 0:
        raise InputError(f"{first}: header voxel size is 0; give --angpix")
    if angpix is None and pb > 0 and abs(pa - pb) > 0.01 * pa:
        raise InputError(f"{second}: pixel size {pb} Å differs from {first}'s {pa} Å")
    return a, b, pixel

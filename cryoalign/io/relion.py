"""RELION particle tables (STAR 3.0 and 3.1+) <-> :class:`~cryoalign.types.ParticleSet`.

Image names are found as RELION and cryoalign write them (:func:`locate`): against the STAR
file's folder (``ParticleSet.root``), else the working directory (RELION's project folder),
else each folder above the STAR file's. Written names are relative to the working directory
(the project folder RELION runs in) when the file and the STAR file are inside it, absolute
otherwise. A particle without ``rlnDefocusU`` gets defocus 0: callers treat defocus 0 as "no
CTF information". Only one pixel size per data set is supported for now.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Sequence
from functools import cached_property

import numpy as np
import pandas as pd

from ..types import CTFParams, ParticleSet
from .errors import InputError
from .mrc import header_info, open_stack, read_from_stack, read_map
from .star import read_star, write_star

PathLike = str | os.PathLike

# (column, default) of per-particle CTF fields; None: no default (see _ctf).
_CTF_COLUMNS = {"defocus_angle_deg": ("rlnDefocusAngle", 0.0),
                "phase_shift_deg": ("rlnPhaseShift", 0.0),
                "bfactor_angstrom2": ("rlnCtfBfactor", 0.0),
                "scale": ("rlnCtfScalefactor", 1.0)}
# Used only when a file has no defocus at all (then the CTF is unused anyway).
_OPTICS_DEFAULTS = {"rlnVoltage": 300.0, "rlnSphericalAberration": 2.7,
                    "rlnAmplitudeContrast": 0.1}
# Optics values cryoalign refuses outside their physical range (expected, test).
_OPTICS_RANGES = {
    "rlnVoltage": ("an acceleration voltage > 0 kV", lambda x: x > 0),
    "rlnSphericalAberration": ("a spherical aberration >= 0 mm", lambda x: x >= 0),
    "rlnAmplitudeContrast": ("an amplitude contrast in [0, 1)", lambda x: (x >= 0) & (x < 1))}
# RELION 3.1 columns that change the model but are not used here, with their neutral value.
_IGNORED_OPTICS = {"rlnBeamTiltX": 0.0, "rlnBeamTiltY": 0.0, "rlnMagMat00": 1.0,
                   "rlnMagMat01": 0.0, "rlnMagMat10": 0.0, "rlnMagMat11": 1.0}
_ANGLES = (("rlnAngleRot", -360.0, 360.0), ("rlnAngleTilt", 0.0, 180.0),
           ("rlnAnglePsi", -360.0, 360.0))
_AXES = "XYZ"
_PIXEL_COLUMNS = ("rlnImagePixelSize", "rlnPixelSize", "rlnDetectorPixelSize",
                  "rlnMagnification")
_CONSUMED = {"rlnImageName", "rlnDefocusU", "rlnDefocusV", "rlnOpticsGroup",
             "rlnRandomSubset", "rlnCtfImage", *(c for c, _ in _CTF_COLUMNS.values()),
             *_OPTICS_DEFAULTS, *(a for a, _, _ in _ANGLES), *_PIXEL_COLUMNS,
             *(f"rlnOrigin{a}" for a in _AXES), *(f"rlnOrigin{a}Angst" for a in _AXES)}


def split_image_name(name: str) -> tuple[int | None, str]:
    """``'000007@stack.mrcs'`` -> ``(7, 'stack.mrcs')``; a plain path -> ``(None, path)``.

    A RELION ``:mrc``/``:mrcs`` type suffix is kept in the path part. Raises ``ValueError``
    if the number is not an integer >= 1 or the path is empty.
    """
    if "@" in name:
        head, path = name.split("@", 1)
        if not head.strip().isdigit() or int(head) < 1 or not path:
            raise ValueError(name)
        return int(head), path
    if not name:
        raise ValueError(name)
    return None, name


def _file_part(path: str) -> str:
    """Strip RELION's ``:mrc``/``:mrcs`` file type suffix."""
    for suffix in (":mrcs", ":mrc"):
        if path.endswith(suffix):
            return path[: -len(suffix)]
    return path


class _Table:
    """One STAR block with validated numeric access; ``where`` labels rows in errors."""

    def __init__(self, path: str, df: pd.DataFrame, label: str = ""):
        self.path, self.df, self.label = path, df, label

    def __contains__(self, col: str) -> bool:
        return col in self.df.columns

    def where(self, row: int) -> str:
        return f"{self.label}row {row + 1}"

    def numbers(self, col: str) -> np.ndarray:
        """Column ``col`` as finite float64; InputError naming column and row otherwise."""
        s = self.df[col]
        if pd.api.types.is_numeric_dtype(s) and not pd.api.types.is_bool_dtype(s):
            arr = s.to_numpy(dtype=np.float64, na_value=np.nan)
        else:
            arr = np.empty(len(s))
            for r, v in enumerate(s):
                try:
                    arr[r] = float(v)
                except (TypeError, ValueError):
                    raise InputError.at(self.path, f"column {col}", "a number", got=str(v),
                                        where=self.where(r)) from None
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            r = int(bad[0])
            raise InputError.at(self.path, f"column {col}", "a finite number",
                                got=str(s.iloc[r]), where=self.where(r))
        return arr

    def integers(self, col: str) -> np.ndarray:
        arr = self.numbers(col)
        bad = np.flatnonzero(arr != np.round(arr))
        if bad.size:
            r = int(bad[0])
            raise InputError.at(self.path, f"column {col}", "an integer", got=str(arr[r]),
                                where=self.where(r))
        return arr.astype(np.int64)

    def texts(self, col: str) -> tuple[str, ...]:
        out = []
        for r, v in enumerate(self.df[col]):
            if not isinstance(v, str) or not v:
                raise InputError.at(self.path, f"column {col}", "a file name", got=str(v),
                                    where=self.where(r))
            out.append(v)
        return tuple(out)


def _nonzero_list(text) -> bool:
    """Whether a RELION list value such as ``[0.1,-0.2]`` holds a nonzero number."""
    numbers = re.findall(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?", str(text))
    return any(float(x) != 0.0 for x in numbers)


def _check_range(path: str, col: str, values: np.ndarray, expected: str, ok) -> None:
    """InputError naming ``col`` and the first row whose value fails ``ok``."""
    bad = np.flatnonzero(~ok(values))
    if bad.size:
        r = int(bad[0])
        raise InputError.at(path, f"column {col}", expected, got=float(values[r]),
                            where=f"row {r + 1}")


def _one_value(path: str, col: str, values: np.ndarray, why: str) -> float:
    """The single value of ``values`` (relative spread <= 1e-6), else InputError."""
    uniq = np.unique(values)
    if uniq.size and np.ptp(uniq) > 1e-6 * max(abs(uniq).max(), 1e-12):
        shown = ", ".join(f"{u:g}" for u in uniq[:5])
        raise InputError.at(path, f"column {col}", f"a single value ({why})", got=shown)
    return float(uniq[0])


class _Reader:
    """Holds the parsed tables of one STAR file while a ParticleSet is assembled."""

    def __init__(self, star_path: PathLike, need_images: bool = True):
        self.path = os.fspath(star_path)
        self.root = os.path.dirname(os.path.abspath(self.path))
        blocks = read_star(self.path)
        if "particles" in blocks and "optics" in blocks:
            self.parts = _Table(self.path, blocks["particles"])
            self.optics = _Table(self.path, blocks["optics"], "data_optics ")
        else:
            self.parts = _Table(self.path, self._legacy_block(blocks))
            self.optics = None
        if "rlnImageName" not in self.parts and need_images:
            raise InputError.at(self.path, "column rlnImageName",
                                "a column of image names (required)", where="missing")
        if len(self.parts.df) == 0:
            raise InputError.at(self.path, "particles", "at least one particle row")
        self.names = (self.parts.texts("rlnImageName") if "rlnImageName" in self.parts
                      else tuple(f"{i + 1:06d}@particles.mrcs" for i in range(len(self.parts.df))))
        self.optics_row = self._optics_rows() if self.optics else None
        if "rlnImageName" in self.parts:     # the folder the names are relative to, fixed now
            self.root = names_root(self.root, _path_part(self.names[0]))

    def _legacy_block(self, blocks: dict) -> pd.DataFrame:
        if "particles" in blocks:
            return blocks["particles"]
        with_names = [b for b in blocks.values() if "rlnImageName" in b.columns]
        if len(blocks) == 1 or len(with_names) == 1:
            return with_names[0] if with_names else next(iter(blocks.values()))
        raise InputError.at(self.path, "data blocks", "data_optics + data_particles "
                            "(RELION 3.1) or a single particle block (RELION 3.0)",
                            got=[f"data_{k}" for k in blocks])

    def _optics_rows(self) -> np.ndarray:
        """For each particle, the row of its optics group in data_optics."""
        if "rlnOpticsGroup" not in self.optics:
            raise InputError.at(self.path, "column rlnOpticsGroup (data_optics)",
                                "a column of optics group numbers", where="missing")
        groups = self.optics.integers("rlnOpticsGroup")
        if "rlnOpticsGroup" not in self.parts:
            if len(groups) == 1:
                return np.zeros(len(self.names), dtype=np.int64)
            raise InputError.at(self.path, "column rlnOpticsGroup", "a column of optics "
                                "group numbers (several optics groups)", where="missing")
        wanted = self.parts.integers("rlnOpticsGroup")
        row_of = {int(g): r for r, g in enumerate(groups)}
        for r, g in enumerate(wanted):
            if int(g) not in row_of:
                raise InputError.at(self.path, "column rlnOpticsGroup",
                                    f"a group listed in data_optics {sorted(row_of)}",
                                    got=int(g), where=self.parts.where(r))
        return np.array([row_of[int(g)] for g in wanted], dtype=np.int64)

    def column(self, col: str) -> np.ndarray | None:
        """Per-particle values of ``col`` from data_optics (joined) or the particle table."""
        if self.optics is not None and col in self.optics:
            return self.optics.numbers(col)[self.optics_row]
        if col in self.parts:
            return self.parts.numbers(col)
        return None

    @cached_property
    def first_header(self) -> tuple[str, tuple[int, int, int], float]:
        """``(file, (nz, ny, nx), voxel size Å)`` of the first particle's image file."""
        try:
            _, rel = split_image_name(self.names[0])
        except ValueError:
            raise InputError.at(self.path, "column rlnImageName", "'N@path' with N >= 1 or a "
                                "plain path", got=self.names[0], where=self.parts.where(0)) from None
        f = locate(self.root, rel)
        try:
            shape, voxel = header_info(f)
        except InputError as err:                 # say which STAR row named the file
            raise InputError(f"{err} (rlnImageName {self.names[0]!r}, {self.parts.where(0)} "
                             f"of {self.path}; needed for the pixel size, box or "
                             "dimensionality the STAR file does not give)") from err
        return f, shape, voxel

    def pixel_size(self, from_header: bool = True) -> float | None:
        """The data set's pixel size (Å) from the STAR columns, else (``from_header``) the
        first image's header; ``None`` without either."""
        why = "one pixel size per data set is supported for now"
        for col in ("rlnImagePixelSize", "rlnPixelSize"):
            v = self.column(col)
            if v is not None:
                _check_range(self.path, col, v, "a pixel size > 0 Å", lambda x: x > 0)
                return _one_value(self.path, col, v, why)
        det, mag = self.column("rlnDetectorPixelSize"), self.column("rlnMagnification")
        if det is not None and mag is not None:
            _check_range(self.path, "rlnMagnification", mag, "a number > 0", lambda x: x > 0)
            _check_range(self.path, "rlnDetectorPixelSize", det, "a pixel size > 0 µm",
                         lambda x: x > 0)
            return _one_value(self.path, "rlnDetectorPixelSize*1e4/rlnMagnification",
                              det * 1e4 / mag, why)
        if not from_header:
            return None
        f, _, voxel = self.first_header
        if voxel <= 0:
            raise InputError.at(self.path, "pixel size", "rlnImagePixelSize, rlnPixelSize, "
                                "rlnDetectorPixelSize+rlnMagnification, or a nonzero voxel "
                                f"size in the header of {f}", got=voxel)
        return voxel

    def dimensionality(self) -> int:
        v = self.column("rlnImageDimensionality")
        if v is not None:
            d = int(_one_value(self.path, "rlnImageDimensionality", v, "one per data set"))
            if d not in (2, 3):
                raise InputError.at(self.path, "column rlnImageDimensionality", "2 or 3",
                                    got=d)
            return d
        if "rlnOriginZAngst" in self.parts or "rlnOriginZ" in self.parts:
            return 3
        if any("@" in n for n in self.names):
            return 2
        f, (nz, ny, nx), _ = self.first_header
        return 3 if nz == ny == nx > 1 and not f.endswith(".mrcs") else 2

    def box_size(self) -> int:
        v = self.column("rlnImageSize")
        if v is not None:
            _check_range(self.path, "rlnImageSize", v, "a box size > 0 pixels",
                         lambda x: (x > 0) & (x == np.round(x)))
            return int(_one_value(self.path, "rlnImageSize", v, "one box size per data set"))
        return int(self.first_header[1][2])

    def validate_names(self, dimensionality: int) -> None:
        for r, name in enumerate(self.names):
            try:
                index, _ = split_image_name(name)
            except ValueError:
                raise InputError.at(self.path, "column rlnImageName", "'N@path' with N >= 1 "
                                    "or a plain path", got=name, where=self.parts.where(r)) from None
            if dimensionality == 3 and index is not None:
                raise InputError.at(self.path, "column rlnImageName", "a plain path per 3D "
                                    "subtomogram (no 'N@')", got=name,
                                    where=self.parts.where(r))

    def angles(self) -> np.ndarray:
        out = np.zeros((len(self.names), 3))
        for k, (col, lo, hi) in enumerate(_ANGLES):
            if col in self.parts:
                v = self.parts.numbers(col)
                bad = np.flatnonzero((v < lo) | (v > hi))
                if bad.size:
                    r = int(bad[0])
                    raise InputError.at(self.path, f"column {col}",
                                        f"an angle in [{lo:g}, {hi:g}] degrees",
                                        got=float(v[r]), where=self.parts.where(r))
                out[:, k] = v
        return out

    def origins(self, dimensionality: int, pixel_size: float) -> np.ndarray:
        out = np.zeros((len(self.names), dimensionality))
        for k, a in enumerate(_AXES[:dimensionality]):
            if f"rlnOrigin{a}Angst" in self.parts:
                out[:, k] = self.parts.numbers(f"rlnOrigin{a}Angst")
            elif f"rlnOrigin{a}" in self.parts:  # RELION 3.0: pixels
                out[:, k] = self.parts.numbers(f"rlnOrigin{a}") * pixel_size
        return out

    def ctf(self) -> CTFParams:
        n = len(self.names)
        du = self.column("rlnDefocusU")
        fields = {"defocus_u_angstrom": np.zeros(n) if du is None else du}
        dv = self.column("rlnDefocusV")
        fields["defocus_v_angstrom"] = fields["defocus_u_angstrom"].copy() if dv is None else dv
        for key, (col, default) in _CTF_COLUMNS.items():
            v = self.column(col)
            fields[key] = np.full(n, default) if v is None else v
        for key, col in (("voltage_kv", "rlnVoltage"), ("cs_mm", "rlnSphericalAberration"),
                         ("amplitude_contrast", "rlnAmplitudeContrast")):
            v = self.column(col)
            if v is None and du is not None:
                raise InputError.at(self.path, f"column {col}", "a value (needed with "
                                    "rlnDefocusU), in data_optics or per particle",
                                    where="missing")
            fields[key] = np.full(n, _OPTICS_DEFAULTS[col]) if v is None else v
        for col, (expected, ok) in _OPTICS_RANGES.items():
            v = self.column(col)
            if v is not None:
                _check_range(self.path, col, v, expected, ok)
        return CTFParams(**fields)

    def warn_ignored(self) -> None:
        """Log a warning naming the RELION 3.1 optics columns present with values that would
        change the result but that cryoalign does not model."""
        found = []
        for col, neutral in _IGNORED_OPTICS.items():
            v = self.column(col)
            if v is not None and np.any(np.abs(v - neutral) > 1e-9):
                found.append(col)
        for col in ("rlnOddZernike", "rlnEvenZernike"):
            table = self.optics if self.optics is not None and col in self.optics else self.parts
            if col in table and any(_nonzero_list(x) for x in table.df[col]):
                found.append(col)
        if found:
            logging.getLogger("cryoalign.io").warning(
                "%s: %s present but not modelled by cryoalign (beam tilt, aberrations and "
                "anisotropic magnification are ignored; correct them in RELION first, e.g. "
                "relion_ctf_refine, or expect a lower resolution)", self.path, ", ".join(found))

    def particles(self) -> ParticleSet:
        self.warn_ignored()
        dim = self.dimensionality()
        self.validate_names(dim)
        pixel = self.pixel_size()
        parts = self.parts
        extra = {c: parts.df[c].to_numpy() for c in parts.df.columns if c not in _CONSUMED}
        return ParticleSet(
            image_names=self.names, euler_deg=self.angles(),
            origins_angstrom=self.origins(dim, pixel), ctf=self.ctf(),
            pixel_size_angstrom=pixel, box_size=self.box_size(), dimensionality=dim,
            root=self.root,
            random_subset=(parts.integers("rlnRandomSubset")
                           if "rlnRandomSubset" in parts else None),
            ctf_image_names=parts.texts("rlnCtfImage") if "rlnCtfImage" in parts else None,
            optics_group=(parts.integers("rlnOpticsGroup")
                          if self.optics is not None and "rlnOpticsGroup" in parts else None),
            extra=extra)


def read_particles(star_path: PathLike) -> ParticleSet:
    """Read a RELION 3.0 or 3.1+ particle STAR file.

    3.1+: ``data_optics`` joined to ``data_particles`` on ``rlnOpticsGroup``; origins in Å.
    3.0: one block, optics per particle, origins ``rlnOriginX/Y/Z`` in pixels (converted
    to Å). Pixel size: ``rlnImagePixelSize`` / ``rlnPixelSize`` /
    ``rlnDetectorPixelSize*1e4/rlnMagnification`` / first image file's header. Missing
    angles, origins -> 0; missing defocus -> 0 (no CTF information). Unknown particle
    columns go to ``extra``. Raises :class:`InputError` for invalid content.
    """
    return _Reader(star_path).particles()


def read_poses(star_path: PathLike, pixel_size_angstrom: float, box_size: int) -> ParticleSet:
    """The poses, origins and CTFs of a 2D particle STAR file that need not name any image
    (what ``relion_project --ang`` takes), for projecting a map of ``pixel_size_angstrom``
    and ``box_size``. Image names are ``NNNNNN@particles.mrcs`` in row order (the images
    to be written); a STAR file's own pixel size converts RELION 3.0 pixel origins, the
    map's otherwise. Raises :class:`InputError` as :func:`read_particles` does."""
    reader = _Reader(star_path, need_images=False)
    reader.warn_ignored()
    star_pixel = reader.pixel_size(from_header=False)
    return ParticleSet(
        image_names=tuple(f"{i + 1:06d}@particles.mrcs" for i in range(len(reader.names))),
        euler_deg=reader.angles(),
        origins_angstrom=reader.origins(2, star_pixel or pixel_size_angstrom), ctf=reader.ctf(),
        pixel_size_angstrom=pixel_size_angstrom, box_size=box_size, dimensionality=2,
        root=reader.root, extra={})


def _path_part(name: str) -> str:
    """The path part of an image name (the whole name if it does not parse)."""
    try:
        return split_image_name(name)[1]
    except ValueError:
        return name


def names_root(star_dir: str, name: str) -> str:
    """The absolute folder a STAR file's names are relative to: the folder (of those
    :func:`locate` tries, in its order) where ``name`` exists; ``star_dir`` if none.
    Fixed when the file is read, so a dask worker in another working directory finds the
    same files."""
    found = locate(star_dir, name)
    rel = _file_part(name)
    if os.path.isabs(rel) or not found.endswith(os.sep + os.path.normpath(rel)):
        return os.path.abspath(star_dir)
    return found[: -len(os.path.normpath(rel))].rstrip(os.sep) or os.sep


def locate(root: str, name: str) -> str:
    """The absolute file a STAR file's ``name`` (no ``N@`` part) denotes.

    Tried in order: the STAR file's folder ``root`` (cryoalign's own layout); the working
    directory (RELION's: names relative to the project folder its jobs run in, as in
    ``Refine3D/job010/run_data.star`` naming ``Extract/job005/a.mrcs``); each folder above
    ``root`` (the same project read from elsewhere). The first that exists wins; if none
    does, the reading against ``root``, for the error message."""
    rel = _file_part(name)
    here = os.path.normpath(os.path.join(os.path.abspath(root), rel))
    if os.path.isabs(rel) or os.path.exists(here):
        return here
    tried = [os.path.abspath(rel)]
    parent = os.path.dirname(os.path.abspath(root))
    while True:
        tried.append(os.path.normpath(os.path.join(parent, rel)))
        if os.path.dirname(parent) == parent:
            break
        parent = os.path.dirname(parent)
    return next((f for f in tried if os.path.exists(f)), here)


def written_name(name: str, root: str, star_path: str, project: str | None = None) -> str:
    """``name`` (read against ``root``) as the STAR file ``star_path`` written now names it:
    relative to ``project`` (default: the working directory, where RELION runs) when both
    the file and ``star_path`` are inside it, absolute otherwise (a STAR file outside the
    project is then read from anywhere); the ``N@`` part and a ``:mrcs`` suffix are kept."""
    index, rel = split_image_name(name)
    suffix = rel[len(_file_part(rel)):]
    full = locate(root, rel)
    base = os.path.abspath(os.getcwd() if project is None else project)
    inside = all(os.path.commonpath([f, base]) == base
                 for f in (full, os.path.abspath(star_path)))
    new = (os.path.relpath(full, base) if inside else full).replace(os.sep, "/") + suffix
    return new if index is None else f"{name.split('@', 1)[0]}@{new}"


def written_names(names: Sequence[str], root: str, star_path: str,
                  project: PathLike | None = None) -> list[str]:
    """:func:`written_name` of each of ``names``, each file located once (a stack's
    particles share one file)."""
    files: dict[str, str] = {}
    out = []
    for name in names:
        index, rel = split_image_name(name)
        if rel not in files:
            files[rel] = written_name(rel, root, star_path, project)
        out.append(files[rel] if index is None else f"{name.split('@', 1)[0]}@{files[rel]}")
    return out


def _check_shapes(path: str, p: ParticleSet) -> None:
    n, dim = len(p), p.dimensionality
    if dim not in (2, 3):
        raise InputError.at(path, "dimensionality", "2 or 3", got=dim)
    checks = {"euler_deg": (np.shape(p.euler_deg), (n, 3)),
              "origins_angstrom": (np.shape(p.origins_angstrom), (n, dim)),
              "ctf": ((len(p.ctf),), (n,))}
    if p.random_subset is not None:
        checks["random_subset"] = (np.shape(p.random_subset), (n,))
    if p.ctf_image_names is not None:
        checks["ctf_image_names"] = ((len(p.ctf_image_names),), (n,))
    for key, value in p.extra.items():
        checks[f"extra[{key!r}]"] = (np.shape(value)[:1], (n,))
    for key, (got, want) in checks.items():
        if tuple(got) != want:
            raise InputError.at(path, key, f"shape {want}", got=tuple(got))


def write_particles(star_path: PathLike, particles: ParticleSet,
                    optics_group_name: str = "opticsGroup1", project: PathLike | None = None) -> None:
    """Atomically write ``particles`` as a RELION 3.1 STAR file (optics + particles).

    One optics group per unique (voltage, Cs, Q0) triple, numbered in order of first
    appearance; group 1 is named ``optics_group_name``, group k ``<name minus trailing
    digits>k``. Image and ``rlnCtfImage`` names are rewritten as RELION's jobs write them:
    relative to ``project`` (default: the working directory, the folder RELION runs in)
    when the file and this STAR file are inside it, absolute otherwise
    (:func:`written_name`); every cryoalign command finds them again (:func:`locate`).
    ``extra`` columns are appended unchanged.
    """
    path = os.fspath(star_path)
    p = particles
    _check_shapes(path, p)
    n, dim = len(p), p.dimensionality
    triples = np.stack([p.ctf.voltage_kv, p.ctf.cs_mm, p.ctf.amplitude_contrast], axis=1)
    first: dict[tuple, int] = {}
    group = np.array([first.setdefault(tuple(t), len(first) + 1) for t in triples.tolist()],
                     dtype=np.int64)
    base = optics_group_name.rstrip("0123456789") or optics_group_name
    optics = pd.DataFrame({
        "rlnOpticsGroupName": [optics_group_name if k == 1 else f"{base}{k}"
                               for k in first.values()],
        "rlnOpticsGroup": list(first.values()),
        "rlnMicrographOriginalPixelSize": float(p.pixel_size_angstrom),
        "rlnVoltage": [t[0] for t in first], "rlnSphericalAberration": [t[1] for t in first],
        "rlnAmplitudeContrast": [t[2] for t in first],
        "rlnImagePixelSize": float(p.pixel_size_angstrom),
        "rlnImageSize": int(p.box_size), "rlnImageDimensionality": int(dim)})
    cols: dict[str, object] = {
        "rlnImageName": written_names(p.image_names, p.root, path, project)}
    euler = np.asarray(p.euler_deg, dtype=np.float64)
    origins = np.asarray(p.origins_angstrom, dtype=np.float64)
    for k, (col, _, _) in enumerate(_ANGLES):
        cols[col] = euler[:, k]
    for k in range(dim):
        cols[f"rlnOrigin{_AXES[k]}Angst"] = origins[:, k]
    cols.update(rlnDefocusU=p.ctf.defocus_u_angstrom, rlnDefocusV=p.ctf.defocus_v_angstrom)
    for key, (col, _) in _CTF_COLUMNS.items():
        cols[col] = getattr(p.ctf, key)
    cols["rlnOpticsGroup"] = group
    if p.random_subset is not None:
        cols["rlnRandomSubset"] = np.asarray(p.random_subset).astype(np.int64)
    if p.ctf_image_names is not None:
        cols["rlnCtfImage"] = written_names(p.ctf_image_names, p.root, path, project)
    for key, value in p.extra.items():
        if key in cols:
            raise InputError.at(path, f"extra column {key}",
                                "a column that write_particles does not already write")
        cols[key] = np.asarray(value)
    df = pd.DataFrame({k: np.asarray(v) if not isinstance(v, list) else v
                       for k, v in cols.items()}, index=range(n))
    write_star(path, {"optics": optics, "particles": df})


def resolve_image_path(particles: ParticleSet, i: int) -> tuple[str, int | None]:
    """``(absolute file, zero-based image index)`` of particle ``i``; index None for a
    whole-file particle (a 3D subtomogram or a single-image file). The file is found as
    :func:`locate` says."""
    index, rel = split_image_name(particles.image_names[i])
    return locate(particles.root, rel), None if index is None else index - 1


def _check_header(f: str, particles: ParticleSet, shape: tuple, voxel: float) -> None:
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
            _check_header(f, particles, vol.shape, voxel)
            for pos, _, _ in items:
                out[pos] = vol
            continue
        with open_stack(f) as s:
            _check_header(f, particles, s.shape[1:], s.voxel_size_angstrom)
            ks = np.array([0 if k is None else k for _, k, _ in items], dtype=np.int64)
            past = np.flatnonzero(ks >= len(s))
            if past.size:
                j = items[int(past[0])][2]
                raise InputError.at(f, "image index", f"an image number <= stack length "
                                    f"{len(s)}", got=particles.image_names[j],
                                    where=f"particle {j}")
            images = read_from_stack(s, ks)
            _check_finite(f, images, [(k, j) for (_, k, j) in items], particles)
            out[[pos for pos, _, _ in items]] = images
    return out


def _check_finite(f: str, images: np.ndarray, labels, particles: ParticleSet) -> None:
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
            _check_header(f, particles, vol.shape, voxel)
            continue
        with open_stack(f) as s:
            _check_header(f, particles, s.shape[1:], s.voxel_size_angstrom)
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
            _check_finite(f, images, [(int(ks[m]), items[m][0]) for m in sel], particles)
    if particles.ctf_image_names is not None:
        for name in dict.fromkeys(particles.ctf_image_names):
            path = locate(particles.root, name)
            volume, voxel = read_map(path)
            _check_header(path, particles, volume.shape, voxel)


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
            _check_header(path, particles, volume.shape, voxel)
            cache[name] = centered_full_to_rfft(volume).astype(np.float32)
        out.append(cache[name])
    return np.stack(out)

"""Reading RELION particle tables (STAR 3.0 and 3.1+) into a :class:`~cryoalign.types.ParticleSet`.

A particle without ``rlnDefocusU`` gets defocus 0: callers treat defocus 0 as "no CTF
information". Only one pixel size per data set is supported for now. The ``data_optics``
table is kept as read (``ParticleSet.optics``) so that :func:`~cryoalign.io.relion_write.write_particles`
writes it back group by group.
"""

from __future__ import annotations

import logging
import os
from functools import cached_property

import numpy as np
import pandas as pd

from ..types import CTFParams, ParticleSet
from .errors import InputError
from .mrc import header_info
from .relion_paths import locate, names_root, path_part, split_image_name
from .relion_table import (
    ANGLES,
    AXES,
    CONSUMED,
    CTF_COLUMNS,
    CTF_FLAGS,
    IGNORED_OPTICS,
    OPTICS_DEFAULTS,
    OPTICS_RANGES,
    Table,
    check_range,
    nonzero_list,
    one_value,
)
from .star import read_star

PathLike = str | os.PathLike


class Reader:
    """Holds the parsed tables of one STAR file while a ParticleSet is assembled."""

    def __init__(self, star_path: PathLike, need_images: bool = True):
        self.path = os.fspath(star_path)
        self.root = os.path.dirname(os.path.abspath(self.path))
        blocks = read_star(self.path)
        if "particles" in blocks and "optics" in blocks:
            self.parts = Table(self.path, blocks["particles"])
            self.optics = Table(self.path, blocks["optics"], "data_optics ")
        else:
            self.parts = Table(self.path, self._legacy_block(blocks))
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
            self.root = names_root(self.root, path_part(self.names[0]))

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

    def optics_groups(self) -> np.ndarray | None:
        """Each particle's ``rlnOpticsGroup`` (a 3.1 file's single group when the particle
        column is absent); ``None`` for RELION 3.0 files."""
        if self.optics is None:
            return None
        if "rlnOpticsGroup" in self.parts:
            return self.parts.integers("rlnOpticsGroup")
        return self.optics.integers("rlnOpticsGroup")[self.optics_row]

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
                check_range(self.path, col, v, "a pixel size > 0 Å", lambda x: x > 0)
                return one_value(self.path, col, v, why)
        det, mag = self.column("rlnDetectorPixelSize"), self.column("rlnMagnification")
        if det is not None and mag is not None:
            check_range(self.path, "rlnMagnification", mag, "a number > 0", lambda x: x > 0)
            check_range(self.path, "rlnDetectorPixelSize", det, "a pixel size > 0 µm",
                         lambda x: x > 0)
            return one_value(self.path, "rlnDetectorPixelSize*1e4/rlnMagnification",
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
            d = int(one_value(self.path, "rlnImageDimensionality", v, "one per data set"))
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
            check_range(self.path, "rlnImageSize", v, "a box size > 0 pixels",
                         lambda x: (x > 0) & (x == np.round(x)))
            return int(one_value(self.path, "rlnImageSize", v, "one box size per data set"))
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
        for k, (col, lo, hi) in enumerate(ANGLES):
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
        for k, a in enumerate(AXES[:dimensionality]):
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
        for key, (col, default) in CTF_COLUMNS.items():
            v = self.column(col)
            fields[key] = np.full(n, default) if v is None else v
        for key, col in (("voltage_kv", "rlnVoltage"), ("cs_mm", "rlnSphericalAberration"),
                         ("amplitude_contrast", "rlnAmplitudeContrast")):
            v = self.column(col)
            if v is None and du is not None:
                raise InputError.at(self.path, f"column {col}", "a value (needed with "
                                    "rlnDefocusU), in data_optics or per particle",
                                    where="missing")
            fields[key] = np.full(n, OPTICS_DEFAULTS[col]) if v is None else v
        for col, (expected, ok) in OPTICS_RANGES.items():
            v = self.column(col)
            if v is not None:
                check_range(self.path, col, v, expected, ok)
        return CTFParams(**fields)

    def warn_ignored(self) -> None:
        """Log a warning naming the RELION 3.1 optics columns present with values that would
        change the result but that cryoalign does not model."""
        found = []
        for col, neutral in IGNORED_OPTICS.items():
            v = self.column(col)
            if v is not None and np.any(np.abs(v - neutral) > 1e-9):
                found.append(col)
        for col in ("rlnOddZernike", "rlnEvenZernike"):
            table = self.optics if self.optics is not None and col in self.optics else self.parts
            if col in table and any(nonzero_list(x) for x in table.df[col]):
                found.append(col)
        if found:
            logging.getLogger("cryoalign.io").warning(
                "%s: %s present but not modelled by cryoalign (beam tilt, aberrations and "
                "anisotropic magnification are ignored; correct them in RELION first, e.g. "
                "relion_ctf_refine, or expect a lower resolution)", self.path, ", ".join(found))

    def ctf_flags(self) -> dict[str, np.ndarray | None]:
        """Each particle's ``rlnCtfDataArePhaseFlipped`` / ``rlnCtfDataAreCtfPremultiplied``
        (its optics group's, else its own column): ``{ParticleSet field: (N,) bool or None}``,
        ``None`` where the file has no such column."""
        out: dict[str, np.ndarray | None] = {}
        for col, name in CTF_FLAGS.items():
            if self.optics is not None and col in self.optics:
                out[name] = self.optics.flags(col)[self.optics_row]
            elif col in self.parts:
                out[name] = self.parts.flags(col)
            else:
                out[name] = None
        return out

    def optics_table(self) -> dict[str, np.ndarray] | None:
        """``data_optics`` as read (column -> values in row order), or ``None`` (RELION 3.0)."""
        if self.optics is None:
            return None
        return {c: self.optics.df[c].to_numpy() for c in self.optics.df.columns}

    def particles(self) -> ParticleSet:
        self.warn_ignored()
        dim = self.dimensionality()
        self.validate_names(dim)
        pixel = self.pixel_size()
        parts = self.parts
        extra = {c: parts.df[c].to_numpy() for c in parts.df.columns if c not in CONSUMED}
        return ParticleSet(
            image_names=self.names, euler_deg=self.angles(),
            origins_angstrom=self.origins(dim, pixel), ctf=self.ctf(),
            pixel_size_angstrom=pixel, box_size=self.box_size(), dimensionality=dim,
            root=self.root,
            random_subset=(parts.integers("rlnRandomSubset")
                           if "rlnRandomSubset" in parts else None),
            ctf_image_names=parts.texts("rlnCtfImage") if "rlnCtfImage" in parts else None,
            optics_group=self.optics_groups(), optics=self.optics_table(),
            extra=extra, **self.ctf_flags())


def read_particles(star_path: PathLike) -> ParticleSet:
    """Read a RELION 3.0 or 3.1+ particle STAR file.

    3.1+: ``data_optics`` joined to ``data_particles`` on ``rlnOpticsGroup``; origins in Å.
    3.0: one block, optics per particle, origins ``rlnOriginX/Y/Z`` in pixels (converted
    to Å). Pixel size: ``rlnImagePixelSize`` / ``rlnPixelSize`` /
    ``rlnDetectorPixelSize*1e4/rlnMagnification`` / first image file's header. Missing
    angles, origins -> 0; missing defocus -> 0 (no CTF information). Unknown particle
    columns go to ``extra``. Raises :class:`InputError` for invalid content.
    """
    return Reader(star_path).particles()


def read_poses(star_path: PathLike, pixel_size_angstrom: float, box_size: int) -> ParticleSet:
    """The poses, origins and CTFs of a 2D particle STAR file that need not name any image
    (what ``relion_project --ang`` takes), for projecting a map of ``pixel_size_angstrom``
    and ``box_size``. Image names are ``NNNNNN@particles.mrcs`` in row order (the images
    to be written); a STAR file's own pixel size converts RELION 3.0 pixel origins, the
    map's otherwise. Raises :class:`InputError` as :func:`read_particles` does."""
    reader = Reader(star_path, need_images=False)
    reader.warn_ignored()
    star_pixel = reader.pixel_size(from_header=False)
    return ParticleSet(
        image_names=tuple(f"{i + 1:06d}@particles.mrcs" for i in range(len(reader.names))),
        euler_deg=reader.angles(),
        origins_angstrom=reader.origins(2, star_pixel or pixel_size_angstrom), ctf=reader.ctf(),
        pixel_size_angstrom=pixel_size_angstrom, box_size=box_size, dimensionality=2,
        root=reader.root, extra={})



"""Tilt ranges per tomogram: the missing wedges of subtomograms without weight volumes.

A tomogram table is a STAR file with one row per tomogram::

    data_tomograms
    loop_
    _rlnTomoName              #1     (or _rlnMicrographName)
    _cryoalignTiltMin         #2     degrees
    _cryoalignTiltMax         #3     degrees
    _cryoalignTiltAxisAngle   #4     degrees from the y axis (optional, 0)

Particles name their tomogram in the same column (``rlnTomoName`` or
``rlnMicrographName``). RELION 3.1 has no columns for a tilt range, hence the
``cryoalign`` prefix; ``cryoalign simulate subtomo`` writes this table beside its particles.
"""

from __future__ import annotations

import os
from dataclasses import asdict

import numpy as np
import pandas as pd

from cryoalign.types import ParticleSet, TiltGeometry

from .errors import InputError
from .star import read_star, write_star

#: Where subtomograms' wedges come from when no weight volumes are given: one tilt
#: geometry for all, or one per tomogram name.
Tilts = dict[str, TiltGeometry] | TiltGeometry

NAME_COLUMNS = ("rlnTomoName", "rlnMicrographName")
TILT_COLUMNS = ("cryoalignTiltMin", "cryoalignTiltMax", "cryoalignTiltAxisAngle")


def write_tomogram_table(path: str | os.PathLike, tilts: dict[str, TiltGeometry]) -> None:
    """Write ``{tomogram name: tilt geometry}`` as a tomogram table (atomically)."""
    df = pd.DataFrame({"rlnMicrographName": list(tilts),
                       "cryoalignTiltMin": [t.min_tilt_deg for t in tilts.values()],
                       "cryoalignTiltMax": [t.max_tilt_deg for t in tilts.values()],
                       "cryoalignTiltAxisAngle": [t.axis_angle_deg for t in tilts.values()]})
    write_star(path, {"tomograms": df})


def read_tomogram_table(path: str | os.PathLike) -> dict[str, TiltGeometry]:
    """``{tomogram name: tilt geometry}`` of a tomogram table; :class:`InputError` names the
    file, the column and the row of anything missing or out of range."""
    blocks = read_star(path)
    df = blocks.get("tomograms", next(iter(blocks.values())))
    name_col = next((c for c in NAME_COLUMNS if c in df.columns), None)
    if name_col is None:
        raise InputError.at(path, "column rlnTomoName", "a tomogram name per row "
                            "(rlnTomoName or rlnMicrographName)")
    out = {}
    for row in range(len(df)):
        values = []
        for col, default in zip(TILT_COLUMNS, (None, None, 0.0)):
            if col not in df.columns:
                if default is None:
                    raise InputError.at(path, f"column {col}", "the tilt range in degrees")
                values.append(default)
                continue
            try:
                values.append(float(df[col].iloc[row]))
            except (TypeError, ValueError):
                raise InputError.at(path, f"column {col}", "a number of degrees",
                                    got=df[col].iloc[row], where=f"row {row + 1}") from None
        try:
            out[str(df[name_col].iloc[row])] = TiltGeometry(*values)
        except ValueError as e:
            raise InputError.at(path, "columns cryoalignTiltMin/Max", str(e).split("expected ")[-1],
                                got=values[:2], where=f"row {row + 1}") from None
    return out


def particle_tilts(particles: ParticleSet, tilts: Tilts,
                   table_path: str | os.PathLike = "tomogram table") -> list[TiltGeometry]:
    """Each particle's tilt geometry: one geometry for all, or looked up by the particle's
    tomogram name (``rlnTomoName`` or ``rlnMicrographName``)."""
    if isinstance(tilts, TiltGeometry):
        return [tilts] * len(particles)
    name_col = next((c for c in NAME_COLUMNS if c in particles.extra), None)
    if name_col is None:
        raise InputError.at(particles.root, "column rlnTomoName",
                            f"each particle's tomogram name, to find its tilt range in {table_path}")
    names = np.asarray(particles.extra[name_col]).astype(str)
    missing = sorted(set(names) - set(tilts))
    if missing:
        raise InputError.at(table_path, f"tomogram {missing[0]!r}",
                            f"a row for every tomogram the particles name ({len(missing)} missing)")
    return [tilts[n] for n in names]


def tilts_record(tilts: Tilts | None, source: str) -> str | dict:
    """A run identity's record of where the wedges come from (``source``: the table's path)."""
    if tilts is None:
        return "rlnCtfImage"
    if isinstance(tilts, TiltGeometry):
        return asdict(tilts)
    return {"table": source, "tomograms": {k: asdict(v) for k, v in tilts.items()}}


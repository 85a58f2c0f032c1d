"""FSC curves as CSV: shell, frequency (1/Å), resolution (Å), one column per curve; and
any other per-shell table (:func:`write_columns_csv`)."""

from __future__ import annotations

import os

import numpy as np

from cryoalign.io.mrc import atomic_target
from cryoalign.types import FSCCurve


def write_fsc_csv(path: str | os.PathLike, curves: dict[str, FSCCurve]) -> None:
    """Write curves sharing one frequency axis (atomically); column names from the labels."""
    first = next(iter(curves.values()))
    f = first.frequency_per_angstrom
    resolution = np.where(f > 0, 1.0 / np.where(f > 0, f, 1.0), np.inf)
    write_columns_csv(path, {"shell": np.arange(len(f)), "frequency_per_angstrom": f,
                             "resolution_angstrom": resolution,
                             **{"fsc_" + label.replace(" ", "_"): c.values for label, c in curves.items()}})


def write_columns_csv(path: str | os.PathLike, columns: dict[str, np.ndarray]) -> None:
    """Write equal-length columns (atomically) under a header of their names; the first
    column as integers, the others to 6 significant digits."""
    rows = np.column_stack([np.asarray(v, dtype=np.float64) for v in columns.values()])
    with atomic_target(path) as tmp:
        np.savetxt(tmp, rows, delimiter=",", header=",".join(columns), comments="",
                   fmt=["%d"] + ["%.6g"] * (rows.shape[1] - 1))


def read_fsc_csv(path: str | os.PathLike) -> dict[str, FSCCurve]:
    """Read the curves of :func:`write_fsc_csv` (labels with ``_`` for spaces, as written:
    ``"half maps"``); the pixel size is the Nyquist shell's resolution over 2."""
    from cryoalign.errors import InputError
    try:
        with open(path) as f:
            columns = f.readline().strip().split(",")
        rows = np.atleast_2d(np.loadtxt(path, delimiter=",", skiprows=1))
    except (OSError, ValueError) as err:
        raise InputError(f"{path}: not a readable FSC table ({err})") from err
    if columns[:3] != ["shell", "frequency_per_angstrom", "resolution_angstrom"]:
        raise InputError(f"{path}: header {columns[:3]}: expected shell, frequency_per_angstrom, "
                         "resolution_angstrom")
    frequency = rows[:, 1]
    pixel = 0.5 / frequency[-1]
    return {name[4:].replace("_", " "): FSCCurve(rows[:, i], frequency, pixel)
            for i, name in enumerate(columns) if name.startswith("fsc_")}

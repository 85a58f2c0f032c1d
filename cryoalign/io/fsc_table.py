"""FSC curves as CSV: shell, frequency (1/Å), resolution (Å), one column per curve."""

from __future__ import annotations

import os

import numpy as np

from cryoalign.io.mrc import atomic_target
from cryoalign.validate.fsc import FSCCurve


def write_fsc_csv(path: str | os.PathLike, curves: dict[str, FSCCurve]) -> None:
    """Write curves sharing one frequency axis (atomically); column names from the labels."""
    first = next(iter(curves.values()))
    f = first.frequency_per_angstrom
    resolution = np.where(f > 0, 1.0 / np.where(f > 0, f, 1.0), np.inf)
    columns = ["shell", "frequency_per_angstrom", "resolution_angstrom"] + [
        "fsc_" + label.replace(" ", "_") for label in curves]
    rows = np.column_stack([np.arange(len(f)), f, resolution] + [c.values for c in curves.values()])
    with atomic_target(path) as tmp:
        np.savetxt(tmp, rows, delimiter=",", header=",".join(columns), comments="",
                   fmt=["%d"] + ["%.6g"] * (rows.shape[1] - 1))

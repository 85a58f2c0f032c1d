"""One block of a RELION STAR file with validated numeric access, and the RELION labels
that cryoalign reads and writes itself (:mod:`cryoalign.io.relion_read`,
:mod:`cryoalign.io.relion_write`). Every refusal is an :class:`InputError` naming the
file, the column and the row."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd

from .errors import InputError

# (column, default) of per-particle CTF fields; None: no default.
CTF_COLUMNS = {"defocus_angle_deg": ("rlnDefocusAngle", 0.0),
               "phase_shift_deg": ("rlnPhaseShift", 0.0),
               "bfactor_angstrom2": ("rlnCtfBfactor", 0.0),
               "scale": ("rlnCtfScalefactor", 1.0)}
# Used only when a file has no defocus at all (then the CTF is unused anyway).
OPTICS_DEFAULTS = {"rlnVoltage": 300.0, "rlnSphericalAberration": 2.7,
                   "rlnAmplitudeContrast": 0.1}
# The CTFParams field of each optics value.
OPTICS_FIELDS = {"rlnVoltage": "voltage_kv", "rlnSphericalAberration": "cs_mm",
                 "rlnAmplitudeContrast": "amplitude_contrast"}
# Optics values cryoalign refuses outside their physical range (expected, test).
OPTICS_RANGES = {
    "rlnVoltage": ("an acceleration voltage > 0 kV", lambda x: x > 0),
    "rlnSphericalAberration": ("a spherical aberration >= 0 mm", lambda x: x >= 0),
    "rlnAmplitudeContrast": ("an amplitude contrast in [0, 1)", lambda x: (x >= 0) & (x < 1))}
# RELION 3.1 columns that change the model but are not used here, with their neutral value.
IGNORED_OPTICS = {"rlnBeamTiltX": 0.0, "rlnBeamTiltY": 0.0, "rlnMagMat00": 1.0,
                  "rlnMagMat01": 0.0, "rlnMagMat10": 0.0, "rlnMagMat11": 1.0}
# What the images already carry (RELION 3.1 rlnCtfDataArePhaseFlipped, RELION 4
# rlnCtfDataAreCtfPremultiplied): the ParticleSet field of each flag.
CTF_FLAGS = {"rlnCtfDataArePhaseFlipped": "ctf_phase_flipped",
             "rlnCtfDataAreCtfPremultiplied": "ctf_premultiplied"}
ANGLES = (("rlnAngleRot", -360.0, 360.0), ("rlnAngleTilt", 0.0, 180.0),
          ("rlnAnglePsi", -360.0, 360.0))
AXES = "XYZ"
PIXEL_COLUMNS = ("rlnImagePixelSize", "rlnPixelSize", "rlnDetectorPixelSize",
                 "rlnMagnification")
# Particle columns read into ParticleSet fields (the others go to ``extra``).
CONSUMED = {"rlnImageName", "rlnDefocusU", "rlnDefocusV", "rlnOpticsGroup",
            "rlnRandomSubset", "rlnCtfImage", *(c for c, _ in CTF_COLUMNS.values()),
            *OPTICS_DEFAULTS, *(a for a, _, _ in ANGLES), *PIXEL_COLUMNS, *CTF_FLAGS,
            *(f"rlnOrigin{a}" for a in AXES), *(f"rlnOrigin{a}Angst" for a in AXES)}


class Table:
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

    def flags(self, col: str) -> np.ndarray:
        """Column ``col`` of RELION booleans (0 or 1) as a bool array."""
        arr = self.numbers(col)
        bad = np.flatnonzero((arr != 0) & (arr != 1))
        if bad.size:
            r = int(bad[0])
            raise InputError.at(self.path, f"column {col}", "0 or 1", got=str(arr[r]),
                                where=self.where(r))
        return arr == 1

    def texts(self, col: str) -> tuple[str, ...]:
        out = []
        for r, v in enumerate(self.df[col]):
            if not isinstance(v, str) or not v:
                raise InputError.at(self.path, f"column {col}", "a file name", got=str(v),
                                    where=self.where(r))
            out.append(v)
        return tuple(out)


def nonzero_list(text) -> bool:
    """Whether a RELION list value such as ``[0.1,-0.2]`` holds a nonzero number."""
    numbers = re.findall(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?", str(text))
    return any(float(x) != 0.0 for x in numbers)


def check_range(path: str, col: str, values: np.ndarray, expected: str, ok) -> None:
    """InputError naming ``col`` and the first row whose value fails ``ok``."""
    bad = np.flatnonzero(~ok(values))
    if bad.size:
        r = int(bad[0])
        raise InputError.at(path, f"column {col}", expected, got=float(values[r]),
                            where=f"row {r + 1}")


def one_value(path: str, col: str, values: np.ndarray, why: str) -> float:
    """The single value of ``values`` (relative spread <= 1e-6), else InputError."""
    uniq = np.unique(values)
    if uniq.size and np.ptp(uniq) > 1e-6 * max(abs(uniq).max(), 1e-12):
        shown = ", ".join(f"{u:g}" for u in uniq[:5])
        raise InputError.at(path, f"column {col}", f"a single value ({why})", got=shown)
    return float(uniq[0])

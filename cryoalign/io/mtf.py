"""A detector's MTF from RELION's STAR table (``rlnResolutionInversePixel``, ``rlnMtfValue``)."""

from __future__ import annotations

import numpy as np

from .errors import InputError
from .star import PathLike, read_star


def read_mtf(path: PathLike, detector_pixel_angstrom: float) -> tuple[np.ndarray, np.ndarray]:
    """``(frequency 1/Å, MTF)`` of a RELION MTF file, its frequencies in 1/pixel of the
    detector (``detector_pixel_angstrom``: the movies' pixel size, RELION's ``--mtf_angpix``).
    Raises :class:`InputError` naming the file and column for a table that is not one."""
    blocks = read_star(path)
    table = next((b for b in blocks.values() if {"rlnResolutionInversePixel", "rlnMtfValue"} <= set(b)), None)
    if table is None:
        raise InputError.at(path, "columns rlnResolutionInversePixel, rlnMtfValue",
                            "an MTF table (RELION's mtf_*.star)")
    frequency = np.asarray(table["rlnResolutionInversePixel"], dtype=np.float64)
    mtf = np.asarray(table["rlnMtfValue"], dtype=np.float64)
    if len(frequency) < 2 or np.any(np.diff(frequency) <= 0) or frequency[0] < 0:
        raise InputError.at(path, "rlnResolutionInversePixel", "at least 2 increasing frequencies >= 0")
    if not np.all(np.isfinite(mtf)) or np.any(mtf < 1e-10):
        raise InputError.at(path, "rlnMtfValue", "values > 0 (the MTF is divided by)")
    return frequency / detector_pixel_angstrom, mtf

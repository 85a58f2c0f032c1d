"""Two half sets held in one frame: their accumulators joined below a resolution.

The likelihood does not change when a map and every pose turn together, so two halves
refined apart can settle in frames of their own. RELION keeps them in one by joining the
halves at low resolution (``--low_resol_join_halves 40``, ``joinTwoHalvesAtLowResolution``
in ``ml_optimiser_mpi.cpp``): inside that radius both half references are made from the
sums of both halves, so both align against the same low-resolution map; beyond it they
stay independent, and so does the FSC there.
"""

from __future__ import annotations

from cryoalign.reconstruct.backproject import Accumulator, shell_of_padded_grid


def join_radius_shells(box_size: int, pixel_size_angstrom: float, join_angstrom: float) -> float:
    """The Fourier radius (shells of the unpadded box) of ``join_angstrom`` (0: none)."""
    return 0.0 if join_angstrom <= 0 else box_size * pixel_size_angstrom / join_angstrom


def joined_at_low_resolution(a: Accumulator, b: Accumulator, radius_shells: float
                             ) -> tuple[Accumulator, Accumulator]:
    """Both half accumulators with their data and weights replaced, on the shells
    ``round(|k| D) <= radius_shells``, by the mean of the two (the same scale as either
    half, so each half's regularisation per shell is unchanged); outside, each its own.
    A radius below 1 shell joins nothing and returns ``(a, b)``."""
    if radius_shells < 1:
        return a, b
    if a.data.shape != b.data.shape:
        raise ValueError(f"half accumulators on grids {a.data.shape} and {b.data.shape}: expected one grid")
    inside = shell_of_padded_grid(a.box_size, a.pad, a.data.shape[0]) <= radius_shells
    mean_data = 0.5 * (a.data[inside] + b.data[inside])
    mean_weight = 0.5 * (a.weight[inside] + b.weight[inside])
    out = []
    for acc in (a, b):
        data, weight = acc.data.copy(), acc.weight.copy()
        data[inside], weight[inside] = mean_data, mean_weight
        out.append(Accumulator(data, weight, acc.box_size, acc.pad, acc.threads))
    return out[0], out[1]


"""Coulomb-potential maps from atomic models (PDB / mmCIF) through gemmi.

``electron``: gemmi's ``DensityCalculatorE`` (Peng's electron scattering factors, with an
isotropic blur); ``gaussian``: each atom a 3D Gaussian of width ``sigma`` weighted by its
atomic number (a cheap, dependency-light model). The model's centroid is put at the
box centre ``D//2``; the map is ``(D, D, D)`` ``[z, y, x]`` float32.
"""

from __future__ import annotations

from pathlib import Path

import gemmi
import numpy as np
from scipy.ndimage import gaussian_filter

from cryoalign.errors import InputError


def _atoms(path: str | Path) -> tuple[np.ndarray, np.ndarray, gemmi.Structure]:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: atomic model not found")
    try:
        st = gemmi.read_structure(str(path))
    except (RuntimeError, ValueError) as err:
        raise InputError(f"{path}: not a readable PDB/mmCIF model ({err})") from err
    st.remove_hydrogens()
    st.remove_ligands_and_waters()
    xyz, z = [], []
    for chain in st[0]:
        for res in chain:
            for atom in res:
                xyz.append(atom.pos.tolist())
                z.append(atom.element.atomic_number)
    if not xyz:
        raise InputError(f"{path}: model 1 holds no atoms")
    return np.asarray(xyz), np.asarray(z, dtype=np.float64), st


def density_from_model(path: str | Path, box_size: int, pixel_size_angstrom: float,
                       method: str = "electron", blur_angstrom2: float = 0.0,
                       sigma_angstrom: float = 1.0) -> np.ndarray:
    """Map of an atomic model in a ``box_size``^3 box with the given pixel size.

    Parameters
    ----------
    path : PDB or mmCIF file (model 1 is used; hydrogens, waters and ligands dropped).
    box_size, pixel_size_angstrom : the output grid; atoms outside it raise InputError.
    method : ``"electron"`` (electron scattering factors) or ``"gaussian"``.
    blur_angstrom2 : extra B-factor added to every atom for ``electron`` (Å^2).
    sigma_angstrom : Gaussian width for ``gaussian`` (Å).
    """
    xyz, znum, st = _atoms(path)
    centre = (box_size // 2) * pixel_size_angstrom
    shifted = xyz - xyz.mean(axis=0) + centre
    extent = box_size * pixel_size_angstrom
    if shifted.min() < 0 or shifted.max() >= extent:
        radius = np.linalg.norm(xyz - xyz.mean(axis=0), axis=1).max()
        raise InputError(f"{path}: model radius {radius:.1f} Å does not fit a box of "
                         f"{box_size} px x {pixel_size_angstrom} Å = {extent:.1f} Å")
    if method == "gaussian":
        return _gaussian_map(shifted, znum, box_size, pixel_size_angstrom, sigma_angstrom)
    if method != "electron":
        raise ValueError(f"method {method!r}: expected 'electron' or 'gaussian'")
    return _electron_map(st, xyz.mean(axis=0), centre, box_size, pixel_size_angstrom,
                         blur_angstrom2)


def _gaussian_map(xyz: np.ndarray, weights: np.ndarray, box_size: int, pixel: float,
                  sigma: float) -> np.ndarray:
    edges = np.arange(box_size + 1) * pixel - 0.5 * pixel
    # histogramdd over (z, y, x) so the array comes out [z, y, x]
    grid, _ = np.histogramdd(xyz[:, ::-1], bins=(edges, edges, edges), weights=weights)
    return gaussian_filter(grid, sigma / pixel, mode="constant").astype(np.float32)


def _electron_map(st: gemmi.Structure, centroid: np.ndarray, centre: float, box_size: int,
                  pixel: float, blur: float) -> np.ndarray:
    st = st.clone()
    move = gemmi.Position(*(centre - centroid))
    for chain in st[0]:
        for res in chain:
            for atom in res:
                atom.pos = atom.pos + move
    extent = box_size * pixel
    st.cell = gemmi.UnitCell(extent, extent, extent, 90, 90, 90)
    st.spacegroup_hm = "P 1"
    calc = gemmi.DensityCalculatorE()
    calc.d_min = 2.0 * pixel
    calc.blur = blur
    calc.set_grid_cell_and_spacegroup(st)
    calc.grid.set_size(box_size, box_size, box_size)
    calc.grid.fill(0.0)
    calc.add_model_density_to_grid(st[0])
    return np.ascontiguousarray(np.array(calc.grid, copy=True).transpose(2, 1, 0)).astype(np.float32)

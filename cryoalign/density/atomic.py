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
    st.setup_entities()         # a model cut by hand has no entities; ligands are told from them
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
                       sigma_angstrom: float = 1.0, assembly: np.ndarray | None = None,
                       assembly_radius_angstrom: float = 0.0) -> np.ndarray:
    """Map of an atomic model in a ``box_size``^3 box with the given pixel size.

    Parameters
    ----------
    path : PDB or mmCIF file (model 1 is used; hydrogens, waters and ligands dropped).
    box_size, pixel_size_angstrom : the output grid; atoms outside it raise InputError.
    method : ``"electron"`` (electron scattering factors) or ``"gaussian"``.
    blur_angstrom2 : extra B-factor added to every atom for ``electron`` (Å^2).
    sigma_angstrom : Gaussian width for ``gaussian`` (Å).
    assembly : ``(|G|, 3, 3)`` point-group operators (:mod:`cryoalign.geometry.symmetry`):
        the map of the assembly ``{S x}`` of the model moved to ``assembly_radius_angstrom``
        along +x (its centroid at ``(R, 0, 0)`` from the box centre), a map symmetric under
        the group. ``None``: the model alone, centred.
    """
    xyz, znum, st = _atoms(path)
    centred = xyz - xyz.mean(axis=0)
    if assembly is None:
        copies = centred[None]
    else:
        moved = centred + np.array([assembly_radius_angstrom, 0.0, 0.0])
        copies = np.einsum("gij,nj->gni", np.asarray(assembly, np.float64), moved)
    centre = (box_size // 2) * pixel_size_angstrom
    extent = box_size * pixel_size_angstrom
    if copies.min() + centre < 0 or copies.max() + centre >= extent:
        radius = np.linalg.norm(copies, axis=2).max()
        what = "model" if assembly is None else f"assembly of {len(copies)} copies"
        raise InputError(f"{path}: {what} radius {radius:.1f} Å does not fit a box of "
                         f"{box_size} px x {pixel_size_angstrom} Å = {extent:.1f} Å")
    if method == "gaussian":
        return _gaussian_map((copies + centre).reshape(-1, 3), np.tile(znum, len(copies)), box_size,
                             pixel_size_angstrom, sigma_angstrom)
    if method != "electron":
        raise ValueError(f"method {method!r}: expected 'electron' or 'gaussian'")
    return _electron_map(st, copies + centre, box_size, pixel_size_angstrom, blur_angstrom2)


def _gaussian_map(xyz: np.ndarray, weights: np.ndarray, box_size: int, pixel: float,
                  sigma: float) -> np.ndarray:
    edges = np.arange(box_size + 1) * pixel - 0.5 * pixel
    # histogramdd over (z, y, x) so the array comes out [z, y, x]
    grid, _ = np.histogramdd(xyz[:, ::-1], bins=(edges, edges, edges), weights=weights)
    return gaussian_filter(grid, sigma / pixel, mode="constant").astype(np.float32)


def _electron_map(st: gemmi.Structure, copies: np.ndarray, box_size: int, pixel: float,
                  blur: float) -> np.ndarray:
    """The summed density of the model's atoms placed at each ``copies[g]`` ``(n_atoms, 3)``
    (Å, in the order :func:`_atoms` reads them)."""
    st = st.clone()
    extent = box_size * pixel
    st.cell = gemmi.UnitCell(extent, extent, extent, 90, 90, 90)
    st.spacegroup_hm = "P 1"
    calc = gemmi.DensityCalculatorE()
    calc.d_min = 2.0 * pixel
    calc.blur = blur
    calc.set_grid_cell_and_spacegroup(st)
    calc.grid.set_size(box_size, box_size, box_size)
    calc.grid.fill(0.0)
    atoms = [atom for chain in st[0] for res in chain for atom in res]
    for positions in copies:
        for atom, position in zip(atoms, positions):
            atom.pos = gemmi.Position(*position)
        calc.add_model_density_to_grid(st[0])
    return np.ascontiguousarray(np.array(calc.grid, copy=True).transpose(2, 1, 0)).astype(np.float32)

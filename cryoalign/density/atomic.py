"""Coulomb-potential maps from atomic models (PDB / mmCIF) through gemmi.

``electron``: gemmi's ``DensityCalculatorE`` (Peng's electron scattering factors, with an
isotropic blur); ``gaussian``: each atom a 3D Gaussian of width ``sigma`` weighted by its
atomic number (a cheap, dependency-light model). The model's centroid is put at the
box centre ``D//2``; the map is ``(D, D, D)`` ``[z, y, x]`` float32.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import gemmi
import numpy as np
from scipy.ndimage import gaussian_filter

from cryoalign.errors import InputError


@dataclass(frozen=True)
class ModelAtoms:
    """The atoms of an atomic model's model 1 in file order (hydrogens, waters and ligands
    dropped): positions ``xyz`` ``(n, 3)`` Å ``(x, y, z)``, ``atomic_number`` ``(n,)``,
    ``chain`` ``(n,)`` chain names and ``residue`` ``(n,)`` residue numbers; ``structure``
    the gemmi structure they were read from (the same order)."""

    xyz: np.ndarray
    atomic_number: np.ndarray
    chain: np.ndarray
    residue: np.ndarray
    structure: gemmi.Structure


def read_model_atoms(path: str | Path) -> ModelAtoms:
    """The atoms of ``path`` (PDB or mmCIF) as :func:`density_from_model` uses them."""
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
    xyz, z, chains, residues = [], [], [], []
    for chain in st[0]:
        for res in chain:
            for atom in res:
                xyz.append(atom.pos.tolist())
                z.append(atom.element.atomic_number)
                chains.append(chain.name)
                residues.append(res.seqid.num)
    if not xyz:
        raise InputError(f"{path}: model 1 holds no atoms")
    return ModelAtoms(np.asarray(xyz), np.asarray(z, dtype=np.float64), np.asarray(chains),
                      np.asarray(residues, dtype=np.int64), st)


def density_from_model(path: str | Path, box_size: int, pixel_size_angstrom: float,
                       method: str = "electron", blur_angstrom2: float = 0.0,
                       sigma_angstrom: float = 1.0, assembly: np.ndarray | None = None,
                       assembly_radius_angstrom: float = 0.0, coordinates: np.ndarray | None = None,
                       keep: np.ndarray | None = None) -> np.ndarray:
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
    coordinates : ``(n_atoms, 3)`` Å, positions that replace the model's, in
        :func:`read_model_atoms`' order (a conformation,
        :func:`cryoalign.density.conformations.turn_domain`). The map is still centred on
        the centroid of the model's own positions, so that conformations share one frame.
    keep : ``(n_atoms,)`` bool, the atoms to keep (one domain alone,
        :func:`cryoalign.density.conformations.domain_mask`), centred on their centroid.
    """
    atoms = read_model_atoms(path)
    n = len(atoms.xyz)
    keep = np.ones(n, dtype=bool) if keep is None else np.asarray(keep, dtype=bool)
    positions = atoms.xyz if coordinates is None else np.asarray(coordinates, dtype=np.float64)
    if positions.shape != (n, 3) or keep.shape != (n,):
        raise ValueError(f"coordinates {positions.shape} / keep {keep.shape}: expected "
                         f"({n}, 3) / ({n},), one per atom of {path}")
    if not keep.any():
        raise InputError(f"{path}: no atom kept (an empty selection)")
    centred = positions[keep] - atoms.xyz[keep].mean(axis=0)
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
        weights = np.tile(atoms.atomic_number[keep], len(copies))
        return _gaussian_map((copies + centre).reshape(-1, 3), weights, box_size,
                             pixel_size_angstrom, sigma_angstrom)
    if method != "electron":
        raise ValueError(f"method {method!r}: expected 'electron' or 'gaussian'")
    return _electron_map(atoms.structure, keep, copies + centre, box_size, pixel_size_angstrom,
                         blur_angstrom2)


def _gaussian_map(xyz: np.ndarray, weights: np.ndarray, box_size: int, pixel: float,
                  sigma: float) -> np.ndarray:
    edges = np.arange(box_size + 1) * pixel - 0.5 * pixel
    # histogramdd over (z, y, x) so the array comes out [z, y, x]
    grid, _ = np.histogramdd(xyz[:, ::-1], bins=(edges, edges, edges), weights=weights)
    return gaussian_filter(grid, sigma / pixel, mode="constant").astype(np.float32)


def _electron_map(st: gemmi.Structure, keep: np.ndarray, copies: np.ndarray, box_size: int,
                  pixel: float, blur: float) -> np.ndarray:
    """The summed density of the model's ``keep`` atoms placed at each ``copies[g]``
    ``(n_kept, 3)`` (Å, in the order :func:`read_model_atoms` reads them); the others
    weigh nothing (occupancy 0)."""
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
    every = [atom for chain in st[0] for res in chain for atom in res]
    for atom, kept in zip(every, keep):
        if not kept:
            atom.occ = 0.0
    atoms = [atom for atom, kept in zip(every, keep) if kept]
    for positions in copies:
        for atom, position in zip(atoms, positions):
            atom.pos = gemmi.Position(*position)
        calc.add_model_density_to_grid(st[0])
    return np.ascontiguousarray(np.array(calc.grid, copy=True).transpose(2, 1, 0)).astype(np.float32)

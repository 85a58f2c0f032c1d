"""Conformations of an atomic model: one domain turned about a hinge axis.

A domain is a residue range of one chain (:class:`DomainSelection`, written
``CHAIN:FIRST-LAST`` on the command line). :func:`turn_domain` rotates its atoms by an
angle about an axis through a pivot (default: the domain's own centroid, so the model's
centroid, and hence its map's frame, stays where it was) and returns new coordinates; the
maps of the conformations come from :func:`conformation_map`, the atomic-model density of
:mod:`cryoalign.density.atomic` with those coordinates, all in the frame of the model as
read. The default hinge axis (:func:`hinge_axis`) is perpendicular both to the line from
the rest of the model's centroid to the domain's and to the domain's longest principal
axis: the domain swings its long axis towards or away from the rest.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from cryoalign.density.atomic import ModelAtoms, density_from_model, read_model_atoms
from cryoalign.errors import InputError


@dataclass(frozen=True)
class DomainSelection:
    """Residues ``first`` .. ``last`` (inclusive, the file's numbering) of chain ``chain``."""

    chain: str
    first: int
    last: int

    @classmethod
    def parse(cls, text: str) -> "DomainSelection":
        """``"A:1202-1450"`` -> chain A, residues 1202 to 1450."""
        match = re.fullmatch(r"\s*([^:\s]+):(-?\d+)-(-?\d+)\s*", text)
        if match is None or int(match.group(2)) > int(match.group(3)):
            raise InputError(f"domain {text!r}: expected CHAIN:FIRST-LAST (e.g. A:1202-1450, "
                             "FIRST <= LAST)")
        return cls(match.group(1), int(match.group(2)), int(match.group(3)))

    def __str__(self) -> str:
        return f"{self.chain}:{self.first}-{self.last}"


def domain_mask(atoms: ModelAtoms, domain: DomainSelection, source: str = "model") -> np.ndarray:
    """``(n_atoms,)`` bool: the atoms of ``domain``. Raises InputError naming ``source``
    when the domain holds no atom, or all of them (nothing left to turn it against)."""
    mask = ((atoms.chain == domain.chain) & (atoms.residue >= domain.first)
            & (atoms.residue <= domain.last))
    if not mask.any():
        chains = ", ".join(f"{c} {atoms.residue[atoms.chain == c].min()}-"
                           f"{atoms.residue[atoms.chain == c].max()}" for c in np.unique(atoms.chain))
        raise InputError(f"{source}: domain {domain} holds no atom (chains and residues: {chains})")
    return mask


def hinge_axis(xyz: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The default turn axis ``(3,)`` (unit, ``(x, y, z)``) of the domain ``mask`` in a
    model ``xyz`` ``(n, 3)``: perpendicular to the line between the centroids of the rest
    and of the domain and to the domain's longest principal axis (the module docstring).
    A domain that is the whole model, or whose long axis lies on that line, turns about
    its second principal axis instead."""
    domain = xyz[mask]
    centred = domain - domain.mean(axis=0)
    _, vectors = np.linalg.eigh(centred.T @ centred)          # ascending variance
    longest = vectors[:, -1]
    if mask.all():
        return vectors[:, 1]
    link = domain.mean(axis=0) - xyz[~mask].mean(axis=0)
    axis = np.cross(link, longest)
    norm = np.linalg.norm(axis)
    if norm < 1e-6 * max(float(np.linalg.norm(link)), 1.0):
        return vectors[:, 1]
    return axis / norm


def turn_domain(xyz: np.ndarray, mask: np.ndarray, angle_deg: float,
                axis: np.ndarray | None = None, pivot: np.ndarray | None = None) -> np.ndarray:
    """Coordinates ``(n, 3)`` Å with the atoms ``mask`` ``(n,)`` rotated by ``angle_deg``
    (right-handed) about ``axis`` ``(3,)`` (default :func:`hinge_axis`) through ``pivot``
    ``(3,)`` Å (default the domain's centroid); the other atoms unchanged. Pure."""
    xyz = np.asarray(xyz, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    direction = hinge_axis(xyz, mask) if axis is None else np.asarray(axis, dtype=np.float64)
    norm = np.linalg.norm(direction)
    if not norm > 0:
        raise InputError(f"turn axis {tuple(direction)}: expected a non-zero vector")
    centre = xyz[mask].mean(axis=0) if pivot is None else np.asarray(pivot, dtype=np.float64)
    rotation = Rotation.from_rotvec(np.deg2rad(angle_deg) * direction / norm).as_matrix()
    out = xyz.copy()
    out[mask] = (xyz[mask] - centre) @ rotation.T + centre
    return out


def conformation_map(path: str | Path, box_size: int, pixel_size_angstrom: float,
                     domain: DomainSelection | None = None, angle_deg: float = 0.0,
                     axis: np.ndarray | None = None, alone: bool = False,
                     **density_options) -> np.ndarray:
    """The map ``(D, D, D)`` of the model ``path`` with ``domain`` turned by ``angle_deg``
    (:func:`turn_domain`, in the frame of the model as read), or with ``alone`` the map of
    the domain by itself, centred (a smaller protein). ``density_options`` go to
    :func:`~cryoalign.density.atomic.density_from_model` (``method``, ``blur_angstrom2``...)."""
    if domain is None:
        if alone or angle_deg != 0.0:
            raise InputError(f"{path}: a turn or a domain alone needs a domain (CHAIN:FIRST-LAST)")
        return density_from_model(path, box_size, pixel_size_angstrom, **density_options)
    atoms = read_model_atoms(path)
    mask = domain_mask(atoms, domain, str(path))
    if alone:
        if angle_deg != 0.0:
            raise InputError(f"{path}: domain {domain} alone is not turned (got {angle_deg}°)")
        return density_from_model(path, box_size, pixel_size_angstrom, keep=mask, **density_options)
    if mask.all():
        raise InputError(f"{path}: domain {domain} is the whole model; nothing to turn it against")
    moved = turn_domain(atoms.xyz, mask, angle_deg, axis)
    return density_from_model(path, box_size, pixel_size_angstrom, coordinates=moved,
                              **density_options)

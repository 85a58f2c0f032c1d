"""Point groups C\\ *n*, D\\ *n*, T, O and I (I1–I4) in RELION's axis conventions.

A group is the set of proper rotations ``S`` (shape ``(|G|, 3, 3)``, float64, the identity
first) under which a symmetric map is invariant: ``V(S r) = V(r)``. With this package's
pose convention (``P(r) = V(A.T r)``, :mod:`cryoalign.geometry.rotations`) the poses ``A``
and ``A @ S`` of a symmetric map give the same image for every ``S`` in the group, so a
particle's pose is defined only up to its orbit ``{A @ S}``.

Axis conventions (those of ``relion_refine --sym X --print_symmetry_ops``, RELION 3.1):

* **C**\\ *n*: the *n*-fold axis along z.
* **D**\\ *n*: C\\ *n* plus a two-fold along x.
* **T**: a three-fold along z, a two-fold along ``(0, √(2/3), √(1/3))``.
* **O**: four-folds along x, y, z (a three-fold along ``(1, 1, 1)/√3``).
* **I1**: two-folds along x, y, z, a five-fold along ``(φ, 0, −1)``; **I2** (RELION's
  ``I``): two-folds along x, y, z, a five-fold along ``(1, 0, φ)``; **I3**: a five-fold
  along z and a two-fold along ``(−1, 0, φ)``; **I4**: a five-fold along z and a two-fold
  along ``(1, 0, φ)`` (``φ`` the golden ratio, axes normalised).

Each group is generated from those axes and closed under multiplication, so every operator
is exact to rounding.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from cryoalign.errors import InputError
from cryoalign.geometry.rotations import (
    HANDEDNESS_FLIP,
    align_rotation_sets,
    euler_to_matrix,
    matrix_to_euler,
    random_rotations,
    rotvec_to_matrix,
)
from cryoalign.types import ParticleSet

_PHI = (1.0 + np.sqrt(5.0)) / 2.0
_X, _Y, _Z = np.eye(3)

#: Generators (fold, axis) of the polyhedral groups, as above.
_POLYHEDRAL_GENERATORS: dict[str, tuple[tuple[int, tuple[float, float, float]], ...]] = {
    "T": ((3, (0.0, 0.0, 1.0)), (2, (0.0, np.sqrt(2.0 / 3.0), np.sqrt(1.0 / 3.0)))),
    "O": ((4, (0.0, 0.0, 1.0)), (3, (1.0, 1.0, 1.0))),
    "I1": ((2, (1.0, 0.0, 0.0)), (2, (0.0, 0.0, 1.0)), (5, (_PHI, 0.0, -1.0))),
    "I2": ((2, (1.0, 0.0, 0.0)), (2, (0.0, 0.0, 1.0)), (5, (1.0, 0.0, _PHI))),
    "I3": ((5, (0.0, 0.0, 1.0)), (2, (-1.0, 0.0, _PHI))),
    "I4": ((5, (0.0, 0.0, 1.0)), (2, (1.0, 0.0, _PHI))),
}
_NAME = re.compile(r"^(?:(?P<family>[CD])(?P<n>[1-9][0-9]*)|(?P<poly>T|O|I[1-4]?))$")
#: The largest n accepted for C n and D n (RELION's ``--sym`` accepts any, but n > 100
#: is no specimen's).
MAX_CYCLIC_ORDER = 100


@dataclass(frozen=True)
class PointGroup:
    """A point group: its RELION name (``"C4"``, ``"D7"``, ``"I2"``...) and operators
    ``(|G|, 3, 3)`` float64, the identity first."""

    name: str
    operators: np.ndarray

    @property
    def order(self) -> int:
        """``|G|``, the number of operators."""
        return int(self.operators.shape[0])

    @property
    def is_trivial(self) -> bool:
        """Whether the group is C1 (no symmetry)."""
        return self.order == 1


def _turn(axis, angle_rad: float) -> np.ndarray:
    """The rotation by ``angle_rad`` about ``axis`` (any length), ``(3, 3)``."""
    u = np.asarray(axis, np.float64)
    return rotvec_to_matrix(angle_rad * u / np.linalg.norm(u))


def _closure(generators: list[np.ndarray], expected_order: int) -> np.ndarray:
    """Every product of ``generators``, identity first (rounding-stable: a product is new
    when it differs from each known element by more than 1e-6)."""
    elements = [np.eye(3)]
    frontier = [np.eye(3)]
    while frontier:
        new = []
        for element in frontier:
            for generator in generators:
                product = generator @ element
                if all(np.abs(product - known).max() > 1e-6 for known in elements):
                    elements.append(product)
                    new.append(product)
        frontier = new
        if len(elements) > expected_order:
            raise AssertionError(f"generators make more than {expected_order} elements")
    if len(elements) != expected_order:
        raise AssertionError(f"generators make {len(elements)} elements, not {expected_order}")
    return np.array(elements)


@lru_cache(maxsize=None)
def _operators(name: str) -> np.ndarray:
    match = _NAME.match(name)
    assert match is not None
    if match["family"]:
        n = int(match["n"])
        generators = [_turn(_Z, 2.0 * np.pi / n)]
        if match["family"] == "D":
            generators.append(_turn(_X, np.pi))
        return _closure(generators, n * (2 if match["family"] == "D" else 1))
    poly = "I2" if match["poly"] == "I" else match["poly"]
    generators = [_turn(axis, 2.0 * np.pi / fold) for fold, axis in _POLYHEDRAL_GENERATORS[poly]]
    return _closure(generators, {"T": 12, "O": 24}.get(poly, 60))


def point_group(name: str) -> PointGroup:
    """The point group called ``name`` (RELION's ``--sym``: ``C1``, ``C4``, ``D7``, ``T``,
    ``O``, ``I``, ``I1``–``I4``; case-insensitive; ``I`` is ``I2``, as in RELION). Raises
    :class:`~cryoalign.errors.InputError` naming what is accepted otherwise."""
    canonical = str(name).strip().upper()
    match = _NAME.match(canonical)
    if match is None or (match["n"] is not None and int(match["n"]) > MAX_CYCLIC_ORDER) or canonical == "D1":
        raise InputError(
            f"symmetry {name!r}: expected a point group Cn (n = 1..{MAX_CYCLIC_ORDER}), Dn "
            f"(n = 2..{MAX_CYCLIC_ORDER}), T, O, I or I1-I4 (RELION's names)")
    canonical = "I2" if canonical == "I" else canonical
    operators = _operators(canonical)
    operators.setflags(write=False)
    return PointGroup(canonical, operators)


def orbit(rotations: np.ndarray, group: PointGroup) -> np.ndarray:
    """Every symmetry mate ``A @ S`` of each pose: ``(..., |G|, 3, 3)`` from ``(..., 3, 3)``."""
    rotations = np.asarray(rotations, np.float64)
    return np.einsum("...ij,gjk->...gik", rotations, group.operators)


def nearest_mates(rotations: np.ndarray, targets: np.ndarray, group: PointGroup) -> np.ndarray:
    """For each pose ``A_i`` ``(N, 3, 3)`` the mate ``A_i @ S`` nearest (geodesically) to
    ``targets[i]`` ``(N, 3, 3)``; ``(N, 3, 3)``."""
    mates = orbit(rotations, group)                                        # (N, |G|, 3, 3)
    closeness = np.einsum("ngij,nij->ng", mates, np.asarray(targets, np.float64))   # tr(M^T T)
    return mates[np.arange(len(mates)), np.argmax(closeness, axis=1)]


def align_symmetric_rotation_sets(estimated: np.ndarray, truth: np.ndarray, group: PointGroup,
                                  free_rotation: bool, allow_flip: bool = False, starts: int = 24,
                                  seed: int = 0) -> tuple[np.ndarray, bool, np.ndarray]:
    """:func:`~cryoalign.geometry.rotations.align_rotation_sets` for poses of a symmetric
    map: each estimate counts as its nearest symmetry mate ``E_i @ S_i``.

    ``free_rotation``: any global rotation ``G`` (a map refined without the symmetry sits
    in a frame of its own), found by alternating the mate choice and the fit of ``G`` from
    the identity and ``starts`` seeded random rotations (the lowest residual wins).
    Otherwise ``G`` is restricted to the rotations that commute with the group (the map
    was refined with it, so its axes are the truth's): rotations about z for C n, the
    identity for the others (their commuting rotations are group elements, absorbed by
    the mates). Returns ``(G, flipped, aligned)`` with ``aligned_i = E'_i @ S_i @ G``.
    """
    E = np.asarray(estimated, np.float64)
    T = np.asarray(truth, np.float64)
    candidates = [(False, E)] + ([(True, HANDEDNESS_FLIP @ E @ HANDEDNESS_FLIP)] if allow_flip else [])
    cyclic = group.name.startswith("C")
    best: tuple[float, np.ndarray, bool, np.ndarray] | None = None
    for flipped, Ec in candidates:
        initial = [np.eye(3)]
        if free_rotation:
            initial += list(random_rotations(starts, np.random.default_rng(seed)))
        for G in initial:
            for _ in range(20):
                mates = nearest_mates(Ec, T @ G.T, group)                     # E_i S_i
                if free_rotation:
                    new, _, _ = align_rotation_sets(mates, T)
                elif cyclic:            # argmax over alpha of tr(Rz(alpha)^T M), M = sum (E S)^T T
                    M = np.einsum("nji,njk->ik", mates, T)
                    alpha = np.arctan2(M[1, 0] - M[0, 1], M[0, 0] + M[1, 1])
                    new = _turn(_Z, alpha)
                else:
                    new = np.eye(3)
                if np.abs(new - G).max() < 1e-10:
                    break
                G = new
            aligned = nearest_mates(Ec, T @ G.T, group) @ G
            score = float(np.einsum("nij,nij->", aligned, T))
            if best is None or score > best[0]:
                best = (score, G, flipped, aligned)
    assert best is not None
    _, G, flipped, aligned = best
    return G, flipped, aligned


def asymmetric_unit(rotations: np.ndarray, group: PointGroup) -> np.ndarray:
    """The poses of a grid ``(M, 3, 3)`` in the group's asymmetric unit of SO(3): those at
    least as near the identity as each of their mates ``A @ S`` (``tr(A) >= tr(A S)``, the
    Dirichlet cell of the identity), about ``M / |G|`` of them. Every orbit has a member
    there, so an exhaustive search over them misses no pose (on HEALPix order 2, the
    farthest orbit is 11.5° from the nearest kept pose for C4 and D2, as on the whole grid,
    and 13-14° for D7, O and I). The local searches that follow are not confined to it: a
    symmetric map scores every mate the same."""
    rotations = np.asarray(rotations, np.float64)
    if group.is_trivial:
        return rotations
    traces = np.einsum("mij,gji->mg", rotations, group.operators)          # tr(A S)
    return rotations[traces[:, 0] >= traces.max(axis=1) - 1e-9]


def expand_particles(particles: ParticleSet, group: PointGroup) -> ParticleSet:
    """Symmetry expansion (``relion_particle_symmetry_expand``): each particle repeated
    ``|G|`` times in a row, with the poses ``A @ S`` for each operator in turn (the identity
    first); every other column copied."""
    repeated = particles.take(np.repeat(np.arange(len(particles)), group.order))
    mates = orbit(euler_to_matrix(particles.euler_deg), group).reshape(-1, 3, 3)
    return repeated.replace(euler_deg=matrix_to_euler(mates))

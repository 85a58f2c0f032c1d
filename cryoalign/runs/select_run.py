"""Select particles from a STAR file by class, class probability or junk flag, and remove
duplicate picks (``cryoalign select``).

Criteria combine (a particle is kept when it passes all of them):

- ``classes``: its ``rlnClassNumber`` is one of them;
- ``min_probability``: its class posterior is at least this, read from
  ``rlnCryoalignClassPosterior`` (the best class's posterior summed over poses), else from
  RELION's ``rlnMaxValueProbDistribution`` (the largest posterior of one class x
  orientation x origin cell, which falls as the sampling gets finer);
- ``not_junk``: its ``rlnCryoalignJunk`` is 0.

Duplicates are removed last, among the particles kept: picks on one micrograph
(``rlnMicrographName``, else ``rlnTomoName``) closer than ``remove_duplicates_angstrom`` share
their noise, so one is kept. A particle's position is RELION's
(``removeDuplicatedParticles``, ``relion_star_handler --remove_duplicates``):
``rlnCoordinateX/Y(/Z)`` (micrograph pixels) times the micrograph pixel size, minus
``rlnOriginX/Y(/Z)Angst``; the pixel size is RELION's ``--image_angpix``
(``coordinate_angpix``), else each particle's image pixel size (RELION takes the first
optics group's). Which one is kept differs from RELION: here the one with the highest
``rlnMaxValueProbDistribution`` (the first in the file without that column) and then, in
that order, every particle with no kept particle within the distance (a greedy
non-maximum suppression); RELION drops every particle that has a later one within the
distance, which keeps the last of a group of mutual duplicates and, in a chain of picks
each closer than the distance to the next, only the chain's last.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from cryoalign.errors import InputError
from cryoalign.io.relion import read_particles, write_particles
from cryoalign.types import ParticleSet

CLASS_COLUMN = "rlnClassNumber"
POSTERIOR_COLUMNS = ("rlnCryoalignClassPosterior", "rlnMaxValueProbDistribution")
JUNK_COLUMN = "rlnCryoalignJunk"
MICROGRAPH_COLUMNS = ("rlnMicrographName", "rlnTomoName")
COORDINATE_COLUMNS = ("rlnCoordinateX", "rlnCoordinateY", "rlnCoordinateZ")
#: Among duplicates, the one with the highest value of this column is kept.
PREFERENCE_COLUMN = "rlnMaxValueProbDistribution"


@dataclass(frozen=True)
class SelectionRule:
    """What :func:`select_particles` keeps (the module docstring); ``None`` / ``False``: that
    criterion is not applied."""

    classes: tuple[int, ...] | None = None
    min_probability: float | None = None
    not_junk: bool = False
    remove_duplicates_angstrom: float | None = None
    coordinate_angpix: float | None = None

    def __post_init__(self) -> None:
        if (self.classes is None and self.min_probability is None and not self.not_junk
                and self.remove_duplicates_angstrom is None):
            raise InputError("select: expected a criterion (classes, a minimum probability, "
                             "not junk, or duplicate removal)")
        if self.min_probability is not None and not 0 <= self.min_probability <= 1:
            raise InputError(f"minimum probability {self.min_probability}: expected 0..1")
        if self.remove_duplicates_angstrom is not None and not self.remove_duplicates_angstrom > 0:
            raise InputError(f"duplicate distance {self.remove_duplicates_angstrom} Å: expected > 0")
        if self.coordinate_angpix is not None and not self.coordinate_angpix > 0:
            raise InputError(f"coordinate pixel size {self.coordinate_angpix} Å: expected > 0")


@dataclass(frozen=True)
class Selection:
    """``keep`` ``(N,)`` bool; ``failed``: per criterion, how many particles fail it (a
    particle may fail several; duplicates are counted among those that passed the rest);
    ``probability_column``: the column the minimum probability was read from (or ``None``)."""

    keep: np.ndarray
    failed: dict[str, int] = field(default_factory=dict)
    probability_column: str | None = None


def _column(particles: ParticleSet, name: str, source: str, why: str) -> np.ndarray:
    if name not in particles.extra:
        raise InputError(f"{source}: column {name}: not found; expected it for {why}")
    return np.asarray(particles.extra[name])


def _numbers(particles: ParticleSet, name: str, source: str, why: str) -> np.ndarray:
    values = _column(particles, name, source, why)
    try:
        return values.astype(np.float64)
    except ValueError as err:
        raise InputError(f"{source}: column {name}: expected numbers ({err})") from err


def duplicate_keep(groups: np.ndarray, positions: np.ndarray, distance: float,
                   preference: np.ndarray | None = None) -> np.ndarray:
    """``(N,)`` bool: the picks kept when those of one group (micrograph) ``groups`` ``(N,)``
    whose ``positions`` ``(N, 2 or 3)`` lie within ``distance`` (same units, inclusive) are
    duplicates: in order of ``preference`` ``(N,)`` (highest first, ties in row order;
    ``None``: row order) a pick is kept unless a kept pick lies within the distance."""
    n = len(groups)
    order = np.arange(n) if preference is None else np.argsort(-np.asarray(preference), kind="stable")
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    keep = np.ones(n, dtype=bool)
    _, group_index = np.unique(np.asarray(groups), return_inverse=True)
    members = np.argsort(group_index.ravel(), kind="stable")
    bounds = np.flatnonzero(np.diff(group_index.ravel()[members])) + 1
    for rows in np.split(members, bounds):
        if len(rows) < 2:
            continue
        pairs = cKDTree(positions[rows]).query_pairs(distance, output_type="ndarray")
        if not len(pairs):
            continue
        neighbours: dict[int, list[int]] = {}
        for a, b in rows[pairs]:
            neighbours.setdefault(int(a), []).append(int(b))
            neighbours.setdefault(int(b), []).append(int(a))
        for i in sorted(neighbours, key=lambda i: rank[i]):
            if keep[i]:
                for j in neighbours[i]:
                    if rank[j] > rank[i]:
                        keep[j] = False
    return keep


def pick_positions_angstrom(particles: ParticleSet, source: str,
                            coordinate_angpix: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The micrograph of each particle ``(N,)`` and its position ``(N, 2 or 3)`` in Å
    (the module docstring)."""
    mic = next((c for c in MICROGRAPH_COLUMNS if c in particles.extra), None)
    if mic is None:
        raise InputError(f"{source}: column rlnMicrographName (or rlnTomoName): not found; "
                         "expected it to remove duplicate picks per micrograph")
    dims = 3 if COORDINATE_COLUMNS[2] in particles.extra else 2
    why = "removing duplicates (pick positions)"
    coords = np.stack([_numbers(particles, c, source, why) for c in COORDINATE_COLUMNS[:dims]], axis=1)
    origins = np.asarray(particles.origins_angstrom, dtype=np.float64)
    if origins.shape[1] < dims:
        raise InputError(f"{source}: column rlnOriginZAngst: not found; expected it beside "
                         "rlnCoordinateZ for removing 3D duplicates")
    pixel = coordinate_angpix if coordinate_angpix is not None else _image_pixel_sizes(particles)
    positions = coords * np.reshape(pixel, (-1, 1)) - origins[:, :dims]
    return np.asarray(particles.extra[mic]).astype(str), positions


def _image_pixel_sizes(particles: ParticleSet) -> np.ndarray | float:
    """Each particle's image pixel size (its optics group's ``rlnImagePixelSize``)."""
    optics = particles.optics or {}
    sizes = optics.get("rlnImagePixelSize")
    if sizes is None or particles.optics_group is None or "rlnOpticsGroup" not in optics:
        return particles.pixel_size_angstrom
    by_group = dict(zip(np.asarray(optics["rlnOpticsGroup"]).astype(int).tolist(),
                        np.asarray(sizes, dtype=np.float64).tolist()))
    return np.array([by_group[int(g)] for g in np.asarray(particles.optics_group)])


def select_particles(particles: ParticleSet, rule: SelectionRule, source: str = "particles") -> Selection:
    """Which particles ``rule`` keeps (the module docstring); ``source`` names the file in
    errors about missing columns."""
    n = len(particles)
    keep = np.ones(n, dtype=bool)
    failed: dict[str, int] = {}
    probability_column = None
    if rule.classes is not None:
        classes = _numbers(particles, CLASS_COLUMN, source, "selecting classes")
        ok = np.isin(classes, rule.classes)
        failed[f"not in class {','.join(map(str, rule.classes))}"] = int(np.sum(~ok))
        keep &= ok
    if rule.min_probability is not None:
        probability_column = next((c for c in POSTERIOR_COLUMNS if c in particles.extra), None)
        if probability_column is None:
            raise InputError(f"{source}: columns {' / '.join(POSTERIOR_COLUMNS)}: not found; "
                             "expected one for a minimum probability")
        ok = _numbers(particles, probability_column, source, "a minimum probability") >= rule.min_probability
        failed[f"{probability_column} < {rule.min_probability:g}"] = int(np.sum(~ok))
        keep &= ok
    if rule.not_junk:
        ok = _numbers(particles, JUNK_COLUMN, source, "leaving junk out") == 0
        failed["junk"] = int(np.sum(~ok))
        keep &= ok
    if rule.remove_duplicates_angstrom is not None:
        rows = np.flatnonzero(keep)
        groups, positions = pick_positions_angstrom(particles, source, rule.coordinate_angpix)
        preference = (_numbers(particles, PREFERENCE_COLUMN, source, "ranking duplicates")[rows]
                      if PREFERENCE_COLUMN in particles.extra else None)
        unique = duplicate_keep(groups[rows], positions[rows], rule.remove_duplicates_angstrom, preference)
        failed[f"duplicate within {rule.remove_duplicates_angstrom:g} Å"] = int(np.sum(~unique))
        keep[rows[~unique]] = False
    return Selection(keep, failed, probability_column)


def run_select(star_in: str | os.PathLike, star_out: str | os.PathLike, rule: SelectionRule) -> Selection:
    """Read ``star_in``, keep what ``rule`` keeps, write ``star_out`` (RELION 3.1, the optics
    table as read, every other column unchanged). Refuses to overwrite ``star_in``."""
    star_in, star_out = Path(star_in), Path(star_out)
    if star_out.resolve() == star_in.resolve():
        raise InputError(f"{star_out}: the output would replace the input; expected another file")
    particles = read_particles(star_in)
    selection = select_particles(particles, rule, str(star_in))
    star_out.parent.mkdir(parents=True, exist_ok=True)
    write_particles(star_out, particles.take(selection.keep))
    return selection

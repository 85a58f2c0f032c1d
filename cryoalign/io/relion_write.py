"""Writing a :class:`~cryoalign.types.ParticleSet` as a RELION 3.1 particle STAR file
(``data_optics`` + ``data_particles``), and the rule for the columns that a refinement's
new poses leave stale (:data:`STALE_DROPPED`, :data:`ORIGIN_PRIORS`)."""

from __future__ import annotations

import os
from collections.abc import Collection

import numpy as np
import pandas as pd

from ..types import ParticleSet
from .errors import InputError
from .relion_paths import written_names
from .relion_table import ANGLES, AXES, CTF_COLUMNS, CTF_FLAGS, OPTICS_FIELDS
from .star import write_star

PathLike = str | os.PathLike

#: Each particle's pose uncertainty (``cryoalign refine``'s final iteration): the per-axis
#: sigma of its rotation error (degrees; of its whole posterior, other modes included) and
#: of its origin error (Å).
ANGULAR_SIGMA = "rlnCryoalignAngularSigmaDeg"
ORIGIN_SIGMA = "rlnCryoalignOriginSigmaAngst"
#: ... the probability that its orientation lies in another mode of its posterior
#: (more than 1.5 global steps away: a pseudo-symmetric mate, say) ...
OTHER_MODE = "rlnCryoalignOtherModeProbability"
#: ... and the per-axis sigma (degrees) of the mode its pose is in, alone.
MODE_SIGMA = "rlnCryoalignModeAngularSigmaDeg"
#: Per-particle results of an earlier run's posterior that no longer describe new poses:
#: dropped beside refined poses unless the refinement sets them itself.
STALE_DROPPED = ("rlnMaxValueProbDistribution", "rlnNrOfSignificantSamples",
                 "rlnLogLikeliContribution", "rlnNormCorrection", ANGULAR_SIGMA, ORIGIN_SIGMA,
                 OTHER_MODE, MODE_SIGMA)
#: The origins an earlier job centred its translations on: dropped beside refined origins
#: (RELION sets them from the current origins when it needs them, ``exp_model.cpp``).
ORIGIN_PRIORS = ("rlnOriginXPriorAngst", "rlnOriginYPriorAngst", "rlnOriginZPriorAngst",
                 "rlnOriginXPrior", "rlnOriginYPrior", "rlnOriginZPrior")
#: Set to 1 beside refined poses: a single-class refinement puts every particle in class 1.
CLASS_COLUMN = "rlnClassNumber"


def check_shapes(path: str, p: ParticleSet) -> None:
    n, dim = len(p), p.dimensionality
    if dim not in (2, 3):
        raise InputError.at(path, "dimensionality", "2 or 3", got=dim)
    checks = {"euler_deg": (np.shape(p.euler_deg), (n, 3)),
              "origins_angstrom": (np.shape(p.origins_angstrom), (n, dim)),
              "ctf": ((len(p.ctf),), (n,))}
    for key in ("random_subset", "optics_group", "ctf_phase_flipped", "ctf_premultiplied"):
        if getattr(p, key) is not None:
            checks[key] = (np.shape(getattr(p, key)), (n,))
    if p.ctf_image_names is not None:
        checks["ctf_image_names"] = ((len(p.ctf_image_names),), (n,))
    for key, value in p.extra.items():
        checks[f"extra[{key!r}]"] = (np.shape(value)[:1], (n,))
    for key, (got, want) in checks.items():
        if tuple(got) != want:
            raise InputError.at(path, key, f"shape {want}", got=tuple(got))


def refined_extra(extra: dict, n: int, refined_columns: Collection[str]) -> dict:
    """The ``extra`` columns written beside refined poses (the rule of :func:`write_particles`)."""
    fresh = set(refined_columns)
    out = {k: v for k, v in extra.items()
           if k in fresh or (k not in STALE_DROPPED and k not in ORIGIN_PRIORS)}
    if CLASS_COLUMN not in fresh:
        out[CLASS_COLUMN] = np.ones(n, dtype=np.int64)
    return out


def _flag_values(p: ParticleSet) -> dict[str, np.ndarray]:
    """``{RELION flag column: (N,) 0/1}`` of the flags the set states."""
    return {col: np.asarray(getattr(p, name), dtype=bool).astype(np.int64)
            for col, name in CTF_FLAGS.items() if getattr(p, name) is not None}


def _group_value(path: str, col: str, group: int, values: np.ndarray):
    """The one value the particles of optics group ``group`` share in ``col``."""
    uniq = np.unique(values)
    if len(uniq) > 1:
        raise InputError.at(path, f"optics group {group}", f"one {col} per optics group",
                            got=", ".join(f"{u:g}" for u in uniq[:5]))
    return uniq[0].item()


def _optics_as_read(path: str, p: ParticleSet, flags: dict[str, np.ndarray]
                    ) -> tuple[pd.DataFrame, np.ndarray]:
    """The optics table read with the particles, every column and row kept; the values
    the particle set holds itself (voltage, Cs, Q0, pixel size, box, dimensionality, the
    flags it states) set from it, group by group."""
    assert p.optics is not None and p.optics_group is not None
    table = pd.DataFrame({k: np.asarray(v) for k, v in p.optics.items()})
    if "rlnOpticsGroup" not in table:
        raise InputError.at(path, "optics table", "a column rlnOpticsGroup")
    numbers = table["rlnOpticsGroup"].astype(np.int64).to_numpy()
    group = np.asarray(p.optics_group, dtype=np.int64)
    unknown = sorted(set(group.tolist()) - set(numbers.tolist()))
    if unknown:
        raise InputError.at(path, "optics_group", f"a group of the optics table {sorted(numbers)}",
                            got=unknown[0])
    if "rlnOpticsGroupName" not in table:
        table.insert(0, "rlnOpticsGroupName", [f"opticsGroup{g}" for g in numbers])
    if "rlnMicrographOriginalPixelSize" not in table:      # unknown: as RELION's 3.0 import does
        table["rlnMicrographOriginalPixelSize"] = float(p.pixel_size_angstrom)
    per_particle = {col: np.asarray(getattr(p.ctf, key), dtype=np.float64)
                    for col, key in OPTICS_FIELDS.items()}
    per_particle.update(flags)
    columns: dict[str, list] = {col: list(table[col]) if col in table else [None] * len(table)
                                for col in per_particle}
    for row, g in enumerate(numbers):
        members = group == g
        for col, values in per_particle.items():
            if members.any():
                columns[col][row] = _group_value(path, col, int(g), values[members])
            elif columns[col][row] is None:        # an unused group: a neutral value
                columns[col][row] = 0 if col in CTF_FLAGS else float(values[0])
    for col, values in columns.items():
        table[col] = values
    table["rlnImagePixelSize"] = float(p.pixel_size_angstrom)
    table["rlnImageSize"] = int(p.box_size)
    table["rlnImageDimensionality"] = int(p.dimensionality)
    return table, group


def _optics_rebuilt(p: ParticleSet, optics_group_name: str, flags: dict[str, np.ndarray]
                    ) -> tuple[pd.DataFrame, np.ndarray]:
    """Optics groups for a set read without a table (RELION 3.0, simulated): one per unique
    (voltage, Cs, Q0, flags), numbered in order of first appearance."""
    keys = np.stack([p.ctf.voltage_kv, p.ctf.cs_mm, p.ctf.amplitude_contrast,
                     *flags.values()], axis=1)
    first: dict[tuple, int] = {}
    group = np.array([first.setdefault(tuple(t), len(first) + 1) for t in keys.tolist()],
                     dtype=np.int64)
    base = optics_group_name.rstrip("0123456789") or optics_group_name
    columns: dict[str, object] = {
        "rlnOpticsGroupName": [optics_group_name if k == 1 else f"{base}{k}" for k in first.values()],
        "rlnOpticsGroup": list(first.values()),
        # the micrographs' pixel size is not known: the images', as RELION's 3.0 import does
        "rlnMicrographOriginalPixelSize": float(p.pixel_size_angstrom),
        "rlnVoltage": [t[0] for t in first], "rlnSphericalAberration": [t[1] for t in first],
        "rlnAmplitudeContrast": [t[2] for t in first],
        "rlnImagePixelSize": float(p.pixel_size_angstrom),
        "rlnImageSize": int(p.box_size), "rlnImageDimensionality": int(p.dimensionality)}
    for k, col in enumerate(flags):
        columns[col] = [int(t[3 + k]) for t in first]
    return pd.DataFrame(columns), group


def write_particles(star_path: PathLike, particles: ParticleSet,
                    optics_group_name: str = "opticsGroup1", project: PathLike | None = None,
                    refined_columns: Collection[str] | None = None) -> None:
    """Atomically write ``particles`` as a RELION 3.1 STAR file (optics + particles).

    **Optics.** A set read from a RELION 3.1 file (``particles.optics``) gets its optics
    table back as read, row by row with every column (names, beam tilt, MTF files,
    ``rlnMicrographOriginalPixelSize``...), and each particle keeps its ``rlnOpticsGroup``;
    only what the set holds itself is set from it, per group: voltage, Cs, Q0, the image
    pixel size, box and dimensionality, and the flags ``rlnCtfDataArePhaseFlipped`` /
    ``rlnCtfDataAreCtfPremultiplied`` when the set states them (an InputError if a group's
    particles disagree). A set without a table (RELION 3.0, simulated) gets one optics
    group per unique (voltage, Cs, Q0, flags), numbered in order of first appearance;
    group 1 is named ``optics_group_name``, group k ``<name minus trailing digits>k``, and
    ``rlnMicrographOriginalPixelSize`` is the image pixel size (nothing else is known).

    **Names.** Image and ``rlnCtfImage`` names are rewritten as RELION's jobs write them:
    relative to ``project`` (default: the working directory, the folder RELION runs in)
    when the file and this STAR file are inside it, absolute otherwise
    (:func:`~cryoalign.io.relion_paths.written_name`); every cryoalign command finds them
    again (:func:`~cryoalign.io.relion_paths.locate`).

    **Other columns.** ``extra`` columns are appended unchanged, unless ``refined_columns``
    is given: then the poses are a refinement's new ones, ``refined_columns`` names the
    ``extra`` columns that refinement set itself (kept), and the columns the new poses
    leave stale follow this rule: ``rlnMaxValueProbDistribution``,
    ``rlnNrOfSignificantSamples``, ``rlnLogLikeliContribution`` and ``rlnNormCorrection``
    (an earlier run's posterior, likelihood and scale) are dropped; ``rlnClassNumber`` is
    set to 1 (one class refined); the origin priors (``rlnOrigin{X,Y,Z}PriorAngst``, 3.0's
    ``rlnOrigin{X,Y,Z}Prior``: where an earlier job centred its translations) are dropped,
    so that a later job centres on the new origins; the angle priors
    (``rlnAngle{Rot,Tilt,Psi}Prior``, flip ratios) are kept: they come from picking,
    helical tracing or subtomogram geometry, not from the poses replaced, and RELION
    carries them through its refinements unchanged.
    """
    path = os.fspath(star_path)
    p = particles
    check_shapes(path, p)
    n, dim = len(p), p.dimensionality
    flags = _flag_values(p)
    if p.optics is not None and p.optics_group is not None:
        optics, group = _optics_as_read(path, p, flags)
    else:
        optics, group = _optics_rebuilt(p, optics_group_name, flags)
    cols: dict[str, object] = {
        "rlnImageName": written_names(p.image_names, p.root, path, project)}
    euler = np.asarray(p.euler_deg, dtype=np.float64)
    origins = np.asarray(p.origins_angstrom, dtype=np.float64)
    for k, (col, _, _) in enumerate(ANGLES):
        cols[col] = euler[:, k]
    for k in range(dim):
        cols[f"rlnOrigin{AXES[k]}Angst"] = origins[:, k]
    cols.update(rlnDefocusU=p.ctf.defocus_u_angstrom, rlnDefocusV=p.ctf.defocus_v_angstrom)
    for key, (col, _) in CTF_COLUMNS.items():
        cols[col] = getattr(p.ctf, key)
    cols["rlnOpticsGroup"] = group
    if p.random_subset is not None:
        cols["rlnRandomSubset"] = np.asarray(p.random_subset).astype(np.int64)
    if p.ctf_image_names is not None:
        cols["rlnCtfImage"] = written_names(p.ctf_image_names, p.root, path, project)
    extra = p.extra if refined_columns is None else refined_extra(p.extra, n, refined_columns)
    for key, value in extra.items():
        if key in cols:
            raise InputError.at(path, f"extra column {key}",
                                "a column that write_particles does not already write")
        cols[key] = np.asarray(value)
    df = pd.DataFrame({k: np.asarray(v) if not isinstance(v, list) else v
                       for k, v in cols.items()}, index=range(n))
    write_star(path, {"optics": optics, "particles": df})

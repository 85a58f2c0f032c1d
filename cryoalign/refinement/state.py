"""What a refinement carries from one iteration to the next, and what each iteration records.

:class:`RefineState` is everything needed to continue a run after a finished iteration
(it round-trips through :meth:`RefineState.to_arrays` / :meth:`RefineState.from_arrays`,
the one place that knows its fields); :class:`IterationRecord` is one iteration's entry
of the run's history (``metrics.json``'s ``iterations``, written and read through
:meth:`IterationRecord.to_dict` / :meth:`IterationRecord.from_dict`);
:class:`IterationMaps` holds the maps an iteration delivers.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from cryoalign.errors import InputError
from cryoalign.types import FSCCurve


@dataclass(frozen=True)
class IterationRecord:
    """One finished iteration: what it searched, what it found, what it cost.

    ``far_move_fraction`` (particles that moved by more than two global steps) and the
    pose/shift changes are ``None`` in an iteration without previous poses (the first
    global one). ``likelihood_scale``: the measured posterior scale of each half
    (:mod:`cryoalign.refinement.calibration`). ``scores_evaluated``: particle x orientation
    x origin scores of the E-step; ``estep_flop``: its GEMM floating-point operations."""

    iteration: int
    resolution_angstrom: float
    final_iteration: bool
    search: str
    global_search: bool
    radius_shells: float
    far_move_fraction: float | None
    median_angular_change_deg: float | None
    p90_angular_change_deg: float | None
    median_shift_change_px: float | None
    mean_score: float
    likelihood_scale: tuple[float, ...]
    estep_seconds: float
    mstep_seconds: float
    scores_evaluated: float
    estep_flop: float
    frame_correction_deg: tuple[float, ...] = ()
    offset_sigma_px: float = 0.0

    @property
    def seconds(self) -> float:
        """E-step plus M-step wall time (s)."""
        return self.estep_seconds + self.mstep_seconds

    def to_dict(self) -> dict:
        """The JSON form (``metrics.json``), fields in declaration order."""
        return dict(asdict(self), likelihood_scale=[float(s) for s in self.likelihood_scale],
                    frame_correction_deg=[float(a) for a in self.frame_correction_deg])

    @classmethod
    def from_dict(cls, record: dict, source: str = "") -> IterationRecord:
        """Read the JSON form; a missing field is an :class:`InputError` naming it."""
        names = [f.name for f in fields(cls)]
        missing = [n for n in names if n not in record]
        if missing:
            raise InputError(f"{source or 'iteration record'}: iteration "
                             f"{record.get('iteration', '?')}: field {missing[0]} missing: expected "
                             "a record written by this version of cryoalign")
        values = {n: record[n] for n in names}
        values["likelihood_scale"] = tuple(values["likelihood_scale"])
        values["frame_correction_deg"] = tuple(values["frame_correction_deg"])
        return cls(**values)


def history_to_json(history: tuple[IterationRecord, ...]) -> list[dict]:
    """The history as ``metrics.json`` holds it."""
    return [r.to_dict() for r in history]


def history_from_json(records: list[dict], source: str = "") -> tuple[IterationRecord, ...]:
    """The history read back from :func:`history_to_json`'s form."""
    return tuple(IterationRecord.from_dict(r, source) for r in records)


@dataclass(frozen=True)
class RefineState:
    """Everything needed to continue a run after ``iteration`` finished iterations."""

    iteration: int
    rotations: np.ndarray          # (N, 3, 3) poses A (map -> particle)
    origins_px: np.ndarray         # (N, ndim) RELION origins in pixels
    scores: np.ndarray             # (N,)
    subsets: np.ndarray            # (N,) 1 or 2
    references: np.ndarray         # (2, D, D, D) the next iteration's half references
    resolution_angstrom: float     # half-map FSC 0.143 (the initial low-pass before iter 1)
    inv_sigma2: np.ndarray         # (G, D//2 + 1) whitening per shell for the next iteration, one
    #                                 row per noise group (particle_data.noise_groups: optics groups)
    reference_coverage: np.ndarray  # (2, Dp, Dp, Dp//2+1) bool where each half reference is
    #                                 measured (constrained correlation); size 0: everywhere
    history: tuple[IterationRecord, ...] = field(default_factory=tuple)
    offset_sigma_px: float = 0.0   # width of the origin prior for the next iteration (0: none yet)
    frame_reference: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    #                                 (D, D, D) the starting map whose frame the halves are held
    #                                 to; size 0: none
    pose_sigmas: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    #                                 (N, 4) each particle's angular sigma (degrees, of the whole
    #                                 posterior), origin sigma (px), other-mode probability and
    #                                 its mode's own angular sigma (degrees) from the final
    #                                 posterior (estep.spread_chunk); size 0: not measured

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The state as named arrays (``np.savez``'s input): every field, the history as JSON."""
        out = {f.name: np.asarray(getattr(self, f.name)) for f in fields(self) if f.name != "history"}
        out["history_json"] = np.asarray(json.dumps(history_to_json(self.history)))
        return out

    @classmethod
    def from_arrays(cls, arrays, source: str = "") -> RefineState:
        """The state from :meth:`to_arrays`' form (a mapping of arrays, e.g. an ``NpzFile``)."""
        scalars = {"iteration": int, "resolution_angstrom": float, "offset_sigma_px": float}
        values: dict[str, Any] = {}
        for f in fields(cls):
            if f.name == "pose_sigmas" and f.name not in arrays:     # a checkpoint from before them
                values[f.name] = np.zeros((0, 4))
            elif f.name == "history":
                values["history"] = history_from_json(json.loads(str(arrays["history_json"])), source)
            else:
                value = arrays[f.name]
                if f.name == "inv_sigma2":      # a checkpoint from before the noise groups: one
                    value = np.atleast_2d(value)
                values[f.name] = scalars[f.name](value) if f.name in scalars else value
        return cls(**values)


@dataclass(frozen=True)
class IterationMaps:
    """Maps and FSC of a finished iteration, and the Fourier coverage of the combined map
    (summed insertion weights on the padded half grid, ``[z, y, x >= 0]``).

    ``half1``/``half2``: the next references (Wiener-filtered, masked); ``unfiltered``
    ``(2, D, D, D)``: both halves divided by their weights only (1e-3 floor), masked by
    nothing but the box's inscribed sphere (RELION's ``_unfil`` maps, what
    post-processing takes)."""

    full: np.ndarray
    half1: np.ndarray
    half2: np.ndarray
    half_fsc: FSCCurve
    coverage: np.ndarray
    solvent_mask: np.ndarray | None = None     # the references' masks (union of the halves')
    unfiltered: np.ndarray | None = None

"""When a refinement searches globally, when it has converged, and the loop over iterations.

The rules read the run's history (:class:`~cryoalign.refinement.state.IterationRecord`):
:func:`global_search_next` (exhaustive search in the first iterations and while the
global assignment has not settled), :func:`converged` (the stop rule), :func:`finished`
(after the final iteration, or at ``max_iter``). :func:`run_iterations` applies them to
:func:`~cryoalign.refinement.iteration.iterate` until the run is over, in memory; a caller
that keeps a run folder passes ``on_iteration`` to write each iteration.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from cryoalign.refinement.backend import Backend
from cryoalign.refinement.config import RefineConfig
from cryoalign.refinement.iteration import ProgressFactory, iterate
from cryoalign.refinement.particle_data import ParticleData
from cryoalign.refinement.state import IterationMaps, IterationRecord, RefineState
from cryoalign.types import FSCCurve


def global_search_next(state: RefineState, config: RefineConfig) -> bool:
    """Whether the next iteration starts with the exhaustive search: within the first
    ``config.global_iterations``, and after them, up to ``config.max_global_iterations`` in
    all, while the last iteration was global and moved more than
    ``config.global_settled_fraction`` of the particles by more than two global steps
    (``far_move_fraction`` in its record: the global assignment has not settled)."""
    it = state.iteration + 1
    if it <= config.global_iterations:
        return True
    if it > config.max_global_iterations or not state.history:
        return False
    last = state.history[-1]
    far = last.far_move_fraction or 0.0
    return last.global_search and far > config.global_settled_fraction


def converged(state: RefineState, config: RefineConfig) -> bool:
    """Stop rule: after ``config.min_local_iterations`` local-only iterations in a row, the
    last one improved the resolution by less than ``converge_resolution_fraction`` and moved
    the median pose by less than ``converge_change_deg`` or the finest local step, whichever
    is larger (the randomly turned lattice moves a settled pose by up to about one finest
    step). With 2 (the single-particle default) the first local-only iteration never stops
    the run: its pose change and resolution gain measure the switch from the global grid to
    local balls as much as whether the poses have settled."""
    k = config.min_local_iterations
    if len(state.history) < max(2, k) or any(record.global_search for record in state.history[-k:]):
        return False
    last, before = state.history[-1], state.history[-2]
    gain = (before.resolution_angstrom - last.resolution_angstrom) / before.resolution_angstrom
    change = last.median_angular_change_deg
    settled = max(config.converge_change_deg, config.finest_step_deg)
    return gain < config.converge_resolution_fraction and change is not None and change < settled


def finished(state: RefineState, config: RefineConfig) -> bool:
    """The run is over: after the final iteration, at ``max_iter``, or when
    :func:`converged` holds and ``config.final_iteration`` is off. (Converged with
    ``final_iteration``: the final iteration remains.)"""
    if state.history and state.history[-1].final_iteration:
        return True
    return state.iteration >= config.max_iter or (converged(state, config) and not config.final_iteration)


def status(state: RefineState, config: RefineConfig) -> str:
    """How the run stands: ``"converged"`` (its final iteration done, or converged without
    one), ``"max_iter"`` (stopped by the iteration limit) or ``"running"``."""
    if (state.history and state.history[-1].final_iteration) or (
            converged(state, config) and not config.final_iteration):
        return "converged"
    return "max_iter" if state.iteration >= config.max_iter else "running"


def gold_standard_resolution(history: tuple[IterationRecord, ...] | list[IterationRecord]) -> float | None:
    """The half-map FSC 0.143 resolution (Å) of the last iteration in ``history``, the one
    whose half maps the run delivers: every iteration, the final one included, refines its
    halves apart, so it is a gold-standard figure. ``None`` before the first iteration."""
    return history[-1].resolution_angstrom if history else None


#: What a run's resolution is when :func:`insertion_limited` holds.
INSERTION_BOUND_NOTE = "resolution limited by the insertion radius: a bound, not a measurement"


def insertion_limited(half_fsc: FSCCurve, threshold: float = 0.143) -> bool:
    """Whether the half-map FSC's ``threshold`` crossing is only where the M-step stopped
    inserting: the FSC is set to 0 past the last inserted shell
    (:func:`~cryoalign.refinement.iteration.m_step`), and it is still at or above
    ``threshold`` there. Its interpolated crossing is then a bound (the data may reach
    further), not a measurement: the case of a run stopped by ``max_iter`` before its final
    iteration, which inserts to Nyquist."""
    v = np.asarray(half_fsc.values)
    inserted = np.nonzero(v != 0)[0]
    if inserted.size == 0 or inserted[-1] >= len(v) - 1:
        return False                                 # nothing measured, or measured to Nyquist
    last = int(inserted[-1])
    return bool(last >= 1 and np.all(v[1:last + 1] >= threshold))


def insertion_bound_angstrom(half_fsc: FSCCurve) -> float:
    """The resolution (Å) of the last inserted shell: with :func:`insertion_limited`, the
    half maps agree at least that far."""
    v = np.asarray(half_fsc.values)
    return float(1.0 / half_fsc.frequency_per_angstrom[int(np.nonzero(v != 0)[0][-1])])


def describe_resolution(history: tuple[IterationRecord, ...] | list[IterationRecord],
                        half_fsc: FSCCurve | None) -> str:
    """``"gold-standard resolution R Å"``, or with :func:`insertion_limited` the bound and
    :data:`INSERTION_BOUND_NOTE`."""
    resolution = gold_standard_resolution(history)
    text = "no iteration yet" if resolution is None else f"gold-standard resolution {resolution:.2f} Å"
    if half_fsc is not None and insertion_limited(half_fsc):
        text += (f" ({INSERTION_BOUND_NOTE}: the half-map FSC is still >= 0.143 at the last "
                 f"inserted shell, {insertion_bound_angstrom(half_fsc):.2f} Å)")
    elif half_fsc is not None and resolution is not None and np.all(half_fsc.values[1:] >= 0.143):
        text += " (Nyquist: the half-map FSC is >= 0.143 to the box's edge, a bound)"
    return text


IterationCallback = Callable[[RefineState, IterationMaps], None]


def run_iterations(state: RefineState, data: ParticleData, config: RefineConfig,
                   progress: ProgressFactory | None = None, backend: Backend | None = None,
                   solvent_mask: np.ndarray | None = None,
                   on_iteration: IterationCallback | None = None,
                   log: Callable[[str], None] | None = None) -> tuple[RefineState, IterationMaps | None]:
    """Iterate from ``state`` until :func:`finished`; return the last state and its maps
    (``None`` if ``state`` was already finished). ``on_iteration(state, maps)`` runs after
    every iteration (e.g. to checkpoint it); ``log`` gets one line per event."""
    maps = None
    while not finished(state, config):
        last = converged(state, config)            # the stop rule holds: the final iteration
        if last and log:
            log(f"converged after iteration {state.iteration}: a final iteration with "
                "posterior-mean poses, each half against its own reference")
        state, maps = iterate(state, data, config, global_search_next(state, config), progress,
                              backend, solvent_mask, final=last)
        if on_iteration:
            on_iteration(state, maps)
    return state, maps

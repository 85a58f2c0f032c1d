"""What one iteration searches and inserts: the plan of passes from the current resolution.

A :class:`SearchPlan` says what one iteration does: an optional exhaustive pass over the
HEALPix grid at a capped radius (keeping ``top_k`` candidates), then local passes whose
angular step halves down to the finest step, each with a ball of half-width 1.8 steps
(27 rotations: the previous pass's covering radius) and an origin grid out to 1.5 origin
steps (3 x 3 in 2D; 3 steps in the first pass of a local-only iteration) whose step halves
with it. Every pass uses the Fourier coefficients inside the current resolution radius
(frequency marching); the M-step inserts the images out to a wider radius, so that the
half-map FSC can find a better resolution, and reconstructs on the grid that radius needs
(RELION's ``current_size``). :func:`plan_iteration` makes it from the run's options.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cryoalign.refinement.config import RefineConfig


@dataclass(frozen=True)
class LocalPass:
    """One local pass: angular step (deg), ball half-width (deg), origin step (px) and
    origin search radius (px)."""

    step_deg: float
    half_width_deg: float
    shift_step_px: float
    shift_radius_px: float


@dataclass(frozen=True)
class SearchPlan:
    """What one iteration's E-step does (see the module docstring)."""

    radius_shells: float
    global_order: int | None
    global_radius_shells: float
    global_max_shift_px: float
    global_shift_step_px: float
    top_k: int
    local_passes: tuple[LocalPass, ...]
    prior_width_deg: float = 0.0
    posterior_mean: bool = False
    symmetry: str = "C1"
    insert_radius_shells: float = float("inf")

    def insertion_frequency(self, box_size: int) -> float:
        """The M-step's highest inserted frequency (cycles per pixel, at most Nyquist)."""
        return float(min(0.5, self.insert_radius_shells / box_size))

    def describe(self) -> str:
        """One line for the log."""
        unit = f" {self.symmetry} asymmetric unit" if self.symmetry != "C1" else ""
        g = (f"global HEALPix order {self.global_order}{unit} (r {self.global_radius_shells:.0f}, "
             f"top {self.top_k}) + " if self.global_order is not None else "")
        steps = ", ".join(f"{p.step_deg:.2f}" for p in self.local_passes)
        prior = f", prior width {self.prior_width_deg:g} deg" if self.prior_width_deg > 0 else ""
        mean = ", posterior-mean poses (adaptive oversampling)" if self.posterior_mean else ""
        insert = (f"; insert to r {self.insert_radius_shells:.0f}" if np.isfinite(self.insert_radius_shells)
                  else "; insert to Nyquist")
        return f"{g}local steps [{steps}] deg at r {self.radius_shells:.0f} shells{prior}{mean}{insert}"


def other_mode_near_deg(global_step_deg: float) -> float:
    """How far (degrees) from a pose the global grid still counts as the pose's own mode
    (:func:`cryoalign.align.modes.other_mode_probability`): 1.5 steps of the grid."""
    return 1.5 * 60.0 / 2 ** healpix_order(global_step_deg)


def healpix_order(step_deg: float) -> int:
    """The HEALPix order of RELION's grid for an angular step: ``60°/2^order <= step_deg``
    (0 to 6)."""
    return int(np.clip(np.ceil(np.log2(60.0 / step_deg) - 1e-9), 0, 6))


def plan_iteration(config: RefineConfig, global_search_now: bool, resolution_angstrom: float,
                   box_size: int, pixel_size_angstrom: float,
                   posterior_mean: bool = False) -> SearchPlan:
    """The search of an iteration from the current resolution (frequency marching).

    The scoring radius is the resolution's shell plus ``config.resolution_margin_shells``,
    at most Nyquist (``D/2`` shells: RELION's full ``current_size``; the Nyquist planes
    themselves are left out, :func:`~cryoalign.align.scoring.frequency_set`). The global
    pass runs on RELION's HEALPix grid for ``config.global_step_deg`` at the radius that
    step can use (RELION's coarse-size rule, resolution = ``step/360 * pi * diameter /
    1.2``), at least 8 shells. Local-only iterations rank their candidates with a prior of
    ``config.prior_width_deg`` around the previous pose (0: none).
    ``posterior_mean`` makes the last pass return the posterior-mean pose over a ball of 4
    steps and 3 origin steps, which holds the posterior's tails that the 1.8-step ball would
    cut off, sampled finely only where the posterior has mass
    (:func:`~cryoalign.align.oversampling.oversampled_posterior_mean`).
    The M-step inserts out to the resolution's shell plus ``config.insert_margin_shells``
    (RELION's ``incr_size``), so the resolution can grow by that much per iteration; the
    final iteration (``posterior_mean``) inserts everything, to Nyquist, as RELION's does.
    """
    nyquist = box_size // 2
    shell = box_size * pixel_size_angstrom / resolution_angstrom
    radius = float(min(nyquist, shell + config.resolution_margin_shells))
    insert = (float("inf") if posterior_mean
              else float(min(nyquist, max(radius, shell + config.insert_margin_shells))))
    order = healpix_order(config.global_step_deg)
    step = 60.0 / 2 ** order
    coarse_res = step / 360.0 * np.pi * config.diameter_angstrom / 1.2
    global_radius = float(np.clip(box_size * pixel_size_angstrom / coarse_res, 8, radius))
    passes = []
    s = step / 2 if global_search_now else min(step / 2, 4 * config.finest_step_deg)
    shift = config.shift_step_px / 2
    if not global_search_now:                 # local-only iterations re-open the origin search
        passes.append(LocalPass(s, 1.8 * s, shift, 3 * shift))
        s, shift = s / 2, shift / 2
    while s >= config.finest_step_deg * 0.99:
        passes.append(LocalPass(s, 1.8 * s, shift, 1.5 * shift))
        s, shift = s / 2, max(shift / 2, 0.05)
    if posterior_mean:
        last = passes[-1]
        passes[-1] = LocalPass(last.step_deg, 4 * last.step_deg, last.shift_step_px, 3 * last.shift_step_px)
    return SearchPlan(radius, order if global_search_now else None, global_radius, config.max_shift_px,
                      config.shift_step_px, config.top_k, tuple(passes),
                      0.0 if global_search_now else config.prior_width_deg, posterior_mean,
                      config.symmetry, insert)

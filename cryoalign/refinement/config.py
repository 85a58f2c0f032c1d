"""Options of a refinement run, with defaults that work on ordinary data: single particles
(:class:`RefineConfig`'s own defaults) and subtomograms (:data:`SUBTOMOGRAM_DEFAULTS`,
:meth:`RefineConfig.for_subtomograms`)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from cryoalign.errors import InputError
from cryoalign.geometry.symmetry import point_group

_EXPECTED = {"max_iter": ">= 1", "min_local_iterations": ">= 1", "global_step_deg": "0 < step <= 60",
             "finest_step_deg": "0 < finest step <= global_step_deg",
             "max_shift_px": ">= 0", "global_iterations": ">= 0", "max_global_iterations": ">= 0",
             "global_settled_fraction": "between 0 and 1", "prior_width_deg": ">= 0 (0: none)",
             "top_k": ">= 1", "marginal_poses": ">= 1", "insert_margin_shells": ">= 0",
             "chunk_size": ">= 1", "threads": ">= 1", "abinitio_agreement_angstrom": ">= 0 Å (0: unchecked)",
             "image_mask_diameter_angstrom": "> 0 Å, or None (the box's inscribed disc)",
             "low_resolution_join_angstrom": ">= 0 Å (0: the halves are never joined)"}


@dataclass(frozen=True)
class RefineConfig:
    """Projection-matching refinement options (units in the names).

    ``diameter_angstrom``: particle diameter for the soft spherical reference mask, the
    subtomograms' soft sphere and the angular-step rule. ``image_mask_diameter_angstrom``:
    the disc that windows the images before scoring (``None``: the box's inscribed disc, which
    keeps the signal the CTF spreads beyond the particle;
    :func:`cryoalign.refinement.particle_data.image_window`). ``initial_lowpass_angstrom``: the
    reference is low-passed here before the first iteration and it is the first
    resolution estimate, but never coarser than a quarter of the diameter
    (:attr:`start_lowpass_angstrom`). ``global_step_deg``: step of the exhaustive orientation grid
    (RELION HEALPix, 60°/2^k). ``finest_step_deg``: local searches halve the step down to
    this. ``max_shift_px`` / ``shift_step_px``: the range and step of the global origin
    search (``--offset-range`` / ``--offset-step``), in pixels, relative to each particle's
    current origin (RELION's ``--offset_range`` / ``--offset_step``): the origins in the
    input STAR are the first centres, so particles extracted off centre with their origins
    recorded need no wider range; without origins in the STAR, the range must cover how far
    the particles are off centre. ``offset_prior``: every origin search ranks its candidates
    with a Gaussian prior around the origin the particle came with, whose width (RELION's
    ``sigma_offset``) is re-estimated after every iteration as the root-mean-square distance
    of the refined origins from the input ones (per axis, at least half an origin step; the
    origin range before the first), so that origins cannot wander over the global iterations.
    ``global_iterations``: iterations that start with the exhaustive search; later ones
    search locally around the previous pose (0: the first iteration already does, around
    the poses the particles came with). The exhaustive search goes on past them, up to
    ``max_global_iterations`` in all, while more than ``global_settled_fraction`` of the
    particles moved by more than two global steps in the last iteration (at low SNR the
    global assignment needs several rounds of better references to settle;
    :func:`cryoalign.refinement.schedule.global_search_next`). ``top_k``: candidates kept from
    the global search for local refinement. Convergence: stop when the half-map resolution improved
    by less than ``converge_resolution_fraction`` and the median pose change is below
    ``converge_change_deg`` (or ``finest_step_deg``, if larger), after
    ``min_local_iterations`` local-only iterations in a row;
    ``final_iteration`` then runs one more iteration whose last local pass returns each
    particle's posterior-mean pose; as in every iteration (and as in RELION auto-refine's
    last one), each half is aligned against its own reference and reconstructed from its
    own particles, so its half maps, FSC and resolution are gold-standard. A run stopped by
    ``max_iter`` has no final iteration.
    ``pose_sigmas``: the final iteration also measures each particle's angular and origin
    sigma, from the Laplace fit of its posterior against the other half's reference
    (:func:`cryoalign.refinement.iteration.cross_half_sigmas`; ``docs/uncertainty.md``), at
    the cost of a second posterior pass.
    ``abinitio_agreement_angstrom``: without a reference, one ab initio run on each half of
    the particles; their maps (aligned, hand included) must agree to this FSC 0.5 resolution,
    or the run is refused (0: one ab initio run on all the particles, unchecked).
    ``polish``: the final iteration's poses are the modes of the Laplace fits of their
    posteriors (:func:`cryoalign.align.oversampling.polished_poses`: a Newton step below the
    lattice step) instead of the lattice's posterior means.
    ``marginal_poses``: the M-step inserts each particle at its best ``marginal_poses``
    candidates of the last local pass, weighted by their posterior ``exp(beta s^2/2)``
    (RELION's marginalisation over the significant poses; 1: the best pose only).
    ``insert_margin_shells``: the M-step inserts and reconstructs out to this many Fourier
    shells past the current resolution (RELION's ``incr_size``, 10), so the cost of an
    iteration follows its resolution; the final iteration inserts to Nyquist.
    ``dynamic_mask``: each half's next reference is masked by a soft envelope of its own
    map (:func:`cryoalign.reconstruct.masks.dynamic_mask`) inside the sphere, which
    removes the solvent noise around the particle; False keeps the sphere only.
    ``prior_width_deg``: local-only iterations rank candidates with a von Mises-Fisher-like
    prior of this width around the previous pose (0: a flat prior over the search ball).
    ``noise_from_residuals``: after each iteration the noise per shell, which whitens the
    next scores, is re-estimated from the particles' residuals against the new references
    at the new poses (:func:`cryoalign.refinement.noise_model.residual_whitening`, as RELION updates
    ``sigma2_noise``); False keeps the first estimate, the particles' mean power (which
    counts the signal as noise and so under-weights the low frequencies).
    ``kernel``: the kernels of the global search, the local passes and the insertion,
    ``"numpy"`` (BLAS and numba) or ``"jax"`` (XLA, on a GPU when JAX has one; same scores
    and sums within float32 rounding).
    ``symmetry``: the specimen's point group (RELION's names and axes,
    :func:`cryoalign.geometry.symmetry.point_group`; the reference must have its symmetry
    axes there): the exhaustive search covers the asymmetric unit only (``|G|`` times fewer
    poses), each half's accumulator is summed over the group before its reconstruction
    (:func:`cryoalign.reconstruct.backproject.symmetrised`, RELION's way), and pose changes
    count the nearest symmetry mate.
    ``low_resolution_join_angstrom``: the half sets are joined below this resolution (RELION's
    ``--low_resol_join_halves``, 40 Å in its GUI): inside it both half references are made
    from both halves' sums (:func:`cryoalign.reconstruct.halves.joined_at_low_resolution`), so
    both align against the same low-resolution map; beyond it they stay independent, and the
    half-map FSC is always that of the independent halves (0: never joined).
    ``keep_reference_frame``: after every E-step but the final iteration's, each half's poses
    are turned onto the mean of the two half references, then both onto the starting
    reference: each time the one rotation (for C n only about the symmetry axis, for the
    other point groups none, whose axes the symmetrisation holds) under which the particles
    score best against that map (:func:`cryoalign.refinement.frames.frame_correction`), when
    it exceeds 3 times its own uncertainty (:func:`cryoalign.refinement.iteration.held_in_frame`).
    The likelihood does not change when a map and all its poses turn together, so nothing
    else holds the halves to each other or to the reference's frame (a docked model must
    still fit). The halves share 3 numbers per iteration this way.
    """

    diameter_angstrom: float = 160.0
    image_mask_diameter_angstrom: float | None = None
    max_iter: int = 10
    seed: int = 0
    initial_lowpass_angstrom: float = 40.0
    global_step_deg: float = 15.0
    finest_step_deg: float = 0.94
    max_shift_px: float = 4.0
    shift_step_px: float = 1.0
    global_iterations: int = 2
    max_global_iterations: int = 6
    global_settled_fraction: float = 0.05
    top_k: int = 3
    resolution_margin_shells: int = 4
    insert_margin_shells: int = 10
    converge_resolution_fraction: float = 0.01
    converge_change_deg: float = 1.0
    min_local_iterations: int = 2
    marginal_poses: int = 8
    dynamic_mask: bool = True
    final_iteration: bool = True
    pose_sigmas: bool = True
    polish: bool = True
    abinitio_agreement_angstrom: float = 30.0
    prior_width_deg: float = 0.0
    noise_from_residuals: bool = True
    kernel: str = "numpy"
    symmetry: str = "C1"
    low_resolution_join_angstrom: float = 40.0
    keep_reference_frame: bool = True
    offset_prior: bool = True
    apply_ctf: bool = True
    chunk_size: int = 128
    threads: int = 1
    pad: int = 2

    def __post_init__(self) -> None:
        checks = {
            "diameter_angstrom": self.diameter_angstrom > 0,
            "image_mask_diameter_angstrom": (self.image_mask_diameter_angstrom is None
                                             or self.image_mask_diameter_angstrom > 0),
            "max_iter": self.max_iter >= 1,
            "initial_lowpass_angstrom": self.initial_lowpass_angstrom > 0,
            "global_step_deg": 0 < self.global_step_deg <= 60,
            "finest_step_deg": 0 < self.finest_step_deg <= self.global_step_deg,
            "max_shift_px": self.max_shift_px >= 0,
            "global_iterations": self.global_iterations >= 0,
            "max_global_iterations": self.max_global_iterations >= 0,
            "min_local_iterations": self.min_local_iterations >= 1,
            "global_settled_fraction": 0 <= self.global_settled_fraction <= 1,
            "prior_width_deg": self.prior_width_deg >= 0,
            "shift_step_px": self.shift_step_px > 0,
            "top_k": self.top_k >= 1,
            "marginal_poses": self.marginal_poses >= 1,
            "insert_margin_shells": self.insert_margin_shells >= 0,
            "chunk_size": self.chunk_size >= 1,
            "threads": self.threads >= 1,
            "low_resolution_join_angstrom": self.low_resolution_join_angstrom >= 0,
            "abinitio_agreement_angstrom": self.abinitio_agreement_angstrom >= 0,
        }
        object.__setattr__(self, "symmetry", point_group(self.symmetry).name)   # refuses unknown ones
        if self.kernel not in ("numpy", "jax"):
            raise InputError(f"refine option kernel={self.kernel!r}: expected 'numpy' or 'jax'")
        bad = [k for k, ok in checks.items()
               if not (ok and (getattr(self, k) is None or np.isfinite(getattr(self, k))))]
        if bad:
            raise InputError(f"refine option {bad[0]}={getattr(self, bad[0])!r} is out of range: "
                             f"expected {_EXPECTED.get(bad[0], 'a positive value')}")

    @classmethod
    def for_subtomograms(cls, **changes) -> RefineConfig:
        """The defaults for subtomograms (:data:`SUBTOMOGRAM_DEFAULTS`), with ``changes``."""
        return cls(**{**SUBTOMOGRAM_DEFAULTS, **changes})

    @property
    def start_lowpass_angstrom(self) -> float:
        """The low-pass of the starting reference (Å): ``initial_lowpass_angstrom``, but at
        least :data:`START_ELEMENTS` resolution elements across the particle's diameter. A
        40-Å start on a 70-Å particle is a blob that holds no orientation: each half's
        first global search comes back near random and recovers in a frame of its own
        (measured: docs/refine.md)."""
        return float(min(self.initial_lowpass_angstrom, self.diameter_angstrom / START_ELEMENTS))

    def to_dict(self) -> dict:
        """Plain dict (JSON-serialisable)."""
        return asdict(self)


#: Resolution elements across the particle's diameter that the starting reference keeps at
#: least (:attr:`RefineConfig.start_lowpass_angstrom`): the default 40 Å at the default
#: 160-Å diameter.
START_ELEMENTS = 4.0


#: Where subtomograms differ from the single-particle defaults (``cryoalign sta``'s since it
#: was added; docs/refine.md): a +-2 px origin search, a 1.875 deg finest step, no 2D CTF
#: (the Fourier weights carry the wedge and any 3D CTF), the best pose only in the M-step,
#: and the stop rule free to hold after one local-only iteration (a second one, at the
#: 1.875 deg lattice, moved the benchmark's poses by 1.35 deg and ended at 0.97 deg median
#: error instead of 0.88 deg).
SUBTOMOGRAM_DEFAULTS = {"max_shift_px": 2.0, "finest_step_deg": 1.875, "apply_ctf": False,
                        "marginal_poses": 1, "min_local_iterations": 1}

"""Refine particle poses and the map by projection matching (gold-standard half sets).

Example usage:
  cryoalign refine --particles particles.star --reference start.mrc --out run1 --diameter 160
  cryoalign refine --particles particles.star --reference start.mrc --out run1 --continue

Reads any RELION 3.0/3.1 particles STAR (relion_project output included). Each iteration
searches every particle's orientation and origin against its half's reference
(noise-whitened, CTF-weighted Fourier cross-correlation: exhaustive on a HEALPix grid in
the first iterations, then local), rebuilds both half maps, and sets the next resolution
limit from their FSC at 0.143. Writes into DIR: particles.star (final poses, origins,
scores, rlnRandomSubset), map.mrc, half1.mrc, half2.mrc (filtered, masked: the next
references), half1_unfil.mrc, half2_unfil.mrc (unfiltered, unmasked: for `cryoalign
postprocess`), mask.mrc, fsc.csv, metrics.json, fsc.png, angular_distribution.png,
pose_change.png, coverage.png, central_slices.png, report.html, run.log and
iterations/it_NNN/ checkpoints. The same run from Python, in memory or into DIR:
cryoalign.refine(...) (docs/architecture.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path

#: The refinement options: (flag, RefineConfig field, metavar, help). Each flag's default
#: is the field's default (for `sta`, the subtomogram defaults), shown at ``{default}`` in
#: the help or else after it; a bool field is a --flag / --no-flag pair. Adding an option:
#: a RefineConfig field and a row here.
OPTIONS = (
    ("--diameter", "diameter_angstrom", "ANGSTROM", "particle diameter for the soft masks"),
    ("--max-iter", "max_iter", None, "iterations at most"),
    ("--seed", "seed", None, "random seed, recorded"),
    ("--ini-lowpass", "initial_lowpass_angstrom", "ANGSTROM", "low-pass of the reference at the start"),
    ("--angular-step", "global_step_deg", "DEG",
     "step of the global HEALPix search ({default}: 4608 orientations)"),
    ("--finest-step", "finest_step_deg", "DEG", "finest local step"),
    ("--image-mask-diameter", "image_mask_diameter_angstrom", "ANGSTROM",
     "window the particle images (not subtomograms) by a soft disc of this diameter before "
     "scoring (default: just inside the box, which keeps the signal the CTF spreads beyond "
     "the particle; set it to keep neighbours out)"),
    ("--offset-range", "max_shift_px", "PX",
     "range of the global origin search in pixels, around each particle's current origin (the "
     "STAR's origins first; RELION's --offset_range); widen it for particles extracted off centre "
     "without origins in the STAR"),
    ("--offset-step", "shift_step_px", "PX", "step of the global origin search in pixels"),
    ("--offset-prior", "offset_prior", None,
     "rank origins with a Gaussian prior around the STAR's origins, its width re-estimated every "
     "iteration (RELION's sigma_offset), so that origins cannot wander"),
    ("--global-iterations", "global_iterations", None,
     "iterations that start with the global search; 0 refines the poses already in the "
     "particles STAR locally"),
    ("--max-global-iterations", "max_global_iterations", None,
     "the global search goes on past --global-iterations, up to this many iterations in all, "
     "while more than --global-settled-fraction of the particles moved by over two angular steps"),
    ("--global-settled-fraction", "global_settled_fraction", "FRACTION",
     "fraction of particles moving by over two angular steps below which the global search "
     "has settled"),
    ("--top-k", "top_k", None, "global candidates refined locally ({default}; 10 keeps more particles "
     "from landing far off on weak data, SNR 0.02, at about 30%% more time)"),
    ("--kernel", "kernel", None, "kernels of the global search, the local passes and the insertion: "
     "numpy (BLAS and numba) or jax (XLA; uses a GPU when JAX has one)"),
    ("--sym", "symmetry", "GROUP", "point group, RELION's names and axes (C1, Cn, Dn, T, O, I = I2, "
     "I1-I4; {default}): the global search covers its asymmetric unit, the maps are symmetrised"),
    ("--low-resol-join-halves", "low_resolution_join_angstrom", "ANGSTROM",
     "make both half references from both halves' sums below this resolution, so that they share "
     "one frame; the half-map FSC stays that of the independent halves (RELION's "
     "--low_resol_join_halves; 0: never)"),
    ("--keep-reference-frame", "keep_reference_frame", None,
     "after each E-step, turn each half's poses onto the mean of the two half references, then "
     "both onto the starting reference (each the one rotation under which the particles score best "
     "against that map, when significant; C n: about the axis only), so that the halves share one "
     "frame and a model docked in the reference still fits"),
    ("--marginal-poses", "marginal_poses", None,
     "poses per particle in the M-step, posterior-weighted ({default}; 1: the best pose only)"),
    ("--prior-width", "prior_width_deg", "DEG",
     "local-only iterations weigh each candidate by a prior of this width around the previous "
     "pose (default {default}: none)"),
    ("--dynamic-mask", "dynamic_mask", None,
     "mask each half's next reference by a soft envelope of its own map (written as mask.mrc); "
     "--no-dynamic-mask keeps the sphere only"),
    ("--min-local-iterations", "min_local_iterations", None,
     "local-only iterations in a row before the stop rule may hold ({default}; refine 2, sta 1)"),
    ("--final-iteration", "final_iteration", None,
     "once converged, run one last iteration with posterior-mean poses, each half still aligned "
     "against its own reference as in RELION auto-refine's last iteration (its half maps and "
     "FSC, gold-standard, are the ones delivered)"),
    ("--pose-sigmas", "pose_sigmas", None,
     "in the final iteration, measure each particle's pose uncertainty from its posterior against "
     "the other half's reference (per-axis sigmas: rlnCryoalignAngularSigmaDeg of the whole posterior, "
     "other modes included, rlnCryoalignModeAngularSigmaDeg of its mode alone, "
     "rlnCryoalignOriginSigmaAngst; the error angle is then about 1.54 sigma at the median; and "
     "rlnCryoalignOtherModeProbability) at the cost of one more posterior pass"),
    ("--abinitio-agreement", "abinitio_agreement_angstrom", "ANGSTROM",
     "without --reference: one ab initio run on each half of the particles, whose maps (aligned, hand "
     "included) must agree to this FSC 0.5 resolution or the run is refused ({default}; 0: one run on "
     "all the particles, unchecked)"),
    ("--polish", "polish", None,
     "deliver the final iteration's poses, where a particle's posterior is narrower than the "
     "lattice step, at the mode of a quadratic fitted to its log-posterior over the final lattice "
     "(a Newton step below the step) instead of the lattice's posterior mean"),
    ("--noise-from-residuals", "noise_from_residuals", None,
     "re-estimate the noise per shell after every iteration from the particles' residuals "
     "against the new references; --no-noise-from-residuals keeps the particles' mean power"),
    ("--ctf", "apply_ctf", None, "use the CTF"),
    ("--threads", "threads", None, "insertion threads"),
)

_CHOICES = {"kernel": ("numpy", "jax")}

#: Earlier names of flags, still accepted.
_ALIASES = {"--offset-range": ("--shift-range",), "--offset-step": ("--shift-step",)}


def add_args(parser: argparse.ArgumentParser, defaults=None) -> None:
    """The ``refine`` options, with ``defaults`` (a RefineConfig; default: its own)."""
    from cryoalign.refinement.config import RefineConfig
    d = RefineConfig() if defaults is None else defaults
    parser.add_argument("--particles", type=Path, required=True, help="RELION particles STAR")
    parser.add_argument("--reference", type=Path, default=None,
                        help="starting map (MRC); without it, an ab initio map from the particles "
                             "(as `cryoalign abinitio`, in OUT/abinitio/) low-passed to --ini-lowpass")
    parser.add_argument("--out", type=Path, required=True, help="run folder")
    parser.add_argument("--continue", dest="resume", action="store_true",
                        help="resume the run in --out from its last finished iteration")
    add_refine_options(parser, d)


def add_refine_options(parser: argparse.ArgumentParser, d) -> None:
    """The refinement's options (:data:`OPTIONS`, the signal test, CTF flags, mask, chunks,
    workers) with the defaults of ``d`` (a RefineConfig)."""
    from cryoalign.refinement.config import RefineConfig
    types = {f: type(v) for f, v in vars(RefineConfig()).items()}
    for flag, name, metavar, text in OPTIONS:
        default = getattr(d, name)
        if types[name] is bool:
            parser.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, default=default,
                                help=f"{text} (default: {flag if default else '--no-' + flag[2:]})")
            continue
        kind = float if name == "image_mask_diameter_angstrom" else types[name]
        shown = "" if default is None else f"{default:g}" if kind is float else str(default)
        choices = _CHOICES.get(name)
        parser.add_argument(flag, *_ALIASES.get(flag, ()), dest=name, type=kind, default=default,
                            choices=choices,
                            metavar=metavar or (None if choices else flag[2:].upper().replace("-", "_")),
                            help=text.format(default=shown) if "{default}" in text
                            else text + (f" ({shown})" if shown else ""))
    parser.add_argument("--skip-signal-test", action="store_true",
                        help="refine even if the particles fit --reference no better than noise "
                             "(the test that otherwise refuses the run before iteration 1)")
    add_ctf_flag_args(parser)
    parser.add_argument("--solvent-mask", type=Path, default=None, metavar="MRC",
                        help="mask the references with this map (values in [0, 1], e.g. from "
                             "relion_mask_create) instead of the dynamic mask")
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--chunk-size", dest="chunk_size", type=int, default=d.chunk_size,
                      help=f"particles per E-step chunk ({d.chunk_size})")
    size.add_argument("--memory-budget", type=float, default=None, metavar="GIB",
                      help="size the chunks so the run's peak memory stays under GIB GiB "
                           "(instead of --chunk-size; the chosen size is logged)")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, default=None, metavar="N",
                       help="run the E-step chunks and M-step insertions on a dask LocalCluster "
                            "of N single-threaded worker processes (default: in this process)")
    where.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="run them on the dask.distributed cluster at ADDRESS "
                            "(tcp://host:8786, or a scheduler file *.json); see docs/distributed.md")


def add_ctf_flag_args(parser: argparse.ArgumentParser) -> None:
    """``--phase-flipped`` / ``--ctf-premultiplied``: the user's word for a STAR file that
    carries no rlnCtfDataArePhaseFlipped / rlnCtfDataAreCtfPremultiplied (RELION 3.0's)."""
    parser.add_argument("--phase-flipped", action="store_true",
                        help="the images are already multiplied by sign(CTF) (as "
                             "rlnCtfDataArePhaseFlipped 1 says; for a STAR file without it, e.g. "
                             "RELION 3.0's): scored and inserted with |CTF| (refused if the STAR says 0)")
    parser.add_argument("--ctf-premultiplied", action="store_true",
                        help="the images are already multiplied by their CTF (as RELION 4's "
                             "rlnCtfDataAreCtfPremultiplied 1 says; refused if the STAR says 0)")


def config_from_args(args: argparse.Namespace):
    """The :class:`~cryoalign.refinement.config.RefineConfig` of parsed arguments."""
    from cryoalign.refinement.config import RefineConfig
    return RefineConfig(**{name: getattr(args, name) for _, name, _, _ in OPTIONS},
                        chunk_size=args.chunk_size)


def backend_from_args(args: argparse.Namespace):
    """The backend of ``--workers`` / ``--scheduler`` (``None``: in process)."""
    from cryoalign.errors import InputError
    from cryoalign.refinement.backend import make_backend
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers {args.workers}: expected >= 1")
    return make_backend(args.workers, args.scheduler)


def run_from_args(args: argparse.Namespace, run, result: str, **options) -> int:
    """Run ``run`` (:func:`cryoalign.refine` or :func:`cryoalign.sta`) with the parsed
    arguments (progress bars, the dask backend closed afterwards) and report where the
    ``result`` map is; ``options`` go to ``run``."""
    from cryoalign.cli.common import ProgressBars

    bars = ProgressBars()
    backend = backend_from_args(args)
    try:
        budget = None if args.memory_budget is None else args.memory_budget * 2 ** 30
        done = run(args.particles, args.reference, args.out, config=config_from_args(args),
                   resume=args.resume, progress=bars, backend=backend, memory_budget_bytes=budget,
                   solvent_mask=args.solvent_mask, skip_signal_test=args.skip_signal_test,
                   phase_flipped=args.phase_flipped, ctf_premultiplied=args.ctf_premultiplied, **options)
    finally:
        if backend is not None:
            backend.close()
    bars.close()
    from cryoalign.refinement.schedule import INSERTION_BOUND_NOTE
    bound = f" ({INSERTION_BOUND_NOTE})" if done.resolution_is_bound else ""
    print(f"{args.out}: {done.iterations} iterations, gold-standard half-map FSC 0.143 at "
          f"{done.resolution_angstrom:.2f} Å{bound}; {result} in {args.out / 'map.mrc'}")
    return 0


def main(args: argparse.Namespace) -> int:
    from cryoalign.runs.refine_run import refine
    return run_from_args(args, refine, "map")

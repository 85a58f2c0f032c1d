"""Refine particle poses and the map by projection matching (gold-standard half sets).

Example usage:
  cryoalign refine --particles particles.star --reference start.mrc --out run1 --diameter 160
  cryoalign refine --particles particles.star --reference start.mrc --out run1 --continue

Reads any RELION 3.0/3.1 particles STAR (relion_project output included). Each iteration
searches every particle's orientation and origin against its half's reference
(noise-whitened, CTF-weighted Fourier cross-correlation: exhaustive on a HEALPix grid in
the first iterations, then local), rebuilds both half maps, and sets the next resolution
limit from their FSC at 0.143. Writes into DIR: particles.star (final poses, origins,
scores, rlnRandomSubset), map.mrc, half1.mrc, half2.mrc, mask.mrc, fsc.csv, metrics.json, fsc.png,
angular_distribution.png, pose_change.png, run.log and iterations/it_NNN/ checkpoints.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_args(parser: argparse.ArgumentParser) -> None:
    from cryoalign.refine.config import RefineConfig
    d = RefineConfig()
    parser.add_argument("--particles", type=Path, required=True, help="RELION particles STAR")
    parser.add_argument("--reference", type=Path, required=True, help="starting map (MRC)")
    parser.add_argument("--out", type=Path, required=True, help="run folder")
    parser.add_argument("--diameter", type=float, default=d.diameter_angstrom, metavar="ANGSTROM",
                        help=f"particle diameter for the soft masks ({d.diameter_angstrom:g})")
    parser.add_argument("--max-iter", type=int, default=d.max_iter, help=f"iterations at most ({d.max_iter})")
    parser.add_argument("--seed", type=int, default=d.seed, help=f"random seed, recorded ({d.seed})")
    parser.add_argument("--continue", dest="resume", action="store_true",
                        help="resume the run in --out from its last finished iteration")
    parser.add_argument("--ini-lowpass", type=float, default=d.initial_lowpass_angstrom,
                        metavar="ANGSTROM", help=f"low-pass of the reference at the start ({d.initial_lowpass_angstrom:g})")
    parser.add_argument("--angular-step", type=float, default=d.global_step_deg, metavar="DEG",
                        help=f"step of the global HEALPix search ({d.global_step_deg:g}: 4608 orientations)")
    parser.add_argument("--finest-step", type=float, default=d.finest_step_deg, metavar="DEG",
                        help="finest local step (%(default)g)")
    parser.add_argument("--image-mask-diameter", type=float, default=None, metavar="ANGSTROM",
                        help="window the particle images (not subtomograms) by a soft disc of "
                             "this diameter before scoring "
                             "(default: just inside the box, which keeps the signal the CTF "
                             "spreads beyond the particle; set it to keep neighbours out)")
    parser.add_argument("--shift-range", type=float, default=d.max_shift_px, metavar="PX",
                        help="global origin search radius in pixels (%(default)g)")
    parser.add_argument("--shift-step", type=float, default=d.shift_step_px, metavar="PX",
                        help=f"global origin search step in pixels ({d.shift_step_px:g})")
    parser.add_argument("--global-iterations", type=int, default=d.global_iterations,
                        help="iterations that start with the global search; 0 refines the poses "
                             f"already in the particles STAR locally ({d.global_iterations})")
    parser.add_argument("--max-global-iterations", type=int, default=d.max_global_iterations,
                        help="the global search goes on past --global-iterations, up to this many "
                             "iterations in all, while more than --global-settled-fraction of the "
                             f"particles moved by over two angular steps ({d.max_global_iterations})")
    parser.add_argument("--global-settled-fraction", type=float, default=d.global_settled_fraction,
                        metavar="FRACTION",
                        help="fraction of particles moving by over two angular steps below which "
                             f"the global search has settled ({d.global_settled_fraction:g})")
    parser.add_argument("--top-k", type=int, default=d.top_k,
                        help=f"global candidates refined locally ({d.top_k}; 10 keeps more "
                             "particles from landing far off on weak data, SNR 0.02, at about 30%% "
                             "more time)")
    parser.add_argument("--kernel", choices=("numpy", "jax"), default=d.kernel,
                        help="scoring kernel of the global search: numpy (BLAS) or jax (XLA; "
                             f"uses a GPU when JAX has one) ({d.kernel})")
    parser.add_argument("--marginal-poses", type=int, default=d.marginal_poses,
                        help="poses per particle in the M-step, posterior-weighted "
                             "(%(default)s; 1: the best pose only)")
    parser.add_argument("--prior-width", type=float, default=d.prior_width_deg, metavar="DEG",
                        help="local-only iterations weigh each candidate by a prior of this width "
                             "around the previous pose (0: none)")
    parser.add_argument("--solvent-mask", type=Path, default=None, metavar="MRC",
                        help="mask the references with this map (values in [0, 1], e.g. from "
                             "relion_mask_create) instead of the dynamic mask")
    parser.add_argument("--dynamic-mask", action=argparse.BooleanOptionalAction, default=d.dynamic_mask,
                        help="mask each half's next reference by a soft envelope of its own map "
                             "(written as mask.mrc); --no-dynamic-mask keeps the sphere only "
                             "(default: --dynamic-mask)")
    parser.add_argument("--final-iteration", action=argparse.BooleanOptionalAction,
                        default=d.final_iteration,
                        help="once converged, run one last iteration with posterior-mean poses, "
                             "each half still aligned against its own reference as in RELION "
                             "auto-refine's last iteration (its half maps and FSC, gold-standard, "
                             "are the ones delivered; default: --final-iteration)")
    parser.add_argument("--noise-from-residuals", action=argparse.BooleanOptionalAction,
                        default=d.noise_from_residuals,
                        help="re-estimate the noise per shell after every iteration from the "
                             "particles' residuals against the new references; "
                             "--no-noise-from-residuals keeps the particles' mean power "
                             "(default: --noise-from-residuals)")
    parser.add_argument("--ctf", action=argparse.BooleanOptionalAction, default=True,
                        help="use the CTF (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=d.threads, help=f"insertion threads ({d.threads})")
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--chunk-size", type=int, default=d.chunk_size,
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


def config_from_args(args: argparse.Namespace):
    """The :class:`~cryoalign.refine.config.RefineConfig` of parsed arguments."""
    from cryoalign.refine.config import RefineConfig
    return RefineConfig(diameter_angstrom=args.diameter, max_iter=args.max_iter, seed=args.seed,
                        image_mask_diameter_angstrom=args.image_mask_diameter,
                        initial_lowpass_angstrom=args.ini_lowpass, global_step_deg=args.angular_step,
                        finest_step_deg=args.finest_step, max_shift_px=args.shift_range,
                        shift_step_px=args.shift_step, global_iterations=args.global_iterations,
                        max_global_iterations=args.max_global_iterations,
                        global_settled_fraction=args.global_settled_fraction,
                        top_k=args.top_k, marginal_poses=args.marginal_poses, apply_ctf=args.ctf,
                        dynamic_mask=args.dynamic_mask, final_iteration=args.final_iteration,
                        noise_from_residuals=args.noise_from_residuals,
                        prior_width_deg=args.prior_width,
                        threads=args.threads, chunk_size=args.chunk_size, kernel=args.kernel)


def backend_from_args(args: argparse.Namespace):
    """The backend of ``--workers`` / ``--scheduler`` (``None``: in process)."""
    from cryoalign.io.errors import InputError
    from cryoalign.refine.backend import make_backend
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers {args.workers}: expected >= 1")
    return make_backend(args.workers, args.scheduler)


def run_from_args(args: argparse.Namespace, result: str, **options) -> int:
    """Run :func:`~cryoalign.refine.driver.run_refinement` with the parsed ``refine`` /
    ``sta`` arguments (progress bars, the dask backend closed afterwards) and report
    where the ``result`` map is; ``options`` go to ``run_refinement``."""
    from cryoalign.cli.common import ProgressBars
    from cryoalign.refine.driver import run_refinement

    bars = ProgressBars()
    backend = backend_from_args(args)
    try:
        budget = None if args.memory_budget is None else args.memory_budget * 2 ** 30
        state = run_refinement(args.particles, args.reference, args.out, config_from_args(args),
                               args.resume, bars, backend=backend, memory_budget_bytes=budget,
                               solvent_mask_path=args.solvent_mask, **options)
    finally:
        if backend is not None:
            backend.close()
    bars.close()
    from cryoalign.refine.loop import gold_standard_resolution
    print(f"{args.out}: {state.iteration} iterations, gold-standard half-map FSC 0.143 at "
          f"{gold_standard_resolution(state.history):.2f} Å; {result} in {args.out / 'map.mrc'}")
    return 0


def main(args: argparse.Namespace) -> int:
    return run_from_args(args, "map")

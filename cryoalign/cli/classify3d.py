"""Classify particles into K 3D classes (states), refining each class's map and pose.

Example usage:
  cryoalign classify3d --particles particles.star --k 2 --reference consensus.mrc --out class1 --diameter 160
  cryoalign classify3d --particles particles.star --k 2 --reference a.mrc b.mrc --out class2
  cryoalign classify3d --particles particles.star --k 2 --out class1 --continue
  cryoalign classify3d --particles refine/particles.star --k 3 --reference refine/map.mrc \
      --skip-align --mask domain_mask.mrc --out focused --max-iter 25

From one reference (or none: an ab initio map of the particles, OUT/abinitio/), a
consensus refinement of one class with the junk test runs first (--consensus-iterations,
into OUT/consensus/); the reference is then copied K times, every particle put in a random
class for the first iteration (RELION's Class3D start), and the classes are refined at the
consensus poses, which they keep (as --skip-align). K references start one class each,
searching their own poses. Every iteration searches
each particle against every class (each chunk's images prepared once), weights each class
by the class fractions times the evidence (tempered early by a class similarity annealed
from --class-similarity to 0, so that the first maps cannot pull every particle into one
class), re-seeds a class that falls below --min-class-fraction of N/K, and rebuilds each
class's gold-standard half maps. Writes into DIR: particles.star (pose in the best class,
rlnClassNumber, rlnMaxValueProbDistribution, rlnCryoalignClassPosterior and one
rlnCryoalignClassProbabilityNNN column per class), class_NNN.mrc with
class_NNN_half1/half2.mrc, fsc.csv (one curve per class), metrics.json (class sizes,
resolutions and the fraction that changed class per iteration), class_slices.png,
class_sizes.png, report.html, run.log and iterations/it_NNN/ checkpoints (docs/classify.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_args(parser: argparse.ArgumentParser) -> None:
    from cryoalign.cli.refine import add_refine_options
    from cryoalign.refinement.class_iteration import ClassConfig
    d = ClassConfig()
    parser.add_argument("--particles", type=Path, required=True, help="RELION particles STAR")
    parser.add_argument("--k", type=int, default=d.k, help=f"number of classes ({d.k})")
    parser.add_argument("--reference", type=Path, nargs="+", default=None, metavar="MRC",
                        help="one starting map (copied K times, random first assignment) or K of "
                             "them (one per class); default: an ab initio map of the particles")
    parser.add_argument("--out", type=Path, required=True, help="run folder")
    parser.add_argument("--continue", dest="resume", action="store_true",
                        help="resume the run in --out from its last finished iteration")
    parser.add_argument("--class-similarity", type=float, default=d.class_similarity, metavar="S",
                        help="first iteration's class similarity in [0, 1]: the evidence between "
                             f"classes counts 1 - S times, annealed to 0 ({d.class_similarity:g})")
    parser.add_argument("--anneal-iterations", type=int, default=d.anneal_iterations, metavar="N",
                        help=f"iterations over which the class similarity falls to 0 ({d.anneal_iterations})")
    parser.add_argument("--min-class-fraction", type=float, default=d.min_class_fraction, metavar="F",
                        help="re-seed a class holding less than F x N/K particles from a random half "
                             f"of the largest ({d.min_class_fraction:g})")
    parser.add_argument("--consensus-iterations", type=int, default=d.consensus_iterations, metavar="N",
                        help="from one reference: iterations of the one-class consensus refinement "
                             f"whose poses the classes keep ({d.consensus_iterations}; 0: the classes "
                             "search their own poses from the start)")
    parser.add_argument("--skip-align", action="store_true",
                        help="keep every particle's pose and origin from the STAR (e.g. a consensus "
                             "refine's particles.star) and classify only (RELION's --skip_align): "
                             "fast, so run many iterations")
    parser.add_argument("--mask", dest="focus_mask", type=Path, default=None, metavar="MRC",
                        help="focused classification (RELION's Class3D --mask): the class references "
                             "are masked by this map (values in [0, 1], e.g. a soft mask around the "
                             "region that differs) in place of --solvent-mask, so the classes differ "
                             "only inside it; best with --skip-align at a consensus refinement's poses")
    add_refine_options(parser, d.refine)


def main(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from cryoalign.cli.common import ProgressBars
    from cryoalign.cli.refine import backend_from_args, config_from_args
    from cryoalign.errors import InputError
    from cryoalign.refinement.class_iteration import ClassConfig
    from cryoalign.runs.classify3d_run import classify3d
    if args.memory_budget is not None:
        raise InputError("--memory-budget: not available for classify3d yet; use --chunk-size")
    if args.final_iteration:
        raise InputError("--final-iteration: a classification runs --max-iter iterations and no final one")
    config = ClassConfig(k=args.k, refine=replace(config_from_args(args), final_iteration=False),
                         class_similarity=args.class_similarity, anneal_iterations=args.anneal_iterations,
                         min_class_fraction=args.min_class_fraction, skip_align=args.skip_align,
                         consensus_iterations=args.consensus_iterations)
    bars = ProgressBars()
    backend = backend_from_args(args)
    try:
        done = classify3d(args.particles, args.reference, args.out, k=args.k, config=config,
                          resume=args.resume, progress=bars, backend=backend,
                          skip_signal_test=args.skip_signal_test, solvent_mask=args.solvent_mask,
                          focus_mask=args.focus_mask,
                          phase_flipped=args.phase_flipped, ctf_premultiplied=args.ctf_premultiplied)
    finally:
        if backend is not None:
            backend.close()
    bars.close()
    counts = ", ".join(f"class {c + 1}: {n}" for c, n in enumerate(
        [int((done.classes == c + 1).sum()) for c in range(args.k)]))
    print(f"{args.out}: {done.state.iteration} iterations, {counts}; maps in {args.out}/class_NNN.mrc")
    return 0

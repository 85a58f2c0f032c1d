"""Make an initial map from the particles alone (no reference): minibatch EM with frequency marching.

Example usage:
  cryoalign abinitio --particles particles.star --out abinitio1 --diameter 160
  cryoalign abinitio --particles particles.star --out abinitio1 --continue
  cryoalign refine --particles particles.star --out run1 --diameter 160   # ab initio, then refine
  cryoalign abinitio --particles tomo/particles.star --out abinitio3d --diameter 150 --tilt-range=-60,60
  cryoalign abinitio --particles particles.star --out abinitio_k3 --k 3   # 3 classes, junk labelled

Random minibatches of particles are searched over the whole HEALPix grid against the
current map (posterior-weighted over their best poses) and blended into it, while the
resolution marches from --initial-resolution to --max-resolution and the minibatch grows;
several random starts are scored on held-out particles and the best goes on
(docs/refine.md). Subtomograms (rlnImageDimensionality 3) start from the average of randomly
rotated subtomograms and are searched with their wedges (rlnCtfImage, --tomograms or
--tilt-range, as `cryoalign sta`), with their own defaults (shown in each option's help).
Writes into DIR: initial_model.mrc (voxel size in the header),
map.mrc (latest), metrics.json, central_slices.png, abinitio_progress.png, run.log and
iterations/it_NNN/ checkpoints. The map's hand is arbitrary: projections cannot tell a map
from its mirror image (`cryoalign hand MAP --reference REF` decides it against a map of
known hand).

With --k K (2D particles), K classes are refined together from K random blobs: each
minibatch particle is searched against every class map and inserted into each with its
class posterior, the evidences tempered by a class similarity annealed from
--class-similarity to 0 so that no class takes all. At the end the held-out particles are
classified and each class is scored on its own: its share and a signal test of its
members against noise boxes; a class whose particles fit it no better than noise is
labelled JUNK. Writes class_NNN.mrc (each hand and frame its own), particles.star (every
particle in its most probable class: rlnClassNumber, rlnCryoalignClassProbabilityNNN, the
pose in that class, rlnCryoalignJunk 1 in a junk class), class_slices.png,
class_sizes.png, metrics.json ("classes": the held-out scores), report.html. Select the
classes with `cryoalign select --classes` or `--not-junk`, and give their maps to
`cryoalign classify3d --reference`.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_args(parser: argparse.ArgumentParser) -> None:
    from cryoalign.cli.sta import add_wedge_args
    from cryoalign.refinement.abinitio import AbinitioConfig
    from cryoalign.refinement.abinitio_classes import ClassAbinitioConfig
    d, t = AbinitioConfig(), AbinitioConfig.for_subtomograms()

    def default(name: str) -> str:
        """The default of a field, and the subtomograms' where it differs."""
        spa, sub = getattr(d, name), getattr(t, name)
        return f"{spa:g}" if spa == sub else f"{spa:g}; {sub:g} for subtomograms"

    parser.add_argument("--particles", type=Path, required=True,
                        help="RELION particles STAR (2D images, or subtomograms)")
    parser.add_argument("--out", type=Path, required=True, help="run folder")
    parser.add_argument("--continue", dest="resume", action="store_true",
                        help="resume the run in --out from its last finished iteration")
    parser.add_argument("--diameter", type=float, default=d.diameter_angstrom, metavar="ANGSTROM",
                        help="particle diameter for the mask and the angular step "
                             f"({d.diameter_angstrom:g})")
    parser.add_argument("--seed", type=int, default=d.seed, help=f"random seed, recorded ({d.seed})")
    parser.add_argument("--initial-resolution", type=float, default=None, metavar="ANGSTROM",
                        help=f"resolution of the starts ({default('initial_resolution_angstrom')})")
    parser.add_argument("--max-resolution", type=float, default=None, metavar="ANGSTROM",
                        help=f"the resolution the run marches to ({default('max_resolution_angstrom')})")
    parser.add_argument("--starts", type=int, default=None,
                        help=f"random starts, scored on held-out particles ({default('starts')})")
    parser.add_argument("--iterations", type=int, default=None,
                        help=f"iterations after the starts ({default('iterations')})")
    parser.add_argument("--ctf", action=argparse.BooleanOptionalAction, default=None,
                        help="use the 2D CTF (default: --ctf for images; subtomograms' Fourier "
                             "weights carry theirs)")
    parser.add_argument("--sym", default=d.symmetry, metavar="GROUP",
                        help="point group, RELION's names and axes (C1, Cn, Dn, T, O, I = I2, I1-I4; "
                             f"{d.symmetry}): the model comes out with its axes where refine --sym "
                             "expects them")
    parser.add_argument("--k", type=int, default=1,
                        help="classes (1; K > 1: multi-class ab initio, 2D particles only)")
    parser.add_argument("--class-similarity", type=float, default=None, metavar="S",
                        help="with --k: the first iteration's class similarity, annealed to 0 "
                             f"({ClassAbinitioConfig().class_similarity:g})")
    parser.add_argument("--threads", type=int, default=d.threads, help=f"insertion threads ({d.threads})")
    add_wedge_args(parser)


def main(args: argparse.Namespace) -> int:
    from cryoalign.cli.common import ProgressBars
    from cryoalign.cli.sta import tilts_from_args
    from cryoalign.runs.abinitio_run import abinitio, describe_signal
    chosen = {"initial_resolution_angstrom": args.initial_resolution,
              "max_resolution_angstrom": args.max_resolution, "starts": args.starts,
              "iterations": args.iterations, "apply_ctf": args.ctf,
              "class_similarity": args.class_similarity}
    bars = ProgressBars()
    result = abinitio(args.particles, args.out, resume=args.resume, progress=bars,
                      tilts=tilts_from_args(args), tilts_source=str(args.tomograms or "--tilt-range"),
                      diameter_angstrom=args.diameter, seed=args.seed, threads=args.threads,
                      symmetry=args.sym, k=args.k,
                      **{k: v for k, v in chosen.items() if v is not None})
    bars.close()
    if args.k > 1:
        from cryoalign.runs.class_abinitio_run import describe_classes
        print(f"{args.out}: {args.k} ab initio classes (low-passed to {result.resolution_angstrom:.1f} Å) in "
              f"{args.out}/class_NNN.mrc; particles in {args.out / 'particles.star'}")
        for line in describe_classes(result.scores):
            print("  " + line)
        return 0
    print(f"{args.out}: initial model (start {result.chosen_start} of {result.config.starts}, "
          f"low-passed to {result.resolution_angstrom:.1f} Å) in {args.out / 'initial_model.mrc'}; "
          f"{describe_signal(result.signal)}")
    return 0

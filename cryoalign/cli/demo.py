"""The main job on shipped data: a mixture of two CFTR states with junk, particles alone in,
each state's map out, compared with its truth.
Example usage:
  cryoalign demo                      # writes ./cryoalign-demo/ (about 2-3 min on 2 cores)
  cryoalign demo --out /tmp/demo --n 800 --snr 0.05
  cryoalign demo --single             # one state, refined from the truth low-passed to 40 Å

Simulates (from the maps shipped in the package: CFTR, PDB 6MSM, and a second conformation
with NBD2 turned 25°) --n particles of each state plus --junk noise boxes and --junk images
of a smaller protein (NBD1 alone) at the same noise, with CTFs and origins: particles.star
(the truth), picked.star (no poses, as a picker hands them over), truth_001.mrc,
truth_002.mrc, gallery.png. Then `cryoalign classify3d --k 2` on picked.star with no
reference (an ab initio map, a consensus refinement with the junk test, the two classes at
its poses; run folder classify3d/, with its report.html) and scores it against the truth:
the share of the good particles in their state's class, the junk flagged, and each class
map's FSC against its state's true map after aligning its frame and hand
(classify3d/evaluation.json).

--single runs the earlier demo instead: --n particles of one state (1000), the reconstruction
from the true poses (reconstruction.mrc and its half maps: the oracle any pose estimate is
measured against, fsc.csv / fsc.png), then a refinement of picked.star from the truth
low-passed to 40 Å (start40.mrc; run folder refine/) evaluated against the truth
(refine/evaluation.json); --no-refine stops after the true-pose reconstruction.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("cryoalign-demo"),
                        help="output folder (./cryoalign-demo)")
    parser.add_argument("--single", action="store_true",
                        help="one state, refined from the truth low-passed to 40 Å (the earlier demo)")
    parser.add_argument("--n", type=int, default=None,
                        help="particles of each state (500; --single: 1000)")
    parser.add_argument("--junk", type=int, default=100,
                        help="noise boxes, and as many images of the junk protein (100)")
    parser.add_argument("--snr", type=float, default=0.1, help="signal-to-noise ratio (0.1)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (0)")
    parser.add_argument("--max-iter", type=int, default=None,
                        help="class iterations (8; --single: refinement iterations at most, 6)")
    parser.add_argument("--threads", type=int, default=2, help="threads (2)")
    parser.add_argument("--no-refine", action="store_true",
                        help="--single: stop after the reconstruction from the true poses")


def main(args: argparse.Namespace) -> int:
    from cryoalign.io.errors import InputError
    if args.n is not None and args.n < 1:
        raise InputError(f"--n {args.n}: expected at least 1 particle per state")
    if not args.single:
        if args.no_refine:
            raise InputError("--no-refine goes with --single")
        return mixture_demo(args)
    return single_state_demo(args)


def mixture_demo(args: argparse.Namespace) -> int:
    """Two states with junk, classified without a reference, scored against the truth."""
    import shutil

    import numpy as np

    from cryoalign.cli.common import ProgressBars, save_figure
    from cryoalign.density.phantom import JUNK_PROTEIN_FILE, SECOND_STATE_FILE, load_phantom
    from cryoalign.io.relion import load_particle_images, read_particles
    from cryoalign.io.rundir import write_json
    from cryoalign.plotting.gallery import image_gallery
    from cryoalign.runs.class_truth import classification_against_truth
    from cryoalign.runs.classify3d_run import classify3d
    from cryoalign.runs.datasets import PICKED_STAR
    from cryoalign.runs.mixture_dataset import write_mixture_dataset
    from cryoalign.simulate.mixture import JUNK_KIND, TRUE_STATE, MixtureConfig
    from cryoalign.simulate.particles2d import SPAConfig
    n = 500 if args.n is None else args.n
    (a, pixel), (b, _) = load_phantom(), load_phantom(SECOND_STATE_FILE)
    junk = load_phantom(JUNK_PROTEIN_FILE)[0]
    mixture = MixtureConfig((n, n), args.junk, args.junk)
    args.out.mkdir(parents=True, exist_ok=True)
    write_mixture_dataset(args.out, [a, b], pixel, mixture,
                          SPAConfig(n_particles=mixture.total, snr=args.snr, seed=args.seed), junk,
                          ["shipped phantom: CFTR, PDB 6MSM (64 px, 3 Å/px)",
                           "shipped: CFTR with NBD2 (A:1202-1450) turned 25°"],
                          "shipped: NBD1 (A:389-645) of CFTR alone")
    truth = read_particles(args.out / "particles.star")
    state, kind = truth.extra[TRUE_STATE].astype(int), truth.extra[JUNK_KIND].astype(str)
    shown = np.concatenate([np.flatnonzero(state == s)[:2] for s in (1, 2)]
                           + [np.flatnonzero(kind == k)[:2] for k in ("noise", "protein")])
    names = {"noise": "noise box", "protein": "junk protein"}
    titles = [f"#{i + 1} {names.get(kind[i], f'state {state[i]}')}" for i in shown]
    save_figure(image_gallery(load_particle_images(truth, shown), titles,
                              suptitle=f"the demo mixture at SNR {args.snr}"), args.out / "gallery.png")
    run = args.out / "classify3d"
    if (run / "run.json").exists():
        print(f"  replacing the previous demo classification in {run}")
        shutil.rmtree(run)
    bars = ProgressBars()
    classify3d(args.out / PICKED_STAR, None, run, k=2, seed=args.seed, threads=args.threads,
               max_iter=8 if args.max_iter is None else args.max_iter, progress=bars)
    bars.close()
    report = classification_against_truth(args.out, run)
    write_json(run / "evaluation.json", report)
    print(f"cryoalign demo: {2 * n} particles of 2 states + {args.junk} noise boxes + {args.junk} images of "
          f"a smaller protein, 64 px, {pixel:g} Å/px, SNR {args.snr}, seed {args.seed}; no reference")
    print(f"  {100 * report['accuracy']:.1f}% of the good particles in their state's class; junk flagged: "
          f"{100 * report['junk']['noise']:.1f}% of the noise boxes, {100 * report['junk']['protein']:.1f}% "
          f"of the junk protein, {100 * report['junk']['good_flagged']:.1f}% of the good particles")
    for s in (1, 2):
        if f"state{s}_class" in report:
            print(f"  state {s}: class {report[f'state{s}_class']}, FSC vs its truth 0.5 at "
                  f"{report[f'state{s}_fsc05_angstrom']:.1f} Å (after aligning frame and hand)")
    for name in ("particles.star", "picked.star", "truth_001.mrc", "truth_002.mrc", "gallery.png",
                 "classify3d/class_001.mrc", "classify3d/class_002.mrc", "classify3d/particles.star",
                 "classify3d/report.html", "classify3d/evaluation.json"):
        print(f"  {args.out / name}")
    return 0


def single_state_demo(args: argparse.Namespace) -> int:
    """One state: the true-pose reconstruction, then a refinement from the truth at 40 Å."""
    import numpy as np

    from cryoalign.cli.common import ProgressBars, save_figure
    from cryoalign.density.phantom import load_phantom
    from cryoalign.io.fsc_table import write_fsc_csv
    from cryoalign.io.mrc import write_map
    from cryoalign.io.relion import load_particle_images, read_particles
    from cryoalign.plotting.fsc import fsc_figure
    from cryoalign.plotting.gallery import image_gallery
    from cryoalign.reconstruct.pipeline import reconstruct_particles
    from cryoalign.runs.datasets import write_spa_dataset
    from cryoalign.simulate.particles2d import SPAConfig, clean_images
    from cryoalign.validate.fsc import fsc
    volume, pixel = load_phantom()
    config = SPAConfig(n_particles=1000 if args.n is None else args.n, snr=args.snr, seed=args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    write_map(args.out / "truth.mrc", volume, pixel)
    record = write_spa_dataset(args.out, volume, pixel, config,
                               map_source="shipped phantom: CFTR, PDB 6MSM (64 px, 3 Å/px)")
    particles = read_particles(args.out / "particles.star")
    shown = np.arange(min(8, len(particles)))
    noisy = load_particle_images(particles, shown)
    clean = clean_images(volume, particles.take(shown))
    titles = [f"#{i + 1} rot {e[0]:.0f} tilt {e[1]:.0f} psi {e[2]:.0f}"
              for i, e in zip(shown, particles.euler_deg[shown])]
    fig = image_gallery(np.concatenate([clean, noisy]), titles + [f"#{i + 1} noisy" for i in shown],
                        suptitle=f"CFTR (6MSM): noise-free (top) and SNR {args.snr} (bottom)")
    save_figure(fig, args.out / "gallery.png")
    bars = ProgressBars()
    result = reconstruct_particles(particles, lambda i: load_particle_images(particles, i),
                                   progress=bars("true-pose reconstruction", len(particles)))
    bars.close()
    write_map(args.out / "reconstruction.mrc", result.full, pixel)
    write_map(args.out / "reconstruction_half1.mrc", result.half1, pixel)
    write_map(args.out / "reconstruction_half2.mrc", result.half2, pixel)
    curves = {"map vs truth": fsc(result.full, volume, pixel), "half maps": result.half_fsc}
    write_fsc_csv(args.out / "fsc.csv", curves)
    save_figure(fsc_figure(curves, title="reconstruction from the true poses"),
                args.out / "fsc.png")
    print(f"cryoalign demo: {record['n_particles']} particles, {record['box_size']} px, "
          f"{pixel:g} Å/px, SNR {args.snr}, seed {args.seed}")
    print(f"  true-pose reconstruction: FSC vs truth 0.5 at "
          f"{curves['map vs truth'].resolution_angstrom(0.5):.1f} Å, half maps 0.143 at "
          f"{result.half_fsc.resolution_angstrom(0.143):.1f} Å")
    names = ["particles.star", "particles.mrcs", "simulation.json", "truth.mrc", "gallery.png",
             "reconstruction.mrc", "fsc.csv", "fsc.png"]
    if not args.no_refine:
        names += refine_and_evaluate(args, volume, pixel, particles)
    for name in names:
        print(f"  {args.out / name}")
    return 0


def refine_and_evaluate(args: argparse.Namespace, volume, pixel: float, truth) -> list[str]:
    """Refine the demo particles from the 40-Å-filtered truth; print and save the errors."""
    import shutil

    from cryoalign.cli.common import ProgressBars
    from cryoalign.fourier.filters import lowpass
    from cryoalign.io.mrc import write_map
    from cryoalign.io.rundir import write_json
    from cryoalign.runs.datasets import PICKED_STAR
    from cryoalign.runs.evaluation import evaluate_run
    from cryoalign.runs.refine_run import refine

    write_map(args.out / "start40.mrc", lowpass(volume, 40.0, pixel), pixel)
    run = args.out / "refine"
    if (run / "run.json").exists():
        print(f"  replacing the previous demo refinement in {run}")
        shutil.rmtree(run)
    bars = ProgressBars()
    result = refine(args.out / PICKED_STAR, args.out / "start40.mrc", run,
                    max_iter=6 if args.max_iter is None else args.max_iter,
                    seed=args.seed, threads=args.threads, progress=bars)
    bars.close()
    summary = evaluate_run(result, truth, volume).summary
    write_json(run / "evaluation.json", summary)
    print(f"  refinement ({result.iterations} iterations): median angular error "
          f"{summary['median_angular_error_deg']:.2f}° (90th percentile "
          f"{summary['p90_angular_error_deg']:.2f}°), median origin error "
          f"{summary['median_shift_error_angstrom']:.2f} Å, FSC vs truth 0.5 at "
          f"{summary['fsc_truth_0.5_angstrom']:.1f} Å, half maps 0.143 at "
          f"{summary['half_map_fsc_0.143_angstrom']:.1f} Å")
    return ["start40.mrc", "refine/map.mrc", "refine/particles.star", "refine/evaluation.json"]

"""Simulate a small dataset from the shipped CFTR phantom, refine it, compare with the truth.
Example usage:
  cryoalign demo                      # writes ./cryoalign-demo/
  cryoalign demo --out /tmp/demo --n 500 --snr 0.05

Writes particles.mrcs, particles.star (true poses, RELION 3.1), picked.star (the same
particles without angles or origins, as a picker hands them over), simulation.json, the
phantom map (truth.mrc), gallery.png (noise-free projections above their noisy
particles), the reconstruction from the true poses (reconstruction.mrc and its half
maps: the oracle any pose estimate is measured against) and fsc.csv / fsc.png (half-map
FSC and FSC against the truth), then refines the picked particles from the truth low-passed
to 40 Å (start40.mrc; run folder refine/, as `cryoalign refine` writes it) and evaluates
the refined poses and map against the truth (refine/evaluation.json). --no-refine stops
after the true-pose reconstruction.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("cryoalign-demo"),
                        help="output folder (./cryoalign-demo)")
    parser.add_argument("--n", type=int, default=1000, help="number of particles (1000)")
    parser.add_argument("--snr", type=float, default=0.1, help="signal-to-noise ratio (0.1)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (0)")
    parser.add_argument("--max-iter", type=int, default=6, help="refinement iterations at most (6)")
    parser.add_argument("--threads", type=int, default=2, help="insertion threads (2)")
    parser.add_argument("--no-refine", action="store_true",
                        help="stop after the reconstruction from the true poses")


def main(args: argparse.Namespace) -> int:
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
    config = SPAConfig(n_particles=args.n, snr=args.snr, seed=args.seed)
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
    result = refine(args.out / PICKED_STAR, args.out / "start40.mrc", run, max_iter=args.max_iter,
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

"""2D classification benchmark (issue #34, criteria 6 and 8): ``cryoalign classify2d --k 50`` on
10,000 simulated particles at 64 px, SNR 0.05 (the shipped 6msm phantom, 9,000 particles,
plus 500 noise boxes and 500 images of another, smaller protein at the same noise:
``cryoalign simulate mixture``), wall time and peak RSS of the whole run, its GEMM rate
against the BLAS peak measured in the same run, and the share of the junk held by classes
that are mostly junk; RELION 3.1 Class2D (same flags as the anchors) beside it, on a
subset and fewer iterations when asked (a bound, printed as such).

Usage:
  python benchmarks/bench_classify2d.py [--work DIR] [--threads 2] [--relion-n 1000 --relion-iter 2]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from measure import cryoalign_env, gemm_gflops, run_measured  # noqa: E402


def gemm_flop(metrics: dict, n: int, k: int, box: int, psi_step: float, offset_range: float,
              offset_step: float) -> float:
    """FLOP of the coarse-grid GEMMs of the run (cross and norms terms), from its radii."""
    from cryoalign.align.scoring import frequency_set
    from cryoalign.align.search import shift_grid
    s = len(shift_grid(offset_range, 2 * offset_step))
    r = int(np.ceil(360.0 / psi_step - 1e-9))
    r = (r + r % 2) // 2
    total = 0.0
    for h in metrics["iterations"]:
        p = len(frequency_set(box, h["scored_radius_shells"]).flat_index)
        total += 2.0 * k * r * n * (s * 2 * p + p)
    return total


def junk_share(classes: np.ndarray, junk: np.ndarray) -> tuple[float, int]:
    """The fraction of the junk in classes whose members are mostly (> 50%) junk, and how
    many such classes."""
    mostly = [c for c in np.unique(classes) if junk[classes == c].mean() > 0.5]
    held = np.isin(classes, mostly) & junk
    return float(held.sum() / max(junk.sum(), 1)), len(mostly)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_classify2d"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--k", type=int, default=50)
    ap.add_argument("--iter", type=int, default=25)
    ap.add_argument("--relion-n", type=int, default=1000, help="RELION's subset (0: skip)")
    ap.add_argument("--relion-iter", type=int, default=2)
    args = ap.parse_args()
    from cryoalign.io.relion import read_particles, write_particles
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    env = cryoalign_env(ROOT, args.threads)
    env.update(OMP_NUM_THREADS=str(args.threads), OPENBLAS_NUM_THREADS=str(args.threads),
               MKL_NUM_THREADS=str(args.threads))
    cli = [sys.executable, "-m", "cryoalign.cli.main", "-q"]
    phantom = ROOT / "cryoalign" / "data" / "6msm_64px_3A.mrc"
    if not (work / "mix" / "particles.star").exists():
        wall, _ = run_measured(cli + ["simulate", "mixture", "--map", str(phantom), "--n", "9000",
                                      "--junk-noise", "500", "--junk-protein", "500", "--snr", "0.05",
                                      "--out", "mix", "--seed", "1"], work, env)
        print(f"simulated 10,000 particles in {wall:.0f} s")
    peak = gemm_gflops()
    out = work / "c2d"
    if not (out / "gallery.png").exists():
        wall, rss = run_measured(cli + ["classify2d", "--particles", "mix/picked.star", "--k", str(args.k),
                                        "--out", "c2d", "--max-iter", str(args.iter), "--diameter", "170",
                                        "--threads", str(args.threads)], work, env)
        (work / "c2d_measured.json").write_text(json.dumps({"wall_s": wall, "peak_rss_mib": rss}))
    measured = json.loads((work / "c2d_measured.json").read_text())
    metrics = json.loads((out / "metrics.json").read_text())
    flop = gemm_flop(metrics, 10000, args.k, 64, 6.0, 5.0, 1.0)
    seconds = [h["seconds"] for h in metrics["iterations"]]
    truth = read_particles(work / "mix" / "particles.star")
    found = read_particles(out / "particles.star")
    junk = np.asarray(truth.extra["rlnCryoalignTrueState"]).astype(int) == 0
    kinds = np.asarray(truth.extra["rlnCryoalignJunkKind"]).astype(str)
    classes = np.asarray(found.extra["rlnClassNumber"]).astype(int)
    share, n_junk_classes = junk_share(classes, junk)
    print(f"cryoalign classify2d K={args.k}, 10,000 particles (9,000 6msm + 500 noise + 500 protein), "
          f"64 px, SNR 0.05, {args.iter} iterations, {args.threads} threads:")
    print(f"  wall {measured['wall_s']:.0f} s (whole run), peak RSS {measured['peak_rss_mib']:.0f} MiB, "
          f"iterations {np.median(seconds):.1f} s median ({min(seconds):.1f}-{max(seconds):.1f})")
    rate = flop / measured["wall_s"] / 1e9
    print(f"  coarse-grid GEMMs {flop / 1e9:.0f} GFLOP = {rate:.1f} GFLOP/s over the wall time, "
          f" {100 * rate / peak:.0f}% of this run's sgemm peak "
          f"{peak:.1f} GFLOP/s")
    mostly = [c for c in np.unique(classes) if junk[classes == c].mean() > 0.5]
    per_kind = {kind: 100 * np.mean(np.isin(classes[kinds == kind], mostly)) for kind in ("noise", "protein")}
    print(f"  junk: {100 * share:.1f}% of the 1,000 junk images in the {n_junk_classes} classes that are "
          f"> 50% junk (noise boxes {per_kind['noise']:.1f}%, protein {per_kind['protein']:.1f}%); good "
          f"particles in those classes: {100 * np.mean(np.isin(classes[~junk], mostly)):.1f}%")
    print(f"  gallery: {out / 'gallery.png'}")
    if args.relion_n:
        sub = work / "relion_subset.star"
        picked = read_particles(work / "mix" / "picked.star")
        rows = np.random.default_rng(0).choice(len(picked), args.relion_n, replace=False)
        write_particles(sub, picked.take(np.sort(rows)), project=work)
        (work / "relion").mkdir(exist_ok=True)
        cmd = ["relion_refine", "--i", sub.name, "--o", "relion/run", "--K", str(args.k), "--iter",
               str(args.relion_iter), "--tau2_fudge", "2", "--particle_diameter", "170", "--psi_step", "6",
               "--offset_range", "5", "--offset_step", "1", "--ctf", "--zero_mask", "--flatten_solvent",
               "--norm", "--scale", "--j", str(args.threads), "--dont_combine_weights_via_disc",
               "--pool", "30", "--oversampling", "1"]
        wall, rss = run_measured(cmd, work, dict(os.environ))
        per = wall / args.relion_iter
        print(f"RELION 3.1 relion_refine Class2D K={args.k} on {args.relion_n} of the particles, "
              f"{args.relion_iter} iterations, --j {args.threads}: {wall:.0f} s ({per:.0f} s per iteration, "
              f"peak RSS {rss:.0f} MiB); scaled linearly to 10,000 particles x {args.iter} iterations: "
              f"~{per * 10000 / args.relion_n * args.iter / 60:.0f} min (a bound from a subset)")


if __name__ == "__main__":
    main()

"""Refinement accuracy and speed: cryoalign refine vs RELION 3.1 auto-refine, same data.

Run from the repository root (RELION 3.1 and mpirun on PATH):

    python benchmarks/bench_refine.py [--n 5000] [--snr 0.05] [--box 64] [--work DIR] [--skip-relion]
        [--structure cftr|blobs] [--no-reference]

It simulates the issue's dataset from the shipped CFTR map (64 px, 3 Å/px, defocus
1-3 µm, origins up to ±3 px, SNR 0.05), writes the truth low-passed to 40 Å as the start,
(``--box D``: the map made from the atomic model ``synthetic/6msm.pdb`` in the same 192-Å
box at ``192/D`` Å/px, origins, both programs' origin searches scaled by ``D/64``;
``--structure blobs``: a second structure, ``measure.blob_structure``, at 64 px) and runs,
each in its own process (wall time and peak RSS from ``os.wait4``; RELION's
MPI ranks are summed):

- the oracle: ``cryoalign reconstruct`` from the true poses;
- ``cryoalign refine``, and with ``--no-reference`` also ``cryoalign refine`` given no
  reference (its ab initio start; scored allowing the hand flip);
- ``relion_refine_mpi --auto_refine --split_random_halves`` (3 ranks: leader + 2 halves,
  1 thread each, ``--ini_high 40``, HEALPix order 2 start, local searches from order 4).

Then it prints one table: wall time, peak memory, median / 90th-percentile angular error
(geodesic, after the best global rotation), FSC-vs-truth resolution at 0.5 and the
half-map FSC at 0.143. The E-step throughput of cryoalign (scores per second) and the
machine's sgemm rate measured in the same run are printed below it, and then (unless
``--skip-bounds``) the gap to the perfect-reference and half-oracle bounds
(``bench_bound.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

import mrcfile
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from measure import (  # noqa: E402
    LAST_CPU_SECONDS,
    gemm_gflops,
    picked_star,
    run_measured,
    simulate_spa,
    spa_workspace,
)

from cryoalign.io.mrc import read_map  # noqa: E402
from cryoalign.io.relion import read_particles  # noqa: E402
from cryoalign.io.rundir import read_metrics  # noqa: E402
from cryoalign.refinement.schedule import gold_standard_resolution  # noqa: E402
from cryoalign.validate.fsc import fsc  # noqa: E402
from cryoalign.validate.poses import evaluate_poses  # noqa: E402


def relion_command(diameter: float, scale: float = 1.0) -> list[str]:
    """RELION 3.1 auto-refine with gold-standard halves, as a user would run it; run in the
    dataset's folder (RELION resolves image names against the working directory). ``scale``:
    the box over 64 px, which scales the origin search (pixels)."""
    return ["mpirun", "--allow-run-as-root", "--oversubscribe", "-n", "3", "relion_refine_mpi",
            "--o", "../relion/run", "--auto_refine", "--split_random_halves",
            "--i", "particles.star", "--ref", "../start40.mrc", "--ini_high", "40",
            "--firstiter_cc", "--dont_combine_weights_via_disc", "--pool", "30", "--pad", "2",
            "--ctf", "--particle_diameter", str(diameter), "--flatten_solvent", "--zero_mask",
            "--oversampling", "1", "--healpix_order", "2", "--auto_local_healpix_order", "4",
            "--offset_range", f"{5 * scale:g}", "--offset_step", f"{2 * scale:g}", "--sym", "C1",
            "--low_resol_join_halves", "40", "--norm", "--scale", "--j", "1"]


def model_map(work: Path, box: int) -> tuple[np.ndarray, float]:
    """The CFTR map made from ``synthetic/6msm.pdb`` in the 192-Å box at ``box`` px as
    ``truth.mrc``, and it low-passed to 40 Å as ``start40.mrc``; returns (map, Å/px)."""
    from cryoalign.density.atomic import density_from_model
    from cryoalign.fourier.filters import lowpass
    from cryoalign.io.mrc import write_map
    pixel = 192.0 / box
    volume = density_from_model(ROOT / "synthetic" / "6msm.pdb", box, pixel)
    write_map(work / "truth.mrc", volume, pixel)
    write_map(work / "start40.mrc", lowpass(volume, 40.0, pixel), pixel)
    return volume, pixel


def summarise(label, wall, rss, star, mapfile, truth, volume, pixel, half_res=None, allow_flip=False):
    row = {"run": label, "wall_s": wall, "cpu_s": LAST_CPU_SECONDS[0], "peak_rss_mib": rss}
    if star is not None:
        row.update(evaluate_poses(read_particles(star), truth, allow_flip=allow_flip).summary())
    row["fsc_truth_0.5_angstrom"] = fsc(mrcfile.read(mapfile), volume, pixel).resolution_angstrom(0.5)
    row["half_map_fsc_0.143_angstrom"] = half_res
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=5000)
    ap.add_argument("--snr", type=float, default=0.05)
    ap.add_argument("--diameter", type=float, default=160.0)
    ap.add_argument("--work", type=Path, default=None, help="keep the runs here (default: temp)")
    ap.add_argument("--skip-relion", action="store_true")
    ap.add_argument("--relion-timeout", type=float, default=None, metavar="SECONDS",
                    help="stop RELION after this long and report its last finished iteration")
    ap.add_argument("--refine-args", default="--threads 2", help="extra cryoalign refine options")
    ap.add_argument("--relion-simulated", action="store_true",
                    help="also refine particles made by relion_project (same poses, CTFs and "
                         "noise sigma) with cryoalign")
    ap.add_argument("--box", type=int, default=64, help="box size in pixels (64: the shipped map)")
    ap.add_argument("--structure", choices=("cftr", "blobs"), default="cftr",
                    help="the shipped CFTR map, or a second structure of Gaussian blobs (64 px only)")
    ap.add_argument("--no-reference", action="store_true",
                    help="also refine without a reference (refine's ab initio start)")
    ap.add_argument("--skip-bounds", action="store_true",
                    help="do not search the perfect-reference and half-oracle bounds (bench_bound.py)")
    args = ap.parse_args()
    if args.structure != "cftr" and args.box != 64:
        ap.error("--structure blobs is made at 64 px only")
    work, cli, env = spa_workspace(args.work, "bench_refine_", ROOT, args.structure)
    volume, pixel = read_map(work / "truth.mrc")
    scale = args.box / 64
    if args.box != 64:
        volume, pixel = model_map(work, args.box)
        args.refine_args += f" --shift-range {4 * scale:g} --shift-step {scale:g}"
    simulate_spa(work, "sim", args.n, args.snr, cli, env, max_shift_px=3 * scale)
    truth = read_particles(work / "sim" / "particles.star")
    rows = []
    wall, rss = run_measured(cli + ["reconstruct", "--particles", "sim/particles.star", "--out",
                                    "oracle/map.mrc", "--mask-diameter", str(args.diameter),
                                    "--threads", "2"], work, env)
    oracle = json.loads((work / "oracle" / "map.json").read_text())
    rows.append(summarise("oracle (true poses)", wall, rss, None, work / "oracle" / "map.mrc",
                          truth, volume, pixel, oracle["half_map_resolution_0.143_angstrom"]))
    shutil.rmtree(work / "ours", ignore_errors=True)
    before = gemm_gflops()          # the VM's speed may change during the run: measured on both sides
    picked_star(work / "sim")                   # no true origins or angles given to the run
    wall, rss = run_measured(cli + ["refine", "--particles", "sim/picked.star", "--reference",
                                    "start40.mrc", "--out", "ours", "--diameter", str(args.diameter)]
                             + args.refine_args.split(), work, env)
    after = gemm_gflops()
    metrics = read_metrics(work / "ours" / "metrics.json")[1]
    rows.append(summarise("cryoalign refine", wall, rss, work / "ours" / "particles.star",
                          work / "ours" / "map.mrc", truth, volume, pixel,
                          gold_standard_resolution(metrics)))
    if args.no_reference:
        rows += refine_without_reference(work, cli, env, args, truth, volume, pixel)
    if args.relion_simulated:
        rows.append(refine_relion_project_particles(work, cli, env, args, truth, volume, pixel))
    if not args.skip_relion:
        shutil.rmtree(work / "relion", ignore_errors=True)
        (work / "relion").mkdir()
        try:
            wall, rss = run_measured(relion_command(args.diameter, scale), work / "sim",
                                     timeout=args.relion_timeout)
            rows.append(summarise("RELION 3.1 auto-refine", wall, rss, work / "relion" / "run_data.star",
                                  work / "relion" / "run_class001.mrc", truth, volume, pixel,
                                  relion_resolution(work / "relion" / "run_model.star")))
        except TimeoutError:
            rows.append(relion_unfinished(work / "relion", args.relion_timeout, truth, volume, pixel))
        print_relion_iterations(work / "relion", truth)
    print(f"# refinement benchmark: {args.n} particles, {args.box} px, {pixel:.3g} Å/px, SNR {args.snr}, "
          f"CTF 1-3 µm, origins ±{3 * scale:g} px, start = truth low-passed to 40 Å; {os.cpu_count()} cores")
    cols = ["wall_s", "cpu_s", "peak_rss_mib", "median_angular_error_deg", "p90_angular_error_deg",
            "fsc_truth_0.5_angstrom", "half_map_fsc_0.143_angstrom"]
    print(f"{'run':<26}" + "".join(f"{c:>16}" for c in ["wall s", "CPU s", "peak MiB", "median err°",
                                                         "p90 err°", "FSC0.5 truth Å", "half 0.143 Å"]))
    for r in rows:
        print(f"{r['run']:<26}" + "".join(f"{r.get(c) if r.get(c) is not None else float('nan'):>16.2f}"
                                         for c in cols))
    ours = rows[1]
    relion = [r for r in rows if r["run"].startswith("RELION")]
    if relion:
        print(f"speed-up cryoalign vs RELION (wall): {relion[0]['wall_s'] / ours['wall_s']:.2f}x")
    scores = sum(h.scores_evaluated for h in metrics)
    estep = sum(h.estep_seconds for h in metrics)
    gflops = sum(h.estep_flop for h in metrics) / estep / 1e9
    peak = 0.5 * (before + after)
    print(f"cryoalign E-step: {scores:.3g} particle x orientation x shift scores in {estep:.1f} s = "
          f"{scores / estep:.3g} scores/s; {gflops:.2f} GFLOP/s in GEMMs = {100 * gflops / peak:.0f}% "
          f"of this machine's sgemm, {before:.1f} GFLOP/s before the run and {after:.1f} after")
    if not args.skip_bounds:
        from bench_bound import bounds, print_rows
        found = bounds(work / "sim" / "particles.star", work / "truth.mrc", args.diameter)
        print("bounds, with refine's own search against fixed references (bench_bound.py):")
        for row in rows[1:]:
            if row["run"].startswith("cryoalign"):
                print_rows(found, {"bound": row["run"], **row})
        rows += [{"run": r["bound"], **r} for r in found]
    (work / "bench_refine.json").write_text(json.dumps(rows, indent=2, default=float) + "\n")
    print(f"runs kept in {work}")


def refine_without_reference(work: Path, cli, env, args, truth, volume, pixel) -> list[dict]:
    """``cryoalign refine`` given no reference, as a row (scored allowing the hand flip), or
    none if it refused (the two halves' ab initio maps disagree), printing its reason."""
    shutil.rmtree(work / "ours_noref", ignore_errors=True)
    try:
        wall, rss = run_measured(cli + ["refine", "--particles", "sim/picked.star", "--out", "ours_noref",
                                        "--diameter", str(args.diameter)] + args.refine_args.split(),
                                 work, env)
    except RuntimeError as refused:
        print(f"cryoalign refine without a reference refused: {str(refused).split('error: ')[-1].strip()}")
        return []
    return [summarise("cryoalign, no reference", wall, rss, work / "ours_noref" / "particles.star",
                      work / "ours_noref" / "map.mrc", truth, volume, pixel,
                      gold_standard_resolution(read_metrics(work / "ours_noref" / "metrics.json")[1]),
                      allow_flip=True)]


def refine_relion_project_particles(work: Path, cli, env, args, truth, volume, pixel) -> dict:
    """``relion_project --ang --ctf --add_noise`` on the same poses, CTFs and noise sigma,
    then ``cryoalign refine`` straight from RELION's STAR file."""
    sigma = json.loads((work / "sim" / "simulation.json").read_text())["noise_sigma"]
    folder = work / "relion_sim"
    folder.mkdir(exist_ok=True)
    run_measured(["relion_project", "--i", "../truth.mrc", "--o", "proj", "--ang",
                  "../sim/particles.star", "--ctf", "--add_noise", "--white_noise", f"{sigma:.6g}"],
                 folder)
    shutil.rmtree(work / "ours_relion_data", ignore_errors=True)
    wall, rss = run_measured(cli + ["refine", "--particles", "relion_sim/proj.star", "--reference",
                                    "start40.mrc", "--out", "ours_relion_data", "--diameter",
                                    str(args.diameter)] + args.refine_args.split(), work, env)
    metrics = read_metrics(work / "ours_relion_data" / "metrics.json")[1]
    return summarise("cryoalign on relion_project", wall, rss,
                     work / "ours_relion_data" / "particles.star",
                     work / "ours_relion_data" / "map.mrc", truth, volume, pixel,
                     gold_standard_resolution(metrics))


def relion_unfinished(folder: Path, wall: float, truth, volume, pixel) -> dict:
    """The row of a RELION run stopped early: its last finished iteration's poses and the
    average of its two half maps."""
    last = sorted(folder.glob("run_it*_data.star"))[-1]
    it = last.name.split("_")[1]
    halves = [mrcfile.read(folder / f"run_{it}_half{h}_class001.mrc") for h in (1, 2)]
    mrcfile.new(folder / f"run_{it}_halves_average.mrc", data=(halves[0] + halves[1]) / 2,
                overwrite=True).close()
    return summarise(f"RELION 3.1 (stopped, {it})", wall, float("nan"), last,
                     folder / f"run_{it}_halves_average.mrc", truth, volume, pixel,
                     relion_resolution(folder / f"run_{it}_half1_model.star"))


def print_relion_iterations(folder: Path, truth) -> None:
    """Each finished RELION iteration: when it was written (s after iteration 0's files),
    its half-map resolution and the median angular error of its poses."""
    files = sorted(folder.glob("run_it*_optimiser.star"))
    if not files:
        return
    start = files[0].stat().st_mtime
    for f in files[1:]:
        it = f.name.split("_")[1]
        errors = evaluate_poses(read_particles(folder / f"run_{it}_data.star"), truth).summary()
        print(f"RELION {it}: written at {f.stat().st_mtime - start:7.0f} s, resolution "
              f"{relion_resolution(folder / f'run_{it}_half1_model.star'):.2f} Å, median error "
              f"{errors['median_angular_error_deg']:.2f}°")


def relion_resolution(model_star: Path) -> float | None:
    """``_rlnCurrentResolution`` of RELION's final model STAR."""
    from cryoalign.io.star import read_star
    if not model_star.exists():
        return None
    blocks = read_star(model_star)
    general = blocks.get("model_general")
    return float(np.asarray(general["rlnCurrentResolution"])[0]) if general is not None else None


if __name__ == "__main__":
    main()

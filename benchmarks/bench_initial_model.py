"""Initial models side by side: RELION 3.1's SGD (`relion_refine --sgd --denovo_3dref`) and
`cryoalign abinitio` on the same particles, then `cryoalign refine` from each.

Run from the repository root:

    python benchmarks/bench_initial_model.py [--n 1000] [--relion-timeout SECONDS] [--work DIR]

The particles are the refinement benchmark's (the shipped CFTR map, 64 px, 3 Å/px, SNR
0.05, CTF 1-3 µm, origins ±3 px, simulation seed 42). RELION runs with the settings of its
GUI's "3D initial model" job (50 + 200 + 50 SGD iterations, mini-batches 100 -> 500,
35 -> 15 Å, HEALPix order 1 with oversampling 1, offsets 6 px in steps of 2, flattened
solvent, 2 threads) in the dataset's folder. A run stopped by ``--relion-timeout`` is
reported as such, from the last model it wrote (every 10 iterations): a bound, not its
result. Each initial model is aligned onto the truth (rotation, shift and hand) for its
FSC 0.5; then `cryoalign refine --reference MODEL` (which low-passes it to 40 Å) and
`cryoalign refine` without a reference (its own ab initio stage) run with the defaults,
and their poses are scored against the true ones with either hand
(`cryoalign.runs.evaluation.evaluate_run(..., allow_flip=True)`). Wall time, CPU time
(user + system of the process and its children) and peak RSS per step.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from measure import LAST_CPU_SECONDS, run_measured, simulate_spa, spa_workspace  # noqa: E402

from cryoalign.io.mrc import read_map  # noqa: E402
from cryoalign.runs.evaluation import aligned_to, evaluate_run  # noqa: E402
from cryoalign.validate.fsc import fsc  # noqa: E402


def relion_sgd_command(diameter: float) -> list[str]:
    """RELION 3.1's "3D initial model" job with its GUI defaults, run in the dataset's folder."""
    return ["relion_refine", "--o", "../relion_sgd/run", "--sgd", "--denovo_3dref",
            "--i", "particles.star", "--ctf", "--K", "1", "--sym", "C1",
            "--sgd_ini_iter", "50", "--sgd_inbetween_iter", "200", "--sgd_fin_iter", "50",
            "--sgd_write_iter", "10", "--sgd_ini_resol", "35", "--sgd_fin_resol", "15",
            "--sgd_ini_subset", "100", "--sgd_fin_subset", "500",
            "--particle_diameter", str(diameter), "--flatten_solvent", "--zero_mask",
            "--dont_combine_weights_via_disc", "--pool", "3", "--pad", "1",
            "--oversampling", "1", "--healpix_order", "1", "--offset_range", "6",
            "--offset_step", "2", "--j", "2"]


def last_relion_model(folder: Path) -> tuple[Path, str]:
    """RELION's final model, else the last one it wrote, with a label."""
    final = folder / "run_class001.mrc"
    if final.exists():
        return final, "finished"
    written = sorted(folder.glob("run_it*_class001.mrc"))
    if not written:
        raise RuntimeError(f"{folder}: RELION wrote no model before it was stopped")
    return written[-1], f"stopped, last model {written[-1].name}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--snr", type=float, default=0.05)
    ap.add_argument("--diameter", type=float, default=160.0)
    ap.add_argument("--relion-timeout", type=float, default=None, metavar="SECONDS",
                    help="stop RELION after this many seconds and report its last model (a bound)")
    ap.add_argument("--work", type=Path, default=None, help="keep the runs here (default: temp)")
    args = ap.parse_args()
    work, cli, env = spa_workspace(args.work, "bench_initial_model_", ROOT)
    truth, pixel = read_map(work / "truth.mrc")
    simulate_spa(work, "sim", args.n, args.snr, cli, env)
    rows = []

    def model_row(label: str, model: Path, wall: float, cpu: float, rss: float) -> None:
        volume, _ = read_map(model)
        resolution = fsc(aligned_to(volume, truth, pixel), truth, pixel).resolution_angstrom(0.5)
        rows.append(dict(step=label, wall_s=wall, cpu_s=cpu, peak_rss_mib=rss,
                         fsc_truth_0_5_angstrom=resolution))
        print(f"{label}: FSC 0.5 vs truth {resolution:.1f} Å after rotation and hand; wall {wall:.0f} s, "
              f"CPU {cpu:.0f} s, peak {rss:.0f} MiB", flush=True)

    shutil.rmtree(work / "relion_sgd", ignore_errors=True)
    (work / "relion_sgd").mkdir()
    try:
        wall, rss = run_measured(relion_sgd_command(args.diameter), work / "sim", timeout=args.relion_timeout)
        cpu = LAST_CPU_SECONDS[0]
    except TimeoutError:
        wall, rss, cpu = args.relion_timeout, float("nan"), float("nan")
    relion_model, how = last_relion_model(work / "relion_sgd")
    model_row(f"RELION 3.1 SGD initial model ({how})", relion_model, wall, cpu, rss)

    shutil.rmtree(work / "abinitio", ignore_errors=True)
    wall, rss = run_measured(cli + ["-q", "abinitio", "--particles", "sim/particles.star", "--out",
                                    "abinitio", "--diameter", str(args.diameter), "--threads", "2"],
                             work, env)
    model_row("cryoalign abinitio", work / "abinitio" / "initial_model.mrc", wall, LAST_CPU_SECONDS[0], rss)

    refinements = [("refine from RELION's model", ["--reference", str(relion_model.relative_to(work))]),
                   ("refine from cryoalign's model", ["--reference", "abinitio/initial_model.mrc"]),
                   ("refine from the 40 Å-filtered truth", ["--reference", "start40.mrc"]),
                   ("refine without --reference", [])]
    for k, (label, extra) in enumerate(refinements):
        out = work / f"refine_{k}"
        shutil.rmtree(out, ignore_errors=True)
        command = cli + ["-q", "refine", "--particles", "sim/particles.star", "--out", out.name,
                         "--diameter", str(args.diameter), "--threads", "2"] + extra
        wall, rss = run_measured(command, work, env)
        summary = evaluate_run(out, work / "sim" / "particles.star", truth, allow_flip=True).summary
        rows.append(dict(step=label, wall_s=wall, cpu_s=LAST_CPU_SECONDS[0], peak_rss_mib=rss, **summary))
        print(f"{label}: median error {summary['median_angular_error_deg']:.2f}°, p90 "
              f"{summary['p90_angular_error_deg']:.2f}°, FSC 0.5 vs truth "
              f"{summary['fsc_truth_0.5_angstrom']:.2f} Å (aligned), half maps "
              f"{summary.get('half_map_fsc_0.143_angstrom', float('nan')):.2f} Å; wall {wall:.0f} s, "
              f"CPU {LAST_CPU_SECONDS[0]:.0f} s, peak {rss:.0f} MiB", flush=True)
    (work / "bench_initial_model.json").write_text(json.dumps(rows, indent=2, default=float) + "\n")
    print(f"runs kept in {work}")


if __name__ == "__main__":
    main()

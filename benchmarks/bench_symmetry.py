"""Symmetry: `refine --sym` against the symmetric oracle and against C1 runs on more data.

Run from the repository root:

    python benchmarks/bench_symmetry.py [--group C4|D2] [--n-sym 1250] [--n-c1 5000]
        [--snr 0.05] [--work DIR] [--skip-large]

The structure is :func:`measure.symmetric_blob_structure` (an off-axis monomer of blobs
copied by the group; 64 px, 3 Å/px). Datasets: ``--n-sym`` and ``--n-c1`` particles
(CTF 1-3 µm, origins ±3 px, SNR 0.05; seeds 71 and 72). Runs, each in its own process
(wall, CPU, peak RSS): the oracle (`reconstruct --sym G --mask-diameter 160` at the true
poses of the small set; the refined maps carry their dynamic mask besides), `refine --sym
G` and `refine` (C1) on the small set, and `refine` (C1) on the large set
(``--skip-large`` leaves it out), all from the truth low-passed to 40 Å. Poses are
scored by each particle's nearest symmetry mate (`evaluate --sym G`); maps by their FSC
0.5 against the truth. The issue's bars: the symmetric run within 5% (FSC 0.5, Å) of the
oracle and within 3% of the large C1 run, its median error within 10% of that run's.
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

from measure import LAST_CPU_SECONDS, picked_star, run_measured, simulate_spa, spa_workspace  # noqa: E402

from cryoalign.io.mrc import read_map  # noqa: E402
from cryoalign.runs.evaluation import evaluate_run  # noqa: E402
from cryoalign.validate.fsc import fsc  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--group", choices=("C4", "D2"), default="C4")
    ap.add_argument("--n-sym", type=int, default=1250)
    ap.add_argument("--n-c1", type=int, default=5000)
    ap.add_argument("--snr", type=float, default=0.05)
    ap.add_argument("--work", type=Path, default=None, help="keep the runs here (default: temp)")
    ap.add_argument("--skip-large", action="store_true", help="leave out the C1 run on --n-c1")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    group = args.group
    work, cli, env = spa_workspace(args.work, "bench_symmetry_", ROOT, group.lower())
    truth, pixel = read_map(work / "truth.mrc")
    small, large = f"sim_n{args.n_sym}", f"sim_n{args.n_c1}"
    simulate_spa(work, small, args.n_sym, args.snr, cli, env, seed=71)
    runs = [("oracle", small, group), ("refine", small, group), ("refine", small, "C1")]
    if not args.skip_large:
        simulate_spa(work, large, args.n_c1, args.snr, cli, env, seed=72)
        runs.append(("refine", large, "C1"))
    rows = []
    for kind, sim, sym in runs:
        name = f"{kind}_{sim}_{sym}"
        if kind == "oracle":
            wall, rss = run_measured(cli + ["-q", "reconstruct", "--particles", f"{sim}/particles.star",
                                            "--out", f"{name}.mrc", "--sym", sym, "--mask-diameter",
                                            "160", "--threads", str(args.threads)], work, env)
            cpu = LAST_CPU_SECONDS[0]
            volume, _ = read_map(work / f"{name}.mrc")
            row = dict(run=f"oracle {sym} (true poses)", n=args.n_sym, wall_s=wall, cpu_s=cpu,
                       peak_rss_mib=rss,
                       fsc_truth_0_5_angstrom=fsc(volume, truth, pixel).resolution_angstrom(0.5))
        else:
            shutil.rmtree(work / name, ignore_errors=True)      # a fresh run each time
            picked_star(work / sim)
            wall, rss = run_measured(cli + ["-q", "refine", "--particles", f"{sim}/picked.star",
                                            "--reference", "start40.mrc", "--out", name, "--diameter",
                                            "160", "--sym", sym, "--threads", str(args.threads)], work, env)
            cpu = LAST_CPU_SECONDS[0]
            summary = evaluate_run(work / name, work / sim / "particles.star", work / "truth.mrc",
                                   symmetry=group).summary
            history = json.loads((work / name / "metrics.json").read_text())["iterations"]
            seconds = [h["estep_seconds"] + h["mstep_seconds"] for h in history]
            global_seconds = [h["estep_seconds"] for h in history if h["global_search"]]
            row = dict(run=f"refine --sym {sym}", n=int(sim.split("_n")[1]), wall_s=wall, cpu_s=cpu,
                       peak_rss_mib=rss, iterations=len(history), s_per_iteration=sum(seconds) / len(seconds),
                       global_estep_s=sum(global_seconds) / max(len(global_seconds), 1),
                       median_error_deg=summary["median_angular_error_deg"],
                       p90_error_deg=summary["p90_angular_error_deg"],
                       fsc_truth_0_5_angstrom=summary["fsc_truth_0.5_angstrom"],
                       half_map_0_143_angstrom=summary["half_map_fsc_0.143_angstrom"])
        rows.append(row)
        print("  ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()),
              flush=True)
    by = {(r["run"], r["n"]): r for r in rows}
    sym_run = by[(f"refine --sym {group}", args.n_sym)]
    oracle = by[(f"oracle {group} (true poses)", args.n_sym)]

    def percent(a: float, b: float) -> str:
        return f"{100 * (a / b - 1):+.1f}%"
    fsc_key = "fsc_truth_0_5_angstrom"
    print(f"# {group}, {args.n_sym} particles: FSC 0.5 vs truth {sym_run[fsc_key]:.2f} Å, oracle "
          f"{oracle[fsc_key]:.2f} Å ({percent(sym_run[fsc_key], oracle[fsc_key])}, bar 5%)")
    if ("refine --sym C1", args.n_c1) in by:
        c1 = by[("refine --sym C1", args.n_c1)]
        print(f"# beside C1 on {args.n_c1}: FSC {percent(sym_run[fsc_key], c1[fsc_key])} (bar 3%), median "
              f"error {sym_run['median_error_deg']:.2f}° vs {c1['median_error_deg']:.2f}° "
              f"({percent(sym_run['median_error_deg'], c1['median_error_deg'])}, bar 10%); "
              f"s/iteration {sym_run['s_per_iteration']:.1f} vs {c1['s_per_iteration']:.1f}")
    (work / f"bench_symmetry_{group}.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(f"runs kept in {work}")


if __name__ == "__main__":
    main()

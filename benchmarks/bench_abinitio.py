"""Ab initio accuracy and cost: `cryoalign abinitio` on simulated datasets of several seeds.

Run from the repository root:

    python benchmarks/bench_abinitio.py [--n 1000] [--snr 0.05] [--seeds 1 2 3 4 5] [--work DIR]
        [--structure cftr|blobs] [--refine]

For each seed it simulates the refinement benchmark's dataset (the shipped CFTR map, 64 px,
3 Å/px, CTF 1-3 µm, origins ±3 px, dataset seed = seed + 100 * (n // 1000)) and runs
`cryoalign abinitio` in its own process (wall time, CPU time and peak RSS from
``os.wait4``). It then aligns the initial model onto the truth (rotation, shift and hand,
``cryoalign.align.map_alignment.hand_test``) and prints the FSC-0.5 resolution against the
truth, the chosen start and the signal test. The issue's bar: FSC 0.5 at <= 20 Å in at
least 4 of 5 seeds, for at most the CPU time of one `cryoalign refine` run on the same data.
``--structure blobs`` uses a second structure (``measure.blob_structure``: 40 Gaussian
blobs in an ellipsoid, same box and pixel) in place of CFTR; ``--refine`` also runs
`cryoalign refine` without a reference and from the 40 Å-filtered truth on each dataset
and prints both runs' median error and FSC 0.5 against the truth (poses and map scored with
either hand).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from measure import LAST_CPU_SECONDS, run_measured, simulate_spa, spa_workspace  # noqa: E402

from cryoalign.io.mrc import read_map  # noqa: E402
from cryoalign.runs.evaluation import aligned_to, evaluate_run  # noqa: E402
from cryoalign.validate.fsc import fsc  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--snr", type=float, default=0.05)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--work", type=Path, default=None, help="keep the runs here (default: temp)")
    ap.add_argument("--structure", choices=("cftr", "blobs"), default="cftr")
    ap.add_argument("--refine", action="store_true",
                    help="also refine each dataset without a reference and from the 40 Å truth")
    args = ap.parse_args()
    work, cli, env = spa_workspace(args.work, "bench_abinitio_", ROOT, args.structure)
    truth, pixel = read_map(work / "truth.mrc")
    rows = []
    for seed in args.seeds:
        sim = f"sim_n{args.n}_s{seed}"
        simulate_spa(work, sim, args.n, args.snr, cli, env, seed=seed + 100 * (args.n // 1000))
        out = work / f"abinitio_n{args.n}_s{seed}"
        if not (out / "initial_model.mrc").exists():
            wall, rss = run_measured(cli + ["-q", "abinitio", "--particles", f"{sim}/particles.star", "--out",
                                            out.name, "--diameter", "160", "--seed", str(seed),
                                            "--threads", "2"] + (["--continue"] if (out / "run.json").exists()
                                                                 else []), work, env)
            cpu = LAST_CPU_SECONDS[0]
        else:
            wall = rss = cpu = float("nan")
        model, _ = read_map(out / "initial_model.mrc")
        resolution = fsc(aligned_to(model, truth, pixel), truth, pixel).resolution_angstrom(0.5)
        signal = json.loads((out / "metrics.json").read_text())["signal"]
        rows.append(dict(seed=seed, fsc_truth_0_5_angstrom=resolution, wall_s=wall, cpu_s=cpu,
                         peak_rss_mib=rss, signal_z=signal["z"]))
        print(f"seed {seed}: FSC 0.5 vs truth {resolution:.1f} Å (after rotation and hand); "
              f"signal z {signal['z']:.1f}; wall {wall:.0f} s, CPU {cpu:.0f} s, peak {rss:.0f} MiB",
              flush=True)
        if args.refine:
            for label, extra in (("without --reference", []), ("from the 40 Å truth", ["--reference",
                                                                                     "start40.mrc"])):
                run = work / f"refine_n{args.n}_s{seed}_{'noref' if not extra else 'truth40'}"
                if not (run / "particles.star").exists():
                    run_measured(cli + ["-q", "refine", "--particles", f"{sim}/particles.star", "--out",
                                        run.name, "--diameter", "160", "--seed", str(seed), "--threads",
                                        "2"] + extra, work, env)
                e = evaluate_run(run, work / sim / "particles.star", truth, allow_flip=True).summary
                rows[-1][f"refine {label}"] = e
                print(f"  refine {label}: median {e['median_angular_error_deg']:.2f}°, p90 "
                      f"{e['p90_angular_error_deg']:.2f}°, FSC 0.5 vs truth "
                      f"{e['fsc_truth_0.5_angstrom']:.2f} Å, half maps "
                      f"{e['half_map_fsc_0.143_angstrom']:.2f} Å", flush=True)
    good = sum(r["fsc_truth_0_5_angstrom"] <= 20.0 for r in rows)
    print(f"# ab initio: {args.n} particles, SNR {args.snr}: {good} of {len(rows)} seeds reach FSC 0.5 "
          "at <= 20 Å against the truth")
    (work / f"bench_abinitio_n{args.n}.json").write_text(json.dumps(rows, indent=2, default=float) + "\n")


if __name__ == "__main__":
    main()

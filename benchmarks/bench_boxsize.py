"""Box size: one refinement iteration of the same particle in 64-256 px boxes.

Run from the repository root:

    python benchmarks/bench_boxsize.py [--boxes 64 128 192 256] [--n 500] [--max-iter 1] [--work DIR]

For each box ``D`` the CFTR model (``synthetic/6msm.pdb``) is made into a map at
``3 x 64 / D`` Å/px (the same 192-Å box), ``--n`` particles are simulated from it (SNR
0.05, CTF 1-3 µm, origins ±3 px at 64 px, scaled with the box; seed 5), and ``cryoalign
refine --max-iter N`` runs from that map low-passed to 40 Å, in its own process. Printed per
box: wall time, peak RSS, the E-step and M-step seconds of each iteration (``metrics.json``),
the E-step's GEMM FLOP rate as a share of this machine's sgemm rate measured in the same
run, and the growth of each against the 64-px box.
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

from measure import LAST_CPU_SECONDS, cryoalign_env, gemm_gflops, picked_star, run_measured  # noqa: E402

from cryoalign.density.atomic import density_from_model  # noqa: E402
from cryoalign.fourier.filters import lowpass  # noqa: E402
from cryoalign.io.mrc import write_map  # noqa: E402

#: the physical box (Å) every box size shares, and the shift range at 64 px (px)
BOX_ANGSTROM = 192.0
MAX_SHIFT_PX_AT_64 = 3.0


def prepare(work: Path, box: int, n: int, cli: list[str], env: dict) -> str:
    """The map, its 40-Å start and the simulated particles of one box size, unless there;
    returns the STAR file's name (relative to ``work``)."""
    pixel = BOX_ANGSTROM / box
    truth, start, sim = f"truth_{box}.mrc", f"start40_{box}.mrc", f"sim_{box}_n{n}"
    if not (work / truth).exists():
        volume = density_from_model(ROOT / "synthetic" / "6msm.pdb", box, pixel)
        write_map(work / truth, volume, pixel)
        write_map(work / start, lowpass(volume, 40.0, pixel), pixel)
    if not (work / sim / "particles.star").exists():
        run_measured(cli + ["simulate", "spa", "--map", truth, "--out", sim, "--n", str(n), "--snr", "0.05",
                            "--max-shift-px", str(MAX_SHIFT_PX_AT_64 * box / 64), "--defocus-range",
                            "10000,30000", "--seed", "5"], work, env)
    picked_star(work / sim)
    return f"{sim}/picked.star"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--boxes", type=int, nargs="+", default=[64, 128, 192, 256])
    ap.add_argument("--n", type=int, default=500, help="particles per box size (500)")
    ap.add_argument("--max-iter", type=int, default=1, help="refinement iterations (1: the global one)")
    ap.add_argument("--work", type=Path, required=True, help="keep data and runs here")
    ap.add_argument("--refine-args", default="--threads 2", help="extra cryoalign refine options")
    args = ap.parse_args()
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    cli, env = [sys.executable, "-m", "cryoalign.cli.main"], cryoalign_env(ROOT)
    rows = []
    before = gemm_gflops()          # the VM's speed may change during the runs: measured on both sides
    for box in args.boxes:
        star = prepare(work, box, args.n, cli, env)
        out = f"refine_{box}_n{args.n}_it{args.max_iter}"
        shutil.rmtree(work / out, ignore_errors=True)
        wall, rss = run_measured(cli + ["refine", "--particles", star, "--reference", f"start40_{box}.mrc",
                                        "--out", out, "--diameter", "160", "--seed", "1",
                                        "--max-iter", str(args.max_iter)] + args.refine_args.split(),
                                 work, env)
        iterations = json.loads((work / out / "metrics.json").read_text())["iterations"]
        rows.append(dict(box=box, wall_s=wall, cpu_s=LAST_CPU_SECONDS[0], peak_rss_mib=rss,
                         estep_s=[it["estep_seconds"] for it in iterations],
                         mstep_s=[it["mstep_seconds"] for it in iterations],
                         estep_flop=sum(it["estep_flop"] for it in iterations),
                         radius_shells=[it["radius_shells"] for it in iterations],
                         resolution_angstrom=iterations[-1]["resolution_angstrom"]))
        print(json.dumps(rows[-1]), flush=True)
    after = gemm_gflops()
    peak = 0.5 * (before + after)
    print(f"# {args.n} particles per box, {BOX_ANGSTROM:g}-Å box, refine --max-iter {args.max_iter} "
          f"{args.refine_args}; sgemm {before:.1f} GFLOP/s before the runs, {after:.1f} after "
          f"(GEMM % against their mean, {peak:.1f})")
    print(f"{'box':>5}{'Å/px':>7}{'wall s':>9}{'peak MiB':>10}{'E-step s':>10}{'M-step s':>10}"
          f"{'GEMM %':>8}{'wall x':>8}{'E x':>6}{'M x':>6}{'RSS x':>7}")
    base = rows[0]
    for r in rows:
        e, m = sum(r["estep_s"]), sum(r["mstep_s"])
        share = 100 * r["estep_flop"] / e / 1e9 / peak
        print(f"{r['box']:>5}{BOX_ANGSTROM / r['box']:>7.2f}{r['wall_s']:>9.1f}{r['peak_rss_mib']:>10.0f}"
              f"{e:>10.1f}{m:>10.1f}{share:>8.1f}{r['wall_s'] / base['wall_s']:>8.2f}"
              f"{e / sum(base['estep_s']):>6.2f}{m / sum(base['mstep_s']):>6.2f}"
              f"{r['peak_rss_mib'] / base['peak_rss_mib']:>7.2f}")


if __name__ == "__main__":
    main()

"""Particles inserted per second and peak memory: cryoalign vs ``relion_reconstruct``.

Run from the repository root (RELION 3.1 on PATH):

    python benchmarks/bench_reconstruct.py [--sizes 10000 100000] [--snr 0.05]

For each size N it simulates N noisy CTF particles (64 px, the shipped phantom) once,
then reconstructs them from their true poses with ``relion_reconstruct --ctf`` and with
``cryoalign reconstruct`` (1 and 2 insertion threads), each in its own process: wall
time, particles per second and peak RSS (``os.wait4``), and the FSC-vs-truth resolution
at 0.5 of both maps (cryoalign's Wiener map and its ``--no-wiener`` map, which divides by
the weights as relion_reconstruct does). The float32 GEMM rate is measured in the same
run for context (insertion is a scatter, not a GEMM).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
from pathlib import Path

import mrcfile

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from measure import cryoalign_env, gemm_gflops, run_measured  # noqa: E402

from cryoalign.density.phantom import load_phantom  # noqa: E402
from cryoalign.io.mrc import write_map  # noqa: E402
from cryoalign.validate.fsc import fsc  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10000, 100000])
    ap.add_argument("--snr", type=float, default=0.05)
    ap.add_argument("--skip-relion-above", type=int, default=10 ** 9,
                    help="run relion_reconstruct only up to this many particles")
    args = ap.parse_args()
    volume, pixel = load_phantom()
    cli = [sys.executable, "-m", "cryoalign.cli.main"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        write_map(work / "truth.mrc", volume, pixel)
        for n in args.sizes:
            sim = work / f"sim{n}"
            run_measured(cli + ["simulate", "spa", "--map", "truth.mrc", "--out", sim.name,
                                "--n", str(n), "--snr", str(args.snr), "--seed", "1"],
                         work, cryoalign_env(ROOT))
            runs = []
            if n <= args.skip_relion_above:
                wall, rss = run_measured(["relion_reconstruct", "--i", "particles.star", "--o",
                                          "relion.mrc", "--ctf"], sim)
                runs.append(("relion_reconstruct --ctf", wall, rss, sim / "relion.mrc"))
            for threads, extra, label in [(1, ["--no-wiener"], "cryoalign reconstruct --no-wiener"),
                                          (1, [], "cryoalign reconstruct"),
                                          (2, [], "cryoalign reconstruct --threads 2")]:
                out = sim / f"ours_{threads}{extra[0] if extra else ''}.mrc"
                wall, rss = run_measured(cli + ["reconstruct", "--particles", "particles.star",
                                                "--out", out.name, "--threads", str(threads)] + extra,
                                         sim, cryoalign_env(ROOT, threads))
                runs.append((label, wall, rss, out))
            for label, wall, rss, path in runs:
                res = fsc(mrcfile.read(path), volume, pixel).resolution_angstrom(0.5)
                rows.append((n, label, wall, n / wall, rss, res))
            (sim / "particles.mrcs").unlink()          # keep the disk use of the run bounded
    peak = gemm_gflops()
    print(f"# reconstruction benchmark: 64 px, pad 2, trilinear, CTF, SNR {args.snr}; "
          f"{platform.machine()}, {os.cpu_count()} cores, numpy sgemm {peak:.1f} GFLOP/s")
    print(f"{'N':>8}  {'run':<36}{'wall s':>9}{'particles/s':>13}{'peak RSS MiB':>14}"
          f"{'FSC0.5 vs truth Å':>19}")
    for n, label, wall, rate, rss, res in rows:
        print(f"{n:>8}  {label:<36}{wall:>9.2f}{rate:>13.0f}{rss:>14.0f}{res:>19.2f}")
    for n in args.sizes:
        by = {label: (rate, res) for m, label, _, rate, _, res in rows if m == n}
        if "relion_reconstruct --ctf" in by:
            base = by["relion_reconstruct --ctf"][0]
            for label, (rate, _) in by.items():
                if label != "relion_reconstruct --ctf":
                    print(f"N={n}: {label} / relion_reconstruct particles/s = {rate / base:.2f}x")


if __name__ == "__main__":
    main()

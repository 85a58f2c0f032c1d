"""3D classification on a simulated mixture: classes against the true states, beside the oracle.

Simulates (unless there) two conformations of CFTR (the shipped model, synthetic/6msm.pdb,
one domain turned by ``--turn-deg``) at 64 px, 3 Å/px, a mixture of them (``--n`` each, plus
``--junk-noise`` noise boxes and ``--junk-protein`` images of one domain alone, at the good
particles' noise level), and runs ``cryoalign classify3d --k K`` on the picks (no poses, no
origins) from the mixture's map low-passed to 60 Å (the consensus-like start; with
``--no-reference``, from nothing: classify3d's ab initio path). ``--n2`` makes the second
state a minority (or majority). Prints, per
run: the fraction of good particles in their state's class (best one-to-one match), the
oracle's (each particle's true state's map against the other at its true pose and origin),
each class map's FSC 0.5 resolution against its state's truth beside that of the state's
true-pose reconstruction (its particles, their true poses), class sizes, wall time and peak
RSS.

  python benchmarks/bench_classify.py --work /tmp/mix --n 2500 --turn-deg 25
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def run(cmd: list[str], cwd: Path) -> float:
    """Run a cryoalign command in ``cwd``; its wall time (s)."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "cryoalign", "-q"] + cmd, cwd=cwd, check=True)
    return time.perf_counter() - t0


def simulate(work: Path, n: int, n2: int, turn_deg: float, junk_noise: int, junk_protein: int,
             snr: float, seed: int) -> Path:
    """The mixture's folder (made unless there)."""
    from cryoalign.fourier.filters import lowpass
    from cryoalign.io.mrc import read_map, write_map
    model = str(ROOT / "synthetic" / "6msm.pdb")
    work.mkdir(parents=True, exist_ok=True)
    b = f"b{turn_deg:g}.mrc"
    for name, extra in (("a.mrc", []), (b, ["--turn-domain", "A:1202-1450", "--turn-deg", f"{turn_deg:g}"]),
                        ("junk.mrc", ["--only-domain", "A:389-645"])):
        if not (work / name).exists():
            run(["simulate", "map", "--model", model, "--angpix", "3", "--out", name] + extra, work)
    counts = f"{n}" if n2 == n else f"{n}-{n2}"
    folder = work / f"mix_{counts}_{turn_deg:g}_{junk_noise}_{junk_protein}_{snr:g}_{seed}"
    if not (folder / "picked.star").exists():
        cmd = ["simulate", "mixture", "--map", "a.mrc", "--map", b, "--n", str(n), str(n2),
               "--snr", f"{snr:g}", "--out", folder.name, "--seed", str(seed)]
        if junk_noise or junk_protein:
            cmd += ["--junk-noise", str(junk_noise), "--junk-protein", str(junk_protein),
                    "--junk-map", "junk.mrc"]
        run(cmd, work)
    if not (folder / "consensus60.mrc").exists():
        maps = [read_map(folder / f"truth_00{s}.mrc") for s in (1, 2)]
        write_map(folder / "consensus60.mrc", lowpass(0.5 * (maps[0][0] + maps[1][0]), 60.0, maps[0][1]),
                  maps[0][1])
    return folder


def true_pose_maps(folder: Path) -> list[np.ndarray]:
    """Each state's reconstruction from its own particles at their true poses."""
    from cryoalign.io.particle_images import load_particle_images
    from cryoalign.io.relion import read_particles
    from cryoalign.reconstruct.pipeline import ReconstructConfig, reconstruct_particles
    truth = read_particles(folder / "particles.star")
    state = np.asarray(truth.extra["rlnCryoalignTrueState"]).astype(int)
    out = []
    for s in (1, 2):
        part = truth.take(state == s)
        out.append(reconstruct_particles(part, lambda idx, p=part: load_particle_images(p, idx),
                                         ReconstructConfig(threads=2)).full)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--n", type=int, default=2500, help="particles per state")
    ap.add_argument("--n2", type=int, default=None, help="particles of the second state (default --n)")
    ap.add_argument("--no-reference", action="store_true", help="no start map: classify3d's ab initio")
    ap.add_argument("--turn-deg", type=float, default=25.0)
    ap.add_argument("--junk-noise", type=int, default=0)
    ap.add_argument("--junk-protein", type=int, default=0)
    ap.add_argument("--snr", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--k", type=int, default=2)
    ap.add_argument("--extra", default="--threads 2",
                    help="more classify3d options (default: its 25 iterations, as a user runs it)")
    ap.add_argument("--label", default="run")
    ap.add_argument("--skip-oracle", action="store_true")
    args = ap.parse_args()
    n2 = args.n if args.n2 is None else args.n2
    folder = simulate(args.work, args.n, n2, args.turn_deg, args.junk_noise, args.junk_protein, args.snr,
                      args.seed)
    out = folder / f"classify_k{args.k}_{args.label}"
    start = [] if args.no_reference else ["--reference", "consensus60.mrc"]
    wall = run(["classify3d", "--particles", "picked.star", "--k", str(args.k)] + start
               + ["--out", out.name] + args.extra.split()
               + (["--continue"] if out.exists() else []), folder)
    from cryoalign.runs.class_truth import classification_against_truth, fsc_to_truth
    report = classification_against_truth(folder, out)
    report["wall_s"] = wall
    report["peak_rss_mib_children"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    if not args.skip_oracle:
        from cryoalign.runs.class_truth import mixture_oracle
        report["oracle_accuracy"] = mixture_oracle(folder).match.accuracy
        from cryoalign.io.mrc import read_map
        for s, m in zip((1, 2), true_pose_maps(folder)):
            t, pixel = read_map(folder / f"truth_00{s}.mrc")
            report[f"state{s}_true_pose_fsc05_angstrom"] = fsc_to_truth(m, t, pixel)
    print(json.dumps({"label": args.label, "folder": str(folder), "k": args.k, **report}, default=float))


if __name__ == "__main__":
    main()

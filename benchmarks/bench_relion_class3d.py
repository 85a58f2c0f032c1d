"""RELION 3.1 Class3D on a simulated mixture, scored as bench_classify.py scores classify3d.

Runs ``relion_refine`` with the Class3D command the RELION 3.1 GUI writes for its defaults
(K = 2, T = 4, 25 iterations, 7.5° sampling, offsets 5 px in 1 px oversampled steps,
"Ref. map is on absolute greyscale? No" -> ``--firstiter_cc``, skip gridding, pad 2) on the
mixture's ``picked.star`` (no poses, no origins) from its ``consensus60.mrc``, in a work
folder of its own (the mixture folder is only read: ``picked.star`` is copied and
``particles.mrcs`` / ``consensus60.mrc`` symlinked next to it, so that the STAR's stack
names resolve). The run goes through ``nice -n 5 /usr/bin/time -v`` (peak RSS in
``WORK/out/time_v.txt``).

Then, for every finished iteration (``WORK/out/run_itNNN_data.star``), it prints one JSON
line: the iteration's wall time (from the output files' times), the fraction of good
particles (true state > 0) in their state's class after the best one-to-one class <-> state
match, per-state recall, class sizes, where the noise boxes and protein junk went, RELION's
own class distribution and resolution, and each class map's FSC 0.5 resolution against each
state's truth after the best rotation and hand (``stateS_fsc05_angstrom``: its matched class's).

  python benchmarks/bench_relion_class3d.py --mixture MIXDIR --work WORK
  python benchmarks/bench_relion_class3d.py --mixture MIXDIR --work WORK --evaluate-only
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cryoalign.runs.class_truth import fsc_to_truth


def relion_command(iterations: int, threads: int, seed: int, diameter: float) -> list[str]:
    """The RELION 3.1 GUI's Class3D command for its defaults (K = 2, reference low-passed to
    60 Å, no mask), with ``--random_seed`` given so that the run can be repeated."""
    return ["relion_refine", "--o", "out/run", "--i", "picked.star", "--ref", "consensus60.mrc",
            "--firstiter_cc", "--ini_high", "60", "--dont_combine_weights_via_disc", "--pool", "3",
            "--pad", "2", "--skip_gridding", "--ctf", "--iter", str(iterations), "--tau2_fudge", "4",
            "--particle_diameter", f"{diameter:g}", "--K", "2", "--flatten_solvent", "--zero_mask",
            "--oversampling", "1", "--healpix_order", "2", "--offset_range", "5", "--offset_step", "2",
            "--sym", "C1", "--norm", "--scale", "--j", str(threads), "--random_seed", str(seed)]


def run_relion(mixture: Path, work: Path, command: list[str]) -> float:
    """Prepare ``work`` from ``mixture`` and run ``command`` there; its wall time (s)."""
    (work / "out").mkdir(parents=True, exist_ok=True)
    shutil.copy(mixture / "picked.star", work / "picked.star")
    for name in ("particles.mrcs", "consensus60.mrc"):
        link = work / name
        if not link.exists():
            link.symlink_to((mixture / name).resolve())
    full = ["nice", "-n", "5", "/usr/bin/time", "-v", "-o", "out/time_v.txt"] + command
    (work / "out" / "command.txt").write_text(" ".join(command) + "\n")
    t0 = time.perf_counter()
    with open(work / "out" / "relion.log", "w") as log:
        subprocess.run(full, cwd=work, check=True, stdout=log, stderr=subprocess.STDOUT)
    return time.perf_counter() - t0


def peak_rss_mib(time_v: Path) -> float | None:
    """``/usr/bin/time -v``'s maximum resident set size (MiB), if the run has finished."""
    if not time_v.exists():
        return None
    found = re.search(r"Maximum resident set size \(kbytes\): (\d+)", time_v.read_text())
    return int(found.group(1)) / 1024 if found else None


def iteration_times(out: Path) -> dict[int, float]:
    """Seconds per finished iteration: between the ``run_itNNN_model.star`` files' times
    (iteration 0's are written once the run has initialised)."""
    stamps = {int(p.name[6:9]): p.stat().st_mtime for p in out.glob("run_it[0-9][0-9][0-9]_model.star")}
    return {i: stamps[i] - stamps[i - 1] for i in sorted(stamps) if i - 1 in stamps}


def relion_model(path: Path) -> dict:
    """RELION's own figures from one ``run_itNNN_model.star``: its resolution (Å) and class
    distribution."""
    from cryoalign.io.star import read_star
    blocks = read_star(path)
    general, classes = blocks["model_general"], blocks["model_classes"]
    return {"relion_resolution_angstrom": float(general["rlnCurrentResolution"].iloc[0]),
            "relion_class_distribution": [float(x) for x in classes["rlnClassDistribution"]]}


def evaluate_iteration(mixture: Path, out: Path, iteration: int, k: int) -> dict:
    """One iteration's classes against the mixture's truth (module docstring)."""
    from cryoalign.io.mrc import read_map
    from cryoalign.io.relion import read_particles
    from cryoalign.validate.classes import matched_assignment
    truth = read_particles(mixture / "particles.star")
    found = read_particles(out / f"run_it{iteration:03d}_data.star")
    row = {name: i for i, name in enumerate(found.image_names)}
    missing = [n for n in truth.image_names if n not in row]
    if missing:
        raise ValueError(f"{len(missing)} particles of the truth not in iteration {iteration}'s data.star")
    order = np.array([row[n] for n in truth.image_names])
    classes = np.asarray(found.extra["rlnClassNumber"]).astype(int)[order]
    state = np.asarray(truth.extra["rlnCryoalignTrueState"]).astype(int)
    kind = np.asarray(truth.extra["rlnCryoalignJunkKind"]).astype(str)
    match = matched_assignment(classes, state, include=state > 0)
    report: dict = {"iteration": iteration, "accuracy": match.accuracy, "recall": match.recall,
                    "confusion_states_by_class": match.confusion.tolist(),
                    "confusion_classes": match.classes.tolist(),
                    "class_counts": np.bincount(classes, minlength=k + 1)[1:].tolist(),
                    "junk_per_class": {j: np.bincount(classes[kind == j], minlength=k + 1)[1:].tolist()
                                       for j in ("noise", "protein")},
                    **relion_model(out / f"run_it{iteration:03d}_model.star")}
    truths = {s: read_map(mixture / f"truth_00{s}.mrc") for s in (1, 2)}
    table = {c: {s: fsc_to_truth(read_map(out / f"run_it{iteration:03d}_class{c:03d}.mrc")[0], *truths[s])
                 for s in truths} for c in range(1, k + 1)}
    report["class_fsc05_angstrom_vs_state"] = table
    for s, c in match.mapping.items():
        report[f"state{s}_class"] = c
        report[f"state{s}_fsc05_angstrom"] = table[c][s]
    return report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mixture", type=Path, required=True,
                    help="a bench_classify.py mixture folder (picked.star, particles.star, truths)")
    ap.add_argument("--work", type=Path, required=True, help="RELION's folder (WORK/out/run_it*)")
    ap.add_argument("--iter", type=int, default=25)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1, help="RELION's --random_seed")
    ap.add_argument("--diameter", type=float, default=160.0, help="--particle_diameter (Å)")
    ap.add_argument("--evaluate-only", action="store_true", help="evaluate the run already in WORK")
    ap.add_argument("--iterations", default="all", help="'all', 'last' or a comma list to evaluate")
    args = ap.parse_args()
    out = args.work / "out"
    command = relion_command(args.iter, args.threads, args.seed, args.diameter)
    wall = None if args.evaluate_only else run_relion(args.mixture, args.work, command)
    done = sorted(int(p.name[6:9]) for p in out.glob("run_it[0-9][0-9][0-9]_data.star"))
    done = [i for i in done if i > 0 and (out / f"run_it{i:03d}_class002.mrc").exists()]
    if args.iterations == "last":
        done = done[-1:]
    elif args.iterations != "all":
        done = [i for i in done if i in {int(x) for x in args.iterations.split(",")}]
    times = iteration_times(out)
    for i in done:
        report = evaluate_iteration(args.mixture, out, i, 2)
        report["iteration_wall_s"] = times.get(i)
        print(json.dumps(report, default=float), flush=True)
    print(json.dumps({"summary": True, "iterations_done": done[-1] if done else 0,
                      "wall_s": wall, "peak_rss_mib": peak_rss_mib(out / "time_v.txt"),
                      "seconds_per_iteration": times, "command": " ".join(command)}, default=float))


if __name__ == "__main__":
    main()

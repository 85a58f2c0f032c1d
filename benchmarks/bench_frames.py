"""One frame for both halves: how far each half's map turns from the reference's frame and
from the other half, on subtomograms, single particles and symmetric specimens.

Run from the repository root:

    python benchmarks/bench_frames.py --case sta|spa|c4|d2 [--n N] [--snr SNR] [--seed S]
                                      [--max-shift-px PX] [--origins none|noisy|true]
                                      [--work DIR] [--label TEXT] [--extra "OPTIONS"] [--code DIR]

Cases (all started from a reference made from the truth, so the truth's frame is the
reference's):

- ``sta``: a ~27 kDa protein (CFTR's NBD1, residues 389-637 of the shipped 6MSM model)
  in a 32-px box at 3 Å/px; 300 subtomograms in two tomograms (tilts -60..60° and
  -45..60° about y), SNR 0.1, origins up to ±1.5 px; ``sta`` from the truth low-passed to
  18 Å, ``--diameter 72``;
- ``spa``: the shipped CFTR map (64 px, 3 Å/px), ``--n`` particles at SNR 0.05 (CTF 1-3 µm,
  origins up to ±3 px), ``refine`` from the truth at 40 Å;
- ``spa128``: CFTR made from the model at 128 px (1.5 Å/px), 2,000 particles, origins up
  to ±6 px, ``--shift-range 8 --shift-step 2`` (as ``bench_refine.py --box 128``);
- ``c4`` / ``d2``: a symmetric blob structure (64 px, 3 Å/px), ``refine --sym`` from the
  truth at 40 Å.

The run is given a STAR without angles and, by default, without origins (``--origins``).
Per run: wall time, peak RSS, median / p90 angular error (after the best global
rotation), and the frames (:func:`cryoalign.validate.poses.half_frames`): each half's
rotation from the truth's frame, the angle between the two halves' frames and its
bootstrap precision; as a check, the angle of the rotation that registers the half1 map
onto the half2 map (:func:`cryoalign.align.map_alignment.register_rotation`, at 2 px
beyond the run's resolution; its own error is a few tenths of a degree or more, so it is a
check only). For the symmetric cases any turn is fitted, each pose counted as its nearest
symmetry mate, and a turn by a group element is no turn. The row is printed and appended to
``WORK/bench_frames.jsonl``.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from measure import (  # noqa: E402
    LAST_CPU_SECONDS,
    cryoalign_env,
    run_measured,
    simulate_spa,
    spa_workspace,
)

from cryoalign.align.map_alignment import register_rotation  # noqa: E402
from cryoalign.density.atomic import density_from_model  # noqa: E402
from cryoalign.fourier.filters import lowpass  # noqa: E402
from cryoalign.geometry.rotations import geodesic_distance_deg  # noqa: E402
from cryoalign.io.mrc import read_map, write_map  # noqa: E402
from cryoalign.io.relion import read_particles  # noqa: E402
from cryoalign.validate.poses import evaluate_poses, half_frames  # noqa: E402

NBD1_RESIDUES = (389, 637)


def domain_model(source: Path, target: Path, chain: str = "A", residues=NBD1_RESIDUES) -> None:
    """``source`` with only the ATOM records of ``chain`` residues ``residues`` (inclusive),
    centred on their centroid (so that the domain sits at the box centre); the header kept."""
    text = source.read_text().splitlines()
    header = [line for line in text if not line.startswith(("ATOM", "HETATM", "ANISOU", "TER", "END",
                                                            "CONECT", "MASTER"))]
    lines = [line for line in text
             if line.startswith("ATOM") and line[21] == chain
             and residues[0] <= int(line[22:26]) <= residues[1]]
    xyz = np.array([[float(line[30 + 8 * i:38 + 8 * i]) for i in range(3)] for line in lines])
    centred = xyz - xyz.mean(axis=0)
    out = [line[:30] + "".join(f"{c:8.3f}" for c in row) + line[54:] for line, row in zip(lines, centred)]
    target.write_text("\n".join(header + out + ["END"]) + "\n")


def input_star(truth_star: Path, origins: str, seed: int) -> str:
    """A STAR of the simulated particles as a user would have it, beside ``truth_star``: no
    angles, and origins ``"none"`` (zero: particles taken as centred), ``"noisy"`` (the true
    ones plus 1 px Gaussian noise per axis: from an earlier extraction or 2D step) or
    ``"true"``; returns its path relative to the work folder."""
    from cryoalign.io.relion import write_particles
    truth = read_particles(truth_star)
    given = {"none": np.zeros_like(truth.origins_angstrom), "true": truth.origins_angstrom,
             "noisy": truth.origins_angstrom + truth.pixel_size_angstrom
             * np.random.default_rng(seed).normal(size=truth.origins_angstrom.shape)}[origins]
    target = truth_star.parent / f"input_{origins}.star"
    write_particles(target, truth.replace(euler_deg=np.zeros_like(truth.euler_deg), origins_angstrom=given))
    return f"{truth_star.parent.name}/{target.name}"


def prepare(case: str, work: Path, n: int, snr: float, seed: int, cli: list[str], env: dict,
            max_shift_px: float) -> tuple[str, list[str], str]:
    """Simulate the case's particles into ``work`` (unless there); return (the truth STAR, the
    run's command and options, the point group scored)."""
    if case == "sta":
        model = work / "nbd1.pdb"
        if not model.exists():
            domain_model(ROOT / "synthetic" / "6msm.pdb", model)
        if not (work / "sim" / "particles.star").exists():
            run_measured(cli + ["simulate", "subtomo", "--model", "nbd1.pdb", "--box", "32", "--angpix", "3",
                                "--out", "sim", "--n", str(n), "--snr", str(snr), "--tilt-range=-60,60",
                                "--tilt-range=-45,60", "--max-shift-px", f"{max_shift_px:g}",
                                "--seed", str(seed)],
                         work, env)
        truth, pixel = read_map(work / "sim" / "truth.mrc")
        write_map(work / "start.mrc", lowpass(truth, 18.0, pixel), pixel)
        return "sim/particles.star", ["sta", "--diameter", "72"], "C1"
    group = {"spa": "C1", "spa128": "C1", "c4": "C4", "d2": "D2"}[case]
    folder = f"sim_{n}_{snr:g}_{seed}_{max_shift_px:g}"
    simulate_spa(work, folder, n, snr, cli, env, seed=seed, max_shift_px=max_shift_px)
    shutil.copy(work / "start40.mrc", work / "start.mrc")
    shutil.copy(work / "truth.mrc", work / folder / "truth.mrc")
    return f"{folder}/particles.star", ["refine", "--sym", group], group


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--case", choices=("sta", "spa", "spa128", "c4", "d2"), required=True)
    ap.add_argument("--n", type=int, default=None, help="particles (sta 300, spa 1000, c4/d2 1250)")
    ap.add_argument("--snr", type=float, default=None, help="SNR (sta 0.1, else 0.05)")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--max-shift-px", type=float, default=None,
                    help="true origins up to this many px per axis (sta 1.5, else 3)")
    ap.add_argument("--origins", choices=("none", "noisy", "true"), default="none",
                    help="origins in the STAR given to the run (no angles in any): none (zero, the "
                         "default: what the baseline used), the true ones plus 1 px noise, the true ones")
    ap.add_argument("--work", type=Path, default=None, help="keep the data and runs here (default: temp)")
    ap.add_argument("--label", default="", help="a name for this run's row")
    ap.add_argument("--extra", default="--threads 2", help="more options for the run")
    ap.add_argument("--code", type=Path, default=ROOT,
                    help="the cryoalign checkout that runs (default: this one; e.g. a worktree of the "
                         "baseline commit), measured with this checkout's evaluation")
    args = ap.parse_args()
    n = args.n or {"sta": 300, "spa": 1000, "spa128": 2000}.get(args.case, 1250)
    snr = args.snr or (0.1 if args.case == "sta" else 0.05)
    structure = {"spa": "cftr", "c4": "c4", "d2": "d2"}.get(args.case, "cftr")
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_frames_"))
    if args.case == "sta":
        work.mkdir(parents=True, exist_ok=True)
        cli = [sys.executable, "-m", "cryoalign.cli.main"]
    else:
        work, cli, _ = spa_workspace(work, "bench_frames_", ROOT, structure)
    if args.case == "spa128":                # CFTR from the model at 128 px, 1.5 Å/px
        volume = density_from_model(ROOT / "synthetic" / "6msm.pdb", 128, 1.5)
        write_map(work / "truth.mrc", volume, 1.5)
        write_map(work / "start40.mrc", lowpass(volume, 40.0, 1.5), 1.5)
        args.extra += " --shift-range 8 --shift-step 2"         # the baseline knows only these
    env = cryoalign_env(args.code)
    shift = (args.max_shift_px if args.max_shift_px is not None
             else {"sta": 1.5, "spa128": 6.0}.get(args.case, 3.0))
    truth_star, command, group = prepare(args.case, work, n, snr, args.seed, cli, env, shift)
    star = input_star(work / truth_star, args.origins, args.seed)
    out = (f"run_{args.case}_{n}_{snr:g}_{args.seed}_{shift:g}_{args.origins}"
           + (f"_{args.label}" if args.label else ""))
    shutil.rmtree(work / out, ignore_errors=True)
    wall, rss = run_measured(cli + command + ["--particles", star, "--reference", "start.mrc", "--out", out,
                                              *shlex.split(args.extra)], work, env)
    truth = read_particles(work / truth_star)
    refined = read_particles(work / out / "particles.star")
    errors = evaluate_poses(refined, truth, symmetry=group, free_rotation=group == "C1").summary()
    frames = half_frames(refined, truth, symmetry=group)      # any turn, modulo the group
    history = json.loads((work / out / "metrics.json").read_text())["iterations"]
    resolution = history[-1]["resolution_angstrom"]
    pixel = refined.pixel_size_angstrom
    half1, half2 = (read_map(work / out / f"half{h}.mrc")[0] for h in (1, 2))
    registered, _ = register_rotation(half1, half2, pixel, max(resolution, 2.5 * pixel))
    row = {"case": args.case, "label": args.label, "code": str(args.code), "n": n, "snr": snr,
           "seed": args.seed, "max_shift_px": shift, "origins": args.origins,
           "extra": args.extra, "wall_s": round(wall, 1),
           "cpu_s": round(LAST_CPU_SECONDS[0], 1), "peak_rss_mib": round(rss),
           "iterations": len(history), "resolution_angstrom": resolution,
           "median_err_deg": errors["median_angular_error_deg"],
           "p90_err_deg": errors["p90_angular_error_deg"],
           "median_shift_err_px": errors["median_shift_error_angstrom"] / refined.pixel_size_angstrom,
           "p90_shift_err_px": errors["p90_shift_error_angstrom"] / refined.pixel_size_angstrom,
           **frames.summary(),
           "half_maps_registered_deg": float(geodesic_distance_deg(registered, np.eye(3))),
           "estep_s": round(sum(h["estep_seconds"] for h in history), 1),
           "frame_corrections_deg": [h.get("frame_correction_deg") for h in history]}
    print(" ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))
    with open(work / "bench_frames.jsonl", "a") as f:
        f.write(json.dumps(row) + "\n")
    print(f"runs kept in {work}")


if __name__ == "__main__":
    main()

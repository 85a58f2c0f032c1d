"""Subtomogram averaging: wedge-aware (constrained) vs plain correlation, missing-wedge bias,
directional FSC and 3D search throughput, side by side on the same subtomograms.

Run from the repository root:

    python benchmarks/bench_sta.py [--n 300] [--snr 0.1] [--work DIR] [--structure cftr|c4] [--sym GROUP]

It simulates subtomograms of the shipped CFTR map Fourier-cropped to 32³ (6 Å/px):
uniform random poses, origins up to ±1.5 px, two tomograms (tilt -60..60° and the
asymmetric -45..65°, both about y), SNR 0.1. Two starting references:

- ``full``: the truth low-passed to 36 Å (three times the Nyquist wavelength);
- ``wedged``: the same with a ±60° missing wedge about y (what averaging one tomogram's
  particles without alignment would give), with that wedge as ``--reference-weight`` for
  the constrained score.

From each, ``cryoalign sta`` runs with the constrained score and with ``--plain-cc``; a
fifth run (``none``) has no reference: ``cryoalign sta`` makes its own ab initio start from
the subtomograms, and its poses are scored with either hand (``allow_flip``). ``--runs``
picks some of them (e.g. ``--runs "full start, constrained" "no reference, constrained"``).
Per run: wall time, CPU seconds, peak RSS; median and 90th-percentile rotation error
after the first iteration (``it1``, against the starting reference) and at the end; the
**wedge bias**: for each particle, ``|cos|`` of the angle between its beam (missing-wedge)
axis in the reference frame, ``A^T z``, and the reference's z axis. Under uniform poses it
is uniform on [0, 1] (mean 0.5); particles pulled into the reference's wedge push it to 1.
The KS p-value against uniform is printed with it, and the same statistic for the true
poses as the control. Then the FSC of each average against the truth in cones (30° half
angle) along z and along x, and the E-step's scores per second with this machine's sgemm
rate measured in the same run. The control row's FSC is the oracle's: the subtomograms
averaged at their true poses (symmetrised with ``--sym``). ``--structure c4`` simulates a C4 structure
(:func:`measure.symmetric_blob_structure`, 32 px) in place of CFTR, scored by each
particle's nearest symmetry mate; ``--sym C4`` runs ``sta --sym C4`` (its global rotation
then restricted to rotations about z).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import mrcfile
import numpy as np
from scipy import stats

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from measure import (  # noqa: E402
    LAST_CPU_SECONDS,
    cryoalign_env,
    gemm_gflops,
    picked_star,
    run_measured,
    symmetric_blob_structure,
)

from cryoalign.density.phantom import load_phantom  # noqa: E402
from cryoalign.fourier.filters import fourier_crop, lowpass  # noqa: E402
from cryoalign.fourier.frequencies import (
    centered_frequencies,  # noqa: E402
    rfft_frequencies,  # noqa: E402
)
from cryoalign.fourier.transforms import irfft_centered, rfft_centered  # noqa: E402
from cryoalign.geometry.rotations import euler_to_matrix  # noqa: E402
from cryoalign.io.mrc import write_map  # noqa: E402
from cryoalign.io.relion import read_particles  # noqa: E402
from cryoalign.optics.wedge import wedge_mask  # noqa: E402
from cryoalign.runs.evaluation import aligned_to  # noqa: E402
from cryoalign.types import TiltGeometry  # noqa: E402
from cryoalign.validate.fsc import fsc  # noqa: E402
from cryoalign.validate.poses import evaluate_poses  # noqa: E402

BOX = 32


def wedge_bias(euler_deg: np.ndarray) -> tuple[float, float]:
    """Mean ``|cos|`` between each particle's beam axis in the reference frame (``A^T z``)
    and the reference z axis, and the KS p-value of those ``|cos|`` against U(0, 1)."""
    beam = euler_to_matrix(euler_deg)[:, 2, :]            # rows: A^T z
    c = np.abs(beam[:, 2])
    return float(c.mean()), float(stats.kstest(c, "uniform").pvalue)


def directional_fsc(average: np.ndarray, truth: np.ndarray, pixel: float) -> tuple[float, float]:
    """Mean FSC against the truth over shells 1..Nyquist-1 in 30° cones along z and x."""
    z = fsc(average, truth, pixel, cone_axis=(0, 0, 1)).values[1:BOX // 2]
    x = fsc(average, truth, pixel, cone_axis=(1, 0, 0)).values[1:BOX // 2]
    return float(np.mean(z)), float(np.mean(x))


def oracle_average(true_set, symmetry: str, work: Path) -> np.ndarray:
    """The wedge-compensated average of the subtomograms at their true poses and origins,
    symmetrised under ``symmetry``, inside the runs' 160 Å sphere (no filter): the oracle."""
    from cryoalign.fourier.filters import soft_sphere_mask
    from cryoalign.geometry.symmetry import point_group
    from cryoalign.reconstruct.backproject import reconstruct_map, symmetrised
    from cryoalign.reconstruct.pipeline import ReconstructConfig
    from cryoalign.refinement.config import RefineConfig
    from cryoalign.runs.inputs import particle_data
    from cryoalign.types import WeightedPoses
    n, pixel = len(true_set), true_set.pixel_size_angstrom
    data = particle_data(true_set.replace(root=str(work / "sim")), RefineConfig.for_subtomograms())
    poses = WeightedPoses(euler_to_matrix(true_set.euler_deg)[:, None],
                          true_set.origins_angstrom[:, None, :] / pixel, np.ones((n, 1)))
    acc = data.accumulate(np.arange(n), poses, ReconstructConfig(apply_ctf=False, threads=2))
    average = reconstruct_map(symmetrised(acc, point_group(symmetry).operators))
    return average * soft_sphere_mask(BOX, 80.0 / pixel)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--snr", type=float, default=0.1)
    ap.add_argument("--max-iter", type=int, default=8)
    ap.add_argument("--work", type=Path, default=None, help="keep the runs here (default: temp)")
    ap.add_argument("--runs", nargs="+", default=None, metavar="NAME",
                    help="only these runs (their names in the table; default: all five)")
    ap.add_argument("--structure", choices=("cftr", "c4"), default="cftr")
    ap.add_argument("--sym", default="C1", metavar="GROUP", help="sta --sym GROUP (C1)")
    args = ap.parse_args()
    scored_sym = "C4" if args.structure == "c4" else "C1"
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_sta_"))
    work.mkdir(parents=True, exist_ok=True)
    volume, pixel = load_phantom()
    truth = fourier_crop(volume, BOX)
    pixel *= volume.shape[0] / BOX
    if args.structure == "c4":
        truth = symmetric_blob_structure("C4", BOX, n_blobs=16, sigma_px=1.2)
    write_map(work / "truth.mrc", truth, pixel)
    start = lowpass(truth, 36.0, pixel)
    write_map(work / "start_full.mrc", start, pixel)
    wedge = TiltGeometry(-60.0, 60.0)
    wedged = irfft_centered(rfft_centered(start, 3) * wedge_mask(rfft_frequencies((BOX,) * 3), wedge),
                            (BOX,) * 3)
    write_map(work / "start_wedged.mrc", wedged.astype(np.float32), pixel)
    write_map(work / "start_wedged_weight.mrc", wedge_mask(centered_frequencies((BOX,) * 3), wedge), pixel)
    cli = [sys.executable, "-m", "cryoalign.cli.main"]
    env = cryoalign_env(ROOT)
    if not (work / "sim" / "particles.star").exists():
        run_measured(cli + ["simulate", "subtomo", "--map", "truth.mrc", "--out", "sim", "--n",
                            str(args.n), "--snr", str(args.snr), "--tilt-range=-60,60",
                            "--tilt-range=-45,65", "--max-shift-px", "1.5", "--seed", "11"], work, env)
    true_set = read_particles(work / "sim" / "particles.star")
    rows = [{"run": "truth (control)", **dict(zip(("bias_mean_abs_cos", "bias_ks_p"),
                                                  wedge_bias(true_set.euler_deg))),
             "fsc_truth_0.5_angstrom": fsc(oracle_average(true_set, args.sym, work), truth,
                                           pixel).resolution_angstrom(0.5)}]
    runs = [("full", "constrained", []), ("full", "plain", ["--plain-cc"]),
            ("wedged", "constrained", ["--reference-weight", "start_wedged_weight.mrc"]),
            ("wedged", "plain", ["--plain-cc"]), ("none", "constrained", [])]
    label = {"full": "full start", "wedged": "wedged start", "none": "no reference"}
    if args.runs is not None:
        runs = [r for r in runs if f"{label[r[0]]}, {r[1]}" in args.runs]
    scores = seconds = flop = 0.0
    for start_name, score, extra in runs:
        out = f"sta_{start_name}_{score}"
        shutil.rmtree(work / out, ignore_errors=True)
        reference = [] if start_name == "none" else ["--reference", f"start_{start_name}.mrc"]
        picked_star(work / "sim")
        wall, rss = run_measured(cli + ["sta", "--particles", "sim/picked.star", *reference, "--out", out,
                                        "--diameter", "160", "--max-iter", str(args.max_iter),
                                        "--threads", "2", "--sym", args.sym] + extra, work, env)
        refined = read_particles(work / out / "particles.star")
        flip = start_name == "none"             # a reference-free map has a hand of its own
        def scored(found, flip=flip):
            return evaluate_poses(found, true_set, allow_flip=flip, symmetry=scored_sym,
                                  free_rotation=args.sym == "C1").summary()
        summary = scored(refined)
        history = json.loads((work / out / "metrics.json").read_text())["iterations"]
        average = mrcfile.read(work / out / "map.mrc")
        row = {"run": f"{label[start_name]}, {score}", "wall_s": wall, "cpu_s": LAST_CPU_SECONDS[0],
               "peak_rss_mib": rss, "iterations": len(history),
               "median_err_deg": summary["median_angular_error_deg"],
               "p90_err_deg": summary["p90_angular_error_deg"]}
        row["bias_mean_abs_cos"], row["bias_ks_p"] = wedge_bias(refined.euler_deg)
        first = read_particles(work / out / "iterations" / "it_001" / "particles.star")
        row["it1_median_err_deg"] = scored(first)["median_angular_error_deg"]
        row["it1_bias_mean_abs_cos"], row["it1_bias_ks_p"] = wedge_bias(first.euler_deg)
        if flip:                                 # its map, onto the truth's frame and hand
            average = aligned_to(average, truth, pixel)
        row["fsc_z"], row["fsc_x"] = directional_fsc(average, truth, pixel)
        row["fsc_truth_0.5_angstrom"] = fsc(average, truth, pixel).resolution_angstrom(0.5)
        rows.append(row)
        scores += sum(h["scores_evaluated"] for h in history)
        seconds += sum(h["estep_seconds"] for h in history)
        flop += sum(h["estep_flop"] for h in history)
    print(f"# STA benchmark: {args.n} subtomograms {BOX}³ of {args.structure}, {pixel:g} Å/px, SNR "
          f"{args.snr}, tilts -60..60 and -45..65 about y, origins ±1.5 px; sta --sym {args.sym}")
    cols = [("wall_s", "wall s"), ("cpu_s", "CPU s"), ("peak_rss_mib", "peak MiB"),
            ("it1_median_err_deg", "it1 med°"), ("it1_bias_mean_abs_cos", "it1 |cos|"),
            ("it1_bias_ks_p", "it1 KS p"),
            ("iterations", "iters"), ("median_err_deg", "median°"), ("p90_err_deg", "p90°"),
            ("bias_mean_abs_cos", "mean|cos|"), ("bias_ks_p", "KS p"), ("fsc_z", "FSC z"),
            ("fsc_x", "FSC x"), ("fsc_truth_0.5_angstrom", "FSC0.5 Å")]
    print(f"{'run':<26}" + "".join(f"{h:>11}" for _, h in cols))
    for r in rows:
        print(f"{r['run']:<26}" + "".join(
            f"{r[c]:>11.3g}" if r.get(c) is not None else f"{'':>11}" for c, _ in cols))
    peak = gemm_gflops()
    print(f"3D search: {scores:.3g} subtomogram x orientation x origin scores in {seconds:.1f} s of "
          f"E-step = {scores / seconds:.3g} scores/s (4 runs); {flop / seconds / 1e9:.2f} GFLOP/s "
          f"in GEMMs = {100 * flop / seconds / 1e9 / peak:.0f}% of this machine's sgemm {peak:.1f} GFLOP/s")
    (work / "bench_sta.json").write_text(json.dumps(rows, indent=2, default=float) + "\n")
    print(f"runs kept in {work}")


if __name__ == "__main__":
    main()

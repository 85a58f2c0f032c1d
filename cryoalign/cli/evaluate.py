"""Compare a refinement run with the truth: angular and shift errors, FSC against the true map.

Example usage:
  cryoalign evaluate --run run1 --truth sim/particles.star --truth-map sim/truth.mrc

Angular errors are geodesic, after the best global rotation of the pose set (and, with
--allow-flip, a handedness flip). For subtomograms the FSC against the truth is also
given within 30° cones about z (the beam) and x (directional FSC). Writes DIR/evaluation.json, DIR/angular_error.png and,
with --truth-map, DIR/fsc_truth.png and DIR/fsc_truth.csv.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cryoalign.errors import InputError


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", type=Path, required=True, help="run folder of cryoalign refine")
    parser.add_argument("--truth", type=Path, required=True, help="STAR file with the true poses")
    parser.add_argument("--truth-map", type=Path, default=None, help="the true map (MRC)")
    parser.add_argument("--allow-flip", action="store_true",
                        help="also try the mirror hand (reference-free runs)")


def main(args: argparse.Namespace) -> int:
    import json

    import numpy as np
    from matplotlib.figure import Figure

    from cryoalign.io.fsc_table import write_fsc_csv
    from cryoalign.io.mrc import read_map
    from cryoalign.io.relion import read_particles
    from cryoalign.io.rundir import write_json
    from cryoalign.plotting.fsc import fsc_figure
    from cryoalign.validate.fsc import fsc
    from cryoalign.validate.poses import evaluate_poses

    estimated = read_particles(args.run / "particles.star")
    truth = read_particles(args.truth)
    result = evaluate_poses(estimated, truth, args.allow_flip)
    summary = result.summary()
    if args.truth_map is not None:
        refined, pixel = read_map(args.run / "map.mrc")
        true_map, _ = read_map(args.truth_map)
        if true_map.shape != refined.shape:
            raise InputError(f"{args.truth_map}: box {true_map.shape} differs from {args.run / 'map.mrc'}")
        curve = fsc(refined, true_map, estimated.pixel_size_angstrom)
        summary["fsc_truth_0.5_angstrom"] = curve.resolution_angstrom(0.5)
        if estimated.dimensionality == 3:       # anisotropy: along the beam (z) vs across (x)
            for name, axis in (("z", (0, 0, 1)), ("x", (1, 0, 0))):
                cone = fsc(refined, true_map, estimated.pixel_size_angstrom, cone_axis=axis)
                summary[f"fsc_truth_{name}_cone30_0.5_angstrom"] = cone.resolution_angstrom(0.5)
                summary[f"fsc_truth_{name}_cone30_mean"] = float(np.mean(cone.values[1:]))
        write_fsc_csv(args.run / "fsc_truth.csv", {"map vs truth": curve})
        fsc_figure({"map vs truth": curve}).savefig(args.run / "fsc_truth.png", dpi=150)
    metrics = args.run / "metrics.json"
    if metrics.exists():
        history = json.loads(metrics.read_text()).get("iterations", [])
        if history:
            from cryoalign.refine.loop import gold_standard_resolution
            summary["half_map_fsc_0.143_angstrom"] = gold_standard_resolution(history)
    write_json(args.run / "evaluation.json", summary)
    fig = Figure(figsize=(5, 3.2))
    ax = fig.add_subplot(1, 1, 1)
    ax.hist(np.clip(result.angular_error_deg, 0, 20), bins=80, range=(0, 20))
    ax.axvline(summary["median_angular_error_deg"], color="k", ls="--", lw=1, label="median")
    ax.set_xlabel("angular error (deg; > 20 shown at 20)")
    ax.set_ylabel("particles")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.run / "angular_error.png", dpi=150)
    for key, value in summary.items():
        print(f"{key:32s} {value:.3f}" if isinstance(value, float) else f"{key:32s} {value}")
    return 0

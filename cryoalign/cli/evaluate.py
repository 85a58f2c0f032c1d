"""Compare a refinement run with the truth: angular and shift errors, FSC against the true map.

Example usage:
  cryoalign evaluate --run run1 --truth sim/particles.star --truth-map sim/truth.mrc

Angular errors are geodesic, after the best global rotation of the pose set (and, with
--allow-flip, a handedness flip); with --sym (or a run refined with a point group), each
pose's nearest symmetry mate counts. For subtomograms the FSC against the truth is also
given within 30° cones about z (the beam) and x (directional FSC). With the run's half sets
(rlnRandomSubset), each half's frame is measured too: how far its poses are turned from the
truth's (for a run started from a map of the truth: the reference's frame) and from the other
half's, with the bootstrap precision (frame_* keys). A run that wrote pose sigmas
(rlnCryoalignAngularSigmaDeg, rlnCryoalignOriginSigmaAngst, rlnCryoalignModeAngularSigmaDeg)
gets the predicted errors beside the measured ones (pose_calibration, origin_calibration,
mode_pose_calibration: the fractions within 1 and 2 sigma against the law's, overall and per
quartile of sigma), the other-mode probability beside the fraction of poses that far off
(other_mode_calibration) and DIR/calibration.png. Writes
DIR/evaluation.json, DIR/angular_error.png and, with --truth-map, DIR/fsc_truth.png and
DIR/fsc_truth.csv.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", type=Path, required=True, help="run folder of cryoalign refine")
    parser.add_argument("--truth", type=Path, required=True, help="STAR file with the true poses")
    parser.add_argument("--truth-map", type=Path, default=None, help="the true map (MRC)")
    parser.add_argument("--allow-flip", action="store_true",
                        help="reference-free runs: also try the mirror hand for the poses, and "
                             "align the map onto --truth-map (rotation, shift, hand) before its FSC")
    parser.add_argument("--sym", default=None, metavar="GROUP",
                        help="count each pose's nearest symmetry mate under this point group "
                             "(default: the group the run was refined with)")


def main(args: argparse.Namespace) -> int:
    from cryoalign.runs.evaluation import evaluate_run, write_evaluation
    evaluation = evaluate_run(args.run, args.truth, args.truth_map, args.allow_flip, args.sym)
    write_evaluation(args.run, evaluation)
    from cryoalign.validate.calibration import describe_calibration
    for key, value in evaluation.summary.items():
        if isinstance(value, dict):
            print(f"{key:32s} {describe_calibration(value)}")
        else:
            print(f"{key:32s} {value:.3f}" if isinstance(value, float) else f"{key:32s} {value}")
    return 0

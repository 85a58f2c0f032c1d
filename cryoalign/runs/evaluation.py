"""``cryoalign.evaluate_run``: a refinement compared with the truth it was simulated from.

Angular errors are geodesic, after the best global rotation of the pose set (and, with
``allow_flip``, a handedness flip) (:mod:`cryoalign.validate.poses`); the map's FSC
against the true map, and for subtomograms within 30° cones about z (the beam) and x.
:func:`write_evaluation` writes what ``cryoalign evaluate`` leaves in a run folder.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cryoalign.errors import InputError
from cryoalign.geometry.symmetry import point_group
from cryoalign.io.fsc_table import write_fsc_csv
from cryoalign.io.mrc import atomic_target, read_map
from cryoalign.io.relion import read_particles
from cryoalign.io.relion_write import ANGULAR_SIGMA, MODE_SIGMA, ORIGIN_SIGMA, OTHER_MODE
from cryoalign.io.rundir import read_metrics, write_json
from cryoalign.refinement.config import RefineConfig
from cryoalign.refinement.plan import other_mode_near_deg
from cryoalign.refinement.schedule import gold_standard_resolution
from cryoalign.runs.refine_run import RefineResult
from cryoalign.types import FSCCurve, ParticleSet
from cryoalign.validate.calibration import error_calibration, mode_calibration
from cryoalign.validate.fsc import fsc
from cryoalign.validate.poses import PoseEvaluation, evaluate_poses, half_frames

PathLike = str | Path


@dataclass(frozen=True)
class RunEvaluation:
    """Poses and map against the truth: the per-particle errors (``poses``), the map's FSC
    against the true map (``None`` without one), the directional FSCs of subtomograms
    (``{"z": ..., "x": ...}``), the run's angular sigmas ``(N,)`` (``None``: it wrote none)
    and ``summary``, the figures of ``evaluation.json`` (with sigmas, their calibration:
    :func:`cryoalign.validate.calibration.error_calibration`)."""

    poses: PoseEvaluation
    summary: dict
    fsc_truth: FSCCurve | None = None
    cone_fsc: dict[str, FSCCurve] = field(default_factory=dict)
    sigmas_deg: np.ndarray | None = None


def _run_outputs(run: RefineResult | PathLike
                 ) -> tuple[ParticleSet, np.ndarray, str, float | None, dict]:
    """(refined particles, map, the map's name, gold-standard resolution, the run's config
    as a dict) of a result or a run folder."""
    if isinstance(run, RefineResult):
        return (run.particles, run.map, "the result's map", run.resolution_angstrom,
                run.config.to_dict())
    folder = Path(run)
    metrics = folder / "metrics.json"
    resolution, config = None, {}
    if metrics.exists():
        head, history = read_metrics(metrics)
        resolution = gold_standard_resolution(history)
        config = head.get("config", {})
    return (read_particles(folder / "particles.star"), read_map(folder / "map.mrc")[0],
            str(folder / "map.mrc"), resolution, config)


def evaluate_run(run: RefineResult | PathLike, truth: ParticleSet | PathLike,
                 truth_map: np.ndarray | PathLike | None = None,
                 allow_flip: bool = False, symmetry: str | None = None) -> RunEvaluation:
    """Compare a refinement (a :class:`~cryoalign.runs.refine_run.RefineResult` or a run
    folder) with the true poses (a STAR path or a ParticleSet, the same particles in the
    same order) and, if given, the true map (an MRC path or a ``(D, D, D)`` array).
    ``allow_flip`` (reference-free runs) also tries the mirror hand for the poses, and
    aligns the map onto the true one (rotation, shift, hand) before its FSC. ``symmetry``
    (default: the group the run was refined with): errors are those of each pose's nearest
    symmetry mate; for a run refined with that group the global rotation is restricted to
    those that commute with it, for one refined without it (C1) any rotation is allowed."""
    estimated, refined, map_name, resolution, config = _run_outputs(run)
    refined_with = config.get("symmetry", "C1")
    truth = truth if isinstance(truth, ParticleSet) else read_particles(truth)
    symmetry = refined_with if symmetry is None else point_group(symmetry).name
    poses = evaluate_poses(estimated, truth, allow_flip, symmetry,
                           free_rotation=point_group(refined_with).is_trivial)
    summary = poses.summary()
    summary["symmetry"] = symmetry
    if estimated.random_subset is not None and set(np.unique(estimated.random_subset)) == {1, 2}:
        summary.update(half_frames(estimated, truth, symmetry=symmetry,
                                   free_rotation=point_group(refined_with).is_trivial,
                                   flipped=poses.flipped).summary())
    if ANGULAR_SIGMA in estimated.extra:
        summary["pose_calibration"] = error_calibration(poses.angular_error_deg,
                                                        np.asarray(estimated.extra[ANGULAR_SIGMA], float), 3)
    if MODE_SIGMA in estimated.extra:
        summary["mode_pose_calibration"] = error_calibration(
            poses.angular_error_deg, np.asarray(estimated.extra[MODE_SIGMA], float), 3)
    if OTHER_MODE in estimated.extra:
        summary["other_mode_calibration"] = mode_calibration(
            poses.angular_error_deg, np.asarray(estimated.extra[OTHER_MODE], float),
            other_mode_near_deg(config.get("global_step_deg", RefineConfig.global_step_deg)))
    if ORIGIN_SIGMA in estimated.extra:
        summary["origin_calibration"] = error_calibration(poses.shift_error_angstrom,
                                                          np.asarray(estimated.extra[ORIGIN_SIGMA], float),
                                                          estimated.dimensionality)
    curve, cones = None, {}
    if truth_map is not None:
        true_map = read_map(truth_map)[0] if isinstance(truth_map, (str, Path)) else np.asarray(truth_map)
        if true_map.shape != refined.shape:
            raise InputError(f"{truth_map if isinstance(truth_map, (str, Path)) else 'truth map'}: box "
                             f"{true_map.shape}: expected that of {map_name}, {refined.shape}")
        pixel = estimated.pixel_size_angstrom
        if allow_flip:               # a reference-free map sits in a frame and hand of its own
            refined = aligned_to(refined, true_map, pixel)
            summary["map_aligned_to_truth"] = True
        curve = fsc(refined, true_map, pixel)
        summary["fsc_truth_0.5_angstrom"] = curve.resolution_angstrom(0.5)
        if estimated.dimensionality == 3:       # anisotropy: along the beam (z) vs across (x)
            for name, axis in (("z", (0, 0, 1)), ("x", (1, 0, 0))):
                cones[name] = cone = fsc(refined, true_map, pixel, cone_axis=axis)
                summary[f"fsc_truth_{name}_cone30_0.5_angstrom"] = cone.resolution_angstrom(0.5)
                summary[f"fsc_truth_{name}_cone30_mean"] = float(np.mean(cone.values[1:]))
    if resolution is not None:
        summary["half_map_fsc_0.143_angstrom"] = resolution
    sigmas = (np.asarray(estimated.extra[ANGULAR_SIGMA], float) if ANGULAR_SIGMA in estimated.extra
              else None)
    return RunEvaluation(poses, summary, curve, cones, sigmas)


def aligned_to(volume: np.ndarray, reference: np.ndarray, pixel_size_angstrom: float) -> np.ndarray:
    """``volume`` rotated, shifted and, if that fits better, mirrored onto ``reference``
    (:func:`cryoalign.validate.agreement.aligned_onto`)."""
    from cryoalign.validate.agreement import aligned_onto
    return aligned_onto(volume, reference, pixel_size_angstrom)[0]


def write_evaluation(folder: PathLike, evaluation: RunEvaluation) -> None:
    """Write ``evaluation.json``, ``angular_error.png`` and, with a true map,
    ``fsc_truth.csv`` and ``fsc_truth.png`` into ``folder`` (each atomically)."""
    from cryoalign.plotting.evaluation import angular_error_figure
    from cryoalign.plotting.fsc import fsc_figure
    folder = Path(folder)
    figures = {"angular_error.png": angular_error_figure(evaluation.poses.angular_error_deg,
                                                         evaluation.summary["median_angular_error_deg"])}
    if evaluation.sigmas_deg is not None:
        from cryoalign.plotting.calibration import calibration_figure
        figures["calibration.png"] = calibration_figure(evaluation.poses.angular_error_deg,
                                                        evaluation.sigmas_deg,
                                                        "pose sigmas against the truth")
    if evaluation.fsc_truth is not None:
        write_fsc_csv(folder / "fsc_truth.csv", {"map vs truth": evaluation.fsc_truth})
        figures["fsc_truth.png"] = fsc_figure({"map vs truth": evaluation.fsc_truth})
    for name, figure in figures.items():
        with atomic_target(folder / name) as tmp:
            figure.savefig(tmp, dpi=150, format="png")
    write_json(folder / "evaluation.json", evaluation.summary)

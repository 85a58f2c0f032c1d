"""Refinement end to end on a small simulated dataset: poses recovered, outputs, resume."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import assert_unfiltered_halves

from cryoalign.cli.main import main as cli
from cryoalign.io.mrc import write_map
from cryoalign.io.relion import read_particles
from cryoalign.io.rundir import load_state
from cryoalign.validate.poses import evaluate_poses

ARGS = ["--diameter", "170", "--shift-range", "2", "--threads", "2", "--chunk-size", "200"]


@pytest.fixture(scope="module")
def small_dataset(cftr_refine_dataset):
    """400 particles of CFTR at 32 px (6 Å/px), SNR 0.5, and a 40 Å start (a copy of its
    own: a test writes STAR files into sim/)."""
    return cftr_refine_dataset(400, private="refine")


def refine(folder, out, *extra):
    return cli(["refine", "--particles", str(folder / "sim" / "particles.star"), "--reference",
                str(folder / "start.mrc"), "--out", str(out)] + ARGS + list(extra))


def test_refinement_recovers_the_true_poses(small_dataset, tmp_path):
    out = tmp_path / "run"
    assert refine(small_dataset, out, "--max-iter", "4") == 0
    truth = read_particles(small_dataset / "sim" / "particles.star")
    result = evaluate_poses(read_particles(out / "particles.star"), truth).summary()
    assert result["median_angular_error_deg"] < 5.0     # Nyquist is 12 Å here
    assert result["median_shift_error_angstrom"] < 0.5 * 6.0
    for name in ("map.mrc", "half1.mrc", "half2.mrc", "fsc.csv", "metrics.json", "fsc.png", "coverage.png",
                 "angular_distribution.png", "pose_change.png", "run.log", "run.json"):
        assert (out / name).stat().st_size > 0, name
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["seed"] == 0 and len(metrics["iterations"]) == 4
    resolutions = [h["resolution_angstrom"] for h in metrics["iterations"]]
    assert resolutions[-1] < 40.0                      # better than the starting low-pass
    subsets = read_particles(out / "particles.star").random_subset
    assert set(np.unique(subsets)) == {1, 2}
    # the run's STAR files name the input stacks correctly from where they are
    from cryoalign.io.relion import load_particle_images
    original = load_particle_images(truth, np.array([0, 399]))
    for star in (out / "particles.star", out / "iterations" / "it_004" / "particles.star"):
        np.testing.assert_array_equal(load_particle_images(read_particles(star), np.array([0, 399])),
                                      original)
    assert_unfiltered_halves(out, 170.0)



def test_continue_gives_the_same_result_as_an_uninterrupted_run(small_dataset, tmp_path):
    straight, resumed = tmp_path / "a", tmp_path / "b"
    assert refine(small_dataset, straight, "--max-iter", "3") == 0
    assert refine(small_dataset, resumed, "--max-iter", "2") == 0
    assert refine(small_dataset, resumed, "--max-iter", "3", "--continue") == 0
    a = load_state(straight / "iterations" / "it_003" / "state.npz")
    b = load_state(resumed / "iterations" / "it_003" / "state.npz")
    np.testing.assert_array_equal(a.rotations, b.rotations)
    np.testing.assert_array_equal(a.references, b.references)


def test_a_new_run_refuses_a_folder_holding_another_run(small_dataset, tmp_path, capsys):
    out = tmp_path / "run"
    assert refine(small_dataset, out, "--max-iter", "1") == 0
    assert refine(small_dataset, out, "--max-iter", "1") == 2
    assert "already holds a run" in capsys.readouterr().err
    assert refine(small_dataset, out, "--max-iter", "2", "--continue", "--diameter", "120") == 2
    assert "different run" in capsys.readouterr().err


@pytest.mark.relion
def test_relion_reconstructs_from_the_refined_star(small_dataset, tmp_path):
    """RELION reads the run's particles.star as it is (run in its folder, as RELION resolves
    names against the working directory) and its map agrees with ours."""
    import mrcfile
    from relion_tools import run_relion

    from cryoalign.validate.fsc import fsc
    out = tmp_path / "run"
    assert refine(small_dataset, out, "--max-iter", "2") == 0
    run_relion(["relion_reconstruct", "--i", "particles.star", "--o", "relion.mrc", "--ctf"], out)
    curve = fsc(mrcfile.read(out / "relion.mrc"), mrcfile.read(out / "map.mrc"), 6.0)
    assert curve.values[1:8].min() > 0.8


def test_jax_kernel_refines_to_the_numpy_kernels_poses(small_dataset, tmp_path):
    """One global iteration with the XLA kernels (global search, local passes, insertion)
    picks the numpy kernels' poses (float32 rounding may flip a near-tie; at most 1% of the
    particles)."""
    assert refine(small_dataset, tmp_path / "np", "--max-iter", "1") == 0
    assert refine(small_dataset, tmp_path / "jax", "--max-iter", "1", "--kernel", "jax") == 0
    from cryoalign.geometry.rotations import euler_to_matrix, geodesic_distance_deg
    a, b = (read_particles(tmp_path / f / "particles.star") for f in ("np", "jax"))
    differ = geodesic_distance_deg(euler_to_matrix(a.euler_deg), euler_to_matrix(b.euler_deg)) > 0.01
    assert differ.mean() <= 0.01


def test_global_iterations_0_refines_the_stars_own_poses_locally(small_dataset, tmp_path, capsys):
    """From the true poses turned by 5° about random axes (written into a STAR), a local-only
    refinement against the truth finds them again; a STAR without angles is refused."""
    from cryoalign.geometry.rotations import (
        euler_to_matrix,
        geodesic_distance_deg,
        matrix_to_euler,
        rotvec_to_matrix,
    )
    from cryoalign.io.relion import write_particles
    truth = read_particles(small_dataset / "sim" / "particles.star")
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(len(truth), 3))
    turn = rotvec_to_matrix(np.deg2rad(5.0) * axes / np.linalg.norm(axes, axis=1, keepdims=True))
    start = truth.replace(euler_deg=matrix_to_euler(turn @ euler_to_matrix(truth.euler_deg)))
    write_particles(small_dataset / "sim" / "turned.star", start)
    args = ["refine", "--particles", str(small_dataset / "sim" / "turned.star"), "--reference",
            str(small_dataset / "truth.mrc"), "--ini-lowpass", "15", "--global-iterations", "0",
            "--max-iter", "1"] + ARGS
    assert cli(args + ["--out", str(tmp_path / "local")]) == 0
    found = read_particles(tmp_path / "local" / "particles.star")
    error = geodesic_distance_deg(euler_to_matrix(found.euler_deg), euler_to_matrix(truth.euler_deg))
    assert np.median(error) < 2.5                       # from 5.0 at the start
    metrics = json.loads((tmp_path / "local" / "metrics.json").read_text())["iterations"][0]
    assert metrics["search"].startswith("local") and 3.0 < metrics["median_angular_change_deg"] < 7.0
    write_particles(small_dataset / "sim" / "no_angles.star",
                    truth.replace(euler_deg=np.zeros((len(truth), 3))))
    args[2] = str(small_dataset / "sim" / "no_angles.star")
    assert cli(args + ["--out", str(tmp_path / "refused")]) == 2
    assert "rlnAngleRot/Tilt/Psi are missing" in capsys.readouterr().err


def test_a_solvent_mask_from_the_user_replaces_the_dynamic_one(small_dataset, tmp_path, capsys):
    from cryoalign.fourier.filters import soft_sphere_mask
    from cryoalign.io.mrc import read_map
    from cryoalign.reconstruct.masks import dynamic_mask
    truth, pixel = read_map(small_dataset / "truth.mrc")
    mask = dynamic_mask(truth, pixel, dilate_angstrom=12.0)
    write_map(tmp_path / "mask.mrc", mask, pixel)
    assert refine(small_dataset, tmp_path / "run", "--max-iter", "1", "--solvent-mask",
                  str(tmp_path / "mask.mrc")) == 0
    used, _ = read_map(tmp_path / "run" / "mask.mrc")
    sphere = soft_sphere_mask(32, 0.5 * 170 / pixel, 3.0)
    np.testing.assert_allclose(used, mask * sphere, atol=1e-6)
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert run["inputs"]["solvent_mask"]["sha256"]
    write_map(tmp_path / "bad.mrc", 5 * mask, pixel)
    assert refine(small_dataset, tmp_path / "bad", "--max-iter", "1", "--solvent-mask",
                  str(tmp_path / "bad.mrc")) == 2
    assert "bad.mrc: values" in capsys.readouterr().err


def _history(*records, global_count=2, far=()):
    """Iteration records with the fields the stop rule reads set (the first
    ``global_count`` searched globally; ``far``: their far-move fractions)."""
    from cryoalign.refinement.state import IterationRecord
    far = tuple(far) + (None,) * (len(records) - len(far))
    return [IterationRecord(iteration=i + 1, resolution_angstrom=res, final_iteration=final, search="",
                            global_search=i < global_count, radius_shells=0.0,
                            far_move_fraction=f, median_angular_change_deg=change,
                            p90_angular_change_deg=None, median_shift_change_px=None, mean_score=0.0,
                            likelihood_scale=(1.0, 1.0), estep_seconds=0.0, mstep_seconds=0.0,
                            scores_evaluated=0.0, estep_flop=0.0)
            for i, ((res, change, final), f) in enumerate(zip(records, far))]


def test_global_search_goes_on_while_particles_still_move_far():
    """Past ``global_iterations``, the exhaustive search continues while the last global
    iteration moved more than ``global_settled_fraction`` of the particles by over two
    global steps, up to ``max_global_iterations`` in all; never after a local iteration."""
    from types import SimpleNamespace

    from cryoalign.refinement.config import RefineConfig
    from cryoalign.refinement.schedule import converged, global_search_next
    config = RefineConfig(global_iterations=2, max_global_iterations=4, global_settled_fraction=0.02)

    def state(*far_fractions, global_count=None):
        history = _history(*[(10.0, 1.0, False)] * len(far_fractions),
                           global_count=len(far_fractions) if global_count is None else global_count,
                           far=far_fractions)
        return SimpleNamespace(iteration=len(history), history=history)

    assert global_search_next(state(), config) and global_search_next(state(None), config)
    assert global_search_next(state(None, 0.30), config)                 # 30% moved far: again
    assert not global_search_next(state(None, 0.01), config)             # settled
    assert global_search_next(state(None, 0.30, 0.05), config)           # iteration 4 <= 4
    assert not global_search_next(state(None, 0.30, 0.05, 0.05), config)  # the cap
    assert not global_search_next(state(None, 0.30, 0.0, global_count=2), config)  # 3 was local
    capped = RefineConfig(global_iterations=2, max_global_iterations=2)
    assert not global_search_next(state(None, 0.30), capped)
    assert not converged(state(None, 0.30, 0.0), config)                 # still global: no stop
    assert global_search_next(state(None, 0.30, 0.0), config) is False


def test_stop_rule_then_one_final_iteration_then_finished():
    from types import SimpleNamespace

    from cryoalign.refinement.config import RefineConfig
    from cryoalign.refinement.schedule import converged, finished, gold_standard_resolution
    config = RefineConfig(global_iterations=2, max_iter=10)
    from dataclasses import replace
    steady = [(20.0, None, False), (12.0, 30.0, False), (10.0, 3.0, False), (9.99, 0.5, False)]
    settled_at_once = [(20.0, None, False), (12.0, 30.0, False), (11.99, 0.5, False)]
    first_local = SimpleNamespace(iteration=3, history=_history(*settled_at_once))
    assert not converged(first_local, config)                             # the one after a global one
    second_local = SimpleNamespace(iteration=4, history=_history(*settled_at_once, (11.98, 0.4, False)))
    assert converged(second_local, config)
    assert converged(first_local, replace(config, min_local_iterations=1))   # the subtomograms' rule
    assert RefineConfig.for_subtomograms().min_local_iterations == 1
    state = SimpleNamespace(iteration=4, history=_history(*steady))
    assert converged(state, config) and not finished(state, config)      # the final one is due
    assert gold_standard_resolution(state.history) == 9.99
    assert finished(state, replace(config, final_iteration=False))
    final = SimpleNamespace(iteration=5, history=_history(*steady, (9.5, 0.3, True)))
    assert finished(final, config)
    assert gold_standard_resolution(final.history) == 9.5                # its halves are apart too
    moving = SimpleNamespace(iteration=4, history=_history(*steady[:3], (9.0, 2.0, False)))
    assert not converged(moving, config) and not finished(moving, config)
    assert finished(moving, replace(config, max_iter=4))                  # max_iter: no final one
    assert gold_standard_resolution([]) is None
    settling = SimpleNamespace(iteration=4, history=_history(*steady[:3], (9.99, 1.3, False)))
    assert not converged(settling, config)                                # 1.3° > 1° and > 0.94°
    assert converged(settling, replace(config, finest_step_deg=1.875))    # within one finest step


def test_a_converged_run_ends_with_a_final_iteration_whose_halves_stay_apart(small_dataset, tmp_path):
    """After the stop rule holds, one more iteration searches each half against its own
    reference (as RELION auto-refine's last iteration does) and gives posterior-mean poses
    no worse than the iteration before; the delivered half maps, FSC and reported
    resolution are that final iteration's. ``--no-final-iteration`` stops at the stop rule."""
    from cryoalign.geometry.rotations import align_rotation_sets, euler_to_matrix, geodesic_distance_deg
    out = tmp_path / "run"
    assert refine(small_dataset, out, "--max-iter", "10") == 0
    history = json.loads((out / "metrics.json").read_text())["iterations"]
    n = len(history)
    assert n < 10 and history[-1]["final_iteration"] and not any(h["final_iteration"] for h in history[:-1])
    # global searches: the first two, then only while the one before moved > 5% by > 30°
    assert history[0]["global_search"] and history[1]["global_search"] and not history[-2]["global_search"]
    for before, record in zip(history[1:], history[2:]):
        if record["global_search"]:
            assert before["global_search"] and before["far_move_fraction"] > 0.05
    assert "posterior-mean" in history[-1]["search"] and "final iteration" in history[-1]["search"]
    # the delivered half maps and FSC are the final iteration's
    last = out / "iterations" / f"it_{n:03d}"
    for name in ("half1.mrc", "half2.mrc", "map.mrc", "fsc.csv"):
        assert (out / name).read_bytes() == (last / name).read_bytes(), name
    # ... a new FSC, not the one before (the resolution itself, a whole number of shells,
    # may well repeat)
    before = out / "iterations" / f"it_{n - 1:03d}"
    assert (last / "fsc.csv").read_bytes() != (before / "fsc.csv").read_bytes()
    table = np.genfromtxt(out / "fsc.csv", delimiter=",", names=True)
    below = np.nonzero(table["fsc_half_maps"][1:] < 0.143)[0]
    if below.size:                  # the reported resolution is where the FSC crosses 0.143 ...
        crossing = table["resolution_angstrom"][1:][below[0] - 1 : below[0] + 1]
        assert len(crossing) == 2 and crossing[1] <= history[-1]["resolution_angstrom"] <= crossing[0]
    else:                           # ... or Nyquist, if it stays above
        assert history[-1]["resolution_angstrom"] == pytest.approx(table["resolution_angstrom"][1:].min())
    truth = euler_to_matrix(read_particles(small_dataset / "sim" / "particles.star").euler_deg)

    def median_error(rotations):
        return np.median(geodesic_distance_deg(align_rotation_sets(rotations, truth)[2], truth))

    before = load_state(out / "iterations" / f"it_{n - 1:03d}" / "state.npz")
    final = load_state(last / "state.npz")
    assert median_error(final.rotations) <= median_error(before.rotations) + 0.05
    _check_pose_sigmas_against_the_truth(small_dataset, out, final)
    log = (out / "run.log").read_text()
    assert f"gold-standard resolution {history[-1]['resolution_angstrom']:.2f}" in log
    assert refine(small_dataset, tmp_path / "apart", "--max-iter", "10", "--no-final-iteration") == 0
    apart = json.loads((tmp_path / "apart" / "metrics.json").read_text())["iterations"]
    assert len(apart) == n - 1 and not any(h["final_iteration"] for h in apart)
    _check_final_iteration_keeps_the_halves_apart(small_dataset, out, before, final)


def _check_pose_sigmas_against_the_truth(folder, out, final):
    """The final iteration writes each particle's angular and origin sigma and other-mode
    probability, and the sigmas predict the errors against the truth: the predicted median
    within 30%, the fraction within 1 sigma within 0.1 of the law's (0.199 for angles, 0.393
    for 2D origins), and within 2 sigma at least 0.55 (the law: 0.739 and 0.865; measured here
    0.63 for angles, whose errors have a heavier tail than the Gaussian). Sigmas as they were
    first made, from the lattice's moments or against the particle's own half, put 0.48 and
    0.52 within 2 sigma on the 64-px benchmark (docs/uncertainty.md)."""
    from cryoalign.runs.evaluation import evaluate_run
    refined = read_particles(out / "particles.star")
    angular = np.asarray(refined.extra["rlnCryoalignAngularSigmaDeg"])
    assert np.all(np.isfinite(angular) & (angular > 0))
    np.testing.assert_allclose(angular, final.pose_sigmas[:, 0], rtol=1e-6)
    summary = evaluate_run(out, folder / "sim" / "particles.star").summary
    for key, law in (("pose_calibration", (0.199, 0.739)), ("origin_calibration", (0.393, 0.865))):
        c = summary[key]
        assert c["within_1_sigma"] == pytest.approx(law[0], abs=0.1), key
        assert 0.55 <= c["within_2_sigma"] <= law[1] + 0.1, key
        assert c["predicted_median_error"] == pytest.approx(c["measured_median_error"], rel=0.3), key
    q = np.asarray(refined.extra["rlnCryoalignOtherModeProbability"])
    assert np.all((q >= 0) & (q <= 1)) and np.mean(q) < 0.2    # SNR 0.5: few far modes
    # the whole posterior's sigma is its mode's, widened by the other modes' mass
    mode = np.asarray(refined.extra["rlnCryoalignModeAngularSigmaDeg"])
    assert np.all(angular >= mode * (1 - 1e-9))
    np.testing.assert_allclose(angular[q < 0.005], mode[q < 0.005], rtol=0.01)
    assert np.all(angular[q > 0.1] > 1.05 * mode[q > 0.1])


def _check_final_iteration_keeps_the_halves_apart(folder, out, before, final):
    """The final iteration, rerun from the converged state, gives the run's poses and
    half 1 bit for bit. With half 2's reference replaced (by the truth), half 2's poses
    change and half 1's poses, origins and scores do not: each half is searched against its
    own reference only (not a combined map). With half 2's images mirrored, half 1's do not
    change either: half 2's data do not reach half 1."""
    from dataclasses import replace

    from cryoalign.io.mrc import read_map
    from cryoalign.refinement.config import RefineConfig
    from cryoalign.refinement.iteration import iterate
    from cryoalign.refinement.schedule import global_search_next
    from cryoalign.runs.inputs import particle_data
    config = RefineConfig(**json.loads((out / "metrics.json").read_text())["config"])
    model = particle_data(read_particles(folder / "sim" / "particles.star"), config)
    global_now = global_search_next(before, config)
    again, maps = iterate(before, model, config, global_now, final=True)
    for name in ("rotations", "origins_px", "scores"):
        np.testing.assert_array_equal(getattr(again, name), getattr(final, name))
    np.testing.assert_array_equal(maps.half1, read_map(out / "half1.mrc")[0])
    one, two = before.subsets == 1, before.subsets == 2

    def same_half1(state):
        for name in ("rotations", "origins_px", "scores"):
            np.testing.assert_array_equal(getattr(state, name)[one], getattr(final, name)[one])

    truth = read_map(folder / "truth.mrc")[0] * (before.references[1] != 0)
    other_reference, _ = iterate(replace(before, references=np.stack([before.references[0], truth])
                                         .astype(np.float32)), model, config, global_now, final=True)
    same_half1(other_reference)
    assert np.mean(np.any(other_reference.rotations[two] != final.rotations[two], axis=(1, 2))) > 0.9
    load = model.load

    def mirrored_half2(idx):
        images = np.array(load(idx))
        images[two[idx]] = images[two[idx]][:, ::-1, :]
        return images

    model.load = mirrored_half2
    other_data, _ = iterate(before, model, config, global_now, final=True)
    same_half1(other_data)
    assert np.mean(np.any(other_data.rotations[two] != final.rotations[two], axis=(1, 2))) > 0.9


def test_the_noise_model_is_re_estimated_from_residuals_unless_switched_off(small_dataset, tmp_path):
    """After an iteration the whitening matches the simulated noise (σ² times the image
    window's energy, per coefficient) on every shell; with --no-noise-from-residuals it stays the
    particles' mean power, which holds the signal too (low shells over the noise)."""
    from cryoalign.refinement.particle_data import image_window
    sim = json.loads((small_dataset / "sim" / "simulation.json").read_text())
    disc = image_window(32, sim["pixel_size_angstrom"])
    noise = sim["noise_sigma"] ** 2 * float(np.sum(disc.astype(np.float64) ** 2))
    ratios = {}
    for name, extra in (("residuals", ()), ("first", ("--no-noise-from-residuals",))):
        assert refine(small_dataset, tmp_path / name, "--max-iter", "3", *extra) == 0
        state = load_state(tmp_path / name / "iterations" / "it_003" / "state.npz")
        ratios[name] = 1.0 / state.inv_sigma2[0, 1:-1] / noise         # shells 1 .. Nyquist - 1
    assert np.all(np.abs(ratios["residuals"] - 1.0) < 0.1), ratios["residuals"]
    assert ratios["first"][:4].max() > 1.5

"""The library's entry points (``cryoalign.refine``, ``cryoalign.evaluate_run``), their result
objects, and the one-place serialisation of a run's state and history."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest

import cryoalign
from cryoalign.errors import InputError
from cryoalign.io.fsc_table import read_fsc_csv, write_fsc_csv
from cryoalign.io.mrc import read_map
from cryoalign.io.relion import load_particle_images, read_particles
from cryoalign.io.rundir import load_state, read_metrics, save_state
from cryoalign.refinement.config import SUBTOMOGRAM_DEFAULTS, RefineConfig
from cryoalign.refinement.state import IterationRecord
from cryoalign.validate.fsc import fsc

ROOT = Path(__file__).resolve().parents[1]
QUICK = dict(diameter_angstrom=170, max_iter=2, max_shift_px=1.0, seed=11, global_step_deg=30.0,
             finest_step_deg=3.75, threads=2, chunk_size=150)


@pytest.fixture(scope="module")
def runs(cftr_refine_dataset, tmp_path_factory):
    """The same 2-iteration refinement three ways: into a run folder from the STAR's files,
    in memory from the STAR, and in memory from a ParticleSet, a map array and an image
    array."""
    folder = cftr_refine_dataset(300)
    star, start = folder / "sim" / "particles.star", folder / "start.mrc"
    out = tmp_path_factory.mktemp("api") / "run"
    on_disk = cryoalign.refine(star, start, out, **QUICK)
    particles = read_particles(star)
    images = load_particle_images(particles, np.arange(len(particles)))
    from_star = cryoalign.refine(star, start, **QUICK)
    from_arrays = cryoalign.refine(particles, read_map(start)[0], images=images, **QUICK)
    return folder, out, on_disk, from_star, from_arrays


def test_refine_in_memory_gives_the_run_folders_poses_and_maps_and_writes_nothing(runs):
    folder, out, on_disk, from_star, from_arrays = runs
    for result in (from_star, from_arrays):
        assert result.out is None and result.status == "max_iter" and result.iterations == 2
        for name in ("euler_deg", "origins_angstrom", "random_subset"):
            np.testing.assert_array_equal(getattr(result.particles, name), getattr(on_disk.particles, name))
        np.testing.assert_array_equal(result.map, on_disk.map)
        np.testing.assert_array_equal(result.half_maps, on_disk.half_maps)
    assert sorted(p.name for p in folder.iterdir()) == ["sim", "start.mrc", "truth.mrc"]
    # what the run folder holds is what the result holds (float32 maps, as written)
    np.testing.assert_array_equal(read_map(out / "map.mrc")[0], on_disk.map.astype(np.float32))
    np.testing.assert_array_equal(read_map(out / "half2.mrc")[0], on_disk.half_maps[1])
    assert on_disk.out == out and on_disk.history == read_metrics(out / "metrics.json")[1]


def test_result_reports_the_half_map_fsc_of_its_half_maps(runs, cftr_map):
    _, _, result, _, _ = runs
    assert result.resolution_angstrom == result.history[-1].resolution_angstrom
    assert result.resolution_angstrom == pytest.approx(result.half_fsc.resolution_angstrom(0.143))
    assert result.half_maps.shape == (2, 32, 32, 32) and result.pixel_size_angstrom == 6.0
    # the delivered halves are masked, filtered versions of the raw halves whose FSC this is:
    # their own FSC crosses 0.143 within two shells of it
    own = fsc(result.half_maps[0], result.half_maps[1], 6.0).resolution_angstrom(0.143)
    shell = 32 * 6.0
    assert abs(shell / own - shell / result.resolution_angstrom) <= 2


def test_evaluate_run_on_a_result_matches_the_run_folder(runs):
    folder, out, result, _, _ = runs
    truth = folder / "sim" / "particles.star"
    in_memory = cryoalign.evaluate_run(result, truth, folder / "truth.mrc").summary
    from_files = cryoalign.evaluate_run(out, truth, folder / "truth.mrc").summary
    assert in_memory.keys() == from_files.keys()
    for key, value in in_memory.items():          # STAR angles and MRC maps are rounded
        if isinstance(value, str):
            assert from_files[key] == value, key
        else:
            assert from_files[key] == pytest.approx(value, rel=1e-3, abs=1e-3), key
    assert in_memory["median_angular_error_deg"] < 10 and in_memory["symmetry"] == "C1"
    with pytest.raises(InputError, match="box"):
        cryoalign.evaluate_run(result, truth, np.zeros((16, 16, 16)))


def test_continuing_a_finished_run_returns_its_maps_from_the_folder(runs):
    folder, out, on_disk, _, _ = runs
    again = cryoalign.refine(folder / "sim" / "particles.star", folder / "start.mrc", out, resume=True,
                             **QUICK)
    assert again.iterations == 2 and not (out / "iterations" / "it_003").exists()
    np.testing.assert_array_equal(again.map, on_disk.map.astype(np.float32))
    np.testing.assert_array_equal(again.half_maps, on_disk.half_maps)
    np.testing.assert_allclose(again.half_fsc.values, on_disk.half_fsc.values, rtol=1e-5, atol=1e-6)


def test_unknown_options_and_wrong_images_are_refused(cftr_refine_dataset):
    folder = cftr_refine_dataset(300)
    star, start = folder / "sim" / "particles.star", folder / "start.mrc"
    with pytest.raises(InputError, match="max_iterations"):
        cryoalign.refine(star, start, max_iterations=3)
    with pytest.raises(InputError, match="images: shape"):
        cryoalign.refine(star, start, images=np.zeros((3, 32, 32)), **QUICK)
    with pytest.raises(InputError, match="rlnImageDimensionality 2: expected 3"):
        cryoalign.sta(star, start, **QUICK)


def test_state_and_history_round_trip_through_their_files(runs, tmp_path):
    _, out, result, _, _ = runs
    state = load_state(out / "iterations" / "it_002" / "state.npz")
    save_state(tmp_path / "s.npz", state)
    again = load_state(tmp_path / "s.npz")
    for f in fields(state):
        a, b = getattr(state, f.name), getattr(again, f.name)
        assert np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b, f.name
    record = result.history[-1]
    assert IterationRecord.from_dict(json.loads(json.dumps(record.to_dict()))) == record
    broken = record.to_dict()
    del broken["mean_score"]
    with pytest.raises(InputError, match="field mean_score"):
        IterationRecord.from_dict(broken, "metrics.json")


def test_fsc_table_reads_back_what_it_wrote(runs, tmp_path):
    _, _, result, _, _ = runs
    write_fsc_csv(tmp_path / "fsc.csv", {"half maps": result.half_fsc})
    back = read_fsc_csv(tmp_path / "fsc.csv")["half maps"]
    np.testing.assert_allclose(back.values, result.half_fsc.values, rtol=1e-5, atol=1e-6)
    assert back.pixel_size_angstrom == pytest.approx(6.0, rel=1e-5)


def _parsed(command: str, *argv: str) -> argparse.Namespace:
    from cryoalign.cli import refine, sta
    parser = argparse.ArgumentParser()
    {"refine": refine, "sta": sta}[command].add_args(parser)
    return parser.parse_args(["--particles", "p", "--reference", "r", "--out", "o", *argv])


def test_command_line_defaults_are_the_configs_and_every_option_reaches_it():
    from cryoalign.cli.refine import OPTIONS, config_from_args
    assert config_from_args(_parsed("refine")) == RefineConfig()
    assert config_from_args(_parsed("sta")) == RefineConfig.for_subtomograms()
    assert {k: getattr(RefineConfig.for_subtomograms(), k) for k in SUBTOMOGRAM_DEFAULTS} \
        == SUBTOMOGRAM_DEFAULTS != {k: getattr(RefineConfig(), k) for k in SUBTOMOGRAM_DEFAULTS}
    # every field is an option but the library-only ones, and each flag sets its own field
    library_only = {"pad", "resolution_margin_shells", "insert_margin_shells", "converge_resolution_fraction",
                    "converge_change_deg"}
    assert {name for _, name, _, _ in OPTIONS} | {"chunk_size"} | library_only \
        == {f.name for f in fields(RefineConfig)}
    for flag, name, _, _ in OPTIONS:
        value = getattr(RefineConfig(), name)
        if isinstance(value, bool):
            argv = [("--no-" + flag[2:]) if value else flag]
            changed = not value
        elif name == "kernel":
            argv, changed = [flag, "jax"], "jax"
        elif name == "symmetry":
            argv, changed = [flag, "d7"], "D7"                 # RELION's names, any case
        else:
            changed = 3 if isinstance(value, int) else 0.5 if value is None else value / 2
            argv = [flag, str(changed)]
        assert config_from_args(_parsed("refine", *argv)) == replace(RefineConfig(), **{name: changed}), flag


def test_importing_the_package_or_the_workflow_runner_imports_no_command_line_entry_point():
    code = ("import sys, cryoalign, cryoalign.workflow.runner; "
            "assert cryoalign.refine.__module__ == 'cryoalign.runs.refine_run'; "
            "print(sorted(m for m in sys.modules if m.startswith('cryoalign.cli')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=ROOT).stdout
    assert "cryoalign.cli.main" not in out and "cryoalign.cli.workflow" not in out


def test_evaluate_with_allow_flip_aligns_a_map_in_another_frame_and_hand(runs):
    from cryoalign.align.map_alignment import mirror_z, rotate_map
    from cryoalign.geometry.rotations import euler_to_matrix
    folder, _, result, _, _ = runs
    truth = folder / "sim" / "particles.star"
    plain = cryoalign.evaluate_run(result, truth, folder / "truth.mrc").summary["fsc_truth_0.5_angstrom"]
    turned = mirror_z(rotate_map(result.map, euler_to_matrix(np.array([[40.0, 70.0, -25.0]]))[0]))
    moved = replace(result, map=turned)
    unaligned = cryoalign.evaluate_run(moved, truth, folder / "truth.mrc").summary
    assert unaligned["fsc_truth_0.5_angstrom"] > 2 * plain
    found = cryoalign.evaluate_run(moved, truth, folder / "truth.mrc", allow_flip=True).summary
    assert found["map_aligned_to_truth"] and found["fsc_truth_0.5_angstrom"] < 1.1 * plain

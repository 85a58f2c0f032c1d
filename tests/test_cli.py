"""The command line: help for every sub-command, the demo, simulate, and clear errors."""

from __future__ import annotations

import json
import subprocess
import sys

import mrcfile
import numpy as np
import pytest

from cryoalign.cli.main import main as cli
from cryoalign.io.mrc import write_map
from cryoalign.io.relion import read_particles


@pytest.mark.parametrize("argv", [["--help"], ["simulate", "--help"], ["simulate", "spa", "--help"],
                                  ["simulate", "subtomo", "--help"], ["demo", "--help"]])
def test_help(argv, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli(argv)
    assert exit_.value.code == 0
    assert "usage: cryoalign" in capsys.readouterr().out


def test_console_script_entry_point_runs():
    out = subprocess.run([sys.executable, "-m", "cryoalign.cli.main", "--version"],
                         capture_output=True, text=True, check=True).stdout
    assert out.startswith("cryoalign ")


def test_demo_writes_dataset_and_gallery(tmp_path, cftr_map):
    out = tmp_path / "demo"
    assert cli(["demo", "--single", "--out", str(out), "--n", "20", "--snr", "0.1", "--seed", "5",
                "--no-refine"]) == 0
    particles = read_particles(out / "particles.star")
    assert len(particles) == 20
    stack = mrcfile.read(out / "particles.mrcs")
    assert stack.shape == (20, 64, 64) and np.isfinite(stack).all()
    png = (out / "gallery.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    record = json.loads((out / "simulation.json").read_text())
    assert record["seed"] == 5 and record["snr"] == 0.1 and record["noise_sigma"] > 0
    np.testing.assert_allclose(mrcfile.read(out / "truth.mrc"), cftr_map[0])


def test_simulate_without_snr_adds_no_noise(tmp_path, phantom_48):
    write_map(tmp_path / "m.mrc", phantom_48.astype(np.float32), 2.0)
    assert cli(["simulate", "spa", "--map", str(tmp_path / "m.mrc"), "--out",
                str(tmp_path / "a"), "--n", "3", "--no-ctf", "--max-shift-px", "0"]) == 0
    record = json.loads((tmp_path / "a" / "simulation.json").read_text())
    assert record["noise_sigma"] == 0 and record["snr"] is None
    from cryoalign.fourier.slicing import project
    from cryoalign.geometry.rotations import euler_to_matrix
    from cryoalign.simulate.particles2d import SIMULATION_PAD
    p = read_particles(tmp_path / "a" / "particles.star")
    # the full complex64 grid at the simulator's padding: equal to the compact grid's bfloat16 rounding
    expected = project(phantom_48, euler_to_matrix(p.euler_deg), pad=SIMULATION_PAD)
    np.testing.assert_allclose(mrcfile.read(tmp_path / "a" / "particles.mrcs"), expected,
                               atol=3e-3 * np.abs(expected).max())
    # the dataset is not overwritten unless asked
    again = ["simulate", "spa", "--map", str(tmp_path / "m.mrc"), "--out", str(tmp_path / "a"),
             "--n", "2", "--no-ctf"]
    assert cli(again) == 2
    assert len(read_particles(tmp_path / "a" / "particles.star")) == 3
    assert cli(again + ["--force"]) == 0
    assert len(read_particles(tmp_path / "a" / "particles.star")) == 2


def test_simulate_from_atomic_model(tmp_path):
    from pathlib import Path
    model = Path(__file__).resolve().parents[1] / "synthetic" / "6msm.pdb"
    assert cli(["simulate", "spa", "--model", str(model), "--box", "64", "--angpix", "3",
                "--out", str(tmp_path / "m"), "--n", "2", "--snr", "0.05"]) == 0
    assert read_particles(tmp_path / "m" / "particles.star").pixel_size_angstrom == 3.0


def test_subtomo_writes_weights_referenced_by_rlnctfimage(tmp_path, phantom_48):
    small = phantom_48[8:40, 8:40, 8:40].astype(np.float32)
    write_map(tmp_path / "m.mrc", small, 4.0)
    assert cli(["simulate", "subtomo", "--map", str(tmp_path / "m.mrc"), "--out",
                str(tmp_path / "t"), "--n", "4", "--snr", "0.1", "--tilt-range=-60,60",
                "--tilt-range=-30,50"]) == 0
    p = read_particles(tmp_path / "t" / "particles.star")
    assert p.dimensionality == 3 and p.origins_angstrom.shape == (4, 3)
    assert len(set(p.ctf_image_names)) == 2                      # one wedge per tomogram
    w = mrcfile.read(tmp_path / "t" / p.ctf_image_names[0])
    assert w.shape == (32, 32, 32) and w[16, 16, 16] == 1        # zero frequency at D//2
    assert 0.55 < w.mean() < 0.75                                # a ±60° wedge keeps ~2/3


@pytest.mark.parametrize("argv, words", [
    (["simulate", "spa", "--map", "missing.mrc", "--out", "x"], ["missing.mrc"]),
    (["simulate", "spa", "--model", "x.pdb", "--out", "x"], ["--angpix"]),
])
def test_bad_input_exits_2_with_a_message(tmp_path, monkeypatch, capsys, argv, words):
    monkeypatch.chdir(tmp_path)
    assert cli(argv) == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words), err
    assert not (tmp_path / "x").exists()                         # nothing written


@pytest.mark.parametrize("error", [ValueError("an internal shape mismatch"), KeyError("x")])
def test_a_bug_is_not_reported_as_bad_input(tmp_path, monkeypatch, error):
    """Only InputError means "your input": any other exception keeps its traceback."""
    import cryoalign.cli.fsc as fsc_command

    def broken(args):
        raise error
    monkeypatch.setattr(fsc_command, "main", broken)
    with pytest.raises(type(error)):
        cli(["fsc", str(tmp_path / "a.mrc"), str(tmp_path / "b.mrc")])


def test_negative_snr_is_refused_before_any_work(tmp_path, phantom_48, capsys):
    write_map(tmp_path / "m.mrc", phantom_48.astype(np.float32), 2.0)
    assert cli(["simulate", "spa", "--map", str(tmp_path / "m.mrc"), "--out",
                str(tmp_path / "o"), "--snr", "-1"]) == 2
    assert "snr" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_tilt_range_outside_90_is_refused(tmp_path, phantom_48, capsys):
    write_map(tmp_path / "m.mrc", phantom_48[8:40, 8:40, 8:40].astype(np.float32), 2.0)
    assert cli(["simulate", "subtomo", "--map", str(tmp_path / "m.mrc"), "--out",
                str(tmp_path / "o"), "--tilt-range=-100,60"]) == 2
    assert "tilt range" in capsys.readouterr().err


def test_demo_refines_and_evaluates(tmp_path, capsys):
    out = tmp_path / "demo"
    argv = ["demo", "--single", "--out", str(out), "--n", "300", "--snr", "0.2", "--max-iter", "2"]
    assert cli(argv) == 0
    evaluation = json.loads((out / "refine" / "evaluation.json").read_text())
    assert evaluation["n_particles"] == 300
    assert evaluation["median_angular_error_deg"] < 20           # far better than random (~126°)
    assert "median angular error" in capsys.readouterr().out
    assert cli(argv) == 0                                        # the demo can be run again


@pytest.mark.parametrize("argv, heavy", [
    (["--help"], ("numpy", "scipy", "numba", "jax", "matplotlib", "pandas")),
    (["--version"], ("numpy", "scipy", "numba", "jax", "matplotlib", "pandas")),
    (["refine", "--help"], ("scipy", "numba", "jax", "matplotlib", "pandas")),
])
def test_help_imports_only_what_the_command_needs(argv, heavy):
    """`cryoalign --help` builds no sub-command's arguments, and one command's help only its
    own: the heavy libraries are not imported (they cost seconds of start-up, issue #21)."""
    code = ("import sys\nfrom cryoalign.cli.main import main\ntry:\n    main(%r)\n"
            "except SystemExit:\n    pass\n"
            "print('IMPORTED:' + ','.join(m for m in %r if m in sys.modules))" % (argv, heavy))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    imported = [line for line in out.splitlines() if line.startswith("IMPORTED:")]
    assert imported == ["IMPORTED:"], imported


@pytest.mark.slow
def test_the_demo_separates_the_states_and_the_junk_without_a_reference(tmp_path):
    """`cryoalign demo` (the mixture, no reference): counted here from the STAR columns
    alone, >= 90% of the good particles in their state's class (the better of the two
    class-to-state matchings), >= 90% of the junk flagged and <= 5% of the good particles,
    and its evaluation.json says the same."""
    out = tmp_path / "demo"
    assert cli(["-q", "demo", "--out", str(out)]) == 0
    truth = read_particles(out / "particles.star")
    found = read_particles(out / "classify3d" / "particles.star")
    state = truth.extra["rlnCryoalignTrueState"].astype(int)
    junk = found.extra["rlnCryoalignJunk"].astype(int) == 1
    classes = np.where(junk, 0, found.extra["rlnClassNumber"].astype(int))
    good = state > 0
    accuracy = max(np.mean(classes[good] == state[good]), np.mean(classes[good] == 3 - state[good]))
    assert accuracy >= 0.9 and junk[~good].mean() >= 0.9 and junk[good].mean() <= 0.05
    evaluation = json.loads((out / "classify3d" / "evaluation.json").read_text())
    assert evaluation["accuracy"] == pytest.approx(accuracy)

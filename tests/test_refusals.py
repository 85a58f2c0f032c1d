"""Refusals that protect the FSC (issue 33 §4): a reference the particles do not support,
voxel sizes that disagree, a diameter larger than the box, and a resolution that only
says where the last iteration stopped inserting.

Each refusal is checked through the entry point a user calls (the command line or
``cryoalign.refine``/``sta``/``abinitio``), with the heavy work replaced by a tripwire
where the run should stop before it.
"""

from __future__ import annotations

import json
import re
import shutil

import mrcfile
import numpy as np
import pytest

import cryoalign
from cryoalign.cli.main import main as cli
from cryoalign.errors import InputError
from cryoalign.io.fsc_table import read_fsc_csv
from cryoalign.io.mrc import read_map
from cryoalign.io.relion import read_particles
from cryoalign.refinement.abinitio import SignalTest
from cryoalign.refinement.schedule import INSERTION_BOUND_NOTE, insertion_limited
from cryoalign.types import FSCCurve

BOX, PIXEL = 32, 6.0


class Reached(Exception):
    """The run got past every check to the refinement itself."""


@pytest.fixture
def tripwires(monkeypatch):
    """The refinement (and ab initio) stop with :class:`Reached` if they start."""
    import cryoalign.runs.abinitio_run as abinitio_run
    import cryoalign.runs.refine_run as driver

    def reached(*args, **kwargs):
        raise Reached
    for module, name in ((driver, "initial_state"), (driver, "run_iterations"),
                         (abinitio_run, "abinitio_from_data")):
        monkeypatch.setattr(module, name, reached)


@pytest.fixture(scope="module")
def base(small_spa_dataset):
    """6 particles, 32 px at 6 Å/px, and the map they came from (start.mrc, 6 Å voxels)."""
    return small_spa_dataset(n=6, snr=1.0, seed=3, max_shift_px=3.0, box=BOX, start_lowpass_angstrom=None)


def raw_mrc(path, data, voxel: float) -> None:
    """An MRC written by mrcfile directly (not through the code under test)."""
    with mrcfile.new(path, overwrite=True) as m:
        m.set_data(np.asarray(data, dtype=np.float32))
        m.voxel_size = voxel


def run_cli(argv, capsys) -> tuple[int | str, str, str]:
    """(exit status, or "reached" where the run got to the tripwired refinement; stdout; stderr)."""
    try:
        code = cli([str(a) for a in argv])
    except SystemExit as exit_:
        code = exit_.code
    except Reached:
        code = "reached"
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def refine_argv(d, *extra):
    return ["refine", "--particles", d / "sim" / "particles.star", "--reference", d / "start.mrc",
            "--out", d / "run", "--max-iter", "1", *extra]


# ------------------------------------------------------------------ voxel sizes


@pytest.mark.parametrize("voxel, words", [(5.0, ["pixel size 5.0 Å", "expected the particles' 6.0 Å"]),
                                          (0.0, ["header voxel size", "0 Å (unset)", "6 Å"])])
def test_a_solvent_mask_of_another_voxel_size_is_refused(voxel, words, base, tmp_path, capsys, tripwires):
    work = tmp_path / "w"
    shutil.copytree(base, work)
    raw_mrc(work / "mask.mrc", np.ones((BOX,) * 3), voxel)
    code, _, err = run_cli(refine_argv(work, "--solvent-mask", work / "mask.mrc"), capsys)
    assert code == 2, err
    assert "mask.mrc" in err and all(w in err for w in words), err
    assert not (work / "run").exists()


def test_a_reference_with_voxel_size_0_is_refused(base, tmp_path, capsys, tripwires):
    """A header of 0 says nothing of the map's scale: refused (an array, which has no
    header, is taken to be on the particles' grid)."""
    work = tmp_path / "w"
    shutil.copytree(base, work)
    raw_mrc(work / "start.mrc", mrcfile.read(base / "start.mrc"), 0.0)
    assert mrcfile.open(work / "start.mrc").voxel_size.x == 0       # what the file says
    code, _, err = run_cli(refine_argv(work), capsys)
    assert code == 2, err
    assert all(w in err for w in ("start.mrc", "header voxel size (cella / mx)", "0 Å (unset)",
                                  "expected the particles' 6 Å", "--angpix 6")), err
    assert not (work / "run").exists()
    particles = read_particles(work / "sim" / "particles.star")
    with pytest.raises(Reached):            # the same map as an array: on the particles' grid
        cryoalign.refine(particles, read_map(work / "start.mrc")[0], skip_signal_test=True)


def test_a_reference_weight_of_another_voxel_size_is_refused(base, tmp_path, capsys, tripwires):
    work = tmp_path / "w"
    shutil.copytree(base, work)
    assert cli(["simulate", "subtomo", "--map", str(work / "start.mrc"), "--out", str(work / "tomo"),
                "--n", "2", "--tilt-range=-60,60", "--seed", "1"]) == 0
    raw_mrc(work / "weight.mrc", np.ones((BOX,) * 3), 6.5)
    argv = ["sta", "--particles", work / "tomo" / "particles.star", "--reference", work / "start.mrc",
            "--out", work / "sta", "--max-iter", "1", "--reference-weight", work / "weight.mrc"]
    code, _, err = run_cli(argv, capsys)
    assert code == 2, err
    assert all(w in err for w in ("weight.mrc", "pixel size 6.5 Å", "expected the particles' 6.0 Å")), err
    assert not (work / "sta").exists()


# ------------------------------------------------------------------ diameter


def test_a_diameter_larger_than_the_box_is_refused(base, tmp_path, capsys, tripwires):
    work = tmp_path / "w"
    shutil.copytree(base, work)
    box_angstrom = BOX * PIXEL                                          # 192 Å
    code, _, err = run_cli(refine_argv(work, "--diameter", "200"), capsys)
    assert code == 2, err
    assert all(w in err for w in ("--diameter", "200 Å", f"{box_angstrom:g} Å", "particles.star")), err
    assert "the default" not in err and not (work / "run").exists()
    code, _, err = run_cli(refine_argv(work, "--diameter", f"{box_angstrom:g}", "--skip-signal-test"), capsys)
    assert code == "reached", err                                       # the box itself is allowed


def test_the_default_diameter_is_named_when_it_does_not_fit(base, tmp_path, tripwires):
    """At 4 Å/px a 32-px box is 128 Å: the 160-Å default does not fit, and the message says
    it was the default (refine, sta's default and abinitio alike)."""
    particles = read_particles(base / "sim" / "particles.star")
    small = particles.replace(pixel_size_angstrom=4.0)
    images = mrcfile.read(base / "sim" / "particles.mrcs").copy()
    reference = np.zeros((BOX,) * 3, np.float32)
    for call in (lambda: cryoalign.refine(small, reference, images=images),
                 lambda: cryoalign.abinitio(small, images=images)):
        with pytest.raises(InputError, match=r"160 Å \(the default\).*32 px x 4 Å = 128 Å"):
            call()
    with pytest.raises(Reached):
        cryoalign.refine(small, reference, images=images, diameter_angstrom=120, skip_signal_test=True)
    with pytest.raises(Reached):
        cryoalign.abinitio(small, images=images, diameter_angstrom=120)


# ------------------------------------------------------------------ no structure


def _z(message: str) -> float:
    return float(re.search(r"z = (-?[0-9.]+)", message).group(1))


def test_pure_noise_refined_against_a_reference_is_refused(cftr_refine_dataset, tmp_path, capsys,
                                                           tripwires):
    """Noise refined against a shared start reports a gold-standard FSC of its own (about
    29 Å at this size, test_abinitio's note): the given reference's signal test refuses it
    before iteration 1, with its numbers; the real particles of the same STAR pass, and
    ``skip_signal_test`` overrides the refusal."""
    folder = cftr_refine_dataset(400)
    star, start = folder / "sim" / "particles.star", folder / "start.mrc"
    particles = read_particles(star)
    noise = np.random.default_rng(0).standard_normal((len(particles), BOX, BOX)).astype(np.float32)
    with pytest.raises(InputError, match="NO STRUCTURE FOUND") as refused:
        cryoalign.refine(particles, start, images=noise, threads=2)
    z = _z(str(refused.value))
    assert abs(z) < SignalTest.THRESHOLD and "noise" in str(refused.value), refused.value
    with pytest.raises(Reached):
        cryoalign.refine(particles, start, images=noise, threads=2, skip_signal_test=True)
    # the real images pass with a wide margin (z = 35 measured)
    from cryoalign.refinement.config import RefineConfig
    from cryoalign.runs.inputs import particle_data
    from cryoalign.runs.refine_run import reference_signal_test
    real = reference_signal_test(particle_data(particles, RefineConfig()), read_map(start)[0],
                                 RefineConfig(threads=2))
    assert real.structure_found and real.z > 4 * SignalTest.THRESHOLD and real.data_score > real.noise_score
    with pytest.raises(Reached):
        cryoalign.refine(star, start, threads=2)
    # through the command line: exit 2, the numbers in the message, nothing written
    images = tmp_path / "noise"
    images.mkdir()
    raw_mrc(images / "particles.mrcs", noise, PIXEL)
    with mrcfile.open(images / "particles.mrcs", "r+") as m:
        m.set_image_stack()
    shutil.copy(star, images / "particles.star")
    out = tmp_path / "run"
    code, _, err = run_cli(["refine", "--particles", images / "particles.star", "--reference", start,
                            "--out", out, "--threads", "2"], capsys)
    assert code == 2 and "NO STRUCTURE FOUND" in err and "--skip-signal-test" in err, err
    assert abs(_z(err)) < SignalTest.THRESHOLD and "start.mrc" in err and not out.exists()
    code, _, err = run_cli(["refine", "--particles", images / "particles.star", "--reference", start,
                            "--out", out, "--threads", "2", "--skip-signal-test"], capsys)
    assert code == "reached", err


def test_too_few_particles_for_the_signal_test_are_refused_unless_skipped(base, tripwires):
    particles = read_particles(base / "sim" / "particles.star")
    with pytest.raises(InputError, match="6 particles: the reference's signal test needs at least 20"):
        cryoalign.refine(particles, base / "start.mrc")
    with pytest.raises(Reached):
        cryoalign.refine(particles, base / "start.mrc", skip_signal_test=True)


# ------------------------------------------------------------------ max-iter


def test_insertion_limited_reads_the_zeroed_tail_of_the_fsc():
    f = np.arange(17) / (17 * 12.0)
    cut = FSCCurve(np.r_[np.linspace(1, 0.3, 15), 0, 0], f, 6.0)          # inserted to shell 14
    crossed = FSCCurve(np.r_[np.linspace(1, 0.05, 15), 0, 0], f, 6.0)     # crosses before it
    nyquist = FSCCurve(np.linspace(1, 0.3, 17), f, 6.0)                    # inserted to the edge
    assert insertion_limited(cut)
    assert not insertion_limited(crossed) and not insertion_limited(nyquist)


def test_a_run_stopped_by_max_iter_flags_its_resolution_as_a_bound(cftr_refine_dataset, tmp_path, capsys):
    """One iteration inserts to the resolution's shell plus a margin, short of Nyquist, and
    the FSC is set to 0 beyond: where it is still above 0.143 at that shell (read from the
    run's own fsc.csv), the crossing is a bound, and the CLI line, run.log, metrics.json and
    the report say so."""
    folder = cftr_refine_dataset(400)
    out = tmp_path / "run"
    code, printed, err = run_cli(["refine", "--particles", folder / "sim" / "particles.star",
                                  "--reference", folder / "start.mrc", "--out", out, "--max-iter", "1",
                                  "--threads", "2"], capsys)
    assert code == 0, err
    values = read_fsc_csv(out / "fsc.csv")["half maps"].values
    last = int(np.nonzero(values)[0][-1])
    assert last < len(values) - 1 and np.all(values[last + 1:] == 0)    # inserted short of Nyquist
    assert np.all(values[1:last + 1] >= 0.143)                           # and still above 0.143 there
    assert INSERTION_BOUND_NOTE in printed, printed
    log = (out / "run.log").read_text(encoding="utf-8").splitlines()
    assert log[-1].startswith("finished after iteration 1") and INSERTION_BOUND_NOTE in log[-1]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["resolution"]["insertion_limited"] is True
    assert INSERTION_BOUND_NOTE in metrics["resolution"]["summary"]
    report = (out / "report.html").read_text(encoding="utf-8")
    assert INSERTION_BOUND_NOTE in report.split("<h2>")[0]               # in the summary line

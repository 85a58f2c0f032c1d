"""Bad input through the real command line: one case per row of docs/reliability.md.

Each case starts from a small valid dataset (6 simulated particles, 32 px), breaks one
thing, runs a ``cryoalign`` command and checks that it (a) exits with status 2 before any
heavy work (the simulation, reconstruction and refinement entry points are replaced by
tripwires), (b) prints a message naming the file, the field and what was expected, and
(c) leaves the output path as it was (absent, or byte for byte unchanged).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import struct
from pathlib import Path

import mrcfile
import numpy as np
import pytest

from cryoalign.cli.main import main as cli
from cryoalign.io.star import read_star, write_star

BOX, PIXEL = 32, 6.0
pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")   # mrcfile on NaN/Inf data


@pytest.fixture(scope="module")
def base(small_spa_dataset):
    """A valid dataset: sim/particles.star + sim/particles.mrcs (6 particles), start.mrc (the
    map they were simulated from; the tests corrupt copies of the folder)."""
    return small_spa_dataset(n=6, snr=1.0, seed=3, max_shift_px=3.0, box=BOX,
                             start_lowpass_angstrom=None)


# ------------------------------------------------------------------------ corruptions


def edit_star(path: Path, block: str, edit) -> None:
    """Rewrite the STAR file at ``path`` with ``edit(DataFrame)`` applied to ``block``."""
    blocks = read_star(path)
    blocks[block] = edit(blocks[block].copy())
    write_star(path, blocks)


def set_cell(block: str, column: str, row: int, value):
    def edit(df):
        df[column] = df[column].astype(object)
        df.loc[row, column] = value
        return df
    return lambda d: edit_star(d / "sim" / "particles.star", block, edit)


def drop_column(block: str, column: str):
    return lambda d: edit_star(d / "sim" / "particles.star", block,
                               lambda df: df.drop(columns=[column]))


def truncate(name: str, nbytes: int = 100):
    def make(d):
        p = d / name
        p.write_bytes(p.read_bytes()[:-nbytes])
    return make


def poke_int32(name: str, offset: int, value: int):
    """Overwrite one 32-bit header word (e.g. 92: NSYMBT, the extended header size)."""
    def make(d):
        p = d / name
        raw = bytearray(p.read_bytes())
        struct.pack_into("<i", raw, offset, value)
        p.write_bytes(bytes(raw))
    return make


def raw_mrc(name: str, data, voxel: float = PIXEL):
    """Write ``data`` as an MRC with mrcfile directly (not through the code under test)."""
    def make(d):
        with mrcfile.new(d / name, overwrite=True) as m:
            m.set_data(np.asarray(data, dtype=np.float32))
            m.voxel_size = voxel
            if name.endswith(".mrcs"):
                m.set_image_stack()
    return make


def nan_image(index: int, value=np.nan):
    def make(d):
        stack = mrcfile.read(d / "sim" / "particles.mrcs").copy()
        stack[index, 5, 7] = value
        raw_mrc("sim/particles.mrcs", stack)(d)
    return make


def empty_star(d):
    edit_star(d / "sim" / "particles.star", "particles", lambda df: df.iloc[:0])


def fake_run(config: dict, extra_files=()):
    """An output folder holding a run (its run.json) or other files."""
    def make(d):
        run = d / "run"
        run.mkdir()
        if config is not None:
            (run / "run.json").write_text('{"inputs": {}, "config": %s}\n' % config)
        for name in extra_files:
            (run / name).write_text("someone else's file\n")
    return make


def other_config_run(d):
    """A run folder of the same inputs with other options (another particle diameter),
    claimed by the real command (the tripwire stops it at its first heavy step), so that
    only the options differ from the run asked to continue."""
    argv = [a.replace("{d}", str(d)) for a in REFINE] + ["--diameter", "150", "--skip-signal-test"]
    with pytest.raises(AssertionError, match="heavy work started"):
        cli(argv)
    recorded = json.loads((d / "run" / "run.json").read_text())
    assert recorded["config"]["diameter_angstrom"] == 150.0


def noop(d):
    pass


def keep_rows(n: int):
    return lambda d: edit_star(d / "sim" / "particles.star", "particles",
                               lambda df: df.iloc[:n])


def add_column(block: str, column: str, value):
    def edit(df):
        df[column] = value
        return df
    return lambda d: edit_star(d / "sim" / "particles.star", block, edit)


def drop_columns(*columns: str):
    return lambda d: edit_star(d / "sim" / "particles.star", "particles",
                               lambda df: df.drop(columns=list(columns)))


# ------------------------------------------------------------------------ commands

REFINE = ["refine", "--particles", "{d}/sim/particles.star", "--reference", "{d}/start.mrc",
          "--out", "{d}/run", "--max-iter", "1"]
RECONSTRUCT = ["reconstruct", "--particles", "{d}/sim/particles.star", "--out",
               "{d}/rec/map.mrc"]
SIMULATE = ["simulate", "spa", "--map", "{d}/start.mrc", "--out", "{d}/simout", "--n", "4"]
SUBTOMO = ["simulate", "subtomo", "--map", "{d}/start.mrc", "--out", "{d}/simout", "--n", "2"]


def with_ref(name):
    return [a.replace("{d}/start.mrc", "{d}/" + name) for a in REFINE]


# id: (corruption, argv, output path, words the message must contain: file, field, expected)
CASES = {
    "truncated stack": (truncate("sim/particles.mrcs"), REFINE, "run",
                        ["particles.mrcs", "file size vs header", "expected 25600 bytes",
                         "the file has 25500 bytes", "truncated"]),
    "truncated map": (truncate("start.mrc", 4000), REFINE, "run",
                      ["start.mrc", "file size vs header", "expected 132096 bytes"]),
    "MRC shorter than its header": (lambda d: (d / "start.mrc").write_bytes(b"MRC" * 100),
                                    REFINE, "run",
                                    ["start.mrc", "file size vs header", "1024-byte MRC header"]),
    "wrong extended header size": (poke_int32("start.mrc", 92, 4096), REFINE, "run",
                                   ["start.mrc", "file size vs header", "extended header 4096"]),
    "wrong nx in stack header": (poke_int32("sim/particles.mrcs", 0, 33), REFINE, "run",
                                 ["particles.mrcs", "file size vs header", "33*32*6"]),
    "not an MRC file": (lambda d: (d / "start.mrc").write_bytes(b"\0" * 4096), REFINE, "run",
                        ["start.mrc", "file", "a readable, complete MRC file"]),
    "non-cubic map": (raw_mrc("ref.mrc", np.zeros((32, 32, 30))), with_ref("ref.mrc"), "run",
                      ["ref.mrc", "shape", "a cubic map", "(32, 32, 30)"]),
    "odd-sized map (refine)": (raw_mrc("ref.mrc", np.zeros((31, 31, 31))), with_ref("ref.mrc"),
                               "run", ["ref.mrc", "box size", "an even box", "31"]),
    "odd-sized map (simulate)": (raw_mrc("start.mrc", np.zeros((31, 31, 31))), SIMULATE,
                                 "simout", ["start.mrc", "box size", "an even box"]),
    "map box differs from the stack's": (raw_mrc("ref.mrc", np.zeros((48, 48, 48))),
                                         with_ref("ref.mrc"), "run",
                                         ["ref.mrc", "box 48 px", "expected the particles' 32 px"]),
    "stack box differs from the STAR's": (raw_mrc("sim/particles.mrcs", np.zeros((6, 24, 24))),
                                          REFINE, "run",
                                          ["particles.mrcs", "box size", "expected 32 pixels"]),
    "non-square stack images": (raw_mrc("sim/particles.mrcs", np.zeros((6, 32, 30))),
                                RECONSTRUCT, "rec", ["particles.mrcs", "nx, ny", "square images"]),
    "NaN pixel in the stack (refine)": (nan_image(3), REFINE, "run",
                                        ["particles.mrcs", "pixel values", "finite numbers",
                                         "image 4, particle 4"]),
    "Inf pixel in the stack (reconstruct)": (nan_image(5, np.inf), RECONSTRUCT, "rec",
                                             ["particles.mrcs", "pixel values", "finite numbers",
                                              "image 6"]),
    "NaN voxel in the map": (raw_mrc("start.mrc", np.full((32, 32, 32), np.nan)), REFINE, "run",
                             ["start.mrc", "values", "finite voxel values"]),
    "empty stack": (raw_mrc("sim/particles.mrcs", np.zeros((0, 32, 32))), REFINE, "run",
                    ["particles.mrcs", "nz (number of images)", "at least one image"]),
    "STAR with no particle rows": (empty_star, REFINE, "run",
                                   ["particles.star", "particles", "at least one particle row"]),
    "simulate zero particles": (noop, SIMULATE + ["--n", "0"], "simout",
                                ["--n 0", "expected >= 1"]),
    "STAR missing rlnImageName": (drop_column("particles", "rlnImageName"), REFINE, "run",
                                  ["particles.star", "column rlnImageName", "required"]),
    "STAR missing rlnVoltage": (drop_column("optics", "rlnVoltage"), RECONSTRUCT, "rec",
                                ["particles.star", "column rlnVoltage", "needed with rlnDefocusU"]),
    "STAR not parseable": (lambda d: (d / "sim" / "particles.star").write_text(
                               "data_\nloop_\n_rlnImageName #1\n_rlnAngleRot #2\n1@a.mrcs\n\x00"),
                           REFINE, "run", ["particles.star", "file", "a parseable STAR file"]),
    "rlnImageName past the end of the stack": (set_cell("particles", "rlnImageName", 2,
                                                        "000009@particles.mrcs"), REFINE, "run",
                                               ["particles.mrcs", "image index",
                                                "<= stack length 6", "000009@particles.mrcs"]),
    "rlnImageName names a missing file": (set_cell("particles", "rlnImageName", 2,
                                                   "000003@missing.mrcs"), REFINE, "run",
                                          ["missing.mrcs", "file", "an existing image file",
                                           "not found", "particle 3"]),
    "malformed rlnImageName": (set_cell("particles", "rlnImageName", 1, "0@particles.mrcs"),
                               REFINE, "run", ["particles.star", "column rlnImageName",
                                               "N >= 1", "row 2"]),
    "pixel size STAR vs stack": (set_cell("optics", "rlnImagePixelSize", 0, 5.0), RECONSTRUCT,
                                 "rec", ["particles.mrcs", "header voxel size",
                                         "5 Å within 1%", "6.0"]),
    "pixel size STAR vs map": (set_cell("optics", "rlnImagePixelSize", 0, 5.0), REFINE, "run",
                               ["start.mrc", "pixel size 6.0 Å", "expected the particles' 5.0 Å"]),
    "Euler angle out of range": (set_cell("particles", "rlnAngleTilt", 4, 200.0), REFINE, "run",
                                 ["particles.star", "column rlnAngleTilt", "[0, 180] degrees",
                                  "200.0", "row 5"]),
    "Euler angle not a number": (set_cell("particles", "rlnAngleRot", 1, "abc"), REFINE, "run",
                                 ["particles.star", "column rlnAngleRot", "a number", "'abc'",
                                  "row 2"]),
    "non-finite defocus": (set_cell("particles", "rlnDefocusU", 0, "nan"), RECONSTRUCT, "rec",
                           ["particles.star", "column rlnDefocusU", "a finite number", "row 1"]),
    "negative SNR": (noop, SIMULATE + ["--snr", "-1"], "simout",
                     ["--snr -1.0", "expected a positive number"]),
    "zero SNR": (noop, SIMULATE + ["--snr", "0"], "simout", ["--snr 0.0", "expected a positive number"]),
    "tilt range outside ±90°": (noop, SUBTOMO + ["--tilt-range=-100,60"], "simout",
                                ["tilt range [-100.0, 60.0]", "-90 <= min_tilt < max_tilt <= 90"]),
    "refine option out of range": (noop, REFINE + ["--threads", "0"], "run",
                                   ["refine option threads=0", "out of range", "expected >= 1"]),
    "output folder holds a different run (--continue)": (
        other_config_run, REFINE + ["--continue"], "run",
        ["run.json", "field config", "holds a different run"]),
    "output folder holds a run (new run)": (fake_run("{}"), REFINE, "run",
                                            ["run", "already holds a run", "--continue"]),
    "output folder holds other files": (fake_run(None, ["notes.txt"]), REFINE, "run",
                                        ["run", "expected an empty or new folder"]),
    "STAR without defocus (refine)": (drop_columns("rlnDefocusU", "rlnDefocusV"), REFINE, "run",
                                      ["particles.star", "column rlnDefocusU",
                                       "expected each particle's defocus", "--no-ctf"]),
    "STAR without defocus (reconstruct)": (drop_columns("rlnDefocusU", "rlnDefocusV"),
                                           RECONSTRUCT, "rec",
                                           ["particles.star", "column rlnDefocusU", "--no-ctf"]),
    "one particle": (keep_rows(1), REFINE, "run",
                     ["particles.star", "particles", "expected at least 2 for two half sets"]),
    "every rlnRandomSubset equal": (add_column("particles", "rlnRandomSubset", 2), REFINE, "run",
                                    ["particles.star", "column rlnRandomSubset",
                                     "both half sets 1 and 2", "none in half 1"]),
    "rlnRandomSubset not 1 or 2": (add_column("particles", "rlnRandomSubset", 3), RECONSTRUCT,
                                   "rec", ["particles.star", "column rlnRandomSubset",
                                           "expected 1 or 2, got 3"]),
    "negative pixel size": (set_cell("optics", "rlnImagePixelSize", 0, -3.0), REFINE, "run",
                            ["particles.star", "column rlnImagePixelSize",
                             "expected a pixel size > 0 Å", "-3.0", "row 1"]),
    "zero voltage": (set_cell("optics", "rlnVoltage", 0, 0.0), RECONSTRUCT, "rec",
                     ["particles.star", "column rlnVoltage", "voltage > 0 kV", "0.0"]),
    "negative Cs": (set_cell("optics", "rlnSphericalAberration", 0, -2.7), REFINE, "run",
                    ["particles.star", "column rlnSphericalAberration", ">= 0 mm", "-2.7"]),
    "amplitude contrast 1": (set_cell("optics", "rlnAmplitudeContrast", 0, 1.0), REFINE, "run",
                             ["particles.star", "column rlnAmplitudeContrast",
                              "in [0, 1)", "1.0"]),
    "zero box size": (set_cell("optics", "rlnImageSize", 0, 0), REFINE, "run",
                      ["particles.star", "column rlnImageSize", "a box size > 0 pixels"]),
    "--continue without a run": (noop, REFINE + ["--continue"], "run",
                                 ["run", "no run to continue", "run.json missing"]),
}


def snapshot(path: Path):
    """Every file under ``path`` with its SHA-256 (None if ``path`` does not exist)."""
    if not path.exists():
        return None
    return {str(f.relative_to(path)): hashlib.sha256(f.read_bytes()).hexdigest()
            for f in sorted(path.rglob("*")) if f.is_file()}


@pytest.fixture
def tripwires(monkeypatch):
    """Heavy work fails the test if it starts."""
    def tripwire(*args, **kwargs):
        raise AssertionError("heavy work started before the input was checked")
    import cryoalign.reconstruct.pipeline as pipeline
    import cryoalign.runs.datasets as dataset
    import cryoalign.runs.refine_run as driver
    for module, name in ((driver, "initial_state"), (driver, "run_iterations"),
                         (pipeline, "reconstruct_particles"), (dataset, "clean_image_chunks"),
                         (dataset, "simulate_subtomograms")):
        monkeypatch.setattr(module, name, tripwire)


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_refused_clearly_and_writes_nothing(case, base, tmp_path, capsys, tripwires):
    corrupt, argv, out, words = CASES[case]
    work = tmp_path / "w"
    shutil.copytree(base, work)
    corrupt(work)
    before = snapshot(work / out)
    argv = [a.replace("{d}", str(work)) for a in argv]
    try:
        code = cli(argv)
    except SystemExit as exit_:             # argparse refusals
        code = exit_.code
    err = capsys.readouterr().err
    assert code == 2, err
    missing = [w for w in words if w not in err]
    assert not missing, f"{missing} not in: {err}"
    assert snapshot(work / out) == before, "the command left output behind"
    assert not list(work.rglob("*.tmp")), "a temporary file was left behind"


def test_the_docs_table_has_a_row_per_case():
    text = (Path(__file__).resolve().parents[1] / "docs" / "reliability.md").read_text()
    missing = [case for case in CASES if f"| {case} |" not in text]
    assert not missing, f"docs/reliability.md lacks rows for {missing}"

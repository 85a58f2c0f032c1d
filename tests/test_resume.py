"""Interruption and determinism of `cryoalign refine` (see docs/reliability.md).

A refinement killed with SIGKILL in the middle of an iteration and resumed with
``--continue`` ends with the same poses and map, byte for byte, as an uninterrupted run
with the same seed; every committed iteration folder is complete; two runs with the same
seed give the same files; ``--threads 1`` and ``--threads 2`` give the same results.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import mrcfile
import numpy as np
import pytest

from cryoalign.io.errors import InputError
from cryoalign.io.mrc import read_map
from cryoalign.io.relion import read_particles
from cryoalign.io.rundir import RunDirectory, load_state
from cryoalign.io.star import read_star

ROOT = Path(__file__).resolve().parents[1]
N, BOX = 100, 32
MAPS = ("map.mrc", "half1.mrc", "half2.mrc", "half1_unfil.mrc", "half2_unfil.mrc")
ITERATION_FILES = ("state.npz", *MAPS, "mask.mrc", "fsc.csv", "particles.star")
RESULT_FILES = (*MAPS, "mask.mrc", "fsc.csv", "particles.star")
POSE_COLUMNS = ("rlnAngleRot", "rlnAngleTilt", "rlnAnglePsi", "rlnOriginXAngst",
                "rlnOriginYAngst", "rlnCryoalignScore")

#: ``python -c`` this, MARKER, then ``cryoalign`` arguments: the real command line, except
#: that the E-step of iteration 2 reports its first finished chunk by writing MARKER and
#: then waits, so that the test's SIGKILL lands in the middle of that iteration whatever
#: the machine's speed or load (iteration 1 runs untouched; nothing of iteration 2 is
#: committed yet). It waits for the kill rather than killing itself: the signal comes from
#: outside, as a user's or a scheduler's would.
STOP_IN_ITERATION_2 = r"""
import sys, time
from pathlib import Path
import cryoalign.refinement.schedule as schedule
marker, real_iterate = Path(sys.argv[1]), schedule.iterate

def iterate(state, data, config, global_now, progress=None, *args, **kwargs):
    if state.iteration == 1:                                   # running iteration 2
        def bars(label, total):
            def update(n):
                written = marker.with_name(marker.name + ".tmp")   # atomic: never seen empty
                written.write_text(label)
                written.replace(marker)
                time.sleep(600)                                # SIGKILLed here
            return update
        progress = bars
    return real_iterate(state, data, config, global_now, progress, *args, **kwargs)

schedule.iterate = iterate
from cryoalign.cli.main import main
sys.argv = ["cryoalign", *sys.argv[2:]]
sys.exit(main(sys.argv[1:]))
"""


def cryoalign(*args: str, stderr=subprocess.PIPE, code: str | None = None) -> subprocess.Popen:
    """``python -m cryoalign.cli.main ARGS`` (or ``python -c CODE ARGS``)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    head = ["-m", "cryoalign.cli.main"] if code is None else ["-c", code]
    return subprocess.Popen([sys.executable, *head, *args], env=env, stdout=subprocess.DEVNULL,
                            stderr=stderr, text=True)


def run_ok(*args: str) -> None:
    p = cryoalign(*args)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err


@pytest.fixture(scope="module")
def data(cftr_refine_dataset):
    """100 CFTR particles at 32 px (6 Å/px), SNR 0.5, and a 40-Å start (a copy of its own:
    the runs are written into it)."""
    return cftr_refine_dataset(N, private="resume")


def refine_args(data: Path, out: Path, threads: int = 1, *extra: str) -> list[str]:
    """Three iterations: the kill lands in the 2nd, and the resumed run goes on past the
    iteration it redid (two iterations would save ~25% of this file's time, but a kill in
    the last iteration would leave that unchecked). Two E-step chunks per half (chunks of
    32, ~50 particles a half)."""
    return ["refine", "--particles", str(data / "sim" / "particles.star"), "--reference",
            str(data / "start.mrc"), "--out", str(out), "--diameter", "170", "--shift-range",
            "2", "--chunk-size", "32", "--max-iter", "3", "--seed", "4", "--threads",
            str(threads), *extra]


class Uninterrupted:
    """The uninterrupted runs the tests compare with, started together in the background
    (each is mostly one core's work; the machine's other core would sit idle otherwise):
    ``straight`` (seed 4, one thread), ``again`` (the same) and ``two_threads``."""

    RUNS = {"straight": 1, "again": 1, "two_threads": 2}

    def __init__(self, data: Path):
        self.data, self.procs, self.done = data, {}, {}
        for name, threads in self.RUNS.items():
            with open(data / f"{name}.stderr", "w") as err:     # a file: a pipe could fill up
                self.procs[name] = cryoalign(*refine_args(data, data / name, threads), stderr=err)

    def __getitem__(self, name: str) -> Path:
        """The run folder of ``name``, once it finished (it must succeed)."""
        if name not in self.done:
            p = self.procs[name]
            p.wait(timeout=300)
            assert p.returncode == 0, (self.data / f"{name}.stderr").read_text()
            self.done[name] = self.data / name
        return self.done[name]

    def stop(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
            p.wait()


@pytest.fixture(scope="module")
def runs(data):
    runs = Uninterrupted(data)
    yield runs
    runs.stop()


def assert_iteration_complete(folder: Path, n: int = N, box: int = BOX) -> None:
    """Every file of a committed iteration is present, readable and of the right size."""
    names = sorted(p.name for p in folder.iterdir())
    assert names == sorted(ITERATION_FILES), names
    for name in MAPS:
        vol, _ = read_map(folder / name)             # complete: size matches the header
        assert vol.shape == (box,) * 3 and (folder / name).stat().st_size == 1024 + 4 * box ** 3
    assert len(read_particles(folder / "particles.star")) == n
    state = load_state(folder / "state.npz")
    assert state.rotations.shape == (n, 3, 3) and state.iteration == int(folder.name[3:])
    assert (folder / "fsc.csv").read_text().count("\n") > box // 2


def poses(run: Path) -> np.ndarray:
    df = read_star(run / "particles.star")["particles"]
    return np.stack([df[c].to_numpy(dtype=float) for c in POSE_COLUMNS], axis=1)


def differences(a: Path, b: Path) -> dict:
    """Max abs difference of the maps and pose columns; which result files differ in bytes."""
    da = poses(a) - poses(b)
    da[:, :3] = (da[:, :3] + 180.0) % 360.0 - 180.0             # angles: modulo 360
    return {"map": float(np.abs(mrcfile.read(a / "map.mrc") - mrcfile.read(b / "map.mrc")).max()),
            **{c: float(np.abs(da[:, k]).max()) for k, c in enumerate(POSE_COLUMNS)},
            "differing_files": [f for f in RESULT_FILES
                                if (a / f).read_bytes() != (b / f).read_bytes()]}


def without_timings(history: list[dict]) -> list[dict]:
    return [{k: v for k, v in h.items() if not k.endswith("_seconds")} for h in history]


# ---------------------------------------------------------------------------- tests


def test_sigkill_mid_iteration_then_continue_matches_an_uninterrupted_run(data, runs):
    out, marker = data / "killed", data / "killed.in_iteration_2"
    p = cryoalign(str(marker), *refine_args(data, out), code=STOP_IN_ITERATION_2)
    deadline = time.monotonic() + 240
    while not marker.exists():
        assert p.poll() is None, f"ended before iteration 2's E-step: {p.stderr.read()}"
        assert time.monotonic() < deadline, "iteration 2's E-step never started"
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)                    # after a chunk of iteration 2's E-step
    _, err = p.communicate(timeout=30)
    assert p.returncode == -signal.SIGKILL, err
    assert marker.read_text().startswith("iteration 2 E-step"), marker.read_text()
    log = out / "run.log"
    assert "iteration 1:" in log.read_text() and "iteration 2:" not in log.read_text()
    assert (out / "latest").read_text().strip() == "1"
    assert sorted(f.name for f in (out / "iterations").iterdir()) == ["it_001"]
    assert_iteration_complete(out / "iterations" / "it_001")

    run_ok(*refine_args(data, out, 1, "--continue"))
    assert "continuing after iteration 1" in log.read_text()
    straight = runs["straight"]
    d = differences(straight, out)
    assert d["differing_files"] == [], d             # identical bytes, not just close
    assert all(v == 0.0 for k, v in d.items() if k != "differing_files"), d
    for it in (1, 2, 3):
        assert_iteration_complete(out / "iterations" / f"it_{it:03d}")
        a = load_state(straight / "iterations" / f"it_{it:03d}" / "state.npz")
        b = load_state(out / "iterations" / f"it_{it:03d}" / "state.npz")
        for name in ("rotations", "origins_px", "scores", "references", "inv_sigma2"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    leftovers = [p.name for p in (out / "iterations").iterdir() if p.name.startswith(".")]
    assert leftovers == [] and not list(out.glob(".*.tmp")), leftovers
    history = json.loads((out / "metrics.json").read_text())["iterations"]
    assert without_timings(history) == without_timings(
        json.loads((straight / "metrics.json").read_text())["iterations"])


def test_same_seed_and_threads_give_identical_files(runs):
    straight, again = runs["straight"], runs["again"]
    assert differences(straight, again)["differing_files"] == []
    for it in (1, 2, 3):
        for name in ITERATION_FILES[1:]:
            a = straight / "iterations" / f"it_{it:03d}" / name
            assert a.read_bytes() == (again / "iterations" / f"it_{it:03d}" / name).read_bytes(), a
    m1, m2 = (json.loads((r / "metrics.json").read_text()) for r in (straight, again))
    assert without_timings(m1["iterations"]) == without_timings(m2["iterations"])


def test_one_and_two_threads_agree(runs):
    """Each insertion thread owns a slab of z planes and adds the particles in order, so
    one thread and two make the same sums: identical maps, poses and scores."""
    straight, two = runs["straight"], runs["two_threads"]
    d = differences(straight, two)
    print("threads 1 vs 2:", d)
    assert d["map"] == 0, d
    for c in POSE_COLUMNS[:5]:
        assert d[c] == 0, d


def test_a_failed_iteration_commit_leaves_no_folder_and_keeps_latest(tmp_path):
    run = RunDirectory(tmp_path / "run")
    assert run.start({"inputs": {}, "config": {}}, resume=False) == 0
    run.commit_iteration(1, lambda f: (f / "a.txt").write_text("one\n"), keep_in_iteration=())

    def half_written(folder):
        (folder / "a.txt").write_text("partial")
        raise KeyboardInterrupt                      # as a crash in the middle of writing
    with pytest.raises(KeyboardInterrupt):
        run.commit_iteration(2, half_written, keep_in_iteration=())
    assert run.latest() == 1 and not run.iteration_dir(2).exists()
    assert sorted(p.name for p in run.iterations.iterdir()) == ["it_001"]
    assert (run.path / "a.txt").read_text() == "one\n"


def test_continue_removes_what_a_killed_run_left_half_written(tmp_path):
    """SIGKILL skips the clean-up: a temporary iteration folder and a temporary file stay;
    --continue removes them and resumes after the last committed iteration."""
    run = RunDirectory(tmp_path / "run")
    identity = {"inputs": {"x": 1}, "config": {"y": 2}}
    run.start(identity, resume=False)
    run.commit_iteration(1, lambda f: (f / "a.txt").write_text("one\n"), keep_in_iteration=())
    stale = run.iterations / ".it_002.abc123"
    stale.mkdir()
    (stale / "map.mrc").write_bytes(b"half")
    (run.path / ".map.mrc.xyz.tmp").write_bytes(b"half")
    assert run.start(identity, resume=True) == 1
    assert not stale.exists() and not (run.path / ".map.mrc.xyz.tmp").exists()
    assert (run.iteration_dir(1) / "a.txt").read_text() == "one\n"
    with pytest.raises(InputError, match="different run"):
        run.start({"inputs": {"x": 2}, "config": {"y": 2}}, resume=True)

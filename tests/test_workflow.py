"""Batch workflows: a sweep runs every case, resumes after a kill without re-running
finished cases, and summarises them."""

from __future__ import annotations

import csv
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
import starfile
from scipy.spatial.transform import Rotation

from cryoalign.cli.main import main as cli
from cryoalign.io.errors import InputError
from cryoalign.workflow.spec import read_workflow

ROOT = Path(__file__).resolve().parents[1]

TINY = """
name = "tiny"
kind = "spa"
box = 32
[simulate]
max-shift-px = 1
seed = 3
[refine]
max-iter = 1
angular-step = 30
[sweep]
"simulate.snr" = [0.1, 0.3, 1.0]
"simulate.n" = [40, 60]
"""


def test_cases_are_the_product_of_the_swept_values(tmp_path):
    f = tmp_path / "w.toml"
    f.write_text(TINY)
    wf = read_workflow(f)
    cases = wf.cases()
    assert len(cases) == 6 and len({c.case_id for c in cases}) == 6
    assert {(c.values["simulate.snr"], c.values["simulate.n"]) for c in cases} == {
        (s, n) for s in (0.1, 0.3, 1.0) for n in (40, 60)}
    args = wf.arguments(cases[0], "simulate")
    assert "--snr=0.1" in args and "--n=40" in args and "--seed=3" in args
    assert wf.arguments(cases[0], "refine") == ["--max-iter=1", "--angular-step=30"]


def test_shipped_workflows_parse_and_their_options_exist():
    from cryoalign.workflow.runner import check_arguments
    files = sorted((ROOT / "workflows").glob("*.toml"))
    assert len(files) >= 3
    for f in files:
        wf = read_workflow(f)
        assert len(wf.cases()) >= 6, f
        check_arguments(wf)                      # every option known to its command


@pytest.mark.parametrize("text, field", [
    (TINY.replace('kind = "spa"', 'kind = "cryo"'), "kind"),
    (TINY.replace('"simulate.n"', '"simulate_n"'), "sweep.simulate_n"),
    (TINY.replace("[0.1, 0.3, 1.0]", "[]"), "sweep.simulate.snr"),
    (TINY.replace("box = 32", "box = 33"), "box"),
    (TINY.replace("= [40, 60]", "= [40, 60"), "valid TOML"),
])
def test_bad_workflow_files_name_the_key(tmp_path, text, field):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(InputError, match=field.replace(".", r"\.")) as err:
        read_workflow(f)
    assert str(f) in str(err.value)


def test_unknown_option_is_refused_before_any_case_runs(tmp_path, capsys):
    f = tmp_path / "w.toml"
    f.write_text(TINY.replace("angular-step = 30", "angular-stepp = 30"))
    assert cli(["workflow", "run", str(f), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "angular-stepp" in err and "refine" in err
    assert not (tmp_path / "out" / "cases").exists()


def test_sweep_resumes_after_a_kill_and_summarises(tmp_path):
    f = tmp_path / "w.toml"
    f.write_text(TINY)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "cryoalign.cli.main", "workflow", "run", str(f), "--out", str(out)]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    deadline = time.time() + 240
    while not list(out.glob("cases/*/case.json")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    finished = {p: p.stat().st_mtime_ns for p in out.glob("cases/*/case.json")}
    assert 1 <= len(finished) < 6, "the kill should land mid-sweep"
    assert cli(["workflow", "run", str(f), "--out", str(out)]) == 0
    assert all(p.stat().st_mtime_ns == t for p, t in finished.items())   # not re-run
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert len(rows) == 6
    import matplotlib.image as mpimg
    for name in ("summary_snr.png", "summary_n.png"):
        assert mpimg.imread(out / name).shape[0] > 100

    # What the sweep found, measured here from its files (true and refined STAR files,
    # truth.mrc, start.mrc, map.mrc) without the package's evaluation code. Each case: 40
    # or 60 particles of the 32-px CFTR phantom (6 Å/px), one iteration of a 30-deg global
    # search plus local refinement from the truth low-passed to 40 Å. Values measured at
    # commit 5498585 (SNR 0.1 / 0.3 / 1.0): median error 116 / 13.0 / 7.1 deg (n 40) and
    # 30.5 / 12.5 / 5.8 deg (n 60); FSC-vs-truth 0.5 at 31.8 / 25.5 / 19.1 Å and
    # 29.2 / 24.6 / 16.2 Å; the start's own 34.5 Å.
    with mrcfile.open(out / "truth.mrc") as m:
        truth, pixel = m.data.astype(np.float64), float(m.voxel_size.x)
    assert pixel == pytest.approx(6.0)                  # the 3-Å, 64-px phantom at 32 px
    start_res = fsc_05_angstrom(mrcfile.read(out / "start.mrc"), truth, pixel)
    median, res = {}, {}
    for r in rows:
        case = out / "cases" / r["case"]
        snr, n = float(r["simulate.snr"]), int(r["simulate.n"])
        assert int(r["n_particles"]) == n and r["handedness_flipped"] == "False"
        error = angular_errors_deg(case / "sim" / "particles.star", case / "run" / "particles.star")
        median[snr, n] = float(np.median(error))
        res[snr, n] = fsc_05_angstrom(mrcfile.read(case / "run" / "map.mrc"), truth, pixel)
        # the summary says the same: its median is after the best global rotation G, which
        # moves every error, so their median, by at most G's angle (triangle inequality)
        assert abs(float(r["median_angular_error_deg"]) - median[snr, n]) <= (
            float(r["global_rotation_deg"]) + 1e-6), (r, median[snr, n])
        assert float(r["fsc_truth_0.5_angstrom"]) == pytest.approx(res[snr, n], rel=1e-3), r
        assert np.isfinite(res[snr, n]), r       # inf: below 0.5 from the first shell on
    print("median angular error (deg):", median, "FSC vs truth 0.5 (Å):", res, "start:", start_res)
    for n in (40, 60):
        # SNR 1: under 15 deg, half the global step (only the local passes get there),
        # 2x the measured 6-7 deg; SNR 0.3: under the step (measured 12.5-13 deg). Random
        # poses give 132 deg (the angle has density (1 - cos t) / pi: t - sin t = pi / 2).
        assert median[1.0, n] < 15.0 and median[0.3, n] < 30.0, median
        # the refined map holds detail the start lacks: finer than the start's resolution
        # at SNR >= 0.3 (measured 74% of it at most), by 25% at SNR 1 (measured 47-55%)
        assert res[0.3, n] < start_res and res[1.0, n] < 0.75 * start_res, (res, start_res)
        # more signal does at least as well (measured gaps of 2x in error, 5 Å in FSC)
        assert median[1.0, n] <= median[0.3, n] <= median[0.1, n], median
        assert res[1.0, n] <= res[0.3, n] <= res[0.1, n], res


def angular_errors_deg(truth_star: Path, refined_star: Path) -> np.ndarray:
    """Geodesic angle (deg) between each particle's true and refined pose, from RELION's
    ZYZ Euler angles (``starfile`` and ``scipy``, not the package's readers or rotations).
    RELION's matrix for (rot, tilt, psi) is the transpose of scipy's intrinsic "ZYZ" one;
    the angle of A^T B does not depend on that transposition."""
    a, b = (starfile.read(f, always_dict=True)["particles"] for f in (truth_star, refined_star))
    def images(df):                      # "N@path", the path relative to the STAR file
        return [(i, Path(f).name) for i, f in (name.split("@") for name in df["rlnImageName"])]
    assert images(a) == images(b)        # the same particles, in the same order
    angles = ["rlnAngleRot", "rlnAngleTilt", "rlnAnglePsi"]
    ra, rb = (Rotation.from_euler("ZYZ", df[angles].to_numpy(float), degrees=True) for df in (a, b))
    return np.degrees((ra.inv() * rb).magnitude())


def fsc_05_angstrom(map1: np.ndarray, map2: np.ndarray, pixel: float) -> float:
    """Resolution (Å) where the FSC of two maps (shells of rounded radius) first drops
    below 0.5, interpolated linearly between shells; ``inf`` if shell 1 is already below."""
    f1, f2 = np.fft.fftn(map1.astype(np.float64)), np.fft.fftn(map2.astype(np.float64))
    d = map1.shape[0]
    k = np.fft.fftfreq(d) * d
    shell = np.rint(np.sqrt(k[:, None, None] ** 2 + k[None, :, None] ** 2
                            + k[None, None, :] ** 2)).astype(int).ravel()
    sums = [np.bincount(shell, w.ravel())[: d // 2 + 1]
            for w in ((f1 * f2.conj()).real, np.abs(f1) ** 2, np.abs(f2) ** 2)]
    curve = sums[0] / np.sqrt(sums[1] * sums[2])
    below = np.nonzero(curve[1:] < 0.5)[0]
    if not below.size:
        return d * pixel / (d // 2)
    i = below[0] + 1
    if i == 1:
        return float("inf")
    t = (curve[i - 1] - 0.5) / (curve[i - 1] - curve[i])
    return d * pixel / (i - 1 + t)


@pytest.mark.slow
def test_the_cleaning_workflow_runs_every_step_and_resumes(tmp_path):
    """`workflows/clean_mixture.py` at a small size: every step's output is written, the two
    refined classes hold disjoint particles none of which is flagged as junk, each class's
    share of its majority state and every selection's count of each kind of image are
    counted from the simulator's labels, and a second run does nothing (every step
    reported done)."""
    from cryoalign.io.relion import read_particles
    out = tmp_path / "clean"
    argv = [sys.executable, str(ROOT / "workflows" / "clean_mixture.py"), "--out", str(out), "--n", "300",
            "--junk", "60", "--box", "32", "--k2d", "8", "--classify3d-iter", "4", "--refine-iter", "2", "-q"]
    subprocess.run(argv, check=True, capture_output=True, text=True, cwd=tmp_path)
    summary = json.loads((out / "summary.json").read_text())
    names = []
    for record in summary["classes"]:
        c = record["class"]
        chosen = read_particles(out / f"class{c}.star")
        assert not np.any(chosen.extra["rlnCryoalignJunk"].astype(int))
        assert set(chosen.extra["rlnClassNumber"].astype(int)) == {c} and record["particles"] == len(chosen)
        truth = read_particles(out / f"class{c}_truth.star")
        states = truth.extra["rlnCryoalignTrueState"].astype(int)
        assert record["share_of_state"] == pytest.approx(np.mean(states == record["state"]))
        assert (out / f"refine{c}" / "map.mrc").exists() and (out / f"refine{c}" / "evaluation.json").exists()
        names.append(set(chosen.image_names))
        kinds = dict(zip(*np.unique([f"state {s}" if s > 0 else str(k) for s, k in zip(
            states, truth.extra["rlnCryoalignJunkKind"].astype(str))], return_counts=True)))
        assert {n: v for n, v in record["kept"].items() if v} == {n: int(v) for n, v in kinds.items()}
    clean = read_particles(out / "abinitio_clean.star")
    assert sum(summary["kept"]["abinitio"].values()) == len(clean)
    assert sum(summary["kept"]["picked"].values()) == 2 * 300 + 2 * 60
    assert len(names) == 2 and not names[0] & names[1]
    again = subprocess.run(argv, check=True, capture_output=True, text=True, cwd=tmp_path).stdout
    commands = [line for line in again.splitlines() if line.startswith("$ cryoalign")]
    assert commands and all(line.endswith("# done") for line in commands)

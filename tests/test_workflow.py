"""Batch workflows: a sweep runs every case, resumes after a kill without re-running
finished cases, and summarises them."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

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
    for r in rows:                    # the evaluation against the truth is in every row
        assert 0 <= float(r["median_angular_error_deg"]) < 180
        assert float(r["fsc_truth_0.5_angstrom"]) >= 12.0          # 2 x 6 Å/px at best
    import matplotlib.image as mpimg
    for name in ("summary_snr.png", "summary_n.png"):
        assert mpimg.imread(out / name).shape[0] > 100
    high = [r for r in rows if r["simulate.snr"] == "1.0"]
    low = [r for r in rows if r["simulate.snr"] == "0.1"]
    assert (min(float(r["median_angular_error_deg"]) for r in high)
            < max(float(r["median_angular_error_deg"]) for r in low))  # more signal, better poses

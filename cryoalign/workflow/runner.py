"""Run a workflow's cases: simulate -> refine (or sta) -> evaluate, each in its own folder.

Layout of the output folder ``OUT``::

    workflow.json            the workflow as read (a folder holds one workflow)
    truth.mrc, start.mrc     the true map and the starting reference
    cases/<case id>/sim/     the simulated dataset (simulation.json written last)
    cases/<case id>/run/     the refinement run folder (resumed with --continue)
    cases/<case id>/case.json   the case's results, written atomically when it finished
    summary.csv, *.png       one row per case, and plots against the swept values

A case with ``case.json`` is never run again; an interrupted case keeps its finished
simulation and continues its refinement from the last finished iteration.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

from cryoalign.io.errors import InputError
from cryoalign.io.rundir import write_json
from cryoalign.workflow.spec import Case, Workflow


def prepare_inputs(workflow: Workflow, out: Path) -> tuple[Path, Path]:
    """Write (once) ``truth.mrc`` (the map, or the shipped phantom cropped to the
    workflow's box) and ``start.mrc`` (it low-passed); claim ``out`` for this workflow."""
    from cryoalign.density.phantom import load_phantom
    from cryoalign.fourier.filters import fourier_crop, lowpass
    from cryoalign.io.mrc import read_map, write_map
    out.mkdir(parents=True, exist_ok=True)
    record = out / "workflow.json"
    identity = json.loads(json.dumps(asdict(workflow)))
    identity.pop("source")
    if record.exists() and json.loads(record.read_text()) != identity:
        raise InputError(f"{record}: holds a different workflow than {workflow.source}; "
                         "choose another --out")
    truth, start = out / "truth.mrc", out / "start.mrc"
    if not start.exists():
        if workflow.map_path:
            volume, pixel = read_map(workflow.map_path)
        else:
            volume, pixel = load_phantom()
        if volume.shape[0] != workflow.box:
            pixel *= volume.shape[0] / workflow.box
            volume = fourier_crop(volume, workflow.box)
        write_map(truth, volume, pixel)
        write_map(start, lowpass(volume, workflow.start_lowpass_angstrom, pixel), pixel)
    write_json(record, identity)
    return truth, start


def check_arguments(workflow: Workflow) -> None:
    """Parse every case's command lines with the commands' own parsers before any case
    runs; an unknown option or a bad value is an :class:`InputError` naming the case."""
    import contextlib
    import io

    from cryoalign.cli.main import build_parser
    parser = build_parser()
    for case in workflow.cases():
        for argv in (["simulate", workflow.kind, "--map", "m.mrc", "--out", "o",
                      *workflow.arguments(case, "simulate")],
                     [workflow.refine_command, "--particles", "p.star", "--reference", "r.mrc",
                      "--out", "o", *workflow.arguments(case, "refine")]):
            err = io.StringIO()
            try:
                with contextlib.redirect_stderr(err):
                    parser.parse_args(argv)
            except SystemExit:
                message = err.getvalue().strip().splitlines()[-1] if err.getvalue() else ""
                raise InputError(f"{workflow.source}: case {case.case_id}: `cryoalign {argv[0]}` "
                                 f"rejects its options: {message}") from None


def _cli(argv: list[str]) -> None:
    from cryoalign.cli.main import main
    rc = main(["--quiet", *argv])
    if rc != 0:
        raise RuntimeError(f"cryoalign {' '.join(argv)} exited with status {rc}")


def run_case(workflow: Workflow, case: Case, out: Path, truth: Path, start: Path) -> dict:
    """Run one case to its ``case.json`` (or read it if the case already finished)."""
    folder = out / "cases" / case.case_id
    done = folder / "case.json"
    if done.exists():
        return json.loads(done.read_text())
    t0 = time.perf_counter()
    sim, run = folder / "sim", folder / "run"
    if not (sim / "simulation.json").exists():            # written last by the simulator
        shutil.rmtree(sim, ignore_errors=True)
        _cli(["simulate", workflow.kind, "--map", str(truth), "--out", str(sim),
              *workflow.arguments(case, "simulate")])
    resume = ["--continue"] if (run / "run.json").exists() else []
    _cli([workflow.refine_command, "--particles", str(sim / "particles.star"), "--reference",
          str(start), "--out", str(run), *workflow.arguments(case, "refine"), *resume])
    _cli(["evaluate", "--run", str(run), "--truth", str(sim / "particles.star"),
          "--truth-map", str(truth)])
    history = json.loads((run / "metrics.json").read_text())["iterations"]
    record = {"case": case.case_id, **case.values,
              **json.loads((run / "evaluation.json").read_text()),
              "iterations": len(history),
              "refine_seconds": sum(h["estep_seconds"] + h["mstep_seconds"] for h in history),
              "case_wall_seconds_this_session": time.perf_counter() - t0}
    write_json(done, record)
    return record


def run_workflow(workflow: Workflow, out: str | Path, workers: int | None = None,
                 progress: Callable[[int], None] | None = None) -> list[dict]:
    """Run every unfinished case (in process, or on ``workers`` dask worker processes),
    then write ``summary.csv`` and the plots; return the case records in sweep order."""
    from cryoalign.workflow.summary import write_summary
    out = Path(out)
    check_arguments(workflow)
    truth, start = prepare_inputs(workflow, out)
    cases = workflow.cases()
    if workers:
        from dask.distributed import Client, LocalCluster, as_completed
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                          dashboard_address=None) as cluster, Client(cluster) as client:
            futures = client.map(run_case, [workflow] * len(cases), cases, [out] * len(cases),
                                 [truth] * len(cases), [start] * len(cases), pure=False)
            for _ in as_completed(futures):
                if progress:
                    progress(1)
            records = client.gather(futures)
    else:
        records = []
        for case in cases:
            records.append(run_case(workflow, case, out, truth, start))
            if progress:
                progress(1)
    write_summary(records, workflow, out)
    return records

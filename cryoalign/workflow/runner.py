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

import argparse
import contextlib
import io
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


def _parser(command: str) -> argparse.ArgumentParser:
    """The argument parser of one sub-command (``simulate``, ``refine`` or ``sta``), as the
    command line builds it; the workflow's options are written in its terms."""
    from cryoalign.cli import refine, simulate, sta
    module = {"simulate": simulate, "refine": refine, "sta": sta}[command]
    parser = argparse.ArgumentParser(prog=f"cryoalign {command}", exit_on_error=False)
    module.add_args(parser)
    return parser


def _parse(command: str, argv: list[str], workflow: Workflow, case: Case) -> argparse.Namespace:
    """``argv`` parsed by the ``command``'s parser; a refused option is an
    :class:`InputError` naming the case."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return _parser(command).parse_args(argv)
    except (SystemExit, argparse.ArgumentError) as e:
        lines = err.getvalue().strip().splitlines()
        message = lines[-1] if lines else str(e)
        raise InputError(f"{workflow.source}: case {case.case_id}: `cryoalign {command}` "
                         f"rejects its options: {message}") from None


def _simulate_argv(workflow: Workflow, case: Case, truth: Path, sim: Path) -> list[str]:
    return [workflow.kind, "--map", str(truth), "--out", str(sim), *workflow.arguments(case, "simulate")]


def _refine_argv(workflow: Workflow, case: Case, start: Path, sim: Path, run: Path) -> list[str]:
    from cryoalign.runs.datasets import PICKED_STAR  # the particles without their true poses
    return ["--particles", str(sim / PICKED_STAR), "--reference", str(start), "--out", str(run),
            *workflow.arguments(case, "refine")]


def check_arguments(workflow: Workflow) -> None:
    """Parse every case's command lines with the commands' own parsers before any case
    runs; an unknown option or a bad value is an :class:`InputError` naming the case."""
    for case in workflow.cases():
        _parse("simulate", _simulate_argv(workflow, case, Path("m.mrc"), Path("o")), workflow, case)
        _parse(workflow.refine_command, _refine_argv(workflow, case, Path("r.mrc"), Path("o"), Path("o")),
               workflow, case)


def _refine(workflow: Workflow, case: Case, start: Path, sim: Path, run: Path):
    """The case's refinement (``cryoalign.refine`` or ``cryoalign.sta`` with its options),
    continued if the run folder holds one."""
    from cryoalign.cli.refine import config_from_args
    from cryoalign.runs.refine_run import refine, sta
    args = _parse(workflow.refine_command, _refine_argv(workflow, case, start, sim, run), workflow, case)
    budget = None if args.memory_budget is None else args.memory_budget * 2 ** 30
    options = dict(config=config_from_args(args), resume=(run / "run.json").exists(),
                   memory_budget_bytes=budget, solvent_mask=args.solvent_mask)
    if workflow.refine_command == "refine":
        return refine(args.particles, args.reference, args.out, **options)
    from cryoalign.cli.sta import tilts_from_args
    return sta(args.particles, args.reference, args.out, wedge_aware=not args.plain_cc,
               tilts=tilts_from_args(args), tilts_source=str(args.tomograms or "--tilt-range"),
               reference_weight=args.reference_weight, **options)


def run_case(workflow: Workflow, case: Case, out: Path, truth: Path, start: Path) -> dict:
    """Run one case to its ``case.json`` (or read it if the case already finished)."""
    from cryoalign.cli.simulate import dataset_from_args
    from cryoalign.runs.datasets import TRUTH_MAP
    from cryoalign.runs.evaluation import evaluate_run, write_evaluation
    folder = out / "cases" / case.case_id
    done = folder / "case.json"
    if done.exists():
        return json.loads(done.read_text())
    t0 = time.perf_counter()
    sim, run = folder / "sim", folder / "run"
    if not (sim / "simulation.json").exists():            # written last by the simulator
        shutil.rmtree(sim, ignore_errors=True)
        dataset_from_args(_parse("simulate", _simulate_argv(workflow, case, truth, sim), workflow, case))
    result = _refine(workflow, case, start, sim, run)
    # the map the particles were projected from (the truth, or its --sym / --assemble form)
    evaluation = evaluate_run(result, sim / "particles.star", sim / TRUTH_MAP)
    write_evaluation(run, evaluation)
    record = {"case": case.case_id, **case.values, **evaluation.summary,
              "iterations": result.iterations,
              "refine_seconds": sum(h.seconds for h in result.history),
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

"""Run a declared sweep: every case simulate -> refine (or sta) -> evaluate, then a summary.

Example usage:
  cryoalign workflow cases workflows/smoke.toml          # list the cases, run nothing
  cryoalign workflow run workflows/spa_snr_count.toml --out sweeps/snr --workers 2

A workflow file (TOML) names the fixed options of `simulate` and `refine`/`sta` and the
values to sweep (see docs/workflows.md). Each case runs in OUT/cases/<case id>/; a case
that finished (case.json) is not run again, and an interrupted one continues, so running
the same command again resumes the sweep. Writes OUT/summary.csv and
OUT/summary_<option>.png (median error, FSC-vs-truth resolution and refinement time
against each numeric swept option). --workers N runs N cases at a time on a dask
LocalCluster of single-threaded worker processes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cryoalign.errors import InputError


def add_args(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    run = sub.add_parser("run", help="run (or resume) every case, then write the summary")
    run.add_argument("file", type=Path, help="workflow TOML file")
    run.add_argument("--out", type=Path, default=None,
                     help="output folder (default: ./<workflow name>)")
    run.add_argument("--workers", type=int, default=None,
                     help="cases at a time on a dask LocalCluster (default: one at a time, in process)")
    cases = sub.add_parser("cases", help="list the cases of a workflow and run nothing")
    cases.add_argument("file", type=Path, help="workflow TOML file")


def main(args: argparse.Namespace) -> int:
    from cryoalign.workflow.spec import read_workflow
    workflow = read_workflow(args.file)
    cases = workflow.cases()
    if args.action == "cases":
        for case in cases:
            print(case.case_id, " ".join(workflow.arguments(case, "simulate")), "|",
                  " ".join(workflow.arguments(case, "refine")))
        return 0
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers {args.workers}: expected at least 1")
    from cryoalign.cli.common import ProgressBars
    from cryoalign.workflow.runner import run_workflow
    out = args.out or Path(workflow.name)
    bars = ProgressBars()
    records = run_workflow(workflow, out, args.workers, bars(f"workflow {workflow.name}", len(cases)))
    bars.close()
    print(f"{out}: {len(records)} cases; summary in {out / 'summary.csv'}")
    return 0

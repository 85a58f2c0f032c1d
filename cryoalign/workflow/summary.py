"""A workflow's summary: ``summary.csv`` (one row per case) and plots against each swept value."""

from __future__ import annotations

import csv
from pathlib import Path

from cryoalign.io.mrc import atomic_target
from cryoalign.plotting.sweep import sweep_figure
from cryoalign.workflow.spec import Workflow


def write_summary(records: list[dict], workflow: Workflow, out: Path) -> None:
    """``summary.csv`` with every key of every record, and ``summary_<option>.png``
    (:func:`cryoalign.plotting.sweep.sweep_figure`) for each swept option whose values are
    numbers."""
    columns = list(dict.fromkeys(k for r in records for k in r))
    with atomic_target(out / "summary.csv") as tmp:
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, columns)
            writer.writeheader()
            writer.writerows(records)
    for key, values in workflow.sweep.items():
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            figure = sweep_figure(records, key, [k for k in workflow.sweep if k != key])
            with atomic_target(out / f"summary_{key.split('.', 1)[1]}.png") as tmp:
                figure.savefig(tmp, dpi=120, format="png")

"""A workflow's summary: ``summary.csv`` (one row per case) and plots against each swept value."""

from __future__ import annotations

import csv
from pathlib import Path

from cryoalign.io.mrc import atomic_target
from cryoalign.workflow.spec import Workflow

#: (record key, axis label) of the quantities plotted against each numeric swept value.
PLOTTED = (("median_angular_error_deg", "median angular error (°)"),
           ("fsc_truth_0.5_angstrom", "FSC vs truth at 0.5 (Å)"),
           ("refine_seconds", "refinement time (s)"))


def write_summary(records: list[dict], workflow: Workflow, out: Path) -> None:
    """``summary.csv`` with every key of every record, and ``summary_<option>.png`` for
    each swept option whose values are numbers."""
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


def sweep_figure(records: list[dict], key: str, others: list[str]):
    """Median error, FSC-vs-truth resolution and refinement time against the swept
    ``key``, one line per combination of the ``others``."""
    from matplotlib.figure import Figure
    fig = Figure(figsize=(4 * len(PLOTTED), 3.4))
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        groups.setdefault(tuple(str(r[o]) for o in others), []).append(r)
    for i, (metric, label) in enumerate(PLOTTED):
        ax = fig.add_subplot(1, len(PLOTTED), i + 1)
        for group, rows in groups.items():
            rows = sorted(rows, key=lambda r: r[key])
            name = ", ".join(f"{o.split('.', 1)[1]} {v}" for o, v in zip(others, group)) or None
            ax.plot([r[key] for r in rows], [r.get(metric, float("nan")) for r in rows], "o-", label=name)
        ax.set_xlabel(key.split(".", 1)[1])
        ax.set_ylabel(label)
        if key.endswith("snr"):
            ax.set_xscale("log")
        if i == 0 and others:
            ax.legend(fontsize=7)
    fig.tight_layout()
    return fig

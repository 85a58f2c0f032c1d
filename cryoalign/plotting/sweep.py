"""Figures of a parameter sweep: per-case metrics against one swept option."""

from __future__ import annotations

from matplotlib.figure import Figure

#: (record key, axis label) of the quantities plotted against each numeric swept value.
PLOTTED = (("median_angular_error_deg", "median angular error (°)"),
           ("fsc_truth_0.5_angstrom", "FSC vs truth at 0.5 (Å)"),
           ("refine_seconds", "refinement time (s)"))


def sweep_figure(records: list[dict], key: str, others: list[str]) -> Figure:
    """Median error, FSC-vs-truth resolution and refinement time (:data:`PLOTTED`) of the
    case ``records`` against the swept option ``key`` (``"section.option"``), one line per
    combination of the ``others``; a log x axis for an ``snr``."""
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

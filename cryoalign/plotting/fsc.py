"""FSC curves against spatial frequency, with the 0.5 and 0.143 thresholds."""

from __future__ import annotations

from matplotlib.figure import Figure

from cryoalign.types import FSCCurve


def fsc_figure(curves: dict[str, FSCCurve], title: str = "") -> Figure:
    """One axes with each labelled curve, the 0.5 / 0.143 lines, and a top axis in Å."""
    fig = Figure(figsize=(6.0, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    for label, c in curves.items():
        r5, r143 = c.resolution_angstrom(0.5), c.resolution_angstrom(0.143)
        ax.plot(c.frequency_per_angstrom, c.values, lw=1.5,
                label=f"{label} (0.5: {r5:.1f} Å, 0.143: {r143:.1f} Å)")
    for level, style in ((0.5, "--"), (0.143, ":")):
        ax.axhline(level, color="0.4", ls=style, lw=1)
        ax.text(0.0, level + 0.015, f" {level}", color="0.3", fontsize=8)
    ax.axhline(0.0, color="0.8", lw=0.8)
    ax.set_xlabel("spatial frequency (1/Å)")
    ax.set_ylabel("FSC")
    ax.set_ylim(-0.1, 1.05)
    first = next(iter(curves.values()))
    ax.set_xlim(0, first.frequency_per_angstrom[-1])
    top = ax.secondary_xaxis("top")            # same frequency axis, labelled in Å
    ticks = [t for t in ax.get_xticks() if 0 < t <= first.frequency_per_angstrom[-1]]
    top.set_xticks(ticks)
    top.set_xticklabels([f"{1 / t:.1f}" for t in ticks])
    top.set_xlabel("resolution (Å)")
    ax.legend(fontsize=8, loc="best")
    if title:
        ax.set_title(title, fontsize=9, pad=28)
    fig.tight_layout()
    return fig

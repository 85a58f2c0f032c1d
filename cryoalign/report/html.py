"""The one-page HTML report of a run folder (``report.html``): refinement, ab initio or
post-processing.

:func:`render_report` reads what the run has written (``run.json``, ``metrics.json``,
``run.log`` and the PNG plots) and returns the page; :func:`write_report` writes it
beside them, atomically. The page references the plots by relative path, so the folder
can be moved or copied as a whole. ``cryoalign refine`` and ``cryoalign sta`` rewrite it
after every iteration.
"""

from __future__ import annotations

import html
import json
import os
from pathlib import Path
from typing import Sequence

from cryoalign.io.rundir import read_metrics
from cryoalign.refinement.schedule import INSERTION_BOUND_NOTE, gold_standard_resolution
from cryoalign.refinement.state import IterationRecord

#: The figures of a run folder, in page order: ``(file, heading, caption)``.
FIGURES = (
    ("central_slices.png", "Final map: central slices",
     "Central xy, xz and yz slices of map.mrc (one grey scale)."),
    ("fsc.png", "Half-map FSC", "FSC of the two half maps with the 0.5 and 0.143 thresholds."),
    ("pose_change.png", "Resolution and pose change",
     "Half-map resolution (FSC 0.143) and the pose change from the previous iteration."),
    ("angular_distribution.png", "Angular distribution",
     "Viewing directions of the particles (Mollweide projection)."),
    ("coverage.png", "Fourier coverage",
     "Central sections of the summed Fourier weights of the last iteration."),
    ("pose_sigmas.png", "Pose uncertainty",
     "Each particle's angular sigma per axis (rlnCryoalignAngularSigmaDeg), from its whole "
     "posterior (its mode and the other modes' mass) against the other half's reference in the "
     "final iteration. For calibrated sigmas the "
     "median error angle is 1.538 times the median sigma (docs/uncertainty.md)."),
)

#: Figures a run has only once its final iteration measured them: left out while absent.
OPTIONAL_FIGURES = ("pose_sigmas.png",)

REPORT_FILE = "report.html"

_STYLE = """
body { font-family: sans-serif; margin: 1.5em auto; max-width: 1100px; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.15em; margin-top: 1.5em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; font-size: 0.85em; }
td, th { border: 1px solid #ccc; padding: 0.2em 0.6em; text-align: right; }
th { background: #eee; } td.k { text-align: left; font-family: monospace; }
.figures { display: grid; grid-template-columns: 1fr 1fr; gap: 0.8em 1.2em; }
.figures .wide { grid-column: 1 / 3; } .figures h3 { font-size: 1em; margin: 0.3em 0; }
figure { margin: 0; } img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.85em; color: #555; } .missing { color: #a00; }
pre { font-size: 0.8em; background: #f6f6f6; padding: 0.5em; overflow-x: auto; }
"""


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def _fmt(value, digits: int = 3) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        if value != value:
            return "–"
        if value == float("inf"):
            return "∞"
        return f"{value:.{digits}g}" if abs(value) < 1e4 else f"{value:.4g}"
    return str(value)


def _e(value) -> str:
    return html.escape(str(value), quote=True)


def _settings_table(run: dict, metrics: dict) -> list[str]:
    config = dict(run.get("config") or metrics.get("config") or {})
    rows = [("seed", run.get("seed", metrics.get("seed"))),
            ("cryoalign version", run.get("cryoalign_version")),
            ("command", " ".join(run["command"]) if isinstance(run.get("command"), list)
             else run.get("command"))]
    for key, ident in (run.get("inputs") or {}).items():
        if isinstance(ident, dict) and "path" in ident:
            rows.append((f"input: {key}", ident["path"]))
        elif ident is not None:
            rows.append((f"input: {key}", json.dumps(ident) if not isinstance(ident, str) else ident))
    rows += sorted(config.items())
    out = ["<table>"]
    out += [f'<tr><td class="k">{_e(k)}</td><td class="k">{_e(_fmt(v))}</td></tr>'
            for k, v in rows if v is not None]
    return out + ["</table>"]


_COLUMNS = (("iteration", "iteration", 0), ("search", "search", None),
            ("resolution_angstrom", "resolution (Å)", 3),
            ("median_angular_change_deg", "median pose change (°)", 3),
            ("p90_angular_change_deg", "90th pct pose change (°)", 3),
            ("median_shift_change_px", "median shift change (px)", 3),
            ("mean_score", "mean score", 4),
            ("estep_seconds", "E-step (s)", 3), ("mstep_seconds", "M-step (s)", 3))


def _iteration_table(history: Sequence[IterationRecord]) -> list[str]:
    if not history:
        return ["<p>No iteration has finished yet.</p>"]
    out = ["<table>", "<tr>" + "".join(f"<th>{_e(title)}</th>" for _, title, _ in _COLUMNS)
           + "<th>total (s)</th></tr>"]
    for h in history:
        cells = []
        for key, _, digits in _COLUMNS:
            v = getattr(h, key)
            cells.append(_e(_fmt(v, digits) if digits else _fmt(v)))
        out.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + f"<td>{h.seconds:.3g}</td></tr>")
    return out + ["</table>"]


def _timings(history: Sequence[IterationRecord]) -> list[str]:
    e = sum(h.estep_seconds for h in history)
    m = sum(h.mstep_seconds for h in history)
    scores = sum(h.scores_evaluated for h in history)
    return [f"<p>E-step {e:.1f} s, M-step {m:.1f} s, together {e + m:.1f} s over "
            f"{len(history)} iteration(s); {scores:.3g} scores evaluated.</p>"]


def render_report(run_dir: str | os.PathLike) -> str:
    """The HTML text of the report of the run folder ``run_dir`` (pure: reads, never
    writes). Figures are ``<img>`` elements with paths relative to ``run_dir``; a figure
    the folder lacks is named as missing instead."""
    folder = Path(run_dir)
    run = _read_json(folder / "run.json")
    metrics, history = (read_metrics(folder / "metrics.json") if (folder / "metrics.json").exists()
                        else ({}, ()))
    summary = (f"{len(history)} iteration(s); gold-standard half-map FSC 0.143 at "
               f"{_fmt(gold_standard_resolution(history), 4)} Å" if history else "no iteration yet")
    resolution = metrics.get("resolution") or {}
    if history and resolution.get("insertion_limited"):
        summary += f" ({INSERTION_BOUND_NOTE})"
    body = (["<h2>Iterations</h2>"] + _iteration_table(history) + ["<h2>Timings</h2>"] + _timings(history)
            + _figures(folder, FIGURES) + ["<h2>Settings</h2>"] + _settings_table(run, metrics))
    return _page(folder, summary, body)


def _figures(folder: Path, figures: tuple[tuple[str, str, str], ...]) -> list[str]:
    """The figures section: each PNG the folder holds, or a note that it is missing (none for
    the :data:`OPTIONAL_FIGURES`)."""
    out = ["<h2>Figures</h2>", '<div class="figures">']
    for i, (name, heading, caption) in enumerate(figures):
        if name in OPTIONAL_FIGURES and not (folder / name).is_file():
            continue
        wide = ' class="wide"' if i == 0 else ""
        out.append(f"<div{wide}><h3>{_e(heading)}</h3>")
        if (folder / name).is_file():
            out.append(f'<figure><img src="{_e(name)}" alt="{_e(heading)}">'
                       f"<figcaption>{_e(caption)} ({_e(name)})</figcaption></figure>")
        else:
            out.append(f'<p class="missing">{_e(name)}: not written yet.</p>')
        out.append("</div>")
    return out + ["</div>"]


def _page(folder: Path, summary: str, body: list[str]) -> str:
    """A whole page: title, summary line, ``body``, the last lines of ``run.log``."""
    title = f"cryoalign run {folder.resolve().name}"
    out = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
           f"<title>{_e(title)}</title>", f"<style>{_STYLE}</style>", "</head>", "<body>",
           f"<h1>{_e(title)}</h1>", f"<p>{_e(summary)}.</p>"] + body
    log = folder / "run.log"
    if log.is_file():
        lines = log.read_text(encoding="utf-8", errors="replace").splitlines()[-30:]
        out += ["<h2>run.log (last lines)</h2>", "<pre>" + _e("\n".join(lines)) + "</pre>"]
    return "\n".join(out + ["</body>", "</html>", ""])


#: An ab initio run folder's figures, in page order.
ABINITIO_FIGURES = (
    ("central_slices.png", "Initial model: central slices",
     "Central xy, xz and yz slices of the latest map (its hand is arbitrary)."),
    ("abinitio_progress.png", "Progress",
     "The resolution in use and the minibatch's mean best score at each iteration."),
)

_ABINITIO_COLUMNS = (("iteration", "iteration", 0), ("start", "start (-1: chosen)", 0),
                     ("resolution_angstrom", "resolution (Å)", 3), ("healpix_order", "HEALPix order", 0),
                     ("batch", "particles", 0), ("mean_score", "mean score", 4),
                     ("held_out_score", "held-out score", 4), ("seconds", "time (s)", 3))


def render_abinitio_report(run_dir: str | os.PathLike) -> str:
    """The HTML text of an ab initio run folder's report (pure: reads, never writes): the
    signal test's verdict, one row per iteration, the figures and the log."""
    folder = Path(run_dir)
    metrics = _read_json(folder / "metrics.json")
    history = metrics.get("iterations") or []
    signal = metrics.get("signal")
    summary = f"{len(history)} iteration(s)"
    if signal:
        verdict = "structure found" if signal["structure_found"] else "NO STRUCTURE FOUND"
        summary += (f"; held-out particles score {signal['data_score']:.3f} against "
                    f"{signal['noise_score']:.3f} for noise (z = {signal['z']:.1f}): {verdict}")
    rows = ["<table>", "<tr>" + "".join(f"<th>{_e(t)}</th>" for _, t, _ in _ABINITIO_COLUMNS) + "</tr>"]
    for h in history:
        rows.append("<tr>" + "".join(f"<td>{_e(_fmt(h.get(k), d) if d else _fmt(h.get(k)))}</td>"
                                     for k, _, d in _ABINITIO_COLUMNS) + "</tr>")
    body = ["<h2>Iterations</h2>"] + (rows + ["</table>"] if history else ["<p>No iteration yet.</p>"])
    return _page(folder, summary, body + _figures(folder, ABINITIO_FIGURES))


#: A post-processing folder's figures, in page order.
POSTPROCESS_FIGURES = (
    ("fsc.png", "FSC",
     "Unmasked, masked, phase-randomised masked and corrected FSC of the half maps (Chen et al. 2013)."),
    ("guinier.png", "Guinier plot",
     "ln of the mean amplitude against 1/d², with the straight line the B-factor comes from."),
    ("central_slices.png", "Sharpened map: central slices",
     "Central xy, xz and yz slices of postprocess_masked.mrc."),
    ("local_resolution.png", "Local resolution",
     "Histogram inside the mask and central slices of local_resolution.mrc "
     "(written with --local-resolution)."),
)

_POSTPROCESS_ROWS = (("resolution_angstrom", "resolution, FSC 0.143 (Å)"), ("fsc_used", "FSC used"),
                     ("relion_final_resolution_angstrom", "RELION's rlnFinalResolution rule (Å)"),
                     ("bfactor", "B-factor (Å²)"), ("bfactor_fitted", "B-factor fitted"),
                     ("corrected_resolution_angstrom", "corrected masked FSC 0.143 (Å)"),
                     ("masked_resolution_angstrom", "masked FSC 0.143 (Å)"),
                     ("unmasked_resolution_angstrom", "unmasked FSC 0.143 (Å)"),
                     ("randomised_from_angstrom", "phases randomised from (Å)"),
                     ("mask_volume_fraction", "mask's fraction of the box"), ("mask_sha256", "mask SHA-256"),
                     ("seed", "seed"), ("cryoalign_version", "cryoalign version"))


def render_postprocess_report(run_dir: str | os.PathLike) -> str:
    """The HTML text of a post-processing folder's report (pure: reads, never writes):
    the figures of ``postprocess.json``, the Guinier fit, the local resolution and the plots."""
    folder = Path(run_dir)
    result = _read_json(folder / "postprocess.json")
    summary = (f"resolution {_fmt(result.get('resolution_angstrom'), 4)} Å (FSC 0.143, "
               f"{result.get('fsc_used', '?')}), B-factor {_fmt(result.get('bfactor'), 4)} Å²")
    rows = [(title, result.get(key)) for key, title in _POSTPROCESS_ROWS]
    fit = result.get("guinier_fit") or {}
    rows += [(f"Guinier fit: {k}", v) for k, v in fit.items()]
    local = result.get("local_resolution") or {}
    rows += [(f"local resolution: {k}", v) for k, v in local.items()]
    rows += [(f"input: {k}", v.get("path")) for k, v in (result.get("inputs") or {}).items()]
    table = ["<h2>Results</h2>", "<table>"] + [
        f'<tr><td class="k">{_e(k)}</td><td class="k">{_e(_fmt(v, 4))}</td></tr>' for k, v in rows
        if v is not None] + ["</table>"]
    return _page(folder, summary, table + _figures(folder, POSTPROCESS_FIGURES))


#: A 3D classification folder's figures, in page order.
CLASSIFY_FIGURES = (
    ("class_slices.png", "Class maps: central slices",
     "Central xy, xz and yz slices of each class_NNN.mrc, with its particle count (best class)."),
    ("class_sizes.png", "Class sizes",
     "Each class's summed posteriors per iteration."),
)


def render_classify_report(run_dir: str | os.PathLike) -> str:
    """The HTML text of a 3D classification folder's report (pure: reads, never writes): one
    row per iteration (class sizes, resolutions, the fraction that changed class), the
    figures and the log."""
    folder = Path(run_dir)
    history = _read_json(folder / "metrics.json").get("classes") or []
    summary = f"{len(history)} iteration(s)"
    if history:
        last = history[-1]
        summary += "; classes of " + ", ".join(str(c) for c in last["class_counts"]) + " particles"
    head = ("iteration", "class sizes", "resolutions (Å)", "changed class", "similarity", "s")
    rows = ["<table>", "<tr>" + "".join(f"<th>{_e(t)}</th>" for t in head) + "</tr>"]
    for h in history:
        cells = (h["iteration"], ", ".join(f"{s:.0f}" for s in h["class_sizes"]),
                 ", ".join(f"{r:.1f}" for r in h["resolutions_angstrom"]), _fmt(h["changed_fraction"]),
                 _fmt(h["similarity"]), _fmt(h["seconds"]))
        rows.append("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in cells) + "</tr>")
    body = ["<h2>Iterations</h2>"] + (rows + ["</table>"] if history else ["<p>No iteration yet.</p>"])
    return _page(folder, summary, body + _figures(folder, CLASSIFY_FIGURES))


#: A K-class ab initio folder's figures, in page order.
ABINITIO_CLASS_FIGURES = (
    ("class_slices.png", "Class maps: central slices",
     "Central xy, xz and yz slices of each class_NNN.mrc (each hand arbitrary), with its particle "
     "count (most probable class)."),
    ("class_sizes.png", "Class shares",
     "Each class's share of the minibatch (summed posteriors) per iteration."),
)


def render_abinitio_classes_report(run_dir: str | os.PathLike) -> str:
    """The HTML text of a K-class ab initio folder's report (pure: reads, never writes): the
    classes scored on the held-out particles (share, signal test, junk label), one row per
    iteration, the figures and the log."""
    folder = Path(run_dir)
    metrics = _read_json(folder / "metrics.json")
    history = metrics.get("iterations") or []
    classes = metrics.get("classes") or []
    summary = f"{len(history)} iteration(s)"
    body = []
    if classes:
        summary += f"; {sum(not c['junk'] for c in classes)} of {len(classes)} classes hold structure"
        head = ("class", "held-out share", "members", "score", "noise score", "z", "label")
        body += ["<h2>Classes (held-out particles)</h2>", "<table>",
                 "<tr>" + "".join(f"<th>{_e(t)}</th>" for t in head) + "</tr>"]
        for c in classes:
            cells = (c["class"], _fmt(c["held_out_share"], 3), c["held_out_members"],
                     _fmt(c["data_score"], 4), _fmt(c["noise_score"], 4), _fmt(c["z"], 3),
                     "JUNK" if c["junk"] else "structure")
            body.append("<tr>" + "".join(f"<td>{_e(x)}</td>" for x in cells) + "</tr>")
        body.append("</table>")
    head = ("iteration", "resolution (Å)", "particles", "similarity", "class shares", "mean score", "s")
    rows = ["<table>", "<tr>" + "".join(f"<th>{_e(t)}</th>" for t in head) + "</tr>"]
    for h in history:
        cells = (h["iteration"], _fmt(h["resolution_angstrom"], 3), h["batch"], _fmt(h["similarity"]),
                 ", ".join(f"{x:.2f}" for x in h["class_shares"]), _fmt(h["mean_score"], 4),
                 _fmt(h["seconds"], 3))
        rows.append("<tr>" + "".join(f"<td>{_e(x)}</td>" for x in cells) + "</tr>")
    body += ["<h2>Iterations</h2>"] + (rows + ["</table>"] if history else ["<p>No iteration yet.</p>"])
    return _page(folder, summary, body + _figures(folder, ABINITIO_CLASS_FIGURES))


_RENDERERS = {"refine": render_report, "abinitio": render_abinitio_report,
              "abinitio_classes": render_abinitio_classes_report,
              "postprocess": render_postprocess_report, "classify3d": render_classify_report}


def write_report(run_dir: str | os.PathLike, kind: str = "refine") -> Path:
    """Write the report of the folder ``run_dir`` (``kind``: ``"refine"``, :func:`render_report`;
    ``"abinitio"``, :func:`render_abinitio_report`; ``"postprocess"``,
    :func:`render_postprocess_report`; ``"classify3d"``, :func:`render_classify_report`;
    ``"abinitio_classes"``, :func:`render_abinitio_classes_report`) to
    ``run_dir/report.html`` (a temporary file renamed into place, so a reader never sees half
    a page); return its path."""
    from cryoalign.io.mrc import atomic_target
    path = Path(run_dir) / REPORT_FILE
    text = _RENDERERS[kind](run_dir)
    with atomic_target(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")
    return path

"""Write docs/api.md: signatures and docstrings of the public API, read from the code.

    PYTHONPATH=. .venv/bin/python docs/generate_api_reference.py [OUTPUT]   # default docs/api.md

For each module in ``MODULES`` every public name *defined in that module* (not imported
into it, not starting with ``_``) that is a function or a class is listed, in source
order, with ``inspect.signature`` and ``inspect.getdoc``; for classes also the public
methods and properties defined in the class body. New functions appear when this is
rerun. ``tests/test_docs.py`` checks that docs/api.md equals this script's output.
"""

from __future__ import annotations

import importlib
import inspect
import sys
from pathlib import Path

DEFAULT_OUTPUT = Path(__file__).resolve().parent / "api.md"

MODULES = (
    "cryoalign.geometry.rotations",
    "cryoalign.geometry.so3_grids",
    "cryoalign.geometry.directions",
    "cryoalign.geometry.symmetry",
    "cryoalign.fourier.slicing",
    "cryoalign.fourier.compact_slicing",
    "cryoalign.fourier.trilinear",
    "cryoalign.fourier.phasors",
    "cryoalign.fourier.jax_slicing",
    "cryoalign.fourier.cropped",
    "cryoalign.fourier.transforms",
    "cryoalign.fourier.frequencies",
    "cryoalign.optics.ctf",
    "cryoalign.optics.wedge",
    "cryoalign.optics.noise",
    "cryoalign.simulate.particles2d",
    "cryoalign.simulate.subtomograms",
    "cryoalign.simulate.mixture",
    "cryoalign.runs.datasets",
    "cryoalign.runs.mixture_dataset",
    "cryoalign.runs.class_truth",
    "cryoalign.runs.select_run",
    "cryoalign.align.inplane",
    "cryoalign.align.class_search",
    "cryoalign.refinement.classify2d",
    "cryoalign.runs.classify2d_run",
    "cryoalign.io.mrc",
    "cryoalign.io.star",
    "cryoalign.io.relion",
    "cryoalign.io.relion_read",
    "cryoalign.io.relion_write",
    "cryoalign.io.relion_paths",
    "cryoalign.io.particle_images",
    "cryoalign.io.relion_table",
    "cryoalign.errors",
    "cryoalign.io.errors",
    "cryoalign.io.fsc_table",
    "cryoalign.io.tomograms",
    "cryoalign.io.mtf",
    "cryoalign.io.postprocess_star",
    "cryoalign.density.atomic",
    "cryoalign.density.conformations",
    "cryoalign.density.blobs",
    "cryoalign.density.symmetrise",
    "cryoalign.reconstruct.backproject",
    "cryoalign.reconstruct.jax_insertion",
    "cryoalign.reconstruct.pipeline",
    "cryoalign.reconstruct.masks",
    "cryoalign.reconstruct.halves",
    "cryoalign.reconstruct.pose_coverage",
    "cryoalign.fourier.filters",
    "cryoalign.fourier.spectra",
    "cryoalign.validate.fsc",
    "cryoalign.validate.calibration",
    "cryoalign.validate.agreement",
    "cryoalign.validate.classes",
    "cryoalign.validate.mask_correction",
    "cryoalign.validate.sharpening",
    "cryoalign.validate.local_resolution",
    "cryoalign.validate.band_local_resolution",
    "cryoalign.align.scoring",
    "cryoalign.align.batched_gemm",
    "cryoalign.align.search",
    "cryoalign.align.oversampling",
    "cryoalign.align.pose_uncertainty",
    "cryoalign.align.modes",
    "cryoalign.align.coverage",
    "cryoalign.align.map_alignment",
    "cryoalign.align.jax_scoring",
    "cryoalign.refinement.config",
    "cryoalign.refinement.state",
    "cryoalign.refinement.plan",
    "cryoalign.refinement.estep",
    "cryoalign.refinement.iteration",
    "cryoalign.refinement.frames",
    "cryoalign.refinement.origins",
    "cryoalign.refinement.schedule",
    "cryoalign.refinement.backend",
    "cryoalign.runs.refine_run",
    "cryoalign.runs.classify3d_run",
    "cryoalign.runs.evaluation",
    "cryoalign.refinement.particle_data",
    "cryoalign.refinement.noise_model",
    "cryoalign.refinement.abinitio",
    "cryoalign.runs.abinitio_run",
    "cryoalign.refinement.abinitio_classes",
    "cryoalign.runs.class_abinitio_run",
    "cryoalign.runs.postprocess_run",
    "cryoalign.runs.inputs",
    "cryoalign.refinement.calibration",
    "cryoalign.refinement.classes",
    "cryoalign.refinement.class_iteration",
    "cryoalign.refinement.junk",
    "cryoalign.refinement.memory",
    "cryoalign.validate.poses",
    "cryoalign.io.rundir",
    "cryoalign.types",
    "cryoalign.plotting.maps",
    "cryoalign.plotting.refine",
    "cryoalign.plotting.calibration",
    "cryoalign.plotting.classes",
    "cryoalign.plotting.fsc",
    "cryoalign.plotting.gallery",
    "cryoalign.plotting.evaluation",
    "cryoalign.plotting.postprocess",
    "cryoalign.plotting.sweep",
    "cryoalign.report.html",
    "cryoalign.workflow.spec",
    "cryoalign.workflow.runner",
    "cryoalign.workflow.summary",
)

#: Modules deliberately left out of the API reference (internal, or reached through the CLI).
#: ``tests/test_docs.py`` fails when a module of the package is in neither tuple.
EXCLUDED = (
    "cryoalign.__main__",
    "cryoalign.cli",
    "cryoalign.data",
    "cryoalign.density.phantom",
    "cryoalign.simulate.poses",
)


class _Text(str):
    """An annotation kept as source text (``from __future__ import annotations``), shown unquoted."""

    def __repr__(self) -> str:
        return str(self)


def _unquoted(annotation):
    return _Text(annotation) if isinstance(annotation, str) else annotation


def _signature(obj, name: str, width: int = 92) -> str:
    """``name(params) -> ret``, one parameter per line when longer than ``width``."""
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        return f"{name}(...)"
    params = [p.replace(annotation=_unquoted(p.annotation)) for p in sig.parameters.values()]
    sig = sig.replace(parameters=params, return_annotation=_unquoted(sig.return_annotation))
    text = f"{name}{sig}"
    if len(text) <= width or not params:
        return text
    ret = "" if sig.return_annotation is inspect.Signature.empty else \
        f" -> {inspect.formatannotation(sig.return_annotation)}"
    parts = [str(p) for p in params]
    # keep the bare "*" / "/" markers that str(sig) inserts
    shown = str(sig.replace(return_annotation=inspect.Signature.empty))[1:-1]
    if "*, " in shown and not any(p.startswith("*") for p in parts):
        first_kwonly = next(i for i, p in enumerate(params) if p.kind is p.KEYWORD_ONLY)
        parts.insert(first_kwonly, "*")
    if "/" in shown.split(", "):
        last_posonly = max(i for i, p in enumerate(params) if p.kind is p.POSITIONAL_ONLY)
        parts.insert(last_posonly + 1, "/")
    body = "".join(f"    {p},\n" for p in parts)
    return f"{name}(\n{body}){ret}"


def _defined_in(obj, module_name: str) -> bool:
    # numba dispatchers and functools wrappers keep __module__ of the wrapped function
    return getattr(obj, "__module__", None) == module_name


def public_members(module) -> list[tuple[str, object]]:
    """Public functions and classes defined in ``module``, in the order they are defined."""
    out = []
    for name, obj in vars(module).items():
        if name.startswith("_") or not _defined_in(obj, module.__name__):
            continue
        if inspect.isclass(obj) or callable(obj):
            out.append((name, obj))
    return out


def class_members(cls) -> list[tuple[str, str, object]]:
    """``(kind, name, object)`` of public methods/properties defined in the class body."""
    out = []
    for name, raw in vars(cls).items():
        if name.startswith("_"):
            continue
        if isinstance(raw, property):
            out.append(("property", name, raw.fget))
        elif isinstance(raw, (staticmethod, classmethod)):
            out.append((type(raw).__name__, name, raw.__func__))
        elif inspect.isfunction(raw):
            out.append(("method", name, raw))
        elif hasattr(raw, "func") and hasattr(raw, "attrname"):   # functools.cached_property
            out.append(("property", name, raw.func))
    return out


def _doc_block(obj) -> list[str]:
    doc = inspect.getdoc(obj)
    if not doc:
        return ["(no docstring)", ""]
    return ["```text", doc, "```", ""]


def render() -> str:
    """The Markdown text of the API reference."""
    lines = ["# API reference", "",
             "Generated by `docs/generate_api_reference.py` from the docstrings "
             "(`inspect.signature` and `inspect.getdoc`); do not edit by hand. Conventions "
             "are collected in [conventions.md](conventions.md).", "", "Modules:", ""]
    lines += [f"- [`{m}`](#{m.replace('.', '')})" for m in MODULES]
    lines.append("")
    for module_name in MODULES:
        module = importlib.import_module(module_name)
        lines += [f"## {module_name}", ""]
        lines += _doc_block(module)
        for name, obj in public_members(module):
            kind = "class" if inspect.isclass(obj) else "def"
            lines += [f"### `{name}`", "", "```python",
                      f"{kind} {_signature(obj, name)}", "```", ""]
            lines += _doc_block(obj)
            if inspect.isclass(obj):
                for member_kind, member, fn in class_members(obj):
                    prefix = {"property": "@property\ndef ", "staticmethod": "@staticmethod\ndef ",
                              "classmethod": "@classmethod\ndef "}.get(member_kind, "def ")
                    lines += [f"#### `{name}.{member}`", "", "```python",
                              f"{prefix}{_signature(fn, member)}", "```", ""]
                    lines += _doc_block(fn)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Write the page (to ``argv[0]`` if given)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from generated import write_generated
    return write_generated(render, DEFAULT_OUTPUT, argv)


if __name__ == "__main__":
    sys.exit(main())

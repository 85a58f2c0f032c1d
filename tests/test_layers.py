"""The package's layers hold: a module imports only from its own layer or the ones below
(docs/architecture.md). Every import counts, including those inside functions."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "cryoalign"

#: Bottom to top. A new top-level module or package must be given a layer here.
LAYERS = (
    ("errors", "types", "geometry", "fourier", "optics", "density", "data"),
    ("align", "reconstruct", "validate"),
    ("refinement", "simulate"),
    ("io", "report", "plotting"),
    ("runs",),
    ("cli", "workflow", "__main__"),
)
LAYER = {name: i for i, names in enumerate(LAYERS) for name in names}


def imported_packages(source: str) -> list[tuple[int, str]]:
    """(line, top-level cryoalign package) of every ``cryoalign.X`` import in ``source``."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
            if node.module == "cryoalign":
                names = [f"cryoalign.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        found += [(node.lineno, n.split(".")[1]) for n in names
                  if n.startswith("cryoalign.") and len(n.split(".")) > 1]
    return found


def violations(package: str, source: str) -> list[str]:
    """The imports of ``source`` (a module of ``package``) that point to a higher layer."""
    return [f"line {line}: {package} (layer {LAYER[package]}) imports cryoalign.{target} "
            f"(layer {LAYER[target]})"
            for line, target in imported_packages(source)
            if target in LAYER and LAYER[target] > LAYER[package]]


def modules():
    """(top-level package or module name, path) of every module but the package's own
    ``__init__`` (the facade, which imports its entry points by name on first use)."""
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE).parts
        if parts == ("__init__.py",):
            continue
        yield (parts[0] if len(parts) > 1 else path.stem), path


def test_every_module_belongs_to_a_layer():
    unknown = sorted({name for name, _ in modules()} - set(LAYER))
    assert not unknown, f"give these a layer in tests/test_layers.py and docs/architecture.md: {unknown}"


def test_no_module_imports_a_higher_layer():
    found = [f"{path.relative_to(PACKAGE.parent)}: {v}" for name, path in modules()
             for v in violations(name, path.read_text(encoding="utf-8"))]
    assert not found, "\n".join(found)


def test_the_check_sees_upward_imports_at_module_level_and_in_functions():
    source = ("import numpy\nfrom cryoalign.types import ParticleSet\n"
              "def f():\n    from cryoalign.io.mrc import read_map\n    import cryoalign.cli.main\n")
    assert violations("refinement", source) == [
        "line 4: refinement (layer 2) imports cryoalign.io (layer 3)",
        "line 5: refinement (layer 2) imports cryoalign.cli (layer 5)"]
    assert violations("cli", source) == []
    assert imported_packages("from cryoalign import refinement, io\n") == [(1, "refinement"), (1, "io")]

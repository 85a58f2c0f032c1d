"""The package's layers hold: a module imports only from its own layer or the ones below
(docs/architecture.md). Every import counts, including those inside functions and
relative ones (``from ..io import mrc``), resolved against the importing module's package."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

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


def absolute_module(node: ast.ImportFrom, package: str) -> str:
    """The absolute module a ``from`` import names: a relative one (``level`` dots) resolved
    against ``package``, the dotted package of the importing module (for ``__init__.py``,
    the package itself), as Python's import system does."""
    if node.level == 0:
        return node.module or ""
    parts = package.split(".")
    if node.level > len(parts):
        raise ValueError(f"line {node.lineno}: relative import beyond the top of {package}")
    base = parts[:len(parts) - node.level + 1]
    return ".".join(base + ([node.module] if node.module else []))


def imported_packages(source: str, package: str = "cryoalign") -> list[tuple[int, str]]:
    """(line, top-level cryoalign package) of every ``cryoalign.X`` import in ``source``, a
    module of the dotted ``package`` (relative imports are resolved against it)."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            module = absolute_module(node, package)
            names = [module]
            if module == "cryoalign":
                names = [f"cryoalign.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        found += [(node.lineno, n.split(".")[1]) for n in names
                  if n.startswith("cryoalign.") and len(n.split(".")) > 1]
    return found


def violations(package: str, source: str, dotted_package: str | None = None) -> list[str]:
    """The imports of ``source`` (a module of the top-level ``package``, inside the dotted
    ``dotted_package``, default ``cryoalign.<package>``) that point to a higher layer."""
    where = dotted_package or f"cryoalign.{package}"
    return [f"line {line}: {package} (layer {LAYER[package]}) imports cryoalign.{target} "
            f"(layer {LAYER[target]})"
            for line, target in imported_packages(source, where)
            if target in LAYER and LAYER[target] > LAYER[package]]


def dotted_package(path: Path) -> str:
    """The package a module file's relative imports start from: ``cryoalign.io`` for
    ``cryoalign/io/mtf.py`` and for ``cryoalign/io/__init__.py``."""
    return ".".join(("cryoalign",) + path.relative_to(PACKAGE).parts[:-1])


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
             for v in violations(name, path.read_text(encoding="utf-8"), dotted_package(path))]
    assert not found, "\n".join(found)


def test_the_check_sees_upward_imports_at_module_level_and_in_functions():
    source = ("import numpy\nfrom cryoalign.types import ParticleSet\n"
              "def f():\n    from cryoalign.io.mrc import read_map\n    import cryoalign.cli.main\n")
    assert violations("refinement", source) == [
        "line 4: refinement (layer 2) imports cryoalign.io (layer 3)",
        "line 5: refinement (layer 2) imports cryoalign.cli (layer 5)"]
    assert violations("cli", source) == []
    assert imported_packages("from cryoalign import refinement, io\n") == [(1, "refinement"), (1, "io")]


def test_the_check_resolves_relative_imports():
    source = ("from .mrc import read_map\nfrom ..io import mrc\nfrom .. import cli, types\n"
              "def f():\n    from ...cryoalign import x\n")
    assert imported_packages(source.split("def")[0], "cryoalign.refinement") == [
        (1, "refinement"), (2, "io"), (3, "cli"), (3, "types")]
    assert violations("refinement", source.split("def")[0], "cryoalign.refinement") == [
        "line 2: refinement (layer 2) imports cryoalign.io (layer 3)",
        "line 3: refinement (layer 2) imports cryoalign.cli (layer 5)"]
    # cryoalign/io/star.py's "from .errors import" is cryoalign.io.errors, not cryoalign.errors
    assert imported_packages("from .errors import InputError\n", "cryoalign.io") == [(1, "io")]
    assert imported_packages("from .cli.main import main\n", "cryoalign") == [(1, "cli")]
    assert dotted_package(PACKAGE / "io" / "mtf.py") == "cryoalign.io"
    assert dotted_package(PACKAGE / "io" / "__init__.py") == "cryoalign.io"
    assert dotted_package(PACKAGE / "__main__.py") == "cryoalign"
    relative = [path for _, path in modules()
                if any(isinstance(n, ast.ImportFrom) and n.level > 0
                       for n in ast.walk(ast.parse(path.read_text(encoding="utf-8"))))]
    assert relative, "no module uses a relative import: this test has nothing to check"
    with pytest.raises(ValueError, match="beyond the top"):
        imported_packages(source, "cryoalign.refinement")

"""The notebooks in docs/ run from top to bottom (nbclient, a fresh python3 kernel) within
their time limit, and every figure they draw is a decodable PNG, written to files."""

from __future__ import annotations

import base64
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

DOCS = Path(__file__).resolve().parents[1] / "docs"
#: notebook -> (a cell's time limit in seconds, the fewest figures it must draw). The limits
#: catch hangs, not slowness: idle, the notebooks take about 20 s and 45 s on 2 cores.
NOTEBOOKS = {"explore_maps.ipynb": (300, 8), "small_refinement.ipynb": (300, 5)}


def run_notebook(path: Path, workdir: Path, timeout: int):
    notebook = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(notebook, timeout=timeout, kernel_name="python3",
                                     resources={"metadata": {"path": str(workdir)}})
    client.execute()
    return notebook


def save_figures(notebook, out: Path) -> list[Path]:
    """Write every ``image/png`` output as ``cell<N>_<K>.png`` under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for n, cell in enumerate(notebook.cells):
        for k, output in enumerate(cell.get("outputs", [])):
            data = output.get("data", {})
            if "image/png" in data:
                path = out / f"cell{n:02d}_{k}.png"
                path.write_bytes(base64.b64decode(data["image/png"]))
                written.append(path)
    return written


@pytest.mark.parametrize("name", sorted(NOTEBOOKS))
def test_notebook_executes_and_draws_figures(name, tmp_path):
    from matplotlib.image import imread
    limit, min_figures = NOTEBOOKS[name]
    start = time.perf_counter()
    notebook = run_notebook(DOCS / name, tmp_path, timeout=limit)
    elapsed = time.perf_counter() - start
    errors = [o for c in notebook.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors, errors
    assert elapsed < limit, f"{name} took {elapsed:.0f} s (limit {limit} s)"
    figures = save_figures(notebook, tmp_path / "figures")
    assert len(figures) >= min_figures, [f.name for f in figures]
    for f in figures:
        img = imread(f)
        assert img.ndim == 3 and min(img.shape[:2]) > 100 and img[..., :3].std() > 0.01, f.name


def test_notebooks_are_saved_without_outputs():
    """Outputs are produced by running; the files in docs/ stay small and diff cleanly."""
    for name in NOTEBOOKS:
        notebook = nbformat.read(DOCS / name, as_version=4)
        nbformat.validate(notebook)
        assert all(not c.get("outputs") for c in notebook.cells if c.cell_type == "code"), name

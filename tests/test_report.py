"""The run report: written after every iteration, settings and per-iteration table right,
and rendered by a real browser (headless chromium) with every figure decoded."""

from __future__ import annotations

import html.parser
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from cryoalign.refinement.config import RefineConfig
from cryoalign.report.html import FIGURES, OPTIONAL_FIGURES, render_report
from cryoalign.runs.refine_run import refine


class _Images(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.sources: list[str] = []

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.sources.append(dict(attrs)["src"])


def image_sources(text: str) -> list[str]:
    parser = _Images()
    parser.feed(text)
    return parser.sources


def shown_figures(folder: Path) -> list[str]:
    """The report's figures for a run folder: the optional ones (the pose sigmas of a final
    iteration, which this 2-iteration run has not reached) only where written."""
    return [name for name, _, _ in FIGURES if name not in OPTIONAL_FIGURES or (folder / name).is_file()]


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory, small_spa_dataset):
    """A 2-iteration refinement of 150 particles at 32 px (coarse search: quick)."""
    work = small_spa_dataset(n=150, snr=0.5, seed=3, max_shift_px=1.0)
    run = tmp_path_factory.mktemp("report") / "run"
    refine(work / "sim" / "particles.star", work / "start.mrc", run,
           config=RefineConfig(diameter_angstrom=170, max_iter=2, max_shift_px=1.0, seed=11,
                               global_step_deg=30.0, finest_step_deg=3.75, threads=2, chunk_size=150))
    return run


def test_report_is_written_with_settings_table_and_figures(run_folder):
    text = (run_folder / "report.html").read_text(encoding="utf-8")
    # current after the last iteration (up to run.log's last lines, appended after it)
    assert text.split("<h2>run.log")[0] == render_report(run_folder).split("<h2>run.log")[0]
    assert not list(run_folder.glob(".report.html.*"))  # no temporary left behind
    metrics = json.loads((run_folder / "metrics.json").read_text())
    rows = re.findall(r"<tr><td>(\d+)</td>", text)
    assert rows == ["1", "2"]
    for h in metrics["iterations"]:
        assert f"<td>{h['resolution_angstrom']:.3g}</td>" in text
    assert f"<td>{metrics['iterations'][1]['median_angular_change_deg']:.3g}</td>" in text
    assert '<td class="k">seed</td><td class="k">11</td>' in text
    assert '<td class="k">diameter_angstrom</td><td class="k">170</td>' in text
    # every figure of the run, referenced relatively, exists and decodes as an image
    assert image_sources(text) == shown_figures(run_folder)
    for src in image_sources(text):
        assert not Path(src).is_absolute() and "/" not in src
        img = imread(run_folder / src)
        assert img.ndim == 3 and min(img.shape[:2]) > 100 and img.std() > 0.01, src


def test_central_slices_png_shows_the_final_map(run_folder):
    from cryoalign.io.mrc import read_map
    from cryoalign.plotting.gallery import central_slices
    volume, _ = read_map(run_folder / "map.mrc")
    d = volume.shape[0] // 2
    slices = central_slices(volume[None])[0]
    np.testing.assert_array_equal(slices[0], volume[d])
    np.testing.assert_array_equal(slices[1], volume[:, d])
    np.testing.assert_array_equal(slices[2], volume[:, :, d])
    assert imread(run_folder / "central_slices.png").shape[1] > 600


def test_a_missing_figure_is_named_not_linked(run_folder, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run_folder, copy)
    (copy / "coverage.png").unlink()
    text = render_report(copy)
    assert "coverage.png" not in image_sources(text)
    assert "coverage.png: not written yet" in text


# ------------------------------------------------------------------ in a real browser

_PROBE = """<script>
window.addEventListener("load", function () {
  for (const img of document.images) {
    img.setAttribute("data-natural", img.naturalWidth + "x" + img.naturalHeight);
  }
  document.body.setAttribute("data-loaded", "yes");
});
</script></body>"""


def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return shutil.which(name)
    pytest.skip("chromium not on PATH (apt-get install chromium)")


def _browser(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([_chromium(), "--headless", "--no-sandbox", "--disable-gpu",
                           "--hide-scrollbars", "--allow-file-access-from-files",
                           "--virtual-time-budget=5000", *args],
                          capture_output=True, text=True, timeout=120)


def rendered_image_sizes(folder: Path, page: str = "report.html") -> dict[str, tuple[int, int]]:
    """``{src: (natural width, height)}`` of every <img> as chromium decoded it (0x0: failed)."""
    probe = folder / "probe.html"
    probe.write_text((folder / page).read_text(encoding="utf-8").replace("</body>", _PROBE),
                     encoding="utf-8")
    dom = _browser("--dump-dom", probe.as_uri()).stdout
    probe.unlink()
    assert 'data-loaded="yes"' in dom, dom[-2000:]
    found = re.findall(r'<img src="([^"]+)"[^>]*data-natural="(\d+)x(\d+)"', dom)
    return {src: (int(w), int(h)) for src, w, h in found}


def test_chromium_decodes_every_image_of_the_report(run_folder, tmp_path):
    sizes = rendered_image_sizes(run_folder)
    assert sorted(sizes) == sorted(shown_figures(run_folder))
    for src, (w, h) in sizes.items():
        height, width = imread(run_folder / src).shape[:2]
        assert (w, h) == (width, height), src
    # the probe does fail when an image is broken: a page whose <img> names a missing file
    copy = tmp_path / "broken"
    shutil.copytree(run_folder, copy)
    (copy / "fsc.png").write_bytes(b"not a png")
    (copy / "coverage.png").unlink()
    broken = rendered_image_sizes(copy)
    assert broken["fsc.png"] == (0, 0) and broken["coverage.png"] == (0, 0)
    assert broken["pose_change.png"][0] > 0


def test_chromium_screenshot_is_not_blank(run_folder, tmp_path):
    shot = tmp_path / "shot.png"
    _browser(f"--screenshot={shot}", "--window-size=1200,2000", (run_folder / "report.html").as_uri())
    img = imread(shot)[..., :3]
    assert img.shape[:2] == (2000, 1200)
    grey = img.mean(axis=2)
    assert grey.std() > 0.05                        # not a blank page
    assert (grey < 0.2).mean() > 0.01               # dark pixels: the map slices, curves, text
    # the central-slices figure appears: a row band with many dark, non-white pixels
    rows_with_ink = (grey < 0.5).mean(axis=1)
    assert (rows_with_ink > 0.2).sum() > 50

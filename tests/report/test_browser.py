"""report.html opened in a real browser (headless Chromium): the figures render, the
console shows no JavaScript error, and a screenshot is saved.

Needs Debian's ``chromium`` (``apt-get install -y chromium``; .ci/run installs it);
skipped with the reason when no Chromium binary is on PATH.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import figures

from lionmpc.report import write_run_report, write_study_report

pytestmark = pytest.mark.slow

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
SHOT = Path("/tmp/report-screenshot.png")


def _browser() -> str:
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    pytest.skip("no Chromium binary on PATH (install Debian's chromium: "
                "apt-get install -y chromium)")


def _chromium(binary: str, *args: str) -> subprocess.CompletedProcess:
    # --virtual-time-budget: let the page's scripts (plotly drawing every figure) finish
    # before the DOM is dumped / the screenshot taken
    return subprocess.run([binary, "--headless", "--disable-gpu", "--no-sandbox",
                           "--hide-scrollbars", "--virtual-time-budget=10000", *args],
                          capture_output=True, text=True, timeout=180, check=False)


def _check_rendered(binary: str, html_path: Path) -> None:
    n = len(figures(html_path.read_text(encoding="utf-8")))
    assert n >= 3
    proc = _chromium(binary, "--enable-logging=stderr", "--v=0", "--dump-dom",
                     html_path.as_uri())
    assert proc.returncode == 0, proc.stderr[-2000:]
    dom = proc.stdout
    # plotly turned every figure div into a plot: class js-plotly-plot, its own
    # .plot-container and (at least) the two .main-svg layers
    drawn = re.findall(r'class="figure js-plotly-plot" id="(plotly-figure-\d+)"', dom)
    assert len(set(drawn)) == n, (n, drawn)
    assert dom.count('class="plot-container plotly"') >= n
    assert len(re.findall(r'class="main-svg"', dom)) >= 2 * n
    assert dom.count('class="scatterlayer') >= n  # the traces' layers were drawn
    console = [line for line in proc.stderr.splitlines() if ":CONSOLE" in line]
    errors = [line for line in console if re.search(r"Uncaught|Error|error", line)]
    assert not errors, "JavaScript errors in the console:\n" + "\n".join(errors)


def _screenshot(binary: str, html_path: Path, png: Path) -> np.ndarray:
    proc = _chromium(binary, "--window-size=1200,2600", f"--screenshot={png}",
                     html_path.as_uri())
    assert proc.returncode == 0 and png.exists(), proc.stderr[-2000:]
    import matplotlib.image as mpimg

    return mpimg.imread(png)


def test_run_report_renders_in_chromium(p2d_loop, tmp_path):
    binary = _browser()
    report = write_run_report(p2d_loop["record"], tmp_path / "report.html")
    _check_rendered(binary, report)
    img = _screenshot(binary, report, tmp_path / "report.png")
    shutil.copy(tmp_path / "report.png", SHOT)  # kept for a human to look at
    # not a blank page: the figure area (below the summary table) has plotted content
    assert img.shape[0] >= 2000 and img.shape[1] >= 1100
    assert float(np.std(img[1000:2400, :, :3])) > 0.05


def test_study_report_renders_in_chromium(p2d_loop, tmp_path):
    """The study page also runs its own script (resizing figures inside <details>)."""
    binary = _browser()
    folder = tmp_path / "study"
    shutil.copytree(p2d_loop["csv"].parent, folder)
    report = write_study_report(folder, tmp_path / "study.html")
    _check_rendered(binary, report)

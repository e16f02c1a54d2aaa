"""The HTML report in a real headless browser (Chromium from the Debian packages; skipped where
it is not installed): it loads from disk with no failed request and every figure decodes."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from robustdrive.report import write_report

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(CHROMIUM is None, reason="needs chromium (apt-get install chromium)")
def test_report_html_renders_in_headless_chromium(grid_runs, tmp_path):
    files = write_report(grid_runs, tmp_path / "rep", frames=False, route_maps=False)
    html = files.html.read_text()
    shot = tmp_path / "shot.png"
    base = [CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1280,2000"]
    dom = subprocess.run([*base, "--dump-dom", files.html.as_uri()], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0
    assert dom.stdout.count("<img") == html.count("<img") > 0
    assert "<table" in dom.stdout
    res = subprocess.run([*base, f"--screenshot={shot}", "--enable-logging=stderr", files.html.as_uri()],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and shot.stat().st_size > 10_000
    assert "Failed to load resource" not in res.stderr and "Uncaught" not in res.stderr

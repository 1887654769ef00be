"""report.html: one self-contained page (inline images, no network), warnings first, every
estimate's sigma, user text escaped; rendered by headless Chromium where it is installed."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from slrigid.analysis.html_report import Figure, render_html, value_pm
from slrigid.cli import main

DATA = Path(__file__).resolve().parents[1] / "data" / "stereo_pair"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def reported(tmp_path_factory):
    out = tmp_path_factory.mktemp("rep")
    assert main(["calibrate", str(DATA / "setup.yaml"), str(DATA / "observations.json"), "-o", str(out)]) == 0
    assert main(["report", str(out)]) == 0
    return out


def test_page_is_self_contained(reported):
    page = (reported / "report.html").read_text(encoding="utf-8")
    rep = json.loads((reported / "report.json").read_text())
    n_plots = sum(len(p) for p in rep["plots"].values())
    srcs = re.findall(r'src="([^"]*)"', page)
    # every figure of report.json: the paper's figures and the per-camera plots
    assert len(srcs) == len(rep["figures"]) > n_plots > 0
    assert all(s.startswith("data:image/png;base64,") for s in srcs)
    assert not re.search(r'(href|src)="(https?:|//|file:)', page)
    assert "<script" not in page


def test_page_content_order_and_values(reported):
    page = (reported / "report.html").read_text(encoding="utf-8")
    cal = json.loads((reported / "calibration.json").read_text())
    assert page.index("<h2>Warnings</h2>") < page.index("<h2>Cameras</h2>") < page.index("<h2>Figures</h2>")
    sig = cal["uncertainty"]["cameras"]["camera1"]["sigma"]
    fx = cal["cameras"]["camera1"]["intrinsics"]["fx"]
    assert value_pm(fx, sig["fx"]) in page  # the sigma of every intrinsic
    rms = cal["residuals"]["all"]["rms_px_per_coordinate"]
    assert f"{rms:.5g}" in page and "per point" in page and "per coordinate" in page
    for ob in cal["per_observation"]:
        assert f"<td class=name>{ob['configuration']}</td>" in page


def _minimal(cal_name="cam", warnings=()):
    cal = {"setup": "s", "cameras": {cal_name: {"model": "Cal3DS2", "image_size": [10, 10],
                                               "intrinsics": {"fx": 1.0, "fy": 1.0}}},
           "frames": {}, "residuals": {"all": {"n_points": 1}}, "warnings": list(warnings),
           "per_observation": [{"configuration": cal_name, "camera": cal_name}]}
    rep = {"setup": "<b>s</b>", "variant": "base", "uncertainty": {}, "projection_uncertainty": {}}
    return rep, cal


def test_user_text_is_escaped():
    evil = '<script>alert("x")</script>'
    rep, cal = _minimal(evil, warnings=[f"camera {evil} is off"])
    page = render_html(rep, cal, [])
    assert "<script" not in page and "&lt;script&gt;" in page and "<b>s</b>" not in page


def test_warnings_listed_first():
    rep, cal = _minimal(warnings=["the first warning", {"message": "a typed one", "kind": "x"}])
    page = render_html(rep, cal, [])
    assert "2 warning(s)" in page and "a typed one" in page
    assert page.index("the first warning") < page.index("<h2>Cameras</h2>")
    assert "No warnings." in render_html(*_minimal(), [])


def test_figures_embedded_byte_exact(tmp_path):
    img = np.zeros((4, 6, 3), np.uint8)
    img[1, 2] = (0, 0, 255)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    page = render_html(*_minimal(), [Figure(tmp_path / "a.png", "a red pixel")])
    import base64

    data = re.search(r'src="data:image/png;base64,([^"]*)"', page).group(1)
    assert base64.b64decode(data) == (tmp_path / "a.png").read_bytes()
    assert "a red pixel" in page


@pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed (apt-get install chromium)")
def test_renders_in_headless_chromium(reported, tmp_path):
    shot = tmp_path / "shot.png"
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={tmp_path / 'profile'}", "--hide-scrollbars", "--window-size=1200,1600",
           f"--screenshot={shot}", (reported / "report.html").as_uri()]
    subprocess.run(cmd, capture_output=True, timeout=120, check=False)
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (1600, 1200)
    # the page drew something: text and tables, not a blank white window
    assert (img < 200).any(axis=2).mean() > 0.01

"""``slrigid report OUTDIR``: files written, numbers consistent, bad input exits 2."""

from __future__ import annotations

import json

import numpy as np
import pytest

from slrigid.cli import main
from slrigid.sim.synth import write_rig


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    base = tmp_path_factory.mktemp("report")
    d = write_rig("stereo_pair", base / "rig", seed=3, noise_px=0.1)
    out = base / "out"
    assert main(["calibrate", str(d / "setup.yaml"), str(d / "observations.json"), "-o", str(out)]) == 0
    return d, out


def test_report_writes_everything(calibrated, capsys):
    d, out = calibrated
    assert main(["report", str(out), "--force"]) == 0
    files = {p.name for p in out.iterdir()}
    for cam in ("camera1", "camera2"):
        for kind in ("residuals", "histogram", "uncertainty"):
            f = out / f"{cam}_{kind}.png"
            assert f.name in files
            assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f.stat().st_size > 10_000
    rep = json.loads((out / "report.json").read_text())
    cal = json.loads((out / "calibration.json").read_text())
    # the re-solve reproduces the calibration, and the uncertainty block is the same
    assert rep["residuals"]["all"] == pytest.approx(cal["residuals"]["all"], rel=1e-9)
    for cam in ("camera1", "camera2"):
        a = rep["uncertainty"]["cameras"][cam]["sigma"]
        b = cal["uncertainty"]["cameras"][cam]["sigma"]
        assert a == pytest.approx(b, rel=1e-6)
        grid = np.array(rep["projection_uncertainty"][cam]["typical"]["sigma_px"])
        assert grid.shape == (24, 32) and np.all(grid > 0)
    md = (out / "report.md").read_text()
    assert "camera1 | camera2" in md and "![projection uncertainty](camera2_uncertainty.png)" in md
    assert "estimated from the residuals" in md
    assert "wrote" in capsys.readouterr().out


def test_report_refuses_overwrite_without_force(calibrated, capsys):
    _, out = calibrated
    (out / "report.md").write_text("x")
    assert main(["report", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--force" in err and "Traceback" not in err


def test_report_given_sigma_carried_over(tmp_path):
    d = write_rig("spherical_gantry", tmp_path / "rig", seed=2, noise_px=0.1)
    out = tmp_path / "out"
    assert main(["calibrate", str(d / "setup.yaml"), str(d / "observations.json"), "-o", str(out),
                 "--sigma", "0.2"]) == 0
    assert main(["report", str(out)]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["uncertainty"]["noise_sigma_px"] == 0.2
    assert rep["uncertainty"]["noise_sigma_source"] == "given"
    assert "arm" in rep["uncertainty"]["gauge"]["gauge_referenced_frames"]
    assert "gauge-referenced" in (out / "report.md").read_text()


def _run(args, capsys):
    code = main(args)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


def test_report_no_calibration(tmp_path, capsys):
    code, err = _run(["report", str(tmp_path)], capsys)
    assert code == 2 and "no calibration.json" in err


def test_report_not_a_folder(tmp_path, capsys):
    code, err = _run(["report", str(tmp_path / "missing")], capsys)
    assert code == 2 and "not a folder" in err


@pytest.mark.parametrize("text,words", [
    ("{not json", "cannot read calibration JSON"),
    ('{"format": "other"}', "slrigid-calibration/1"),
    ('[1, 2]', "slrigid-calibration/1"),
    ('{"format": "slrigid-calibration/1"}', "cameras: missing"),
    # the inputs record of a valid file: tests/test_calibration_file.py
])
def test_report_malformed_calibration(tmp_path, capsys, text, words):
    (tmp_path / "calibration.json").write_text(text)
    code, err = _run(["report", str(tmp_path)], capsys)
    assert code == 2 and words in err, err


def test_report_changed_input(tmp_path, capsys):
    d = write_rig("stereo_pair", tmp_path / "rig", seed=4, noise_px=0.1)
    out = tmp_path / "out"
    assert main(["calibrate", str(d / "setup.yaml"), str(d / "observations.json"), "-o", str(out)]) == 0
    obs = d / "observations.json"
    obs.write_text(obs.read_text() + "\n")
    code, err = _run(["report", str(out)], capsys)
    assert code == 2 and "changed since the calibration" in err


def test_report_moved_inputs_and_overrides(tmp_path, capsys):
    d = write_rig("stereo_pair", tmp_path / "rig", seed=4, noise_px=0.1)
    out = tmp_path / "out"
    assert main(["calibrate", str(d / "setup.yaml"), str(d / "observations.json"), "-o", str(out)]) == 0
    moved = tmp_path / "moved"
    d.rename(moved)
    code, err = _run(["report", str(out)], capsys)
    assert code == 2 and "--setup" in err
    assert main(["report", str(out), "--setup", str(moved / "setup.yaml"), "--observations",
                 str(moved / "observations.json")]) == 0


def test_report_bad_sigma(calibrated, capsys):
    _, out = calibrated
    code, err = _run(["report", str(out), "--sigma", "-2", "--force"], capsys)
    assert code == 2 and "sigma" in err


def test_write_report_api(tmp_path):
    import slrigid
    from slrigid.analysis.report import write_report

    d = write_rig("stereo_pair", tmp_path / "rig", seed=5, noise_px=0.1)
    setup = slrigid.load_setup(d / "setup.yaml")
    obs = slrigid.load_observations(d / "observations.json", setup)
    res = slrigid.calibrate(setup, obs)
    paths = write_report(res, tmp_path / "rep", sigma=0.1)
    assert {p.name for p in paths} >= {"report.md", "report.json", "camera1_uncertainty.png"}

"""The CLI: every bad input exits 2 with one message naming the file and the key, no
traceback; a solve that does not converge exits 1 and says so."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from slrigid.cli import main

DATA = Path(__file__).resolve().parents[1] / "data"


@pytest.fixture
def stereo(tmp_path):
    src = DATA / "stereo_pair"
    setup = yaml.safe_load((src / "setup.yaml").read_text())
    obs = json.loads((src / "observations.json").read_text())
    return tmp_path, setup, obs


def write(tmp, setup, obs, setup_text=None, obs_text=None):
    s, o = tmp / "setup.yaml", tmp / "observations.json"
    s.write_text(setup_text if setup_text is not None else yaml.safe_dump(setup, sort_keys=False))
    o.write_text(obs_text if obs_text is not None else json.dumps(obs))
    return s, o


def run(capsys, s, o, out, *extra):
    code = main(["calibrate", str(s), str(o), "-o", str(out), *extra])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def expect_input_error(capsys, tmp, s, o, file_name, key_part):
    code, _, err = run(capsys, s, o, tmp / "out")
    assert code == 2, err
    assert "Traceback" not in err
    assert file_name in err and key_part in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert not (tmp / "out" / "calibration.json").exists()


def test_calibrate_ok_and_refuses_overwrite(stereo, capsys):
    tmp, setup, obs = stereo
    s, o = write(tmp, setup, obs)
    code, out, err = run(capsys, s, o, tmp / "out")
    assert code == 0, err
    assert "RMS/coord" in out and "RMS/point" in out
    cal = json.loads((tmp / "out" / "calibration.json").read_text())
    assert cal["format"] == "slrigid-calibration/1"
    for cam in ("camera1", "camera2"):
        assert set(cal["cameras"][cam]["intrinsics"]) == {"fx", "fy", "s", "cx", "cy", "k1", "k2", "p1", "p2"}
        st = cal["residuals"][cam]
        for k in ("n_points", "rms_px_per_point", "rms_px_per_coordinate", "mean_abs_px_per_coordinate",
                  "median_abs_px_per_coordinate", "max_abs_px_per_coordinate"):
            assert k in st
        assert st["rms_px_per_point"] == pytest.approx(2**0.5 * st["rms_px_per_coordinate"])
    assert set(cal["solver"]) >= {"iterations", "initial_error", "final_error", "termination", "seconds"}
    assert "pose" in cal["frames"]["camera2"] and "poses" in cal["frames"]["board"]
    before = (tmp / "out" / "calibration.json").read_bytes()
    code, _, err = run(capsys, s, o, tmp / "out")
    assert code == 2 and "--force" in err
    assert (tmp / "out" / "calibration.json").read_bytes() == before
    code, _, err = run(capsys, s, o, tmp / "out", "--force")
    assert code == 0


def test_malformed_yaml(stereo, capsys):
    tmp, setup, obs = stereo
    s, o = write(tmp, setup, obs, setup_text="format: slrigid-setup/1\nframes: [\n")
    expect_input_error(capsys, tmp, s, o, "setup.yaml", "line")


def test_malformed_json(stereo, capsys):
    tmp, setup, obs = stereo
    s, o = write(tmp, setup, obs, obs_text='{"format": "slrigid-observations/1", ')
    expect_input_error(capsys, tmp, s, o, "observations.json", "line")


def test_unknown_name(stereo, capsys):
    tmp, setup, obs = stereo
    obs["configurations"][0]["observations"][0]["camera"] = "nosuchcam"
    s, o = write(tmp, setup, obs)
    expect_input_error(capsys, tmp, s, o, "observations.json", "configurations[0].observations[0].camera")


def test_duplicate_name(stereo, capsys):
    tmp, setup, obs = stereo
    setup["frames"].append(dict(setup["frames"][1]))
    s, o = write(tmp, setup, obs)
    expect_input_error(capsys, tmp, s, o, "setup.yaml", "frames[3]")


def test_cycle(stereo, capsys):
    tmp, setup, obs = stereo
    setup["frames"] += [{"name": "a", "parent": "b", "joint": "rigid"},
                        {"name": "b", "parent": "a", "joint": "rigid"}]
    s, o = write(tmp, setup, obs)
    expect_input_error(capsys, tmp, s, o, "setup.yaml", "frames")


def test_second_root(stereo, capsys):
    tmp, setup, obs = stereo
    setup["frames"].append({"name": "a", "parent": None, "joint": "rigid"})
    s, o = write(tmp, setup, obs)
    expect_input_error(capsys, tmp, s, o, "setup.yaml", "frames[3].parent")


def test_camera_in_no_observation(stereo, capsys):
    tmp, setup, obs = stereo
    for cfg in obs["configurations"]:
        cfg["observations"] = [ob for ob in cfg["observations"] if ob["camera"] != "camera2"]
    s, o = write(tmp, setup, obs)
    expect_input_error(capsys, tmp, s, o, "observations.json", "camera2")


def test_mismatched_point_counts(stereo, capsys):
    tmp, setup, obs = stereo
    obs["configurations"][2]["observations"][1]["image_points"].pop()
    s, o = write(tmp, setup, obs)
    expect_input_error(capsys, tmp, s, o, "observations.json", "configurations[2].observations[1]")


@pytest.mark.parametrize("bad", ["NaN", "Infinity", "-Infinity"])
def test_nan_inf(stereo, capsys, bad):
    tmp, setup, obs = stereo
    text = json.dumps(obs)
    first = json.dumps(obs["configurations"][0]["observations"][0]["image_points"][0][0])
    text = text.replace(first, bad, 1)
    s, o = write(tmp, setup, obs, obs_text=text)
    expect_input_error(capsys, tmp, s, o, "observations.json", "image_points")


def test_missing_measured_value(tmp_path, capsys):
    src = DATA / "spherical_gantry"
    setup = yaml.safe_load((src / "setup.yaml").read_text())
    obs = json.loads((src / "observations.json").read_text())
    del obs["configurations"][3]["measured"]["arm_rotation"]
    s, o = write(tmp_path, setup, obs)
    expect_input_error(capsys, tmp_path, s, o, "observations.json", "arm_rotation")


def test_unknown_joint_type(stereo, capsys):
    tmp, setup, obs = stereo
    setup["frames"][1]["joint"] = "wobbly"
    s, o = write(tmp, setup, obs)
    expect_input_error(capsys, tmp, s, o, "setup.yaml", "frames[1].joint")


@pytest.mark.parametrize("which", ["setup", "observations"])
def test_wrong_format_tag(stereo, capsys, which):
    tmp, setup, obs = stereo
    if which == "setup":
        setup["format"] = "slrigid-setup/9"
    else:
        obs["format"] = "caliber/1"
    s, o = write(tmp, setup, obs)
    expect_input_error(capsys, tmp, s, o, f"{which}.{'yaml' if which == 'setup' else 'json'}", "format")


def test_unknown_variant(stereo, capsys):
    tmp, setup, obs = stereo
    s, o = write(tmp, setup, obs)
    code, _, err = run(capsys, s, o, tmp / "out", "--variant", "nope")
    assert code == 2 and "variants" in err and "nope" in err


def test_undetermined_exits_2(stereo, capsys):
    """camera2 sees only a second board that camera1 never sees: camera2 is undetermined."""
    tmp, setup, obs = stereo
    setup["frames"].append({"name": "board2", "parent": "world", "joint": "casual"})
    setup["targets"].append({"name": "board2", "frame": "board2"})
    for cfg in obs["configurations"]:
        for ob in cfg["observations"]:
            if ob["camera"] == "camera2":
                ob["target"] = "board2"
    s, o = write(tmp, setup, obs)
    code, _, err = run(capsys, s, o, tmp / "out")
    assert code == 2, err
    assert "undetermined" in err and "camera2" in err


def test_not_converged_exits_1(tmp_path, capsys):
    src = DATA / "spherical_gantry"
    code, _, err = run(capsys, src / "setup.yaml", src / "observations.json", tmp_path / "out",
                       "--max-iterations", "1")
    assert code == 1
    assert "did not converge" in err
    assert not (tmp_path / "out" / "calibration.json").exists()


def test_entry_point_help_and_usage():
    exe = shutil.which("slrigid")
    cmd = [exe] if exe else [sys.executable, "-m", "slrigid.cli"]
    r = subprocess.run(cmd + ["--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "calibrate" in r.stdout
    r = subprocess.run(cmd + ["calibrate"], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr


def _strip(obs, what):
    if what == "initial":
        for cam in obs["cameras"].values():
            cam.pop("initial", None)
    else:
        for cfg in obs["configurations"]:
            for ob in cfg["observations"]:
                ob.pop("initial_pose", None)


@pytest.mark.parametrize("what", ["initial", "initial_pose"])
def test_missing_hints_exit_2_in_hints_mode(stereo, capsys, what):
    """``--init hints`` insists on hints: a file without them gets a clear error."""
    tmp, setup, obs = stereo
    _strip(obs, what)
    s, o = write(tmp, setup, obs)
    code, _, err = run(capsys, s, o, tmp / "out", "--init", "hints")
    assert code == 2, err
    assert "observations.json" in err and "initial" in err and "Traceback" not in err


@pytest.mark.parametrize("what", ["initial", "initial_pose"])
def test_missing_hints_solved_from_corners(stereo, capsys, what):
    """By default missing hints are estimated from the corners; same optimum as with hints."""
    tmp, setup, obs = stereo
    s, o = write(tmp, setup, obs)
    code, _, err = run(capsys, s, o, tmp / "with")
    assert code == 0, err
    _strip(obs, what)
    s, o = write(tmp, setup, obs)
    code, _, err = run(capsys, s, o, tmp / "without")
    assert code == 0, err
    a = json.loads((tmp / "with" / "calibration.json").read_text())["residuals"]["all"]
    b = json.loads((tmp / "without" / "calibration.json").read_text())["residuals"]["all"]
    assert b["rms_px_per_coordinate"] == pytest.approx(a["rms_px_per_coordinate"], rel=1e-6)

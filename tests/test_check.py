"""`slrigid check`: determined / gauge / undetermined, and calibrate's refusal (issue 3)."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
import yaml

from slrigid import load_observations, load_setup
from slrigid.analysis.check import check
from slrigid.cli import main
from slrigid.driver import calibrate
from slrigid.errors import UndeterminedError
from slrigid.io.readers import observations_from_dict, setup_from_dict
from slrigid.solve.options import SolveOptions

DATA = Path(__file__).resolve().parents[1] / "data"


def rig(name):
    setup = yaml.safe_load((DATA / name / "setup.yaml").read_text())
    obs = json.loads((DATA / name / "observations.json").read_text())
    return setup, obs


def build(setup, obs):
    s = setup_from_dict(setup, "setup.yaml")
    return s, observations_from_dict(obs, s, "observations.json")


def unlinked_stereo():
    """camera1 sees only board1, camera2 only board2: nothing links the two cameras."""
    setup, obs = rig("stereo_pair")
    setup = copy.deepcopy(setup)
    setup["frames"].append({"name": "board2", "parent": "world", "joint": "casual"})
    setup["targets"].append({"name": "board2", "frame": "board2"})
    for cfg in obs["configurations"]:
        for ob in cfg["observations"]:
            if ob["camera"] == "camera2":
                ob["target"] = "board2"
    return setup, obs


def single_arm_angle():
    """A spherical gantry whose arm joint is only ever seen at one angle."""
    setup, obs = rig("spherical_gantry")
    obs["configurations"] = [c for c in obs["configurations"] if c["measured"]["arm_rotation"] == 15.0]
    return setup, obs


def one_view_camera():
    """One camera, unknown intrinsics, one view of a casual board."""
    setup, obs = rig("stereo_pair")
    setup = copy.deepcopy(setup)
    setup["frames"] = [f for f in setup["frames"] if f["name"] != "camera2"]
    setup["cameras"] = [c for c in setup["cameras"] if c["name"] == "camera1"]
    obs["cameras"].pop("camera2")
    cfg = obs["configurations"][0]
    cfg["observations"] = [o for o in cfg["observations"] if o["camera"] == "camera1"]
    obs["configurations"] = [cfg]
    return setup, obs


def test_shipped_rigs_fully_determined():
    for name in ("stereo_pair", "spherical_gantry", "ladybug"):
        s = load_setup(DATA / name / "setup.yaml")
        rep = check(s, load_observations(DATA / name / "observations.json", s))
        assert rep.ok, rep.lines()
        assert not rep.undetermined and rep.determined


def test_gantry_gauge_in_words():
    s = load_setup(DATA / "spherical_gantry" / "setup.yaml")
    rep = check(s, load_observations(DATA / "spherical_gantry" / "observations.json", s))
    text = "\n".join(rep.gauge)
    assert "2 dof of frame 'world'" in text and "2 dof of frame 'arm'" in text
    assert "fixed by pinning" in text


def test_unlinked_cameras_reported():
    s, o = build(*unlinked_stereo())
    rep = check(s, o)
    assert not rep.ok
    text = "\n".join(rep.undetermined)
    # camera2 moves freely with board2 in every configuration: 6 directions
    assert len(rep.directions) == 6
    assert "rotation of `camera2` (3 dof)" in text and "translation of `camera2` (3 dof)" in text
    assert "`board2`" in text
    assert not any("camera1" in d or "`board`" in d for d in rep.undetermined)
    with pytest.raises(UndeterminedError, match="camera2"):
        calibrate(s, o)


def test_revolute_at_single_angle_reported():
    s, o = build(*single_arm_angle())
    rep = check(s, o)
    # not undetermined: the gauge pins the freedom by convention, as calibrate does (which
    # warns); check and calibrate decide by one function (solve.determinacy)
    assert rep.ok and not rep.undetermined
    text = "\n".join(rep.conventions)
    assert "joint `arm_rotation` is only ever seen at 15 deg" in text
    assert "where its axis lies is not determined" in text
    # the split of the placement between `arm` and `camera` changes no prediction: the
    # structural gauge finds 6 dof of `arm` (2 when the joint moves) and pins them
    assert "6 dof of frame 'arm'" in "\n".join(rep.gauge)
    s2 = load_setup(DATA / "spherical_gantry" / "setup.yaml")
    full = check(s2, load_observations(DATA / "spherical_gantry" / "observations.json", s2))
    assert "2 dof of frame 'arm'" in "\n".join(full.gauge) and full.ok


def test_single_view_unknown_intrinsics_reported():
    setup, obs = one_view_camera()
    s, o = build(setup, obs)
    rep = check(s, o, init="hints")
    assert not rep.ok
    text = "\n".join(rep.undetermined)
    assert "intrinsics of `camera1`" in text
    # from the corners alone the intrinsics cannot even be started from one view
    rep2 = check(s, o, init="corners")
    assert rep2.init_error and "camera1" in rep2.init_error and ">= 2 views" in rep2.init_error
    with pytest.raises(UndeterminedError, match="intrinsics of `camera1`"):
        calibrate(s, o, options=SolveOptions(init="hints"))


def _write(tmp, setup, obs):
    (tmp / "setup.yaml").write_text(yaml.safe_dump(setup))
    (tmp / "observations.json").write_text(json.dumps(obs))
    return str(tmp / "setup.yaml"), str(tmp / "observations.json")


def test_cli_check(tmp_path, capsys):
    s = str(DATA / "stereo_pair" / "setup.yaml")
    o = str(DATA / "stereo_pair" / "observations.json")
    assert main(["check", s, o, "--json", str(tmp_path / "check.json")]) == 0
    out = capsys.readouterr().out
    assert "determined:" in out and "undetermined: nothing" in out
    rep = json.loads((tmp_path / "check.json").read_text())
    assert rep["format"] == "slrigid-check/1" and rep["ok"] is True

    s2, o2 = _write(tmp_path, *unlinked_stereo())
    assert main(["check", s2, o2]) == 2
    cap = capsys.readouterr()
    assert "UNDETERMINED" in cap.out and "camera2" in cap.out
    assert "undetermined by the data" in cap.err and "Traceback" not in cap.err
    assert main(["calibrate", s2, o2, "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "camera2" in err and "undetermined" in err
    assert not (tmp_path / "out" / "calibration.json").exists()


def test_cli_check_bad_input(tmp_path, capsys):
    (tmp_path / "setup.yaml").write_text("format: slrigid-setup/1\nframes: [\n")
    code = main(["check", str(tmp_path / "setup.yaml"), str(DATA / "stereo_pair" / "observations.json")])
    err = capsys.readouterr().err
    assert code == 2 and "setup.yaml" in err and "Traceback" not in err

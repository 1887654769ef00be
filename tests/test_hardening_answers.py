"""Issue 18, class 2: no wrong answer with exit 0, and ``check`` / ``calibrate`` agree.

Every case is one of the shipped synthetic rigs (``data/``, made by ``slrigid synth``) with
one thing broken the way a careless user breaks it: a camera seen in one image only, an
impossible hint (``fx: 0``), collinear corners, one camera's target at the wrong square
size (x1.25), the wrong square size in 3 of 12 configurations, boards seen flipped by 180
deg (point ids reversed), one corner ~1170 px off under ``--loss huber:1.5 --reject``.
Before the fix (main 96ad50a) each gave exit 0 with no warning, or a refusal that named
neither the cause nor the views.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from slrigid.cli import main

DATA = Path(__file__).resolve().parents[1] / "data"


def rig(name):
    setup = yaml.safe_load((DATA / name / "setup.yaml").read_text())
    obs = json.loads((DATA / name / "observations.json").read_text())
    return setup, obs


def views(obs, camera=None):
    for cfg in obs["configurations"]:
        for ob in cfg["observations"]:
            if camera is None or ob["camera"] == camera:
                yield cfg, ob


def no_hints(obs):
    for c in obs["cameras"].values():
        c.pop("initial", None)
    for _, ob in views(obs):
        ob.pop("initial_pose", None)
    return obs


# ---------------------------------------------------------------------- the cases
def seen_once():
    """stereo_pair: camera2 sees the board in configuration c00 only."""
    setup, obs = rig("stereo_pair")
    for cfg in obs["configurations"][1:]:
        cfg["observations"] = [o for o in cfg["observations"] if o["camera"] != "camera2"]
    return "stereo_pair", setup, obs


def fx_zero():
    setup, obs = rig("stereo_pair")
    obs["cameras"]["camera2"]["initial"]["fx"] = 0.0
    return "stereo_pair", setup, obs


def fy_negative():
    setup, obs = rig("stereo_pair")
    obs["cameras"]["camera1"]["initial"]["fy"] = -5.0
    return "stereo_pair", setup, obs


def collinear_corners():
    """stereo_pair without hints; camera2 sees only the first row (8 collinear corners)."""
    setup, obs = rig("stereo_pair")
    no_hints(obs)
    for _, ob in views(obs, "camera2"):
        ob["image_points"], ob["target_points"] = ob["image_points"][:8], ob["target_points"][:8]
    return "stereo_pair", setup, obs


def scaled(configs=None, camera=None, factor=1.25):
    """stereo_pair with the target points of some views at ``factor`` x the square size."""
    setup, obs = rig("stereo_pair")
    for i, cfg in enumerate(obs["configurations"]):
        if configs is not None and i not in configs:
            continue
        for ob in cfg["observations"]:
            if camera is None or ob["camera"] == camera:
                ob["target_points"] = (np.array(ob["target_points"]) * factor).tolist()
    return "stereo_pair", setup, obs


def flipped(name, configs, camera=None):
    """The first view (of ``camera``) in each of ``configs`` with its point ids reversed."""
    setup, obs = rig(name)
    for i in configs:
        for ob in obs["configurations"][i]["observations"]:
            if camera is None or ob["camera"] == camera:
                ob["image_points"] = ob["image_points"][::-1]
                break
    return name, setup, obs


def gross_outlier(name="stereo_pair"):
    """``name`` without hints, corner 10 of the first view in configuration 4 moved 1170 px
    (to the left when the right would leave the image)."""
    setup, obs = rig(name)
    no_hints(obs)
    ob = obs["configurations"][4]["observations"][0]
    width = setup_camera(setup, ob["camera"])["image_size"][0]
    x = ob["image_points"][10][0]
    ob["image_points"][10][0] = x + 1170.0 if x + 1170.0 < width else x - 1170.0
    return name, setup, obs


def setup_camera(setup, name):
    return next(c for c in setup["cameras"] if c["name"] == name)


def slrigid(tmp_path, capsys, case, *extra, command="calibrate"):
    """``slrigid COMMAND`` on the case's files: ``(exit code, stdout + stderr, calibration)``."""
    _, setup, obs = case
    d = tmp_path / "in"
    d.mkdir(exist_ok=True)
    (d / "setup.yaml").write_text(yaml.safe_dump(setup))
    (d / "observations.json").write_text(json.dumps(obs))
    out = tmp_path / f"out_{command}"
    args = [command, str(d / "setup.yaml"), str(d / "observations.json")]
    if command == "calibrate":
        args += ["-o", str(out)]
    code = main(args + list(extra))
    cap = capsys.readouterr()
    text = cap.out + cap.err
    assert "Traceback" not in text
    cal = None
    if command == "calibrate" and (out / "calibration.json").exists():
        cal = json.loads((out / "calibration.json").read_text())
    return code, text, cal


def check_lines(text: str) -> list[str]:
    """The lines ``slrigid check`` lists under UNDETERMINED / cannot initialise."""
    lines, on = [], False
    for ln in text.splitlines():
        if ln.startswith(("UNDETERMINED", "cannot initialise")):
            on = True
            continue
        if on and ln.startswith("  "):
            lines.append(ln.strip())
        elif on:
            on = False
    return lines


def agree(tmp_path, capsys, case):
    """check and calibrate: check's exit code, and calibrate's, and calibrate's words."""
    c_code, c_text, _ = slrigid(tmp_path, capsys, case, command="check")
    k_code, k_text, _ = slrigid(tmp_path, capsys, case)
    return c_code, c_text, k_code, k_text


# ---------------------------------------------------------------------- refusals
def test_camera_seen_once_refused_as_check_says(tmp_path, capsys):
    c_code, c_text, k_code, k_text = agree(tmp_path, capsys, seen_once())
    assert c_code == 2 and k_code == 2
    undetermined = check_lines(c_text)
    text = "\n".join(undetermined)
    assert "rotation of `camera2`" in text and "translation of `camera2`" in text
    assert "intrinsics of `camera2`" in text
    for line in undetermined:  # the same words
        assert line in k_text, line
    assert "wrote" not in k_text


@pytest.mark.parametrize("case", [fx_zero, fy_negative])
def test_impossible_hint_refused_by_both(tmp_path, capsys, case):
    c_code, c_text, k_code, k_text = agree(tmp_path, capsys, case())
    assert c_code == 2 and k_code == 2
    (line,) = check_lines(c_text)
    assert "initial.f" in line and "not a focal length" in line
    assert line in k_text


def test_collinear_corners_said_collinear(tmp_path, capsys):
    c_code, c_text, k_code, k_text = agree(tmp_path, capsys, collinear_corners())
    assert c_code == 2 and k_code == 2
    lines = check_lines(c_text)
    assert any("corners are collinear" in ln and "camera2" in ln for ln in lines)
    for line in lines:
        assert line in k_text


@pytest.mark.parametrize("case", [seen_once, fx_zero, collinear_corners,
                                  lambda: scaled(camera="camera2"),
                                  lambda: rig_case("stereo_pair")])
def test_check_and_calibrate_agree(tmp_path, capsys, case):
    """Whatever check calls undetermined (exit 2), calibrate refuses (exit 2); what check
    passes, calibrate does not refuse as undetermined."""
    c_code, c_text, k_code, k_text = agree(tmp_path, capsys, case())
    assert (c_code == 2) == (k_code == 2)
    for line in check_lines(c_text):
        assert line in k_text


def rig_case(name):
    return (name, *rig(name))


def still_joint():
    """spherical_gantry with arm_rotation only ever at 15 deg."""
    setup, obs = rig("spherical_gantry")
    obs["configurations"] = [c for c in obs["configurations"]
                             if c["measured"]["arm_rotation"] == 15.0]
    return "spherical_gantry", setup, obs


def test_joint_seen_at_one_value_is_a_convention_for_both(tmp_path, capsys):
    """Not undetermined (the gauge pins it): check passes and says so, calibrate solves and
    warns; before, check called it undetermined (exit 2) while calibrate exited 0."""
    c_code, c_text, k_code, k_text = agree(tmp_path, capsys, still_joint())
    assert c_code == 0 and k_code == 0
    assert "fixed by convention" in c_text and "only ever seen at 15 deg" in c_text
    assert "never moves" in k_text


# ---------------------------------------------------------------------- wrong answers
def test_wrong_square_size_in_one_camera_warns(tmp_path, capsys):
    code, text, cal = slrigid(tmp_path, capsys, scaled(camera="camera2"))
    assert code == 0
    hits = [w for w in cal["warnings"] if "board scale test" in w]
    assert len(hits) == 1, cal["warnings"]
    w = hits[0]
    assert "far above their noise floor" in w and "camera(s) camera2 (12 of its 12 views)" in w
    assert "camera1 sees" not in w  # the views named are camera2's
    assert "(x0.7" in w  # the rig sees the board at ~1/1.25 of the given size


def test_wrong_square_size_in_three_configurations_named(tmp_path, capsys):
    code, text, cal = slrigid(tmp_path, capsys, scaled(configs={2, 5, 9}))
    assert code != 0 or cal["warnings"]
    assert "board scale test" in text
    assert "configuration(s) c02, c05, c09" in text


def test_flipped_boards_named_on_the_spherical_gantry(tmp_path, capsys):
    code, text, cal = slrigid(tmp_path, capsys, flipped("spherical_gantry", [3, 10, 17]))
    assert code != 0 or any("flipped" in w for w in cal["warnings"])
    for cid in ("c03", "c10", "c17"):
        assert f"(camera sees board in {cid}) (1" in text  # named, with its angle
    assert text.count("deg)") >= 3


def test_flipped_boards_named_on_the_stereo_pair(tmp_path, capsys):
    code, text, _ = slrigid(tmp_path, capsys, flipped("stereo_pair", [3, 7], "camera2"))
    assert code != 0
    assert "flipped by 180 deg" in text
    assert "(camera2 sees board in c03)" in text and "(camera2 sees board in c07)" in text


@pytest.mark.parametrize("name", ["stereo_pair", "adhoc_cluster", "stereo_tablet"])
def test_one_gross_outlier_with_huber_and_reject(tmp_path, capsys, name):
    """The start is computed without the corner 1170 px off (a robust homography finds it),
    so the first robust solve is not captured and the rejection removes that corner only.
    (96ad50a: stereo_pair LM did not converge, RMS 27.9 px; adhoc_cluster rejected 367 good
    corners and did not converge; stereo_tablet was refused as undetermined.)"""
    case = gross_outlier(name)
    ob = case[2]["configurations"][4]["observations"][0]
    cid = case[2]["configurations"][4]["id"]
    code, text, cal = slrigid(tmp_path, capsys, case, "--loss", "huber:1.5", "--reject")
    assert code == 0, text
    rej = cal["rejected"]
    assert [(r["configuration"], r["camera"], r["corner"]) for r in rej] == [(cid, ob["camera"], 10)]
    assert rej[0]["residual_norm_px"] > 1000
    assert cal["residuals"]["all"]["rms_px_per_coordinate"] < 0.15
    assert "robust homography" in text  # the start left it out, and says so


def test_clean_rig_keeps_silent(tmp_path, capsys):
    code, text, cal = slrigid(tmp_path, capsys, rig_case("stereo_pair"))
    assert code == 0 and cal["warnings"] == []
    assert "robust homography" not in text  # no corner left out of the start

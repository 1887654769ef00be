"""Hand-eye rigs (sim/handeye.py) and noise on measured poses (issue 17)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from slrigid.errors import InputError
from slrigid.geometry import inv_T, make_T, so3_log
from slrigid.sim import synth
from slrigid.sim.handeye import HANDEYE_RIGS, MARGIN_PX, board_points, make_handeye


def _pose(d) -> np.ndarray:
    return make_T(np.asarray(d["R"], float), np.asarray(d["t"], float))


def _camera_T_board(rig: dict, cid: str, wrist: np.ndarray) -> np.ndarray:
    fr = rig["truth"]["frames"]
    if rig["truth"]["rig"] == "handeye_static":
        return inv_T(_pose(fr["camera"]["pose"])) @ wrist @ _pose(fr["board"]["pose"])
    return inv_T(wrist @ _pose(fr["camera"]["pose"])) @ _pose(fr["board"]["pose"])


@pytest.mark.parametrize("name", HANDEYE_RIGS)
def test_image_points_are_the_truth_projected(name):
    r = synth.make_rig(name, seed=3)  # dispatched by synth.make_rig
    intr = r["truth"]["intrinsics"]["camera"]
    K = np.array([[intr["fx"], 0, intr["cx"]], [0, intr["fy"], intr["cy"]], [0, 0, 1]])
    dist = np.array([intr["k1"], intr["k2"], 0.0, 0.0])
    w, h = r["setup"]["cameras"][0]["image_size"]
    for cfg in r["observations"]["configurations"]:
        wrist = _pose(r["truth"]["frames"]["wrist"]["poses"][cfg["id"]])
        T = _camera_T_board(r, cfg["id"], wrist)
        ob = cfg["observations"][0]
        uv, _ = cv2.projectPoints(board_points(), cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, dist)
        np.testing.assert_allclose(ob["image_points"], uv.reshape(-1, 2), atol=1e-6)
        pts = np.asarray(ob["image_points"])
        assert pts.min() >= MARGIN_PX and pts[:, 0].max() <= w - 1 - MARGIN_PX
        assert pts[:, 1].max() <= h - 1 - MARGIN_PX


@pytest.mark.parametrize("name", HANDEYE_RIGS)
def test_robot_noise_on_the_measured_poses_only(name):
    rd, rt = 0.2, 1.5
    r = make_handeye(name, seed=1, robot_noise_deg=rd, robot_noise=rt, n_poses=150)
    exact = make_handeye(name, seed=1, robot_noise_deg=0.0, robot_noise=0.0, n_poses=150)
    assert r["truth"]["frames"] == exact["truth"]["frames"]  # the truth keeps the exact poses
    rot, tr = [], []
    for cfg, cfg0 in zip(r["observations"]["configurations"],
                         exact["observations"]["configurations"], strict=True):
        M, W = _pose(cfg["measured"]["wrist"]), _pose(r["truth"]["frames"]["wrist"]["poses"][cfg["id"]])
        assert np.array_equal(_pose(cfg0["measured"]["wrist"]), W)
        rot.append(so3_log(W[:3, :3].T @ M[:3, :3]))
        tr.append(M[:3, 3] - W[:3, 3])
        # the images do not depend on the robot noise
        assert cfg["observations"][0]["image_points"] == cfg0["observations"][0]["image_points"]
    assert np.degrees(np.std(rot)) == pytest.approx(rd, rel=0.1)
    assert np.std(tr) == pytest.approx(rt, rel=0.1)
    assert abs(np.mean(tr)) < 4 * rt / math.sqrt(450)
    given = r["setup"]["variants"]["given"]["wrist"]
    assert (given["sigma_rotation_deg"], given["sigma_translation"]) == (rd, rt)


def test_seeded_and_options_checked():
    assert make_handeye("handeye_static", seed=2) == make_handeye("handeye_static", seed=2)
    assert make_handeye("handeye_static", seed=2) != make_handeye("handeye_static", seed=3)
    with pytest.raises(InputError, match="no option"):
        synth.make_rig("handeye_wrist", arm_tilt_deg=1.0)
    with pytest.raises(InputError, match="robot_noise"):
        make_handeye("handeye_wrist", robot_noise=-1.0)
    with pytest.raises(InputError, match="unknown rig"):
        synth.make_rig("handeye_nothing")


def test_cli_synth_writes_a_hand_eye_rig(tmp_path):
    from slrigid.cli import main

    assert main(["synth", "handeye_wrist", "-o", str(tmp_path / "w"), "--seed", "4",
                 "--robot-noise-deg", "0.1", "--robot-noise", "0.5"]) == 0
    text = (tmp_path / "w" / "setup.yaml").read_text()
    assert "sigma_rotation_deg: 0.1" in text and "sigma_translation: 0.5" in text
    assert {p.name for p in (tmp_path / "w").iterdir()} == {"setup.yaml", "observations.json",
                                                            "truth.json"}

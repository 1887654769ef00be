"""Tests of slrigid.synth: the seven synthetic versions of the Caliber rigs.

The reprojection check recomputes every image point from truth.json and the measured
angles with its own forward kinematics (cv2.Rodrigues, cv2.projectPoints), independently
of synth's helpers.
"""

from __future__ import annotations

import copy
import functools
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from slrigid.errors import InputError
from slrigid.sim import synth

#: configurations, observations, corners of each rig
COUNTS = {
    "stereo_pair": (12, 24, 1536),
    "spherical_gantry": (24, 24, 1152),
    "stereo_tablet": (8, 40, 2304),
    "two_arm_gantry": (43, 59, 2891),
    "facing_devices": (13, 26, 1664),
    "adhoc_cluster": (6, 24, 1608),
    "ladybug": (13, 65, 1560),
}
REAL = Path("/work/shared/datasets/caliber")


@functools.cache
def _rig_json(name: str, seed: int = 0, noise_px: float = 0.0, **options) -> str:
    return json.dumps(synth.make_rig(name, seed=seed, noise_px=noise_px, **options))


def rig(name: str, seed: int = 0, noise_px: float = 0.0, **options) -> dict:
    return json.loads(_rig_json(name, seed, noise_px, **options))


def _pose(d: dict) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(d["R"], dtype=float)
    T[:3, 3] = d["t"]
    return T


def _joint_type(frame: dict) -> str:
    j = frame["joint"]
    return j if isinstance(j, str) else j["type"]


def _world_T(setup: dict, truth: dict, cfg: dict, frame: str) -> np.ndarray:
    """Compose parent_T_child from the world down to ``frame``."""
    if frame == "world":
        return np.eye(4)
    f = next(f for f in setup["frames"] if f["name"] == frame)
    kind = _joint_type(f)
    if kind == "revolute":
        edge = np.eye(4)
        rvec = np.asarray(f["joint"]["axis"], float) * math.radians(cfg["measured"][frame])
        edge[:3, :3] = cv2.Rodrigues(rvec)[0]
    elif kind == "casual":
        edge = _pose(truth["frames"][frame]["poses"][cfg["id"]])
    else:
        edge = _pose(truth["frames"][frame]["pose"])
    return _world_T(setup, truth, cfg, f["parent"]) @ edge


def _intrinsics(setup: dict, truth: dict, camera: str) -> dict:
    cam = next(c for c in setup["cameras"] if c["name"] == camera)
    return truth["intrinsics"][cam.get("intrinsics", camera)]


def _observations(r: dict):
    for cfg in r["observations"]["configurations"]:
        for ob in cfg["observations"]:
            yield cfg, ob


def _camera_T_target(r: dict, cfg: dict, ob: dict) -> np.ndarray:
    setup, truth = r["setup"], r["truth"]
    cam = next(c for c in setup["cameras"] if c["name"] == ob["camera"])
    tgt = next(t for t in setup["targets"] if t["name"] == ob["target"])
    return np.linalg.inv(_world_T(setup, truth, cfg, cam["frame"])) @ _world_T(
        setup, truth, cfg, tgt["frame"]
    )


def _rot_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))


def _tilt_deg(T: np.ndarray, pts: np.ndarray) -> float:
    c = T[:3, :3] @ pts.mean(0) + T[:3, 3]
    return math.degrees(math.acos((T[:3, 2] @ c) / np.linalg.norm(c)))


def test_rig_names():
    assert synth.RIGS == tuple(COUNTS)


@pytest.mark.parametrize("name", synth.RIGS)
def test_counts(name):
    r = rig(name)
    configs = r["observations"]["configurations"]
    obs = [ob for _, ob in _observations(r)]
    assert (len(configs), len(obs), sum(len(ob["image_points"]) for ob in obs)) == COUNTS[name]
    assert [c["id"] for c in configs] == [f"c{k:02d}" for k in range(len(configs))]


@pytest.mark.parametrize("name", synth.RIGS)
def test_deterministic_and_seeded(name):
    assert synth.make_rig(name, seed=0) == rig(name)
    other = rig(name, seed=1)
    assert other["truth"]["frames"] != rig(name)["truth"]["frames"]
    assert other["observations"] != rig(name)["observations"]
    # the noise is drawn last: the truth and the hints do not depend on noise_px
    noisy = rig(name, noise_px=0.1)
    assert noisy["truth"] == {**rig(name)["truth"], "noise_px": 0.1}
    assert noisy["observations"]["cameras"] == rig(name)["observations"]["cameras"]


@pytest.mark.parametrize("name", synth.RIGS)
def test_structure(name):
    r = rig(name)
    setup, observations, truth = r["setup"], r["observations"], r["truth"]
    yaml.safe_dump(setup)
    json.dumps(observations, allow_nan=False)
    json.dumps(truth, allow_nan=False)
    assert setup["format"] == "slrigid-setup/1" and setup["name"] == name
    assert setup["unit"] in ("mm", "inch") and truth["unit"] == setup["unit"]
    frames = [f["name"] for f in setup["frames"]]
    for i, f in enumerate(setup["frames"]):
        assert f["parent"] == "world" or f["parent"] in frames[:i]
    kinds = {f["name"]: _joint_type(f) for f in setup["frames"]}
    assert {c["frame"] for c in setup["cameras"]} <= set(frames)
    assert {t["frame"] for t in setup["targets"]} <= set(frames)
    revolute = {f for f, k in kinds.items() if k == "revolute"}
    groups = {c.get("intrinsics", c["name"]) for c in setup["cameras"]}

    assert truth["format"] == "slrigid-truth/1" and truth["rig"] == name
    assert set(truth["intrinsics"]) == groups
    posed = {f for f, k in kinds.items() if k in ("fixed", "rigid", "casual")}
    assert set(truth["frames"]) == posed
    ids = [c["id"] for c in observations["configurations"]]
    for f, d in truth["frames"].items():
        assert d["type"] == kinds[f]
        if kinds[f] == "casual":
            assert list(d["poses"]) == ids
        if kinds[f] == "fixed":
            assert np.array_equal(_pose(d["pose"]), np.eye(4))
    assert truth["scene_size"] > 0

    assert observations["format"] == "slrigid-observations/1"
    assert set(observations["cameras"]) == {c["name"] for c in setup["cameras"]}
    for c in setup["cameras"]:
        assert c["model"] == "Cal3DS2"
        assert c["fix"] == (["s"] if name == "ladybug" else ["s", "p1", "p2"])
        info = observations["cameras"][c["name"]]
        assert info["image_size"] == c["image_size"]
        intr = truth["intrinsics"][c.get("intrinsics", c["name"])]
        assert intr["s"] == 0.0 and -0.3 <= intr["k1"] <= -0.1 and abs(intr["k2"]) < 0.25
        for p in c["fix"]:
            assert intr[p] == 0.0
    targets = {t["name"] for t in setup["targets"]}
    for cfg, ob in _observations(r):
        assert set(cfg["measured"]) == revolute
        assert ob["camera"] in observations["cameras"] and ob["target"] in targets
        assert len(ob["image_points"]) == len(ob["target_points"])
        R = np.asarray(ob["initial_pose"]["R"])
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) > 0


@pytest.mark.parametrize("name", synth.RIGS)
def test_corners_inside_the_image(name):
    r = rig(name, noise_px=0.1)
    for _, ob in _observations(r):
        uv = np.asarray(ob["image_points"])
        w, h = r["observations"]["cameras"][ob["camera"]]["image_size"]
        assert uv.min() >= synth.MARGIN_PX
        assert uv[:, 0].max() <= w - 1 - synth.MARGIN_PX
        assert uv[:, 1].max() <= h - 1 - synth.MARGIN_PX


@pytest.mark.parametrize("name", synth.RIGS)
def test_image_points_are_the_truth_projected(name):
    r = rig(name)
    tilts = []
    for cfg, ob in _observations(r):
        T = _camera_T_target(r, cfg, ob)
        pts = np.asarray(ob["target_points"], float)
        assert ((T[:3, :3] @ pts.T).T + T[:3, 3])[:, 2].min() > 0  # in front of the camera
        tilts.append(_tilt_deg(T, pts))
        p = _intrinsics(r["setup"], r["truth"], ob["camera"])
        K = np.array([[p["fx"], p["s"], p["cx"]], [0, p["fy"], p["cy"]], [0, 0, 1]])
        dist = np.array([p["k1"], p["k2"], p["p1"], p["p2"]])
        uv, _ = cv2.projectPoints(pts, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, dist)
        np.testing.assert_allclose(ob["image_points"], uv.reshape(-1, 2), atol=1e-6)
    # seen from the front, tilted (focal length observable), never grazing
    assert max(tilts) <= synth.MAX_TILT_DEG
    assert np.median(tilts) >= 12.0


@pytest.mark.parametrize("name", synth.RIGS)
def test_noise_level(name):
    clean, noisy = rig(name), rig(name, noise_px=0.1)
    d = np.concatenate([
        np.subtract(b["image_points"], a["image_points"]).ravel()
        for (_, a), (_, b) in zip(_observations(clean), _observations(noisy), strict=True)
    ])
    assert 0.09 < d.std() < 0.11 and abs(d.mean()) < 0.01


@pytest.mark.parametrize("name", synth.RIGS)
def test_hints(name):
    r = rig(name)
    for c in r["setup"]["cameras"]:
        init = r["observations"]["cameras"][c["name"]]["initial"]
        true = _intrinsics(r["setup"], r["truth"], c["name"])
        assert all(init[k] == 0.0 for k in ("s", "k1", "k2", "p1", "p2"))
        assert abs(init["fx"] / true["fx"] - 1) < 0.1 and abs(init["cy"] - true["cy"]) < 25
    for cfg, ob in _observations(r):
        T, H = _camera_T_target(r, cfg, ob), _pose(ob["initial_pose"])
        assert _rot_deg(H[:3, :3] @ T[:3, :3].T) == pytest.approx(1.0, abs=1e-6)
        dist = np.linalg.norm(T[:3, 3])
        assert np.linalg.norm(H[:3, 3] - T[:3, 3]) == pytest.approx(0.01 * dist, rel=1e-6)


def test_boards_in_one_image_do_not_overlap():
    for name in ("two_arm_gantry", "stereo_tablet"):
        r = rig(name)
        for cfg in r["observations"]["configurations"]:
            boxes = {}
            for ob in cfg["observations"]:
                uv = np.asarray(ob["image_points"])
                for lo, hi in boxes.get(ob["camera"], []):
                    assert np.any(uv.min(0) > hi) or np.any(uv.max(0) < lo)
                boxes.setdefault(ob["camera"], []).append((uv.min(0), uv.max(0)))


@pytest.mark.parametrize("name", ["spherical_gantry", "two_arm_gantry"])
def test_gantry_arms(name):
    arms = ["arm", "arm2"] if name == "two_arm_gantry" else ["arm"]
    base = rig(name)
    for a in arms:
        T = _pose(base["truth"]["frames"][a]["pose"])
        assert _rot_deg(T[:3, :3]) == pytest.approx(1.0, abs=1e-9)
        assert np.linalg.norm(T[:3, 3]) == pytest.approx(3.0)
    assert base["setup"]["variants"]["perpendicular"] == {"arm": "fixed"}
    variants = ["perpendicular"] + (["perpendicular_both"] if name == "two_arm_gantry" else [])
    for v in variants:
        exact = rig(name, variant=v)
        for a in base["setup"]["variants"][v]:
            assert np.array_equal(_pose(exact["truth"]["frames"][a]["pose"]), np.eye(4))
    tilted = rig(name, arm_tilt_deg=2.0, arm_offset=0.0)
    T = _pose(tilted["truth"]["frames"]["arm"]["pose"])
    assert _rot_deg(T[:3, :3]) == pytest.approx(2.0, abs=1e-9) and not T[:3, 3].any()


def test_two_arm_gantry_boards():
    r = rig("two_arm_gantry")
    seen = [{ob["target"] for ob in c["observations"]} for c in r["observations"]["configurations"]]
    assert sum("mobile_board" in s for s in seen) == 39
    assert sum("fixed_board" in s for s in seen) == 20
    assert sum(s == {"mobile_board", "fixed_board"} for s in seen) == 16


def test_stereo_tablet_observations():
    r = rig("stereo_tablet")
    sizes = {c["name"]: c["image_size"] for c in r["setup"]["cameras"]}
    assert sizes["tablet_camera"] == [960, 720]
    for cfg in r["observations"]["configurations"]:
        pairs = [(ob["camera"], ob["target"]) for ob in cfg["observations"]]
        assert pairs == [("camera1", "board"), ("camera2", "board"), ("camera1", "tablet_board"),
                         ("camera2", "tablet_board"), ("tablet_camera", "board")]


def test_adhoc_cluster_poses_are_diverse():
    r = rig("adhoc_cluster")
    setup = r["setup"]
    sizes = sorted(tuple(c["image_size"]) for c in setup["cameras"])
    assert sizes.count((1280, 960)) == 2 and all(w >= 4000 for w, _ in sizes[2:])
    poses = [_pose(p) for p in r["truth"]["frames"]["camera1"]["poses"].values()]
    for i, a in enumerate(poses):
        for b in poses[i + 1 :]:
            assert _rot_deg(a[:3, :3].T @ b[:3, :3]) >= 15.0
    axes = []
    for a in poses[1:]:
        rvec = cv2.Rodrigues(poses[0][:3, :3].T @ a[:3, :3])[0].ravel()
        axes.append(rvec / np.linalg.norm(rvec))
    assert np.linalg.matrix_rank(np.array(axes), tol=0.2) == 3  # about different axes
    # non-overlapping views: the optical axes point in different directions
    z = [_pose(r["truth"]["frames"][f"camera{i}"]["pose"])[:3, 2] for i in (2, 3, 4)]
    assert all(zi[2] < math.cos(math.radians(60)) for zi in z)
    for cfg in r["observations"]["configurations"]:
        assert [(ob["camera"], ob["target"]) for ob in cfg["observations"]] == [
            (f"camera{i}", f"board{i}") for i in (1, 2, 3, 4)
        ]


def test_ladybug_ring():
    r = rig("ladybug")
    cams = r["setup"]["cameras"]
    assert {c.get("intrinsics") for c in cams} == {"ladybug"}
    assert len({json.dumps(r["observations"]["cameras"][c["name"]]["initial"]) for c in cams}) == 1
    for i in range(2, 6):
        T = _pose(r["truth"]["frames"][f"camera{i}"]["pose"])
        yaw = math.degrees(math.atan2(T[0, 2], T[2, 2])) % 360
        assert yaw == pytest.approx(72 * (i - 1), abs=3)
    boards = []
    for cfg in r["observations"]["configurations"]:
        pairs = [(ob["camera"], ob["target"]) for ob in cfg["observations"]]
        assert [c for c, _ in pairs] == [f"camera{i}" for i in range(1, 6)]
        assert len({t for _, t in pairs}) == 5
        boards.append(pairs[0][1])
    assert boards == ["board1"] * 7 + ["board5"] * 6


@pytest.mark.parametrize("name", ["stereo_pair", "spherical_gantry", "two_arm_gantry",
                                  "facing_devices", "ladybug"])
def test_same_tree_as_the_real_dataset(name):
    path = REAL / name / "setup.yaml"
    if not path.exists():
        pytest.skip(f"{path} is not available")
    real, ours = yaml.safe_load(path.read_text()), rig(name)["setup"]
    assert ours["frames"] == real["frames"]
    assert ours["targets"] == real["targets"]
    assert ours["cameras"] == real["cameras"]  # names, frames, image sizes, fix, groups
    if name == "spherical_gantry":  # the real setup has no variants; ours tests "perpendicular"
        assert "variants" not in real and ours["variants"] == {"perpendicular": {"arm": "fixed"}}
    else:
        assert ours.get("variants") == real.get("variants")


@pytest.mark.parametrize("name", synth.RIGS)
def test_write_rig_round_trip(name, tmp_path):
    readers = pytest.importorskip("slrigid.io.readers", reason="slrigid.io.readers is not written yet")
    out = synth.write_rig(name, tmp_path / name, seed=0, noise_px=0.1)
    assert sorted(p.name for p in out.iterdir()) == sorted(synth._FILES)
    setup = readers.load_setup(out / "setup.yaml")
    obs = readers.load_observations(out / "observations.json", setup)
    n_cfg, n_obs, n_pts = COUNTS[name]
    assert (len(obs.configurations), obs.n_observations, obs.n_points) == (n_cfg, n_obs, n_pts)
    ref = rig(name, noise_px=0.1)
    assert json.loads((out / "truth.json").read_text()) == ref["truth"]
    assert json.loads((out / "observations.json").read_text()) == ref["observations"]
    first = ref["observations"]["configurations"][0]
    np.testing.assert_array_equal(obs.configurations[0].observations[0].image_points,
                                  first["observations"][0]["image_points"])
    for cfg, ref_cfg in zip(obs.configurations, ref["observations"]["configurations"], strict=True):
        for f, deg in ref_cfg["measured"].items():
            assert cfg.measured[f] == pytest.approx(math.radians(deg))


def test_write_rig_files(tmp_path):
    out = synth.write_rig("spherical_gantry", tmp_path / "g", seed=3, noise_px=0.25, arm_tilt_deg=2)
    text = (out / "setup.yaml").read_text()
    assert text.startswith("# generated by `slrigid synth spherical_gantry --seed 3 --noise 0.25`")
    assert "arm_tilt_deg=2" in text
    ref = rig("spherical_gantry", seed=3, noise_px=0.25, arm_tilt_deg=2)
    assert yaml.safe_load(text) == ref["setup"]
    before = (out / "observations.json").read_text()
    with pytest.raises(InputError, match="already exist"):
        synth.write_rig("spherical_gantry", out, seed=4)
    assert (out / "observations.json").read_text() == before
    synth.write_rig("spherical_gantry", out, seed=4, overwrite=True)
    assert json.loads((out / "truth.json").read_text())["seed"] == 4
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary files left


def test_bad_arguments(tmp_path):
    with pytest.raises(InputError, match="known: stereo_pair, spherical_gantry"):
        synth.make_rig("trinocular")
    with pytest.raises(InputError, match="known"):
        synth.write_rig("trinocular", tmp_path)
    with pytest.raises(InputError, match="arm_tilt_deg"):
        synth.make_rig("ladybug", arm_tilt_deg=1.0)
    with pytest.raises(InputError, match="variant"):
        synth.make_rig("spherical_gantry", variant="perpendicular_both")
    with pytest.raises(InputError, match="arm_offset must be a finite number"):
        synth.make_rig("spherical_gantry", arm_offset="3")
    (tmp_path / "file").write_text("")
    with pytest.raises(InputError, match="not a folder"):
        synth.write_rig("ladybug", tmp_path / "file")
    (tmp_path / "file").unlink()
    with pytest.raises(InputError, match="seed"):
        synth.make_rig("ladybug", seed=-1)
    with pytest.raises(InputError, match="noise_px"):
        synth.make_rig("ladybug", noise_px=float("nan"))
    assert not list(tmp_path.iterdir())


def test_make_rig_returns_fresh_dicts():
    a = synth.make_rig("stereo_pair")
    b = copy.deepcopy(a)
    a["setup"]["frames"][0]["joint"] = "rigid"
    assert synth.make_rig("stereo_pair") == b

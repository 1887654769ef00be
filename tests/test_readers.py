"""Tests of slrigid.readers: the five Caliber datasets, round trips, and one test per bad input."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from slrigid.errors import ConfigError, KinematicTreeError
from slrigid.io import readers
from slrigid.io.readers import (
    check_consistency,
    load_observations,
    load_setup,
    observations_to_dict,
    setup_to_dict,
    write_observations,
    write_setup,
)

DATASETS = Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "caliber"

RZ90 = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
POSE = {"R": RZ90, "t": [1.0, 2.0, 3.0]}
UV = [[10.0, 20.0], [30.5, 40.0], [50.0, 60.25], [70.0, 80.0]]
XYZ = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1, 1, 0]]

SETUP = {
    "format": "slrigid-setup/1",
    "name": "tiny",
    "unit": "mm",
    "frames": [
        {"name": "arm", "parent": "world", "joint": {"type": "revolute", "axis": [0, 0, 2],
                                                     "angle": "measured", "offset": 90,
                                                     "sigma_deg": 0.5}},
        {"name": "cam1", "parent": "arm", "joint": "rigid"},
        {"name": "cam2", "parent": "world", "joint": {"type": "fixed", "pose": copy.deepcopy(POSE)}},
        {"name": "slide", "parent": "world", "joint": {"type": "prismatic", "axis": [3, 0, 4],
                                                       "position": "measured", "offset": 1.5,
                                                       "scale": "unknown", "sigma": 0.1}},
        {"name": "board", "parent": "slide", "joint": "rigid"},
        {"name": "hand", "parent": "world", "joint": "measured"},
        {"name": "tag", "parent": "hand", "joint": {"type": "fixed"}},
        {"name": "spin", "parent": "world", "joint": {"type": "revolute", "axis": [1, 0, 0],
                                                      "angle": "unknown"}},
        {"name": "held", "parent": "spin", "joint": "casual"},
    ],
    "cameras": [
        {"name": "cam1", "frame": "cam1", "image_size": [640, 480], "fix": ["s", "u0"],
         "intrinsics": "pair"},
        {"name": "cam3", "frame": "cam1", "image_size": [640, 480], "fix": ["cx", "s"],
         "intrinsics": "pair"},
        {"name": "cam2", "frame": "cam2", "image_size": [800, 600], "model": "radial6",
         "fix": ["s", "k3"]},
    ],
    "targets": [{"name": "board", "frame": "board"}, {"name": "tag", "frame": "tag"},
                {"name": "held", "frame": "held"}],
    "variants": {
        "stiff": {"arm": "fixed"},
        "loose": {"cam2": "rigid", "cam1": {"type": "revolute", "axis": [0, 1, 0],
                                            "angle": "measured"}},
    },
}


def _ob(camera, target, **extra):
    return {"camera": camera, "target": target, "image_points": copy.deepcopy(UV),
            "target_points": copy.deepcopy(XYZ), **extra}


OBS = {
    "format": "slrigid-observations/1",
    "cameras": {
        "cam1": {"image_size": [640, 480], "initial": {"fx": 500.0, "fy": 501, "u0": 320.0}},
        "cam3": {"image_size": [640, 480]},
        "cam2": {"image_size": [800, 600], "initial": {"k3": 0.0}},
    },
    "configurations": [
        {"id": "c0", "measured": {"arm": 30.0, "slide": 5.0, "hand": copy.deepcopy(POSE)},
         "observations": [_ob("cam1", "board", image="a.png", initial_pose=copy.deepcopy(POSE)),
                          _ob("cam2", "tag")]},
        {"id": "c1", "measured": {"arm": -45, "slide": 2.5, "hand": copy.deepcopy(POSE)},
         "observations": [_ob("cam3", "tag"), _ob("cam1", "tag"), _ob("cam2", "held")]},
        {"id": "c2", "observations": []},
    ],
}


# --------------------------------------------------------------------------- helpers
def _write_yaml(tmp_path: Path, data, name="setup.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


def _write_json(tmp_path: Path, data, name="observations.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(data), encoding="utf-8")
    return path


def _files(tmp_path: Path, setup=None, obs=None) -> tuple[Path, Path]:
    return (_write_yaml(tmp_path, SETUP if setup is None else setup),
            _write_json(tmp_path, OBS if obs is None else obs))


def _expect(path: Path, key: str, fragment: str, fn, *args, error=ConfigError):
    """``fn(*args)`` raises ``error`` naming ``path`` and ``key``, with ``fragment`` in it."""
    with pytest.raises(error, match=re.escape(fragment)) as info:
        fn(*args)
    err = info.value
    assert err.file == str(path)
    assert err.key == key, str(err)
    assert str(err).startswith(f"{path}: {key}: " if key else f"{path}: ")
    return err


def _bad_setup(tmp_path, key, fragment, mutate, error=ConfigError):
    data = copy.deepcopy(SETUP)
    mutate(data)
    path = _write_yaml(tmp_path, data)
    return _expect(path, key, fragment, load_setup, path, error=error)


def _bad_obs(tmp_path, key, fragment, mutate, setup=True):
    data = copy.deepcopy(OBS)
    mutate(data)
    spath, opath = _files(tmp_path, obs=data)
    s = load_setup(spath) if setup else None
    return _expect(opath, key, fragment, load_observations, opath, s)


def _same(a, b, path="") -> None:
    """Nested dict/list equality, floats within 1e-14 relative."""
    assert type(a) is type(b) or {type(a), type(b)} <= {int, float}, path
    if isinstance(a, dict):
        assert list(a) == list(b), path
        for k in a:
            _same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{path}[{i}]")
    elif isinstance(a, float | int):
        assert math.isclose(a, b, rel_tol=1e-14, abs_tol=1e-15), (path, a, b)
    else:
        assert a == b, path


def _dataset(name):
    d = DATASETS / name
    if not (d / "setup.yaml").is_file():
        pytest.skip(f"dataset {d} not found (expected ../shared/datasets/caliber beside the repo)")
    s = load_setup(d / "setup.yaml")
    return s, load_observations(d / "observations.json", s)


# --------------------------------------------------------------------------- real datasets
@pytest.mark.parametrize(
    ("name", "n_cfg", "n_obs", "n_pts"),
    [("stereo_pair", 12, 24, 1536), ("spherical_gantry", 24, 24, 1152),
     ("two_arm_gantry", 43, 59, 2891), ("facing_devices", 13, 26, 1664),
     ("ladybug", 13, 65, 1542)],
)
def test_datasets_load(name, n_cfg, n_obs, n_pts):
    s, o = _dataset(name)
    assert s.name == name
    assert (len(o.configurations), o.n_observations, o.n_points) == (n_cfg, n_obs, n_pts)
    for _, _, _, ob in o.iter_observations():
        assert ob.image_points.dtype == np.float64 and ob.image_points.shape[1] == 2
        assert ob.target_points.shape == (len(ob.image_points), 3)
        assert ob.initial_pose is None or ob.initial_pose.shape == (4, 4)
    for v in s.variants:
        check_consistency(s.with_variant(v), o)


def test_dataset_details():
    s, o = _dataset("two_arm_gantry")
    assert list(s.variants) == ["perpendicular", "perpendicular_both"]
    assert s.variants["perpendicular_both"]["arm2"].type == "fixed"
    np.testing.assert_array_equal(s.variants["perpendicular"]["arm"].pose, np.eye(4))
    raw = json.loads((DATASETS / "two_arm_gantry" / "observations.json").read_text())
    for cfg, rcfg in zip(o.configurations, raw["configurations"], strict=True):
        for k, deg in rcfg["measured"].items():
            assert cfg.measured[k] == pytest.approx(math.radians(deg), abs=1e-15)
    assert s.frame("arm2_rotation").joint.axis.tolist() == [-1.0, 0.0, 0.0]
    s, o = _dataset("spherical_gantry")
    assert o.configurations[0].measured["arm_rotation"] == pytest.approx(-math.pi / 3)
    assert s.cameras[0].fix == ("s", "p1", "p2")
    s, _ = _dataset("ladybug")
    groups = s.groups()
    assert list(groups) == ["ladybug"] and len(groups["ladybug"]) == 5


@pytest.mark.parametrize("name", ["spherical_gantry", "two_arm_gantry", "ladybug"])
def test_dataset_round_trip(tmp_path, name):
    s, o = _dataset(name)
    write_setup(s, tmp_path / "s.yaml")
    write_observations(o, tmp_path / "o.json", s)
    s2 = load_setup(tmp_path / "s.yaml")
    o2 = load_observations(tmp_path / "o.json", s2)
    _same(setup_to_dict(s), setup_to_dict(s2))
    _same(observations_to_dict(o, s), observations_to_dict(o2, s2))
    raw = json.loads((DATASETS / name / "observations.json").read_text())
    assert observations_to_dict(o, s) == raw  # degrees written back exactly as in the file


# --------------------------------------------------------------------------- valid inputs
def test_tiny_values(tmp_path):
    spath, opath = _files(tmp_path)
    s = load_setup(spath)
    o = load_observations(opath, s)
    arm = s.frame("arm").joint
    np.testing.assert_allclose(arm.axis, [0, 0, 1])
    assert arm.offset == pytest.approx(math.pi / 2) and arm.sigma == pytest.approx(
        math.radians(0.5))
    slide = s.frame("slide").joint
    np.testing.assert_allclose(slide.axis, [0.6, 0, 0.8])
    assert (slide.offset, slide.sigma, slide.scale) == (1.5, 0.1, "unknown")
    assert s.frame("cam2").joint.pose[:3, 3].tolist() == [1, 2, 3]
    np.testing.assert_array_equal(s.frame("tag").joint.pose, np.eye(4))
    assert s.frame("spin").joint.value == "unknown"
    assert s.camera("cam1").fix == ("s", "cx") == s.camera("cam3").fix
    assert s.camera("cam2").fix == ("s", "k3") and s.camera("cam2").model == "radial6"
    assert s.camera("cam1").model == "Cal3DS2" and s.source == str(spath)
    assert o.cameras["cam1"].initial == {"fx": 500.0, "fy": 501.0, "cx": 320.0}
    assert o.cameras["cam3"].initial is None and o.cameras["cam1"].image_size == (640, 480)
    c0, c1, c2 = o.configurations
    assert c0.measured["arm"] == pytest.approx(math.radians(30)) and c0.measured["slide"] == 5.0
    assert c1.measured["arm"] == pytest.approx(-math.pi / 4)
    assert c0.measured["hand"].shape == (4, 4) and c0.measured["hand"][0, 1] == -1.0
    assert c0.observations[0].image == "a.png" and c0.observations[1].image == ""
    assert c0.observations[0].initial_pose.shape == (4, 4)
    assert c0.observations[1].initial_pose is None
    assert c2.measured == {} and c2.observations == ()
    assert o.source == str(opath)


def test_tiny_round_trip(tmp_path):
    s = load_setup(_write_yaml(tmp_path, SETUP))
    o = load_observations(_write_json(tmp_path, OBS), s)
    write_setup(s, tmp_path / "out.yaml")
    write_observations(o, tmp_path / "out.json", s)
    s2 = load_setup(tmp_path / "out.yaml")
    o2 = load_observations(tmp_path / "out.json", s2)
    _same(setup_to_dict(s), setup_to_dict(s2))
    _same(observations_to_dict(o, s), observations_to_dict(o2, s2))
    assert s2.variants["loose"]["cam1"].axis.tolist() == [0.0, 1.0, 0.0]
    assert "&" not in (tmp_path / "out.yaml").read_text()  # never anchors
    # dicts are written as given
    write_setup(setup_to_dict(s2), tmp_path / "again.yaml")
    assert (tmp_path / "again.yaml").read_text() == (tmp_path / "out.yaml").read_text()


def test_variant_rerun(tmp_path):
    spath, opath = _files(tmp_path)
    s = load_setup(spath)
    o = load_observations(opath, s)
    check_consistency(s.with_variant("stiff"), o)
    loose = s.with_variant("loose")
    _expect(opath, "configurations[0].measured", "no measured value for frame 'cam1'",
            check_consistency, loose, o)
    # a value for a frame measured only in a variant is accepted under the base setup
    data = copy.deepcopy(OBS)
    for cfg in data["configurations"]:
        cfg.setdefault("measured", {})["cam1"] = 10.0
    opath = _write_json(tmp_path, data)
    o = load_observations(opath, s)
    check_consistency(loose, o)
    assert o.configurations[2].measured["cam1"] == pytest.approx(math.radians(10))


def test_load_with_variant_setup(tmp_path):
    spath, opath = _files(tmp_path)
    stiff = load_setup(spath).with_variant("stiff")
    _expect(opath, "configurations[0].measured.arm", "read the observations with the base setup",
            load_observations, opath, stiff)


def test_camera_and_target_in_world(tmp_path):
    data = copy.deepcopy(SETUP)
    data["cameras"][2]["frame"] = "world"
    data["targets"][1]["frame"] = "world"
    s = load_setup(_write_yaml(tmp_path, data))
    assert s.camera("cam2").frame == "world" and s.path_from_world("world") == []


def test_numeric_measured_needs_setup(tmp_path):
    _bad_obs(tmp_path, "configurations[0].measured.arm", "needs the setup", lambda d: None,
             setup=False)
    data = copy.deepcopy(OBS)
    for cfg in data["configurations"]:
        cfg["measured"] = {k: v for k, v in cfg.get("measured", {}).items() if k == "hand"}
    o = load_observations(_write_json(tmp_path, data))  # poses need no setup
    assert o.configurations[0].measured["hand"].shape == (4, 4)


# --------------------------------------------------------------------------- file-level errors
def test_malformed_yaml(tmp_path):
    path = tmp_path / "setup.yaml"
    path.write_text("format: slrigid-setup/1\nframes: [a, b\n")
    _expect(path, "", "invalid YAML at line 3", load_setup, path)


def test_malformed_json(tmp_path):
    path = tmp_path / "observations.json"
    path.write_text('{"format": "slrigid-observations/1",\n "cameras": {,}}')
    _expect(path, "", "invalid JSON at line 2, column 14", load_observations, path)


@pytest.mark.parametrize(
    ("content", "fragment"),
    [(b"", "got an empty file"), (b"- 1\n- 2\n", "got a list of 2 items"),
     (b"name: \xff\xfe\n", "expected UTF-8 text"),
     (b"format: slrigid-setup/1\n---\nformat: x\n", "expected a single document"),
     (b"name: a\x00b\n", "unacceptable character #x0000")],
)
def test_bad_yaml_file(tmp_path, content, fragment):
    path = tmp_path / "setup.yaml"
    path.write_bytes(content)
    _expect(path, "", fragment, load_setup, path)


def test_unreadable_files(tmp_path, monkeypatch):
    missing = tmp_path / "nope.yaml"
    _expect(missing, "", "no such file", load_setup, missing)
    _expect(tmp_path, "", "is a directory", load_observations, tmp_path)
    monkeypatch.setattr(readers, "MAX_OBSERVATIONS_BYTES", 100)
    path = _write_json(tmp_path, OBS)
    _expect(path, "", "larger than the limit of 100 bytes", load_observations, path)


def test_wrong_format_tag_setup(tmp_path):
    _bad_setup(tmp_path, "format", "expected 'slrigid-setup/1', got string 'slrigid-setup/2'",
               lambda d: d.update(format="slrigid-setup/2"))
    _bad_setup(tmp_path, "format", "looks like the other file",
               lambda d: d.update(format="slrigid-observations/1"))
    _bad_setup(tmp_path, "", "missing required key 'format'", lambda d: d.pop("format"))


def test_wrong_format_tag_observations(tmp_path):
    _bad_obs(tmp_path, "format", "expected 'slrigid-observations/1', got number 1",
             lambda d: d.update(format=1))


def test_unknown_top_level_keys(tmp_path):
    _bad_setup(tmp_path, "colour", "unknown key 'colour' (allowed: format, name",
               lambda d: d.update(colour="red"))
    _bad_obs(tmp_path, "extra", "unknown key 'extra'", lambda d: d.update(extra=1))
    _bad_setup(tmp_path, "", "missing required key 'targets'", lambda d: d.pop("targets"))


def test_duplicate_yaml_key(tmp_path):
    data = copy.deepcopy(SETUP)
    data["frames"][1] = {"name": "cam1", "parent": "arm", "DUPKEY": "world", "joint": "rigid"}
    path = tmp_path / "setup.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False).replace("DUPKEY:", "parent:"))
    _expect(path, "frames[1].parent", "duplicate key 'parent'", load_setup, path)
    path.write_text("format: slrigid-setup/1\nname: a\nname: b\n")
    _expect(path, "name", "duplicate key 'name' (lines 2 and 3)", load_setup, path)


def test_duplicate_json_key(tmp_path):
    data = copy.deepcopy(OBS)
    data["configurations"][1] = {"DUPKEY": "c9", **data["configurations"][1]}
    path = tmp_path / "observations.json"
    path.write_text(json.dumps(data).replace('"DUPKEY"', '"id"'))
    _expect(path, "configurations[1].id", "duplicate key 'id'", load_observations, path)


def test_yaml_alias(tmp_path):
    data = copy.deepcopy(SETUP)
    data["cameras"][1]["image_size"] = data["cameras"][0]["image_size"]  # dumped as &id001/*id001
    path = _write_yaml(tmp_path, data)
    assert "*id001" in path.read_text()
    _expect(path, "cameras[0].image_size", "YAML anchors are not allowed", load_setup, path)
    path.write_text("format: slrigid-setup/1\nname: *x\n")
    _expect(path, "name", "YAML aliases are not allowed", load_setup, path)
    bomb = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{c}: &{c} [*{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}]\n"
        for p, c in zip("abcdefgh", "bcdefghi", strict=True))
    path.write_text(bomb)
    _expect(path, "a", "YAML anchors are not allowed", load_setup, path)
    path.write_text("format: slrigid-setup/1\n<<: {name: x}\n")
    _expect(path, "", "merge keys", load_setup, path)


# --------------------------------------------------------------------------- frames and joints
@pytest.mark.parametrize(
    ("joint", "key", "fragment"),
    [("hinge", "frames[1].joint", "unknown joint type 'hinge'"),
     ({"type": "hinge"}, "frames[1].joint.type", "unknown joint type string 'hinge'"),
     ("revolute", "frames[1].joint", "a revolute joint needs a mapping"),
     ({"axis": [0, 0, 1]}, "frames[1].joint", "missing required key 'type'"),
     ({"type": "rigid", "axis": [0, 0, 1]}, "frames[1].joint.axis", "only revolute and"),
     ({"type": "revolute", "axis": [0, 0, 1]}, "frames[1].joint", "missing required key 'angle'"),
     ({"type": "revolute", "axis": [1, 0, 0], "position": "measured"},
      "frames[1].joint.position", "revolute joints use 'angle'"),
     ({"type": "revolute", "axis": [1, 0, 0], "angle": "known"}, "frames[1].joint.angle",
      "expected one of measured, unknown, got string 'known'"),
     ({"type": "revolute", "axis": [1, 0, 0], "angle": "unknown", "sigma_deg": 1},
      "frames[1].joint.sigma_deg", "only allowed with angle: measured"),
     ({"type": "prismatic", "axis": [1, 0, 0], "position": "measured", "sigma": 0},
      "frames[1].joint.sigma", "expected a positive number, got 0.0"),
     ({"type": "prismatic", "axis": [1, 0, 0], "position": "measured", "scale": "maybe"},
      "frames[1].joint.scale", "expected one of known, unknown"),
     ({"type": "fixed", "R": RZ90}, "frames[1].joint.R", "write the pose as pose: {R, t}"),
     ({"type": "fixed", "pose": {"R": RZ90}}, "frames[1].joint.pose", "missing required key 't'"),
     (None, "frames[1].joint", "got null")],
)
def test_bad_joint(tmp_path, joint, key, fragment):
    _bad_setup(tmp_path, key, fragment, lambda d: d["frames"][1].update(joint=joint))


def test_duplicate_frame_name(tmp_path):
    _bad_setup(tmp_path, "frames[4].name",
               "duplicate frame name 'arm' (already declared at frames[0])",
               lambda d: d["frames"][4].update(name="arm"), error=KinematicTreeError)
    _bad_setup(tmp_path, "frames[0].name", "'world' is the implicit root",
               lambda d: d["frames"][0].update(name="world"))


def test_unknown_parent(tmp_path):
    _bad_setup(tmp_path, "frames[1].parent", "unknown parent 'nowhere' (expected 'world' or",
               lambda d: d["frames"][1].update(parent="nowhere"), error=KinematicTreeError)


def test_cycle(tmp_path):
    _bad_setup(tmp_path, "frames[0].parent", "cycle arm -> cam1 -> arm",
               lambda d: d["frames"][0].update(parent="cam1"), error=KinematicTreeError)
    _bad_setup(tmp_path, "frames[1].parent", "frame 'cam1' is its own parent",
               lambda d: d["frames"][1].update(parent="cam1"), error=KinematicTreeError)


def test_second_root(tmp_path):
    def detached(d):
        d["frames"][:0] = [{"name": "orphan", "parent": "loop1", "joint": "rigid"},
                           {"name": "loop1", "parent": "loop2", "joint": "rigid"},
                           {"name": "loop2", "parent": "loop1", "joint": "rigid"}]

    err = _bad_setup(tmp_path, "frames[0].parent", "frame 'orphan' never reaches 'world'",
                     detached, error=KinematicTreeError)
    assert "loop1 -> loop2 -> loop1" in str(err)
    _bad_setup(tmp_path, "frames[5].parent", "expected a parent frame name",
               lambda d: d["frames"][5].update(parent=None), error=KinematicTreeError)


@pytest.mark.parametrize(
    ("R", "fragment"),
    [([[1, 0, 0], [0, 2, 0], [0, 0, 1]], "max |R R^T - I| = 3"),
     ([[1, 0, 0], [0, 1, 0], [0, 0, -1]], "det -1 (a reflection)"),
     ([[1, 0, 0], [0, 1, 0]], "expected 3 rows of 3 numbers, got 2 rows")],
)
def test_non_rotation(tmp_path, R, fragment):
    _bad_setup(tmp_path, "frames[2].joint.pose.R", fragment,
               lambda d: d["frames"][2]["joint"]["pose"].update(R=R))
    _bad_obs(tmp_path, "configurations[0].observations[0].initial_pose.R", fragment,
             lambda d: d["configurations"][0]["observations"][0]["initial_pose"].update(R=R))


def test_rotation_tolerance(tmp_path):
    data = copy.deepcopy(SETUP)
    data["frames"][2]["joint"]["pose"]["R"] = [[1 + 4e-7, 0, 0], [0, 1, 0], [0, 0, 1]]
    load_setup(_write_yaml(tmp_path, data))


def test_zero_axis(tmp_path):
    _bad_setup(tmp_path, "frames[0].joint.axis", "expected a non-zero axis, got [0.0, 0.0, 0.0]",
               lambda d: d["frames"][0]["joint"].update(axis=[0, 0, 0]))


# --------------------------------------------------------------------------- cameras, targets
def test_bad_fix_name(tmp_path):
    _bad_setup(tmp_path, "cameras[0].fix[1]", "unknown parameter 'k3' for model Cal3DS2",
               lambda d: d["cameras"][0].update(fix=["s", "k3"]))
    _bad_setup(tmp_path, "cameras[0].fix[1]", "parameter 'cx' is listed twice",
               lambda d: d["cameras"][0].update(fix=["cx", "u0"]))


def test_group_mismatch(tmp_path):
    _bad_setup(tmp_path, "cameras[1].model",
               "shares intrinsics group 'pair' with camera 'cam1', so expected model Cal3DS2, "
               "got radial6", lambda d: d["cameras"][1].update(model="radial6", fix=["s"]))
    _bad_setup(tmp_path, "cameras[1].image_size", "expected image_size [640, 480]",
               lambda d: d["cameras"][1].update(image_size=[480, 640]))
    _bad_setup(tmp_path, "cameras[1].fix", "expected fix ['s', 'cx']",
               lambda d: d["cameras"][1].update(fix=["s"]))
    _bad_setup(tmp_path, "cameras[0].intrinsics", "has the name of camera 'cam2'",
               lambda d: [c.update(intrinsics="cam2") for c in d["cameras"][:2]])


@pytest.mark.parametrize(
    ("change", "key", "fragment"),
    [({"model": "pinhole"}, "cameras[2].model", "expected one of Cal3DS2, radial6"),
     ({"frame": "nowhere"}, "cameras[2].frame", "unknown frame 'nowhere'"),
     ({"name": "cam1"}, "cameras[2].name", "duplicate camera name 'cam1'"),
     ({"image_size": [800]}, "cameras[2].image_size", "expected 2 positive integers"),
     ({"image_size": [800, 0]}, "cameras[2].image_size", "got [number 800, number 0]"),
     ({"image_size": [800.0, 600]}, "cameras[2].image_size", "expected 2 positive integers"),
     ({"lens": "wide"}, "cameras[2].lens", "unknown key 'lens'")],
)
def test_bad_camera(tmp_path, change, key, fragment):
    _bad_setup(tmp_path, key, fragment, lambda d: d["cameras"][2].update(change))


def test_bad_target(tmp_path):
    _bad_setup(tmp_path, "targets[1].frame", "unknown frame 'floor'",
               lambda d: d["targets"][1].update(frame="floor"))
    _bad_setup(tmp_path, "targets[1].name", "duplicate target name 'board'",
               lambda d: d["targets"][1].update(name="board"))
    _bad_setup(tmp_path, "targets[0].name", "quote names such as yes",
               lambda d: d["targets"][0].update(name=True))


def test_variant_errors(tmp_path):
    _bad_setup(tmp_path, "variants.stiff.nowhere", "unknown frame 'nowhere'",
               lambda d: d["variants"]["stiff"].update(nowhere="fixed"))
    _bad_setup(tmp_path, "variants.base", "'base' names the setup without variants",
               lambda d: d["variants"].update(base={"arm": "fixed"}))
    _bad_setup(tmp_path, "variants.stiff.arm.type", "unknown joint type",
               lambda d: d["variants"]["stiff"].update(arm={"type": "welded"}))
    _bad_setup(tmp_path, "variants", "expected a mapping, got null",
               lambda d: d.update(variants=None))


# --------------------------------------------------------------------------- numbers
@pytest.mark.parametrize(
    ("mutate", "key"),
    [(lambda d: d["frames"][0]["joint"].update(axis=[0, 0, True]), "frames[0].joint.axis[2]"),
     (lambda d: d["frames"][0]["joint"].update(offset=False), "frames[0].joint.offset"),
     (lambda d: d["frames"][2]["joint"]["pose"].update(t=[1, "2", 3]),
      "frames[2].joint.pose.t[1]")],
)
def test_bool_or_string_for_number_setup(tmp_path, mutate, key):
    _bad_setup(tmp_path, key, "expected a finite number, got", mutate)


@pytest.mark.parametrize(
    ("mutate", "key"),
    [(lambda d: d["configurations"][0]["observations"][0]["image_points"][1].__setitem__(0, True),
      "configurations[0].observations[0].image_points[1][0]"),
     (lambda d: d["cameras"]["cam1"]["initial"].update(fx=True), "cameras.cam1.initial.fx"),
     (lambda d: d["configurations"][0]["measured"].update(slide=False),
      "configurations[0].measured.slide")],
)
def test_bool_for_number_observations(tmp_path, mutate, key):
    _bad_obs(tmp_path, key, "got boolean", mutate)


@pytest.mark.parametrize(
    ("literal", "key"),
    [("NaN", "configurations[1].observations[0].image_points[2][1]"),
     ("Infinity", "configurations[1].observations[0].image_points[2][1]"),
     ("-Infinity", "configurations[1].observations[0].image_points[2][1]"),
     ("1e400", "configurations[1].observations[0].image_points[2][1]")],
)
def test_nan_and_infinity_json(tmp_path, literal, key):
    data = copy.deepcopy(OBS)
    data["configurations"][1]["observations"][0]["image_points"][2][1] = 123456.5
    spath, opath = _files(tmp_path, obs=data)
    opath.write_text(opath.read_text().replace("123456.5", literal))
    _expect(opath, key, "expected a finite number, got", load_observations, opath,
            load_setup(spath))


def test_nan_and_infinity_elsewhere(tmp_path):
    spath, opath = _files(tmp_path)
    opath.write_text(opath.read_text().replace('"fx": 500.0', '"fx": NaN'))
    _expect(opath, "cameras.cam1.initial.fx", "NaN and Infinity are not JSON numbers",
            load_observations, opath)
    spath.write_text(spath.read_text().replace("offset: 90", "offset: .inf"))
    _expect(spath, "frames[0].joint.offset", "expected a finite number, got inf", load_setup,
            spath)
    _bad_setup(tmp_path, "frames[3].joint.axis[0]", "got nan",
               lambda d: d["frames"][3]["joint"].update(axis=[float("nan"), 0, 1]))
    _bad_setup(tmp_path, "frames[3].joint.offset", "got a too large number 1000",
               lambda d: d["frames"][3]["joint"].update(offset=10**400))


# --------------------------------------------------------------------------- observations
def test_camera_in_no_observation(tmp_path):
    def drop_cam2(d):
        for cfg in d["configurations"]:
            cfg["observations"] = [o for o in cfg["observations"] if o["camera"] != "cam2"]

    _bad_obs(tmp_path, "configurations", "camera 'cam2' of", drop_cam2)
    def drop_cam3_entry(d):
        d["cameras"].pop("cam3")
        d["configurations"][1]["observations"].pop(0)

    _bad_obs(tmp_path, "cameras", "camera 'cam3' of", drop_cam3_entry)
    _bad_obs(tmp_path, "configurations[1].observations[0].camera",
             "camera 'cam3' is not listed under 'cameras'", lambda d: d["cameras"].pop("cam3"))


def test_unknown_camera_or_target(tmp_path):
    _bad_obs(tmp_path, "configurations[0].observations[1].camera",
             "camera 'ghost' is not listed under 'cameras'",
             lambda d: d["configurations"][0]["observations"][1].update(camera="ghost"))
    _bad_obs(tmp_path, "configurations[0].observations[1].target", "target 'ghost' is not in",
             lambda d: d["configurations"][0]["observations"][1].update(target="ghost"))
    _bad_obs(tmp_path, "cameras.ghost", "camera 'ghost' is not in",
             lambda d: d["cameras"].update(ghost={"image_size": [1, 1]}))


def test_camera_entry_mismatch(tmp_path):
    _bad_obs(tmp_path, "cameras.cam2.image_size", "expected [800, 600] as in",
             lambda d: d["cameras"]["cam2"].update(image_size=[600, 800]))
    _bad_obs(tmp_path, "cameras.cam1.initial.k3", "'k3' is not a parameter of model Cal3DS2",
             lambda d: d["cameras"]["cam1"]["initial"].update(k3=0.0))
    _bad_obs(tmp_path, "cameras.cam1.initial.cx", "parameter 'cx' is given twice",
             lambda d: d["cameras"]["cam1"]["initial"].update(cx=1.0))
    _bad_obs(tmp_path, "cameras.cam1.initial.focal", "unknown camera parameter 'focal'",
             lambda d: d["cameras"]["cam1"]["initial"].update(focal=1.0))


def test_mismatched_point_counts(tmp_path):
    _bad_obs(tmp_path, "configurations[1].observations[2].target_points",
             "expected 4 points (one per image point), got 3",
             lambda d: d["configurations"][1]["observations"][2]["target_points"].pop())


@pytest.mark.parametrize(
    ("field", "value", "key", "fragment"),
    [("image_points", [[1.0, 2.0], [1.0, 2.0, 3.0]], "image_points[1]",
      "expected 2 numbers, got a list of 3"),
     ("target_points", [[1.0, 2.0]], "target_points[0]", "expected 3 numbers, got a list of 2"),
     ("image_points", [], "image_points", "expected at least 1 point"),
     ("image_points", {"u": 1}, "image_points", "expected a list of [2 numbers], got a mapping"),
     ("target_points", [1, 2, 3], "target_points[0]", "expected 3 numbers, got number 1"),
     ("image", 7, "image", "expected a string, got number 7")],
)
def test_wrong_shapes(tmp_path, field, value, key, fragment):
    _bad_obs(tmp_path, f"configurations[0].observations[1].{key}", fragment,
             lambda d: d["configurations"][0]["observations"][1].update({field: value}))


def test_missing_measured_value(tmp_path):
    err = _bad_obs(tmp_path, "configurations[1].measured", "configuration 'c1' has no measured "
                   "value for frame 'hand'",
                   lambda d: d["configurations"][1]["measured"].pop("hand"))
    assert "target 'tag'" in str(err)
    # a measured frame on no observed path needs no value: in c0 only cam1/board goes through
    # slide, so dropping that observation makes the value unnecessary
    data = copy.deepcopy(OBS)
    data["configurations"][0]["measured"].pop("slide")
    data["configurations"][0]["observations"].pop(0)
    spath, opath = _files(tmp_path, obs=data)
    load_observations(opath, load_setup(spath))


@pytest.mark.parametrize(
    ("frame", "value", "fragment"),
    [("board", 3.0, "frame 'board' has a rigid joint, which takes no measured value"),
     ("spin", 3.0, "revolute (angle: unknown) joint, which takes no measured value"),
     ("nowhere", 3.0, "no frame 'nowhere' in"),
     ("hand", 3.0, "expected a pose {R, t}, got a number"),
     ("arm", POSE, "expected a number (degrees for revolute, length for prismatic), got a pose"),
     ("arm", "30", "expected a number (degrees or length) or a pose {R, t}, got string")],
)
def test_measured_for_non_measured_frame(tmp_path, frame, value, fragment):
    _bad_obs(tmp_path, f"configurations[0].measured.{frame}", fragment,
             lambda d: d["configurations"][0]["measured"].update({frame: value}))


def test_configuration_errors(tmp_path):
    _bad_obs(tmp_path, "configurations[1].id", "duplicate configuration id 'c0'",
             lambda d: d["configurations"][1].update(id="c0"))
    _bad_obs(tmp_path, "configurations[2].id", "expected a configuration id (a non-empty",
             lambda d: d["configurations"][2].update(id=""))
    _bad_obs(tmp_path, "configurations[2]", "missing required key 'observations'",
             lambda d: d["configurations"][2].pop("observations"))
    _bad_obs(tmp_path, "configurations[1].observations[2]",
             "camera 'cam1' sees target 'tag' twice in configuration 'c1'",
             lambda d: d["configurations"][1]["observations"][2].update(camera="cam1",
                                                                        target="tag"))


def test_check_consistency_alone(tmp_path):
    spath, opath = _files(tmp_path)
    s = load_setup(spath)
    o = load_observations(opath, s)
    check_consistency(s, o)
    s2 = dataclasses.replace(s, cameras=s.cameras[1:])
    o2 = dataclasses.replace(o, cameras={k: v for k, v in o.cameras.items() if k != "cam1"})
    _expect(opath, "configurations[0].observations[0].camera", "camera 'cam1' is not in",
            check_consistency, s2, o2)
    o3 = dataclasses.replace(o, configurations=o.configurations[:1])  # cam3 only in c1
    _expect(opath, "configurations", "camera 'cam3' of", check_consistency, s, o3)
    c0 = dataclasses.replace(o.configurations[0], measured={**o.configurations[0].measured,
                                                            "arm": math.nan})
    o4 = dataclasses.replace(o, configurations=(c0,) + o.configurations[1:])
    _expect(opath, "configurations[0].measured.arm", "expected finite values", check_consistency,
            s, o4)


def test_writer_needs_setup_for_numbers(tmp_path):
    s = load_setup(_write_yaml(tmp_path, SETUP))
    o = load_observations(_write_json(tmp_path, OBS), s)
    with pytest.raises(ConfigError, match="no setup was given"):
        observations_to_dict(o)

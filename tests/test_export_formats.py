"""slrigid export --format mrcal | ros | colmap: read back into slrigid's model (1e-9), mrcal's
own reader where mrcal is installed (1e-6 px), ROS stereo rectification, refusals."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

import slrigid
from slrigid.analysis.uncertainty import calibration_dict
from slrigid.cli import main
from slrigid.factors.lens import get_model
from slrigid.geometry import inv_T, so3_exp
from slrigid.io.export import build_export, load_calibration, parse_mrcal_model

DATA = Path(__file__).resolve().parents[1] / "data"
SYSTEM_PYTHON = "/usr/bin/python3"


def _solve(rig, folder):
    setup = slrigid.load_setup(DATA / rig / "setup.yaml")
    result = slrigid.calibrate(setup, slrigid.load_observations(
        DATA / rig / "observations.json", setup))
    cal = calibration_dict(result)
    cal["inputs"] = {"setup": str(DATA / rig / "setup.yaml")}  # for the fixed joints
    (folder / "calibration.json").write_text(json.dumps(cal))
    return folder


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    """calibration.json of data/stereo_pair (1 pair) and data/ladybug (5 cameras, 10 pairs)."""
    return {rig: _solve(rig, tmp_path_factory.mktemp(rig)) for rig in ("stereo_pair", "ladybug")}


def _copy(src, tmp_path, name="o"):
    shutil.copytree(src, tmp_path / name)
    return tmp_path / name


def _with_model(src, tmp_path, model, extra):
    """calibration.json with every camera's model replaced (intrinsics kept, ``extra`` added,
    Cal3DS2's p1, p2 dropped when the model has none)."""
    out = _copy(src, tmp_path, model)
    cal = json.loads((out / "calibration.json").read_text())
    for c in cal["cameras"].values():
        c["model"] = model
        intr = {k: c["intrinsics"][k] for k in ("fx", "fy", "s", "cx", "cy", "k1", "k2")}
        if model in ("Cal3Unified",):
            intr.update(p1=c["intrinsics"]["p1"], p2=c["intrinsics"]["p2"])
        intr.update(extra)
        c["intrinsics"] = intr
    (out / "calibration.json").write_text(json.dumps(cal))
    return out


def _params(cal, name):
    c = cal["cameras"][name]
    model = c["model"]
    from slrigid.model.setup import MODEL_PARAMS

    return model, np.array([c["intrinsics"][k] for k in MODEL_PARAMS[model]])


def _points(model, params, size, n=1000, seed=0):
    """n camera-frame points whose images spread over the whole image (pinhole inverse of
    uniform pixels, depths 0.5 to 20)."""
    rng = np.random.default_rng(seed)
    fx, fy, _, cx, cy = params[:5]
    u = rng.uniform(0, size[0] - 1, n)
    v = rng.uniform(0, size[1] - 1, n)
    z = rng.uniform(0.5, 20.0, n)
    return np.column_stack([(u - cx) / fx * z, (v - cy) / fy * z, z])


def _project(model, params, pc):
    return get_model(model).project(np.asarray(params, float), pc, want_jac=False)[0]


# ----------------------------------------------------------------------------- mrcal
def _mrcal_to_slrigid(d):
    """A read-back .cameramodel as slrigid parameters (the inverse of the export's map)."""
    fx, fy, cx, cy, *dist = d["intrinsics"]
    if d["lensmodel"] == "LENSMODEL_OPENCV4":
        return "Cal3DS2", np.array([fx, fy, 0.0, cx, cy, *dist])
    assert d["lensmodel"] == "LENSMODEL_OPENCV5"
    k1, k2, p1, p2, k3 = dist
    assert p1 == p2 == 0.0
    return "radial6", np.array([fx, fy, 0.0, cx, cy, k1, k2, k3, 0.0, 0.0, 0.0])


def _check_mrcal_round_trip(outdir):
    cal = load_calibration(outdir / "calibration.json")
    ex = build_export(cal, slrigid.load_setup(cal["inputs"]["setup"]))
    worst = worst_T = 0.0
    for g in ex.groups.values():
        for n in g:
            d = parse_mrcal_model((outdir / "mrcal" / f"{n}.cameramodel").read_text())
            model, params = _params(cal, n)
            back_model, back = _mrcal_to_slrigid(d)
            assert back_model == model and tuple(d["imagersize"]) == tuple(
                cal["cameras"][n]["image_size"])
            pc = _points(model, params, d["imagersize"])
            worst = max(worst, np.max(np.abs(_project(model, params, pc)
                                             - _project(model, back, pc))))
            r, t = np.array(d["extrinsics"][:3]), np.array(d["extrinsics"][3:])
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = so3_exp(r), t
            want = inv_T(ex.root_T[n]) @ ex.root_T[g[0]]  # camera_T_reference
            worst_T = max(worst_T, np.max(np.abs(T - want)))
    return worst, worst_T


@pytest.mark.parametrize("rig", ["stereo_pair", "ladybug"])
def test_mrcal_round_trip(solved, tmp_path, rig, capsys):
    out = _copy(solved[rig], tmp_path)
    assert main(["export", str(out), "--format", "mrcal"]) == 0, capsys.readouterr().err
    px, pose = _check_mrcal_round_trip(out)
    print(f"{rig}: mrcal read back, max projection difference {px:.1e} px, pose {pose:.1e}")
    assert px < 1e-9 and pose < 1e-9


def test_mrcal_radial6_is_opencv5(solved, tmp_path, capsys):
    out = _with_model(solved["stereo_pair"], tmp_path, "radial6",
                      {"k3": 0.37, "k4": 0.0, "k5": 0.0, "k6": 0.0})
    assert main(["export", str(out), "--format", "mrcal"]) == 0, capsys.readouterr().err
    d = parse_mrcal_model((out / "mrcal" / "camera1.cameramodel").read_text())
    assert d["lensmodel"] == "LENSMODEL_OPENCV5" and d["intrinsics"][-1] == 0.37
    px, pose = _check_mrcal_round_trip(out)
    assert px < 1e-9 and pose < 1e-9


MRCAL_CHECK = r"""
import json, sys
import numpy as np
import mrcal
out = {}
for path in sys.argv[1:]:
    m = mrcal.cameramodel(path)
    lens, intr = m.intrinsics()
    pts = np.load(path + ".pts.npy")
    out[path] = {"uv": mrcal.project(pts, lens, intr).tolist(),
                 "Rt": m.extrinsics_Rt_fromref().tolist(), "lens": lens,
                 "size": [int(x) for x in m.imagersize()]}
json.dump(out, sys.stdout)
"""


def _mrcal_available():
    if not os.path.exists(SYSTEM_PYTHON):
        return False
    r = subprocess.run([SYSTEM_PYTHON, "-c", "import mrcal"], capture_output=True)
    return r.returncode == 0


@pytest.mark.skipif(not _mrcal_available(), reason="mrcal is not installed for "
                    f"{SYSTEM_PYTHON} (apt-get install mrcal python3-mrcal)")
@pytest.mark.parametrize("variant", ["stereo_pair", "ladybug", "radial6"])
def test_mrcal_reads_every_exported_model(solved, tmp_path, variant, capsys):
    """Acceptance (issue 19, 3): mrcal's own reader loads every camera; its projection of
    1000 points spread over the image agrees with slrigid's to 1e-6 px; its extrinsics are
    camera_T_reference."""
    if variant == "radial6":
        out = _with_model(solved["stereo_pair"], tmp_path, "radial6",
                          {"k3": -0.8, "k4": 0.0, "k5": 0.0, "k6": 0.0})
    else:
        out = _copy(solved[variant], tmp_path)
    assert main(["export", str(out), "--format", "mrcal"]) == 0, capsys.readouterr().err
    cal = load_calibration(out / "calibration.json")
    ex = build_export(cal, slrigid.load_setup(cal["inputs"]["setup"]))
    paths, want = [], {}
    for i, n in enumerate(ex.cameras):
        path = str(out / "mrcal" / f"{n}.cameramodel")
        model, params = _params(cal, n)
        pc = _points(model, params, cal["cameras"][n]["image_size"], seed=i)
        np.save(path + ".pts.npy", pc)
        ref = next(g[0] for g in ex.groups.values() if n in g)
        want[path] = (_project(model, params, pc), inv_T(ex.root_T[n]) @ ex.root_T[ref])
        paths.append(path)
    r = subprocess.run([SYSTEM_PYTHON, "-c", MRCAL_CHECK, *paths], capture_output=True,
                       text=True, env={"PATH": "/usr/bin:/bin", "OPENBLAS_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    worst = 0.0
    for path, (uv, T) in want.items():
        assert np.isfinite(np.array(got[path]["uv"])).all()
        worst = max(worst, float(np.max(np.abs(np.array(got[path]["uv"]) - uv))))
        Rt = np.array(got[path]["Rt"])  # mrcal's Rt: R (3x3) stacked on t
        assert np.allclose(Rt[:3], T[:3, :3], atol=1e-12)
        assert np.allclose(Rt[3], T[:3, 3], atol=1e-9 * max(1.0, np.abs(T[:3, 3]).max()))
    print(f"{variant}: mrcal projected {1000 * len(paths)} points of {len(paths)} cameras; "
          f"max |mrcal - slrigid| = {worst:.2e} px")
    assert worst < 1e-6


@pytest.mark.parametrize("model, extra, words", [
    ("Cal3Fisheye", {"k3": 0.0, "k4": 0.0}, "Kannala-Brandt"),
    ("Cal3Unified", {"xi": 0.1}, "unified (Mei)"),
    ("radial6", {"k3": 0.0, "k4": 0.01, "k5": 0.0, "k6": 0.0}, "radial6 with k4 = 0.01"),
])
def test_mrcal_refuses_models_it_has_not(solved, tmp_path, model, extra, words, capsys):
    out = _with_model(solved["stereo_pair"], tmp_path, model, extra)
    assert main(["export", str(out), "--format", "mrcal"]) == 2
    err = capsys.readouterr().err
    assert "camera 'camera1'" in err and words in err and "Traceback" not in err
    assert not (out / "mrcal").exists()


def test_skew_is_refused_by_mrcal_ros_and_colmap(solved, tmp_path, capsys):
    out = _copy(solved["stereo_pair"], tmp_path)
    cal = json.loads((out / "calibration.json").read_text())
    cal["cameras"]["camera2"]["intrinsics"]["s"] = 1.5
    (out / "calibration.json").write_text(json.dumps(cal))
    for fmt, tool in (("mrcal", "mrcal"), ("ros", "ROS"), ("colmap", "COLMAP")):
        assert main(["export", str(out), "--format", fmt]) == 2
        err = capsys.readouterr().err
        assert "camera 'camera2'" in err and f"{tool}'s camera models have no skew" in err


# ------------------------------------------------------------------------------- ROS
def _ros(path):
    d = yaml.safe_load(Path(path).read_text())
    m = {k: np.array(d[k]["data"]).reshape(d[k]["rows"], d[k]["cols"])
         for k in ("camera_matrix", "distortion_coefficients", "rectification_matrix",
                   "projection_matrix")}
    return d, m


@pytest.mark.parametrize("rig", ["stereo_pair", "ladybug"])
def test_ros_camera_info_round_trip(solved, tmp_path, rig, capsys):
    """ROS for Cal3DS2: plumb_bob; K and D read back give slrigid's projection to 1e-9 px,
    through slrigid's model and through cv2.projectPoints (ROS's image_geometry is OpenCV)."""
    out = _copy(solved[rig], tmp_path)
    assert main(["export", str(out), "--format", "ros"]) == 0, capsys.readouterr().err
    cal = load_calibration(out / "calibration.json")
    worst = 0.0
    for n in cal["cameras"]:
        d, m = _ros(out / "ros" / f"{n}.yaml")
        assert d["distortion_model"] == "plumb_bob" and d["camera_name"] == n
        assert [d["image_width"], d["image_height"]] == cal["cameras"][n]["image_size"]
        assert np.array_equal(m["rectification_matrix"], np.eye(3))
        assert np.array_equal(m["projection_matrix"][:, :3], m["camera_matrix"])
        model, params = _params(cal, n)
        K, D = m["camera_matrix"], m["distortion_coefficients"].ravel()
        assert D[4] == 0.0
        back = np.array([K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2], *D[:4]])
        pc = _points(model, params, d and cal["cameras"][n]["image_size"])
        uv = _project(model, params, pc)
        cv_uv = cv2.projectPoints(pc, np.zeros(3), np.zeros(3), K, D)[0].reshape(-1, 2)
        worst = max(worst, np.max(np.abs(_project(model, back, pc) - uv)),
                    np.max(np.abs(cv_uv - uv)))
    print(f"{rig}: ROS camera_info read back, max projection difference {worst:.1e} px")
    assert worst < 1e-9


def test_ros_stereo_rectification(solved, tmp_path, capsys):
    """The pair's R, P: a point seen by both cameras lands on one rectified row, and the
    baseline in P2 is |T| (ROS: P2[0, 3] = -fx' B)."""
    out = _copy(solved["stereo_pair"], tmp_path)
    assert main(["export", str(out), "--format", "ros"]) == 0, capsys.readouterr().err
    cal = load_calibration(out / "calibration.json")
    ex = build_export(cal, slrigid.load_setup(cal["inputs"]["setup"]))
    T = ex.c2_T_c1("camera1", "camera2")
    (_, left), (_, right) = (_ros(out / "ros" / "camera1-camera2" / f) for f in
                             ("left.yaml", "right.yaml"))
    R1, R2 = left["rectification_matrix"], right["rectification_matrix"]
    # rectified frames share their orientation: R2 (c2_R_c1) R1^T = I
    assert np.allclose(R2 @ T[:3, :3] @ R1.T, np.eye(3), atol=1e-9)
    P1, P2 = left["projection_matrix"], right["projection_matrix"]
    assert np.isclose(-P2[0, 3] / P2[0, 0], np.linalg.norm(T[:3, 3]), rtol=1e-9)
    m1, p1 = _params(cal, "camera1")
    m2, p2 = _params(cal, "camera2")
    rng = np.random.default_rng(1)
    pc1 = np.column_stack([rng.uniform(-3, 3, 200), rng.uniform(-2, 2, 200),
                           rng.uniform(40, 80, 200)])
    uv1 = _project(m1, p1, pc1)
    uv2 = _project(m2, p2, pc1 @ T[:3, :3].T + T[:3, 3])
    r1 = cv2.undistortPoints(uv1.reshape(-1, 1, 2), left["camera_matrix"],
                             left["distortion_coefficients"], R=R1, P=P1,
                             criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100,
                                       1e-14)).reshape(-1, 2)
    r2 = cv2.undistortPoints(uv2.reshape(-1, 1, 2), right["camera_matrix"],
                             right["distortion_coefficients"], R=R2, P=P2,
                             criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100,
                                       1e-14)).reshape(-1, 2)
    rows = np.max(np.abs(r1[:, 1] - r2[:, 1]))
    # depth from disparity: Z = -P2[0, 3] / (u1 - u2)
    z = -P2[0, 3] / (r1[:, 0] - r2[:, 0])
    depth = np.max(np.abs(z - (pc1 @ R1.T)[:, 2]) / z)
    print(f"ROS stereo: rectified rows differ by <= {rows:.1e} px; depth from disparity "
          f"relative error <= {depth:.1e}")
    assert rows < 1e-6 and depth < 1e-6


# ---------------------------------------------------------------------------- COLMAP
def _colmap(path):
    rows = [line.split() for line in Path(path).read_text().splitlines()
            if line and not line.startswith("#")]
    return {int(r[0]): (r[1], int(r[2]), int(r[3]), np.array([float(x) for x in r[4:]]))
            for r in rows}


def _colmap_opencv_project(params, pc):
    """COLMAP's OpenCVCameraModel::ImgFromCam (pixel origin at the image corner)."""
    fx, fy, cx, cy, k1, k2, p1, p2 = params
    x, y = pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2]
    r2 = x * x + y * y
    radial = k1 * r2 + k2 * r2 * r2
    dx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    dy = y * radial + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
    return np.column_stack([fx * (x + dx) + cx, fy * (y + dy) + cy])


def _colmap_fisheye_project(params, pc):
    """COLMAP's OpenCVFisheyeCameraModel::ImgFromCam."""
    fx, fy, cx, cy, k1, k2, k3, k4 = params
    x, y = pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2]
    r = np.hypot(x, y)
    th = np.arctan(r)
    thd = th * (1 + k1 * th**2 + k2 * th**4 + k3 * th**6 + k4 * th**8)
    s = np.where(r > 0, thd / np.where(r > 0, r, 1), 1.0)
    return np.column_stack([fx * x * s + cx, fy * y * s + cy])


@pytest.mark.parametrize("rig", ["stereo_pair", "ladybug"])
def test_colmap_round_trip(solved, tmp_path, rig, capsys):
    """cameras.txt OPENCV: COLMAP's own formula with the exported parameters, minus COLMAP's
    half-pixel origin, is slrigid's projection to 1e-9 px."""
    out = _copy(solved[rig], tmp_path)
    assert main(["export", str(out), "--format", "colmap"]) == 0, capsys.readouterr().err
    cal = load_calibration(out / "calibration.json")
    cams = _colmap(out / "cameras.txt")
    assert len(cams) == len(cal["cameras"])
    worst = 0.0
    for i, n in enumerate(cal["cameras"], start=1):
        name, w, h, params = cams[i]
        assert name == "OPENCV" and [w, h] == cal["cameras"][n]["image_size"]
        model, p = _params(cal, n)
        pc = _points(model, p, (w, h))
        got = _colmap_opencv_project(params, pc) - 0.5
        worst = max(worst, np.max(np.abs(got - _project(model, p, pc))))
    print(f"{rig}: COLMAP cameras.txt read back, max projection difference {worst:.1e} px")
    assert worst < 1e-9


def test_colmap_fisheye_and_radial6(solved, tmp_path, capsys):
    fish = _with_model(solved["stereo_pair"], tmp_path, "Cal3Fisheye",
                       {"k1": 0.05, "k2": -0.01, "k3": 0.002, "k4": -0.0004})
    assert main(["export", str(fish), "--format", "colmap"]) == 0, capsys.readouterr().err
    cal = load_calibration(fish / "calibration.json")
    name, w, h, params = _colmap(fish / "cameras.txt")[1]
    model, p = _params(cal, "camera1")
    pc = _points(model, p, (w, h))
    assert name == "OPENCV_FISHEYE"
    assert np.max(np.abs(_colmap_fisheye_project(params, pc) - 0.5
                         - _project(model, p, pc))) < 1e-9
    r6 = _with_model(solved["stereo_pair"], tmp_path, "radial6",
                     {"k3": 0.5, "k4": 0.0, "k5": 0.0, "k6": 0.0})
    assert main(["export", str(r6), "--format", "colmap"]) == 0
    name, _, _, params = _colmap(r6 / "cameras.txt")[1]
    assert name == "FULL_OPENCV" and params[8] == 0.5 and not params[9:].any()
    uni = _with_model(solved["stereo_pair"], tmp_path, "Cal3Unified", {"xi": 0.2})
    for fmt in ("colmap", "ros"):
        assert main(["export", str(uni), "--format", fmt]) == 2
        assert "Cal3Unified" in capsys.readouterr().err


def test_ros_fisheye_is_equidistant_and_not_rectified(solved, tmp_path, capsys):
    fish = _with_model(solved["stereo_pair"], tmp_path, "Cal3Fisheye",
                       {"k1": 0.05, "k2": -0.01, "k3": 0.002, "k4": -0.0004})
    assert main(["export", str(fish), "--format", "ros"]) == 0
    text = capsys.readouterr().out
    assert "not rectified (fisheye" in text
    d, m = _ros(fish / "ros" / "camera1.yaml")
    assert d["distortion_model"] == "equidistant"
    cal = load_calibration(fish / "calibration.json")
    model, p = _params(cal, "camera1")
    pc = _points(model, p, (d["image_width"], d["image_height"]))
    cv_uv = cv2.fisheye.projectPoints(pc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                      m["camera_matrix"], m["distortion_coefficients"])[0]
    assert np.max(np.abs(cv_uv.reshape(-1, 2) - _project(model, p, pc))) < 1e-8
    assert not (fish / "ros" / "camera1-camera2").exists()


def test_folder_formats_refuse_a_file_as_output(solved, tmp_path, capsys):
    out = _copy(solved["stereo_pair"], tmp_path)
    (out / "mrcal").write_text("a file")
    assert main(["export", str(out), "--format", "mrcal"]) == 2
    assert "is not a folder" in capsys.readouterr().err
    assert main(["export", str(out), "--format", "ros", "-o", str(out / "elsewhere")]) == 0
    assert (out / "elsewhere" / "camera1.yaml").exists()
    assert main(["export", str(out), "--format", "ros", "-o", str(out / "elsewhere")]) == 2
    assert "--force" in capsys.readouterr().err

"""slrigid export: OpenCV FileStorage, Kalibr camchain and JSON, read back and checked."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

import slrigid
from slrigid.analysis.uncertainty import calibration_dict
from slrigid.cli import main
from slrigid.errors import InputError
from slrigid.factors.lens import get_model
from slrigid.io.export import build_export, opencv_distortion, stereo_pair
from slrigid.solve.result import camera_T_target

DATA = Path(__file__).resolve().parents[1] / "data" / "stereo_pair"


@pytest.fixture(scope="module")
def stereo(tmp_path_factory):
    """calibrate data/stereo_pair (shipped synthetic data) -> OUTDIR and the result."""
    setup = slrigid.load_setup(DATA / "setup.yaml")
    obs = slrigid.load_observations(DATA / "observations.json", setup)
    result = slrigid.calibrate(setup, obs)
    out = tmp_path_factory.mktemp("stereo")
    (out / "calibration.json").write_text(json.dumps(calibration_dict(result)))
    return out, result


def _copy(stereo, tmp_path):
    out = tmp_path / "o"
    shutil.copytree(stereo[0], out)
    return out


def _read_fs(path):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert fs.isOpened()
    return fs


def _calibrated(rig, tmp_path):
    data = DATA.parent / rig
    setup = slrigid.load_setup(data / "setup.yaml")
    result = slrigid.calibrate(setup, slrigid.load_observations(data / "observations.json",
                                                                setup))
    (tmp_path / "calibration.json").write_text(json.dumps(calibration_dict(result)))
    return tmp_path, result, data / "setup.yaml"


@pytest.mark.parametrize("rig", ["stereo_pair", "ladybug"])
def test_opencv_projectpoints_reproduces_slrigid(rig, stereo, tmp_path):
    """Acceptance (issue 6 point 3): cv2.projectPoints with the export == slrigid, 1e-6 px.

    Every corner in its own camera, and every corner carried into each other camera of
    the pair through the exported R, T (x2 = R x1 + T). ladybug has p1, p2 free.
    """
    if rig == "stereo_pair":
        out, result, setup_path = _copy(stereo, tmp_path), stereo[1], DATA / "setup.yaml"
    else:
        out, result, setup_path = _calibrated(rig, tmp_path)
    assert main(["export", str(out), "--format", "opencv", "--setup", str(setup_path)]) == 0
    fs = _read_fs(out / "opencv.yaml")
    node = fs.getNode("cameras")
    cams = [node.at(i).string() for i in range(node.size())]
    assert cams == [c.name for c in result.setup.cameras]
    K = {c: fs.getNode(c).getNode("camera_matrix").mat() for c in cams}
    D = {c: fs.getNode(c).getNode("distortion_coefficients").mat() for c in cams}
    node = fs.getNode("pairs")
    pairs = {}
    for i in range(node.size()):
        pn = fs.getNode(node.at(i).string())
        pairs[(pn.getNode("camera1").string(), pn.getNode("camera2").string())] = {
            k: pn.getNode(k).mat() for k in ("R", "T", "E", "F")}
    fs.release()
    n = len(cams)
    assert len(pairs) == n * (n - 1) // 2
    if rig == "ladybug":
        assert any(abs(result.intrinsics(c)["p1"]) > 0 for c in cams)
    model = get_model("Cal3DS2")

    def project(cam, pc):
        return model.project(np.array(list(result.intrinsics(cam).values())), pc,
                             want_jac=False)[0]

    worst, n_checked = 0.0, 0
    for ci, _, _cfg, ob in result.problem.obs.iter_observations():
        c_T_t = camera_T_target(result, ci, ob.camera, ob.target)
        pc = ob.target_points @ c_T_t[:3, :3].T + c_T_t[:3, 3]
        rvec, _ = cv2.Rodrigues(c_T_t[:3, :3])
        uv, _ = cv2.projectPoints(ob.target_points, rvec, c_T_t[:3, 3], K[ob.camera],
                                  D[ob.camera])
        worst = max(worst, float(np.max(np.abs(uv.reshape(-1, 2) - project(ob.camera, pc)))))
        n_checked += len(pc)
        for (a, b), st in pairs.items():
            if a != ob.camera:
                continue
            p2 = pc @ st["R"].T + st["T"].ravel()
            ref2 = project(b, p2)
            # slrigid's own prediction of the corners in camera b, for the same configuration
            b_T_t = camera_T_target(result, ci, b, ob.target)
            assert np.allclose(p2, ob.target_points @ b_T_t[:3, :3].T + b_T_t[:3, 3],
                               atol=1e-9 * max(1.0, float(np.abs(p2).max())))
            uv2, _ = cv2.projectPoints(p2, np.zeros(3), np.zeros(3), K[b], D[b])
            worst = max(worst, float(np.max(np.abs(uv2.reshape(-1, 2) - ref2))))
            # epipolar constraints on undistorted points
            h1 = np.column_stack([pc[:, :2] / pc[:, 2:], np.ones(len(pc))]) @ K[a].T
            h2 = np.column_stack([p2[:, :2] / p2[:, 2:], np.ones(len(p2))]) @ K[b].T
            assert np.max(np.abs(np.einsum("ij,jk,ik->i", h2, st["F"], h1))) < 1e-7
            n1, n2 = h1 @ np.linalg.inv(K[a]).T, h2 @ np.linalg.inv(K[b]).T
            assert np.max(np.abs(np.einsum("ij,jk,ik->i", n2, st["E"], n1))) < 1e-9
    print(f"{rig}: {n_checked} corners, max |projectPoints - slrigid| = {worst:.3g} px")
    assert worst < 1e-6


def test_pair_matches_cv2_stereocalibrate(stereo, tmp_path):
    """R, T follow cv2.stereoCalibrate's convention (same data, intrinsics held)."""
    out, result = _copy(stereo, tmp_path), stereo[1]
    assert main(["export", str(out), "--format", "opencv", "--setup",
                 str(DATA / "setup.yaml")]) == 0
    fs = _read_fs(out / "opencv.yaml")
    K1, K2 = (fs.getNode(c).getNode("camera_matrix").mat() for c in ("camera1", "camera2"))
    D1, D2 = (fs.getNode(c).getNode("distortion_coefficients").mat()
              for c in ("camera1", "camera2"))
    R = fs.getNode("stereo_camera1_camera2").getNode("R").mat()
    T = fs.getNode("stereo_camera1_camera2").getNode("T").mat()
    fs.release()
    objp, ip1, ip2 = [], [], []
    for cfg in result.problem.obs.configurations:
        byc = {o.camera: o for o in cfg.observations}
        if {"camera1", "camera2"} <= set(byc):
            objp.append(byc["camera1"].target_points.astype(np.float32))
            ip1.append(byc["camera1"].image_points.astype(np.float32))
            ip2.append(byc["camera2"].image_points.astype(np.float32))
    ret = cv2.stereoCalibrate(objp, ip1, ip2, K1, D1, K2, D2, (1280, 960),
                              flags=cv2.CALIB_FIX_INTRINSIC)
    R_cv, T_cv = ret[5], ret[6]
    ang = np.degrees(np.linalg.norm(cv2.Rodrigues(R_cv @ R.T)[0]))
    assert ang < 0.05
    assert np.linalg.norm(T_cv - T) < 0.01 * np.linalg.norm(T)


def test_kalibr_camchain_round_trip(stereo, tmp_path):
    out, result = _copy(stereo, tmp_path), stereo[1]
    assert main(["export", str(out), "--format", "kalibr", "--setup",
                 str(DATA / "setup.yaml")]) == 0
    chain = yaml.safe_load((out / "camchain.yaml").read_text())
    assert list(chain) == ["cam0", "cam1"]
    c0, c1 = chain["cam0"], chain["cam1"]
    assert "T_cn_cnm1" not in c0
    i1 = result.intrinsics("camera1")
    assert c0["intrinsics"] == [i1["fx"], i1["fy"], i1["cx"], i1["cy"]]
    assert c0["distortion_model"] == "radtan" and c0["resolution"] == [1280, 960]
    assert c0["distortion_coeffs"] == [i1["k1"], i1["k2"], i1["p1"], i1["p2"]]
    T = np.array(c1["T_cn_cnm1"])
    want = np.linalg.inv(result.world_T("camera2")) @ result.world_T("camera1")
    assert np.allclose(T[:3, :3], want[:3, :3], atol=1e-12)
    assert np.allclose(T[:3, 3], want[:3, 3] * 0.0254, atol=1e-12)  # inch -> metres


def test_json_export(stereo, tmp_path):
    out = _copy(stereo, tmp_path)
    assert main(["export", str(out), "--format", "json", "--setup",
                 str(DATA / "setup.yaml"), "-o", str(tmp_path / "x.json")]) == 0
    d = json.loads((tmp_path / "x.json").read_text())
    assert d["format"] == "slrigid-export/1" and len(d["pairs"]) == 1
    assert d["cameras"]["camera2"]["opencv"]["distortion_model"] == "plumb_bob"


def test_cal3ds2_distortion_conventions_numerically():
    """GTSAM's p1/p2 are OpenCV's p1/p2 (random nonzero tangential terms); skew is ignored
    by cv2.projectPoints, hence refused."""
    gtsam = pytest.importorskip("gtsam")
    rng = np.random.default_rng(0)
    pts = rng.uniform([-1, -1, 2], [1, 1, 4], (50, 3))
    for _ in range(5):
        p = dict(zip(("fx", "fy", "s", "cx", "cy", "k1", "k2", "p1", "p2"),
                     [900, 880, 0, 640, 480, *rng.normal(0, [0.2, 0.05, 0.003, 0.003])], strict=True))
        _, dist = opencv_distortion("c", "Cal3DS2", p)
        Kcv = np.array([[p["fx"], 0, p["cx"]], [0, p["fy"], p["cy"]], [0, 0, 1]])
        uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), Kcv, dist)
        cal = gtsam.Cal3DS2(*p.values())
        ref = np.array([cal.uncalibrate(q[:2] / q[2]) for q in pts])
        assert np.max(np.abs(uv.reshape(-1, 2) - ref)) < 1e-8
    p["s"] = 2.0
    Kcv[0, 1] = 2.0
    uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), Kcv, dist)
    cal = gtsam.Cal3DS2(*p.values())
    ref = np.array([cal.uncalibrate(q[:2] / q[2]) for q in pts])
    assert np.max(np.abs(uv.reshape(-1, 2) - ref)) > 0.1  # OpenCV drops the skew
    with pytest.raises(InputError, match="skew"):
        opencv_distortion("c", "Cal3DS2", p)


def test_radial6_and_fisheye_mapping():
    rng = np.random.default_rng(1)
    pts = rng.uniform([-1, -1, 2], [1, 1, 4], (40, 3))
    p = dict(zip(("fx", "fy", "s", "cx", "cy", "k1", "k2", "k3", "k4", "k5", "k6"),
                 [700, 690, 0, 320, 240, -0.2, 0.05, -0.01, 0, 0, 0], strict=True))
    _, dist = opencv_distortion("c", "radial6", p)
    Kcv = np.array([[700, 0, 320], [0, 690, 240], [0, 0, 1.0]])
    uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), Kcv, dist)
    x, y = pts[:, 0] / pts[:, 2], pts[:, 1] / pts[:, 2]
    r2 = x * x + y * y
    g = 1 - 0.2 * r2 + 0.05 * r2**2 - 0.01 * r2**3
    assert np.allclose(uv.reshape(-1, 2), np.column_stack([700 * g * x + 320, 690 * g * y + 240]),
                       atol=1e-9)
    p["k5"] = 1e-3
    with pytest.raises(InputError, match="k5"):
        opencv_distortion("c", "radial6", p)
    gtsam = pytest.importorskip("gtsam")
    f = dict(zip(("fx", "fy", "s", "cx", "cy", "k1", "k2", "k3", "k4"),
                 [400, 410, 1.5, 320, 240, 0.05, -0.01, 0.002, -0.0005], strict=True))
    model, D = opencv_distortion("c", "Cal3Fisheye", f)
    assert model == "fisheye"
    Kf = np.array([[400, 1.5, 320], [0, 410, 240], [0, 0, 1.0]])
    uvf, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), Kf,
                                       D, alpha=1.5 / 400)
    cal = gtsam.Cal3Fisheye(*f.values())
    ref = np.array([cal.uncalibrate(q[:2] / q[2]) for q in pts])
    assert np.max(np.abs(uvf.reshape(-1, 2) - ref)) < 1e-8
    with pytest.raises(InputError, match="Cal3Unified"):
        opencv_distortion("c", "Cal3Unified", {**p, "p1": 0, "p2": 0, "xi": 1.0})


def test_not_rigidly_linked_cameras_get_no_pair():
    pose = {"R": np.eye(3).tolist(), "t": [1.0, 0, 0]}
    cal = {"format": "slrigid-calibration/1", "_file": "c.json", "unit": "m",
           "cameras": {n: {"model": "Cal3DS2", "frame": n, "image_size": [640, 480],
                           "intrinsics": {"fx": 500.0, "fy": 500.0, "s": 0.0, "cx": 320.0,
                                          "cy": 240.0, "k1": 0, "k2": 0, "p1": 0, "p2": 0}}
                       for n in ("a", "b", "c")},
           "frames": {"a": {"parent": "world", "joint": "rigid", "pose": pose},
                      "arm": {"parent": "world", "joint": "revolute"},
                      "b": {"parent": "arm", "joint": "rigid", "pose": pose},
                      "c": {"parent": "arm", "joint": "rigid", "pose": pose}}}
    ex = build_export(cal)
    assert ex.pairs() == [("b", "c")]
    assert any("revolute joint of frame 'arm' moves" in n for n in ex.notes), ex.notes
    st = stereo_pair(np.eye(3), np.eye(3), ex.c2_T_c1("b", "c"))
    assert np.allclose(st["T"].ravel(), 0)


def test_export_bad_input(stereo, tmp_path, capsys):
    out = _copy(stereo, tmp_path)
    assert main(["export", str(tmp_path / "nope"), "--format", "opencv"]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert main(["export", str(out), "--format", "matlab"]) == 2
    assert main(["export", str(out), "--format", "opencv"]) == 2  # fixed camera1, no setup
    err = capsys.readouterr().err
    assert "frames.camera1" in err and "--setup" in err and "Traceback" not in err
    assert main(["export", str(out), "--format", "opencv", "--setup",
                 str(DATA.parent / "ladybug" / "setup.yaml")]) == 2
    assert "calibration.json was made from 'stereo_pair'" in capsys.readouterr().err
    assert main(["export", str(out), "--format", "kalibr", "--setup", str(DATA / "setup.yaml"),
                 "--unit-scale", "-1"]) == 2
    assert "--unit-scale" in capsys.readouterr().err
    args = ["export", str(out), "--format", "opencv", "--setup", str(DATA / "setup.yaml")]
    assert main(args) == 0
    assert main(args) == 2 and "--force" in capsys.readouterr().err
    assert main([*args, "--force"]) == 0
    (out / "calibration.json").write_text('{"format": "slrigid-setup/1"}')
    assert main([*args, "--force"]) == 2
    assert "expected format 'slrigid-calibration/1'" in capsys.readouterr().err
    (out / "calibration.json").write_text("{not json")
    assert main([*args, "--force"]) == 2
    assert "cannot read calibration JSON" in capsys.readouterr().err
    cal = json.loads((stereo[0] / "calibration.json").read_text())
    cal["cameras"]["camera2"]["intrinsics"]["s"] = 0.7
    (out / "calibration.json").write_text(json.dumps(cal))
    assert main([*args, "--force"]) == 2
    assert "camera 'camera2': skew s = 0.7" in capsys.readouterr().err
    assert main(["export", str(out), "--format", "json", "--setup", str(DATA / "setup.yaml"),
                 "--force"]) == 0
    cal["cameras"]["camera2"]["intrinsics"]["s"] = 0.0
    cal["unit"] = "furlong"
    (out / "calibration.json").write_text(json.dumps(cal))
    kalibr = ["export", str(out), "--format", "kalibr", "--setup", str(DATA / "setup.yaml")]
    assert main(kalibr) == 2
    assert "unit 'furlong'" in capsys.readouterr().err
    assert main([*kalibr, "--unit-scale", "201.168"]) == 0
    chain = yaml.safe_load((out / "camchain.yaml").read_text())
    r = stereo[1]
    want = (np.linalg.inv(r.world_T("camera2")) @ r.world_T("camera1"))[:3, 3] * 201.168
    assert np.allclose(np.array(chain["cam1"]["T_cn_cnm1"])[:3, 3], want, rtol=1e-12)


def _hint_free_stereo(model, fix, tmp_path):
    """data/stereo_pair solved with another lens model (hints dropped: they are Cal3DS2's)."""
    from slrigid.io.readers import observations_from_dict, setup_from_dict

    d = yaml.safe_load((DATA / "setup.yaml").read_text())
    for c in d["cameras"]:
        c["model"], c["fix"] = model, list(fix)
    setup = setup_from_dict(d)
    (tmp_path / "setup.yaml").write_text(yaml.safe_dump(d))
    o = json.loads((DATA / "observations.json").read_text())
    for c in o["cameras"].values():
        c.pop("initial", None)
    for cfg in o["configurations"]:
        for ob in cfg["observations"]:
            ob.pop("initial_pose", None)
    result = slrigid.calibrate(setup, observations_from_dict(o, setup))
    (tmp_path / "calibration.json").write_text(json.dumps(calibration_dict(result)))
    return result


@pytest.mark.parametrize("model, fix", [("Cal3Fisheye", ["s"]),
                                        ("radial6", ["s", "k4", "k5", "k6"])])
def test_other_models_reproduced_by_opencv(model, fix, tmp_path, capsys):
    """Cal3Fisheye -> cv2.fisheye.projectPoints, radial6 (k4..k6 = 0) -> cv2.projectPoints."""
    result = _hint_free_stereo(model, fix, tmp_path)
    assert main(["export", str(tmp_path), "--format", "opencv", "--setup",
                 str(tmp_path / "setup.yaml")]) == 0
    fs = _read_fs(tmp_path / "opencv.yaml")
    lens = get_model(model)
    worst = 0.0
    for ci, _, _cfg, ob in result.problem.obs.iter_observations():
        node = fs.getNode(ob.camera)
        K, D = node.getNode("camera_matrix").mat(), node.getNode("distortion_coefficients").mat()
        c_T_t = camera_T_target(result, ci, ob.camera, ob.target)
        pc = ob.target_points @ c_T_t[:3, :3].T + c_T_t[:3, 3]
        ref = lens.project(np.array(list(result.intrinsics(ob.camera).values())), pc,
                           want_jac=False)[0]
        rvec, _ = cv2.Rodrigues(c_T_t[:3, :3])
        if model == "Cal3Fisheye":
            assert node.getNode("distortion_model").string() == "fisheye"
            uv, _ = cv2.fisheye.projectPoints(ob.target_points.reshape(-1, 1, 3), rvec,
                                              c_T_t[:3, 3], K, D,
                                              alpha=node.getNode("fisheye_alpha").real())
        else:
            uv, _ = cv2.projectPoints(ob.target_points, rvec, c_T_t[:3, 3], K, D)
        worst = max(worst, float(np.max(np.abs(uv.reshape(-1, 2) - ref))))
    fs.release()
    print(f"{model}: max |OpenCV - slrigid| = {worst:.3g} px")
    assert worst < 1e-6
    rc = main(["export", str(tmp_path), "--format", "kalibr", "--setup",
               str(tmp_path / "setup.yaml")])
    if model == "radial6":  # k3 is estimated: Kalibr's radtan cannot hold it
        assert rc == 2 and "k3 = " in capsys.readouterr().err
        return
    assert rc == 0
    chain = yaml.safe_load((tmp_path / "camchain.yaml").read_text())
    assert chain["cam0"]["distortion_model"] == "equidistant"
    assert chain["cam0"]["distortion_coeffs"] == [result.intrinsics("camera1")[k]
                                                  for k in ("k1", "k2", "k3", "k4")]


def test_cal3unified_is_the_mei_model_kalibr_omni_uses():
    """GTSAM's Cal3Unified == Mei's model (Kalibr omni + radtan): x / (z + xi |p|), radtan."""
    gtsam = pytest.importorskip("gtsam")
    from slrigid.io.export import kalibr_camera

    p = dict(zip(("fx", "fy", "s", "cx", "cy", "k1", "k2", "p1", "p2", "xi"),
                 [400, 410, 0, 320, 240, -0.1, 0.02, 0.001, -0.002, 0.9], strict=True))
    k = kalibr_camera("c", "Cal3Unified", p)
    assert k["camera_model"] == "omni" and k["intrinsics"] == [0.9, 400, 410, 320, 240]
    xi, fu, fv, pu, pv = k["intrinsics"]
    k1, k2, r1, r2 = k["distortion_coeffs"]
    cal = gtsam.Cal3Unified(*p.values())
    rng = np.random.default_rng(2)
    for q in rng.uniform([-1, -1, 0.3], [1, 1, 2], (20, 3)):
        m = q[:2] / (q[2] + xi * np.linalg.norm(q))
        r2_ = m @ m
        g = k1 * r2_ + k2 * r2_**2
        xd = m[0] + m[0] * g + 2 * r1 * m[0] * m[1] + r2 * (r2_ + 2 * m[0] ** 2)
        yd = m[1] + m[1] * g + 2 * r2 * m[0] * m[1] + r1 * (r2_ + 2 * m[1] ** 2)
        assert np.allclose(cal.uncalibrate(q[:2] / q[2]), [fu * xd + pu, fv * yd + pv],
                           atol=1e-9)


def test_export_uses_the_setup_recorded_by_calibrate(tmp_path, capsys):
    for f in ("setup.yaml", "observations.json"):
        shutil.copy(DATA / f, tmp_path / f)
    out = tmp_path / "out"
    assert main(["calibrate", str(tmp_path / "setup.yaml"), str(tmp_path / "observations.json"),
                 "-o", str(out)]) == 0
    assert main(["export", str(out), "--format", "opencv"]) == 0  # no --setup needed
    fs = _read_fs(out / "opencv.yaml")
    assert fs.getNode("pairs").size() == 1
    fs.release()
    with open(tmp_path / "setup.yaml", "a") as fh:
        fh.write("# edited\n")
    capsys.readouterr()
    assert main(["export", str(out), "--format", "opencv", "--force"]) == 2
    err = capsys.readouterr().err
    assert "has changed since" in err and "--setup" in err
    assert main(["export", str(out), "--format", "opencv", "--force", "--setup",
                 str(tmp_path / "setup.yaml")]) == 0

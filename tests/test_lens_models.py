"""GTSAM's Cal3Fisheye and Cal3Unified lens models.

- values and calibration Jacobians equal ``gtsam.Cal3Fisheye`` / ``gtsam.Cal3Unified``
  ``uncalibrate`` (with ``Dcal``);
- all Jacobians equal central differences (relative 1e-6), also where GTSAM's
  ``X/Z`` form cannot go (fisheye beyond 90 degrees, on the axis);
- special cases: ``xi = 0`` is ``Cal3DS2``; ``k = 0`` fisheye is ``r = f theta``;
- the setup file accepts the models and ``fix`` their parameters; bad names exit 2;
- a noiseless synthetic rig rendered with each model is recovered from hint-style
  initial values (fx, fy, s, cx, cy, zeros for the rest).
"""

from __future__ import annotations

import copy
import json

import gtsam
import numpy as np
import pytest
import yaml

from slrigid.cli import main
from slrigid.driver import calibrate
from slrigid.factors.lens import MODELS
from slrigid.factors.reprojection import reprojection_residual
from slrigid.io.readers import observations_from_dict, setup_from_dict
from slrigid.model.problem import Problem
from slrigid.sim.synth import make_rig
from slrigid.sim.truth import values_from_truth

FISHEYE = np.array([400.0, 390.0, 0.3, 320.0, 240.0, 0.05, -0.02, 0.003, -0.001])
UNIFIED = np.array([700.0, 690.0, 0.3, 320.0, 240.0, -0.1, 0.02, 1e-3, -2e-3, 0.8])
GTSAM_CLASS = {"Cal3Fisheye": gtsam.Cal3Fisheye, "Cal3Unified": gtsam.Cal3Unified}
PARAMS = {"Cal3Fisheye": FISHEYE, "Cal3Unified": UNIFIED}


def front_points(rng, n=40, max_deg=80.0):
    """Points in front of the camera up to ``max_deg`` off the axis, at 0.5-3 units."""
    th = np.radians(rng.uniform(0, max_deg, n))
    ph = rng.uniform(0, 2 * np.pi, n)
    d = rng.uniform(0.5, 3.0, n)
    return np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)]) * d[:, None]


@pytest.mark.parametrize("name", sorted(GTSAM_CLASS))
def test_matches_gtsam_uncalibrate(name):
    rng = np.random.default_rng(1)
    params = PARAMS[name]
    model = MODELS[name]
    K = GTSAM_CLASS[name](*params)
    pts = front_points(rng)
    uv, Jp, _ = model.project(params, pts)
    for i, p in enumerate(pts):
        Dcal = np.zeros((2, model.dim), order="F")
        Dp = np.zeros((2, 2), order="F")
        g = K.uncalibrate(p[:2] / p[2], Dcal, Dp)
        np.testing.assert_allclose(uv[i], g, rtol=0, atol=1e-9)
        np.testing.assert_allclose(Jp[i], Dcal, rtol=1e-9, atol=1e-9 * np.abs(Dcal).max())


def central_diff(f, x, eps):
    cols = []
    for i in range(len(x)):
        d = np.zeros(len(x))
        d[i] = eps[i] if np.ndim(eps) else eps
        cols.append((f(x + d) - f(x - d)) / (2 * d[i]))
    return np.stack(cols, axis=-1)


def check_jacobians(model, params, pts):
    uv, Jp, Jx = model.project(params, pts)
    assert Jp.shape == (len(pts), 2, model.dim) and Jx.shape == (len(pts), 2, 3)
    eps = 1e-6 * np.maximum(np.abs(params), 1e-2)
    Jpn = central_diff(lambda q: model.project(q, pts, want_jac=False)[0], params, eps)
    scale = np.abs(Jpn).max(axis=(0, 1))  # per parameter
    assert np.max(np.abs(Jp - Jpn) / scale) < 1e-6
    for i in range(len(pts)):
        f = lambda p: model.project(params, p[None, :], want_jac=False)[0][0]  # noqa: E731, B023
        Jn = central_diff(f, pts[i], 1e-6 * np.linalg.norm(pts[i]))
        assert np.max(np.abs(Jx[i] - Jn)) / np.abs(Jn).max() < 1e-6, (i, pts[i])


@pytest.mark.parametrize("name", sorted(GTSAM_CLASS))
def test_jacobians_central_differences(name):
    rng = np.random.default_rng(2)
    check_jacobians(MODELS[name], PARAMS[name], front_points(rng))


def test_fisheye_wide_and_axis():
    """Beyond 90 degrees (Z < 0) and on the optical axis the 3-D form still holds."""
    rng = np.random.default_rng(3)
    model = MODELS["Cal3Fisheye"]
    wide = front_points(rng, 60, 120.0)
    wide = wide[np.degrees(np.arccos(wide[:, 2] / np.linalg.norm(wide, axis=1))) > 95]
    assert len(wide) >= 5
    check_jacobians(model, FISHEYE, wide)
    # r_d = theta_d exactly at 110 degrees
    th = np.radians(110.0)
    uv, _, _ = model.project(FISHEYE, np.array([[np.sin(th), 0.0, np.cos(th)]]), want_jac=False)
    thd = th * (1 + FISHEYE[5] * th**2 + FISHEYE[6] * th**4 + FISHEYE[7] * th**6 + FISHEYE[8] * th**8)
    assert uv[0, 0] == pytest.approx(FISHEYE[0] * thd + FISHEYE[3], rel=1e-12)
    # on the axis: the limit equals the value/Jacobian a hair away from it
    on = np.array([[0.0, 0.0, 2.0]])
    near = np.array([[1e-7, -1e-7, 2.0]])
    u0, Jp0, Jx0 = model.project(FISHEYE, on)
    u1, Jp1, Jx1 = model.project(FISHEYE, near)
    np.testing.assert_allclose(u0, [[FISHEYE[3], FISHEYE[4]]], atol=1e-12)
    np.testing.assert_allclose(Jx0, Jx1, atol=1e-5)
    np.testing.assert_allclose(Jp0, Jp1, atol=1e-5)
    assert np.all(np.isfinite(Jx0)) and np.all(np.isfinite(Jp0))


def test_unified_beyond_90_degrees():
    """xi > 1 projects points behind the image plane (Z < 0, Z + xi |P| > 0)."""
    rng = np.random.default_rng(6)
    q = UNIFIED.copy()
    q[9] = 1.6
    pts = front_points(rng, 80, 120.0)
    pts = pts[np.degrees(np.arccos(pts[:, 2] / np.linalg.norm(pts, axis=1))) > 95]
    assert len(pts) >= 5 and np.all(pts[:, 2] + q[9] * np.linalg.norm(pts, axis=1) > 0)
    check_jacobians(MODELS["Cal3Unified"], q, pts)


def test_special_cases():
    rng = np.random.default_rng(4)
    pts = front_points(rng, 30, 60.0)
    ds2 = UNIFIED[:9]
    uni0 = np.concatenate([ds2, [0.0]])
    a = MODELS["Cal3Unified"].project(uni0, pts)
    b = MODELS["Cal3DS2"].project(ds2, pts)
    np.testing.assert_allclose(a[0], b[0], atol=1e-10)
    np.testing.assert_allclose(a[1][:, :, :9], b[1], atol=1e-8)
    np.testing.assert_allclose(a[2], b[2], atol=1e-8)
    # Cal3Fisheye with k = 0 is the ideal equidistant lens: radius f * theta
    f = 500.0
    k0 = np.array([f, f, 0.0, 320.0, 240.0, 0, 0, 0, 0])
    uv, _, _ = MODELS["Cal3Fisheye"].project(k0, pts, want_jac=False)
    r = np.hypot(uv[:, 0] - 320.0, uv[:, 1] - 240.0)
    theta = np.arccos(pts[:, 2] / np.linalg.norm(pts, axis=1))
    np.testing.assert_allclose(r, f * theta, rtol=1e-12)


def test_from_cal3ds2_starts():
    """Unified(xi = 0) and radial6 reproduce a tangential-free Cal3DS2 exactly; the fitted
    fisheye is within 0.5 px of it over the fitted field (0.14 px at its edge)."""
    from slrigid.factors.lens import from_cal3ds2

    ds2 = np.array([380.0, 378.0, 0.0, 400.0, 310.0, -0.25, 0.06, 0.0, 0.0])
    rng = np.random.default_rng(5)
    pts = front_points(rng, 200, 50.0)
    want = MODELS["Cal3DS2"].project(ds2, pts, want_jac=False)[0]
    for name, tol in (("Cal3Unified", 1e-9), ("radial6", 1e-9), ("Cal3Fisheye", 0.5), ("Cal3DS2", 0)):
        q = from_cal3ds2(name, ds2, np.radians(50.0))
        assert len(q) == MODELS[name].dim
        got = MODELS[name].project(q, pts, want_jac=False)[0]
        assert np.max(np.abs(got - want)) <= tol, name
    with pytest.raises(KeyError):
        from_cal3ds2("pinhole", ds2)


# ------------------------------------------------------------------- setup file / CLI
MODEL_EXTRA = {  # lens truth beyond fx, fy, s, cx, cy
    "Cal3Fisheye": {"k1": 0.03, "k2": -0.01, "k3": 0.004, "k4": -0.001},
    "Cal3Unified": {"k1": 0.0, "k2": 0.0, "p1": 2e-4, "p2": -3e-4, "xi": 0.6},
}
#: Cal3Unified's fx, xi, k1, k2 are nearly interchangeable over the ladybug's ~100 degree
#: field (docs/lens_models.md: at 0.1 px noise sigma(xi) is ~35 with k1, k2 free, ~1 with
#: k2 fixed, 0.01 with both fixed), so the test holds k1 = k2 = 0 as a user should.
MODEL_FIX = {"Cal3Fisheye": ["s"], "Cal3Unified": ["s", "k1", "k2"]}


def relensed_rig(rig_name: str, model: str, seed: int = 1):
    """A synthetic rig re-rendered (noiseless) with another lens model.

    The geometry is ``make_rig``'s; the truth intrinsics are its fx, fy, cx, cy (scaled by
    ``1 + xi`` for Cal3Unified so the focal length at the centre stays) plus
    ``MODEL_EXTRA``; the intrinsics hints keep only fx, fy, s, cx, cy (zeros for the rest).
    """
    rig = make_rig(rig_name, seed=seed, noise_px=0.0)
    sd, od, truth = copy.deepcopy(rig["setup"]), copy.deepcopy(rig["observations"]), rig["truth"]
    for c in sd["cameras"]:
        c["model"] = model
        c["fix"] = list(MODEL_FIX[model])
    extra = MODEL_EXTRA[model]
    gain = 1.0 + extra.get("xi", 0.0)
    truth = copy.deepcopy(truth)
    for g, intr in truth["intrinsics"].items():
        base = {n: intr[n] for n in ("fx", "fy", "s", "cx", "cy")}
        base["fx"] *= gain
        base["fy"] *= gain
        truth["intrinsics"][g] = base | extra
    for info in od["cameras"].values():
        info["initial"] = {k: v for k, v in info["initial"].items() if k in ("fx", "fy", "s", "cx", "cy")}
    setup = setup_from_dict(sd)
    obs = observations_from_dict(od, setup)
    problem = Problem.build(setup, obs)
    tv = values_from_truth(problem, truth)
    for ref in problem.refs:
        spec = problem.spec(ref)
        e, _ = reprojection_residual(spec, {k: tv[k] for k in spec.keys}, want_jac=False)
        uv = spec.image_points + e.reshape(-1, 2)
        w, h = setup.camera(ref.camera).image_size
        assert np.all((uv > -0.5) & (uv < [w - 0.5, h - 0.5])), "re-rendered corner off the image"
        od["configurations"][ref.config]["observations"][ref.index]["image_points"] = uv.tolist()
    return sd, od, truth


@pytest.mark.parametrize("model", sorted(MODEL_EXTRA))
@pytest.mark.parametrize("rig_name", ["ladybug"])  # the other rigs' fields are narrow (< 25 deg)
def test_noiseless_rig_recovers_truth(model, rig_name):
    sd, od, truth = relensed_rig(rig_name, model)
    setup = setup_from_dict(sd)
    obs = observations_from_dict(od, setup)
    problem = Problem.build(setup, obs)
    tv = values_from_truth(problem, truth)
    res = calibrate(setup, obs, gauge_at=tv)  # initial values from the hints
    assert res.solver["termination"] == "converged"
    assert res.residuals["all"]["rms_px_per_coordinate"] < 1e-6
    L = float(truth["scene_size"])
    for v in problem.variables:
        got, want = res.values[v.key], tv[v.key]
        if v.kind == "pose":
            R = got[:3, :3].T @ want[:3, :3]
            assert np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)) < 1e-6, v.label(problem)
            assert np.linalg.norm(got[:3, 3] - want[:3, 3]) < 1e-6 * L, v.label(problem)
        elif v.role == "intrinsics":
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-8, err_msg=v.label(problem))
    names = setup.cameras[0].param_names
    out = res.to_dict()["cameras"][setup.cameras[0].name]
    assert out["model"] == model and list(out["intrinsics"]) == list(names)


@pytest.fixture
def stereo_fisheye(tmp_path):
    sd, od, _ = relensed_rig("ladybug", "Cal3Fisheye")
    return tmp_path, sd, od


def _run(tmp, sd, od, *extra):
    s, o = tmp / "setup.yaml", tmp / "observations.json"
    s.write_text(yaml.safe_dump(sd, sort_keys=False))
    o.write_text(json.dumps(od))
    return main(["calibrate", str(s), str(o), "-o", str(tmp / "out"), *extra])


def test_cli_fisheye_ok_and_fix(stereo_fisheye, capsys):
    tmp, sd, od = stereo_fisheye
    for c in sd["cameras"]:
        c["fix"] = ["s", "k4"]
    for info in od["cameras"].values():
        info["initial"]["k4"] = -0.001  # held at its true value
    assert _run(tmp, sd, od) == 0, capsys.readouterr().err
    cal = json.loads((tmp / "out" / "calibration.json").read_text())
    cam = cal["cameras"]["camera1"]
    assert cam["model"] == "Cal3Fisheye" and cam["fixed"] == ["s", "k4"]
    assert set(cam["intrinsics"]) == {"fx", "fy", "s", "cx", "cy", "k1", "k2", "k3", "k4"}
    assert cam["intrinsics"]["k4"] == -0.001
    assert cal["residuals"]["all"]["rms_px_per_coordinate"] < 1e-6


@pytest.mark.parametrize(
    ("edit", "file_name", "words"),
    [
        (lambda sd, od: sd["cameras"][0].__setitem__("fix", ["s", "xi"]), "setup.yaml", "'xi'"),
        (lambda sd, od: sd["cameras"][0].__setitem__("fix", ["p1"]), "setup.yaml", "'p1'"),
        (lambda sd, od: sd["cameras"][0].__setitem__("model", "fisheye"), "setup.yaml", "model"),
        (lambda sd, od: od["cameras"]["camera1"]["initial"].__setitem__("p1", 0.0),
         "observations.json", "'p1' is not a parameter of model Cal3Fisheye"),
    ],
)
def test_cli_bad_lens_input_exits_2(stereo_fisheye, capsys, edit, file_name, words):
    tmp, sd, od = stereo_fisheye
    edit(sd, od)
    code = _run(tmp, sd, od)
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err and file_name in err and words in err, err
    assert not (tmp / "out" / "calibration.json").exists()


# ------------------------------------------------------------------- ladybug, radial6
CALIBER_LADYBUG = 0.06784958  # Caliber's published residual (six radial terms), per coordinate
CAL3DS2_LADYBUG = 0.14013417  # this setup's Cal3DS2 optimum (reference.json, base)


def ladybug_radial6(shared_dir, tmp_path):
    """The shared ladybug setup with ``model: radial6``, written to ``tmp_path``.

    The observation hints are Cal3DS2's (k1, k2, p1 = p2 = 0): p1, p2 are dropped because
    radial6 has no such parameter; k3..k6 start at 0.
    """
    d = shared_dir / "ladybug"
    text = (d / "setup.yaml").read_text()
    assert text.count("model: Cal3DS2") == 5
    (tmp_path / "setup.yaml").write_text(text.replace("model: Cal3DS2", "model: radial6"))
    od = json.loads((d / "observations.json").read_text())
    for info in od["cameras"].values():
        for k in ("p1", "p2"):
            info["initial"].pop(k, None)
    (tmp_path / "observations.json").write_text(json.dumps(od))
    ref = json.loads((d / "reference.json").read_text())["variants"]["base+radial6"]
    return tmp_path / "setup.yaml", tmp_path / "observations.json", ref


def test_ladybug_radial6_reaches_caliber(shared_dir, tmp_path):
    import slrigid

    s, o, ref = ladybug_radial6(shared_dir, tmp_path)
    setup = slrigid.load_setup(s)
    obs = slrigid.load_observations(o, setup)
    res = slrigid.calibrate(setup, obs)  # from the dataset's hints
    out = res.to_dict()
    rms = out["residuals"]["all"]["rms_px_per_coordinate"]
    assert out["solver"]["termination"] == "converged"
    assert rms <= CALIBER_LADYBUG * (1 + 5e-5)
    assert rms == pytest.approx(ref["rms_px_per_coordinate"], rel=1e-6)
    assert rms < 0.5 * CAL3DS2_LADYBUG
    for cam, r in ref["per_camera_rms_px_per_coordinate"].items():
        assert out["residuals"][cam]["rms_px_per_coordinate"] == pytest.approx(r, rel=1e-5)
    assert out["n_free_parameters"] == ref["n_parameters_incl_gauge"]
    mine = out["cameras"]["camera1"]["intrinsics"]
    theirs = ref["intrinsics"]["ladybug"]
    assert set(mine) == {"fx", "fy", "s", "cx", "cy", "k1", "k2", "k3", "k4", "k5", "k6"}
    for k in ("fx", "fy", "cx", "cy"):
        assert mine[k] == pytest.approx(theirs[k], rel=2e-5), k
    got_k = [mine[f"k{i}"] for i in range(1, 7)]
    want_k = [theirs["k1"], theirs["k2"], *theirs["kr"]]
    np.testing.assert_allclose(got_k, want_k, rtol=5e-3, atol=1e-4)


@pytest.mark.slow
def test_ladybug_radial6_hint_free_via_cal3ds2(shared_dir, tmp_path):
    """Without hints: solve Cal3DS2 from the corners (``init="corners"``), convert its
    optimum with ``from_cal3ds2`` and solve radial6 from there: Caliber's residual again."""
    import slrigid
    from slrigid.factors.lens import from_cal3ds2
    from slrigid.solve.options import SolveOptions

    d = shared_dir / "ladybug"
    s0 = slrigid.load_setup(d / "setup.yaml")
    ds2 = calibrate(s0, slrigid.load_observations(d / "observations.json", s0),
                    options=SolveOptions(init="corners"))
    assert ds2.residuals["all"]["rms_px_per_coordinate"] == pytest.approx(CAL3DS2_LADYBUG, rel=1e-6)
    s, o, ref = ladybug_radial6(shared_dir, tmp_path)
    setup = slrigid.load_setup(s)
    obs = slrigid.load_observations(o, setup)
    p = Problem.build(setup, obs)
    init = {}
    for v in p.variables:
        x = ds2.values[ds2.problem.var(v.role, v.name, v.config).key]
        init[v.key] = from_cal3ds2("radial6", x) if v.role == "intrinsics" else x
    res = calibrate(setup, obs, initial=init)
    rms = res.residuals["all"]["rms_px_per_coordinate"]
    assert rms == pytest.approx(ref["rms_px_per_coordinate"], rel=1e-6)

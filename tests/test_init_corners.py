"""Kinematic estimation from the corners alone reaches the optimum the hints reach (issue 3).

Compared, gauge-free: the final RMS, every intrinsic parameter, and every observation's
predicted ``camera_T_target`` (which contains every estimated pose and joint value a
prediction depends on).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from slrigid import load_observations, load_setup
from slrigid.driver import calibrate
from slrigid.errors import InputError
from slrigid.factors.reprojection import reprojection_residual
from slrigid.io.readers import observations_from_dict, setup_from_dict
from slrigid.model.problem import Problem
from slrigid.sim.synth import make_rig
from slrigid.sim.truth import values_from_truth
from slrigid.solve.options import SolveOptions

DATA = Path(__file__).resolve().parents[1] / "data"
SYNTH = ["stereo_pair", "spherical_gantry", "stereo_tablet", "two_arm_gantry", "facing_devices",
         "adhoc_cluster", "ladybug"]
REAL = ["stereo_pair", "spherical_gantry", "two_arm_gantry", "facing_devices", "ladybug"]


def strip_hints(obs):
    cams = {n: dataclasses.replace(c, initial=None) for n, c in obs.cameras.items()}
    cfgs = tuple(
        dataclasses.replace(c, observations=tuple(dataclasses.replace(o, initial_pose=None)
                                                  for o in c.observations))
        for c in obs.configurations
    )
    return dataclasses.replace(obs, cameras=cams, configurations=cfgs)


def _sigma_hat(r) -> float:
    n_res = 2 * r.problem.obs.n_points
    return float(np.sqrt(2 * r.solver["final_error"] / (n_res - r.problem.n_free_parameters())))


def _predictions(r) -> np.ndarray:
    out = []
    for spec in r.problem.specs():
        e, _ = reprojection_residual(spec, {k: r.values[k] for k in spec.keys}, want_jac=False)
        out.append(e + spec.image_points.reshape(-1))
    return np.concatenate(out)


def assert_same_optimum(a, b):
    """Same RMS (0.1 %), intrinsics within 0.1 sigma or 1e-6 relative, and the same predicted
    corners (within 0.1 sigma-hat) -- all gauge-free."""
    import gtsam

    ra = a.residuals["all"]["rms_px_per_coordinate"]
    rb = b.residuals["all"]["rms_px_per_coordinate"]
    assert rb == pytest.approx(ra, rel=1e-3), (ra, rb)
    sig = _sigma_hat(a)
    marg = gtsam.Marginals(a.graph, a.gtsam_values)
    for group, cams in a.setup.groups().items():
        key = a.problem.var("intrinsics", group).key
        sd = np.sqrt(np.diag(marg.marginalCovariance(key))) * sig
        ia, ib = a.intrinsics(cams[0].name), b.intrinsics(cams[0].name)
        for i, k in enumerate(cams[0].param_names):
            d = abs(ia[k] - ib[k])
            assert d <= 0.1 * sd[i] or d <= 1e-6 * max(abs(ia[k]), 1e-3), (group, k, ia[k], ib[k], sd[i])
    dp = np.abs(_predictions(a) - _predictions(b)).max()
    assert dp <= 0.1 * sig, (dp, sig)


@pytest.mark.parametrize("name", SYNTH)
def test_synthetic_rig_without_hints(name):
    s = load_setup(DATA / name / "setup.yaml")
    o = load_observations(DATA / name / "observations.json", s)
    with_hints = calibrate(s, o, options=SolveOptions(init="hints"))
    without = calibrate(s, strip_hints(o))
    assert any("PnP" in n for n in without.notes)
    assert_same_optimum(with_hints, without)


@pytest.mark.parametrize("name", REAL)
def test_real_dataset_without_hints(shared_dir, name):
    d = shared_dir / name
    s = load_setup(d / "setup.yaml")
    o = load_observations(d / "observations.json", s)
    for variant in [None, *s.variants]:
        a = calibrate(s, o, variant, options=SolveOptions(init="hints"))
        b = calibrate(s, strip_hints(o), variant)  # no hints to fall back on
        assert not any("hints" in n for n in b.notes), b.notes
        assert_same_optimum(a, b)


def _rig(name, seed, noise, drop=0.0, few=None):
    r = make_rig(name, seed=seed, noise_px=noise)
    setup_d, obs_d = r["setup"], r["observations"]
    rng = np.random.default_rng(seed + 1000)
    cfgs = obs_d["configurations"]
    if drop:
        keep = np.sort(rng.choice(len(cfgs), size=int(round(len(cfgs) * (1 - drop))), replace=False))
        cfgs = [cfgs[i] for i in keep]
    if few is not None:  # camera `few` keeps only 3 of its images
        seen = 0
        for c in cfgs:
            mine = [ob for ob in c["observations"] if ob["camera"] == few]
            if mine:
                seen += 1
                if seen > 3:
                    c["observations"] = [ob for ob in c["observations"] if ob["camera"] != few]
        cfgs = [c for c in cfgs if c["observations"]]
    obs_d["configurations"] = cfgs
    s = setup_from_dict(setup_d, "setup.yaml")
    return s, observations_from_dict(obs_d, s, "observations.json"), r["truth"]


ROBUST_CASES = [
    ("stereo_pair", dict(noise=0.5)),
    ("spherical_gantry", dict(noise=0.5)),
    ("two_arm_gantry", dict(noise=0.5)),
    ("ladybug", dict(noise=0.5)),
    ("stereo_pair", dict(noise=0.1, drop=0.3)),
    ("spherical_gantry", dict(noise=0.1, drop=0.3)),
    ("adhoc_cluster", dict(noise=0.1, drop=0.3)),
    ("facing_devices", dict(noise=0.1, drop=0.3)),
    ("stereo_pair", dict(noise=0.1, few="camera2")),
    ("stereo_tablet", dict(noise=0.1, few="tablet_camera")),
    ("ladybug", dict(noise=0.1, few="camera3")),
]


@pytest.mark.parametrize("name,kw", ROBUST_CASES, ids=[f"{n}-{'-'.join(map(str, k.values()))}"
                                                       for n, k in ROBUST_CASES])
def test_initializer_robustness(name, kw):
    """Noisier corners, fewer configurations, a camera with only 3 images: the corners-only start
    reaches the optimum that the solve started at the truth reaches (or a lower one), or
    refuses precisely."""
    s, o, truth = _rig(name, seed=3, noise=kw["noise"], drop=kw.get("drop", 0.0), few=kw.get("few"))
    try:
        a = calibrate(s, o, initial=values_from_truth(Problem.build(s, o), truth))
    except InputError as e:  # the data really cannot fix something: then both must refuse
        with pytest.raises(InputError):
            calibrate(s, strip_hints(o))
        assert "undetermined" in str(e) or "cannot" in str(e)
        return
    b = calibrate(s, strip_hints(o))
    ea, eb = a.solver["final_error"], b.solver["final_error"]
    assert eb <= ea * (1 + 1e-6), (ea, eb)
    if eb >= ea * (1 - 1e-6):  # the same minimum: the same solution
        assert_same_optimum(a, b)


def test_tablet_camera_names_exist():
    # guard for ROBUST_CASES: the camera names used above exist in the synthetic rigs
    for name, kw in ROBUST_CASES:
        if "few" in kw:
            setup_d = make_rig(name, seed=0, noise_px=0.1)["setup"]
            assert kw["few"] in [c["name"] for c in setup_d["cameras"]], (name, kw)


def test_report_json_roundtrip(tmp_path):
    """calibration.json from a hint-free solve names how the start was found."""
    s = load_setup(DATA / "stereo_pair" / "setup.yaml")
    o = strip_hints(load_observations(DATA / "stereo_pair" / "observations.json", s))
    d = calibrate(s, o).to_dict()
    text = json.dumps(d["notes"])
    assert "Zhang" in text and "PnP" in text


@pytest.mark.parametrize("model,target", [("radial6", 0.0678496), ("Cal3Fisheye", 0.0679371)])
def test_ladybug_wide_models_without_hints(shared_dir, model, target):
    """radial6 / Cal3Fisheye from the corners alone: solved first with Cal3DS2 lenses, then
    converted; reaches the hinted optimum (radial6: Caliber's 0.0678)."""
    import yaml

    d = shared_dir / "ladybug"
    setup_d = yaml.safe_load((d / "setup.yaml").read_text())
    obs_d = json.loads((d / "observations.json").read_text())
    for c in setup_d["cameras"]:
        c["model"], c["fix"] = model, ["s"]
    for c in obs_d["cameras"].values():
        c.pop("initial", None)
    s = setup_from_dict(setup_d, "setup.yaml")
    o = strip_hints(observations_from_dict(obs_d, s, "observations.json"))
    r = calibrate(s, o)
    assert any("solved first with Cal3DS2" in n for n in r.notes)
    assert r.residuals["all"]["rms_px_per_coordinate"] == pytest.approx(target, rel=1e-4)

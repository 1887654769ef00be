"""Degenerate geometry is reported, not solved into nonsense (slrigid.degeneracy).

Each case is built from a synthetic rig whose corners are re-rendered from the truth after
the geometry was made degenerate (0.1 px noise), so only the degeneracy differs from a
healthy rig. Exact degeneracies are refusals (UndeterminedError, CLI exit 2) naming the
cause; near ones are warnings in calibration.json and the summary.
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import yaml

from slrigid.cli import main
from slrigid.driver import calibrate
from slrigid.errors import SolveError, UndeterminedError
from slrigid.factors.reprojection import reprojection_residual
from slrigid.geometry import make_T, rot_axis_angle
from slrigid.io.readers import observations_from_dict, setup_from_dict
from slrigid.model.problem import Problem
from slrigid.sim.synth import make_rig
from slrigid.sim.truth import values_from_truth
from slrigid.solve import verdicts as degeneracy
from slrigid.solve.options import SolveOptions


def load(setup_d, obs_d):
    s = setup_from_dict(copy.deepcopy(setup_d))
    return s, observations_from_dict(copy.deepcopy(obs_d), s)


def rerender(setup_d, obs_d, truth, modify=None, noise=0.1, seed=0):
    """Corners (and initial_pose hints) re-rendered from the truth, after ``modify(problem,
    values)`` changed the truth values; returns the new observations dict."""
    s, o = load(setup_d, obs_d)
    p = Problem.build(s, o)
    tv = values_from_truth(p, truth)
    if modify is not None:
        tv = modify(p, tv)
    rng = np.random.default_rng(seed)
    out = copy.deepcopy(obs_d)
    for ref, spec, T in zip(p.refs, p.specs(), degeneracy.view_poses(p, tv), strict=True):
        e, _ = reprojection_residual(spec, {k: tv[k] for k in spec.keys}, want_jac=False)
        ob = out["configurations"][ref.config]["observations"][ref.index]
        uv = np.asarray(ob["image_points"]) + e.reshape(-1, 2)
        ob["image_points"] = (uv + noise * rng.standard_normal(uv.shape)).tolist()
        ob["initial_pose"] = {"R": T[:3, :3].tolist(), "t": T[:3, 3].tolist()}
    return out


def solve(setup_d, obs_d):
    s, o = load(setup_d, obs_d)
    return calibrate(s, o)


def with_warning(res, fragment: str) -> list[str]:
    hits = [w for w in res.warnings if fragment in w]
    assert hits, res.warnings
    assert any(fragment in line for line in res.summary().splitlines() if "WARNING" in line)
    assert any(fragment in w for w in res.to_dict()["warnings"])
    return hits


@pytest.fixture(scope="module")
def stereo():
    return make_rig("stereo_pair", seed=2, noise_px=0.1)


@pytest.fixture(scope="module")
def gantry():
    return make_rig("spherical_gantry", seed=2, noise_px=0.1)


def test_healthy_rigs_have_no_degeneracy_warning(stereo, gantry):
    for rig in (stereo, gantry):
        res = solve(rig["setup"], rig["observations"])
        assert not [w for w in res.warnings if "deg" in w or "corner" in w], res.warnings


def _square_on(tilt_deg=0.0):
    """modify(): every casual board square-on to camera1 (which sits at the world origin),
    then tilted by ``tilt_deg`` about the board's x axis (even configurations) or y axis."""

    def modify(p, tv):
        tv = dict(tv)
        for v in p.variables:
            if v.role == "casual":
                axis = np.array([1.0, 0, 0]) if v.config % 2 == 0 else np.array([0, 1.0, 0])
                R = rot_axis_angle(axis, np.radians(tilt_deg))
                tv[v.key] = make_T(R, tv[v.key][:3, 3])  # the board's origin stays put
        return tv

    return modify


def test_fronto_parallel_warning(stereo):
    """camera1 sees every board within 2 deg of square-on (determined, barely)."""
    obs = rerender(stereo["setup"], stereo["observations"], stereo["truth"], _square_on(2.0))
    res = solve(stereo["setup"], obs)
    hits = with_warning(res, "fronto-parallel")
    assert any("camera1" in w for w in hits) and not any("camera2" in w for w in hits)


def test_fronto_parallel_exact_is_refused(stereo, tmp_path, capsys):
    """camera1 sees every board exactly square-on: f, the distances and k1, k2 trade exactly,
    so the problem is undetermined: exit 2 naming the cause."""
    setup = stereo["setup"]
    obs = rerender(setup, stereo["observations"], stereo["truth"], _square_on(0.0))
    with pytest.raises(UndeterminedError, match="fronto-parallel"):
        solve(setup, obs)
    s, o = tmp_path / "setup.yaml", tmp_path / "observations.json"
    s.write_text(yaml.safe_dump(setup))
    o.write_text(json.dumps(obs))
    code = main(["calibrate", str(s), str(o), "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and "fronto-parallel" in err and "Traceback" not in err
    assert not (tmp_path / "out" / "calibration.json").exists()


def test_edge_on_warning(stereo):
    """One board turned to 84 deg from square-on in one configuration."""

    def modify(p, tv):
        tv = dict(tv)
        v = p.var("casual", "board", 3)
        T = tv[v.key]
        z = T[:3, 3] / np.linalg.norm(T[:3, 3])  # line of sight from camera1 (world origin)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.column_stack([x, y, z]) @ rot_axis_angle(np.array([0.0, 1.0, 0.0]), np.radians(84))
        tv[v.key] = make_T(R, T[:3, 3])
        return tv

    obs = rerender(stereo["setup"], stereo["observations"], stereo["truth"], modify)
    res = solve(stereo["setup"], obs)
    hits = with_warning(res, "edge-on")
    assert all("configurations[3]" in w for w in hits), hits


def test_too_few_corners_warning(stereo):
    obs = copy.deepcopy(stereo["observations"])
    ob = obs["configurations"][5]["observations"][1]
    ob["image_points"], ob["target_points"] = ob["image_points"][:3], ob["target_points"][:3]
    res = solve(stereo["setup"], obs)
    hits = with_warning(res, "only 3 corners")
    assert "configurations[5].observations[1]" in hits[0]


def test_collinear_points_warning(stereo):
    """One view keeps only the first row of its corners."""
    obs = copy.deepcopy(stereo["observations"])
    ob = obs["configurations"][4]["observations"][1]
    pts = np.asarray(ob["target_points"])
    row = np.flatnonzero(np.isclose(pts[:, 1], pts[0, 1]))
    ob["image_points"] = [ob["image_points"][i] for i in row]
    ob["target_points"] = [ob["target_points"][i] for i in row]
    res = solve(stereo["setup"], obs)
    hits = with_warning(res, "collinear")
    assert "configurations[4].observations[1]" in hits[0]


def test_collinear_single_view_of_a_casual_board_is_refused(stereo):
    """Both views of one configuration collinear: the board's roll about the line is free."""
    obs = copy.deepcopy(stereo["observations"])
    for ob in obs["configurations"][4]["observations"]:
        pts = np.asarray(ob["target_points"])
        row = np.flatnonzero(np.isclose(pts[:, 1], pts[0, 1]))
        ob["image_points"] = [ob["image_points"][i] for i in row]
        ob["target_points"] = [ob["target_points"][i] for i in row]
    with pytest.raises(UndeterminedError, match="collinear"):
        solve(stereo["setup"], obs)


def _gantry_subset(gantry, angles):
    """The configurations with arm_rotation -35 (base turning), arm angles set to ``angles``."""
    obs = copy.deepcopy(gantry["observations"])
    obs["configurations"] = [c for c in obs["configurations"]
                             if c["measured"]["arm_rotation"] == -35.0]
    for c, a in zip(obs["configurations"], angles, strict=False):
        c["measured"]["arm_rotation"] = a
    return rerender(gantry["setup"], obs, gantry["truth"])


def test_still_revolute_joint_warning(gantry):
    """arm_rotation never moves: the arm and camera links trade along it, which the gauge
    analysis finds and pins (6 dof of `arm` instead of 2); the solve is valid up to that
    gauge and warns that the axis cannot be located."""
    obs = _gantry_subset(gantry, [-35.0] * 6)
    res = solve(gantry["setup"], obs)
    hits = with_warning(res, "never moves")
    assert "'arm_rotation'" in hits[0] and "span 0 deg" in hits[0]
    assert res.gauge.dof == 8
    assert res.residuals["all"]["rms_px_per_coordinate"] < 0.15


def test_nearly_still_revolute_joint_warning(gantry):
    """arm_rotation moves by 0.3 deg in all: determined, barely; LM needs ~450 iterations
    along the flat valley (the default cap of 100 exits 1, naming the degeneracy)."""
    obs = _gantry_subset(gantry, [-35.0, -34.9, -34.8, -34.7, -35.0, -34.9])
    s, o = load(gantry["setup"], obs)
    with pytest.raises(SolveError, match="never moves"):
        calibrate(s, o)
    res = calibrate(s, o, options=SolveOptions(max_iterations=1000))
    hits = with_warning(res, "never moves")
    assert "arm_rotation" in hits[0] and "0.3 deg" in hits[0]


def test_detectors_are_functions_of_problem_and_values(stereo):
    s, o = load(stereo["setup"], stereo["observations"])
    p = Problem.build(s, o)
    tv = values_from_truth(p, stereo["truth"])
    for detector in degeneracy.DETECTORS:
        assert detector(p, tv) == []
    assert degeneracy.geometry_warnings(p, tv) == []

"""Variance-component estimation of the noise levels (analysis/vce.py, issue 17)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import yaml

from slrigid.analysis.vce import fit_noise, needs_noise_fit
from slrigid.io.readers import load_observations, load_setup
from slrigid.sim.handeye import make_handeye

SR, ST, PX = 0.05, 0.3, 0.3


def _load(tmp_path, rig: dict, variant_joint=None):
    setup = json.loads(json.dumps(rig["setup"]))
    if variant_joint is not None:
        setup["frames"][1]["joint"] = variant_joint
    (tmp_path / "setup.yaml").write_text(yaml.safe_dump(setup))
    (tmp_path / "observations.json").write_text(json.dumps(rig["observations"]))
    s = load_setup(str(tmp_path / "setup.yaml"))
    return s, load_observations(str(tmp_path / "observations.json"), s)


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    rig = make_handeye("handeye_static", seed=11, noise_px=PX, robot_noise_deg=SR,
                       robot_noise=ST, n_poses=30)
    s, o = _load(tmp_path_factory.mktemp("vce"), rig)
    return fit_noise(s, o, "estimate"), s, o


def test_estimates_near_the_truth_with_intervals(fitted):
    fit, _, _ = fitted
    assert fit.converged
    c, rot, tr = fit.groups
    assert c.sigma == pytest.approx(PX, rel=0.05)
    lo, hi = rot.interval_95()
    assert lo < math.radians(SR) < hi and 0.5 < rot.sigma / math.radians(SR) < 1.5
    lo, hi = tr.interval_95()
    assert lo < ST < hi and 0.5 < tr.sigma / ST < 1.5
    d = fit.to_dict()
    e = d["frames"]["wrist"]["sigma_rotation_deg"]
    assert e["source"] == "estimated" and e["dof"] == pytest.approx(rot.dof)
    assert e["redundancy"] == pytest.approx(rot.redundancy) and 0 < rot.dof < rot.redundancy
    assert e["interval_95"][0] < e["value"] < e["interval_95"][1]
    assert e["value"] == pytest.approx(math.degrees(rot.sigma))
    assert d["cameras"]["camera"]["sigma_px"]["source"] == "estimated"


def test_redundancies_add_up_to_the_degrees_of_freedom(fitted):
    """sum_g r_g = n - u: every residual row's share of the degrees of freedom."""
    fit, _, _ = fitted
    u = fit.estimation
    assert sum(g.redundancy for g in fit.groups) == pytest.approx(u.dof, rel=1e-8)
    assert all(0 < g.redundancy < g.n for g in fit.groups)


def test_redundancy_traces_match_a_dense_inverse(fitted):
    fit, _, _ = fitted
    u = fit.estimation
    H = u._hessian().toarray()
    C = np.linalg.inv(H)
    J = u.J.toarray()
    nr = u.n_res
    tr_c = np.einsum("ij,jk,ik->", J[:nr], C, J[:nr]) / u.sigma**2
    assert fit.groups[0].redundancy == pytest.approx(nr - tr_c, rel=1e-9)
    rows = np.arange(nr, J.shape[0]).reshape(-1, 6)
    rot = sum(np.einsum("ij,jk,ik->", J[r[:3]], C, J[r[:3]]) for r in rows)
    assert fit.groups[1].redundancy == pytest.approx(3 * len(rows) - rot, rel=1e-9)


def test_effective_dof_is_the_helmert_matrix_of_the_residual_covariance(tmp_path):
    """dof_g = 1 / (H^-1)_gg with H_gh = tr(R_gh R_hg), R = I - Jw C Jwᵀ formed densely
    (all rows, whitened); one group alone (no robot noise): dof = n - u."""
    from slrigid.analysis.vce import effective_dof

    rig = make_handeye("handeye_wrist", seed=6, noise_px=PX, robot_noise_deg=SR,
                       robot_noise=ST, n_poses=6)
    s, o = _load(tmp_path, rig)
    fit = fit_noise(s, o, "estimate")
    u = fit.estimation
    w = np.ones(u.J.shape[0])
    w[:u.n_res] = 1.0 / u.sigma
    Jw = u.J.toarray() * w[:, None]
    R = np.eye(len(w)) - Jw @ np.linalg.inv(u._hessian().toarray()) @ Jw.T
    rows = [g.rows for g in fit.groups]
    H = np.array([[np.trace(R[np.ix_(a, b)] @ R[np.ix_(b, a)]) for b in rows] for a in rows])
    dof = 1.0 / np.diag(np.linalg.inv(H))
    # the Hessian is summed from per-observation blocks and J built apart, so H and J^T J
    # agree to rounding only; the Helmert matrix amplifies that (measured 2.6e-8 relative)
    np.testing.assert_allclose([g.dof for g in fit.groups], dof, rtol=1e-6)
    np.testing.assert_allclose([g.redundancy for g in fit.groups],
                               [np.trace(R[np.ix_(a, a)]) for a in rows], rtol=1e-6)
    assert all(g.dof < g.redundancy for g in fit.groups)
    # the corners alone: R is a projection, dof = redundancy = n - u
    plain = fit_noise(s, o, None)
    (c,) = plain.groups
    assert c.dof == pytest.approx(c.redundancy, rel=1e-8)
    assert c.redundancy == pytest.approx(plain.estimation.dof, rel=1e-8)
    # too many unknowns for the dense matrix: the redundancy stands in
    assert effective_dof(u, fit.groups, max_unknowns=10).startswith("the redundancies")
    assert all(g.dof == g.redundancy for g in fit.groups)


def test_given_levels_are_kept_and_the_corners_estimated(tmp_path):
    rig = make_handeye("handeye_wrist", seed=3, noise_px=PX, n_poses=10)
    s, o = _load(tmp_path, rig)
    assert not needs_noise_fit(s) and needs_noise_fit(s.with_variant("given"))
    fit = fit_noise(s, o, "given")
    _, rot, tr = fit.groups
    assert not rot.estimated and rot.sigma == pytest.approx(math.radians(SR))
    assert tr.sigma == ST and fit.groups[0].estimated
    d = fit.to_dict()["frames"]["wrist"]
    assert d["sigma_translation"] == {"value": ST, "source": "given"}
    # the uncertainty block uses the fitted corner noise, at its predictive level
    cal = fit.result.cache["uncertainty"][fit.sigma_px].to_dict()
    assert cal["noise_sigma_px"] == pytest.approx(fit.groups[0].predictive_sigma())
    assert cal["noise_sigma_source"] == "estimated"


def test_cli_writes_the_noise_block_and_refuses_no_redundancy(tmp_path, capsys):
    from slrigid.cli import main

    rig = make_handeye("handeye_static", seed=4, noise_px=PX, n_poses=8)
    d = tmp_path / "rig"
    d.mkdir()
    (d / "setup.yaml").write_text(yaml.safe_dump(rig["setup"]))
    (d / "observations.json").write_text(json.dumps(rig["observations"]))
    s, o = str(d / "setup.yaml"), str(d / "observations.json")
    assert main(["calibrate", s, o, "-o", str(tmp_path / "e"), "--variant", "estimate"]) == 0
    cal = json.loads((tmp_path / "e" / "calibration.json").read_text())
    assert set(cal["noise"]["frames"]["wrist"]) == {"sigma_rotation_deg", "sigma_translation"}
    corners = cal["noise"]["cameras"]["camera"]["sigma_px"]
    assert cal["uncertainty"]["noise_sigma_px"] == corners["uncertainty_value"]
    assert main(["calibrate", s, o, "-o", str(tmp_path / "b")]) == 0  # no noise keys: no block
    assert "noise" not in json.loads((tmp_path / "b" / "calibration.json").read_text())
    one = {**rig["observations"], "configurations": rig["observations"]["configurations"][:1]}
    (d / "observations.json").write_text(json.dumps(one))
    capsys.readouterr()
    assert main(["calibrate", s, o, "-o", str(tmp_path / "x"), "--variant", "estimate"]) == 2
    err = capsys.readouterr().err
    assert s in err and "variants.estimate.wrist.sigma_rotation_deg" in err and "redundancy" in err


def test_a_level_heading_for_zero_stops_at_its_floor(tmp_path):
    """The even half of handeye_wrist seed 45 (8 poses): the data explain the robot
    translations by the corners, its level heads for 0 (a "negative variance component");
    it stops at its floor, the fit says it did not converge, naming the group, and that level
    gets no interval (it crashed on a zero sigma before the floor)."""
    rig = json.loads(json.dumps(make_handeye("handeye_wrist", seed=45, noise_px=PX,
                                             robot_noise_deg=SR, robot_noise=ST)))
    rig["observations"]["configurations"] = rig["observations"]["configurations"][::2]
    s, o = _load(tmp_path, rig)
    fit = fit_noise(s, o, "estimate")
    _, rot, tr = fit.groups
    assert not fit.converged and tr.sigma == pytest.approx(tr.floor) and tr.floor > 0
    assert any("floor" in w and "wrist sigma_translation" in w for w in fit.result.warnings)
    d = fit.to_dict()["frames"]["wrist"]
    assert d["sigma_translation"]["interval_95"] is None
    assert d["sigma_rotation_deg"]["interval_95"] is not None and rot.sigma > rot.floor
    assert fit.uncertainty.error is None


def test_error_bars_use_the_predictive_levels(fitted):
    """The uncertainty block's levels are the estimates raised by sqrt(dof / (dof - 2));
    the solution is the one at the estimated levels; a given level is used as it is."""
    fit, _, _ = fitted
    for g in fit.groups:
        if g.estimated:
            assert g.predictive_sigma() == pytest.approx(g.sigma * math.sqrt(g.dof / (g.dof - 2)))
    assert fit.uncertainty.sigma == pytest.approx(fit.groups[0].predictive_sigma())
    assert fit.estimation.sigma == pytest.approx(fit.groups[0].sigma)
    # every sigma of the block at least the one at the estimated levels, at most by the
    # largest factor of any group
    top = max(g.predictive_sigma() / g.sigma for g in fit.groups)
    a, b = fit.uncertainty.to_dict(), fit.estimation.to_dict()
    for cam, block in b["cameras"].items():
        for name, sd in block["sigma"].items():
            got = a["cameras"][cam]["sigma"][name]
            assert sd * (1 - 1e-9) <= got <= sd * top * (1 + 1e-9), name
    entry = fit.to_dict()["frames"]
    for levels in entry.values():
        for e in levels.values():
            if e["source"] == "estimated":
                assert e["uncertainty_value"] == pytest.approx(
                    e["value"] * math.sqrt(e["dof"] / (e["dof"] - 2)))
    given = dataclasses.replace(fit.groups[1], estimated=False)
    assert given.predictive_sigma() == given.sigma

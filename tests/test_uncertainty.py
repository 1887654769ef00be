"""Uncertainty (slrigid/uncertainty.py): honest covariances, checked by Monte Carlo.

The Monte Carlo machinery is in tests/mc_uncertainty.py. Noise 0.01 px per coordinate:
these tests check the first-order algebra (marginals, chain propagation, projection), so
they run where the first-order approximation must hold. How far it holds at realistic
noise is a property of each rig, measured in docs/uncertainty.md: the synthetic stereo
pair's 25 mm camera sees its boards in the image centre only, its k2 is barely
determined, and at 0.05 px its intrinsics' NEES is already 7 % high (0.3 px: 7x).

Statistical bands are the ones that hold for the number of draws:
- mean NEES of a d-dim block over n draws: n * mean ~ chi2(n d); the 95 % band holds
  for one block, and with 7 blocks (stereo: 2 intrinsics, camera1_T_camera2,
  camera1_T_board in c00; gantry: intrinsics, arm_rotation_T_camera, camera_T_board in
  c00 through the whole chain) the family-wise 95 % band is the 99.3 % band per block
  (Bonferroni). The per-block 95 % figures are in docs/uncertainty.md;
- 95 % coverage of one scalar over n draws: Binomial(n, 0.95), two-sided 99.9 % band
  (a band per scalar; many scalars are tested);
- projection, n = 50: the grid average of the per-point mean 2-D NEES in the chi2(2n)/n
  99 % band (per-point bands over a whole grid are not valid with 50 draws: see _check;
  a per-point 99.9 % band failed on a correct implementation); n = 400 (slow): the spread
  along the predicted worst direction within 15 % at every grid point.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from mc_uncertainty import OPTS, LinearModel, Rig, block_error, run_parallel, statistics
from scipy import stats

import slrigid
from slrigid.analysis.uncertainty import calibration_dict, uncertainty_of
from slrigid.cli import main
from slrigid.driver import calibrate
from slrigid.factors.chain import evaluate_chain
from slrigid.graph.build import to_gtsam_values
from slrigid.sim.synth import write_rig

ROOT = Path(__file__).resolve().parents[1]

NOISE = 0.01
RIGS = ("stereo_pair", "spherical_gantry")


def _check(st: dict, proj_tol: float | None):
    n = st["draws"]
    lo_c = stats.binom.ppf(0.0005, n, 0.95) / n
    hi_c = stats.binom.isf(0.0005, n, 0.95) / n
    pooled = []
    for name, b in st["blocks"].items():
        # 95 % family-wise over the 7 blocks of the two rigs (Bonferroni)
        k, a = n * b["dim"], 0.05 / 7
        lo, hi = stats.chi2.ppf(a / 2, k) / n, stats.chi2.isf(a / 2, k) / n
        assert lo <= b["mean_nees"] <= hi, (name, b, (lo, hi))
        for label, c in b["coverage"].items():
            assert lo_c <= c <= hi_c, (name, label, c, (lo_c, hi_c))
            pooled.append(c)
    for ck, pr in st["proj"].items():
        if proj_tol is None:
            # At one grid point n * mean 2-D NEES ~ chi2(2n). The grid points share the
            # draws, and with 50 draws of a ~90-dim estimate some parameter directions are
            # sampled far from their variance (Marchenko-Pastur), so a per-point band over a
            # grid that probes many directions is not a valid test; the grid average is
            # (its spread is at most one point's): 99 % band, 6 maps of the two rigs.
            m = float(np.mean(pr["mean_nees"]))
            lo_m, hi_m = stats.chi2.ppf(0.005, 2 * n) / n, stats.chi2.isf(0.005, 2 * n) / n
            assert lo_m <= m <= hi_m, (ck, m, (lo_m, hi_m))
        else:
            r = np.asarray(pr["ratio"])
            assert np.all(np.abs(r - 1) <= proj_tol), (ck, r.round(3))
    return float(np.mean(pooled))


@pytest.mark.parametrize("rig", RIGS)
def test_monte_carlo_50_draws(rig):
    """50 noise draws: NEES in the (family-wise) 95 % band, coverage and projection spread
    within the bands that hold for 50 draws."""
    st = statistics(run_parallel(rig, 50, NOISE))
    _check(st, None)
    # E[sigma_hat^2] = sigma^2 only with the dof correction (sigma^2 = SSR / (2N - n_eff)):
    # within 3 standard errors of the 50-draw mean; on the stereo pair (90 parameters,
    # 3072 residuals) the uncorrected estimate would be 2.9 % low, > 6 standard errors
    two_n, n_eff = st["two_n"], st["n_eff"]
    assert st["dof"] == two_n - n_eff
    se = np.sqrt(2.0 / st["dof"]) / np.sqrt(st["draws"])
    assert abs(st["sigma2_mean"] / NOISE**2 - 1) < 3 * se
    if rig == "stereo_pair":
        assert n_eff / two_n > 6 * se


@pytest.mark.slow
@pytest.mark.parametrize("rig", RIGS)
def test_monte_carlo_400_draws(rig):
    """400 draws: NEES in the (family-wise) 95 % band; each scalar's coverage in its binomial band and
    all scalars together covering 93-97 %; projection spread within 15 % everywhere."""
    st = statistics(run_parallel(rig, 400, NOISE, seed0=50_000))
    pooled = _check(st, 0.15)
    assert 0.93 <= pooled <= 0.97


@pytest.mark.parametrize("rig", RIGS)
def test_monte_carlo_errors_are_first_order_exact(rig):
    """What makes each Monte Carlo NEES exactly chi2(d) at NOISE, so that a mean outside its
    band is the draws' own fluctuation (docs/uncertainty.md §7):

    - every block's predicted covariance *is* the covariance of the linearised estimator
      ``delta = -(J'J + P)^-1 J' n``, i.e. ``Jo H^-1 J'J H^-1 Jo'`` (``Jo``: the block's
      first-order map, ``H = J'J + P``, ``P`` the gauge pins), up to the pins' own 1e-6;
    - the solved error, formed as the Monte Carlo forms it (truth minus estimate,
      ``pose_error`` in the parent frame), is ``-Jo delta`` with ``delta`` the Gauss-Newton
      step from the truth: the right-tangent Jacobians, their rotation into the parent
      frame and the error's definition agree, and the solve lands on the linear estimate.
    """
    r = Rig.make(rig)
    lm = LinearModel.make(r)
    for name in lm.kinds:  # measured: 1 within 5e-5 (the pins' share, gauge-dependent block)
        C = lm.predicted(name)
        w = np.linalg.eigvals(np.linalg.solve(C, lm.Jo[name] @ lm.Cx @ lm.Jo[name].T)).real
        assert np.abs(w - 1).max() < 2e-4, (name, w)
    tv = to_gtsam_values(r.problem, r.truth)
    for seed in range(3):
        res = calibrate(r.setup, r.noisy(np.random.default_rng(seed), NOISE), initial=r.truth,
                        gauge_at=r.truth, options=OPTS)
        u = uncertainty_of(res, sigma=NOISE)
        step = res.graph.linearize(tv).optimize()  # Gauss-Newton from the truth
        d = np.zeros(u.n_cols)
        for v in r.problem.variables:
            c = u._cols(v.key)
            d[c[c >= 0]] = np.asarray(step.at(v.key))[c >= 0]
        for name, (kind, spec) in lm.kinds.items():
            e, C, _ = block_error(r, u, kind, spec, res.values)
            x = e + lm.Jo[name] @ d
            # second order in the noise, in the NEES metric relative to the error: measured
            # <= 6e-6 on the gantry, <= 0.009 on the stereo pair (more nonlinear: its barely
            # determined k2; 100x less at 0.001 px); a frame or sign error in the propagation
            # would give O(1)
            tol = 1e-4 if rig == "spherical_gantry" else 0.03
            assert x @ np.linalg.solve(C, x) <= tol * max(1.0, e @ np.linalg.solve(C, e)), (seed, name)


@pytest.mark.parametrize("rig", ["stereo_pair", "spherical_gantry", "two_arm_gantry"])
def test_effective_parameters_equal_jacobian_rank(rig):
    """n_free_parameters - gauge dof is the numerical rank of the data Jacobian."""
    r = Rig.make(rig)
    res = calibrate(r.setup, r.noisy(np.random.default_rng(0), NOISE), initial=r.truth,
                    gauge_at=r.truth)
    u = uncertainty_of(res)
    J = u.J[: u.n_res].toarray()
    J = J / np.linalg.norm(J, axis=0)
    s = np.linalg.svd(J, compute_uv=False)
    rank = int(np.sum(s > 1e-9 * s[0]))
    assert rank == u.n_eff == res.problem.n_free_parameters() - res.gauge.dof
    if res.gauge.dof:  # the numerical gauge basis is the Jacobian's null space
        assert u.N.shape[1] == res.gauge.dof
        assert np.abs(u.J[: u.n_res] @ u.N).max() < 1e-6 * np.abs(u.J).max()


def _gantry():
    r = Rig.make("spherical_gantry")
    res = calibrate(r.setup, r.noisy(np.random.default_rng(3), 0.3), initial=r.truth,
                    gauge_at=r.truth)
    return r, res


def test_marginals_agree_with_scaled_dense_inverse():
    """gtsam.Marginals and the fallback (scaled sparse LU) give the same covariances."""
    r, res = _gantry()
    u = uncertainty_of(res)
    assert u.engine == "gtsam.Marginals"
    keys = [v.key for v in res.problem.variables]
    C1 = u.cov(keys)
    C2 = u._cov_numpy(keys, np.concatenate([[0], np.cumsum([v.dim for v in res.problem.variables])]))
    # the pinned coordinates themselves (sigma ~1e-6 by construction) aside
    off = {v.key: i for v, i in zip(res.problem.variables, np.cumsum(
        [0] + [v.dim for v in res.problem.variables]), strict=False)}
    pinned = [off[pn["key"]] + r for pn in res.gauge.pins for r in pn["rows"]]
    keep = np.setdiff1d(np.arange(len(C1)), pinned)
    C1, C2 = C1[np.ix_(keep, keep)], C2[np.ix_(keep, keep)]
    d = np.sqrt(np.maximum(np.diag(C2), 1e-300))  # compare as correlations
    np.testing.assert_allclose(C1 / np.outer(d, d), C2 / np.outer(d, d), atol=2e-6)


def test_gauge_flags_and_fixed_entries():
    r, res = _gantry()
    out = calibration_dict(res)["uncertainty"]
    assert "error" not in out
    sig = out["cameras"]["camera"]["sigma"]
    assert sig["s"] == 0 and sig["p1"] == 0 and sig["p2"] == 0
    assert all(sig[k] > 0 for k in ("fx", "fy", "cx", "cy", "k1", "k2"))
    # the gantry's gauge: world rotation about / translation along z, and the arm axis's
    # rotation about / translation along x: arm, camera and board poses are conventions
    assert set(out["gauge"]["gauge_referenced_frames"]) == {"arm", "camera", "board"}
    rel = out["relative"]["arm_rotation"]["camera"]
    assert rel["gauge_invariant"] is False
    dirs = np.array(rel["gauge_directions"])
    assert dirs.shape == (2, 6)


def test_stereo_relative_pose_is_the_variable_and_gauge_free():
    r = Rig.make("stereo_pair")
    res = calibrate(r.setup, r.noisy(np.random.default_rng(5), NOISE), initial=r.truth,
                    gauge_at=r.truth)
    u = uncertainty_of(res)
    pr = u.relative_pose("camera1", "camera2")
    assert pr.gauge_invariant
    pv = u.variable_pose(res.problem.var("rigid", "camera2"))  # camera1 is the world
    np.testing.assert_allclose(pr.cov, pv.cov, rtol=1e-9, atol=1e-15)
    d = calibration_dict(res)["uncertainty"]
    rel = d["relative"]["camera1"]["camera2"]
    assert rel["sigma_distance"] > 0 and rel["gauge_invariant"] is True
    assert d["gauge"]["gauge_referenced_frames"] == []
    # the reverse pose camera2_T_camera1 carries the same information
    back = u.relative_pose("camera2", "camera1")
    assert np.linalg.det(back.cov) == pytest.approx(np.linalg.det(pr.cov), rel=1e-6)


def test_projection_jacobian_matches_finite_differences():
    """The analytic projection covariance equals J C J^T with J by central differences
    of the definition's own projection (``Uncertainty.reproject``), at a distance and at
    infinity."""
    import gtsam

    r, res = _gantry()
    u = uncertainty_of(res)
    cam = "camera"
    U, V = u.grid(cam, 4, 3)
    pts = np.column_stack([U.ravel(), V.ravel()])
    keys = [v.key for v in res.problem.variables]
    C = u.cov(keys)
    for d in (u.typical_distance(cam), np.inf):
        chains, fixed, inf = u.projection_setup(cam, pts, d)
        cols = []
        for v in res.problem.variables:
            for i in range(v.dim):
                x = res.values[v.key]
                h = 1e-6 * (max(1.0, abs(x[i])) if v.role == "intrinsics" else 1.0)
                qs = []
                for sgn in (1.0, -1.0):
                    vals = dict(res.values)
                    if v.kind == "pose":
                        xi = np.zeros(6)
                        xi[i] = sgn * h
                        vals[v.key] = x @ gtsam.Pose3.Expmap(xi).matrix()
                    elif v.role == "intrinsics":
                        y = np.array(x, float)
                        y[i] += sgn * h
                        vals[v.key] = y
                    else:
                        vals[v.key] = x + sgn * h
                    qs.append(u.reproject(cam, chains, fixed, inf, vals).ravel())
                cols.append((qs[0] - qs[1]) / (2 * h))
        Jn = np.array(cols).T.reshape(len(pts), 2, -1)
        cov_n = np.einsum("nij,jk,nlk->nil", Jn, C, Jn)
        pu = u.projection(cam, d, uv=pts)
        np.testing.assert_allclose(pu.cov.reshape(-1, 2, 2), cov_n, rtol=2e-4,
                                   atol=1e-6 * np.abs(cov_n).max())


def test_relative_pose_bad_frames():
    r, res = _gantry()
    u = uncertainty_of(res)
    with pytest.raises(slrigid.InputError, match="no frame"):
        u.relative_pose("camera", "nowhere")
    with pytest.raises(slrigid.InputError, match="configuration"):
        u.relative_pose("camera", "board", 999)
    with pytest.raises(slrigid.InputError, match="sigma"):
        uncertainty_of(res, -1.0)


def test_given_sigma_scales_covariances():
    r, res = _gantry()
    a = uncertainty_of(res)
    b = uncertainty_of(res, 2 * a.sigma)
    assert b.sigma_given and not a.sigma_given
    ka, kb = a.intrinsics_sigma("camera"), b.intrinsics_sigma("camera")
    assert kb["fx"] == pytest.approx(2 * ka["fx"], rel=1e-9)
    d = calibration_dict(res, sigma=0.5)["uncertainty"]
    assert d["noise_sigma_source"] == "given" and d["noise_sigma_px"] == 0.5


def test_relative_truth_chain_consistent():
    """``relative_chain`` evaluated at the optimum is the reported pose."""
    r, res = _gantry()
    u = uncertainty_of(res)
    for a, b, ci in (("camera", "board", 3), ("world", "camera", 0), ("arm", "board", 5)):
        T, _ = evaluate_chain(u.relative_chain(a, b, ci), res.values, want_jac=False)
        np.testing.assert_allclose(u.relative_pose(a, b, ci).T, T)
        W = np.linalg.inv(res.world_T(a, ci)) @ res.world_T(b, ci)
        np.testing.assert_allclose(T, W, atol=1e-9)


@pytest.mark.parametrize("name", ["stereo_pair", "spherical_gantry", "two_arm_gantry",
                                  "facing_devices", "ladybug"])
def test_real_datasets_uncertainty_block(shared_dir, name):
    d = shared_dir / name
    setup = slrigid.load_setup(d / "setup.yaml")
    obs = slrigid.load_observations(d / "observations.json", setup)
    res = slrigid.calibrate(setup, obs)
    out = calibration_dict(res)["uncertainty"]
    assert "error" not in out, out.get("error")
    assert out["noise_sigma_source"] == "estimated"
    rms = res.residuals["all"]["rms_px_per_coordinate"]
    # sigma_hat = rms * sqrt(2N / (2N - n_eff)) (no encoder priors in these setups)
    n2 = 2 * obs.n_points
    assert out["noise_sigma_px"] == pytest.approx(rms * np.sqrt(n2 / (n2 - out["n_parameters_effective"])))
    for cam in setup.cameras:
        sig = out["cameras"][cam.name]["sigma"]
        for k, v in sig.items():
            assert (v == 0) == (k in cam.fix), (cam.name, k, v)
            assert np.isfinite(v)
    json.dumps(out, allow_nan=False)


def test_cli_sigma_option(tmp_path):
    d = write_rig("stereo_pair", tmp_path / "rig", seed=2, noise_px=0.1)
    out = tmp_path / "out"
    assert main(["calibrate", str(d / "setup.yaml"), str(d / "observations.json"), "-o", str(out),
                 "--sigma", "0.25"]) == 0
    cal = json.loads((out / "calibration.json").read_text())
    assert cal["uncertainty"]["noise_sigma_px"] == 0.25
    assert cal["uncertainty"]["noise_sigma_source"] == "given"


@pytest.mark.parametrize("bad", ["-1", "0", "nan", "abc"])
def test_cli_bad_sigma(tmp_path, capsys, bad):
    d = write_rig("stereo_pair", tmp_path / "rig", seed=2, noise_px=0.1)
    code = main(["calibrate", str(d / "setup.yaml"), str(d / "observations.json"), "-o",
                 str(tmp_path / "o"), f"--sigma={bad}"])
    assert code == 2
    err = capsys.readouterr().err
    assert "sigma" in err and "Traceback" not in err


def test_unknown_joint_values_get_sigmas_and_gauge_flags():
    """Gantry with the arm angle unknown per configuration: every angle gets a sigma in
    degrees, and all of them are gauge-dependent (the angle's zero is a gauge freedom)."""
    import copy

    from slrigid.io.readers import observations_from_dict, setup_from_dict
    from slrigid.model.problem import Problem
    from slrigid.sim.synth import make_rig
    from slrigid.sim.truth import values_from_truth

    rig = make_rig("spherical_gantry", seed=1, noise_px=0.1)
    sd = copy.deepcopy(rig["setup"])
    for f in sd["frames"]:
        if f["name"] == "arm_rotation":
            f["joint"]["angle"] = "unknown"
    setup = setup_from_dict(sd)
    od = copy.deepcopy(rig["observations"])
    meas = {c["id"]: c["measured"].pop("arm_rotation") for c in od["configurations"]}
    obs = observations_from_dict(od, setup)
    truth = copy.deepcopy(rig["truth"])
    truth["frames"]["arm_rotation"] = {"values": meas}
    tv = values_from_truth(Problem.build(setup, obs), truth)
    res = calibrate(setup, obs, initial=tv, gauge_at=tv)
    d = calibration_dict(res)["uncertainty"]
    assert "error" not in d and d["gauge"]["dof"] == res.gauge.dof == 5
    e = d["frames"]["arm_rotation"]
    sig = e["sigma_values_deg"]
    assert len(sig) == 24 and all(0 < x < 1 for x in sig.values())
    assert sorted(e["gauge_dependent_values"]) == sorted(sig)
    assert "arm_rotation" in d["gauge"]["gauge_referenced_frames"]
    assert d["cameras"]["camera"]["sigma"]["fx"] > 0


def _with_encoder_sigma(folder, tmp_path, sigma_deg=0.05):
    """The rig of ``folder`` with ``sigma_deg`` on every measured revolute joint."""
    raw = yaml.safe_load((folder / "setup.yaml").read_text())
    for frame in raw["frames"]:
        joint = frame["joint"]
        if isinstance(joint, dict) and joint.get("type") == "revolute" and joint.get("angle") == "measured":
            joint["sigma_deg"] = sigma_deg
    (tmp_path / "setup.yaml").write_text(yaml.safe_dump(raw))
    setup = slrigid.load_setup(tmp_path / "setup.yaml")
    assert all(f.joint.sigma is not None for f in setup.frames if f.joint.type == "revolute")
    return setup, slrigid.load_observations(folder / "observations.json", setup)


def _assert_engines_agree(res):
    """gtsam.Marginals and the numpy engine (the scaled factorisation of the same Hessian)
    give the same covariances: as correlations, the pinned coordinates aside."""
    u = uncertainty_of(res)
    assert u.n_encoder_rows > 0
    assert u.engine == "gtsam.Marginals", u.engine_note
    variables = res.problem.variables
    keys = [v.key for v in variables]
    starts = np.concatenate([[0], np.cumsum([v.dim for v in variables])])
    C1 = u.cov(keys)
    C2 = u._cov_numpy(keys, starts)
    first = {v.key: int(a) for v, a in zip(variables, starts[:-1], strict=True)}
    pinned = [first[pn["key"]] + r for pn in res.gauge.pins for r in pn["rows"]]
    keep = np.setdiff1d(np.arange(len(C1)), pinned)
    C1, C2 = C1[np.ix_(keep, keep)], C2[np.ix_(keep, keep)]
    d = np.sqrt(np.maximum(np.diag(C2), 1e-300))
    np.testing.assert_allclose(C1 / np.outer(d, d), C2 / np.outer(d, d), atol=2e-6)
    np.testing.assert_allclose(np.diag(C1)[d > 0], np.diag(C2)[d > 0], rtol=1e-4)


def test_encoder_sigma_marginals_engine_synthetic(tmp_path):
    """Encoder ``sigma_deg`` on the gantry's joints: the Marginals graph is the solve's own
    builder with the pixel noise. (Sliced from the batched solve graph, it lost the
    intrinsics holds, encoder priors and gauge pins, and the block fell back to numpy.)"""
    setup, obs = _with_encoder_sigma(ROOT / "data" / "spherical_gantry", tmp_path)
    _assert_engines_agree(calibrate(setup, obs))


def test_encoder_sigma_marginals_engine_shared_gantry(shared_dir, tmp_path):
    """The issue's reproduction: the shared spherical gantry, ``sigma_deg: 0.05`` on both
    joints, reported "numpy" before the fix."""
    setup, obs = _with_encoder_sigma(shared_dir / "spherical_gantry", tmp_path)
    res = calibrate(setup, obs)
    assert calibration_dict(res)["uncertainty"]["engine"] == "gtsam.Marginals"
    _assert_engines_agree(res)

"""Robust solving: per-corner Huber/Cauchy losses and iterative outlier rejection.

- the loss functions are GTSAM's mEstimators; the per-image factor with the loss per
  corner has exactly the cost and gradient of one GTSAM robust factor per corner, and
  its Jacobian equals central differences;
- acceptance (issue 6): with 5 % of the corners of a synthetic rig moved by 5-50 px, the
  robust solve lands within 1 sigma of the clean solution (sigma from gtsam.Marginals of
  the clean solve, scaled by its residual sigma) and flags >= 95 % of the moved corners;
  plain LM does neither;
- the CLI options, their bad values (exit 2) and the ``rejected`` list in calibration.json.
"""

from __future__ import annotations

import dataclasses
import json

import gtsam
import numpy as np
import pytest
import yaml

from slrigid.cli import main
from slrigid.driver import calibrate
from slrigid.errors import SolveError
from slrigid.factors.lens import MODELS
from slrigid.factors.reprojection import ReprojectionSpec, make_reprojection_factor, reprojection_residual
from slrigid.factors.robust import Loss, make_robust_reprojection_factor, parse_loss, robustify
from slrigid.io.readers import observations_from_dict, setup_from_dict
from slrigid.model.problem import Problem
from slrigid.sim.synth import make_rig
from slrigid.sim.truth import values_from_truth
from slrigid.solve.options import SolveOptions

LOSSES = [Loss("huber", 1.5), Loss("cauchy", 0.7)]


@pytest.mark.parametrize("loss", LOSSES, ids=str)
def test_loss_matches_gtsam_mestimator(loss):
    m = loss.gtsam_mestimator()
    s = np.concatenate([[0.0, 1e-9, 1e-4], np.linspace(0.01, 60, 200)])
    np.testing.assert_allclose(loss.rho(s), [m.loss(x) for x in s], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(loss.weight(s), [m.weight(x) for x in s], rtol=1e-12)
    g, h = loss.g_h(s)
    np.testing.assert_allclose(0.5 * (g * s) ** 2, loss.rho(s), rtol=1e-10, atol=1e-20)
    # h = g'/s by central differences (away from 0 and the Huber knee)
    t = s[(s > 0.05) & (np.abs(s - loss.scale) > 1e-3)]
    dg = (loss.g_h(t + 1e-6)[0] - loss.g_h(t - 1e-6)[0]) / 2e-6
    np.testing.assert_allclose(loss.g_h(t)[1] * t, dg, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize(
    ("text", "want"),
    [("huber:1.5", Loss("huber", 1.5)), ("Cauchy:2", Loss("cauchy", 2.0)),
     ("huber:1:image", Loss("huber", 1.0, "image")), ("none", None), (None, None)],
)
def test_parse_loss(text, want):
    assert parse_loss(text) == want


def one_image_spec(rng, n=12):
    """A camera_T_target pose variable (key 1) and Cal3DS2 intrinsics (key 2), noisy corners."""
    from slrigid.factors.chain import Term

    model = MODELS["Cal3DS2"]
    params = np.array([500.0, 505.0, 0.0, 320.0, 240.0, -0.1, 0.01, 0.0, 0.0])
    T = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.1, -0.2, 0.05), np.array([0.05, -0.02, 1.2])).matrix()
    P = np.column_stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-0.2, 0.2, n), np.zeros(n)])
    uv, _, _ = model.project(params, P @ T[:3, :3].T + T[:3, 3], want_jac=False)
    uv = uv + rng.normal(0, 0.5, uv.shape)
    uv[:3] += rng.normal(0, 20, (3, 2))  # a few gross outliers
    spec = ReprojectionSpec([Term("pose", key=1)], 2, model, uv, P, np.ones(9))
    spec.key_kinds = {1: "pose", 2: "cal3ds2"}
    vals = gtsam.Values()
    vals.insert(1, gtsam.Pose3(T))
    vals.insert(2, gtsam.Cal3DS2(params))
    return spec, vals, {1: T, 2: params}


@pytest.mark.parametrize("loss", LOSSES, ids=str)
def test_per_corner_factor_equals_gtsam_per_corner_robust_factors(loss):
    """Same cost, and the same gradient A^T b, as one gtsam Robust factor per corner."""
    rng = np.random.default_rng(1)
    spec, vals, _ = one_image_spec(rng)
    mine = make_robust_reprojection_factor(spec, loss)
    theirs = gtsam.NonlinearFactorGraph()
    for j in range(len(spec.image_points)):
        sj = dataclasses.replace(spec, image_points=spec.image_points[j:j + 1],
                                 target_points=spec.target_points[j:j + 1])
        noise = gtsam.noiseModel.Robust.Create(loss.gtsam_mestimator(),
                                               gtsam.noiseModel.Isotropic.Sigma(2, 1.0))
        theirs.add(make_reprojection_factor(sj, noise=noise))
    assert mine.error(vals) == pytest.approx(theirs.error(vals), rel=1e-12)
    e, _ = reprojection_residual(spec, {1: vals.atPose3(1).matrix(), 2: vals.atCal3DS2(2).vector()},
                                 want_jac=False)
    assert mine.error(vals) == pytest.approx(loss.rho(np.hypot(*e.reshape(-1, 2).T)).sum(), rel=1e-12)
    order = gtsam.Ordering()  # the factor's key order: intrinsics, then the pose
    order.push_back(2)
    order.push_back(1)
    A1, b1 = mine.linearize(vals).jacobian()
    g_theirs = theirs.linearize(vals).hessian(order)[1]
    np.testing.assert_allclose(A1.T @ b1, g_theirs, rtol=1e-9, atol=1e-9 * np.abs(g_theirs).max())
    # and the image-level variant is GTSAM's robust noise model on the whole factor
    img = make_robust_reprojection_factor(spec, Loss(loss.kind, loss.scale, "image"))
    assert img.error(vals) == pytest.approx(float(loss.rho(np.linalg.norm(e))), rel=1e-12)


@pytest.mark.parametrize("loss", LOSSES, ids=str)
def test_robustify_jacobian_central_differences(loss):
    rng = np.random.default_rng(2)
    spec, _, v = one_image_spec(rng)
    e, jac = reprojection_residual(spec, v)
    _, jr = robustify(e, jac, loss)

    def r_of(vv):
        ee, _ = reprojection_residual(spec, vv, want_jac=False)
        return robustify(ee, None, loss)[0]

    for key, dim in ((1, 6), (2, 9)):
        cols = []
        for i in range(dim):
            d = np.zeros(dim)
            eps = 1e-6 if key == 1 else 1e-6 * max(1.0, abs(v[2][i]))
            d[i] = eps
            vp, vm = dict(v), dict(v)
            if key == 1:
                vp[1] = v[1] @ gtsam.Pose3.Expmap(d).matrix()
                vm[1] = v[1] @ gtsam.Pose3.Expmap(-d).matrix()
            else:
                vp[2], vm[2] = v[2] + d, v[2] - d
            cols.append((r_of(vp) - r_of(vm)) / (2 * eps))
        Jn = np.stack(cols, axis=1)
        assert np.max(np.abs(jr[key] - Jn)) / np.abs(Jn).max() < 1e-6, key


# --------------------------------------------------------------------------- acceptance
def contaminate(obs, rng, fraction=0.05, lo=5.0, hi=50.0):
    """Move ``fraction`` of all corners by ``lo``..``hi`` px in random directions."""
    allc = [(ci, oi, j) for ci, oi, _, ob in obs.iter_observations() for j in range(len(ob.image_points))]
    pick = rng.choice(len(allc), int(round(fraction * len(allc))), replace=False)
    moved = {allc[i] for i in pick}
    cfgs = []
    for ci, cfg in enumerate(obs.configurations):
        new = []
        for oi, ob in enumerate(cfg.observations):
            uv = ob.image_points.copy()
            for j in range(len(uv)):
                if (ci, oi, j) in moved:
                    a = rng.uniform(0, 2 * np.pi)
                    uv[j] += rng.uniform(lo, hi) * np.array([np.cos(a), np.sin(a)])
            new.append(dataclasses.replace(ob, image_points=uv))
        cfgs.append(dataclasses.replace(cfg, observations=tuple(new)))
    ids = {(obs.configurations[ci].id, obs.configurations[ci].observations[oi].camera,
            obs.configurations[ci].observations[oi].target, j) for ci, oi, j in moved}
    return dataclasses.replace(obs, configurations=tuple(cfgs)), ids


def worst_sigma_ratio(clean, res):
    """max over every estimated coordinate of |robust - clean| / sigma (clean's Marginals x
    the clean residual sigma); pinned or fixed coordinates (sigma < 1e-5) skipped."""
    p = clean.problem
    s2 = 2 * clean.solver["final_error"] / (2 * p.obs.n_points - p.n_free_parameters())
    M = gtsam.Marginals(clean.graph, clean.gtsam_values)
    worst, where = 0.0, None
    for v in p.variables:
        w = res.problem.var(v.role, v.name, v.config)
        assert w is not None, v.label(p)
        sd = np.sqrt(np.diag(np.atleast_2d(M.marginalCovariance(v.key))) * s2)
        a, b = clean.values[v.key], res.values[w.key]
        if v.kind == "pose":
            d = gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(a) @ b))
        else:
            d = np.atleast_1d(np.asarray(b, float) - np.asarray(a, float))
        if v.role == "intrinsics":
            cam = p.setup.groups()[v.name][0]
            sd = np.where([n in cam.fix for n in cam.param_names], 0.0, sd)
        ok = sd > 1e-5
        if ok.any():
            r = float(np.max(np.abs(d[ok]) / sd[ok]))
            if r > worst:
                worst, where = r, v.label(p)
    return worst, where


@pytest.fixture(scope="module")
def contaminated():
    rig = make_rig("ladybug", seed=2, noise_px=0.2)
    setup = setup_from_dict(rig["setup"])
    obs = observations_from_dict(rig["observations"], setup)
    tv = values_from_truth(Problem.build(setup, obs), rig["truth"])
    bad, moved = contaminate(obs, np.random.default_rng(5))
    clean = calibrate(setup, obs, gauge_at=tv)
    return setup, obs, bad, moved, tv, clean


def flagged_fraction(res, moved):
    got = {(r["configuration"], r["camera"], r["target"], r["corner"]) for r in res.rejected or []}
    return len(got & moved) / len(moved), len(got - moved)


@pytest.mark.parametrize("loss", ["huber:1.5", None])
def test_robust_solve_lands_on_clean_solution(contaminated, loss):
    setup, obs, bad, moved, tv, clean = contaminated
    assert len(moved) >= 70
    res = calibrate(setup, bad, gauge_at=tv, options=SolveOptions(loss=loss, reject=4.0))
    worst, where = worst_sigma_ratio(clean, res)
    assert worst < 1.0, (worst, where)
    frac, false = flagged_fraction(res, moved)
    assert frac >= 0.95
    assert false <= 3  # Gaussian tail beyond 4 sigma: ~0.5 expected among ~1400 corners
    for r in res.rejected:  # residuals at the final optimum: the displacement (5-50 px)
        if (r["configuration"], r["camera"], r["target"], r["corner"]) in moved:
            assert 4.0 < r["residual_norm_px"] < 51.0 and r["reason"] == "residual"
    d = res.to_dict()
    assert d["outlier_rejection"]["stable"] and d["outlier_rejection"]["n_rejected"] == len(d["rejected"])
    assert d["residuals"]["all"]["rms_px_per_coordinate"] < 0.25  # the inliers' noise is 0.2
    assert not [w for w in d["warnings"] if "noise floor" in w]  # the kept corners fit


def test_plain_lm_does_not(contaminated):
    """Plain LM (without the restarts of a suspected local minimum) lands many sigma off
    and flags nothing."""
    setup, obs, bad, moved, tv, clean = contaminated
    plain = calibrate(setup, bad, gauge_at=tv, options=SolveOptions(restart=False))
    assert any(w.startswith("local minimum suspected") for w in plain.warnings)
    worst, _ = worst_sigma_ratio(clean, plain)
    assert worst > 5.0
    assert plain.rejected is None and flagged_fraction(plain, moved)[0] == 0.0
    assert "rejected" not in plain.to_dict()


@pytest.mark.slow
@pytest.mark.parametrize(("rig_name", "seed"), [("ladybug", 3), ("ladybug", 4), ("adhoc_cluster", 2)])
def test_acceptance_more_rigs(rig_name, seed):
    rig = make_rig(rig_name, seed=seed, noise_px=0.2)
    setup = setup_from_dict(rig["setup"])
    obs = observations_from_dict(rig["observations"], setup)
    tv = values_from_truth(Problem.build(setup, obs), rig["truth"])
    bad, moved = contaminate(obs, np.random.default_rng(seed + 3))
    clean = calibrate(setup, obs, gauge_at=tv)
    res = calibrate(setup, bad, gauge_at=tv, options=SolveOptions(loss="huber:1.5", reject=4.0))
    assert worst_sigma_ratio(clean, res)[0] < 1.0
    assert flagged_fraction(res, moved)[0] >= 0.95
    plain = calibrate(setup, bad, gauge_at=tv, options=SolveOptions(restart=False, max_iterations=300))
    assert worst_sigma_ratio(clean, plain)[0] > 5.0


@pytest.mark.slow
def test_plain_lm_with_restarts_refuses_or_is_far(contaminated):
    setup, obs, bad, moved, tv, clean = contaminated
    try:
        plain = calibrate(setup, bad, gauge_at=tv)
    except SolveError as e:
        assert "noise floor" in str(e)
    else:
        assert worst_sigma_ratio(clean, plain)[0] > 5.0 and plain.warnings


@pytest.mark.slow
@pytest.mark.parametrize("loss", ["cauchy:1", "huber:1.5:image"])
def test_loss_alone(contaminated, loss):
    """Without rejection: Cauchy per corner lands within 1 sigma; Huber on whole images
    (GTSAM's robust noise model on the per-image factor) does not."""
    setup, obs, bad, moved, tv, clean = contaminated
    res = calibrate(setup, bad, gauge_at=tv, options=SolveOptions(loss=loss))
    worst, where = worst_sigma_ratio(clean, res)
    if loss.endswith(":image"):
        assert worst > 3.0
    else:
        assert worst < 1.0, (worst, where)
        assert any("huber:1 optimum" in n for n in res.notes)
    assert res.solver["loss"] == str(parse_loss(loss))


def test_noiseless_rejects_nothing_and_one_bad_image_is_dropped():
    """Noiseless data: nothing rejected (sigma floor). An image whose corners are all
    moved is dropped as a whole and listed corner by corner."""
    rig = make_rig("ladybug", seed=1, noise_px=0.0)
    setup = setup_from_dict(rig["setup"])
    obs = observations_from_dict(rig["observations"], setup)
    tv = values_from_truth(Problem.build(setup, obs), rig["truth"])
    res = calibrate(setup, obs, gauge_at=tv, options=SolveOptions(reject=4.0))
    assert res.rejected == [] and res.rejection["stable"]
    assert res.residuals["all"]["rms_px_per_coordinate"] < 1e-6
    # all corners of one image scrambled (a wrong detection): the image goes
    ci, oi = 2, 0
    ob = obs.configurations[ci].observations[oi]
    uv = ob.image_points + np.random.default_rng(0).normal(0, 30, ob.image_points.shape)
    cfgs = list(obs.configurations)
    c = cfgs[ci]
    cfgs[ci] = dataclasses.replace(c, observations=(dataclasses.replace(ob, image_points=uv),)
                                   + c.observations[1:])
    bad = dataclasses.replace(obs, configurations=tuple(cfgs))
    res = calibrate(setup, bad, gauge_at=tv, options=SolveOptions(loss="huber:1", reject=4.0))
    mine = [r for r in res.rejected if r["configuration"] == c.id and r["camera"] == ob.camera]
    assert sorted(r["corner"] for r in mine) == list(range(len(uv)))
    assert len(res.rejected) == len(uv)
    assert res.residuals["all"]["rms_px_per_coordinate"] < 1e-5


# --------------------------------------------------------------------------- CLI
@pytest.fixture
def cli_files(tmp_path):
    rig = make_rig("adhoc_cluster", seed=1, noise_px=0.1)
    od = rig["observations"]
    ob = od["configurations"][0]["observations"][0]
    ob["image_points"][3] = [ob["image_points"][3][0] + 30.0, ob["image_points"][3][1] - 12.0]
    s, o = tmp_path / "setup.yaml", tmp_path / "observations.json"
    s.write_text(yaml.safe_dump(rig["setup"], sort_keys=False))
    o.write_text(json.dumps(od))
    return tmp_path, s, o, ob


def test_cli_loss_and_reject(cli_files, capsys):
    tmp, s, o, ob = cli_files
    code = main(["calibrate", str(s), str(o), "-o", str(tmp / "out"), "--loss", "huber:1", "--reject"])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    assert "outlier rejection" in cap.out
    cal = json.loads((tmp / "out" / "calibration.json").read_text())
    assert cal["solver"]["loss"] == "huber:1"
    assert cal["outlier_rejection"]["k_sigma"] == 4.0
    hit = [r for r in cal["rejected"] if r["corner"] == 3 and r["camera"] == ob["camera"]
           and r["configuration"] == "c00"]
    assert len(hit) == 1
    r = hit[0]
    assert set(r) >= {"configuration", "camera", "target", "image", "corner", "residual_px",
                      "residual_norm_px", "reason"}
    assert r["residual_norm_px"] == pytest.approx(np.hypot(30.0, 12.0), rel=0.05)


@pytest.mark.parametrize(
    ("args", "words"),
    [(["--loss", "tukey:2"], "unknown loss 'tukey'"), (["--loss", "huber"], "threshold"),
     (["--loss", "huber:-1"], "positive"), (["--loss", "huber:abc"], "not a number"),
     (["--loss", "huber:1:pixel"], "'pixel'"), (["--reject", "0"], "positive"),
     (["--reject", "x"], "invalid")],
)
def test_cli_bad_robust_options_exit_2(cli_files, capsys, args, words):
    tmp, s, o, _ = cli_files
    code = main(["calibrate", str(s), str(o), "-o", str(tmp / "out"), *args])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err and words in err, err
    assert not (tmp / "out" / "calibration.json").exists()


def _bench(seeds=(2, 3, 4)):  # pragma: no cover - `python tests/test_robust.py` (BENCHMARKS.md)
    import time

    rows = [("least squares", {"restart": False}), ("huber:1.5", {"loss": "huber:1.5"}),
            ("cauchy:1", {"loss": "cauchy:1"}), ("huber:1.5:image", {"loss": "huber:1.5:image"}),
            ("--reject 4", {"reject": 4.0}), ("huber:1.5 --reject 4", {"loss": "huber:1.5", "reject": 4.0}),
            ("cauchy:1 --reject 4", {"loss": "cauchy:1", "reject": 4.0})]
    for rig_name in ("ladybug", "adhoc_cluster"):
        for seed in seeds:
            rig = make_rig(rig_name, seed=seed, noise_px=0.2)
            setup = setup_from_dict(rig["setup"])
            obs = observations_from_dict(rig["observations"], setup)
            tv = values_from_truth(Problem.build(setup, obs), rig["truth"])
            bad, moved = contaminate(obs, np.random.default_rng(seed + 3))
            clean = calibrate(setup, obs, gauge_at=tv)
            print(f"{rig_name} seed {seed}: {obs.n_points} corners, {len(moved)} moved")
            for label, kw in rows:
                t = time.perf_counter()
                try:
                    res = calibrate(setup, bad, gauge_at=tv, options=SolveOptions(**kw))
                except Exception as exc:  # noqa: BLE001
                    print(f"  {label:<22} failed: {exc}")
                    continue
                dt = time.perf_counter() - t
                worst, where = worst_sigma_ratio(clean, res)
                frac, false = flagged_fraction(res, moved)
                print(f"  {label:<22} worst {worst:8.3f} sigma ({where}), flagged {100 * frac:5.1f} %, "
                      f"false {false}, {dt:.2f} s")


if __name__ == "__main__":  # pragma: no cover
    _bench()

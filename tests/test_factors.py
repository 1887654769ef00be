"""Factor contract: analytic Jacobians equal central differences through ``retract``.

Every term kind (constant, pose, inverse pose, revolute/prismatic with unknown value,
unknown gain) and every lens model, at zero and at non-zero error.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from slrigid.factors.chain import Term, evaluate_chain
from slrigid.factors.lens import MODELS
from slrigid.factors.priors import make_pin_factor
from slrigid.factors.reprojection import (
    ReprojectionSpec,
    make_reprojection_factor,
    reprojection_residual,
)
from slrigid.init.pose_fit import pose_residual

RNG = np.random.default_rng(12)


def rand_pose(rng, rot=0.3, trans=0.2):
    return gtsam.Pose3.Expmap(np.concatenate([rng.normal(0, rot, 3), rng.normal(0, trans, 3)]))


def retract(kind, x, d):
    if kind == "pose":
        return x @ gtsam.Pose3.Expmap(d).matrix()
    if kind == "scalar":
        return x + d[0]
    return x + d


def numeric_jac(f, vals, key, kind, dim, eps):
    cols = []
    for i in range(dim):
        d = np.zeros(dim)
        d[i] = eps
        vp, vm = dict(vals), dict(vals)
        vp[key] = retract(kind, vals[key], d)
        vm[key] = retract(kind, vals[key], -d)
        cols.append((f(vp) - f(vm)) / (2 * eps))
    return np.stack(cols, axis=1)


def make_chain(rng):
    """camera_T_target = C0 * X1^-1 * Rev(q2*s3 + off) * X4 * Pri(q5) * C6 * Rev(meas*s7)^-1."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    axis2 = rng.normal(size=3)
    axis2 /= np.linalg.norm(axis2)
    terms = [
        Term("const", const=rand_pose(rng).matrix()),
        Term("pose", inverse=True, key=1),
        Term("revolute", key=2, scale_key=3, axis=axis, offset=0.1),
        Term("pose", key=4),
        Term("prismatic", key=5, axis=axis2),
        Term("const", const=rand_pose(rng).matrix()),
        Term("revolute", inverse=True, value=0.4, scale_key=7, axis=axis2),
    ]
    vals = {
        1: rand_pose(rng).matrix(),
        2: 0.3,
        3: 1.02,
        4: rand_pose(rng).matrix(),
        5: 0.05,
        7: 0.97,
    }
    kinds = {1: "pose", 2: "scalar", 3: "scalar", 4: "pose", 5: "scalar", 7: "scalar"}
    return terms, vals, kinds


def lens_params(model):
    p = np.zeros(model.dim)
    p[:5] = [800.0, 790.0, 0.5, 320.0, 240.0]
    p[5:] = RNG.normal(0, 0.02, model.dim - 5)
    p[5] = -0.2
    return p


@pytest.mark.parametrize("model_name", sorted(MODELS))
@pytest.mark.parametrize("noisy", [False, True])
def test_reprojection_jacobians(model_name, noisy):
    rng = np.random.default_rng(3)
    terms, vals, kinds = make_chain(rng)
    model = MODELS[model_name]
    T, _ = evaluate_chain(terms, vals, want_jac=False)
    # target points placed in front of the camera
    pts_cam = np.column_stack([rng.uniform(-0.3, 0.3, 20), rng.uniform(-0.2, 0.2, 20),
                               rng.uniform(1.0, 2.0, 20)])
    Tinv = np.linalg.inv(T)
    P = pts_cam @ Tinv[:3, :3].T + Tinv[:3, 3]
    params = lens_params(model)
    uv, _, _ = model.project(params, pts_cam, want_jac=False)
    if noisy:
        uv = uv + rng.normal(0, 2.0, uv.shape)
    free = np.ones(model.dim)
    spec = ReprojectionSpec(terms, 100, model, uv, P, free)
    vals[100] = params
    kinds[100] = "vector"
    spec.key_kinds = {k: kinds[k] for k in spec.keys}
    e, jac = reprojection_residual(spec, vals)
    if not noisy:
        assert np.max(np.abs(e)) < 1e-9
    else:
        assert np.max(np.abs(e)) > 0.1
    f = lambda v: reprojection_residual(spec, v, want_jac=False)[0]  # noqa: E731
    for k in spec.keys:
        dim = {"pose": 6, "scalar": 1, "vector": model.dim}[kinds[k]]
        eps = 1e-6 if kinds[k] != "vector" else 1e-7 * max(1.0, np.abs(params).max())
        Jn = numeric_jac(f, vals, k, kinds[k], dim, eps)
        scale = max(np.abs(Jn).max(), 1e-12)
        assert np.max(np.abs(jac[k] - Jn)) / scale < 1e-6, (k, np.max(np.abs(jac[k] - Jn)) / scale)


def test_lens_point_jacobian():
    for model in MODELS.values():
        params = lens_params(model)
        pts = np.array([[0.1, -0.2, 1.5], [-0.3, 0.25, 1.1]])
        _, _, Jx = model.project(params, pts)
        for i in range(3):
            d = np.zeros(3)
            d[i] = 1e-7
            up = model.project(params, pts + d, want_jac=False)[0]
            um = model.project(params, pts - d, want_jac=False)[0]
            Jn = (up - um) / 2e-7
            assert np.allclose(Jx[:, :, i], Jn, rtol=1e-6, atol=1e-6 * np.abs(Jn).max())


def test_cal3ds2_matches_gtsam():
    params = np.array([810.0, 790.0, 0.7, 320.0, 240.0, -0.21, 0.05, 1e-3, -2e-3])
    K = gtsam.Cal3DS2(params)
    pts = np.array([[0.1, -0.2, 1.5], [-0.3, 0.25, 1.1], [0.4, 0.3, 2.0]])
    uv, Jp, _ = MODELS["Cal3DS2"].project(params, pts)
    for i, p in enumerate(pts):
        Dcal = np.zeros((2, 9), order="F")
        Dp = np.zeros((2, 2), order="F")
        g = K.uncalibrate(p[:2] / p[2], Dcal, Dp)
        assert np.allclose(g, uv[i], atol=1e-10)
        assert np.allclose(Dcal, Jp[i], atol=1e-9)


def test_custom_factor_wiring_matches_pure_function():
    """gtsam.CustomFactor linearization == the pure residual's Jacobians (key order, sign)."""
    rng = np.random.default_rng(5)
    X = rand_pose(rng)
    terms = [Term("pose", inverse=True, key=gtsam.symbol("x", 0)),
             Term("const", const=rand_pose(rng).matrix())]
    kcal = gtsam.symbol("k", 0)
    params = np.array([800.0, 800.0, 0.0, 320.0, 240.0, -0.1, 0.01, 0.0, 0.0])
    P = np.column_stack([rng.uniform(-0.2, 0.2, 8), rng.uniform(-0.2, 0.2, 8), np.zeros(8)])
    T, _ = evaluate_chain(terms, {terms[0].key: X.matrix()}, want_jac=False)
    uv, _, _ = MODELS["Cal3DS2"].project(params, P @ T[:3, :3].T + T[:3, 3] + [0, 0, 1.5],
                                         want_jac=False)
    spec = ReprojectionSpec(terms, kcal, MODELS["Cal3DS2"], uv, P, np.ones(9))
    spec.key_kinds = {terms[0].key: "pose", kcal: "cal3ds2"}
    fac = make_reprojection_factor(spec)
    v = gtsam.Values()
    v.insert(terms[0].key, X)
    v.insert(kcal, gtsam.Cal3DS2(params))
    lin = fac.linearize(v)
    A, b = lin.jacobian()
    e, jac = reprojection_residual(spec, {terms[0].key: X.matrix(), kcal: params})
    assert np.allclose(-b, e)
    assert np.allclose(A, np.hstack([jac[kcal], jac[terms[0].key]]))
    assert np.isclose(fac.error(v), 0.5 * e @ e)


def test_pose_residual_jacobians():
    rng = np.random.default_rng(8)
    terms, vals, kinds = make_chain(rng)
    Q = rand_pose(rng).matrix()
    L = 2.0
    e, jac = pose_residual(terms, Q, L, vals, True, gtsam)
    f = lambda v: pose_residual(terms, Q, L, v, False, gtsam)[0]  # noqa: E731
    for k, J in jac.items():
        Jn = numeric_jac(f, vals, k, kinds[k], 6 if kinds[k] == "pose" else 1, 1e-6)
        assert np.max(np.abs(J - Jn)) / np.abs(Jn).max() < 1e-6


def test_pin_factor_jacobian():
    rng = np.random.default_rng(9)
    X0 = rand_pose(rng)
    X = X0.compose(gtsam.Pose3.Expmap(rng.normal(0, 0.1, 6)))
    f = make_pin_factor(1, "pose", X0.matrix(), [0, 4], 1.0)
    v = gtsam.Values()
    v.insert(1, X)
    A, b = f.linearize(v).jacobian()
    for i in range(6):
        d = np.zeros(6)
        d[i] = 1e-6
        vp, vm = gtsam.Values(), gtsam.Values()
        vp.insert(1, X.retract(d))
        vm.insert(1, X.retract(-d))
        num = (f.unwhitenedError(vp) - f.unwhitenedError(vm)) / 2e-6
        assert np.allclose(A[:, i], num, atol=1e-7)


def test_batch_factor_equals_one_factor_per_image():
    """A batch factor (several images of one camera, different chains and corner counts) has
    the per-image residuals stacked and their Jacobians in its keys' columns, zero rows where
    an image does not use a key; the graph errors agree."""
    from slrigid.factors.reprojection import batch_keys, batch_residual
    from slrigid.graph.build import BATCH, batches, build_graph, to_gtsam_values
    from slrigid.io.readers import observations_from_dict, setup_from_dict
    from slrigid.model.problem import Problem
    from slrigid.sim.synth import make_rig
    from slrigid.sim.truth import values_from_truth

    rig = make_rig("two_arm_gantry", seed=3, noise_px=0.3)  # chains through joints and scales
    s = setup_from_dict(rig["setup"])
    o = observations_from_dict(rig["observations"], s)
    p = Problem.build(s, o)
    vals = values_from_truth(p, rig["truth"])
    specs = p.specs()
    specs[1].image_points = specs[1].image_points[:-5]  # unequal corner counts in a batch
    specs[1].target_points = specs[1].target_points[:-5]
    groups = batches(specs, BATCH)
    assert max(len(g) for g in groups) == BATCH and len(groups) < len(specs)
    for g in groups:
        keys = batch_keys(g)
        e, jac = batch_residual(g, keys, vals, True)
        r0 = 0
        for sp in g:
            e1, j1 = reprojection_residual(sp, vals, True)
            r1 = r0 + len(e1)
            np.testing.assert_allclose(e[r0:r1], e1, rtol=0, atol=1e-12)
            for k, J in zip(keys, jac, strict=True):
                want = j1[k] if k in j1 else np.zeros_like(J[r0:r1])
                np.testing.assert_allclose(J[r0:r1], want, rtol=1e-12, atol=1e-9)
            r0 = r1
        assert r0 == len(e)
    graph, full = build_graph(p, vals, None)  # the problem's own (untruncated) specs
    err = sum(0.5 * np.sum(reprojection_residual(sp, vals, False)[0] ** 2) for sp in full)
    n_rep = len(batches(full, BATCH))
    gv = to_gtsam_values(p, vals)
    assert sum(graph.at(i).error(gv) for i in range(n_rep)) == pytest.approx(err, rel=1e-12)

"""The batched chains (``ChainStack``) against ``evaluate_chain`` per chain, and the batched
pose residuals of the initialisation's pose-level fit (``PoseFit``) against the per-chain
``pose_residual`` (GTSAM's Logmap); the SE(3) kernels are tests/test_geometry.py's."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from slrigid.factors.chain import Term, chain_keys, evaluate_chain, evaluate_chain_left, simplify
from slrigid.factors.values import insert_value, read_value
from slrigid.geometry import se3_log_derivative_stack
from slrigid.init.chain_stack import ChainStack, chain_stack
from slrigid.init.pose_fit import PoseFit, make_pose_factor, pose_residual
from tests.test_factors import make_chain, rand_pose


def _rig_problem(rig: str, rng, seed: int):
    """The random-joints problem of tests/test_joint_types, or a synthetic rig's (0.5 px)."""
    from slrigid.io.readers import observations_from_dict, setup_from_dict
    from slrigid.model.problem import Problem
    from slrigid.sim.synth import make_rig
    from tests.test_joint_types import make_problem

    if rig == "joints":
        return make_problem(rng)
    r = make_rig(rig, seed=seed, noise_px=0.5)
    s = setup_from_dict(r["setup"])
    return Problem.build(s, observations_from_dict(r["observations"], s))


def _stack_chains(rng):
    """Chains of many structures: every term kind, inverted or not, joints of unknown value
    and / or scale, per-chain (casual) poses, a key twice in one chain, an empty chain."""
    base, vals, kinds = make_chain(rng)
    chains = []
    for i in range(14):
        terms = [Term(t.kind, t.inverse, t.const, t.key, t.value, t.scale_key, t.axis, t.offset)
                 for t in base]
        terms[0] = Term("const", const=rand_pose(rng).matrix())
        if i % 2:  # a casual edge: its own pose per chain
            terms[3] = Term("pose", inverse=bool(i % 4 == 1), key=100 + i)
            vals[100 + i], kinds[100 + i] = rand_pose(rng).matrix(), "pose"
        if i % 3 == 0:  # a joint of unknown value per chain, no scale
            terms[4] = Term("prismatic", inverse=True, key=200 + i, axis=base[4].axis)
            vals[200 + i], kinds[200 + i] = 0.1 * i, "scalar"
        if i % 3 == 1:  # a known value of unknown scale; the value's key moved
            terms[2] = Term("revolute", value=0.2 * i, scale_key=3, axis=base[2].axis, offset=0.05)
        drop = rng.permutation(len(terms))[: i % 4]
        chains.append([t for k, t in enumerate(terms) if k not in drop])
    chains.append([base[1], base[3], Term("pose", key=1)])  # X1^-1 X4 X1: key 1 twice
    chains.append([])
    chains.append([Term("const", const=rand_pose(rng).matrix())])
    return chains, vals, kinds


def test_chain_stack_matches_evaluate_chain():
    """Every chain's T and Jacobians (right and left tangent) as evaluate_chain's (and
    evaluate_chain_left's) for it alone: ChainStack's loop-free twin."""
    rng = np.random.default_rng(21)
    chains, vals, kinds = _stack_chains(rng)
    st = ChainStack(chains)
    keys = {k for c in chains for k in chain_keys(c)}
    assert set(st.pose_keys) == {k for k in keys if kinds[k] == "pose"}
    assert set(st.scalar_keys) == {k for k in keys if kinds[k] != "pose"}
    T, state = st.evaluate(st.pack(vals))
    J = st.dense(st.jacobian(state))
    col = {k: 6 * i for i, k in enumerate(st.pose_keys)}
    col.update({k: 6 * len(st.pose_keys) + i for i, k in enumerate(st.scalar_keys)})
    assert [n > 0 for n in st.n_vars] == [bool(chain_keys(c)) for c in chains]
    Jl = st.dense(st.jacobian(state, left=True))
    for i, terms in enumerate(chains):
        T1, jac = evaluate_chain(terms, vals, True)
        assert np.allclose(T[i], T1, atol=1e-12)
        _, jac_left = evaluate_chain_left(terms, vals, True)
        for J_stack, per_key in ((J, jac), (Jl, jac_left)):
            Ji = np.zeros((6, st.dim))
            for k, D in per_key.items():
                Ji[:, col[k]:col[k] + D.shape[1]] += D
            assert np.allclose(J_stack[i], Ji, atol=1e-10), i
    assert st.unpack(st.pack(vals)).keys() == keys


@pytest.mark.parametrize("missing", [False, True])
def test_pose_fit_of_a_stack(missing):
    """A PoseFit built on a ChainStack (as refine_poses does) equals one built on the lists,
    chains without a pose or without a variable left out, and matches pose_residual."""
    rng = np.random.default_rng(22)
    chains, vals, kinds = _stack_chains(rng)
    if not missing:  # every chain used: the fit takes the stack itself
        chains = [c for c in chains if chain_keys(c)]
    poses = [rand_pose(rng).matrix() for _ in chains]
    if missing:
        poses[2] = poses[5] = None
    st = ChainStack(chains)
    a, b = PoseFit(st, poses, 1.3), PoseFit(chains, poses, 1.3, kinds)
    assert (a.stack is st) == (not missing)
    used = [i for i, (c, Q) in enumerate(zip(chains, poses, strict=True)) if Q is not None and chain_keys(c)]
    assert a.n == b.n == len(used) and a.keys == b.keys
    x = a.pack(vals)
    (ea, Ja), (eb, Jb) = a.residuals(x, True), b.residuals(x, True)
    assert np.array_equal(ea, eb) and np.array_equal(a.dense(Ja), b.dense(Jb))
    for r, i in enumerate(used):
        assert np.allclose(ea[r], pose_residual(chains[i], poses[i], 1.3, vals, False, gtsam)[0], atol=1e-10)


def test_batched_residuals_match_pose_residual():
    rng = np.random.default_rng(12)
    base, vals, kinds = make_chain(rng)
    chains, poses = [], []
    for i in range(7):  # same structure, other constants, known values and keys
        terms = [Term(t.kind, t.inverse, t.const, t.key, t.value, t.scale_key, t.axis, t.offset)
                 for t in base]
        terms[0] = Term("const", const=rand_pose(rng).matrix())
        terms[6] = Term("revolute", inverse=True, value=0.1 * i, scale_key=7, axis=base[6].axis)
        if i % 2:
            terms[3] = Term("pose", key=10 + i)
            vals[10 + i], kinds[10 + i] = rand_pose(rng).matrix(), "pose"
        chains.append(terms)
        poses.append(rand_pose(rng).matrix())
    chains.append(base[1:4])  # another structure
    poses.append(rand_pose(rng).matrix())
    L = 1.7
    fit = PoseFit(chains, poses, L, kinds)
    e, J = fit.residuals(fit.pack(vals), True)
    Jt, J2 = fit._jacobians(fit._evaluate(fit.pack(vals))[1])  # the fit's pair of products
    assert np.allclose(Jt, J.transpose(0, 2, 1), atol=1e-14) and np.allclose(J2, J, atol=1e-14)
    J = fit.dense(J)
    col = {k: 6 * i for i, k in enumerate(fit.pose_keys)}
    col.update({k: 6 * len(fit.pose_keys) + i for i, k in enumerate(fit.scalar_keys)})
    for i, (terms, Q) in enumerate(zip(chains, poses, strict=True)):
        e1, jac = pose_residual(terms, Q, L, vals, True, gtsam)
        assert np.allclose(e[i], e1, atol=1e-10)
        Ji = np.zeros((6, fit.dim))
        for k, D in jac.items():
            Ji[:, col[k]:col[k] + D.shape[1]] += D
        assert np.allclose(J[i], Ji, atol=1e-8)


def test_fit_matches_gtsam_lm():
    """Converged, the numpy fit and GTSAM's LM on the CustomFactors agree."""

    rng = np.random.default_rng(13)
    terms, vals, kinds = make_chain(rng)
    chains, poses = [], []
    truth = dict(vals)
    for i in range(12):
        t = list(terms)
        t[6] = Term("revolute", inverse=True, value=0.2 * i, scale_key=7, axis=terms[6].axis)
        t[4] = Term("prismatic", key=20 + i, axis=terms[4].axis)
        truth[20 + i], kinds[20 + i] = 0.01 * i, "scalar"
        chains.append(t)
    for t in chains:
        T, _ = evaluate_chain(t, truth, False)
        poses.append(T @ gtsam.Pose3.Expmap(rng.normal(0, 0.01, 6)).matrix())
    start = {k: (v @ gtsam.Pose3.Expmap(rng.normal(0, 0.05, 6)).matrix() if kinds[k] == "pose"
                 else v + 0.02) for k, v in truth.items()}
    fit = PoseFit(chains, poses, 1.0, kinds).fit(start, relative_tol=1e-10, absolute_tol=0)
    graph, v0 = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for t, Q in zip(chains, poses, strict=True):
        graph.add(make_pose_factor(t, Q, 1.0, kinds))
    for k in fit:
        insert_value(v0, k, kinds[k], start[k])
    p = gtsam.LevenbergMarquardtParams()
    p.setDiagonalDamping(True)
    p.setRelativeErrorTol(1e-10)
    p.setAbsoluteErrorTol(0)
    res = gtsam.LevenbergMarquardtOptimizer(graph, v0, p).optimize()
    for k, x in fit.items():
        assert np.allclose(x, read_value(res, k, kinds[k]), atol=1e-6)


def test_normal_equations_both_ways():
    """J^T J and J^T e, by column (many variables) or dense (few), equal the dense Jacobian's."""
    rng = np.random.default_rng(23)
    chains, vals, kinds = _stack_chains(rng)
    many = [[Term("pose", inverse=True, key=300 + i), Term("const", const=rand_pose(rng).matrix()),
             Term("pose", key=4)] for i in range(30)]  # a casual edge per chain
    for i in range(30):
        vals[300 + i], kinds[300 + i] = rand_pose(rng).matrix(), "pose"
    modes = set()
    for cs in (chains, many):
        fit = PoseFit(cs, [rand_pose(rng).matrix() for _ in cs], 0.7, kinds)
        e, J = fit.residuals(fit.pack(vals), True)
        H, g = fit.normal_equations(e, J)
        D = fit.dense(J).reshape(-1, fit.dim)
        assert np.allclose(H, D.T @ D, atol=1e-10) and np.allclose(g, D.T @ e.ravel(), atol=1e-10)
        modes.add(fit._dense)
    assert modes == {False, True}


@pytest.mark.parametrize("rig", ["joints", "two_arm_gantry", "spherical_gantry"])
def test_problem_chains_as_edge_terms(rig):
    """Problem.chain (edges of a frame made for all configurations at once, identity tests
    memoised) gives the terms of simplify(_edge_term ...), value for value; chain_stack and
    view_poses evaluate them as evaluate_chain."""
    from slrigid.init.chain_stack import view_poses
    from tests.test_joint_types import random_values

    rng = np.random.default_rng(24)
    p = _rig_problem(rig, rng, seed=2)
    for ref in p.refs:
        want = simplify([p._edge_term(f, ref.config, True) for f in reversed(ref.cam_path)]
                        + [p._edge_term(f, ref.config, False) for f in ref.tgt_path])
        got = p.chain(ref)
        assert len(got) == len(want)
        for a, b in zip(got, want, strict=True):
            assert (a.kind, a.inverse, a.key, a.value, a.scale_key, a.offset) == (
                b.kind, b.inverse, b.key, b.value, b.scale_key, b.offset)
            assert (a.const is None and b.const is None) or np.array_equal(a.const, b.const)
    vals = random_values(p, rng) if rig == "joints" else None
    if vals is not None:
        for ref, T in zip(p.refs, view_poses(p, vals), strict=True):
            assert np.allclose(T, evaluate_chain(p.chain(ref), vals, False)[0], atol=1e-12)


def _casual_chains(rng, n):
    """n chains camera <- rigid x4 <- casual pose of its own (a stereo board's shape)."""
    vals, kinds = {4: rand_pose(rng).matrix()}, {4: "pose"}
    chains = []
    for i in range(n):
        vals[300 + i], kinds[300 + i] = rand_pose(rng).matrix(), "pose"
        chains.append([Term("pose", inverse=True, key=4), Term("const", const=rand_pose(rng).matrix()),
                       Term("pose", key=300 + i)])
    return chains, vals, kinds


def test_sparse_normal_equations_and_fit_equal_the_dense(monkeypatch):
    """Many casual poses (dim >= SPARSE_FROM): J^T J is sparse, equals the dense Jacobian's,
    and the fit reaches the same values as the dense Cholesky path."""
    import scipy.sparse as sp

    import slrigid.init.pose_fit as pf

    rng = np.random.default_rng(27)
    n = pf.SPARSE_FROM // 6 + 5
    chains, vals, kinds = _casual_chains(rng, n)
    truth = dict(vals)
    poses = [evaluate_chain(t, truth, False)[0] @ gtsam.Pose3.Expmap(rng.normal(0, 0.01, 6)).matrix()
             for t in chains]
    fit = PoseFit(chains, poses, 0.7, kinds)
    assert fit._maps.sparse and fit.dim >= pf.SPARSE_FROM
    e, J = fit.residuals(fit.pack(vals), True)
    H, g = fit.normal_equations(e, J)
    assert sp.issparse(H)
    D = fit.dense(J).reshape(-1, fit.dim)
    assert np.allclose(H.toarray(), D.T @ D, atol=1e-10) and np.allclose(g, D.T @ e.ravel(), atol=1e-10)
    start = {k: v @ gtsam.Pose3.Expmap(rng.normal(0, 0.05, 6)).matrix() for k, v in truth.items()}
    got = fit.fit(start, relative_tol=1e-12, absolute_tol=0)
    monkeypatch.setattr(pf, "SPARSE_FROM", 10**9)
    dense = PoseFit(_casual_chains(np.random.default_rng(27), n)[0], poses, 0.7, kinds)
    assert not dense._maps.sparse
    want = dense.fit(start, relative_tol=1e-12, absolute_tol=0)
    for k in want:
        np.testing.assert_allclose(got[k], want[k], atol=1e-9)


def test_dense_normal_equations_scatter():
    """Few variables, none twice in a chain: the dense J^T J is made by a scatter (no sum); it
    equals the dense Jacobian's, as the summed one does when a key repeats."""
    rng = np.random.default_rng(25)
    vals, kinds = {}, {}
    for k in (1, 2, 3):
        vals[k], kinds[k] = rand_pose(rng).matrix(), "pose"
    chains = [[Term("pose", inverse=True, key=1), Term("const", const=rand_pose(rng).matrix()),
               Term("pose", key=2 + i % 2)] for i in range(12)]
    seen = set()
    for cs in (chains, chains + [[Term("pose", key=1), Term("pose", inverse=True, key=1)]]):
        fit = PoseFit(cs, [rand_pose(rng).matrix() for _ in cs], 0.7, kinds)
        assert fit._dense
        seen.add(fit._maps.unique)
        e, J = fit.residuals(fit.pack(vals), True)
        H, g = fit.normal_equations(e, J)
        D = fit.dense(J).reshape(-1, fit.dim)
        assert np.allclose(H, D.T @ D, atol=1e-10) and np.allclose(g, D.T @ e.ravel(), atol=1e-10)
    assert seen == {True, False}


def test_chain_stack_left_jacobian_and_left_factor():
    """ChainStack.evaluate(left=L) gives L T with the same right-tangent Jacobian; jacobian(left=
    True) is the left tangent, Ad(T) times the right one; se3_log_derivative_stack(left=True) is
    H(-xi)."""
    from slrigid.geometry import adjoint_stack

    rng = np.random.default_rng(26)
    chains, vals, kinds = _stack_chains(rng)
    st = ChainStack(chains)
    x = st.pack(vals)
    T, state = st.evaluate(x)
    Lf = np.array([rand_pose(rng).matrix() for _ in chains])
    T2, state2 = st.evaluate(x, Lf)
    assert np.allclose(T2, Lf @ T, atol=1e-12)
    Jr = st.jacobian(state)
    assert np.allclose(st.jacobian(state2), Jr, atol=1e-10)
    assert np.allclose(st.jacobian(state, left=True), adjoint_stack(T) @ Jr, atol=1e-10)
    xi = rng.normal(size=(9, 6)) * [0.5, 0.5, 0.5, 2, 2, 2]
    assert np.allclose(se3_log_derivative_stack(xi, 0.4, left=True), se3_log_derivative_stack(-xi, 0.4),
                       atol=1e-12)


@pytest.mark.parametrize("rig", ["joints", "two_arm_gantry", "facing_devices", "adhoc_cluster"])
def test_chain_stack_built_first_gives_the_chains(rig):
    """chain_stack on a fresh Problem (its inline path: batched edges, isolated identities
    dropped without simplify) gives simplify(_edge_term ...) per ref, value for value, and
    the very term lists Problem.chain gives afterwards."""
    p = _rig_problem(rig, np.random.default_rng(25), seed=3)
    st = chain_stack(p)
    assert st.n == len(p.refs) and chain_stack(p) is st
    for ref, got in zip(p.refs, st.chains, strict=True):
        want = simplify([p._edge_term(f, ref.config, True) for f in reversed(ref.cam_path)]
                        + [p._edge_term(f, ref.config, False) for f in ref.tgt_path])
        assert len(got) == len(want)
        for a, b in zip(got, want, strict=True):
            assert (a.kind, a.inverse, a.key, a.value, a.scale_key, a.offset) == (
                b.kind, b.inverse, b.key, b.value, b.scale_key, b.offset)
            assert (a.const is None and b.const is None) or np.array_equal(a.const, b.const)
        again = p.chain(ref)
        assert len(again) == len(got) and all(x is y for x, y in zip(again, got, strict=True))

"""The tree propagation (``slrigid.propagate``) and the batched pose solvers it uses."""

from __future__ import annotations

import numpy as np
import pytest

from slrigid.geometry import inv_T, make_T, project_rotation, rot_axis_angle
from slrigid.init.chain_stack import view_poses
from slrigid.init.pose_solvers import average_pose_stacks, robust_picks, solve_pair
from slrigid.init.propagate import Propagator
from slrigid.io.readers import observations_from_dict, setup_from_dict
from slrigid.model.problem import Problem
from slrigid.sim.synth import RIGS, make_rig
from slrigid.sim.truth import values_from_truth


def _rand_pose(rng, deg=180.0, dist=1.0):
    ax = rng.normal(size=3)
    return make_T(rot_axis_angle(ax / np.linalg.norm(ax), np.radians(deg) * rng.uniform(-1, 1)),
                  rng.normal(size=3) * dist)


def _near(rng, T, deg, dist):
    ax = rng.normal(size=3)
    return T @ make_T(rot_axis_angle(ax / np.linalg.norm(ax), np.radians(deg)),
                      rng.normal(size=3) * dist)


def robust_pick(groups, L, tol=0.15, candidates=None):
    """The image-by-image reference of :func:`robust_picks` (one problem, loops);
    ``candidates``: the images whose alternatives are candidates (default all)."""
    if all(len(g) == 1 for g in groups) or len(groups) == 1:
        return [0] * len(groups)

    def dist(A, B):
        cos = (np.trace(A[:3, :3].T @ B[:3, :3]) - 1.0) / 2.0
        return np.arccos(np.clip(cos, -1.0, 1.0)) + np.linalg.norm(A[:3, 3] - B[:3, 3]) / L

    best = None  # (-support, alternative, image) of the winning candidate
    for gi, g in enumerate(groups):
        if candidates is not None and gi not in candidates:
            continue
        for ai, C in enumerate(g):
            support = sum(min(dist(C, D) for D in h) < tol for hi, h in enumerate(groups) if hi != gi)
            key = (-support, ai, gi)
            if best is None or key < best[0]:
                best = (key, C)
    C = best[1]
    return [int(np.argmin([dist(C, D) for D in g])) for g in groups]


def average_poses(Ts):
    R = project_rotation(sum(T[:3, :3] for T in Ts))
    return make_T(R, np.mean([T[:3, 3] for T in Ts], axis=0))


def _problem_set(rng):
    """Robust-pick problems of mixed shapes: a true pose seen by several images, each with
    one or two alternatives (the second a mirror-like wrong one or a near duplicate), and
    some outlier images."""
    out = []
    for _ in range(60):
        T = _rand_pose(rng)
        n = int(rng.integers(1, 7))
        groups = []
        for _ in range(n):
            good = _near(rng, T, rng.uniform(0, 4), 0.02)
            alts = [good]
            r = rng.uniform()
            if r < 0.5:
                alts.append(_rand_pose(rng))  # a wrong alternative
            elif r < 0.7:
                alts.append(_near(rng, good, 0.5, 0.001))  # nearly the same
            if rng.uniform() < 0.4:
                alts.reverse()
            if rng.uniform() < 0.15:
                alts = [_rand_pose(rng) for _ in alts]  # an outlier image
            groups.append(alts)
        out.append(groups)
    return out


def test_robust_picks_equal_robust_pick_one_by_one():
    rng = np.random.default_rng(3)
    problems = _problem_set(rng)
    got = robust_picks(problems, L=1.0)
    want = [robust_pick(g, 1.0) for g in problems]
    assert got == want
    # not a vacuous comparison: some problems pick a second alternative
    assert any(k == 1 for choice in want for k in choice)


def test_robust_picks_of_many_images_vote_among_evenly_spaced_candidates():
    """Above MAX_CANDIDATES the candidates are the alternatives of evenly spaced images (a
    vote linear in the images): the same picks as the reference restricted to them, and
    the consensus still found (70 % of 600 images agree, each with a wrong alternative)."""
    from slrigid.init.pose_solvers import MAX_CANDIDATES, candidate_images

    rng = np.random.default_rng(5)
    T = _rand_pose(rng)
    groups = []
    for _ in range(600):
        good = _near(rng, T, rng.uniform(0, 3), 0.01) if rng.uniform() < 0.7 else _rand_pose(rng)
        alts = [good, _rand_pose(rng)]
        if rng.uniform() < 0.5:
            alts.reverse()
        groups.append(alts)
    G, A = len(groups), 2
    assert G * A > MAX_CANDIDATES
    imgs = candidate_images(G, A)
    assert len(imgs) == MAX_CANDIDATES // A and imgs[0] == 0 and imgs[-1] == G - 1
    got = robust_picks([groups], L=1.0)[0]
    assert got == robust_pick(groups, 1.0, candidates=set(imgs.tolist()))
    # the consensus: every image near T picks its alternative near T
    for g, k in zip(groups, got, strict=True):
        near = [_dist(a, T) < 0.15 for a in g]
        if any(near):
            assert near[k]
    assert list(candidate_images(10, 2)) == list(range(10))  # small: every image


def _dist(A, B):
    cos = (np.trace(A[:3, :3].T @ B[:3, :3]) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0)) + np.linalg.norm(A[:3, 3] - B[:3, 3])


def test_average_pose_stacks_equal_average_poses():
    rng = np.random.default_rng(4)
    stacks = [np.array([_near(rng, T, 10.0, 0.1) for _ in range(int(rng.integers(1, 6)))])
              for T in (_rand_pose(rng) for _ in range(20))]
    got = average_pose_stacks(stacks)
    for g, Ts in zip(got, stacks, strict=True):
        assert np.allclose(g, average_poses(list(Ts)), atol=1e-12)
        assert np.allclose(g[:3, :3] @ g[:3, :3].T, np.eye(3), atol=1e-12)


def test_solve_pair_refuses_a_middle_motion_about_one_axis():
    """``B_o = U M_o W`` with every M_o a rotation about one axis leaves U's rotation about
    it free (W takes the opposite): refused (None), also by the check at the start."""
    rng = np.random.default_rng(5)
    U, W = _rand_pose(rng), _rand_pose(rng)
    a = np.array([0.0, 0.0, 1.0])
    eqs_one = [(U @ make_T(rot_axis_angle(a, th), np.zeros(3)) @ W,
                make_T(rot_axis_angle(a, th), np.zeros(3))) for th in np.linspace(0, 2, 9)]
    assert solve_pair(eqs_one, 1.0) is None
    b = np.array([1.0, 0.0, 0.0])
    eqs_two = eqs_one + [(U @ make_T(rot_axis_angle(b, th), np.zeros(3)) @ W,
                          make_T(rot_axis_angle(b, th), np.zeros(3))) for th in (0.5, 1.0)]
    sol = solve_pair(eqs_two, 1.0)
    assert sol is not None
    assert np.allclose(sol[0], U, atol=1e-6) and np.allclose(sol[1], W, atol=1e-6)


def test_solve_pair_takes_stacks_as_it_takes_pairs(monkeypatch):
    """``solve_pair`` of the tuple of stacks ``(B, M)`` is that of the list of pairs: the
    count of equations is the stacks' length, not the tuple's (one equation: None; a fit
    within GOOD_FIT per image of 6 equations tries no cube-rotation starts)."""
    import slrigid.init.pose_solvers as ps

    rng = np.random.default_rng(7)
    U, W = _rand_pose(rng), _rand_pose(rng)
    M = [_rand_pose(rng) for _ in range(6)]
    B = [_near(rng, U @ m @ W, 14.0, 0.0) for m in M]  # noisy: cost / image ~ GOOD_FIT^2 / 2
    cubes = []
    monkeypatch.setattr(ps, "cube_rotations", lambda: cubes.append(1) or [np.eye(3)])
    a = solve_pair(list(zip(B, M, strict=True)), 1.0)
    b = solve_pair((np.array(B), np.array(M)), 1.0)
    assert a is not None and b is not None and not cubes
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert solve_pair((np.array(B[:1]), np.array(M[:1])), 1.0) is None


def _pair_linear_18(B, M):
    """The closed form of ``X B_o = M_o Z`` the long way: the null vector of the 18 x 18
    normal matrix of the stacked Kronecker rows."""
    rows = [np.hstack([np.kron(b[:3, :3].T, np.eye(3)), -np.kron(np.eye(3), m[:3, :3])])
            for b, m in zip(B, M, strict=True)]
    A = np.vstack(rows)
    x = np.linalg.eigh(A.T @ A)[1][:, 0]
    X, Z = x[:9].reshape(3, 3, order="F"), x[9:].reshape(3, 3, order="F")
    if np.linalg.det(X) < 0:
        X, Z = -X, -Z
    return project_rotation(X).T, project_rotation(Z)


def test_pair_closed_form_is_the_null_vector_of_the_kronecker_rows():
    """``_pair_linear`` (a 9 x 9 SVD) gives the rotations of the 18 x 18 formulation, and
    the true U, W on exact data."""
    from slrigid.init.pose_solvers import _pair_linear

    rng = np.random.default_rng(11)
    for n in (3, 6, 12):
        U, W = _rand_pose(rng), _rand_pose(rng)
        M = np.array([_rand_pose(rng) for _ in range(n)])
        B = np.array([U @ m @ W for m in M])
        RU, RW = _pair_linear((B, M))
        assert np.allclose(RU, U[:3, :3], atol=1e-9) and np.allclose(RW, W[:3, :3], atol=1e-9)
        Bn = np.array([b @ _near(rng, np.eye(4), 3.0, 0.0) for b in B])  # noisy: not exact
        got, ref = _pair_linear((Bn, M)), _pair_linear_18(Bn, M)
        assert np.allclose(got[0], ref[0], atol=1e-9) and np.allclose(got[1], ref[1], atol=1e-9)
        assert not np.allclose(got[0], U[:3, :3], atol=1e-6)


def _truth_problem(name, seed):
    rig = make_rig(name, seed=seed, noise_px=0.0)
    s = setup_from_dict(rig["setup"], "setup")
    o = observations_from_dict(rig["observations"], s, "observations")
    p = Problem.build(s, o)
    return p, view_poses(p, values_from_truth(p, rig["truth"]))


@pytest.mark.parametrize("name", RIGS)
def test_propagation_reproduces_every_exact_pose(name):
    """From exact per-image poses, the propagated tree predicts every image's
    ``camera_T_target`` exactly (a gauge-free check: the chains, not the edges, are compared)."""
    p, Qs = _truth_problem(name, seed=1)
    L = max(np.linalg.norm(Q[:3, 3]) for Q in Qs)
    prop = Propagator(p, L, [[Q] for Q in Qs])
    prop.run()
    assert prop.complete()
    for G in prop.groups:
        T = prop._prod(G, 0, len(G.pos), np.arange(len(G)))
        for r, n in enumerate(G.items):
            D = inv_T(Qs[n]) @ T[r]
            assert np.abs(D - np.eye(4)).max() < 1e-7, (name, n)


@pytest.mark.parametrize("name, wrong_first", [("facing_devices", 0.0), ("ladybug", 0.0),
                                               ("two_arm_gantry", 0.5), ("spherical_gantry", 0.5)])
def test_propagation_takes_the_consistent_pnp_alternative(name, wrong_first):
    """Each image offered its true pose and a wrong one (first in a fraction ``wrong_first``
    of the images): the propagation (robust choice, pair re-picks, final repick) ends on the
    true one for every image. Where every image's edge estimate also rests on images that
    see only it (a casual board in one view), a wrong first alternative is not recovered
    from, so those rigs are run with the true pose first (PnP's better fit, as usual)."""
    p, Qs = _truth_problem(name, seed=2)
    rng = np.random.default_rng(7)
    L = max(np.linalg.norm(Q[:3, 3]) for Q in Qs)
    alts, truth_at = [], []
    for Q in Qs:
        wrong = _near(rng, Q, 40.0, 0.3 * L)
        k = int(rng.uniform() < wrong_first)
        alts.append([Q, wrong] if k == 0 else [wrong, Q])
        truth_at.append(k)
    assert wrong_first == 0 or 0 < sum(truth_at) < len(truth_at)
    prop = Propagator(p, L, alts)
    prop.run()
    prop.repick()
    assert [int(k) for k in prop.choice] == truth_at


def test_pair_jacobian_matches_central_differences():
    from slrigid.init.pose_solvers import _pair_jacobian, _pair_residual, _step

    rng = np.random.default_rng(11)
    U, W = _rand_pose(rng, dist=50.0), _rand_pose(rng, dist=50.0)
    Ms = [_rand_pose(rng, dist=30.0) for _ in range(6)]
    # equations near a solution (small residuals), and one far from it (a large angle)
    Bs = [_near(rng, U @ M @ W, 2.0, 0.5) for M in Ms[:5]] + [_rand_pose(rng, dist=50.0)]
    eqs = (np.array([inv_T(B) for B in Bs]), np.array(Ms))
    L = 80.0
    J = _pair_jacobian(U, W, eqs, L)
    h = 1e-6
    num = np.zeros_like(J)
    for i in range(12):
        d = np.zeros(6)
        d[i % 6] = h
        if i < 6:
            rp = _pair_residual(_step(U, d), W, eqs, L)
            rm = _pair_residual(_step(U, -d), W, eqs, L)
        else:
            rp = _pair_residual(U, _step(W, d), eqs, L)
            rm = _pair_residual(U, _step(W, -d), eqs, L)
        num[:, i] = (rp - rm) / (2 * h)
    assert np.abs(J - num).max() < 1e-6 * max(1.0, np.abs(num).max()), np.abs(J - num).max()


def test_one_screw_axis():
    from slrigid.init.pose_solvers import one_screw_axis

    rng = np.random.default_rng(12)
    X = _rand_pose(rng, dist=5.0)  # the joint's frame: its axis a line of any place
    a = np.array([0.3, -0.2, 0.9]) / np.linalg.norm([0.3, -0.2, 0.9])
    screws = np.array([X @ make_T(rot_axis_angle(a, th), d * a) @ inv_T(X)
                       for th, d in zip(np.linspace(-1, 2, 7), np.linspace(0, 3, 7), strict=True)])
    assert one_screw_axis(screws, 10.0)
    other = X @ make_T(rot_axis_angle(np.array([1.0, 0, 0]), 0.3), np.zeros(3)) @ inv_T(X)
    assert not one_screw_axis(np.concatenate([screws, other[None]]), 10.0)
    shifted = screws.copy()
    shifted[2, :3, 3] += 0.01 * np.cross(a, [0, 0, 1.0])  # one rotation about a parallel line
    assert not one_screw_axis(shifted, 10.0)
    assert not one_screw_axis(np.array([make_T(np.eye(3), rng.normal(size=3)) for _ in range(4)]), 1.0)


def test_patterns_group_rows_by_unknown_positions():
    """Propagator._patterns against its reference: rows grouped by their pattern of unknown
    positions, the patterns in the order of their codes sum_k U[k] 2^k, each one's rows in
    order."""

    def reference(U, sel):
        rows = [int(r) for r in np.flatnonzero(sel)]
        if len({tuple(U[r]) for r in rows}) == 1:
            return [(np.flatnonzero(U[rows[0]]), rows)]
        code = {r: sum(1 << k for k in np.flatnonzero(U[r])) for r in rows}
        return [(np.flatnonzero(U[next(r for r in rows if code[r] == c)]), [r for r in rows if code[r] == c])
                for c in sorted(set(code.values()))]

    rng = np.random.default_rng(12)
    for _ in range(300):
        U = rng.random((int(rng.integers(1, 12)), int(rng.integers(1, 7)))) < 0.5
        sel = rng.random(len(U)) < 0.7
        got, want = Propagator._patterns(None, U, sel), reference(U, sel) if sel.any() else []
        assert len(got) == len(want)
        for (pos, rows), (pos_ref, rows_ref) in zip(got, want, strict=True):
            assert np.array_equal(pos, pos_ref) and rows.tolist() == rows_ref

"""The division-model start for wide lenses (slrigid.init.division)."""

from __future__ import annotations

import numpy as np
import pytest

from slrigid.init.division import _moments, division_lambda, radial_from_division, undistort


def _explicit(q, uv, c, S):
    m = q.mean(axis=0)
    s = np.sqrt(2.0) / np.mean(np.linalg.norm(q - m, axis=1))
    Q = np.c_[(q - m) * s, np.ones(len(q))]
    x = (uv - c) / S
    r2 = np.sum(x * x, axis=1)[:, None]
    Z = np.zeros_like(Q)
    A = np.r_[np.c_[Z, -Q, x[:, 1, None] * Q], np.c_[Q, Z, -x[:, 0, None] * Q]]
    B = np.r_[np.c_[Z, -r2 * Q, Z], np.c_[r2 * Q, Z, Z]]
    return A.T @ A, A.T @ B + B.T @ A, B.T @ B


def _views(lam, f=400.0, size=(800, 600), n_views=8, seed=0):
    """Board corners seen by a pinhole camera, then distorted by the division model."""
    rng = np.random.default_rng(seed)
    w, h = size
    c = np.array([(w - 1) / 2, (h - 1) / 2])
    S = 0.5 * np.hypot(w, h)
    g = np.stack(np.meshgrid(np.arange(9), np.arange(6)), -1).reshape(-1, 2) * 0.1 - [0.4, 0.25]
    views = []
    for _ in range(n_views):
        a = rng.normal(0, 0.35, 3)
        th = np.linalg.norm(a)
        k = a / th
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K
        P = np.c_[g, np.zeros(len(g))] @ R.T + [rng.normal(0, 0.1), rng.normal(0, 0.1), 1.0]
        xu = f * P[:, :2] / P[:, 2:] / S  # undistorted, units of S
        ru = np.linalg.norm(xu, axis=1)
        # r_d with r_u = r_d / (1 + lam r_d^2): the root of lam r_u r_d^2 - r_d + r_u = 0 near r_u
        rd = (1 - np.sqrt(1 - 4 * lam * ru * ru)) / (2 * lam * ru) if lam else ru
        xd = xu * (rd / ru)[:, None]
        views.append((g.copy(), c + S * xd))
    return views, c, S


def test_moments_equal_explicit_construction():
    views, c, S = _views(-0.3)
    views[2] = (views[2][0][:-7], views[2][1][:-7])  # unequal corner counts (padding)
    M0, M1, M2 = _moments(views, c, S)
    for i, (q, uv) in enumerate(views):
        E0, E1, E2 = _explicit(q, uv, c, S)
        np.testing.assert_allclose(M0[i], E0, atol=1e-10)
        np.testing.assert_allclose(M1[i], E1, atol=1e-10)
        np.testing.assert_allclose(M2[i], E2, atol=1e-10)


@pytest.mark.parametrize("lam", [-0.45, -0.1, 0.0, 0.08])
def test_noiseless_division_model_recovered(lam):
    import cv2

    views, c, S = _views(lam)
    est = division_lambda(views, c, S)
    assert est == pytest.approx(lam, abs=1e-3)
    obj = [np.c_[q, np.zeros(len(q))].astype(np.float32) for q, _ in views]
    img = [undistort(uv, est, c, S).astype(np.float32) for _, uv in views]
    K = cv2.initCameraMatrix2D(obj, img, (800, 600), 1.0)
    assert K[0, 0] == pytest.approx(400.0, rel=0.01)


def test_radial_from_division():
    rd = np.linspace(0.05, 0.9, 50)
    assert np.allclose(radial_from_division(0.0, rd, 400.0, 500.0), 0.0)
    k = radial_from_division(-0.3, rd, 400.0, 500.0)
    assert k[0] < 0  # barrel distortion
    ru = rd / (1 - 0.3 * rd**2)
    rho2 = (ru * 500.0 / 400.0) ** 2
    np.testing.assert_allclose(1 + k[0] * rho2 + k[1] * rho2**2, 1 - 0.3 * rd**2, atol=0.02)


def test_wide_lens_start_from_the_corners():
    """Synthetic ladybug (f 378 px, k1 -0.26 on 808 x 616): Zhang's pinhole f is biased long by
    the barrel distortion (401 px; on the real ladybug 781 against 378); undistorted by the
    division model it is within 2 %, with k1 near."""
    from slrigid.init.initialize import initial_intrinsics
    from slrigid.io.readers import observations_from_dict, setup_from_dict
    from slrigid.model.problem import Problem
    from slrigid.sim.synth import make_rig

    rig = make_rig("ladybug", seed=0, noise_px=0.1)
    s = setup_from_dict(rig["setup"])
    p = Problem.build(s, observations_from_dict(rig["observations"], s))
    key = p.var("intrinsics", "ladybug").key
    truth = rig["truth"]["intrinsics"]["ladybug"]
    wide, notes = initial_intrinsics(p, "corners")
    pinhole, _ = initial_intrinsics(p, "corners", distortion=False)
    assert wide[key][0] == pytest.approx(truth["fx"], rel=0.02)
    assert wide[key][5] == pytest.approx(truth["k1"], abs=0.05)  # -0.224 (8 of 65 views)
    assert pinhole[key][0] > 1.05 * truth["fx"] and pinhole[key][5] == 0.0  # 401 px
    assert "division model" in notes[0]


def _noisy_views(lam, seed, noise=0.3, n_views=8):
    views, c, S = _views(lam, n_views=n_views, seed=seed)
    rng = np.random.default_rng(100 + seed)
    return [(q, uv + rng.normal(0, noise, uv.shape)) for q, uv in views], c, S


@pytest.mark.parametrize("lam", [-0.6, -0.2, 0.0, 0.15])
@pytest.mark.parametrize("seed", [1, 2])
def test_lambda_search_is_the_dense_grid_minimum(lam, seed):
    """The grid + parabola-step search lands on the minimum of the summed smallest
    eigenvalues that a brute-force dense grid finds (spacing 1e-3 over the whole range,
    then 1e-5 around its best), with noisy corners."""
    views, c, S = _noisy_views(lam, seed)
    est = division_lambda(views, c, S)
    M0, M1, M2 = _moments(views, c, S)

    def best(grid):
        g = grid[:, None, None, None]
        return grid[np.argmin(np.linalg.eigvalsh(M0 + g * M1 + g * g * M2)[..., 0].sum(axis=1))]

    coarse = best(np.linspace(-1.5, 1.5, 3001))
    assert est == pytest.approx(best(np.linspace(coarse - 2e-3, coarse + 2e-3, 401)), abs=2e-5)


def test_lambdas_of_several_lenses_at_once_are_each_lens_alone():
    from slrigid.init.division import lambdas

    lenses = [_noisy_views(lam, seed, n_views=n) for lam, seed, n in
              [(-0.4, 3, 8), (0.1, 4, 5), (-0.05, 5, 7)]]
    moments = [_moments(v, c, S) for v, c, S in lenses]
    alone = [lambdas(*M, np.zeros(len(M[0]), int), 1)[0] for M in moments]
    group = np.concatenate([np.full(len(M[0]), i) for i, M in enumerate(moments)])
    together = lambdas(*(np.concatenate([M[k] for M in moments]) for k in range(3)), group, 3)
    np.testing.assert_allclose(together, alone, atol=1e-6)


def _exact_minimum(M0, M1, M2, lo, hi):
    """The zero of the summed eigenvalues' derivative ``sum u'(M1 + 2 lam M2)u`` in [lo, hi]
    (``np.linalg.eigh``'s eigenvectors; the derivative increasing there), by bisection."""
    for _ in range(60):
        lam = 0.5 * (lo + hi)
        u = np.linalg.eigh(M0 + lam * M1 + lam * lam * M2)[1][:, :, 0]
        d = np.einsum("vi,vij,vj->", u, M1 + 2 * lam * M2, u)
        lo, hi = (lam, hi) if d < 0 else (lo, lam)
    return 0.5 * (lo + hi)


def _two_basins(a, b, e_a, e_b, n_views=4, seed=0):
    """Moments whose summed smallest eigenvalue has two basins, near ``a`` (depth ~``e_a``)
    and near ``b``: per view ``(A + lam B)'(A + lam B) + N`` in a random basis, ``A + lam B``
    near ``diag((lam - a) s, 1, 1, 1, (lam - b) s, 1, ...)`` (the smallest eigenvalue switches
    between the two diagonal entries that vanish at ``a`` and ``b``; ``N`` lifts them by
    ``e_a``, ``e_b``), with a small random coupling so that the eigenvectors turn with
    ``lam``."""
    rng = np.random.default_rng(seed)
    s = np.sqrt(0.3)
    out = [[], [], []]
    for _ in range(n_views):
        A = np.diag([-a * s, 1, 1, 1, -b * s, 1, 1, 1, 1]) + 0.02 * rng.normal(size=(9, 9))
        B = np.diag([s, 0, 0, 0, s, 0, 0, 0, 0]) + 0.02 * rng.normal(size=(9, 9))
        N = np.zeros((9, 9))
        N[0, 0], N[4, 4] = e_a, e_b
        Q = np.linalg.qr(rng.normal(size=(9, 9)))[0]
        for k, Mk in enumerate((A.T @ A + N, A.T @ B + B.T @ A, B.T @ B)):
            out[k].append(Q.T @ Mk @ Q)
    return [np.array(m) for m in out]


@pytest.mark.parametrize("a,b", [(-0.8, 0.3), (0.9, -0.2)])
def test_lambdas_finds_the_lower_of_two_minima(a, b):
    """Of two local minima the lower one (near ``a``), to 1e-6, though the other one (near
    ``b``) is nearer the middle of the range, where a local search would start."""
    from slrigid.init.division import lambdas

    M = _two_basins(a, b, 1e-3, 4e-3)
    grid = np.linspace(-1.5, 1.5, 601)
    g = grid[:, None, None, None]
    cost = np.linalg.eigvalsh(M[0] + g * M[1] + g * g * M[2])[..., 0].sum(axis=1)
    mins = np.flatnonzero((cost[1:-1] < cost[:-2]) & (cost[1:-1] < cost[2:])) + 1
    assert len(mins) == 2 and abs(grid[mins] - b).min() < 0.05  # two basins, one near b
    k = np.argmin(cost)
    assert abs(grid[k] - a) < 0.05 and cost[k] < 0.5 * cost[mins].max()  # a's is clearly lower
    est = lambdas(*M, np.zeros(len(M[0]), int), 1)[0]
    assert est == pytest.approx(_exact_minimum(*M, grid[k - 1], grid[k + 1]), abs=1e-6)


def _rig_moments(monkeypatch, name):
    """The moments ``lambdas`` gets, per lens, from the corners start of a synthetic rig."""
    import slrigid.init.corners as corners
    from slrigid.init.initialize import initial_intrinsics
    from slrigid.io.readers import observations_from_dict, setup_from_dict
    from slrigid.model.problem import Problem
    from slrigid.sim.synth import make_rig

    calls = []
    lambdas = corners.lambdas  # division.lambdas, as the corners start calls it
    monkeypatch.setattr(corners, "lambdas", lambda *a: calls.append(a) or lambdas(*a))
    rig = make_rig(name, seed=0, noise_px=0.1)
    s = setup_from_dict(rig["setup"])
    initial_intrinsics(Problem.build(s, observations_from_dict(rig["observations"], s)), "corners")
    monkeypatch.setattr(corners, "lambdas", lambdas)
    return [[M[group == g] for M in (M0, M1, M2)]
            for M0, M1, M2, group, n in calls for g in range(n)]


@pytest.mark.parametrize("start", ["grid point", "polynomial"])
def test_lambdas_newton_steps_reach_the_exact_minimum(monkeypatch, start):
    """From the grid's best point itself (several Newton steps, through both eigenvector
    updates) as from the polynomial start: the minimum to 1e-6, all lenses at once: noisy
    corners, a two-basin lens, and the lenses of synthetic rigs (whose eigenvectors turn fast
    with lam: there, the gradient without its correction for the eigenvectors' error misses
    by up to 1e-4)."""
    import slrigid.init.division as division

    lenses = [_moments(*_noisy_views(lam, seed, n_views=n)) for lam, seed, n in
              [(-0.6, 1, 8), (-0.2, 2, 8), (0.15, 3, 6), (-0.45, 4, 8), (0.0, 5, 7)]]
    lenses.append(_two_basins(-0.8, 0.3, 1e-3, 4e-3))
    for name in ["two_arm_gantry", "facing_devices", "ladybug"]:
        lenses += _rig_moments(monkeypatch, name)
    assert len(lenses) == 10
    if start == "grid point":
        monkeypatch.setattr(division, "_start", lambda k, f, fit: division._GRID_L[k])
    group = np.concatenate([np.full(len(M[0]), i) for i, M in enumerate(lenses)])
    est = division.lambdas(*(np.concatenate([M[k] for M in lenses]) for k in range(3)), group,
                           len(lenses))
    alone = [division.lambdas(*M, np.zeros(len(M[0]), int), 1)[0] for M in lenses]
    for e, a, M in zip(est, alone, lenses, strict=True):
        grid = np.linspace(-1.5, 1.5, 301)
        g = grid[:, None, None, None]
        k = np.argmin(np.linalg.eigvalsh(M[0] + g * M[1] + g * g * M[2])[..., 0].sum(axis=1))
        exact = _exact_minimum(*M, grid[k - 1], grid[k + 1])
        assert e == pytest.approx(exact, abs=1e-6) and a == pytest.approx(exact, abs=1e-6)

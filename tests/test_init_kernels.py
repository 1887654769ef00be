"""The initialiser's vectorised kernels against plain reference twins.

Every kernel of ``slrigid.init.{views, ippe, corners, division}`` that works on a stack of
views (matrices, lenses) at once is checked here against a twin that does one view at a time
in plain loops, by numpy's / OpenCV's own routines or the published formulae (OpenCV's
``ippe.cpp`` and ``initCameraMatrix2D``, Hartley's normalised DLT, Fitzgibbon's division
model), on random views, padded batches (unequal point counts) and degenerate views. Where
the kernel's arithmetic is the twin's (data movement, the same products and differences),
the two are equal bit for bit; elsewhere to rounding.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from slrigid.geometry import make_T, rot_axis_angle
from slrigid.init import corners, division, ippe, views

F32_EPS = float(np.finfo(np.float32).eps)


def _rng(seed):
    return np.random.default_rng(seed)


def _board(cols=8, rows=6, step=0.03):
    g = np.stack(np.meshgrid(np.arange(cols) * step, np.arange(rows) * step), -1).reshape(-1, 2)
    return g - g.mean(axis=0)


def _pose(rng, tilt=0.8):
    axis = rng.normal(size=3)
    R = rot_axis_angle(axis / np.linalg.norm(axis), rng.uniform(0.05, tilt))
    return make_T(R, np.array([rng.normal(0, 0.05), rng.normal(0, 0.05), rng.uniform(0.4, 1.5)]))


def _random_views(rng, n_views, noise=1e-3, min_points=4):
    """(plane points (n, 2), normalised image points (n, 2)) of random views of a board,
    each with a random number of its points (a padded batch)."""
    out = []
    for _ in range(n_views):
        q = _board()
        q = q[rng.permutation(len(q))[:rng.integers(min_points, len(q) + 1)]]
        T = _pose(rng)
        P = np.c_[q, np.zeros(len(q))] @ T[:3, :3].T + T[:3, 3]
        out.append((q, P[:, :2] / P[:, 2:] + rng.normal(0, noise, (len(q), 2))))
    return out


def _pixels(views_, f=800.0, c=(319.5, 239.5)):
    return [(q, f * x + np.array(c)) for q, x in views_]


# --------------------------------------------------------------------------- views


def test_pad_points_and_padded_views_are_a_loop():
    rng = _rng(1)
    counts = [5, 1, 7, 7, 3]
    flat = rng.normal(size=(sum(counts), 3))
    P = views.pad_points(flat, counts)
    ref = np.zeros((len(counts), 3, 7))
    start = 0
    for v, c in enumerate(counts):
        ref[v, :, :c] = flat[start:start + c].T
        start += c
    assert P.flags.c_contiguous and np.array_equal(P, ref)
    assert np.array_equal(views.point_mask(counts, 7), ref[:, 0] != 0)

    objs = [rng.normal(size=(c, 2)) for c in counts]
    imgs = [rng.normal(size=(c, 2)) for c in counts]
    Q, X, m = views.padded_views(objs, imgs)
    for v, (q, x) in enumerate(zip(objs, imgs, strict=True)):
        c = len(q)
        assert np.array_equal(Q[v, :2, :c], q.T) and np.array_equal(X[v, :, :c], x.T)
        assert (Q[v, :2, c:] == 0).all() and (Q[v, 2] == 1).all() and (X[v, :, c:] == 0).all()
        assert np.array_equal(m[v], (np.arange(7) < c).astype(float))


def _cofactor_adjugate(X):
    """adj(X) = C', C[i][j] = (-1)^(i + j) minor(i, j), in Python floats."""
    X = X.tolist()

    def minor(i, j):
        (a, b), (c, d) = [[X[r][k] for k in range(3) if k != j] for r in range(3) if r != i]
        return a * d - b * c

    return np.array([[(-1) ** (i + j) * minor(j, i) for j in range(3)] for i in range(3)])


def test_adjugate_inverse_and_determinant_are_the_cofactor_formulae():
    rng = _rng(2)
    X = rng.normal(size=(40, 3, 3)) * 10.0 ** rng.uniform(-6, 6, (40, 1, 1))
    X[0] = np.outer([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])  # rank 1
    X[1, 2] = X[1, 0] + X[1, 1]  # singular
    adj = views.adjugate3(X)
    with np.errstate(all="ignore"):
        inv, det = views.inv3(X)
    for k in range(len(X)):
        assert np.array_equal(adj[k], _cofactor_adjugate(X[k]))  # the same products, bit for bit
        a, d = adj[k], np.linalg.det(X[k])
        assert np.allclose(a @ X[k], d * np.eye(3), atol=1e-12 * np.abs(a).max() * np.abs(X[k]).max())
        if k > 1:
            assert det[k] == pytest.approx(d, rel=1e-9)
            ref = np.linalg.inv(X[k])
            np.testing.assert_allclose(inv[k], ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())
    assert np.allclose(views.det3_by_adjugate(X[:2], adj[:2]), 0.0, atol=1e-12 * np.abs(X[:2]).max() ** 3)

    Y = rng.normal(size=(20, 2, 2))
    Y[0] = [[1.0, 2.0], [2.0, 4.0]]
    with np.errstate(all="ignore"):
        inv2, det2 = views.inv2(Y)
    for k, ((a, b), (c, d)) in enumerate(Y.tolist()):
        assert det2[k] == a * d - b * c and np.array_equal(views.det2(Y)[k], det2[k])
        if k:
            assert np.array_equal(inv2[k], np.array([[d, -b], [-c, a]]) / (a * d - b * c))
            np.testing.assert_allclose(inv2[k], np.linalg.inv(Y[k]), rtol=1e-12)
    assert not np.isfinite(inv2[0]).all()


def test_block_matrix_and_sums_are_np_block_and_loops():
    rng = _rng(3)
    A, B, C = rng.normal(size=(3, 5, 3, 3))
    M = views.block_matrix([[A, None, -B], [None, A, C], [-B, C, None]])
    Z = np.zeros((3, 3))
    for v in range(5):
        assert np.array_equal(M[v], np.block([[A[v], Z, -B[v]], [Z, A[v], C[v]], [-B[v], C[v], Z]]))
    np.testing.assert_allclose(views.trace(M), [sum(M[v, i, i] for i in range(9)) for v in range(5)])
    P, w = rng.normal(size=(4, 3, 10)), (rng.uniform(size=(4, 10)) > 0.3).astype(float)
    for weights in (np.ones(10), w):
        W = np.broadcast_to(weights, (4, 10))
        ref = [[math.fsum(P[v, k, i] * W[v, i] for i in range(10)) for k in range(3)] for v in range(4)]
        np.testing.assert_allclose(views.point_sums(P, weights), ref, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(views.row_sums(P), [[math.fsum(r) for r in p] for p in P], rtol=1e-13)


# --------------------------------------------------------------------------- ippe


@pytest.mark.parametrize("dist", [None, [-0.25, 0.08, 1e-3, -5e-4], [0.1, -0.05, 2e-4, 1e-4, 0.02],
                                  [-0.9, 0.0, 0.0, 0.0]])
def test_undistort_of_several_lenses_is_opencv_per_lens(dist):
    """One call for three lenses = ``cv2.undistortPoints`` of each lens alone (OpenCV's
    arithmetic, bit for bit; the last lens folds back far out: OpenCV keeps ``x0`` there)."""
    import cv2

    rng = _rng(4)
    lenses = []
    for i in range(3):
        K = np.array([[800.0 + 40 * i, 0.0, 320.0 - i], [0.0, 790.0 + 30 * i, 240.0 + i], [0.0, 0.0, 1.0]])
        d = None if dist is None else np.array(dist) * (1 + 0.1 * i)
        lenses.append((K, d, rng.uniform(-800, 1400, (20 + 5 * i, 2))))
    out = ippe.undistort_many(lenses)
    ref = np.concatenate([cv2.undistortPoints(px.reshape(-1, 1, 2), K, d).reshape(-1, 2)
                          for K, d, px in lenses])
    assert np.array_equal(out, ref)


def _iso(P):
    """OpenCV's ``normalizeDataIsotropic``: centred, scaled to RMS distance sqrt(2); and T, T^-1."""
    c = P.mean(axis=1)
    beta = math.sqrt(2 * P.shape[1] / ((P - c[:, None]) ** 2).sum())
    T = np.array([[beta, 0, -beta * c[0]], [0, beta, -beta * c[1]], [0, 0, 1.0]])
    Ti = np.array([[1 / beta, 0, c[0]], [0, 1 / beta, c[1]], [0, 0, 1.0]])
    return beta * (P - c[:, None]), T, Ti


def _homography_ho(A, B):
    """OpenCV's ``HomographyHO::homographyHO`` of one view: ``B ~ H [A, 1]`` (A, B: (2, n)),
    by the SVD of ``D``; None where the plane or the image points are collinear."""
    An, TA, _ = _iso(A)
    Bn, _, TBi = _iso(B)
    for P in (An, Bn):
        ev = np.linalg.eigvalsh(P @ P.T)
        if ev[0] < ippe.DEGENERATE * ev[1]:
            return None
    C1, C2, C3, C4 = -Bn[0] * An[0], -Bn[0] * An[1], -Bn[1] * An[0], -Bn[1] * An[1]
    Mx = np.column_stack([C1 - C1.mean(), C2 - C2.mean(), -Bn[0]])
    My = np.column_stack([C3 - C3.mean(), C4 - C4.mean(), -Bn[1]])
    Pp = np.linalg.inv(An @ An.T) @ An
    Bx, By = Pp @ Mx, Pp @ My
    D = np.vstack([Mx - An.T @ Bx, My - An.T @ By])
    h = np.linalg.svd(D)[2][-1]
    Hn = np.array([[*(-Bx @ h), -(C1.mean() * h[0] + C2.mean() * h[1])],
                   [*(-By @ h), -(C3.mean() * h[0] + C4.mean() * h[1])], h])
    H = TBi @ Hn @ TA
    return H / H[2, 2]


def _ippe_stacks(vs):
    Q, m, n = ippe.stack([q for q, _ in vs])
    x, _, _ = ippe.stack([x for _, x in vs])
    w = np.ones(Q.shape[2]) if m is None else m
    nf = n.astype(float)
    c = views.point_sums(Q, w) / nf[:, None]
    Qc = (Q - c[:, :, None]) * (1.0 if m is None else m[:, None])
    return Q, Qc, x, m, w, nf


def test_homographies_are_homography_ho_per_view():
    rng = _rng(5)
    vs = _random_views(rng, 12)
    vs[3] = (np.c_[np.arange(8.0), 2 * np.arange(8.0)] * 0.01, vs[3][1][:8])  # collinear plane points
    vs[7] = (vs[7][0], np.c_[vs[7][1][:, 0], 0.3 * vs[7][1][:, 0]])  # collinear image points
    _, Qc, x, _, w, nf = _ippe_stacks(vs)
    with np.errstate(all="ignore"):
        H, ok = ippe._homographies(Qc, x, w, nf)
    for v, (q, xi) in enumerate(vs):
        n = len(q)
        ref = _homography_ho(Qc[v, :, :n], xi.T)
        assert ok[v] == (ref is not None), v
        if ref is not None:
            assert np.abs(H[v] - ref).max() <= 1e-9 * np.abs(ref).max(), v


def test_smallest_eigenvectors_are_eigh():
    rng = _rng(6)
    V = 60
    U = np.linalg.qr(rng.normal(size=(V, 3, 3)))[0]
    lam = np.sort(10.0 ** rng.uniform(-3, 3, (V, 3)), axis=1)
    lam[:20, 0] = lam[:20, 1] * 10.0 ** rng.uniform(-12, -4, 20)  # the power iteration's case
    lam[20:30, 0] = 0.6 * lam[20:30, 1]  # close: eigh
    lam[30, :2] = 0.0  # rank 1: any null vector
    G = U @ (lam[:, :, None] * np.swapaxes(U, 1, 2))
    with np.errstate(all="ignore"):  # (rank 1: the power iteration's vector is 0 / 0)
        v = ippe._smallest_eigenvectors(G, np.ones(V, bool))
    for k in range(V):
        assert np.linalg.norm(v[k]) == pytest.approx(1.0, abs=1e-14)
        if k == 30:
            assert np.linalg.norm(G[k] @ v[k]) <= 1e-12 * lam[k, 2]
            continue
        e = np.linalg.eigh(G[k])[1][:, 0]
        assert abs(abs(e @ v[k]) - 1.0) < 1e-12, k


def _rotations_ippe(H):
    """OpenCV's ``solveCanonicalForm`` / ``computeRotations`` of one homography (H[2, 2] = 1),
    with ``np.linalg.inv`` and the SVD; None where OpenCV throws ("gamma is zero")."""
    p, q = H[0, 2], H[1, 2]
    J = H[:2, :2] - np.outer(H[:2, 2], H[2, :2])
    ax, ay, az = np.array([p, q, 1.0]) / math.sqrt(p * p + q * q + 1.0)
    d = 1.0 / (1.0 + az)
    Ra = np.array([[1 - ax * ax * d, -ax * ay * d, -ax], [-ax * ay * d, 1 - ay * ay * d, -ay],
                   [ax, ay, 1 - (ax * ax + ay * ay) * d]])  # rotateVec2ZAxis
    Rv = Ra.T
    Bm = Rv[:2, :2] - np.outer([p, q], Rv[2, :2])
    A = np.linalg.inv(Bm) @ J
    gamma = np.linalg.svd(A, compute_uv=False)[0]
    if gamma < F32_EPS:
        return None
    (r00, r01), (r10, r11) = A / gamma
    b0, b1 = math.sqrt(max(1 - r00 ** 2 - r10 ** 2, 0.0)), math.sqrt(max(1 - r01 ** 2 - r11 ** 2, 0.0))
    if -r00 * r01 - r10 * r11 < 0:
        b1 = -b1
    e0, e1, e2 = b1 * r10 - b0 * r11, b0 * r01 - b1 * r00, r00 * r11 - r01 * r10
    return (Rv @ np.array([[r00, r01, e0], [r10, r11, e1], [b0, b1, e2]]),
            Rv @ np.array([[r00, r01, -e0], [r10, r11, -e1], [-b0, -b1, e2]]))


def test_rotations_are_compute_rotations_per_view():
    rng = _rng(7)
    vs = _random_views(rng, 10)
    _, Qc, x, _, w, nf = _ippe_stacks(vs)
    H, _ = ippe._homographies(Qc, x, w, nf)
    H[4] = np.array([[0.0, 0.0, 0.2], [0.0, 0.0, -0.1], [0.0, 0.0, 1.0]])  # a zero Jacobian
    R, ok = ippe._rotations(H)
    for v in range(len(H)):
        ref = _rotations_ippe(H[v])
        assert ok[v] == (ref is not None)
        if ref is not None:
            for k in range(2):
                assert np.abs(R[v, k] - ref[k]).max() < 1e-12
                assert np.abs(R[v, k] @ R[v, k].T - np.eye(3)).max() < 1e-12


def test_translations_are_least_squares_per_view_and_rotation():
    """``computeTranslation``: per view and rotation, the least-squares ``t`` of
    ``[1, 0, -u; 0, 1, -v] t = [u rz - rx; v rz - ry]`` (``r = R [X, Y, 0]``)."""
    rng = _rng(8)
    vs = _random_views(rng, 9)
    _, Qc, x, _, w, nf = _ippe_stacks(vs)
    H, _ = ippe._homographies(Qc, x, w, nf)
    R, _ = ippe._rotations(H)
    t = ippe._translations(R, Qc, x, w, nf)
    for v, (q, _) in enumerate(vs):
        n = len(q)
        u, vv = x[v, 0, :n], x[v, 1, :n]
        for k in range(2):
            r = R[v, k][:, :2] @ Qc[v, :, :n]
            A = np.r_[np.c_[np.ones(n), np.zeros(n), -u], np.c_[np.zeros(n), np.ones(n), -vv]]
            b = np.r_[u * r[2] - r[0], vv * r[2] - r[1]]
            ref = np.linalg.lstsq(A, b, rcond=None)[0]
            assert np.abs(t[v, k] - ref).max() <= 1e-10 * np.abs(ref).max()


def test_reprojection_errors_are_sums_of_squares_or_float32_rms_per_view_and_pose():
    """Per view and pose, the sum of the squared normalised reprojection errors; where a
    view's two are within 1e-3 of each other, OpenCV's ``evalReprojError`` (their RMS, in
    float32, summed point by point)."""
    rng = _rng(9)
    vs = _random_views(rng, 8, noise=3e-3)
    for tilt, z, noise in ((0.0, 4.0, 0.0), (0.0, 10.0, 0.0), (0.02, 4.0, 3e-3)):
        # a board seen face on without noise: the two poses tie
        T = make_T(rot_axis_angle(np.array([1.0, 0.0, 0.0]), tilt), np.array([0.0, 0.0, z]))
        P = np.c_[_board(), np.zeros(48)] @ T[:3, :3].T + T[:3, 3]
        vs.append((_board(), P[:, :2] / P[:, 2:] + noise * rng.normal(0, 1, (48, 2))))
    Q, _, x, m, _, nf = _ippe_stacks(vs)
    M, _ = ippe.solve([q for q, _ in vs], [x for _, x in vs])
    err = ippe._reprojection_errors(M, Q, x, m, nf)
    n_close = 0
    for v, (q, xi) in enumerate(vs):
        sse, rms32 = [], []
        for k in range(2):
            P = np.c_[q, np.zeros(len(q))] @ M[v, k, :3, :3].T + M[v, k, :3, 3]
            d = (P[:, :2] / P[:, 2:] - xi).astype(np.float32)
            sse.append(float(((P[:, :2] / P[:, 2:] - xi) ** 2).sum()))
            acc = np.float32(0.0)
            for dx, dy in d:
                acc = np.float32(acc + np.float32(dx * dx + dy * dy))
            rms32.append(float(np.sqrt(acc / np.float32(2 * len(q)))))
        close = abs(sse[0] - sse[1]) <= (1e-3 + 2.4e-7 * len(q)) * max(sse)
        n_close += close
        np.testing.assert_allclose(err[v], rms32 if close else sse, rtol=1e-6 if close else 1e-12)
    assert n_close >= 1


def test_solve_of_a_batch_is_each_view_alone():
    """A padded batch with degenerate and short views: each view's poses (and failure) as
    when it is solved alone."""
    rng = _rng(10)
    vs = _random_views(rng, 10, min_points=3)
    vs[2] = (vs[2][0], np.tile(vs[2][1][:1], (len(vs[2][0]), 1)))  # all pixels at one point
    vs[5] = (vs[5][0][:3], vs[5][1][:3])  # 3 points: no solution
    x6 = vs[6][1].copy()
    x6[0, 0] = np.nan
    vs[6] = (vs[6][0], x6)
    M, ok = ippe.solve([q for q, _ in vs], [x for _, x in vs])
    assert not ok[[2, 5, 6]].any() and ok[[0, 1, 3, 4, 7, 8, 9]].all()
    for v, (q, xi) in enumerate(vs):
        Mv, okv = ippe.solve([q], [xi])
        assert okv[0] == ok[v]
        if ok[v]:
            assert np.abs(M[v] - Mv[0]).max() < 1e-12 * max(1.0, np.abs(Mv[0]).max())


# --------------------------------------------------------------------------- corners


def _dlt_twin(q, uv, svd=False):
    """The normalised DLT of one view (per-axis centroid and mean absolute deviation), from
    its 2n x 9 rows ``[a, 0, -u a]``, ``[0, a, -v a]``: their smallest right singular vector
    (``svd``), else as the kernels take it, two steps of inverse iteration from ``e9`` on the
    normal matrix (shifted by 1e-15 of its trace), ``eigh`` if their residual is over 1e-6 of
    the trace. And the rows' singular values."""
    P = np.c_[q, uv]
    c = P.mean(axis=0)
    s = 1.0 / np.abs(P - c).mean(axis=0)
    rows = []
    for x, y, u, v in (P - c) * s:
        a = np.array([x, y, 1.0])
        rows += [np.r_[a, 0, 0, 0, -u * a], np.r_[0, 0, 0, a, -v * a]]
    A = np.array(rows)
    _, sv, vt = np.linalg.svd(A)
    if svd:
        h = vt[-1]
    else:
        M = A.T @ A
        h = np.eye(9)[8]
        for _ in range(2):
            h = np.linalg.solve(M + (1e-15 * np.trace(M) + 1e-300) * np.eye(9), h)
            h /= np.linalg.norm(h)
        if np.linalg.norm(M @ h - (h @ M @ h) * h) > 1e-6 * np.trace(M):
            h = np.linalg.eigh(M)[1][:, 0]
    Tq = np.array([[s[0], 0, -c[0] * s[0]], [0, s[1], -c[1] * s[1]], [0, 0, 1.0]])
    Tx = np.array([[1 / s[2], 0, c[2]], [0, 1 / s[3], c[3]], [0, 0, 1.0]])
    H = Tx @ h.reshape(3, 3) @ Tq
    return H / H[2, 2], sv


def test_dlt_is_the_inverse_iteration_per_view():
    """``_dlt`` (block inverse) and ``_dlt_9x9`` = the inverse iteration of each view alone,
    to rounding; and within that iteration's error ``~(s9 / s8)^4`` of the exact (SVD)
    null vector."""
    rng = _rng(11)
    pv = _pixels(_random_views(rng, 10, noise=4e-4))
    pv[4] = (pv[4][0], np.tile(pv[4][1][:1], (len(pv[4][0]), 1)))  # all pixels at one point
    x7 = pv[7][1].copy()
    x7[1, 1] = np.nan
    pv[7] = (pv[7][0], x7)
    Q, X, m = views.padded_views([q for q, _ in pv], [x for _, x in pv])
    H, bad = corners._dlt(Q, X, m)
    H9, bad9 = corners._dlt_9x9(Q, X, m)
    assert np.array_equal(bad, bad9) and bad[[4, 7]].all() and not bad[[0, 1, 2, 3, 5, 6, 8, 9]].any()
    assert np.array_equal(H[bad], np.tile(np.eye(3), (2, 1, 1)))
    for v, (q, x) in enumerate(pv):
        if not bad[v]:
            ref, _ = _dlt_twin(q, x)
            assert np.abs(H[v] - ref).max() <= 1e-12 * np.abs(ref).max(), v
            assert np.abs(H9[v] - ref).max() <= 1e-12 * np.abs(ref).max(), v
            exact, s = _dlt_twin(q, x, svd=True)
            assert np.abs(H[v] - exact).max() <= (1e-12 + 10 * (s[-1] / s[-2]) ** 4) * np.abs(exact).max(), v


def test_gram_and_blocks_are_loops():
    rng = _rng(12)
    a, R = rng.normal(size=(4, 3, 7)), rng.normal(size=(4, 2, 7))
    u, v = rng.normal(size=(2, 4, 7))
    G, Ga = corners._gram(a, u, v, R)
    for k in range(4):
        for g, wt in enumerate((np.ones(7), u[k], v[k], u[k] ** 2 + v[k] ** 2)):
            ref = sum(wt[i] * np.outer(a[k, :, i], a[k, :, i]) for i in range(7))
            np.testing.assert_allclose(G[k, g], ref, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(Ga[k], R[k] @ a[k].T, rtol=1e-12, atol=1e-13)
        G0, G1, G2, G3 = G[k]
        Z = np.zeros((3, 3))
        full = np.block([[G0, Z, -G1], [Z, G0, -G2], [-G1, -G2, G3]])
        assert np.array_equal(corners._blocks(G, 3)[k], full)
        assert np.array_equal(corners._blocks(G, 2)[k], full[:8, :8])


def test_refined_homographies_are_opencv_per_view():
    import cv2

    rng = _rng(13)
    pv = _pixels(_random_views(rng, 6, noise=5e-4))
    H = corners.homographies([q for q, _ in pv], [x for _, x in pv])
    for Hv, (q, x) in zip(H, pv, strict=True):
        ref = cv2.findHomography(q, x)[0]
        assert np.abs(Hv - ref).max() <= 1e-4 * np.abs(ref).max()


def _zhang_twin(Hs, c):
    """OpenCV's ``initCameraMatrix2D`` (aspect ratio 1, principal point ``c``) of one group."""
    rows, rhs = [], []
    for H in Hs:
        a = H[:, 0] - np.r_[c, 0.0] * H[2, 0]
        b = H[:, 1] - np.r_[c, 0.0] * H[2, 1]
        d1, d2 = (a + b) / 2, (a - b) / 2
        a, b, d1, d2 = (e / np.linalg.norm(e) for e in (a, b, d1, d2))
        rows += [[a[0] * b[0], a[1] * b[1]], [d1[0] * d2[0], d1[1] * d2[1]]]
        rhs += [-a[2] * b[2], -d1[2] * d2[2]]
    x = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]
    fx, fy = np.sqrt(np.abs(1.0 / x))
    return (fx + fy) / 2


def test_group_focals_are_zhang_per_group():
    rng = _rng(14)
    pv = _pixels(_random_views(rng, 14, noise=5e-4), f=700.0)
    Q, X, m = views.padded_views([q for q, _ in pv], [x for _, x in pv])
    H, bad = corners._dlt(Q, X, m)
    group = np.array([0] * 6 + [1] * 7 + [2])
    c = np.tile([319.5, 239.5], (len(H), 1))
    f = corners._group_focals(H, c, group, [0, 1, 2], ~bad)
    assert math.isnan(f[2])  # one view
    for g in (0, 1):
        ref = _zhang_twin(H[group == g], np.array([319.5, 239.5]))
        assert f[g] == pytest.approx(ref, rel=1e-9)
        assert corners.zhang_focal(H[group == g], (640, 480)) == pytest.approx(ref, rel=1e-9)


# --------------------------------------------------------------------------- division


def _division_moments(q, x):
    """M0, M1, M2 of one view from its 2n x 9 equation rows ``A`` and ``B``: the pairs
    ``y (h3 q) - (1 + lam r2)(h2 q) = 0`` and ``(1 + lam r2)(h1 q) - x (h3 q) = 0`` of the
    normalised board points ``q`` (centroid, mean distance sqrt(2))."""
    d = np.linalg.norm(q - q.mean(axis=0), axis=1).mean()
    s = math.sqrt(2.0) / d if d > 0 else 1.0
    A, B = [], []
    for (bx, by), (u, v) in zip((q - q.mean(axis=0)) * s, x, strict=True):
        p, r2, z = np.array([bx, by, 1.0]), u * u + v * v, np.zeros(3)
        A += [np.r_[z, -p, v * p], np.r_[p, z, -u * p]]
        B += [np.r_[z, -r2 * p, z], np.r_[r2 * p, z, z]]
    A, B = np.array(A), np.array(B)
    return A.T @ A, A.T @ B + B.T @ A, B.T @ B


def test_division_moments_are_the_equation_rows_per_view():
    rng = _rng(15)
    vs = _random_views(rng, 7, noise=1e-3)
    vs[3] = (np.zeros_like(vs[3][0]), vs[3][1])  # all board points at one place
    Q, x, m = views.padded_views([q for q, _ in vs], [x for _, x in vs])
    M = division.moments_padded(Q, x, m)
    for v, (q, xi) in enumerate(vs):
        for Mk, ref in zip(M, _division_moments(q, xi), strict=True):
            assert np.abs(Mk[v] - ref).max() <= 1e-12 * np.abs(ref).max(), v
    n0 = len(vs[0][0])
    M_full = division.moments_padded(Q[:1, :, :n0], x[:1, :, :n0], m[:1, :n0])
    for Mk, Mf in zip(M, M_full, strict=True):  # a full batch (no mask products) the same
        assert np.abs(Mk[0] - Mf[0]).max() <= 1e-14 * np.abs(Mf[0]).max()


def _lambda_twin(M0, M1, M2):
    """The minimum of ``F(lam) = sum_v eigvalsh(M0 + lam M1 + lam^2 M2)[0]`` over
    [-LAM_BOUND, LAM_BOUND] of one lens: the basin by a dense grid of ``F``, the minimum in it
    by Brent's method on ``F' = sum_v u_v' (M1 + 2 lam M2) u_v`` (each view's eigenvector by
    ``eigh``, one view at a time: ``F`` itself is flat to its rounding near the minimum)."""
    from scipy.optimize import brentq

    def F(lam):
        return sum(np.linalg.eigvalsh(a + lam * b + lam * lam * c)[0]
                   for a, b, c in zip(M0, M1, M2, strict=True))

    def dF(lam):
        out = 0.0
        for a, b, c in zip(M0, M1, M2, strict=True):
            u = np.linalg.eigh(a + lam * b + lam * lam * c)[1][:, 0]
            out += u @ (b + 2 * lam * c) @ u
        return out

    grid = np.linspace(-division.LAM_BOUND, division.LAM_BOUND, 601)
    k = int(np.argmin([F(g) for g in grid]))
    return brentq(dF, grid[k - 1], grid[k + 1], xtol=1e-12)


def test_lambdas_of_several_lenses_are_each_lens_minimum():
    rng = _rng(16)
    lenses = []
    for lam in (-0.5, -0.15, 0.0, 0.2):
        vs = _random_views(rng, 6, noise=1e-3)
        pts = []
        for q, xu in vs:  # distort by the division model: x_u = x_d / (1 + lam |x_d|^2)
            ru = np.linalg.norm(xu, axis=1)
            rd = (1 - np.sqrt(1 - 4 * lam * ru * ru)) / (2 * lam * ru) if lam else ru
            pts.append((q, xu * (rd / ru)[:, None]))
        Q, x, m = views.padded_views([q for q, _ in pts], [x for _, x in pts])
        lenses.append(division.moments_padded(Q, x, m))
    group = np.repeat(np.arange(len(lenses)), [len(M[0]) for M in lenses])
    est = division.lambdas(*(np.concatenate([M[k] for M in lenses]) for k in range(3)), group, len(lenses))
    for e, M in zip(est, lenses, strict=True):
        assert e == pytest.approx(_lambda_twin(*M), abs=1e-6)


@pytest.mark.parametrize("n_terms", [1, 2, 3])
def test_radial_from_division_is_lstsq(n_terms):
    rng = _rng(17)
    lam, f, S = -0.12, 420.0, 500.0
    for rd in (rng.uniform(0.05, 1.0, 60), np.full(30, 0.4)):  # the second: rank-deficient for 2, 3
        ru = rd / (1 + lam * rd * rd)
        rho2 = (ru * S / f) ** 2
        A = np.column_stack([rho2 ** (i + 1) for i in range(n_terms)])
        ref = np.linalg.lstsq(A, lam * rd * rd, rcond=None)[0]
        k = division.radial_from_division(lam, rd, f, S, n_terms=n_terms)
        assert np.abs(A @ k - lam * rd * rd).max() <= np.abs(A @ ref - lam * rd * rd).max() + 1e-12
        if rd.std() > 0:
            np.testing.assert_allclose(k, ref, rtol=1e-8)

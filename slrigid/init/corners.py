"""Initialiser layer: initial intrinsics and per-image poses from the corners alone (no hints).

This is the first half of Caliber's kinematic estimation: every observation gets its own
``camera_T_target`` before anything is known about the tree.

Intrinsics, per intrinsics group (the views of every camera of the group are pooled):

- **planar targets** (all target points within 1e-4 of the target's extent of a plane):
  Zhang's closed form as OpenCV implements it in ``cv2.initCameraMatrix2D`` (one
  homography per view; principal point at the image centre, square pixels, no skew,
  no distortion). It needs views that are not all parallel to each other. Computed in
  numpy for all views of all groups at once (:meth:`PlaneFrames.estimate`,
  :func:`zhang_focal`), with the homographies of the normalised DLT: OpenCV also minimises
  their reprojection error (:func:`homographies` does, as ``cv2.findHomography``), which
  moves f by 0.01-3 % on the shared datasets and the synthetic rigs but leaves the solve
  its optimum and its LM iterations (the same, or 1-2 fewer: docs/kinematic_estimation.md).
  A wide lens (:func:`_division_start`) is undistorted first.
- **non-planar targets** (>= 6 points per view): the direct linear transform of each view
  (``P = K [R | t]``, RQ decomposition); the median focal length over views, principal point
  at the image centre.

Entries named in the camera's ``fix`` are held at the observations' ``initial`` value, else 0
(FORMATS.md); ``fx``, ``fy``, ``cx``, ``cy`` cannot be fixed without an initial value.

No per-camera nonlinear refinement is done: it is slow next to the whole solve, and where
the closed form is far off it does not help (on the shared ladybug set, Zhang gives 781 px
against 378 at the optimum, and a bundle adjustment of the group's views alone settles near
660: one camera's small boards do not fix the focal length; the rigid chains do).

Poses: ``camera_T_target`` of each observation by PnP with those intrinsics (and the hinted
distortion, if any): ``SOLVEPNP_IPPE`` on planar targets (closed form, the better of its two
solutions), ``SOLVEPNP_SQPNP`` on non-planar ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import accumulate

import numpy as np

from ..errors import InputError
from ..geometry import inv_T, make_T
from .division import lambdas, moments_padded, radial_from_division, subsample
from .views import block_matrix, inv3, padded_views, point_sums, row_sums, trace

PLANAR_TOL = 1e-4
_EYE4 = np.eye(4)


def plane_frame(points: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
    """``(target_T_plane, plane_points)`` if the points are planar, else ``(None, points)``.

    ``plane_points`` have z = 0 and ``target_T_plane @ [p, 1]`` gives the target points.
    """
    P = np.asarray(points, float)
    z = P[:, 2]
    if len(P) and not (z != z[0]).any():  # the usual board: the same result, sooner
        T = _EYE4.copy()
        T[2, 3] = z[0]
        Q = P.copy()
        Q[:, 2] = 0.0
        return T, Q
    c = P.mean(axis=0)
    _, s, vt = np.linalg.svd(P - c)
    extent = max(float(s[0]), 1e-300)
    if s[2] > PLANAR_TOL * extent:
        return None, P
    if np.all(np.abs(P[:, 2] - P[0, 2]) <= PLANAR_TOL * np.ptp(P, axis=0).max()):
        T = make_T(np.eye(3), np.array([0.0, 0.0, P[0, 2]]))
    else:
        R = vt.T.copy()
        if np.linalg.det(R) < 0:
            R[:, 2] = -R[:, 2]
        T = make_T(R, c)
    Q = (P - T[:3, 3]) @ T[:3, :3]
    Q[:, 2] = 0.0
    return T, Q


#: a view's corners are collinear when the second singular value of its centred plane
#: points is below this fraction of the first (as ``solve.verdicts.COLLINEAR_REL``)
COLLINEAR_REL = 1e-3


def _collinear(plane_points: np.ndarray) -> bool:
    """Whether the plane points (z = 0) of a view lie on one line (or at one point)."""
    q = np.asarray(plane_points, float)[:, :2]
    c = q - q.mean(axis=0)
    w = np.linalg.eigvalsh(c.T @ c)  # squared singular values, ascending
    return bool(w[1] <= 0 or w[0] <= (COLLINEAR_REL**2) * w[1])


def camera_matrix(vec: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    d = dict(zip(names, vec, strict=True))
    return np.array([[d["fx"], d.get("s", 0.0), d["cx"]], [0.0, d["fy"], d["cy"]], [0, 0, 1.0]])


def opencv_distortion(vec: np.ndarray, names: tuple[str, ...]) -> np.ndarray | None:
    """OpenCV (k1, k2, p1, p2) from a Cal3DS2-style vector, or None for other models."""
    d = dict(zip(names, vec, strict=True))
    if set(names) != {"fx", "fy", "s", "cx", "cy", "k1", "k2", "p1", "p2"}:
        return None
    return np.array([d["k1"], d["k2"], d["p1"], d["p2"]], float)


def _dlt_focal(target_points: np.ndarray, image_points: np.ndarray) -> float | None:
    """Focal length from the DLT of one non-planar view, or None if degenerate."""
    import cv2

    X = np.asarray(target_points, float)
    x = np.asarray(image_points, float)
    if len(X) < 6:
        return None
    rows = []
    for (a, b, c), (u, v) in zip(X, x, strict=True):
        rows.append([a, b, c, 1, 0, 0, 0, 0, -u * a, -u * b, -u * c, -u])
        rows.append([0, 0, 0, 0, a, b, c, 1, -v * a, -v * b, -v * c, -v])
    _, s, vt = np.linalg.svd(np.asarray(rows))
    if s[-2] < 1e-9 * s[0]:
        return None
    P = vt[-1].reshape(3, 4)
    K = cv2.decomposeProjectionMatrix(P)[0]
    K = K / K[2, 2]
    f = 0.5 * (abs(K[0, 0]) + abs(K[1, 1]))
    return float(f) if np.isfinite(f) and f > 0 else None


def _gram(a: np.ndarray, u: np.ndarray, v: np.ndarray, R: np.ndarray | None = None,
          B: np.ndarray | None = None):
    """``sum_n w_n a_n a_n'`` of ``a`` (V, 3, n) for the weights ``1, u, v, u^2 + v^2``
    (each (V, n)): (V, 4, 3, 3); and ``R @ a'`` ((V, k, 3)) for rows ``R`` (V, k, n).
    ``B``: (V, 12 + k, n) work space whose rows 0:3 hold ``a`` already."""
    V, _, n = a.shape
    k = 0 if R is None else R.shape[1]
    if B is None:
        B = np.empty((V, 12 + k, n))
        B[:, 0:3] = a
    np.multiply(a, u[:, None], out=B[:, 3:6])
    np.multiply(a, v[:, None], out=B[:, 6:9])
    np.multiply(a, (u * u + v * v)[:, None], out=B[:, 9:12])
    if k:
        B[:, 12:] = R
    G = B @ a.transpose(0, 2, 1)
    return G[:, :12].reshape(V, 4, 3, 3), G[:, 12:]


def _blocks(G: np.ndarray, k: int) -> np.ndarray:
    """``[[G0, 0, -G1], [0, G0, -G2], [-G1, -G2, G3]]`` (V, 6 + k, 6 + k), the last block
    row / column cut to ``k``, from the Gram matrices ``G`` (V, 4, 3, 3) of :func:`_gram`:
    the normal matrix of a homography's equation rows ``[a, 0, -u a]``, ``[0, a, -v a]``
    (symmetric: each weighted Gram matrix is, but for rounding; it is used as it comes, not
    transposed, below the diagonal)."""
    G0, G1, G2, G3 = np.moveaxis(G, 1, 0)
    M = block_matrix([[G0, None, -G1], [None, G0, -G2], [-G1, -G2, G3]])
    return M if k == 3 else np.ascontiguousarray(M[:, :6 + k, :6 + k])


def _dlt_sums_index() -> tuple[list[str], np.ndarray]:
    """:func:`_dlt`'s names of its product rows ``E`` and, for its sums ``S`` (V, 7, 8) over
    points of ``E[3:10] E[0:8]'``, the (3, 3) columns of ``S`` that hold ``q q'`` for the
    normalised plane point ``q = (x, y, 1)``: ``S[:, w][:, QQ]`` is ``sum_n w_n q_n q_n'`` for the
    weight row ``w`` (``1`` is the mask, the homogeneous coordinate: 0 on the padding)."""
    rows = ["xy", "x", "y", "u", "v", "1", "xx", "yy", "uu", "vv"]
    products = rows[0:8]
    qq = [["xx", "xy", "x"], ["xy", "yy", "y"], ["x", "y", "1"]]
    return rows, np.array([[products.index(e) for e in row] for row in qq])


_E_ROWS, _QQ = _dlt_sums_index()
_WEIGHT = {w: i for i, w in enumerate(_E_ROWS[3:10])}  #: the rows of _dlt's S: its weights


def _trace_weights() -> np.ndarray:
    """``tr M = 2 tr G0 + tr G3`` of :func:`_dlt`'s normal matrix ``M = _blocks(G, 3)``, as
    weights (7, 8) on its sums ``S`` (``G3``: the weights ``uu`` and ``vv`` together)."""
    w = np.zeros((7, 8))
    for weight, factor in (("1", 2.0), ("uu", 1.0), ("vv", 1.0)):
        w[_WEIGHT[weight], np.diagonal(_QQ)] += factor
    return w


_TRACE_M = _trace_weights()
_EYE3 = np.eye(3)


#: :func:`_dlt` takes a view's plane points for collinear when the determinant of their
#: normalised scatter ``G0`` is below this times its trace cubed (the block inverse's error
#: then ~1e-16 / COLLINEAR / 27, still rounding-level)
COLLINEAR = 1e-6


def _dlt_9x9(Q: np.ndarray, X: np.ndarray, m: np.ndarray):
    """:func:`_dlt` by the 9 x 9 normal matrices (two ``np.linalg.solve`` steps of inverse
    iteration, :func:`_smallest_eigenvector`): for views whose plane points are (nearly)
    collinear, where the null vector is not unique and only this arithmetic gives the same
    (arbitrary) one as before."""
    cnt = m.sum(axis=1)[:, None]
    mm = m[:, None]
    P = np.concatenate([Q[:, :2], X], axis=1)  # (V, 4, n): plane x, y, pixel u, v
    with np.errstate(all="ignore"):  # a degenerate view gives inf / nan: dropped below
        c = (P * mm).sum(2) / cnt
        D = (P - c[..., None]) * mm
        s = cnt / np.abs(D).sum(2)
        bad = ~(np.isfinite(c).all(1) & np.isfinite(s).all(1))
        D *= s[..., None]
        c[bad], s[bad], D[bad] = 0.0, 1.0, 0.0
        q = np.empty_like(Q)
        q[:, :2] = D[:, :2]
        q[:, 2] = m
        q[bad] = 0.0
        M = _blocks(_gram(q, D[:, 2], D[:, 3])[0], 3)
        Hn = _smallest_eigenvector(M, 2).reshape(-1, 3, 3)
        Tq = np.zeros_like(Hn)
        Tq[:, 0, 0], Tq[:, 1, 1], Tq[:, 2, 2] = s[:, 0], s[:, 1], 1.0
        Tq[:, :2, 2] = -c[:, :2] * s[:, :2]
        Tx = np.zeros_like(Hn)
        Tx[:, 0, 0], Tx[:, 1, 1], Tx[:, 2, 2] = 1.0 / s[:, 2], 1.0 / s[:, 3], 1.0
        Tx[:, :2, 2] = c[:, 2:]
        H = Tx @ Hn @ Tq
        H = H / H[:, 2:, 2:]
    bad |= ~np.isfinite(H).all(axis=(1, 2))
    H[bad] = np.eye(3)
    return H, bad


def _dlt(Q: np.ndarray, X: np.ndarray, m: np.ndarray):
    """Normalised DLT of padded views (:func:`.views.padded_views`): ``(H (V, 3, 3) with H[2, 2] = 1,
    bad (V,))``; a degenerate view (bad) has the identity.

    The null vector of the normal matrix ``M = _blocks(G, 3)`` (``G``: the Gram matrices of
    :func:`_gram` of the normalised points) by two steps of inverse iteration from the last
    axis, ``x ~ Ms^-2 e9`` (``Ms = M + (1e-15 tr M) I``; a DLT's is near its null space, the
    next eigenvalue 1e3 times larger or more), ``np.linalg.eigh`` for a view whose residual
    ``|M x - (x'Mx) x|`` is still over 1e-6 of ``tr M``. ``Ms^-1`` by blocks: ``Ms = [[A, 0,
    -B1], [0, A, -B2], [-B1, -B2, C]]``, ``Ai = inv(A)``, ``P = [Ai B1; Ai B2; I]``,
    ``Si = inv(C - B1 Ai B1 - B2 Ai B2)``: ``Ms^-1 = diag(Ai, Ai, 0) + P Si P'`` (3 x 3
    inverses by the adjugate). The same vector as ``np.linalg.solve`` on the 9 x 9 matrices
    (:func:`_dlt_9x9`), to ~1e-15 on the shared and synthetic sets; views whose plane points
    are (nearly) collinear (:data:`COLLINEAR`), whose null vector is not unique, go to
    :func:`_dlt_9x9` itself."""
    V, _, n = Q.shape
    ones = np.ones(n)
    cnt = m @ ones
    w = ones if not cnt.min() < n else m  # the weights of the points' sums
    P = np.concatenate((Q[:, :2], X), axis=1)  # plane x, y, pixel u, v (contiguous: cheaper than a view of E)
    with np.errstate(all="ignore"):  # a degenerate view gives inf / nan: dropped below
        c = point_sums(P, w) / cnt[:, None]
        P -= c[..., None]
        if w is m:
            P *= m[:, None]
        s = cnt[:, None] / point_sums(np.abs(P), ones)
        P *= s[..., None]
        E = np.empty((V, 10, n))  # the rows _E_ROWS: products of the normalised coordinates
        E[:, 1:5] = P  # x, y, u, v
        E[:, 5] = m  # 1
        np.multiply(P, P, out=E[:, 6:10])  # xx, yy, uu, vv
        np.multiply(P[:, 0], P[:, 1], out=E[:, 0])  # xy
        S = E[:, 3:10] @ np.swapaxes(E[:, 0:8], 1, 2)  # (V, 7, 8): sums of weights x products
        qq = S[:, :, _QQ]  # (V, 7, 3, 3): sum_n w_n q_n q_n' for each weight w
        G0, G1, G2 = qq[:, _WEIGHT["1"]], qq[:, _WEIGHT["u"]], qq[:, _WEIGHT["v"]]
        G3 = qq[:, _WEIGHT["uu"]] + qq[:, _WEIGHT["vv"]]
        d = row_sums((S * _TRACE_M).reshape(V, 56))  # tr M (one sum: row_sums)
        # a degenerate view (no points, all at one point, inf / nan pixels): c or s is not
        # finite, so neither are its normalised points, their sums and d; every step below
        # is per view, and it gets the identity
        bad = ~np.isfinite(d)
        eI = (1e-15 * d + 1e-300)[:, None, None] * _EYE3
        As = G0 + eI
        Ai, det = inv3(As)
        tr = trace(As)
        # plane points (nearly) collinear: G0 (nearly) singular (its determinant / trace^3:
        # ~1/27 for a board, ~1/27 of the smallest / largest eigenvalue ratio when small)
        lined = ~((det > COLLINEAR * tr * tr * tr) | bad)
        B = np.stack([G1, G2], axis=1)  # (V, 2, 3, 3)
        Pm = Ai[:, None] @ B  # Ai B1, Ai B2
        BP = B @ Pm
        Si = inv3(G3 + eI - BP[:, 0] - BP[:, 1])[0]
        Pf = np.empty((V, 9, 3))  # P = [Ai B1; Ai B2; I]
        Pf[:, :6] = Pm.reshape(V, 6, 3)
        Pf[:, 6:] = _EYE3
        y = Pf @ Si[:, :, 2:]  # Ms^-1 e9
        z = Pf @ (Si @ (np.swapaxes(Pf, 1, 2) @ y))  # Ms^-1 y
        z[:, :6] += (Ai[:, None] @ y[:, :6].reshape(V, 2, 3, 1)).reshape(V, 6, 1)
        z = z[..., 0]
        x = z / np.sqrt(row_sums(z * z))[:, None]
        M = _blocks(np.stack([G0, G1, G2, G3], axis=1), 3)
        Mx = (M @ x[..., None])[..., 0]
        res = Mx - row_sums(x * Mx)[:, None] * x
        off = ~((row_sums(res * res) <= (1e-6 * d) ** 2) | bad)
        if off.any():
            x[off] = np.linalg.eigh(M[off])[1][..., 0]
        # H = Tx Hn Tq: Tq = diag(s_x, s_y, 1) [I, -c_q], Tx = [I, c_x] diag(1 / s_u, 1 / s_v, 1)
        H = x.reshape(V, 3, 3)
        H[:, :, :2] *= s[:, None, :2]
        H[:, :, 2] -= (H[:, :, :2] @ c[:, :2, None])[..., 0]
        H[:, :2] /= s[:, 2:, None]
        H[:, :2] += c[:, 2:, None] * H[:, 2:]
        H /= H[:, 2:, 2:]
        bad |= ~np.isfinite(H).all(axis=(1, 2))
    if lined.any():
        H[lined], bad[lined] = _dlt_9x9(Q[lined], X[lined], m[lined])
    if bad.any():
        H[bad] = _EYE3
    return H, bad


def _smallest_eigenvector(M: np.ndarray, steps: int = 2) -> np.ndarray:
    """Unit eigenvector of the smallest eigenvalue of each positive semi-definite matrix of
    ``M`` (V, k, k): ``steps`` of inverse iteration from the last axis (a DLT's is near its
    null space, the next eigenvalue 1e3 times larger or more), ``np.linalg.eigh`` for a
    matrix where its residual is still over 1e-6 (one step: 1e-3) of its trace."""
    k = M.shape[-1]
    d = np.einsum("vii->v", M)
    Ms = M + (1e-15 * d + 1e-300)[:, None, None] * np.eye(k)
    x = np.zeros(M.shape[:2])
    x[:, -1] = 1.0
    try:
        for _ in range(steps):
            x = np.linalg.solve(Ms, x[..., None])[..., 0]
            x /= np.sqrt(np.einsum("vi,vi->v", x, x))[:, None]
    except np.linalg.LinAlgError:
        return np.linalg.eigh(M)[1][..., 0]
    Mx = (M @ x[..., None])[..., 0]
    res = Mx - np.einsum("vi,vi->v", x, Mx)[:, None] * x
    off = ~(np.einsum("vi,vi->v", res, res) <= ((1e-6 if steps > 1 else 1e-3) * d) ** 2)
    if off.any():
        x[off] = np.linalg.eigh(M[off])[1][..., 0]
    return x


#: a view's Gauss-Newton stops after a step that lowers its squared error by less than this
#: fraction (the steps converge quadratically: Zhang's f is then within ~5e-6 of the
#: fully converged one on the shared and synthetic sets)
GN_GAIN = 1e-4


def _refine(H: np.ndarray, bad: np.ndarray, Q: np.ndarray, X: np.ndarray, m: np.ndarray,
            iterations: int) -> np.ndarray:
    """Gauss-Newton on the reprojection error of padded views (:func:`.views.padded_views`) from ``H``,
    each view until a step no longer lowers its error by more than :data:`GN_GAIN` of it,
    at most ``iterations`` steps; NaN for the ``bad`` views. The damping is relative to
    each diagonal entry (pixel and board units differ by orders of magnitude)."""
    H = H.copy()
    V, _, n = Q.shape
    mm = m[:, None]
    B = np.empty((V, 15, n))  # work space of _gram: a, u a, v a, (u^2 + v^2) a, residuals
    diag = np.arange(8)  # the diagonal of the 8 x 8 normal matrices: A[:, diag, diag]

    def project(H):
        P = H @ Q
        uv = P[:, :2] / P[:, 2:]
        r = (uv - X) * mm
        return P[:, 2:], uv, r, np.einsum("vkn,vkn->v", r, r)

    with np.errstate(all="ignore"):  # a poor view may project to infinity: not taken
        w, uv, r, cost = project(H)
        active = ~bad
        for _ in range(iterations):
            if not active.any():
                break
            a = np.multiply(Q, mm / w, out=B[:, 0:3])
            u, v = uv[:, 0], uv[:, 1]
            B[:, 12:14] = r
            np.multiply(u, r[:, 0], out=B[:, 14])
            B[:, 14] += v * r[:, 1]
            G, Ga = _gram(a, u, v, B[:, 12:], B)
            A = _blocks(G, 2)
            g = np.concatenate([Ga[:, 0], Ga[:, 1], -Ga[:, 2, :2]], axis=1)
            A[~active] = np.eye(8)
            d = A[:, diag, diag]
            A[:, diag, diag] = d + (1e-12 * d + (1e-24 * d.sum(1))[:, None])
            try:
                dh = np.linalg.solve(A, -g[..., None])[..., 0]
            except np.linalg.LinAlgError:
                break
            dh[~active] = 0.0
            moved = H.reshape(V, 9).copy()  # row-major: dh moves all but H[2, 2]
            moved[:, :8] += dh
            Hn = moved.reshape(V, 3, 3)
            wn, uvn, rn, cn = project(Hn)
            better = (cn < cost) & active
            gain = (cost - cn) / np.maximum(cost, 1e-300)
            if (better == active).all():
                H, cost, w, uv, r = Hn, cn, wn, uvn, rn
            else:
                H[better], cost[better] = Hn[better], cn[better]
                w[better], uv[better], r[better] = wn[better], uvn[better], rn[better]
            active = better & (gain > GN_GAIN)
    H[bad] = np.nan
    return H


def homographies(objs: list, imgs: list, iterations: int = 10) -> np.ndarray:
    """``image ~ H [X, Y, 1]`` per view (``objs``: (n, 2) plane points, ``imgs``: (n, 2)
    pixels; n >= 4), stacked (V, 3, 3) with ``H[2, 2] = 1``; NaN for a degenerate view.

    As ``cv2.findHomography`` with all points: the DLT on coordinates normalised per axis
    (centroid, mean absolute deviation), then the reprojection error minimised (Gauss-Newton
    here, at most ``iterations`` steps per view, ``iterations`` 0: the DLT alone; OpenCV:
    Levenberg-Marquardt, 10).
    """
    Q, X, m = padded_views(objs, imgs)
    H, bad = _dlt(Q, X, m)
    return _refine(H, bad, Q, X, m, iterations)


_ZHANG_U = np.array([[1.0, 0.0, 0.5, 0.5], [0.0, 1.0, 0.5, -0.5]])  # (a, b) -> a, b, (a + b) / 2, (a - b) / 2


def _zhang_products(H: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Zhang's two equations per view, as the products ``P`` (V, 3, 2): component ``k`` of
    ``a * b`` and of ``d1 * d2`` (columns), ``a``, ``b`` the homography's first two columns
    with the principal point ``c`` ((2,) or (V, 2)) taken out and ``d1, d2 = (a +- b) / 2``
    their diagonals, each of the four normalised; components 0, 1 multiply ``1 / fx^2``,
    ``1 / fy^2``, component 2 is minus the right-hand side. NaN for a zero homography."""
    Hc = np.array(H, float)[:, :, :2]
    Hc[:, :2] -= np.asarray(c, float)[..., :, None] * Hc[:, 2:3]
    U = Hc @ _ZHANG_U  # (V, 3 components, 4): a, b and the diagonals (exact: * 0.5)
    with np.errstate(invalid="ignore", divide="ignore"):  # a zero (left-out) view
        U /= np.sqrt(np.einsum("vkj,vkj->vj", U, U))[:, None]
    return np.stack([U[..., 0] * U[..., 1], U[..., 2] * U[..., 3]], axis=-1)


def _zhang_rows(H: np.ndarray, c: np.ndarray):
    """Zhang's two equations per view in ``(1 / fx^2, 1 / fy^2)``: ``A`` (V, 2, 2) and ``rhs``
    (V, 2), from homographies (V, 3, 3) and principal points ``c`` ((2,) or (V, 2))."""
    P = _zhang_products(H, c)
    return np.swapaxes(P[:, :2], 1, 2), -P[:, 2]


def _zhang_solve(A: np.ndarray, rhs: np.ndarray) -> float:
    f, *_ = np.linalg.lstsq(A.reshape(-1, 2), rhs.reshape(-1), rcond=None)
    with np.errstate(divide="ignore"):
        fx, fy = np.sqrt(np.abs(1.0 / f))
    return float((fx + fy) / 2.0)


def _centre(image_size) -> np.ndarray:
    w, h = image_size
    return np.array([(w - 1) * 0.5 if w else 0.5, (h - 1) * 0.5 if h else 0.5])


def zhang_focal(H: np.ndarray, image_size) -> float:
    """OpenCV's ``initCameraMatrix2D`` (aspect ratio 1) from homographies (V, 3, 3): the
    principal point at the image centre, ``1 / f^2`` by least squares from the orthogonality
    of each view's (h1, h2) and of its diagonals; ``f`` the mean of the x and y focal lengths."""
    return _zhang_solve(*_zhang_rows(H, _centre(image_size)))


def _group_focals(H: np.ndarray, c: np.ndarray, group: np.ndarray, groups, ok=None) -> dict:
    """:func:`zhang_focal` of the views of each of ``groups`` (``group`` (V,): each view's),
    over its views with a finite homography (``ok`` (V,), if given: those views, whose
    homographies must then all be finite); NaN for a group with fewer than 2. The least
    squares by the 2 x 2 normal equations of all groups at once (``lstsq`` for a group
    whose normal matrix is near-singular).

    :func:`_zhang_rows`' arithmetic; the normal equations from one Gram matrix per view of
    its products ``P`` (3 components x 2 equations: ``[A | -rhs]'``), the rhs's sign dropped
    (only ``|det / ...|`` is taken), and solved per group in Python floats (the same
    operations as on arrays)."""
    V = len(H)
    if ok is None:
        ok = np.isfinite(H).all(axis=(1, 2))
        H = np.where(ok[:, None, None], H, 0.0)
    groups = list(groups)
    P = _zhang_products(H, c)
    if not ok.all():  # (a zero homography's rows are NaN: 0 / 0)
        P[~ok] = 0.0
    W = (group[:, None] == np.array(groups)[None, :]) & ok[:, None]  # (V, G)
    # per group, sum over its views of [A | -rhs]' [A | -rhs] (3 x 3)
    N = (W.T.astype(np.float64) @ (P @ np.swapaxes(P, 1, 2)).reshape(V, 9)).reshape(-1, 3, 3).tolist()
    count = W.sum(axis=0).tolist()
    out = {}
    for j, g in enumerate(groups):
        if count[j] < 2:
            out[g] = np.nan
            continue
        (n00, n01, b0), (n10, n11, b1), _ = N[j]
        det = n00 * n11 - n01 * n10
        if det > 1e-8 * n00 * n11:
            fx, fy = (math.sqrt(abs(_quotient(det, d)))
                      for d in (n11 * b0 - n01 * b1, n00 * b1 - n10 * b0))
            out[g] = (fx + fy) / 2.0
        else:
            Pj = P[W[:, j]]
            out[g] = _zhang_solve(np.swapaxes(Pj[:, :2], 1, 2), -Pj[:, 2])
    return out


def _quotient(a: float, b: float) -> float:
    """``a / b`` as numpy divides floats (inf or NaN for ``b = 0``)."""
    if b:
        return a / b
    return math.copysign(math.inf, a) * math.copysign(1.0, b) if a and a == a else math.nan


@dataclass
class GroupStart:
    """What :meth:`PlaneFrames.estimate` found of one intrinsics group."""

    n_planar: int  #: views of a planar target with >= 4 points
    focals: list  #: DLT focal lengths of the non-planar views
    f: float | None = None  #: Zhang's pinhole f (None: not computed or not usable)
    wide: tuple | None = None  #: :func:`_division_start`'s ``(f, {k: value}, lambda)``
    n_collinear: int = 0  #: planar views whose corners lie on one line (no homography)


def _division_candidate(cam) -> list | None:
    """The free ``k1`` (``k2``) of a lens that may get the division start, else None."""
    ks = [n for n in ("k1", "k2") if n in cam.param_names and n not in cam.fix]
    return ks if cam.model in ("Cal3DS2", "radial6") and "k1" in ks else None


class PlaneFrames(dict):
    """:func:`plane_frame` of each observation's target points, memoised by
    ``(configuration, index)`` (the intrinsics and the PnP both need it); and the
    intrinsics groups' starts (:meth:`estimate`)."""

    def __init__(self):
        super().__init__()
        self.starts: dict = {}  # (group, distortion) -> GroupStart

    def get_frame(self, ci: int, oi: int, ob):
        r = self.get((ci, oi))
        if r is None:
            r = self[(ci, oi)] = plane_frame(ob.target_points)
        return r

    def fill(self, items: list):
        """:meth:`get_frame` of each ``(ci, oi, ob)`` of ``items`` not memoised yet, the
        targets whose points all have one z (:func:`plane_frame`'s fast path: the same
        frames) in one batch."""
        todo = [((ci, oi), P) for ci, oi, ob in items
                if (ci, oi) not in self and len(P := np.asarray(ob.target_points, float))]
        if not todo:
            return
        counts = [len(P) for _, P in todo]
        P = np.concatenate([P for _, P in todo])
        z = P[:, 2]
        V, n = len(todo), counts[0]
        if counts.count(n) == V:  # the usual: one point count (min / max: exact either way)
            z = z.reshape(V, n)
            flat = (z.min(axis=1) == z.max(axis=1)).tolist()
            z0 = z[:, 0]
        else:
            ends = list(accumulate(counts))
            starts = [0, *ends[:-1]]
            flat = (np.minimum.reduceat(z, starts) == np.maximum.reduceat(z, starts)).tolist()
            z0 = z[starts]
        Q = P.copy()
        Q[:, 2] = 0.0
        T = np.repeat(_EYE4[None], V, axis=0)
        T[:, 2, 3] = z0
        if counts.count(n) == V:
            Qs = Q.reshape(V, n, 3)
            for (k, Pk), fl, Tk, Qk in zip(todo, flat, T, Qs, strict=True):
                self[k] = (Tk, Qk) if fl else plane_frame(Pk)
            return
        for (k, Pk), a, b, fl, Tk in zip(todo, starts, ends, flat, T, strict=True):
            self[k] = (Tk, Q[a:b]) if fl else plane_frame(Pk)

    def padded(self, problem, keys: list):
        """The planar views ``keys`` as :func:`.views.padded_views` arrays (plane xy, pixels)."""
        obs = problem.obs.configurations
        pts = [(self.get_frame(ci, oi, ob)[1], ob.image_points)
               for ci, oi in keys for ob in (obs[ci].observations[oi],)]
        return padded_views([q[:, :2] for q, _ in pts], [x for _, x in pts])

    def estimate(self, problem, groups: dict, distortion: bool = True) -> dict:
        """:class:`GroupStart` of each intrinsics group of ``groups`` (name -> cameras),
        the groups not known yet computed together: Zhang's f over a group's planar views
        and the division-model start of a wide lens (:func:`_division_start`), the
        homographies of all groups in one batch."""
        todo = {g: cams for g, cams in groups.items() if (g, distortion) not in self.starts}
        if todo:
            self.starts.update({(g, distortion): s for g, s in self._estimate(
                problem, todo, distortion).items()})
        return {g: self.starts[(g, distortion)] for g in groups}

    def _estimate(self, problem, groups: dict, distortion: bool) -> dict:
        of_cam = {c.name: g for g, cams in groups.items() for c in cams}
        planar: dict[str, list] = {g: [] for g in groups}
        out = {g: GroupStart(0, []) for g in groups}
        items = [(ci, oi, ob) for ci, cfg in enumerate(problem.obs.configurations)
                 for oi, ob in enumerate(cfg.observations)
                 if ob.camera in of_cam and len(ob.image_points) >= 4]
        self.fill(items)
        for ci, oi, ob in items:
            g = of_cam[ob.camera]
            frame = self.get_frame(ci, oi, ob)
            if frame[0] is not None and _collinear(frame[1]):
                out[g].n_collinear += 1  # a line of corners fixes no homography
            elif frame[0] is not None:
                planar[g].append((ci, oi))
            else:
                f = _dlt_focal(ob.target_points, ob.image_points)
                if f is not None:
                    out[g].focals.append(f)
        for g in groups:
            out[g].n_planar = len(planar[g])
        zg = [g for g in groups if len(planar[g]) >= 2]
        if not zg:
            return out
        keys = [k for g in zg for k in planar[g]]
        gid = np.repeat(np.arange(len(zg)), [len(planar[g]) for g in zg])
        Q, X, m = self.padded(problem, keys)
        H, bad = _dlt(Q, X, m)
        c = np.array([_centre(groups[g][0].image_size) for g in zg])[gid]
        size = {i: groups[g][0].image_size for i, g in enumerate(zg)}
        S = {i: 0.5 * float(np.hypot(*size[i])) for i in size}
        ks = {i: _division_candidate(groups[g][0]) if distortion else None
              for i, g in enumerate(zg)}
        f0 = _group_focals(H, c, gid, range(len(zg)), ~bad)  # (H: the identity where bad)
        fz = {i: f0[i] if np.isfinite(f0[i]) and f0[i] > 0 else None for i in size}
        wide = [i for i in size if ks[i] and (f := fz[i]) is not None and S[i] / f >= NARROW]
        starts = _division_start(Q, X, m, gid, wide, c, S, ks) if wide else {}
        for i, g in enumerate(zg):
            out[g].f, out[g].wide = fz[i], starts.get(i)
        return out


def intrinsics_from_corners(problem, group: str, cams, hint: dict | None,
                            planes: PlaneFrames | None = None, distortion: bool = True,
                            ) -> tuple[np.ndarray, str]:
    """Initial intrinsics vector of one group; and a note saying how it was found.
    ``distortion``: estimate ``k1`` (``k2``) and undistort before Zhang's closed form
    (:func:`_division_start`); False: a pinhole estimate, distortion 0."""
    names = cams[0].param_names
    fixed = set(cams[0].fix)
    hint = hint or {}
    for req in ("fx", "fy", "cx", "cy"):
        if req in fixed and req not in hint:
            raise InputError(
                f"{problem.obs.source}: cameras.{cams[0].name}.initial.{req}: `{req}` is fixed "
                "in the setup but has no initial value to be fixed at"
            )
    w, h = cams[0].image_size
    planes = PlaneFrames() if planes is None else planes
    est = planes.estimate(problem, {group: cams}, distortion)[group]
    label = f"intrinsics group {group!r}" if len(cams) > 1 or group != cams[0].name else (
        f"camera {cams[0].name!r}")
    f, wide = None, None
    how = ""
    if est.f is not None:
        f = est.f
        how = f"Zhang's closed form over {est.n_planar} planar views"
        wide = est.wide
        if wide is not None:
            f, radial, lam = wide
            ks = ", ".join(f"{n} {x:.3g}" for n, x in radial.items())
            how += (f", the corners undistorted by Fitzgibbon's division model (lambda "
                    f"{lam:.3g} per half-diagonal squared; {ks})")
    if f is None and est.focals:
        f = float(np.median(est.focals))
        how = f"DLT over {len(est.focals)} non-planar views"
    if f is None:
        line = (f" (besides {est.n_collinear} view(s) whose corners are collinear: corners on "
                "one line fix no homography, so such views cannot start the intrinsics)"
                if est.n_collinear else "")
        raise InputError(
            f"{problem.obs.source}: cannot estimate the intrinsics of {label} from the corners: "
            f"it needs >= 2 views of a planar target (or >= 1 of a non-planar one with >= 6 "
            f"points); it has {est.n_planar} planar and {len(est.focals)} usable non-planar "
            f"views{line}. Give cameras.{cams[0].name}.initial or more views"
        )
    start = {"fx": f, "fy": f, "cx": (w - 1) / 2.0, "cy": (h - 1) / 2.0}
    if wide is not None:
        start.update(radial)
    vec = np.array([float(hint[n]) if n in fixed and n in hint else start.get(n, 0.0) for n in names])
    return vec, f"{label}: {how} (f = {f:.6g} px)"


#: half-diagonal / Zhang's pinhole f below which a lens is too narrow for its distortion to
#: bias f (half field of view under 17 deg: k1 r^2 < 0.09 k1 at the image corner)
NARROW = 0.3


def _division_start(Q, X, m, gid, groups: list, c, S: dict, ks: dict) -> dict:
    """For lenses with a free ``k1`` in a radial-polynomial model (``ks``: its free ``k1``
    (``k2``)): the division-model lambda of its planar views (:mod:`.division`),
    Zhang's f from the undistorted corners, and the free ``k1`` (``k2``) matching the
    division model. Per lens of ``groups`` (indices in ``gid``, the lens of each padded view
    of ``Q, X, m``; ``c`` the views' image centres, ``S`` the lenses' half diagonals):
    ``(f, {name: value}, lambda)``, or None if an estimate fails. Only lenses whose pinhole
    f says they are not narrower than :data:`NARROW` get here: Zhang's f from the distorted
    corners is biased long by barrel distortion (the shared ladybug: 781 px against 378; a
    synthetic 694 px phone camera: 823), and the bias hides the lens's width, so only lenses
    that look narrower than :data:`NARROW` even so are left out (the shared stereo pair,
    0.11 and 0.23; the gantry, 0.20)."""
    if len(groups) <= gid.max():  # not every lens of the batch
        sel = np.flatnonzero(np.isin(gid, groups))
        Q, X, m, gid, c = Q[sel], X[sel], m[sel], gid[sel], c[sel]
    gl = gid.tolist()
    views: dict[int, list[int]] = {i: [] for i in groups}  # each lens's views
    for v, i in enumerate(gl):
        views[i].append(v)
    Sv = np.array([S[i] for i in gl])[:, None, None]
    x = (X - c[..., None]) / Sv
    local = np.searchsorted(groups, gid)  # groups: increasing
    sub = [v for i in groups for v in views[i][subsample(len(views[i]))]]
    lam = lambdas(*moments_padded(Q[sub], x[sub], m[sub]), local[sub], len(groups))
    lv = lam[local][:, None, None]
    r2 = (x * x).sum(axis=1, keepdims=True)
    und = c[..., None] + Sv * x / (1.0 + lv * r2)
    H, bad = _dlt(Q, und, m)
    fd = _group_focals(H, c, gid, groups, ~bad)
    radii = np.sqrt(r2[:, 0])
    full = bool(m.all())
    lams = lam.tolist()
    out: dict[int, tuple | None] = {}
    for j, i in enumerate(groups):
        if not (math.isfinite(fd[i]) and fd[i] > 0):
            out[i] = None
            continue
        vi: list[int] | slice = views[i]
        if views[i] == list(range(views[i][0], views[i][-1] + 1)):  # (the usual: together)
            vi = slice(views[i][0], views[i][-1] + 1)
        rad = radii[vi].ravel() if full else radii[vi][m[vi] > 0]
        k = radial_from_division(lams[j], rad, fd[i], S[i], n_terms=len(ks[i])).tolist()
        out[i] = (float(fd[i]), dict(zip(ks[i], k, strict=True)), lams[j]) if (
            all(map(math.isfinite, k))) else None
    return out


def pose_candidates(K: np.ndarray, dist, target_points, image_points,
                    plane=None) -> list[np.ndarray]:
    """``camera_T_target`` candidates by PnP, best reprojection first; [] when PnP fails.

    A planar target gives IPPE's two solutions (a small or distant board is often ambiguous
    between a pose and its mirror tilt; the tree's consistency picks between them).
    ``plane``: :func:`plane_frame` of the target points, if already known.

    One view at a time, by OpenCV. ``initialize.observation_poses`` poses the planar views
    of all cameras in one batch by :func:`.ippe.pose_candidates_cameras` (the same
    candidates, vectorised; ``tests/test_ippe.py`` holds the two to 1e-6) and calls this for
    the non-planar ones (``SOLVEPNP_SQPNP``).
    """
    import cv2

    T_tp, Q = plane_frame(target_points) if plane is None else plane
    img = np.asarray(image_points, np.float64).reshape(-1, 1, 2)
    if T_tp is not None:
        if len(Q) < 4:
            return []
        flags = cv2.SOLVEPNP_IPPE
    else:
        if len(Q) < 6:
            return []
        flags, T_tp = cv2.SOLVEPNP_SQPNP, np.eye(4)
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(Q.reshape(-1, 1, 3), img, K, dist, flags=flags)
    except cv2.error:
        return []
    out = []
    plane_T_target = inv_T(T_tp)
    for rvec, tvec in zip(rvecs[:n], tvecs[:n], strict=True):
        if not (np.isfinite(rvec).all() and np.isfinite(tvec).all()):
            continue
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = tvec.ravel()
        T = T @ plane_T_target
        if T[2, 3] > 0:
            out.append(T)
    return out

"""Planar PnP of many views at once: OpenCV's ``SOLVEPNP_IPPE``, vectorised over views.

``cv2.solvePnPGeneric(..., flags=cv2.SOLVEPNP_IPPE)`` (OpenCV's ``modules/3d/src/solvepnp.cpp``
and ``ippe.cpp``, ``IPPE::PoseSolver::solveGeneric``; Collins and Bartoli, IJCV 2014) does,
per view:

1. ``cv2.undistortPoints`` of the pixels to normalised coordinates (5 fixed iterations);
2. the plane points centred on their centroid (the canonical frame);
3. the homography plane -> normalised points by ``HomographyHO::homographyHO`` (isotropic
   normalisation of both point sets, then a 3-unknown linear system reduced by the affine
   part, its null vector by SVD);
4. the two rotations from the homography's Jacobian at the centroid
   (``solveCanonicalForm``, ``computeRotations``) and, for each, the translation by linear
   least squares (``computeTranslation``);
5. the two poses sorted by their RMS reprojection error **in normalised coordinates,
   without distortion, accumulated in float32** (``evalReprojError``); on a tie the first
   solution of step 4 comes first.

Here steps 2-5 run for all views at once on stacks ``(V, 2, n)`` (x row, y row) padded to
the largest point count, with a mask; step 1 is one ``cv2.undistortPoints`` call per camera
(:func:`normalized_points`). The arithmetic is OpenCV's, regrouped into small matrix
products (the same sums in another order; step 3's SVD null vector is the eigenvector of
``D^T D`` for its smallest eigenvalue, in closed form); the poses agree with OpenCV's to
~1e-9 rad and ~1e-13 relative translation on the shared datasets (``tests/test_ippe.py``
checks 1e-6 rad / 1e-6 relative), as does the order of the two solutions except where
their float32 errors tie to the last bit. OpenCV
returns rotations as vectors through its own ``rot2vec`` (``acos``-based); here the
rotation matrices are returned directly.

Deliberate differences, only on degenerate input:

- a view whose plane points or normalised image points are collinear (the smaller
  eigenvalue of their normalised 2x2 scatter below ``DEGENERATE`` of the larger) gives no
  solution (OpenCV divides by a rounding-level determinant and returns garbage poses);
- ``sqrt(1 - |column|^2)`` of ``computeRotations`` is clamped at 0 (OpenCV gives NaN when
  rounding makes the argument -1e-16, on an exactly fronto-parallel noise-free view).

As OpenCV, a view fails (no solution) when the Jacobian's largest singular value is below
float32's epsilon (``gamma is zero``), or when it has fewer than 4 points.
"""

from __future__ import annotations

import numpy as np

DEGENERATE = 1e-12  #: smallest/largest eigenvalue ratio of a view's 2x2 point scatter
_FLT_EPS = float(np.finfo(np.float32).eps)


def stack(points: list) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """``(P, m, counts)``: the views' (n_i, >= 2) arrays' first two columns as ``P`` (V, 2, n_max)
    (x row, y row; padding 0), the mask ``m`` (V, n_max) (1.0 for a real point; None when
    every view has n_max points) and ``counts`` (V,)."""
    counts = np.array([len(p) for p in points], dtype=np.intp)
    if len(points) and (counts == counts[0]).all():
        P = np.asarray(points, np.float64).reshape(len(points), counts[0], -1)[..., :2]
        return np.ascontiguousarray(P.transpose(0, 2, 1)), None, counts
    flat = np.concatenate([np.asarray(p, np.float64).reshape(len(p), -1)[:, :2] for p in points]) \
        if len(points) else np.zeros((0, 2))
    P, m = stack_flat(flat, counts)
    return P, m, counts


def stack_flat(flat: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`stack` of the views' points given end to end (``flat`` (sum counts, 2))."""
    V = len(counts)
    nmax = int(counts.max()) if V else 0
    if V and (counts == nmax).all():
        return np.ascontiguousarray(flat.reshape(V, nmax, 2).transpose(0, 2, 1)), None
    m = np.arange(nmax)[None, :] < np.asarray(counts)[:, None]
    P = np.zeros((V, nmax, 2))
    P[m] = flat
    return np.ascontiguousarray(P.transpose(0, 2, 1)), m.astype(np.float64)


def undistort(K: np.ndarray, dist, pixels: np.ndarray) -> np.ndarray:
    """``cv2.undistortPoints`` of (N, 2) pixels to normalised coordinates (N, 2), as
    ``solvePnPGeneric`` does (5 fixed iterations; ``dist``: OpenCV's coefficients or None)."""
    import cv2

    if not len(pixels):
        return np.zeros((0, 2))
    return cv2.undistortPoints(np.asarray(pixels, np.float64).reshape(-1, 1, 2),
                               np.asarray(K, np.float64), dist).reshape(-1, 2)


def normalized_points(K: np.ndarray, dist, image_points: list) -> list:
    """Every view's pixels (list of (n_i, 2)) in normalised coordinates, by ONE
    :func:`undistort` call."""
    if not image_points:
        return []
    und = undistort(K, dist, np.concatenate([np.asarray(x, np.float64).reshape(-1, 2)
                                             for x in image_points]))
    return np.split(und, np.cumsum([len(x) for x in image_points])[:-1])


def _normalize_isotropic(P: np.ndarray, m, n: np.ndarray):
    """``HomographyHO::normalizeDataIsotropic`` per view (``P``: (V, 2, n)): ``(Pn, centroid,
    beta)``, ``Pn = (P - centroid) * beta`` (0 at padding), of mean squared norm 2."""
    c = P.sum(axis=2) / n[:, None]  # padding is 0
    d = P - c[:, :, None]
    if m is not None:
        d *= m[:, None]
    beta = np.sqrt(2 * n / (d * d).sum(axis=(1, 2)))
    return d * beta[:, None, None], c, beta


def _smallest_eigenvectors(G: np.ndarray) -> np.ndarray:
    """Unit eigenvector (V, 3) of each symmetric 3x3 ``G`` for its smallest eigenvalue: the
    eigenvalue in closed form (trigonometric solution of the characteristic cubic), the
    vector as the largest column of the adjugate of ``G - lambda I``."""
    g00, g11, g22 = G[:, 0, 0], G[:, 1, 1], G[:, 2, 2]
    g01, g02, g12 = G[:, 0, 1], G[:, 0, 2], G[:, 1, 2]
    q = (g00 + g11 + g22) / 3.0
    p1 = g01 * g01 + g02 * g02 + g12 * g12
    a, b, c = g00 - q, g11 - q, g22 - q
    p = np.sqrt((a * a + b * b + c * c + 2.0 * p1) / 6.0)
    # det((G - q I) / p) / 2, in [-1, 1] up to rounding (NaN for G = q I: a failed view)
    r = (a * (b * c - g12 * g12) - g01 * (g01 * c - g12 * g02) + g02 * (g01 * g12 - b * g02)) / (
        2.0 * p * p * p)
    lam = q + 2.0 * p * np.cos(np.arccos(np.minimum(np.maximum(r, -1.0), 1.0)) / 3.0 + 2.0 * np.pi / 3.0)
    a, b, c = g00 - lam, g11 - lam, g22 - lam
    adj = np.empty((len(G), 3, 3))  # adjugate of G - lam I (symmetric, rank 1: ~ v v^T)
    adj[:, 0, 0], adj[:, 1, 1], adj[:, 2, 2] = b * c - g12 * g12, a * c - g02 * g02, a * b - g01 * g01
    adj[:, 0, 1] = adj[:, 1, 0] = g02 * g12 - g01 * c
    adj[:, 0, 2] = adj[:, 2, 0] = g01 * g12 - g02 * b
    adj[:, 1, 2] = adj[:, 2, 1] = g01 * g02 - a * g12
    v = adj[np.arange(len(G)), np.abs(adj.reshape(-1, 9)[:, ::4]).argmax(axis=1)]
    return v / np.sqrt((v * v).sum(axis=1))[:, None]


def _homographies(A: np.ndarray, B: np.ndarray, m, n: np.ndarray):
    """``HomographyHO::homographyHO`` per view (``A``, ``B``: (V, 2, n)): H (V, 3, 3),
    ``B ~ H [A, 1]``, H[2, 2] = 1; and a per-view flag, False where the plane or the image
    points are collinear."""
    An, ca, ba = _normalize_isotropic(A, m, n)
    Bn, cb, bb = _normalize_isotropic(B, m, n)
    AAT = An @ np.swapaxes(An, 1, 2)
    BBT = Bn @ np.swapaxes(Bn, 1, 2)
    dt = AAT[:, 0, 0] * AAT[:, 1, 1] - AAT[:, 0, 1] * AAT[:, 1, 0]
    # both scatters have trace 2n: det / n^2 ~ 4 * (smaller / larger eigenvalue) when small
    ok = (dt > 4 * DEGENERATE * n * n) & (
        BBT[:, 0, 0] * BBT[:, 1, 1] - BBT[:, 0, 1] * BBT[:, 1, 0] > 4 * DEGENERATE * n * n)
    # rows: C1..C4 = -(bx ax, bx ay, by ax, by ay) centred, and -bx, -by: Mx = [C1, C2, -bx] etc.
    Mxy = np.empty((len(A), 6, A.shape[2]))
    Mxy[:, 0:2] = Bn[:, 0:1] * An
    Mxy[:, 3:5] = Bn[:, 1:2] * An
    Mxy[:, 2], Mxy[:, 5] = Bn[:, 0], Bn[:, 1]
    Mxy *= -1.0
    mC = Mxy.sum(axis=2) / n[:, None]
    mC[:, (2, 5)] = 0.0
    Mxy -= mC[:, :, None]
    if m is not None:
        Mxy *= m[:, None]
    AATi = np.empty((len(A), 2, 2))
    AATi[:, 0, 0], AATi[:, 1, 1] = AAT[:, 1, 1], AAT[:, 0, 0]
    AATi[:, 0, 1], AATi[:, 1, 0] = -AAT[:, 0, 1], -AAT[:, 1, 0]
    AATi /= dt[:, None, None]
    Bxy = np.swapaxes(AATi @ (An @ np.swapaxes(Mxy, 1, 2)), 1, 2)  # (V, 6, 2): [Bx; By]^T, Bx = Pp Mx
    D = Mxy - Bxy @ An  # (V, 6, n): OpenCV's D = [Mx - A^T Bx; My - A^T By], transposed by blocks
    G6 = D @ np.swapaxes(D, 1, 2)
    G = G6[:, :3, :3] + G6[:, 3:, 3:]
    G[~ok] = np.eye(3)
    h = _smallest_eigenvectors(G)  # h7, h8, h9: D's right singular vector of its smallest singular value
    Hn = np.empty((len(A), 3, 3))
    Hn[:, 0, :2] = -(Bxy[:, :3].transpose(0, 2, 1) @ h[:, :, None])[..., 0]
    Hn[:, 1, :2] = -(Bxy[:, 3:].transpose(0, 2, 1) @ h[:, :, None])[..., 0]
    Hn[:, 0, 2] = -(mC[:, 0] * h[:, 0] + mC[:, 1] * h[:, 1])
    Hn[:, 1, 2] = -(mC[:, 3] * h[:, 0] + mC[:, 4] * h[:, 1])
    Hn[:, 2] = h
    TB = np.zeros((len(A), 3, 3))
    TB[:, 0, 0] = TB[:, 1, 1] = 1.0 / bb
    TB[:, :2, 2], TB[:, 2, 2] = cb, 1.0
    TAi = np.zeros((len(A), 3, 3))
    TAi[:, 0, 0] = TAi[:, 1, 1] = ba
    TAi[:, :2, 2], TAi[:, 2, 2] = -ba[:, None] * ca, 1.0
    H = TB @ Hn @ TAi
    return H / H[:, 2:, 2:], ok


def _rotations(H: np.ndarray):
    """``solveCanonicalForm`` / ``computeRotations``: the two rotations (V, 2, 3, 3) from the
    Jacobian of H at (0, 0), and a per-view flag (False: OpenCV throws, "gamma is zero")."""
    V = len(H)
    J = H[:, :2, :2] - H[:, :2, 2:] * H[:, 2:, :2]  # j_ik = H_ik - H_i2 H_2k
    pq = H[:, :2, 2]
    # Rv = rotateVec2ZAxis((p, q, 1))^T (az > 0: never its 180-degree branch)
    nrm = np.sqrt(1.0 + (pq * pq).sum(axis=1))
    w = pq / nrm[:, None]
    d = 1.0 / (1.0 + 1.0 / nrm)
    Rv = np.empty((V, 3, 3))
    Rv[:, :2, :2] = np.eye(2) - d[:, None, None] * (w[:, :, None] * w[:, None, :])
    Rv[:, :2, 2], Rv[:, 2, :2] = w, -w
    Rv[:, 2, 2] = 1.0 - (w * w).sum(axis=1) * d
    Bm = Rv[:, :2, :2] - pq[:, :, None] * Rv[:, 2:, :2]  # b_ij = rv_ij - (p, q)_i rv_2j
    Bi = np.empty((V, 2, 2))
    Bi[:, 0, 0], Bi[:, 1, 1] = Bm[:, 1, 1], Bm[:, 0, 0]
    Bi[:, 0, 1], Bi[:, 1, 0] = -Bm[:, 0, 1], -Bm[:, 1, 0]
    Bi /= (Bm[:, 0, 0] * Bm[:, 1, 1] - Bm[:, 0, 1] * Bm[:, 1, 0])[:, None, None]
    A = Bi @ J
    ata = A @ np.swapaxes(A, 1, 2)
    ata00, ata01, ata11 = ata[:, 0, 0], ata[:, 0, 1], ata[:, 1, 1]
    gamma2 = 0.5 * (ata00 + ata11 + np.sqrt((ata00 - ata11) * (ata00 - ata11) + 4.0 * ata01 * ata01))
    gamma = np.sqrt(np.maximum(gamma2, 0.0))
    ok = (gamma2 >= 0) & (gamma >= _FLT_EPS)
    rt = A / np.where(ok, gamma, 1.0)[:, None, None]
    b = np.sqrt(np.maximum(1.0 - (rt * rt).sum(axis=1), 0.0))  # per column: sqrt(1 - rt0j^2 - rt1j^2)
    b[:, 1] = np.where(rt[:, 0, 0] * rt[:, 0, 1] + rt[:, 1, 0] * rt[:, 1, 1] > 0, -b[:, 1], b[:, 1])
    Rt = np.empty((V, 2, 3, 3))
    Rt[:, :, :2, :2] = rt[:, None]
    Rt[:, 0, 2, :2], Rt[:, 1, 2, :2] = b, -b
    e0 = b[:, 1] * rt[:, 1, 0] - b[:, 0] * rt[:, 1, 1]
    e1 = b[:, 0] * rt[:, 0, 1] - b[:, 1] * rt[:, 0, 0]
    Rt[:, 0, 0, 2], Rt[:, 0, 1, 2], Rt[:, 1, 0, 2], Rt[:, 1, 1, 2] = e0, e1, -e0, -e1
    Rt[:, :, 2, 2] = (rt[:, 0, 0] * rt[:, 1, 1] - rt[:, 0, 1] * rt[:, 1, 0])[:, None]
    return Rv[:, None] @ Rt, ok


def _translations(R: np.ndarray, Qc: np.ndarray, x: np.ndarray, m, n: np.ndarray):
    """``computeTranslation`` for every view and both rotations: t (V, 2, 3) minimising the
    algebraic error of ``x ~ R [Qc, 0] + t`` (``Qc``: (V, 2, n) centred plane points; ``x``:
    (V, 2, n) normalised points). OpenCV's sums over points are taken as moments of the
    points (the same sums, in another order)."""
    V = len(R)
    u, v = x[:, 0], x[:, 1]
    W = np.empty((V, x.shape[2], 4))
    W[..., 0] = 1.0 if m is None else m
    W[..., 1], W[..., 2] = u, v
    W[..., 3] = u * u + v * v
    mom = Qc @ W  # (V, 2, 4): sums of [X, Y] * [1, u, v, u^2 + v^2]
    sx, su, sv, sw = (mom[..., k] for k in range(4))  # (V, 2): [X sum, Y sum] each
    # ATb = Rflat @ C, Rflat = (R00, R01, R10, R11, R20, R21); bx = u rz - rx, ATb2 = -sum(u bx + v by)
    C = np.zeros((V, 6, 3))
    C[:, 0:2, 0], C[:, 4:6, 0] = -sx, su
    C[:, 2:4, 1], C[:, 4:6, 1] = -sx, sv
    C[:, 0:2, 2], C[:, 2:4, 2], C[:, 4:6, 2] = su, sv, -sw
    atb = R[:, :, :, :2].reshape(V, 2, 6) @ C  # (V, 2, 3)
    a02, a12, a22 = -W[..., 1].sum(axis=1), -W[..., 2].sum(axis=1), W[..., 3].sum(axis=1)
    if m is not None:
        a02, a12, a22 = -(u * m).sum(axis=1), -(v * m).sum(axis=1), (W[..., 3] * m).sum(axis=1)
    S = np.empty((V, 3, 3))  # inv(A^T A) * det(A^T A), as OpenCV's S
    S[:, 0, 0], S[:, 0, 1], S[:, 0, 2] = n * a22 - a12 * a12, a02 * a12, -a02 * n
    S[:, 1, 0], S[:, 1, 1], S[:, 1, 2] = a12 * a02, n * a22 - a02 * a02, -n * a12
    S[:, 2, 0], S[:, 2, 1], S[:, 2, 2] = -n * a02, -n * a12, n * n
    det_inv = 1.0 / (n * n * a22 - n * a12 * a12 - a02 * n * a02)
    return (atb @ np.swapaxes(S, 1, 2)) * det_inv[:, None, None]


def _reprojection_errors(M: np.ndarray, Q: np.ndarray, x: np.ndarray, m, n: np.ndarray):
    """``evalReprojError`` for both poses of every view (V, 2), float32 as OpenCV: RMS over
    the 2n coordinates of the normalised reprojection error, summed in order in float32."""
    P = M[:, :, :3, :2] @ Q[:, None] + M[:, :, :3, 3:]  # (V, 2, 3, n)
    with np.errstate(all="ignore"):
        d = (P[:, :, :2] * (1.0 / P[:, :, 2:]) - x[:, None]).astype(np.float32)  # (V, 2, 2, n)
        d *= d
        s = d[:, :, 0] + d[:, :, 1]
        if m is not None:
            s *= m[:, None].astype(np.float32)
        acc = np.cumsum(s, axis=2, dtype=np.float32)[..., -1]  # sequential, as the C++ loop
        return np.sqrt(acc / (np.float32(2.0) * n[:, None].astype(np.float32)))


def solve_stacked(Q: np.ndarray, x: np.ndarray, m, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`solve` on stacks (:func:`stack`): ``Q``, ``x`` (V, 2, n_max), mask ``m``."""
    V = len(Q)
    if V == 0:
        return np.zeros((0, 2, 4, 4)), np.zeros(0, bool)
    nf = np.maximum(counts, 1).astype(np.float64)
    with np.errstate(all="ignore"):  # a degenerate view gives inf / nan: flagged in ok
        c = Q.sum(axis=2) / nf[:, None]
        Qc = Q - c[:, :, None]
        if m is not None:
            Qc *= m[:, None]
        H, ok_h = _homographies(Qc, x, m, nf)
        R, ok_r = _rotations(H)
        M = np.zeros((V, 2, 4, 4))
        M[:, :, :3, :3] = R
        M[:, :, :3, 3] = _translations(R, Qc, x, m, nf) - (R[..., :2] @ c[:, None, :, None])[..., 0]
        M[:, :, 3, 3] = 1.0
        err = _reprojection_errors(M, Q, x, m, nf)
    swap = err[:, 1] < err[:, 0]  # else (tie, NaN): OpenCV keeps the first solution first
    if swap.any():
        M[swap] = M[swap][:, ::-1]
    ok = (counts >= 4) & ok_h & ok_r & np.isfinite(M).all(axis=(1, 2, 3))
    return M, ok


def solve(plane_points: list, normalized: list) -> tuple[np.ndarray, np.ndarray]:
    """IPPE's two ``camera_T_plane`` per view, in ``solvePnPGeneric``'s order.

    ``plane_points``: per view (n_i, 2) (or (n_i, 3) with z = 0) plane coordinates;
    ``normalized``: per view (n_i, 2) normalised image points (:func:`normalized_points`).
    Returns ``M`` (V, 2, 4, 4), the better reprojection error first, and ``ok`` (V,):
    False where the view has no solution (< 4 points, degenerate, or OpenCV would fail);
    ``M`` may hold NaN there.
    """
    Q, m, n = stack(plane_points)
    x, _, n2 = stack(normalized)
    if not np.array_equal(n, n2):
        raise ValueError("plane_points and normalized differ in point counts per view")
    return solve_stacked(Q, x, m, n)


def candidates(M: np.ndarray, ok: np.ndarray, target_T_planes: list) -> list[list[np.ndarray]]:
    """Per view, the ``camera_T_target = camera_T_plane @ inv(target_T_plane)`` of
    :func:`solve`'s poses in their order, those with the target origin in front of the
    camera (z > 0); [] for a failed view (as ``corners_init.pose_candidates``)."""
    V = len(M)
    if V == 0:
        return []
    Tp = np.asarray(target_T_planes, np.float64).reshape(V, 4, 4)
    Rp, tp = Tp[:, :3, :3], Tp[:, :3, 3]
    plane_T_target = np.zeros((V, 4, 4))
    plane_T_target[:, :3, :3] = Rp.transpose(0, 2, 1)
    plane_T_target[:, :3, 3] = -(tp[:, None, :] @ Rp)[:, 0]
    plane_T_target[:, 3, 3] = 1.0
    with np.errstate(all="ignore"):
        T = M @ plane_T_target[:, None]
        keep = ok[:, None] & (T[:, :, 2, 3] > 0)
    return [[T[v, 0], T[v, 1]] if k0 and k1 else [T[v, 0]] if k0 else [T[v, 1]] if k1 else []
            for v, (k0, k1) in enumerate(keep.tolist())]


def planar_pose_candidates(K: np.ndarray, dist, frames: list, image_points: list) -> list[list[np.ndarray]]:
    """``corners_init.pose_candidates`` of many planar views of one camera at once.

    ``frames``: per view ``(target_T_plane, plane_points)`` from ``corners_init.plane_frame``
    (planar: ``target_T_plane`` not None); ``image_points``: per view (n_i, 2) pixels;
    ``K``, ``dist``: the camera's matrix and OpenCV distortion (or None). Returns per view the
    candidate ``camera_T_target`` (4x4), the better reprojection error first; [] if none.
    """
    return pose_candidates_cameras([(K, dist, frames, image_points)])


def pose_candidates_cameras(groups: list) -> list[list[np.ndarray]]:
    """:func:`planar_pose_candidates` of several cameras' views in one batch: ``groups`` is a
    list of ``(K, dist, frames, image_points)``, one per camera; the result lists the views
    of all groups, in order. One ``cv2.undistortPoints`` call per camera, one :func:`solve`
    for all."""
    frames = [f for g in groups for f in g[2]]
    if not frames:
        return []
    norm = [undistort(K, dist, np.concatenate([np.asarray(x, np.float64).reshape(-1, 2) for x in imgs]))
            for K, dist, fr, imgs in groups if len(fr)]
    counts = np.array([len(f[1]) for f in frames], dtype=np.intp)
    x, m = stack_flat(np.concatenate(norm), counts)
    Q, _ = stack_flat(np.concatenate([np.asarray(f[1], np.float64)[:, :2] for f in frames]), counts)
    M, ok = solve_stacked(Q, x, m, counts)
    return candidates(M, ok, [f[0] for f in frames])

"""Initialiser layer: IPPE planar pose (OpenCV's ``SOLVEPNP_IPPE``) vectorised over views.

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
the largest point count, with a mask; step 1 is OpenCV's arithmetic in numpy, for every
camera at once (:func:`undistort_many`: its values bit for bit). The arithmetic is OpenCV's,
regrouped into matrix products over views (the same sums in another order; ``D^T D`` of
step 3 from one Gram matrix per view and its null vector by powers of its adjugate, or
``eigh``, instead of the SVD of ``D``; ``inv(B)`` of ``computeRotations`` in closed form;
see each function). The poses agree with OpenCV's to ~1e-9 rad and ~1e-13
relative translation on the shared datasets, the order of the two solutions included
(``tests/test_ippe.py`` holds them to 1e-6 rad / 1e-6 relative, on synthetic views with
near-ties too). OpenCV returns rotations as vectors through its own ``rot2vec``
(``acos``-based, so ~1e-9 rad off near 180 degrees); here the rotation matrices are
returned directly.

Deliberate differences, only on degenerate input:

- a view whose plane points or normalised image points are collinear (the smaller
  eigenvalue of their normalised 2x2 scatter below ``DEGENERATE`` of the larger) gives no
  solution (OpenCV divides by that determinant: NaN, so no candidate, when it is exactly 0;
  meaningless poses when it is rounding-level);
- ``sqrt(1 - |column|^2)`` of ``computeRotations`` is clamped at 0 (OpenCV gives NaN when
  rounding makes the argument -1e-16, on an exactly fronto-parallel noise-free view).

As OpenCV, a view fails (no solution) when the Jacobian's largest singular value is below
float32's epsilon (``gamma is zero``), or when it has fewer than 4 points.
"""

from __future__ import annotations

import math

import numpy as np

from ..geometry import inv_T_stack
from .views import adjugate3, det2, det3_by_adjugate, inv2, pad_points, point_mask, point_sums, trace

DEGENERATE = 1e-12  #: smallest/largest eigenvalue ratio of a view's 2x2 point scatter
_FLT_EPS = float(np.finfo(np.float32).eps)


def stack(points: list) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """``(P, m, counts)``: the views' (n_i, >= 2) arrays' first two columns as ``P`` (V, 2, n_max)
    (x row, y row; padding 0), the mask ``m`` (V, n_max) (1.0 for a real point; None when
    every view has n_max points) and ``counts`` (V,)."""
    counts = np.array([len(p) for p in points], dtype=np.intp)
    flat = np.concatenate([np.asarray(p, np.float64).reshape(len(p), -1)[:, :2] for p in points]) \
        if len(points) else np.zeros((0, 2))
    return pad_points(flat, counts), _mask_or_none(counts), counts


def _mask_or_none(counts: np.ndarray) -> np.ndarray | None:
    """The (V, n_max) float mask of the real points; None when every view has n_max."""
    n = int(counts.max()) if len(counts) else 0
    return None if (counts == n).all() else point_mask(counts, n).astype(np.float64)


def undistort(K: np.ndarray, dist, pixels: np.ndarray) -> np.ndarray:
    """``cv2.undistortPoints`` of (N, 2) pixels to normalised coordinates (N, 2), as
    ``solvePnPGeneric`` does (5 fixed iterations; ``dist``: OpenCV's coefficients or None)."""
    if not len(pixels):
        return np.zeros((0, 2))
    return undistort_many([(K, dist, np.asarray(pixels, np.float64).reshape(-1, 2))])


def _numpy_undistortable(dist) -> bool:
    return dist is None or np.size(dist) in (4, 5)


def undistort_many(lenses: list) -> np.ndarray:
    """:func:`undistort` of several lenses' pixels at once: ``lenses`` a list of ``(K, dist,
    pixels (n_i, 2))``; the normalised points of all, end to end (sum n_i, 2)."""
    return _undistort_rows(lenses).T


def _undistort_rows(lenses: list) -> np.ndarray:
    """:func:`undistort_many` as (2, sum n_i): x row, y row.

    ``cvUndistortPointsInternal``'s arithmetic, in its order, vectorised (OpenCV's result
    bit for bit: ``tests/test_ippe.py``): ``x0 = (u - cx) (1 / fx)`` (the skew of ``K``
    ignored, as OpenCV does), then 5 times ``x = (x0 - dx) / (1 + ((k3 r^2 + k2) r^2 + k1)
    r^2)`` with OpenCV's tangential ``dx``, ``dy``; a point whose denominator turns negative
    keeps ``x0`` (OpenCV's ``icdist < 0`` break). A lens without distortion (None, or all
    coefficients 0: each step then returns ``x0`` exactly) skips the iterations; other
    coefficient counts than 4 or 5 go to ``cv2.undistortPoints``."""
    if not all(_numpy_undistortable(d) for _, d, _ in lenses):
        import cv2

        return np.concatenate([cv2.undistortPoints(np.asarray(x, np.float64).reshape(-1, 1, 2),
                                                   np.asarray(K, np.float64), d).reshape(-1, 2)
                               for K, d, x in lenses]).T
    counts = [len(x) for _, _, x in lenses]
    px = np.concatenate([x for _, _, x in lenses]).astype(np.float64, copy=False)
    rows = []  # per lens 1 / fx, 1 / fy, cx, cy, k1, k2, p1, p2, k3 (Python floats: the same values)
    for K, d, _ in lenses:
        (fx, _, cx), (_, fy, cy), _ = K.tolist()
        r = [_reciprocal(fx), _reciprocal(fy), cx, cy]
        if d is not None:
            r += np.ravel(d).tolist()
        rows.append(r + [0.0] * (9 - len(r)))
    par = np.array(rows)
    inv_f, centre, coeffs = slice(0, 2), slice(2, 4), slice(4, 9)  # the rows' parts
    ks = [r[coeffs] for r in rows]
    distorted = any(any(k) for k in ks)
    tangential, cubic = any(k[2] or k[3] for k in ks), any(k[4] for k in ks)
    # the denominator stays >= 1 - k1^2 / (4 k2) > 0 for every r^2 >= 0 when k2 > 0 and
    # k1^2 < 4 k2 (or k1, k2 >= 0): no icdist < 0 test needed
    safe = not cubic and all((k1 >= 0 and k2 >= 0) or (k2 > 0 and k1 * k1 < 3.9 * k2) for k1, k2, *_ in ks)
    pxT = np.ascontiguousarray(px.T)
    if len(lenses) > 1:  # per point, (9, N)
        par = np.repeat(par.T, counts, axis=1)
        X0 = pxT
        X0 -= par[centre]
        X0 *= par[inv_f]
        k1, k2, p1, p2, k3 = par[coeffs]
    else:
        X0 = pxT
        X0 -= par[0, centre, None]
        X0 *= par[0, inv_f, None]
        k1, k2, p1, p2, k3 = par[0, coeffs]
    if not distorted:
        return X0
    N = len(px)
    X, sq, r2, den = np.empty((2, N)), np.empty((2, N)), np.empty(N), np.empty(N)
    X[:] = X0
    low = None if safe else np.full(N, np.inf)
    with np.errstate(all="ignore"):
        for _ in range(5):
            np.multiply(X, X, out=sq)
            np.add(sq[0], sq[1], out=r2)
            if cubic:
                np.multiply(k3, r2, out=den)
                den += k2
                den *= r2
            else:
                np.multiply(k2, r2, out=den)
            den += k1
            den *= r2
            den += 1.0
            icd = np.divide(1.0, den, out=den)
            if low is not None:
                np.fmin(low, icd, out=low)
            if tangential:
                x, y = X
                dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
                dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
                X[0] = (X0[0] - dx) * icd
                X[1] = (X0[1] - dy) * icd
            else:
                np.multiply(X0, icd, out=X)
        if low is not None and (low < 0).any():
            X = np.where(low < 0, X0, X)
    return X


def _reciprocal(x: float) -> float:
    """``1.0 / x`` as numpy divides floats (inf for 0)."""
    return 1.0 / x if x else math.copysign(math.inf, x)


def normalized_points(K: np.ndarray, dist, image_points: list) -> list:
    """Every view's pixels (list of (n_i, 2)) in normalised coordinates, by ONE
    :func:`undistort` call."""
    if not image_points:
        return []
    und = undistort(K, dist, np.concatenate([np.asarray(x, np.float64).reshape(-1, 2)
                                             for x in image_points]))
    return np.split(und, np.cumsum([len(x) for x in image_points])[:-1])


# The rows of _homographies' stack R, per view and point (b: the image points, centred):
_A = slice(0, 2)  #: ax, ay: the (centred) plane points
_AB = slice(2, 6)  #: bx ax, bx ay, by ax, by ay: OpenCV's C1, C2, C3, C4 (but for sign and centring)
_B = slice(6, 8)  #: bx, by
_M = slice(2, 8)  #: _AB and _B: the rows of M below
# The rows of M = R[:, _M] that form OpenCV's two blocks of equations
# Mx = [C1 - mC1, C2 - mC2, -bx] and My = [C3 - mC3, C4 - mC4, -by] (up to sign):
_MX, _MY = [0, 1, 4], [2, 3, 5]
_EYE2, _EYE3 = np.eye(2), np.eye(3)


def _sub(X: np.ndarray, idx: list) -> np.ndarray:
    """The (V, k, k) submatrices ``X[v][idx][:, idx]`` of a stack ``X`` (V, n, n)."""
    return X[:, idx][:, :, idx]


def _homographies(A: np.ndarray, B: np.ndarray, w: np.ndarray, n: np.ndarray):
    """``HomographyHO::homographyHO`` per view (``A``: (V, 2, n) centred plane points, ``B``:
    (V, 2, n) normalised image points, 0 at padding; ``w``: see :func:`.views.point_sums`): H (V, 3, 3),
    ``B ~ H [A, 1]``, H[2, 2] = 1; and a per-view flag, False where the plane or the image
    points are collinear.

    OpenCV builds ``Mx = [C1 - mC1, C2 - mC2, -bx]`` and ``My`` (n x 3; ``C1 = -bx ax`` etc.
    of the isotropically normalised points), projects them off the span of the plane points
    (``D = M - A^T inv(A A^T) A M``) and takes the smallest right singular vector of ``D``.
    Here ``D^T D = M^T M - (A M)^T inv(A A^T) (A M)`` (summed over the x and y blocks) comes
    from one Gram matrix of the rows ``ax, ay, bx ax, bx ay, by ax, by ay, bx, by`` (the
    products' centring and the normalisation applied to it afterwards; the plane points come
    centred), and the vector is the eigenvector of ``D^T D`` (the same, up to rounding:
    ``|M^T M| / lambda_2(D^T D)`` is at most ~10 on the shared datasets)."""
    V, N = len(A), A.shape[2]
    R = np.empty((V, 8, N))  # rows _A, _AB, _B
    R[:, _A] = A
    cB = point_sums(B, w) / n[:, None]
    Bc = R[:, _B]
    np.subtract(B, cB[:, :, None], out=Bc)
    if w.ndim == 2:
        Bc *= w[:, None]
    np.multiply(Bc[:, :, None], A[:, None], out=R[:, _AB].reshape(V, 2, 2, N))  # (bx, by) x (ax, ay)
    Gm = R @ np.ascontiguousarray(np.swapaxes(R, 1, 2))  # (V, 8, 8); a transposed view is slower
    mp = point_sums(R[:, _AB], w) / n[:, None]  # the products' means (mC1, ... but for the sign)
    Gm[:, _AB, _AB] -= n[:, None, None] * (mp[:, :, None] * mp[:, None, :])
    # the isotropic normalisations: beta_A of the plane points, beta_B of the image points
    beta = np.sqrt(2 * n[:, None] / np.stack([trace(Gm[:, _A, _A]), trace(Gm[:, _B, _B])], axis=1))
    bA, bB = beta[:, 0], beta[:, 1]
    bAB = bA * bB
    row_scale = np.repeat(np.stack([bA, bAB, bB], axis=1), [2, 4, 2], axis=1)  # of R's rows
    Gm *= row_scale[:, :, None] * row_scale[:, None, :]
    AATi, dA = inv2(Gm[:, _A, _A])  # inv(A A^T), in closed form
    dB = det2(Gm[:, _B, _B])
    # both scatters have trace 2n: det / n^2 ~ 4 * (smaller / larger eigenvalue) when small
    tol = (4 * DEGENERATE) * n * n
    ok = (dA > tol) & (dB > tol)
    AM = Gm[:, _A, _M]  # (V, 2, 6): A M of both blocks (up to the sign of M)
    T = np.swapaxes(AM, 1, 2) @ AATi  # (V, 6, 2): (Pp M)^T; Pp = inv(A A^T) A
    DtD = Gm[:, _M, _M] - T @ AM  # (V, 6, 6): D^T D of both blocks and their cross terms
    G = _sub(DtD, _MX) + _sub(DtD, _MY)
    ok &= np.isfinite(G).all(axis=(1, 2))  # (NaN pixels: eigh would fail the whole batch)
    if not ok.all():
        G[~ok] = _EYE3
    h = _smallest_eigenvectors(G, ok)  # h7, h8, h9: D's right singular vector of its smallest singular value
    # Hn = [[-Bx h, -(mC1 h7 + mC2 h8)], [-By h, ...], [h]]; then H = TB Hn TAi (TAi: A's
    # normalisation, TB: B's undone); h1, h2, h4, h5, h7, h8 scaled by beta_A at once
    Hn = np.empty((V, 3, 3))
    hb = h * bA[:, None]
    PpM = T[:, [_MX, _MY]]  # (V, 2, 3, 2): (Pp Mx)^T, (Pp My)^T
    Hn[:, :2, :2] = (hb[:, None, None, :] @ PpM)[:, :, 0]
    Hn[:, :2, 2] = ((mp.reshape(V, 2, 2) * bAB[:, None, None]) @ h[:, :2, None])[..., 0]
    Hn[:, 2, :2] = hb[:, :2]
    Hn[:, 2, 2] = h[:, 2]
    Hn[:, :2] /= bB[:, None, None]
    Hn[:, :2] += cB[:, :, None] * Hn[:, 2:]
    return Hn / Hn[:, 2:, 2:], ok


#: largest (estimated) ratio of the two smallest eigenvalues for which
#: :func:`_smallest_eigenvectors` takes its power iteration's vector (its error then
#: ~2 ratio^4 < 2e-12); above, ``np.linalg.eigh``
EIG_RATIO = 1e-3


def _smallest_eigenvectors(G: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Unit eigenvectors (V, 3) of the smallest eigenvalues of the symmetric positive
    semi-definite ``G`` (V, 3, 3), sign arbitrary; as ``np.linalg.eigh(G)[1][:, :, 0]`` (to
    ~1e-15 on the shared and synthetic sets).

    ``adj(G)`` has the eigenvalues ``l2 l3 >= l1 l3 >= l1 l2`` on the same vectors: its column
    of the largest diagonal entry, times ``adj(G)`` three times, leaves the others at ``~(l1 /
    l2)^4`` of the first. ``l1 / l2 + l1 / l3 = det(G) tr(G) / tr(adj G)^2`` (at most twice
    ``l1 / l2``) decides: views not below :data:`EIG_RATIO` (a rank-1 ``G`` included) get
    ``eigh`` (those of ``ok``: the others' vector is not used)."""
    A = adjugate3(G)
    j = np.argmax(np.diagonal(A, axis1=1, axis2=2), axis=1)
    v = A @ (A @ (A @ np.take_along_axis(A, j[:, None, None], axis=2)))  # from column j
    v = v[..., 0]
    v /= np.sqrt((v * v).sum(axis=1))[:, None]
    c1 = trace(A)
    far = ~(det3_by_adjugate(G, A) * trace(G) < EIG_RATIO * c1 * c1) & ok
    if far.any():
        v[far] = np.linalg.eigh(G[far])[1][:, :, 0]
    return v


#: IPPE's second rotation is ``F Rt F`` of the first's ``Rt``, ``F = diag(1, 1, -1)``: the
#: entries of its third row and column but the corner change sign
_SECOND_SIGNS = np.outer([1.0, 1.0, -1.0], [1.0, 1.0, -1.0])


def _rotations(H: np.ndarray):
    """``solveCanonicalForm`` / ``computeRotations``: the two rotations (V, 2, 3, 3) from the
    Jacobian of H at (0, 0), and a per-view flag (False: OpenCV throws, "gamma is zero")."""
    V = len(H)
    J = H[:, :2, :2] - H[:, :2, 2:] * H[:, 2:, :2]  # j_ik = H_ik - H_i2 H_2k
    pq = H[:, :2, 2:]  # (V, 2, 1): (p, q), where the plane origin maps
    # Rv = rotateVec2ZAxis((p, q, 1))^T (az > 0: never its 180-degree branch); w = (ax, ay)
    w2 = H[:, 0, 2] * H[:, 0, 2] + H[:, 1, 2] * H[:, 1, 2]
    nrm = np.sqrt(1.0 + w2)
    w = pq / nrm[:, None, None]
    d = 1.0 / (1.0 + 1.0 / nrm)
    Rv = np.empty((V, 3, 3))
    np.subtract(_EYE2, d[:, None, None] * (w * np.swapaxes(w, 1, 2)), out=Rv[:, :2, :2])
    Rv[:, :2, 2:] = w
    np.negative(np.swapaxes(w, 1, 2), out=Rv[:, 2:, :2])
    Rv[:, 2, 2] = 1.0 - (w2 / (nrm * nrm)) * d
    # OpenCV's B = Rv[:2, :2] - (p, q) Rv[2, :2] = I + (nrm - d) w w^T, whose inverse is
    # I - d w w^T = Rv[:2, :2] (Sherman-Morrison, with d = nrm / (nrm + 1))
    A = Rv[:, :2, :2] @ J  # inv(B) J
    ata = A @ np.swapaxes(A, 1, 2)
    ata00, ata01, ata11 = ata[:, 0, 0], ata[:, 0, 1], ata[:, 1, 1]
    gamma2 = 0.5 * (ata00 + ata11 + np.sqrt((ata00 - ata11) * (ata00 - ata11) + 4.0 * ata01 * ata01))
    gamma = np.sqrt(np.maximum(gamma2, 0.0))
    ok = (gamma2 >= 0) & (gamma >= _FLT_EPS)
    # the first solution [[rt, e], [b, det rt]]; the second F Rt F (_SECOND_SIGNS)
    Rt = np.empty((V, 3, 3))
    rt = Rt[:, :2, :2]
    np.divide(A, np.where(ok, gamma, 1.0)[:, None, None], out=rt)
    r00, r01, r10, r11 = rt[:, 0, 0], rt[:, 0, 1], rt[:, 1, 0], rt[:, 1, 1]
    sq = rt * rt
    b = np.subtract(1.0, sq[:, 0])  # per column: sqrt(1 - rt0j^2 - rt1j^2)
    b -= sq[:, 1]
    np.sqrt(np.maximum(b, 0.0, out=b), out=b)
    b0, b1 = b[:, 0], np.where(r00 * r01 + r10 * r11 > 0, -b[:, 1], b[:, 1])
    Rt[:, 2, 0], Rt[:, 2, 1] = b0, b1
    Rt[:, 0, 2] = b1 * r10 - b0 * r11
    Rt[:, 1, 2] = b0 * r01 - b1 * r00
    Rt[:, 2, 2] = r00 * r11 - r01 * r10
    return Rv[:, None] @ np.stack([Rt, Rt * _SECOND_SIGNS], axis=1), ok


def _translations(R: np.ndarray, Qc: np.ndarray, x: np.ndarray, w: np.ndarray, n: np.ndarray):
    """``computeTranslation`` for every view and both rotations: t (V, 2, 3) minimising the
    algebraic error of ``x ~ R [Qc, 0] + t`` (``Qc``: (V, 2, n) centred plane points, 0 at
    padding; ``x``: (V, 2, n) normalised points, 0 at padding; ``n``: point counts).

    OpenCV's normal equations, their sums over points taken as moments of the points (the
    same sums in another order; the terms in sum(X), sum(Y), zero for centred points, left
    out), solved through the Schur complement of their constant block ``n I``."""
    X3 = np.empty((len(x), 3, x.shape[2]))  # u, v, w = u^2 + v^2
    X3[:, :2] = x
    np.multiply(x[:, 0], x[:, 0], out=X3[:, 2])
    X3[:, 2] += x[:, 1] * x[:, 1]
    s = point_sums(X3, w)  # sum u = -ATA02, sum v = -ATA12, sum w = ATA22
    mom = Qc @ np.swapaxes(X3, 1, 2)  # (V, 2, 3): sums of [X, Y] * [u, v, w]
    E = R[:, :, :, :2] @ mom[:, None]  # (V, 2, 3, 3): E[i, k] = R[i, :2] . mom[:, k]
    atb0, atb1 = E[:, :, 2, 0], E[:, :, 2, 1]  # sums of bx = u rz - rx, by = v rz - ry
    atb2 = E[:, :, 0, 0] + E[:, :, 1, 1] - E[:, :, 2, 2]  # -sum(u bx + v by)
    su, sv, nn = s[:, 0, None], s[:, 1, None], n[:, None]
    t = np.empty(R.shape[:2] + (3,))
    t[..., 2] = (atb2 + (su * atb0 + sv * atb1) / nn) / (s[:, 2, None] - (su * su + sv * sv) / nn)
    t[..., 0] = (atb0 + su * t[..., 2]) / nn
    t[..., 1] = (atb1 + sv * t[..., 2]) / nn
    return t


def _reprojection_errors(M: np.ndarray, Q: np.ndarray, x: np.ndarray, m, n: np.ndarray) -> np.ndarray:
    """What orders both poses of every view (V, 2) as ``evalReprojError`` does (the RMS over
    the 2n coordinates of the normalised reprojection error, no distortion): the sums of
    the squared errors. Only their order matters: where a view's two are within 1e-3
    (relative) of each other, both are recomputed as OpenCV does, the RMS in float32 summed
    in order, so that near-ties break the same way."""
    V, N = len(Q), Q.shape[2]
    P = (M[:, :, :3, :2].reshape(V, 6, 2) @ Q).reshape(V, 2, 3, N)  # camera coordinates
    P += M[:, :, :3, 3:]
    d = P[:, :, :2] / P[:, :, 2:]
    d -= x[:, None]  # (V, 2, 2, n)
    d *= d
    d = d.reshape(V, 2, 2 * N)
    err = d @ np.ones(2 * N) if m is None else (d @ np.concatenate([m, m], axis=1)[:, :, None])[..., 0]
    close = ~(np.abs(err[:, 0] - err[:, 1]) > (1e-3 + 2.4e-7 * n) * np.maximum(err[:, 0], err[:, 1]))
    if close.any():
        Pc = P[close]
        d = (Pc[:, :, :2] * (1.0 / Pc[:, :, 2:]) - x[close][:, None]).astype(np.float32)
        d *= d
        f = d[:, :, 0] + d[:, :, 1]
        if m is not None:
            f *= m[close][:, None].astype(np.float32)
        acc = np.cumsum(f, axis=2, dtype=np.float32)[..., -1]  # in order, as the C++ loop
        err[close] = np.sqrt(acc / (np.float32(2.0) * n[close][:, None].astype(np.float32)))
    return err


def solve_stacked(Q: np.ndarray, x: np.ndarray, m, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`solve` on stacks (:func:`stack`): ``Q``, ``x`` (V, 2, n_max), mask ``m``."""
    V = len(Q)
    if V == 0:
        return np.zeros((0, 2, 4, 4)), np.zeros(0, bool)
    nf = np.maximum(counts, 1).astype(np.float64)
    w = np.ones(Q.shape[2]) if m is None else m
    with np.errstate(all="ignore"):  # a degenerate view gives inf / nan: flagged in ok
        c = point_sums(Q, w) / nf[:, None]
        Qc = Q - c[:, :, None]
        if m is not None:
            Qc *= m[:, None]
        H, ok_h = _homographies(Qc, x, w, nf)
        R, ok_r = _rotations(H)
        M = np.zeros((V, 2, 4, 4))
        M[:, :, :3, :3] = R
        M[:, :, :3, 3] = _translations(R, Qc, x, w, nf) - (R[..., :2] @ c[:, None, :, None])[..., 0]
        M[:, :, 3, 3] = 1.0
        err = _reprojection_errors(M, Q, x, m, nf)
    swap = err[:, 1] < err[:, 0]  # else (tie, NaN): OpenCV keeps the first solution first
    M = np.where(swap[:, None, None, None], M[:, ::-1], M)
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
    camera (z > 0); [] for a failed view (as ``corners.pose_candidates``)."""
    V = len(M)
    if V == 0:
        return []
    plane_T_target = inv_T_stack(np.asarray(target_T_planes, np.float64).reshape(V, 4, 4))
    with np.errstate(all="ignore"):
        T = M @ plane_T_target[:, None]
        keep = (ok[:, None] & (T[:, :, 2, 3] > 0)).tolist()
    Ts = list(T.reshape(2 * V, 4, 4))
    return [[Ts[2 * v], Ts[2 * v + 1]] if k0 and k1 else [Ts[2 * v]] if k0 else [Ts[2 * v + 1]] if k1 else []
            for v, (k0, k1) in enumerate(keep)]


def planar_pose_candidates(K: np.ndarray, dist, frames: list, image_points: list) -> list[list[np.ndarray]]:
    """``corners.pose_candidates`` of many planar views of one camera at once.

    ``frames``: per view ``(target_T_plane, plane_points)`` from ``corners.plane_frame``
    (planar: ``target_T_plane`` not None); ``image_points``: per view (n_i, 2) pixels;
    ``K``, ``dist``: the camera's matrix and OpenCV distortion (or None). Returns per view the
    candidate ``camera_T_target`` (4x4), the better reprojection error first; [] if none.
    """
    return pose_candidates_cameras([(K, dist, frames, image_points)])


def pose_candidates_cameras(groups: list) -> list[list[np.ndarray]]:
    """:func:`planar_pose_candidates` of several cameras' views in one batch: ``groups`` is a
    list of ``(K, dist, frames, image_points)``, one per camera; the result lists the views
    of all groups, in order. One :func:`undistort_many` and one :func:`solve` for all."""
    frames = [f for g in groups for f in g[2]]
    if not frames:
        return []
    norm = _undistort_rows([(K, dist, np.asarray(np.concatenate(imgs), np.float64).reshape(-1, 2))
                            for K, dist, fr, imgs in groups if len(fr)])  # (2, N)
    counts = np.array([len(f[1]) for f in frames], dtype=np.intp)
    plane = np.asarray(np.concatenate([f[1] for f in frames]), np.float64)
    x, Q, m = pad_points(norm.T, counts), pad_points(plane[:, :2], counts), _mask_or_none(counts)
    M, ok = solve_stacked(Q, x, m, counts)
    return candidates(M, ok, [f[0] for f in frames])

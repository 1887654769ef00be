"""Radial distortion from planar views in closed form: the one-parameter division model.

Zhang's closed form assumes a pinhole camera. On a wide lens the barrel distortion bends the
board's image, each homography absorbs it as a smaller image of the board, and the focal
length comes out far too long (the shared ladybug: 781 px against an optimum of 378 px), so
LM starts with every corner tens of pixels off and needs many iterations.

Fitzgibbon's division model (CVPR 2001) undistorts an image point ``x_d`` (relative to the
distortion centre, here the image centre, in units of the half diagonal ``S``) as
``x_u = x_d / (1 + lam |x_d|^2)``. For a planar target ``[x_d, 1 + lam r_d^2] ~ H q``, and
the cross product gives two equations per corner that are linear in ``H`` and ``lam H``:
``(A + lam B) h = 0``. With one ``lam`` shared by all the views of a lens and one ``H`` per
view, the least-squares residual of view ``v`` at ``lam`` is the smallest eigenvalue of
``M0 + lam M1 + lam^2 M2`` (``M0 = A'A``, ``M1 = A'B + B'A``, ``M2 = B'B``, 9 x 9), so
``lam`` is a 1-D minimisation of the summed eigenvalues: a coarse grid, then parabola
steps (:func:`lambdas`, every lens of a rig at once, each evaluation one stacked batch).

The undistorted corners then go to Zhang's closed form for ``f``, and the division model is
converted to Cal3DS2's ``k1, k2`` (``x_d = x_u (1 + k1 rho^2 + k2 rho^4)``, ``rho`` in focal
units) by least squares over the observed radii. The estimate is a start for LM, not a
calibration.
"""

from __future__ import annotations

import numpy as np

LAM_BOUND = 1.5  #: |lam| searched [1 / half-diagonal^2]; -1 folds the image corner to 0
GRID = 9  #: coarse grid points over [-LAM_BOUND, LAM_BOUND]
MAX_VIEWS = 8  #: views used (evenly spread over the list): lam is a property of the lens
PARABOLA_STEPS = 8  #: at most, after the grid
PARABOLA_H = 1e-3  #: spacing of a parabola step's three points [1 / half-diagonal^2]
LAM_STEP = 1e-4  #: Newton stops after a step below this on every lens (the next: ~its square)


def _padded(views: list[tuple[np.ndarray, np.ndarray]]):
    """``views`` padded to one length, point index last: ``Q`` (V, 3, n) homogeneous board
    points (padding ``[0, 0, 1]``), ``X`` (V, 2, n) pixels (padding 0), ``m`` (V, n)."""
    V, n = len(views), max(len(q) for q, _ in views)
    Q, X, m = np.zeros((V, 3, n)), np.zeros((V, 2, n)), np.zeros((V, n))
    Q[:, 2] = 1.0
    for i, (q, uv) in enumerate(views):
        k = len(q)
        Q[i, :2, :k], X[i, :, :k], m[i, :k] = q.T, uv.T, 1.0
    return Q, X, m


def _moments(views: list[tuple[np.ndarray, np.ndarray]], c: np.ndarray, S: float):
    """Per view the 9 x 9 matrices ``M0, M1, M2`` (stacked: (V, 9, 9) each)."""
    Q, X, m = _padded(views)
    return moments_padded(Q, (X - np.asarray(c, float)[:, None]) / S, m)


def moments_padded(Q: np.ndarray, x: np.ndarray, m: np.ndarray):
    """:func:`_moments` of padded views: ``Q`` (V, 3, n) homogeneous board points, ``x``
    (V, 2, n) image points relative to the distortion centre in units of ``S``, ``m`` (V, n)
    1 on the real points."""
    V, _, n = Q.shape
    cnt = m.sum(axis=1)
    mean = (Q[:, :2] * m[:, None]).sum(axis=2) / cnt[:, None]
    q = np.empty_like(Q)
    q[:, :2] = Q[:, :2] - mean[..., None]
    d = np.sqrt(q[:, 0] ** 2 + q[:, 1] ** 2)
    d = (d * m).sum(axis=1) / cnt
    with np.errstate(divide="ignore"):
        s = np.where(d > 0, np.sqrt(2.0) / d, 1.0)
    q[:, :2] *= (s[:, None] * m)[:, None]  # normalised board points; zero columns = padding
    q[:, 2] = m
    x = x * m[:, None]
    r2 = x[:, 0] ** 2 + x[:, 1] ** 2
    # Every 3 x 3 block of the three matrices is a weighted Gram matrix sum_n w_n q_n q_n^T of
    # the board points, with the weights below (from the rows of A and B: the equation
    # pairs  y (h3 q) - (1 + lam r2)(h2 q) = 0  and  (1 + lam r2)(h1 q) - x (h3 q) = 0).
    B = np.empty((V, 7, 3, n))
    B[:, 0] = q
    np.multiply(q, x[:, 0:1], out=B[:, 1])
    np.multiply(q, x[:, 1:2], out=B[:, 2])
    np.multiply(q, r2[:, None], out=B[:, 3])
    np.multiply(B[:, 3], r2[:, None], out=B[:, 4])
    np.multiply(B[:, 3], x[:, 0:1], out=B[:, 5])
    np.multiply(B[:, 3], x[:, 1:2], out=B[:, 6])
    G = (B.reshape(V, 21, n) @ q.transpose(0, 2, 1)).reshape(V, 7, 3, 3)
    one, gx, gy, gr2, gr4, gxr2, gyr2 = (G[:, i] for i in range(7))
    M0 = np.zeros((V, 3, 3, 3, 3))  # [view, block row, block col, i, j]
    M0[:, 0, 0] = M0[:, 1, 1] = one
    M0[:, 0, 2] = M0[:, 2, 0] = -gx
    M0[:, 1, 2] = M0[:, 2, 1] = -gy
    M0[:, 2, 2] = gr2
    AB = np.zeros_like(M0)  # A^T B
    AB[:, 0, 0] = AB[:, 1, 1] = gr2
    AB[:, 2, 0] = -gxr2
    AB[:, 2, 1] = -gyr2
    M2 = np.zeros_like(M0)
    M2[:, 0, 0] = M2[:, 1, 1] = gr4

    def full(M):
        return M.transpose(0, 1, 3, 2, 4).reshape(V, 9, 9)

    AB = full(AB)
    return full(M0), AB + AB.transpose(0, 2, 1), full(M2)


def subsample(n: int) -> slice:
    """The views used of ``n`` (at most :data:`MAX_VIEWS`, evenly spread)."""
    return slice(None, None, -(-n // MAX_VIEWS))


def division_lambda(views: list[tuple[np.ndarray, np.ndarray]], c, S: float) -> float:
    """The division parameter shared by ``views``: ``(board xy (N, 2), image uv (N, 2))``
    pairs of one lens; ``c`` the distortion centre [px], ``S`` the length unit [px]."""
    views = views[subsample(len(views))]
    M0, M1, M2 = _moments(views, np.asarray(c, float), float(S))
    return float(lambdas(M0, M1, M2, np.zeros(len(views), int), 1)[0])


def smallest_eigenpairs(M: np.ndarray, x: np.ndarray | None = None, steps: int = 2):
    """``(value, unit vector)`` of the smallest eigenvalue of each positive semi-definite
    matrix of ``M`` (V, k, k): the Rayleigh quotient after ``steps`` of inverse iteration
    from ``x`` (V, k) (default: the last axis). The division model's matrices are
    near-singular, the next eigenvalue 1e3 times larger or more, so a step moves the
    quotient by a factor of that ratio squared less than the step before; with two steps,
    ``np.linalg.eigh`` where the second still moved it by more than 1e-3 of it. One step from
    the last axis: the value to ~1e-3."""
    V, k = M.shape[:2]
    d = np.einsum("vii->v", M)
    if x is None:
        x = np.zeros((V, k))
        x[:, -1] = 1.0
    Ms = M + (1e-15 * d + 1e-300)[:, None, None] * np.eye(k)
    rq = []
    try:
        for _ in range(steps):
            x = np.linalg.solve(Ms, x[..., None])[..., 0]
            x /= np.sqrt(np.einsum("vi,vi->v", x, x))[:, None]
            rq.append(np.einsum("vi,vij,vj->v", x, M, x))
    except np.linalg.LinAlgError:
        E, U = np.linalg.eigh(M)
        return E[:, 0], U[:, :, 0]
    if steps > 1:
        off = ~(np.abs(rq[-2] - rq[-1]) <= 1e-3 * np.abs(rq[-1]) + 1e-15 * d)
        if off.any():
            E, U = np.linalg.eigh(M[off])
            rq[-1][off], x[off] = E[:, 0], U[:, :, 0]
    return rq[-1], x


def _vertex(x, h, cm, c0, cp, lo, hi, fallback):
    """The vertex of the parabola through ``(x - h, cm), (x, c0), (x + h, cp)`` where it is
    convex and inside ``[lo, hi]`` (to within :data:`LAM_STEP`), else ``fallback``."""
    with np.errstate(all="ignore"):
        curv = cm - 2.0 * c0 + cp
        v = x + 0.5 * h * (cm - cp) / curv
    ok = np.isfinite(v) & (curv > 0) & (v >= lo - LAM_STEP) & (v <= hi + LAM_STEP)
    return np.where(ok, np.clip(v, lo - LAM_STEP, hi + LAM_STEP), fallback)


def lambdas(M0: np.ndarray, M1: np.ndarray, M2: np.ndarray, group: np.ndarray, n_groups: int,
            ) -> np.ndarray:
    """The division parameter of each of ``n_groups`` lenses, from the moments (V, 9, 9) of
    their views (``group`` (V,): the lens of each view): the minimum over [-LAM_BOUND,
    LAM_BOUND] of the lens's summed smallest eigenvalues (divided by the trace of its summed
    ``M0``). A grid of :data:`GRID` points; from the vertex of the parabola through the
    grid's best and its neighbours, parabola steps through three points
    :data:`PARABOLA_H` apart (Newton's step, the derivatives by central differences) inside
    the neighbours, until every lens's step is below :data:`LAM_STEP`; all lenses at once,
    each evaluation one stacked ``eigvalsh``. The grid's best if that is lower."""
    member = np.zeros((len(group), n_groups))
    member[np.arange(len(group)), group] = 1.0
    scale = np.maximum(np.einsum("vii,vg->g", M0, member), 1e-300)

    V = len(group)
    grid = np.linspace(-LAM_BOUND, LAM_BOUND, GRID)
    lg = grid[:, None, None, None]
    vals, xg = smallest_eigenpairs((M0 + lg * (M1 + lg * M2)).reshape(-1, 9, 9), steps=1)
    vals = vals.reshape(GRID, V) @ member / scale  # (GRID, groups): to ~1e-3, for the argmin
    i = np.argmin(vals, axis=0)
    cols = np.arange(n_groups)
    best = vals[i, cols]
    lo, hi = grid[np.maximum(i - 1, 0)], grid[np.minimum(i + 1, GRID - 1)]
    j = np.clip(i, 1, GRID - 2)
    lam = _vertex(grid[j], grid[1] - grid[0], vals[j - 1, cols], vals[j, cols], vals[j + 1, cols],
                  lo, hi, grid[i])
    lam = np.where((i > 0) & (i < GRID - 1), lam, grid[i])
    x = np.tile(xg.reshape(GRID, V, 9)[i[group], np.arange(V)], (3, 1))  # warm starts
    cost = best
    T0, T1, T2 = (np.tile(M, (3, 1, 1)) for M in (M0, M1, M2))
    for _ in range(PARABOLA_STEPS):
        lv = (lam[group] + PARABOLA_H * np.array([-1.0, 0.0, 1.0])[:, None]).reshape(-1, 1, 1)
        c, x = smallest_eigenpairs(T0 + lv * (T1 + lv * T2), x)
        c = c.reshape(3, V) @ member / scale
        cost = c[1]
        lo = np.where(c[2] < c[0], np.maximum(lo, lam), lo)  # the minimum is inside [lo, hi]
        hi = np.where(c[0] < c[2], np.minimum(hi, lam), hi)
        new = _vertex(lam, PARABOLA_H, c[0], c[1], c[2], lo, hi, 0.5 * (lo + hi))
        done = (np.abs(new - lam) <= LAM_STEP).all()
        lam = new  # when done: within ~ the square of the last step of the minimum
        if done:
            break
    return np.where(cost <= best, lam, grid[i])


def undistort(uv: np.ndarray, lam: float, c, S: float) -> np.ndarray:
    """Division-model undistortion of pixel points ``uv`` (N, 2)."""
    x = (np.asarray(uv, float) - c) / S
    return c + S * x / (1.0 + lam * np.sum(x * x, axis=1))[:, None]


def radial_from_division(lam: float, radii: np.ndarray, f: float, S: float,
                         n_terms: int = 2) -> np.ndarray:
    """``k1 .. k_n`` of ``x_d = x_u (1 + k1 rho^2 + ...)`` (``rho = |x_u| / f``) matching the
    division model ``lam`` at the distorted radii ``radii`` [units of S] (least squares)."""
    rd = np.asarray(radii, float)
    ru = rd / (1.0 + lam * rd * rd)
    rho2 = (ru * S / f) ** 2
    A = np.stack([rho2 ** (i + 1) for i in range(n_terms)], axis=1)
    b = lam * rd * rd
    N = A.T @ A
    with np.errstate(all="ignore"):
        well = np.linalg.cond(N) < 1e8
    if well:  # the normal equations: the same to rounding, without an SVD of (N, n) rows
        return np.linalg.solve(N, A.T @ b)
    return np.linalg.lstsq(A, b, rcond=None)[0]

"""Initialiser layer: radial distortion from planar views in closed form (the division model).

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
``lam`` is a 1-D minimisation of the summed eigenvalues: a coarse grid, then Newton steps
with exact derivatives (:func:`lambdas`, every lens of a rig at once, each evaluation one
stacked batch).

The undistorted corners then go to Zhang's closed form for ``f``, and the division model is
converted to Cal3DS2's ``k1, k2`` (``x_d = x_u (1 + k1 rho^2 + k2 rho^4)``, ``rho`` in focal
units) by least squares over the observed radii. The estimate is a start for LM, not a
calibration.
"""

from __future__ import annotations

import math

import numpy as np

from .views import block_matrix, padded_views

LAM_BOUND = 1.5  #: |lam| searched [1 / half-diagonal^2]; -1 folds the image corner to 0
GRID = 9  #: coarse grid points over [-LAM_BOUND, LAM_BOUND]
MAX_VIEWS = 8  #: views used (evenly spread over the list): lam is a property of the lens
NEWTON_STEPS = 8  #: at most, after the grid
LAM_STEP = 1e-4  #: Newton stops after a step below this on every lens (the next: ~its square)


def _moments(views: list[tuple[np.ndarray, np.ndarray]], c: np.ndarray, S: float):
    """Per view the 9 x 9 matrices ``M0, M1, M2`` (stacked: (V, 9, 9) each)."""
    Q, X, m = padded_views([q for q, _ in views], [uv for _, uv in views])
    return moments_padded(Q, (X - np.asarray(c, float)[:, None]) / S, m)


def moments_padded(Q: np.ndarray, x: np.ndarray, m: np.ndarray,
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_moments` of padded views: ``Q`` (V, 3, n) homogeneous board points, ``x``
    (V, 2, n) image points relative to the distortion centre in units of ``S``, ``m`` (V, n)
    1 on the real points."""
    V, _, n = Q.shape
    full = bool(m.all())  # (then every product with m below is exact: skipped)
    cnt = m.sum(axis=1)
    mean = (Q[:, :2] if full else Q[:, :2] * m[:, None]).sum(axis=2) / cnt[:, None]
    q = np.empty_like(Q)
    np.subtract(Q[:, :2], mean[..., None], out=q[:, :2])
    d = np.sqrt(q[:, 0] ** 2 + q[:, 1] ** 2)
    d = (d if full else d * m).sum(axis=1) / cnt
    with np.errstate(divide="ignore"):
        s = np.where(d > 0, np.sqrt(2.0) / d, 1.0)
    # normalised board points; zero columns = padding
    q[:, :2] *= (s[:, None] if full else s[:, None] * m)[:, None]
    q[:, 2] = m
    if not full:
        x = x * m[:, None]
    r2 = x[:, 0] ** 2 + x[:, 1] ** 2
    # Every 3 x 3 block of the three matrices is a weighted Gram matrix sum_n w_n q_n q_n^T of
    # the board points, with the weights below (from the rows of A and B: the equation
    # pairs  y (h3 q) - (1 + lam r2)(h2 q) = 0  and  (1 + lam r2)(h1 q) - x (h3 q) = 0).
    B = np.empty((V, 7, 3, n))  # the board points times each weight: 1, x, y, r2, r4, x r2, y r2
    B[:, 0] = q
    np.multiply(q, x[:, 0:1], out=B[:, 1])
    np.multiply(q, x[:, 1:2], out=B[:, 2])
    np.multiply(q, r2[:, None], out=B[:, 3])
    np.multiply(B[:, 3], r2[:, None], out=B[:, 4])
    np.multiply(B[:, 3], x[:, 0:1], out=B[:, 5])
    np.multiply(B[:, 3], x[:, 1:2], out=B[:, 6])
    gram = (B.reshape(V, 21, n) @ q.transpose(0, 2, 1)).reshape(V, 7, 3, 3)  # one product for all
    one, gx, gy, gr2, gr4, gxr2, gyr2 = np.moveaxis(gram, 1, 0)
    # (each weighted Gram block is symmetric but for rounding: used as it comes, never
    # transposed, in M0 and A'B)
    M0 = block_matrix([[one, None, -gx], [None, one, -gy], [-gx, -gy, gr2]])
    AB = block_matrix([[gr2, None, None], [None, gr2, None], [-gxr2, -gyr2, None]])  # A'B
    M2 = block_matrix([[gr4, None, None], [None, gr4, None], [None, None, None]])
    return M0, AB + np.swapaxes(AB, 1, 2), M2


def subsample(n: int) -> slice:
    """The views used of ``n`` (at most :data:`MAX_VIEWS`, evenly spread)."""
    return slice(None, None, -(-n // MAX_VIEWS))


def division_lambda(views: list[tuple[np.ndarray, np.ndarray]], c, S: float) -> float:
    """The division parameter shared by ``views``: ``(board xy (N, 2), image uv (N, 2))``
    pairs of one lens; ``c`` the distortion centre [px], ``S`` the length unit [px]."""
    views = views[subsample(len(views))]
    M0, M1, M2 = _moments(views, np.asarray(c, float), float(S))
    return float(lambdas(M0, M1, M2, np.zeros(len(views), int), 1)[0])


# The grid values near the grid's best are fitted by the polynomial of degree 6 through the 7
# grid points around it (a window of the grid, shifted inward at the ends); the start is that
# polynomial's minimum. _FIT[w] maps the GRID values to the coefficients of the polynomial's
# first (6) and second (5) derivatives in t = (lam - _GRID[w + 3]) / spacing, lowest first.
_GRID = np.linspace(-LAM_BOUND, LAM_BOUND, GRID)
_GRID_L = _GRID.tolist()
_SPACING = _GRID_L[1] - _GRID_L[0]
_E9 = np.eye(9)[:, 8:]  #: the last axis e_9, as a column (9, 1)
_DIAG9 = np.arange(9)  #: the diagonal of a 9 x 9 matrix: M[:, _DIAG9, _DIAG9]


def _fit_matrices() -> np.ndarray:
    """:data:`_FIT`: (GRID - 6, 11, GRID)."""
    a = np.linalg.inv(np.vander(np.arange(-3.0, 4.0), 7, increasing=True))  # values -> coeffs
    out = np.zeros((GRID - 6, 11, GRID))
    for w in range(GRID - 6):
        out[w, :6, w:w + 7] = np.arange(1.0, 7.0)[:, None] * a[1:]
        out[w, 6:, w:w + 7] = (np.arange(1.0, 6.0) * np.arange(2.0, 7.0))[:, None] * a[2:]
    return out


_FIT = _fit_matrices()


def _window(k: int) -> int:
    """The centre of the window of 7 grid points around grid point ``k`` (shifted inward at
    the grid's ends): its polynomial is ``_FIT[_window(k) - 3]``."""
    return min(max(k, 3), GRID - 4)


def _start(k: int, f: list, fit: list) -> float:
    """The start of the search of a lens whose grid values are ``f`` (GRID), best at ``k``
    (0 < k < GRID - 1): the minimum in [k - 1, k + 1] of the degree-6 polynomial through the 7
    grid values around ``k`` (``fit``: its derivatives' coefficients, :data:`_FIT`), by Newton
    from the vertex of the parabola through ``k`` and its neighbours; that vertex (or the grid
    point) where the polynomial has no minimum there."""
    cm, c0, cp = f[k - 1], f[k], f[k + 1]
    curv = cm - 2.0 * c0 + cp
    t = 0.5 * (cm - cp) / curv if curv > 0 else 0.0
    t = t if -1.0 <= t <= 1.0 else 0.0
    j = _window(k)
    b0, b1, b2, b3, b4, b5, c0, c1, c2, c3, c4 = fit
    s = t + (k - j)
    for _ in range(8):
        d1 = b0 + s * (b1 + s * (b2 + s * (b3 + s * (b4 + s * b5))))
        d2 = c0 + s * (c1 + s * (c2 + s * (c3 + s * c4)))
        if not d2 > 0:
            break
        s -= d1 / d2
        if not -1.0 <= s - (k - j) <= 1.0:
            break
        if abs(d1) <= 1e-10 * d2:
            return _GRID_L[j] + _SPACING * s
    return _GRID_L[k] + _SPACING * t


def lambdas(M0: np.ndarray, M1: np.ndarray, M2: np.ndarray, group: np.ndarray, n_groups: int,
            ) -> np.ndarray:
    """The division parameter of each of ``n_groups`` lenses, from the moments (V, 9, 9) of
    their views (``group`` (V,): the lens of each view): the minimum over [-LAM_BOUND,
    LAM_BOUND] of the lens's summed smallest eigenvalues ``F(lam)``.

    A grid of :data:`GRID` points (one inverse-iteration step from the last axis per view and
    point: each value to ~1e-3) picks the lowest basin, between the best grid point's
    neighbours; the minimum of the degree-6 polynomial through the 7 grid values around the
    best (:func:`_start`; within 3e-5 of the minimum on the shared and synthetic rigs) starts
    Newton's method on ``F`` inside those neighbours, with exact derivatives, all lenses at
    once, until every lens's step is below :data:`LAM_STEP` (on the rigs: one step). The
    grid's best if that is lower.

    The derivatives: with ``u`` the eigenvector of ``M = M0 + lam M1 + lam^2 M2``, ``mu`` its
    eigenvalue, ``D = M1 + 2 lam M2``, ``r = (I - u u') D u``: ``mu' = u'Du`` and ``mu'' =
    2 u'M2u - 2 r'(M - mu)^+ r``. The two terms of ``mu''`` nearly cancel (by a factor ~1e5
    on the shared two_arm gantry: the eigenvector turns fast with ``lam``), and ``mu'`` is as
    sensitive to an error in ``u``, so the step is Newton's on (``lam``, the views'
    eigenvectors) jointly: one solve of the bordered system ``[M - mu, u; u', 0]`` for ``r``
    and the eigen-residual ``rho = (M - mu) u`` gives ``(M - mu)^+`` of both, the gradient
    ``sum(mu' - 2 r'(M - mu)^+ rho)`` (``mu'`` corrected for the error in ``u`` to first
    order), the second derivative exactly, and the next eigenvectors to first order. ``u``
    comes from one inverse-iteration step on the first step and after a step above 1e-3
    (where that first order is not enough)."""
    V = len(group)
    member = np.eye(n_groups)[group]  # (V, G): 1 where view v is of lens g
    shift = 1e-14 * np.trace(M0, axis1=1, axis2=2)  # keeps the solves regular
    M0s = M0.copy()
    M0s[:, _DIAG9, _DIAG9] += shift[:, None]
    # the grid: the Rayleigh quotient z_9 / z'z of z = (M0s + ...)^-1 e_9 (of M + shift I: the
    # shift is the same at every grid point, and 4e-5 or less of the eigenvalues on the rigs)
    lg = _GRID[:, None, None, None]
    z = np.linalg.solve(M0s + lg * (M1 + lg * M2), _E9)  # (GRID, V, 9, 1)
    vals = (z[:, :, 8, 0] / np.einsum("gvij,gvij->gv", z, z)) @ member  # (GRID, G)
    i = np.argmin(vals, axis=0)
    x = z[i[group], np.arange(V)]  # (V, 9, 1) warm starts
    ks = i.tolist()
    fits = (_FIT @ vals).transpose(0, 2, 1).tolist()  # [window][lens]: the polynomials
    lam, lo, hi, best = [], [], [], []
    for g, (k, f) in enumerate(zip(ks, vals.T.tolist(), strict=True)):
        best.append(f[k])
        lo.append(_GRID_L[max(k - 1, 0)])
        hi.append(_GRID_L[min(k + 1, GRID - 1)])
        inner = 0 < k < GRID - 1
        lam.append(_start(k, f, fits[_window(k) - 3][g]) if inner else _GRID_L[k])
    # Newton's steps
    D, T = np.empty((V, 9, 9)), np.empty((V, 9, 9))
    K = np.zeros((V, 10, 10))  # the bordered matrix
    Ms = K[:, :9, :9]
    R = np.zeros((V, 10, 2))  # its right-hand sides: M u, D u (their u-components do not count)
    inverse = True
    try:
        for _ in range(NEWTON_STEPS):
            lc = np.array(lam)[group][:, None, None]
            np.multiply(lc, M2, out=T)
            np.add(M1, T, out=D)
            np.multiply(lc, D, out=Ms)
            Ms += M0s  # M + shift I
            D += T  # M1 + 2 lam M2
            if inverse:  # z = Ms^-1 x, u = z / |z|: Ms u = x / |z|, mu + shift = z'x / z'z
                z = np.linalg.solve(Ms, x)
                zz = np.einsum("vij,vij->v", z, z)
                mu = np.einsum("vij,vij->v", z, x) / zz
                w = zz ** -0.5
                u = z * w[:, None, None]
                np.multiply(x[:, :, 0], w[:, None], out=R[:, :9, 0])
            else:  # the predicted eigenvectors
                u = x * (np.einsum("vij,vij->v", x, x) ** -0.5)[:, None, None]
                R[:, :9, :1] = Ms @ u
                mu = np.einsum("vi,vi->v", R[:, :9, 0], u[:, :, 0])
            Du = D @ u
            q = np.stack([np.einsum("vij,vij->v", Du, u),  # mu'
                          np.einsum("vij,vij->v", M2 @ u, u)], axis=1)  # u'M2u
            Ms[:, _DIAG9, _DIAG9] -= mu[:, None]  # M - mu
            K[:, :9, 9] = K[:, 9, :9] = u[:, :, 0]
            R[:, :9, 1] = Du[:, :, 0]
            Y = np.linalg.solve(K, R)[:, :9]  # (M - mu)^+ (rho, r)
            rY = np.einsum("vi,vik->vk", R[:, :9, 1], Y)  # r'(M - mu)^+ (rho, r)
            q[:, 0] -= 2.0 * rY[:, 0]  # mu' corrected for the error in u
            q[:, 1] -= rY[:, 1]  # mu'' / 2
            cost = (mu @ member).tolist()  # F + the shifts
            d1, d2 = (q.T @ member).tolist()  # F', F'' / 2
            new = []
            for g, l in enumerate(lam):  # Newton's step inside [lo, hi], else bisection
                if d1[g] < 0:
                    lo[g] = max(lo[g], l)
                elif d1[g] > 0:
                    hi[g] = min(hi[g], l)
                v = l - 0.5 * d1[g] / d2[g] if d2[g] > 0 else math.nan
                new.append(v if lo[g] - LAM_STEP <= v <= hi[g] + LAM_STEP else 0.5 * (lo[g] + hi[g]))
            dl = [a - b for a, b in zip(new, lam, strict=True)]
            lam = new  # when done: within ~ the square of the last step of the minimum
            step = max(map(abs, dl))
            if step <= LAM_STEP:
                break
            inverse = step > 1e-3
            x = u - Y[:, :, :1] - Y[:, :, 1:] * np.array(dl)[group][:, None, None]
    except np.linalg.LinAlgError:  # a degenerate eigenvalue: where the search got to
        return np.array(lam)
    return np.array([l if c <= b else _GRID_L[k]
                     for l, c, b, k in zip(lam, cost, best, ks, strict=True)])


def undistort(uv: np.ndarray, lam: float, c, S: float) -> np.ndarray:
    """Division-model undistortion of pixel points ``uv`` (N, 2)."""
    x = (np.asarray(uv, float) - c) / S
    return c + S * x / (1.0 + lam * np.sum(x * x, axis=1))[:, None]


def radial_from_division(lam: float, radii: np.ndarray, f: float, S: float,
                         n_terms: int = 2) -> np.ndarray:
    """``k1 .. k_n`` of ``x_d = x_u (1 + k1 rho^2 + ...)`` (``rho = |x_u| / f``) matching the
    division model ``lam`` at the distorted radii ``radii`` [units of S] (least squares).

    By the normal equations (one Gram matrix of the rows ``rho^2, rho^4, b``), solved in
    closed form for one or two terms (Cramer's rule; their condition number from the 2 x 2
    matrix's eigenvalues, as ``np.linalg.cond``'s SVD gives it), ``np.linalg.lstsq`` on the
    rows where that is 1e8 or more."""
    rd = np.asarray(radii, float)
    W = np.empty((n_terms + 1, len(rd)))
    b = W[n_terms]
    np.multiply(lam, rd, out=b)
    b *= rd  # lam rd^2
    rho2 = W[0]
    np.add(b, 1.0, out=rho2)
    np.divide(rd, rho2, out=rho2)  # ru
    rho2 *= S
    rho2 /= f
    rho2 *= rho2
    for i in range(1, n_terms):
        np.multiply(W[i - 1], rho2, out=W[i])
    G = (W[:n_terms] @ W.T).tolist()  # [A'A | A'b]
    if n_terms <= 2:
        if n_terms == 1:
            (a, r0), = G
            if a > 0 and math.isfinite(a) and math.isfinite(r0):
                return np.array([r0 / a])
        else:
            (a, c, r0), (_, d, r1) = G
            det = a * d - c * c
            tr = a + d
            hi = 0.5 * (tr + math.hypot(a - d, 2.0 * c)) if math.isfinite(det + tr) else math.nan
            if det > 0 and hi > 0 and hi * hi < 1e8 * det:  # cond = hi / (det / hi) < 1e8
                return np.array([(d * r0 - c * r1) / det, (a * r1 - c * r0) / det])
    else:
        N = np.array(G)[:, :n_terms]
        with np.errstate(all="ignore"):
            well = np.linalg.cond(N) < 1e8
        if well:
            return np.linalg.solve(N, np.array(G)[:, n_terms])
    return np.linalg.lstsq(W[:n_terms].T, b, rcond=None)[0]

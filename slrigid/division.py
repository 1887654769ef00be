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
``lam`` is a 1-D minimisation of the summed eigenvalues: a coarse grid, then Brent.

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


def _moments(views: list[tuple[np.ndarray, np.ndarray]], c: np.ndarray, S: float):
    """Per view the 9 x 9 matrices ``M0, M1, M2`` (stacked: (V, 9, 9) each)."""
    n = max(len(q) for q, _ in views)
    V = len(views)
    Q = np.zeros((V, n, 3))  # normalised board points (homogeneous); zero rows = padding
    X = np.zeros((V, n, 2))
    for i, (q, uv) in enumerate(views):
        m = q.mean(axis=0)
        d = np.mean(np.linalg.norm(q - m, axis=1))
        s = np.sqrt(2.0) / d if d > 0 else 1.0
        Q[i, : len(q), :2] = (q - m) * s
        Q[i, : len(q), 2] = 1.0
        X[i, : len(q)] = (uv - c) / S
    x, y = X[..., 0], X[..., 1]
    r2 = x * x + y * y
    # Every 3 x 3 block of the three matrices is a weighted Gram matrix sum_n w_n q_n q_n^T of
    # the board points, with the weights below (from the rows of A and B: the equation
    # pairs  y (h3 q) - (1 + lam r2)(h2 q) = 0  and  (1 + lam r2)(h1 q) - x (h3 q) = 0).
    W = np.stack([np.ones_like(x), x, y, r2, r2 * r2, x * r2, y * r2], axis=2)
    QQ = (Q[..., :, None] * Q[..., None, :]).reshape(V, n, 9)  # zero on padding rows
    G = (W.transpose(0, 2, 1) @ QQ).reshape(V, 7, 3, 3)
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


def division_lambda(views: list[tuple[np.ndarray, np.ndarray]], c, S: float) -> float:
    """The division parameter shared by ``views``: ``(board xy (N, 2), image uv (N, 2))``
    pairs of one lens; ``c`` the distortion centre [px], ``S`` the length unit [px]."""
    from scipy.optimize import minimize_scalar

    views = views[:: -(-len(views) // MAX_VIEWS)]
    M0, M1, M2 = _moments(views, np.asarray(c, float), float(S))
    scale = max(float(np.trace(M0.sum(axis=0))), 1e-300)

    def cost(lam: float) -> float:
        return float(np.linalg.eigvalsh(M0 + lam * M1 + (lam * lam) * M2)[:, 0].sum()) / scale

    grid = np.linspace(-LAM_BOUND, LAM_BOUND, GRID)
    vals = [cost(g) for g in grid]
    i = int(np.argmin(vals))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, GRID - 1)]
    r = minimize_scalar(cost, bounds=(lo, hi), method="bounded", options={"xatol": 1e-3})
    lam = float(r.x) if r.success and cost(r.x) <= vals[i] else float(grid[i])
    return lam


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
    return np.linalg.lstsq(A, lam * rd * rd, rcond=None)[0]

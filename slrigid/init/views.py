"""Initialiser layer: the stacks of views and the small matrix helpers shared by ippe, corners, division.

The closed-form initialisers (:mod:`.ippe`, :mod:`.corners`, :mod:`.division`) work on all
views at once: each view's points become one row of a stack, point index last, padded with
zeros to the largest point count, with a mask of the real points. This module builds those
stacks (one copy, :func:`pad_points`, :func:`padded_views`) and holds the 3 x 3 / 2 x 2
adjugates and the block matrices that more than one of them needs.

Every function here is data movement or the plain arithmetic it names, in the order it
names, so its results are bit for bit those of the explicit formulae; but
:func:`point_sums` and :func:`row_sums`, matrix products that add in BLAS's order.
``tests/test_init_kernels.py`` checks each against a per-view loop.
"""

from __future__ import annotations

import numpy as np

#: the cyclic successors of the axes 0, 1, 2: ``_NEXT[i] = i + 1``, ``_AFTER[i] = i + 2`` (mod 3)
_NEXT, _AFTER = [1, 2, 0], [2, 0, 1]


def point_mask(counts, n: int) -> np.ndarray:
    """(V, n) bool: True on the first ``counts[v]`` points of view ``v``."""
    return np.arange(n)[None, :] < np.asarray(counts)[:, None]


def pad_points(flat: np.ndarray, counts, n: int | None = None) -> np.ndarray:
    """The views' points given end to end (``flat`` (sum counts, k)) as one stack (V, k, n),
    point index last (row ``j`` of view ``v``: coordinate ``j`` of its points), 0 at the
    padding; ``n`` the largest count unless given. C-contiguous."""
    V = len(counts)
    n = (int(max(counts)) if V else 0) if n is None else n
    flat = np.asarray(flat)
    out = np.zeros((V, n, flat.shape[1]))
    out[point_mask(counts, n)] = flat
    return np.ascontiguousarray(out.transpose(0, 2, 1))


def padded_views(objs: list, imgs: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Views padded to one length, point index last: ``Q`` (V, 3, n) homogeneous plane points
    ``[x, y, 1]`` (padding ``[0, 0, 1]``), ``X`` (V, 2, n) pixels (padding 0), ``m`` (V, n)
    1.0 on the real points, 0.0 on the padding. ``objs``, ``imgs``: per view (n_v, 2) plane
    points and pixels."""
    counts = [len(q) for q in objs]
    Q = np.empty((len(objs), 3, max(counts)))
    Q[:, :2] = pad_points(np.concatenate(objs), counts)
    Q[:, 2] = 1.0
    X = pad_points(np.concatenate(imgs), counts)
    return Q, X, point_mask(counts, Q.shape[2]).astype(np.float64)


def point_sums(P: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Sums over the points (last axis) of a stack ``P`` (V, k, n), weighted by ``w``: (n,)
    ones, or the (V, n) mask: (V, k). A matrix product (much cheaper than ``sum(axis=-1)``
    on short rows; its own order of the additions)."""
    return P @ w if w.ndim == 1 else (P @ w[:, :, None])[..., 0]


def row_sums(X: np.ndarray) -> np.ndarray:
    """Sums over the last axis of ``X`` (..., k): ``X @ ones(k)``, a matrix product, so the
    additions in BLAS's order. Where the kernels use it, ``X.sum(-1)`` (another order) would
    move their results by an ulp, which the pose propagation amplifies to ~1e-9."""
    return X @ np.ones(X.shape[-1])


def trace(X: np.ndarray) -> np.ndarray:
    """Traces of a stack of square matrices (..., k, k)."""
    return np.trace(X, axis1=-2, axis2=-1)


def adjugate3(X: np.ndarray) -> np.ndarray:
    """``adj(X)`` of a stack of 3 x 3 matrices (..., 3, 3): ``adj(X) X = det(X) I``.

    Column ``j`` of ``adj(X)`` is the cross product of rows ``j + 1`` and ``j + 2`` of ``X``
    (mod 3), entry ``i`` of ``a x b`` being ``a[i + 1] b[i + 2] - a[i + 2] b[i + 1]``."""
    a, b = X[..., _NEXT, :], X[..., _AFTER, :]  # per column j: rows j + 1 and j + 2
    cross = a[..., _NEXT] * b[..., _AFTER] - a[..., _AFTER] * b[..., _NEXT]  # (..., j, i)
    return np.swapaxes(cross, -1, -2)


def det3_by_adjugate(X: np.ndarray, adj: np.ndarray) -> np.ndarray:
    """``det(X)`` (...,) from ``adj = adjugate3(X)``: the first row of ``X`` times the first
    column of ``adj`` (the cofactor expansion along that row), summed in order."""
    return X[..., 0, 0] * adj[..., 0, 0] + X[..., 0, 1] * adj[..., 1, 0] + X[..., 0, 2] * adj[..., 2, 0]


def inv3(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverses of a stack of 3 x 3 matrices (..., 3, 3) by the adjugate, and their
    determinants (inf / NaN where singular)."""
    adj = adjugate3(X)
    det = det3_by_adjugate(X, adj)
    return adj / det[..., None, None], det


def det2(X: np.ndarray) -> np.ndarray:
    """``a d - b c`` of a stack of 2 x 2 matrices ``[[a, b], [c, d]]`` (..., 2, 2)."""
    return X[..., 0, 0] * X[..., 1, 1] - X[..., 0, 1] * X[..., 1, 0]


def inv2(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverses of a stack of 2 x 2 matrices ``[[a, b], [c, d]]`` (..., 2, 2) in closed form,
    ``[[d, -b], [-c, a]] / (a d - b c)``, and their determinants (:func:`det2`)."""
    a, b, c, d = X[..., 0, 0], X[..., 0, 1], X[..., 1, 0], X[..., 1, 1]
    det = det2(X)
    adj = np.stack([np.stack([d, -b], -1), np.stack([-c, a], -1)], -2)
    return adj / det[..., None, None], det


def block_matrix(rows: list) -> np.ndarray:
    """A stack of block matrices (V, r R, c C) from stacks of blocks, as ``np.block`` on the
    last two axes: ``rows``, a list of ``r`` block rows, each a list of ``c`` (V, R, C)
    arrays (all of one shape) or None for a zero block."""
    first = next(b for row in rows for b in row if b is not None)
    R, C = first.shape[-2:]
    out = np.zeros(first.shape[:-2] + (len(rows) * R, len(rows[0]) * C))
    for i, row in enumerate(rows):
        for j, b in enumerate(row):
            if b is not None:
                out[..., i * R:(i + 1) * R, j * C:(j + 1) * C] = b
    return out

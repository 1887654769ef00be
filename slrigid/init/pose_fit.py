"""Initialiser layer: pose residuals of chains against measured ``camera_T_target``, and their fit.

``e = W Log(Q^-1 T)``, with ``W = diag(1, 1, 1, 1/L, 1/L, 1/L)`` so rotations [rad] and
translations [length / L] weigh alike.
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import numpy as np

from ..factors.chain import chain_keys, evaluate_chain
from ..factors.values import read_value
from ..geometry import inv_T_stack, se3_exp_stack, se3_log_derivative_stack, se3_log_stack
from .chain_stack import ChainStack


def pose_residual(terms, Q: np.ndarray, L: float, vals: dict, want_jac: bool, gtsam):
    T, jac = evaluate_chain(terms, vals, want_jac)
    d = gtsam.Pose3(np.linalg.inv(Q) @ T)
    H = np.zeros((6, 6), order="F") if want_jac else None
    xi = gtsam.Pose3.Logmap(d, H) if want_jac else gtsam.Pose3.Logmap(d)
    w = np.array([1, 1, 1, 1 / L, 1 / L, 1 / L])
    e = w * xi
    if not want_jac:
        return e, None
    return e, {k: (w[:, None] * H) @ D for k, D in jac.items()}


def _cb(terms, Q, L, keys, kinds, gtsam, this, values, H):
    vals = {k: read_value(values, k, kinds[k]) for k in keys}
    e, jac = pose_residual(terms, Q, L, vals, H is not None, gtsam)
    if H is not None:
        for i, k in enumerate(keys):
            H[i] = jac[k]
    return e


def make_pose_factor(terms, Q, L, kinds, gtsam=None):
    """CustomFactor of a chain against a pose hint; None if the chain has no variable."""
    if gtsam is None:
        import gtsam
    keys = chain_keys(terms)
    if not keys:
        return None
    noise = gtsam.noiseModel.Isotropic.Sigma(6, 1.0)
    return gtsam.CustomFactor(noise, keys, partial(_cb, terms, Q, L, keys, kinds, gtsam))


# ----------------------------------------------------------------------------------------
# The same residuals, all chains at once, and the pose-level fit (initialisation) in numpy


_ZERO1 = np.zeros(1)
_LAPACK: list = []  # (dpotrf, dpotrs), imported on first use


def _cho_solve(A: np.ndarray, b: np.ndarray, overwrite: bool = False) -> np.ndarray | None:
    """``A^-1 b`` for a symmetric ``A`` by Cholesky (LAPACK potrf / potrs, as GTSAM:
    np.linalg.solve is slow multi-threaded); None if ``A`` is not positive definite.
    ``overwrite``: ``A`` (C-ordered) may be destroyed (no copy)."""
    if not _LAPACK:
        from scipy.linalg.lapack import dpotrf, dpotrs

        _LAPACK[:] = dpotrf, dpotrs
    dpotrf, dpotrs = _LAPACK
    # A^T is A, and Fortran-ordered when A is C-ordered: LAPACK takes it without a copy
    C, info = dpotrf(A.T, lower=1, clean=0, overwrite_a=int(overwrite and A.flags.c_contiguous))
    if info != 0:
        return None
    x, info = dpotrs(C, b, lower=1)
    return x if info == 0 else None


def _sq(a: np.ndarray) -> float:
    """``sum(a * a)`` of an array."""
    a = a.ravel()
    return float(a @ a)


class _NormalMaps(NamedTuple):
    """How :class:`PoseFit` adds up ``J^T J`` and ``J^T e`` from the per-residual Jacobians
    over ``stack.cols`` (n, K) (:func:`_normal_maps`).

    ``dense``: through the dense Jacobian, (6 n, dim + 1) with the padding column ``dim``
    (dropped), which entry ``(i, k, r)`` of ``J^T`` (n, K, 6) goes to at flat index
    ``jidx[i, k, r]`` (raveled); ``unique``: no chain has a variable column twice (the
    dense Jacobian is a scatter, not a sum). Else by column: entry ``(i, a, b)`` of the
    per-residual products ``J^T J`` (n, K, K) adds to flat index ``hidx[i, a, b]`` of
    ``J^T J`` (dim, dim), ``dim * dim`` (dropped) where a or b is padding; entry ``(i, a)``
    of ``J^T e`` (n, K) to ``gidx[i, a]`` (``dim``: dropped)."""

    dense: bool
    unique: bool
    jidx: np.ndarray | None
    hidx: np.ndarray | None
    gidx: np.ndarray | None
    sparse: bool = False  # by column into a sparse J^T J (many variables: casual poses)
    keep: np.ndarray | None = None  # sparse: entries of the (n, K, K) products that are real
    rows: np.ndarray | None = None  # sparse: their row and column in J^T J
    cols: np.ndarray | None = None


def _repeats_a_column(cols: np.ndarray, dim: int) -> bool:
    """True when some row of ``cols`` names a variable column (below ``dim``) twice."""
    for row in cols.tolist():
        real = [c for c in row if c < dim]
        if len(set(real)) < len(real):
            return True
    return False


#: From this many variable columns on, ``J^T J`` is sparse (scipy CSC) and each damped
#: system is solved by a sparse LU with a fill-reducing order: the per-configuration
#: (casual) poses couple only to the shared ones, so time and memory grow linearly with
#: the number of images, where a dense matrix grows with its square (a 6N x 6N matrix is
#: 2.3 GB at 1600 stereo frames). Below it, dense Cholesky is faster.
SPARSE_FROM = 600


def _normal_maps(stack: ChainStack) -> _NormalMaps:
    """The :class:`_NormalMaps` of a stack: dense when the variables are few against a
    residual's columns (one dense product is cheaper than adding up n (K, K) products);
    sparse from :data:`SPARSE_FROM` columns on."""
    dim, cols = stack.dim, stack.cols
    n, K = cols.shape
    d1 = dim + 1
    if d1 * d1 < 5 * K * K:
        row = 6 * np.arange(n)[:, None, None] + np.arange(6)  # (n, 1, 6): the dense row
        jidx = np.ravel_multi_index(np.broadcast_arrays(row, cols[:, :, None]), (6 * n, d1))
        return _NormalMaps(True, not _repeats_a_column(cols, dim), jidx.ravel(), None, None)
    a, b = cols[:, :, None], cols[:, None, :]
    real = (a < dim) & (b < dim)
    if dim >= SPARSE_FROM:
        a, b = np.broadcast_arrays(a, b)
        keep = real.ravel()
        return _NormalMaps(False, False, None, None, cols.ravel(), True, keep,
                           a.ravel()[keep], b.ravel()[keep])
    hidx = np.where(real, a * dim + b, dim * dim)
    return _NormalMaps(False, False, None, hidx.ravel(), cols.ravel())


def _damped_solve(H, d: np.ndarray, lam: float, g: np.ndarray) -> np.ndarray | None:
    """``(H + lam diag(d))^-1 g``: dense Cholesky, or for a sparse ``H`` a sparse LU (COLAMD
    order; ``H = J^T J`` plus a positive diagonal is positive definite, so LU is safe); None
    when the factorisation fails."""
    if isinstance(H, np.ndarray):
        A = H.copy()
        A[np.diag_indices(len(d))] += lam * d
        return _cho_solve(A, g, overwrite=True)
    import scipy.sparse as sp
    import scipy.sparse.linalg as spl

    try:
        lu = spl.splu((H + sp.diags(lam * d)).tocsc(), permc_spec="COLAMD")
    except RuntimeError:  # exactly singular
        return None
    x = lu.solve(g)
    return x if np.all(np.isfinite(x)) else None


class PoseFit:
    """The pose residuals of many chains (:func:`pose_residual`) evaluated together as one
    :class:`~slrigid.factors.chain.ChainStack`; ``fit`` is GTSAM's Levenberg-Marquardt
    (diagonal damping) on them, in numpy.

    ``chains``: lists of terms, or a ``ChainStack`` of them; ``poses``: the measured
    ``camera_T_target`` per chain, None for none. Chains without a pose or without a
    variable are left out (``kinds`` is accepted for compatibility: a term's kind says its
    variable's)."""

    def __init__(self, chains, poses: list, L: float, kinds: dict | None = None):
        self.w = np.array([1, 1, 1, 1 / L, 1 / L, 1 / L])
        stack = chains if isinstance(chains, ChainStack) else None
        lists = stack.chains if stack is not None else chains
        if len(poses) != len(lists):
            raise ValueError(f"{len(poses)=} != {len(lists)=}")
        if stack is not None:
            has = stack.memo.get("has_vars")
            if has is None:
                has = stack.memo["has_vars"] = (stack.n_vars > 0).tolist()
            use = [i for i, (Q, h) in enumerate(zip(poses, has, strict=True)) if h and Q is not None]
        else:
            use = [i for i, (t, Q) in enumerate(zip(lists, poses, strict=True))
                   if Q is not None and chain_keys(t)]
        if stack is None or len(use) < stack.n:
            stack = ChainStack([lists[i] for i in use])
        self.stack = stack
        self.n, self.dim = stack.n, stack.dim
        self.pose_keys, self.scalar_keys = stack.pose_keys, stack.scalar_keys
        self.keys = stack.pose_keys + stack.scalar_keys
        self.Qinv = inv_T_stack(np.array([poses[i] for i in use], float).reshape(-1, 4, 4))
        self._d1 = self.dim + 1  # the Jacobian's padding column is dim: dropped here
        maps = stack.memo.get("pose_fit")  # the index maps depend on the stack only
        if maps is None:
            maps = stack.memo["pose_fit"] = _normal_maps(stack)
        self._maps = maps
        self._dense = maps.dense

    def pack(self, vals: dict):
        return self.stack.pack(vals)

    def unpack(self, x) -> dict:
        return self.stack.unpack(x)

    def _evaluate(self, x):
        """``(e (n, 6), state)`` at packed values ``x``: the chains evaluated behind
        ``Q^-1``, whose product is the residual's pose ``D = Q^-1 T``."""
        D, st = self.stack.evaluate(x, self.Qinv)
        xi = se3_log_stack(D)
        return self.w * xi, (st, xi)

    def _jacobians(self, state, both: bool = True):
        """``(J^T, J)`` (n, K, 6), (n, 6, K), both C-ordered (``J`` None unless ``both``):
        ``J = W H(xi) Ad(D^-1) J_left = W Jl^-1(xi) J_left`` with ``Jl^-1(xi) = H(-xi)``, from
        the left-tangent Jacobians of ``D`` (no inverse of the products). Two products
        cost less than one and a transposed copy."""
        st, xi = state
        Jl = self.stack.jacobian(st, left=True)
        H = se3_log_derivative_stack(xi, self.w[3], True)
        return Jl.transpose(0, 2, 1) @ H.transpose(0, 2, 1), (H @ Jl if both else None)

    def _jacobian(self, state):
        st, xi = state
        return se3_log_derivative_stack(xi, self.w[3], True) @ self.stack.jacobian(st, left=True)

    def residuals(self, x, want_jac: bool = False):
        """``(e (n, 6), J)`` at packed values ``x``; ``J`` (None unless ``want_jac``), (n, 6,
        K), is the Jacobian of each residual over the columns ``self.stack.cols`` (n, K) of
        the variable vector (see ``ChainStack``)."""
        e, state = self._evaluate(x)
        return e, (self._jacobian(state) if want_jac else None)

    def dense(self, J) -> np.ndarray:
        """The Jacobian of :meth:`residuals` as one (n, 6, dim) array."""
        return self.stack.dense(J)

    def normal_equations(self, e, J):
        """``(J^T J, J^T e)``: per residual products added up by column, or (few variables)
        one dense product; ``J^T J`` is a scipy sparse matrix from :data:`SPARSE_FROM`
        variable columns on."""
        return self._normal_t(e, np.ascontiguousarray(J.transpose(0, 2, 1)), J)[:2]

    def _normal_t(self, e, Jt, J=None):
        """:meth:`normal_equations` from ``J^T`` (n, K, 6) (and ``J``), C-ordered; and the
        dense Jacobian (6 n, dim) when made (few variables), else None."""
        maps, d1, dim = self._maps, self._d1, self.dim
        if maps.dense:
            size = 6 * self.n * d1
            if maps.unique:  # a scatter (padding entries, all zero, may land on one another)
                Jd = np.zeros(size)
                Jd[maps.jidx] = Jt.ravel()
            else:  # a repeated column adds up
                Jd = np.bincount(maps.jidx, Jt.ravel(), minlength=size)
            Jd = Jd.reshape(-1, d1)[:, :dim]
            return Jd.T @ Jd, Jd.T @ e.ravel(), Jd
        if J is None:
            J = np.ascontiguousarray(Jt.transpose(0, 2, 1))  # contiguous: a faster product
        g = np.bincount(maps.gidx, (Jt @ e[:, :, None]).ravel(), minlength=d1)
        if maps.sparse:
            import scipy.sparse as sp

            vals = (Jt @ J).ravel()[maps.keep]
            H = sp.coo_matrix((vals, (maps.rows, maps.cols)), shape=(dim, dim)).tocsc()
            return H, g[:dim], None  # duplicates summed by the conversion
        H = np.bincount(maps.hidx, (Jt @ J).ravel(), minlength=dim * dim + 1)[:dim * dim].reshape(dim, dim)
        return H, g[:dim], None

    def linear_residuals(self, e, J, delta) -> np.ndarray:
        """``e + J delta``."""
        return e + (J @ np.append(delta, 0.0)[self.stack.cols][:, :, None])[:, :, 0]

    def _linear_residuals_t(self, e, Jt, delta, Jd=None) -> np.ndarray:
        """:meth:`linear_residuals` from ``J^T``, or from the dense Jacobian ``Jd``."""
        if Jd is not None:
            return Jd @ delta + e.ravel()
        ext = np.concatenate((delta, _ZERO1))
        return e + (ext[self.stack.cols][:, None, :] @ Jt)[:, 0, :]

    def retract(self, x, delta: np.ndarray):
        P, S = x
        k = 6 * len(P)
        return (P @ se3_exp_stack(delta[:k].reshape(-1, 6)) if len(P) else P, S + delta[k:])

    def error(self, x) -> float:
        e, _ = self._evaluate(x)
        return 0.5 * _sq(e)

    def fit(self, vals: dict, max_iterations: int = 20, relative_tol: float = 1e-3,
            absolute_tol: float = 1e-5) -> dict:
        """GTSAM's Levenberg-Marquardt with diagonal damping (its default lambda schedule:
        1e-5 initial, x10 / /10, up to 1e5; model fidelity > 1e-3 accepts a step) from
        ``vals``; returns the fitted values of the chains' variables."""
        x = self.pack(vals)
        e, state = self._evaluate(x)
        err = 0.5 * _sq(e)
        lam = 1e-5
        self.iterations = 0
        for _ in range(max_iterations):
            if err <= 0:
                break
            Jt, J = self._jacobians(state, not self._dense)
            H, g, Jd = self._normal_t(e, Jt, J)
            d = np.clip(H.diagonal(), 1e-6, 1e32)
            new = None
            while lam < 1e5:
                delta = _damped_solve(H, d, lam, g)
                if delta is None:
                    lam *= 10.0
                    continue
                delta = -delta
                lin_change = err - 0.5 * _sq(self._linear_residuals_t(e, Jt, delta, Jd))
                if lin_change >= 0:
                    xn = self.retract(x, delta)
                    en, staten = self._evaluate(xn)
                    errn = 0.5 * _sq(en)
                    fidelity_ok = (err - errn) / lin_change > 1e-3 if lin_change > 1e-16 * err else True
                    if fidelity_ok and math.isfinite(errn):
                        new = (xn, en, staten, errn)
                        lam /= 10.0
                        break
                lam *= 10.0
            if new is None:
                break
            prev = err
            x, e, state, err = new
            self.iterations += 1
            dec = prev - err
            if dec <= absolute_tol or dec / prev <= relative_tol:
                break
        return self.unpack(x)

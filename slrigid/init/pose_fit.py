"""Pose-level residual of a chain against a measured ``camera_T_target`` (initialization).

``e = W Log(Q^-1 T)``, with ``W = diag(1, 1, 1, 1/L, 1/L, 1/L)`` so rotations [rad] and
translations [length / L] weigh alike.
"""

from __future__ import annotations

import math
from functools import partial

import numpy as np

from ..factors.chain import chain_keys, evaluate_chain
from ..factors.values import read_value
from ..geometry import SKEW9 as _SKEW9
from ..geometry import inv_T_stack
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


_A = np.array([1, 2, 0])
_B = np.array([2, 0, 1])
# flat 3x3s: skew(u).ravel() = u @ _SKEW9 (chain.SKEW9); the identity
_EYE9 = np.eye(3).ravel()
_EYE3 = np.eye(3)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors of a stack of rotations (n, 3, 3)."""
    c = np.minimum(np.maximum((R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2] - 1.0) * 0.5, -1.0), 1.0)
    th = np.arccos(c)
    w = R[:, _B, _A] - R[:, _A, _B]
    s = np.sin(th)
    s[s == 0] = 1.0
    f = th / (2.0 * s)
    f[th < 1e-8] = 0.5
    out = f[:, None] * w
    half = th > np.pi - 1e-4
    for i in np.flatnonzero(half) if half.any() else ():  # near a half turn: axis from R + R^T
        A = (R[i] + np.eye(3)) / 2.0
        k = int(np.argmax(np.diag(A)))
        a = A[:, k] / np.sqrt(max(A[k, k], 1e-300))
        out[i] = th[i] * a * (1.0 if a @ w[i] >= 0 else -1.0)
    return out


# T.reshape(n, 16) columns: the rotation's antisymmetric pairs (R21, R02, R10 | R12, R20, R01),
# its diagonal, the translation
_LOG_IDX = np.array([9, 2, 4, 6, 8, 1, 0, 5, 10, 3, 7, 11])


# T.reshape(n, 16) columns as se3_log's rows: the antisymmetric pairs (R21, R02, R10 | R12,
# R20, R01), the translation twice over (tx, ty, tz, tx, ty: the cross product's rotations as
# slices), the diagonal
_LOG_ROWS = np.array([9, 2, 4, 6, 8, 1, 3, 7, 11, 3, 7, 0, 5, 10])


def se3_log(T: np.ndarray) -> np.ndarray:
    """``gtsam.Pose3.Logmap`` of a stack (n, 4, 4) -> (n, 6) ``[omega, v]``.

    The rotation part is :func:`so3_log`'s (its formulas, inlined);
    ``v = t - [w]x t / 2 + k [w]x^2 t`` with ``[w]x^2 t = w (w.t) - th^2 t`` and
    ``k = (1 - (th / 2) cot(th / 2)) / th^2`` (its series below th = 1e-3). Computed on the
    entries as rows ``(3, n)`` per vector (numpy's per-call cost is less on whole rows than
    on (n, 3) blocks; each entry by the same operations as one row per component); near a
    half turn by :func:`_se3_log_any`."""
    n = len(T)
    if not n:
        return np.empty((0, 6))
    G = np.ascontiguousarray(T, dtype=float).reshape(n, 16).T[_LOG_ROWS]  # (14, n)
    th = np.arccos(np.minimum(np.maximum((G[11] + G[12] + G[13] - 1.0) * 0.5, -1.0), 1.0))
    lo = th.min()
    if th.max() > np.pi - 1e-4:  # near a half turn somewhere: so3_log's axis from R + R^T
        return _se3_log_any(T)
    out = np.empty((6, n))
    s = np.sin(th)
    if lo < 1e-8:
        tiny = th < 1e-8
        f = np.where(tiny, 0.5, th / (2.0 * np.where(tiny, 1.0, s)))
    else:
        f = th / (2.0 * s)
    W5 = np.empty((5, n))  # wx, wy, wz, wx, wy
    w = np.multiply(G[0:3] - G[3:6], f, out=W5[:3])
    W5[3:] = W5[:2]
    t5 = G[6:11]
    t = t5[:3]
    ww = w * w
    th2 = ww[0] + ww[1] + ww[2]
    th = np.sqrt(th2)
    h = 0.5
    if lo < 1e-3 or th.min() < 1e-3:
        small = th < 1e-3
        ths = np.where(small, 1.0, th)
        k = np.where(small, 1.0 / 12.0 + th2 / 720.0, (1.0 - 0.5 * ths / np.tan(0.5 * ths)) / (ths * ths))
        tiny = th < 1e-10  # as GTSAM 4.2 (and main before): v = t there
        if tiny.any():
            h = np.where(tiny, 0.0, 0.5)
            k[tiny] = 0.0
    else:
        k = (1.0 - 0.5 * th / np.tan(0.5 * th)) / th2
    wt = w * t
    wt = wt[0] + wt[1] + wt[2]
    kwt, kth = k * wt, k * th2
    # v = t - [w]x t / 2 + k (w (w.t) - th^2 t); [w]x t = (wy tz - wz ty, wz tx - wx tz, wx ty - wy tx)
    np.add(t - h * (W5[1:4] * t5[2:5] - W5[2:5] * t5[1:4]), kwt * w - kth * t, out=out[3:])
    out[:3] = w
    return out.T.copy()


def _se3_log_any(T: np.ndarray) -> np.ndarray:
    """:func:`se3_log` at any angles, half turns included (on (n, 3) blocks)."""
    n = len(T)
    out = np.empty((n, 6))
    if not n:
        return out
    G = np.ascontiguousarray(T, dtype=float).reshape(n, 16)[:, _LOG_IDX]
    th = np.arccos(np.minimum(np.maximum((G[:, 6] + G[:, 7] + G[:, 8] - 1.0) * 0.5, -1.0), 1.0))
    if th.max() > np.pi - 1e-4:  # near a half turn somewhere: so3_log's axis from R + R^T
        w = out[:, :3] = so3_log(T[:, :3, :3])
    else:
        s = np.sin(th)
        if th.min() < 1e-8:
            tiny = th < 1e-8
            s[tiny] = 1.0
            f = th / (2.0 * s)
            f[tiny] = 0.5
        else:
            f = th / (2.0 * s)
        w = out[:, :3] = f[:, None] * (G[:, :3] - G[:, 3:6])
    t = G[:, 9:]
    th2 = np.einsum("ni,ni->n", w, w)
    th = np.sqrt(th2)
    h = 0.5
    if th.min() < 1e-3:
        small = th < 1e-3
        ths = np.where(small, 1.0, th)
        k = (1.0 - 0.5 * ths / np.tan(0.5 * ths)) / (ths * ths)
        k[small] = (1.0 / 12.0 + th2 / 720.0)[small]
        tiny = th < 1e-10  # as GTSAM 4.2 (and main before): v = t there
        if tiny.any():
            h = np.where(tiny, 0.0, 0.5)[:, None]
            k[tiny] = 0.0
    else:
        k = (1.0 - 0.5 * th / np.tan(0.5 * th)) / th2
    Wt = ((w @ _SKEW9).reshape(n, 3, 3) @ t[:, :, None])[:, :, 0]
    out[:, 3:] = (t - h * Wt + k[:, None] * (w * np.einsum("ni,ni->n", w, t)[:, None]
                                              - th2[:, None] * t))
    return out


_EYE_ROWS: dict = {}


def _eye_rows(n: int) -> np.ndarray:
    """The flat identity as a read-only (n, 1, 9) array, memoised per n (np.broadcast_to
    costs more than the products around it)."""
    a = _EYE_ROWS.get(n)
    if a is None:
        a = _EYE_ROWS[n] = np.broadcast_to(_EYE9, (n, 1, 9))
    return a


def se3_log_derivative(xi: np.ndarray, scale: float = 1.0, left: bool = False) -> np.ndarray:
    """``H`` of ``gtsam.Pose3.Logmap(T, H)`` at ``xi = Logmap(T)``, stacked (n, 6) -> (n, 6, 6);
    its translation rows times ``scale``. ``left``: the left-tangent one instead,
    ``Jl^-1(xi) = H(-xi)`` (the signs of the skew terms below flip).

    ``H = [[Jw, 0], [-Jw Q Jw, Jw]]`` with GTSAM's ``Jw`` (SO(3) Logmap derivative) and ``Q``
    (``ComputeQforExpmapDerivative``), whose products of skew matrices are written with
    ``d = w.v``: ``Q = [p]x + c1 (v w^T + w v^T) + 2 c3 d w w^T - 2 d (c1 + c3 th^2) I``,
    ``p = -v / 2 + c1 d w + c2 (2 d w - th^2 v)``; ``Jw = (1 - a th^2) I + [w / 2]x + a w w^T``.
    Both are one product of per-row coefficients with the basis ``w w^T, v w^T + w v^T,
    [w]x, [v]x, I``."""
    n = len(xi)
    xi2 = xi.reshape(n, 2, 3)
    w = xi[:, :3]
    dots = (xi2 @ w[:, :, None]).reshape(n, 2)  # w.w, v.w
    th2, d = dots[:, 0], dots[:, 1]
    th = np.sqrt(th2)
    if n and th.min() < 1e-3:
        small = th < 1e-3
        ths = np.where(small, 1.0, th)
        s, c = np.sin(ths), np.cos(ths)
        a = 1.0 / (ths * ths) - (1.0 + c) / (2.0 * ths * s)
        a[small] = (1.0 / 12.0 + th2 / 720.0)[small]
        near = th <= 1e-5
        phi = np.where(near, 1.0, th)
        s, c = np.sin(phi), np.cos(phi)
    else:
        s, c = np.sin(th), np.cos(th)
        a = 1.0 / (th * th) - (1.0 + c) / (2.0 * th * s)
        near, phi = None, th
    p2 = phi * phi
    p3 = p2 * phi
    c1 = (phi - s) / p3
    c2 = (1.0 - p2 / 2.0 - c) / (p2 * p2)
    c3 = 0.5 * (c2 - 3.0 * (phi - s - p3 / 6.0) / (p3 * p2))
    if near is not None and near.any():
        c1[near], c2[near], c3[near] = 1.0 / 6.0, 1.0 / 24.0, 0.5 * (1.0 / 24.0 + 3.0 / 120.0)
    O = xi[:, :, None] @ w[:, None, :]  # (n, 6, 3): w w^T, v w^T
    vw = O[:, 3:]
    basis = np.concatenate([O[:, :3].reshape(n, 1, 9), (vw + vw.transpose(0, 2, 1)).reshape(n, 1, 9),
                            xi2 @ _SKEW9, _eye_rows(n)], axis=1)  # [w]x, [v]x, I
    sg = -1.0 if left else 1.0
    coef = np.zeros((n, 2, 5))
    coef[:, 0, 0] = a
    coef[:, 0, 2] = 0.5 * sg
    coef[:, 0, 4] = 1.0 - a * th2
    # Q times -scale (X = Jw (-scale Q) Jw)
    ms = -scale
    coef[:, 1, 0] = (2.0 * ms) * c3 * d
    coef[:, 1, 1] = ms * c1
    coef[:, 1, 2] = (ms * sg) * (c1 + 2.0 * c2) * d
    coef[:, 1, 3] = (-ms * sg) * (0.5 + c2 * th2)
    coef[:, 1, 4] = (-2.0 * ms) * d * (c1 + c3 * th2)
    M = (coef @ basis).reshape(n, 2, 3, 3)
    Jw = M[:, 0]
    J = np.zeros((n, 6, 6))
    J[:, :3, :3] = Jw
    J[:, 3:, 3:] = Jw * scale
    J[:, 3:, :3] = (Jw @ M[:, 1]) @ Jw
    return J


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """``gtsam.Pose3.Expmap`` of a stack (n, 6) -> (n, 4, 4)."""
    n = len(xi)
    w, v = xi[:, :3], xi[:, 3:]
    th2 = np.einsum("ni,ni->n", w, w)
    th = np.sqrt(th2)
    if n and th.min() < 1e-4:
        small = th < 1e-4
        ths = np.where(small, 1.0, th)
        s = np.sin(ths)
        A = s / ths
        B = (1.0 - np.cos(ths)) / (ths * ths)
        C = (ths - s) / (ths * ths * ths)
        A[small] = (1.0 - th2 / 6.0)[small]
        B[small] = (0.5 - th2 / 24.0)[small]
        C[small] = (1.0 / 6.0 - th2 / 120.0)[small]
    else:
        s = np.sin(th)
        A = s / th
        B = (1.0 - np.cos(th)) / th2
        C = (th - s) / (th2 * th)
    # R = I + A W + B W^2, t = v + (B W + C W^2) v; W = [w]x
    W = (w @ _SKEW9).reshape(n, 3, 3)
    W2 = W @ W
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = A[:, None, None] * W + B[:, None, None] * W2 + _EYE3
    T[:, :3, 3:] = (B[:, None, None] * W + C[:, None, None] * W2) @ v[:, :, None] + v[:, :, None]
    T[:, 3, 3] = 1.0
    return T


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
            maps = stack.memo["pose_fit"] = self._index_maps(stack)
        self._dense, self._jidx, self._hidx, self._gidx, self._unique = maps

    @staticmethod
    def _index_maps(stack):
        d1 = stack.dim + 1
        cols = stack.cols
        n, K = cols.shape
        # J^T J as a dense product when the variables are few against a residual's columns
        # (cheaper than adding up the n (K, K) products), else by column
        if d1 * d1 < 5 * K * K:
            rows = np.arange(6 * n).reshape(n, 1, 6)
            # no variable column twice in a chain: the dense Jacobian is a scatter, not a sum
            srt = np.sort(np.where(cols < stack.dim, cols, -1 - np.arange(K)), axis=1)
            unique = not (srt[:, 1:] == srt[:, :-1]).any()
            return True, (rows * d1 + cols[:, :, None]).ravel(), None, None, unique  # over Jt (n, K, 6)
        dim = stack.dim
        hidx = np.where((cols[:, :, None] < dim) & (cols[:, None, :] < dim),
                        cols[:, :, None] * dim + cols[:, None, :], dim * dim)
        return False, None, hidx.ravel(), cols.ravel(), False

    def pack(self, vals: dict):
        return self.stack.pack(vals)

    def unpack(self, x) -> dict:
        return self.stack.unpack(x)

    def _evaluate(self, x):
        """``(e (n, 6), state)`` at packed values ``x``: the chains evaluated behind
        ``Q^-1``, whose product is the residual's pose ``D = Q^-1 T``."""
        D, st = self.stack.evaluate(x, self.Qinv)
        xi = se3_log(D)
        return self.w * xi, (st, xi)

    def _jacobians(self, state, both: bool = True):
        """``(J^T, J)`` (n, K, 6), (n, 6, K), both C-ordered (``J`` None unless ``both``):
        ``J = W H(xi) Ad(D^-1) J_left = W Jl^-1(xi) J_left`` with ``Jl^-1(xi) = H(-xi)``, from
        the left-tangent Jacobians of ``D`` (no inverse of the products). Two products
        cost less than one and a transposed copy."""
        st, xi = state
        Jl = self.stack.jacobian(st, left=True)
        H = se3_log_derivative(xi, self.w[3], True)
        return Jl.transpose(0, 2, 1) @ H.transpose(0, 2, 1), (H @ Jl if both else None)

    def _jacobian(self, state):
        st, xi = state
        return se3_log_derivative(xi, self.w[3], True) @ self.stack.jacobian(st, left=True)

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
        one dense product."""
        return self._normal_t(e, np.ascontiguousarray(J.transpose(0, 2, 1)), J)[:2]

    def _normal_t(self, e, Jt, J=None):
        """:meth:`normal_equations` from ``J^T`` (n, K, 6) (and ``J``), C-ordered; and the
        dense Jacobian (6 n, dim) when made (few variables), else None."""
        d1 = self._d1
        if self._dense:
            if self._unique:  # (padding entries, all zero, may land on one another)
                Jd = np.zeros(6 * self.n * d1)
                Jd[self._jidx] = Jt.ravel()
            else:
                Jd = np.bincount(self._jidx, Jt.ravel(), minlength=6 * self.n * d1)
            Jd = Jd.reshape(-1, d1)[:, :-1]
            return Jd.T @ Jd, Jd.T @ e.ravel(), Jd
        if J is None:
            J = np.ascontiguousarray(Jt.transpose(0, 2, 1))  # contiguous: a faster product
        # pairs with a padding column go to a last, dropped entry: H is contiguous
        dim = self.dim
        H = np.bincount(self._hidx, (Jt @ J).ravel(), minlength=dim * dim + 1)[:-1].reshape(dim, dim)
        g = np.bincount(self._gidx, (Jt @ e[:, :, None]).ravel(), minlength=d1)
        return H, g[:-1], None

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
        return (P @ se3_exp(delta[:k].reshape(-1, 6)) if len(P) else P, S + delta[k:])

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
        diag = slice(None, None, self.dim + 1)
        for _ in range(max_iterations):
            if err <= 0:
                break
            Jt, J = self._jacobians(state, not self._dense)
            H, g, Jd = self._normal_t(e, Jt, J)
            d = np.minimum(np.maximum(H.diagonal(), 1e-6), 1e32)  # np.clip, faster
            new = None
            while lam < 1e5:
                A = H.copy()
                Ad = A.reshape(-1)[diag]  # a view of A's diagonal
                Ad += lam * d
                delta = _cho_solve(A, g, overwrite=True)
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

"""Pose-level residual of a chain against a measured ``camera_T_target`` (initialization).

``e = W Log(Q^-1 T)``, with ``W = diag(1, 1, 1, 1/L, 1/L, 1/L)`` so rotations [rad] and
translations [length / L] weigh alike.
"""

from __future__ import annotations

from functools import partial

import numpy as np

from .chain import chain_keys, evaluate_chain, inv_T_stack
from .values import read_value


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


def _skew(v: np.ndarray) -> np.ndarray:
    """Skew matrices of a stack of 3-vectors (n, 3) -> (n, 3, 3)."""
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return S


def _adjoint(T: np.ndarray) -> np.ndarray:
    """GTSAM Pose3 adjoints of a stack (n, 4, 4) -> (n, 6, 6)."""
    R = T[:, :3, :3]
    A = np.zeros((len(T), 6, 6))
    A[:, :3, :3] = R
    A[:, 3:, 3:] = R
    A[:, 3:, :3] = _skew(T[:, :3, 3]) @ R
    return A


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors of a stack of rotations (n, 3, 3)."""
    c = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(c)
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    s = np.sin(th)
    f = np.where(th < 1e-8, 0.5, th / (2.0 * np.where(s == 0, 1.0, s)))
    out = f[:, None] * w
    for i in np.flatnonzero(np.pi - th < 1e-4):  # near a half turn: axis from the symmetric part
        A = (R[i] + np.eye(3)) / 2.0
        k = int(np.argmax(np.diag(A)))
        a = A[:, k] / np.sqrt(max(A[k, k], 1e-300))
        out[i] = th[i] * a * (1.0 if a @ w[i] >= 0 else -1.0)
    return out


def se3_log(T: np.ndarray) -> np.ndarray:
    """``gtsam.Pose3.Logmap`` of a stack (n, 4, 4) -> (n, 6) ``[omega, v]``."""
    w = so3_log(T[:, :3, :3])
    t = T[:, :3, 3]
    th = np.linalg.norm(w, axis=1)
    big = th >= 1e-10
    ths = np.where(big, th, 1.0)
    W = _skew(w / ths[:, None])
    WT = np.einsum("nij,nj->ni", W, t)
    coef = np.where(big, 1.0 - ths / (2.0 * np.tan(0.5 * ths)), 0.0)
    u = t - np.where(big, 0.5 * th, 0.0)[:, None] * WT + coef[:, None] * np.einsum("nij,nj->ni", W, WT)
    return np.concatenate([w, u], axis=1)


def se3_log_derivative(xi: np.ndarray) -> np.ndarray:
    """``H`` of ``gtsam.Pose3.Logmap(T, H)`` at ``xi = Logmap(T)``, stacked (n, 6) -> (n, 6, 6)."""
    w, v = xi[:, :3], xi[:, 3:]
    th2 = np.einsum("ni,ni->n", w, w)
    th = np.sqrt(th2)
    W, V = _skew(w), _skew(v)
    W2 = W @ W
    small = th < 1e-3
    ths = np.where(small, 1.0, th)
    # SO(3): I + W / 2 + (1 / th^2 - (1 + cos) / (2 th sin)) W^2
    a = np.where(small, 1.0 / 12.0 + th2 / 720.0,
                 1.0 / ths**2 - (1.0 + np.cos(ths)) / (2.0 * ths * np.sin(ths)))
    Jw = np.eye(3) + 0.5 * W + a[:, None, None] * W2
    # GTSAM's ComputeQforExpmapDerivative
    near = th <= 1e-5
    phi = np.where(near, 1.0, th)
    s, c = np.sin(phi), np.cos(phi)
    c1 = np.where(near, 1.0 / 6.0, (phi - s) / phi**3)
    c2 = np.where(near, 1.0 / 24.0, (1.0 - phi**2 / 2.0 - c) / phi**4)
    c3 = np.where(near, 0.5 * (1.0 / 24.0 + 3.0 / 120.0),
                  0.5 * (c2 - 3.0 * (phi - s - phi**3 / 6.0) / phi**5))
    WV, VW, WVW = W @ V, V @ W, W @ V @ W
    Q = (-0.5 * V + c1[:, None, None] * (WV + VW - WVW)
         + c2[:, None, None] * (W @ WV + VW @ W - 3.0 * WVW)
         - c3[:, None, None] * (WVW @ W + W @ WVW))
    J = np.zeros((len(xi), 6, 6))
    J[:, :3, :3] = Jw
    J[:, 3:, 3:] = Jw
    J[:, 3:, :3] = -Jw @ Q @ Jw
    return J


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """``gtsam.Pose3.Expmap`` of a stack (n, 6) -> (n, 4, 4)."""
    w, v = xi[:, :3], xi[:, 3:]
    th2 = np.einsum("ni,ni->n", w, w)
    th = np.sqrt(th2)
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    A = np.where(small, 1.0 - th2 / 6.0, np.sin(ths) / ths)
    B = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    C = np.where(small, 1.0 / 6.0 - th2 / 120.0, (ths - np.sin(ths)) / ths**3)
    W = _skew(w)
    W2 = W @ W
    T = np.zeros((len(xi), 4, 4))
    T[:, :3, :3] = np.eye(3) + A[:, None, None] * W + B[:, None, None] * W2
    T[:, :3, 3] = np.einsum("nij,nj->ni", np.eye(3) + B[:, None, None] * W + C[:, None, None] * W2, v)
    T[:, 3, 3] = 1.0
    return T


def _joint_T(kind: str, axis: np.ndarray, theta: np.ndarray) -> np.ndarray:
    n = len(theta)
    T = np.zeros((n, 4, 4))
    T[:, 3, 3] = 1.0
    if kind == "revolute":
        K = _skew(axis)
        s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
        T[:, :3, :3] = np.eye(3) + s * K + (1.0 - c) * (K @ K)
    else:
        T[:, :3, :3] = np.eye(3)
        T[:, :3, 3] = theta[:, None] * axis
    return T


def _cho_solve(C: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(C C^T)^-1 b`` for a lower-triangular ``C``."""
    from scipy.linalg import solve_triangular

    y = solve_triangular(C, b, lower=True, check_finite=False)
    return solve_triangular(C.T, y, lower=False, check_finite=False)


class PoseFit:
    """The pose residuals of many chains (:func:`pose_residual`) evaluated together: the
    chains are grouped by their sequence of term kinds and each group is evaluated as a
    stack. ``fit`` is GTSAM's Levenberg-Marquardt (diagonal damping) on them, in numpy."""

    def __init__(self, chains: list, poses: list, L: float, kinds: dict):
        self.w = np.array([1, 1, 1, 1 / L, 1 / L, 1 / L])
        self.keys: list[int] = []
        use = []
        for terms, Q in zip(chains, poses, strict=True):
            ks = chain_keys(terms)
            if Q is None or not ks:
                continue
            use.append((terms, Q))
            self.keys += [k for k in ks if k not in self.keys]
        self.kinds = {k: kinds[k] for k in self.keys}
        self.pose_keys = [k for k in self.keys if kinds[k] == "pose"]
        self.scalar_keys = [k for k in self.keys if kinds[k] != "pose"]
        pidx = {k: i for i, k in enumerate(self.pose_keys)}
        sidx = {k: i for i, k in enumerate(self.scalar_keys)}
        self.dim = 6 * len(self.pose_keys) + len(self.scalar_keys)
        self.n = len(use)
        col = {k: 6 * i for k, i in pidx.items()}
        col.update({k: 6 * len(pidx) + i for k, i in sidx.items()})
        groups: dict = {}
        for i, (terms, _) in enumerate(use):
            sig = tuple((t.kind, t.inverse, t.key is None, t.scale_key is None) for t in terms)
            groups.setdefault(sig, []).append(i)
        self.groups = []
        for sig, members in groups.items():
            Qinv = inv_T_stack(np.array([use[i][1] for i in members], float))
            specs = []
            for j, (kind, inverse, no_key, no_scale) in enumerate(sig):
                ts = [use[i][0][j] for i in members]
                sp = {"kind": kind, "inverse": inverse}
                if kind == "const":
                    sp["M"] = np.array([t.const for t in ts], float)
                elif kind == "pose":
                    sp["idx"] = np.array([pidx[t.key] for t in ts])
                    sp["col"] = np.array([col[t.key] for t in ts])
                else:
                    sp["axis"] = np.array([t.axis for t in ts], float)
                    sp["axis0"] = sp["axis"][0] if np.all(sp["axis"] == sp["axis"][0]) else None
                    sp["g"] = np.zeros((len(ts), 6))  # joint_twist per member
                    if kind == "revolute":
                        sp["g"][:, :3] = sp["axis"]
                    else:
                        sp["g"][:, 3:] = sp["axis"]
                    sp["offset"] = np.array([t.offset for t in ts], float)
                    sp["q"] = None if no_key else np.array([sidx[t.key] for t in ts])
                    sp["qcol"] = None if no_key else np.array([col[t.key] for t in ts])
                    sp["value"] = np.array([t.value for t in ts], float)
                    sp["s"] = None if no_scale else np.array([sidx[t.scale_key] for t in ts])
                    sp["scol"] = None if no_scale else np.array([col[t.scale_key] for t in ts])
                specs.append(sp)
            self.groups.append((np.array(members), Qinv, specs))
        self.order = (np.concatenate([g[0] for g in self.groups]) if self.groups
                      else np.zeros(0, int))

    def pack(self, vals: dict):
        P = np.array([vals[k] for k in self.pose_keys], float).reshape(-1, 4, 4)
        S = np.array([vals[k] for k in self.scalar_keys], float)
        return P, S

    def unpack(self, x) -> dict:
        P, S = x
        out = {k: P[i].copy() for i, k in enumerate(self.pose_keys)}
        out.update({k: float(S[i]) for i, k in enumerate(self.scalar_keys)})
        return out

    def residuals(self, x, want_jac: bool = False):
        """``(e (n, 6), J)`` at packed values ``x``; ``J`` (None unless ``want_jac``) is per
        group ``(rows, Jc (m, 6, c), cols (m, c))``: the Jacobian of those residual rows
        over the columns ``cols`` of the variable vector (repeated columns add up)."""
        P, S = x
        state, rel = [], []  # per group: (suffix products, joint values); Q^-1 T
        for _rows, Qinv, specs in self.groups:
            Ms, joint = [], []
            for sp in specs:
                kind = sp["kind"]
                if kind == "const":
                    M = sp["M"]
                elif kind == "pose":
                    M = P[sp["idx"]]
                else:
                    q = S[sp["q"]] if sp["q"] is not None else sp["value"]
                    s = S[sp["s"]] if sp["s"] is not None else 1.0
                    th = s * q + sp["offset"]
                    if sp["axis0"] is not None:
                        M = _joint_T(kind, sp["axis0"], th)
                    else:
                        M = np.array([_joint_T(kind, a, np.array([t]))[0]
                                      for a, t in zip(sp["axis"], th, strict=True)])
                    joint.append((q, s))
                if sp["inverse"]:
                    M = inv_T_stack(M)
                Ms.append(M)
            m = len(Ms)
            suf = [None] * (m + 1)  # suf[j] = M_j ... M_{m-1}; None: the identity
            for j in range(m - 1, -1, -1):
                suf[j] = Ms[j] if suf[j + 1] is None else Ms[j] @ suf[j + 1]
            rel.append(Qinv @ suf[0])
            state.append((suf, joint))
        xi = np.empty((self.n, 6))
        xi[self.order] = se3_log(np.concatenate(rel))  # all groups at once
        e = self.w * xi
        if not want_jac:
            return e, None
        Hall = self.w[:, None] * se3_log_derivative(xi)
        J = []
        for (rows, _Qinv, specs), (suf, joint) in zip(self.groups, state, strict=True):
            Hl = Hall[rows]
            blocks, cols = [], []
            jq = 0
            for j, sp in enumerate(specs):
                kind = sp["kind"]
                if kind == "const":
                    continue
                # right tangent of the chain per unit tangent of the term's variable
                if sp["inverse"]:
                    D = -(Hl @ _adjoint(inv_T_stack(suf[j])))
                else:
                    D = Hl @ _adjoint(inv_T_stack(suf[j + 1])) if suf[j + 1] is not None else Hl
                if kind == "pose":
                    blocks.append(D)
                    cols.append(sp["col"][:, None] + np.arange(6))
                    continue
                dg = np.einsum("nij,nj->ni", D, sp["g"])[:, :, None]
                q, s = joint[jq]
                jq += 1
                if sp["qcol"] is not None:
                    blocks.append(dg * (s[:, None, None] if np.ndim(s) else s))
                    cols.append(sp["qcol"][:, None])
                if sp["scol"] is not None:
                    blocks.append(dg * q[:, None, None])
                    cols.append(sp["scol"][:, None])
            J.append((rows, np.concatenate(blocks, axis=2), np.concatenate(cols, axis=1)))
        return e, J

    def dense(self, J) -> np.ndarray:
        """The Jacobian of :meth:`residuals` as one (n, 6, dim) array."""
        out = np.zeros((self.n, 6, self.dim))
        for rows, Jc, cols in J:
            for c in range(cols.shape[1]):
                out[rows, :, cols[:, c]] += Jc[:, :, c]
        return out

    def normal_equations(self, e, J):
        """``(J^T J, J^T e)`` from the per-group blocks (no dense Jacobian: small products
        only, which a multi-threaded BLAS does not spread over threads)."""
        d = self.dim
        H = np.zeros(d * d)
        g = np.zeros(d)
        for rows, Jc, cols in J:
            Hc = np.einsum("nki,nkj->nij", Jc, Jc)
            H += np.bincount((cols[:, :, None] * d + cols[:, None, :]).ravel(), Hc.ravel(),
                             minlength=d * d)
            g += np.bincount(cols.ravel(), np.einsum("nki,nk->ni", Jc, e[rows]).ravel(),
                             minlength=d)
        return H.reshape(d, d), g

    def linear_residuals(self, e, J, delta) -> np.ndarray:
        """``e + J delta``."""
        r = e.copy()
        for rows, Jc, cols in J:
            r[rows] += np.einsum("nki,ni->nk", Jc, delta[cols])
        return r

    def retract(self, x, delta: np.ndarray):
        P, S = x
        k = 6 * len(P)
        return (P @ se3_exp(delta[:k].reshape(-1, 6)) if len(P) else P, S + delta[k:])

    def error(self, x) -> float:
        e, _ = self.residuals(x)
        return 0.5 * float(np.sum(e * e))

    def fit(self, vals: dict, max_iterations: int = 20, relative_tol: float = 1e-3,
            absolute_tol: float = 1e-5) -> dict:
        """GTSAM's Levenberg-Marquardt with diagonal damping (its default lambda schedule:
        1e-5 initial, x10 / /10, up to 1e5; model fidelity > 1e-3 accepts a step) from
        ``vals``; returns the fitted values of the chains' variables."""
        x = self.pack(vals)
        e, J = self.residuals(x, True)
        err = 0.5 * float(np.sum(e * e))
        lam = 1e-5
        for _ in range(max_iterations):
            if err <= 0:
                break
            H, g = self.normal_equations(e, J)
            d = np.clip(np.diag(H), 1e-6, 1e32)
            new = None
            while lam < 1e5:
                try:  # Cholesky, as GTSAM (and np.linalg.solve is slow multi-threaded)
                    C = np.linalg.cholesky(H + lam * np.diag(d))
                except np.linalg.LinAlgError:
                    lam *= 10.0
                    continue
                delta = -_cho_solve(C, g)
                r = self.linear_residuals(e, J, delta)
                lin_change = err - 0.5 * float(np.sum(r * r))
                if lin_change >= 0:
                    xn = self.retract(x, delta)
                    en, _ = self.residuals(xn)
                    errn = 0.5 * float(np.sum(en * en))
                    fidelity_ok = (err - errn) / lin_change > 1e-3 if lin_change > 1e-16 * err else True
                    if fidelity_ok and np.isfinite(errn):
                        new = (xn, errn)
                        lam /= 10.0
                        break
                lam *= 10.0
            if new is None:
                break
            prev = err
            x, err = new
            dec = prev - err
            if dec <= absolute_tol or dec / prev <= relative_tol:
                break
            e, J = self.residuals(x, True)
        return self.unpack(x)

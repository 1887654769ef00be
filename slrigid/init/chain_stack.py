"""Initialiser layer: the batched chain evaluator, every observation's ``camera_T_target``
(and Jacobians) at once, for the kinematic estimation and the pose-level fit."""

from __future__ import annotations

from itertools import chain as _itertools_chain

import numpy as np

from ..geometry import SKEW9, inv_T_stack, skew_stack

_EYE4 = np.eye(4)
_POOL_I, _POOL_C, _POOL_P, _POOL_PI, _POOL_G, _POOL_GI = range(6)


class ChainStack:
    """``camera_T_target`` of many chains (lists of :class:`Term`) evaluated together, with
    the Jacobians of :func:`evaluate_chain` (right tangent).

    Every chain is padded with identities to the longest one's length ``m``. At position
    ``j`` each chain's term matrix is taken (one gather) from a pool ``[I, constants, poses,
    pose inverses, joint matrices, their inverses]`` rebuilt per evaluation, and the
    products are formed left to right as in :func:`evaluate_chain`: an evaluation is ``m``
    gathers and ``m - 1`` batched 4x4 products whatever the chains' structures.

    Variables are packed as ``x = (P, S)``: ``P`` (V, 4, 4) the poses of :attr:`pose_keys`,
    ``S`` (nS,) the scalars of :attr:`scalar_keys` (both in order of first appearance over
    the chains, as :func:`chain_keys`). The tangent vector of ``x`` (:attr:`dim`) is
    ``[xi of each pose (6 each), each scalar]``.

    The Jacobian of chain ``i`` is given over its *slots* (its variable terms, padded to
    the same number per chain): ``J`` (n, 6, K), the right tangent of ``T_i`` per unit of
    the variable-vector entries ``cols`` (n, K); padding columns are the index ``dim`` and
    hold zeros; a repeated column adds up.
    """

    def __init__(self, chains: list):
        self.chains = chains
        self.memo: dict = {}  # users' derived data of the stack (e.g. PoseFit's index maps)
        n = self.n = len(chains)
        m = self.m = max(map(len, chains), default=0)
        pkeys, pidx = [], {}
        skeys, sidx = [], {}
        joints = []  # joint Term objects
        # each position: 8 * (index inside its pool part) + the part (_POOL_*); the terms
        # (chains share them) coded once each, in order of first appearance
        flat = list(_itertools_chain.from_iterable(chains))
        ids = list(map(id, flat))
        tcode: dict = {}  # id(term) -> its code
        cterms, carrays = [], []  # the constant terms, their matrices
        for i, t in dict(zip(ids, flat, strict=True)).items():
            kind = t.kind
            if kind == "const":
                cterms.append(i)
                carrays.append(t.const)
            elif kind == "pose":
                k = pidx.get(t.key)
                if k is None:
                    k = pidx[t.key] = len(pkeys)
                    pkeys.append(t.key)
                tcode[i] = 8 * k + (_POOL_PI if t.inverse else _POOL_P)
            else:
                for key in (t.key, t.scale_key):
                    if key is not None and key not in sidx:
                        sidx[key] = len(skeys)
                        skeys.append(key)
                tcode[i] = 8 * len(joints) + (_POOL_GI if t.inverse else _POOL_G)
                joints.append(t)
        # the constants: one pool entry per matrix (terms may share one), in order of first
        # appearance
        aids = list(map(id, carrays))
        cid = dict.fromkeys(aids)
        if len(cid) == len(aids):  # all distinct
            consts = carrays
            tcode.update(zip(cterms, range(_POOL_C, 8 * len(aids), 8), strict=True))
        else:
            for j, a in enumerate(aids):
                if cid[a] is None:
                    cid[a] = j  # the first term of the matrix
            consts = [carrays[j] for j in cid.values()]
            for k, a in enumerate(cid):
                cid[a] = k  # its pool entry
            tcode.update(zip(cterms, [8 * cid[a] + _POOL_C for a in aids], strict=True))
        self.pose_keys, self.scalar_keys = pkeys, skeys
        V, nS, nj = len(pkeys), len(skeys), len(joints)
        dim = self.dim = 6 * V + nS
        self._head = np.concatenate([_EYE4] + consts).reshape(-1, 4, 4)  # [I, constants]
        flat_code = np.array(list(map(tcode.__getitem__, ids)), np.int64)
        if len(flat_code) == n * m:  # no padding
            code = flat_code.reshape(n, m)
        else:  # padded with the identity (_POOL_I = 0)
            code = np.zeros((n, m), np.int64)
            code[np.arange(m) < np.array(list(map(len, chains)))[:, None]] = flat_code
        part, local = code & 7, code >> 3
        nc = len(consts)
        offset = np.array([0, 1, 1 + nc, 1 + nc + V, 1 + nc + 2 * V, 1 + nc + 2 * V + nj])  # cumsum
        self._pos = np.ascontiguousarray((offset[part] + local).T)  # (m, n)
        # joints: theta = s * q + offset, q = S[jq] or the known value, s = S[js] or 1
        self._nj = nj
        jq = np.array([sidx.get(t.key, -1) for t in joints], np.int64)
        js = np.array([sidx.get(t.scale_key, -1) for t in joints], np.int64)
        if nj:
            self._jq, self._js = jq, js
            self._jval = np.array([t.value for t in joints], float)
            self._joff = np.array([t.offset for t in joints], float)
            axis = np.array([t.axis for t in joints], float).reshape(nj, 3)
            rev = np.array([t.kind == "revolute" for t in joints])
            K = skew_stack(axis)
            self._jrev = rev
            self._jK, self._jKK = K[rev], (K @ K)[rev]
            self._jaxis = axis[~rev]
            g = np.zeros((nj, 6))
            g[rev, :3] = axis[rev]
            g[~rev, 3:] = axis[~rev]
            self._jg = g
        # slots, the variable terms of each chain in order: sp pose slots, then sj joint
        # slots (padding: the identity, sign 0, columns dim)
        is_p = (part == _POOL_P) | (part == _POOL_PI)
        n_p = is_p.sum(axis=1)
        if nj:
            jvar = np.zeros(nj + 1, bool)
            jvar[:nj] = (jq >= 0) | (js >= 0)
            is_j = ((part == _POOL_G) | (part == _POOL_GI)) & jvar[np.where(part >= _POOL_G, local, nj)]
            n_j = is_j.sum(axis=1)
            self.n_vars = n_p + n_j
            sj = int(n_j.max(initial=0))
        else:  # no joint: no joint slot
            is_j, sj = None, 0
            self.n_vars = n_p
        sp = int(n_p.max(initial=0))
        self._sp, self._sj = sp, sj
        rows = np.arange(n)[:, None]
        slot_parts = []
        for mask, k in ((is_p, sp), (is_j, sj)):
            if not k:  # no slot of the kind: the same empty arrays, without the work
                none = np.zeros((n, 0), np.int64)
                slot_parts.append((none, np.zeros((n, 0)), np.zeros((n, 0), bool), none))
                continue
            j = np.argsort(~mask, axis=1, kind="stable")[:, :k]  # the slots' positions
            ok = mask[rows, j]
            pj = part[rows, j]
            inv = (pj == _POOL_PI) | (pj == _POOL_GI)
            sel = np.where(ok, np.where(inv, j, j + 1) * n + rows, 0)
            sign = np.where(ok, np.where(inv, -1.0, 1.0), 0.0)
            slot_parts.append((sel, sign, ok, local[rows, j]))
        (psel, psign, pok, pl), (jsel, jsign, jok, jl) = slot_parts
        pc = np.where(pok[:, :, None], 6 * pl[:, :, None] + np.arange(6), dim).reshape(n, 6 * sp)
        if not sj:  # pose slots only
            self._sel, self._sign = psel.ravel(), psign.ravel()
            self._jsl = jl
            self._has_q, self._has_s = np.zeros((n, 0), bool), np.zeros((n, 0), bool)
            self.cols = pc
        else:
            self._sel = np.concatenate([psel, jsel], axis=1).ravel()
            self._sign = np.concatenate([psign, jsign], axis=1).ravel()
            jl = np.where(jok, jl, 0)
            self._jsl = jl
            qc = np.where(jok & (jq[jl] >= 0), 6 * V + jq[jl], dim) if nj else jl
            sc = np.where(jok & (js[jl] >= 0), 6 * V + js[jl], dim) if nj else jl
            self._has_q, self._has_s = qc < dim, sc < dim
            self.cols = np.concatenate([pc, np.stack([qc, sc], axis=2).reshape(n, 2 * sj)], axis=1)
        self._slot_chain = np.repeat(np.arange(n), sp + sj)

    # ------------------------------------------------------------------ values
    def pack(self, vals: dict):
        P = np.array([vals[k] for k in self.pose_keys], float).reshape(-1, 4, 4)
        S = np.array([vals[k] for k in self.scalar_keys], float)
        return P, S

    def unpack(self, x) -> dict:
        P, S = x
        out = dict(zip(self.pose_keys, np.array(P, float).reshape(-1, 4, 4), strict=True))  # one copy
        out.update(zip(self.scalar_keys, np.asarray(S, float).tolist(), strict=True))
        return out

    def _joint_values(self, S):
        """``(q, s)`` of every joint."""
        q, s = self._jval.copy(), np.ones(self._nj)
        m = self._jq >= 0
        q[m] = S[self._jq[m]]
        m = self._js >= 0
        s[m] = S[self._js[m]]
        return q, s

    def _pool(self, P, S) -> tuple:
        parts = [self._head]
        if len(P):
            parts += [P, inv_T_stack(P)]
        q = s = None
        if self._nj:
            q, s = self._joint_values(S)
            th = s * q + self._joff
            G = np.zeros((self._nj, 4, 4))
            G[:, 3, 3] = 1.0
            rev = self._jrev
            c = th[rev][:, None, None]
            G[rev, :3, :3] = np.eye(3) + np.sin(c) * self._jK + (1.0 - np.cos(c)) * self._jKK
            G[~rev, :3, :3] = np.eye(3)
            G[~rev, :3, 3] = th[~rev][:, None] * self._jaxis
            parts += [G, inv_T_stack(G)]
        return (np.concatenate(parts) if len(parts) > 1 else parts[0]), q, s

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, x, left: np.ndarray | None = None):
        """``(T (n, 4, 4), state)``: every chain's ``camera_T_target`` at ``x``; ``state``
        for :meth:`jacobian`. ``left`` (n, 4, 4): a constant put before each chain's
        product (``T = left_i M_1 ... M_m``; the right tangent of ``T`` is the chain's)."""
        F, q, s = self._pool(*x)
        n, m = self.n, self.m
        pre = np.empty((m + 1, n, 4, 4))  # pre[j] = M_0 ... M_{j-1}
        pre[0] = _EYE4 if left is None else left
        if m:
            pos = self._pos
            if left is None:
                pre[1] = F[pos[0]]
            else:
                np.matmul(pre[0], F[pos[0]], out=pre[1])
            for j in range(1, m):
                np.matmul(pre[j], F[pos[j]], out=pre[j + 1])
        return pre[m], (pre, q, s)

    def jacobian(self, state, left: bool = False) -> np.ndarray:
        """``J`` (n, 6, K) over :attr:`cols` (see the class text) from an evaluation's state;
        ``left``: of the left tangent, ``T(delta) = Exp(tau) T``, instead."""
        pre, q, s = state
        n, sp, sj = self.n, self._sp, self._sj
        if sp + sj == 0:
            return np.zeros((n, 6, 0))
        # term j of a chain moves T = A M_j B by Exp(Ad(A M_j) tau) T = T Exp(Ad(B^-1) tau),
        # B^-1 = T^-1 A M_j; an inverted term by -Ad(A) tau, B^-1 = T^-1 A
        P = pre.reshape(-1, 4, 4)[self._sel]
        if not left:
            P = inv_T_stack(pre[-1])[self._slot_chain] @ P
        P = P.reshape(n, sp + sj, 4, 4)
        # Ad(P) sign = [[R', 0], [[t]x R', R']], R' = sign R; pose slots written directly in
        # J's layout (n, 6, slot, 6)
        R = P[:, :, :3, :3] * self._sign.reshape(n, sp + sj, 1, 1)
        SR = (P[:, :, :3, 3] @ SKEW9).reshape(n, sp + sj, 3, 3) @ R
        J = np.zeros((n, 6, 6 * sp + 2 * sj))
        if sp:
            Jp = J[:, :, :6 * sp].reshape(n, 6, sp, 6)
            Rp = R[:, :sp].transpose(0, 2, 1, 3)
            Jp[:, :3, :, :3] = Rp
            Jp[:, 3:, :, 3:] = Rp
            Jp[:, 3:, :, :3] = SR[:, :sp].transpose(0, 2, 1, 3)
        if sj:
            jl = self._jsl
            A = np.zeros((n, sj, 6, 6))
            A[:, :, :3, :3] = A[:, :, 3:, 3:] = R[:, sp:]
            A[:, :, 3:, :3] = SR[:, sp:]
            dg = A @ self._jg[jl][..., None]  # (n, sj, 6, 1): per unit theta
            Jj = J[:, :, 6 * sp:].reshape(n, 6, sj, 2)
            Jj[..., 0] = (dg[..., 0] * np.where(self._has_q, s[jl], 0.0)[:, :, None]).transpose(0, 2, 1)
            Jj[..., 1] = (dg[..., 0] * np.where(self._has_s, q[jl], 0.0)[:, :, None]).transpose(0, 2, 1)
        return J

    def dense(self, J: np.ndarray) -> np.ndarray:
        """``J`` of :meth:`jacobian` as one (n, 6, dim) array."""
        out = np.zeros((self.n, 6, self.dim + 1))
        for c in range(self.cols.shape[1]):
            np.add.at(out, (np.arange(self.n), slice(None), self.cols[:, c]), J[:, :, c])
        return out[:, :, :self.dim]


def chain_stack(problem) -> ChainStack:
    """The chains of all observations of ``problem`` (``refs`` order) as one ``ChainStack``
    (batched evaluation); memoised with the problem's chains."""
    memo = problem._chains
    st = memo.get("stack")  # add_variable clears it with the chains
    if st is not None and st.n == len(problem.refs):
        return st
    chains = [problem._chain(r) for r in problem.refs]
    st = memo["stack"] = ChainStack(chains)
    return st


def view_poses(problem, values: dict) -> list[np.ndarray]:
    """``camera_T_target`` of every observation (``problem.refs`` order) at ``values``."""
    st = chain_stack(problem)
    T, _ = st.evaluate(st.pack(values))
    return list(T)

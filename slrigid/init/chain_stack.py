"""Initialiser layer: the batched chain evaluator, every observation's ``camera_T_target``
(and Jacobians) at once, for the kinematic estimation and the pose-level fit."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..geometry import adjoint_stack, inv_T_stack, rot_axis_angle_stack

_EYE4 = np.eye(4)

#: the parts of an evaluation's pool of term matrices, in their order in the pool: the
#: identity (padding), the constants, the poses, their inverses, the joint matrices, theirs
POOL_PARTS = ("identity", "const", "pose", "pose_inv", "joint", "joint_inv")


class PoolRef(NamedTuple):
    """Where a term's matrix is in the pool: its part (one of :data:`POOL_PARTS`) and its
    index inside the part, ``item`` (the constant, the pose variable or the joint term)."""

    part: str
    item: int


_PADDING = PoolRef("identity", 0)
_POSE_PARTS, _JOINT_PARTS = ("pose", "pose_inv"), ("joint", "joint_inv")


class _Slot(NamedTuple):
    """A variable term of one chain: its position in the chain, its pose or joint index
    (``item``), and whether it is used inverted."""

    position: int
    item: int
    inverse: bool


class _Terms:
    """The distinct terms of many chains (shared terms counted once), each given its
    :class:`PoolRef`, and the variables they use, all in order of first appearance."""

    def __init__(self, chains: list):
        self.pose_keys: list = []
        self.scalar_keys: list = []
        self.consts: list = []  # distinct constant matrices (terms may share one)
        self.joints: list = []  # the joint terms
        self.ref: dict = {}  # id(term) -> PoolRef
        pose_index: dict = {}
        self.scalar_index: dict = {}
        const_index: dict = {}  # id(matrix) -> its index
        distinct = {id(t): t for chain in chains for t in chain}  # in order of first appearance
        for t in distinct.values():
            if t.kind == "const":
                k = const_index.setdefault(id(t.const), len(self.consts))
                if k == len(self.consts):
                    self.consts.append(t.const)
                self.ref[id(t)] = PoolRef("const", k)
            elif t.kind == "pose":
                k = pose_index.setdefault(t.key, len(self.pose_keys))
                if k == len(self.pose_keys):
                    self.pose_keys.append(t.key)
                self.ref[id(t)] = PoolRef("pose_inv" if t.inverse else "pose", k)
            else:
                for key in (t.key, t.scale_key):
                    if key is not None and key not in self.scalar_index:
                        self.scalar_index[key] = len(self.scalar_keys)
                        self.scalar_keys.append(key)
                self.ref[id(t)] = PoolRef("joint_inv" if t.inverse else "joint", len(self.joints))
                self.joints.append(t)

    def part_starts(self) -> dict:
        """The index in the pool of each part's first matrix."""
        sizes = {"identity": 1, "const": len(self.consts), "pose": len(self.pose_keys),
                 "pose_inv": len(self.pose_keys), "joint": len(self.joints),
                 "joint_inv": len(self.joints)}
        starts, at = {}, 0
        for part in POOL_PARTS:
            starts[part] = at
            at += sizes[part]
        return starts


def _pad(rows: list, width: int, fill) -> list:
    """Each row (a list) padded with ``fill`` to ``width``."""
    return [r + [fill] * (width - len(r)) for r in rows]


class ChainStack:
    """``camera_T_target`` of many chains (lists of :class:`Term`) evaluated together, with
    the Jacobians of :func:`evaluate_chain` (right tangent).

    Every chain is padded with identities to the longest one's length ``m``. At position
    ``j`` each chain's term matrix is taken (one gather) from a pool ``[I, constants, poses,
    pose inverses, joint matrices, their inverses]`` (:data:`POOL_PARTS`) rebuilt per
    evaluation, and the products are formed left to right as in :func:`evaluate_chain`: an
    evaluation is ``m`` gathers and ``m - 1`` batched 4x4 products whatever the chains'
    structures.

    Variables are packed as ``x = (P, S)``: ``P`` (V, 4, 4) the poses of :attr:`pose_keys`,
    ``S`` (nS,) the scalars of :attr:`scalar_keys` (both in order of first appearance over
    the chains, as :func:`chain_keys`). The tangent vector of ``x`` (:attr:`dim`) is
    ``[xi of each pose (6 each), each scalar]``.

    The Jacobian of chain ``i`` is given over its *slots* (its variable terms, padded to
    the same number per chain): ``J`` (n, 6, K), the right tangent of ``T_i`` per unit of
    the variable-vector entries ``cols`` (n, K); padding columns are the index ``dim`` and
    hold zeros; a repeated column adds up. The slots are the pose terms of the chain (``sp``
    at most, 6 columns each), then its joint terms of unknown value or scale (``sj`` at
    most, 2 columns each: per unit of the value, per unit of the scale).
    """

    def __init__(self, chains: list):
        self.chains = chains
        self.memo: dict = {}  # users' derived data of the stack (e.g. PoseFit's index maps)
        n = self.n = len(chains)
        m = self.m = max(map(len, chains), default=0)
        terms = _Terms(chains)
        self.pose_keys, self.scalar_keys = terms.pose_keys, terms.scalar_keys
        V = len(terms.pose_keys)
        dim = self.dim = 6 * V + len(terms.scalar_keys)
        self._head = np.concatenate([_EYE4] + terms.consts).reshape(-1, 4, 4)  # [I, constants]
        refs = _pad([[terms.ref[id(t)] for t in c] for c in chains], m, _PADDING)  # (n, m)
        start = terms.part_starts()
        self._pos = np.array([[start[r.part] + r.item for r in row] for row in refs],
                             np.int64).reshape(n, m).T.copy()  # (m, n): pool index per position
        self._set_joints(terms)
        self._set_slots(refs, terms, V, dim)

    def _set_joints(self, terms: _Terms) -> None:
        """The joint terms as arrays: ``theta = s * q + offset``, ``q = S[jq]`` (``jq`` -1:
        the known value), ``s = S[js]`` (``js`` -1: scale 1); revolute or prismatic, axis."""
        joints = terms.joints
        nj = self._nj = len(joints)
        self._jq = np.array([terms.scalar_index.get(t.key, -1) for t in joints], np.int64)
        self._js = np.array([terms.scalar_index.get(t.scale_key, -1) for t in joints], np.int64)
        if not nj:
            return
        self._jval = np.array([t.value for t in joints], float)
        self._joff = np.array([t.offset for t in joints], float)
        axis = np.array([t.axis for t in joints], float).reshape(nj, 3)
        rev = self._jrev = np.array([t.kind == "revolute" for t in joints])
        self._jaxis = axis
        g = np.zeros((nj, 6))  # the joint's twist per unit theta (chain.joint_twist)
        g[rev, :3] = axis[rev]
        g[~rev, 3:] = axis[~rev]
        self._jg = g

    def _set_slots(self, refs: list, terms: _Terms, V: int, dim: int) -> None:
        """Each chain's slots: the prefix products their Jacobians start from, signs, the
        joint of each joint slot, and the variable-vector columns (see the class text)."""
        joints = terms.joints
        variable = [t.key is not None or t.scale_key is not None for t in joints]
        pose_slots = [[_Slot(j, r.item, r.part == "pose_inv") for j, r in enumerate(row)
                       if r.part in _POSE_PARTS] for row in refs]
        joint_slots = [[_Slot(j, r.item, r.part == "joint_inv") for j, r in enumerate(row)
                        if r.part in _JOINT_PARTS and variable[r.item]] for row in refs]
        self.n_vars = np.array([len(p) + len(q) for p, q in zip(pose_slots, joint_slots, strict=True)],
                               np.int64).reshape(-1)
        sp = self._sp = max(map(len, pose_slots), default=0)
        sj = self._sj = max(map(len, joint_slots), default=0)
        slots = [p + q for p, q in zip(_pad(pose_slots, sp, None), _pad(joint_slots, sj, None), strict=True)]
        n = self.n
        # the term of slot j moves T = A M_j B: by Ad(A M_j) (left tangent) when used as is,
        # by -Ad(A) when inverted; A M_j (or A) is the prefix product pre[position (+ 1)]
        self._prefix = np.array([[0 if s is None else s.position + (not s.inverse) for s in row]
                                 for row in slots], np.int64).reshape(n, sp + sj)
        self._sign = np.array([[0.0 if s is None else (-1.0 if s.inverse else 1.0) for s in row]
                               for row in slots]).reshape(n, sp + sj)
        self._jsl = np.array([[0 if s is None else s.item for s in row[sp:]] for row in slots],
                             np.int64).reshape(n, sj)  # the joint of each joint slot

        def column(key) -> int:
            return dim if key is None else 6 * V + terms.scalar_index[key]

        pose_cols = [[dim] * 6 if s is None else list(range(6 * s.item, 6 * s.item + 6))
                     for row in slots for s in row[:sp]]
        joint_cols = [[dim, dim] if s is None else [column(joints[s.item].key),
                                                    column(joints[s.item].scale_key)]
                      for row in slots for s in row[sp:]]
        self.cols = np.concatenate([np.array(pose_cols, np.int64).reshape(n, 6 * sp),
                                    np.array(joint_cols, np.int64).reshape(n, 2 * sj)], axis=1)
        jc = self.cols[:, 6 * sp:].reshape(n, sj, 2)
        self._has_q, self._has_s = jc[:, :, 0] < dim, jc[:, :, 1] < dim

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

    def _joint_matrices(self, th: np.ndarray) -> np.ndarray:
        """The joint matrices (nj, 4, 4) at motions ``th``: rotations about, or translations
        along, the joints' axes."""
        rev = self._jrev
        G = np.zeros((self._nj, 4, 4))
        G[:, 3, 3] = 1.0
        G[rev, :3, :3] = rot_axis_angle_stack(self._jaxis[rev], th[rev])
        G[~rev, :3, :3] = np.eye(3)
        G[~rev, :3, 3] = th[~rev][:, None] * self._jaxis[~rev]
        return G

    def _pool(self, P, S) -> tuple:
        """The pool of term matrices (in :data:`POOL_PARTS` order) at ``x = (P, S)``, and
        the joints' ``(q, s)``."""
        parts = [self._head]
        if len(P):
            parts += [P, inv_T_stack(P)]
        q = s = None
        if self._nj:
            q, s = self._joint_values(S)
            G = self._joint_matrices(s * q + self._joff)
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
        P = pre[self._prefix, np.arange(n)[:, None]]  # (n, slots, 4, 4)
        if not left:
            P = inv_T_stack(pre[-1])[:, None] @ P
        D = adjoint_stack(P.reshape(-1, 4, 4)).reshape(n, sp + sj, 6, 6) * self._sign[:, :, None, None]
        # the pose slots: their 6 columns each in order, (n, 6, sp, 6) -> (n, 6, 6 sp)
        Jp = D[:, :sp].transpose(0, 2, 1, 3).reshape(n, 6, 6 * sp)
        if not sj:
            return Jp
        # the joint slots: per unit theta D g, per unit of the value times s, of the scale q
        jl = self._jsl
        dg = (D[:, sp:] @ self._jg[jl][..., None])[..., 0]  # (n, sj, 6)
        per_q = dg * np.where(self._has_q, s[jl], 0.0)[:, :, None]
        per_s = dg * np.where(self._has_s, q[jl], 0.0)[:, :, None]
        Jj = np.stack([per_q, per_s], axis=3).transpose(0, 2, 1, 3).reshape(n, 6, 2 * sj)
        return np.concatenate([Jp, Jj], axis=2)

    def dense(self, J: np.ndarray) -> np.ndarray:
        """``J`` of :meth:`jacobian` as one (n, 6, dim) array."""
        out = np.zeros((self.n, 6, self.dim + 1))
        for c in range(self.cols.shape[1]):
            at = (np.arange(self.n), slice(None), self.cols[:, c])
            np.add.at(out, at, J[:, :, c])  # type: ignore[arg-type]  # numpy stub lacks tuple-with-slice indices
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

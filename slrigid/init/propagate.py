"""Initialiser layer: the tree propagation of the kinematic estimation (``slrigid.initialize``), over stacks.

Each observation's ``camera_T_target = Q`` (a hint, or one of PnP's alternatives) is one
equation on the tree edges of its chain (``camera_T_target`` = the camera path inverted, then
the target path). The rules that solve them (direct, pairs, single, guess) are described in
``slrigid.initialize``'s module text.

The images are grouped by the sequence of edges of their chain (its *signature*): images of
one group differ only in their configuration, so the known matrices of a position of the
chain form one stack (n, 4, 4), a rigid edge is the same instance in every image, and a
per-configuration edge (casual, unknown joint value) is one instance per configuration. Each
rule then works on whole groups with batched matrix products instead of image by image;
the results are those of the image-by-image rules (the same candidates, in the same order).
"""

from __future__ import annotations

import functools
import itertools
from collections import defaultdict

import numpy as np

from ..factors.chain import joint_matrix
from ..geometry import inv_T, inv_T_stack, make_T, so3_log_stack
from ..model.kinematics import scalar_joint_stack
from .pose_solvers import (
    average_pose_array,
    ax_xb_axes,
    ax_xb_dofs,
    ax_xb_finish,
    cube_rotations,
    pairings,
    pose_distances,
    robust_picks_padded,
    solve_pair,
)

_EYE4 = np.eye(4)
_EYE4.flags.writeable = False


def joint_motion(joint, T: np.ndarray) -> float:
    """The motion of a revolute [rad] or prismatic [length] joint closest to transform ``T``."""
    a = np.asarray(joint.axis, float)
    if joint.type == "revolute":
        R = T[:3, :3]
        s = a @ np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
        c = (np.trace(R) - a @ R @ a) / 2
        return float(np.arctan2(s, c))
    return float(a @ T[:3, 3])


@functools.lru_cache(maxsize=256)
def _pairings(n: int) -> np.ndarray:
    """:func:`slrigid.pose_solvers.pairings` as a (2, pairs) array (read-only, memoised)."""
    out = np.array(pairings(n), int).reshape(-1, 2).T
    out.flags.writeable = False
    return out


def closest_alternative(alts: np.ndarray, nalt: np.ndarray, pred: np.ndarray, L: float) -> np.ndarray:
    """Per row, the index of its alternative (``alts`` (m, A, 4, 4), the first ``nalt`` of
    each row valid) nearest its prediction ``pred`` (m, 4, 4) (:func:`pose_distances`)."""
    m, A = alts.shape[:2]
    d = pose_distances(alts.reshape(-1, 4, 4), np.repeat(pred, A, axis=0), L).reshape(m, A)
    d[np.arange(A)[None] >= nalt[:, None]] = np.inf
    return np.argmin(d, axis=1)


class _Pos:
    """One position of a group's chain: ``kind`` "known" (``M`` the (m, 4, 4) matrices as the
    chain uses them, ``Mr`` the other orientation), "rigid" (``inst`` the edge's instance) or
    "cfg" (``insts``: the instance of each row's configuration); ``inv``: the edge is used
    child-to-parent."""

    __slots__ = ("kind", "frame", "inv", "M", "Mr", "inst", "insts")

    def __init__(self, kind, frame, inv, M=None, Mr=None, inst=None, insts=None):
        self.kind, self.frame, self.inv = kind, frame, inv
        self.M, self.Mr, self.inst, self.insts = M, Mr, inst, insts

    def take(self, rows: np.ndarray, flip: bool = False) -> _Pos:
        """The position for a subset of rows; ``flip``: used the other way round."""
        M = None if self.M is None else self.M[rows]
        Mr = None if self.Mr is None else self.Mr[rows]
        insts = None if self.insts is None else [self.insts[r] for r in rows]
        if flip:
            M, Mr = Mr, M
        return _Pos(self.kind, self.frame, self.inv != flip, M, Mr, self.inst, insts)


class _Group:
    """Images (``items``: their indices; None for composite chains) sharing a chain signature:
    ``pos`` the positions, ``Q`` (m, A, 4, 4) each row's alternatives of ``camera_T_target``
    (``nalt`` of them valid), ``order`` each row's place in the image-by-image scan order."""

    __slots__ = ("pos", "items", "Q", "nalt", "order", "cfg_pos", "counts")

    def __init__(self, pos, items, Q, nalt, order):
        self.pos, self.items, self.Q, self.nalt, self.order = pos, items, Q, nalt, order
        self.cfg_pos = [k for k, p in enumerate(pos) if p.kind == "cfg"]
        self.counts = defaultdict(int)
        for p in pos:
            self.counts[p.frame] += 1

    def __len__(self) -> int:
        return len(self.nalt)


class Propagator:
    """Caliber's propagation through the tree (see ``slrigid.initialize``). ``est`` maps an
    instance (``(frame, None)`` for a rigid edge, ``(frame, configuration)`` for a casual edge
    or an unknown joint value) to its 4x4 estimate."""

    def __init__(self, problem, scene_size: float, poses: list):
        self.p = problem
        self.L = scene_size
        self.est: dict = {}
        self.depth = 0
        self._inst: dict = {}
        self._est_inv: dict = {}
        refs = problem.refs
        self.alts = [list(c) for c in poses]
        self.nalt = np.array([len(c) for c in poses], int)
        A = max(1, int(self.nalt.max(initial=0)))
        self.Qs = np.tile(_EYE4, (len(refs), A, 1, 1))
        for n, c in enumerate(poses):
            if c:
                self.Qs[n, : len(c)] = c
        self.choice = np.zeros(len(refs), int)
        memo: dict = {}  # (camera path, target path) -> (chain, its signature)
        self.chains = []  # per image: its chain's (frame, inverted), shared by equal paths
        by_sig = defaultdict(list)
        for n, r in enumerate(refs):
            key = (tuple(r.cam_path), tuple(r.tgt_path))
            c = memo.get(key)
            if c is None:
                ch = [(f, True) for f in reversed(key[0])] + [(f, False) for f in key[1]]
                c = memo[key] = (ch, tuple(ch))
            self.chains.append(c[0])
            by_sig[c[1]].append(n)
        self._stacks: dict = {}
        self.groups = [self._group(list(sig), np.array(idx)) for sig, idx in by_sig.items()]
        self.where = {}  # item -> (group, row)
        for G in self.groups:
            for r, n in enumerate(G.items):
                self.where[int(n)] = (G, r)
        self._any_cfg = any(G.cfg_pos for G in self.groups)

    # ------------------------------------------------------------------ structure
    def instance(self, frame: str, ci: int):
        """Instance of an edge in a configuration, or None if the edge is known."""
        key = (frame, ci)
        if key not in self._inst:
            j = self.p.setup.frame(frame).joint
            r: tuple[str, int | None] | None
            if j.type == "rigid":
                r = (frame, None)
            elif j.type == "casual" or (j.is_scalar_joint and j.value == "unknown"):
                r = (frame, ci)
            else:
                r = None
            self._inst[key] = r
        return self._inst[key]

    def _known_stack(self, frame: str):
        """``(parent_T_child, its inverse)`` of a known edge in every configuration, stacked
        (n_configurations, 4, 4); identity where a configuration lacks the measurement."""
        r = self._stacks.get(frame)
        if r is not None:
            return r
        j = self.p.setup.frame(frame).joint
        cfgs = self.p.obs.configurations
        T = np.tile(_EYE4, (len(cfgs), 1, 1))
        if j.type == "fixed":
            if j.pose is not None:
                T[:] = np.asarray(j.pose, float)
        elif j.type == "measured":
            for ci, cfg in enumerate(cfgs):
                if frame in cfg.measured:
                    T[ci] = np.asarray(cfg.measured[frame], float)
        else:  # a revolute / prismatic joint of measured value
            cis = [ci for ci, cfg in enumerate(cfgs) if frame in cfg.measured]
            th = np.array([float(cfgs[ci].measured[frame]) for ci in cis]) + j.offset
            T[cis] = scalar_joint_stack(j, th)
        r = self._stacks[frame] = (T, inv_T_stack(T))
        return r

    def _group(self, chain: list, idx: np.ndarray) -> _Group:
        cfg = np.array([self.p.refs[n].config for n in idx])
        pos = []
        for f, inv in chain:
            inst = self.instance(f, int(cfg[0]))
            if inst is None:
                T, Ti = self._known_stack(f)
                M, Mi = T[cfg], Ti[cfg]
                pos.append(_Pos("known", f, inv, *((Mi, M) if inv else (M, Mi))))
            elif inst[1] is None:
                pos.append(_Pos("rigid", f, inv, inst=inst))
            else:
                pos.append(_Pos("cfg", f, inv, insts=[(f, int(c)) for c in cfg]))
        return _Group(pos, idx, self.Qs[idx], self.nalt[idx], idx)

    # ------------------------------------------------------------------ evaluation
    def _inverse(self, inst, X: np.ndarray) -> np.ndarray:
        """``inv_T(X)`` of an estimate, memoised while ``X`` is the estimate."""
        c = self._est_inv.get(inst)
        if c is None or c[0] is not X:
            c = self._est_inv[inst] = (X, inv_T(X))
        return c[1]

    def _mat(self, p: _Pos, rows, rev: bool = False):
        """The matrices of a known or estimated position for ``rows`` ((4, 4) for a rigid
        edge); ``rev``: in the other orientation."""
        if p.kind == "known":
            return (p.Mr if rev else p.M)[rows]
        inv = p.inv != rev
        if p.kind == "rigid":
            X = self.est[p.inst]
            return self._inverse(p.inst, X) if inv else X
        Xs = np.array([self.est[p.insts[r]] for r in rows])
        return inv_T_stack(Xs) if inv else Xs

    def _prod(self, G: _Group, lo: int, hi: int, rows, rev: bool = False) -> np.ndarray:
        """Product of the chain's positions ``lo .. hi-1`` for ``rows`` (m, 4, 4); ``rev``:
        of their inverses in reverse order (the same span of the reversed chain)."""
        T = None
        ks = range(hi - 1, lo - 1, -1) if rev else range(lo, hi)
        for k in ks:
            M = self._mat(G.pos[k], rows, rev)
            T = M if T is None else T @ M
        m = len(rows)
        if T is None:
            return np.broadcast_to(_EYE4, (m, 4, 4))
        return np.broadcast_to(T, (m, 4, 4)) if T.ndim == 2 else T

    def _unknown(self, G: _Group) -> np.ndarray:
        """(m, positions) True where a row's position is a still unknown instance."""
        est = self.est
        U = np.zeros((len(G), len(G.pos)), bool)
        for k, p in enumerate(G.pos):
            if p.kind == "rigid":
                U[:, k] = p.inst not in est
            elif p.kind == "cfg":
                U[:, k] = [i not in est for i in p.insts]
        return U

    def _current(self, G: _Group) -> np.ndarray:
        """Each row's chosen ``camera_T_target`` (m, 4, 4)."""
        if G.items is None:
            return G.Q[:, 0]
        return G.Q[np.arange(len(G)), self.choice[G.items]]

    def _patterns(self, U: np.ndarray, sel: np.ndarray):
        """``(unknown positions, rows)`` for each distinct unknown pattern among rows ``sel``."""
        rows = np.flatnonzero(sel)
        if not len(rows):
            return []
        Us = U[rows]
        if (Us == Us[0]).all():  # the usual case: one pattern
            return [(np.flatnonzero(Us[0]), rows)]
        by_pattern: dict = {}
        for r, pattern in zip(rows.tolist(), map(tuple, Us.tolist()), strict=True):
            by_pattern.setdefault(pattern, []).append(r)
        # the patterns compared from their last position (as binary numbers whose lowest digit
        # is position 0); each one's rows in order
        return [(np.flatnonzero(pattern), np.array(by_pattern[pattern]))
                for pattern in sorted(by_pattern, key=lambda p: p[::-1])]

    # ------------------------------------------------------------------ public state
    def poses(self) -> list:
        return [a[k] if a else None for a, k in zip(self.alts, self.choice, strict=True)]

    def complete(self) -> bool:
        return not any(self._unknown(G).any() for G in self.groups)

    def unknown_instances(self) -> set:
        out = set()
        for G in self.groups:
            U = self._unknown(G)
            for k, p in enumerate(G.pos):
                if p.kind == "rigid" and U[0, k]:
                    out.add(p.inst)
                elif p.kind == "cfg":
                    out.update(p.insts[r] for r in np.flatnonzero(U[:, k]))
        return out

    def unknown_rigid(self) -> list:
        """Unknown rigid instances, in the order of first appearance (image, then chain)."""
        seen = []
        for ref, chain in zip(self.p.refs, self.chains, strict=True):
            for f, _inv in chain:
                inst = self.instance(f, ref.config)
                if inst is not None and inst[1] is None and inst not in self.est and inst not in seen:
                    seen.append(inst)
        return seen

    def set_estimates(self, insts: list, T: np.ndarray) -> None:
        """Each instance's estimate ``T`` (len, 4, 4) (for a joint, only the joint's own
        motion of it)."""
        for inst, X in zip(insts, T, strict=True):
            j = self.p.setup.frame(inst[0]).joint
            if j.is_scalar_joint:
                X = joint_matrix(j.type, np.asarray(j.axis, float), joint_motion(j, X))
            self.est[inst] = X

    def repick(self) -> None:
        """Once every edge has an estimate: each image takes the PnP alternative closest to
        what the tree predicts for it (an image never used to estimate anything keeps its
        first alternative until now)."""
        for G in self.groups:
            sel = (G.nalt >= 2) & ~self._unknown(G).any(axis=1)
            rows = np.flatnonzero(sel)
            if not len(rows):
                continue
            T = self._prod(G, 0, len(G.pos), rows)
            self.choice[G.items[rows]] = closest_alternative(G.Q[rows], G.nalt[rows], T, self.L)

    # ------------------------------------------------------------------ rules
    def direct(self) -> bool:
        """An image whose chain has exactly one unknown instance gives it,
        ``U = A^-1 Q B^-1``; the estimates of an instance from all such images are averaged
        (the PnP alternative of each chosen by :func:`robust_picks`, the images in their
        order). Repeated."""
        any_progress = False
        while True:
            blocks = []  # (estimates (m, A, 4, 4), alternatives, items, instance numbers)
            ids: dict = {}  # instance -> number, in order of appearance
            for G in self.groups:
                U = self._unknown(G)
                one = (U.sum(axis=1) == 1) & (G.nalt > 0)
                for unk, rows in self._patterns(U, one):
                    i = int(unk[0])
                    p = G.pos[i]
                    Ai = inv_T_stack(self._prod(G, 0, i, rows))
                    Bi = inv_T_stack(self._prod(G, i + 1, len(G.pos), rows))
                    Us = Ai[:, None] @ G.Q[rows] @ Bi[:, None]
                    if p.inv:
                        Us = inv_T_stack(Us.reshape(-1, 4, 4)).reshape(Us.shape)
                    if p.kind == "rigid":
                        num = np.full(len(rows), ids.setdefault(p.inst, len(ids)))
                    else:
                        num = np.array([ids.setdefault(p.insts[r], len(ids)) for r in rows])
                    blocks.append((Us, G.nalt[rows], G.items[rows], num))
            if not blocks:
                return any_progress
            Us, nalt, items, num = (np.concatenate([b[k] for b in blocks]) for k in range(4))
            order = np.lexsort((items, num))  # by instance, then image
            size = np.bincount(num)
            starts = np.r_[0, np.cumsum(size)[:-1]]
            width = np.maximum.reduceat(nalt[order], starts)
            insts = list(ids)
            for shape in sorted(set(zip(size.tolist(), width.tolist(), strict=True))):
                js = np.flatnonzero((size == shape[0]) & (width == shape[1]))
                rows = order[starts[js][:, None] + np.arange(shape[0])]  # (n, images)
                C = Us[rows][:, :, : shape[1]]
                valid = np.arange(shape[1]) < nalt[rows][..., None]
                pick = robust_picks_padded(C, valid, self.L)
                self.choice[items[rows]] = pick
                self.set_estimates([insts[j] for j in js], average_pose_array(
                    np.take_along_axis(C, pick[:, :, None, None, None], axis=2)[:, :, 0]))
            any_progress = True

    def composites(self) -> list:
        """Chains through a still unknown per-configuration edge Z seen by two images of one
        configuration, ``Q_i = P_i Z S_i`` and ``Q_j = P_j Z S_j``, joined with Z eliminated:
        ``Q_j = P_j P_i^-1 [Q_i] S_i^-1 S_j`` (Caliber's graph closes this cycle through the
        configuration's vertex; two facing devices are solved this way). Groups of such
        chains (one row per pair of images), in the image-by-image scan order."""
        if not self._any_cfg:
            return []
        est = self.est
        by_cfg = defaultdict(list)
        for n in np.flatnonzero(self.nalt > 0):
            by_cfg[self.p.refs[n].config].append(int(n))
        keyed: dict[tuple, tuple] = {}  # structure -> (Ga, Gb, k, kb, [(order, row a, row b)])
        count = 0
        for idx in by_cfg.values():
            for a, b in itertools.combinations(idx, 2):
                Ga, ra = self.where[a]
                Gb, rb = self.where[b]
                if not (Ga.cfg_pos and Gb.cfg_pos):
                    continue
                zs_j = {Gb.pos[k].frame: k for k in Gb.cfg_pos if Gb.pos[k].insts[rb] not in est}
                for k in Ga.cfg_pos:
                    p = Ga.pos[k]
                    if p.insts[ra] in est or p.frame not in zs_j or Ga.counts[p.frame] != 1:
                        continue
                    key = (id(Ga), id(Gb), k, zs_j[p.frame])
                    keyed.setdefault(key, (Ga, Gb, k, zs_j[p.frame], []))[4].append((count, ra, rb))
                    count += 1
                    break
        base = len(self.p.refs)
        out = []
        for Ga, Gb, k, kb, rows in keyed.values():
            order = np.array([base + c for c, _, _ in rows])
            rows_a = np.array([r for _, r, _ in rows])
            rows_b = np.array([r for _, _, r in rows])
            f = Ga.pos[k].frame
            Qa, Qb = self._current(Ga)[rows_a], self._current(Gb)[rows_b]
            na, nb = len(Ga.pos), len(Gb.pos)
            # (source position, flipped) of each chain, reversed where Z is used inverted
            if Ga.pos[k].inv:
                chi, Qa = [(s, True) for s in range(na - 1, -1, -1)], inv_T_stack(Qa)
            else:
                chi = [(s, False) for s in range(na)]
            if Gb.pos[kb].inv:
                chj, Qb = [(s, True) for s in range(nb - 1, -1, -1)], inv_T_stack(Qb)
            else:
                chj = [(s, False) for s in range(nb)]
            ki = next(m for m, (s, _) in enumerate(chi) if Ga.pos[s].frame == f)
            kj = next(m for m, (s, _) in enumerate(chj) if Gb.pos[s].frame == f)
            pa = [Ga.pos[s].take(rows_a, fl) for s, fl in chi]
            pb = [Gb.pos[s].take(rows_b, fl) for s, fl in chj]
            flip = [q.take(np.arange(len(rows)), True) for q in reversed(pa[:ki])]
            tail = [q.take(np.arange(len(rows)), True) for q in reversed(pa[ki + 1:])]
            const = _Pos("known", "#", False, Qa, inv_T_stack(Qa))
            pos = pb[:kj] + flip + [const] + tail + pb[kj + 1:]
            out.append(_Group(pos, None, Qb[:, None], np.ones(len(rows), int), order))
        return out

    def pairs(self, extra: list | None = None) -> bool:
        """Hand-eye ``B_o = U M_o W`` for two unknown rigid edges U, W (see
        :func:`slrigid.pose_solvers.solve_pair`); the group with the most images first.
        ``extra``: the :meth:`composites` groups, if already made."""
        # (u, w, inv_u, inv_w) -> [(scan order, item (-1: none), Bos, nalt, k0, Mid)]
        keyed: dict[tuple, list] = {}
        for G in self.groups + (self.composites() if extra is None else extra):
            U = self._unknown(G)
            two = (U.sum(axis=1) == 2) & (G.nalt > 0)
            for unk, rows in self._patterns(U, two):
                i, k = (int(x) for x in unk)
                pi, pk = G.pos[i], G.pos[k]
                if pi.kind != "rigid" or pk.kind != "rigid" or pi.inst == pk.inst:
                    continue
                Mid = self._prod(G, i + 1, k, rows)
                Ai = inv_T_stack(self._prod(G, 0, i, rows))
                Ci = inv_T_stack(self._prod(G, k + 1, len(G.pos), rows))
                Bos = Ai[:, None] @ G.Q[rows] @ Ci[:, None]
                if G.items is None:
                    items, k0 = np.full(len(rows), -1), np.zeros(len(rows), int)
                else:
                    items = G.items[rows]
                    k0 = self.choice[items]
                keyed.setdefault((pi.inst, pk.inst, pi.inv, pk.inv), []).append(
                    (G.order[rows], items, Bos, G.nalt[rows], k0, Mid))
        stacked = {}
        for key, blocks in keyed.items():
            cols = [np.concatenate([b[c] for b in blocks]) for c in range(6)]
            o = np.argsort(cols[0], kind="stable")
            stacked[key] = [c[o] for c in cols]
        for (u, w, inv_u, inv_w), (_, items, Bos, nalt, choice, Mid) in sorted(
                stacked.items(), key=lambda kv: (-len(kv[1][0]), kv[1][0][0])):
            sol = None
            rows = np.arange(len(Bos))
            for _ in range(3):  # solve; re-pick each image's PnP alternative; re-solve
                sol = solve_pair((Bos[rows, choice], Mid), self.L, thorough=self.depth == 0)
                if sol is None:
                    break
                Us, Ws = sol
                new = closest_alternative(Bos, nalt, Us @ Mid @ Ws, self.L)
                if (new == choice).all():
                    break
                choice = new
            if sol is None:
                continue
            mine = items >= 0
            self.choice[items[mine]] = choice[mine]
            Us, Ws = sol
            self.est[u] = inv_T(Us) if inv_u else Us
            self.est[w] = inv_T(Ws) if inv_w else Ws
            return True
        return False

    def single(self, extra: list | None = None) -> bool:
        """Caliber's AX = XB rule for one unknown rigid edge X: two images whose chains agree
        beyond X up to known terms, ``P_i X K_i S = Q_i``, give ``A X = X B`` with
        ``A = P_i^-1 Q_i Q_j^-1 P_j`` and ``B = K_i K_j^-1`` (the common rest S cancels); the
        same from the other end of the chain. Solved by AX = XB (``slrigid.pose_solvers``).
        ``extra``: the :meth:`composites` groups, if already made."""
        ids: dict = {}  # (instance, inverted, rest) -> key number, in order of appearance
        chunks = []  # (P, Q, K, scan position, key numbers) of rows
        for G in self.groups + (self.composites() if extra is None else extra):
            U = self._unknown(G)
            has = U.any(axis=1) & (G.nalt > 0)
            if not has.any():
                continue
            Qcur = self._current(G)
            n = len(G.pos)
            for unk, rows in self._patterns(U, has):
                for rev in (False, True):
                    first = int(unk[-1] if rev else unk[0])
                    p = G.pos[first]
                    if p.kind != "rigid":
                        continue  # only constant (rigid) edges
                    if not rev:
                        m = int(unk[1]) if len(unk) > 1 else n
                        P = self._prod(G, 0, first, rows)
                        K = self._prod(G, first + 1, m, rows)
                        Q = Qcur[rows]
                        rest = range(m, n)
                    else:
                        m = int(unk[-2]) if len(unk) > 1 else -1
                        P = self._prod(G, first + 1, n, rows, rev=True)
                        K = self._prod(G, m + 1, first, rows, rev=True)
                        Q = inv_T_stack(Qcur[rows])
                        rest = range(m, -1, -1)
                    kid = self._rest_ids(G, rows, rest, rev, set(unk.tolist()),
                                         (p.inst, p.inv != rev), ids)
                    # scan position: the image's place in the image-by-image scan, its chain
                    # read forward before in reverse
                    chunks.append((P, Q, K, 2 * G.order[rows] + rev, kid))
        if not chunks:
            return False
        P, Q, K = (np.concatenate([c[i] for c in chunks]) for i in range(3))
        order = np.concatenate([c[3] for c in chunks])
        kid = np.concatenate([c[4] for c in chunks])
        count = np.bincount(kid)
        earliest = np.full(len(count), np.iinfo(np.int64).max)
        np.minimum.at(earliest, kid, order)
        # groups with the most images first (ties: the first in scan order); rows in scan order
        by_rank = np.lexsort((earliest, -count))
        by_rank = by_rank[count[by_rank] >= 2]
        if not len(by_rank):
            return False
        rank = np.full(len(count), len(count))
        rank[by_rank] = np.arange(len(by_rank))
        sel = np.flatnonzero(rank[kid] < len(by_rank))
        sel = sel[np.lexsort((order[sel], rank[kid[sel]]))]
        keys = list(ids)
        sizes = count[by_rank].tolist()
        todo = [keys[k][0] for k in by_rank.tolist()]  # (instance, inverted) per group
        P, Q, K = P[sel], Q[sel], K[sel]
        # the relative motions of every group at once, A = G_a G_b^-1 and B = K_a K_b^-1: for
        # the dof of each group only A's angle (from the trace) and B's rotation vector; the
        # whole A and B, and A's rotation vectors, only of the group solved
        Gm = inv_T_stack(P) @ Q
        offsets = np.cumsum([0] + sizes[:-1])
        idx = [_pairings(size) for size in sizes]
        ia, ib = np.concatenate(idx, axis=1) + np.repeat(offsets, [x.shape[1] for x in idx])
        RG, RK = Gm[:, :3, :3], K[:, :3, :3]
        cos = (np.einsum("nij,nij->n", RG[ia], RG[ib]) - 1.0) / 2.0
        be = so3_log_stack(RK[ia] @ RK[ib].transpose(0, 2, 1))
        bounds = np.cumsum([0] + [pairs.shape[1] for pairs in idx])
        dofs = ax_xb_dofs(None, be, bounds[:-1], angles=np.arccos(np.clip(cos, -1.0, 1.0)))
        best = None
        for g, dof in enumerate(dofs):
            if dof is None or (best is not None and dof >= best[1]):
                continue  # no rotational information, or no better than the best so far
            a, b = ia[bounds[g]:bounds[g + 1]], ib[bounds[g]:bounds[g + 1]]
            A, B = Gm[a] @ inv_T_stack(Gm[b]), K[a] @ inv_T_stack(K[b])
            inst, inv = todo[g]
            rv = (so3_log_stack(A[:, :3, :3]), be[bounds[g]:bounds[g + 1]])
            X = ax_xb_finish(ax_xb_axes(A, B, rv=rv, dof=dof))
            best = (inst, dof, inv_T(X) if inv else X)
            if dof == 0:
                break  # a fully determined edge found; take it
        if best is None:
            return False
        self.est[best[0]] = best[2]
        return True

    def _rest_ids(self, G: _Group, rows, rest, rev: bool, unk: set, head, ids: dict) -> np.ndarray:
        """Per row, the number in ``ids`` (added in order of appearance) of its equation's
        key: ``head`` and the chain's rest beyond the second unknown, the unknown positions
        as ``(instance, inverted)``, the known or estimated ones as their matrices rounded to
        1e-9 (the rest must be the same for two images to share an equation), as
        ``(head, (per-position descriptor, the matrices' bytes))``."""
        desc: list[tuple | int | None] = []  # None: known; (instance, inverted); per_row's number
        per_row: list[list[tuple]] = []
        mats: list[np.ndarray] = []
        for k in rest:
            q = G.pos[k]
            inv = q.inv != rev
            if k not in unk:
                desc.append(None)
                mats.append(np.broadcast_to(self._mat(q, rows, rev), (len(rows), 4, 4)))
            elif q.kind == "rigid":
                desc.append((q.inst, inv))
            else:
                desc.append(len(per_row))
                per_row.append([(q.insts[r], inv) for r in rows])
        m = len(rows)
        raw = (np.round(np.stack(mats, axis=1), 9).reshape(m, -1) if mats
               else np.zeros((m, 0)))
        if per_row:
            return np.array([ids.setdefault((head, (tuple(per_row[v][j] if isinstance(v, int) else v
                                                           for v in desc), raw[j].tobytes())),
                                            len(ids)) for j in range(m)], int)
        d = tuple(desc)
        return np.array([ids.setdefault((head, (d, x.tobytes())), len(ids)) for x in raw], int)

    # ------------------------------------------------------------------ driver
    def run(self, depth: int = 0) -> bool:
        """Propagate; returns True if a guess was needed."""
        self.depth = depth
        guessed = False
        while True:
            self.direct()
            if self.complete():
                return guessed
            extra = self.composites()  # the same for both: pairs changes nothing when it fails
            if self.pairs(extra):
                continue
            if self.single(extra):
                continue
            cands = self.unknown_rigid()
            if not cands:
                return guessed
            guessed = True
            best = None
            # guess the rigid edge that appears in most chains
            counts = {c: 0 for c in cands}
            for ref, chain in zip(self.p.refs, self.chains, strict=True):
                for f, _inv in chain:
                    inst = self.instance(f, ref.config)
                    if inst in counts:
                        counts[inst] += 1
            inst = max(cands, key=lambda c: counts[c])
            rots = cube_rotations() if depth == 0 else cube_rotations()[:1]
            saved, saved_choice = dict(self.est), self.choice.copy()
            for R in rots:
                self.est, self.choice = dict(saved), saved_choice.copy()
                self.est[inst] = make_T(R, np.zeros(3))
                self.run(depth + 1)
                self.depth = depth
                score = self.score()
                if best is None or score < best[0]:
                    best = (score, dict(self.est), self.choice.copy())
            assert best is not None  # rots is never empty
            _, self.est, self.choice = best
            return True

    def score(self) -> float:
        """Mean over images of (rotation angle^2 + (translation / L)^2) between each image's
        pose and its chain's prediction; 10 for an image the tree cannot predict yet."""
        tot, n = 0.0, 0
        for G in self.groups:
            bad = self._unknown(G).any(axis=1) | (G.nalt == 0)
            tot += 10.0 * int(bad.sum())
            n += len(G)
            rows = np.flatnonzero(~bad)
            if not len(rows):
                continue
            D = inv_T_stack(self._current(G)[rows]) @ self._prod(G, 0, len(G.pos), rows)
            ang = np.arccos(np.clip((np.trace(D[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1))
            tot += float(np.sum(ang**2 + (np.linalg.norm(D[:, :3, 3], axis=1) / self.L) ** 2))
        return tot / max(n, 1)

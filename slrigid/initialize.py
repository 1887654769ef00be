"""Initial values of every variable: Caliber's kinematic estimation.

Each observation's ``camera_T_target = Q`` (a hint, or PnP from its corners) is one
equation on the tree edges of its chain. The unknown edge instances (a rigid edge; a casual
edge or an unknown joint value in one configuration) are found in this order:

1. **Direct** (Caliber's triangle closing): an observation whose chain has exactly one
   unknown instance gives it, ``U = A^-1 Q B^-1``; the estimates of one instance from all
   such observations are averaged (chordal mean of rotations, mean translation). Repeat.
2. **Pairs** (hand-eye ``B_o = U M_o W``, Caliber's AX = XB family): when every chain has
   two or more unknowns, observations whose only unknowns are the same two rigid edges
   give both in closed form (rotations from the null space of the stacked linear
   equations ``U^T B_o W^T = M_o`` rearranged as ``X B_o = M_o Z``, translations by least
   squares), provided the known middle part ``M_o`` varies enough.
3. **Guess**: if still stuck, one rigid edge is guessed from the 24 rotations of the cube
   (zero translation), steps 1-2 are re-run for each guess, and the guess with the
   smallest pose residual is kept. Then all edges are refined together by a pose-level
   least-squares fit (Levenberg-Marquardt, ``factors.pose_residual.PoseFit``) to the hints.

Unknown joint values are projected from their estimated transform; unknown gains start at 1.

Where the hints come from (``mode``):

- ``hints``: the observation file's ``initial`` intrinsics and ``initial_pose`` per image
  (an error where they are missing);
- ``corners``: ignore every hint; intrinsics by Zhang's closed form and every
  ``camera_T_target`` by PnP (``slrigid.corners_init``);
- ``auto`` (default): hints where given, corners elsewhere (per intrinsics group and per
  image).
"""

from __future__ import annotations

import itertools
from collections import defaultdict

import numpy as np

from .corners_init import (
    PlaneFrames,
    camera_matrix,
    intrinsics_from_corners,
    opencv_distortion,
    pose_candidates,
)
from .errors import InputError
from .factors.chain import inv_T, joint_matrix
from .kinematics import make_T
from .pose_solvers import (
    average_poses,
    ax_xb_axes,
    ax_xb_dofs,
    ax_xb_finish,
    cube_rotations,
    inv_T_stack,
    invert_chain,
    pairings,
    pose_distance,
    pose_distances,
    robust_pick,
    rotvecs,
    solve_pair,
)
from .problem import Problem, view_poses


def joint_motion(joint, T: np.ndarray) -> float:
    """The motion of a revolute [rad] or prismatic [length] joint closest to transform ``T``."""
    a = np.asarray(joint.axis, float)
    if joint.type == "revolute":
        R = T[:3, :3]
        s = a @ np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
        c = (np.trace(R) - a @ R @ a) / 2
        return float(np.arctan2(s, c))
    return float(a @ T[:3, 3])


MODES = ("auto", "hints", "corners")


_EYE4 = np.eye(4)
_EYE4.flags.writeable = False


def _product(ms: list) -> np.ndarray:
    """``ms[0] @ ms[1] @ ...`` (the identity for none; not to be modified in place)."""
    if not ms:
        return _EYE4
    T = ms[0]
    for M in ms[1:]:
        T = T @ M
    return T


def group_hint(problem: Problem, cams) -> dict | None:
    for c in cams:
        info = problem.obs.cameras.get(c.name)
        if info is not None and info.initial:
            return info.initial
    return None


def initial_intrinsics(problem: Problem, mode: str = "auto", planes: PlaneFrames | None = None,
                       distortion: bool = True) -> tuple[dict[int, np.ndarray], list[str]]:
    """Intrinsics vector per group: from ``cameras.<name>.initial`` (first camera of the group
    that has it) or from the corners, as ``mode`` says; and notes on how. ``planes``: a
    memo of the targets' plane frames, shared with :func:`observation_poses`. ``distortion``
    False: the corners' estimate is a pinhole one (no division-model distortion start)."""
    out, notes = {}, []
    if mode != "hints":  # the starts of every group from the corners, together
        planes = PlaneFrames() if planes is None else planes
        planes.estimate(problem, {g: cams for g, cams in problem.setup.groups().items()
                                  if mode == "corners" or group_hint(problem, cams) is None},
                        distortion)
    for group, cams in problem.setup.groups().items():
        var = problem.var("intrinsics", group)
        hint = group_hint(problem, cams)
        names = cams[0].param_names
        if hint is not None and mode != "corners":
            for req in ("fx", "fy", "cx", "cy"):
                if req not in hint:
                    raise InputError(
                        f"{problem.obs.source}: cameras.{cams[0].name}.initial.{req}: missing "
                        "(fx, fy, cx, cy are needed to start the solve)"
                    )
            out[var.key] = np.array([float(hint.get(n, 0.0)) for n in names])
            continue
        if mode == "hints":
            raise InputError(
                f"{problem.obs.source}: cameras.{cams[0].name}.initial: no initial intrinsics for "
                f"camera(s) {', '.join(c.name for c in cams)} (initialisation mode `hints`; use "
                "`auto` or `corners` to estimate them from the corners)"
            )
        out[var.key], note = intrinsics_from_corners(problem, group, cams, hint, planes,
                                                     distortion=distortion)
        notes.append(f"initial {note}")
    return out, notes


def observation_poses(problem: Problem, intr: dict, mode: str = "auto",
                      planes: PlaneFrames | None = None) -> tuple[list, int]:
    """Candidate ``camera_T_target`` per ``problem.refs`` entry (the hint, or PnP's solutions,
    best first; [] if neither works), and the number of images posed by PnP."""
    out, n_pnp = [], 0
    planes = PlaneFrames() if planes is None else planes
    lens = {}  # camera -> (K, OpenCV distortion)
    for ref in problem.refs:
        ob = problem.obs.configurations[ref.config].observations[ref.index]
        if ob.initial_pose is not None and mode != "corners":
            out.append([np.asarray(ob.initial_pose, float)])
            continue
        if mode == "hints":
            out.append([])
            continue
        if ref.camera not in lens:
            cam = problem.setup.camera(ref.camera)
            vec = intr[problem.var("intrinsics", cam.group).key]
            lens[ref.camera] = (camera_matrix(vec, cam.param_names),
                                opencv_distortion(vec, cam.param_names))
        K, dist = lens[ref.camera]
        cands = pose_candidates(K, dist, ob.target_points, ob.image_points,
                                planes.get_frame(ref.config, ref.index, ob))
        n_pnp += bool(cands)
        out.append(cands)
    return out, n_pnp


class _Propagator:
    def __init__(self, problem: Problem, scene_size: float, poses: list):
        self.p = problem
        self.L = scene_size
        self.est: dict = {}  # instance -> 4x4
        self._known: dict = {}
        self._inst: dict = {}
        self._terms: dict = {}  # (frame, config, inverted) -> see _term
        self._chains: dict = {}  # (config, chain) -> see _chain_terms
        self._batched: set = set()  # frames whose known matrices are done (_scalar_joints)
        self._by_id: dict = {}  # id(chain list) -> (the list, config, memo): see _chain_terms
        self._est_inv: dict = {}  # instance -> (estimate, its inverse)
        self._bytes: dict = {}  # id(matrix) -> (matrix, its grouping key)
        self.items = []
        self._consts: dict[str, np.ndarray] = {}
        self.alts = []  # per item: its candidate camera_T_target (PnP may give two)
        for ref, cands in zip(problem.refs, poses, strict=True):
            chain = [(f, True) for f in reversed(ref.cam_path)] + [(f, False) for f in ref.tgt_path]
            self.items.append((ref, chain, cands[0] if cands else None))
            self.alts.append(list(cands))

    def pick(self, i: int, k: int) -> None:
        ref, chain, _ = self.items[i]
        self.items[i] = (ref, chain, self.alts[i][k])

    def poses(self) -> list:
        return [Q for _, _, Q in self.items]

    def repick(self) -> None:
        """Once every edge has an estimate: each image takes the PnP alternative closest to
        what the tree predicts for it (an image never used to estimate anything keeps its
        first alternative until now)."""
        which, alts, preds = [], [], []
        for n, (ref, chain, _) in enumerate(self.items):
            if len(self.alts[n]) < 2:
                continue
            mats = self.mats(ref, chain)
            if any(M is None for M in mats):
                continue
            T = _product(mats)
            which.append(n)
            alts += self.alts[n]
            preds += [T] * len(self.alts[n])
        if not which:
            return
        dist = pose_distances(np.array(alts), np.array(preds), self.L)  # pose_distance each
        k = 0
        for n in which:
            m = len(self.alts[n])
            self.pick(n, int(np.argmin(dist[k:k + m])))
            k += m

    # instance of an edge in a configuration, or None if the edge is known
    def instance(self, frame: str, ci: int):
        key = (frame, ci)
        if key not in self._inst:
            self._inst[key] = self._instance(frame, ci)
        return self._inst[key]

    def _instance(self, frame: str, ci: int):
        if frame.startswith("#"):  # a constant of a composite chain
            return None
        j = self.p.setup.frame(frame).joint
        if j.type == "rigid":
            return (frame, None)
        if j.type == "casual":
            return (frame, ci)
        if j.is_scalar_joint and j.value == "unknown":
            return (frame, ci)
        return None

    def known(self, frame: str, ci: int) -> np.ndarray:
        key = (frame, ci)
        if key not in self._known:
            self._known[key] = self._known_T(frame, ci)
        return self._known[key]

    def _known_T(self, frame: str, ci: int) -> np.ndarray:
        if frame.startswith("#"):
            return self._consts[frame]
        j = self.p.setup.frame(frame).joint
        cfg = self.p.obs.configurations[ci]
        if j.type == "fixed":
            return np.eye(4) if j.pose is None else np.asarray(j.pose, float)
        if j.type == "measured":
            return np.asarray(cfg.measured[frame], float)
        return joint_matrix(j.type, np.asarray(j.axis, float), float(cfg.measured[frame]) + j.offset)

    def value(self, frame, ci, est=None):
        est = self.est if est is None else est
        inst = self.instance(frame, ci)
        if inst is None:
            return self.known(frame, ci)
        return est.get(inst)

    def _term(self, frame: str, ci: int, inv: bool):
        """``(instance, None)`` for an unknown edge, else ``(None, its known matrix)``
        (inverted if ``inv``); memoised."""
        key = (frame, ci, inv)
        r = self._terms.get(key)
        if r is None and self._scalar_joints(frame):
            r = self._terms.get(key)
        if r is None:
            inst = self.instance(frame, ci)
            if inst is not None:
                r = (inst, None)
            else:
                M = self.known(frame, ci)
                r = (None, inv_T(M) if inv else M)
            self._terms[key] = r
        return r

    def _scalar_joints(self, frame: str) -> bool:
        """For a revolute / prismatic joint of measured value: its matrix (and inverse) in
        every configuration measuring it, all at once (as :meth:`_known_T`); False if
        ``frame`` is no such joint or has been done."""
        if frame.startswith("#") or frame in self._batched:
            return False
        self._batched.add(frame)
        j = self.p.setup.frame(frame).joint
        if not j.is_scalar_joint or j.value == "unknown":
            return False
        cis = [ci for ci, cfg in enumerate(self.p.obs.configurations) if frame in cfg.measured]
        if not cis:
            return False
        th = np.array([float(self.p.obs.configurations[ci].measured[frame]) for ci in cis]) + j.offset
        a = np.asarray(j.axis, float)
        T = np.zeros((len(cis), 4, 4))
        T[:, 3, 3] = 1.0
        if j.type == "revolute":
            k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
            T[:, :3, :3] = (np.eye(3) + np.sin(th)[:, None, None] * k
                            + (1.0 - np.cos(th))[:, None, None] * (k @ k))
        else:
            T[:, :3, :3] = np.eye(3)
            T[:, :3, 3] = th[:, None] * a
        Ti = inv_T_stack(T)
        for ci, M, Mi in zip(cis, T, Ti, strict=True):
            self._known[(frame, ci)] = M
            self._terms[(frame, ci, False)] = (None, M)
            self._terms[(frame, ci, True)] = (None, Mi)
        return True

    def _n_unknown(self, ci: int, chain: list) -> int:
        est = self.est
        return sum(inst not in est for inst in self._chain_insts(ci, chain))

    def _chain_insts(self, ci: int, chain: list) -> list:
        """The instances (unknown edges) of a chain's terms, in order."""
        c = self._by_id.get(("insts", id(chain)))
        if c is None or c[0] is not chain or c[1] != ci:
            insts = [inst for inst, _, _ in self._chain_terms(ci, chain) if inst is not None]
            c = self._by_id[("insts", id(chain))] = (chain, ci, insts)
        return c[2]

    def _inverse(self, inst, X: np.ndarray) -> np.ndarray:
        """``inv_T(X)`` of an estimate, memoised while ``X`` is the estimate."""
        c = self._est_inv.get(inst)
        if c is None or c[0] is not X:
            c = self._est_inv[inst] = (X, inv_T(X))
        return c[1]

    def _chain_terms(self, ci: int, chain: list) -> list:
        """``[(instance, known matrix, inverted)]`` of a chain (see _term); memoised."""
        c = self._by_id.get(id(chain))  # the same list object: no need to hash it
        if c is not None and c[0] is chain and c[1] == ci:
            return c[2]
        key = (ci, tuple(chain))
        r = self._chains.get(key)
        if r is None:
            r = self._chains[key] = [(*self._term(f, ci, inv), inv) for f, inv in chain]
        self._by_id[id(chain)] = (chain, ci, r)
        return r

    def mats(self, ref, chain, est=None):
        est = self.est if est is None else est
        out = []
        for inst, M, inv in self._chain_terms(ref.config, chain):
            if inst is not None:
                M = est.get(inst)
                if M is not None and inv:
                    M = self._inverse(inst, M)
            out.append(M)
        return out

    def set_estimate(self, inst, Ts):
        frame, _ = inst
        j = self.p.setup.frame(frame).joint
        T = average_poses(Ts)
        if j.is_scalar_joint:  # keep only the joint's own motion
            T = joint_matrix(j.type, np.asarray(j.axis, float), joint_motion(j, T))
        self.est[inst] = T

    def direct(self) -> bool:
        any_progress = False
        while True:
            cands = defaultdict(list)  # instance -> [(item, [estimate per alternative])]
            for n, (ref, chain, Q) in enumerate(self.items):
                if Q is None or self._n_unknown(ref.config, chain) != 1:
                    continue
                mats = self.mats(ref, chain)
                unk = [i for i, M in enumerate(mats) if M is None]
                i = unk[0]
                Ai, Bi = inv_T(_product(mats[:i])), inv_T(_product(mats[i + 1 :]))
                f, inv = chain[i]
                Us = [Ai @ Qa @ Bi for Qa in self.alts[n]]
                cands[self.instance(f, ref.config)].append((n, [inv_T(U) if inv else U for U in Us]))
            if not cands:
                return any_progress
            for inst, group in cands.items():
                choice = robust_pick([ts for _, ts in group], self.L)
                for (n, _), k in zip(group, choice, strict=True):
                    self.pick(n, k)
                self.set_estimate(inst, [ts[k] for (_, ts), k in zip(group, choice, strict=True)])
            any_progress = True

    def composites(self) -> list:
        """Chains through a still unknown per-configuration edge Z seen by two images of one
        configuration, ``Q_i = P_i Z S_i`` and ``Q_j = P_j Z S_j``, joined with Z eliminated:
        ``Q_j = P_j P_i^-1 [Q_i] S_i^-1 S_j`` (Caliber's graph closes this cycle through the
        configuration's vertex; two facing devices are solved this way)."""
        out = []
        by_cfg = defaultdict(list)
        for n, (ref, _chain, Q) in enumerate(self.items):
            if Q is not None:
                by_cfg[ref.config].append(n)
        for ci, idx in by_cfg.items():
            for a, b in itertools.combinations(idx, 2):
                (_, ci_chain, Qi), (rj, cj_chain, Qj) = self.items[a], self.items[b]
                zs_i = [k for k, (f, _) in enumerate(ci_chain) if self._open(f, ci)]
                zs_j = {f: k for k, (f, _) in enumerate(cj_chain) if self._open(f, ci)}
                for k in zs_i:
                    f = ci_chain[k][0]
                    if f not in zs_j or sum(g == f for g, _ in ci_chain) != 1:
                        continue
                    chi, Qa = (ci_chain, Qi) if not ci_chain[k][1] else invert_chain(ci_chain, Qi)
                    chj, Qb = (cj_chain, Qj) if not cj_chain[zs_j[f]][1] else invert_chain(cj_chain, Qj)
                    ki = next(m for m, (g, _) in enumerate(chi) if g == f)
                    kj = next(m for m, (g, _) in enumerate(chj) if g == f)
                    name = f"#{len(self._consts)}"
                    self._consts[name] = Qa
                    flip = [(g, not inv) for g, inv in reversed(chi[:ki])]
                    tail = [(g, not inv) for g, inv in reversed(chi[ki + 1:])]
                    chain = chj[:kj] + flip + [(name, False)] + tail + chj[kj + 1:]
                    out.append((rj, chain, Qb))
                    break
        return out

    def _open(self, frame: str, ci: int) -> bool:
        inst = self.instance(frame, ci)
        return inst is not None and inst[1] is not None and inst not in self.est

    def pairs(self) -> bool:
        groups = defaultdict(list)
        extra = self.composites()
        for n, (ref, chain, Q) in enumerate(self.items + extra):
            if Q is None or self._n_unknown(ref.config, chain) != 2:
                continue
            mats = self.mats(ref, chain)
            unk = [i for i, M in enumerate(mats) if M is None]
            if len(unk) != 2:
                continue
            insts = [self.instance(chain[i][0], ref.config) for i in unk]
            if any(inst[1] is not None for inst in insts) or insts[0] == insts[1]:
                continue
            i, k = unk
            Mid = _product(mats[i + 1 : k])
            Ai, Ci = inv_T(_product(mats[:i])), inv_T(_product(mats[k + 1 :]))
            alts = self.alts[n] if n < len(self.items) else [Q]
            Bos = [Ai @ Qa @ Ci for Qa in alts]
            k0 = next(k for k, Qa in enumerate(alts) if Qa is Q)
            groups[tuple(insts) + (chain[i][1], chain[k][1])].append((n, Bos, k0, Mid))
        for (u, w, inv_u, inv_w), rows in sorted(groups.items(), key=lambda kv: -len(kv[1])):
            choice = [k0 for _, _, k0, _ in rows]
            sol = None
            for _ in range(3):  # solve; re-pick each image's PnP alternative; re-solve
                eqs = [(Bos[k], Mid) for (_, Bos, _, Mid), k in zip(rows, choice, strict=True)]
                sol = solve_pair(eqs, self.L, thorough=self.depth == 0)
                if sol is None:
                    break
                U, W = sol
                new = [int(np.argmin([pose_distance(B, U @ Mid @ W, self.L) for B in Bos]))
                       for _, Bos, _, Mid in rows]
                if new == choice:
                    break
                choice = new
            if sol is None:
                continue
            for (n, _, _, _), k in zip(rows, choice, strict=True):
                if n < len(self.items):
                    self.pick(n, k)
            U, W = sol
            self.est[u] = inv_T(U) if inv_u else U
            self.est[w] = inv_T(W) if inv_w else W
            return True
        return False

    def single(self) -> bool:
        """Caliber's AX = XB rule for one unknown rigid edge X: two images whose chains agree
        beyond X up to known terms, ``P_i X K_i S = Q_i``, give ``A X = X B`` with
        ``A = P_i^-1 Q_i Q_j^-1 P_j`` and ``B = K_i K_j^-1`` (the common rest S cancels); the
        same from the other end of the chain. Solved by :func:`solve_ax_xb`."""
        groups = defaultdict(list)  # -> rows (P, Q, K): P X K S = Q
        est = self.est
        for ref, chain, Q in self.items + self.composites():
            if Q is None:
                continue
            terms = self._chain_terms(ref.config, chain)
            insts = [inst for inst, _, _ in terms]
            unk = [i for i, inst in enumerate(insts) if inst is not None and inst not in est]
            if not unk:
                continue
            for rev in (False, True):
                if insts[unk[-1] if rev else unk[0]][1] is not None:
                    continue  # only constant (rigid) edges
                ch = [(f, not inv) for f, inv in reversed(chain)] if rev else chain
                ms = self.mats(ref, ch)
                ins = insts[::-1] if rev else insts
                p = len(ms) - 1 - unk[-1] if rev else unk[0]
                m = (len(ms) - 1 - unk[-2] if rev else unk[1]) if len(unk) > 1 else len(ms)
                rest = tuple(
                    (ins[i], ch[i][1]) if ms[i] is None else self._key_bytes(ms[i])
                    for i in range(m, len(ms))
                )
                groups[(ins[p], ch[p][1], rest)].append(
                    (_product(ms[:p]), self._q_inverse(Q) if rev else Q, _product(ms[p + 1 : m])))
        todo = [(inst, inv, rows) for (inst, inv, _), rows in
                sorted(groups.items(), key=lambda kv: -len(kv[1])) if len(rows) >= 2]
        if not todo:
            return False
        # the relative motions of every group at once: A = G_a G_b^-1, B = K_a K_b^-1
        G = (inv_T_stack(np.array([P for _, _, rows in todo for P, _, _ in rows]))
             @ np.array([Q for _, _, rows in todo for _, Q, _ in rows]))
        K = np.array([k for _, _, rows in todo for _, _, k in rows])
        idx, start = [], 0
        for _, _, rows in todo:
            idx.append(np.array(pairings(len(rows))).T + start)
            start += len(rows)
        ia, ib = np.concatenate(idx, axis=1)
        A, B = G[ia] @ inv_T_stack(G[ib]), K[ia] @ inv_T_stack(K[ib])
        rv = rotvecs(np.concatenate([A[:, :3, :3], B[:, :3, :3]]))
        n = len(A)
        starts = np.cumsum([0] + [pairs.shape[1] for pairs in idx[:-1]])
        dofs = ax_xb_dofs(rv[:n], rv[n:], starts)
        best, lo = None, 0
        for (inst, inv, _), pairs, dof in zip(todo, idx, dofs, strict=True):
            hi = lo + pairs.shape[1]
            if best is not None and best[1] == 0:
                break  # a fully determined edge found; take it
            sl, lo = slice(lo, hi), hi
            if dof is None or (best is not None and dof >= best[1]):
                continue  # no rotational information, or no better than the best so far
            axes = ax_xb_axes(A[sl], B[sl], rv=(rv[:n][sl], rv[n:][sl]))
            X = ax_xb_finish((dof, axes[1]))
            best = (inst, dof, inv_T(X) if inv else X)
        if best is None:
            return False
        self.est[best[0]] = best[2]
        return True

    def _q_inverse(self, Q: np.ndarray) -> np.ndarray:
        """``inv_T(Q)`` of a hint, memoised per matrix object."""
        c = self._bytes.get(("inv", id(Q)))
        if c is None or c[0] is not Q:
            c = self._bytes[("inv", id(Q))] = (Q, inv_T(Q))
        return c[1]

    def _key_bytes(self, M: np.ndarray) -> bytes:
        """A known matrix as a grouping key (rounded to 1e-9), memoised per matrix object."""
        c = self._bytes.get(id(M))
        if c is None or c[0] is not M:
            c = self._bytes[id(M)] = (M, np.round(M, 9).tobytes())
        return c[1]

    def unknown_rigid(self) -> list:
        seen = []
        for ref, chain, _ in self.items:
            for f, _inv in chain:
                inst = self.instance(f, ref.config)
                if inst is not None and inst[1] is None and inst not in self.est and inst not in seen:
                    seen.append(inst)
        return seen

    def unknown_instances(self) -> set:
        out = set()
        for ref, chain, _ in self.items:
            for f, _inv in chain:
                inst = self.instance(f, ref.config)
                if inst is not None and inst not in self.est:
                    out.add(inst)
        return out

    def complete(self) -> bool:
        est = self.est
        for ref, chain, _ in self.items:
            for inst, _M, _inv in self._chain_terms(ref.config, chain):
                if inst is not None and inst not in est:
                    return False
        return True

    def run(self, depth: int = 0) -> bool:
        """Propagate; returns True if a guess was needed."""
        self.depth = depth
        guessed = False
        while True:
            self.direct()
            if self.complete():
                return guessed
            if self.pairs():
                continue
            if self.single():
                continue
            cands = self.unknown_rigid()
            if not cands:
                return guessed
            guessed = True
            best = None
            # guess the rigid edge that appears in most chains
            counts = {c: 0 for c in cands}
            for ref, chain, _ in self.items:
                for f, _inv in chain:
                    inst = self.instance(f, ref.config)
                    if inst in counts:
                        counts[inst] += 1
            inst = max(cands, key=lambda c: counts[c])
            rots = cube_rotations() if depth == 0 else cube_rotations()[:1]
            saved, saved_items = dict(self.est), list(self.items)
            for R in rots:
                self.est, self.items = dict(saved), list(saved_items)
                self.est[inst] = make_T(R, np.zeros(3))
                self.run(depth + 1)
                self.depth = depth
                score = self.score()
                if best is None or score < best[0]:
                    best = (score, dict(self.est), list(self.items))
            _, self.est, self.items = best
            return True

    def score(self) -> float:
        tot, n = 0.0, 0
        for ref, chain, Q in self.items:
            mats = self.mats(ref, chain)
            if Q is None or any(M is None for M in mats):
                tot += 10.0
                n += 1
                continue
            D = inv_T(Q) @ _product(mats)
            ang = np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))
            tot += ang**2 + (np.linalg.norm(D[:3, 3]) / self.L) ** 2
            n += 1
        return tot / max(n, 1)


def scene_size(problem: Problem, values: dict | None = None, poses: list | None = None) -> float:
    """Largest camera-target distance: from ``values`` (chains evaluated), else from the
    per-image ``poses``, else the hints; the target extent x 5 when none is available."""
    if values is not None:
        d = [np.linalg.norm(T[:3, 3]) for T in view_poses(problem, values)]
    else:
        if poses is None:
            poses = [ob.initial_pose for _, _, _, ob in problem.obs.iter_observations()]
        d = [np.linalg.norm(Q[:3, 3]) for Q in poses if Q is not None]
    d = [x for x in d if np.isfinite(x) and x > 0]
    if d:
        return float(max(d))
    ext = [np.ptp(ob.target_points, axis=0).max() for _, _, _, ob in problem.obs.iter_observations()]
    return float(max(ext) * 5 if ext else 1.0)


def initial_values(problem: Problem, L: float | None = None, mode: str = "auto",
                   distortion: bool = True) -> tuple[dict, list[str]]:
    """Initial numpy values of every variable (see the module text); and notes on how.
    ``distortion``: see :func:`initial_intrinsics`."""
    if mode not in MODES:
        raise InputError(f"initialisation mode {mode!r}: expected one of {', '.join(MODES)}")
    planes = PlaneFrames()
    init, notes = initial_intrinsics(problem, mode, planes, distortion)
    poses, n_pnp = observation_poses(problem, init, mode, planes)
    if n_pnp:
        notes.append(f"initial camera_T_target of {n_pnp} image(s) by PnP from the corners")
    L = scene_size(problem, poses=[c[0] if c else None for c in poses]) if L is None else L
    prop = _Propagator(problem, L, poses)
    guessed = prop.run()
    if not prop.complete():
        missing = [
            f"configurations[{r.config}].observations[{r.index}]"
            for r, Q in zip(problem.refs, poses, strict=True)
            if not Q and (r.cam_path or r.tgt_path)
        ]
        left = sorted({f"{f}" + ("" if c is None else f"@{problem.obs.configurations[c].id}")
                       for f, c in prop.unknown_instances()})
        where = "; ".join(missing[:3]) if missing else "the tree"
        raise InputError(
            f"{problem.obs.source}: cannot compute initial values of {', '.join(left[:6])}: no "
            f"camera_T_target (hint or PnP) reaches them (missing at {where})"
        )
    prop.repick()
    for v in problem.variables:
        if v.role == "rigid":
            init[v.key] = prop.est[(v.name, None)]
        elif v.role == "casual":
            init[v.key] = prop.est[(v.name, v.config)]
        elif v.role == "value":
            j = problem.setup.frame(v.name).joint
            cfg = problem.obs.configurations[v.config]
            if j.value == "unknown":
                th = joint_motion(j, prop.est[(v.name, v.config)])
                init[v.key] = float(th - j.offset)
            else:
                init[v.key] = float(cfg.measured[v.name])
        elif v.role == "scale":
            init[v.key] = 1.0
    if guessed:
        notes.append("initial values: a rigid edge was guessed (24 cube rotations)")
    if guessed or n_pnp:
        init = refine_poses(problem, init, L, prop.poses())
        notes.append("initial values refined by a pose-level fit to the per-image poses")
    return init, notes


def refine_poses(problem: Problem, init: dict, L: float, poses: list) -> dict:
    """Least-squares fit of all pose/joint variables to the per-image ``camera_T_target``
    (the residual of ``factors.pose_residual``; Levenberg-Marquardt, at most 20 iterations,
    relative tolerance 1e-3: a start for the real solve, not an estimate)."""
    from .factors.pose_residual import PoseFit

    fit = PoseFit([problem.chain(ref) for ref in problem.refs], poses, L, problem.kinds)
    out = dict(init)
    out.update(fit.fit(init, max_iterations=20, relative_tol=1e-3))
    return out


def insert_value(values, key: int, kind: str, x) -> None:
    """Insert a numpy value into gtsam.Values as the variable kind wants."""
    import gtsam

    if kind == "pose":
        values.insert(key, gtsam.Pose3(np.asarray(x, float)))
    elif kind == "scalar":
        values.insert(key, float(x))
    elif kind == "cal3ds2":
        values.insert(key, gtsam.Cal3DS2(np.asarray(x, float)))
    else:
        values.insert(key, np.asarray(x, float))

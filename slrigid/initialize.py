"""Initial values from the observation file's hints (``initial``, ``initial_pose``).

Each observation's hint ``camera_T_target = Q`` is one equation on the tree edges of its
chain. The unknown edge instances (a rigid edge; a casual edge or an unknown joint value
in one configuration) are found in this order:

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
   least-squares fit (GTSAM LM) to the hints.

Unknown joint values are projected from their estimated transform; unknown gains start at 1.
"""

from __future__ import annotations

import itertools
from collections import defaultdict

import numpy as np

from .errors import InputError
from .factors.chain import inv_T, joint_matrix
from .kinematics import make_T, project_rotation
from .problem import Problem


def cube_rotations() -> list[np.ndarray]:
    """The 24 rotations mapping the coordinate axes onto themselves (identity first)."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            R = np.zeros((3, 3))
            for i, (p, s) in enumerate(zip(perm, signs, strict=True)):
                R[i, p] = s
            if np.linalg.det(R) > 0:
                out.append(R)
    out.sort(key=lambda R: -np.trace(R))
    return out


def joint_motion(joint, T: np.ndarray) -> float:
    """The motion of a revolute [rad] or prismatic [length] joint closest to transform ``T``."""
    a = np.asarray(joint.axis, float)
    if joint.type == "revolute":
        R = T[:3, :3]
        s = a @ np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
        c = (np.trace(R) - a @ R @ a) / 2
        return float(np.arctan2(s, c))
    return float(a @ T[:3, 3])


def average_poses(Ts: list[np.ndarray]) -> np.ndarray:
    R = project_rotation(sum(T[:3, :3] for T in Ts))
    t = np.mean([T[:3, 3] for T in Ts], axis=0)
    return make_T(R, t)


def intrinsics_from_hints(problem: Problem) -> dict[int, np.ndarray]:
    """Intrinsics vector per group from ``cameras.<name>.initial`` (first camera that has it)."""
    out = {}
    for group, cams in problem.setup.groups().items():
        var = problem.var("intrinsics", group)
        hint = None
        for c in cams:
            info = problem.obs.cameras.get(c.name)
            if info is not None and info.initial:
                hint = info.initial
                break
        if hint is None:
            names = ", ".join(c.name for c in cams)
            raise InputError(
                f"{problem.obs.source}: cameras.{cams[0].name}.initial: no initial intrinsics "
                f"for camera(s) {names}; the hint-free initializer is not implemented yet, "
                "so every camera (or one camera per intrinsics group) needs `initial`"
            )
        names = cams[0].param_names
        vec = np.array([float(hint.get(n, 0.0)) for n in names])
        for req in ("fx", "fy", "cx", "cy"):
            if req not in hint:
                raise InputError(
                    f"{problem.obs.source}: cameras.{cams[0].name}.initial.{req}: missing "
                    "(fx, fy, cx, cy are needed to start the solve)"
                )
        out[var.key] = vec
    return out


class _Propagator:
    def __init__(self, problem: Problem, scene_size: float):
        self.p = problem
        self.L = scene_size
        self.est: dict = {}  # instance -> 4x4
        self._known: dict = {}
        self._inst: dict = {}
        self.items = []
        for ref in problem.refs:
            ob = problem.obs.configurations[ref.config].observations[ref.index]
            chain = [(f, True) for f in reversed(ref.cam_path)] + [(f, False) for f in ref.tgt_path]
            self.items.append((ref, chain, ob.initial_pose))

    # instance of an edge in a configuration, or None if the edge is known
    def instance(self, frame: str, ci: int):
        key = (frame, ci)
        if key not in self._inst:
            self._inst[key] = self._instance(frame, ci)
        return self._inst[key]

    def _instance(self, frame: str, ci: int):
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

    def mats(self, ref, chain, est=None):
        out = []
        for f, inv in chain:
            M = self.value(f, ref.config, est)
            out.append(None if M is None else (inv_T(M) if inv else M))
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
            cands = defaultdict(list)
            for ref, chain, Q in self.items:
                mats = self.mats(ref, chain)
                unk = [i for i, M in enumerate(mats) if M is None]
                if len(unk) != 1 or Q is None:
                    continue
                i = unk[0]
                A = np.eye(4)
                for M in mats[:i]:
                    A = A @ M
                B = np.eye(4)
                for M in mats[i + 1 :]:
                    B = B @ M
                U = inv_T(A) @ Q @ inv_T(B)
                f, inv = chain[i]
                cands[self.instance(f, ref.config)].append(inv_T(U) if inv else U)
            if not cands:
                return any_progress
            for inst, Ts in cands.items():
                self.set_estimate(inst, Ts)
            any_progress = True

    def pairs(self) -> bool:
        groups = defaultdict(list)
        for ref, chain, Q in self.items:
            if Q is None:
                continue
            mats = self.mats(ref, chain)
            unk = [i for i, M in enumerate(mats) if M is None]
            if len(unk) != 2:
                continue
            insts = [self.instance(chain[i][0], ref.config) for i in unk]
            if any(inst[1] is not None for inst in insts) or insts[0] == insts[1]:
                continue
            i, k = unk
            A, Mid, C = np.eye(4), np.eye(4), np.eye(4)
            for M in mats[:i]:
                A = A @ M
            for M in mats[i + 1 : k]:
                Mid = Mid @ M
            for M in mats[k + 1 :]:
                C = C @ M
            Bo = inv_T(A) @ Q @ inv_T(C)
            groups[tuple(insts) + (chain[i][1], chain[k][1])].append((Bo, Mid))
        for (u, w, inv_u, inv_w), eqs in sorted(groups.items(), key=lambda kv: -len(kv[1])):
            sol = solve_pair(eqs)
            if sol is None:
                continue
            U, W = sol
            self.est[u] = inv_T(U) if inv_u else U
            self.est[w] = inv_T(W) if inv_w else W
            return True
        return False

    def unknown_rigid(self) -> list:
        seen = []
        for ref, chain, _ in self.items:
            for f, _inv in chain:
                inst = self.instance(f, ref.config)
                if inst is not None and inst[1] is None and inst not in self.est and inst not in seen:
                    seen.append(inst)
        return seen

    def complete(self) -> bool:
        for ref, chain, _ in self.items:
            if any(M is None for M in self.mats(ref, chain)):
                return False
        return True

    def run(self, depth: int = 0) -> bool:
        """Propagate; returns True if a guess was needed."""
        guessed = False
        while True:
            self.direct()
            if self.complete():
                return guessed
            if self.pairs():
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
            saved = dict(self.est)
            for R in rots:
                self.est = dict(saved)
                self.est[inst] = make_T(R, np.zeros(3))
                self.run(depth + 1)
                score = self.score()
                if best is None or score < best[0]:
                    best = (score, dict(self.est))
            self.est = best[1]
            return True

    def score(self) -> float:
        tot, n = 0.0, 0
        for ref, chain, Q in self.items:
            mats = self.mats(ref, chain)
            if Q is None or any(M is None for M in mats):
                tot += 10.0
                n += 1
                continue
            T = np.eye(4)
            for M in mats:
                T = T @ M
            D = inv_T(Q) @ T
            ang = np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))
            tot += ang**2 + (np.linalg.norm(D[:3, 3]) / self.L) ** 2
            n += 1
        return tot / max(n, 1)


def solve_pair(eqs):
    """Solve ``B_o = U M_o W`` for constant poses U, W; None when degenerate."""
    if len(eqs) < 2:
        return None
    # rotations: U^T B = M W  ->  X B - M Z = 0 with X = U^T, Z = W
    rows = []
    for B, M in eqs:
        RB, RM = B[:3, :3], M[:3, :3]
        rows.append(np.hstack([np.kron(RB.T, np.eye(3)), -np.kron(np.eye(3), RM)]))
    A = np.vstack(rows)
    _, s, vt = np.linalg.svd(A)
    if s[-2] < 1e-3 * s[0]:
        return None  # null space larger than one: the middle motion is degenerate
    x = vt[-1]
    X = x[:9].reshape(3, 3, order="F")
    Z = x[9:].reshape(3, 3, order="F")
    if np.linalg.det(X) < 0:
        X, Z = -X, -Z
    RU = project_rotation(X).T
    RW = project_rotation(Z)
    # translations: t_B = RU (RM t_W + t_M) + t_U
    Am, bm = [], []
    for B, M in eqs:
        Am.append(np.hstack([np.eye(3), RU @ M[:3, :3]]))
        bm.append(B[:3, 3] - RU @ M[:3, 3])
    sol, *_ = np.linalg.lstsq(np.vstack(Am), np.concatenate(bm), rcond=None)
    return make_T(RU, sol[:3]), make_T(RW, sol[3:])


def scene_size(problem: Problem) -> float:
    """Largest camera-target distance among the hints (or the target extent)."""
    d = [np.linalg.norm(ob.initial_pose[:3, 3]) for _, _, _, ob in problem.obs.iter_observations()
         if ob.initial_pose is not None]
    if d:
        return float(max(d))
    ext = [np.ptp(ob.target_points, axis=0).max() for _, _, _, ob in problem.obs.iter_observations()]
    return float(max(ext) * 5 if ext else 1.0)


def initial_values(problem: Problem, L: float | None = None) -> tuple[dict, list[str]]:
    """Initial numpy values of every variable, from the hints; and notes on how."""
    notes: list[str] = []
    L = scene_size(problem) if L is None else L
    missing = [
        f"configurations[{r.config}].observations[{r.index}]"
        for r in problem.refs
        if problem.obs.configurations[r.config].observations[r.index].initial_pose is None
        and (r.cam_path or r.tgt_path)
    ]
    init: dict = intrinsics_from_hints(problem)
    prop = _Propagator(problem, L)
    guessed = prop.run()
    if not prop.complete():
        where = "; ".join(missing[:3]) if missing else "the tree"
        raise InputError(
            f"{problem.obs.source}: cannot compute initial values from the hints "
            f"(initial_pose missing or insufficient at {where}); the hint-free initializer "
            "is not implemented yet"
        )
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
        notes.append("initial values: a rigid edge was guessed (24 cube rotations) and refined "
                     "by a pose-level fit to the hints")
        init = refine_poses(problem, init, L)
    return init, notes


def refine_poses(problem: Problem, init: dict, L: float) -> dict:
    """Least-squares fit of all pose/joint variables to the ``initial_pose`` hints."""
    import gtsam

    from .factors.pose_residual import make_pose_factor

    graph = gtsam.NonlinearFactorGraph()
    vals = gtsam.Values()
    kinds = problem.kinds
    keys = set()
    for ref in problem.refs:
        ob = problem.obs.configurations[ref.config].observations[ref.index]
        if ob.initial_pose is None:
            continue
        terms = problem.chain(ref)
        f = make_pose_factor(terms, ob.initial_pose, L, kinds)
        if f is None:
            continue
        graph.add(f)
        keys.update(f.keys())
    for k in keys:
        insert_value(vals, k, kinds[k], init[k])
    params = gtsam.LevenbergMarquardtParams()
    params.setDiagonalDamping(True)
    params.setMaxIterations(100)
    res = gtsam.LevenbergMarquardtOptimizer(graph, vals, params).optimize()
    out = dict(init)
    from .factors.values import read_value

    for k in keys:
        out[k] = read_value(res, k, kinds[k])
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

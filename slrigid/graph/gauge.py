"""graph layer: gauge freedoms of a kinematic tree, and their minimal fixing.

A gauge freedom is a change of variables that leaves every prediction unchanged. In a
kinematic tree each one is a re-definition of the coordinates of some frames: frame ``F``
is moved by ``G_F = Exp(delta_F)``, every edge ``parent_T_F`` becomes
``G_P^-1 parent_T_F G_F``. The change is invisible to the data when

- frames holding a camera or a target do not move (``delta = 0``): the pixels and the
  target points are expressed in them;
- every edge either absorbs the change (a ``rigid`` or ``casual`` pose takes any value; a
  joint with an unknown value absorbs motion along its own generator; an unknown gain
  absorbs motion proportional to the measured value), or is left unchanged, which for a
  known edge ``E`` means ``delta_F = Ad(E^-1) delta_P`` in every configuration.

The infinitesimal gauge space is the null space of these linear conditions on all
``delta_F`` (the world included) and the gains. For a revolute joint between two unknown
rigid links, it holds the rotation about and translation along the joint axis; for a
target hanging off a base joint, the same two directions of the world frame.

The freedoms are fixed minimally: as many tangent coordinates of estimated variables as
there are gauge directions are pinned by tight priors at their initial values, chosen by
column-pivoted QR of the gauge basis (preferring rigid links over per-configuration
poses). A pinned coordinate meets each gauge orbit once (locally), so the optimum of the
reprojection error is unchanged and no direction with information is constrained.

This finds the gauge freedoms that come from the tree. Directions that the *data* leave
undetermined (e.g. two cameras linked by nothing observed) are not gauge; the solver
detects them numerically (``slrigid.calibrate``) and refuses the problem.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..factors.chain import joint_matrix, joint_twist
from ..factors.priors import make_pin_factor
from ..geometry import adjoint, inv_T
from ..model.problem import Problem
from ..model.setup import WORLD

_COMP = ("omega_x", "omega_y", "omega_z", "v_x", "v_y", "v_z")


@dataclass
class GaugeReport:
    dof: int
    freedoms: list[dict] = field(default_factory=list)  # per top frame, in words
    pins: list[dict] = field(default_factory=list)  # (key, kind, rows, sigma, text)

    def lines(self) -> list[str]:
        if self.dof == 0:
            return ["no gauge freedom"]
        out = []
        for f in self.freedoms:
            out.append(f"{f['dof']} dof of frame {f['frame']!r}: " + "; ".join(f["generators"]))
        out.append("fixed by pinning: " + ", ".join(p["text"] for p in self.pins))
        return out

    def to_dict(self) -> dict:
        return {
            "dof": self.dof,
            "freedoms": self.freedoms,
            "pinned": [p["text"] for p in self.pins],
        }


def joint_generator(joint) -> np.ndarray:
    """Tangent direction ``[omega, v]`` moved by a unit change of a revolute/prismatic joint."""
    return joint_twist(joint.type, joint.axis)


def _describe_twists(W: np.ndarray, L: float) -> list[str]:
    """Words for a basis of twists ``W`` (6, m) in one frame's coordinates."""
    out: list[str] = []
    m = W.shape[1]
    if m == 0:
        return out
    Om = W[:3]
    u, s, vt = np.linalg.svd(Om)
    r = int(np.sum(s > 1e-9 * max(1.0, s.max() if s.size else 1.0)))
    trans = W @ vt[r:].T  # pure translations
    rots = W @ vt[:r].T
    for i in range(rots.shape[1]):
        w, v = rots[:3, i], rots[3:, i]
        # remove components along the pure translations
        for j in range(trans.shape[1]):
            tj = trans[3:, j] / np.linalg.norm(trans[3:, j])
            v = v - (v @ tj) * tj
        n = np.linalg.norm(w)
        if w[np.argmax(np.abs(w))] < 0:  # a basis vector's sign is arbitrary: say it one way
            w, v = -w, -v
        axis = w / n
        p = np.cross(w, v) / n**2
        pitch = (w @ v) / n**2
        ax_, at_ = (np.round(axis, 4) + 0.0).tolist(), (np.round(p, 4) + 0.0).tolist()  # no -0.0
        txt = f"rotation about axis {ax_} through {at_}"
        if abs(pitch) > 1e-6 * L:
            txt += f" (screw, pitch {pitch:.4g} per rad)"
        out.append(txt)
    for j in range(trans.shape[1]):
        d = trans[3:, j] / np.linalg.norm(trans[3:, j])
        d = -d if d[np.argmax(np.abs(d))] < 0 else d
        out.append(f"translation along {(np.round(d, 4) + 0.0).tolist()}")
    return out


def analyse_gauge(problem: Problem, init: dict, scene_size: float, pin_sigma: float = 1e-6):
    """Find the gauge freedoms of ``problem`` at the values ``init`` and choose pins.

    Parameters
    ----------
    problem : Problem
    init : dict
        key -> numpy value of every variable (4x4 pose, float, intrinsics vector).
    scene_size : float
        Length scale used to compare rotations [rad] with translations [length unit].
    pin_sigma : float
        Prior sigma of a pinned coordinate, relative (rad, or ``scene_size`` units).

    Returns
    -------
    GaugeReport
    """
    setup = problem.setup
    used = problem.used_configs
    frames = [WORLD] + [f.name for f in setup.frames if f.name in used]
    fidx = {f: i for i, f in enumerate(frames)}
    scale_vars = [v for v in problem.variables if v.role == "scale"]
    sidx = {v.name: 6 * len(frames) + i for i, v in enumerate(scale_vars)}
    ncol = 6 * len(frames) + len(scale_vars)
    L = float(scene_size) if scene_size > 0 else 1.0
    D = np.array([1, 1, 1, 1 / L, 1 / L, 1 / L])

    rows: list[np.ndarray] = []

    def cond(F, P, E, absorb=None, scale_gen=None):
        """Rows of  delta_F - Ad(E^-1) delta_P (- scale_gen ds) in span(absorb)."""
        M = np.zeros((6, ncol))
        M[:, 6 * fidx[F] : 6 * fidx[F] + 6] = np.eye(6)
        M[:, 6 * fidx[P] : 6 * fidx[P] + 6] = -adjoint(inv_T(E))
        if scale_gen is not None:
            col, g = scale_gen
            M[:, col] = -g
        if absorb is not None:
            a = absorb / np.linalg.norm(absorb)
            M = M - np.outer(a, a @ M)
        rows.append(M)

    pinned_frames = {setup.camera(c).frame for c in {r.camera for r in problem.refs}}
    pinned_frames |= {setup.target(t).frame for t in {r.target for r in problem.refs}}
    for F in pinned_frames:
        M = np.zeros((6, ncol))
        M[:, 6 * fidx[F] : 6 * fidx[F] + 6] = np.eye(6)
        rows.append(M)

    for f in setup.frames:
        if f.name not in used:
            continue
        j = f.joint
        if j.type in ("rigid", "casual"):
            continue
        for ci in used[f.name]:
            cfg = problem.obs.configurations[ci]
            if j.type in ("fixed", "measured"):
                E = j.pose if j.type == "fixed" else cfg.measured[f.name]
                E = np.eye(4) if E is None else np.asarray(E, dtype=float)
                cond(f.name, f.parent, E)
                continue
            qv = problem.var("value", f.name, ci)
            sv = problem.var("scale", f.name)
            q = init[qv.key] if qv is not None else float(cfg.measured[f.name])
            s = init[sv.key] if sv is not None else 1.0
            E = joint_matrix(j.type, np.asarray(j.axis, float), s * q + j.offset)
            g = joint_generator(j)
            absorb = g if (qv is not None and j.value == "unknown") else None
            scale_gen = (sidx[f.name], g * q) if sv is not None else None
            cond(f.name, f.parent, E, absorb=absorb, scale_gen=scale_gen)

    C = np.vstack(rows) if rows else np.zeros((0, ncol))
    # scale columns/rows so rotations and translations compare
    Dc = np.concatenate([np.tile(D, len(frames)), np.ones(len(scale_vars))])
    Cs = C / Dc[None, :]  # unknown is Dc * delta
    Cs = Cs * np.tile(D, len(rows))[:, None] if len(rows) else Cs
    if C.shape[0]:
        # frames holding a camera or target do not move: their columns are zero in the null
        # space, so it is sought in the other columns only; a tall matrix is first reduced
        # to its (square) R factor, which has the same singular values (keeps the SVD small
        # for rigs with many cameras or configurations)
        keep = np.ones(ncol, dtype=bool)
        for F in pinned_frames:
            keep[6 * fidx[F] : 6 * fidx[F] + 6] = False
        Cr = Cs[:, keep]
        Cr = Cr[np.any(Cr != 0.0, axis=1)]
        if Cr.shape[0] > Cr.shape[1]:
            Cr = np.linalg.qr(Cr, mode="r")
        if Cr.shape[0]:
            _, sv_, vt = np.linalg.svd(Cr, full_matrices=True)
            smax = sv_.max() if sv_.size else 1.0
            rank = int(np.sum(sv_ > 1e-9 * max(1.0, smax)))
            Nk = vt[rank:].T
        else:
            Nk = np.eye(int(keep.sum()))
        Ns = np.zeros((ncol, Nk.shape[1]))
        Ns[keep] = Nk
    else:
        Ns = np.eye(ncol)
    N = Ns / Dc[:, None]  # back to delta units
    k = N.shape[1]
    report = GaugeReport(dof=k)
    if k == 0:
        return report

    # ------------------------------------------------ effect on variable tangents
    cols = []  # (variable, row index within tangent, weight)
    blocks = []
    for v in problem.variables:
        if v.role in ("rigid", "casual"):
            f = setup.frame(v.name)
            X = init[v.key]
            dF = N[6 * fidx[f.name] : 6 * fidx[f.name] + 6]
            dP = N[6 * fidx[f.parent] : 6 * fidx[f.parent] + 6]
            tau = dF - adjoint(inv_T(X)) @ dP
            blocks.append(tau * D[:, None])
            w = 1.0 if v.role == "rigid" else 0.5
            cols += [(v, r, w) for r in range(6)]
        elif v.role == "value":
            f = setup.frame(v.name)
            j = f.joint
            if j.value != "unknown":
                blocks.append(np.zeros((1, k)))
            else:
                sv = problem.var("scale", f.name)
                s = init[sv.key] if sv is not None else 1.0
                E = joint_matrix(j.type, np.asarray(j.axis, float), s * init[v.key] + j.offset)
                dF = N[6 * fidx[f.name] : 6 * fidx[f.name] + 6]
                dP = N[6 * fidx[f.parent] : 6 * fidx[f.parent] + 6]
                r = dF - adjoint(inv_T(E)) @ dP
                g = joint_generator(j)
                dq = (g @ r) / s
                blocks.append((dq if j.type == "revolute" else dq / L)[None, :])
            cols.append((v, 0, 0.7))
        elif v.role == "scale":
            blocks.append(N[sidx[v.name]][None, :])
            cols.append((v, 0, 0.3))
        else:
            blocks.append(np.zeros((v.dim, k)))
            cols += [(v, r, 0.0) for r in range(v.dim)]
    Nv = np.vstack(blocks)
    weights = np.array([w * (1.0 - 1e-6 * i) for i, (_, _, w) in enumerate(cols)])

    # ------------------------------------------------ column-pivoted QR on Nv^T
    A = (Nv * weights[:, None]).T.copy()  # k x n
    chosen: list[int] = []
    Q = []
    for _ in range(k):
        norms = np.linalg.norm(A, axis=0)
        norms[chosen] = -1
        c = int(np.argmax(norms))
        if norms[c] < 1e-9:
            break
        q = A[:, c] / norms[c]
        Q.append(q)
        A = A - np.outer(q, q @ A)
        chosen.append(c)
    by_var: dict[int, list[int]] = {}
    for c in chosen:
        v, r, _ = cols[c]
        by_var.setdefault(v.key, []).append(r)
    for key, rws in by_var.items():
        v = problem.var_by_key(key)
        rws = sorted(rws)
        if v.kind == "pose":
            sig = [pin_sigma if r < 3 else pin_sigma * L for r in rws]
            names = [_COMP[r] for r in rws]
        else:
            f = setup.frame(v.name)
            lin = v.role == "value" and f.joint.type == "prismatic"
            sig = [pin_sigma * (L if lin else 1.0)]
            names = ["value"]
        report.pins.append(
            {
                "key": key,
                "kind": v.kind,
                "rows": rws,
                "sigma": sig,
                "text": f"{v.label(problem)} [{', '.join(names)}]",
            }
        )

    # ------------------------------------------------ words, per top frame
    depth = {WORLD: 0}
    for f in setup.frames:
        if f.name in used:
            depth[f.name] = len(setup.path_from_world(f.name))
    order = sorted(frames, key=lambda f: (depth[f], fidx[f]))
    remaining = N.copy()
    for F in order:
        blk = remaining[6 * fidx[F] : 6 * fidx[F] + 6]
        u, s, vt = np.linalg.svd(blk * D[:, None], full_matrices=True)
        r = int(np.sum(s > 1e-7))
        if r == 0:
            continue
        W = blk @ vt[:r].T
        report.freedoms.append(
            {"frame": F, "dof": r, "generators": _describe_twists(W, L)}
        )
        remaining = remaining @ vt[r:].T
        if remaining.shape[1] == 0:
            break
    if remaining.shape[1] and scale_vars:
        report.freedoms.append({"frame": "(joint gains)", "dof": remaining.shape[1],
                                "generators": ["joint gains"]})
    return report


def add_pins(graph, report: GaugeReport, init: dict, scale: float = 1.0):
    """Add the pinning priors of a gauge report to a factor graph, their sigmas times
    ``scale``."""
    for p in report.pins:
        graph.add(make_pin_factor(p["key"], p["kind"], init[p["key"]], p["rows"],
                                  np.asarray(p["sigma"], dtype=float) * scale))

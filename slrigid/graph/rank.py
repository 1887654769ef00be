"""Graph layer: what the data determine: the numerical rank of the Gauss-Newton Hessian at
a point (gauge pinned), its null space said in words, and the refusal of an undetermined
problem, one function that ``calibrate`` and ``slrigid check`` both call.

The null space of the scaled Gauss-Newton Hessian is split per variable and said in words
("rotation of `camera2` about [0, 0, 1] in `world` coordinates", "intrinsics of
`camera1`: fx, fy"). Above ``model.limits.MAX_DENSE`` parameters the dense check is skipped.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from ..errors import UndeterminedError
from ..factors.values import read_value
from ..model.limits import MAX_DENSE
from ..model.problem import Problem
from .build import ordering

REL_TOL = 1e-10  # eigenvalue threshold, relative to max(largest eigenvalue, 1), scaled Hessian
EMPTY_COL = 1e-20  # a scaled Hessian diagonal this far below the largest carries no information


@dataclass
class Direction:
    """One basis vector of the undetermined subspace, in words."""

    words: str
    variables: list[str]


def _scales(problem: Problem, vals, L: float) -> np.ndarray:
    scale = []
    for v in problem.variables:
        if v.kind == "pose":
            scale += [1, 1, 1, L, L, L]
        elif v.role == "intrinsics":
            x = np.abs(read_value(vals, v.key, v.kind))
            scale += [max(x[0], 1.0) if i < 5 else 1.0 for i in range(v.dim)]
        else:
            scale += [1.0] * v.dim
    return np.array(scale, dtype=float)


def null_space(problem: Problem, graph, vals, L: float, max_dense: int = MAX_DENSE):
    """Basis (n, k) of the undetermined directions in scaled, normalised coordinates, or None
    when the problem is too large for the dense check."""
    n = sum(v.dim for v in problem.variables)
    if n > max_dense:
        return None
    H, _ = graph.linearize(vals).hessian(ordering(problem))
    s = _scales(problem, vals, L)
    Hs = H * s[:, None] * s[None, :]
    # normalise by the diagonal, floored at EMPTY_COL of the largest: a column carrying no
    # information must stay near zero, not be blown up into noise of unit size
    dg = np.diag(Hs)
    d = np.sqrt(np.maximum(dg, EMPTY_COL * max(float(dg.max(initial=0.0)), 1e-300)))
    Hn = Hs / d[:, None] / d[None, :]
    if _clearly_determined(Hn, REL_TOL):
        return np.zeros((n, 0))
    w, V = np.linalg.eigh(Hn)
    return V[:, w < REL_TOL * max(w.max(), 1.0)]


def _clearly_determined(Hn: np.ndarray, rel: float) -> bool:
    """True when every eigenvalue of ``Hn`` exceeds ``rel * max(g, 1)``, ``g`` the Gershgorin
    bound (>= lambda_max), without an eigendecomposition: for a symmetric matrix,
    elimination without pivoting (``diag_pivot_thresh=0``) under a symmetric fill-reducing
    ordering succeeds with positive pivots iff it is positive definite (Sylvester). SuperLU
    keeps this near linear in the parameters on block-sparse rigs (a dense Cholesky is
    O(n^3): bench/micro.py check). False leaves the decision, and the naming of the
    directions, to the dense eigendecomposition."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla

    n = len(Hn)
    if n == 0:
        return True
    g = float(np.max(np.sum(np.abs(Hn), axis=1)))
    M = sp.csc_matrix(Hn - rel * max(g, 1.0) * np.eye(n))
    try:
        lu = sla.splu(M, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                      options={"SymmetricMode": True})
    except RuntimeError:  # exactly singular
        return False
    if not np.array_equal(lu.perm_r, lu.perm_c):  # an off-diagonal pivot was taken
        return False
    return bool(np.all(lu.U.diagonal() > 0))


def _vec(x) -> str:
    x = np.asarray(x, float)
    x = x / np.linalg.norm(x)
    if x[np.argmax(np.abs(x))] < 0:
        x = -x
    return "[" + ", ".join(f"{c:.3g}" for c in np.round(x, 3) + 0.0) + "]"


def who(problem: Problem, v) -> str:
    if v.role == "intrinsics":
        return f"intrinsics of `{v.name}`"
    cfg = "" if v.config is None else f" in configuration {problem.obs.configurations[v.config].id}"
    if v.role == "value":
        j = problem.setup.frame(v.name).joint
        what = "angle" if j.type == "revolute" else "position"
        return f"{what} of joint `{v.name}`{cfg}"
    if v.role == "scale":
        return f"gain of joint `{v.name}`"
    return f"pose of `{v.name}`{cfg}"


def describe_null_space(problem: Problem, N: np.ndarray, vals) -> tuple[list[str], list[Direction]]:
    """Per-variable summary lines and per-direction words for a null-space basis ``N``."""
    lines: list[str] = []
    offs = np.cumsum([0] + [v.dim for v in problem.variables])
    involved = []
    for v, a in zip(problem.variables, offs[:-1], strict=True):
        B = N[a : a + v.dim]
        if np.linalg.norm(B) < 1e-6:
            continue
        involved.append(v)
        parent = problem.setup.frame(v.name).parent if v.kind == "pose" else None
        if v.kind == "pose":
            R = read_value(vals, v.key, "pose")[:3, :3]
            for part, rows, kind in (("rotation", slice(0, 3), "about"), ("translation", slice(3, 6),
                                                                            "along")):
                P = B[rows]
                sv = np.linalg.svd(P, compute_uv=False)
                r = int(np.sum(sv > 1e-3 * max(float(np.linalg.norm(B)), 1e-300)))
                if r == 0:
                    continue
                if r == 1:
                    u = np.linalg.svd(P)[0][:, 0]
                    lines.append(f"{part} of `{v.name}`{_cfg(problem, v)} {kind} {_vec(R @ u)} in "
                                 f"`{parent}` coordinates")
                else:
                    lines.append(f"{part} of `{v.name}`{_cfg(problem, v)} ({r} dof)")
        elif v.role == "intrinsics":
            cam = problem.setup.groups()[v.name][0]
            big = [n for n, row in zip(cam.param_names, B, strict=True)
                   if np.linalg.norm(row) > 0.1 * np.abs(B).max()]
            lines.append(f"{who(problem, v)}: {', '.join(big)}")
        else:
            lines.append(who(problem, v))
    lines = compress(lines)
    dirs = []
    for k in range(N.shape[1]):
        col = N[:, k]
        names = []
        for v, a in zip(problem.variables, offs[:-1], strict=True):
            if np.linalg.norm(col[a : a + v.dim]) > 0.1:
                names.append(v.label(problem))
        dirs.append(Direction(" + ".join(compress(names)), names))
    return lines, dirs


def _cfg(problem: Problem, v) -> str:
    return "" if v.config is None else f" in configuration {problem.obs.configurations[v.config].id}"


def compress(lines: list[str]) -> list[str]:
    """Merge lines that differ only by their configuration."""
    groups: dict[str, list[str]] = {}
    for ln in lines:
        m = re.search(r"(?: in configuration |@)(\S+?)(?=\s|$)", ln)
        key = ln if m is None else ln[: m.start()] + "\0" + ln[m.end():]
        groups.setdefault(key, []).append(m.group(1) if m else "")
    out = []
    for key, cfgs in groups.items():
        if "\0" not in key:
            out.append(key)
        elif len(cfgs) == 1:
            out.append(key.replace("\0", f" in configuration {cfgs[0]}"))
        else:
            out.append(key.replace("\0", f" in {len(cfgs)} configurations ({', '.join(cfgs[:3])}"
                                   + (", ..." if len(cfgs) > 3 else "") + ")"))
    return out


def static_joints(problem: Problem) -> list[tuple[str, float]]:
    """Measured revolute/prismatic joints whose value never changes over the configurations
    that use them: ``(frame, value)`` (radians or length)."""
    out = []
    for f in problem.setup.frames:
        j = f.joint
        if not j.is_scalar_joint or j.value != "measured" or f.name not in problem.used_configs:
            continue
        vals = {float(problem.obs.configurations[c].measured[f.name])
                for c in problem.used_configs[f.name]}
        if len(vals) == 1:
            out.append((f.name, vals.pop()))
    return out


def undetermined_error(problem: Problem, graph, vals, L: float) -> UndeterminedError | None:
    """The refusal ``calibrate`` raises for a rank-deficient problem, or None."""
    N = null_space(problem, graph, vals, L)
    if N is None or N.shape[1] == 0:
        return None
    lines, _ = describe_null_space(problem, N, vals)
    return UndeterminedError(refusal_text(problem, N.shape[1], lines))


def refusal_text(problem: Problem, n_directions: int, lines: list[str],
                 degenerate: list[str] | None = None) -> str:
    """The words of a refusal of an undetermined problem (``calibrate``'s, exit 2): the
    per-variable ``lines`` of :func:`describe_null_space` and what explains them."""
    text = (f"{problem.obs.source}: the data leave {n_directions} direction(s) undetermined "
            "(beyond the gauge freedoms, which are fixed): " + "; ".join(lines))
    if degenerate:
        text += ". Degenerate data: " + "; ".join(degenerate)
    return text + " (run `slrigid check` for the full report)"

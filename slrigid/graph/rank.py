"""Graph layer: what the data determine: the numerical rank of the Gauss-Newton Hessian at
a point (gauge pinned), its null space said in words, and the refusal of an undetermined
problem, one function that ``calibrate`` and ``slrigid check`` both call.

The null space of the scaled Gauss-Newton Hessian is split per variable and said in words
("rotation of `camera2` about [0, 0, 1] in `world` coordinates", "intrinsics of
`camera1`: fx, fy"). The Hessian is sparse; its directions are found by a dense
eigendecomposition up to ``model.limits.MAX_DENSE`` parameters, by sparse shift-invert
Lanczos above.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from ..errors import UndeterminedError
from ..factors.values import read_value
from ..model.limits import MAX_DENSE
from ..model.problem import Problem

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


def hessian_sparse(problem: Problem, graph, vals):
    """The Gauss-Newton Hessian ``J^T J`` at ``vals``, sparse (n, n) in ``problem.variables``
    order: the sum of each linearised factor's dense information block (``A^T A`` over its
    few keys), so memory grows with the factors' blocks, not with the Jacobian's rows (3200
    stereo frames: 2.4 M entries, against 13 M Jacobian entries)."""
    import scipy.sparse as sp

    start, dim = {}, {}
    a = 0
    for v in problem.variables:
        start[v.key], dim[v.key] = a, v.dim
        a += v.dim
    n = a
    rows, cols, data = [], [], []
    lin = graph.linearize(vals)
    for i in range(lin.size()):
        f = lin.at(i)
        if f is None:
            continue
        idx = np.concatenate([np.arange(start[k], start[k] + dim[k]) for k in f.keys()])
        m = len(idx)
        rows.append(np.repeat(idx, m))
        cols.append(np.tile(idx, m))
        data.append(np.asarray(f.information()).ravel())
    if not data:
        return sp.csc_matrix((n, n))
    # duplicates (blocks of several factors on one pair of variables) are summed
    return sp.csc_matrix((np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(n, n))


def null_space(problem: Problem, graph, vals, L: float, max_dense: int = MAX_DENSE):
    """Basis (n, k) of the undetermined directions in scaled, normalised coordinates; None
    when the check is off (``max_dense`` <= 0) or the sparse eigen-search fails.

    The Hessian is sparse throughout: the common case, every direction determined, is
    decided by one sparse factorisation (:func:`_clearly_determined`). Otherwise the
    directions come from a dense eigendecomposition up to ``max_dense`` parameters and from
    a shift-invert Lanczos search of the smallest eigenvalues above it
    (:func:`_small_eigenvectors`)."""
    import scipy.sparse as sp

    n = sum(v.dim for v in problem.variables)
    if max_dense <= 0:
        return None
    if n == 0:
        return np.zeros((0, 0))
    H = hessian_sparse(problem, graph, vals)
    s = _scales(problem, vals, L)
    Hs = sp.diags(s) @ H @ sp.diags(s)
    # normalise by the diagonal, floored at EMPTY_COL of the largest: a column carrying no
    # information must stay near zero, not be blown up into noise of unit size
    dg = Hs.diagonal()
    d = np.sqrt(np.maximum(dg, EMPTY_COL * max(float(dg.max(initial=0.0)), 1e-300)))
    Hn = (sp.diags(1.0 / d) @ Hs @ sp.diags(1.0 / d)).tocsc()
    if _clearly_determined(Hn, REL_TOL):
        return np.zeros((n, 0))
    if n <= max_dense:
        w, V = np.linalg.eigh(Hn.toarray())
        return V[:, w < REL_TOL * max(w.max(), 1.0)]
    return _small_eigenvectors(Hn, REL_TOL)


def _small_eigenvectors(Hn, rel: float, k0: int = 8):
    """Eigenvectors of the sparse PSD ``Hn`` whose eigenvalues are below ``rel * max(lambda_max,
    1)``, by shift-invert Lanczos (``eigsh``, shift just below 0) over a growing number k of
    the smallest eigenvalues, until one of them is above the threshold; None if it fails."""
    import scipy.sparse.linalg as sla

    n = Hn.shape[0]
    try:
        lam_max = float(sla.eigsh(Hn, k=1, which="LA", return_eigenvectors=False,
                                  tol=1e-3)[0])
        tol = rel * max(lam_max, 1.0)
        k = min(k0, n - 1)
        while True:
            w, V = sla.eigsh(Hn, k=k, sigma=-1e-6, which="LM")
            if w.max() >= tol or k >= n - 1:
                return V[:, w < tol]
            k = min(2 * k, n - 1)
            if k > 512:  # hundreds of free directions: give up (reported as not converged)
                return None
    except (sla.ArpackNoConvergence, RuntimeError, ValueError):
        return None


def _clearly_determined(Hn, rel: float) -> bool:
    """True when every eigenvalue of the sparse symmetric ``Hn`` exceeds ``rel * max(g, 1)``,
    ``g`` the Gershgorin bound (>= lambda_max), without an eigendecomposition: for a
    symmetric matrix, elimination without pivoting (``diag_pivot_thresh=0``) under a
    symmetric fill-reducing ordering succeeds with positive pivots iff it is positive
    definite (Sylvester). SuperLU keeps this near linear in the parameters on block-sparse
    rigs (a dense Cholesky is O(n^3): bench/micro.py check). False leaves the decision, and
    the naming of the directions, to the eigendecomposition."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla

    n = Hn.shape[0]
    if n == 0:
        return True
    g = float(np.max(np.asarray(abs(Hn).sum(axis=1)).ravel()))
    M = sp.csc_matrix(Hn - rel * max(g, 1.0) * sp.identity(n, format="csc"))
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

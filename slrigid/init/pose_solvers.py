"""Initialiser layer: the pose solvers of the kinematic estimation (``slrigid.initialize``):
averaging, the robust choice between PnP alternatives, AX = XB for one unknown edge and
AX = ZB for two.

All take and return 4x4 numpy transforms; ``L`` is the scene size that weighs translation
against rotation (rotation [rad] + translation / L).
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from ..geometry import (
    adjoint_stack,
    inv_T,
    inv_T_stack,
    make_T,
    project_rotation,
    rot_axis_angle,
    skew_stack,
    so3_exp,
    so3_log_stack,
)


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


def _step(T: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """``T [Exp(w), v]``: a pose moved by a 6-vector ``(w, v)``, rotation and translation
    apart (the hand-eye refinement's perturbation)."""
    return T @ make_T(so3_exp(xi[:3]), xi[3:6])


def _pair_eval(U, W, eqs, L):
    """``(residual, E, C, rotation vectors of E)`` of ``E_o = B_o^-1 U M_o W``, ``C = M W``."""
    Binv, M = eqs
    C = M @ W
    E = Binv @ (U @ C)
    rv = so3_log_stack(E[:, :3, :3])
    return np.concatenate([rv, E[:, :3, 3] / L], axis=1).ravel(), E, C, rv


def _pair_residual(U, W, eqs, L) -> np.ndarray:
    """Per equation ``(log R_E, t_E / L)`` of ``E_o = B_o^-1 U M_o W``, flattened (6 n)."""
    return _pair_eval(U, W, eqs, L)[0]


def _so3_jr_inv(phi: np.ndarray) -> np.ndarray:
    """Inverse right Jacobians of SO(3) at rotation vectors (n, 3): ``log(R exp(d)) ~
    log(R) + Jr^-1 d``."""
    th = np.sqrt(np.einsum("ni,ni->n", phi, phi))
    K = skew_stack(phi)
    small = th < 1e-4
    ts = np.where(small, 1.0, th)
    with np.errstate(all="ignore"):
        c = np.where(small, 1.0 / 12.0 + th**2 / 720.0,
                     1.0 / ts**2 - (1.0 + np.cos(ts)) / (2.0 * ts * np.sin(ts)))
    return np.eye(3) + 0.5 * K + c[:, None, None] * (K @ K)


def _pair_jacobian(U, W, eqs, L, ev=None) -> np.ndarray:
    """Jacobian (6 n, 12) of :func:`_pair_residual` in the right perturbations
    ``U [exp(w), v]`` and ``W [exp(w), v]`` (``ev``: :func:`_pair_eval` at (U, W), if known).

    With ``E = B^-1 U M W``: a perturbation of W moves E on the right by itself, one of U
    by its adjoint through ``C = M W``; the residual ``(log R_E, t_E / L)`` changes by
    ``Jr^-1(log R_E)`` in rotation and ``R_E / L`` in translation."""
    _, E, C, rv = _pair_eval(U, W, eqs, L) if ev is None else ev
    n = len(E)
    Jd = np.zeros((n, 6, 6))
    Jd[:, :3, :3] = _so3_jr_inv(rv)
    Jd[:, 3:, 3:] = E[:, :3, :3] / L
    J = np.concatenate([Jd @ adjoint_stack(inv_T_stack(C)), Jd], axis=2)
    return J.reshape(6 * n, 12)


#: relative decrease of the hand-eye cost below which its refinement stops: it only starts
#: the pose-level fit and the solve (the shared facing phones: 2 iterations instead of 5 at
#: 1e-10; the ladybug: 6 instead of 14). Measured at 1e-6 and 1e-4 on the shared datasets
#: (every variant), the synthetic rigs and the robustness cases of tests/test_init_corners.py
#: (seeds 1-2): the same LM iterations to the same RMS in all 37 solves
PAIR_TOL = 1e-4


def _pair_refine(U, W, eqs, L, iterations: int = 20, ev=None, J=None):
    """Levenberg-Marquardt on ``B_o^-1 U M_o W = I`` (rotation [rad], translation / L);
    returns ``(U, W, cost, J)`` with the Jacobian at the end point. ``ev``, ``J``:
    :func:`_pair_eval` and :func:`_pair_jacobian` at the start, if known."""
    lam = 1e-3
    ev = _pair_eval(U, W, eqs, L) if ev is None else ev
    r = ev[0]
    cost = float(r @ r)
    for it in range(iterations):
        if it or J is None:
            J = _pair_jacobian(U, W, eqs, L, ev)
        H, g = J.T @ J, J.T @ r
        done = False
        while True:
            step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), g)
            Un, Wn = _step(U, step[:6]), _step(W, step[6:])
            evn = _pair_eval(Un, Wn, eqs, L)
            cn = float(evn[0] @ evn[0])
            if cn < cost:
                done = cost - cn < PAIR_TOL * max(cost, 1e-300)
                U, W, ev, r, cost, lam = Un, Wn, evn, evn[0], cn, max(lam / 10, 1e-9)
                break
            lam *= 10
            if lam > 1e8:
                return U, W, cost, J
        if done:
            break
    return U, W, cost, J


def _pair_translations(RU, RW, eqs):
    # t_B = RU (RM t_W + t_M) + t_U, linear in (t_U, t_W)
    B, M = eqs
    Am = np.empty((len(B), 3, 6))
    Am[:, :, :3] = np.eye(3)
    Am[:, :, 3:] = np.einsum("ij,njk->nik", RU, M[:, :3, :3])
    bm = B[:, :3, 3] - M[:, :3, 3] @ RU.T
    sol, *_ = np.linalg.lstsq(Am.reshape(-1, 6), bm.reshape(-1), rcond=None)
    return make_T(RU, sol[:3]), make_T(RW, sol[3:])


def _pair_linear(eqs):
    """Closed-form rotations (null space of ``X B_o - M_o Z = 0``), or None."""
    B, M = eqs
    RB, RM = B[:, :3, :3], M[:, :3, :3]
    # A has the row blocks [kron(RB^T, I), -kron(I, RM)] per equation; its normal matrix is
    # [[kron(sum RB RB^T, I), -K], [-K^T, kron(I, sum RM^T RM)]], K = sum kron(RB, RM), and
    # with rotations the diagonal blocks are n I: its eigenvalues are n -+ the singular
    # values s_i of K, the smallest one's vector [u_1; v_1] (the top singular vectors of K)
    n = len(RB)
    K = (RB.reshape(n, 9).T @ RM.reshape(n, 9)).reshape(3, 3, 3, 3).transpose(0, 2, 1, 3)
    u, s, vt = np.linalg.svd(K.reshape(9, 9))
    # of A: the second smallest and the largest singular value
    second, top = (np.sqrt(max(n - x, 0.0)) for x in (s[1], -s[0]))
    if second < 1e-3 * top:
        return None
    X = u[:, 0].reshape(3, 3, order="F")
    Z = vt[0].reshape(3, 3, order="F")
    if np.linalg.det(X) < 0:
        X, Z = -X, -Z
    return project_rotation(X).T, project_rotation(Z)


def pose_distance(A: np.ndarray, B: np.ndarray, L: float) -> float:
    """Rotation angle [rad] + translation distance / L between two poses."""
    D = inv_T(A) @ B
    ang = np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))
    return float(ang + np.linalg.norm(D[:3, 3]) / L)


def pose_distances(A: np.ndarray, B: np.ndarray, L: float) -> np.ndarray:
    """:func:`pose_distance` of each pair of two stacks (n, 4, 4)."""
    D = inv_T_stack(A) @ B
    ang = np.arccos(np.clip((np.trace(D[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1))
    t = D[:, :3, 3]
    return ang + np.sqrt(np.einsum("ni,ni->n", t, t)) / L


def robust_picks(problems: list[list[list[np.ndarray]]], L: float, tol: float = 0.15) -> list:
    """For estimates of one transform from several images (each with one or more
    alternatives), the alternative per image that agrees with most of the others: the
    candidate with the most images having an alternative within ``tol`` (rad + length/L)
    wins (ties: earlier alternatives, i.e. the better PnP fits, then earlier images), then
    each image takes its alternative closest to it. ``problems``: many such lists of images'
    alternatives, solved independently; those of one shape (images x alternatives, padded)
    are stacked and solved together (:func:`robust_picks_padded`). Returns the choice per
    image of each problem."""
    out = [None] * len(problems)
    shapes: dict = {}
    for i, groups in enumerate(problems):
        shapes.setdefault((len(groups), max(len(g) for g in groups)), []).append(i)
    for (G, A), which in shapes.items():
        n = len(which)
        C = np.tile(np.eye(4), (n, G, A, 1, 1))
        valid = np.zeros((n, G, A), bool)
        for b, i in enumerate(which):
            for g, alts in enumerate(problems[i]):
                C[b, g, : len(alts)] = alts
                valid[b, g, : len(alts)] = True
        for b, k in zip(which, robust_picks_padded(C, valid, L, tol).tolist(), strict=True):
            out[b] = k
    return out


#: at most this many candidates (image x alternative) have their support counted: above it,
#: the alternatives of evenly spaced images (:func:`candidate_images`). The vote is then
#: linear in the images, not quadratic (3200 stereo frames: the all-pairs distances took
#: 1.5 GB); a consensus of at least half the images has many candidates among them.
MAX_CANDIDATES = 512


def candidate_images(G: int, A: int) -> np.ndarray:
    """The images whose alternatives are candidates in :func:`robust_picks_padded`: all of
    them when ``G * A <= MAX_CANDIDATES``, else ``MAX_CANDIDATES // A`` evenly spaced ones
    (the first and the last included), in order."""
    if G * A <= MAX_CANDIDATES:
        return np.arange(G)
    k = max(MAX_CANDIDATES // A, 2)
    return np.unique(np.linspace(0, G - 1, k).round().astype(int))


def _pose_distance_matrix(Ca: np.ndarray, Cb: np.ndarray, L: float) -> np.ndarray:
    """(n, a, b) rotation angle [rad] + translation distance / L between each pose of
    ``Ca`` (n, a, 4, 4) and each of ``Cb`` (n, b, 4, 4)."""
    n, a, b = Ca.shape[0], Ca.shape[1], Cb.shape[1]
    Ra, Rb = Ca[..., :3, :3].reshape(n, a, 9), Cb[..., :3, :3].reshape(n, b, 9)
    ta, tb = np.ascontiguousarray(Ca[..., :3, 3]), np.ascontiguousarray(Cb[..., :3, 3])
    cos = (Ra @ Rb.transpose(0, 2, 1) - 1.0) / 2.0  # trace(R_a^T R_b) = <R_a, R_b>
    d2 = (np.einsum("nai,nai->na", ta, ta)[:, :, None] + np.einsum("nbi,nbi->nb", tb, tb)[:, None, :]
          - 2.0 * (ta @ tb.transpose(0, 2, 1)))
    return np.arccos(np.clip(cos, -1.0, 1.0)) + np.sqrt(np.maximum(d2, 0.0)) / L


def robust_picks_padded(C: np.ndarray, valid: np.ndarray, L: float, tol: float = 0.15) -> np.ndarray:
    """:func:`robust_picks` of ``n`` problems of one shape: ``C`` (n, images, alternatives,
    4, 4) padded, ``valid`` (n, images, alternatives) True on the real alternatives (every
    image has its first). The candidates are the alternatives of :func:`candidate_images`
    (all images up to :data:`MAX_CANDIDATES` candidates). Returns the choice per image (n,
    images)."""
    n, G, A = valid.shape
    if G == 1 or A == 1:
        return np.zeros((n, G), int)
    imgs = candidate_images(G, A)
    K = len(imgs)
    cand_valid = valid[:, imgs].reshape(n, K * A)
    D = _pose_distance_matrix(C[:, imgs].reshape(n, K * A, 4, 4), C.reshape(n, G * A, 4, 4), L)
    D[~(cand_valid[:, :, None] & valid.reshape(n, 1, G * A))] = np.inf
    per_group = D.reshape(n, K * A, G, A).min(axis=3)  # (problem, candidate, image)
    support = (per_group < tol).sum(axis=2) - 1  # minus the candidate's own group
    # most support, then the earlier alternative, then the earlier image: the first maximum
    # with the candidates in (alternative, image) order (candidate c = image * A + alternative)
    by_alternative = np.where(cand_valid, support, -1).reshape(n, K, A).transpose(0, 2, 1).reshape(n, A * K)
    alt, image = np.divmod(np.argmax(by_alternative, axis=1), K)
    best = image * A + alt
    return np.argmin(D[np.arange(n), best].reshape(n, G, A), axis=2)


def average_pose_stacks(stacks: list[np.ndarray]) -> np.ndarray:
    """The average of each of several stacks of poses (n_i, 4, 4) -> (len, 4, 4): the
    chordal mean of the rotations (the rotation nearest their sum), the mean translation."""
    n = np.array([len(T) for T in stacks])
    allT = np.concatenate(stacks) if len(stacks) > 1 else stacks[0]
    starts = np.r_[0, np.cumsum(n)[:-1]]
    S = np.add.reduceat(allT[:, :3, :3], starts, axis=0)
    t = np.add.reduceat(allT[:, :3, 3], starts, axis=0) / n[:, None]
    return _chordal(S, t)


def average_pose_array(T: np.ndarray) -> np.ndarray:
    """:func:`average_pose_stacks` of stacks of one length: ``T`` (n, m, 4, 4) -> (n, 4, 4)."""
    return _chordal(T[:, :, :3, :3].sum(axis=1), T[:, :, :3, 3].mean(axis=1))


def _chordal(S: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Poses with the rotations nearest ``S`` (n, 3, 3) and the translations ``t`` (n, 3)."""
    U, _, Vt = np.linalg.svd(S)
    d = np.sign(np.linalg.det(U @ Vt))
    U[:, :, 2] *= d[:, None]
    out = np.zeros((len(S), 4, 4))
    out[:, :3, :3] = U @ Vt
    out[:, :3, 3] = t
    out[:, 3, 3] = 1.0
    return out


def pairings(n: int, all_up_to: int = 12) -> list[tuple[int, int]]:
    """Pairs of rows for relative motions: all pairs of up to ``all_up_to`` rows, else each
    row with its next and with the one a third of the way round (O(n), not O(n^2))."""
    if n <= all_up_to:
        return list(itertools.combinations(range(n), 2))
    return sorted({(min(i, (i + k) % n), max(i, (i + k) % n)) for i in range(n) for k in (1, max(2, n // 3))})


def solve_ax_xb(eqs, L: float, tol_rot: float = 1e-2):
    """``A_k X = X B_k`` for X: ``(X, dof)`` or None without rotational information.

    Rotation: ``R_X beta_k = alpha_k`` for the rotation vectors of B_k and A_k (pairs whose
    rotation is below ``tol_rot`` rad are dropped); Kabsch when the axes span two or more
    directions (0 dof), else the smallest rotation taking the mean axis of B onto that of A
    (coincident axes: a revolute joint, 1 dof of rotation about the axis left, plus the
    translation along it). Translation: least squares on ``(R_A - I) t = R t_B - t_A``, the
    minimum-norm solution when the axes leave it free (Caliber's and Chen's choice).
    """
    A = np.array([a for a, _ in eqs])
    B = np.array([b for _, b in eqs])
    axes = ax_xb_axes(A, B, tol_rot)
    if axes is None:
        return None
    return ax_xb_finish(axes), axes[0]


def ax_xb_axes(A: np.ndarray, B: np.ndarray, tol_rot: float = 1e-2, rv=None, dof=None):
    """The cheap first half of :func:`solve_ax_xb` on stacks ``A``, ``B`` (n, 4, 4): None
    without rotational information, else ``(dof, state)`` for :func:`ax_xb_finish`.
    ``rv``: their rotation vectors ``(alpha, beta)`` if already computed; ``dof``: the dof
    if already known (:func:`ax_xb_dofs`)."""
    if rv is None:
        n = len(A)
        ab = so3_log_stack(np.concatenate([A[:, :3, :3], B[:, :3, :3]]))
        rv = ab[:n], ab[n:]
    al, be = rv
    na, nb = np.sqrt(np.einsum("ni,ni->n", al, al)), np.sqrt(np.einsum("ni,ni->n", be, be))
    ok = (na > tol_rot) & (nb > tol_rot) & (np.abs(na - nb) < 0.2 * np.maximum(nb, tol_rot))
    if not ok.any():
        return None
    if not ok.all():
        A, B, al, be, nb = A[ok], B[ok], al[ok], be[ok], nb[ok]
    bu = be / nb[:, None]
    if dof is None:
        sv = np.linalg.svd(bu, compute_uv=False)
        dof = 0 if len(sv) > 1 and sv[1] > 0.05 * sv[0] else 2
    return dof, (A, B, al, be, bu)


def ax_xb_dofs(al: np.ndarray | None, be: np.ndarray, starts: np.ndarray, tol_rot: float = 1e-2,
               angles: np.ndarray | None = None) -> list:
    """The dof :func:`ax_xb_axes` finds (None: no rotational information) for many groups
    of rotation vectors at once: ``al``, ``be`` (n, 3), group ``g`` the rows from
    ``starts[g]`` to the next start (``angles``: the norms of ``al``, which is then not
    needed). The singular values of the unit axes are taken as the square roots of the
    eigenvalues of their Gram matrix (the same up to rounding)."""
    if angles is None:
        assert al is not None  # needed when the angles are not given
        na = np.sqrt(np.einsum("ni,ni->n", al, al))
    else:
        na = angles
    nb = np.sqrt(np.einsum("ni,ni->n", be, be))
    ok = (na > tol_rot) & (nb > tol_rot) & (np.abs(na - nb) < 0.2 * np.maximum(nb, tol_rot))
    bu = be / np.where(ok, nb, 1.0)[:, None] * ok[:, None]
    gram = np.add.reduceat((bu[:, :, None] * bu[:, None, :]).reshape(-1, 9), starts, axis=0)
    cnt = np.add.reduceat(ok.astype(int), starts)
    ev = np.linalg.eigvalsh(gram.reshape(-1, 3, 3))
    sv = np.sqrt(np.maximum(ev[:, ::-1], 0.0))
    spread = (cnt >= 2) & (sv[:, 1] > 0.05 * sv[:, 0])
    return [None if c == 0 else (0 if sp else 2)
            for c, sp in zip(cnt.tolist(), spread.tolist(), strict=True)]


def ax_xb_finish(axes) -> np.ndarray:
    """X from :func:`ax_xb_axes`' ``(dof, state)``."""
    dof, (A, B, al, be, bu) = axes
    if dof == 0:
        R = project_rotation(al.T @ be)  # argmin sum |alpha - R beta|^2
    else:
        sgn = np.sign(bu @ bu[0])
        b, a = sgn @ be, sgn @ al
        b, a = b / math.sqrt(b @ b), a / math.sqrt(a @ a)
        v, c = np.cross(b, a), float(b @ a)
        nv = math.sqrt(v @ v)
        if nv < 1e-12:
            R = np.eye(3) if c > 0 else rot_axis_angle(_any_perpendicular(b), np.pi)
        else:
            R = so3_exp(v * (math.atan2(nv, c) / nv))
    M = A[:, :3, :3] - np.eye(3)
    rhs = B[:, :3, 3] @ R.T - A[:, :3, 3]
    t, *_ = np.linalg.lstsq(M.reshape(-1, 3), rhs.reshape(-1), rcond=1e-6)
    return make_T(R, t)


def _any_perpendicular(v: np.ndarray) -> np.ndarray:
    w = np.cross(v, [1.0, 0.0, 0.0])
    if np.linalg.norm(w) < 1e-6:
        w = np.cross(v, [0.0, 1.0, 0.0])
    return w / np.linalg.norm(w)


GOOD_FIT = 0.25  # RMS per image of (rotation [rad] + translation / L) a closed form is kept at:
# per-image PnP noise reaches ~0.13 on the shared two-arm gantry; a wrong basin is far above


def solve_pair(eqs, L: float = 1.0, thorough: bool = True):
    """Solve ``B_o = U M_o W`` for constant poses U, W; None when degenerate. ``eqs``: the
    ``(B_o, M_o)`` pairs, or the tuple of their stacks ``(B (n, 4, 4), M (n, 4, 4))``.

    The closed-form rotations (with translations by linear least squares) are refined by
    Levenberg-Marquardt on rotations and translations together (so a middle motion that is
    nearly a pure translation still fixes U through the translations). When that fit is poor
    (RMS above ``GOOD_FIT`` per image) or the closed form is degenerate, and ``thorough``,
    the 24 cube rotations are tried for U too (W by chordal averaging) and the three best
    starts refined. None when the refined Jacobian is rank-deficient (the middle motion does
    not determine U and W).
    """
    arrays = eqs if isinstance(eqs, tuple) else (np.array([B for B, _ in eqs]),
                                                 np.array([M for _, M in eqs]))
    n = len(arrays[0])  # equations (the tuple of stacks has length 2 whatever n is)
    if n < 2:
        return None
    if one_screw_axis(arrays[1], L):
        return None  # U and W are free to turn about that axis in opposite senses
    stack = (inv_T_stack(arrays[0]), arrays[1])
    # sum_o R_Mo^T R_U^T R_Bo as one product: the block row [R_M1^T ... R_Mn^T] (3, 3 n) times
    # the block column [R_U^T R_B1; ...; R_U^T R_Bn] (3 n, 3)
    RB, RMt = arrays[0][:, :3, :3], arrays[1][:, :3, :3].transpose(2, 0, 1).reshape(3, -1)

    def start(RU):
        """U with rotation RU, W's rotation by chordal averaging, both translations by
        least squares."""
        RW = project_rotation(RMt @ (RU.T @ RB).reshape(-1, 3))  # chordal mean of the R_M^T R_U^T R_B
        return _pair_translations(RU, RW, arrays)

    def cost(UW):
        r = _pair_residual(*UW, stack, L)
        return float(r @ r)

    best = None
    lin = _pair_linear(arrays)
    if lin is not None:
        U, W = start(lin[0])
        ev = _pair_eval(U, W, stack, L)
        J = _pair_jacobian(U, W, stack, L, ev)
        if _rank_deficient(J, DEGENERATE_AT_START):
            return None  # a structural freedom (e.g. one middle axis): at every point
        best = _pair_refine(U, W, stack, L, ev=ev, J=J)
    if best is None or (thorough and best[2] > GOOD_FIT**2 * n):
        for U, W in sorted((start(R) for R in cube_rotations()), key=cost)[:3]:
            cand = _pair_refine(U, W, stack, L)
            if best is None or cand[2] < best[2]:
                best = cand
    assert best is not None  # cube_rotations() is never empty
    U, W, _, J = best
    if _rank_deficient(J, 1e-6):
        return None
    return U, W


def one_screw_axis(M: np.ndarray, L: float, tol: float = 1e-9) -> bool:
    """True when the motions ``M`` (n, 4, 4) are all screws about one line (a single revolute
    or prismatic joint, or none): they commute with the one that turns the most. Then
    ``B = U M W`` is also solved by ``U S(phi)`` and ``S(-phi) W`` for every screw S about
    that line, so the pair is not determined (``solve_pair`` would find its Jacobian
    rank-deficient at the end)."""
    rv = so3_log_stack(M[:, :3, :3])
    r = int(np.argmax(np.einsum("ni,ni->n", rv, rv)))
    if np.linalg.norm(rv[r]) < 1e-6:
        return False  # translations only: not this case (two unknowns may still be free)
    C = M @ M[r] - M[r] @ M
    return bool(np.abs(C[:, :3, :3]).max() < tol and np.abs(C[:, :3, 3]).max() < tol * L)


#: relative singular value below which the Jacobian at the closed-form start already shows
#: a freedom the data leave (the degenerate cases measured: 1e-11; a well-posed pair at its
#: end point: 1e-5 and above), so the refinement and the cube starts are skipped
DEGENERATE_AT_START = 1e-8


def _rank_deficient(J: np.ndarray, rel: float) -> bool:
    sv = np.linalg.svd(J, compute_uv=False)
    return bool(sv[-1] < rel * sv[0])

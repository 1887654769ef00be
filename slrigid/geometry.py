"""Foundation layer: SO(3) / SE(3) maths on numpy arrays, scalar and stacked forms.

Rigid transforms are 4x4 homogeneous matrices ``a_T_b`` (docs/conventions.md); tangent
vectors are ``[omega, v]`` (rotation first, GTSAM's order), a pose perturbed on the right,
``T Exp(xi)``.

A map ``f`` acts on one element, ``f_stack`` on a stack (a leading axis of ``n``
elements). The SO(3) log and the SE(3) log, exp and log derivative are written once,
stacked (GTSAM's ``Rot3.Logmap``, ``Pose3.Logmap``, ``Pose3.Expmap`` and
``Pose3.LogmapDerivative``); their scalar forms are the stacked ones on a stack of one. A
stacked kernel computes each element by the same operations whatever else the stack holds;
tests/test_geometry.py checks each against a loop-based twin, element by element.
"""

from __future__ import annotations

import math

import numpy as np

_EYE3 = np.eye(3)
_EYE3.flags.writeable = False


# ---------------------------------------------------------------------------- skew
def skew(v) -> np.ndarray:
    """``[v]x`` (3, 3) of one 3-vector: ``[v]x u = v x u``."""
    x, y, z = np.asarray(v, dtype=float).tolist()
    return np.array(((0.0, -z, y), (z, 0.0, -x), (-y, x, 0.0)))


def skew_stack(v: np.ndarray) -> np.ndarray:
    """:func:`skew` of each of a stack of 3-vectors (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    out = np.zeros(v.shape + (3,))
    out[..., 0, 1], out[..., 0, 2] = -z, y
    out[..., 1, 0], out[..., 1, 2] = z, -x
    out[..., 2, 0], out[..., 2, 1] = -y, x
    return out


def _dot_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a_i . b_i`` of each row of two stacks of 3-vectors (n, 3) -> (n,)."""
    return (a * b).sum(axis=1)


# ---------------------------------------------------------------------------- rotations
def rot_axis_angle(axis, angle: float) -> np.ndarray:
    """Rotation by ``angle`` [rad] about the unit ``axis`` (Rodrigues' formula)."""
    k = skew(axis)
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def rot_axis_angle_stack(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """:func:`rot_axis_angle` of each angle (n,) about one unit axis (3,) or about each of a
    stack of them (n, 3) -> (n, 3, 3)."""
    axis = np.asarray(axis, dtype=float)
    k = skew(axis) if axis.ndim == 1 else skew_stack(axis)
    angle = np.asarray(angle, dtype=float)[:, None, None]
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def project_rotation(M: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (Frobenius) to a 3x3 matrix."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def so3_exp(w) -> np.ndarray:
    """Rotation matrix (3, 3) of one rotation vector ``w = th a``: Rodrigues' formula on the
    entries, ``R = I + sin(th) [a]x + (1 - cos th) (a a^T - I)`` (the identity below th =
    1e-12); :func:`rot_axis_angle` ``(a, th)`` and the rotation of :func:`se3_exp` up to
    rounding."""
    x, y, z = np.asarray(w, dtype=float).tolist()
    th = math.sqrt(x * x + y * y + z * z)
    if th < 1e-12:
        return np.eye(3)
    x, y, z = x / th, y / th, z / th
    s, c = math.sin(th), 1.0 - math.cos(th)
    return np.array([[1.0 + c * (x * x - 1.0), c * x * y - s * z, c * x * z + s * y],
                     [c * x * y + s * z, 1.0 + c * (y * y - 1.0), c * y * z - s * x],
                     [c * x * z - s * y, c * y * z + s * x, 1.0 + c * (z * z - 1.0)]])


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) of one rotation matrix: :func:`so3_log_stack` of one."""
    return so3_log_stack(np.asarray(R, dtype=float)[None])[0]


#: angle [rad] above which a rotation's axis is read from ``R + R^T`` (its antisymmetric
#: part, ``2 sin(th) [axis]x``, vanishes at a half turn)
HALF_TURN = np.pi - 1e-4


def so3_log_stack(R: np.ndarray) -> np.ndarray:
    """Rotation vectors ``th * axis`` of a stack of rotation matrices (n, 3, 3) -> (n, 3).

    ``th = arccos((trace R - 1) / 2)``, ``th * axis = th / (2 sin th) vee(R - R^T)`` (the
    factor 1/2 below th = 1e-8); near a half turn (above :data:`HALF_TURN`) the axis from
    ``R + R^T`` (:func:`_half_turn_log`). Computed on the components as rows (3, n) and
    returned as their transpose: a BLAS product with the result (``s @ so3_log_stack(R)``)
    rounds by its operands' layout, and the initialiser's results were measured on this one."""
    R = np.asarray(R, dtype=float)
    cos = np.clip((R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2] - 1.0) * 0.5, -1.0, 1.0)
    th = np.arccos(cos)
    # vee(R - R^T) = 2 sin(th) axis
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]])
    tiny = th < 1e-8
    f = np.full(len(th), 0.5)
    f[~tiny] = th[~tiny] / (2.0 * np.sin(th[~tiny]))
    out = (f * w).T
    for i in np.flatnonzero(th > HALF_TURN):
        out[i] = _half_turn_log(R[i], th[i], w[:, i])
    return out


def _half_turn_log(R: np.ndarray, th: float, w: np.ndarray) -> np.ndarray:
    """Rotation vector of one rotation ``R`` of angle ``th`` near a half turn: the axis is
    the largest column of ``(R + I) / 2 = a a^T`` (at a half turn), signed as ``w``, the
    vector of ``R - R^T``."""
    A = (R + np.eye(3)) / 2.0
    k = int(np.argmax(np.diag(A)))
    a = A[:, k] / np.sqrt(max(A[k, k], 1e-300))
    return th * a * (1.0 if a @ w >= 0 else -1.0)


# ---------------------------------------------------------------------------- rigid transforms
def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The rigid transform (4, 4) of rotation ``R`` and translation ``t``."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of one rigid transform, ``[R^T, -R^T t]``."""
    Rt = T[:3, :3].T
    out = np.empty((4, 4))
    out[:3, :3] = Rt
    out[:3, 3] = -(Rt @ T[:3, 3])
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def inv_T_stack(T: np.ndarray) -> np.ndarray:
    """:func:`inv_T` of each of a stack of rigid transforms (n, 4, 4)."""
    out = np.empty_like(T)
    Rt = T[:, :3, :3].transpose(0, 2, 1)
    out[:, :3, :3] = Rt
    out[:, :3, 3:] = -(Rt @ T[:, :3, 3:])
    out[:, 3] = (0.0, 0.0, 0.0, 1.0)
    return out


def inv_joint_stack(T: np.ndarray) -> np.ndarray:
    """Inverses of a stack of revolute / prismatic joint matrices (..., 4, 4): a rotation
    without translation, or a translation without rotation, so ``[R^T, -t]`` (exact where
    ``np.linalg.inv`` is within an ulp; the zero translation of a rotation stays +0)."""
    out = np.zeros(T.shape)
    out[..., :3, :3] = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, 3] = 0.0 - T[..., :3, 3]
    out[..., 3, 3] = 1.0
    return out


def adjoint(T: np.ndarray) -> np.ndarray:
    """GTSAM Pose3 adjoint for tangent order [omega, v]: ``T Exp(xi) T^-1 = Exp(Ad xi)``,
    ``Ad = [[R, 0], [[t]x R, R]]``."""
    R = T[:3, :3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = skew(T[:3, 3]) @ R
    return A


def adjoint_stack(T: np.ndarray) -> np.ndarray:
    """:func:`adjoint` of each of a stack of rigid transforms (n, 4, 4) -> (n, 6, 6)."""
    R, t = T[:, :3, :3], T[:, :3, 3]
    A = np.zeros((len(T), 6, 6))
    A[:, :3, :3] = R
    A[:, 3:, 3:] = R
    A[:, 3:, :3] = skew_stack(t) @ R
    return A


# ---------------------------------------------------------------------------- SE(3) log / exp
def se3_log(T: np.ndarray) -> np.ndarray:
    """``gtsam.Pose3.Logmap`` of one pose (4, 4) -> (6,): :func:`se3_log_stack` of one."""
    return se3_log_stack(np.asarray(T, dtype=float)[None])[0]


def se3_log_stack(T: np.ndarray) -> np.ndarray:
    """``gtsam.Pose3.Logmap`` of a stack (n, 4, 4) -> (n, 6) ``[omega, v]``.

    ``omega = so3_log(R)``; ``v = V(omega)^-1 t = t - [w]x t / 2 + k [w]x^2 t`` with
    ``[w]x^2 t = w (w.t) - th^2 t`` and ``k = (1 - (th / 2) cot(th / 2)) / th^2`` (its
    series below th = 1e-3; ``v = t`` below th = 1e-10, as GTSAM 4.2)."""
    T = np.asarray(T, dtype=float)
    w = so3_log_stack(T[:, :3, :3])
    t = T[:, :3, 3]
    th2 = _dot_rows(w, w)
    th = np.sqrt(th2)
    small, tiny = th < 1e-3, th < 1e-10
    k = np.empty(len(th))
    k[small] = 1.0 / 12.0 + th2[small] / 720.0
    big = ~small
    k[big] = (1.0 - 0.5 * th[big] / np.tan(0.5 * th[big])) / th2[big]
    k[tiny] = 0.0
    h = np.where(tiny, 0.0, 0.5)[:, None]
    kwt, kth2 = (k * _dot_rows(w, t))[:, None], (k * th2)[:, None]
    out = np.empty((len(T), 6))
    out[:, :3] = w
    out[:, 3:] = (t - h * np.cross(w, t)) + (kwt * w - kth2 * t)
    return out


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """``gtsam.Pose3.Expmap`` of one tangent vector (6,) -> (4, 4): :func:`se3_exp_stack` of one."""
    return se3_exp_stack(np.asarray(xi, dtype=float)[None])[0]


def se3_exp_stack(xi: np.ndarray) -> np.ndarray:
    """``gtsam.Pose3.Expmap`` of a stack (n, 6) -> (n, 4, 4).

    With ``W = [w]x``, ``th = |w|``: ``R = I + A W + B W^2``, ``t = v + (B W + C W^2) v``,
    ``A = sin(th) / th``, ``B = (1 - cos th) / th^2``, ``C = (th - sin th) / th^3`` (their
    series below th = 1e-4)."""
    xi = np.asarray(xi, dtype=float)
    n = len(xi)
    w, v = xi[:, :3], xi[:, 3:, None]
    th2 = np.einsum("ni,ni->n", w, w)
    th = np.sqrt(th2)
    small = th < 1e-4
    big = ~small
    A, B, C = np.empty(n), np.empty(n), np.empty(n)
    A[small] = 1.0 - th2[small] / 6.0
    B[small] = 0.5 - th2[small] / 24.0
    C[small] = 1.0 / 6.0 - th2[small] / 120.0
    s = np.sin(th[big])
    A[big] = s / th[big]
    B[big] = (1.0 - np.cos(th[big])) / th2[big]
    C[big] = (th[big] - s) / (th2[big] * th[big])
    A, B, C = A[:, None, None], B[:, None, None], C[:, None, None]
    W = skew_stack(w)
    W2 = W @ W
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = A * W + B * W2 + _EYE3
    T[:, :3, 3:] = (B * W + C * W2) @ v + v
    T[:, 3, 3] = 1.0
    return T


def se3_log_derivative(xi: np.ndarray, scale: float = 1.0, left: bool = False) -> np.ndarray:
    """:func:`se3_log_derivative_stack` of one tangent vector (6,) -> (6, 6)."""
    return se3_log_derivative_stack(np.asarray(xi, dtype=float)[None], scale, left)[0]


def se3_log_derivative_stack(xi: np.ndarray, scale: float = 1.0, left: bool = False) -> np.ndarray:
    """``H`` of ``gtsam.Pose3.Logmap(T, H)`` at ``xi = Logmap(T)``, stacked (n, 6) -> (n, 6, 6);
    its translation rows times ``scale``. ``left``: the left-tangent one instead,
    ``Jl^-1(xi) = H(-xi)`` (the signs of the odd terms below flip).

    ``H = [[Jw, 0], [-Jw Q Jw, Jw]]`` with GTSAM's ``Jw`` (the SO(3) Logmap derivative) and
    ``Q`` (``ComputeQforExpmapDerivative``), their products of skew matrices written out
    with ``W = [w]x``, ``V = [v]x``, ``th = |w|``, ``d = w.v``:

    - ``Jw = (1 - a th^2) I + W / 2 + a w w^T``,
      ``a = 1 / th^2 - (1 + cos th) / (2 th sin th)`` (its series below th = 1e-3);
    - ``Q = (c1 + 2 c2) d W - (1/2 + c2 th^2) V + c1 (v w^T + w v^T) + 2 c3 d w w^T
      - 2 d (c1 + c3 th^2) I``, ``c1 = (th - sin th) / th^3``,
      ``c2 = (1 - th^2 / 2 - cos th) / th^4``, ``c3 = (c2 - 3 (th - sin th - th^3 / 6) / th^5) / 2``
      (GTSAM's constants at and below th = 1e-5).
    """
    xi = np.asarray(xi, dtype=float)
    n = len(xi)
    w, v = xi[:, :3], xi[:, 3:]
    th2, d = _dot_rows(w, w), _dot_rows(w, v)
    th = np.sqrt(th2)
    small, near = th < 1e-3, th <= 1e-5
    a = np.empty(n)
    a[small] = 1.0 / 12.0 + th2[small] / 720.0
    big = ~small
    tb = th[big]
    a[big] = 1.0 / (tb * tb) - (1.0 + np.cos(tb)) / (2.0 * tb * np.sin(tb))
    c1, c2, c3 = np.empty(n), np.empty(n), np.empty(n)
    c1[near], c2[near], c3[near] = 1.0 / 6.0, 1.0 / 24.0, 0.5 * (1.0 / 24.0 + 3.0 / 120.0)
    far = ~near
    p = th[far]
    s, c = np.sin(p), np.cos(p)
    p2 = p * p
    p3 = p2 * p
    c1[far] = (p - s) / p3
    c2[far] = (1.0 - p2 / 2.0 - c) / (p2 * p2)
    c3[far] = 0.5 * (c2[far] - 3.0 * (p - s - p3 / 6.0) / (p3 * p2))
    sign = -1.0 if left else 1.0
    W, V = sign * skew_stack(w), sign * skew_stack(v)
    ww = w[:, :, None] * w[:, None, :]
    vw = v[:, :, None] * w[:, None, :]
    a, c1, c2, c3, th2, d = (x[:, None, None] for x in (a, c1, c2, c3, th2, d))  # against (n, 3, 3)
    Jw = (1.0 - a * th2) * _EYE3 + 0.5 * W + a * ww
    Q = ((c1 + 2.0 * c2) * d * W - (0.5 + c2 * th2) * V + c1 * (vw + vw.transpose(0, 2, 1))
         + 2.0 * c3 * d * ww - 2.0 * d * (c1 + c3 * th2) * _EYE3)
    H = np.zeros((n, 6, 6))
    H[:, :3, :3] = Jw
    H[:, 3:, 3:] = scale * Jw
    H[:, 3:, :3] = -scale * (Jw @ Q @ Jw)
    return H

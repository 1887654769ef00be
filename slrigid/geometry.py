"""Foundation layer: SO(3) / SE(3) maths on numpy arrays, scalar and stacked forms.

Rigid transforms are 4x4 homogeneous matrices ``a_T_b`` (docs/conventions.md); tangent
vectors are ``[omega, v]`` (rotation first, GTSAM's order).
"""

from __future__ import annotations

import numpy as np

SKEW9 = np.zeros((3, 9))  # skew(t).ravel() = t @ SKEW9 (one product, not six assignments)
SKEW9[2, 1], SKEW9[1, 2], SKEW9[2, 3], SKEW9[0, 5], SKEW9[1, 6], SKEW9[0, 7] = -1, 1, 1, -1, -1, 1
SKEW9.flags.writeable = False


def skew_stack(v: np.ndarray) -> np.ndarray:
    """Skew matrices of a stack of 3-vectors (n, 3) -> (n, 3, 3)."""
    return (v @ SKEW9).reshape(-1, 3, 3)


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])




def adjoint(T: np.ndarray) -> np.ndarray:
    """GTSAM Pose3 adjoint for tangent order [omega, v]: ``T Exp(xi) T^-1 = Exp(Ad xi)``."""
    R = T[:3, :3]
    x, y, z = T[:3, 3].tolist()
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = np.array(((0.0, -z, y), (z, 0.0, -x), (-y, x, 0.0))) @ R  # skew(t) R
    return A


def inv_T(T: np.ndarray) -> np.ndarray:
    Rt = T[:3, :3].T
    out = np.empty((4, 4))
    out[:3, :3] = Rt
    out[:3, 3] = -(Rt @ T[:3, 3])
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def inv_T_stack(T: np.ndarray) -> np.ndarray:
    """``inv_T`` of each of a stack of rigid transforms (n, 4, 4)."""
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


def rot_axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    k = skew(axis)
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def project_rotation(M: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (Frobenius) to a 3x3 matrix."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def adjoint_stack(T: np.ndarray) -> np.ndarray:
    """:func:`adjoint` of each of a stack of rigid transforms (n, 4, 4) -> (n, 6, 6)."""
    R, t = T[:, :3, :3], T[:, :3, 3]
    S = skew_stack(t)
    A = np.zeros((len(T), 6, 6))
    A[:, :3, :3] = R
    A[:, 3:, 3:] = R
    A[:, 3:, :3] = S @ R
    return A

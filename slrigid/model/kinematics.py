"""Model layer: forward kinematics of a setup, in plain numpy (4x4 homogeneous matrices).

``parent_T_child`` of each joint type (FORMATS.md):

- fixed: the constant pose; rigid: one pose; casual: one pose per configuration;
- measured: the pose given in the configuration;
- revolute: rotation by ``scale * value + offset`` [rad] about the unit ``axis`` through the
  parent origin;
- prismatic: translation by ``(scale * value + offset) * axis``.
"""

from __future__ import annotations

import numpy as np

from ..geometry import make_T, rot_axis_angle, rot_axis_angle_stack
from .setup import WORLD, Joint, Setup


def scalar_joint_T(joint: Joint, value: float, scale: float = 1.0) -> np.ndarray:
    """``parent_T_child`` of a revolute or prismatic joint at ``value`` (rad or length)."""
    q = scale * value + joint.offset
    if joint.type == "revolute":
        return make_T(rot_axis_angle(joint.axis, q), np.zeros(3))
    if joint.type == "prismatic":
        return make_T(np.eye(3), q * np.asarray(joint.axis, dtype=float))
    raise ValueError(f"{joint.type=} is not a scalar joint")


def scalar_joint_stack(joint: Joint, q: np.ndarray) -> np.ndarray:
    """``parent_T_child`` of a revolute / prismatic joint at each motion ``q`` (offset
    included) (n, 4, 4), with :func:`scalar_joint_T`'s arithmetic."""
    q = np.asarray(q, dtype=float)
    a = np.asarray(joint.axis, dtype=float)
    T = np.zeros((len(q), 4, 4))
    T[:] = np.eye(4)
    if joint.type == "revolute":
        T[:, :3, :3] = rot_axis_angle_stack(a, q)
    else:
        T[:, :3, 3] = q[:, None] * a
    return T


def world_T_frame(setup: Setup, frame: str, edge_T) -> np.ndarray:
    """Compose ``world_T_frame`` from a callable ``edge_T(frame_name) -> parent_T_frame``."""
    T = np.eye(4)
    if frame == WORLD:
        return T
    for name in setup.path_from_world(frame):
        T = T @ edge_T(name)
    return T

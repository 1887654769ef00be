"""sim layer: the small geometry the rig synthesisers share (``sim.synth``, ``sim.handeye``)."""

from __future__ import annotations

import math

import numpy as np

from ..geometry import rot_axis_angle


def unit(v) -> np.ndarray:
    """``v`` scaled to length 1."""
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def rand_rot(rng: np.random.Generator, deg: float, perp_to=None) -> np.ndarray:
    """Rotation by ``deg`` about a random axis (perpendicular to ``perp_to`` if given); draws
    one ``standard_normal(3)`` from ``rng``."""
    v = rng.standard_normal(3)
    if perp_to is not None:
        n = unit(perp_to)
        v = v - (v @ n) * n
    return rot_axis_angle(unit(v), math.radians(deg))


def look_rot(forward, down) -> np.ndarray:
    """Rotation whose z axis is ``forward`` and whose y axis is as close as possible to ``down``."""
    z = unit(forward)
    down = np.asarray(down, dtype=float)
    y = unit(down - (down @ z) * z)
    return np.column_stack([np.cross(y, z), y, z])


def pose_dict(T: np.ndarray) -> dict:
    """A 4x4 pose as the files write it: ``{"R": 3x3, "t": 3}``."""
    return {"R": T[:3, :3].tolist(), "t": T[:3, 3].tolist()}

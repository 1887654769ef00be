"""Factors layer: reading slrigid variables out of ``gtsam.Values`` by kind (the one type switch)."""

from __future__ import annotations

import numpy as np

POSE, SCALAR, CAL3DS2, VECTOR = "pose", "scalar", "cal3ds2", "vector"


def read_value(values, key: int, kind: str):
    """The numpy form of a variable: 4x4 matrix, float, or parameter vector."""
    if kind == POSE:
        return values.atPose3(key).matrix()
    if kind == SCALAR:
        return values.atDouble(key)
    if kind == CAL3DS2:
        return values.atCal3DS2(key).vector()
    if kind == VECTOR:
        return np.asarray(values.atVector(key), dtype=float)
    raise ValueError(f"unknown variable kind {kind!r}")

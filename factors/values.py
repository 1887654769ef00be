"""Factors layer: slrigid variables into and out of ``gtsam.Values`` by kind (one place for the
type switch)."""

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


def insert_value(values, key: int, kind: str, x) -> None:
    """Insert a numpy value into gtsam.Values as the variable kind wants."""
    import gtsam

    if kind == POSE:
        values.insert(key, gtsam.Pose3(np.asarray(x, float)))
    elif kind == SCALAR:
        values.insert(key, float(x))
    elif kind == CAL3DS2:
        values.insert(key, gtsam.Cal3DS2(np.asarray(x, float)))
    else:
        values.insert(key, np.asarray(x, float))

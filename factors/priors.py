"""Factors layer: small priors (hold fixed intrinsics entries, pin gauge coordinates, encoder noise).

All are pure residual functions of one variable plus a ``gtsam.CustomFactor`` wrapper.
"""

from __future__ import annotations

from functools import partial

import numpy as np

from .values import POSE, read_value


def selection_residual(x0: np.ndarray, rows: np.ndarray, x: np.ndarray):
    """``e = x[rows] - x0[rows]`` for a vector variable; Jacobian = selection matrix."""
    J = np.zeros((len(rows), len(x)))
    J[np.arange(len(rows)), rows] = 1.0
    return x[rows] - x0[rows], J


def pose_pin_residual(X0: np.ndarray, rows: np.ndarray, X: np.ndarray, gtsam):
    """``e = Log(X0^-1 X)[rows]`` (pins chosen tangent coordinates of a pose at ``X0``)."""
    d = gtsam.Pose3(np.linalg.inv(X0) @ X)
    H = np.zeros((6, 6), order="F")
    xi = gtsam.Pose3.Logmap(d, H)
    return xi[rows], H[rows]


def _cb(kind, key, x0, rows, gtsam, this, values, H):
    x = read_value(values, key, kind)
    if kind == POSE:
        e, J = pose_pin_residual(x0, rows, x, gtsam)
    else:
        x = np.atleast_1d(np.asarray(x, dtype=float))
        e, J = selection_residual(np.atleast_1d(x0), rows, x)
    if H is not None:
        H[0] = J
    return e


def make_pin_factor(key: int, kind: str, x0, rows, sigma, gtsam=None):
    """Prior on selected tangent rows of one variable, centred at ``x0``.

    ``sigma`` is a scalar or one value per row (units of the tangent coordinates).
    """
    if gtsam is None:
        import gtsam
    rows = np.asarray(rows, dtype=int)
    sig = np.broadcast_to(np.asarray(sigma, dtype=float), rows.shape).copy()
    noise = gtsam.noiseModel.Diagonal.Sigmas(sig)
    x0 = np.array(x0, dtype=float)
    return gtsam.CustomFactor(noise, [key], partial(_cb, kind, key, x0, rows, gtsam))

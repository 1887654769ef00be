"""Pose-level residual of a chain against a measured ``camera_T_target`` (initialization).

``e = W Log(Q^-1 T)``, with ``W = diag(1, 1, 1, 1/L, 1/L, 1/L)`` so rotations [rad] and
translations [length / L] weigh alike.
"""

from __future__ import annotations

from functools import partial

import numpy as np

from .chain import chain_keys, evaluate_chain
from .values import read_value


def pose_residual(terms, Q: np.ndarray, L: float, vals: dict, want_jac: bool, gtsam):
    T, jac = evaluate_chain(terms, vals, want_jac)
    d = gtsam.Pose3(np.linalg.inv(Q) @ T)
    H = np.zeros((6, 6), order="F") if want_jac else None
    xi = gtsam.Pose3.Logmap(d, H) if want_jac else gtsam.Pose3.Logmap(d)
    w = np.array([1, 1, 1, 1 / L, 1 / L, 1 / L])
    e = w * xi
    if not want_jac:
        return e, None
    return e, {k: (w[:, None] * H) @ D for k, D in jac.items()}


def _cb(terms, Q, L, keys, kinds, gtsam, this, values, H):
    vals = {k: read_value(values, k, kinds[k]) for k in keys}
    e, jac = pose_residual(terms, Q, L, vals, H is not None, gtsam)
    if H is not None:
        for i, k in enumerate(keys):
            H[i] = jac[k]
    return e


def make_pose_factor(terms, Q, L, kinds, gtsam=None):
    """CustomFactor of a chain against a pose hint; None if the chain has no variable."""
    if gtsam is None:
        import gtsam
    keys = chain_keys(terms)
    if not keys:
        return None
    noise = gtsam.noiseModel.Isotropic.Sigma(6, 1.0)
    return gtsam.CustomFactor(noise, keys, partial(_cb, terms, Q, L, keys, kinds, gtsam))

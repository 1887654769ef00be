"""Reprojection of all corners of one image through a kinematic chain.

Residual (stacked per corner, x then y) ``e = project(K, camera_T_target * P_j) - uv_j``
[px], whitened by an isotropic sigma (1 px by default, so the factor error is
0.5 * sum of squared pixel residuals). One factor per image: the notes in
GTSAM-NOTES.md measured this to be ~8x faster than one Python factor per corner.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import numpy as np

from .chain import Term, chain_keys, evaluate_chain_left, skew
from .lens import LensModel
from .values import read_value


@dataclass
class ReprojectionSpec:
    """Everything a reprojection factor needs besides the variable values."""

    terms: list[Term]
    calib_key: int
    model: LensModel
    image_points: np.ndarray  # (N, 2)
    target_points: np.ndarray  # (N, 3)
    free_mask: np.ndarray  # (P,) bool: intrinsics entries that are estimated
    key_kinds: dict[int, str] = field(default_factory=dict)  # key -> variable kind

    @property
    def keys(self) -> list[int]:
        return [self.calib_key] + chain_keys(self.terms)


def reprojection_residual(spec: ReprojectionSpec, vals: dict, want_jac: bool = True):
    """Pure residual function.

    Parameters
    ----------
    spec : ReprojectionSpec
    vals : dict
        key -> numpy value (4x4 pose, float, or intrinsics vector for ``spec.calib_key``).

    Returns
    -------
    e : ndarray (2N,)
        Predicted minus observed pixel coordinates.
    jac : dict or None
        key -> ndarray (2N, d) Jacobian with respect to the key's tangent.
    """
    T, chain_jac = evaluate_chain_left(spec.terms, vals, want_jac)
    params = vals[spec.calib_key]
    R, t = T[:3, :3], T[:3, 3]
    P = spec.target_points
    pts = P @ R.T + t
    uv, Jp, Jx = spec.model.project(params, pts, want_jac)
    e = (uv - spec.image_points).reshape(-1)
    if not want_jac:
        return e, None
    n = len(P)
    # d pts / d tau for the left tangent, Exp(tau) T: [-skew(pts), I]; a row a of Jx gives
    # a^T (-skew(p)) = (p x a)^T. The chain Jacobians are left ones too (evaluate_chain_left).
    du_dtau = np.empty((n, 2, 6))
    du_dtau[:, :, 3:] = Jx
    p0, p1, p2 = pts[:, 0, None], pts[:, 1, None], pts[:, 2, None]
    a0, a1, a2 = Jx[:, :, 0], Jx[:, :, 1], Jx[:, :, 2]
    du_dtau[:, :, 0] = p1 * a2 - p2 * a1
    du_dtau[:, :, 1] = p2 * a0 - p0 * a2
    du_dtau[:, :, 2] = p0 * a1 - p1 * a0
    du_dtau = du_dtau.reshape(2 * n, 6)
    jac = {}
    Jcal = Jp.reshape(2 * n, -1) * spec.free_mask
    jac[spec.calib_key] = Jcal
    for k, D in chain_jac.items():
        jac[k] = du_dtau @ D
    return e, jac


def _skew_rows(v: np.ndarray) -> np.ndarray:
    """Stack of skew matrices for rows of ``v`` (N, 3) -> (N, 3, 3)."""
    out = np.zeros((len(v), 3, 3))
    out[:, 0, 1] = -v[:, 2]
    out[:, 0, 2] = v[:, 1]
    out[:, 1, 0] = v[:, 2]
    out[:, 1, 2] = -v[:, 0]
    out[:, 2, 0] = -v[:, 1]
    out[:, 2, 1] = v[:, 0]
    return out


def read_vals(spec: ReprojectionSpec, values) -> dict:
    return {k: read_value(values, k, spec.key_kinds[k]) for k in spec.keys}


def _callback(spec: ReprojectionSpec, keys: list[int], this, values, H):
    vals = read_vals(spec, values)
    e, jac = reprojection_residual(spec, vals, H is not None)
    if H is not None:
        for i, k in enumerate(keys):
            H[i] = jac[k]
    return e


def make_reprojection_factor(spec: ReprojectionSpec, noise=None, gtsam=None):
    """Wrap a spec into a ``gtsam.CustomFactor`` (isotropic 1 px noise unless given)."""
    if gtsam is None:
        import gtsam
    keys = spec.keys
    if noise is None:
        noise = gtsam.noiseModel.Isotropic.Sigma(2 * len(spec.image_points), 1.0)
    return gtsam.CustomFactor(noise, keys, partial(_callback, spec, keys))


__all__ = ["ReprojectionSpec", "make_reprojection_factor", "reprojection_residual", "skew"]

"""factors layer: reprojection of all corners of one image through a kinematic chain.

Residual (stacked per corner, x then y) ``e = project(K, camera_T_target * P_j) - uv_j``
[px], whitened by an isotropic sigma (1 px by default, so the factor error is
0.5 * sum of squared pixel residuals). One factor per image: the notes in
GTSAM-NOTES.md measured this to be ~8x faster than one Python factor per corner; and one
factor per batch of images of one camera (``make_batch_factor``, what the solve uses) pays
the numpy call overhead once per batch.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import numpy as np

from ..geometry import skew
from .chain import Term, chain_keys, evaluate_chain_left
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
    # the chain Jacobians are left ones too (evaluate_chain_left)
    du_dtau = _du_dtau(pts, Jx).reshape(2 * n, 6)
    jac = {}
    Jcal = Jp.reshape(2 * n, -1) * spec.free_mask
    jac[spec.calib_key] = Jcal
    for k, D in chain_jac.items():
        jac[k] = du_dtau @ D
    return e, jac




def read_vals(spec: ReprojectionSpec, values) -> dict:
    return {k: read_value(values, k, spec.key_kinds[k]) for k in spec.keys}


def _callback(spec: ReprojectionSpec, keys: list[int], this, values, H):
    vals = read_vals(spec, values)
    e, jac = reprojection_residual(spec, vals, H is not None)
    if H is not None:
        for i, k in enumerate(keys):
            H[i] = jac[k]
    return e


def batch_residual(specs: list[ReprojectionSpec], keys: list[int], vals: dict, want_jac: bool = True):
    """``reprojection_residual`` of several images of one camera (the same intrinsics key,
    lens model and free mask) at once: the residuals stacked in ``specs`` order, and one
    ``(2N, d)`` Jacobian per key of ``keys`` (zero rows for images that do not use it).

    The projection and the chain-rule products run once over all the images' corners, so
    the numpy call overhead is paid once per batch instead of once per image.
    """
    spec0 = specs[0]
    if len(specs) == 1:
        e, jac = reprojection_residual(spec0, vals, want_jac)
        return e, None if jac is None else [jac[k] for k in keys]
    chains = [evaluate_chain_left(sp.terms, vals, want_jac) for sp in specs]
    pts = np.concatenate([sp.target_points @ T[:3, :3].T + T[:3, 3]
                          for sp, (T, _) in zip(specs, chains, strict=True)])
    uv, Jp, Jx = spec0.model.project(vals[spec0.calib_key], pts, want_jac)
    e = (uv - np.concatenate([sp.image_points for sp in specs])).reshape(-1)
    if not want_jac:
        return e, None
    n = len(pts)
    du_dtau = _du_dtau(pts, Jx).reshape(2 * n, 6)
    out = {spec0.calib_key: Jp.reshape(2 * n, -1) * spec0.free_mask}
    r0 = 0
    for sp, (_, chain_jac) in zip(specs, chains, strict=True):
        r1 = r0 + 2 * len(sp.target_points)
        rows = du_dtau[r0:r1]
        for k, D in chain_jac.items():
            if k not in out:
                out[k] = np.zeros((2 * n, D.shape[1]))
            out[k][r0:r1] += rows @ D
        r0 = r1
    return e, [out[k] for k in keys]


def _du_dtau(pts: np.ndarray, Jx: np.ndarray) -> np.ndarray:
    """d(u, v)/d tau (N, 2, 6) for the left tangent ``Exp(tau) T`` of camera_T_target:
    ``Jx [-skew(p), I]``; a row a of Jx gives a^T (-skew(p)) = (p x a)^T."""
    out = np.empty((len(pts), 2, 6))
    out[:, :, 3:] = Jx
    p0, p1, p2 = pts[:, 0, None], pts[:, 1, None], pts[:, 2, None]
    a0, a1, a2 = Jx[:, :, 0], Jx[:, :, 1], Jx[:, :, 2]
    out[:, :, 0] = p1 * a2 - p2 * a1
    out[:, :, 1] = p2 * a0 - p0 * a2
    out[:, :, 2] = p0 * a1 - p1 * a0
    return out


def batch_keys(specs: list[ReprojectionSpec]) -> list[int]:
    """The keys of a batch: the intrinsics key, then every chain key in first-use order."""
    keys: list[int] = []
    for sp in specs:
        for k in sp.keys:
            if k not in keys:
                keys.append(k)
    return keys


def _batch_callback(specs, keys, kinds, this, values, H):
    vals = {k: read_value(values, k, kinds[k]) for k in keys}
    e, jac = batch_residual(specs, keys, vals, H is not None)
    if H is not None:
        for i, J in enumerate(jac):
            H[i] = J
    return e


def make_batch_factor(specs: list[ReprojectionSpec], sigma: float = 1.0, gtsam=None):
    """One ``gtsam.CustomFactor`` for several images of one camera (see ``batch_residual``):
    the same least-squares terms as one ``make_reprojection_factor`` per image, with
    isotropic corner noise ``sigma`` [px]."""
    if gtsam is None:
        import gtsam
    keys = batch_keys(specs)
    kinds = {}
    for sp in specs:
        kinds.update(sp.key_kinds)
    m = 2 * sum(len(sp.image_points) for sp in specs)
    noise = gtsam.noiseModel.Isotropic.Sigma(m, sigma)
    return gtsam.CustomFactor(noise, keys, partial(_batch_callback, specs, keys, kinds))


def make_reprojection_factor(spec: ReprojectionSpec, noise=None, gtsam=None):
    """Wrap a spec into a ``gtsam.CustomFactor`` (isotropic 1 px noise unless given)."""
    if gtsam is None:
        import gtsam
    keys = spec.keys
    if noise is None:
        noise = gtsam.noiseModel.Isotropic.Sigma(2 * len(spec.image_points), 1.0)
    return gtsam.CustomFactor(noise, keys, partial(_callback, spec, keys))


__all__ = ["ReprojectionSpec", "batch_residual", "make_batch_factor", "make_reprojection_factor",
           "reprojection_residual", "skew"]

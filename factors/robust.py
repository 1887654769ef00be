"""Factors layer: robust losses (per-corner M-estimators) and the robust reprojection factor.

Losses (``SolveOptions(loss="huber:1.5")``, CLI ``--loss huber:1.5``)
--------------------------------------------------------------------
``huber:K`` and ``cauchy:K`` are GTSAM's ``noiseModel.mEstimator.Huber`` / ``Cauchy`` with
threshold ``K`` [px], applied **per corner** to the Euclidean length ``s`` of the corner's
2-D residual (sigma 1 px): the cost is ``sum_j rho(s_j)``, exactly the cost of one GTSAM
factor per corner with ``noiseModel.Robust.Create(mEstimator, Isotropic.Sigma(2, 1))``.

A per-image factor with a GTSAM robust noise model would give one weight to all corners
of an image (from the norm of the image's stacked residual), so one bad corner would
down-weight its whole image and the good corners with it. slrigid keeps one factor per
image (40x faster than one factor per corner, BENCHMARKS.md) and robustifies inside it:
the factor returns ``r_j = g(s_j) e_j`` with ``g(s) = sqrt(2 rho(s)) / s`` so that
``0.5 |r_j|^2 = rho(s_j)``, and the exact Jacobian of ``r_j``,
``g J_j + (g'(s)/s) e_j (e_j^T J_j)``. Its gradient is the M-estimator's exact gradient
``rho'(s)/s J^T e``; its Gauss-Newton matrix is positive semi-definite (no Triggs
correction needed). ``huber:K:image`` selects the one-weight-per-image variant
(``gtsam.noiseModel.Robust`` on the per-image factor) for comparison.

Cauchy's cost is not convex: a Cauchy solve from scratch (no ``initial``) starts at the
Huber optimum with the same threshold (a note in the output says so).

Outlier rejection rounds, and the warm start of a redescending loss, are the driver's
(``slrigid.driver``; docs/robust.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np

from ..errors import InputError
from .reprojection import ReprojectionSpec, make_reprojection_factor, read_vals, reprojection_residual

LOSSES = ("huber", "cauchy")


@dataclass(frozen=True)
class Loss:
    """A per-corner (or per-image) M-estimator with threshold ``scale`` [px]."""

    kind: str
    scale: float
    per: str = "corner"  # "corner" or "image"

    def __str__(self) -> str:
        tail = ":image" if self.per == "image" else ""
        return f"{self.kind}:{self.scale:g}{tail}"

    # ------------------------------------------------------------ the functions
    def rho(self, s: np.ndarray) -> np.ndarray:
        """GTSAM's ``mEstimator.loss`` of residual lengths ``s`` >= 0 [px]."""
        s = np.asarray(s, dtype=float)
        k = self.scale
        if self.kind == "huber":
            return np.where(s <= k, 0.5 * s * s, k * s - 0.5 * k * k)
        return 0.5 * k * k * np.log1p((s / k) ** 2)

    def weight(self, s: np.ndarray) -> np.ndarray:
        """GTSAM's ``mEstimator.weight``: ``rho'(s) / s``."""
        s = np.asarray(s, dtype=float)
        k = self.scale
        if self.kind == "huber":
            return np.where(s <= k, 1.0, k / np.maximum(s, k))
        return k * k / (k * k + s * s)

    def g_h(self, s: np.ndarray):
        """``g(s) = sqrt(2 rho(s)) / s`` and ``h(s) = g'(s) / s`` (finite limits at 0)."""
        s = np.asarray(s, dtype=float)
        k = self.scale
        if self.kind == "huber":
            out = s > k
            ss = np.where(out, s, 2.0 * k)  # any value > k where unused
            q = np.sqrt(2.0 * k * ss - k * k)
            g = np.where(out, q / ss, 1.0)
            h = np.where(out, -k * (ss - k) / (ss**3 * q), 0.0)
            return g, h
        u = (s / k) ** 2
        small = u < 1e-4
        us = np.where(small, 1.0, u)
        L = np.log1p(us)
        g = np.where(small, 1.0 - u / 4.0, k * np.sqrt(L) / np.where(small, 1.0, s))
        # h = (rho' s - 2 rho) / (s^3 sqrt(2 rho)), rho' s - 2 rho = k^2 (u/(1+u) - log1p(u))
        num = k * k * (us / (1.0 + us) - L)
        den = np.where(small, 1.0, s) ** 3 * k * np.sqrt(L)
        h = np.where(small, (-0.5 + (2.0 / 3.0) * u) / (k * k), num / den)
        return g, h

    def gtsam_mestimator(self):
        import gtsam

        m = gtsam.noiseModel.mEstimator
        return (m.Huber if self.kind == "huber" else m.Cauchy).Create(self.scale)


def parse_loss(spec) -> Loss | None:
    """``None``/``"none"``/``"l2"`` -> None; ``"huber:1.5"``, ``"cauchy:2"``, ``"huber:1.5:image"``.

    Raises
    ------
    InputError
        Naming the bad part.
    """
    if spec is None or isinstance(spec, Loss):
        return spec
    text = str(spec).strip()
    if text.lower() in ("", "none", "l2", "squared"):
        return None
    parts = text.split(":")
    kind = parts[0].lower()
    if kind not in LOSSES:
        raise InputError(f"--loss {text}: unknown loss {parts[0]!r} (known: huber, cauchy, none; "
                         "e.g. huber:1.5, a threshold in px)")
    if len(parts) < 2 or not parts[1]:
        raise InputError(f"--loss {text}: give the threshold in px, e.g. {kind}:1.5")
    try:
        scale = float(parts[1])
    except ValueError:
        raise InputError(f"--loss {text}: threshold {parts[1]!r} is not a number") from None
    if not np.isfinite(scale) or scale <= 0:
        raise InputError(f"--loss {text}: the threshold must be a positive number of px")
    per = "corner"
    if len(parts) == 3:
        if parts[2] not in ("corner", "image"):
            raise InputError(f"--loss {text}: {parts[2]!r}: expected 'corner' or 'image'")
        per = parts[2]
    elif len(parts) > 3:
        raise InputError(f"--loss {text}: expected KIND:THRESHOLD[:corner|image]")
    return Loss(kind, scale, per)


# ---------------------------------------------------------------------- the factor
def robustify(e: np.ndarray, jac: dict | None, loss: Loss):
    """Per-corner robust residual ``r_j = g(s_j) e_j`` and its exact Jacobians.

    ``e`` is the stacked ``[u0, v0, u1, v1, ...]`` residual [px]; ``jac`` key -> (2N, d).
    ``0.5 |r|^2 = sum_j loss.rho(|e_j|)``.
    """
    E = e.reshape(-1, 2)
    s = np.hypot(E[:, 0], E[:, 1])
    g, h = loss.g_h(s)
    r = (E * g[:, None]).reshape(-1)
    if jac is None:
        return r, None
    n = len(s)
    out = {}
    hE = h[:, None] * E  # (N, 2)
    for k, J in jac.items():
        J3 = J.reshape(n, 2, -1)
        eJ = np.einsum("ni,nid->nd", E, J3)
        Jr = g[:, None, None] * J3 + hE[:, :, None] * eJ[:, None, :]
        out[k] = Jr.reshape(2 * n, -1)
    return r, out


def _robust_callback(spec: ReprojectionSpec, keys: list[int], loss: Loss, this, values, H):
    vals = read_vals(spec, values)
    want = H is not None
    e, jac = reprojection_residual(spec, vals, want)
    r, jr = robustify(e, jac, loss)
    if want:
        for i, k in enumerate(keys):
            H[i] = jr[k]
    return r


def make_robust_reprojection_factor(spec: ReprojectionSpec, loss: Loss):
    """A per-image reprojection factor with the loss per corner (or per image, GTSAM's)."""
    import gtsam

    n = 2 * len(spec.image_points)
    unit = gtsam.noiseModel.Isotropic.Sigma(n, 1.0)
    if loss.per == "image":
        robust = gtsam.noiseModel.Robust.Create(loss.gtsam_mestimator(), unit)
        return make_reprojection_factor(spec, noise=robust)
    keys = spec.keys
    return gtsam.CustomFactor(unit, keys, partial(_robust_callback, spec, keys, loss))


def redescending(loss: Loss | None) -> bool:
    """True for losses whose cost is not convex (Cauchy): they get a Huber warm start."""
    return loss is not None and loss.kind == "cauchy"

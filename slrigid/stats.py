"""Foundation layer: residual statistics and robust scales, one place for each.

Residual statistics are named by convention (docs/conventions.md): ``*_per_coordinate`` is
over the x and y components taken separately (Caliber's convention); ``*_per_point`` over
per-corner Euclidean distances (OpenCV's); ``rms_px_per_point = sqrt(2) *
rms_px_per_coordinate``.
"""

from __future__ import annotations

import numpy as np

MAD_TO_SIGMA = 1.4826  #: sigma of a normal distribution / its median absolute deviation


def residual_stats(e: np.ndarray) -> dict:
    """Statistics of a stacked residual vector ``[u0, v0, u1, v1, ...]`` [px]."""
    e = np.asarray(e, dtype=float)
    n = len(e) // 2
    if n == 0:
        return {"n_points": 0}
    a = np.abs(e)
    d = np.hypot(e[0::2], e[1::2])
    return {
        "n_points": int(n),
        "rms_px_per_point": float(np.sqrt(np.mean(d**2))),
        "rms_px_per_coordinate": float(np.sqrt(np.mean(e**2))),
        "mean_abs_px_per_coordinate": float(np.mean(a)),
        "median_abs_px_per_coordinate": float(np.median(a)),
        "max_abs_px_per_coordinate": float(np.max(a)),
        "mean_px_per_point": float(np.mean(d)),
        "max_px_per_point": float(np.max(d)),
    }


def robust_sigma(e: np.ndarray) -> float:
    """``1.4826 * median |e|``: the per-coordinate noise sigma [px] if most residuals are noise."""
    e = np.asarray(e, dtype=float)
    return float(MAD_TO_SIGMA * np.median(np.abs(e))) if len(e) else 0.0

"""Factors layer: slrigid's GTSAM factors, pure residual functions plus thin CustomFactor wrappers.

Shipped as ``slrigid.factors`` (see pyproject.toml). Tangent order everywhere is GTSAM's:
Pose3 ``[omega, v]`` with right perturbation; Cal3DS2 ``[fx, fy, s, cx, cy, k1, k2, p1, p2]``.
"""

from .chain import Term, evaluate_chain
from .lens import MODELS, get_model
from .reprojection import ReprojectionSpec, make_reprojection_factor, reprojection_residual

__all__ = [
    "MODELS",
    "ReprojectionSpec",
    "Term",
    "evaluate_chain",
    "get_model",
    "make_reprojection_factor",
    "reprojection_residual",
]

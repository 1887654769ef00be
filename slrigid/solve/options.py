"""solve layer: the options of a calibration (``SolveOptions``): LM settings, checks, the
robust loss, outlier rejection, the initial values and the restarts."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, kw_only=True)
class SolveOptions:
    """Levenberg-Marquardt settings (GTSAM) and checks."""

    max_iterations: int = 100
    relative_error_tol: float = 1e-10
    absolute_error_tol: float = 1e-12
    diagonal_damping: bool = True  # Marquardt scaling: damping proportional to diag(J^T J)
    # GTSAM's lambda update: False = Nielsen's (shrinks lambda by how well the step was
    # predicted; the default), True = the fixed factor-of-10 schedule
    fixed_lambda_factor: bool = False
    pin_sigma: float = 1e-6
    check_rank: bool = True
    loss: str | None = None  # per-corner robust loss "huber:K" | "cauchy:K" [px] (factors.robust)
    reject: float | None = None  # iterative outlier rejection at this many sigmas (slrigid.driver)
    init: str = "auto"  # initial values: "auto" | "hints" | "corners" (slrigid.init.initialize)
    # corners start: radial distortion from the division model (slrigid.init.division) before
    # Zhang's closed form; False: a pinhole start (what a restart tries, slrigid.driver)
    distortion_start: bool = True
    restart: bool = True  # restart a failed / local-minimum solve (slrigid.driver)

"""solve layer: Levenberg-Marquardt over a GTSAM factor graph, stepped from Python.

GTSAM linearises the graph, eliminates each damped linear system (multifrontal, Cholesky
preferred, COLAMD ordering) and retracts the values; this module runs the outer loop of
``gtsam.LevenbergMarquardtOptimizer`` (GTSAM 4.3, ``LevenbergMarquardtOptimizer.cpp``):
the same damping (Marquardt's diagonal of J^T J clamped to [1e-6, 1e32], or the
identity), the same model-fidelity test, the same lambda updates (Nielsen's, or a fixed
factor 10) and the same stopping rules.

Why not GTSAM's own loop: the reprojection factors are ``gtsam.CustomFactor`` callbacks,
and pybind11 hands a callback a *copy* of the whole ``Values`` unless the values are a
Python-held object. Inside GTSAM's optimizer they never are, so every factor call copied
every variable: O(N) per call, O(N^2) per linearisation in the number of images (py-spy
at 1600 stereo frames: ``gtsam::Values::Values`` in 98 of the 330 samples of
``iterate``). Here every ``Values`` the graph sees was made in Python, and a callback gets
a reference. ``tests/test_lm.py`` checks this loop against GTSAM's optimizer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: GTSAM's ``LevenbergMarquardtParams`` defaults (4.3), which this loop keeps
LAMBDA_INITIAL = 1e-5
LAMBDA_FACTOR = 10.0
LAMBDA_UPPER_BOUND = 1e5
LAMBDA_LOWER_BOUND = 0.0
MIN_MODEL_FIDELITY = 1e-3
MIN_DIAGONAL = 1e-6
MAX_DIAGONAL = 1e32


@dataclass
class LMRun:
    """The end of one LM run."""

    values: object  # gtsam.Values
    iterations: int  # accepted steps
    error: float  # the graph's error at ``values``: 0.5 * sum of squared whitened residuals
    lambda_: float
    termination: str  # "converged" | "max_iterations" | "lambda_upper_bound"


def hessian_diagonal(linear, dims: dict[int, int]) -> dict[int, np.ndarray]:
    """diag(J^T J) per key of a linear graph of Jacobian factors (noise baked in).
    ``dims``: each key's tangent dimension."""
    diag = {key: np.zeros(d) for key, d in dims.items()}
    for i in range(linear.size()):
        factor = linear.at(i)
        A, _ = factor.jacobian()  # whitened, the factor's key blocks side by side
        column_sq = np.einsum("ij,ij->j", A, A)
        start = 0
        for key in factor.keys():
            diag[key] += column_sq[start:start + dims[key]]
            start += dims[key]
    return diag


def damped_system(linear, lam: float, sqrt_diagonal: dict[int, np.ndarray] | None,
                  dims: dict[int, int]):
    """``linear`` with a prior D delta = 0 of sigma 1/sqrt(lam) on every key (GTSAM's
    form, so the same rounding): D the square root of the clamped Hessian diagonal
    (Marquardt) or the identity (``sqrt_diagonal`` None)."""
    import gtsam

    damped = gtsam.GaussianFactorGraph()
    damped.push_back(linear)  # the same factors, shared (clone() would deep-copy them)
    models: dict = {}  # one noise model per dimension, as GTSAM's cache
    for key, d in dims.items():
        if d not in models:
            models[d] = gtsam.noiseModel.Isotropic.Sigma(d, 1.0 / np.sqrt(lam))
        scale = sqrt_diagonal[key] if sqrt_diagonal is not None else np.ones(d)
        damped.add(gtsam.JacobianFactor(key, np.diag(scale), np.zeros(d), models[d]))
    return damped


class _Lambda:
    """The damping and its update rule, as GTSAM 4.3's ``LevenbergMarquardtState``
    (``increaseLambda`` / ``decreaseLambda``): the growth factor starts at 10; with
    Nielsen's rule it doubles with each rejected step and returns to 2 after an accepted
    one (the 4.3 wheel's lambda sequence, which ``tests/test_lm.py`` compares)."""

    def __init__(self, fixed_factor: bool):
        self.value = LAMBDA_INITIAL
        self.factor = LAMBDA_FACTOR
        self.fixed = fixed_factor

    def increase(self) -> None:
        self.value *= self.factor
        if not self.fixed:
            self.factor *= 2.0

    def decrease(self, model_fidelity: float) -> None:
        if self.fixed:
            self.value /= self.factor
        else:
            self.value *= max(1.0 / 3.0, 1.0 - (2.0 * model_fidelity - 1.0) ** 3)
            self.factor = 2.0
        self.value = max(LAMBDA_LOWER_BOUND, self.value)


def levenberg_marquardt(graph, values, *, max_iterations: int, relative_error_tol: float,
                        absolute_error_tol: float, diagonal_damping: bool,
                        fixed_lambda_factor: bool) -> LMRun:
    """Minimise ``graph.error`` from ``values`` (a ``gtsam.Values``), stopping as GTSAM's
    ``NonlinearOptimizer::defaultOptimize`` does: after ``max_iterations`` accepted steps,
    or when an iteration lowers the error by at most ``relative_error_tol`` of it or by at
    most ``absolute_error_tol`` (an iteration that finds no step lowers it by 0)."""
    dims = {int(k): int(d) for k, d in values.dims().items()}
    lam = _Lambda(fixed_lambda_factor)
    error = graph.error(values)
    iterations = 0
    while iterations < max_iterations and error > 0 and np.isfinite(error):
        step = _iterate(graph, values, error, lam, dims, diagonal_damping, relative_error_tol)
        if step is None:  # no step passed; the error is unchanged: converged or given up
            break
        iterations += 1
        decrease = error - step[1]
        relative_decrease = decrease / error
        values, error = step
        if relative_decrease <= relative_error_tol or decrease <= absolute_error_tol:
            break
    if lam.value >= LAMBDA_UPPER_BOUND:
        termination = "lambda_upper_bound"
    elif iterations >= max_iterations:
        termination = "max_iterations"
    else:
        termination = "converged"
    return LMRun(values, iterations, float(error), lam.value, termination)


def _iterate(graph, values, error: float, lam: _Lambda, dims: dict[int, int],
             diagonal_damping: bool, relative_error_tol: float):
    """One LM iteration (GTSAM's ``iterate`` and ``tryLambda``): linearise once, then raise
    the damping until a step passes the model-fidelity test. Returns ``(values, error)``
    of the accepted step, or None where none was accepted: the cost change of a step fell
    below ``relative_error_tol`` of the error, or the damping reached its upper bound."""
    linear = graph.linearize(values)
    sqrt_diagonal = None
    if diagonal_damping:
        sqrt_diagonal = {k: np.sqrt(np.clip(v, MIN_DIAGONAL, MAX_DIAGONAL))
                         for k, v in hessian_diagonal(linear, dims).items()}
    old_linear_error = linear.error(values.zeroVectors())
    while True:
        try:
            delta = damped_system(linear, lam.value, sqrt_diagonal, dims).optimize()
        except RuntimeError:  # GTSAM's indeterminate-system exception: more damping
            delta = None
        linear_decrease = old_linear_error - linear.error(delta) if delta is not None else -1.0
        if linear_decrease >= 0:  # a valid step
            new_values = values.retract(delta)
            new_error = graph.error(new_values)
            decrease = error - new_error
            if linear_decrease > np.finfo(float).eps * old_linear_error:
                model_fidelity = decrease / linear_decrease
                if model_fidelity > MIN_MODEL_FIDELITY:
                    lam.decrease(model_fidelity)
                    return new_values, new_error
            if abs(decrease) < relative_error_tol * error:  # not worth more damping
                return None
        lam.increase()
        if lam.value >= LAMBDA_UPPER_BOUND:
            return None

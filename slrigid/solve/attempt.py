"""solve layer: one Levenberg-Marquardt attempt on a built problem from given initial values.

:func:`solve_once` fixes the gauge, builds the factor graph, runs the rank check at the
initial values (its failure is returned, deferred: the driver re-checks it at the end point),
runs LM (``solve.lm``) and evaluates the residuals. It never re-solves: restarts, warm starts and
outlier rejection are the driver's (``slrigid.driver``), and the verdict on the attempt is
``solve.verdicts.judge``'s.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..errors import SolveError, UndeterminedError
from ..factors.reprojection import reprojection_residual
from ..factors.robust import Loss
from ..graph.build import build_graph, from_gtsam_values, to_gtsam_values
from ..graph.gauge import analyse_gauge
from ..graph.rank import undetermined_error
from ..init.initialize import scene_size
from ..model.problem import Problem, where
from .lm import levenberg_marquardt
from .options import SolveOptions
from .result import CalibrationResult, evaluate_residuals

#: RMS per coordinate [px] above which a result carries the "large residual" warning
LARGE_RESIDUAL_PX = 5.0


@dataclass
class Attempt:
    """One LM attempt: its result and what the verdict on it needs."""

    result: CalibrationResult
    termination: str  # "converged" | "max_iterations" | "lambda_upper_bound"
    #: the rank check's refusal at the initial values, re-checked at the end point, or None
    deferred: UndeterminedError | None
    scene_size: float  # of the initial values (the runaway test's yardstick)


def solve_once(problem: Problem, init: dict, init_notes: list[str], *, variant: str | None,
               gauge_at: dict | None, loss: Loss | None, options: SolveOptions,
               stages: dict, started: float, rank_checked: bool = False) -> Attempt:
    """LM from ``init`` on ``problem``; ``stages`` holds the timings of the work before
    (problem build, initialisation) and ``started`` its ``time.perf_counter()`` start.
    ``rank_checked``: ``init`` is the point ``solve.determinacy.determinacy`` already found
    fully determined (no rank check repeated there).

    Raises
    ------
    SolveError
        The graph error or a value became non-finite.
    """
    opts = options
    t1 = time.perf_counter()
    L = scene_size(problem, init)
    stages["scene_size"] = time.perf_counter() - t1
    t_init = time.perf_counter() - started
    gauge = analyse_gauge(problem, init, L, opts.pin_sigma)
    graph, specs = build_graph(problem, init, gauge, gauge_at or init, loss=loss)
    vals = to_gtsam_values(problem, init)
    deferred = (undetermined_error(problem, graph, vals, L)
                if opts.check_rank and not rank_checked else None)
    t1 = time.perf_counter()
    initial_error = graph.error(vals)
    result, iters, final_error, lam, termination = run_lm(graph, vals, opts, opts.diagonal_damping)
    t_lm = time.perf_counter() - t1
    if not np.isfinite(final_error):
        reason, state = nonfinite_report(problem, specs, init, iters, initial_error, final_error)
        raise SolveError(f"{reason}; {state}",
                         {"iterations": iters, "initial_error": float(initial_error)}, reason=reason)
    values = from_gtsam_values(problem, result)
    for k, x in values.items():
        if not np.all(np.isfinite(x)):
            raise SolveError(f"non-finite value for {problem.var_by_key(k).label(problem)}")
    solver = {
        "engine": "Levenberg-Marquardt on GTSAM (slrigid.solve.lm)",
        "damping": "Marquardt (diagonal of J^T J)" if opts.diagonal_damping else "identity",
        "lambda_update": "fixed factor 10" if opts.fixed_lambda_factor else "Nielsen",
        "loss": str(loss) if loss is not None else "none",
        "iterations": int(iters),
        "initial_error": float(initial_error),
        "final_error": float(final_error),
        "termination": termination,
        "lambda": float(lam),
        "seconds": float(t_init + t_lm + 0.0),
        "seconds_initialization": float(t_init),
        **{f"seconds_initialization_{k}": float(v) for k, v in stages.items()},
        "seconds_lm": float(t_lm),
    }
    residuals, per_obs = evaluate_residuals(problem, specs, values)
    res = CalibrationResult(
        problem=problem,
        values=values,
        initial=init,
        gauge=gauge,
        solver=solver,
        residuals=residuals,
        per_observation=per_obs,
        variant=variant,
        notes=problem.notes + init_notes,
        graph=graph,
        gtsam_values=result,
    )
    rms = residuals["all"]["rms_px_per_coordinate"]
    if rms > LARGE_RESIDUAL_PX:
        res.warnings.append(
            f"large residual ({rms:.3g} px per coordinate): the solve may be in a local minimum "
            "(initial values far off) or the model may not fit the rig"
        )
    return Attempt(result=res, termination=termination, deferred=deferred, scene_size=L)


def nonfinite_report(problem: Problem, specs, init: dict, iterations: int, initial_error: float,
                     final_error: float) -> tuple[str, str]:
    """Why the graph error is not finite: the variables holding NaN/inf at the start, or the
    views whose residuals are not finite there (e.g. a corner at zero depth)."""
    bad_vars = [v.label(problem) for v in problem.variables
                if not np.all(np.isfinite(np.asarray(init[v.key], dtype=float)))]
    bad_views = []
    if not bad_vars:
        for ref, spec in zip(problem.refs, specs, strict=True):
            with np.errstate(all="ignore"):
                e, _ = reprojection_residual(spec, {k: init[k] for k in spec.keys}, want_jac=False)
            if not np.all(np.isfinite(e)):
                bad_views.append(where(problem, ref))
    if bad_vars:
        why = f"non-finite initial values of {', '.join(bad_vars[:5])}"
    elif bad_views:
        why = f"non-finite residuals at the start in {', '.join(bad_views[:3])}"
    else:
        why = "the values became non-finite during the iterations"
    return (f"NaN in the graph: {why}",
            f"last state: {iterations} iterations, error {initial_error:.6g} -> {final_error:.6g}")


def run_lm(graph, vals, opts: SolveOptions, diagonal_damping: bool):
    """One LM run (``solve.lm``: GTSAM's linearisation, elimination and rules, stepped from
    Python): ``(values, iterations, final error, lambda, termination)``."""
    run = levenberg_marquardt(graph, vals, max_iterations=opts.max_iterations,
                              relative_error_tol=opts.relative_error_tol,
                              absolute_error_tol=opts.absolute_error_tol,
                              diagonal_damping=diagonal_damping,
                              fixed_lambda_factor=opts.fixed_lambda_factor)
    return run.values, run.iterations, run.error, run.lambda_, run.termination

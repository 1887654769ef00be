"""The core solve: build the factor graph of a rig, fix its gauge, run LM, report.

``calibrate(setup, observations)`` returns a :class:`CalibrationResult` whose
``to_dict()`` is the content of ``calibration.json`` (format ``slrigid-calibration/1``).

Residual statistics are named by convention (docs/conventions.md): ``*_per_coordinate``
is over the x and y components taken separately (Caliber's convention); ``*_per_point``
over per-corner Euclidean distances (OpenCV's); ``rms_px_per_point = sqrt(2) *
rms_px_per_coordinate``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..driver import make_robust_reprojection_factor, parse_loss, redescending
from ..errors import SolveError
from ..factors.priors import make_pin_factor
from ..factors.reprojection import make_batch_factor, reprojection_residual
from ..factors.values import read_value
from ..geometry import inv_T
from ..graph.gauge import GaugeReport, add_pins, analyse_gauge
from ..init.initialize import initial_values, insert_value, scene_size
from ..model.limits import check_memory
from ..model.problem import Problem
from ..model.setup import MODEL_PARAMS, Observations, Setup

FORMAT = "slrigid-calibration/1"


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
    loss: str | None = None  # per-corner robust loss "huber:K" | "cauchy:K" [px] (slrigid.robust)
    reject: float | None = None  # iterative outlier rejection at this many sigmas (slrigid.robust)
    init: str = "auto"  # initial values: "auto" | "hints" | "corners" (slrigid.initialize)
    # corners start: radial distortion from the division model (slrigid.division) before
    # Zhang's closed form; False: a pinhole start (what a restart tries, degeneracy.finish)
    distortion_start: bool = True
    restart: bool = True  # restart a failed / local-minimum solve (slrigid.degeneracy.finish)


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


def pose_dict(T: np.ndarray) -> dict:
    return {"R": np.asarray(T[:3, :3]).tolist(), "t": np.asarray(T[:3, 3]).tolist()}


@dataclass
class CalibrationResult:
    """Outcome of a solve; ``to_dict()`` is calibration.json."""

    problem: Problem
    values: dict  # key -> numpy value at the optimum
    initial: dict
    gauge: GaugeReport
    solver: dict
    residuals: dict  # "all" and per camera
    per_observation: list[dict]
    variant: str | None = None
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    graph: object = None  # gtsam.NonlinearFactorGraph (with gauge pins)
    gtsam_values: object = None
    rejected: list | None = None  # outlier rejection: the rejected corners (slrigid.robust)
    rejection: dict | None = None  # outlier rejection: settings, sigma, rounds

    # -------------------------------------------------------------- accessors
    @property
    def setup(self) -> Setup:
        return self.problem.setup

    def intrinsics(self, camera: str) -> dict[str, float]:
        cam = self.setup.camera(camera)
        vec = self.values[self.problem.var("intrinsics", cam.group).key]
        return {n: float(x) for n, x in zip(cam.param_names, vec, strict=True)}

    def edge(self, frame: str, config: int = 0) -> np.ndarray:
        """``parent_T_frame`` at the optimum in configuration index ``config``."""
        p = self.problem
        j = self.setup.frame(frame).joint
        if j.type == "rigid":
            return self.values[p.var("rigid", frame).key]
        if j.type == "casual":
            return self.values[p.var("casual", frame, config).key]
        from ..model.kinematics import scalar_joint_T

        cfg = p.obs.configurations[config]
        if j.type == "fixed":
            return np.eye(4) if j.pose is None else np.asarray(j.pose)
        if j.type == "measured":
            return np.asarray(cfg.measured[frame])
        qv, sv = p.var("value", frame, config), p.var("scale", frame)
        q = self.values[qv.key] if qv else float(cfg.measured[frame])
        s = self.values[sv.key] if sv else 1.0
        return scalar_joint_T(j, q, s)

    def world_T(self, frame: str, config: int = 0) -> np.ndarray:
        T = np.eye(4)
        for f in self.setup.path_from_world(frame):
            T = T @ self.edge(f, config)
        return T

    # -------------------------------------------------------------- output
    def frames_dict(self) -> dict:
        p = self.problem
        cfgs = p.obs.configurations
        out = {}
        for f in self.setup.frames:
            j = f.joint
            entry: dict = {"parent": f.parent, "joint": j.type}
            if f.name not in p.used_configs:
                entry["note"] = "not on the path of any observation: not estimated"
                out[f.name] = entry
                continue
            if j.type == "rigid":
                entry["pose"] = pose_dict(self.values[p.var("rigid", f.name).key])
            elif j.type == "casual":
                entry["poses"] = {
                    cfgs[v.config].id: pose_dict(self.values[v.key])
                    for v in p.variables
                    if v.role == "casual" and v.name == f.name
                }
            elif j.is_scalar_joint:
                unit = "deg" if j.type == "revolute" else "length"
                conv = np.degrees if j.type == "revolute" else float
                vals = {
                    cfgs[v.config].id: float(conv(self.values[v.key]))
                    for v in p.variables
                    if v.role == "value" and v.name == f.name
                }
                if vals:
                    entry[f"values_{unit}"] = vals
                sv = p.var("scale", f.name)
                if sv is not None:
                    entry["scale"] = float(self.values[sv.key])
                if not vals and sv is None:
                    entry["note"] = "known: nothing estimated"
            else:
                entry["note"] = "known: nothing estimated"
            out[f.name] = entry
        return out

    def cameras_dict(self) -> dict:
        out = {}
        for cam in self.setup.cameras:
            out[cam.name] = {
                "model": cam.model,
                "frame": cam.frame,
                "image_size": list(cam.image_size),
                "intrinsics_group": cam.group,
                "intrinsics": self.intrinsics(cam.name),
                "fixed": list(cam.fix),
            }
        return out

    def uncertainty(self, sigma: float | None = None):
        """Covariances at the optimum (``slrigid.uncertainty.Uncertainty``); ``sigma`` is
        the corner noise [px], estimated from the residuals when ``None``. Cached."""
        from ..analysis.uncertainty import Uncertainty

        cache = self.__dict__.setdefault("_uncertainty_cache", {})
        if sigma not in cache:
            cache[sigma] = Uncertainty(self, sigma)
        return cache[sigma]

    def uncertainty_dict(self, sigma: float | None = None) -> dict:
        """The ``uncertainty`` block of calibration.json; an ``error`` string, never a raise."""
        from ..errors import InputError

        try:
            return self.uncertainty(sigma).to_dict()
        except InputError:
            raise
        except Exception as exc:  # noqa: BLE001 - the calibration itself is still valid
            return {"error": f"uncertainty not computed: {type(exc).__name__}: {exc}"}

    def to_dict(self, sigma: float | None = None) -> dict:
        """calibration.json; ``sigma`` [px]: given corner noise for the uncertainty block."""
        p = self.problem
        return {
            "format": FORMAT,
            "setup": p.setup.name,
            "variant": self.variant or "base",
            "unit": p.setup.unit,
            "cameras": self.cameras_dict(),
            "frames": self.frames_dict(),
            "residuals": self.residuals,
            "per_observation": self.per_observation,
            "solver": self.solver,
            "gauge": self.gauge.to_dict(),
            "n_free_parameters": p.n_free_parameters(),
            "n_residuals": 2 * p.obs.n_points,
            "notes": list(self.notes),
            "warnings": list(self.warnings),
            **({} if self.rejected is None else
               {"rejected": self.rejected, "outlier_rejection": self.rejection}),
            "uncertainty": self.uncertainty_dict(sigma),
        }

    def summary(self) -> str:
        """A short text a person can read."""
        lines = [f"slrigid: {self.setup.name} ({self.variant or 'base'})"]
        lines.append(f"  {'camera':<16} {'points':>7} {'RMS/coord px':>13} {'RMS/point px':>13}")
        for name, st in self.residuals.items():
            lines.append(
                f"  {name:<16} {st['n_points']:>7} {st['rms_px_per_coordinate']:>13.5f} "
                f"{st['rms_px_per_point']:>13.5f}"
            )
        s = self.solver
        lines.append(
            f"  LM: {s['iterations']} iterations, {s['termination']}, error {s['initial_error']:.6g}"
            f" -> {s['final_error']:.6g}, {s['seconds']:.3f} s"
        )
        for ln in self.gauge.lines():
            lines.append(f"  gauge: {ln}")
        for n in self.notes:
            lines.append(f"  note: {n}")
        if self.rejection is not None:
            r = self.rejection
            lines.append(f"  outlier rejection: {r['n_rejected']} of {r['n_corners']} corners beyond "
                         f"{r['threshold_px_per_point']:.4g} px ({r['rounds']} rounds)")
        for w in self.warnings:
            lines.append(f"  WARNING: {w}")
        return "\n".join(lines)


# ---------------------------------------------------------------------- build
BATCH = 4  # images per reprojection factor (1, 4, 8, 16 compared: BENCHMARKS.md speed notes)


def batches(specs: list, size: int) -> list[list]:
    """``specs`` in groups of up to ``size`` images of one camera (the same intrinsics key,
    lens model and free mask), in their order: each group becomes one vectorised factor
    (``factors.reprojection.make_batch_factor``)."""
    groups: dict = {}
    for sp in specs:
        groups.setdefault((sp.calib_key, sp.model.name, sp.free_mask.tobytes()), []).append(sp)
    return [g[i:i + size] for g in groups.values() for i in range(0, len(g), size)]


def build_graph(problem: Problem, init: dict, gauge: GaugeReport | None, pin_at: dict | None = None,
                loss=None):
    """The factor graph: reprojection factors, fixed-intrinsics holds, encoder priors, pins."""
    import gtsam

    graph = gtsam.NonlinearFactorGraph()
    specs = problem.specs()
    if loss is None:
        for batch in batches(specs, BATCH):
            graph.add(make_batch_factor(batch))
    else:
        for spec in specs:
            graph.add(make_robust_reprojection_factor(spec, loss))
    # hold fixed intrinsics entries exactly: their Jacobian columns are zero, so a unit
    # prior at the initial value gives them a zero step and no coupling.
    for group, cams in problem.setup.groups().items():
        cam = cams[0]
        var = problem.var("intrinsics", group)
        rows = [i for i, n in enumerate(cam.param_names) if n in cam.fix]
        if rows:
            graph.add(make_pin_factor(var.key, var.kind, init[var.key], rows, 1.0))
    # encoder noise: measured joint values with sigma become variables with a prior
    for v in problem.variables:
        if v.role != "value":
            continue
        j = problem.setup.frame(v.name).joint
        if j.value == "measured" and j.sigma is not None:
            q = float(problem.obs.configurations[v.config].measured[v.name])
            graph.add(make_pin_factor(v.key, "scalar", q, [0], j.sigma))
    if gauge is not None:
        add_pins(graph, gauge, init if pin_at is None else pin_at)
    return graph, specs


def to_gtsam_values(problem: Problem, init: dict):
    import gtsam

    vals = gtsam.Values()
    for v in problem.variables:
        insert_value(vals, v.key, v.kind, init[v.key])
    return vals


def from_gtsam_values(problem: Problem, vals) -> dict:
    return {v.key: read_value(vals, v.key, v.kind) for v in problem.variables}


def check_determined(problem: Problem, graph, vals, L: float) -> None:
    """Refuse a problem whose Hessian (gauge pinned) is singular, naming the directions
    (``slrigid.check``; skipped above ``check.MAX_DENSE`` parameters)."""
    from ..analysis.check import undetermined_error

    err = undetermined_error(problem, graph, vals, L)
    if err is not None:
        raise err


def _ordering(problem: Problem):
    import gtsam

    o = gtsam.Ordering()
    for v in problem.variables:
        o.push_back(v.key)
    return o


# ---------------------------------------------------------------------- solve
def calibrate(
    setup: Setup,
    observations: Observations,
    variant: str | None = None,
    *,
    initial: dict | None = None,
    gauge_at: dict | None = None,
    options: SolveOptions | None = None,
) -> CalibrationResult:
    """Solve every unknown of a rig by Levenberg-Marquardt on the reprojection error.

    Parameters
    ----------
    setup, observations
        As read by ``slrigid.load_setup`` / ``slrigid.load_observations``.
    variant : str, optional
        Name of a rigidity variant of the setup (``setup.variants``).
    initial : dict, optional
        ``key -> numpy value`` initial values (see ``Problem.variables``); by default they
        come from the hints in the observations file.
    gauge_at : dict, optional
        Values at which the gauge pins are centred (default: the initial values). Tests
        pass the truth so that a noiseless solve must land exactly on it.
    options : SolveOptions, optional

    Raises
    ------
    InputError
        Bad or insufficient input (CLI exit 2); ``UndeterminedError`` when the data cannot
        fix some unknown.
    SolveError
        The solve did not converge or produced non-finite values (CLI exit 1).
    """
    from ..io.readers import check_consistency

    opts = options or SolveOptions()
    loss = parse_loss(opts.loss)
    if (opts.reject is not None or (loss is not None and opts.restart)
            or (initial is None and redescending(loss))):
        from ..driver import calibrate_robust  # rejection rounds, Huber warm start, restarts

        return calibrate_robust(setup, observations, variant, initial=initial,
                                gauge_at=gauge_at, options=opts)
    s = setup.with_variant(variant)
    check_consistency(s, observations)
    t0 = time.perf_counter()
    problem = Problem.build(s, observations)
    check_memory(problem)  # refuse up front what would not fit (slrigid.limits)
    stages = {"problem": time.perf_counter() - t0}
    if initial is None:
        init, init_notes = _staged_start(problem, opts) or initial_values(
            problem, mode=opts.init, distortion=opts.distortion_start, timings=stages)
    else:
        init, init_notes = dict(initial), ["initial values given by the caller"]
    t1 = time.perf_counter()
    L = scene_size(problem, init)
    stages["scene_size"] = time.perf_counter() - t1
    t_init = time.perf_counter() - t0
    gauge = analyse_gauge(problem, init, L, opts.pin_sigma)
    graph, specs = build_graph(problem, init, gauge, gauge_at or init, loss=loss)
    vals = to_gtsam_values(problem, init)
    from .verdicts import finish, rank_check  # degenerate data, failed solves, restarts

    deferred = rank_check(problem, graph, vals, L, init) if opts.check_rank else None
    t1 = time.perf_counter()
    initial_error = graph.error(vals)
    # (a stalled LM is restarted, e.g. with the other damping, by degeneracy.finish)
    result, iters, final_error, lam, termination = _run_lm(graph, vals, opts, opts.diagonal_damping)
    t_lm = time.perf_counter() - t1
    if not np.isfinite(final_error):
        from .verdicts import nonfinite_report

        raise SolveError(nonfinite_report(problem, specs, init, iters, initial_error, final_error),
                         {"iterations": iters, "initial_error": float(initial_error)})
    values = from_gtsam_values(problem, result)
    for k, x in values.items():
        if not np.all(np.isfinite(x)):
            raise SolveError(f"non-finite value for {problem.var_by_key(k).label(problem)}")
    solver = {
        "engine": "gtsam LevenbergMarquardt",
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
    if rms > 5.0:
        res.warnings.append(
            f"large residual ({rms:.3g} px per coordinate): the solve may be in a local minimum "
            "(initial values far off) or the model may not fit the rig"
        )
    return finish(res, termination, deferred=deferred, L0=L, setup=setup,
                  observations=observations, variant=variant, initial=initial,
                  gauge_at=gauge_at, options=opts)


def _staged_start(problem: Problem, opts: SolveOptions):
    """Initial values for a rig with non-Cal3DS2 lenses whose intrinsics come from the corners:
    the same rig solved with Cal3DS2 lenses first (from the corners), its optimum converted
    (``factors.lens.from_cal3ds2``; entries the setup fixes held at their initial value, else
    0) and its poses kept. A zero-distortion start of a wide radial6 / fisheye lens does not
    converge (the ladybug); None when no group needs this."""
    import dataclasses

    from ..factors.lens import from_cal3ds2
    from ..init.initialize import group_hint

    setup, obs = problem.setup, problem.obs
    ds2 = set(MODEL_PARAMS["Cal3DS2"])
    staged = {g: cams for g, cams in setup.groups().items() if cams[0].model != "Cal3DS2"
              and (opts.init == "corners" or group_hint(problem, cams) is None)}
    if not staged or opts.init == "hints":
        return None
    cams = tuple(
        dataclasses.replace(c, model="Cal3DS2", fix=tuple(
            sorted((set(c.fix) & ds2) | {"s"} | ({"p1", "p2"} if "p1" not in c.param_names else set()))))
        if c.group in staged else c
        for c in setup.cameras
    )
    first = calibrate(dataclasses.replace(setup, cameras=cams), obs,
                      options=opts)
    by_label = {(v.role, v.name, v.config): v.key for v in first.problem.variables}
    init = {}
    for v in problem.variables:
        x = first.values[by_label[(v.role, v.name, v.config)]]
        if v.role == "intrinsics" and v.name in staged:
            cam = staged[v.name][0]
            x = from_cal3ds2(cam.model, x)
            hint = group_hint(problem, staged[v.name]) or {}
            for i, n in enumerate(cam.param_names):
                if n in cam.fix:
                    x[i] = float(hint.get(n, 0.0))
        init[v.key] = x
    names = ", ".join(f"{g} ({c[0].model})" for g, c in staged.items())
    return init, [f"initial values: the rig solved first with Cal3DS2 lenses for {names} "
                  f"(RMS {first.residuals['all']['rms_px_per_coordinate']:.4g} px per coordinate), "
                  "converted and refined", *first.notes]


def _run_lm(graph, vals, opts: SolveOptions, diagonal_damping: bool):
    """One GTSAM LM run: ``(values, iterations, final error, lambda, termination)``."""
    import gtsam

    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(opts.max_iterations)
    params.setRelativeErrorTol(opts.relative_error_tol)
    params.setAbsoluteErrorTol(opts.absolute_error_tol)
    params.setDiagonalDamping(diagonal_damping)
    params.setUseFixedLambdaFactor(opts.fixed_lambda_factor)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, vals, params)
    result = optimizer.optimize()
    iters, err, lam = optimizer.iterations(), optimizer.error(), optimizer.lambda_()
    if iters >= opts.max_iterations:
        termination = "max_iterations"
    elif lam >= params.getlambdaUpperBound():
        termination = "lambda_upper_bound"
    else:
        termination = "converged"
    return result, iters, err, lam, termination


def evaluate_residuals(problem: Problem, specs, values: dict):
    """Residual statistics: all, per camera, and per observation."""
    per_cam: dict[str, list] = {c.name: [] for c in problem.setup.cameras}
    per_obs = []
    allr = []
    for ref, spec in zip(problem.refs, specs, strict=True):
        vals = {k: values[k] for k in spec.keys}
        e, _ = reprojection_residual(spec, vals, want_jac=False)
        per_cam[ref.camera].append(e)
        allr.append(e)
        ob = problem.obs.configurations[ref.config].observations[ref.index]
        st = residual_stats(e)
        per_obs.append(
            {
                "configuration": problem.obs.configurations[ref.config].id,
                "camera": ref.camera,
                "target": ref.target,
                "image": ob.image,
                "n_points": st["n_points"],
                "rms_px_per_coordinate": st["rms_px_per_coordinate"],
                "max_abs_px_per_coordinate": st["max_abs_px_per_coordinate"],
            }
        )
    out = {"all": residual_stats(np.concatenate(allr))}
    for name, es in per_cam.items():
        if es:
            out[name] = residual_stats(np.concatenate(es))
    return out, per_obs


def camera_T_target(result: CalibrationResult, config: int, camera: str, target: str):
    """Predicted ``camera_T_target`` at the optimum (numpy 4x4)."""
    s = result.setup
    return inv_T(result.world_T(s.camera(camera).frame, config)) @ result.world_T(
        s.target(target).frame, config
    )

"""analysis layer: leave-one-out cross-validation (LOOCV) of a rig model.

The unit left out is one observation: one camera image of one target in one configuration
(Caliber's unit, CALIBER-NOTES.md section 5). For each observation ``i`` the model is
fitted without it and its corners are predicted through the *full* problem's chain for that
observation; the prediction residuals of all folds are pooled and summarised with
:func:`slrigid.solve.residual_stats` (the same names as ``calibration.json``'s
``residuals``).

Methods
-------
``exact`` (default)
    Re-solve without observation ``i`` by Levenberg-Marquardt, warm-started from the full
    solution (Caliber's ``Optimizer.loocv``). Values are carried from the full problem to
    the reduced one by ``(role, name, config)``, never by key. ``from_scratch=True`` re-runs
    the whole pipeline (initial values from the file's hints) per fold instead (Caliber's
    ``Tree.loocv``).
``fast``
    No re-solve: one Gauss-Newton step from the full optimum with observation ``i``'s
    information removed. With ``H`` the Gauss-Newton Hessian of the full graph (gauge pins
    and priors included) and ``eta`` its information vector at the optimum, fold ``i`` has
    ``H_i = H - J_i^T J_i`` and ``eta_i = eta + J_i^T e_i``; the step ``H_i^-1 eta_i`` is
    computed through the Woodbury identity with one Cholesky factorisation of ``H``
    (a low-rank downdate of rank ``2 N_i``), and the left-out corners are predicted by
    the nonlinear projection at the stepped values.

A fold is *unpredictable* when the reduced problem cannot determine what the left-out
observation depends on: the observation needs a variable no other observation has (the
only view of a casual board pose), the reduced problem is undetermined
(:class:`~slrigid.errors.UndeterminedError`; more gauge freedoms than the full problem; for
``fast``, a singular downdated Hessian), or the reduced observations are inconsistent with
the setup (a camera left with no image). Such folds are listed and counted, never
predicted. A fold whose re-solve fails (:class:`~slrigid.errors.SolveError`) is listed as
*failed*.

Parallel folds: ``jobs > 1`` runs exact folds in a local process pool; ``scheduler="tcp://..."``
runs them on a Dask distributed cluster (same fold function, same numbers).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from ..driver import calibrate
from ..errors import InputError, SolveError, UndeterminedError
from ..factors.reprojection import reprojection_residual
from ..factors.values import CAL3DS2, POSE, SCALAR, read_value
from ..graph.build import ordering
from ..model.problem import Problem
from ..model.setup import Observations, Setup
from ..solve.options import SolveOptions
from ..solve.result import CalibrationResult
from ..stats import residual_stats
from .parallel import DEFAULT_TIMEOUT, blas_threads, connect, dask_map_folds

FORMAT = "slrigid-loocv/1"
METHODS = ("exact", "fast")
FOLD_MAX_ITERATIONS = 1000


# ---------------------------------------------------------------------- records
@dataclass
class Fold:
    """One left-out observation and its prediction."""

    index: int  # position among the full problem's observations
    config: int  # configuration index
    obs_index: int  # index of the observation in its configuration
    configuration: str  # configuration id
    camera: str
    target: str
    image: str
    n_points: int
    status: str = "predicted"  # "predicted" | "unpredictable" | "failed"
    reason: str | None = None
    residuals: np.ndarray | None = None  # (2N,) predicted - observed [px]
    iterations: int | None = None
    seconds: float = 0.0

    @property
    def stats(self) -> dict | None:
        return None if self.residuals is None else residual_stats(self.residuals)

    @property
    def sse(self) -> float:
        return float(np.sum(self.residuals**2)) if self.residuals is not None else float("nan")

    def ident(self) -> dict:
        return {
            "index": self.index,
            "configuration": self.configuration,
            "camera": self.camera,
            "target": self.target,
            "image": self.image,
        }

    def to_dict(self, with_residuals: bool = True) -> dict:
        d = self.ident()
        d.update({"n_points": self.n_points, "status": self.status})
        if self.reason is not None:
            d["reason"] = self.reason
        if self.residuals is not None:
            d["stats"] = self.stats
            if with_residuals:
                d["residuals_px"] = np.asarray(self.residuals).reshape(-1, 2).tolist()
        if self.iterations is not None:
            d["iterations"] = self.iterations
        d["seconds"] = self.seconds
        return d


def _stats(f: Fold) -> dict:
    """The residual statistics of a predicted fold (which has residuals)."""
    stats = f.stats
    assert stats is not None, f"fold {f.index} ({f.status}) has no residuals"
    return stats


@dataclass
class LoocvResult:
    """Outcome of :func:`loocv`; ``to_dict()`` is ``loocv.json``."""

    setup_name: str
    variant: str | None
    method: str
    from_scratch: bool
    folds: list[Fold]
    full: CalibrationResult
    timing: dict = field(default_factory=dict)

    @property
    def predicted(self) -> list[Fold]:
        return [f for f in self.folds if f.status == "predicted"]

    @property
    def unpredictable(self) -> list[Fold]:
        return [f for f in self.folds if f.status == "unpredictable"]

    @property
    def failed(self) -> list[Fold]:
        return [f for f in self.folds if f.status == "failed"]

    @property
    def pooled(self) -> dict:
        rs = [f.residuals for f in self.predicted if f.residuals is not None]
        return residual_stats(np.concatenate(rs)) if rs else {"n_points": 0}

    @property
    def rms(self) -> float:
        """Pooled LOOCV RMS per coordinate [px] (Caliber's figure); NaN if nothing predicted."""
        return float(self.pooled.get("rms_px_per_coordinate", float("nan")))

    @property
    def worst(self) -> Fold | None:
        p = self.predicted
        return max(p, key=lambda f: _stats(f)["rms_px_per_coordinate"]) if p else None

    def to_dict(self, with_residuals: bool = True) -> dict:
        w = self.worst
        worst = None
        if w is not None:
            worst = w.ident()
            worst.update({k: _stats(w)[k] for k in ("n_points", "rms_px_per_coordinate",
                                                    "max_abs_px_per_coordinate")})
        full = self.full
        return {
            "format": FORMAT,
            "setup": full.setup.name,
            "variant": self.variant or "base",
            "method": self.method,
            "warm_start": self.method == "exact" and not self.from_scratch,
            "from_scratch": self.from_scratch,
            "n_folds": len(self.folds),
            "n_predicted": len(self.predicted),
            "n_unpredictable": len(self.unpredictable),
            "n_failed": len(self.failed),
            "pooled": self.pooled,
            "worst": worst,
            "unpredictable": [dict(f.ident(), reason=f.reason) for f in self.unpredictable],
            "failed": [dict(f.ident(), reason=f.reason) for f in self.failed],
            "full_solve": {
                "residuals": full.residuals["all"],
                "n_free_parameters": full.problem.n_free_parameters(),
                "gauge_dof": full.gauge.dof,
                "solver": full.solver,
            },
            "timing": self.timing,
            "folds": [f.to_dict(with_residuals) for f in self.folds],
        }

    def summary(self) -> str:
        lines = [f"slrigid loocv: {self.setup_name} ({self.variant or 'base'}), method {self.method}"
                 + (" from scratch" if self.from_scratch else "")]
        p = self.pooled
        lines.append(
            f"  folds {len(self.folds)}: predicted {len(self.predicted)}, unpredictable "
            f"{len(self.unpredictable)}, failed {len(self.failed)}"
        )
        if p.get("n_points"):
            lines.append(
                f"  pooled LOOCV: RMS/coord {p['rms_px_per_coordinate']:.5f} px, RMS/point "
                f"{p['rms_px_per_point']:.5f} px, median |e| {p['median_abs_px_per_coordinate']:.5f},"
                f" max |e| {p['max_abs_px_per_coordinate']:.4f}"
            )
            w = self.worst
            assert w is not None  # points were predicted
            lines.append(
                f"  worst: #{w.index} {w.camera} sees {w.target} in {w.configuration} "
                f"({w.image}): RMS/coord {_stats(w)['rms_px_per_coordinate']:.4f} px"
            )
        r = self.full.residuals["all"]["rms_px_per_coordinate"]
        lines.append(f"  full-solve residual RMS/coord {r:.5f} px")
        for f in self.unpredictable + self.failed:
            lines.append(f"  {f.status}: #{f.index} {f.camera}/{f.target}@{f.configuration}: {f.reason}")
        t = self.timing
        lines.append(f"  time {t.get('seconds_total', 0):.2f} s (full solve "
                     f"{t.get('seconds_full_solve', 0):.2f} s, folds {t.get('seconds_folds', 0):.2f} s,"
                     f" {t.get('executor', 'serial')})")
        return "\n".join(lines)


# ---------------------------------------------------------------------- fold work
@dataclass
class FoldContext:
    """Everything a worker needs for exact folds (picklable: no gtsam objects)."""

    setup: Setup
    obs: Observations
    variant: str | None
    warm: dict  # (role, name, config) -> numpy value at the full optimum
    refs: list  # per fold: (config, obs_index)
    specs: list  # per fold: the full problem's ReprojectionSpec
    names: dict  # full key -> (role, name, config)
    options: SolveOptions
    from_scratch: bool = False
    gauge_dof: int = 0  # of the full problem


def _structural_gap(spec, names: dict, reduced) -> str | None:
    """Name the first variable of the left-out chain that the reduced problem lacks."""
    for k in spec.keys:
        role, name, cfg = names[k]
        if reduced.var(role, name, cfg) is None:
            where = "" if cfg is None else f" in configuration index {cfg}"
            return (f"depends on {role} {name}{where}, which no other observation determines")
    return None


def run_fold(ctx: FoldContext, i: int) -> dict:
    """Fit without observation ``i`` and predict it. Returns a plain dict (for any executor)."""
    ci, oi = ctx.refs[i]
    t0 = time.perf_counter()
    out: dict = {"i": i, "status": "predicted", "reason": None, "residuals": None,
                 "iterations": None}
    reduced_obs = ctx.obs.without(ci, oi)
    try:
        reduced = Problem.build(ctx.setup.with_variant(ctx.variant), reduced_obs)
        gap = _structural_gap(ctx.specs[i], ctx.names, reduced)
        if gap is not None:
            out.update(status="unpredictable", reason=gap)
        else:
            if ctx.from_scratch:
                initial = None
            else:
                initial = {v.key: ctx.warm[(v.role, v.name, v.config)] for v in reduced.variables}
            res = calibrate(ctx.setup, reduced_obs, ctx.variant, initial=initial,
                            options=ctx.options)
            if res.gauge.dof > ctx.gauge_dof:
                # same variables (no structural gap), more gauge freedoms: the left-out
                # observation was what fixed them, and its prediction would depend on the pins
                raise UndeterminedError(
                    f"without it the data leave {res.gauge.dof - ctx.gauge_dof} more gauge "
                    f"freedom(s) ({'; '.join(res.gauge.lines())})")
            if [(v.role, v.name, v.config) for v in res.problem.variables] != [
                (v.role, v.name, v.config) for v in reduced.variables
            ]:  # pragma: no cover - Problem.build is deterministic
                raise RuntimeError("reduced problem changed between builds")
            vals = {}
            for k in ctx.specs[i].keys:
                vals[k] = res.values[res.problem.key(*ctx.names[k])]
            e, _ = reprojection_residual(ctx.specs[i], vals, want_jac=False)
            out["residuals"] = np.asarray(e, dtype=float)
            out["iterations"] = int(res.solver["iterations"])
    except UndeterminedError as e:
        out.update(status="unpredictable", reason=f"reduced problem undetermined: {e}")
    except InputError as e:
        out.update(status="unpredictable", reason=f"reduced observations unusable: {e}")
    except SolveError as e:
        out.update(status="failed", reason=f"re-solve failed: {e}")
    out["seconds"] = time.perf_counter() - t0
    return out


def run_fold_1thread(ctx: FoldContext, i: int) -> dict:
    """:func:`run_fold` with single-threaded BLAS (for Dask workers)."""
    with blas_threads(1):
        return run_fold(ctx, i)


# worker-process state for the local pool (set once by the initializer)
_CTX: FoldContext | None = None


def _pool_init(ctx: FoldContext) -> None:
    global _CTX
    _CTX = ctx
    blas_threads(1).__enter__()  # for the life of the worker process


def _pool_fold(i: int) -> dict:
    assert _CTX is not None  # set by _pool_init
    return run_fold(_CTX, i)


def _progress(total: int, enabled: bool | None, desc: str):
    from tqdm import tqdm

    if enabled is None:
        enabled = sys.stderr.isatty()
    return tqdm(total=total, desc=desc, file=sys.stderr, disable=not enabled, leave=False)


def _run_exact(ctx: FoldContext, jobs: int, scheduler, progress, desc: str):
    n = len(ctx.refs)
    results: list[dict | None] = [None] * n
    bar = _progress(n, progress, desc)
    try:
        if scheduler is not None:  # a connected distributed.Client
            for r in dask_map_folds(scheduler, run_fold_1thread, ctx, n):
                results[r["i"]] = r
                bar.update(1)
            executor = f"dask {scheduler.scheduler.address}"
        elif jobs > 1 and n > 1:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
            with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context(method),
                                     initializer=_pool_init, initargs=(ctx,)) as ex:
                futs = [ex.submit(_pool_fold, i) for i in range(n)]
                for f in as_completed(futs):
                    r = f.result()
                    results[r["i"]] = r
                    bar.update(1)
            executor = f"process pool, {jobs} jobs"
        else:
            for i in range(n):
                results[i] = run_fold(ctx, i)
                bar.update(1)
            executor = "serial"
    finally:
        bar.close()
    return results, executor


# ---------------------------------------------------------------------- fast
def _fast_folds(full: CalibrationResult, specs, names, progress, desc) -> list[dict]:
    """One Gauss-Newton step per fold with the fold's information downdated from ``H``."""
    import gtsam
    import scipy.linalg as sla

    p = full.problem
    offs, off = {}, 0
    for v in p.variables:
        offs[v.key] = (off, v.dim)
        off += v.dim
    n = off
    lin = full.graph.linearize(full.gtsam_values)
    H, eta = lin.hessian(ordering(p))
    eta = np.asarray(eta, dtype=float).ravel()
    d = 1.0 / np.sqrt(np.maximum(np.diag(H), 1e-300))  # Jacobi scaling for the factorisation
    Hs = H * d[:, None] * d[None, :]
    try:
        cho = sla.cho_factor(Hs, lower=True, check_finite=True)
    except np.linalg.LinAlgError as err:
        raise SolveError("fast LOOCV: the Hessian of the full problem is not positive definite "
                         f"({err})") from err
    # variables used by each fold's chain, and by how many folds
    users: dict[int, int] = {}
    for sp in specs:
        for k in sp.keys:
            users[k] = users.get(k, 0) + 1
    out = []
    bar = _progress(len(specs), progress, desc)
    for i, sp in enumerate(specs):
        t0 = time.perf_counter()
        rec: dict = {"i": i, "status": "predicted", "reason": None, "residuals": None,
                     "iterations": 1}
        lone = [k for k in sp.keys if users[k] == 1]
        if lone:
            role, name, cfg = names[lone[0]]
            where = "" if cfg is None else f" in configuration index {cfg}"
            rec.update(status="unpredictable", iterations=None,
                       reason=f"depends on {role} {name}{where}, which no other observation determines")
        else:
            vals = {k: full.values[k] for k in sp.keys}
            e, jac = reprojection_residual(sp, vals, want_jac=True)
            m = len(e)
            Js = np.zeros((m, n))  # J_i scaled by d
            for k, Jk in jac.items():
                o, dim = offs[k]
                Js[:, o:o + dim] += Jk
            Js *= d[None, :]
            W = sla.cho_solve(cho, Js.T)  # Hs^-1 Js^T  (n x m)
            S = np.eye(m) - Js @ W  # I - J H^-1 J^T: its eigenvalues are 1 - leverages
            S = 0.5 * (S + S.T)
            try:
                cs = sla.cho_factor(S, lower=True)
                gap = float(np.min(np.diag(cs[0]))) ** 2  # ~ smallest 1 - leverage
            except np.linalg.LinAlgError:
                cs, gap = None, 0.0
            if cs is None or gap < 1e-9:
                rec.update(status="unpredictable", iterations=None,
                           reason="reduced problem undetermined: the Hessian without this "
                                  f"observation is singular (leverage gap {gap:.2g})")
            else:
                eta_i = (eta + Js.T @ e / d) * d  # scaled information vector (d * (eta + J^T e))
                u = sla.cho_solve(cho, eta_i)
                ds = u + W @ sla.cho_solve(cs, Js @ u)  # Woodbury: (Hs - Js^T Js)^-1 eta_i
                delta = ds * d
                vv = gtsam.VectorValues()
                for k in sp.keys:
                    o, dim = offs[k]
                    vv.insert(k, delta[o:o + dim])
                sub = gtsam.Values()
                for k in sp.keys:
                    _insert(sub, full.gtsam_values, k, p.kind(k))
                moved = sub.retract(vv)
                new = {k: read_value(moved, k, p.kind(k)) for k in sp.keys}
                ep, _ = reprojection_residual(sp, new, want_jac=False)
                rec["residuals"] = np.asarray(ep, dtype=float)
        rec["seconds"] = time.perf_counter() - t0
        out.append(rec)
        bar.update(1)
    bar.close()
    return out


def _insert(dst, src, key: int, kind: str) -> None:
    if kind == POSE:
        dst.insert(key, src.atPose3(key))
    elif kind == SCALAR:
        dst.insert(key, src.atDouble(key))
    elif kind == CAL3DS2:
        dst.insert(key, src.atCal3DS2(key))
    else:
        dst.insert(key, src.atVector(key))


# ---------------------------------------------------------------------- entry point
def loocv(
    setup: Setup,
    observations: Observations,
    variant: str | None = None,
    *,
    method: str = "exact",
    jobs: int = 1,
    scheduler: str | None = None,
    scheduler_timeout: float = DEFAULT_TIMEOUT,
    from_scratch: bool = False,
    options: SolveOptions | None = None,
    initial=None,
    full: CalibrationResult | None = None,
    progress: bool | None = None,
) -> LoocvResult:
    """Leave-one-out cross-validation over the observations of a rig.

    Parameters
    ----------
    setup, observations, variant
        The rig, its data and the variant, as for ``slrigid.driver.calibrate``.
    method : ``"exact"`` | ``"fast"``
        Re-solve per fold, or one Gauss-Newton step from the full optimum (module docstring).
    jobs : int
        Local worker processes for exact folds (1: in this process).
    scheduler : str, optional
        Address of a Dask distributed scheduler (``tcp://host:port``); exact folds run there.
        Refused with ``method="fast"`` (those folds run in this process).
    scheduler_timeout : float
        Seconds the scheduler has to accept, greet and show a worker (``analysis.parallel``).
    from_scratch : bool
        Exact folds re-run the whole pipeline (initialisation from hints) instead of being
        warm-started from the full solution.
    options : SolveOptions, optional
        For the full solve and the fold re-solves (folds get at least
        ``FOLD_MAX_ITERATIONS`` iterations; warm-started folds run without restarts).
    initial : dict or callable, optional
        Initial values of the full solve: ``key -> value`` as for ``calibrate``, or a
        function ``problem -> dict`` (e.g. ``lambda p: values_from_truth(p, truth)``, the
        synthetic protocol of Caliber). From-scratch folds always start from the hints.
    full : CalibrationResult, optional
        An existing full solve of the same setup, observations and variant (saves one solve).
    progress : bool, optional
        Progress bar on stderr; default: only when stderr is a terminal.

    Raises
    ------
    InputError
        Bad arguments (CLI exit 2), or a full problem that is itself undetermined.
    SolveError
        The full solve failed.
    """
    if method not in METHODS:
        raise InputError(f"--method: expected one of {', '.join(METHODS)}, got {method!r}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise InputError(f"--jobs: expected a positive integer, got {jobs!r}")
    if method == "fast" and from_scratch:
        raise InputError("--from-scratch applies to the exact method only")
    if scheduler is not None and not str(scheduler).strip():
        raise InputError("--scheduler: empty address")
    if scheduler is not None and method == "fast":
        raise InputError(f"--scheduler {scheduler}: applies to the exact method only (the fast "
                         "method runs in this process); drop --scheduler or use --method exact")
    opts = options or SolveOptions()
    # folds start at the full optimum, but LM with tight tolerances can crawl along a flat
    # valley (the spherical gantry needs up to ~250 iterations): allow more iterations
    fold_opts = dataclasses.replace(opts, max_iterations=max(opts.max_iterations, FOLD_MAX_ITERATIONS))
    if not from_scratch:
        # a warm start is the point: no multi-start restarts, and a fold of a poorly fitting
        # model is kept (with the solver's warning) rather than refused as a local minimum
        fold_opts = dataclasses.replace(fold_opts, restart=False)
    t0 = time.perf_counter()
    client = None
    if scheduler is not None and method == "exact":
        client = connect(str(scheduler), scheduler_timeout)  # fail fast, before the full solve
    try:
        return _loocv(setup, observations, variant, method, jobs, client, scheduler, from_scratch,
                      opts, fold_opts, initial, full, progress, t0)
    finally:
        if client is not None:
            client.close()


def _loocv(setup, observations, variant, method, jobs, client, scheduler, from_scratch, opts,
           fold_opts, initial, full, progress, t0) -> LoocvResult:
    reused = full is not None
    if full is None:
        if callable(initial):
            initial = initial(Problem.build(setup.with_variant(variant), observations))
        full = calibrate(setup, observations, variant, initial=initial, options=opts)
    t_full = time.perf_counter() - t0
    p = full.problem
    specs = p.specs()
    names = {v.key: (v.role, v.name, v.config) for v in p.variables}
    folds = []
    for i, ref in enumerate(p.refs):
        cfg = p.obs.configurations[ref.config]
        ob = cfg.observations[ref.index]
        folds.append(Fold(i, ref.config, ref.index, cfg.id, ref.camera, ref.target, ob.image,
                          len(ob.image_points)))
    desc = f"loocv {setup.name}{'+' + variant if variant and variant != 'base' else ''}"
    t1 = time.perf_counter()
    with blas_threads(1):
        if method == "fast":
            recs = _fast_folds(full, specs, names, progress, desc)
            executor = "in process (fast)"
        else:
            warm = {(v.role, v.name, v.config): full.values[v.key] for v in p.variables}
            ctx = FoldContext(setup, observations, variant, warm,
                              [(r.config, r.index) for r in p.refs], specs, names, fold_opts,
                              from_scratch, full.gauge.dof)
            recs, executor = _run_exact(ctx, jobs, client, progress, desc)
    t_folds = time.perf_counter() - t1
    for f, r in zip(folds, recs, strict=True):
        f.status, f.reason = r["status"], r["reason"]
        f.residuals, f.iterations, f.seconds = r["residuals"], r["iterations"], float(r["seconds"])
    timing = {
        "seconds_total": time.perf_counter() - t0,
        "seconds_full_solve": t_full,
        "full_solve_reused": reused,
        "seconds_folds": t_folds,
        "seconds_fold_sum": float(sum(f.seconds for f in folds)),
        "jobs": jobs if scheduler is None and method == "exact" else 1,
        "scheduler": scheduler,
        "executor": executor,
        "cpu_count": os.cpu_count(),
    }
    return LoocvResult(setup.name, variant, method, from_scratch, folds, full, timing)


__all__ = ["Fold", "FoldContext", "LoocvResult", "loocv", "run_fold", "METHODS"]

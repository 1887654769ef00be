"""driver layer: ``calibrate``, the one driver that owns every re-solve of a rig.

It reads top to bottom:

1. :func:`calibrate` parses the loss and picks the route: outlier rejection rounds
   (``options.reject``), a robust loss (a Huber warm start for a redescending Cauchy loss,
   one retry with the other LM damping on a hard failure), or the plain solve with
   restarts.
2. :func:`_solve` is one solve with its verdict: build the problem, decide what the data
   determine at its own initial values (``solve.determinacy.determinacy``, the decision
   ``slrigid check`` prints: anything undetermined is refused there, exit 2, before any
   solve), find the initial values (the file's hints, the corners, or the staged start of
   non-Cal3DS2 lenses), run one LM attempt (``solve.attempt.solve_once``), judge it
   (``solve.verdicts.judge``: a typed :class:`~slrigid.solve.verdicts.Verdict`), then accept
   it, restart (:func:`_restarts`) or raise.
3. :func:`_restarts`: when a solve failed or looks like a local minimum, the same start with
   the other LM damping, then the kinematic estimate from the corners alone (Zhang + PnP,
   ``init="corners"``; from the file's hints if the first start was that), then the corners
   with a pinhole start (``distortion_start=False``). A restart that passes replaces the
   first result; two converged results that agree (relative error difference below
   :data:`AGREE_REL`) but still look suspicious are accepted with a warning (the excess is
   in the data: outliers, or a model that does not fit); so is the lower of two suspicious
   optima from independent starts within :data:`NEAR_REL` of each other. When nothing
   converges to an acceptable optimum the reason and the last state are raised.

Outlier rejection (``SolveOptions(reject=4.0)``, CLI ``--reject [K]``), like mrcal's: solve;
estimate the per-coordinate residual sigma robustly (``1.4826 * median |e|`` over the
coordinates of the corners currently kept); reject every corner whose residual distance
exceeds ``K`` sigma; re-solve from the previous optimum on the kept corners; repeat until the
set of rejected corners does not change (each round re-tests every corner, so a corner
wrongly rejected early comes back). Under Gaussian noise a corner passes ``K`` sigma with
probability ``exp(-K^2 / 2)`` (3.4e-4 at the default K = 4); sigma has a floor of
:data:`MIN_SIGMA` px, so noiseless synthetic data keep every corner. An image left with fewer
than ``MIN_CORNERS`` corners is dropped as a whole. The result lists every rejected corner
(``CalibrationResult.rejected``). See docs/robust.md.

Nothing here parses a message: attempts and verdicts are typed values, and a
``SolveError`` carries its ``reason`` apart from the solver's last state.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from .errors import InputError, SolveError, UndeterminedError
from .factors.lens import from_cal3ds2
from .factors.reprojection import reprojection_residual
from .factors.robust import Loss, parse_loss, redescending
from .init.initialize import group_hint
from .io.readers import check_consistency
from .model.limits import MAX_DENSE, check_memory
from .model.problem import MIN_CORNERS, Problem
from .model.setup import MODEL_PARAMS, Observations, Setup
from .solve.attempt import solve_once
from .solve.determinacy import determinacy
from .solve.options import SolveOptions
from .solve.result import CalibrationResult
from .solve.verdicts import Verdict, judge, state
from .stats import robust_sigma

AGREE_REL = 1e-6  #: two final errors this close (relative) are the same optimum
#: two suspect optima from independent starts whose errors are this close (relative) are
#: minima of a model that does not fit, not a bad start (a bad start's local minimum is
#: 2-10x the optimum's error): the lower is kept, with a warning
NEAR_REL = 1e-2
MIN_SIGMA = 1e-3  #: [px] floor of the rejection's robust sigma: noiseless data keep every corner
MAX_REJECTION_ROUNDS = 10


# ---------------------------------------------------------------------- the entry point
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
        come from the hints in the observations file, else from the corners.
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
    opts = options or SolveOptions()
    loss = parse_loss(opts.loss)
    if opts.reject is not None:
        return _with_rejection(setup, observations, variant, initial, gauge_at, opts, loss,
                               opts.reject)
    if loss is not None and (opts.restart or (initial is None and redescending(loss))):
        return _robust(setup, observations, variant, initial, gauge_at, opts, loss)
    return _solve(setup, observations, variant, initial, gauge_at, opts, loss, warn_as=None)


# ---------------------------------------------------------------------- one solve
def _solve(setup: Setup, observations: Observations, variant: str | None, initial: dict | None,
           gauge_at: dict | None, opts: SolveOptions, loss: Loss | None, *,
           warn_as: Loss | None) -> CalibrationResult:
    """One solve and its verdict: accepted, restarted (``opts.restart``), or raised.

    ``warn_as``: the loss by which a suspected local minimum, returned as it is, is
    explained (the robust routes); None for the plain warning."""
    result, verdict, attempt_deferred = _attempt(setup, observations, variant, initial,
                                                 gauge_at, opts, loss)
    if verdict.accepted:
        return result
    if not opts.restart:
        if verdict.failed:
            raise _failure(result, verdict.failed)
        result.warnings.append(_suspect_warning(verdict.suspect, warn_as))
        return result
    return _restarts(result, verdict, attempt_deferred, setup, observations, variant, initial,
                     gauge_at, opts, loss)


def _attempt(setup, observations, variant, initial, gauge_at, opts, loss):
    """Problem, initial values, one LM attempt and its verdict:
    ``(result, verdict, the rank refusal deferred at the initial values or None)``."""
    s = setup.with_variant(variant)
    check_consistency(s, observations)
    started = time.perf_counter()
    problem = Problem.build(s, observations)
    check_memory(problem)  # refuse up front what would not fit (slrigid.model.limits)
    stages = {"problem": time.perf_counter() - started}
    if initial is None:
        # the decision `slrigid check` prints, at the same initial values: refused here,
        # before any solve, with the same words (solve.determinacy)
        det = determinacy(problem, mode=opts.init, distortion=opts.distortion_start,
                          timings=stages, max_dense=MAX_DENSE if opts.check_rank else 0)
        refusal = det.error()
        if refusal is not None:
            raise refusal
        staged = _staged_start(problem, opts)
        init, init_notes = staged if staged is not None else (det.values, det.notes)
        rank_checked = staged is None
    else:
        init, init_notes = dict(initial), ["initial values given by the caller"]
        rank_checked = False
    attempt = solve_once(problem, init, init_notes, variant=variant, gauge_at=gauge_at, loss=loss,
                         options=opts, stages=stages, started=started, rank_checked=rank_checked)
    verdict = judge(attempt, initial_given=initial is not None)
    return attempt.result, verdict, attempt.deferred


def _staged_start(problem: Problem, opts: SolveOptions):
    """Initial values for a rig with non-Cal3DS2 lenses whose intrinsics come from the corners:
    the same rig solved with Cal3DS2 lenses first (from the corners), its optimum converted
    (``factors.lens.from_cal3ds2``; entries the setup fixes held at their initial value, else
    0) and its poses kept. A zero-distortion start of a wide radial6 / fisheye lens does not
    converge (the ladybug); None when no group needs this."""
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
    first = calibrate(dataclasses.replace(setup, cameras=cams), obs, options=opts)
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


def _failure(result: CalibrationResult, reason: str, tail: str | None = None) -> SolveError:
    """The error of a failed solve: the reason, the last state, and ``tail``: what else was
    tried (default: the degenerate geometry found, if any)."""
    if tail is None:
        tail = f"; degenerate geometry: {'; '.join(result.warnings)}" if result.warnings else ""
    return SolveError(f"{reason}; {state(result)}{tail}",
                      {"solver": result.solver, "residuals": result.residuals}, reason=reason)


def _suspect_warning(suspect: str | None, loss: Loss | None) -> str:
    """The warning of a suspected local minimum returned as it is. With a loss, residuals far
    above the noise floor are the outliers the loss is there for: it says so instead."""
    if loss is None:
        return f"local minimum suspected: {suspect}"
    return (f"with the robust loss {loss}, outliers remain in the residuals (a local "
            f"minimum only if the inliers fit badly; --reject lists them): {suspect}")


# ---------------------------------------------------------------------- robust routes
def _once(setup, observations, variant, initial, gauge_at, opts: SolveOptions, loss):
    """One solve without the local-minimum restarts of :func:`_restarts`.

    Its local-minimum test compares the raw residual RMS with a robust sigma, which gross
    outliers always fail: with a loss, or before rejection, that is the data, not a local
    minimum (the result keeps a warning instead of restarting and refusing). A hard
    failure (LM not converged, diverged) is retried once with the other LM damping.
    """
    quiet = dataclasses.replace(opts, restart=False)
    try:
        return _solve(setup, observations, variant, initial, gauge_at, quiet, loss, warn_as=loss)
    except SolveError as first:
        if not opts.restart:
            raise
        other = dataclasses.replace(quiet, diagonal_damping=not quiet.diagonal_damping)
        try:
            res = _solve(setup, observations, variant, initial, gauge_at, other, loss, warn_as=loss)
        except SolveError:
            raise first from None
        res.notes.append(f"restarted with the other LM damping: the first solve failed: {first}")
        return res


def _robust(setup, observations, variant, initial, gauge_at, opts: SolveOptions, loss: Loss | None):
    """One solve on the robust route; a redescending loss from scratch starts at the Huber
    optimum of the same threshold."""
    if loss is None or not redescending(loss) or initial is not None:
        return _once(setup, observations, variant, initial, gauge_at, opts, loss)
    huber = Loss("huber", loss.scale, loss.per)
    warm = _once(setup, observations, variant, None, gauge_at,
                 dataclasses.replace(opts, loss=str(huber)), huber)
    res = _once(setup, observations, variant, warm.values,
                gauge_at if gauge_at is not None else warm.initial, opts, loss)
    res.initial = warm.initial
    res.notes = list(warm.notes) + [f"{loss} solve started at the {huber} optimum "
                                    f"({warm.solver['iterations']} LM iterations)"]
    return res


# ---------------------------------------------------------------------- outlier rejection
def _subset(obs, keep: dict):
    """Observations keeping, per (config, index), the corners where ``keep`` is True."""
    cfgs = []
    for ci, cfg in enumerate(obs.configurations):
        kept = []
        for oi, ob in enumerate(cfg.observations):
            m = keep[(ci, oi)]
            if m.sum() < MIN_CORNERS:
                continue
            kept.append(dataclasses.replace(ob, image_points=ob.image_points[m],
                                            target_points=ob.target_points[m]))
        cfgs.append(dataclasses.replace(cfg, observations=tuple(kept)))
    return dataclasses.replace(obs, configurations=tuple(cfgs))


def _map_values(src_problem, src_values: dict, dst_problem) -> dict:
    """Values by (role, name, config) from one problem to another (missing ones skipped)."""
    out = {}
    for v in dst_problem.variables:
        w = src_problem.var(v.role, v.name, v.config)
        if w is not None and w.key in src_values:
            out[v.key] = src_values[w.key]
    return out


def _all_residuals(full, res):
    """Residual (N, 2) of every corner of ``full``'s observations at ``res``'s optimum, or
    ``None`` for an observation whose variables no longer exist (its image was dropped)."""
    vals = _map_values(res.problem, res.values, full)
    out = {}
    for ref in full.refs:
        spec = full.spec(ref)
        if any(k not in vals for k in spec.keys):
            out[(ref.config, ref.index)] = None
            continue
        e, _ = reprojection_residual(spec, {k: vals[k] for k in spec.keys}, want_jac=False)
        out[(ref.config, ref.index)] = e.reshape(-1, 2)
    return out


def _with_rejection(setup, observations, variant, initial, gauge_at, opts: SolveOptions,
                    loss: Loss | None, reject: float,
                    max_rounds: int = MAX_REJECTION_ROUNDS) -> CalibrationResult:
    """Iterative outlier rejection at ``opts.reject`` = K sigma (module text), each round a
    robust-route solve (:func:`_robust`, :func:`_once`). Returns the final result (solved on
    the kept corners; its residual statistics are over them) with ``rejected`` (one dict per
    rejected corner: configuration, camera, target, image, corner index in the observation,
    residual [px] at the final optimum, reason) and ``rejection`` (settings, sigma, rounds).
    """
    inner = dataclasses.replace(opts, reject=None)
    try:
        k = float(reject)
    except (TypeError, ValueError):
        raise InputError(f"--reject {opts.reject!r}: not a number of sigmas") from None
    if not np.isfinite(k) or k <= 0:
        raise InputError(f"--reject {opts.reject}: the threshold must be a positive number of sigmas")
    s = setup.with_variant(variant)
    first = _robust(setup, observations, variant, initial, gauge_at, inner, loss)
    full = Problem.build(s, observations)
    shape = {(r.config, r.index): len(observations.configurations[r.config].observations[r.index]
                                      .image_points) for r in full.refs}
    keep = {key: np.ones(n, dtype=bool) for key, n in shape.items()}
    res = first
    history = []
    stable = False
    sigma = float("nan")
    for _round in range(max_rounds):
        E = _all_residuals(full, res)
        kept_e = [E[key][keep[key]].reshape(-1) for key in keep if E[key] is not None
                  and keep[key].sum() >= MIN_CORNERS]
        sigma = max(robust_sigma(np.concatenate(kept_e)) if kept_e else 0.0, MIN_SIGMA)
        new = {}
        for key, e in E.items():
            if e is None:  # image dropped and its variables gone: stays rejected
                new[key] = keep[key].copy()
                continue
            new[key] = np.hypot(e[:, 0], e[:, 1]) <= k * sigma
        n_rej = int(sum((~m).sum() for m in new.values()))
        history.append({"sigma_px_per_coordinate": sigma, "n_rejected": n_rej})
        if all(np.array_equal(new[key], keep[key]) for key in keep):
            stable = True
            break
        keep = new
        sub = _subset(observations, keep)
        seen = {ob.camera for cfg in sub.configurations for ob in cfg.observations}
        lost = [c.name for c in s.cameras if c.name not in seen]
        if lost:
            raise SolveError(f"outlier rejection at {k:g} sigma ({sigma:.3g} px) removed every "
                             f"image of camera(s) {', '.join(lost)}; the data do not fit the "
                             "model (check the setup) or K is too small")
        sp = Problem.build(s, sub)
        init = _map_values(res.problem, res.values, sp)
        missing = [v.label(sp) for v in sp.variables if v.key not in init]
        if missing:  # cannot happen (the kept problem's variables are a subset)
            raise SolveError(f"outlier rejection: no value for {', '.join(missing)}")
        g_at = _map_values(first.problem, gauge_at, sp) if gauge_at is not None else None
        res = _once(setup, sub, variant, init, g_at or None, inner, loss)
    E = _all_residuals(full, res)
    rejected = []
    cfgs = observations.configurations
    for ref in full.refs:
        key = (ref.config, ref.index)
        m = keep[key]
        if m.all():
            continue
        ob = cfgs[ref.config].observations[ref.index]
        e = E[key]
        dropped = m.sum() < MIN_CORNERS
        for j in np.flatnonzero(~m | dropped):
            item = {"configuration": cfgs[ref.config].id, "camera": ref.camera,
                    "target": ref.target, "image": ob.image, "corner": int(j)}
            if e is not None:
                item["residual_px"] = [float(e[j, 0]), float(e[j, 1])]
                item["residual_norm_px"] = float(np.hypot(*e[j]))
            item["reason"] = ("residual" if not m[j] else
                              f"image left with fewer than {MIN_CORNERS} corners")
            rejected.append(item)
    res.rejected = rejected
    res.rejection = {"k_sigma": k, "sigma_px_per_coordinate": sigma,
                     "threshold_px_per_point": k * sigma, "rounds": len(history),
                     "stable": stable, "n_rejected": len(rejected),
                     "n_corners": int(sum(shape.values())), "loss": opts.loss or "none",
                     "history": history}
    res.notes = list(first.notes) + [
        f"outlier rejection: {len(rejected)} of {sum(shape.values())} corners rejected at "
        f"{k:g} x {sigma:.4g} px (robust per-coordinate sigma), {len(history)} round(s)"]
    if not stable:
        res.warnings.append(f"outlier rejection did not settle in {max_rounds} rounds; the last "
                            "round's rejections are reported")
    return res


# ---------------------------------------------------------------------- restarts
def _has_hints(observations: Observations) -> bool:
    """Any initial value in the file: a camera's intrinsics or an image's pose."""
    return (any(c.initial for c in observations.cameras.values())
            or any(ob.initial_pose is not None for _, _, _, ob in observations.iter_observations()))


def _restart_plans(initial: dict | None, first_initial: dict, observations: Observations,
                   opts: SolveOptions):
    """``(label, initial values, option changes, independent of the first start?)`` of the
    restarts after a solve from ``first_initial`` (``initial``: the caller's values, if any)."""
    plans: list[tuple[str, dict | None, dict[str, Any], bool]] = [
        ("the same start with the other LM damping", first_initial,
         dict(diagonal_damping=not opts.diagonal_damping), False)]
    # (with no hints in the file, `auto` was the corners start itself: not a second one)
    if initial is not None or opts.init == "hints" or (
            opts.init == "auto" and _has_hints(observations)):
        plans.append(("the initial values from the corners alone", None, dict(init="corners"), True))
    elif _has_hints(observations):
        plans.append(("the initial values from the file's hints", None, dict(init="hints"), True))
    if opts.distortion_start:
        # a different closed-form start: Zhang's pinhole estimate (a model that does not fit
        # can have minima close to each other; which one a start falls into is chance)
        plans.append(("the corners alone with a pinhole start (no distortion estimate)", None,
                      dict(init="corners", distortion_start=False), True))
    return plans


def _restarts(first: CalibrationResult, verdict: Verdict, singular_start, setup, observations,
              variant, initial, gauge_at, opts: SolveOptions, loss) -> CalibrationResult:
    """Restart a failed or suspicious solve; accept a better one or raise (module text)."""
    hard, soft = verdict.failed, verdict.suspect
    why_first = f"failed: {hard}" if hard else f"looked like a local minimum: {soft}"
    candidates = [] if hard else [first]  # converged, not diverged, but suspicious
    failures = []
    for label, start, change, independent in _restart_plans(initial, first.initial, observations,
                                                            opts):
        alt_opts = dataclasses.replace(opts, restart=False, **change)
        try:
            alt, alt_verdict, _ = _attempt(setup, observations, variant, start, gauge_at,
                                           alt_opts, loss)
        except SolveError as e:  # (non-finite values)
            failures.append(f"from {label}: {e.reason}")
            continue
        except InputError as e:  # the restart's own initialisation failed
            failures.append(f"from {label}: {e}")
            continue
        if alt_verdict.failed:
            failures.append(f"from {label}: {alt_verdict.failed}")
            continue
        alt.notes.append(f"restarted from {label}: the first solve {why_first}")
        if alt_verdict.accepted:
            return alt
        for other in candidates if independent else []:  # agreement of independent starts
            e0, e1 = other.solver["final_error"], alt.solver["final_error"]
            best = other if e0 <= e1 else alt
            if abs(e1 - e0) <= AGREE_REL * max(e0, e1) + 1e-12:  # the same optimum twice
                best.warnings.append(f"{best.suspect}; two independent starts reach the same "
                                     "optimum, so the excess is in the data (outliers, or a "
                                     "model that does not fit the rig)")
                return best
            if abs(e1 - e0) <= NEAR_REL * max(e0, e1):
                best.warnings.append(
                    f"{best.suspect}; two independent starts reach different optima of nearly "
                    f"equal error ({min(e0, e1):.6g} kept, {max(e0, e1):.6g}): several minima "
                    "this far above the noise floor point to a model that does not fit the rig "
                    "(or outliers), not to a bad start")
                return best
        candidates.append(alt)
    reason = hard or f"local minimum suspected: {soft}"
    tail = f"; restarts did not help: {'; '.join(failures)}" if failures else ""
    if first.warnings:
        tail += f"; degenerate geometry: {'; '.join(first.warnings)}"
    if len(candidates) > 1:
        errs = ", ".join(f"{c.solver['final_error']:.6g}" for c in candidates)
        tail += f"; the starts reached different optima (errors {errs}), none near the noise floor"
    if singular_start is not None and hard and not candidates:
        # singular at the start and no start settles: the data leave it undetermined
        raise UndeterminedError(f"{singular_start} (and no solve settled: {reason})")
    raise _failure(first, reason, tail)

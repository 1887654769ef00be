"""Degenerate geometry, and solves that failed or landed in a local minimum.

Two kinds of checks run around the LM solve of :func:`slrigid.calibrate`
(docs/robustness.md has the reasoning and the measured figures):

**Degenerate geometry** (:func:`geometry_warnings`, functions of the problem and the values
at the solution, returning warning strings that go into ``calibration.json`` ``warnings``
and the summary):

- :func:`fronto_parallel`: every view of a camera (intrinsics group) sees its board within
  :data:`FRONTO_PARALLEL_DEG` of square-on, so the focal length trades against the board
  distances (Zhang 2000, section 3.3) and is barely observable;
- :func:`edge_on`: a board seen more than :data:`EDGE_ON_DEG` from square-on;
- :func:`few_corners`: a view with fewer than :data:`MIN_CORNERS` corners;
- :func:`collinear`: a view whose target points lie on one line (or one point), so the
  rotation about that line is not seen;
- :func:`still_joints`: a revolute or prismatic joint whose value (measured, or estimated
  when unknown) spans less than :data:`STILL_DEG` / :data:`STILL_REL` over the
  configurations: its axis cannot be located.

The same detectors explain refusals: when the rank check finds directions the data leave
undetermined (an exactly fronto-parallel camera, collinear corners on a board seen once),
the ``UndeterminedError`` (exit 2) carries the detectors' findings. A rank failure at the
initial values may come from the initial point alone (a corner near zero depth makes the
Jacobian-normalised Hessian singular; seen from perturbed starts), so :func:`rank_check`
defers it and :func:`finish` repeats the check at the end point of the solve: it refuses
when the end point is rank-deficient too, or when a detector finds degenerate geometry
there (noise can lift an exact degeneracy just above the rank threshold). A joint that
never moves is not a refusal: the gauge analysis finds the extra freedom (the links on both
sides trade along the axis) and pins it.

**Failed solves** (:func:`solution_failure`), turned into :class:`SolveError` (exit 1):
LM not converged (iteration cap, damping at its bound), non-finite values, a corner behind
its camera at the solution (a mirrored, "diverged" solution), a camera-target distance
above :data:`RUNAWAY` times the scene size (runaway), and a suspected local minimum: the
residuals far above the noise floor, estimated robustly as ``sigma = 1.4826 * median |e|``
over all coordinates: the overall RMS above :data:`RMS_RATIO` sigma, or some view's RMS
above :data:`VIEW_RATIO` sigma (sigma at least :data:`SIGMA_FLOOR_PX`). At the global
optimum with Gaussian corner noise both ratios are 1.0 +- a few % (1.0-1.16 on the seven
synthetic rigs); on the five real Caliber datasets they are at most 1.27 and 2.32; local
minima of the synthetic rigs give 2.4-3.7 and 5.5-17.

When a solve fails, :func:`finish` restarts it (at most once per kind): the same start with
the other LM damping, then the kinematic estimate from the corners alone (Zhang + PnP,
``init="corners"``; from the file's hints if the first start was that), then the corners
with a pinhole start (``distortion_start=False``: no division-model distortion). A restart whose
converged error is lower replaces the first result; two converged results that agree
(relative error difference below :data:`AGREE_REL`) but still look suspicious are accepted
with a warning (the excess is in the data: outliers, or a model that does not fit); so is
the lower of two suspicious optima from independent starts within :data:`NEAR_REL` of each
other (a model that does not fit can have several nearby minima). When
nothing converges to an acceptable optimum the reason and the last state are raised.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import InputError, SolveError, UndeterminedError
from ..init.chain_stack import view_poses
from ..model.problem import Problem

FRONTO_PARALLEL_DEG = 5.0  #: all views of a camera closer to square-on than this: warn
EDGE_ON_DEG = 80.0  #: a board seen further than this from square-on: warn
MIN_CORNERS = 4  #: fewer corners in a view: warn (a planar pose needs 4, P3P is ambiguous)
COLLINEAR_REL = 1e-3  #: second singular value / first of the target points below this
STILL_DEG = 0.5  #: a revolute joint moving less than this over all configurations [deg]
STILL_REL = 1e-3  #: a prismatic joint moving less than this x the scene size
RMS_RATIO = 2.0  #: overall RMS / robust sigma above this: local minimum suspected
VIEW_RATIO = 4.0  #: one view's RMS / robust sigma above this: local minimum suspected
SIGMA_FLOOR_PX = 0.01  #: the robust sigma is taken at least this [px] (noiseless data)
RUNAWAY = 100.0  #: a camera-target distance above this x the initial scene size: diverged
AGREE_REL = 1e-6  #: two final errors this close (relative) are the same optimum
#: two suspect optima from independent starts whose errors are this close (relative) are
#: minima of a model that does not fit, not a bad start (a bad start's local minimum is
#: 2-10x the optimum's error): the lower is kept, with a warning
NEAR_REL = 1e-2


# --------------------------------------------------------------------------- geometry
def _plane_normal(pts: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
    """Unit normal of the best plane through ``pts`` (None unless planar) and the singular
    values of the centred points."""
    c = pts - pts.mean(axis=0)
    if len(pts) < 3:
        return None, np.zeros(3)
    _, s, vt = np.linalg.svd(c, full_matrices=False)
    s = np.concatenate([s, np.zeros(3 - len(s))])
    planar = s[0] > 0 and s[1] > COLLINEAR_REL * s[0] and s[2] <= 1e-6 * s[0]
    return (vt[2] if planar and len(vt) == 3 else None), s


def _views(problem: Problem, values: dict):
    """(ref, observation, camera_T_target, view angle [deg] or None) per observation.

    The view angle is between the board normal and the line of sight to the board centre
    (0 = square-on, 90 = edge-on); None for targets that are not planar."""
    for ref, T in zip(problem.refs, view_poses(problem, values), strict=True):
        ob = problem.obs.configurations[ref.config].observations[ref.index]
        n, _ = _plane_normal(ob.target_points)
        angle = None
        if n is not None:
            centre = T[:3, :3] @ ob.target_points.mean(axis=0) + T[:3, 3]
            dist = np.linalg.norm(centre)
            if dist > 0:
                cos = abs(float((T[:3, :3] @ n) @ centre / dist))
                angle = float(np.degrees(np.arccos(min(cos, 1.0))))
        yield ref, ob, T, angle


def _where(problem: Problem, ref) -> str:
    cid = problem.obs.configurations[ref.config].id
    return f"configurations[{ref.config}].observations[{ref.index}] ({ref.camera} sees {ref.target} in {cid})"


def fronto_parallel(problem: Problem, values: dict) -> list[str]:
    """Cameras (intrinsics groups) whose views all see the board plane nearly parallel to
    the image plane (tilt = angle between the board normal and the optical axis)."""
    tilt: dict[str, list[float]] = {}
    for ref, angle, _ in _tilts(problem, values):
        tilt.setdefault(problem.setup.camera(ref.camera).group, []).append(angle)
    out = []
    for group, angles in tilt.items():
        cams = problem.setup.groups()[group]
        if {"fx", "fy"} <= set(cams[0].fix):
            continue
        worst = max(angles)
        if worst < FRONTO_PARALLEL_DEG:
            names = ", ".join(c.name for c in cams)
            out.append(
                f"all {len(angles)} views of camera {names} see the board within "
                f"{FRONTO_PARALLEL_DEG:g} deg of fronto-parallel (largest tilt {worst:.2f} deg): "
                "the focal length trades against the board distances and is barely "
                "observable; add views with the board tilted by 20-45 deg"
            )
    return out


def _tilts(problem: Problem, values: dict):
    """(ref, tilt of the board plane against the image plane [deg], observation)."""
    for ref, T in zip(problem.refs, view_poses(problem, values), strict=True):
        ob = problem.obs.configurations[ref.config].observations[ref.index]
        n, _ = _plane_normal(ob.target_points)
        if n is None:
            continue
        nz = abs(float((T[:3, :3] @ n)[2]))
        yield ref, float(np.degrees(np.arccos(min(nz, 1.0)))), ob


def edge_on(problem: Problem, values: dict) -> list[str]:
    """Views that see their board nearly edge-on."""
    out = []
    for ref, _, _, angle in _views(problem, values):
        if angle is not None and angle > EDGE_ON_DEG:
            out.append(f"{_where(problem, ref)}: the board is seen {angle:.1f} deg from square-on "
                       f"(more than {EDGE_ON_DEG:g}, nearly edge-on): its corners crowd onto a "
                       "line and carry little information on its pose")
    return out


def few_corners(problem: Problem, values: dict | None = None) -> list[str]:
    """Views with fewer than :data:`MIN_CORNERS` corners."""
    out = []
    for ref in problem.refs:
        ob = problem.obs.configurations[ref.config].observations[ref.index]
        n = len(ob.image_points)
        if n < MIN_CORNERS:
            out.append(f"{_where(problem, ref)}: only {n} corner{'s' if n != 1 else ''} (fewer "
                       f"than {MIN_CORNERS}): too few to fix the board's pose in this view")
    return out


def collinear(problem: Problem, values: dict | None = None) -> list[str]:
    """Views whose target points lie on one line or at one point."""
    out = []
    for ref in problem.refs:
        ob = problem.obs.configurations[ref.config].observations[ref.index]
        if len(ob.target_points) < 2:
            continue
        _, s = _plane_normal(ob.target_points) if len(ob.target_points) >= 3 else (
            None, np.linalg.svd(ob.target_points - ob.target_points.mean(0), compute_uv=False))
        s = np.concatenate([np.atleast_1d(s), np.zeros(2)])
        if s[0] == 0:
            out.append(f"{_where(problem, ref)}: all {len(ob.target_points)} target points "
                       "coincide: the view carries no information on rotation")
        elif s[1] <= COLLINEAR_REL * s[0]:
            out.append(f"{_where(problem, ref)}: the {len(ob.target_points)} target points are "
                       "collinear: the rotation about their line is not seen in this view")
    return out


def still_joints(problem: Problem, values: dict) -> list[str]:
    """Revolute/prismatic joints whose value hardly changes over the configurations."""
    from ..init.initialize import scene_size

    out = []
    L = None
    used = problem.used_configs
    for f in problem.setup.frames:
        j = f.joint
        if not j.is_scalar_joint or f.name not in used or len(used[f.name]) < 1:
            continue
        vals = []
        for ci in used[f.name]:
            v = problem.var("value", f.name, ci)
            if v is not None:
                vals.append(float(values[v.key]))
            else:
                vals.append(float(problem.obs.configurations[ci].measured[f.name]))
        span = max(vals) - min(vals)
        if j.type == "revolute":
            still, what = np.degrees(span) < STILL_DEG, f"{np.degrees(span):.3g} deg"
            limit = f"{STILL_DEG:g} deg"
        else:
            L = scene_size(problem, values) if L is None else L
            still, what = span < STILL_REL * L, f"{span:.3g} (length unit)"
            limit = f"{STILL_REL:g} x the scene size"
        if still:
            how = "estimated" if j.value == "unknown" else "measured"
            out.append(f"joint {f.name!r} ({j.type}) never moves: its {how} values span {what} "
                       f"over {len(vals)} configuration(s) (less than {limit}), so its axis "
                       "cannot be located; move the joint between configurations")
    return out


DETECTORS = (fronto_parallel, edge_on, few_corners, collinear, still_joints)
#: the detectors that mostly read the data (measured joint values, corner counts, target
#: points), which hold at an end point LM did not settle at
DATA_DETECTORS = (few_corners, collinear, still_joints)


def geometry_warnings(problem: Problem, values: dict, detectors=DETECTORS) -> list[str]:
    """Warnings of the degenerate-geometry detectors at ``values`` (key -> numpy value)."""
    out: list[str] = []
    for detector in detectors:
        try:
            out += detector(problem, values)
        except (ValueError, KeyError, FloatingPointError, np.linalg.LinAlgError):
            continue  # a detector must never break a solve
    return out


# --------------------------------------------------------------------------- rank check
def rank_check(problem: Problem, graph, vals, L: float, init: dict) -> UndeterminedError | None:
    """The rank check at the initial values: None when it passes, else the error, which
    :func:`finish` re-checks at the end point of the solve (a far-off initial point can be
    rank-deficient by itself) and raises with the degeneracies found there."""
    from .attempt import check_determined

    try:
        check_determined(problem, graph, vals, L)
    except UndeterminedError as err:
        return err
    return None


# --------------------------------------------------------------------------- failures
def robust_sigma(e: np.ndarray) -> float:
    """``1.4826 * median |e|``: the corner noise sigma [px] if most residuals are noise."""
    e = np.asarray(e, dtype=float)
    return float(1.4826 * np.median(np.abs(e))) if len(e) else 0.0


def residual_test(result) -> str | None:
    """The local-minimum test (module text): None, or what is suspicious."""
    from ..factors.reprojection import reprojection_residual

    problem, values = result.problem, result.values
    es = []
    for spec in problem.specs():
        e, _ = reprojection_residual(spec, {k: values[k] for k in spec.keys}, want_jac=False)
        es.append(e)
    if not es:
        return None
    allr = np.concatenate(es)
    sigma = max(robust_sigma(allr), SIGMA_FLOOR_PX)
    rms = float(np.sqrt(np.mean(allr**2)))
    view = np.array([np.sqrt(np.mean(e**2)) for e in es])
    bad = np.flatnonzero(view > VIEW_RATIO * sigma)
    if rms <= RMS_RATIO * sigma and len(bad) == 0:
        return None
    worst = sorted(bad, key=lambda i: -view[i])[:3]
    names = ", ".join(f"{_where(problem, problem.refs[i])} {view[i]:.3g} px" for i in worst)
    txt = (f"residuals far above the noise floor: RMS {rms:.4g} px per coordinate against a "
           f"robust sigma of {sigma:.4g} px (ratio {rms / sigma:.2f}, limit {RMS_RATIO:g})")
    if len(bad):
        txt += f"; {len(bad)} view(s) above {VIEW_RATIO:g} sigma, worst {names}"
    return txt


def hard_failure(result, termination: str, L0: float) -> str | None:
    """Non-convergence, corners behind a camera, runaway distances: None or the reason."""
    s = result.solver
    if termination != "converged":
        return (f"LM did not converge ({termination} after {s['iterations']} iterations, error "
                f"{s['initial_error']:.6g} -> {s['final_error']:.6g})")
    problem = result.problem
    behind, far = 0, 0.0
    for ref, T in zip(problem.refs, view_poses(problem, result.values), strict=True):
        ob = problem.obs.configurations[ref.config].observations[ref.index]
        z = ob.target_points @ T[2, :3] + T[2, 3]
        behind += int(np.count_nonzero(z <= 0))
        far = max(far, float(np.linalg.norm(T[:3, 3])))
    if behind:
        return (f"diverged: {behind} corner(s) lie behind their camera at the end point (a "
                "mirrored solution)")
    if L0 > 0 and far > RUNAWAY * L0:
        return (f"diverged: a camera-target distance ran away to {far:.4g} (the initial scene "
                f"size is {L0:.4g})")
    return None


def nonfinite_report(problem: Problem, specs, init: dict, iterations: int, initial_error: float,
                     final_error: float) -> str:
    """Why the graph error is not finite: the variables holding NaN/inf at the start, or the
    views whose residuals are not finite there (e.g. a corner at zero depth)."""
    from ..factors.reprojection import reprojection_residual

    bad_vars = [v.label(problem) for v in problem.variables
                if not np.all(np.isfinite(np.asarray(init[v.key], dtype=float)))]
    bad_views = []
    if not bad_vars:
        for ref, spec in zip(problem.refs, specs, strict=True):
            with np.errstate(all="ignore"):
                e, _ = reprojection_residual(spec, {k: init[k] for k in spec.keys}, want_jac=False)
            if not np.all(np.isfinite(e)):
                bad_views.append(_where(problem, ref))
    if bad_vars:
        why = f"non-finite initial values of {', '.join(bad_vars[:5])}"
    elif bad_views:
        why = f"non-finite residuals at the start in {', '.join(bad_views[:3])}"
    else:
        why = "the values became non-finite during the iterations"
    return (f"NaN in the graph: {why}; last state: {iterations} iterations, error "
            f"{initial_error:.6g} -> {final_error:.6g}")


def _state(result) -> str:
    s, r = result.solver, result.residuals["all"]
    return (f"last state: {s['iterations']} iterations, {s['termination']}, error "
            f"{s['initial_error']:.6g} -> {s['final_error']:.6g}, RMS "
            f"{r['rms_px_per_coordinate']:.4g} px per coordinate over {r['n_points']} corners")


def _has_hints(observations) -> bool:
    """Any initial value in the file: a camera's intrinsics or an image's pose."""
    return (any(c.initial for c in observations.cameras.values())
            or any(ob.initial_pose is not None for _, _, _, ob in observations.iter_observations()))


def finish(result, termination: str, *, deferred: UndeterminedError | None, L0: float,
           setup, observations, variant, initial, gauge_at, options):
    """Accept ``result``, or restart and accept a better one, or raise (module text).

    ``deferred`` is a rank-check failure at the initial values (see :func:`rank_check`).
    With ``options.restart`` False (the restarts themselves) a hard failure raises and a
    suspected local minimum is returned with a warning (``result.suspect`` says why)."""
    from .attempt import calibrate, check_determined

    # the geometry of an end point LM did not settle at says nothing about the data
    converged = termination == "converged"
    geometry = geometry_warnings(result.problem, result.values,
                                 DETECTORS if converged else DATA_DETECTORS)
    singular_start = deferred
    if deferred is not None and converged:  # the initial point was rank-deficient: the end?
        try:
            check_determined(result.problem, result.graph, result.gtsam_values, L0)
        except UndeterminedError as err:
            deferred = err
        else:
            deferred = deferred if geometry else None  # degenerate data, not a bad start
        if deferred is not None:
            raise UndeterminedError(str(deferred) + (". Degenerate data: " + "; ".join(geometry)
                                                     if geometry else "")) from None
    elif deferred is not None and initial is None:
        # our own initial values, rank-deficient, and LM did not settle: if the end point is
        # rank-deficient too, the data leave it undetermined (no restarts: they cannot help)
        try:
            check_determined(result.problem, result.graph, result.gtsam_values, L0)
        except UndeterminedError as err:
            raise UndeterminedError(str(err) + (". Degenerate data: " + "; ".join(geometry)
                                                if geometry else "")) from None
    result.warnings += geometry
    hard = hard_failure(result, termination, L0)
    soft = None if hard else residual_test(result)
    result.suspect = soft
    if hard is None and soft is None:
        return result
    if not getattr(options, "restart", True):
        if hard:
            geo = f"; degenerate geometry: {'; '.join(result.warnings)}" if result.warnings else ""
            raise SolveError(f"{hard}; {_state(result)}{geo}",
                             {"solver": result.solver, "residuals": result.residuals})
        result.warnings.append(f"local minimum suspected: {soft}")
        return result
    # (label, calibrate keywords, option changes, independent of the first start?)
    plans = [("the same start with the other LM damping", dict(initial=result.initial),
              dict(diagonal_damping=not options.diagonal_damping), False)]
    # (with no hints in the file, `auto` was the corners start itself: not a second one)
    if initial is not None or options.init == "hints" or (
            options.init == "auto" and _has_hints(observations)):
        plans.append(("the initial values from the corners alone", dict(initial=None),
                      dict(init="corners"), True))
    elif _has_hints(observations):
        plans.append(("the initial values from the file's hints", dict(initial=None),
                      dict(init="hints"), True))
    if getattr(options, "distortion_start", False):
        # a different closed-form start: Zhang's pinhole estimate (a model that does not fit
        # can have minima close to each other; which one a start falls into is chance)
        plans.append(("the corners alone with a pinhole start (no distortion estimate)",
                      dict(initial=None), dict(init="corners", distortion_start=False), True))
    why_first = f"failed: {hard}" if hard else f"looked like a local minimum: {soft}"
    candidates = [] if hard else [result]  # converged, not diverged, but suspicious
    failures = []
    for label, kw, change, independent in plans:
        opts = dataclasses.replace(options, restart=False, **change)
        try:
            alt = calibrate(setup, observations, variant, gauge_at=gauge_at, options=opts, **kw)
        except SolveError as e:
            failures.append(f"from {label}: {str(e).split('; last state')[0]}")
            continue
        except InputError as e:  # the restart's own initialisation failed
            failures.append(f"from {label}: {e}")
            continue
        alt.notes.append(f"restarted from {label}: the first solve {why_first}")
        if alt.suspect is None:
            return alt
        alt.warnings = [w for w in alt.warnings if not w.startswith("local minimum suspected")]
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
    first = hard or f"local minimum suspected: {soft}"
    tail = f"; restarts did not help: {'; '.join(failures)}" if failures else ""
    if result.warnings:
        tail += f"; degenerate geometry: {'; '.join(result.warnings)}"
    if candidates and len(candidates) > 1:
        errs = ", ".join(f"{c.solver['final_error']:.6g}" for c in candidates)
        tail += f"; the starts reached different optima (errors {errs}), none near the noise floor"
    if singular_start is not None and hard and not candidates:
        # singular at the start and no start settles: the data leave it undetermined
        raise UndeterminedError(f"{singular_start} (and no solve settled: {first})")
    raise SolveError(f"{first}; {_state(result)}{tail}",
                     {"solver": result.solver, "residuals": result.residuals})

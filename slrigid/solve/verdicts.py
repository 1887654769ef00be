"""solve layer: the verdict on an attempt: degenerate geometry, failure, suspected local minimum.

Two kinds of checks run around each LM attempt of :func:`slrigid.driver.calibrate`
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
Jacobian-normalised Hessian singular; seen from perturbed starts), so the attempt
(``solve.attempt.solve_once``) defers it and :func:`judge` repeats the check at the end
point of the solve: it refuses
when the end point is rank-deficient too, or when a detector finds degenerate geometry
there (noise can lift an exact degeneracy just above the rank threshold). A joint that
never moves is not a refusal: the gauge analysis finds the extra freedom (the links on both
sides trade along the axis) and pins it.

**Failed solves** (:func:`hard_failure`, :func:`residual_test`; a :class:`SolveError`, exit 1,
when the driver cannot do better):
LM not converged (iteration cap, damping at its bound), non-finite values, a corner behind
its camera at the solution (a mirrored, "diverged" solution), a camera-target distance
above :data:`RUNAWAY` times the scene size (runaway), and a suspected local minimum: the
residuals far above the noise floor, estimated robustly as ``sigma = 1.4826 * median |e|``
over all coordinates: the overall RMS above :data:`RMS_RATIO` sigma, or some view's RMS
above :data:`VIEW_RATIO` sigma (sigma at least :data:`SIGMA_FLOOR_PX`). At the global
optimum with Gaussian corner noise both ratios are 1.0 +- a few % (1.0-1.16 on the seven
synthetic rigs); on the five real Caliber datasets they are at most 1.27 and 2.32; local
minima of the synthetic rigs give 1.9-3.7 and 4.5-17.

A heavy tail trips those ratios too (the shared stereo pair with 5 % of its corners moved
by 1-3 px: 3.2-3.6 and 4.5-5.9), so the excess alone is not the suspicion: a local minimum
is a pattern across views, some view held by the rig far from the pose that fits its own
corners. :func:`local_pattern` asks for a view whose RMS in the rig is above
:data:`EXCESS_RATIO` times its RMS fitted alone (``BoardView.rms_alone``, with the same
intrinsics). Measured (the perturbed starts of ``tests/test_convergence.py``,
seeds 1000-1014, and the heavy-tailed stereo pair, seeds 0-2): every suspect local minimum
of the seven synthetic rigs has such a view, its largest ratio 2.3-5.9; the heavy tail's
largest is 1.07-1.17 (its outliers spoil the view's own fit as much). Without the
pattern the excess is a warning (heavy tail or outliers), not a restart; where some view
has no fit of its own (a lens OpenCV does not model, a target that is not planar, < 4
corners) the excess stays a suspicion as before.

The verdict is a typed :class:`Verdict` (``failed`` / ``suspect`` reasons); what follows
from it (accept, restart, refuse) is the driver's (``slrigid.driver``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import UndeterminedError
from ..factors.reprojection import reprojection_residual
from ..graph.rank import undetermined_error
from ..init.chain_stack import view_poses
from ..init.corners import PlaneFrames, camera_matrix, opencv_distortion
from ..init.initialize import scene_size
from ..init.ippe import pose_candidates_cameras
from ..model.problem import MIN_CORNERS, Problem, where
from ..stats import robust_sigma
from .attempt import Attempt
from .result import CalibrationResult

FRONTO_PARALLEL_DEG = 5.0  #: all views of a camera closer to square-on than this: warn
EDGE_ON_DEG = 80.0  #: a board seen further than this from square-on: warn
COLLINEAR_REL = 1e-3  #: second singular value / first of the target points below this
STILL_DEG = 0.5  #: a revolute joint moving less than this over all configurations [deg]
STILL_REL = 1e-3  #: a prismatic joint moving less than this x the scene size
RMS_RATIO = 2.0  #: overall RMS / robust sigma above this: local minimum suspected
VIEW_RATIO = 4.0  #: one view's RMS / robust sigma above this: local minimum suspected
SIGMA_FLOOR_PX = 0.01  #: the robust sigma is taken at least this [px] (noiseless data)
#: a view whose RMS in the rig is above this x its RMS fitted alone is held off its own
#: pose: with the residual excess, a local minimum (module text; measured 2.3-5.9 at the
#: synthetic rigs' local minima, <= 1.17 with a heavy tail)
EXCESS_RATIO = 1.5
RUNAWAY = 100.0  #: a camera-target distance above this x the initial scene size: diverged
MIN_FOCAL_PX = 1.0  #: a focal length (fx, fy) below this at the end point: diverged (no camera)
AGREE_REL = 1e-6  #: two final errors this close (relative) are the same optimum
#: two suspect optima from independent starts whose errors are this close (relative) are
#: minima of a model that does not fit, not a bad start (a bad start's local minimum is
#: 2-10x the optimum's error): the lower is kept, with a warning
NEAR_REL = 1e-2
#: residual RMS above this x the noise floor of the views fitted alone: far above it, the
#: board tests run (at the optimum: the synthetic rigs 0.98-1.01; the Caliber datasets
#: 1.10-2.37, and two_arm_gantry 5.2-5.5, whose few corners per view let each view's own
#: pose absorb what the rig cannot: the tests run there and find nothing; a model that
#: does not fit, two_arm_gantry perpendicular_both, 149). Only named views make a warning.
FLOOR_RATIO = 3.0
FLIP_DEG = 90.0  #: a view's own rotation this far from the rig's: its board is flipped
#: a view's board scale this far from 1 at the start: its square size is suspect (clean
#: starts: within 8.8 % on the synthetic ladybug, 6.7 % on the real one, <= 5 % elsewhere)
SCALE_REL = 0.15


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
            out.append(f"{where(problem, ref)}: the board is seen {angle:.1f} deg from square-on "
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
            out.append(f"{where(problem, ref)}: only {n} corner{'s' if n != 1 else ''} (fewer "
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
            out.append(f"{where(problem, ref)}: all {len(ob.target_points)} target points "
                       "coincide: the view carries no information on rotation")
        elif s[1] <= COLLINEAR_REL * s[0]:
            out.append(f"{where(problem, ref)}: the {len(ob.target_points)} target points are "
                       "collinear: the rotation about their line is not seen in this view")
    return out


def still_joints(problem: Problem, values: dict) -> list[str]:
    """Revolute/prismatic joints whose value hardly changes over the configurations."""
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


# --------------------------------------------------------------------------- board tests
@dataclass(frozen=True)
class BoardView:
    """One view fitted alone (PnP with the intrinsics of the values) against the rig's
    prediction of its pose at the same values."""

    index: int  #: into ``problem.refs``
    #: [px per coordinate] of the view fitted alone, scaled by sqrt(2n / (2n - 6)) for the 6
    #: pose parameters it fits (n corners): an estimate of the corner noise
    rms_alone: float
    angle_deg: float  #: rotation between the view's own pose and the rig's
    scale: float  #: board scale that brings the view's own pose closest to the rig's


def board_views(problem: Problem, values: dict) -> list[BoardView]:
    """:class:`BoardView` of every view of a planar target with >= 4 corners, for cameras
    whose lens OpenCV models (Cal3DS2); PnP by ``init.ippe`` (IPPE, both candidates, the one
    nearer the rig's rotation kept).

    A board of ``s`` times the given size at ``(R, s t)`` gives the same image as the given
    board at ``(R, t)``: so ``scale = t_alone . t_rig / |t_alone|^2`` (board centres) is the
    size the rig sees the board at, relative to the file's target points (1: consistent;
    0.8: the file's squares are 1.25x too large for this view). A board whose point ids run
    backwards (seen "flipped" by 180 deg about its normal) fits alone as well as the right
    one, but ~180 deg away from the rig's rotation."""
    import cv2

    Ts = view_poses(problem, values)
    planes = PlaneFrames()
    per_cam: dict[str, list] = {}
    for i, ref in enumerate(problem.refs):
        ob = problem.obs.configurations[ref.config].observations[ref.index]
        fr = planes.get_frame(ref.config, ref.index, ob)
        if fr[0] is not None and len(fr[1]) >= 4:
            per_cam.setdefault(ref.camera, []).append((i, fr, ob))
    groups, order = [], []
    for name, items in per_cam.items():
        cam = problem.setup.camera(name)
        vec = np.asarray(values[problem.key("intrinsics", cam.group)], dtype=np.float64)
        dist = opencv_distortion(vec, cam.param_names)
        if dist is None or not np.all(np.isfinite(vec)):
            continue
        K = camera_matrix(vec, cam.param_names)
        groups.append((K, dist, [f for _, f, _ in items], [o.image_points for _, _, o in items]))
        order += [(i, ob, K, dist) for i, _, ob in items]
    out = []
    for (i, ob, K, dist), cands in zip(order, pose_candidates_cameras(groups) if groups else [],
                                       strict=True):
        T = Ts[i]
        if not cands or not np.all(np.isfinite(T)):
            continue
        best = min(cands, key=lambda Q: _angle(Q[:3, :3].T @ T[:3, :3]))
        c = ob.target_points.mean(axis=0)
        tp, tr = best[:3, :3] @ c + best[:3, 3], T[:3, :3] @ c + T[:3, 3]
        rvec, _ = cv2.Rodrigues(best[:3, :3])
        x, _ = cv2.projectPoints(ob.target_points.reshape(-1, 1, 3), rvec, best[:3, 3], K, dist)
        n = len(ob.image_points)
        rms = float(np.sqrt(np.mean((x.reshape(-1, 2) - ob.image_points) ** 2)))
        rms *= float(np.sqrt(2 * n / (2 * n - 6)))  # (n >= 4: IPPE's minimum)
        out.append(BoardView(i, rms, _angle(best[:3, :3].T @ T[:3, :3]),
                             float(tp @ tr / (tp @ tp)) if tp @ tp > 0 else float("nan")))
    return out


def _angle(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def final_board_views(result) -> list[BoardView]:
    """:func:`board_views` at the end point, or [] when they cannot be computed there."""
    try:
        return board_views(result.problem, result.values)
    except (ValueError, KeyError, FloatingPointError, np.linalg.LinAlgError):
        return []


def board_consistency(result, forced: bool = False,
                      final: list[BoardView] | None = None) -> list[str]:
    """Warnings naming the views whose board disagrees with the rig (module text,
    docs/robustness.md "Wrong answers"): run when the residuals are far above their noise
    floor (:data:`FLOOR_RATIO` x the RMS of the views fitted alone, or a failed / suspect
    verdict); the tests run at the initial values (a start that depends on no solve; a
    wrong view pulls the final optimum towards itself, which hides it there). ``final``:
    :func:`final_board_views`, when already computed."""
    problem = result.problem
    rms = result.residuals["all"]["rms_px_per_coordinate"]
    if final is None:
        final = final_board_views(result)
    floor = float(np.median([v.rms_alone for v in final])) if final else float("nan")
    far = bool(np.isfinite(floor) and rms > FLOOR_RATIO * max(floor, SIGMA_FLOOR_PX))
    return board_findings(problem, result.initial, rms, floor, far, forced)


def board_findings(problem: Problem, initial: dict, rms: float, floor: float, far: bool,
                   forced: bool = False) -> list[str]:
    """The board tests at ``initial`` (see :func:`board_consistency`): flipped views (the
    view's own rotation more than :data:`FLIP_DEG` from the rig's) and views at a wrong
    scale (more than :data:`SCALE_REL` from 1), grouped by camera and configuration."""
    if not (far or forced):
        return []
    try:
        views = board_views(problem, initial)
    except (ValueError, KeyError, FloatingPointError, np.linalg.LinAlgError):
        return []
    cfgs = problem.obs.configurations
    flipped = [v for v in views if v.angle_deg > FLIP_DEG]
    scaled = [v for v in views if v.angle_deg <= FLIP_DEG and np.isfinite(v.scale)
              and abs(v.scale - 1.0) > SCALE_REL]
    head = (f"residuals far above their noise floor (RMS {rms:.4g} px per coordinate against "
            f"{floor:.4g} px of the views fitted one by one)" if far else
            "the solve failed or looks wrong")
    out = []
    if flipped:
        names = ", ".join(f"{where(problem, problem.refs[v.index])} ({v.angle_deg:.0f} deg)"
                          for v in flipped[:8]) + (", ..." if len(flipped) > 8 else "")
        out.append(f"{head}; board test: {len(flipped)} view(s) see their board rotated by "
                   f"more than {FLIP_DEG:g} deg against the rig, as a board whose point ids run "
                   f"backwards (flipped by 180 deg) does: {names}; check the corner order of "
                   "these views")
    if scaled:
        refs = [problem.refs[v.index] for v in scaled]
        n_cam: dict[str, int] = {}
        for r in problem.refs:
            n_cam[r.camera] = n_cam.get(r.camera, 0) + 1
        by_cam: dict[str, int] = {}
        for r in refs:
            by_cam[r.camera] = by_cam.get(r.camera, 0) + 1
        cams = [c for c, k in by_cam.items() if k >= max(2, n_cam[c] // 2)]
        cfg_ids = sorted({cfgs[r.config].id for r in refs})
        where_txt = (f"concentrated in camera(s) {', '.join(cams)} ("
                     + ", ".join(f"{by_cam[c]} of its {n_cam[c]} views" for c in cams) + ")"
                     if cams else f"in configuration(s) {', '.join(cfg_ids[:12])}"
                     + (", ..." if len(cfg_ids) > 12 else ""))
        names = ", ".join(f"{where(problem, problem.refs[v.index])} (x{v.scale:.3g})"
                          for v in scaled[:8]) + (", ..." if len(scaled) > 8 else "")
        out.append(f"{head}; board scale test: {len(scaled)} view(s) see their board at a scale "
                   f"more than {SCALE_REL:.0%} away from the rig's, {where_txt}: {names}; the "
                   "target's square size may be wrong for these views (a board of s x the "
                   "given size looks the same from s x the distance)")
    return out


# --------------------------------------------------------------------------- failures
def view_residuals(result) -> list[np.ndarray]:
    """The residual coordinates of every view (``problem.refs`` order) at ``result.values``."""
    problem, values = result.problem, result.values
    return [reprojection_residual(spec, {k: values[k] for k in spec.keys}, want_jac=False)[0]
            for spec in problem.specs()]


def residual_test(result, es: list[np.ndarray] | None = None) -> str | None:
    """The local-minimum test (module text): None, or what is suspicious. ``es``:
    :func:`view_residuals`, when already computed."""
    problem = result.problem
    if es is None:
        es = view_residuals(result)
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
    names = ", ".join(f"{where(problem, problem.refs[i])} {view[i]:.3g} px" for i in worst)
    txt = (f"residuals far above the noise floor: RMS {rms:.4g} px per coordinate against a "
           f"robust sigma of {sigma:.4g} px (ratio {rms / sigma:.2f}, limit {RMS_RATIO:g})")
    if len(bad):
        txt += f"; {len(bad)} view(s) above {VIEW_RATIO:g} sigma, worst {names}"
    return txt


def local_pattern(result, views: list[BoardView], es: list[np.ndarray]) -> bool:
    """Whether the residual excess looks like a local minimum (module text): some view's
    RMS in the rig above :data:`EXCESS_RATIO` x its RMS fitted alone; True too when some
    view has no fit of its own (``views``: :func:`board_views` at the end point; ``es``:
    :func:`view_residuals`)."""
    if len(views) < len(result.problem.refs):
        return True
    rig = [float(np.sqrt(np.mean(e**2))) if len(e) else 0.0 for e in es]
    return any(rig[v.index] > EXCESS_RATIO * max(v.rms_alone, SIGMA_FLOOR_PX) for v in views)


def hard_failure(result, termination: str, L0: float) -> str | None:
    """Non-convergence, corners behind a camera, runaway distances, a collapsed focal length:
    None or the reason."""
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
    for cam in problem.setup.cameras:
        k = result.intrinsics(cam.name)
        bad = {p: k[p] for p in ("fx", "fy") if p in k and not k[p] >= MIN_FOCAL_PX}
        if bad:
            got = ", ".join(f"{p} = {v:.3g}" for p, v in bad.items())
            return (f"diverged: the focal length of camera {cam.name!r} collapsed to {got} px "
                    f"(below {MIN_FOCAL_PX:g} px: no camera; are its corners all at one pixel?)")
    return None


# --------------------------------------------------------------------------- the verdict
@dataclass(frozen=True)
class Verdict:
    """The verdict on one attempt: ``failed`` says why it failed (not converged, diverged),
    ``suspect`` why its optimum looks like a local minimum; both None: accepted."""

    failed: str | None = None
    suspect: str | None = None

    @property
    def accepted(self) -> bool:
        return self.failed is None and self.suspect is None


def judge(attempt: Attempt, *, initial_given: bool) -> Verdict:
    """The verdict on ``attempt``; adds the degenerate-geometry warnings to its result and
    sets ``result.suspect``.

    A rank failure at the initial values (``attempt.deferred``) is re-checked at the end
    point: when LM converged, the end point rank-deficient too, or degenerate geometry
    found there, is a refusal; when LM did not settle from our own initial values
    (``initial_given`` False), an end point rank-deficient too is one.

    Raises
    ------
    UndeterminedError
        The data leave some unknown undetermined (with the degeneracies found).
    """
    result = attempt.result
    # the geometry of an end point LM did not settle at says nothing about the data
    converged = attempt.termination == "converged"
    geometry = geometry_warnings(result.problem, result.values,
                                 DETECTORS if converged else DATA_DETECTORS)
    refusal = attempt.deferred
    if refusal is not None and (converged or not initial_given):
        at_end = undetermined_error(result.problem, result.graph, result.gtsam_values,
                                    attempt.scene_size)
        if at_end is not None:
            refusal = at_end
        elif not converged or not geometry:
            refusal = None  # a rank-deficient start alone: not the data's fault
        if refusal is not None:
            raise UndeterminedError(str(refusal) + (". Degenerate data: " + "; ".join(geometry)
                                                    if geometry else ""))
    result.warnings += geometry
    failed = hard_failure(result, attempt.termination, attempt.scene_size)
    es = None if failed else view_residuals(result)
    excess = None if es is None else residual_test(result, es)
    final = final_board_views(result)
    suspect = (excess if excess is not None and es is not None and local_pattern(result, final, es)
               else None)
    if excess is not None and suspect is None:
        result.warnings.append(
            f"{excess}; every view fits its own corners no better than the rig does (within "
            f"{EXCESS_RATIO:g}x), so this is a heavy tail or outliers, not a local minimum"
            + ("" if result.solver.get("loss", "none") != "none" else
               ": a robust loss (--loss huber:1.5 --reject) down-weights them"))
    result.warnings += board_consistency(result, forced=bool(failed or suspect), final=final)
    result.suspect = suspect
    return Verdict(failed=failed, suspect=suspect)


def state(result: CalibrationResult) -> str:
    """The last state of a solve, for an error message."""
    s, r = result.solver, result.residuals["all"]
    return (f"last state: {s['iterations']} iterations, {s['termination']}, error "
            f"{s['initial_error']:.6g} -> {s['final_error']:.6g}, RMS "
            f"{r['rms_px_per_coordinate']:.4g} px per coordinate over {r['n_points']} corners")

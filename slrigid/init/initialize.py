"""init layer: initial values of every variable: Caliber's kinematic estimation.

Each observation's ``camera_T_target = Q`` (a hint, or PnP from its corners) is one
equation on the tree edges of its chain. The unknown edge instances (a rigid edge; a casual
edge or an unknown joint value in one configuration) are found in this order:

1. **Direct** (Caliber's triangle closing): an observation whose chain has exactly one
   unknown instance gives it, ``U = A^-1 Q B^-1``; the estimates of one instance from all
   such observations are averaged (chordal mean of rotations, mean translation). Repeat.
2. **Pairs** (hand-eye ``B_o = U M_o W``, Caliber's AX = XB family): when every chain has
   two or more unknowns, observations whose only unknowns are the same two rigid edges
   give both in closed form (rotations from the null space of the stacked linear
   equations ``U^T B_o W^T = M_o`` rearranged as ``X B_o = M_o Z``, translations by least
   squares), provided the known middle part ``M_o`` varies enough.
3. **Guess**: if still stuck, one rigid edge is guessed from the 24 rotations of the cube
   (zero translation), steps 1-2 are re-run for each guess, and the guess with the
   smallest pose residual is kept. Then all edges are refined together by a pose-level
   least-squares fit (Levenberg-Marquardt, ``factors.pose_residual.PoseFit``) to the hints.

Unknown joint values are projected from their estimated transform; unknown gains start at 1.

Where the hints come from (``mode``):

- ``hints``: the observation file's ``initial`` intrinsics and ``initial_pose`` per image
  (an error where they are missing);
- ``corners``: ignore every hint; intrinsics by Zhang's closed form and every
  ``camera_T_target`` by PnP (``slrigid.corners_init``);
- ``auto`` (default): hints where given, corners elsewhere (per intrinsics group and per
  image).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from ..errors import ConfigError, InputError
from ..model.problem import MIN_CORNERS, Problem, where
from ..stats import robust_sigma
from .chain_stack import chain_stack
from .corners import (
    PlaneFrames,
    camera_matrix,
    intrinsics_from_corners,
    opencv_distortion,
    pose_candidates,
)
from .ippe import pose_candidates_cameras
from .pose_fit import PoseFit
from .propagate import Propagator, joint_motion

MODES = ("auto", "hints", "corners")


def group_hint(problem: Problem, cams) -> dict | None:
    for c in cams:
        info = problem.obs.cameras.get(c.name)
        if info is not None and info.initial:
            return info.initial
    return None


def check_hint(problem: Problem, camera: str, hint: dict) -> None:
    """Refuse an initial intrinsics hint no lens can have: a focal length that is not a
    positive finite number of pixels, a principal point or distortion term that is not
    finite. Such a start makes the Jacobian singular (``fx: 0`` sends every ray to the
    principal point), so the solve would start from nowhere."""
    for name, value in hint.items():
        try:
            x = float(value)
        except (TypeError, ValueError):
            continue  # (the reader refuses non-numbers)
        where = f"cameras.{camera}.initial.{name}"
        if not np.isfinite(x):
            raise ConfigError(problem.obs.source, where, f"{value!r} is not a finite number")
        if name in ("fx", "fy") and x <= 0:
            raise ConfigError(problem.obs.source, where,
                              f"{value!r} is not a focal length: it must be a positive number of "
                              "pixels (an impossible hint; remove it to estimate it from the "
                              "corners)")


def initial_intrinsics(problem: Problem, mode: str = "auto", planes: PlaneFrames | None = None,
                       distortion: bool = True) -> tuple[dict[int, np.ndarray], list[str]]:
    """Intrinsics vector per group: from ``cameras.<name>.initial`` (first camera of the group
    that has it) or from the corners, as ``mode`` says; and notes on how. ``planes``: a
    memo of the targets' plane frames, shared with :func:`observation_poses`. ``distortion``
    False: the corners' estimate is a pinhole one (no division-model distortion start)."""
    out, notes = {}, []
    if mode != "hints":  # the starts of every group from the corners, together
        planes = PlaneFrames() if planes is None else planes
        planes.estimate(problem, {g: cams for g, cams in problem.setup.groups().items()
                                  if mode == "corners" or group_hint(problem, cams) is None},
                        distortion)
    for group, cams in problem.setup.groups().items():
        key = problem.key("intrinsics", group)
        hint = group_hint(problem, cams)
        names = cams[0].param_names
        if hint is not None:
            check_hint(problem, cams[0].name, hint)
        if hint is not None and mode != "corners":
            for req in ("fx", "fy", "cx", "cy"):
                if req not in hint:
                    raise InputError(
                        f"{problem.obs.source}: cameras.{cams[0].name}.initial.{req}: missing "
                        "(fx, fy, cx, cy are needed to start the solve)"
                    )
            out[key] = np.array([float(hint.get(n, 0.0)) for n in names])
            continue
        if mode == "hints":
            raise InputError(
                f"{problem.obs.source}: cameras.{cams[0].name}.initial: no initial intrinsics for "
                f"camera(s) {', '.join(c.name for c in cams)} (initialisation mode `hints`; use "
                "`auto` or `corners` to estimate them from the corners)"
            )
        out[key], note = intrinsics_from_corners(problem, group, cams, hint, planes,
                                                     distortion=distortion)
        notes.append(f"initial {note}")
    return out, notes


def observation_poses(problem: Problem, intr: dict, mode: str = "auto",
                      planes: PlaneFrames | None = None) -> tuple[list, int]:
    """Candidate ``camera_T_target`` per ``problem.refs`` entry (the hint, or PnP's solutions,
    best first; [] if neither works), and the number of images posed by PnP.

    The planar views (>= 4 points) of all cameras are posed in one batch by
    :func:`slrigid.ippe.pose_candidates_cameras` (``SOLVEPNP_IPPE``'s answer, vectorised);
    the others one by one by :func:`pose_candidates` (``SOLVEPNP_SQPNP``)."""
    out: list = []
    n_pnp = 0
    planes = PlaneFrames() if planes is None else planes
    lens = {}  # camera -> (K, OpenCV distortion)
    # camera -> ([index in out], [plane frame], [image points])
    planar: dict[str, tuple[list[int], list, list[np.ndarray]]] = {}

    def lens_of(camera):
        if camera not in lens:
            cam = problem.setup.camera(camera)
            vec = intr[problem.var("intrinsics", cam.group).key]
            lens[camera] = (camera_matrix(vec, cam.param_names), opencv_distortion(vec, cam.param_names))
        return lens[camera]

    configs = problem.obs.configurations
    for ref in problem.refs:
        ob = configs[ref.config].observations[ref.index]
        if ob.initial_pose is not None and mode != "corners":
            out.append([np.asarray(ob.initial_pose, float)])
            continue
        if mode == "hints":
            out.append([])
            continue
        frame = planes.get_frame(ref.config, ref.index, ob)
        if frame[0] is not None and len(frame[1]) >= 4:
            views = planar.get(ref.camera)
            if views is None:
                views = planar[ref.camera] = ([], [], [])
            views[0].append(len(out))
            views[1].append(frame)
            views[2].append(ob.image_points)
            out.append([])
            continue
        K, dist = lens_of(ref.camera)
        cands = pose_candidates(K, dist, ob.target_points, ob.image_points, frame)
        n_pnp += bool(cands)
        out.append(cands)
    if planar:
        groups = [(*lens_of(cam), fr, imgs) for cam, (_, fr, imgs) in planar.items()]
        where = [i for idx, _, _ in planar.values() for i in idx]
        for i, cands in zip(where, pose_candidates_cameras(groups), strict=True):
            out[i] = cands
            n_pnp += bool(cands)
    return out, n_pnp


def scene_size(problem: Problem, values: dict | None = None, poses: list | None = None) -> float:
    """Largest camera-target distance: from ``values`` (chains evaluated), else from the
    per-image ``poses``, else the hints; the target extent x 5 when none is available."""
    if values is not None:
        st = chain_stack(problem)  # every chain at once
        t = st.evaluate(st.pack(values))[0].reshape(-1, 4, 4)[:, :3, 3]
    else:
        if poses is None:
            poses = [ob.initial_pose for _, _, _, ob in problem.obs.iter_observations()]
        t = np.array([Q[:3, 3] for Q in poses if Q is not None], float).reshape(-1, 3)
    d = np.sqrt(np.einsum("ni,ni->n", t, t))
    ok = np.isfinite(d) & (d > 0)
    if ok.any():  # the largest, as np.linalg.norm of the vector itself
        return float(np.linalg.norm(t[np.flatnonzero(ok)[np.argmax(d[ok])]]))
    ext = [np.ptp(ob.target_points, axis=0).max() for _, _, _, ob in problem.obs.iter_observations()]
    return float(max(ext) * 5 if ext else 1.0)


def initial_values(problem: Problem, L: float | None = None, mode: str = "auto",
                   distortion: bool = True, timings: dict | None = None,
                   ) -> tuple[dict, list[str]]:
    """Initial numpy values of every variable (see the module text); and notes on how.
    ``distortion``: see :func:`initial_intrinsics`. ``timings``: a dict that receives the
    seconds of each stage (``intrinsics``, ``pnp``, ``propagation``, ``refine``)."""
    if mode not in MODES:
        raise InputError(f"initialisation mode {mode!r}: expected one of {', '.join(MODES)}")
    if mode != "hints":
        far = gross_outliers(problem)
        if far:
            return _without(problem, far, L, mode, distortion, timings)
    clock = _Clock(timings)
    planes = PlaneFrames()
    intrinsics, notes = initial_intrinsics(problem, mode, planes, distortion)
    init: dict[int, Any] = dict(intrinsics)  # key -> 4x4 pose, parameter vector or float
    clock("intrinsics")
    poses, n_pnp = observation_poses(problem, init, mode, planes)
    clock("pnp")
    if n_pnp:
        notes.append(f"initial camera_T_target of {n_pnp} image(s) by PnP from the corners")
    L = scene_size(problem, poses=[c[0] if c else None for c in poses]) if L is None else L
    prop = Propagator(problem, L, poses)
    guessed = prop.run()
    if not prop.complete():
        missing = [
            f"configurations[{r.config}].observations[{r.index}]"
            for r, Q in zip(problem.refs, poses, strict=True)
            if not Q and (r.cam_path or r.tgt_path)
        ]
        left = sorted({f"{f}" + ("" if c is None else f"@{problem.obs.configurations[c].id}")
                       for f, c in prop.unknown_instances()})
        where = "; ".join(missing[:3]) if missing else "the tree"
        raise InputError(
            f"{problem.obs.source}: cannot compute initial values of {', '.join(left[:6])}: no "
            f"camera_T_target (hint or PnP) reaches them (missing at {where})"
        )
    prop.repick()
    clock("propagation")
    for v in problem.variables:
        if v.role == "rigid":
            init[v.key] = prop.est[(v.name, None)]
        elif v.role == "casual":
            init[v.key] = prop.est[(v.name, v.config)]
        elif v.role == "measured":  # a noisy measured pose starts at its measurement
            init[v.key] = np.asarray(problem.obs.configurations[v.config_index].measured[v.name],
                                     dtype=float)
        elif v.role == "value":
            j = problem.setup.frame(v.name).joint
            cfg = problem.obs.configurations[v.config_index]
            if j.value == "unknown":
                th = joint_motion(j, prop.est[(v.name, v.config)])
                init[v.key] = float(th - j.offset)
            else:
                init[v.key] = float(cfg.measured[v.name])
        elif v.role == "scale":
            init[v.key] = 1.0
    if guessed:
        notes.append("initial values: a rigid edge was guessed (24 cube rotations)")
    if guessed or n_pnp:
        init = refine_poses(problem, init, L, prop.poses())
        notes.append("initial values refined by a pose-level fit to the per-image poses")
    clock("refine")
    return init, notes


#: a corner farther than this from its view's robust homography, and more than
#: GROSS_K robust sigmas, is left out of the initial values (not of the solve)
GROSS_PX = 20.0
GROSS_K = 10.0
GROSS_MIN_POINTS = 8  #: views with fewer corners are not screened (no redundancy)


def gross_outliers(problem: Problem) -> dict:
    """``(configuration, index) -> mask of the corners to keep`` for the planar views holding
    a corner far off their own homography: one gross outlier (a corner detected on the wrong
    square, hundreds of px off) captures Zhang's closed form and the view's PnP, and LM then
    starts far from the optimum. A least-squares homography (plane -> pixels) flags a view
    whose largest transfer residual exceeds :data:`GROSS_PX`; its corners are then measured
    against a robust one (``cv2.findHomography`` with LMedS, which one corner in two cannot
    capture) and those beyond ``max(GROSS_PX, GROSS_K x 1.4826 x median)`` left out. Lens
    distortion bends a board's image smoothly, far less than GROSS_K robust sigmas at any
    corner, so clean views keep every corner. Only views left with enough corners (not on one
    line) are trimmed."""
    import cv2

    out = {}
    planes = PlaneFrames()
    for ci, cfg in enumerate(problem.obs.configurations):
        for oi, ob in enumerate(cfg.observations):
            n = len(ob.image_points)
            if n < GROSS_MIN_POINTS:
                continue
            T, Q = planes.get_frame(ci, oi, ob)
            if T is None:
                continue
            q = np.ascontiguousarray(Q[:, :2], np.float64)
            x = np.ascontiguousarray(ob.image_points, np.float64)
            if _transfer(cv2.findHomography(q, x, 0)[0], q, x).max() <= GROSS_PX:
                continue
            d = _transfer(cv2.findHomography(q, x, cv2.LMEDS)[0], q, x)
            keep = d <= max(GROSS_PX, GROSS_K * robust_sigma(d))
            if keep.all() or keep.sum() < max(MIN_CORNERS, n // 2) or _on_a_line(q[keep]):
                continue
            out[(ci, oi)] = keep
    return out


def _transfer(H, q: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Distances [px] of ``x`` from the plane points ``q`` mapped by the homography ``H``
    (inf everywhere when ``H`` is missing or maps a point to infinity)."""
    if H is None or not np.all(np.isfinite(H)):
        return np.full(len(q), np.inf)
    p = np.c_[q, np.ones(len(q))] @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.hypot(p[:, 0] / p[:, 2] - x[:, 0], p[:, 1] / p[:, 2] - x[:, 1])
    return np.where(np.isfinite(d), d, np.inf)


def _on_a_line(q: np.ndarray) -> bool:
    c = q - q.mean(axis=0)
    w = np.linalg.eigvalsh(c.T @ c)
    return bool(w[1] <= 0 or w[0] <= 1e-6 * w[1])


def _without(problem: Problem, keep: dict, L, mode, distortion, timings):
    """:func:`initial_values` of ``problem`` computed without the corners ``keep`` leaves out
    (:func:`gross_outliers`), mapped back by variable."""
    cfgs = []
    for ci, cfg in enumerate(problem.obs.configurations):
        obs = []
        for oi, ob in enumerate(cfg.observations):
            m = keep.get((ci, oi))
            obs.append(ob if m is None else dataclasses.replace(
                ob, image_points=ob.image_points[m], target_points=ob.target_points[m]))
        cfgs.append(dataclasses.replace(cfg, observations=tuple(obs)))
    sub = Problem.build(problem.setup, dataclasses.replace(problem.obs, configurations=tuple(cfgs)))
    vals, notes = initial_values(sub, L, mode, distortion, timings)
    init = {}
    for v in problem.variables:
        w = sub.var(v.role, v.name, v.config)
        if w is None:  # cannot happen: no view is dropped, so no variable is lost
            raise InputError(f"initial values: {v.label(problem)} lost with the far corners")
        init[v.key] = vals[w.key]
    n = int(sum((~m).sum() for m in keep.values()))
    views = ", ".join(where(problem, r) for r in problem.refs if (r.config, r.index) in keep)
    return init, notes + [f"initial values without {n} corner(s) far off their view's robust "
                          f"homography (kept in the solve): {views}"]


class _Clock:
    """Records into ``timings`` (if given) the seconds since the previous call, by name."""

    def __init__(self, timings: dict | None):
        self.timings = timings
        self.t = time.perf_counter()

    def __call__(self, name: str) -> None:
        if self.timings is not None:
            t = time.perf_counter()
            self.timings[name] = self.timings.get(name, 0.0) + t - self.t
            self.t = t


def refine_poses(problem: Problem, init: dict, L: float, poses: list) -> dict:
    """Least-squares fit of all pose/joint variables to the per-image ``camera_T_target``
    (the residual of ``factors.pose_residual``; Levenberg-Marquardt, at most 20 iterations,
    relative tolerance 1e-3: a start for the real solve, not an estimate)."""
    fit = PoseFit(chain_stack(problem), poses, L)
    out = dict(init)
    out.update(fit.fit(init, max_iterations=20, relative_tol=1e-3))
    return out

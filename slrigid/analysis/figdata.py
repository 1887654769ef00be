"""analysis layer: what the paper's figures draw, as plain arrays (no matplotlib here).

Three figures (docs/figures.md), each prepared here and drawn by :mod:`.figures`:

- **residual clouds**: per observation (one image of one target) its corner residuals
  (predicted - observed, px), their convex hull and their mean, in three panels: at the
  initial values (after kinematic estimation, before LM), at the optimum, and the LOOCV
  prediction errors (from ``loocv.json`` or a :class:`~.loocv.LoocvResult`);
- **frames in 3D**: every observation's camera frame (origin at the camera centre) and
  target frame (origin at the target's first point), deduplicated so a frame that holds
  one pose over several observations is drawn once (a casual frame therefore once per
  configuration), and the rigid and measured links of the kinematic tree between frame
  origins; in the world frame or centred on a camera;
- **reprojections**: per configuration, every observation's observed corners, their
  reprojections at the optimum, and where the rig's other cameras project into the image.

An observation's number is its index among the problem's observations
(``Problem.refs``), the same as the fold ``index`` of ``loocv.json`` and the ``#`` column
of the report's observation table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from ..factors.lens import get_model
from ..factors.reprojection import reprojection_residual
from ..geometry import inv_T
from ..model.problem import Problem
from ..stats import residual_stats

LOOCV_FORMAT = "slrigid-loocv/1"

#: panel kinds of the residual-cloud figure, in drawing order
PANELS = ("start", "optimum", "loocv")
PANEL_TITLES = {
    "start": "after kinematic estimation (initial values, before LM)",
    "optimum": "at the optimum",
    "loocv": "LOOCV prediction errors",
}


# ---------------------------------------------------------------------- observation table
@dataclass(frozen=True)
class ObsRow:
    """One observation: its number (``index``) and what it is."""

    index: int
    config: int  # configuration index
    configuration: str  # configuration id
    camera: str
    target: str
    image: str
    n_points: int


def observation_table(problem: Problem) -> list[ObsRow]:
    """The observations in the problem's order (their numbers in every figure)."""
    rows = []
    for i, ref in enumerate(problem.refs):
        cfg = problem.obs.configurations[ref.config]
        ob = cfg.observations[ref.index]
        rows.append(ObsRow(i, ref.config, cfg.id, ref.camera, ref.target, ob.image,
                           len(ob.image_points)))
    return rows


def observation_residuals(problem: Problem, values: dict) -> list[np.ndarray]:
    """Per observation, its corners' residuals (predicted - observed) (N, 2) [px] at ``values``."""
    out = []
    for spec in problem.specs():
        e, _ = reprojection_residual(spec, {k: values[k] for k in spec.keys}, want_jac=False)
        out.append(np.asarray(e, dtype=float).reshape(-1, 2))
    return out


# ---------------------------------------------------------------------- residual clouds
def convex_hull(pts: np.ndarray) -> np.ndarray:
    """Vertices of the convex hull of 2-D points, counter-clockwise (Andrew's monotone
    chain); fewer than 3 distinct points, or collinear ones, give the extreme points."""
    p = np.unique(np.asarray(pts, dtype=float).reshape(-1, 2), axis=0)  # sorted by x, then y
    if len(p) < 3:
        return p

    def cross(o, a, b) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    for q in p:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], q) <= 0:
            lower.pop()
        lower.append(q)
    upper: list = []
    for q in p[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], q) <= 0:
            upper.pop()
        upper.append(q)
    return np.array(lower[:-1] + upper[:-1])


@dataclass
class Cloud:
    """One observation's residuals in one panel."""

    index: int
    residuals: np.ndarray  # (N, 2) px

    @property
    def mean(self) -> np.ndarray:
        return self.residuals.mean(axis=0)

    @cached_property
    def hull(self) -> np.ndarray:
        return convex_hull(self.residuals)


@dataclass
class CloudPanel:
    """One panel of the residual-cloud figure."""

    kind: str  # one of PANELS
    title: str
    clouds: list[Cloud] = field(default_factory=list)
    message: str | None = None  # shown instead of clouds (nothing to draw), or a note
    n_not_drawn: int = 0  # observations without residuals in this panel
    n_non_finite: int = 0  # corners left out because their residual is not finite

    @property
    def empty(self) -> bool:
        return not self.clouds

    @property
    def stats(self) -> dict:
        """``residual_stats`` over every drawn corner (the names of calibration.json)."""
        if not self.clouds:
            return {"n_points": 0}
        return residual_stats(np.concatenate([c.residuals.reshape(-1) for c in self.clouds]))

    @property
    def limit(self) -> float:
        """Half-width of the panel's square axes [px]: the largest residual coordinate."""
        if not self.clouds:
            return 1.0
        m = max(float(np.max(np.abs(c.residuals))) for c in self.clouds if len(c.residuals))
        return 1.08 * m if m > 0 else 1.0

    def rms_text(self) -> str:
        """The RMS line printed on the panel."""
        st = self.stats
        if not st.get("n_points"):
            return "no residuals"
        return (f"RMS {fmt_rms(st['rms_px_per_coordinate'])} px per coordinate, "
                f"{fmt_rms(st['rms_px_per_point'])} px per point ({st['n_points']} corners)")


def fmt_rms(x: float) -> str:
    """How an RMS is printed on the figures (4 significant digits)."""
    return f"{x:.4g}"


def cloud_panel(kind: str, residuals: dict[int, np.ndarray], message: str | None = None,
                n_not_drawn: int = 0) -> CloudPanel:
    """A panel from ``observation index -> (N, 2) residuals``; non-finite corners are dropped
    (and counted)."""
    clouds, bad = [], 0
    for i in sorted(residuals):
        r = np.asarray(residuals[i], dtype=float).reshape(-1, 2)
        ok = np.all(np.isfinite(r), axis=1)
        bad += int(np.sum(~ok))
        if np.any(ok):
            clouds.append(Cloud(i, r[ok]))
        else:
            n_not_drawn += 1
    return CloudPanel(kind, PANEL_TITLES[kind], clouds, message, n_not_drawn, bad)


def start_panel(result) -> CloudPanel:
    """Residuals at the solve's initial values (the kinematic estimate, before LM)."""
    res = observation_residuals(result.problem, result.initial)
    return cloud_panel("start", dict(enumerate(res)))


def optimum_panel(result) -> CloudPanel:
    """Residuals at the optimum (their statistics are calibration.json's ``residuals.all``)."""
    res = observation_residuals(result.problem, result.values)
    return cloud_panel("optimum", dict(enumerate(res)))


def missing_loocv_panel(how: str) -> CloudPanel:
    """The LOOCV panel when there is no ``loocv.json``: it says how to get one."""
    return CloudPanel("loocv", PANEL_TITLES["loocv"], [], how)


def loocv_panel_from_result(lo) -> CloudPanel:
    """The LOOCV panel of a :class:`~slrigid.analysis.loocv.LoocvResult`."""
    res = {f.index: np.asarray(f.residuals).reshape(-1, 2) for f in lo.folds
           if f.status == "predicted" and f.residuals is not None}
    return _with_fold_note(cloud_panel("loocv", res, n_not_drawn=len(lo.folds) - len(res)),
                           len(lo.unpredictable), len(lo.failed))


def _with_fold_note(panel: CloudPanel, n_unpredictable: int, n_failed: int) -> CloudPanel:
    words = []
    if n_unpredictable:
        words.append(f"{n_unpredictable} unpredictable")
    if n_failed:
        words.append(f"{n_failed} failed")
    if words:
        panel.message = f"not drawn: {' and '.join(words)} fold(s) (see loocv.json)"
    return panel


def loocv_mismatch(data: object, result, table: list[ObsRow]) -> str | None:
    """Why ``data`` (a loocv.json) is not the LOOCV of ``result``, or None when it is."""
    if not isinstance(data, dict) or data.get("format") != LOOCV_FORMAT:
        return f"format is not {LOOCV_FORMAT}"
    if data.get("setup") != result.setup.name:
        return f"it is of setup {data.get('setup')!r}, the calibration of {result.setup.name!r}"
    variant = result.variant or "base"
    if data.get("variant") != variant:
        return f"it is of variant {data.get('variant')!r}, the calibration of {variant!r}"
    full = (data.get("full_solve") or {}).get("residuals") or {}
    want = result.residuals["all"]["rms_px_per_coordinate"]
    got = full.get("rms_px_per_coordinate")
    if not isinstance(got, (int, float)) or abs(got - want) > 1e-6 * max(want, 1e-12):
        return (f"its full solve reached RMS {got!r} px, the calibration {want:.9g} px (other "
                "solver options or data?)")
    folds = data.get("folds")
    if not isinstance(folds, list) or len(folds) != len(table):
        n = len(folds) if isinstance(folds, list) else "no"
        return f"it has {n} folds, the calibration {len(table)} observations"
    for f, row in zip(folds, table, strict=True):
        if not isinstance(f, dict):
            return f"fold {row.index} is not a record"
        same = (f.get("index"), f.get("configuration"), f.get("camera"), f.get("target"),
                f.get("n_points"))
        if same != (row.index, row.configuration, row.camera, row.target, row.n_points):
            return (f"fold {f.get('index')!r} ({f.get('camera')}/{f.get('target')}@"
                    f"{f.get('configuration')}) is not observation {row.index} ({row.camera}/"
                    f"{row.target}@{row.configuration})")
        if f.get("status") == "predicted":
            r = f.get("residuals_px")
            if not isinstance(r, list) or len(r) != row.n_points:
                return (f"fold {row.index} has no per-corner prediction errors (residuals_px); "
                        "re-run `slrigid loocv` (it writes them)")
    return None


def loocv_panel_from_dict(data: dict) -> CloudPanel:
    """The LOOCV panel of a loocv.json already checked by :func:`loocv_mismatch`."""
    res = {int(f["index"]): np.asarray(f["residuals_px"], dtype=float)
           for f in data["folds"] if f.get("status") == "predicted"}
    panel = cloud_panel("loocv", res, n_not_drawn=len(data["folds"]) - len(res))
    return _with_fold_note(panel, int(data.get("n_unpredictable", 0)), int(data.get("n_failed", 0)))


# ---------------------------------------------------------------------- frames in 3D
@dataclass
class DrawnFrame:
    """One frame drawn in the 3-D figure."""

    kind: str  # "camera" | "target"
    name: str  # camera or target name
    frame: str  # its frame in the setup
    T: np.ndarray  # (4, 4) view_T_frame, origin moved to the camera centre / first target point
    observations: list[int]  # the observations it came from
    configs: list[int]  # their configuration indices
    points: np.ndarray | None = None  # a target's points in the view (its first observation's)

    @property
    def origin(self) -> np.ndarray:
        return self.T[:3, 3]

    @property
    def label(self) -> str:
        return obs_label(self.observations)


@dataclass
class DrawnLink:
    """A rigid or measured edge of the kinematic tree, between two frame origins."""

    frame: str  # the child frame
    joint: str  # its joint type
    a: np.ndarray  # (3,) parent origin in the view
    b: np.ndarray  # (3,) child origin in the view

    @property
    def style(self) -> str:
        """``rigid`` (a constant pose: rigid, fixed) or ``measured`` (a known motion)."""
        return "rigid" if self.joint in ("rigid", "fixed") else "measured"


@dataclass
class FrameScene:
    view: str  # "world" | "camera"
    reference: str | None  # the camera the camera-centred view is centred on
    unit: str
    frames: list[DrawnFrame]
    links: list[DrawnLink]
    extent: float  # diagonal of the scene's bounding box [length unit]
    notes: list[str] = field(default_factory=list)

    @property
    def axis_length(self) -> float:
        """Length of a drawn x/y/z axis: 6 % of the scene's extent."""
        return 0.06 * self.extent

    def cameras(self) -> list[DrawnFrame]:
        return [f for f in self.frames if f.kind == "camera"]

    def targets(self) -> list[DrawnFrame]:
        return [f for f in self.frames if f.kind == "target"]

    def camera_centres(self, camera: str | None = None) -> np.ndarray:
        """(K, 3) drawn camera centres (of one camera, or all)."""
        c = [f.origin for f in self.cameras() if camera is None or f.name == camera]
        return np.array(c).reshape(-1, 3)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        pts = [f.origin[None] for f in self.frames]
        pts += [f.points for f in self.frames if f.points is not None]
        pts += [np.vstack([k.a, k.b]) for k in self.links]
        P = np.vstack(pts) if pts else np.zeros((1, 3))
        return P.min(axis=0), P.max(axis=0)


def obs_label(indices: list[int]) -> str:
    """``#3``, ``#3,7``, ``#0-11`` (a run), or ``#0,2..22 (12)`` for many."""
    ix = sorted(set(indices))
    if not ix:
        return ""
    if len(ix) == 1:
        return f"#{ix[0]}"
    if ix == list(range(ix[0], ix[-1] + 1)):
        return f"#{ix[0]}-{ix[-1]}"
    if len(ix) <= 3:
        return "#" + ",".join(str(i) for i in ix)
    return f"#{ix[0]},{ix[1]}..{ix[-1]} ({len(ix)})"


class _Poses:
    """world_T_frame per (frame, configuration), memoised along the tree."""

    def __init__(self, result):
        self.result = result
        self.setup = result.setup
        self.parent = {f.name: f.parent for f in self.setup.frames}
        self.memo: dict = {}

    def world_T(self, frame: str, ci: int) -> np.ndarray:
        """``world_T_frame`` in configuration ``ci``; KeyError when it is not defined there
        (a casual pose or a measured value the configuration lacks)."""
        if frame == "world":
            return np.eye(4)
        key = (frame, ci)
        if key not in self.memo:
            self.memo[key] = self.world_T(self.parent[frame], ci) @ np.asarray(
                self.result.edge(frame, ci), dtype=float)
        return self.memo[key]

    def defined(self, frame: str, ci: int) -> np.ndarray | None:
        try:
            return self.world_T(frame, ci)
        except KeyError:
            return None


def _translate(p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    return T


def reference_camera(problem: Problem) -> str:
    """The camera seen in the most configurations (the first in the setup on a tie)."""
    seen: dict[str, set] = {c.name: set() for c in problem.setup.cameras}
    for ref in problem.refs:
        seen[ref.camera].add(ref.config)
    return max(problem.setup.cameras, key=lambda c: len(seen[c.name])).name


def frame_scene(result, view: str = "world", reference: str | None = None) -> FrameScene:
    """The frames of every observation (and the tree's links) in the world frame
    (``view="world"``) or in the frame of camera ``reference`` (``view="camera"``; default
    :func:`reference_camera`), configuration by configuration."""
    if view not in ("world", "camera"):
        raise ValueError(f"view: expected 'world' or 'camera', got {view!r}")
    p = result.problem
    s = result.setup
    poses = _Poses(result)
    notes: list[str] = []
    if view == "camera":
        reference = reference or reference_camera(p)
        ref_frame = s.camera(reference).frame
    else:
        reference = None
    V: dict[int, np.ndarray | None] = {}
    for ci in sorted({r.config for r in p.refs}):
        if view == "world":
            V[ci] = np.eye(4)
        else:
            T = poses.defined(ref_frame, ci)
            V[ci] = None if T is None else inv_T(T)
    skipped = [p.obs.configurations[ci].id for ci, v in V.items() if v is None]
    if skipped:
        notes.append(f"camera {reference} has no pose in configuration(s) {', '.join(skipped)}: "
                     "not drawn in this view")
    if view == "camera" and all(v is not None and _same(v, np.eye(4)) for v in V.values()):
        notes.append(f"camera {reference}'s frame is the world frame: the scene of the world "
                     "view, seen along the camera's viewing direction")
    frames: list[DrawnFrame] = []
    links: list[DrawnLink] = []

    def add_frame(kind, name, frame, T, i, ci, points=None):
        for f in frames:
            if f.kind == kind and f.name == name and _same(f.T, T):
                f.observations.append(i)
                f.configs.append(ci)
                return
        frames.append(DrawnFrame(kind, name, frame, T, [i], [ci], points))

    def add_links(frame, ci, Vc):
        for f in s.path_from_world(frame):
            fr = s.frame(f)
            if fr.joint.type == "casual":
                continue  # a free pose per configuration: no physical link
            a = (Vc @ poses.world_T(poses.parent[f], ci))[:3, 3]
            b = (Vc @ poses.world_T(f, ci))[:3, 3]
            if np.linalg.norm(b - a) <= 1e-12 * (1.0 + np.linalg.norm(a)):
                continue  # a revolute joint turns about its parent's origin: no length
            if any(k.frame == f and np.allclose(k.a, a) and np.allclose(k.b, b) for k in links):
                continue
            links.append(DrawnLink(f, fr.joint.type, a, b))

    for i, ref in enumerate(p.refs):
        Vc = V[ref.config]
        if Vc is None:
            continue
        ci = ref.config
        ob = p.obs.configurations[ci].observations[ref.index]
        cam, tgt = s.camera(ref.camera), s.target(ref.target)
        add_frame("camera", cam.name, cam.frame, Vc @ poses.world_T(cam.frame, ci), i, ci)
        Tt = Vc @ poses.world_T(tgt.frame, ci)
        pts = ob.target_points @ Tt[:3, :3].T + Tt[:3, 3]
        add_frame("target", tgt.name, tgt.frame, Tt @ _translate(ob.target_points[0]), i, ci, pts)
        add_links(cam.frame, ci, Vc)
        add_links(tgt.frame, ci, Vc)
    scene = FrameScene(view, reference, s.unit, frames, links, 1.0, notes)
    lo, hi = scene.bounds()
    ext = float(np.linalg.norm(hi - lo))
    scene.extent = ext if ext > 0 else 1.0
    return scene


def _same(A: np.ndarray, B: np.ndarray) -> bool:
    scale = 1.0 + max(float(np.max(np.abs(A[:3, 3]))), float(np.max(np.abs(B[:3, 3]))))
    return bool(np.allclose(A[:3, :3], B[:3, :3], atol=1e-9)
                and np.allclose(A[:3, 3], B[:3, 3], atol=1e-9 * scale))


def fit_sphere(P: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares sphere through points ``P`` (K, 3): ``(centre, radius, RMS distance of
    the points from it)`` (the algebraic fit |p|^2 = 2 c.p + (r^2 - |c|^2))."""
    P = np.asarray(P, dtype=float)
    A = np.c_[2 * P, np.ones(len(P))]
    x = np.linalg.lstsq(A, np.sum(P**2, axis=1), rcond=None)[0]
    c = x[:3]
    r = math.sqrt(max(float(x[3] + c @ c), 0.0))
    d = np.linalg.norm(P - c, axis=1) - r
    return c, r, float(np.sqrt(np.mean(d**2)))


# ---------------------------------------------------------------------- reprojections
@dataclass
class ReprojImage:
    """One observation on its image."""

    index: int
    camera: str
    target: str
    image: str  # the name in observations.json ("" if none)
    path: Path | None  # the image file found, or None (drawn on a blank frame)
    size: tuple[int, int]  # (W, H) px
    observed: np.ndarray  # (N, 2) px
    predicted: np.ndarray  # (N, 2) px, at the optimum
    others: list[tuple[str, np.ndarray]] = field(default_factory=list)  # (camera, uv) inside


@dataclass
class ReprojFigure:
    """One configuration: all its images."""

    config: int
    configuration: str
    images: list[ReprojImage]


def find_image(name: str, image_dirs: list[Path]) -> Path | None:
    """The first ``DIR / name`` that is a file, for DIR in ``image_dirs`` (detect names
    images relative to its IMAGES_DIR, ``/``-separated)."""
    if not name:
        return None
    for d in image_dirs:
        cand = Path(d) / name
        if cand.is_file():
            return cand
    return None


def reprojection_data(result, image_dirs: list[Path] | None = None) -> list[ReprojFigure]:
    """Per configuration with observations: every image's observed corners, their
    reprojections at the optimum, and the other cameras of the rig that project inside it."""
    p = result.problem
    s = result.setup
    dirs = [Path(d) for d in (image_dirs or [])]
    poses = _Poses(result)
    res = observation_residuals(p, result.values)
    figs: dict[int, ReprojFigure] = {}
    for i, ref in enumerate(p.refs):
        cfg = p.obs.configurations[ref.config]
        ob = cfg.observations[ref.index]
        cam = s.camera(ref.camera)
        W, H = (int(v) for v in cam.image_size)
        obs_uv = np.asarray(ob.image_points, dtype=float)
        others = []
        T_cam = poses.world_T(cam.frame, ref.config)
        K = np.asarray(result.values[p.key("intrinsics", cam.group)], dtype=float)
        model = get_model(cam.model)
        for other in s.cameras:
            if other.name == cam.name:
                continue
            To = poses.defined(other.frame, ref.config)
            if To is None:
                continue
            pc = (inv_T(T_cam) @ To)[:3, 3]
            if not pc[2] > 1e-9 * (1.0 + np.linalg.norm(pc)):
                continue  # behind the camera
            uv, _, _ = model.project(K, pc[None, :], want_jac=False)
            u, v = (float(x) for x in np.asarray(uv).reshape(2))
            if -0.5 <= u <= W - 0.5 and -0.5 <= v <= H - 0.5:
                others.append((other.name, np.array([u, v])))
        img = ReprojImage(i, ref.camera, ref.target, ob.image, find_image(ob.image, dirs),
                          (W, H), obs_uv, obs_uv + res[i], others)
        figs.setdefault(ref.config, ReprojFigure(ref.config, cfg.id, [])).images.append(img)
    return [figs[k] for k in sorted(figs)]


__all__ = [
    "PANELS", "Cloud", "CloudPanel", "DrawnFrame", "DrawnLink", "FrameScene", "ObsRow",
    "ReprojFigure", "ReprojImage", "cloud_panel", "convex_hull", "find_image", "fit_sphere",
    "fmt_rms", "frame_scene", "loocv_mismatch", "loocv_panel_from_dict",
    "loocv_panel_from_result", "missing_loocv_panel", "observation_residuals",
    "observation_table", "optimum_panel", "reference_camera", "reprojection_data",
    "start_panel",
]

"""sim layer: synthetic versions of the seven rigs of Caliber (Liu, Marschner, Snavely; IJCV 2016).

Each rig has the tree shape and roughly the counts of the paper's experiment (the Caliber
notes, section 1.5, and the real datasets' SETUP.md files). A rig
is returned as three plain dicts: ``setup`` and ``observations`` in the layout of
FORMATS.md, and ``truth`` (format ``slrigid-truth/1``) with the intrinsics and every
fixed, rigid and casual ``parent_T_child`` used to render the image points.

Conventions (docs/conventions.md): ``a_T_b`` maps frame-b coordinates to frame a; cameras
look down +z with x right and y down; pixel (0, 0) is the centre of the top-left pixel.
A board's points lie in its z = 0 plane, with the origin at a corner; its *front* is its
-z side (a camera facing the front has ``camera_T_board`` with a rotation near identity).

Guarantees, for every observation: all corners are in front of the camera, at least
``MARGIN_PX + GUARD_PX`` pixels inside the image before noise (so at least ``MARGIN_PX``
after noise of up to ~0.4 px), within the monotonic part of the lens distortion; the
board is seen from its front, at most ``MAX_TILT_DEG`` from square on; and two boards in
one image do not overlap. Randomness comes from one ``numpy.random.default_rng(seed)``,
drawn in a fixed order (intrinsics, geometry, hints, then noise), so the same seed gives
the same geometry and hints whatever ``noise_px`` is.
"""

from __future__ import annotations

import inspect
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from ..errors import ConfigError, InputError
from ..geometry import inv_T, make_T, rot_axis_angle
from ..io import readers
from ..io.atomic import check_outputs, text_output, write_outputs
from .handeye import HANDEYE_RIGS, make_handeye
from .scene import look_rot, pose_dict, rand_rot, unit

RIGS: tuple[str, ...] = (
    "stereo_pair",
    "spherical_gantry",
    "stereo_tablet",
    "two_arm_gantry",
    "facing_devices",
    "adhoc_cluster",
    "ladybug",
)

MARGIN_PX = 10.0  #: corners are at least this far inside the image (after noise)
GUARD_PX = 2.0  #: extra distance kept before noise is added
MAX_TILT_DEG = 45.0  #: largest angle between a board's normal and the line to the camera
TRUTH_FORMAT = "slrigid-truth/1"
_RIG_ATTEMPTS = 50  # re-draws of a rig's constant geometry
_FILES = ("setup.yaml", "observations.json", "truth.json")

Pose = np.ndarray  # 4x4 homogeneous matrix


# ----------------------------------------------------------------------------- geometry


def _rot(axis, deg: float) -> np.ndarray:
    return rot_axis_angle(unit(axis), math.radians(deg))


def _look_at(eye, target, down=(0.0, 1.0, 0.0)) -> Pose:
    """``world_T_camera`` of a camera at ``eye`` looking at ``target``."""
    eye = np.asarray(eye, dtype=float)
    return make_T(look_rot(np.asarray(target, dtype=float) - eye, down), eye)


def _jitter(rng: np.random.Generator, T: Pose, deg: float, dist: float) -> Pose:
    """``T`` with a random rotation of ``deg`` and a N(0, dist) translation per axis."""
    return make_T(T[:3, :3] @ rand_rot(rng, deg), T[:3, 3] + rng.normal(0.0, dist, 3))


def _rot_angle_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


@dataclass(frozen=True)
class _Board:
    """A planar grid of ``cols x rows`` corners, ``square`` apart, in its z = 0 plane."""

    cols: int
    rows: int
    square: float

    @property
    def points(self) -> np.ndarray:
        j, i = np.mgrid[0 : self.rows, 0 : self.cols]
        xy = np.column_stack([i.ravel(), j.ravel()]) * self.square
        return np.column_stack([xy, np.zeros(len(xy))])

    @property
    def centre(self) -> np.ndarray:
        return np.array([(self.cols - 1) * self.square / 2, (self.rows - 1) * self.square / 2, 0.0])


def _facing_pose(board: _Board, centre, normal, down, rng, tilt=0.0, roll=0.0) -> Pose:
    """``parent_T_board``: grid centre at ``centre``, front normal ``normal`` tilted by ``tilt``
    deg about a random in-plane axis, board y near ``down`` then rolled by ``roll`` deg."""
    n = unit(normal)
    n = rand_rot(rng, tilt, perp_to=n) @ n
    R = look_rot(-n, down) @ _rot([0, 0, 1], roll)
    return make_T(R, np.asarray(centre, dtype=float) - R @ board.centre)


def _board_in_view(rng, board, world_T_cam, intr, size, dist, spread, tilt, roll=25.0,
                   face=None) -> Pose:
    """``world_T_board`` of a board in a camera's view: its centre at a random distance in
    ``dist`` and at a random image offset (fractions ``spread`` of the half image), facing
    the point ``face`` (default: the camera), tilted from that by a random angle in ``tilt``
    [deg] about a random axis and rolled by up to ``roll`` deg."""
    du, dv = (rng.uniform(-s, s) for s in spread)
    ray = unit([du * size[0] / 2 / intr["fx"], dv * size[1] / 2 / intr["fy"], 1.0])
    R, eye = world_T_cam[:3, :3], world_T_cam[:3, 3]
    centre = eye + rng.uniform(*dist) * (R @ ray)
    face = eye if face is None else np.asarray(face, dtype=float)
    return _facing_pose(board, centre, face - centre, R[:, 1], rng, rng.uniform(*tilt),
                        rng.uniform(-roll, roll))


# ----------------------------------------------------------------------------- cameras
@dataclass(frozen=True)
class _Cam:
    """A camera; its frame has its name."""

    name: str
    size: tuple[int, int]
    fix: tuple[str, ...] = ("s", "p1", "p2")
    group: str | None = None

    @property
    def key(self) -> str:
        return self.group or self.name


def _lens(rng, size, f, k1=(-0.3, -0.1), k2=(0.0, 0.1), tangential=0.0) -> dict[str, float]:
    """Cal3DS2 intrinsics near focal length ``f`` [px] and the image centre; s = 0."""
    w, h = size
    fx = f * rng.uniform(0.97, 1.03)
    p = rng.normal(0.0, tangential, 2) if tangential else np.zeros(2)
    return {"fx": fx, "fy": fx * rng.uniform(0.995, 1.005), "s": 0.0,
            "cx": (w - 1) / 2 + rng.normal(0.0, 0.01 * w),
            "cy": (h - 1) / 2 + rng.normal(0.0, 0.01 * h),
            "k1": rng.uniform(*k1), "k2": rng.uniform(*k2), "p1": float(p[0]), "p2": float(p[1])}


def _project(intr: dict, cam_T_tgt: Pose, pts: np.ndarray) -> np.ndarray:
    """Pixels of target points (N, 3) with ``cv2.projectPoints`` (Cal3DS2 with s = 0)."""
    K = np.array([[intr["fx"], intr["s"], intr["cx"]], [0.0, intr["fy"], intr["cy"]], [0, 0, 1]])
    dist = np.array([intr["k1"], intr["k2"], intr["p1"], intr["p2"]])
    rvec, _ = cv2.Rodrigues(cam_T_tgt[:3, :3])
    uv, _ = cv2.projectPoints(pts, rvec, cam_T_tgt[:3, 3].copy(), K, dist)
    return uv.reshape(-1, 2)


def _sees(cam: _Cam, intr: dict, cam_T_tgt: Pose, board: _Board) -> np.ndarray | None:
    """The board's pixels if the camera sees all of it properly (module docstring), else None."""
    p = (cam_T_tgt[:3, :3] @ board.points.T).T + cam_T_tgt[:3, 3]
    if p[:, 2].min() <= 0:
        return None
    c = cam_T_tgt[:3, :3] @ board.centre + cam_T_tgt[:3, 3]
    if -cam_T_tgt[:3, 2] @ -c < math.cos(math.radians(MAX_TILT_DEG)) * np.linalg.norm(c):
        return None
    r2 = (p[:, 0] ** 2 + p[:, 1] ** 2) / p[:, 2] ** 2
    if np.any(1 + 3 * intr["k1"] * r2 + 5 * intr["k2"] * r2**2 < 0.2):
        return None
    uv = _project(intr, cam_T_tgt, board.points)
    m = MARGIN_PX + GUARD_PX
    w, h = cam.size
    ok = (uv[:, 0] >= m) & (uv[:, 0] <= w - 1 - m) & (uv[:, 1] >= m) & (uv[:, 1] <= h - 1 - m)
    return uv if ok.all() else None


def _overlap(a: np.ndarray, b: np.ndarray, gap: float = MARGIN_PX) -> bool:
    """True if the bounding boxes of two point sets come closer than ``gap`` pixels."""
    return bool(np.all(a.min(0) - gap < b.max(0)) and np.all(b.min(0) - gap < a.max(0)))


# ----------------------------------------------------------------------------- rig model
def _frame(name: str, parent: str, joint) -> dict:
    return {"name": name, "parent": parent, "joint": joint}


def _revolute(axis) -> dict:
    return {"type": "revolute", "axis": list(axis), "angle": "measured"}


def _joint_type(frame: dict) -> str:
    j = frame["joint"]
    return j if isinstance(j, str) else j["type"]


@dataclass
class _Rig:
    """What a builder returns: the setup, and samplers of the truth.

    ``static(rng)`` returns ``parent_T_child`` of every fixed and rigid frame (keys starting
    with ``_`` are private design data); ``config(rng, k, static)`` returns, for
    configuration ``k``, the casual frames' ``parent_T_child`` and the measured angles [deg].
    ``views[k]`` lists the (camera, target) observations of configuration ``k``.
    """

    name: str
    unit: str
    frames: list[dict]
    cameras: list[_Cam]
    boards: dict[str, _Board]
    intrinsics: dict[str, dict[str, float]]
    views: list[list[tuple[str, str]]]
    static: Callable[[np.random.Generator], dict[str, Pose]]
    config: Callable[[np.random.Generator, int, dict], tuple[dict[str, Pose], dict[str, float]]]
    variants: dict = field(default_factory=dict)
    retries: int = 300  # draws per configuration (1 when `config` is deterministic)
    check: Callable[[dict, list], bool] | None = None  # whole-rig acceptance test

    def camera(self, name: str) -> _Cam:
        return next(c for c in self.cameras if c.name == name)


def _world_poses(rig: _Rig, static: dict, casual: dict, measured: dict) -> dict[str, Pose]:
    T = {"world": np.eye(4)}
    for f in rig.frames:  # parents come first
        kind = _joint_type(f)
        if kind == "revolute":
            edge = make_T(_rot(f["joint"]["axis"], measured[f["name"]]), np.zeros(3))
        else:
            edge = casual[f["name"]] if kind == "casual" else static[f["name"]]
        T[f["name"]] = T[f["parent"]] @ edge
    return T


def _render(rig: _Rig, k: int, poses: dict) -> list[np.ndarray] | None:
    """Noise-free pixels of configuration ``k``'s observations, or None if one is not seen."""
    out: list[np.ndarray] = []
    for cam, tgt in rig.views[k]:
        c = rig.camera(cam)
        uv = _sees(c, rig.intrinsics[c.key], inv_T(poses[cam]) @ poses[tgt], rig.boards[tgt])
        if uv is None:
            return None
        earlier = zip(rig.views[k], out, strict=False)
        if any(cam == cam2 and _overlap(uv, uv2) for (cam2, _), uv2 in earlier):
            return None
        out.append(uv)
    return out


def _realise(rig: _Rig, rng: np.random.Generator):
    """Draw the truth until every observation is seen; returns (static, [(casual, measured,
    world poses, pixels)] per configuration)."""
    for _ in range(_RIG_ATTEMPTS):
        static, states = rig.static(rng), []
        for k in range(len(rig.views)):
            for _ in range(rig.retries):
                casual, measured = rig.config(rng, k, static)
                poses = _world_poses(rig, static, casual, measured)
                uv = _render(rig, k, poses)
                if uv is not None:
                    states.append((casual, measured, poses, uv))
                    break
            else:
                break
        else:
            if rig.check is None or rig.check(static, states):
                return static, states
    raise InputError(f"synth: could not place every target of rig {rig.name!r} in view "
                     f"({_RIG_ATTEMPTS} attempts); are the options too far from the defaults?")


# ----------------------------------------------------------------------------- rigs
def _stereo_mount(rng, baseline: float, converge: float) -> Pose:
    """``camera1_T_camera2``: camera2 ``baseline`` to the right, toed in toward a point
    ``converge`` ahead of camera1, with a 1 deg / 1 % random misalignment."""
    T = _look_at([baseline, 0.0, 0.0], [0.0, 0.0, converge])
    return _jitter(rng, T, 1.0, 0.01 * baseline)


def _ring_pose(yaw_deg: float, radius: float) -> Pose:
    """Turned by ``yaw_deg`` about y (down) and moved ``radius`` out along the turned z axis."""
    R = _rot([0, 1, 0], yaw_deg)
    return make_T(R, R @ [0.0, 0.0, radius])


def _stereo_pair(rng, *, baseline: float = 12.0) -> _Rig:
    """Two 1280x960 cameras (25 mm and 12.5 mm lenses), a monitor board in 12 places [inch]."""
    board, size = _Board(8, 8, 0.925984252), (1280, 960)
    intr = {"camera1": _lens(rng, size, 7000.0), "camera2": _lens(rng, size, 3500.0)}
    n = 12

    def static(rng):
        return {"camera1": np.eye(4), "camera2": _stereo_mount(rng, baseline, 114.0)}

    def config(rng, k, static):
        return {"board": _board_in_view(rng, board, np.eye(4), intr["camera1"], size,
                                        (100.0, 130.0), (0.15, 0.15), (10.0, 35.0))}, {}

    return _Rig("stereo_pair", "inch",
                [_frame("camera1", "world", "fixed"), _frame("camera2", "world", "rigid"),
                 _frame("board", "world", "casual")],
                [_Cam("camera1", size), _Cam("camera2", size)], {"board": board}, intr,
                [[("camera1", "board"), ("camera2", "board")]] * n, static, config)


def _arm_truth(rng, tilt_deg: float, offset: float, exact: bool) -> Pose:
    """A gantry arm's ``parent_T_arm``: identity if ``exact``, else tilted by ``tilt_deg``
    about a random axis and offset by ``offset`` in a random direction."""
    if exact:
        return np.eye(4)
    return make_T(rand_rot(rng, tilt_deg), offset * unit(rng.standard_normal(3)))


def _gantry_camera(rng, dist: float) -> Pose:
    """``arm_rotation_T_camera``: ``dist`` out along +z, looking back at the gantry centre."""
    return _jitter(rng, _look_at([0.0, 0.0, dist], np.zeros(3)), 0.3, 1.0)


def _check_variant(variant, known: tuple[str, ...]):
    if variant is not None and variant not in known:
        raise InputError(f"synth: variant={variant!r} is not one of {', '.join(known)} (or None)")


def _spherical_gantry(rng, *, arm_tilt_deg: float = 1.0, arm_offset: float = 3.0,
                      variant: str | None = None) -> _Rig:
    """One 4770x3177 camera on a two-axis gantry around a fixed board [mm].

    ``arm`` (the arm axis in the base frame) is tilted by ``arm_tilt_deg`` and offset by
    ``arm_offset`` mm; ``variant="perpendicular"`` makes it exactly the identity.
    """
    _check_variant(variant, ("perpendicular",))
    board, size = _Board(8, 6, 9.0), (4770, 3177)
    intr = {"camera": _lens(rng, size, 13000.0)}
    table = [(b, a) for b in range(0, 360, 60) for a in (-35, -15, 15, 35)]

    def static(rng):
        return {"arm": _arm_truth(rng, arm_tilt_deg, arm_offset, variant == "perpendicular"),
                "camera": _gantry_camera(rng, 520.0),
                "board": _facing_pose(board, rng.normal(0.0, 3.0, 3), [0, 0, 1], [0, 1, 0], rng,
                                      3.0, rng.uniform(0, 360))}

    def config(rng, k, static):
        return {}, {"base_rotation": float(table[k][0]), "arm_rotation": float(table[k][1])}

    frames = [_frame("base_rotation", "world", _revolute([0, 0, 1])),
              _frame("arm", "base_rotation", "rigid"),
              _frame("arm_rotation", "arm", _revolute([1, 0, 0])),
              _frame("camera", "arm_rotation", "rigid"), _frame("board", "world", "rigid")]
    return _Rig("spherical_gantry", "mm", frames, [_Cam("camera", size)], {"board": board}, intr,
                [[("camera", "board")]] * len(table), static, config,
                variants={"perpendicular": {"arm": "fixed"}}, retries=1)


def _stereo_tablet(rng, *, baseline: float = 12.0) -> _Rig:
    """A stereo pair (1280x960), a monitor board, and a tablet showing a board on its screen
    whose rear camera (960x720) sees the monitor; 8 placements of monitor and tablet [inch]."""
    monitor, screen = _Board(8, 8, 0.925984252), _Board(8, 6, 0.8)
    size, tsize = (1280, 960), (960, 720)
    intr = {"camera1": _lens(rng, size, 1600.0), "camera2": _lens(rng, size, 1700.0),
            "tablet_camera": _lens(rng, tsize, 800.0)}
    views = [("camera1", "board"), ("camera2", "board"), ("camera1", "tablet_board"),
             ("camera2", "tablet_board"), ("tablet_camera", "board")]

    def static(rng):
        rear = make_T(np.eye(3), screen.centre + [1.2, -2.6, 0.3])  # top edge, behind the screen
        return {"camera1": np.eye(4), "camera2": _stereo_mount(rng, baseline, 60.0),
                "tablet_camera": _jitter(rng, rear, 1.0, 0.05)}

    def config(rng, k, static):  # the monitor above, the tablet below, where the views overlap
        mid = np.array([baseline / 2, 0.0, 0.0])
        m_centre = np.array([rng.uniform(-3, 3), rng.uniform(-6, -3), rng.uniform(55, 70)])
        board = _facing_pose(monitor, m_centre, mid - m_centre, [0, 1, 0], rng,
                             rng.uniform(10.0, 30.0), rng.uniform(-20, 20))
        t_centre = np.array([rng.uniform(1, 6), rng.uniform(2.5, 4.5), rng.uniform(20, 30)])
        tablet = _facing_pose(screen, t_centre, t_centre - m_centre, [0, 1, 0], rng,
                              rng.uniform(0.0, 8.0), rng.uniform(-20, 20))
        return {"board": board, "tablet_board": tablet}, {}

    frames = [_frame("camera1", "world", "fixed"), _frame("camera2", "world", "rigid"),
              _frame("board", "world", "casual"), _frame("tablet_board", "world", "casual"),
              _frame("tablet_camera", "tablet_board", "rigid")]
    cams = [_Cam("camera1", size), _Cam("camera2", size), _Cam("tablet_camera", tsize)]
    return _Rig("stereo_tablet", "inch", frames, cams, {"board": monitor, "tablet_board": screen},
                intr, [views] * 8, static, config)


#: (base, arm, arm2) angles [deg] and the boards seen (m: mobile, f: fixed), 43 gantry poses.
_TWO_ARM_TABLE = (
    (10, -60, 35, "m"), (10, -60, 48, "m"), (10, -60, 85, "m"), (10, -45, 20, "m"),
    (10, -45, 33, "m"), (10, -45, 70, "m"), (10, -30, 5, "mf"), (10, -30, 18, "mf"),
    (10, -30, 55, "mf"), (10, -15, 0, "mf"), (10, -15, 35, "mf"),
    (345, 60, -35, "m"), (345, 60, -48, "m"), (345, 60, -85, "m"), (345, 45, -20, "m"),
    (345, 45, -33, "m"), (345, 45, -70, "m"), (345, 30, -5, "mf"), (345, 30, -18, "mf"),
    (345, 30, -55, "mf"), (345, 15, 0, "mf"), (345, 15, -35, "mf"),
    (300, 15, -25, "mf"), (300, 30, -15, "mf"), (300, -15, 10, "mf"), (300, 15, -30, "m"),
    (300, 15, 15, "m"), (300, 30, -35, "m"), (300, 30, 5, "m"),
    (55, -15, 25, "mf"), (55, 15, -10, "mf"), (55, -30, 20, "mf"), (55, -40, 25, "m"),
    (55, -40, 10, "m"), (55, -30, 0, "m"), (55, -30, 40, "m"), (55, -15, -10, "m"),
    (55, -15, 30, "m"), (55, 15, 10, "m"),
    (90, 30, 90, "f"), (90, 15, 90, "f"), (90, -15, 90, "f"), (90, -30, 90, "f"),
)


def _two_arm_gantry(rng, *, arm_tilt_deg: float = 1.0, arm_offset: float = 3.0,
                    arm2_tilt_deg: float = 1.0, arm2_offset: float = 3.0,
                    variant: str | None = None) -> _Rig:
    """A 1300x1030 camera on the gantry's first arm; a second arm (about -x) carries the
    mobile board near the centre; a fixed board lies beside it [mm].

    ``arm`` and ``arm2`` are tilted / offset by the given amounts; ``variant`` =
    ``"perpendicular"`` makes ``arm`` the identity, ``"perpendicular_both"`` both.
    """
    _check_variant(variant, ("perpendicular", "perpendicular_both"))
    mobile, fixed, size = _Board(7, 7, 18.0), _Board(7, 7, 18.0), (1300, 1030)
    intr = {"camera": _lens(rng, size, 1360.0, k2=(0.05, 0.2))}
    names = {"m": "mobile_board", "f": "fixed_board"}
    views = [[("camera", names[c]) for c in row[3]] for row in _TWO_ARM_TABLE]

    def static(rng):
        up, y = [0, 0, 1], [0, 1, 0]  # both boards face up; the mobile one is on arm 2's axis
        return {"arm": _arm_truth(rng, arm_tilt_deg, arm_offset, variant is not None),
                "camera": _gantry_camera(rng, 800.0),
                "fixed_board": _facing_pose(fixed, [130.0, 0, -30.0] + rng.normal(0, 5.0, 3), up,
                                            y, rng, 5.0, rng.uniform(0, 360)),
                "arm2": _arm_truth(rng, arm2_tilt_deg, arm2_offset,
                                   variant == "perpendicular_both"),
                "mobile_board": _facing_pose(mobile, [-120.0, 0, 0] + rng.normal(0, 3.0, 3), up,
                                             y, rng, 3.0, rng.uniform(0, 360))}

    def config(rng, k, static):
        b, a, a2, _ = _TWO_ARM_TABLE[k]
        return {}, {"base_rotation": float(b), "arm_rotation": float(a),
                    "arm2_rotation": float(a2)}

    frames = [_frame("base_rotation", "world", _revolute([0, 0, 1])),
              _frame("arm", "base_rotation", "rigid"),
              _frame("arm_rotation", "arm", _revolute([1, 0, 0])),
              _frame("camera", "arm_rotation", "rigid"), _frame("fixed_board", "world", "rigid"),
              _frame("arm2", "world", "rigid"),
              _frame("arm2_rotation", "arm2", _revolute([-1, 0, 0])),
              _frame("mobile_board", "arm2_rotation", "rigid")]
    variants = {"perpendicular": {"arm": "fixed"},
                "perpendicular_both": {"arm": "fixed", "arm2": "fixed"}}
    return _Rig("two_arm_gantry", "mm", frames, [_Cam("camera", size)],
                {"fixed_board": fixed, "mobile_board": mobile}, intr, views, static, config,
                variants=variants, retries=1)


def _screen_camera(rng, board: _Board) -> Pose:
    """``board_T_camera`` of a phone's front camera: above the screen, looking out of it."""
    eye = board.centre + [0.0, -board.centre[1] - 0.9, -0.1]
    return _jitter(rng, make_T(np.diag([-1.0, 1.0, -1.0]), eye), 1.5, 0.05)


def _facing_devices(rng) -> _Rig:
    """Two phones (640x480 cameras) facing each other, each showing a board; phone 2 is held
    in 13 places in front of phone 1 [inch]."""
    board1, board2, size = _Board(8, 8, 0.590551181), _Board(8, 8, 0.543307087), (640, 480)
    intr = {"camera1": _lens(rng, size, 630.0), "camera2": _lens(rng, size, 690.0)}

    def static(rng):
        return {"board1": np.eye(4), "camera1": _screen_camera(rng, board1),
                "camera2": _screen_camera(rng, board2)}

    def config(rng, k, static):  # phone 2 faces the point its camera must see: board1's centre
        face = board1.centre + [0.0, board2.centre[1] - static["camera2"][1, 3], 0.0]
        return {"board2": _board_in_view(rng, board2, static["camera1"], intr["camera1"], size,
                                         (12.0, 22.0), (0.45, 0.4), (5.0, 20.0), face=face)}, {}

    frames = [_frame("board1", "world", "fixed"), _frame("camera1", "board1", "rigid"),
              _frame("board2", "world", "casual"), _frame("camera2", "board2", "rigid")]
    return _Rig("facing_devices", "inch", frames, [_Cam("camera1", size), _Cam("camera2", size)],
                {"board1": board1, "board2": board2}, intr,
                [[("camera1", "board2"), ("camera2", "board1")]] * 13, static, config)


def _min_pairwise_rotation_deg(poses: list[Pose]) -> float:
    return min(_rot_angle_deg(a[:3, :3].T @ b[:3, :3])
               for i, a in enumerate(poses) for b in poses[i + 1 :])


def _adhoc_cluster(rng, *, rotation_deg: float = 12.5) -> _Rig:
    """Four cameras (two 1280x960, two DSLR) bolted together, looking in four directions at
    four boards on the walls; the cluster is moved 6 times, turning ``rotation_deg`` about
    each of +-x, +-y, +-z (in random order) from its home pose [mm]."""
    sizes = {"camera1": (1280, 960), "camera2": (1280, 960), "camera3": (4752, 3168),
             "camera4": (4272, 2848)}
    focal = {"camera1": 1100.0, "camera2": 1150.0, "camera3": 3400.0, "camera4": 3000.0}
    intr = {c: _lens(rng, sizes[c], focal[c]) for c in sizes}
    boards = {"board1": _Board(8, 8, 40.0), "board2": _Board(8, 8, 40.0),
              "board3": _Board(10, 7, 35.0), "board4": _Board(10, 7, 35.0)}
    axes = np.vstack([np.eye(3), -np.eye(3)])[rng.permutation(6)]

    def static(rng):
        home = {}  # cluster_T_camera and room_T_board, with the cluster at home (= room)
        for i, c in enumerate(sizes):
            home[c] = _jitter(rng, _ring_pose(90.0 * i, 60.0), 4.0, 5.0)
            b = f"board{i + 1}"
            home[b] = _board_in_view(rng, boards[b], home[c], intr[c], sizes[c], (1500.0, 2000.0),
                                     (0.05, 0.05), (15.0, 25.0))
        board1_T_room = inv_T(home["board1"])
        out = {"board1": np.eye(4), "_board1_T_room": board1_T_room,
               "_cluster_T_camera1": home["camera1"]}
        for i in (2, 3, 4):
            out[f"board{i}"] = board1_T_room @ home[f"board{i}"]
            out[f"camera{i}"] = inv_T(home["camera1"]) @ home[f"camera{i}"]
        return out

    def config(rng, k, static):
        R = _rot(axes[k], rotation_deg) @ rand_rot(rng, rng.uniform(0.0, 1.0))
        room_T_cluster = make_T(R, rng.normal(0.0, 40.0, 3))
        world_T_camera1 = static["_board1_T_room"] @ room_T_cluster @ static["_cluster_T_camera1"]
        return {"camera1": world_T_camera1}, {}

    def check(static, states):
        return _min_pairwise_rotation_deg([s[2]["camera1"] for s in states]) >= 15.0

    frames = [_frame("board1", "world", "fixed"), _frame("camera1", "world", "casual")]
    frames += [_frame(f"board{i}", "board1", "rigid") for i in (2, 3, 4)]
    frames += [_frame(f"camera{i}", "camera1", "rigid") for i in (2, 3, 4)]
    views = [[(f"camera{i}", f"board{i}") for i in (1, 2, 3, 4)]] * 6
    return _Rig("adhoc_cluster", "mm", frames, [_Cam(c, s) for c, s in sizes.items()], boards,
                intr, views, static, config, retries=100, check=check)


def _ladybug(rng) -> _Rig:
    """Five 808x616 cameras in a ring (72 deg apart, looking out, shared intrinsics) inside a
    ring of five boards rigid to each other; the board ring is moved 13 times, turned by one
    board (72 deg) for the last 6 [mm]."""
    size, board = (808, 616), _Board(4, 6, 35.0)
    intr = {"ladybug": _lens(rng, size, 375.0, (-0.28, -0.24), (0.08, 0.12), tangential=3e-4)}
    names = [f"camera{i}" for i in range(1, 6)]

    def static(rng):
        ring = [_jitter(rng, _ring_pose(72.0 * i, 40.0), 0.5, 0.5) for i in range(5)]
        rig = []  # ring_T_board with the boards at home: 950 mm out, facing the centre
        for i in range(5):
            at = _ring_pose(72.0 * i, 950.0) @ [0, rng.uniform(-80, 80), 0, 1]
            rig.append(_facing_pose(board, at[:3] + rng.normal(0, 20.0, 3), -at[:3] * [1, 0, 1],
                                    [0, 1, 0], rng, rng.uniform(15.0, 30.0), rng.uniform(-90, 90)))
        out = {"camera1": np.eye(4), "_camera1_T_ring": inv_T(ring[0]), "_ring_T_board1": rig[0]}
        for i in range(1, 5):
            out[names[i]] = inv_T(ring[0]) @ ring[i]
            out[f"board{i + 1}"] = inv_T(rig[0]) @ rig[i]
        return out

    def config(rng, k, static):
        turn = 72.0 if k >= 7 else 0.0
        R = _rot([0, 1, 0], turn + rng.uniform(-10, 10)) @ rand_rot(rng, rng.uniform(0, 8))
        moved = make_T(R, rng.normal(0.0, 50.0, 3))
        return {"board1": static["_camera1_T_ring"] @ moved @ static["_ring_T_board1"]}, {}

    frames = [_frame("camera1", "world", "fixed")]
    frames += [_frame(c, "world", "rigid") for c in names[1:]]
    frames += [_frame("board1", "world", "casual")]
    frames += [_frame(f"board{i}", "board1", "rigid") for i in range(2, 6)]
    views = [[(names[i], f"board{(i - (k >= 7)) % 5 + 1}") for i in range(5)] for k in range(13)]
    return _Rig("ladybug", "mm", frames, [_Cam(c, size, ("s",), "ladybug") for c in names],
                {f"board{i}": board for i in range(1, 6)}, intr, views, static, config)


_BUILDERS: dict[str, Callable[..., _Rig]] = {
    "stereo_pair": _stereo_pair,
    "spherical_gantry": _spherical_gantry,
    "stereo_tablet": _stereo_tablet,
    "two_arm_gantry": _two_arm_gantry,
    "facing_devices": _facing_devices,
    "adhoc_cluster": _adhoc_cluster,
    "ladybug": _ladybug,
}


# ----------------------------------------------------------------------------- output
def _initial_intrinsics(rng, p: dict) -> dict[str, float]:
    """The hint: truth focal lengths x (1 + N(0, 0.02)), centre + N(0, 5 px), no distortion."""
    return {"fx": p["fx"] * (1 + rng.normal(0, 0.02)), "fy": p["fy"] * (1 + rng.normal(0, 0.02)),
            "cx": p["cx"] + rng.normal(0, 5.0), "cy": p["cy"] + rng.normal(0, 5.0),
            "s": 0.0, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0}


def _initial_pose(rng, T: Pose) -> dict:
    """``T`` turned by 1 deg about a random axis and moved by 1 % of its distance."""
    R = rand_rot(rng, 1.0) @ T[:3, :3]
    t = T[:3, 3] + 0.01 * np.linalg.norm(T[:3, 3]) * unit(rng.standard_normal(3))
    return pose_dict(make_T(R, t))


def _setup_dict(rig: _Rig) -> dict:
    cams = []
    for c in rig.cameras:
        d = {"name": c.name, "frame": c.name, "image_size": list(c.size), "model": "Cal3DS2",
             "fix": list(c.fix)}
        if c.group:
            d["intrinsics"] = c.group
        cams.append(d)
    setup: dict[str, Any] = {"format": "slrigid-setup/1", "name": rig.name, "unit": rig.unit,
                             "frames": [dict(f) for f in rig.frames], "cameras": cams,
                             "targets": [{"name": t, "frame": t} for t in rig.boards]}
    if rig.variants:
        setup["variants"] = rig.variants
    return setup


def _check_args(name: str, seed, noise_px, options: dict) -> Callable[..., _Rig]:
    if name not in _BUILDERS:
        raise InputError(f"synth: unknown rig {name!r} (known: {', '.join(RIGS + HANDEYE_RIGS)})")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"synth: seed must be a non-negative integer, got {seed!r}")
    if isinstance(noise_px, bool) or not isinstance(noise_px, (int, float)) or not (
        math.isfinite(noise_px) and noise_px >= 0
    ):
        raise InputError(f"synth: noise_px must be a finite number >= 0, got {noise_px!r}")
    builder = _BUILDERS[name]
    params = {k: p.default for k, p in inspect.signature(builder).parameters.items() if k != "rng"}
    bad = sorted(set(options) - set(params))
    if bad:
        raise InputError(f"synth: rig {name!r} has no option {', '.join(bad)} "
                         f"(options: {', '.join(params) or 'none'})")
    for k, v in options.items():
        if isinstance(params[k], float) and (
            isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
        ):
            raise InputError(f"synth: option {k} must be a finite number, got {v!r}")
    return builder


def make_rig(name: str, *, seed: int = 0, noise_px: float = 0.0, **options: Any) -> dict:
    """A synthetic rig: ``{"setup", "observations", "truth"}`` as plain dicts.

    Parameters
    ----------
    name : str
        One of :data:`RIGS`, or of ``HANDEYE_RIGS`` (sim/handeye.py: robot pose noise options).
    seed : int
        Seed of ``numpy.random.default_rng``; the whole rig is a function of it.
    noise_px : float
        Standard deviation [px] of the i.i.d. Gaussian noise added to each image coordinate.
    **options
        Rig-specific keywords (e.g. ``arm_tilt_deg``, ``variant`` for the gantries).

    Raises
    ------
    InputError
        For an unknown rig or option, or a bad seed or noise.
    """
    if name in HANDEYE_RIGS:  # measured robot poses: sim/handeye.py
        return make_handeye(name, seed=seed, noise_px=noise_px, **options)
    builder = _check_args(name, seed, noise_px, options)
    rng = np.random.default_rng(seed)
    rig = builder(rng, **options)
    static, states = _realise(rig, rng)
    ids = [f"c{k:02d}" for k in range(len(states))]
    initial = {g: _initial_intrinsics(rng, p) for g, p in rig.intrinsics.items()}
    configs, scene = [], 0.0
    for k, (_, measured, poses, pixels) in enumerate(states):
        obs = []
        for (cam, tgt), uv in zip(rig.views[k], pixels, strict=True):
            cam_T_tgt = inv_T(poses[cam]) @ poses[tgt]
            board = rig.boards[tgt]
            centre = cam_T_tgt[:3, :3] @ board.centre + cam_T_tgt[:3, 3]
            scene = max(scene, float(np.linalg.norm(centre)))
            obs.append({"camera": cam, "target": tgt, "image": f"{cam}_{ids[k]}.png",
                        "image_points": uv, "target_points": board.points.tolist(),
                        "initial_pose": _initial_pose(rng, cam_T_tgt)})
        configs.append({"id": ids[k], "measured": dict(measured), "observations": obs})
    for cfg in configs:  # noise last: the geometry and hints do not depend on noise_px
        for ob in cfg["observations"]:
            uv = ob["image_points"]
            ob["image_points"] = (uv + noise_px * rng.standard_normal(uv.shape)).tolist()
    observations = {
        "format": "slrigid-observations/1",
        "cameras": {c.name: {"image_size": list(c.size), "initial": dict(initial[c.key])}
                    for c in rig.cameras},
        "configurations": configs,
    }
    frames = {}
    for f in rig.frames:
        kind = _joint_type(f)
        if kind == "casual":
            frames[f["name"]] = {"type": kind, "poses": {i: pose_dict(s[0][f["name"]])
                                                         for i, s in zip(ids, states, strict=True)}}
        elif kind in ("fixed", "rigid"):
            frames[f["name"]] = {"type": kind, "pose": pose_dict(static[f["name"]])}
    truth = {"format": TRUTH_FORMAT, "rig": name, "seed": int(seed), "noise_px": float(noise_px),
             "unit": rig.unit, "options": dict(options),
             "intrinsics": {g: dict(p) for g, p in rig.intrinsics.items()},
             "frames": frames, "scene_size": scene}
    return {"setup": _setup_dict(rig), "observations": observations, "truth": truth}


def _json_inline(x) -> bool:
    if isinstance(x, list):
        return all(not isinstance(v, dict) and _json_inline(v) for v in x)
    if isinstance(x, dict):
        return all(not isinstance(v, dict) and _json_inline(v) for v in x.values())
    return True


def _json_text(x, indent: int = 0) -> str:
    """JSON with one line per leaf container (like the real datasets' files)."""
    if _json_inline(x):
        return json.dumps(x)
    pad, inner = "  " * indent, "  " * (indent + 1)
    if isinstance(x, dict):
        items = [f"{inner}{json.dumps(k)}: {_json_text(v, indent + 1)}" for k, v in x.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    return "[\n" + ",\n".join(f"{inner}{_json_text(v, indent + 1)}" for v in x) + f"\n{pad}]"


def write_rig(name: str, outdir, *, seed: int = 0, noise_px: float = 0.0, overwrite: bool = False,
              **options: Any) -> Path:
    """Write ``setup.yaml``, ``observations.json`` and ``truth.json`` of :func:`make_rig`.

    The three files are written together or not at all (``io.atomic.write_outputs``), and
    the folder is made only then. Returns the folder. Raises :class:`InputError` if one
    of the files exists and ``overwrite`` is false (nothing is written then).
    """
    out = Path(outdir)
    if out.exists() and not out.is_dir():
        raise InputError(f"synth: {out} exists and is not a folder")
    existing = [f for f in _FILES if (out / f).exists() or (out / f).is_symlink()]
    if existing and not overwrite:
        raise InputError(f"synth: {out}: {', '.join(existing)} already exist(s); "
                         "pass overwrite=True (--force) to replace")
    check_outputs([out / f for f in _FILES], True)
    rig = make_rig(name, seed=seed, noise_px=noise_px, **options)
    header = f"# generated by `slrigid synth {name} --seed {seed} --noise {noise_px:g}`\n"
    if options:
        header += "# options: " + ", ".join(f"{k}={v!r}" for k, v in options.items()) + "\n"
    header += "# ground truth: truth.json in this folder\n"
    setup_text = header + yaml.safe_dump(rig["setup"], sort_keys=False, default_flow_style=None)
    obs_text = _json_text(rig["observations"]) + "\n"
    try:  # written only if slrigid's own readers take the files back (--noise 1e300 does not)
        sf, of = str(out / "setup.yaml"), str(out / "observations.json")
        setup = readers.setup_from_dict(readers._parse_yaml(setup_text, sf), sf)
        readers.observations_from_dict(readers._parse_json(obs_text, of), setup, of)
    except ConfigError as e:
        raise InputError(f"synth {name} --noise {noise_px:g}: nothing written: slrigid's own "
                         f"reader would refuse the generated files ({e})") from None
    write_outputs([
        text_output(out / "setup.yaml", setup_text),
        text_output(out / "observations.json", obs_text),
        text_output(out / "truth.json", _json_text(rig["truth"]) + "\n"),
    ], replace=overwrite)
    return out

"""sim layer: synthetic hand-eye rigs (a robot's wrist poses are measured, with noise).

Two rigs, in millimetres, one 1280x1024 Cal3DS2 camera and one 9x7-corner board (25 mm):

``handeye_static`` (eye-to-hand)
    the camera is fixed in the world (``world_T_camera`` rigid), the board is on the
    robot's wrist (``wrist_T_board`` rigid), ``world_T_wrist`` is measured;
``handeye_wrist`` (eye-in-hand)
    the camera is on the wrist (``wrist_T_camera`` rigid), the board is fixed in the world
    (``world_T_board`` rigid), ``world_T_wrist`` is measured.

The truth keeps the exact wrist poses; the observations' ``measured.wrist`` is the exact pose
with robot noise: ``R Exp(w)``, ``t + d`` with ``w ~ N(0, robot_noise_deg^2 I)`` (in the wrist
frame) and ``d ~ N(0, robot_noise^2 I)``: i.i.d. per component, as the setup's
``sigma_rotation_deg`` / ``sigma_translation`` describe it (FORMATS.md). The setup's base
joint is a plain (exact) ``measured``; its variants ``given`` (the true robot sigmas) and
``estimate`` (``estimate`` for both) say the robot noise. Randomness comes from one
``numpy.random.default_rng(seed)`` in a fixed order (intrinsics, geometry, hints, robot
noise, corner noise): the same seed gives the same geometry whatever the noise levels.
Each observation's corners are in front of the camera, at least ``MARGIN_PX`` inside the
image, the board seen from its front at most ``MAX_TILT_DEG`` from square on.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..errors import InputError
from ..factors.lens import get_model
from ..geometry import inv_T, make_T, rot_axis_angle, so3_exp
from .scene import look_rot, pose_dict, rand_rot, unit

HANDEYE_RIGS: tuple[str, ...] = ("handeye_static", "handeye_wrist")
TRUTH_FORMAT = "slrigid-truth/1"
MARGIN_PX = 10.0  #: corners at least this far inside the image, before noise
MAX_TILT_DEG = 45.0
_SIZE = (1280, 1024)
_COLS, _ROWS, _SQUARE = 9, 7, 25.0
_OPTIONS = {"robot_noise_deg": 0.05, "robot_noise": 0.3, "n_poses": 16}
_FIX = ["s", "p1", "p2"]


def board_points() -> np.ndarray:
    """The board's corners (N, 3) in its z = 0 plane, origin at a corner [mm]."""
    j, i = np.mgrid[0:_ROWS, 0:_COLS]
    xy = np.column_stack([i.ravel(), j.ravel()]) * _SQUARE
    return np.column_stack([xy, np.zeros(len(xy))])


_CENTRE = np.array([(_COLS - 1) * _SQUARE / 2, (_ROWS - 1) * _SQUARE / 2, 0.0])


def _intrinsics(rng) -> dict[str, float]:
    w, h = _SIZE
    fx = 1400.0 * rng.uniform(0.97, 1.03)
    return {"fx": fx, "fy": fx * rng.uniform(0.995, 1.005), "s": 0.0,
            "cx": (w - 1) / 2 + rng.normal(0.0, 0.01 * w), "cy": (h - 1) / 2 + rng.normal(0.0, 0.01 * h),
            "k1": rng.uniform(-0.25, -0.1), "k2": rng.uniform(0.0, 0.1), "p1": 0.0, "p2": 0.0}


def _params(intr: dict) -> np.ndarray:
    return np.array([intr[n] for n in get_model("Cal3DS2").param_names], dtype=float)


def _pixels(intr: dict, cam_T_board: np.ndarray) -> np.ndarray | None:
    """The board's pixels if the camera sees all of it properly (module docstring), else None."""
    pts = board_points()
    p = pts @ cam_T_board[:3, :3].T + cam_T_board[:3, 3]
    if p[:, 2].min() <= 0:
        return None
    c = cam_T_board[:3, :3] @ _CENTRE + cam_T_board[:3, 3]
    if cam_T_board[:3, 2] @ c < math.cos(math.radians(MAX_TILT_DEG)) * np.linalg.norm(c):
        return None  # the front (-z side) must face the camera: its normal +z points away
    r2 = (p[:, 0] ** 2 + p[:, 1] ** 2) / p[:, 2] ** 2
    if np.any(1 + 3 * intr["k1"] * r2 + 5 * intr["k2"] * r2**2 < 0.2):
        return None
    uv, _, _ = get_model("Cal3DS2").project(_params(intr), p, want_jac=False)
    w, h = _SIZE
    m = MARGIN_PX
    ok = (uv[:, 0] >= m) & (uv[:, 0] <= w - 1 - m) & (uv[:, 1] >= m) & (uv[:, 1] <= h - 1 - m)
    return uv if ok.all() else None


def _board_in_view(rng, intr) -> np.ndarray:
    """``camera_T_board``: centre 450-750 mm ahead at a random image offset, facing the
    camera, tilted 10-40 deg about a random axis and rolled by up to 40 deg."""
    w, h = _SIZE
    du, dv = rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)
    ray = unit([du * w / 2 / intr["fx"], dv * h / 2 / intr["fy"], 1.0])
    centre = rng.uniform(450.0, 750.0) * ray
    n = unit(-centre)  # front normal toward the camera
    axis = unit(np.cross(n, rng.standard_normal(3)))
    n = rot_axis_angle(axis, math.radians(rng.uniform(10.0, 40.0))) @ n
    R = look_rot(-n, [0.0, 1.0, 0.0]) @ rot_axis_angle([0.0, 0.0, 1.0],
                                                        math.radians(rng.uniform(-40, 40)))
    return make_T(R, centre - R @ _CENTRE)


def _check(name: str, seed, noise_px, options: dict) -> dict:
    if name not in HANDEYE_RIGS:
        raise InputError(f"synth: unknown hand-eye rig {name!r} (known: {', '.join(HANDEYE_RIGS)})")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"synth: seed must be a non-negative integer, got {seed!r}")
    bad = sorted(set(options) - set(_OPTIONS))
    if bad:
        raise InputError(f"synth: rig {name!r} has no option {', '.join(bad)} "
                         f"(options: {', '.join(_OPTIONS)})")
    out = {**_OPTIONS, **options}
    for k, v in [("noise_px", noise_px), *out.items()]:
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer)) or not (
                math.isfinite(v) and v >= 0):
            raise InputError(f"synth: {k} must be a finite number >= 0, got {v!r}")
    if int(out["n_poses"]) != out["n_poses"] or out["n_poses"] < 4:
        raise InputError(f"synth: n_poses must be an integer >= 4, got {out['n_poses']!r}")
    out["n_poses"] = int(out["n_poses"])
    return out


def _mount(rng) -> np.ndarray:
    """A tool mount: turned 10-30 deg about a random axis, 60-120 mm off the flange."""
    return make_T(rand_rot(rng, rng.uniform(10.0, 30.0)),
                  rng.uniform(60.0, 120.0) * unit(rng.standard_normal(3)))


def make_handeye(name: str, *, seed: int = 0, noise_px: float = 0.0, **options: Any) -> dict:
    """A synthetic hand-eye rig: ``{"setup", "observations", "truth"}`` as plain dicts.

    Options: ``robot_noise_deg`` (0.05) and ``robot_noise`` (0.3 mm), the 1-sigma of each
    component of the measured wrist poses' rotation and translation; ``n_poses`` (16).
    Raises :class:`InputError` for an unknown rig or option, or a bad value.
    """
    opt = _check(name, seed, noise_px, options)
    rng = np.random.default_rng(seed)
    intr = _intrinsics(rng)
    static_cam = name == "handeye_static"
    # the camera looks at the robot's work space from 1.2 m: world_T_camera (static), or the
    # board lies on the table in front of the robot: world_T_board (wrist)
    eye = np.array([1200.0, -300.0, 700.0])
    world_T_fixed = (make_T(look_rot(-eye + [0.0, 0.0, 300.0], [0.0, 0.0, -1.0]), eye) if static_cam
                     else make_T(rand_rot(rng, 5.0), np.array([600.0, -100.0, 0.0])))
    tool = _mount(rng)  # wrist_T_board (static) or wrist_T_camera (wrist)
    cams, wrists, pixels = [], [], []
    for _ in range(opt["n_poses"]):
        for _ in range(200):
            cam_T_board = _board_in_view(rng, intr)
            uv = _pixels(intr, cam_T_board)
            if uv is None:
                continue
            if static_cam:  # world_T_camera camera_T_board board_T_wrist
                wrist = world_T_fixed @ cam_T_board @ inv_T(tool)
            else:  # world_T_board board_T_camera camera_T_wrist
                wrist = world_T_fixed @ inv_T(cam_T_board) @ inv_T(tool)
            break
        else:  # pragma: no cover - the sampler sees the board in nearly every draw
            raise InputError(f"synth: could not place the board in view ({name})")
        cams.append(cam_T_board)
        wrists.append(wrist)
        pixels.append(uv)
    ids = [f"c{k:02d}" for k in range(len(cams))]
    initial = {"fx": intr["fx"] * (1 + rng.normal(0, 0.02)), "fy": intr["fy"] * (1 + rng.normal(0, 0.02)),
               "cx": intr["cx"] + rng.normal(0, 5.0), "cy": intr["cy"] + rng.normal(0, 5.0),
               "s": 0.0, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0}
    hints = []
    for T in cams:  # turned by 1 deg, moved by 1 % of the distance
        R = rand_rot(rng, 1.0) @ T[:3, :3]
        hints.append(pose_dict(make_T(R, T[:3, 3] + 0.01 * np.linalg.norm(T[:3, 3])
                                       * unit(rng.standard_normal(3)))))
    measured = []
    for W in wrists:  # robot noise, then corner noise: the geometry does not depend on them
        w = rng.normal(0.0, math.radians(opt["robot_noise_deg"]), 3)
        d = rng.normal(0.0, opt["robot_noise"], 3)
        measured.append(make_T(W[:3, :3] @ so3_exp(w), W[:3, 3] + d))
    noisy = [uv + noise_px * rng.standard_normal(uv.shape) for uv in pixels]
    cam_frame, tgt_frame = "camera", "board"
    fixed, moving = (cam_frame, tgt_frame) if static_cam else (tgt_frame, cam_frame)
    frames = [{"name": fixed, "parent": "world", "joint": "rigid"},
              {"name": "wrist", "parent": "world", "joint": "measured"},
              {"name": moving, "parent": "wrist", "joint": "rigid"}]
    variants: dict = {"estimate": {"wrist": {"type": "measured", "sigma_rotation_deg": "estimate",
                                             "sigma_translation": "estimate"}}}
    if opt["robot_noise_deg"] > 0 and opt["robot_noise"] > 0:  # a noisy pose needs both sigmas
        given = {"type": "measured", "sigma_rotation_deg": float(opt["robot_noise_deg"]),
                 "sigma_translation": float(opt["robot_noise"])}
        variants = {"given": {"wrist": given}, **variants}
    setup = {"format": "slrigid-setup/1", "name": name, "unit": "mm", "frames": frames,
             "cameras": [{"name": "camera", "frame": cam_frame, "image_size": list(_SIZE),
                          "model": "Cal3DS2", "fix": list(_FIX)}],
             "targets": [{"name": "board", "frame": tgt_frame}], "variants": variants}
    pts = board_points().tolist()
    configs = [{"id": i, "measured": {"wrist": pose_dict(M)},
                "observations": [{"camera": "camera", "target": "board", "image": f"camera_{i}.png",
                                  "image_points": uv.tolist(), "target_points": pts,
                                  "initial_pose": h}]}
               for i, M, uv, h in zip(ids, measured, noisy, hints, strict=True)]
    observations = {"format": "slrigid-observations/1",
                    "cameras": {"camera": {"image_size": list(_SIZE), "initial": initial}},
                    "configurations": configs}
    truth = {"format": TRUTH_FORMAT, "rig": name, "seed": int(seed), "noise_px": float(noise_px),
             "unit": "mm", "options": dict(options),
             "robot_noise_deg": float(opt["robot_noise_deg"]), "robot_noise": float(opt["robot_noise"]),
             "intrinsics": {"camera": dict(intr)},
             "frames": {fixed: {"type": "rigid", "pose": pose_dict(world_T_fixed)},
                        moving: {"type": "rigid", "pose": pose_dict(tool)},
                        "wrist": {"type": "measured",
                                  "poses": {i: pose_dict(W) for i, W in zip(ids, wrists, strict=True)}}},
             "scene_size": float(max(np.linalg.norm(T[:3, :3] @ _CENTRE + T[:3, 3]) for T in cams))}
    return {"setup": setup, "observations": observations, "truth": truth}

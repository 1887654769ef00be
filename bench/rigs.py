"""Synthetic rigs for the benchmarks that ``slrigid.synth`` does not make.

- :func:`rigid_rig`: ``n_cams`` cameras on one rigid mount (camera0 is the world, the others
  ``rigid``) and a board moved to ``n_configs`` places (``casual``); every camera sees the
  whole board in every configuration. ``rigid_rig(2, 12)`` is a wide-angle stereo pair.
- :func:`gantry_chain`: one camera on a two-axis gantry (world -> revolute z, measured ->
  rigid arm -> revolute x, measured -> rigid camera) around a rigid board, ``n_configs``
  random joint readings: the variables stay the same while the observations grow.

Both return ``{"setup", "observations", "truth"}`` plain dicts in the layout of FORMATS.md,
to be read with ``slrigid.readers.setup_from_dict`` / ``observations_from_dict``. Lengths in
metres; pixels rendered with ``slrigid.factors.lens`` (Cal3DS2) plus Gaussian noise. Hints
(``initial`` intrinsics, ``initial_pose`` per observation) are the truth perturbed like
``slrigid.synth``'s: focal lengths +-2 %, centre +-5 px, no distortion, poses 1 deg / 1 %.
"""

from __future__ import annotations

import math

import numpy as np

from slrigid.factors.lens import get_model
from slrigid.geometry import inv_T, make_T, rot_axis_angle

SIZE = (1280, 960)
MARGIN = 10.0
BOARD_COLS, BOARD_ROWS, SQUARE = 8, 6, 0.025


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _rot(axis, deg):
    return rot_axis_angle(_unit(axis), math.radians(deg))


def _rand_rot(rng, deg):
    return _rot(rng.standard_normal(3), deg)


def _look_at(eye, target, down=(0.0, 1.0, 0.0)):
    z = _unit(np.asarray(target, float) - np.asarray(eye, float))
    d = np.asarray(down, float)
    y = _unit(d - (d @ z) * z)
    return make_T(np.column_stack([np.cross(y, z), y, z]), np.asarray(eye, float))


def _pose_dict(T):
    return {"R": T[:3, :3].tolist(), "t": T[:3, 3].tolist()}


def board_points(cols=BOARD_COLS, rows=BOARD_ROWS, square=SQUARE):
    j, i = np.mgrid[0:rows, 0:cols]
    xy = np.column_stack([i.ravel(), j.ravel()]) * square
    return np.column_stack([xy, np.zeros(len(xy))])


def _lens(rng, f):
    fx = f * rng.uniform(0.97, 1.03)
    return {"fx": fx, "fy": fx * rng.uniform(0.995, 1.005), "s": 0.0,
            "cx": (SIZE[0] - 1) / 2 + rng.normal(0, 8.0), "cy": (SIZE[1] - 1) / 2 + rng.normal(0, 6.0),
            "k1": rng.uniform(-0.25, -0.15), "k2": rng.uniform(0.02, 0.08),
            "p1": rng.normal(0, 3e-4), "p2": rng.normal(0, 3e-4)}


_NAMES = ("fx", "fy", "s", "cx", "cy", "k1", "k2", "p1", "p2")


def _project(intr, cam_T_tgt, P):
    """Pixels of target points, or None if one is behind or outside the margin."""
    pts = P @ cam_T_tgt[:3, :3].T + cam_T_tgt[:3, 3]
    if np.any(pts[:, 2] <= 0):
        return None
    uv, _, _ = get_model("Cal3DS2").project(np.array([intr[n] for n in _NAMES]), pts, False)
    lo, hi = MARGIN + 2, np.array(SIZE, float) - 1 - MARGIN - 2
    if np.any(uv < lo) or np.any(uv > hi):
        return None
    return uv


def _hint_intrinsics(rng, p):
    return {"fx": p["fx"] * (1 + rng.normal(0, 0.02)), "fy": p["fy"] * (1 + rng.normal(0, 0.02)),
            "cx": p["cx"] + rng.normal(0, 5.0), "cy": p["cy"] + rng.normal(0, 5.0),
            "s": 0.0, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0}


def _hint_pose(rng, T):
    R = _rand_rot(rng, 1.0) @ T[:3, :3]
    t = T[:3, 3] + 0.01 * np.linalg.norm(T[:3, 3]) * _unit(rng.standard_normal(3))
    return _pose_dict(make_T(R, t))


def _camera(name, fix):
    return {"name": name, "frame": name, "image_size": list(SIZE), "model": "Cal3DS2",
            "fix": list(fix)}


def _finish(rng, name, frames, cams, intr, configs, noise_px, truth_frames):
    """Noise and hints; configs = [(id, measured, [(cam, cam_T_board, uv)])]."""
    P = board_points()
    out_cfgs = []
    for cid, measured, views in configs:
        obs = []
        for cam, T, uv in views:
            obs.append({"camera": cam, "target": "board", "image": f"{cam}_{cid}.png",
                        "image_points": uv, "target_points": P.tolist(),
                        "initial_pose": _hint_pose(rng, T)})
        out_cfgs.append({"id": cid, "measured": measured, "observations": obs})
    for cfg in out_cfgs:
        for ob in cfg["observations"]:
            uv = ob["image_points"]
            ob["image_points"] = (uv + noise_px * rng.standard_normal(uv.shape)).tolist()
    setup = {"format": "slrigid-setup/1", "name": name, "unit": "m", "frames": frames,
             "cameras": cams, "targets": [{"name": "board", "frame": "board"}]}
    observations = {"format": "slrigid-observations/1",
                    "cameras": {c["name"]: {"image_size": list(SIZE),
                                            "initial": _hint_intrinsics(rng, intr[c["name"]])}
                                for c in cams},
                    "configurations": out_cfgs}
    frames_t = {}
    for n, T in truth_frames.items():
        if isinstance(T, dict):
            frames_t[n] = {"type": "casual", "poses": {k: _pose_dict(v) for k, v in T.items()}}
        else:
            frames_t[n] = {"type": "rigid", "pose": _pose_dict(T)}
    truth = {"format": "slrigid-truth/1", "rig": name, "noise_px": float(noise_px),
             "unit": "m", "intrinsics": intr, "frames": frames_t}
    return {"setup": setup, "observations": observations, "truth": truth}


def rigid_rig(n_cams: int, n_configs: int, *, seed: int = 0, noise_px: float = 0.1,
              f: float = 1000.0, width: float = 0.3, fix=("s",)) -> dict:
    """``n_cams`` cameras on a grid ``width`` wide (2 cameras: a ``width`` baseline), all
    toed in toward a point 1 m ahead (+-1.5 deg jitter), and a board in ``n_configs``
    places 0.7-1.3 m away, tilted up to 30 deg, seen whole by every camera."""
    if n_cams < 1 or n_configs < 1:
        raise ValueError("rigid_rig: need at least one camera and one configuration")
    rng = np.random.default_rng(seed)
    ncol = max(1, math.ceil(math.sqrt(2 * n_cams)))
    nrow = math.ceil(n_cams / ncol)
    xs = np.linspace(-width / 2, width / 2, ncol) if ncol > 1 else np.zeros(1)
    ys = np.linspace(-0.3 * width, 0.3 * width, nrow) if nrow > 1 else np.zeros(1)
    names = [f"cam{i:03d}" for i in range(n_cams)]
    intr = {n: _lens(rng, f) for n in names}
    grid = [(x, y) for y in ys for x in xs][:n_cams]
    world_T = {}
    c0 = _look_at([grid[0][0], grid[0][1], 0.0], [0.0, 0.0, 1.0])
    for n, (x, y) in zip(names, grid, strict=True):
        T = _look_at([x, y, 0.0], [0.0, 0.0, 1.0])
        T = make_T(T[:3, :3] @ _rand_rot(rng, 1.5), T[:3, 3])
        world_T[n] = inv_T(c0) @ T  # camera0 is the world
    world_T[names[0]] = np.eye(4)
    c0_inv = inv_T(c0)
    P = board_points()
    centre = P.mean(0)
    configs = []
    boards = {}
    for k in range(n_configs):
        for _ in range(500):
            d = rng.uniform(0.7, 1.3)
            c = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.04, 0.04), d])
            n_ = _rand_rot(rng, rng.uniform(0, 30)) @ np.array([0.0, 0.0, -1.0])
            R = _look_at([0, 0, 0], -n_)[:3, :3] @ _rot([0, 0, 1], rng.uniform(-20, 20))
            wTb = c0_inv @ make_T(R, c - R @ centre)
            views = []
            for n in names:
                T = inv_T(world_T[n]) @ wTb
                uv = _project(intr[n], T, P)
                if uv is None:
                    break
                views.append((n, T, uv))
            else:
                break
        else:
            raise RuntimeError(f"rigid_rig: could not place board {k} in view of every camera")
        boards[f"b{k:04d}"] = wTb
        configs.append((f"b{k:04d}", {}, views))
    frames = [{"name": names[0], "parent": "world", "joint": "fixed"}]
    frames += [{"name": n, "parent": "world", "joint": "rigid"} for n in names[1:]]
    frames.append({"name": "board", "parent": "world", "joint": "casual"})
    cams = [_camera(n, fix) for n in names]
    truth_frames = {n: world_T[n] for n in names} | {"board": boards}
    return _finish(rng, f"rigid_{n_cams}x{n_configs}", frames, cams, intr, configs, noise_px,
                   truth_frames)


def gantry_chain(n_configs: int, *, seed: int = 0, noise_px: float = 0.1, f: float = 1000.0,
                 fix=("s",)) -> dict:
    """One camera on ``world -> base (revolute z) -> arm (rigid) -> tilt (revolute x) ->
    camera (rigid)``, a rigid board 0.8 m ahead; ``n_configs`` random readings, base in
    +-22 deg and tilt in +-15 deg (measured, exact)."""
    rng = np.random.default_rng(seed)
    intr = {"camera": _lens(rng, f)}
    arm = make_T(_rand_rot(rng, 1.0), rng.normal(0, 0.003, 3))
    cam = make_T(_rand_rot(rng, 2.0), np.array([0.02, -0.01, 0.05]) + rng.normal(0, 0.005, 3))
    P = board_points()
    R = _rand_rot(rng, 3.0)
    board = make_T(R, np.array([0.0, 0.0, 0.8]) - R @ P.mean(0))
    configs = []
    for k in range(n_configs):
        for _ in range(500):
            b, a = rng.uniform(-22, 22), rng.uniform(-15, 15)
            wTc = make_T(_rot([0, 0, 1], b), np.zeros(3)) @ arm @ make_T(_rot([1, 0, 0], a),
                                                                         np.zeros(3)) @ cam
            T = inv_T(wTc) @ board
            uv = _project(intr["camera"], T, P)
            if uv is not None:
                break
        else:
            raise RuntimeError("gantry_chain: could not place the board in view")
        configs.append((f"g{k:04d}", {"base": float(b), "tilt": float(a)}, [("camera", T, uv)]))
    frames = [{"name": "base", "parent": "world",
               "joint": {"type": "revolute", "axis": [0, 0, 1], "angle": "measured"}},
              {"name": "arm", "parent": "base", "joint": "rigid"},
              {"name": "tilt", "parent": "arm",
               "joint": {"type": "revolute", "axis": [1, 0, 0], "angle": "measured"}},
              {"name": "camera", "parent": "tilt", "joint": "rigid"},
              {"name": "board", "parent": "world", "joint": "rigid"}]
    return _finish(rng, f"gantry_{n_configs}", frames, [_camera("camera", fix)], intr, configs,
                   noise_px, {"arm": arm, "camera": cam, "board": board})


def load(rig: dict):
    """``(Setup, Observations)`` of a rig dict, through the strict readers.

    Configurations are given as id -> pose; ``truth["frames"]`` is in the layout of
    ``slrigid.truth.values_from_truth``."""
    from slrigid.io.readers import observations_from_dict, setup_from_dict

    setup = setup_from_dict(rig["setup"])
    return setup, observations_from_dict(rig["observations"], setup)

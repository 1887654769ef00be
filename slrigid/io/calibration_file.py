"""io layer: the strict reader of ``calibration.json`` (``slrigid-calibration/1``), the file
that ``slrigid calibrate`` writes and ``export`` and ``report`` read back.

It is read as strictly as the inputs: a file edited by hand or truncated must be refused in
words that name the file and the key, never give a traceback, and never let a NaN or a
missing focal length through into an export.
"""

from __future__ import annotations

import json
import math
import os
from typing import Any

import numpy as np

from ..errors import InputError
from ..model.setup import JOINT_TYPES, MODEL_PARAMS
from .readers import _check_unicode

FORMAT = "slrigid-calibration/1"
ROTATION_TOL = 1e-6  # |R^T R - I| and |det R - 1|: what a written rotation keeps


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number JSON allows")


def _finite(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _check_pose(pose: Any, where: str) -> None:
    if not isinstance(pose, dict) or set(pose) < {"R", "t"}:
        raise InputError(f"{where}: expected a pose {{R: 3x3, t: [x, y, z]}}")
    R, t = pose["R"], pose["t"]
    if not (isinstance(R, list) and len(R) == 3 and all(isinstance(r, list) and len(r) == 3 for r in R)):
        raise InputError(f"{where}.R: expected a 3x3 list of rows")
    if not (isinstance(t, list) and len(t) == 3):
        raise InputError(f"{where}.t: expected [x, y, z]")
    Rm = np.array([[_finite(v, f"{where}.R[{i}][{j}]") for j, v in enumerate(r)]
                   for i, r in enumerate(R)])
    for i, v in enumerate(t):
        _finite(v, f"{where}.t[{i}]")
    if np.abs(Rm.T @ Rm - np.eye(3)).max() > ROTATION_TOL or abs(np.linalg.det(Rm) - 1) > ROTATION_TOL:
        raise InputError(f"{where}.R: not a rotation (R^T R != I or det R != 1)")


def _check_camera(name: str, cam: Any, where: str) -> None:
    if not isinstance(cam, dict):
        raise InputError(f"{where}: expected a mapping with model, intrinsics and image_size, "
                         f"got {type(cam).__name__}")
    model = cam.get("model")
    if model not in MODEL_PARAMS:
        raise InputError(f"{where}.model: {model!r} is not one of {', '.join(MODEL_PARAMS)}")
    intr = cam.get("intrinsics")
    if not isinstance(intr, dict):
        raise InputError(f"{where}.intrinsics: missing or not a mapping")
    missing = [p for p in MODEL_PARAMS[model] if p not in intr]
    if missing:
        raise InputError(f"{where}.intrinsics: missing {', '.join(missing)} (model {model})")
    unknown = sorted(set(intr) - set(MODEL_PARAMS[model]))
    if unknown:
        raise InputError(f"{where}.intrinsics: {', '.join(unknown)} not parameters of {model}")
    for p in MODEL_PARAMS[model]:
        _finite(intr[p], f"{where}.intrinsics.{p}")
    for p in ("fx", "fy"):
        if intr[p] <= 0:
            raise InputError(f"{where}.intrinsics.{p}: must be positive, got {intr[p]!r}")
    size = cam.get("image_size")
    if not (isinstance(size, list) and len(size) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
        raise InputError(f"{where}.image_size: expected [width, height], positive integers, "
                         f"got {size!r}")


def _check_frame(name: str, frame: Any, where: str) -> None:
    if not isinstance(frame, dict):
        raise InputError(f"{where}: expected a mapping with parent and joint")
    if not isinstance(frame.get("parent"), str):
        raise InputError(f"{where}.parent: missing or not a name")
    if frame.get("joint") not in JOINT_TYPES:
        raise InputError(f"{where}.joint: {frame.get('joint')!r} is not one of "
                         f"{', '.join(JOINT_TYPES)}")
    if "pose" in frame:
        _check_pose(frame["pose"], f"{where}.pose")
    poses = frame.get("poses")
    if poses is not None:
        if not isinstance(poses, dict):
            raise InputError(f"{where}.poses: expected a mapping configuration -> pose")
        for cfg, pose in poses.items():
            _check_pose(pose, f"{where}.poses.{cfg}")


def read_calibration(path: str | os.PathLike) -> dict:
    """Read and check a ``slrigid-calibration/1`` file. Returns its contents with ``_file``
    added (the path, for messages); InputError naming the file and the key otherwise."""
    file = os.fsdecode(path)
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh, parse_constant=_reject_constant)
    except FileNotFoundError:
        raise InputError(f"{file}: no such file (run `slrigid calibrate SETUP OBS -o OUTDIR` "
                         "first)") from None
    except IsADirectoryError:
        raise InputError(f"{file}: is a folder, not a calibration.json") from None
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as e:
        raise InputError(f"{file}: cannot read calibration JSON: {e}") from None
    _check_unicode(data, file)  # a lone surrogate in a name crashes cv2.FileStorage
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise InputError(f"{file}: expected format {FORMAT!r}, got {got!r}")
    for key in ("cameras", "frames"):
        if not isinstance(data.get(key), dict) or not data[key]:
            raise InputError(f"{file}: {key}: missing, empty or not a mapping")
    for name, cam in data["cameras"].items():
        _check_camera(name, cam, f"{file}: cameras.{name}")
    for name, frame in data["frames"].items():
        _check_frame(name, frame, f"{file}: frames.{name}")
    for key in ("inputs", "residuals", "uncertainty"):
        if key in data and not isinstance(data[key], dict):
            raise InputError(f"{file}: {key}: expected a mapping, got {type(data[key]).__name__}")
    data["_file"] = file
    return data

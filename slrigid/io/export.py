"""io layer: export ``calibration.json`` for other tools (``slrigid export``); docs/export.md.

Formats:

- ``opencv``: an OpenCV FileStorage YAML (``opencv.yaml``) with, per camera,
  ``camera_matrix`` and ``distortion_coefficients`` (``k1 k2 p1 p2 k3``, OpenCV's order), and
  per pair of rigidly linked cameras ``R, T, E, F`` as ``cv2.stereoCalibrate`` returns them:
  ``x2 = R x1 + T`` maps camera-1 coordinates to camera 2 (``R, T = camera2_T_camera1``),
  ``E = [T]x R``, ``F = K2^-T E K1^-1`` scaled to ``F[2,2] = 1``.
- ``kalibr``: ``camchain.yaml`` (``T_cn_cnm1`` = ``cam_n_T_cam_{n-1}`` in metres,
  ``intrinsics``, ``distortion_model``/``distortion_coeffs``, ``resolution``).
- ``json``: ``cameras.json`` with everything above for every model (no refusal).

Cameras are *rigidly linked* when the frames between them (up to their lowest common
ancestor) are all ``rigid`` or ``fixed``: then ``camera_j_T_camera_i`` is one constant.
Pairs that are not rigidly linked (a casual, measured, revolute or prismatic joint between
them) get no ``R, T``; their intrinsics are still exported and the command says why.

Lens models map as follows (anything else is refused with a message naming the camera):

======================  ==============================  ===============================
slrigid model           OpenCV                          Kalibr
======================  ==============================  ===============================
Cal3DS2, s = 0          plumb_bob ``k1 k2 p1 p2 0``     pinhole + radtan ``k1 k2 p1 p2``
radial6, k4=k5=k6=0     plumb_bob ``k1 k2 0 0 k3``      (needs k3 = 0 too) radtan
Cal3Fisheye             fisheye ``k1..k4``, alpha=s/fx  pinhole + equidistant (s = 0)
Cal3Unified, s = 0      refused (cv2.omnidir: contrib)  omni + radtan ``[xi fu fv pu pv]``
======================  ==============================  ===============================

Skew: ``cv2.projectPoints`` ignores ``camera_matrix[0][1]`` (checked in tests/test_export.py)
and Kalibr has no skew, so a pinhole camera with ``s != 0`` is refused for both.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..geometry import inv_T, skew, so3_log
from .atomic import Output, check_outputs, json_output, text_output, write_outputs
from .calibration_file import read_calibration
from .names import inside, safe_stem
from .readers import load_setup

__all__ = [
    "FORMATS",
    "Export",
    "build_export",
    "load_calibration",
    "write_export",
]

#: format name -> default output file (mrcal, ros: a folder of files)
FORMATS = {"opencv": "opencv.yaml", "kalibr": "camchain.yaml", "json": "cameras.json",
           "mrcal": "mrcal", "ros": "ros", "colmap": "cameras.txt"}
#: formats written as a folder of files
FOLDER_FORMATS = ("mrcal", "ros")
#: metres per unit, for Kalibr (lower-case unit names)
METRES_PER_UNIT = {"m": 1.0, "meter": 1.0, "metre": 1.0, "meters": 1.0, "metres": 1.0,
                   "cm": 0.01, "mm": 0.001, "inch": 0.0254, "inches": 0.0254, "in": 0.0254,
                   "ft": 0.3048, "foot": 0.3048, "feet": 0.3048}
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_\-]*\Z")


# --------------------------------------------------------------------------- reading
def load_calibration(path: str | os.PathLike) -> dict:
    """Read a ``slrigid-calibration/1`` file strictly (``io.calibration_file``)."""
    return read_calibration(path)


def _pose(d: Any, where: str) -> np.ndarray:
    try:
        T = np.eye(4)
        T[:3, :3] = np.asarray(d["R"], dtype=float).reshape(3, 3)
        T[:3, 3] = np.asarray(d["t"], dtype=float).reshape(3)
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{where}: expected a pose {{R, t}}") from None
    return T


def _edge(cal: dict, frame: str, setup) -> np.ndarray | None:
    """``parent_T_frame`` if the edge is rigid or fixed, else None."""
    e = cal["frames"][frame]
    where = f"{cal['_file']}: frames.{frame}"
    if e.get("joint") == "rigid":
        if "pose" not in e:
            raise InputError(f"{where}: a rigid frame without 'pose' ({e.get('note', '')})")
        return _pose(e["pose"], where)
    if e.get("joint") == "fixed":
        if "pose" in e:
            return _pose(e["pose"], where)
        if setup is None:
            why = cal.get("_setup_note", "")
            raise InputError(f"{where}: the frame has a fixed joint, whose pose calibration.json "
                             f"does not record{why}: pass --setup SETUP.yaml")
        j = setup.frame(frame).joint
        return np.eye(4) if j.pose is None else np.asarray(j.pose, dtype=float)
    return None


def _rigid_root(cal: dict, frame: str, setup) -> tuple[str, np.ndarray, str]:
    """Walk up while edges are rigid/fixed: ``(root, root_T_frame, blocking joint note)``."""
    T = np.eye(4)
    f = frame
    seen = set()
    while f != "world":
        if f not in cal["frames"] or f in seen:
            raise InputError(f"{cal['_file']}: frames: cannot walk from {frame!r} to world "
                             f"(at {f!r})")
        seen.add(f)
        E = _edge(cal, f, setup)
        if E is None:
            return f, T, f"{cal['frames'][f].get('joint')} joint of frame {f!r}"
        T = E @ T
        f = cal["frames"][f]["parent"]
    return "world", T, ""


# --------------------------------------------------------------------------- models
def _cam_params(cal: dict, name: str) -> tuple[str, dict[str, float], tuple[int, int]]:
    c = cal["cameras"][name]
    try:
        p = {k: float(v) for k, v in c["intrinsics"].items()}
        w, h = (int(x) for x in c["image_size"])
        return str(c["model"]), p, (w, h)
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{cal['_file']}: cameras.{name}: expected model, intrinsics and "
                         "image_size") from None


def camera_matrix(p: dict[str, float]) -> np.ndarray:
    return np.array([[p["fx"], p.get("s", 0.0), p["cx"]], [0.0, p["fy"], p["cy"]],
                     [0.0, 0.0, 1.0]])


def opencv_distortion(name: str, model: str, p: dict[str, float]) -> tuple[str, np.ndarray]:
    """``(distortion_model, coefficients)`` reproducing the model exactly in OpenCV."""
    s = p.get("s", 0.0)
    if model == "Cal3Fisheye":
        return "fisheye", np.array([p["k1"], p["k2"], p["k3"], p["k4"]])
    if model == "Cal3Unified":
        raise InputError(f"camera {name!r}: model Cal3Unified (Mei) has no equivalent in "
                         "OpenCV's main modules (cv2.omnidir is in opencv-contrib); use "
                         "--format kalibr or json")
    if s != 0.0:
        raise InputError(f"camera {name!r}: skew s = {s:g} px, but cv2.projectPoints and "
                         "cv2.undistort ignore camera_matrix[0][1], so OpenCV would project "
                         "differently; calibrate with s fixed (the default) or use --format json")
    if model == "Cal3DS2":
        return "plumb_bob", np.array([p["k1"], p["k2"], p["p1"], p["p2"], 0.0])
    if model == "radial6":
        high = {k: p[k] for k in ("k4", "k5", "k6") if p[k] != 0.0}
        if high:
            terms = ", ".join(f"{k} = {v:g}" for k, v in high.items())
            raise InputError(f"camera {name!r}: radial6 with {terms}: OpenCV's radial "
                             "polynomial stops at r^6 (k3); use --format json")
        return "plumb_bob", np.array([p["k1"], p["k2"], 0.0, 0.0, p["k3"]])
    raise InputError(f"camera {name!r}: model {model!r} has no OpenCV export; use --format json")


def kalibr_camera(name: str, model: str, p: dict[str, float]) -> dict:
    """Kalibr's ``camera_model, intrinsics, distortion_model, distortion_coeffs``."""
    s = p.get("s", 0.0)
    if s != 0.0:
        raise InputError(f"camera {name!r}: skew s = {s:g} px; Kalibr's camera models have no "
                         "skew. Calibrate with s fixed (the default) or use --format json")
    pin = [p["fx"], p["fy"], p["cx"], p["cy"]]
    if model == "Cal3DS2":
        return {"camera_model": "pinhole", "intrinsics": pin, "distortion_model": "radtan",
                "distortion_coeffs": [p["k1"], p["k2"], p["p1"], p["p2"]]}
    if model == "radial6":
        high = {k: p[k] for k in ("k3", "k4", "k5", "k6") if p[k] != 0.0}
        if high:
            terms = ", ".join(f"{k} = {v:g}" for k, v in high.items())
            raise InputError(f"camera {name!r}: radial6 with {terms}: Kalibr's radtan "
                             "has k1, k2 only; use --format json")
        return {"camera_model": "pinhole", "intrinsics": pin, "distortion_model": "radtan",
                "distortion_coeffs": [p["k1"], p["k2"], 0.0, 0.0]}
    if model == "Cal3Fisheye":
        return {"camera_model": "pinhole", "intrinsics": pin, "distortion_model": "equidistant",
                "distortion_coeffs": [p["k1"], p["k2"], p["k3"], p["k4"]]}
    if model == "Cal3Unified":
        return {"camera_model": "omni", "intrinsics": [p["xi"]] + pin,
                "distortion_model": "radtan",
                "distortion_coeffs": [p["k1"], p["k2"], p["p1"], p["p2"]]}
    raise InputError(f"camera {name!r}: model {model!r} has no Kalibr export; use --format json")




def stereo_pair(K1: np.ndarray, K2: np.ndarray, c2_T_c1: np.ndarray) -> dict[str, np.ndarray]:
    """``R, T, E, F`` as ``cv2.stereoCalibrate`` returns them for camera 1 -> camera 2."""
    R, T = c2_T_c1[:3, :3], c2_T_c1[:3, 3]
    E = skew(T) @ R
    F = np.linalg.inv(K2).T @ E @ np.linalg.inv(K1)
    if abs(F[2, 2]) > 0:
        F = F / F[2, 2]
    return {"R": R.copy(), "T": T.reshape(3, 1).copy(), "E": E, "F": F}


# ---------------------------------------------------------------------------- export
@dataclass
class Export:
    """Everything the writers need, from one calibration.json."""

    cal: dict
    cameras: list[str]
    groups: dict[str, list[str]]  # rigid root -> cameras (setup order)
    root_T: dict[str, np.ndarray]  # camera -> rigid-root_T_camera
    blocked: dict[str, str]  # camera -> why its group stops where it does
    notes: list[str]

    def pairs(self) -> list[tuple[str, str]]:
        return [(a, b) for g in self.groups.values() for i, a in enumerate(g) for b in g[i + 1 :]]

    def c2_T_c1(self, c1: str, c2: str) -> np.ndarray:
        return np.linalg.inv(self.root_T[c2]) @ self.root_T[c1]


def build_export(cal: dict, setup=None) -> Export:
    """Group the cameras into rigidly linked sets (see the module docstring)."""
    if setup is not None and cal.get("variant", "base") not in ("base", None):
        setup = setup.with_variant(cal["variant"])
    cameras = list(cal["cameras"])
    groups: dict[str, list[str]] = {}
    root_T, blocked = {}, {}
    for name in cameras:
        frame = cal["cameras"][name].get("frame", name)
        root, T, why = _rigid_root(cal, frame, setup)
        groups.setdefault(root, []).append(name)
        root_T[name] = T
        blocked[name] = why
    notes = []
    if len(groups) > 1:
        notes.append(f"{len(groups)} sets of rigidly linked cameras; cameras in different "
                     "sets get no R, T")
        for root, g in groups.items():
            who = f"camera {g[0]}" if len(g) == 1 else f"cameras {', '.join(g)}"
            if root == "world":
                notes.append(f"{who}: rigid/fixed joints up to the world")
            else:
                notes.append(f"{who}: rigid/fixed joints up to frame {root!r}, which the "
                             f"{blocked[g[0]]} moves against the rest")
    return Export(cal, cameras, groups, root_T, blocked, notes)


def _fs_key(name: str, i: int) -> str:
    return name if _IDENT.match(name) and name not in ("cameras", "pairs") else f"camera_{i}"


def opencv_output(ex: Export, path: Path) -> Output:
    """``opencv.yaml`` as one file for ``io.atomic.write_outputs``: the models are mapped (or
    refused) here, before any file is touched; ``cv2.FileStorage``, which fails silently on a
    full disk, is checked by reading the file back with ``cv2.FileStorage``."""
    cal = ex.cal
    models = {n: _cam_params(cal, n) for n in ex.cameras}
    dists = {n: opencv_distortion(n, m, p) for n, (m, p, _) in models.items()}
    keys = {n: _fs_key(n, i) for i, n in enumerate(ex.cameras)}

    def produce(tmp: Path) -> None:
        import cv2

        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
        try:
            fs.write("format", "slrigid-export-opencv/1")
            fs.write("setup", str(cal.get("setup", "")))
            fs.write("variant", str(cal.get("variant", "base")))
            fs.write("unit", str(cal.get("unit", "")))
            fs.startWriteStruct("cameras", cv2.FileNode_SEQ)
            for n in ex.cameras:
                fs.write("", keys[n])
            fs.endWriteStruct()
            for n in ex.cameras:
                model, p, (w, h) = models[n]
                fs.startWriteStruct(keys[n], cv2.FileNode_MAP)
                fs.write("name", n)
                fs.write("model", model)
                fs.write("image_width", w)
                fs.write("image_height", h)
                fs.write("camera_matrix", camera_matrix(p))
                fs.write("distortion_model", dists[n][0])
                fs.write("distortion_coefficients", dists[n][1].reshape(1, -1))
                if dists[n][0] == "fisheye":
                    fs.write("fisheye_alpha", p.get("s", 0.0) / p["fx"])
                fs.endWriteStruct()
            fs.startWriteStruct("pairs", cv2.FileNode_SEQ)
            for a, b in ex.pairs():
                fs.write("", f"stereo_{keys[a]}_{keys[b]}")
            fs.endWriteStruct()
            for a, b in ex.pairs():
                st = stereo_pair(camera_matrix(models[a][1]), camera_matrix(models[b][1]),
                                 ex.c2_T_c1(a, b))
                fs.startWriteStruct(f"stereo_{keys[a]}_{keys[b]}", cv2.FileNode_MAP)
                fs.write("camera1", keys[a])
                fs.write("camera2", keys[b])
                for k in ("R", "T", "E", "F"):
                    fs.write(k, st[k])
                fs.endWriteStruct()
        finally:
            fs.release()

    def verify(tmp: Path) -> None:
        import cv2

        try:
            fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_FORMAT_YAML)
        except Exception:  # noqa: BLE001 (cv2.error, or SystemError from the binding)
            raise ValueError("cv2.FileStorage cannot parse it") from None
        try:
            if not fs.isOpened() or fs.getNode("format").string() != "slrigid-export-opencv/1":
                raise ValueError("cv2.FileStorage does not read it back")
            for n in ex.cameras:
                K = fs.getNode(keys[n]).getNode("camera_matrix").mat()
                if K is None or not np.array_equal(K, camera_matrix(models[n][1])):
                    raise ValueError(f"camera {n!r}: camera_matrix does not read back")
            for a, b in ex.pairs():
                if fs.getNode(f"stereo_{keys[a]}_{keys[b]}").getNode("F").mat() is None:
                    raise ValueError(f"pair {a!r}, {b!r}: F does not read back")
        finally:
            fs.release()

    return Output(path, produce, verify)


def write_opencv(ex: Export, path: Path) -> None:
    """Write ``opencv.yaml`` atomically (replacing an existing file)."""
    write_outputs([opencv_output(ex, path)])


def _metres_per_unit(cal: dict, unit_scale: float | None) -> float:
    if unit_scale is not None:
        return unit_scale
    unit = str(cal.get("unit", "")).strip().lower()
    if unit not in METRES_PER_UNIT:
        raise InputError(f"{cal['_file']}: unit {cal.get('unit')!r} is not one slrigid knows "
                         "in metres (Kalibr wants metres): pass --unit-scale METRES_PER_UNIT")
    return METRES_PER_UNIT[unit]


def kalibr_chains(ex: Export, unit_scale: float | None = None) -> list[tuple[list[str], dict]]:
    """One camchain (cameras, YAML dict) per rigidly linked set, in setup order."""
    scale = _metres_per_unit(ex.cal, unit_scale)
    out = []
    for g in ex.groups.values():
        chain: dict[str, Any] = {}
        for i, n in enumerate(g):
            model, p, (w, h) = _cam_params(ex.cal, n)
            entry: dict[str, Any] = {}
            if i > 0:
                T = ex.c2_T_c1(g[i - 1], n).copy()
                T[:3, 3] *= scale
                entry["T_cn_cnm1"] = T.tolist()
            entry.update(kalibr_camera(n, model, p))
            entry["resolution"] = [w, h]
            entry["cam_overlaps"] = [j for j in range(len(g)) if j != i]
            entry["rostopic"] = f"/{n}/image_raw"
            chain[f"cam{i}"] = entry
        out.append((g, chain))
    return out


def export_json(ex: Export) -> dict:
    cal = ex.cal
    cams = {}
    for n in ex.cameras:
        model, p, (w, h) = _cam_params(cal, n)
        d: dict[str, Any] = {"model": model, "image_size": [w, h], "intrinsics": p,
                             "camera_matrix": camera_matrix(p).tolist()}
        try:
            dm, coef = opencv_distortion(n, model, p)
            d["opencv"] = {"distortion_model": dm, "distortion_coefficients": coef.tolist()}
        except InputError as e:
            d["opencv"] = {"refused": str(e)}
        cams[n] = d
    pairs = []
    for a, b in ex.pairs():
        st = stereo_pair(camera_matrix(_cam_params(cal, a)[1]),
                         camera_matrix(_cam_params(cal, b)[1]), ex.c2_T_c1(a, b))
        pairs.append({"camera1": a, "camera2": b,
                      **{k: np.asarray(v).tolist() for k, v in st.items()}})
    groups = [{"root": root, "cameras": {n: {"R": ex.root_T[n][:3, :3].tolist(),
                                             "t": ex.root_T[n][:3, 3].tolist()} for n in g}}
              for root, g in ex.groups.items()]
    return {"format": "slrigid-export/1", "setup": cal.get("setup"),
            "variant": cal.get("variant"), "unit": cal.get("unit"), "cameras": cams,
            "rigid_groups": groups, "pairs": pairs, "notes": ex.notes,
            "conventions": "R, T: x2 = R x1 + T (camera1 -> camera2, cv2.stereoCalibrate); "
                           "rigid_groups: root_T_camera; pixel (0,0) = centre of the top-left "
                           "pixel"}


# ----------------------------------------------------------------------------- mrcal
def _no_skew(name: str, p: dict[str, float], tool: str) -> None:
    s = p.get("s", 0.0)
    if s != 0.0:
        raise InputError(f"camera {name!r}: skew s = {s:g} px, but {tool}'s camera models have "
                         "no skew; calibrate with s fixed (the default) or use --format json")


def mrcal_lens(name: str, model: str, p: dict[str, float]) -> tuple[str, list[float]]:
    """``(lensmodel, intrinsics)`` of mrcal's model that is the slrigid model exactly.

    Cal3DS2 (s = 0) is ``LENSMODEL_OPENCV4`` ``[fx, fy, cx, cy, k1, k2, p1, p2]``; radial6
    with k4 = k5 = k6 = 0 is ``LENSMODEL_OPENCV5`` (``k3`` = radial6's k3, p1 = p2 = 0).
    Refused: skew, radial6's r^8..r^12 terms (OPENCV8's k4..k6 divide, they do not add),
    Cal3Fisheye (mrcal has no Kannala-Brandt model), Cal3Unified (no Mei model).
    """
    _no_skew(name, p, "mrcal")
    pin = [p["fx"], p["fy"], p["cx"], p["cy"]]
    if model == "Cal3DS2":
        return "LENSMODEL_OPENCV4", pin + [p["k1"], p["k2"], p["p1"], p["p2"]]
    if model == "radial6":
        high = {k: p[k] for k in ("k4", "k5", "k6") if p[k] != 0.0}
        if high:
            terms = ", ".join(f"{k} = {v:g}" for k, v in high.items())
            raise InputError(f"camera {name!r}: radial6 with {terms}: mrcal's OPENCV models "
                             "stop at r^6 in the numerator (OPENCV8's k4..k6 are a "
                             "denominator); use --format json")
        return "LENSMODEL_OPENCV5", pin + [p["k1"], p["k2"], 0.0, 0.0, p["k3"]]
    why = {"Cal3Fisheye": "mrcal has no Kannala-Brandt (equidistant) model",
           "Cal3Unified": "mrcal has no unified (Mei) model"}.get(model, "no mrcal model")
    raise InputError(f"camera {name!r}: model {model} has no exact mrcal lens model ({why}); "
                     "use --format json or kalibr")


def mrcal_rt(T: np.ndarray) -> list[float]:
    """mrcal's ``rt`` of a pose ``a_T_b``: ``[r (Rodrigues), t]`` with x_a = R(r) x_b + t."""
    return [float(v) for v in so3_log(T[:3, :3])] + [float(v) for v in T[:3, 3]]


def mrcal_model_text(name: str, lensmodel: str, intrinsics: list[float], rt: list[float],
                     size: tuple[int, int], comment: str) -> str:
    """A ``.cameramodel`` (mrcal's Python-literal text), numbers written with ``repr``."""
    def nums(v: list[float]) -> str:
        return "[ " + ", ".join(repr(float(x)) for x in v) + " ]"

    lines = [f"# {line}" for line in comment.splitlines()]
    return "\n".join(lines + [
        "{",
        f"    'lensmodel': {lensmodel!r},",
        "    # intrinsics: fx, fy, cx, cy, then the distortion (pixel (0, 0) = centre of the",
        "    # top-left pixel, as in slrigid)",
        f"    'intrinsics': {nums(intrinsics)},",
        "    # extrinsics: rt_cam_ref, x_cam = R(r) x_ref + t (r a Rodrigues vector)",
        f"    'extrinsics': {nums(rt)},",
        f"    'imagersize': [ {int(size[0])}, {int(size[1])} ],",
        "}",
    ]) + "\n"


def parse_mrcal_model(text: str) -> dict:
    """Read back a ``.cameramodel`` written by :func:`mrcal_model_text` (``#`` comments,
    then a Python literal)."""
    import ast

    body = "\n".join(line.split("#", 1)[0] for line in text.splitlines())
    d = ast.literal_eval(body)
    if not isinstance(d, dict) or not {"lensmodel", "intrinsics", "extrinsics",
                                       "imagersize"} <= set(d):
        raise ValueError("not a camera model")
    return d


def mrcal_outputs(ex: Export, folder: Path) -> list[Output]:
    """One ``<camera>.cameramodel`` per camera; the reference of the extrinsics is the first
    camera of its rigidly linked set (whose extrinsics are zeros)."""
    cal = ex.cal
    outs = []
    for g in ex.groups.values():
        ref = g[0]
        for n in g:
            model, p, size = _cam_params(cal, n)
            lens, intr = mrcal_lens(n, model, p)
            cam_T_ref = inv_T(ex.root_T[n]) @ ex.root_T[ref]
            others = [c for c in ex.cameras if c not in g]
            comment = (f"slrigid export --format mrcal: camera {n!r} of rig "
                       f"{cal.get('setup')!r} (variant {cal.get('variant', 'base')!r}), "
                       f"model {model}\nextrinsics: reference = camera {ref!r}"
                       + (f"; cameras {', '.join(others)} are not rigidly linked to it"
                          if others else "") + f"; lengths in {cal.get('unit', '?')}")
            text = mrcal_model_text(n, lens, intr, mrcal_rt(cam_T_ref), size, comment)
            outs.append(text_output(inside(folder, f"{safe_stem(n)}.cameramodel"), text))
    return outs


# ------------------------------------------------------------------------------- ROS
def ros_distortion(name: str, model: str, p: dict[str, float]) -> tuple[str, list[float]]:
    """ROS ``distortion_model`` and ``D``: ``plumb_bob`` ``[k1, k2, p1, p2, k3]`` (Cal3DS2,
    radial6 up to k3), ``equidistant`` ``[k1..k4]`` (Cal3Fisheye, as cv2.fisheye). No slrigid
    model needs ``rational_polynomial`` (its k4..k6 divide; radial6's add): radial6 with
    k4..k6 != 0 is refused like Cal3Unified."""
    _no_skew(name, p, "ROS")
    if model == "Cal3Fisheye":
        return "equidistant", [p["k1"], p["k2"], p["k3"], p["k4"]]
    dm, d = opencv_distortion(name, model, p)
    return dm, [float(x) for x in d]


def _matrix(rows: int, cols: int, m: np.ndarray) -> dict:
    return {"rows": rows, "cols": cols, "data": [float(x) for x in np.asarray(m).ravel()]}


def ros_camera_info(name: str, size: tuple[int, int], K: np.ndarray, dm: str, D: list[float],
                    R: np.ndarray, P: np.ndarray) -> dict:
    """camera_calibration_parsers' YAML layout of a ``sensor_msgs/CameraInfo``."""
    return {"image_width": int(size[0]), "image_height": int(size[1]), "camera_name": name,
            "camera_matrix": _matrix(3, 3, K), "distortion_model": dm,
            "distortion_coefficients": _matrix(1, len(D), np.array(D)),
            "rectification_matrix": _matrix(3, 3, R), "projection_matrix": _matrix(3, 4, P)}


def _yaml_output(path: Path, data: dict) -> Output:
    import yaml

    return text_output(path, yaml.safe_dump(data, sort_keys=False, default_flow_style=None))


def ros_outputs(ex: Export, folder: Path) -> tuple[list[Output], list[str]]:
    """``<camera>.yaml`` per camera (R = I, P = [K | 0]) and per rigidly linked pair
    ``<a>-<b>/left.yaml, right.yaml`` rectified by ``cv2.stereoRectify``
    (``CALIB_ZERO_DISPARITY``, alpha -1): R1, R2 as R and P1, P2 as P (``P2[0, 3] = -fx' B``,
    ROS's convention). Notes for pairs that cannot be rectified."""
    import cv2

    cal = ex.cal
    models = {n: _cam_params(cal, n) for n in ex.cameras}
    dist = {n: ros_distortion(n, m, p) for n, (m, p, _) in models.items()}
    outs, notes = [], []
    for n in ex.cameras:
        _, p, size = models[n]
        K = camera_matrix(p)
        outs.append(_yaml_output(inside(folder, f"{safe_stem(n)}.yaml"), ros_camera_info(
            n, size, K, *dist[n], np.eye(3), np.hstack([K, np.zeros((3, 1))]))))
    for a, b in ex.pairs():
        (_, pa, sa), (_, pb, sb) = models[a], models[b]
        if sa != sb or "equidistant" in (dist[a][0], dist[b][0]):
            why = "image sizes differ" if sa != sb else "fisheye (cv2.stereoRectify is pinhole)"
            notes.append(f"ros: pair {a}, {b} not rectified ({why}); mono files only")
            continue
        Ka, Kb = camera_matrix(pa), camera_matrix(pb)
        T = ex.c2_T_c1(a, b)
        R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(
            Ka, np.array(dist[a][1]), Kb, np.array(dist[b][1]), tuple(sa), T[:3, :3],
            T[:3, 3].reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=-1)
        sub = inside(folder, f"{safe_stem(a)}-{safe_stem(b)}")
        outs.append(_yaml_output(sub / "left.yaml", ros_camera_info(a, sa, Ka, *dist[a], R1, P1)))
        outs.append(_yaml_output(sub / "right.yaml", ros_camera_info(b, sb, Kb, *dist[b], R2, P2)))
    return outs, notes


# ---------------------------------------------------------------------------- COLMAP
def colmap_camera(name: str, model: str, p: dict[str, float]) -> tuple[str, list[float]]:
    """COLMAP's model and parameters. COLMAP puts (0, 0) at the top-left *corner* of the
    image (the centre of the top-left pixel is (0.5, 0.5)), so ``cx, cy`` get + 0.5.
    Cal3DS2: ``OPENCV`` ``fx fy cx cy k1 k2 p1 p2``; radial6 up to k3: ``FULL_OPENCV`` (k3,
    then the rational k4..k6 = 0); Cal3Fisheye: ``OPENCV_FISHEYE`` ``fx fy cx cy k1..k4``."""
    _no_skew(name, p, "COLMAP")
    pin = [p["fx"], p["fy"], p["cx"] + 0.5, p["cy"] + 0.5]
    if model == "Cal3DS2":
        return "OPENCV", pin + [p["k1"], p["k2"], p["p1"], p["p2"]]
    if model == "Cal3Fisheye":
        return "OPENCV_FISHEYE", pin + [p["k1"], p["k2"], p["k3"], p["k4"]]
    _, d = opencv_distortion(name, model, p)  # radial6 up to k3, or the refusal
    return "FULL_OPENCV", pin + [float(x) for x in d] + [0.0, 0.0, 0.0]


def colmap_text(ex: Export) -> str:
    """``cameras.txt``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]``, ids 1.. in setup order."""
    lines = ["# Camera list with one line of data per camera:",
             "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             f"# Number of cameras: {len(ex.cameras)}",
             f"# slrigid export --format colmap of rig {ex.cal.get('setup')!r}; cx, cy are "
             "slrigid's + 0.5 (COLMAP's origin is the top-left image corner)"]
    rows = []
    for i, n in enumerate(ex.cameras, start=1):
        model, p, (w, h) = _cam_params(ex.cal, n)
        cm, params = colmap_camera(n, model, p)
        lines.append(f"# camera {i}: {n}")
        rows.append(f"{i} {cm} {w} {h} " + " ".join(repr(float(x)) for x in params))
    return "\n".join(lines + rows) + "\n"


def _recorded_setup(cal: dict):
    """The setup that ``slrigid calibrate`` recorded in ``inputs`` if it is unchanged, else
    None (the reason is kept in ``cal["_setup_note"]`` for the error message)."""
    import hashlib

    inp = cal.get("inputs")
    path = inp.get("setup") if isinstance(inp, dict) else None
    if not isinstance(inp, dict) or not isinstance(path, str):
        return None
    if not os.path.isfile(path):
        cal["_setup_note"] = f" (its recorded setup {path} is gone)"
        return None
    with open(path, "rb") as fh:
        digest = hashlib.sha256(fh.read()).hexdigest()
    if inp.get("setup_sha256") not in (None, digest):
        cal["_setup_note"] = f" (its recorded setup {path} has changed since)"
        return None
    try:
        setup = load_setup(path)
    except InputError as e:
        cal["_setup_note"] = f" (its recorded setup does not load: {e})"
        return None
    if setup.name != cal.get("setup"):
        cal["_setup_note"] = f" (its recorded setup {path} is of rig {setup.name!r})"
        return None
    return setup


def write_export(outdir: str | os.PathLike, fmt: str, *, output: str | None = None,
                 setup_path: str | None = None, force: bool = False,
                 unit_scale: float | None = None) -> tuple[list[Path], Export]:
    """Export ``outdir/calibration.json``; returns the files written and the Export."""
    if fmt not in FORMATS:
        raise InputError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    outdir = Path(outdir)
    if not outdir.is_dir():
        raise InputError(f"{outdir}: not a folder (expected the -o folder of slrigid calibrate)")
    cal = load_calibration(outdir / "calibration.json")
    setup = None
    if setup_path is not None:
        setup = load_setup(setup_path)
        if setup.name != cal.get("setup"):
            raise InputError(f"--setup {setup_path}: setup {setup.name!r}, but calibration.json "
                             f"was made from {cal.get('setup')!r}")
    if setup is None:
        setup = _recorded_setup(cal)
    ex = build_export(cal, setup)
    target = Path(output) if output else outdir / FORMATS[fmt]
    recorded = cal["inputs"].get("setup") if isinstance(cal.get("inputs"), dict) else None
    # the setup read (--setup, else the one calibrate recorded) is an input too
    inputs = (outdir / "calibration.json", setup_path,
              recorded if isinstance(recorded, str) else None)
    if fmt in FOLDER_FORMATS and target.exists() and not target.is_dir():
        raise InputError(f"-o {target}: exists and is not a folder (--format {fmt} writes a "
                         "folder of files)")
    if fmt == "opencv":
        outputs = [opencv_output(ex, target)]
    elif fmt == "json":
        outputs = [json_output(target, export_json(ex))]
    elif fmt == "mrcal":
        outputs = mrcal_outputs(ex, target)
    elif fmt == "ros":
        outputs, notes = ros_outputs(ex, target)
        ex.notes.extend(notes)
    elif fmt == "colmap":
        outputs = [text_output(target, colmap_text(ex))]
    else:
        import yaml

        chains = kalibr_chains(ex, unit_scale)
        # one file per rigidly linked set, named after its first camera (a safe file name)
        paths = [target] if len(chains) == 1 else [
            inside(target.parent, f"{target.stem}-{safe_stem(g[0])}{target.suffix}")
            for g, _ in chains]
        outputs = [text_output(p, yaml.safe_dump(c, sort_keys=False, default_flow_style=None))
                   for p, (_, c) in zip(paths, chains, strict=True)]
    check_outputs([o.path for o in outputs], force, inputs)
    return write_outputs(outputs, replace=force, inputs=inputs), ex


# ------------------------------------------------------------------------------- CLI
def add_parser(sub) -> None:
    """The ``slrigid export`` subcommand (called by slrigid.cli.build_parser)."""
    e = sub.add_parser("export", help="export OUTDIR/calibration.json to OpenCV, Kalibr, JSON, "
                       "mrcal, ROS camera_info or COLMAP",
                       description="Export the calibration of `slrigid calibrate -o OUTDIR` "
                       "(see docs/export.md).")
    e.add_argument("outdir", metavar="OUTDIR", help="folder holding calibration.json")
    e.add_argument("--format", required=True, choices=tuple(FORMATS),
                   help="opencv (FileStorage YAML), kalibr (camchain.yaml), json, mrcal "
                   "(.cameramodel per camera), ros (camera_info YAML per camera and stereo "
                   "pair) or colmap (cameras.txt)")
    e.add_argument("-o", "--output", default=None, metavar="FILE",
                   help="file (mrcal, ros: folder) to write (default OUTDIR/" + ", ".join(
                       f"{v} for {k}" for k, v in FORMATS.items()) + ")")
    e.add_argument("--setup", default=None, metavar="SETUP",
                   help="the setup.yaml, for fixed joints between cameras (calibration.json "
                   "does not hold fixed poses); default: the setup recorded by calibrate, "
                   "if unchanged")
    e.add_argument("--unit-scale", type=float, default=None, metavar="METRES_PER_UNIT",
                   help="kalibr: metres per length unit when the unit is not m/cm/mm/inch/ft")
    e.add_argument("--force", action="store_true", help="overwrite existing output files")
    e.set_defaults(func=cmd_export)


def cmd_export(args) -> int:
    """Run ``slrigid export``."""
    if args.unit_scale is not None and not (math.isfinite(args.unit_scale)
                                            and args.unit_scale > 0):
        raise InputError(f"--unit-scale {args.unit_scale}: expected a positive number")
    files, ex = write_export(args.outdir, args.format, output=args.output,
                             setup_path=args.setup, force=args.force,
                             unit_scale=args.unit_scale)
    print(f"slrigid export: {len(ex.cameras)} cameras, {len(ex.pairs())} rigidly linked pairs")
    for n in ex.notes:
        print(f"  note: {n}")
    for p in files:
        print(f"  wrote {p}")
    return 0

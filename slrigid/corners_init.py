"""Initial intrinsics and per-image poses from the corners alone (no hints).

This is the first half of Caliber's kinematic estimation: every observation gets its own
``camera_T_target`` before anything is known about the tree.

Intrinsics, per intrinsics group (the views of every camera of the group are pooled):

- **planar targets** (all target points within 1e-4 of the target's extent of a plane):
  Zhang's closed form as OpenCV implements it in ``cv2.initCameraMatrix2D`` (one
  homography per view; principal point at the image centre, square pixels, no skew,
  no distortion). It needs views that are not all parallel to each other.
- **non-planar targets** (>= 6 points per view): the direct linear transform of each view
  (``P = K [R | t]``, RQ decomposition); the median focal length over views, principal point
  at the image centre.

Entries named in the camera's ``fix`` are held at the observations' ``initial`` value, else 0
(FORMATS.md); ``fx``, ``fy``, ``cx``, ``cy`` cannot be fixed without an initial value.

No per-camera nonlinear refinement is done: it is slow next to the whole solve, and where
the closed form is far off it does not help (on the shared ladybug set, Zhang gives 781 px
against 378 at the optimum, and a bundle adjustment of the group's views alone settles near
660: one camera's small boards do not fix the focal length; the rigid chains do).

Poses: ``camera_T_target`` of each observation by PnP with those intrinsics (and the hinted
distortion, if any): ``SOLVEPNP_IPPE`` on planar targets (closed form, the better of its two
solutions), ``SOLVEPNP_SQPNP`` on non-planar ones.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError
from .kinematics import inv_T, make_T

PLANAR_TOL = 1e-4


def plane_frame(points: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
    """``(target_T_plane, plane_points)`` if the points are planar, else ``(None, points)``.

    ``plane_points`` have z = 0 and ``target_T_plane @ [p, 1]`` gives the target points.
    """
    P = np.asarray(points, float)
    c = P.mean(axis=0)
    _, s, vt = np.linalg.svd(P - c)
    extent = max(float(s[0]), 1e-300)
    if s[2] > PLANAR_TOL * extent:
        return None, P
    if np.all(np.abs(P[:, 2] - P[0, 2]) <= PLANAR_TOL * np.ptp(P, axis=0).max()):
        T = make_T(np.eye(3), np.array([0.0, 0.0, P[0, 2]]))
    else:
        R = vt.T.copy()
        if np.linalg.det(R) < 0:
            R[:, 2] = -R[:, 2]
        T = make_T(R, c)
    Q = (P - T[:3, 3]) @ T[:3, :3]
    Q[:, 2] = 0.0
    return T, Q


def camera_matrix(vec: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    d = dict(zip(names, vec, strict=True))
    return np.array([[d["fx"], d.get("s", 0.0), d["cx"]], [0.0, d["fy"], d["cy"]], [0, 0, 1.0]])


def opencv_distortion(vec: np.ndarray, names: tuple[str, ...]) -> np.ndarray | None:
    """OpenCV (k1, k2, p1, p2) from a Cal3DS2-style vector, or None for other models."""
    d = dict(zip(names, vec, strict=True))
    if set(names) != {"fx", "fy", "s", "cx", "cy", "k1", "k2", "p1", "p2"}:
        return None
    return np.array([d["k1"], d["k2"], d["p1"], d["p2"]], float)


def _dlt_focal(target_points: np.ndarray, image_points: np.ndarray) -> float | None:
    """Focal length from the DLT of one non-planar view, or None if degenerate."""
    import cv2

    X = np.asarray(target_points, float)
    x = np.asarray(image_points, float)
    if len(X) < 6:
        return None
    rows = []
    for (a, b, c), (u, v) in zip(X, x, strict=True):
        rows.append([a, b, c, 1, 0, 0, 0, 0, -u * a, -u * b, -u * c, -u])
        rows.append([0, 0, 0, 0, a, b, c, 1, -v * a, -v * b, -v * c, -v])
    _, s, vt = np.linalg.svd(np.asarray(rows))
    if s[-2] < 1e-9 * s[0]:
        return None
    P = vt[-1].reshape(3, 4)
    K = cv2.decomposeProjectionMatrix(P)[0]
    K = K / K[2, 2]
    f = 0.5 * (abs(K[0, 0]) + abs(K[1, 1]))
    return float(f) if np.isfinite(f) and f > 0 else None


def intrinsics_from_corners(problem, group: str, cams, hint: dict | None) -> tuple[np.ndarray, str]:
    """Initial intrinsics vector of one group; and a note saying how it was found."""
    import cv2

    names = cams[0].param_names
    fixed = set(cams[0].fix)
    hint = hint or {}
    for req in ("fx", "fy", "cx", "cy"):
        if req in fixed and req not in hint:
            raise InputError(
                f"{problem.obs.source}: cameras.{cams[0].name}.initial.{req}: `{req}` is fixed "
                "in the setup but has no initial value to be fixed at"
            )
    cam_names = {c.name for c in cams}
    w, h = cams[0].image_size
    planar_obj, planar_img, focals = [], [], []
    for _, _, _, ob in problem.obs.iter_observations():
        if ob.camera not in cam_names or len(ob.image_points) < 4:
            continue
        T, Q = plane_frame(ob.target_points)
        if T is not None:
            planar_obj.append(Q.astype(np.float64))
            planar_img.append(np.asarray(ob.image_points, np.float64))
        else:
            f = _dlt_focal(ob.target_points, ob.image_points)
            if f is not None:
                focals.append(f)
    label = f"intrinsics group {group!r}" if len(cams) > 1 or group != cams[0].name else (
        f"camera {cams[0].name!r}")
    f = None
    how = ""
    if len(planar_obj) >= 2:
        K = cv2.initCameraMatrix2D(planar_obj, planar_img, (int(w), int(h)), 1.0)
        if np.all(np.isfinite(K)) and K[0, 0] > 0:
            f = float(K[0, 0])
            how = f"Zhang's closed form over {len(planar_obj)} planar views"
    if f is None and focals:
        f = float(np.median(focals))
        how = f"DLT over {len(focals)} non-planar views"
    if f is None:
        raise InputError(
            f"{problem.obs.source}: cannot estimate the intrinsics of {label} from the corners: "
            f"it needs >= 2 views of a planar target (or >= 1 of a non-planar one with >= 6 "
            f"points); it has {len(planar_obj)} planar and {len(focals)} usable non-planar views. "
            f"Give cameras.{cams[0].name}.initial or more views"
        )
    start = {"fx": f, "fy": f, "cx": (w - 1) / 2.0, "cy": (h - 1) / 2.0}
    vec = np.array([float(hint[n]) if n in fixed and n in hint else start.get(n, 0.0) for n in names])
    return vec, f"{label}: {how} (f = {f:.6g} px)"


def pose_candidates(K: np.ndarray, dist, target_points, image_points) -> list[np.ndarray]:
    """``camera_T_target`` candidates by PnP, best reprojection first; [] when PnP fails.

    A planar target gives IPPE's two solutions (a small or distant board is often ambiguous
    between a pose and its mirror tilt; the tree's consistency picks between them).
    """
    import cv2

    T_tp, Q = plane_frame(target_points)
    img = np.asarray(image_points, np.float64).reshape(-1, 1, 2)
    if T_tp is not None:
        if len(Q) < 4:
            return []
        flags = cv2.SOLVEPNP_IPPE
    else:
        if len(Q) < 6:
            return []
        flags, T_tp = cv2.SOLVEPNP_SQPNP, np.eye(4)
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(Q.reshape(-1, 1, 3), img, K, dist, flags=flags)
    except cv2.error:
        return []
    out = []
    for rvec, tvec in zip(rvecs[:n], tvecs[:n], strict=True):
        if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
            continue
        R, _ = cv2.Rodrigues(rvec)
        T = make_T(R, np.asarray(tvec, float).ravel()) @ inv_T(T_tp)
        if T[2, 3] > 0:
            out.append(T)
    return out

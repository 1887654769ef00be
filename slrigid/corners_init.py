"""Initial intrinsics and per-image poses from the corners alone (no hints).

This is the first half of Caliber's kinematic estimation: every observation gets its own
``camera_T_target`` before anything is known about the tree.

Intrinsics, per intrinsics group (the views of every camera of the group are pooled):

- **planar targets** (all target points within 1e-4 of the target's extent of a plane):
  Zhang's closed form as OpenCV implements it in ``cv2.initCameraMatrix2D`` (one
  homography per view; principal point at the image centre, square pixels, no skew,
  no distortion). It needs views that are not all parallel to each other. Computed in
  numpy for all views at once (:func:`homographies`, :func:`zhang_focal`): the same
  homographies as ``cv2.findHomography`` (normalised DLT, then the reprojection error
  minimised) and the same closed form.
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
    if len(P) and (P[:, 2] == P[0, 2]).all():  # the usual board: the same result, sooner
        T = make_T(np.eye(3), np.array([0.0, 0.0, P[0, 2]]))
        Q = P - T[:3, 3]
        Q[:, 2] = 0.0
        return T, Q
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


def homographies(objs: list, imgs: list, iterations: int = 10) -> np.ndarray:
    """``image ~ H [X, Y, 1]`` per view (``objs``: (n, 2) plane points, ``imgs``: (n, 2)
    pixels; n >= 4), stacked (V, 3, 3) with ``H[2, 2] = 1``; NaN for a degenerate view.

    As ``cv2.findHomography`` with all points: the DLT on coordinates normalised per axis
    (centroid, mean absolute deviation), then the reprojection error minimised (Gauss-Newton
    here, at most ``iterations`` steps; OpenCV: Levenberg-Marquardt, 10).
    """
    V, nmax = len(objs), max(len(q) for q in objs)
    Q, X, m = np.zeros((V, nmax, 2)), np.zeros((V, nmax, 2)), np.zeros((V, nmax))
    for i, (q, x) in enumerate(zip(objs, imgs, strict=True)):
        Q[i, : len(q)], X[i, : len(q)], m[i, : len(q)] = q, x, 1.0
    cnt = m.sum(axis=1)[:, None]
    with np.errstate(all="ignore"):  # a degenerate view gives inf / nan: dropped below
        cq, cx = (Q * m[..., None]).sum(1) / cnt, (X * m[..., None]).sum(1) / cnt
        sq = cnt / (np.abs(Q - cq[:, None]) * m[..., None]).sum(1)
        sx = cnt / (np.abs(X - cx[:, None]) * m[..., None]).sum(1)
        q, y = (Q - cq[:, None]) * sq[:, None], (X - cx[:, None]) * sx[:, None]
        L = np.zeros((V, nmax, 2, 9))
        L[:, :, 0, 0:2], L[:, :, 0, 2] = q, 1.0
        L[:, :, 1, 3:5], L[:, :, 1, 5] = q, 1.0
        L[:, :, 0, 6:8], L[:, :, 0, 8] = -y[..., :1] * q, -y[..., 0]
        L[:, :, 1, 6:8], L[:, :, 1, 8] = -y[..., 1:] * q, -y[..., 1]
        L = (L * m[..., None, None]).reshape(V, -1, 9)
        bad = ~(np.isfinite(L).all(axis=(1, 2)) & np.isfinite(sq).all(1) & np.isfinite(sx).all(1))
        L[bad] = 0.0
        _, E = np.linalg.eigh(L.transpose(0, 2, 1) @ L)
        Hn = E[:, :, 0].reshape(V, 3, 3)
        Tq = np.zeros((V, 3, 3))
        Tq[:, 0, 0], Tq[:, 1, 1], Tq[:, 2, 2] = sq[:, 0], sq[:, 1], 1.0
        Tq[:, :2, 2] = -cq * sq
        Tx = np.zeros((V, 3, 3))
        Tx[:, 0, 0], Tx[:, 1, 1], Tx[:, 2, 2] = 1.0 / sx[:, 0], 1.0 / sx[:, 1], 1.0
        Tx[:, :2, 2] = cx
        H = Tx @ Hn @ Tq
        H = H / H[:, 2:, 2:]
    bad |= ~np.isfinite(H).all(axis=(1, 2))
    H[bad] = np.eye(3)

    def residual(H):
        w = H[:, None, 2, 0] * Q[..., 0] + H[:, None, 2, 1] * Q[..., 1] + H[:, None, 2, 2]
        u = (H[:, None, 0, 0] * Q[..., 0] + H[:, None, 0, 1] * Q[..., 1] + H[:, None, 0, 2]) / w
        v = (H[:, None, 1, 0] * Q[..., 0] + H[:, None, 1, 1] * Q[..., 1] + H[:, None, 1, 2]) / w
        return np.stack([u - X[..., 0], v - X[..., 1]], axis=-1) * m[..., None], u, v, w

    with np.errstate(all="ignore"):  # a poor view may project to infinity: not taken
        r, u, v, w = residual(H)
        cost = np.einsum("vnk,vnk->v", r, r)
        for _ in range(iterations):
            J = np.zeros((V, nmax, 2, 8))
            qw = Q / w[..., None]
            J[:, :, 0, 0:2], J[:, :, 0, 2] = qw, 1.0 / w
            J[:, :, 1, 3:5], J[:, :, 1, 5] = qw, 1.0 / w
            J[:, :, 0, 6:8], J[:, :, 1, 6:8] = -u[..., None] * qw, -v[..., None] * qw
            J = (J * m[..., None, None]).reshape(V, -1, 8)
            Jt = J.transpose(0, 2, 1)
            A, g = Jt @ J, (Jt @ r.reshape(V, -1, 1))[..., 0]
            A[bad] = np.eye(8)
            try:
                dh = -np.linalg.solve(A + 1e-12 * np.eye(8) * np.trace(A, axis1=1, axis2=2)[:, None, None],
                                      g[..., None])[..., 0]
            except np.linalg.LinAlgError:
                break
            Hn = H.reshape(V, 9).copy()
            Hn[:, :8] += dh
            Hn = Hn.reshape(V, 3, 3)
            rn, un, vn, wn = residual(Hn)
            cn = np.einsum("vnk,vnk->v", rn, rn)
            better = (cn < cost) & ~bad
            if not better.any():
                break
            gain = (cost - cn) / np.maximum(cost, 1e-300)
            H[better], cost[better] = Hn[better], cn[better]
            r[better], u[better], v[better], w[better] = rn[better], un[better], vn[better], wn[better]
            if not (gain[better] > 1e-10).any():
                break
    H[bad] = np.nan
    return H


def zhang_focal(H: np.ndarray, image_size) -> float:
    """OpenCV's ``initCameraMatrix2D`` (aspect ratio 1) from homographies (V, 3, 3): the
    principal point at the image centre, ``1 / f^2`` by least squares from the orthogonality
    of each view's (h1, h2) and of its diagonals; ``f`` the mean of the x and y focal lengths."""
    w, h = image_size
    c = np.array([(w - 1) * 0.5 if w else 0.5, (h - 1) * 0.5 if h else 0.5])
    H = np.array(H, float)
    H[:, :2, :] -= c[None, :, None] * H[:, 2:3, :]
    a, b = H[:, :, 0], H[:, :, 1]
    d1, d2 = (a + b) * 0.5, (a - b) * 0.5
    a, b, d1, d2 = (x / np.linalg.norm(x, axis=1, keepdims=True) for x in (a, b, d1, d2))
    A = np.stack([a[:, 0] * b[:, 0], a[:, 1] * b[:, 1], d1[:, 0] * d2[:, 0], d1[:, 1] * d2[:, 1]],
                 axis=1).reshape(-1, 2)
    rhs = np.stack([-a[:, 2] * b[:, 2], -d1[:, 2] * d2[:, 2]], axis=1).reshape(-1)
    f, *_ = np.linalg.lstsq(A, rhs, rcond=None)
    with np.errstate(divide="ignore"):
        fx, fy = np.sqrt(np.abs(1.0 / f))
    return float((fx + fy) / 2.0)


class PlaneFrames(dict):
    """:func:`plane_frame` of each observation's target points, memoised by
    ``(configuration, index)`` (the intrinsics and the PnP both need it); and the planar
    views' :func:`homographies`."""

    def __init__(self):
        super().__init__()
        self.H: dict = {}

    def get_frame(self, ci: int, oi: int, ob):
        r = self.get((ci, oi))
        if r is None:
            r = self[(ci, oi)] = plane_frame(ob.target_points)
        return r

    def homographies(self, problem, keys: list) -> np.ndarray:
        """Homographies (V, 3, 3) of the planar views ``keys`` (``(configuration, index)``),
        those not known yet computed together."""
        missing = [k for k in keys if k not in self.H]
        if missing:
            obs = problem.obs.configurations
            objs = [self.get_frame(ci, oi, obs[ci].observations[oi])[1][:, :2] for ci, oi in missing]
            imgs = [np.asarray(obs[ci].observations[oi].image_points, np.float64)
                    for ci, oi in missing]
            self.H.update(zip(missing, homographies(objs, imgs), strict=True))
        return np.array([self.H[k] for k in keys]).reshape(-1, 3, 3)

    def planar_views(self, problem, cam_names) -> list:
        """``(configuration, index)`` of the views of those cameras with >= 4 points of a
        planar target."""
        return [(ci, oi) for ci, oi, _, ob in problem.obs.iter_observations()
                if ob.camera in cam_names and len(ob.image_points) >= 4
                and self.get_frame(ci, oi, ob)[0] is not None]


def intrinsics_from_corners(problem, group: str, cams, hint: dict | None,
                            planes: PlaneFrames | None = None, distortion: bool = True,
                            ) -> tuple[np.ndarray, str]:
    """Initial intrinsics vector of one group; and a note saying how it was found.
    ``distortion``: estimate ``k1`` (``k2``) and undistort before Zhang's closed form
    (:func:`_division_start`); False: a pinhole estimate, distortion 0."""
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
    planar, focals = [], []
    planes = PlaneFrames() if planes is None else planes
    for ci, oi, _, ob in problem.obs.iter_observations():
        if ob.camera not in cam_names or len(ob.image_points) < 4:
            continue
        T, _Q = planes.get_frame(ci, oi, ob)
        if T is not None:
            planar.append((ci, oi))
        else:
            f = _dlt_focal(ob.target_points, ob.image_points)
            if f is not None:
                focals.append(f)
    label = f"intrinsics group {group!r}" if len(cams) > 1 or group != cams[0].name else (
        f"camera {cams[0].name!r}")
    f, wide = None, None
    how = ""
    if len(planar) >= 2:
        H = planes.homographies(problem, planar)
        H = H[np.isfinite(H).all(axis=(1, 2))]
        fz = zhang_focal(H, (int(w), int(h))) if len(H) >= 2 else np.nan
        if np.isfinite(fz) and fz > 0:
            f = fz
            how = f"Zhang's closed form over {len(planar)} planar views"
            wide = _division_start(problem, planes, planar, cams[0], f) if distortion else None
            if wide is not None:
                f, radial, lam = wide
                ks = ", ".join(f"{n} {x:.3g}" for n, x in radial.items())
                how += (f", the corners undistorted by Fitzgibbon's division model (lambda "
                        f"{lam:.3g} per half-diagonal squared; {ks})")
    if f is None and focals:
        f = float(np.median(focals))
        how = f"DLT over {len(focals)} non-planar views"
    if f is None:
        raise InputError(
            f"{problem.obs.source}: cannot estimate the intrinsics of {label} from the corners: "
            f"it needs >= 2 views of a planar target (or >= 1 of a non-planar one with >= 6 "
            f"points); it has {len(planar)} planar and {len(focals)} usable non-planar views. "
            f"Give cameras.{cams[0].name}.initial or more views"
        )
    start = {"fx": f, "fy": f, "cx": (w - 1) / 2.0, "cy": (h - 1) / 2.0}
    if wide is not None:
        start.update(radial)
    vec = np.array([float(hint[n]) if n in fixed and n in hint else start.get(n, 0.0) for n in names])
    return vec, f"{label}: {how} (f = {f:.6g} px)"


#: half-diagonal / Zhang's pinhole f below which a lens is too narrow for its distortion to
#: bias f (half field of view under 17 deg: k1 r^2 < 0.09 k1 at the image corner)
NARROW = 0.3


def _division_start(problem, planes: PlaneFrames, planar: list, cam, f: float):
    """For a lens with a free ``k1`` in a radial-polynomial model: the division-model lambda
    of its planar views (:mod:`slrigid.division`), Zhang's f from the undistorted corners,
    and the free ``k1`` (``k2``) matching the division model. ``(f, {name: value},
    lambda)``, or None (a fixed or absent ``k1``, a narrow lens, or an estimate that fails).
    Zhang's f from the distorted corners (``f``) is biased long by barrel distortion (the
    shared ladybug: 781 px against 378; a synthetic 694 px phone camera: 823), and the bias
    hides the lens's width, so only lenses that look narrower than :data:`NARROW` even so
    are left out (the shared stereo pair, 0.11 and 0.23; the gantry, 0.20)."""
    from .division import division_lambda, radial_from_division, undistort

    names = cam.param_names
    ks = [n for n in ("k1", "k2") if n in names and n not in cam.fix]
    w, h = cam.image_size
    S = 0.5 * float(np.hypot(w, h))
    if cam.model not in ("Cal3DS2", "radial6") or "k1" not in ks or S / f < NARROW:
        return None
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    obs = problem.obs.configurations
    objs = [planes.get_frame(ci, oi, obs[ci].observations[oi])[1][:, :2] for ci, oi in planar]
    imgs = [np.asarray(obs[ci].observations[oi].image_points, np.float64) for ci, oi in planar]
    lam = division_lambda(list(zip(objs, imgs, strict=True)), c, S)
    und = [undistort(x, lam, c, S) for x in imgs]
    H = homographies(objs, und)
    H = H[np.isfinite(H).all(axis=(1, 2))]
    fd = zhang_focal(H, (int(w), int(h))) if len(H) >= 2 else np.nan
    if not (np.isfinite(fd) and fd > 0):
        return None
    radii = np.concatenate([np.linalg.norm((x - c) / S, axis=1) for x in imgs])
    k = radial_from_division(lam, radii, fd, S, n_terms=len(ks))
    if not np.all(np.isfinite(k)):
        return None
    return float(fd), dict(zip(ks, map(float, k), strict=True)), lam


def pose_candidates(K: np.ndarray, dist, target_points, image_points,
                    plane=None) -> list[np.ndarray]:
    """``camera_T_target`` candidates by PnP, best reprojection first; [] when PnP fails.

    A planar target gives IPPE's two solutions (a small or distant board is often ambiguous
    between a pose and its mirror tilt; the tree's consistency picks between them).
    ``plane``: :func:`plane_frame` of the target points, if already known.

    One view at a time, by OpenCV. ``initialize.observation_poses`` poses the planar views
    of all cameras in one batch by :func:`slrigid.ippe.pose_candidates_cameras` (the same
    candidates, vectorised; ``tests/test_ippe.py`` holds the two to 1e-6) and calls this for
    the non-planar ones (``SOLVEPNP_SQPNP``).
    """
    import cv2

    T_tp, Q = plane_frame(target_points) if plane is None else plane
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
    plane_T_target = inv_T(T_tp)
    for rvec, tvec in zip(rvecs[:n], tvecs[:n], strict=True):
        if not (np.isfinite(rvec).all() and np.isfinite(tvec).all()):
            continue
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = tvec.ravel()
        T = T @ plane_T_target
        if T[2, 3] > 0:
            out.append(T)
    return out

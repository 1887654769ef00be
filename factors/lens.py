"""Factors layer: camera lens models, vectorised projection with analytic Jacobians (pure numpy).

Every model maps points in the camera frame (camera looks down +z) to pixels with
(0, 0) at the centre of the top-left pixel (OpenCV convention).

``Cal3DS2`` matches GTSAM's ``Cal3DS2`` (and OpenCV's k1, k2, p1, p2 model plus skew):

.. math::

    x = X/Z,\\; y = Y/Z,\\; r^2 = x^2 + y^2,\\; g = 1 + k_1 r^2 + k_2 r^4 \\\\
    x_d = g x + 2 p_1 x y + p_2 (r^2 + 2x^2),\\;
    y_d = g y + p_1 (r^2 + 2 y^2) + 2 p_2 x y \\\\
    u = f_x x_d + s y_d + c_x,\\; v = f_y y_d + c_y

Parameter vector: ``[fx, fy, s, cx, cy, k1, k2, p1, p2]`` (GTSAM's order).

``radial6`` is Caliber's lens model: ``g = 1 + k1 r^2 + ... + k6 r^12``, no tangential
terms; parameter vector ``[fx, fy, s, cx, cy, k1, ..., k6]``.

``Cal3Fisheye`` matches GTSAM's ``Cal3Fisheye`` (OpenCV's ``cv2.fisheye``, equidistant):
``theta = atan2(sqrt(X^2 + Y^2), Z)``, ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 +
k3 theta^6 + k4 theta^8)``, ``(x_d, y_d) = theta_d (X, Y) / sqrt(X^2 + Y^2)``, then the
same affine map as above; parameter vector ``[fx, fy, s, cx, cy, k1, k2, k3, k4]``.
Computed from the 3-D point, so points at or beyond 90 degrees from the axis project too.

``Cal3Unified`` matches GTSAM's ``Cal3Unified`` (Mei's unified omnidirectional model):
the point goes to the unit sphere, is re-projected from a centre ``xi`` behind the sphere's
centre, ``(m_x, m_y) = (X, Y) / (Z + xi |P|)``, and then distorted and mapped exactly like
``Cal3DS2``; parameter vector ``[fx, fy, s, cx, cy, k1, k2, p1, p2, xi]``. With ``xi = 0``
it is ``Cal3DS2``.

See docs/lens_models.md.
"""

from __future__ import annotations

import numpy as np


def _param_jacobian(dim: int, params, xd, yd, dxd_dk, dyd_dk) -> np.ndarray:
    """d(u, v)/d params (N, 2, dim) of ``u = fx xd + s yd + cx, v = fy yd + cy`` with the
    distortion parameters' derivatives ``dxd_dk``, ``dyd_dk`` (N, dim - 5)."""
    fx, fy, s = params[0], params[1], params[2]
    Jp = np.zeros((len(xd), 2, dim))
    Jp[:, 0, 0] = xd
    Jp[:, 0, 2] = yd
    Jp[:, 0, 3] = 1.0
    Jp[:, 1, 1] = yd
    Jp[:, 1, 4] = 1.0
    Jp[:, 0, 5:] = fx * dxd_dk + s * dyd_dk
    Jp[:, 1, 5:] = fy * dyd_dk
    return Jp


class LensModel:
    """A projection model: ``project(params, pts_in_cam) -> (uv, J_params, J_pts)``."""

    name: str = ""
    param_names: tuple[str, ...] = ()

    @property
    def dim(self) -> int:
        return len(self.param_names)

    def distort(self, params, x, y, want_jac):  # pragma: no cover - interface
        raise NotImplementedError

    def project(self, params: np.ndarray, pts_in_cam: np.ndarray, want_jac: bool = True):
        """Project camera-frame points.

        Parameters
        ----------
        params : ndarray, shape (P,)
        pts_in_cam : ndarray, shape (N, 3)
        want_jac : bool

        Returns
        -------
        uv : ndarray, shape (N, 2) [px]
        J_params : ndarray, shape (N, 2, P) or None
        J_pts : ndarray, shape (N, 2, 3) or None
        """
        X, Y, Z = pts_in_cam[:, 0], pts_in_cam[:, 1], pts_in_cam[:, 2]
        iz = 1.0 / Z
        x = X * iz
        y = Y * iz
        fx, fy, s, cx, cy = params[:5]
        xd, yd, jd = self.distort(params, x, y, want_jac)
        uv = np.empty((len(X), 2))
        uv[:, 0] = fx * xd + s * yd + cx
        uv[:, 1] = fy * yd + cy
        if not want_jac:
            return uv, None, None
        dxd_dx, dxd_dy, dyd_dx, dyd_dy, dxd_dk, dyd_dk = jd
        n = len(X)
        Jp = _param_jacobian(self.dim, params, xd, yd, dxd_dk, dyd_dk)
        # d(u, v)/d(x, y)
        du_dx = fx * dxd_dx + s * dyd_dx
        du_dy = fx * dxd_dy + s * dyd_dy
        dv_dx = fy * dyd_dx
        dv_dy = fy * dyd_dy
        # d(x, y)/d(X, Y, Z)
        Jx = np.zeros((n, 2, 3))
        Jx[:, 0, 0] = du_dx * iz
        Jx[:, 0, 1] = du_dy * iz
        Jx[:, 0, 2] = -(du_dx * x + du_dy * y) * iz
        Jx[:, 1, 0] = dv_dx * iz
        Jx[:, 1, 1] = dv_dy * iz
        Jx[:, 1, 2] = -(dv_dx * x + dv_dy * y) * iz
        return uv, Jp, Jx


class Cal3DS2Model(LensModel):
    name = "Cal3DS2"
    param_names = ("fx", "fy", "s", "cx", "cy", "k1", "k2", "p1", "p2")

    def distort(self, params, x, y, want_jac):
        k1, k2, p1, p2 = params[5:9]
        xx, yy, xy = x * x, y * y, x * y
        r2 = xx + yy
        r4 = r2 * r2
        g = 1.0 + k1 * r2 + k2 * r4
        xd = g * x + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
        yd = g * y + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy
        if not want_jac:
            return xd, yd, None
        dg = 2.0 * k1 + 4.0 * k2 * r2  # dg/dx = dg * x
        dxd_dx = g + dg * xx + 2.0 * p1 * y + 6.0 * p2 * x
        dxd_dy = dg * xy + 2.0 * p1 * x + 2.0 * p2 * y
        dyd_dx = dg * xy + 2.0 * p1 * x + 2.0 * p2 * y
        dyd_dy = g + dg * yy + 6.0 * p1 * y + 2.0 * p2 * x
        dxd_dk = np.stack([x * r2, x * r4, 2.0 * xy, r2 + 2.0 * xx], axis=1)
        dyd_dk = np.stack([y * r2, y * r4, r2 + 2.0 * yy, 2.0 * xy], axis=1)
        return xd, yd, (dxd_dx, dxd_dy, dyd_dx, dyd_dy, dxd_dk, dyd_dk)


class Radial6Model(LensModel):
    name = "radial6"
    param_names = ("fx", "fy", "s", "cx", "cy", "k1", "k2", "k3", "k4", "k5", "k6")

    def distort(self, params, x, y, want_jac):
        k = params[5:11]
        r2 = x * x + y * y
        powers = np.stack([r2 ** (i + 1) for i in range(6)], axis=1)  # r^2 .. r^12
        g = 1.0 + powers @ k
        xd = g * x
        yd = g * y
        if not want_jac:
            return xd, yd, None
        # dg/dr2 = sum_i (i+1) k_i r2^i
        dg_dr2 = sum((i + 1) * k[i] * r2**i for i in range(6))
        dxd_dx = g + 2.0 * x * x * dg_dr2
        dxd_dy = 2.0 * x * y * dg_dr2
        dyd_dx = dxd_dy
        dyd_dy = g + 2.0 * y * y * dg_dr2
        dxd_dk = x[:, None] * powers
        dyd_dk = y[:, None] * powers
        return xd, yd, (dxd_dx, dxd_dy, dyd_dx, dyd_dy, dxd_dk, dyd_dk)


class SphericalLensModel(LensModel):
    """A model whose distortion needs the 3-D point (not only ``X/Z, Y/Z``).

    Subclasses implement ``distort3(params, pts, want_jac) -> (xd, yd, (J_pts, J_k))``
    with ``J_pts`` (N, 2, 3) = d(xd, yd)/d(X, Y, Z) and ``J_k`` (N, 2, P-5).
    """

    def distort3(self, params, pts, want_jac):  # pragma: no cover - interface
        raise NotImplementedError

    def project(self, params: np.ndarray, pts_in_cam: np.ndarray, want_jac: bool = True):
        fx, fy, s, cx, cy = params[:5]
        xd, yd, jd = self.distort3(params, pts_in_cam, want_jac)
        uv = np.empty((len(xd), 2))
        uv[:, 0] = fx * xd + s * yd + cx
        uv[:, 1] = fy * yd + cy
        if not want_jac:
            return uv, None, None
        Dp, Dk = jd
        n = len(xd)
        Jp = _param_jacobian(self.dim, params, xd, yd, Dk[:, 0], Dk[:, 1])
        Jx = np.empty((n, 2, 3))
        Jx[:, 0] = fx * Dp[:, 0] + s * Dp[:, 1]
        Jx[:, 1] = fy * Dp[:, 1]
        return uv, Jp, Jx


class Cal3FisheyeModel(SphericalLensModel):
    name = "Cal3Fisheye"
    param_names = ("fx", "fy", "s", "cx", "cy", "k1", "k2", "k3", "k4")

    def distort3(self, params, pts, want_jac):
        k1, k2, k3, k4 = params[5:9]
        X, Y, Z = pts[:, 0], pts[:, 1], pts[:, 2]
        rho2 = X * X + Y * Y
        rho = np.sqrt(rho2)
        th = np.arctan2(rho, Z)
        t2 = th * th
        D = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
        thd = th * D
        # c = theta_d / rho; on the axis (rho -> 0, Z > 0) its limit is 1/Z
        axis = rho <= 1e-12 * np.abs(Z)
        safe = np.where(axis, 1.0, rho)
        c = np.where(axis, 1.0 / Z, thd / safe)
        xd = c * X
        yd = c * Y
        if not want_jac:
            return xd, yd, None
        R2 = rho2 + Z * Z
        dthd = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))
        # dc/dX = X h, dc/dY = Y h, dc/dZ = -dthd / R2
        h = np.where(axis, (2.0 * k1 - 2.0 / 3.0) / Z**3, (dthd * Z / R2 - c) / (safe * safe))
        dcZ = -dthd / R2
        n = len(X)
        Dp = np.empty((n, 2, 3))
        Dp[:, 0, 0] = c + X * X * h
        Dp[:, 0, 1] = X * Y * h
        Dp[:, 0, 2] = X * dcZ
        Dp[:, 1, 0] = Dp[:, 0, 1]
        Dp[:, 1, 1] = c + Y * Y * h
        Dp[:, 1, 2] = Y * dcZ
        # d theta_d / d k_i = theta^(2i+1); xd = theta_d X / rho
        a = np.where(axis, 1.0 / Z, th / safe)  # theta / rho
        tp = np.stack([t2, t2 * t2, t2**3, t2**4], axis=1)
        Dk = np.empty((n, 2, 4))
        Dk[:, 0] = (a * X)[:, None] * tp
        Dk[:, 1] = (a * Y)[:, None] * tp
        return xd, yd, (Dp, Dk)


class Cal3UnifiedModel(SphericalLensModel):
    name = "Cal3Unified"
    param_names = ("fx", "fy", "s", "cx", "cy", "k1", "k2", "p1", "p2", "xi")
    _ds2 = Cal3DS2Model()

    def distort3(self, params, pts, want_jac):
        xi = params[9]
        X, Y, Z = pts[:, 0], pts[:, 1], pts[:, 2]
        nrm = np.sqrt(X * X + Y * Y + Z * Z)
        den = Z + xi * nrm
        iden = 1.0 / den
        mx = X * iden
        my = Y * iden
        xd, yd, jd = self._ds2.distort(params, mx, my, want_jac)
        if not want_jac:
            return xd, yd, None
        dxd_dx, dxd_dy, dyd_dx, dyd_dy, dxd_dk, dyd_dk = jd
        n = len(X)
        # d(mx, my)/d(X, Y, Z): m = (X, Y) / den, d den = xi P / |P| + e_z
        g = xi / nrm
        dden = np.stack([g * X, g * Y, 1.0 + g * Z], axis=1)  # (N, 3)
        Dm = np.zeros((n, 2, 3))
        Dm[:, 0, 0] = iden
        Dm[:, 1, 1] = iden
        Dm[:, 0] -= (mx * iden)[:, None] * dden
        Dm[:, 1] -= (my * iden)[:, None] * dden
        A = np.empty((n, 2, 2))
        A[:, 0, 0] = dxd_dx
        A[:, 0, 1] = dxd_dy
        A[:, 1, 0] = dyd_dx
        A[:, 1, 1] = dyd_dy
        Dp = np.einsum("nij,njk->nik", A, Dm)
        dm_dxi = -np.stack([mx, my], axis=1) * (nrm * iden)[:, None]  # (N, 2)
        Dk = np.empty((n, 2, 5))
        Dk[:, 0, :4] = dxd_dk
        Dk[:, 1, :4] = dyd_dk
        Dk[:, :, 4] = np.einsum("nij,nj->ni", A, dm_dxi)
        return xd, yd, (Dp, Dk)


MODELS: dict[str, LensModel] = {
    m.name: m for m in (Cal3DS2Model(), Radial6Model(), Cal3FisheyeModel(), Cal3UnifiedModel())
}


def get_model(name: str) -> LensModel:
    return MODELS[name]


def from_cal3ds2(name: str, ds2: np.ndarray, max_angle: float = np.radians(60.0)) -> np.ndarray:
    """A start for model ``name`` from Cal3DS2 parameters ``ds2`` (e.g. a Cal3DS2 optimum).

    ``Cal3DS2``: unchanged. ``Cal3Unified``: the same with ``xi = 0`` (the same lens
    exactly). ``radial6``: fx .. cy, k1, k2, zeros (p1, p2 dropped). ``Cal3Fisheye``: fx .. cy
    and k1 .. k4 fitted by linear least squares to Cal3DS2's radial curve
    ``theta -> tan(theta) g(tan(theta))`` for off-axis angles up to ``max_angle`` [rad]
    (tangential terms dropped).
    """
    ds2 = np.asarray(ds2, dtype=float)
    if name == "Cal3DS2":
        return ds2.copy()
    if name == "Cal3Unified":
        return np.concatenate([ds2, [0.0]])
    if name == "radial6":
        return np.concatenate([ds2[:7], np.zeros(4)])
    if name == "Cal3Fisheye":
        k1, k2 = ds2[5:7]
        th = np.linspace(1e-3, max_angle, 200)
        r = np.tan(th)
        rd = r * (1.0 + k1 * r**2 + k2 * r**4)
        A = np.stack([th ** (2 * i + 3) for i in range(4)], axis=1)  # theta^3 .. theta^9
        k, *_ = np.linalg.lstsq(A, rd - th, rcond=None)
        return np.concatenate([ds2[:5], k])
    raise KeyError(name)

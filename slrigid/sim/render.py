"""sim layer: synthetic board images from a known Cal3DS2 camera, for testing the corner detector.

Each output pixel is traced back through the exact lens model: its pixel coordinates are
un-skewed, un-distorted (Newton's method on GTSAM's Cal3DS2 distortion, to 1e-12), turned
into a ray, intersected with the board plane ``z = 0`` of the board frame, and looked up in a
high-resolution board texture with ``cv2.remap`` (bilinear). The pixel is the mean of
``supersample x supersample`` such samples spread over its area (a box filter: the sensor
integrates light over the pixel), then the image is blurred (Gaussian, ``blur_px``) and
Gaussian noise of ``noise_gray`` grey levels is added.

Pixel convention (docs/conventions.md §4): pixel ``(i, j)`` (column, row) covers
``[i - 0.5, i + 0.5] x [j - 0.5, j + 0.5]``, its centre is ``(i, j)``; the sample points of
pixel ``i`` are ``i - 0.5 + (k + 0.5) / S`` for ``k = 0 .. S-1``. ``cv2.remap`` uses the same
centre convention for the texture: texel ``(a, b)`` has its centre at map value ``(a, b)``.
:func:`true_corners` gives the exact projections of the board's corners in that convention,
the reference against which detected corners are compared.
"""

from __future__ import annotations

import numpy as np

from ..factors.lens import get_model
from ..io.detect import BoardSpec

__all__ = ["render_board", "true_corners", "undistort_normalized"]


def _distort(k: np.ndarray, x: np.ndarray, y: np.ndarray):
    k1, k2, p1, p2 = k[5:9]
    r2 = x * x + y * y
    g = 1 + k1 * r2 + k2 * r2 * r2
    xd = g * x + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = g * y + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def undistort_normalized(K: np.ndarray, xd: np.ndarray, yd: np.ndarray, iters: int = 50):
    """Invert the Cal3DS2 distortion: normalised distorted -> undistorted coordinates.

    Newton's method with the analytic 2x2 Jacobian. Raises ValueError if it does not
    converge to 1e-12 (a pixel outside the region where the distortion is invertible).
    """
    k1, k2, p1, p2 = K[5:9]
    x, y = xd.copy(), yd.copy()
    for _ in range(iters):
        fx_, fy_ = _distort(K, x, y)
        ex, ey = fx_ - xd, fy_ - yd
        if max(np.max(np.abs(ex)), np.max(np.abs(ey))) < 1e-13:
            break
        r2 = x * x + y * y
        g = 1 + k1 * r2 + k2 * r2 * r2
        dg = 2 * k1 + 4 * k2 * r2  # dg/d(r2) * 2
        a = g + x * x * dg + 2 * p1 * y + 6 * p2 * x  # dxd/dx
        b = x * y * dg + 2 * p1 * x + 2 * p2 * y  # dxd/dy
        c = x * y * dg + 2 * p1 * x + 2 * p2 * y  # dyd/dx
        d = g + y * y * dg + 6 * p1 * y + 2 * p2 * x  # dyd/dy
        det = a * d - b * c
        x = x - (d * ex - b * ey) / det
        y = y - (-c * ex + a * ey) / det
    fx_, fy_ = _distort(K, x, y)
    err = max(np.max(np.abs(fx_ - xd)), np.max(np.abs(fy_ - yd)))
    if not err < 1e-12:
        raise ValueError(f"undistortion did not converge (max error {err:.3g}): the "
                         "distortion is not invertible over the whole image")
    return x, y


def true_corners(K: np.ndarray, camera_T_board: np.ndarray, spec: BoardSpec) -> np.ndarray:
    """Exact pixel positions of every corner of ``spec`` (shape (n_corners, 2))."""
    pts = spec.target_points()
    pc = pts @ camera_T_board[:3, :3].T + camera_T_board[:3, 3]
    uv, _, _ = get_model("Cal3DS2").project(np.asarray(K, float), pc, want_jac=False)
    return uv


def render_board(K: np.ndarray, image_size: tuple[int, int], camera_T_board: np.ndarray,
                 spec: BoardSpec, *, blur_px: float = 0.8, noise_gray: float = 2.0,
                 supersample: int = 4, px_per_square: int = 96, background: int = 128,
                 rng: np.random.Generator | None = None) -> np.ndarray:
    """Render a gray uint8 image (H, W) of ``spec`` seen by a Cal3DS2 camera.

    Parameters
    ----------
    K : array (9,)
        ``[fx, fy, s, cx, cy, k1, k2, p1, p2]`` (GTSAM Cal3DS2 order).
    image_size : (W, H) [px]
    camera_T_board : (4, 4)
        Maps board coordinates (board plane z = 0) into the camera frame.
    blur_px : float
        Gaussian blur sigma [px] (0: none).
    noise_gray : float
        Gaussian noise sigma [grey levels of 255].
    supersample : int
        Samples per pixel side (box filter over the pixel).
    px_per_square : int
        Texture resolution.
    background : int
        Grey level where the ray misses the board texture (or points away from it).
    """
    import cv2

    K = np.asarray(K, dtype=float)
    W, H = (int(v) for v in image_size)
    S = int(supersample)
    fx, fy, s, cx, cy = K[:5]
    off = (np.arange(S) + 0.5) / S - 0.5
    us = (np.arange(W)[:, None] + off[None, :]).ravel()  # (W*S,) sample columns
    vs = (np.arange(H)[:, None] + off[None, :]).ravel()  # (H*S,) sample rows
    R, t = camera_T_board[:3, :3], camera_T_board[:3, 3]
    o = -R.T @ t  # camera centre in the board frame
    tex, (ox, oy), ppu = spec.texture(px_per_square)
    mapx = np.empty((len(vs), len(us)), np.float32)
    mapy = np.empty_like(mapx)
    rows_per_chunk = max(1, (1 << 15) // len(us))  # chunks that stay in cache
    for r0 in range(0, len(vs), rows_per_chunk):
        v = np.repeat(vs[r0 : r0 + rows_per_chunk], len(us))
        u = np.tile(us, len(v) // len(us))
        yd = (v - cy) / fy
        xd = (u - cx - s * yd) / fx
        x, y = undistort_normalized(K, xd, yd)
        # ray p = lam (x, y, 1) in the camera; in the board frame q = o + lam R^T d; q_z = 0
        dirs = np.stack([x, y, np.ones_like(x)], axis=-1) @ R  # rows: R^T d
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = -o[2] / dirs[:, 2]
            mx = ox + (o[0] + lam * dirs[:, 0]) * ppu
            my = oy + (o[1] + lam * dirs[:, 1]) * ppu
        bad = ~(lam > 0) | ~np.isfinite(mx) | ~np.isfinite(my)
        mx[bad] = -1e6
        my[bad] = -1e6
        n = len(v) // len(us)
        mapx[r0 : r0 + n] = mx.reshape(n, len(us))
        mapy[r0 : r0 + n] = my.reshape(n, len(us))
    samples = cv2.remap(tex.astype(np.float32), mapx, mapy, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=float(background))
    img = samples.reshape(H, S, W, S).mean(axis=(1, 3))
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px, borderType=cv2.BORDER_REPLICATE)
    if noise_gray > 0:
        rng = np.random.default_rng(0) if rng is None else rng
        img = img + rng.normal(0.0, noise_gray, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)

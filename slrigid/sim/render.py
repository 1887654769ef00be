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

Boards: chessboard and ChArUco (``io.detect.BoardSpec.texture``), and the circle grids and
Kalibr's AprilGrid of ``io.boards`` (:func:`board_texture`: exact area coverage of each
texel by the circles, 4 x 4 samples per texel at their rims, and by the tags' and corner
squares' rectangles; an AprilGrid's y is up the page, as Kalibr prints it, and its tags can
be left blank to test partial views).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from ..factors.lens import get_model
from ..io.boards import APRILGRID_BORDER_BITS, AprilGrid, CircleGrid
from ..io.detect import BoardSpec

__all__ = ["board_texture", "render_board", "tag36h11_bits", "true_corners",
           "undistort_normalized"]

AnyBoard = BoardSpec | CircleGrid | AprilGrid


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


def true_corners(K: np.ndarray, camera_T_board: np.ndarray, spec: AnyBoard) -> np.ndarray:
    """Exact pixel positions of every corner (circle centre, tag corner) of ``spec``, shape
    (n_corners, 2)."""
    pts = spec.target_points()
    pc = pts @ camera_T_board[:3, :3].T + camera_T_board[:3, 3]
    uv, _, _ = get_model("Cal3DS2").project(np.asarray(K, float), pc, want_jac=False)
    return uv


def tag36h11_bits(tag: int) -> np.ndarray:
    """The 6x6 data bits of tag36h11 tag ``tag`` as Kalibr prints it (1 = black), row 0 at the
    top of the page: OpenCV's ``generateImageMarker`` bitmap turned by 180 degrees (see
    ``AprilGrid.corner_ids``)."""
    import cv2

    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    img = cv2.aruco.generateImageMarker(d, int(tag), 8, borderBits=1)
    return np.rot90(img[1:7, 1:7] == 0, 2).astype(np.uint8)


def _rect_coverage(cov: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> None:
    """Add the exact area fraction of the rectangle [x0, x1] x [y0, y1] (texel *edge*
    coordinates: texel (a, b) covers [a, a+1] x [b, b+1]) to every texel of ``cov``."""
    h, w = cov.shape
    a0, a1 = max(0, int(np.floor(x0))), min(w, int(np.ceil(x1)))
    b0, b1 = max(0, int(np.floor(y0))), min(h, int(np.ceil(y1)))
    if a1 <= a0 or b1 <= b0:
        return
    a = np.arange(a0, a1)
    b = np.arange(b0, b1)
    cx = np.clip(np.minimum(a + 1, x1) - np.maximum(a, x0), 0, 1)
    cy = np.clip(np.minimum(b + 1, y1) - np.maximum(b, y0), 0, 1)
    cov[b0:b1, a0:a1] += np.outer(cy, cx)


def _disk_coverage(cov: np.ndarray, xc: float, yc: float, radius: float, sub: int = 4) -> None:
    """Add the area fraction of a disk (edge coordinates) to ``cov``: ``sub x sub`` samples
    per texel, each with a one-sample-wide linear ramp across the rim."""
    h, w = cov.shape
    a0, a1 = max(0, int(np.floor(xc - radius - 1))), min(w, int(np.ceil(xc + radius + 1)))
    b0, b1 = max(0, int(np.floor(yc - radius - 1))), min(h, int(np.ceil(yc + radius + 1)))
    if a1 <= a0 or b1 <= b0:
        return
    off = (np.arange(sub) + 0.5) / sub
    xs = (np.arange(a0, a1)[:, None] + off[None, :]).ravel()
    ys = (np.arange(b0, b1)[:, None] + off[None, :]).ravel()
    d = np.hypot(xs[None, :] - xc, ys[:, None] - yc)
    c = np.clip((radius - d) * sub + 0.5, 0.0, 1.0)
    cov[b0:b1, a0:a1] += c.reshape(b1 - b0, sub, a1 - a0, sub).mean(axis=(1, 3))


def board_texture(spec: AnyBoard, px_per_square: int = 96, *,
                  hidden_tags: Iterable[int] = (),
                  circle_diameter: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A high-resolution picture of the board and where the board frame lies on it.

    Returns
    -------
    image : ndarray (H, W) uint8
        Black (0) on white (255).
    A : ndarray (2, 3)
        Board (x, y, 1) [length unit] -> texel coordinates in ``cv2.remap``'s convention
        (texel centres at integers).

    ``px_per_square``: texels per square (chessboard, ChArUco), per SPACING (circle grids),
    per half tag (AprilGrid: ``2 px_per_square`` texels per TAG_SIZE). ``hidden_tags``:
    AprilGrid tags left blank (white; their corner squares stay), e.g. to test partial
    views. ``circle_diameter``: circle grids' circle diameter [length unit] (default
    SPACING / 2).
    """
    if isinstance(spec, BoardSpec):
        img, (ox, oy), ppu = spec.texture(px_per_square)
        return img, np.array([[ppu, 0.0, ox], [0.0, ppu, oy]])
    if isinstance(spec, CircleGrid):
        ppu = px_per_square / spec.spacing
        xy = spec.grid_xy() * spec.spacing
        m = float(px_per_square)  # one SPACING of white around the outer centres
        w = int(np.ceil(2 * m + xy[:, 0].max() * ppu))
        h = int(np.ceil(2 * m + xy[:, 1].max() * ppu))
        radius = 0.5 * (spec.spacing / 2 if circle_diameter is None else circle_diameter) * ppu
        if not 0 < radius < 0.5 * px_per_square * (np.sqrt(2) if spec.asymmetric else 1.0):
            raise ValueError(f"circle diameter {circle_diameter} does not fit {spec.text}")
        cov = np.zeros((h, w))
        for x, y in xy:
            _disk_coverage(cov, m + x * ppu, m + y * ppu, radius)
        img = np.rint(255 * (1 - np.clip(cov, 0, 1))).astype(np.uint8)
        return img, np.array([[ppu, 0.0, m - 0.5], [0.0, ppu, m - 0.5]])
    # AprilGrid, as kalibr_create_target_pdf draws it (y up the page, texel rows down)
    size, gap = spec.tag_size, spec.spacing * spec.tag_size
    ppu = 2 * px_per_square / size
    bit = size / (6 + 2 * APRILGRID_BORDER_BITS)
    m = 0.5 * size * ppu  # white margin outside the corner squares [texels]
    x_min = y_min = -gap
    x_max = (spec.cols - 1) * spec.pitch + size + gap
    y_max = (spec.rows - 1) * spec.pitch + size + gap
    w = int(np.ceil(2 * m + (x_max - x_min) * ppu))
    h = int(np.ceil(2 * m + (y_max - y_min) * ppu))
    A_edge = np.array([[ppu, 0.0, m - x_min * ppu], [0.0, -ppu, m + y_max * ppu]])
    cov = np.zeros((h, w))

    def rect(x0: float, y0: float, x1: float, y1: float) -> None:  # board coordinates
        (ex0, ey1), (ex1, ey0) = (A_edge @ np.array([[x0, x1], [y0, y1], [1.0, 1.0]])).T
        _rect_coverage(cov, ex0, ey0, ex1, ey1)

    for j in range(spec.rows + 1):  # the corner squares, each drawn once
        for i in range(spec.cols + 1):
            x0, y0 = i * spec.pitch - gap, j * spec.pitch - gap
            rect(x0, y0, x0 + gap, y0 + gap)
    hidden = {int(t) for t in hidden_tags}
    nb = 6 + 2 * APRILGRID_BORDER_BITS
    for t in range(spec.n_tags):
        if t in hidden:
            continue
        cells = np.ones((nb, nb), np.uint8)  # 1 = black; row 0 at the top of the page
        b = APRILGRID_BORDER_BITS
        cells[b : b + 6, b : b + 6] = tag36h11_bits(t)
        x0, y0 = spec.tag_origin(t)
        for i in range(nb):  # merge each row's black runs: fewer, exact rectangles
            j = 0
            while j < nb:
                if not cells[i, j]:
                    j += 1
                    continue
                k = j
                while k < nb and cells[i, k]:
                    k += 1
                top = y0 + size - i * bit
                rect(x0 + j * bit, top - bit, x0 + k * bit, top)
                j = k
    img = np.rint(255 * (1 - np.clip(cov, 0, 1))).astype(np.uint8)
    A = A_edge.copy()
    A[:, 2] -= 0.5  # edge -> centre convention
    return img, A


def render_board(K: np.ndarray, image_size: tuple[int, int], camera_T_board: np.ndarray,
                 spec: AnyBoard, *, blur_px: float = 0.8, noise_gray: float = 2.0,
                 supersample: int = 4, px_per_square: int = 96, background: int = 128,
                 rng: np.random.Generator | None = None, hidden_tags: Iterable[int] = (),
                 circle_diameter: float | None = None) -> np.ndarray:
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
        Texture resolution (see :func:`board_texture`).
    background : int
        Grey level where the ray misses the board texture (or points away from it).
    hidden_tags, circle_diameter
        See :func:`board_texture`.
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
    tex, A = board_texture(spec, px_per_square, hidden_tags=hidden_tags,
                           circle_diameter=circle_diameter)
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
            bx, by = o[0] + lam * dirs[:, 0], o[1] + lam * dirs[:, 1]
            mx = A[0, 2] + bx * A[0, 0] + by * A[0, 1]
            my = A[1, 2] + bx * A[1, 0] + by * A[1, 1]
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

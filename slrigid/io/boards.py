"""io layer: circle grids, Kalibr's AprilGrid and Kalibr target files (docs/detect.md).

The chessboard and ChArUco boards live in :mod:`slrigid.io.detect`, which dispatches the
kinds below here (``parse_board``, ``detect``). This module does not import ``detect``.

Boards (target points in the board frame, ``z = 0``, in the length unit of the spec):

- ``circles:COLSxROWS:SPACING``: OpenCV's symmetric circle grid, ``cv2.findCirclesGrid``
  with ``patternSize = (COLS, ROWS)``: ROWS rows of COLS circles. Circle ``(r, c)`` (row r,
  column c) has id ``r * COLS + c`` and target point ``(c * SPACING, r * SPACING, 0)``.
- ``acircles:COLSxROWS:SPACING``: OpenCV's asymmetric circle grid (``CALIB_CB_ASYMMETRIC_GRID``,
  ``patternSize = (COLS, ROWS)``): ROWS rows of COLS circles, every other row shifted by
  SPACING. Circle ``(r, c)`` has id ``r * COLS + c`` and target point
  ``((2c + r % 2) * SPACING, r * SPACING, 0)`` (OpenCV's calibration sample and Kalibr's
  circlegrid use the same layout). Neighbouring circles of a row are 2 SPACING apart.
- ``aprilgrid:COLSxROWS:TAG_SIZE:SPACING_RATIO``: Kalibr's AprilGrid, COLS x ROWS tag36h11
  tags (2 black border bits, as Kalibr prints them) of side TAG_SIZE with gaps of
  SPACING_RATIO * TAG_SIZE. Tag ``t`` sits in tag row ``t // COLS`` and tag column
  ``t % COLS``; point ``(r, c)`` of the ``2 ROWS x 2 COLS`` corner grid has id ``r * 2 COLS + c``
  and target point ``((c // 2) (1 + SPACING_RATIO) TAG_SIZE + (c % 2) TAG_SIZE, (r // 2)
  (1 + SPACING_RATIO) TAG_SIZE + (r % 2) TAG_SIZE, 0)``: Kalibr's
  ``GridCalibrationTargetAprilgrid`` (x to the right, y *up* the printed page, tag 0 at the
  bottom left).
- ``kalibr:FILE``: a Kalibr target YAML (``target_type`` aprilgrid, checkerboard or
  circlegrid), turned into one of the specs above (:func:`kalibr_board_text`).

Detection (:func:`detect`): circle grids by ``cv2.findCirclesGrid``, put in the board's
order and refined (moment centroids corrected for perspective); AprilGrid tags by
``cv2.aruco`` over several thresholds, their corners refined by ``cv2.cornerSubPix`` as
X-junctions (docs/detect.md says why and how well).

Pixel coordinates are OpenCV's: (0, 0) is the centre of the top-left pixel.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from .export import METRES_PER_UNIT
from .readers import MAX_SETUP_BYTES, _parse_yaml, _read_text

__all__ = [
    "KINDS",
    "MAX_GRID_POINTS",
    "MIN_APRILGRID_TAGS",
    "AprilGrid",
    "CircleGrid",
    "Detection",
    "detect",
    "kalibr_board_text",
    "parse_board",
]

#: Board kinds this module parses and detects (``kalibr`` becomes one of these or a chessboard).
KINDS = ("circles", "acircles", "aprilgrid")
#: Most points of a circle grid (a bound against absurd specs: OpenCV's search is quadratic).
MAX_GRID_POINTS = 10_000
#: Fewest tags kept from a partial AprilGrid view (8 corners, not all on one line).
MIN_APRILGRID_TAGS = 2
#: tag36h11 has 587 codes (OpenCV's ``DICT_APRILTAG_36h11``, Kalibr's ``tagCodes36h11``).
TAG36H11_CODES = 587
#: Black border of a Kalibr tag, in bits (Kalibr's ``blackTagBorder`` / ``borderBits``).
APRILGRID_BORDER_BITS = 2

HELP = ("circles:COLSxROWS:SPACING (e.g. circles:7x6:0.02), acircles:COLSxROWS:SPACING "
        "(e.g. acircles:4x11:0.02), aprilgrid:COLSxROWS:TAG_SIZE:SPACING_RATIO (e.g. "
        "aprilgrid:6x6:0.088:0.3) or kalibr:FILE (a Kalibr target YAML)")


# ----------------------------------------------------------------------------- specs
@dataclass(frozen=True)
class CircleGrid:
    """A symmetric (``circles``) or asymmetric (``acircles``) circle grid, OpenCV's layout."""

    kind: str
    cols: int
    rows: int
    spacing: float

    @property
    def text(self) -> str:
        return f"{self.kind}:{self.cols}x{self.rows}:{self.spacing:g}"

    @property
    def n_corners(self) -> int:
        return self.cols * self.rows

    @property
    def asymmetric(self) -> bool:
        return self.kind == "acircles"

    def grid_xy(self) -> np.ndarray:
        """Board-frame (x, y) of every circle id in units of SPACING, shape (n, 2)."""
        r, c = np.divmod(np.arange(self.n_corners), self.cols)
        x = 2 * c + r % 2 if self.asymmetric else c
        return np.column_stack([x, r]).astype(float)

    def target_points(self) -> np.ndarray:
        """Board-frame centres of every circle id, shape (n, 3) [length unit]."""
        xy = self.grid_xy() * self.spacing
        return np.column_stack([xy, np.zeros(len(xy))])


@dataclass(frozen=True)
class AprilGrid:
    """Kalibr's AprilGrid: ``cols x rows`` tag36h11 tags of side ``tag_size``, gaps of
    ``spacing * tag_size`` (Kalibr's ``tagCols, tagRows, tagSize, tagSpacing``)."""

    cols: int
    rows: int
    tag_size: float
    spacing: float
    kind: str = "aprilgrid"

    @property
    def text(self) -> str:
        return f"aprilgrid:{self.cols}x{self.rows}:{self.tag_size:g}:{self.spacing:g}"

    @property
    def n_tags(self) -> int:
        return self.cols * self.rows

    @property
    def n_corners(self) -> int:
        return 4 * self.n_tags

    @property
    def pitch(self) -> float:
        """Distance between the lower-left corners of neighbouring tags [length unit]."""
        return (1.0 + self.spacing) * self.tag_size

    def target_points(self) -> np.ndarray:
        """Kalibr's ``createGridPoints``: shape (4 n_tags, 3), id ``r * 2 cols + c``."""
        r, c = np.divmod(np.arange(self.n_corners), 2 * self.cols)
        x = (c // 2) * self.pitch + (c % 2) * self.tag_size
        y = (r // 2) * self.pitch + (r % 2) * self.tag_size
        return np.column_stack([x, y, np.zeros(self.n_corners)])

    def tag_origin(self, tag: int) -> tuple[float, float]:
        """Board (x, y) of the lower-left outer corner of tag ``tag``."""
        tr, tc = divmod(int(tag), self.cols)
        return tc * self.pitch, tr * self.pitch

    def corner_ids(self, tag: int) -> np.ndarray:
        """Point ids of the four corners ``cv2.aruco`` returns for tag ``tag``, in its order.

        Kalibr prints each tag rotated by 180 degrees against OpenCV's
        ``generateImageMarker`` bitmap (``rot90(codeMatrix, 2)`` in
        ``kalibr_create_target_pdf``; checked bit for bit in tests/test_boards.py), so
        OpenCV's corner 0 (the top-left of its bitmap) is the tag's lower-right corner on the
        page (y up), and then, clockwise in OpenCV's bitmap: lower-left, upper-left,
        upper-right. Kalibr numbers those ``base + 1, base, base + 2 cols, base + 2 cols + 1``
        with ``base = (t // cols) * 4 cols + (t % cols) * 2``.
        """
        tr, tc = divmod(int(tag), self.cols)
        base = tr * 4 * self.cols + tc * 2
        w = 2 * self.cols
        return np.array([base + 1, base, base + w, base + w + 1])


Board = CircleGrid | AprilGrid


@dataclass
class Detection:
    """Points found in one image: ``ids`` index the board's ``target_points()``."""

    ids: np.ndarray  # (N,) int
    image_points: np.ndarray  # (N, 2) [px]
    method: str


# ---------------------------------------------------------------------------- parsing
def _size(text: str, part: str, where: str, least: int, what: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", part)
    if not m:
        raise InputError(f"{where}: {text!r}: size {part!r} is not COLSxROWS (e.g. 7x6)")
    cols, rows = int(m.group(1)), int(m.group(2))
    if cols < least or rows < least:
        raise InputError(f"{where}: {text!r}: expected at least {least}x{least} {what}, "
                         f"got {cols}x{rows}")
    return cols, rows


def positive_number(text: str, s: str, name: str, where: str) -> float:
    """``s`` as a finite positive number, or an ``InputError`` naming ``where``, the spec
    ``text`` and the quantity ``name``."""
    try:
        v = float(s)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise InputError(f"{where}: {text!r}: {name} must be a positive number, got {s!r}")
    return v


def parse_board(text: str, where: str = "--board") -> Board:
    """Parse ``circles:...``, ``acircles:...`` or ``aprilgrid:...`` (InputError naming
    ``where``); ``kalibr:FILE`` goes through :func:`kalibr_board_text` first."""
    parts = text.strip().split(":")
    kind = parts[0].lower()
    want = {"circles": 3, "acircles": 3, "aprilgrid": 4}
    if kind not in want or len(parts) != want[kind]:
        raise InputError(f"{where}: expected {HELP}, got {text!r}")
    if kind in ("circles", "acircles"):
        cols, rows = _size(text, parts[1], where, 2 if kind == "acircles" else 3, "circles")
        if kind == "acircles" and rows < 3:
            raise InputError(f"{where}: {text!r}: an asymmetric grid needs at least 3 rows")
        if cols * rows > MAX_GRID_POINTS:
            raise InputError(f"{where}: {text!r}: {cols * rows} circles, more than the "
                             f"{MAX_GRID_POINTS} slrigid accepts")
        return CircleGrid(kind, cols, rows, positive_number(text, parts[2], "the spacing", where))
    cols, rows = _size(text, parts[1], where, 1, "tags")
    if cols * rows > TAG36H11_CODES:
        raise InputError(f"{where}: {text!r}: {cols * rows} tags, but tag36h11 has "
                         f"{TAG36H11_CODES} ids")
    if cols * rows < MIN_APRILGRID_TAGS:
        raise InputError(f"{where}: {text!r}: expected at least {MIN_APRILGRID_TAGS} tags")
    size = positive_number(text, parts[2], "the tag size", where)
    ratio = positive_number(text, parts[3], "the spacing ratio", where)
    return AprilGrid(cols, rows, size, ratio)


def _metres_per_unit(unit: str | None, where: str) -> float:
    if unit is None:
        return 1.0
    u = unit.strip().lower()
    if u not in METRES_PER_UNIT:
        known = ", ".join(sorted(METRES_PER_UNIT))
        raise InputError(f"{where}: a Kalibr target is in metres, but the setup's unit "
                         f"{unit!r} is not one slrigid knows in metres ({known}); "
                         "give the board as SPEC in the setup's unit instead")
    return METRES_PER_UNIT[u]


def kalibr_board_text(path: str | os.PathLike, where: str = "--board",
                      unit: str | None = None) -> str:
    """The board spec (text) of a Kalibr target YAML, lengths converted to ``unit``.

    ``target_type: aprilgrid`` (``tagCols, tagRows, tagSize, tagSpacing``) becomes
    ``aprilgrid:...``; ``checkerboard`` (``targetCols, targetRows`` inner corners,
    ``rowSpacingMeters = colSpacingMeters``) ``chessboard:...``; ``circlegrid``
    (``targetCols, targetRows, spacingMeters, asymmetricGrid``) ``circles:...`` or
    ``acircles:...``. Kalibr's lengths are metres; ``unit`` is the setup's length unit
    (None: metres). InputError naming ``where`` and the file.
    """
    try:
        file, text = _read_text(path, MAX_SETUP_BYTES)
    except InputError as e:
        raise InputError(f"{where}: {e}") from None
    data = _parse_yaml(text, file)
    if not isinstance(data, dict):
        raise InputError(f"{where}: {file}: expected a Kalibr target (a mapping with "
                         "target_type)")
    kinds = ("aprilgrid", "checkerboard", "circlegrid")
    ttype = data.get("target_type")
    if ttype not in kinds:
        raise InputError(f"{where}: {file}: target_type {ttype!r}: expected one of "
                         f"{', '.join(kinds)}")
    scale = 1.0 / _metres_per_unit(unit, f"{where}: {file}")

    def get(key: str, kind: type) -> float:
        if key not in data:
            raise InputError(f"{where}: {file}: a {ttype} needs {key!r}")
        v = data[key]
        ok = isinstance(v, bool) if kind is bool else (
            isinstance(v, int | float) and not isinstance(v, bool)
            and (kind is float or float(v).is_integer()))
        if not ok or (kind is not bool and not (math.isfinite(v) and v > 0)):
            what = {bool: "true or false", int: "a positive integer",
                    float: "a positive number"}[kind]
            raise InputError(f"{where}: {file}: {key}: expected {what}, got {v!r}")
        return v

    def length(key: str) -> str:
        return repr(float(get(key, float)) * scale)

    if ttype == "aprilgrid":
        return (f"aprilgrid:{int(get('tagCols', int))}x{int(get('tagRows', int))}:"
                f"{length('tagSize')}:{float(get('tagSpacing', float))!r}")
    if ttype == "checkerboard":
        row, col = get("rowSpacingMeters", float), get("colSpacingMeters", float)
        if row != col:
            raise InputError(f"{where}: {file}: rowSpacingMeters {row} differs from "
                             f"colSpacingMeters {col}; slrigid's chessboard has square squares")
        return (f"chessboard:{int(get('targetCols', int))}x{int(get('targetRows', int))}:"
                f"{length('rowSpacingMeters')}")
    asym = bool(data.get("asymmetricGrid", False)) if "asymmetricGrid" not in data else \
        get("asymmetricGrid", bool)
    kind = "acircles" if asym else "circles"
    return (f"{kind}:{int(get('targetCols', int))}x{int(get('targetRows', int))}:"
            f"{length('spacingMeters')}")


def resolve_kalibr_path(path: str, base: str | os.PathLike | None) -> str:
    """A ``kalibr:FILE`` path: relative ones are relative to ``base`` (the setup's folder)
    when the spec comes from a setup, else to the working folder."""
    if base is None or os.path.isabs(path):
        return path
    return str(Path(base) / path)


# -------------------------------------------------------------------------- detection
def detect(gray: np.ndarray, spec: Board, detector=None) -> Detection | None:
    """Find the board's points in a gray uint8 image; None when it is not found.

    ``detector``: a reusable ``cv2.aruco.ArucoDetector`` for an AprilGrid (see
    :func:`aprilgrid_detector`).
    """
    if isinstance(spec, CircleGrid):
        return detect_circles(gray, spec)
    return detect_aprilgrid(gray, spec, detector)


# ---------------------------------------------------------------------- circle grids
def _blob_detector(gray: np.ndarray):
    """``cv2.SimpleBlobDetector`` for dark circles of 3 px to a quarter of the image across,
    seen at up to about 70 degrees (circularity and inertia filters loosened)."""
    import cv2

    p = cv2.SimpleBlobDetector_Params()  # type: ignore[attr-defined]
    p.filterByColor = True
    p.blobColor = 0
    p.filterByArea = True
    p.minArea = 7.0
    p.maxArea = float(gray.shape[0] * gray.shape[1]) / 16.0
    p.filterByCircularity = True
    p.minCircularity = 0.5
    p.filterByInertia = True
    p.minInertiaRatio = 0.2
    p.filterByConvexity = True
    p.minConvexity = 0.8
    p.minDistBetweenBlobs = 2.0
    return cv2.SimpleBlobDetector_create(p)  # type: ignore[attr-defined]


def _relabellings(cols: int, rows: int) -> list[np.ndarray]:
    """Index maps ``m`` (OpenCV's point k is grid id ``m[k]``): OpenCV's row-major order read
    with its rows and/or columns reversed, and transposed for a square grid."""
    r, c = np.divmod(np.arange(cols * rows), cols)
    out = []
    for rr, cc in ((r, c), (rows - 1 - r, c), (r, cols - 1 - c), (rows - 1 - r, cols - 1 - c)):
        out.append(rr * cols + cc)
        if cols == rows:
            out.append(cc * cols + rr)
    return out


def _homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares homography (normalised DLT) mapping ``src`` (n, 2) to ``dst`` (n, 2)."""
    def norm(p):
        m = p.mean(axis=0)
        s = np.sqrt(2) / max(np.mean(np.hypot(*(p - m).T)), 1e-12)
        return np.array([[s, 0, -s * m[0]], [0, s, -s * m[1]], [0, 0, 1]])

    Ts, Td = norm(src), norm(dst)
    a = (np.column_stack([src, np.ones(len(src))]) @ Ts.T)[:, :2]
    b = (np.column_stack([dst, np.ones(len(dst))]) @ Td.T)[:, :2]
    n = len(a)
    M = np.zeros((2 * n, 9))
    M[0::2, 0:2], M[0::2, 2] = a, 1
    M[0::2, 6:8], M[0::2, 8] = -b[:, :1] * a, -b[:, 0]
    M[1::2, 3:5], M[1::2, 5] = a, 1
    M[1::2, 6:8], M[1::2, 8] = -b[:, 1:] * a, -b[:, 1]
    H = np.linalg.svd(M)[2][-1].reshape(3, 3)
    H = np.linalg.inv(Td) @ H @ Ts
    return H / H[2, 2]


def _apply(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    q = np.column_stack([p, np.ones(len(p))]) @ H.T
    return q[:, :2] / q[:, 2:]


def _front_facing(H: np.ndarray, p: np.ndarray) -> bool:
    """True when the homography keeps the board's handedness at the points ``p``: the board
    x then y axes turn like the image's u then v (the printed side is seen)."""
    q = np.column_stack([p, np.ones(len(p))]) @ H.T
    w = q[:, 2]
    # d(u, v)/d(x, y) of (h1 . p / h3 . p, h2 . p / h3 . p): det = det(H) / w^3
    return bool(np.all(np.linalg.det(H) / w**3 > 0))


#: A labelling of a circle grid is kept when the board-to-image homography fits its points to
#: this fraction of the smallest spacing between neighbours in the image (a wrong labelling
#: misses by about one spacing; lens distortion over a whole board stays well below).
ORDER_FIT_FRACTION = 0.25


def _order_circles(spec: CircleGrid, uv: np.ndarray) -> np.ndarray | None:
    """The detected centres in id order, or None when no labelling fits (docs/detect.md).

    The candidates are OpenCV's order read with reversed rows and/or columns (and
    transposed when square). Kept: those whose homography from the board fits the points
    (:data:`ORDER_FIT_FRACTION`) and keeps the board's handedness (the printed side faces
    the camera). Of those (a symmetric grid keeps two, a square one four; an asymmetric
    grid with an odd number of rows keeps one), the one whose board x axis points closest
    to the image's +u.
    """
    xy = spec.grid_xy()
    dd = np.hypot(*(uv[:, None] - uv[None]).reshape(-1, 2).T).reshape(len(uv), len(uv))
    np.fill_diagonal(dd, np.inf)
    tol = ORDER_FIT_FRACTION * float(np.min(dd))
    c = xy.mean(axis=0)
    best = None
    for m in _relabellings(spec.cols, spec.rows):
        cand = np.empty_like(uv)
        cand[m] = uv
        H = _homography(xy, cand)
        fit = float(np.sqrt(np.mean(np.sum((_apply(H, xy) - cand) ** 2, axis=1))))
        if not (fit < tol and _front_facing(H, xy)):
            continue
        ex = _apply(H, np.array([c + [0.5, 0.0]]))[0] - _apply(H, np.array([c - [0.5, 0.0]]))[0]
        score = ex[0] / max(float(np.hypot(*ex)), 1e-12)
        if best is None or score > best[0] + 1e-9:
            best = (score, cand)
    return None if best is None else best[1]


def _plane_fit(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    A = np.column_stack([x, y, np.ones(len(x))])
    return np.linalg.lstsq(A, z, rcond=None)[0]


#: Pixels beyond a blob's semi-major axis that its moments include (blur and antialiasing).
BLOB_MARGIN_PX = 2.5


def _blob_moments(gray: np.ndarray, p: np.ndarray, r_in: float, r_out: float):
    """Centroid, area and second moments of the dark blob around ``p``.

    The weight of a pixel is ``background - grey``, the background a plane fitted to the
    ring ``r_in < d < r_out`` around ``p``; inside ``r_in`` every pixel counts. For a dark
    disk blurred by a symmetric kernel on a plane background this is the disk's area
    centroid, whatever the blur. Returns ``(centre, area [px^2], covariance)``, with the
    area in units of the dark-to-background contrast (the 0-to-1 coverage summed).
    """
    h, w = gray.shape
    x0, x1 = max(0, int(np.floor(p[0] - r_out))), min(w, int(np.ceil(p[0] + r_out)) + 1)
    y0, y1 = max(0, int(np.floor(p[1] - r_out))), min(h, int(np.ceil(p[1] + r_out)) + 1)
    if x1 - x0 < 3 or y1 - y0 < 3:
        return None
    ys, xs = np.mgrid[y0:y1, x0:x1]
    g = gray[y0:y1, x0:x1].astype(float)
    d = np.hypot(xs - p[0], ys - p[1])
    ring = (d > r_in) & (d <= r_out)
    inner = d <= r_in
    if ring.sum() < 8 or not inner.any():
        return None
    bg = _plane_fit(xs[ring], ys[ring], g[ring])
    back = bg[0] * xs + bg[1] * ys + bg[2]
    dark = float(np.min(g[inner]))
    contrast = float(np.median(back[inner])) - dark
    if contrast <= 0:
        return None
    wgt = (back - g)[inner] / contrast
    m0 = wgt.sum()
    if m0 <= 0:
        return None
    cx = float((wgt * xs[inner]).sum() / m0)
    cy = float((wgt * ys[inner]).sum() / m0)
    dx, dy = xs[inner] - cx, ys[inner] - cy
    cov = np.array([[(wgt * dx * dx).sum(), (wgt * dx * dy).sum()],
                    [(wgt * dx * dy).sum(), (wgt * dy * dy).sum()]]) / m0
    return np.array([cx, cy]), float(m0), cov


def _conic_centre_shift(H: np.ndarray, c: np.ndarray, radius: float) -> np.ndarray:
    """Image-ellipse centre minus the projected circle centre, for a circle of centre ``c``
    and ``radius`` on the board seen through the homography ``H`` (both in board units)."""
    C = np.array([[1.0, 0.0, -c[0]], [0.0, 1.0, -c[1]],
                  [-c[0], -c[1], c[0] ** 2 + c[1] ** 2 - radius**2]])
    Hi = np.linalg.inv(H)
    Q = Hi.T @ C @ Hi
    centre = -np.linalg.solve(Q[:2, :2], Q[:2, 2])
    return centre - _apply(H, c[None])[0]


def _refine_circles(gray: np.ndarray, spec: CircleGrid, uv: np.ndarray) -> np.ndarray:
    """Moment centroids of every circle, corrected for the perspective shift of an ellipse's
    centre (docs/detect.md); ``uv`` in id order."""
    xy = spec.grid_xy()
    n = len(uv)
    d_nn = np.full(n, np.inf)
    for i in range(n):  # nearest neighbour in the image
        dd = np.hypot(*(uv - uv[i]).T)
        dd[i] = np.inf
        d_nn[i] = dd.min()
    out = uv.copy()
    sizes = np.zeros(n)
    for i in range(n):
        p = uv[i].copy()
        # first pass: the blob's own extent from a window half way to the neighbours
        r_out = 0.5 * d_nn[i]
        for _ in range(3):
            mom = _blob_moments(gray, p, 0.7 * r_out, r_out)
            if mom is None:
                break
            c, area, cov = mom
            semi_major = 2.0 * np.sqrt(max(np.linalg.eigvalsh(cov)[-1], 0.0))
            limit = d_nn[i] - semi_major  # where the neighbours' dark begins
            r_in = min(semi_major + BLOB_MARGIN_PX, 0.5 * (semi_major + limit))
            r_out = min(r_in + 3.0, limit - 0.5)
            if r_out <= r_in + 1.0:
                break
            mom = _blob_moments(gray, c, r_in, r_out)
            if mom is None:
                break
            p, area, _ = mom
            sizes[i] = area
        out[i] = p
    # perspective: the centroid of a circle's image is the ellipse centre, not the image of
    # the circle centre; the shift is predicted from a local homography of the neighbours
    step = np.median(np.sort(np.hypot(*(xy[:, None] - xy[None]).reshape(-1, 2).T))[n:2 * n])
    for i in range(n):
        near = np.argsort(np.hypot(*(xy - xy[i]).T))[:9]
        if len(near) < 4:
            continue
        H = _homography(xy[near], out[near])
        J = abs(np.linalg.det(H) / (_apply_w(H, xy[i]) ** 3))  # image px^2 per board unit^2
        if not (sizes[i] > 0 and J > 0):
            continue
        radius = np.sqrt(sizes[i] / (np.pi * J))
        if not 0 < radius < step:
            continue
        out[i] = out[i] - _conic_centre_shift(H, xy[i], radius)
    return out


def _apply_w(H: np.ndarray, p: np.ndarray) -> float:
    return float(H[2, 0] * p[0] + H[2, 1] * p[1] + H[2, 2])


def detect_circles(gray: np.ndarray, spec: CircleGrid, refine: bool = True) -> Detection | None:
    """``cv2.findCirclesGrid``, the board's own order, then moment centroids corrected for
    perspective (see docs/detect.md). Only whole grids are found (as OpenCV finds them)."""
    import cv2

    flags = cv2.CALIB_CB_ASYMMETRIC_GRID if spec.asymmetric else cv2.CALIB_CB_SYMMETRIC_GRID
    ok, centres = cv2.findCirclesGrid(gray, (spec.cols, spec.rows), flags=flags,
                                      blobDetector=_blob_detector(gray))
    if not ok or centres is None:
        return None
    uv = _order_circles(spec, np.asarray(centres, dtype=float).reshape(-1, 2))
    if uv is None:
        return None
    method = "findCirclesGrid"
    if refine:
        uv = _refine_circles(gray, spec, uv)
        method += "+moments+perspective correction"
    return Detection(np.arange(spec.n_corners), uv, method)


# -------------------------------------------------------------------------- AprilGrid
#: ``cv2.aruco``'s adaptive-threshold constants the tags are looked for with (grey levels;
#: OpenCV's default is 7). Kalibr's corner squares touch each tag at its corners, which
#: can join a tag and its squares into one dark region that is no quad; which threshold
#: keeps them apart varies over the image. On 8 rendered views with a third of the tags
#: hidden (192 tags fully in view) the default alone found 161, these together all 192
#: (none wrong).
APRILGRID_THRESHOLDS = (7, 10, 12, 30, 40)


def aprilgrid_detector(spec: AprilGrid) -> list:
    """``cv2.aruco.ArucoDetector`` s for Kalibr's tags (tag36h11, 2 black border bits), one
    per :data:`APRILGRID_THRESHOLDS`; corners unrefined (OpenCV's AprilTag refinement lost
    most tags of rendered grids; :func:`detect_aprilgrid` refines them)."""
    import cv2

    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    out = []
    for c in APRILGRID_THRESHOLDS:
        p = cv2.aruco.DetectorParameters()
        p.markerBorderBits = APRILGRID_BORDER_BITS
        p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
        p.adaptiveThreshConstant = float(c)
        out.append(cv2.aruco.ArucoDetector(d, p))
    return out


#: The tag edges are sampled between this fraction of a side and 1 minus it from the corners
#: (clear of the corner squares, which touch the tag at its corners).
APRILGRID_EDGE_MARGIN = 0.12
#: Samples per tag edge, and their profiles' half-length as a fraction of the smaller of the
#: black border and the gap in the image (the profile must cross the one edge only).
APRILGRID_EDGE_SAMPLES = 24
APRILGRID_PROFILE_FRACTION = 0.6
#: Refinement passes (each starts from the corners of the one before).
APRILGRID_EDGE_PASSES = 2


def _start_corners(spec: AprilGrid, tags: list[int], quads: list[np.ndarray]) -> np.ndarray:
    """Start points of the refinement, (4 len(tags), 2): each tag's corners predicted by the
    homography (board -> image) of its quad and its neighbours' (tags at most one row and
    column away). ``cv2.aruco``'s quads of a Kalibr grid are grown or shrunk about each
    tag's centre by up to 3 px on rendered images (the corner squares touch the tags);
    such an error is no homography of the board, so the fit over neighbours mostly cancels it.
    """
    pts = spec.target_points()[:, :2]
    rc = np.array([divmod(t, spec.cols) for t in tags])
    out = []
    for k, t in enumerate(tags):
        near = np.flatnonzero(np.max(np.abs(rc - rc[k]), axis=1) <= 1)
        src = np.concatenate([pts[spec.corner_ids(tags[i])] for i in near])
        dst = np.concatenate([quads[i] for i in near])
        out.append(_apply(_homography(src, dst), pts[spec.corner_ids(t)]))
    return np.concatenate(out)


def _edge_corners(gray: np.ndarray, spec: AprilGrid, q: np.ndarray) -> np.ndarray | None:
    """A tag's corners as the intersections of its four outer edges, each a straight line
    fitted to sub-pixel edge points; ``q`` (4, 2): the corners to start from, in order
    around the tag. None when an edge cannot be placed.

    Along each edge, :data:`APRILGRID_EDGE_SAMPLES` points between
    :data:`APRILGRID_EDGE_MARGIN` of the side and 1 minus it; at each, a profile across the
    edge (bilinear, 0.25 px steps, half-length :data:`APRILGRID_PROFILE_FRACTION` of the
    smaller of the black border and the gap, so it crosses only this edge: black border
    inside, white gap outside); the edge is the centroid of the profile's dark-to-light
    gradient (unbiased for a symmetric blur); the line is the weighted least-squares fit of
    the edge's offset from the chord.
    """
    import cv2

    g = gray.astype(np.float32)
    centre = q.mean(axis=0)
    side = float(np.mean(np.hypot(*np.diff(np.vstack([q, q[:1]]), axis=0).T)))
    border = side * APRILGRID_BORDER_BITS / (6 + 2 * APRILGRID_BORDER_BITS)
    half = max(1.5, APRILGRID_PROFILE_FRACTION * min(border, spec.spacing * side))
    offs = np.arange(-half, half + 1e-9, 0.25)
    mid = 0.5 * (offs[1:] + offs[:-1])
    s = np.linspace(APRILGRID_EDGE_MARGIN, 1.0 - APRILGRID_EDGE_MARGIN, APRILGRID_EDGE_SAMPLES)
    lines = []  # (point, direction) of each edge k, from corner k to corner k + 1
    for k in range(4):
        a, d = q[k], q[(k + 1) % 4] - q[k]
        n = np.array([d[1], -d[0]]) / max(float(np.hypot(*d)), 1e-12)
        if np.dot(n, a + 0.5 * d - centre) < 0:
            n = -n  # outwards
        p = a + s[:, None] * d
        X = (p[:, None, 0] + offs[None, :] * n[0]).astype(np.float32)
        Y = (p[:, None, 1] + offs[None, :] * n[1]).astype(np.float32)
        prof = cv2.remap(g, X, Y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        grad = np.clip(np.diff(prof, axis=1), 0.0, None)
        w = grad.sum(axis=1)
        if np.count_nonzero(w > 0) < 3:
            return None
        off = (grad * mid).sum(axis=1) / np.maximum(w, 1e-12)
        b, c = np.polyfit(s, off, 1, w=np.sqrt(w))  # offset(s) = c + b s
        lines.append((a + n * c, d + n * b))
    out = np.empty((4, 2))
    for k in range(4):  # corner k: the end of edge k - 1 and the start of edge k
        (p1, t1), (p2, t2) = lines[k - 1], lines[k]
        M = np.column_stack([t1, -t2])
        if abs(np.linalg.det(M)) < 1e-9 * float(np.hypot(*t1) * np.hypot(*t2)):
            return None
        ab = np.linalg.solve(M, p2 - p1)
        out[k] = p1 + ab[0] * t1
    return out if np.all(np.isfinite(out)) else None


def detect_aprilgrid(gray: np.ndarray, spec: AprilGrid, detector=None) -> Detection | None:
    """Kalibr's AprilGrid: tag36h11 tags through ``cv2.aruco``, corners from the tags' edges.

    The tags are the union of the passes of ``detector`` (:func:`aprilgrid_detector`); ids
    not on the grid, and ids seen twice in one pass, are dropped. Each tag's corners start
    at the homography of its and its neighbours' quads (:func:`_start_corners`) and are
    refined as the intersections of its outer edges (:func:`_edge_corners`,
    :data:`APRILGRID_EDGE_PASSES` times). The corner squares' X-junctions are not used: the
    squares' four corners are X-junctions of four tags one gap apart, which limits
    ``cv2.cornerSubPix``'s window to about half a gap (median 0.041 px RMS per 3 rendered
    views against 0.026 px from the edges, docs/detect.md). Partial views are kept when they
    hold :data:`MIN_APRILGRID_TAGS` tags. Returned ids are sorted.
    """
    if detector is None:
        detector = aprilgrid_detector(spec)
    found: dict[int, np.ndarray] = {}
    twice: set[int] = set()
    for det in detector:
        corners, ids, _ = det.detectMarkers(gray)
        if ids is None:
            continue
        here: dict[int, np.ndarray] = {}
        for t, q in zip(np.asarray(ids, dtype=int).ravel(), corners, strict=True):
            if t in here:  # an id seen twice in one pass: neither is trusted
                twice.add(int(t))
            here[int(t)] = np.asarray(q, dtype=float).reshape(4, 2)
        for t, q in here.items():
            found.setdefault(t, q)
    ids = np.array([t for t in found if t not in twice], dtype=int)
    if len(ids) == 0:
        return None
    quads = [found[t] for t in ids]
    keep = [i for i, t in enumerate(ids) if 0 <= t < spec.n_tags]
    if len(keep) < MIN_APRILGRID_TAGS:
        return None
    tags = [int(ids[i]) for i in keep]
    start = _start_corners(spec, tags, [quads[i] for i in keep]).reshape(-1, 4, 2)
    pid, uv = [], []
    for t, q in zip(tags, start, strict=True):
        for _ in range(APRILGRID_EDGE_PASSES):
            q = _edge_corners(gray, spec, q)
            if q is None:
                break
        if q is not None:
            pid.append(spec.corner_ids(t))
            uv.append(q)
    if len(pid) < MIN_APRILGRID_TAGS:
        return None
    pid_a, out = np.concatenate(pid), np.concatenate(uv)
    order = np.argsort(pid_a)
    return Detection(pid_a[order], out[order], "aruco tag36h11+edge lines")

"""io layer: corner detection, board images -> ``observations.json`` (``slrigid detect``).

See docs/detect.md. Conventions (docs/conventions.md): pixel ``(0, 0)`` is the centre of the
top-left pixel (OpenCV's detectors use the same convention, so corners are written as
returned); target points are in the board frame, ``z = 0`` on the board, in the length unit
of the board spec.

Boards (:func:`parse_board`):

- ``chessboard:COLSxROWS:SQUARE``: COLS x ROWS *inner* corners (OpenCV's ``patternSize``).
  Target point of corner ``(i, j)`` (column i, row j) is ``(i*SQUARE, j*SQUARE, 0)``: origin
  at the first inner corner, x along a row, y down the columns. Corners come from
  ``cv2.findChessboardCornersSB`` (``EXHAUSTIVE | ACCURACY | NORMALIZE_IMAGE``), with
  ``cv2.findChessboardCorners`` plus ``cv2.cornerSubPix`` as the fallback. A chessboard has
  no marked origin: only whole-board views are kept and the corner order is OpenCV's.
- ``charuco:COLSxROWS:SQUARE:MARKER:DICT``: COLS x ROWS *squares* (``cv2.aruco.CharucoBoard``),
  marker side ``MARKER``, dictionary ``DICT`` (an OpenCV name such as ``DICT_4X4_50``).
  Target points are ``CharucoBoard.getChessboardCorners()`` (origin at the outer top-left
  corner of the board). Partial views are kept with their corner ids (at least
  :data:`MIN_CHARUCO_CORNERS` corners, not all on one line).

Circle grids, Kalibr's AprilGrid and Kalibr target files (``circles:``, ``acircles:``,
``aprilgrid:``, ``kalibr:FILE``) are parsed and detected in :mod:`slrigid.io.boards`.

Images map to (camera, configuration[, target]) through a pattern (:class:`ImagePattern`);
the default is ``{camera}/{configuration}.*`` (one folder per camera).
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, InputError
from ..model.limits import check_bytes
from ..model.setup import Setup
from . import boards as more_boards
from . import readers
from .atomic import check_outputs
from .boards import Detection
from .readers import observations_from_dict, write_observations

__all__ = [
    "AnyBoard",
    "DEFAULT_PATTERN",
    "IMAGE_EXTENSIONS",
    "MAX_BOARD_CORNERS",
    "MIN_CHARUCO_CORNERS",
    "BoardSpec",
    "Detection",
    "DetectReport",
    "ImagePattern",
    "detect_board",
    "detect_images",
    "image_header_size",
    "load_setup_with_boards",
    "match_image",
    "observations_dict",
    "parse_board",
]

#: Folder per camera: IMAGES_DIR/<camera>/<configuration>.<ext>
DEFAULT_PATTERN = "{camera}/{configuration}.*"
#: File name endings read as images (case-insensitive); other files are ignored.
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".webp")
#: Fewest ChArUco corners kept from a partial view (a homography needs 4).
MIN_CHARUCO_CORNERS = 6
#: Most inner corners of a chessboard spec (far beyond a printable board; a larger spec is
#: refused before anything is allocated for it).
MAX_BOARD_CORNERS = 100_000
#: Bytes per pixel budgeted for decoding an image (16-bit, 4 channels) when the memory
#: guard (``model.limits``) is asked before decoding.
DECODE_BYTES_PER_PIXEL = 8

_BOARD_HELP = ("expected chessboard:COLSxROWS:SQUARE (inner corners, e.g. chessboard:9x6:0.025), "
               "charuco:COLSxROWS:SQUARE:MARKER:DICT (squares, e.g. "
               "charuco:7x5:0.04:0.03:DICT_4X4_50), " + more_boards.HELP)


# ----------------------------------------------------------------------------- boards
@dataclass(frozen=True)
class BoardSpec:
    """Geometry of a calibration board.

    Attributes
    ----------
    kind : str
        ``"chessboard"`` or ``"charuco"``.
    cols, rows : int
        Chessboard: inner corners per row / per column. ChArUco: squares.
    square : float
        Side of a square [length unit].
    marker : float
        ChArUco marker side [length unit] (0 for a chessboard).
    dictionary : str
        ChArUco: the OpenCV dictionary name (``DICT_4X4_50``); empty for a chessboard.
    """

    kind: str
    cols: int
    rows: int
    square: float
    marker: float = 0.0
    dictionary: str = ""

    @property
    def text(self) -> str:
        if self.kind == "chessboard":
            return f"chessboard:{self.cols}x{self.rows}:{self.square:g}"
        return (f"charuco:{self.cols}x{self.rows}:{self.square:g}:{self.marker:g}:"
                f"{self.dictionary}")

    @property
    def n_corners(self) -> int:
        if self.kind == "chessboard":
            return self.cols * self.rows
        return (self.cols - 1) * (self.rows - 1)

    def target_points(self) -> np.ndarray:
        """Board-frame points of every corner id, shape (n_corners, 3) [length unit]."""
        if self.kind == "charuco":
            return np.asarray(self.charuco_board().getChessboardCorners(), dtype=float)
        j, i = np.mgrid[0 : self.rows, 0 : self.cols]
        return np.column_stack([i.ravel() * self.square, j.ravel() * self.square,
                                np.zeros(self.n_corners)])

    def charuco_board(self):
        """The ``cv2.aruco.CharucoBoard`` of a ChArUco spec."""
        import cv2

        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square, self.marker, d)

    # texture used by the renderer: board coordinates <-> texel coordinates
    def texture(self, px_per_square: int = 64, margin_squares: float = 1.0):
        """A high-resolution picture of the board and its placement.

        Returns
        -------
        image : ndarray (H, W) uint8
        origin_px : (float, float)
            Texel coordinates (pixel-centre convention) of the board-frame origin.
        px_per_unit : float
            Texels per length unit.
        """
        if self.kind == "charuco":
            board = self.charuco_board()
            for pps in range(px_per_square, px_per_square + 16):
                # OpenCV 5.1's generateImage fails an ROI assertion for some sizes
                m = int(round(margin_squares * pps))
                size = (self.cols * pps + 2 * m, self.rows * pps + 2 * m)
                try:
                    img = board.generateImage(size, marginSize=m, borderBits=1)
                except Exception:  # cv2.error
                    continue
                # the board's outer corner sits on the texel boundary at m (edge convention)
                return img, (m - 0.5, m - 0.5), pps / self.square
            raise ValueError(f"cv2 cannot draw {self.text} near {px_per_square} px/square")
        m = int(round(margin_squares * px_per_square))
        ppu = px_per_square / self.square
        nsx, nsy = self.cols + 1, self.rows + 1  # squares
        img = np.full((nsy * px_per_square + 2 * m, nsx * px_per_square + 2 * m), 255, np.uint8)
        for sy in range(nsy):
            for sx in range(nsx):
                if (sx + sy) % 2 == 0:
                    y0, x0 = m + sy * px_per_square, m + sx * px_per_square
                    img[y0 : y0 + px_per_square, x0 : x0 + px_per_square] = 0
        # the first inner corner (board origin) is one square in from the outer corner
        return img, (m + px_per_square - 0.5, m + px_per_square - 0.5), ppu


def _dictionary_names() -> list[str]:
    import cv2

    return sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and n.upper() == n)


AnyBoard = BoardSpec | more_boards.CircleGrid | more_boards.AprilGrid


def parse_board(text: object, where: str = "--board", *, unit: str | None = None,
                base: str | os.PathLike | None = None) -> AnyBoard:
    """Parse a board spec string (see the module docstring and :mod:`slrigid.io.boards`);
    InputError naming ``where``.

    ``kalibr:FILE`` reads a Kalibr target YAML (a relative FILE is relative to ``base``,
    the setup's folder, when given), its lengths converted from metres to ``unit`` (the
    setup's length unit; None: metres).
    """
    if not isinstance(text, str):
        raise InputError(f"{where}: {_BOARD_HELP}, got {text!r}")
    parts = text.strip().split(":")
    kind = parts[0].lower()
    if kind == "kalibr" and len(parts) >= 2:
        path = more_boards.resolve_kalibr_path(text.strip().split(":", 1)[1], base)
        return parse_board(more_boards.kalibr_board_text(path, where, unit), f"{where} ({path})")
    if kind in more_boards.KINDS:
        return more_boards.parse_board(text, where)
    want = {"chessboard": 3, "charuco": 5}
    if kind not in want or len(parts) != want[kind]:
        raise InputError(f"{where}: {_BOARD_HELP}, got {text!r}")
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", parts[1])
    if not m:
        raise InputError(f"{where}: {text!r}: size {parts[1]!r} is not COLSxROWS (e.g. 9x6)")
    cols, rows = int(m.group(1)), int(m.group(2))
    least = 2 if kind == "chessboard" else 3
    what = "inner corners" if kind == "chessboard" else "squares"
    if cols < least or rows < least:
        raise InputError(f"{where}: {text!r}: expected at least {least}x{least} {what}, "
                         f"got {cols}x{rows}")
    if cols * rows > MAX_BOARD_CORNERS:
        raise InputError(f"{where}: {text!r}: {cols}x{rows} {what} is more than the "
                         f"{MAX_BOARD_CORNERS} a board may have; refusing before allocating it")

    def length(s: str, name: str) -> float:
        return more_boards.positive_number(text, s, name, where)

    square = length(parts[2], "the square size")
    if kind == "chessboard":
        return BoardSpec("chessboard", cols, rows, square)
    marker = length(parts[3], "the marker size")
    if marker >= square:
        raise InputError(f"{where}: {text!r}: the marker ({marker:g}) must be smaller than the "
                         f"square ({square:g})")
    name = parts[4].strip().upper()
    if not name.startswith("DICT_"):
        name = "DICT_" + name
    names = _dictionary_names()
    if name not in names:
        raise InputError(f"{where}: {text!r}: unknown ArUco dictionary {parts[4]!r} (OpenCV "
                         f"has {', '.join(names)})")
    spec = BoardSpec("charuco", cols, rows, square, marker, name)
    n_markers = (cols * rows) // 2
    m = re.search(r"_(\d+)$", name)
    size = int(m.group(1)) if m else None
    if size is not None and n_markers > size:
        raise InputError(f"{where}: {text!r}: a {cols}x{rows} ChArUco board needs {n_markers} "
                         f"markers, more than the {size} of {name}")
    try:
        spec.charuco_board()
    except Exception as e:  # cv2.error
        raise InputError(f"{where}: {text!r}: OpenCV refuses the board: {e}") from None
    return spec


# ------------------------------------------------------------------------- detection
def _gray(image: np.ndarray) -> np.ndarray:
    import cv2

    if image.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(image, code)
    if image.dtype != np.uint8:
        image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return image


def _window_for(spacing: float) -> int:
    """Half-width of the cornerSubPix window: a quarter of the corner spacing, 2 to 7 px.

    Measured on rendered images (docs/detect.md): with 30 px squares the RMS error falls
    from 0.049 px (half-width 3) to 0.029 px (7); with 60 px squares half-widths above 7
    get worse again (the lens curves the edges inside a large window).
    """
    return int(np.clip(round(spacing / 4.0), 2, 7))


def _subpix_window(uv: np.ndarray, cols: int) -> int:
    """:func:`_window_for` the smallest spacing between neighbours along the rows."""
    grid = uv.reshape(-1, cols, 2)
    d = np.hypot(*np.diff(grid, axis=1).reshape(-1, 2).T)
    return _window_for(float(np.min(d)) if d.size else 8.0)


def _subpix(gray: np.ndarray, corners: np.ndarray, cols: int) -> np.ndarray:
    import cv2

    w = _subpix_window(corners.reshape(-1, 2), cols)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    c = np.ascontiguousarray(corners, dtype=np.float32).reshape(-1, 1, 2)
    return cv2.cornerSubPix(gray, c, (w, w), (-1, -1), crit)


#: Chessboards are searched for on a copy downscaled to at most this many pixels per side
#: (``findChessboardCornersSB`` takes tens of seconds on 12-megapixel images); the corners
#: are then refined at full resolution.
CHESSBOARD_SEARCH_SIDE = 2000


def _detect_chessboard(gray: np.ndarray, spec: BoardSpec,
                       search_side: int = CHESSBOARD_SEARCH_SIDE) -> Detection | None:
    """``findChessboardCornersSB``, else the classic detector; ``cornerSubPix`` on both.

    On rendered images (tests/test_detect.py) the SB corners alone were 0.14 px RMS off the
    truth and about 0.03 px after ``cornerSubPix``, so both paths are refined. Images
    larger than ``search_side`` are searched at a reduced size (``INTER_AREA``); a corner
    found at ``u_small`` maps back to ``(u_small + 0.5) / scale - 0.5`` (pixel centres at
    integers in both images) before the full-resolution refinement.
    """
    import cv2

    scale = min(1.0, search_side / max(gray.shape))
    small = gray
    if scale < 1.0:
        size_small = (max(1, round(gray.shape[1] * scale)), max(1, round(gray.shape[0] * scale)))
        small = cv2.resize(gray, size_small, interpolation=cv2.INTER_AREA)
        sx, sy = size_small[0] / gray.shape[1], size_small[1] / gray.shape[0]
    size = (spec.cols, spec.rows)
    flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
    ok, corners = cv2.findChessboardCornersSB(small, size, flags=flags)
    method = "findChessboardCornersSB+cornerSubPix"
    if not ok:
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        ok, corners = cv2.findChessboardCorners(small, size, flags=flags)
        if not ok:
            return None
        method = "findChessboardCorners+cornerSubPix"
    if scale < 1.0:
        c = np.asarray(corners, dtype=float).reshape(-1, 2)
        c = np.column_stack([(c[:, 0] + 0.5) / sx - 0.5, (c[:, 1] + 0.5) / sy - 0.5])
        corners = c
        method += f" (searched at {small.shape[1]}x{small.shape[0]})"
    corners = _subpix(gray, corners, spec.cols)
    uv = _orient_chessboard(gray, np.asarray(corners, dtype=float).reshape(-1, 2), spec)
    return Detection(np.arange(len(uv)), uv, method)


def _patch_mean(gray: np.ndarray, p: np.ndarray, size: int) -> float:
    import cv2

    patch = cv2.getRectSubPix(gray, (size, size), (float(p[0]), float(p[1])))
    return float(np.mean(patch))


def _orient_chessboard(gray: np.ndarray, uv: np.ndarray, spec: BoardSpec) -> np.ndarray:
    """Put OpenCV's corners in the board's order (see docs/detect.md).

    1. Right-handed: the board's x (along a row) then y (down a column) turn like the
       image's u then v (the board is seen from its printed side).
    2. When ``cols + rows`` is odd the board has no 180-degree symmetry: the outer square
       diagonal to corner 0 is the black one (as in ``BoardSpec.texture``).
    """
    grid = uv.reshape(spec.rows, spec.cols, 2)
    ex, ey = grid[0, 1] - grid[0, 0], grid[1, 0] - grid[0, 0]
    if ex[0] * ey[1] - ex[1] * ey[0] < 0:
        grid = grid[::-1]
    if (spec.cols + spec.rows) % 2 == 1:
        c0 = grid[0, 0]
        ex, ey = grid[0, 1] - c0, grid[1, 0] - c0
        size = int(np.clip(min(np.hypot(*ex), np.hypot(*ey)) / 3, 1, 15))
        dark = _patch_mean(gray, c0 - 0.5 * ex - 0.5 * ey, size)
        light = _patch_mean(gray, c0 + 0.5 * ex - 0.5 * ey, size)
        if dark > light:
            grid = grid[::-1, ::-1]
    return grid.reshape(-1, 2).copy()


def _paint_out_markers(gray: np.ndarray, marker_corners, grow_px: float) -> np.ndarray:
    """A copy of ``gray`` with every detected marker (grown by ``grow_px``) filled with the
    grey level just outside it, so that the corners look like plain chessboard corners."""
    import cv2

    out = gray.copy()
    h, w = gray.shape
    for q in marker_corners:
        q = np.asarray(q, dtype=float).reshape(4, 2)
        c = q.mean(axis=0)
        side = float(np.mean(np.hypot(*np.diff(np.vstack([q, q[:1]]), axis=0).T)))
        if side <= 0:
            continue
        ring = c + (q - c) * (1 + 2 * (grow_px + 1) / side)
        ring = np.vstack([ring, (ring + np.roll(ring, -1, axis=0)) / 2])
        inside = (ring[:, 0] >= 0) & (ring[:, 0] <= w - 1) & (ring[:, 1] >= 0) & \
                 (ring[:, 1] <= h - 1)
        if not np.any(inside):
            continue
        r = np.rint(ring[inside]).astype(int)
        level = int(np.median(gray[r[:, 1], r[:, 0]]))
        poly = c + (q - c) * (1 + 2 * grow_px / side)
        cv2.fillConvexPoly(out, np.rint(poly * 16).astype(np.int32), level,
                           lineType=cv2.LINE_AA, shift=4)
    return out


def _detect_charuco(gray: np.ndarray, spec: BoardSpec, detector) -> Detection | None:
    """``CharucoDetector``, then ``cornerSubPix`` on the image with the markers painted out.

    The markers sit close to the corners (a margin of (square - marker)/2); painting them
    out lets the refinement use the chessboard's window (:func:`_window_for`): on rendered
    images that took the corners from 0.05-0.06 px RMS (detector alone) to 0.03 px. When
    the margin is under 3 px the markers are left and the window shrinks to 0.65 x the
    margin instead.
    """
    import cv2

    ch_corners, ch_ids, marker_corners, _ = detector.detectBoard(gray)
    if ch_ids is None or len(ch_ids) < MIN_CHARUCO_CORNERS:
        return None
    ids = np.asarray(ch_ids, dtype=int).ravel()
    board = detector.getBoard()
    if board.checkCharucoCornersCollinear(ids.reshape(-1, 1).astype(np.int32)):
        return None
    uv = np.asarray(ch_corners, dtype=float).reshape(-1, 2)
    order = np.argsort(ids)
    ids, uv = ids[order], uv[order]
    n = spec.cols - 1
    nxt = np.searchsorted(ids, ids + 1).clip(max=len(ids) - 1)
    same_row = (ids[nxt] == ids + 1) & ((ids % n) != n - 1)
    d = np.hypot(*(uv[nxt] - uv)[same_row].T)
    spacing = float(np.min(d)) if d.size else 16.0
    margin = spacing * (spec.square - spec.marker) / (2 * spec.square)
    if margin >= 3.0 and marker_corners is not None and len(marker_corners):
        image = _paint_out_markers(gray, marker_corners, min(1.0, 0.25 * margin))
        w = _window_for(spacing)
        method = "CharucoDetector+markers painted out+cornerSubPix"
    else:
        image = gray
        w = int(np.clip(min(int(0.65 * margin), _window_for(spacing)), 2, 7))
        method = "CharucoDetector+cornerSubPix"
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    c = np.ascontiguousarray(uv, dtype=np.float32).reshape(-1, 1, 2)
    uv = np.asarray(cv2.cornerSubPix(image, c, (w, w), (-1, -1), crit), float).reshape(-1, 2)
    return Detection(ids, uv, method)


def detect_board(image: np.ndarray, spec: AnyBoard,
                 detector=None) -> Detection | None:
    """Find the board's corners in an image (gray or BGR); ``None`` if it is not found.

    ``detector`` is an optional reusable ``cv2.aruco`` detector for ``spec`` (a
    ``CharucoDetector``, or for an AprilGrid ``boards.aprilgrid_detector(spec)``).
    """
    gray = _gray(image)
    if not isinstance(spec, BoardSpec):
        return more_boards.detect(gray, spec, detector)
    if spec.kind == "chessboard":
        return _detect_chessboard(gray, spec)
    if detector is None:
        detector = _charuco_detector(spec)
    return _detect_charuco(gray, spec, detector)


def _charuco_detector(spec: BoardSpec):
    import cv2

    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.CharucoDetector(spec.charuco_board(), cv2.aruco.CharucoParameters(),
                                     params)


# --------------------------------------------------------------------- image mapping
class ImagePattern:
    """Maps image paths (relative to the images folder, ``/``-separated) to keys.

    ``{camera}`` matches a camera name of the setup, ``{target}`` a target name,
    ``{configuration}`` any non-empty text without ``/``; ``*`` matches any text without
    ``/``; everything else is literal. ``{configuration}`` and ``{camera}`` are required.
    """

    def __init__(self, pattern: str, cameras: Iterable[str], targets: Iterable[str]):
        self.pattern = pattern
        for ph in ("{camera}", "{configuration}"):
            if pattern.count(ph) != 1:
                raise InputError(f"--pattern {pattern!r}: expected {ph} exactly once")
        if pattern.count("{target}") > 1:
            raise InputError(f"--pattern {pattern!r}: {{target}} at most once")
        leftover = re.sub(r"\{(camera|configuration|target)\}", "", pattern)
        if "{" in leftover or "}" in leftover:
            raise InputError(f"--pattern {pattern!r}: unknown placeholder (allowed: {{camera}}, "
                             "{configuration}, {target})")
        if pattern.startswith("/") or ".." in pattern.split("/"):
            raise InputError(f"--pattern {pattern!r}: must be relative to the images folder")
        self.has_target = "{target}" in pattern

        def alt(names: Iterable[str]) -> str:
            return "|".join(re.escape(n) for n in sorted(names, key=len, reverse=True))

        subs = {"camera": f"(?P<camera>{alt(cameras)})",
                "target": f"(?P<target>{alt(targets)})",
                "configuration": r"(?P<configuration>[^/]+?)"}
        out = []
        for tok in re.split(r"(\{camera\}|\{configuration\}|\{target\}|\*)", pattern):
            if tok == "*":
                out.append(r"[^/]*")
            elif tok.startswith("{") and tok.endswith("}"):
                out.append(subs[tok[1:-1]])
            else:
                out.append(re.escape(tok))
        self.regex = re.compile("".join(out))

    def match(self, rel: str) -> dict[str, str] | None:
        m = self.regex.fullmatch(rel)
        return None if m is None else m.groupdict()


def _natural_key(s: str):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]


def list_images(images_dir: Path) -> list[str]:
    """Relative ``/``-paths of the image files below ``images_dir`` (hidden ones skipped).

    Symbolic links are followed, to folders (a camera folder linked from elsewhere) as to
    files. A link to a folder that holds it (it would be walked forever) and a broken link
    are errors naming the link (InputError), never skipped in silence."""
    out = []
    for root, dirs, files in os.walk(images_dir, followlinks=True):
        real_root = os.path.realpath(root)
        keep = []
        for d in sorted(dirs):
            if d.startswith("."):
                continue
            link = os.path.join(root, d)
            if os.path.islink(link):
                target = os.path.realpath(link)
                if real_root == target or real_root.startswith(target.rstrip(os.sep) + os.sep):
                    raise InputError(f"{link}: a symbolic link to {target}, a folder that holds "
                                     "the link; it would be walked forever")
            keep.append(d)
        dirs[:] = keep
        for f in files:
            if f.startswith("."):
                continue
            p = os.path.join(root, f)
            if os.path.islink(p) and not os.path.exists(p):
                raise InputError(f"{p}: a broken symbolic link (to {os.readlink(p)!r}, which "
                                 "does not exist)")
            if not f.lower().endswith(IMAGE_EXTENSIONS):
                continue
            out.append(Path(root, f).relative_to(images_dir).as_posix())
    return sorted(out, key=_natural_key)


@dataclass
class ImageJob:
    path: str  # relative to the images folder
    camera: str
    configuration: str
    targets: tuple[str, ...]


def map_images(images_dir: Path, setup: Setup, boards: Mapping[str, AnyBoard],
               pattern: str = DEFAULT_PATTERN) -> list[ImageJob]:
    """Assign every image below ``images_dir`` to a camera and configuration (InputError)."""
    pat = ImagePattern(pattern, [c.name for c in setup.cameras], [t.name for t in setup.targets])
    files = list_images(images_dir)
    if not files:
        raise InputError(f"{images_dir}: no image files ({', '.join(IMAGE_EXTENSIONS)}) found")
    jobs: list[ImageJob] = []
    seen: dict[tuple, str] = {}
    for rel in files:
        jobs.append(match_image(pat, rel, str(images_dir / rel), setup, boards, seen,
                                str(images_dir) + "/"))
    return jobs


def match_image(pat: ImagePattern, rel: str, where: str, setup: Setup,
                boards: Mapping[str, Any], seen: dict[tuple, str],
                other_prefix: str = "") -> ImageJob:
    """The camera, configuration and targets of image ``rel`` under ``pat`` (InputError
    naming ``where``). ``seen`` maps (camera, configuration, target) to the image that had it,
    across calls: a second image of one camera, configuration and target is refused, the
    message naming ``other_prefix`` + the other image."""
    key = pat.match(rel)
    if key is None:
        raise InputError(
            f"{where}: the image {rel!r} matches no camera/configuration of --pattern "
            f"{pat.pattern!r} (cameras: {', '.join(c.name for c in setup.cameras)}"
            + (f"; targets: {', '.join(t.name for t in setup.targets)}" if pat.has_target
               else "") + ")")
    if pat.has_target:
        if key["target"] not in boards:
            raise InputError(f"{where}: target {key['target']!r} has no board "
                             "geometry (give --board TARGET=SPEC or targets[].board)")
        targets: tuple[str, ...] = (key["target"],)
    else:
        targets = tuple(boards)
    for t in targets:
        k = (key["camera"], key["configuration"], t)
        if k in seen:
            raise InputError(
                f"{where}: configuration {key['configuration']!r} is seen twice "
                f"by camera {key['camera']!r} (target {t!r}); the other image is "
                f"{other_prefix}{seen[k]}")
        seen[k] = rel
    return ImageJob(rel, key["camera"], key["configuration"], targets)


# ---------------------------------------------------------------------- setup boards
def load_setup_with_boards(path: str | os.PathLike) -> tuple[Setup, dict[str, AnyBoard]]:
    """Read a setup file whose targets may carry ``board: SPEC`` (the board geometry).

    The strict setup reader accepts the key (a string); it is parsed here, ``kalibr:FILE``
    relative to the setup's folder and in the setup's unit.
    """
    file, text = readers._read_text(path, readers.MAX_SETUP_BYTES)
    data = readers._parse_yaml(text, file)
    setup = readers.setup_from_dict(data, file)
    boards: dict[str, AnyBoard] = {}
    for i, t in enumerate(data["targets"]):
        if "board" in t:
            boards[t["name"]] = parse_board(t["board"], f"{file}: targets[{i}].board",
                                            unit=setup.unit, base=Path(file).parent)
    return setup, boards


def resolve_boards(setup: Setup, from_setup: Mapping[str, AnyBoard],
                   cli: Iterable[str]) -> dict[str, AnyBoard]:
    """Boards per target: ``--board [TARGET=]SPEC`` (repeatable) over the setup's ``board``."""
    boards = dict(from_setup)
    names = [t.name for t in setup.targets]
    for text in cli:
        target, sep, spec = text.partition("=")
        if not sep:
            if len(names) != 1:
                raise InputError(f"--board {text!r}: the setup has {len(names)} targets "
                                 f"({', '.join(names)}): write --board TARGET=SPEC")
            target, spec = names[0], text
        target = target.strip()
        if target not in names:
            raise InputError(f"--board {text!r}: target {target!r} is not in {setup.source} "
                             f"(targets: {', '.join(names)})")
        boards[target] = parse_board(spec, f"--board {text!r}", unit=setup.unit)
    if not boards:
        raise InputError("no board geometry: give --board SPEC (" + _BOARD_HELP + ") or "
                         f"`board: SPEC` on the targets of {setup.source}")
    return boards


# ---------------------------------------------------------------------------- detect
@dataclass
class DetectReport:
    """What :func:`detect_images` did."""

    observations: dict  # FORMATS.md layout
    n_images: int
    n_detected: int
    failed: list[tuple[str, str, str]] = field(default_factory=list)  # (image, target, why)
    methods: dict[str, int] = field(default_factory=dict)


def _be(b: bytes) -> int:
    return int.from_bytes(b, "big")


def _le(b: bytes) -> int:
    return int.from_bytes(b, "little")


def _png_size(fh, head: bytes) -> tuple[int, int] | None:
    if head[12:16] != b"IHDR":
        return None
    return _be(head[16:20]), _be(head[20:24])


def _jpeg_size(fh, head: bytes) -> tuple[int, int] | None:
    """Walk the marker segments (by their lengths, a seek each) up to the frame header."""
    pos = 2
    for _ in range(10_000):
        fh.seek(pos)
        b = fh.read(9)
        if len(b) < 4 or b[0] != 0xFF:
            return None
        marker = b[1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # no length
            pos += 2
            continue
        # SOF0..SOF15 except DHT (C4), JPG (C8), DAC (CC)
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if len(b) < 9:
                return None
            return _be(b[7:9]), _be(b[5:7])
        if marker in (0xD9, 0xDA):  # end, or scan data before any frame header
            return None
        pos += 2 + _be(b[2:4])
    return None


def _bmp_size(fh, head: bytes) -> tuple[int, int] | None:
    if _le(head[14:18]) == 12:  # OS/2 BITMAPCOREHEADER
        return _le(head[18:20]), _le(head[20:22])
    w = int.from_bytes(head[18:22], "little", signed=True)
    h = int.from_bytes(head[22:26], "little", signed=True)
    return abs(w), abs(h)


def _pnm_size(fh, head: bytes) -> tuple[int, int] | None:
    tokens: list[int] = []
    text = head[2:]
    i = 0
    while len(tokens) < 2 and i < len(text):
        ch = text[i:i + 1]
        if ch == b"#":
            j = text.find(b"\n", i)
            i = len(text) if j < 0 else j + 1
        elif ch.isspace():
            i += 1
        elif ch.isdigit():
            j = i
            while j < len(text) and text[j:j + 1].isdigit():
                j += 1
            tokens.append(int(text[i:j]))
            i = j
        else:
            return None
    return (tokens[0], tokens[1]) if len(tokens) == 2 else None


def _tiff_size(fh, head: bytes) -> tuple[int, int] | None:
    little = head[:2] == b"II"

    def num(b: bytes) -> int:
        return int.from_bytes(b, "little") if little else int.from_bytes(b, "big")

    fh.seek(num(head[4:8]))
    n = num(fh.read(2) or b"\0\0")
    entries = fh.read(12 * min(n, 4096))
    size: dict[int, int] = {}
    for k in range(len(entries) // 12):
        e = entries[12 * k:12 * k + 12]
        tag, typ = num(e[0:2]), num(e[2:4])
        if tag in (256, 257):
            size[tag] = num(e[8:10]) if typ == 3 else num(e[8:12])
    if 256 in size and 257 in size:
        return size[256], size[257]
    return None


def _webp_size(fh, head: bytes) -> tuple[int, int] | None:
    chunk = head[12:16]
    if chunk == b"VP8X":
        return 1 + _le(head[24:27]), 1 + _le(head[27:30])
    if chunk == b"VP8L" and head[20] == 0x2F:
        bits = _le(head[21:25])
        return 1 + (bits & 0x3FFF), 1 + ((bits >> 14) & 0x3FFF)
    if chunk == b"VP8 " and head[23:26] == b"\x9d\x01\x2a":
        return _le(head[26:28]) & 0x3FFF, _le(head[28:30]) & 0x3FFF
    return None


def image_header_size(path: str | os.PathLike) -> tuple[int, int] | None:
    """``(width, height)`` [px] from the header of a PNG, JPEG, BMP, PGM/PPM/PBM, TIFF or
    WebP file, without decoding it (a few small reads); None for another or a damaged
    header (the decoder then decides). OSError when the file cannot be opened."""
    with open(path, "rb") as fh:
        head = fh.read(64)
        try:
            if head.startswith(b"\x89PNG\r\n\x1a\n"):
                return _png_size(fh, head)
            if head.startswith(b"\xff\xd8"):
                return _jpeg_size(fh, head)
            if head.startswith(b"BM") and len(head) >= 26:
                return _bmp_size(fh, head)
            if len(head) >= 3 and head[:1] == b"P" and head[1:2] in b"123456" and head[2:3].isspace():
                return _pnm_size(fh, head)
            if head[:4] in (b"II*\0", b"MM\0*"):
                return _tiff_size(fh, head)
            if head[:4] == b"RIFF" and head[8:12] == b"WEBP" and len(head) >= 30:
                return _webp_size(fh, head)
        except (OSError, ValueError, IndexError):
            return None
    return None


def check_image_header(path: Path, camera: str, want: tuple, source: str) -> None:
    """Refuse an image from its header alone, before it is decoded (InputError): a size
    that is not the camera's ``image_size``, or one whose decoding would not fit in memory
    (``model.limits``). A header not recognised is left to the decoder."""
    try:
        size = image_header_size(path)
    except OSError as e:
        raise InputError(f"{path}: cannot read the image ({e.strerror or e})") from None
    if size is None:
        return
    w, h = size
    if (w, h) != tuple(want):
        raise InputError(f"{path}: image is {w}x{h} px (its header) but camera {camera!r} has "
                         f"image_size {list(want)} in {source}; not decoded")
    check_bytes(f"{path}: decoding this {w}x{h} px image", DECODE_BYTES_PER_PIXEL * w * h,
                "decoding it")


def _read_image(path: Path):
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{path}: cannot read the image (not an image OpenCV can decode)")
    return img


_DETECTORS: dict[AnyBoard, Any] = {}  # per process: the aruco detector of each spec


def _run_job(images_dir: Path, boards: dict[str, AnyBoard], sizes: dict[str, tuple],
             source: str, reader: Callable[[Path], np.ndarray],
             job: ImageJob) -> list[tuple[str, Detection | None]]:
    """Read one image, check its size, detect each of its targets' boards."""
    want = sizes[job.camera]
    check_image_header(images_dir / job.path, job.camera, want, source)
    img = reader(images_dir / job.path)
    h, w = img.shape[:2]
    if (w, h) != want:
        raise InputError(f"{images_dir / job.path}: image is {w}x{h} px but camera "
                         f"{job.camera!r} has image_size {list(want)} in {source}")
    gray = _gray(img)
    out = []
    for t in job.targets:
        spec = boards[t]
        if spec.kind == "charuco" and spec not in _DETECTORS:
            _DETECTORS[spec] = _charuco_detector(spec)  # type: ignore[arg-type]
        elif isinstance(spec, more_boards.AprilGrid) and spec not in _DETECTORS:
            _DETECTORS[spec] = more_boards.aprilgrid_detector(spec)
        out.append((t, detect_board(gray, spec, _DETECTORS.get(spec))))
    return out


def detect_images(setup: Setup, images_dir: str | os.PathLike, boards: Mapping[str, AnyBoard],
                  pattern: str = DEFAULT_PATTERN,
                  measured: Mapping[str, Mapping[str, Any]] | None = None,
                  progress: bool | None = None,
                  reader: Callable[[Path], np.ndarray] = _read_image,
                  jobs_n: int = 1) -> DetectReport:
    """Detect the boards in every image and build the observations (file layout, no hints).

    Parameters
    ----------
    setup : Setup
    images_dir : path
    boards : mapping target -> BoardSpec
    pattern : str
        See :class:`ImagePattern`.
    measured : mapping configuration id -> {frame: value}, optional
        Measured joint values as written in observations.json (degrees, lengths, poses).
    progress : bool or None
        tqdm bar (None: only on a terminal).
    reader : callable
        Reads one image (a module-level function when ``jobs_n > 1``).
    jobs_n : int
        Worker processes (1: detect in this process).

    Raises
    ------
    InputError
        Unmatched image, configuration seen twice by a camera, unreadable image, image size
        different from the setup's.
    """
    from tqdm import tqdm

    images_dir = Path(images_dir)
    if not images_dir.is_dir():
        raise InputError(f"{images_dir}: not a folder")
    jobs = map_images(images_dir, setup, boards, pattern)
    points = {t: b.target_points() for t, b in boards.items()}
    per_config: dict[str, list[dict]] = {}
    report = DetectReport({}, len(jobs), 0)
    sizes = {c.name: tuple(c.image_size) for c in setup.cameras}
    work = partial(_run_job, images_dir, dict(boards), sizes, setup.source, reader)
    disable = None if progress is None else not progress
    if jobs_n > 1 and len(jobs) > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=jobs_n) as pool:
            found = list(tqdm(pool.map(work, jobs, chunksize=4), total=len(jobs),
                              desc="detect", unit="image", disable=disable))
    else:
        found = [work(job) for job in tqdm(jobs, desc="detect", unit="image", disable=disable)]
    for job, dets in zip(jobs, found, strict=True):
        per_config.setdefault(job.configuration, [])
        for t, det in dets:
            if det is None:
                report.failed.append((job.path, t, f"no {boards[t].kind} {boards[t].text} found"))
                continue
            report.n_detected += 1
            report.methods[det.method] = report.methods.get(det.method, 0) + 1
            per_config[job.configuration].append({
                "camera": job.camera, "target": t, "image": job.path,
                "image_points": det.image_points.tolist(),
                "target_points": points[t][det.ids].tolist(),
            })
    report.observations = observations_dict(setup, per_config, measured)
    return report


def observations_dict(setup: Setup, per_config: Mapping[str, list[dict]],
                      measured: Mapping[str, Mapping[str, Any]] | None = None) -> dict:
    """The observations.json layout (no hints) of the observations per configuration id:
    configurations in natural order of their ids, those without observations dropped, the
    ``measured`` values of each (``--measured``) added."""
    configs = []
    measured = dict(measured or {})
    for cid in sorted(per_config, key=_natural_key):
        if not per_config[cid]:
            continue
        cfg: dict[str, Any] = {"id": cid}
        if cid in measured:
            cfg["measured"] = dict(measured[cid])
        cfg["observations"] = per_config[cid]
        configs.append(cfg)
    return {
        "format": "slrigid-observations/1",
        "cameras": {c.name: {"image_size": list(c.image_size)} for c in setup.cameras},
        "configurations": configs,
    }


def load_measured(path: str | os.PathLike, setup: Setup | None = None) -> dict[str, dict[str, Any]]:
    """``--measured FILE``: YAML/JSON mapping configuration id -> {frame: value}. With the
    ``setup``, every value is checked as the ``measured`` blocks of observations.json are
    (``readers.check_measured``), so a bad value is reported against FILE, not against the
    observations file that is still to be written."""
    file, text = readers._read_text(path, readers.MAX_SETUP_BYTES)
    data = readers._parse_yaml(text, file)  # JSON is YAML
    if not isinstance(data, dict):
        raise ConfigError(file, "", "expected a mapping: configuration id -> {frame: value}")
    # an unquoted YAML id such as 12 is the configuration "12"
    data = {str(k) if type(k) is int else k: v for k, v in data.items()}
    for cid, vals in data.items():
        if not isinstance(vals, dict):
            raise ConfigError(file, str(cid), "expected a mapping frame -> measured value")
    if setup is None:
        return {str(k): v for k, v in data.items()}
    return readers.check_measured(data, setup, file)


# ------------------------------------------------------------------------------- CLI
def add_parser(sub) -> None:
    """The ``slrigid detect`` subcommand (called by slrigid.cli.build_parser)."""
    d = sub.add_parser("detect", help="detect board corners in images; write observations.json",
                       description="Detect board corners (chessboard, ChArUco, circle grids, "
                       "AprilGrid) in the images below "
                       "IMAGES_DIR and write observations.json (see docs/detect.md).")
    d.add_argument("setup", metavar="SETUP", help="setup.yaml (format slrigid-setup/1); targets may carry "
                   "`board: SPEC`")
    d.add_argument("images", metavar="IMAGES_DIR", help="folder of images")
    d.add_argument("-o", "--output", required=True, metavar="OBS",
                   help="observations.json to write")
    d.add_argument("--board", action="append", default=[], metavar="[TARGET=]SPEC",
                   help="board geometry: chessboard:COLSxROWS:SQUARE (inner corners), "
                   "charuco:COLSxROWS:SQUARE:MARKER:DICT (squares), circles:COLSxROWS:SPACING, "
                   "acircles:COLSxROWS:SPACING, aprilgrid:COLSxROWS:TAG_SIZE:SPACING_RATIO or "
                   "kalibr:FILE (docs/detect.md); repeat per target")
    d.add_argument("--pattern", default=DEFAULT_PATTERN,
                   help="image path below IMAGES_DIR, with {camera}, {configuration} and "
                   f"optional {{target}}; * matches any text (default {DEFAULT_PATTERN!r})")
    d.add_argument("--measured", default=None, metavar="FILE",
                   help="YAML/JSON: configuration id -> {frame: measured value} (degrees, "
                   "lengths, poses as in observations.json)")
    d.add_argument("--jobs", type=int, default=1, metavar="N", help="worker processes (default 1)")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    d.add_argument("--force", action="store_true", help="overwrite an existing output file")
    d.set_defaults(func=cmd_detect)


def cmd_detect(args) -> int:
    """Run ``slrigid detect``: exit 0, or InputError (exit 2)."""
    out = Path(args.output)
    if out.exists() and not args.force:
        raise InputError(f"-o {out}: exists; use --force to overwrite")
    if out.is_dir():
        raise InputError(f"-o {out}: is a folder (expected the observations.json to write)")
    check_outputs([out], True, (args.setup, args.measured))  # never over an input file
    if out.exists() and Path(args.images).is_dir():  # nor over one of the images it reads
        images = Path(args.images)
        check_outputs([out], True, [images / rel for rel in list_images(images)])
    if args.jobs < 1:
        raise InputError(f"--jobs {args.jobs}: expected a positive number of processes")
    setup, from_setup = load_setup_with_boards(args.setup)
    boards = resolve_boards(setup, from_setup, args.board)
    measured = load_measured(args.measured, setup) if args.measured else None
    report = detect_images(setup, args.images, boards, args.pattern, measured,
                           progress=False if args.quiet else None, jobs_n=args.jobs)
    if report.n_detected == 0:  # the images are at fault, not the file still to be written
        kinds = ", ".join(sorted({b.text for b in boards.values()}))
        raise InputError(f"{args.images}: no board ({kinds}) found in any of the "
                         f"{report.n_images} images; nothing to write to {out}")
    obs = observations_from_dict(report.observations, setup, file=str(out))
    write_observations(obs, out, setup, replace=args.force)  # makes the folder, exclusively
    print(f"slrigid detect: {report.n_images} images, {report.n_detected} board views found "
          f"({obs.n_points} corners in {len(obs.configurations)} configurations)")
    for method, n in sorted(report.methods.items()):
        print(f"  {method}: {n}")
    if report.failed:
        print(f"  no board found in {len(report.failed)} image(s):")
        for path, target, why in report.failed:
            print(f"    {path} [{target}]: {why}")
    print(f"  wrote {out}")
    return 0

"""Circle grids, Kalibr's AprilGrid and Kalibr target files (slrigid/io/boards.py, docs/detect.md):
specs, layouts against OpenCV's and Kalibr's definitions, accuracy on rendered images, and
the ``board:`` key of a setup accepted by every command."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slrigid.cli import main
from slrigid.errors import InputError
from slrigid.io.boards import AprilGrid, CircleGrid, kalibr_board_text
from slrigid.io.detect import BoardSpec, detect_board, load_setup_with_boards, parse_board
from slrigid.io.readers import load_setup
from slrigid.sim.render import render_board, tag36h11_bits, true_corners

K_TRUE = np.array([620.0, 615.0, 0.0, 322.4, 238.1, -0.27, 0.09, 0.0011, -0.0014])
SIZE = (640, 480)
CIRCLES = "circles:7x6:0.02"
ACIRCLES = "acircles:4x11:0.02"
APRILGRID = "aprilgrid:6x6:0.025:0.3"

# Kalibr's tagCodes36h11 (kalibr_create_target_pdf, from the AprilTags C++ library)
KALIBR_36H11 = {0: 0xD5D628584, 1: 0xD97F18B49, 2: 0xDD280910E, 10: 0x34FE91B86,
                11: 0x3FF962CD5}


def board_poses(spec, n, rng, distance=0.42, tilt_deg=35.0):
    """camera_T_board of n views, board centred and tilted up to tilt_deg, printed side to
    the camera: an AprilGrid's y is up the page (its z out of the page), so it is turned
    180 degrees about x; the other boards have y down the page."""
    centre = spec.target_points().mean(axis=0)
    face = np.diag([1.0, -1.0, -1.0]) if isinstance(spec, AprilGrid) else np.eye(3)
    out = []
    for _ in range(n):
        R = Rotation.from_euler("xyz", [*rng.uniform(-tilt_deg, tilt_deg, 2),
                                        rng.uniform(-20, 20)], degrees=True).as_matrix() @ face
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.02, 0.02),
                             distance * rng.uniform(0.95, 1.1)]) - R @ centre
        out.append(T)
    return out


# ------------------------------------------------------------------------ board specs
@pytest.mark.parametrize("text, cls, n", [
    (CIRCLES, CircleGrid, 42),
    (ACIRCLES, CircleGrid, 44),
    ("ACIRCLES:4X11:1", CircleGrid, 44),
    (APRILGRID, AprilGrid, 144),
    ("aprilgrid:6x6:0.088:0.3", AprilGrid, 144),
])
def test_parse_board(text, cls, n):
    spec = parse_board(text)
    assert isinstance(spec, cls) and spec.n_corners == n
    assert spec.target_points().shape == (n, 3)
    assert parse_board(spec.text) == spec


@pytest.mark.parametrize("text, words", [
    ("circles:7x6", "expected circles:COLSxROWS"),
    ("circles:7by6:0.02", "not COLSxROWS"),
    ("circles:2x6:0.02", "at least 3x3"),
    ("acircles:4x2:0.02", "at least 3 rows"),
    ("circles:7x6:-1", "positive number"),
    ("circles:200x200:1", "more than the 10000"),
    ("aprilgrid:6x6:0.088", "aprilgrid:COLSxROWS:TAG_SIZE"),
    ("aprilgrid:30x30:0.01:0.3", "tag36h11 has 587"),
    ("aprilgrid:1x1:0.01:0.3", "at least 2 tags"),
    ("aprilgrid:6x6:0.088:nan", "spacing ratio must be a positive"),
])
def test_parse_board_rejects(text, words):
    with pytest.raises(InputError, match=words):
        parse_board(text)


def test_circle_layouts_are_opencvs():
    """Symmetric: (c, r) * SPACING. Asymmetric: OpenCV's calibration sample builds its
    object points as ((2j + i % 2) * s, i * s) for row i, column j."""
    s = 0.02
    sym = parse_board("circles:4x3:0.02").target_points()
    asym = parse_board("acircles:4x3:0.02").target_points()
    for i in range(3):
        for j in range(4):
            assert np.allclose(sym[i * 4 + j], [j * s, i * s, 0])
            assert np.allclose(asym[i * 4 + j], [(2 * j + i % 2) * s, i * s, 0])


def test_aprilgrid_layout_is_kalibrs():
    """Kalibr's GridCalibrationTargetAprilgrid::createGridPoints and the corner ids its
    computeObservation gives tag t (lower-left, lower-right, upper-right, upper-left of the
    tag with y up the page), written out as loops."""
    spec = parse_board("aprilgrid:3x2:0.1:0.25")
    cols, rows, size, sp = 2 * 3, 2 * 2, 0.1, 0.25 * 0.1
    pts = spec.target_points()
    for r in range(rows):
        for c in range(cols):
            x = (c // 2) * (size + sp) + (c % 2) * size
            y = (r // 2) * (size + sp) + (r % 2) * size
            assert np.allclose(pts[r * cols + c], [x, y, 0])
    for t in range(6):
        base = (t // 3) * cols * 2 + (t % 3) * 2
        ll, lr, ur, ul = base, base + 1, base + cols + 1, base + cols
        x0, y0 = spec.tag_origin(t)
        assert np.allclose(pts[ll, :2], [x0, y0]) and np.allclose(pts[ur, :2], [x0 + size, y0 + size])
        # cv2.aruco's corners: bitmap top-left, top-right, bottom-right, bottom-left; the
        # printed tag is that bitmap turned 180 degrees
        assert spec.corner_ids(t).tolist() == [lr, ll, ul, ur]


@pytest.mark.parametrize("tag", sorted(KALIBR_36H11))
def test_tag_bits_are_kalibrs_print(tag):
    """kalibr_create_target_pdf: bit (6i + j) of the code, black when 0, the matrix turned
    by rot90(., 2), row 0 at the top of the page. The renderer's tags match bit for bit."""
    code = KALIBR_36H11[tag]
    m = np.array([[0 if code & (1 << (6 * i + j)) else 1 for j in range(6)] for i in range(6)])
    assert np.array_equal(np.rot90(m, 2), tag36h11_bits(tag))


# -------------------------------------------------------------------------- accuracy
@pytest.mark.parametrize("board", [CIRCLES, ACIRCLES, APRILGRID])
def test_detected_corners_within_0p05_px_rms(board):
    """Acceptance (issue 19, 1): three rendered views, detected points vs the truth."""
    spec = parse_board(board)
    rng = np.random.default_rng(11)
    sq = []
    for T in board_poses(spec, 3, rng):
        img = render_board(K_TRUE, SIZE, T, spec, supersample=3, rng=rng)
        det = detect_board(img, spec)
        assert det is not None
        assert len(det.ids) == len(set(det.ids.tolist()))
        e = det.image_points - true_corners(K_TRUE, T, spec)[det.ids]
        sq.append(np.sum(e**2, axis=1))
    v = np.concatenate(sq)
    rms = float(np.sqrt(np.mean(v)))
    print(f"{board}: {len(v)} points in 3 views, RMS {rms:.4f} px per point, "
          f"max {np.sqrt(v.max()):.3f} px")
    assert rms < 0.05


def test_aprilgrid_with_a_third_of_the_tags_hidden_gives_the_right_ids():
    spec = parse_board(APRILGRID)
    hidden = set(range(0, spec.n_tags, 3))  # 12 of 36 tags left blank
    rng = np.random.default_rng(3)
    T = board_poses(spec, 1, rng, tilt_deg=20)[0]
    img = render_board(K_TRUE, SIZE, T, spec, supersample=3, rng=rng, hidden_tags=hidden)
    det = detect_board(img, spec)
    visible = sorted(t for t in range(spec.n_tags) if t not in hidden)
    want = np.sort(np.concatenate([spec.corner_ids(t) for t in visible]))
    assert det is not None and det.ids.tolist() == want.tolist()
    e = np.hypot(*(det.image_points - true_corners(K_TRUE, T, spec)[det.ids]).T)
    assert np.max(e) < 0.2  # each point is where its id says (a wrong id is >= 6 px off)
    print(f"AprilGrid, tags {sorted(hidden)} hidden: {len(visible)} tags, "
          f"{len(det.ids)} points, RMS {np.sqrt(np.mean(e**2)):.4f} px")


def test_aprilgrid_seen_from_behind_is_not_found():
    """Mirrored tags do not decode: the printed side is the one that faces +z."""
    spec = parse_board(APRILGRID)
    T = board_poses(spec, 1, np.random.default_rng(4), tilt_deg=10)[0]
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    c = spec.target_points().mean(axis=0)
    flip[:3, 3] = c - flip[:3, :3] @ c
    img = render_board(K_TRUE, SIZE, T @ flip, spec, supersample=2, noise_gray=0)
    assert detect_board(img, spec) is None


def test_circle_grid_order_is_the_boards_when_turned():
    """An acircles grid turned 180 degrees in the image keeps id 0 at the board origin."""
    spec = parse_board(ACIRCLES)
    T = board_poses(spec, 1, np.random.default_rng(5), tilt_deg=5)[0]
    c = spec.target_points().mean(axis=0)
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    turn[:3, 3] = c - turn[:3, :3] @ c
    for pose in (T, T @ turn):
        img = render_board(K_TRUE, SIZE, pose, spec, supersample=2)
        det = detect_board(img, spec)
        assert det is not None
        assert np.max(np.abs(det.image_points - true_corners(K_TRUE, pose, spec))) < 0.2


# ----------------------------------------------------------------------- Kalibr files
@pytest.mark.parametrize("yaml_text, unit, want", [
    ("target_type: aprilgrid\ntagCols: 6\ntagRows: 5\ntagSize: 0.088\ntagSpacing: 0.3\n", "m",
     AprilGrid(6, 5, 0.088, 0.3)),
    ("target_type: 'aprilgrid'\ntagCols: 6\ntagRows: 5\ntagSize: 0.088\ntagSpacing: 0.3\n",
     "mm", AprilGrid(6, 5, 88.0, 0.3)),
    ("target_type: checkerboard\ntargetCols: 7\ntargetRows: 6\nrowSpacingMeters: 0.06\n"
     "colSpacingMeters: 0.06\n", "m", BoardSpec("chessboard", 7, 6, 0.06)),
    ("target_type: circlegrid\ntargetCols: 4\ntargetRows: 11\nspacingMeters: 0.02\n"
     "asymmetricGrid: true\n", "cm", CircleGrid("acircles", 4, 11, 2.0)),
    ("target_type: circlegrid\ntargetCols: 7\ntargetRows: 6\nspacingMeters: 0.02\n", "m",
     CircleGrid("circles", 7, 6, 0.02)),
])
def test_kalibr_target_files(tmp_path, yaml_text, unit, want):
    (tmp_path / "target.yaml").write_text(yaml_text)
    spec = parse_board(f"kalibr:{tmp_path / 'target.yaml'}", unit=unit)
    assert type(spec) is type(want) and spec.kind == want.kind
    assert (spec.cols, spec.rows) == (want.cols, want.rows)
    assert np.allclose(spec.target_points(), want.target_points(), rtol=1e-12)


@pytest.mark.parametrize("yaml_text, words", [
    ("target_type: charuco\n", "expected one of aprilgrid"),
    ("target_type: aprilgrid\ntagCols: 6\ntagRows: 5\ntagSize: 0.088\n", "needs 'tagSpacing'"),
    ("target_type: aprilgrid\ntagCols: 6.5\ntagRows: 5\ntagSize: 0.088\ntagSpacing: 0.3\n",
     "tagCols: expected a positive integer"),
    ("target_type: checkerboard\ntargetCols: 7\ntargetRows: 6\nrowSpacingMeters: 0.06\n"
     "colSpacingMeters: 0.05\n", "square squares"),
    ("- 1\n- 2\n", "a mapping with target_type"),
])
def test_kalibr_target_files_rejected(tmp_path, yaml_text, words):
    path = tmp_path / "target.yaml"
    path.write_text(yaml_text)
    with pytest.raises(InputError, match=words) as e:
        kalibr_board_text(path, "--board")
    assert str(path) in str(e.value)


def test_kalibr_file_in_an_unknown_unit_is_refused(tmp_path):
    (tmp_path / "t.yaml").write_text("target_type: aprilgrid\ntagCols: 6\ntagRows: 5\n"
                                     "tagSize: 0.088\ntagSpacing: 0.3\n")
    with pytest.raises(InputError, match="unit 'furlong'"):
        parse_board(f"kalibr:{tmp_path / 't.yaml'}", unit="furlong")


# --------------------------------------------------------------- board: in the setup
SETUP = """format: slrigid-setup/1
name: mono
unit: mm
frames:
  - {name: camera, parent: world, joint: fixed}
  - {name: board, parent: world, joint: casual}
cameras:
  - {name: camera, frame: camera, image_size: [640, 480], fix: [s]}
targets:
  - {name: board, frame: board, board: %s}
"""


def test_setup_board_key_kalibr_file_relative_to_the_setup(tmp_path):
    (tmp_path / "targets").mkdir()
    (tmp_path / "targets" / "grid.yaml").write_text(
        "target_type: aprilgrid\ntagCols: 6\ntagRows: 6\ntagSize: 0.025\ntagSpacing: 0.3\n")
    (tmp_path / "setup.yaml").write_text(SETUP % "'kalibr:targets/grid.yaml'")
    setup, boards = load_setup_with_boards(tmp_path / "setup.yaml")
    assert boards["board"] == AprilGrid(6, 6, 25.0, 0.3)  # metres -> the setup's mm
    assert load_setup(tmp_path / "setup.yaml").targets[0].name == "board"


@pytest.mark.parametrize("value, words", [("3", "expected a string"), ("''", "empty text")])
def test_setup_board_key_must_be_text(tmp_path, value, words):
    (tmp_path / "setup.yaml").write_text(SETUP % value)
    with pytest.raises(InputError, match=words) as e:
        load_setup(tmp_path / "setup.yaml")
    assert "targets[0].board" in str(e.value)


def test_detect_cli_aprilgrid_from_the_setup(tmp_path, capsys):
    """`slrigid detect` with the board in the setup: a rendered AprilGrid view with hidden
    tags becomes observations whose target points are the visible tags' corners."""
    spec_mm = parse_board("aprilgrid:6x6:25:0.3")
    spec_m = parse_board(APRILGRID)
    (tmp_path / "setup.yaml").write_text(SETUP % f"'{spec_mm.text}'")
    (tmp_path / "images" / "camera").mkdir(parents=True)
    rng = np.random.default_rng(8)
    for i, T in enumerate(board_poses(spec_m, 2, rng, tilt_deg=20)):
        img = render_board(K_TRUE, SIZE, T, spec_m, supersample=2, rng=rng,
                           hidden_tags=range(i, 36, 4))
        cv2.imwrite(str(tmp_path / "images" / "camera" / f"c{i}.png"), img)
    rc = main(["detect", str(tmp_path / "setup.yaml"), str(tmp_path / "images"), "-o",
               str(tmp_path / "obs.json"), "--quiet"])
    assert rc == 0, capsys.readouterr()
    data = json.loads((tmp_path / "obs.json").read_text())
    for i, cfg in enumerate(data["configurations"]):
        got = {tuple(np.round(p, 9)) for p in cfg["observations"][0]["target_points"]}
        tags = [t for t in range(36) if t % 4 != i]
        want = {tuple(np.round(spec_mm.target_points()[j], 9)) for t in tags
                for j in spec_mm.corner_ids(t)}
        assert got == want


@pytest.fixture(scope="module")
def rig_with_board(tmp_path_factory):
    """A synthetic stereo_pair whose setup carries `board:` on every target."""
    root = tmp_path_factory.mktemp("rig")
    assert main(["synth", "stereo_pair", "-o", str(root / "rig"), "--seed", "2"]) == 0
    text = (root / "rig" / "setup.yaml").read_text()
    lines = []
    for line in text.splitlines():
        if line.lstrip().startswith("- {name:") and "frame:" in line and "image_size" not in line \
                and "joint" not in line:
            line = line.rstrip()[:-1] + ", board: 'circles:7x6:1.5'}"
        lines.append(line)
    (root / "rig" / "setup.yaml").write_text("\n".join(lines) + "\n")
    assert "board: 'circles:7x6:1.5'" in (root / "rig" / "setup.yaml").read_text()
    return root / "rig"


@pytest.mark.parametrize("command", ["calibrate", "check", "loocv", "compare"])
def test_every_command_accepts_a_setup_with_board(rig_with_board, tmp_path, command, capsys):
    """Acceptance (issue 19, 5)."""
    setup, obs = str(rig_with_board / "setup.yaml"), str(rig_with_board / "observations.json")
    args = {"calibrate": ["-o", str(tmp_path / "out")], "check": [],
            "loocv": ["-o", str(tmp_path / "out"), "--method", "fast", "--quiet"],
            "compare": ["-o", str(tmp_path / "out"), "--method", "fast", "--quiet"]}[command]
    rc = main([command, setup, obs, *args])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "board" not in err


def test_setup_without_board_is_unchanged(rig_with_board, tmp_path):
    """The key is informational: the same rig with and without it reads the same."""
    shutil.copy(rig_with_board / "setup.yaml", tmp_path / "a.yaml")
    text = (tmp_path / "a.yaml").read_text().replace(", board: 'circles:7x6:1.5'", "")
    (tmp_path / "b.yaml").write_text(text)
    assert load_setup(tmp_path / "a.yaml").targets == load_setup(tmp_path / "b.yaml").targets


def test_aprilgrid_texture_half_pixel_convention_and_y_up():
    """Fronto-parallel, no distortion, 10 px per unit: tag 0's lower-left corner (the board
    origin) projects to (99.5, 79.5), a pixel corner; y up the page is up the image. The
    pixels beside the tag's edges are pure black (tag border) or white (gap)."""
    spec = parse_board("aprilgrid:2x2:1:0.5")
    K = np.array([400.0, 400.0, 0.0, 99.5, 79.5, 0.0, 0.0, 0.0, 0.0])
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[2, 3] = 40.0
    img = render_board(K, (200, 160), T, spec, blur_px=0, noise_gray=0, supersample=4)
    assert img[78, 100] == 0 and img[70, 100] == 0  # tag 0's border, above the origin
    assert img[78, 99] == 255 and img[75, 97] == 255  # the gap left of tag 0
    assert img[82, 97] == 0 and img[80, 99] == 0  # the corner square below-left
    assert img[80, 100] == 255  # below tag 0, right of the square: white
    assert img[88, 100] == 255  # below the grid's lowest corner squares
    # tag 1 is to the right (x), tag 2 above (y up): their borders
    assert img[78, 115] == 0 and img[63, 100] == 0

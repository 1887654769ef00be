"""slrigid detect: board specs, image mapping, corner accuracy on rendered images, CLI errors."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slrigid.cli import main
from slrigid.errors import InputError
from slrigid.io.detect import DEFAULT_PATTERN, ImagePattern, detect_board, parse_board
from slrigid.io.readers import load_observations, load_setup
from slrigid.sim.render import render_board, true_corners

K_TRUE = np.array([620.0, 615.0, 0.0, 322.4, 238.1, -0.27, 0.09, 0.0011, -0.0014])
SIZE = (640, 480)
CHESS = "chessboard:9x6:0.025"
CHARUCO = "charuco:8x6:0.03:0.021:DICT_4X4_50"

SETUP = """format: slrigid-setup/1
name: mono
unit: m
frames:
  - {name: camera, parent: world, joint: fixed}
  - {name: board, parent: world, joint: casual}
cameras:
  - {name: camera, frame: camera, image_size: [640, 480], fix: [s]}
targets:
  - {name: board, frame: board%s}
"""


def board_poses(spec, n, rng, distance=0.42, tilt_deg=35.0):
    """camera_T_board of n views: board centred in the image, tilted up to tilt_deg."""
    centre = spec.target_points().mean(axis=0)
    out = []
    for _ in range(n):
        R = Rotation.from_euler("xyz", [*rng.uniform(-tilt_deg, tilt_deg, 2),
                                        rng.uniform(-20, 20)], degrees=True).as_matrix()
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = np.array([rng.uniform(-0.04, 0.04), rng.uniform(-0.03, 0.03),
                             distance * rng.uniform(0.9, 1.15)]) - R @ centre
        out.append(T)
    return out


def write_views(folder, spec, poses, rng, camera="camera", ext="png", supersample=3):
    (folder / camera).mkdir(parents=True, exist_ok=True)
    for i, T in enumerate(poses):
        img = render_board(K_TRUE, SIZE, T, spec, supersample=supersample, rng=rng)
        cv2.imwrite(str(folder / camera / f"c{i:02d}.{ext}"), img)


# ------------------------------------------------------------------------ board specs
@pytest.mark.parametrize("text, kind, n", [
    ("chessboard:9x6:0.025", "chessboard", 54),
    ("CHESSBOARD:4X3:1", "chessboard", 12),
    ("charuco:8x6:0.025:0.018:DICT_4X4_50", "charuco", 35),
    ("charuco:5x5:30:20:5x5_100", "charuco", 16),
])
def test_parse_board(text, kind, n):
    spec = parse_board(text)
    assert spec.kind == kind and spec.n_corners == n
    assert spec.target_points().shape == (n, 3)
    assert parse_board(spec.text) == spec


@pytest.mark.parametrize("text, words", [
    ("chessboard:9x6", "expected chessboard"),
    ("checkerboard:9x6:0.02", "expected chessboard"),
    ("chessboard:9by6:0.02", "not COLSxROWS"),
    ("chessboard:1x6:0.02", "at least 2x2"),
    ("chessboard:9x6:-1", "positive number"),
    ("chessboard:9x6:nan", "positive number"),
    ("charuco:8x6:0.02:0.03:DICT_4X4_50", "smaller than the square"),
    ("charuco:8x6:0.03:0.02:DICT_9X9_50", "unknown ArUco dictionary"),
    ("charuco:20x20:0.03:0.02:DICT_4X4_50", "more than the 50"),
])
def test_parse_board_rejects(text, words):
    with pytest.raises(InputError, match=words):
        parse_board(text)


def test_pattern_matching():
    p = ImagePattern("{camera}{configuration}.jpg", ["cam1", "cam10"], ["board"])
    assert p.match("cam10c03.jpg") == {"camera": "cam10", "configuration": "c03"}
    assert p.match("cam1_c03.jpg") == {"camera": "cam1", "configuration": "_c03"}
    assert p.match("cam2c03.jpg") is None
    assert p.match("sub/cam1c03.jpg") is None
    d = ImagePattern(DEFAULT_PATTERN, ["cam1"], ["board"])
    assert d.match("cam1/0007.tif") == {"camera": "cam1", "configuration": "0007"}
    t = ImagePattern("{target}/{camera}-*-{configuration}.png", ["a"], ["b1", "b2"])
    assert t.match("b2/a-x-7.png") == {"target": "b2", "camera": "a", "configuration": "7"}
    for bad in ("{configuration}.png", "{camera}/{camera}{configuration}", "{cam}/{configuration}",
                "../{camera}/{configuration}.png"):
        with pytest.raises(InputError, match="--pattern"):
            ImagePattern(bad, ["a"], ["b"])


# -------------------------------------------------------------------------- accuracy
@pytest.mark.parametrize("board", [CHESS, CHARUCO])
def test_detected_corners_within_0p05_px_rms(board):
    """Acceptance (issue 6 point 1a): rendered images, detected corners vs truth."""
    spec = parse_board(board)
    rng = np.random.default_rng(11)
    sq = []
    for T in board_poses(spec, 3, rng):
        img = render_board(K_TRUE, SIZE, T, spec, supersample=3, rng=rng)
        det = detect_board(img, spec)
        assert det is not None
        if spec.kind == "chessboard":
            assert len(det.ids) == spec.n_corners
        e = det.image_points - true_corners(K_TRUE, T, spec)[det.ids]
        sq.append(np.sum(e**2, axis=1))
    rms = float(np.sqrt(np.mean(np.concatenate(sq))))
    print(f"{board}: {len(np.concatenate(sq))} corners, RMS {rms:.4f} px per point")
    assert rms < 0.05


def test_charuco_partial_view_keeps_ids():
    spec = parse_board(CHARUCO)
    T = board_poses(spec, 1, np.random.default_rng(2), tilt_deg=5)[0]
    T[0, 3] += 0.18  # push the board half out of the image
    img = render_board(K_TRUE, SIZE, T, spec, supersample=2)
    det = detect_board(img, spec)
    assert det is not None and 6 <= len(det.ids) < spec.n_corners
    e = det.image_points - true_corners(K_TRUE, T, spec)[det.ids]
    assert np.sqrt(np.mean(np.sum(e**2, axis=1))) < 0.1


def test_chessboard_orientation_is_the_boards():
    """A board rotated 180 degrees in the image still gets corner 0 at the board origin."""
    spec = parse_board(CHESS)
    T = board_poses(spec, 1, np.random.default_rng(5), tilt_deg=5)[0]
    c = spec.target_points().mean(axis=0)
    flip = np.eye(4)
    flip[:3, :3] = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    flip[:3, 3] = c - flip[:3, :3] @ c  # rotate about the board centre
    for pose in (T, T @ flip):
        img = render_board(K_TRUE, SIZE, pose, spec, supersample=2)
        det = detect_board(img, spec)
        e = det.image_points - true_corners(K_TRUE, pose, spec)
        assert np.max(np.abs(e)) < 0.3


def test_large_images_are_searched_downscaled():
    """The reduced-size search maps corners back with the half-pixel rule (same result)."""
    from slrigid.io.detect import _detect_chessboard

    spec = parse_board(CHESS)
    rng = np.random.default_rng(9)
    T = board_poses(spec, 1, rng)[0]
    img = render_board(K_TRUE, SIZE, T, spec, supersample=3, rng=rng)
    full = _detect_chessboard(img, spec)
    small = _detect_chessboard(img, spec, search_side=400)
    assert "searched at 400x300" in small.method and "searched" not in full.method
    assert np.max(np.abs(small.image_points - full.image_points)) < 0.01
    e = small.image_points - true_corners(K_TRUE, T, spec)
    assert np.sqrt(np.mean(np.sum(e**2, axis=1))) < 0.05


# ------------------------------------------------------------------------------- CLI
@pytest.fixture(scope="module")
def _small_images(tmp_path_factory):
    spec = parse_board(CHESS)
    rng = np.random.default_rng(4)
    folder = tmp_path_factory.mktemp("render")
    write_views(folder, spec, board_poses(spec, 2, rng), rng, supersample=2)
    return {p.name: p.read_bytes() for p in (folder / "camera").iterdir()}


@pytest.fixture
def small_set(tmp_path, _small_images):
    """setup.yaml (board in the setup) and 2 rendered chessboard images + 1 blank one."""
    (tmp_path / "setup.yaml").write_text(SETUP % f", board: '{CHESS}'")
    cam = tmp_path / "images" / "camera"
    cam.mkdir(parents=True)
    for name, data in _small_images.items():
        (cam / name).write_bytes(data)
    cv2.imwrite(str(cam / "c07.png"), np.full((480, 640), 128, np.uint8))
    return tmp_path


def test_cli_detect_writes_valid_observations(small_set, capsys):
    out = small_set / "obs.json"
    rc = main(["detect", str(small_set / "setup.yaml"), str(small_set / "images"), "-o",
               str(out), "--quiet"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "c07.png" in text and "no board found in 1 image" in text
    data = json.loads(out.read_text())
    assert [c["id"] for c in data["configurations"]] == ["c00", "c01"]
    ob = data["configurations"][0]["observations"][0]
    assert ob["image"] == "camera/c00.png" and len(ob["image_points"]) == 54
    assert "initial_pose" not in ob and "initial" not in data["cameras"]["camera"]
    # the file validates against the same setup without the board key
    (small_set / "plain.yaml").write_text(SETUP % "")
    obs = load_observations(out, load_setup(small_set / "plain.yaml"))
    assert obs.n_points == 108
    # refuses to overwrite
    rc = main(["detect", str(small_set / "plain.yaml"), str(small_set / "images"), "-o",
               str(out), "--board", CHESS, "--quiet"])
    assert rc == 2 and "--force" in capsys.readouterr().err


def _detect(tmp, *extra):
    return main(["detect", str(tmp / "setup.yaml"), str(tmp / "images"), "-o",
                 str(tmp / "o.json"), "--quiet", *extra])


def test_cli_detect_bad_board_spec(small_set, capsys):
    (small_set / "setup.yaml").write_text(SETUP % "")
    assert _detect(small_set, "--board", "chessboard:9x6") == 2
    err = capsys.readouterr().err
    assert "--board" in err and "expected chessboard" in err and "Traceback" not in err
    assert _detect(small_set) == 2
    assert "no board geometry" in capsys.readouterr().err
    assert _detect(small_set, "--board", "nosuch=" + CHESS) == 2
    assert "target 'nosuch'" in capsys.readouterr().err
    (small_set / "setup.yaml").write_text(SETUP % ", board: 'chessboard:9x6:zero'")
    assert _detect(small_set) == 2
    assert "targets[0].board" in capsys.readouterr().err


def test_cli_detect_unmatched_image(small_set, capsys):
    cv2.imwrite(str(small_set / "images" / "stray.png"), np.zeros((480, 640), np.uint8))
    assert _detect(small_set) == 2
    err = capsys.readouterr().err
    assert "stray.png" in err and "matches no camera" in err
    (small_set / "images" / "stray.png").unlink()
    (small_set / "images" / "cam9").mkdir()
    cv2.imwrite(str(small_set / "images" / "cam9" / "c00.png"), np.zeros((480, 640), np.uint8))
    assert _detect(small_set) == 2
    assert "cam9/c00.png" in capsys.readouterr().err


def test_cli_detect_configuration_seen_twice(small_set, capsys):
    img = cv2.imread(str(small_set / "images" / "camera" / "c01.png"))
    cv2.imwrite(str(small_set / "images" / "camera" / "c01.jpg"), img)
    assert _detect(small_set) == 2
    err = capsys.readouterr().err
    assert "c01.jpg" in err and "seen twice by camera 'camera'" in err and "c01.png" in err


def test_cli_detect_wrong_image_size_and_pattern(small_set, capsys):
    cv2.imwrite(str(small_set / "images" / "camera" / "c09.png"), np.zeros((100, 100), np.uint8))
    assert _detect(small_set) == 2
    assert "c09.png: image is 100x100 px" in capsys.readouterr().err
    (small_set / "images" / "camera" / "c09.png").write_bytes(b"not an image")
    assert _detect(small_set) == 2
    assert "c09.png: cannot read the image" in capsys.readouterr().err
    (small_set / "images" / "camera" / "c09.png").unlink()
    assert _detect(small_set, "--pattern", "{camera}.png") == 2
    assert "{configuration} exactly once" in capsys.readouterr().err
    assert _detect(small_set, "--pattern", "{camera}{configuration}.png") == 2
    assert "matches no camera" in capsys.readouterr().err  # camera/c00.png has a '/'


def test_cli_detect_filename_pattern_and_measured(tmp_path, capsys):
    """Flat folder with {camera}{configuration}.png and measured values from a file."""
    spec = parse_board(CHESS)
    rng = np.random.default_rng(8)
    setup = SETUP.replace("joint: fixed}", "joint: {type: revolute, axis: [0, 0, 1], "
                                           "angle: measured}}") % f", board: '{CHESS}'"
    (tmp_path / "setup.yaml").write_text(setup)
    imgs = tmp_path / "images"
    imgs.mkdir()
    for i, T in enumerate(board_poses(spec, 2, rng)):
        cv2.imwrite(str(imgs / f"camera{i}.png"), render_board(K_TRUE, SIZE, T, spec,
                                                                supersample=2, rng=rng))
    assert _detect(tmp_path, "--pattern", "{camera}{configuration}.png") == 2
    assert "no measured value for frame 'camera'" in capsys.readouterr().err
    (tmp_path / "m.yaml").write_text("'0': {camera: 10.0}\n'1': {camera: 20.0}\n")
    assert _detect(tmp_path, "--pattern", "{camera}{configuration}.png", "--measured",
                   str(tmp_path / "m.yaml")) == 0, capsys.readouterr().err
    data = json.loads((tmp_path / "o.json").read_text())
    assert [c["measured"]["camera"] for c in data["configurations"]] == [10.0, 20.0]


@pytest.mark.slow
@pytest.mark.parametrize("board", [CHESS, CHARUCO])
def test_images_detect_calibrate_recovers_intrinsics_within_3_sigma(board, tmp_path, capsys):
    """Acceptance (issue 6 point 1b): render -> slrigid detect -> calibrate (no hints).

    sigma: gtsam.Marginals of the solved graph (sigma 1 px factors) scaled by the residual
    variance estimate 2 * final_error / (n_residuals - n_free_parameters).
    """
    gtsam = pytest.importorskip("gtsam")
    import slrigid

    spec = parse_board(board)
    rng = np.random.default_rng(21)
    poses = board_poses(spec, 12, rng, tilt_deg=40)
    if spec.kind == "charuco":
        for T in poses[::4]:
            T[0, 3] += 0.15  # partial views
    write_views(tmp_path / "images", spec, poses, rng)
    (tmp_path / "setup.yaml").write_text(SETUP % "")
    assert _detect(tmp_path, "--board", board) == 0, capsys.readouterr().err
    setup = slrigid.load_setup(tmp_path / "setup.yaml")
    obs = slrigid.load_observations(tmp_path / "o.json", setup)
    assert obs.n_observations == 12 and obs.cameras["camera"].initial is None
    result = slrigid.calibrate(setup, obs)  # no hints: initial values from the corners
    key = result.problem.var("intrinsics", "camera").key
    est = np.asarray(result.values[key])
    cov = gtsam.Marginals(result.graph, result.gtsam_values).marginalCovariance(key)
    dof = 2 * obs.n_points - result.problem.n_free_parameters()
    sigma = np.sqrt(np.diag(cov) * 2 * result.solver["final_error"] / dof)
    z = (est - K_TRUE) / sigma
    names = setup.camera("camera").param_names
    print({n: f"{e:.5g} (truth {t:.5g}, z {zz:+.2f})"
           for n, e, t, zz in zip(names, est, K_TRUE, z, strict=True)})
    free = [i for i, n in enumerate(names) if n != "s"]
    assert np.all(np.abs(z[free]) < 3.0), z
    assert result.residuals["all"]["rms_px_per_point"] < 0.05


TWO_TARGETS = SETUP.replace("  - {name: board, frame: board%s}\n",
                            "  - {name: board, frame: board}\n  - {name: plate, frame: plate}\n"
                            ).replace("joint: casual}\n", "joint: casual}\n  - {name: plate, "
                                      "parent: world, joint: casual}\n")


@pytest.fixture(scope="module")
def _charuco_image():
    spec = parse_board(CHARUCO)
    rng = np.random.default_rng(6)
    img = render_board(K_TRUE, SIZE, board_poses(spec, 1, rng)[0], spec, supersample=2, rng=rng)
    return cv2.imencode(".png", img)[1].tobytes()


def test_cli_detect_two_targets(small_set, _charuco_image, capsys):
    """{target} in the pattern picks the board; without it every board is tried."""
    (small_set / "setup.yaml").write_text(TWO_TARGETS)
    (small_set / "images" / "camera" / "c07.png").unlink()
    (small_set / "images" / "camera" / "c05.png").write_bytes(_charuco_image)
    boards = ["--board", f"board={CHESS}", "--board", f"plate={CHARUCO}"]
    assert _detect(small_set, *boards) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "no board found in 3 image(s)" in out  # chessboard images have no plate etc.
    data = json.loads((small_set / "o.json").read_text())
    seen = {(c["id"], o["target"]) for c in data["configurations"] for o in c["observations"]}
    assert seen == {("c00", "board"), ("c01", "board"), ("c05", "plate")}
    # one folder per target
    imgs = small_set / "images"
    for name, t in (("c00.png", "board"), ("c01.png", "board"), ("c05.png", "plate")):
        (imgs / t / "camera").mkdir(parents=True, exist_ok=True)
        (imgs / "camera" / name).rename(imgs / t / "camera" / name)
    (imgs / "camera").rmdir()
    assert _detect(small_set, *boards, "--pattern", "{target}/{camera}/{configuration}.png",
                   "--force") == 0
    assert "no board found" not in capsys.readouterr().out
    data2 = json.loads((small_set / "o.json").read_text())
    assert [len(c["observations"]) for c in data2["configurations"]] == [1, 1, 1]
    assert _detect(small_set, "--board", CHESS, "--force") == 2
    assert "--board TARGET=SPEC" in capsys.readouterr().err


def test_cli_detect_jobs_and_bad_measured(small_set, capsys):
    assert _detect(small_set, "--jobs", "2") == 0
    one = json.loads((small_set / "o.json").read_text())
    assert _detect(small_set, "--force") == 0
    assert json.loads((small_set / "o.json").read_text()) == one
    assert _detect(small_set, "--jobs", "0", "--force") == 2
    assert "--jobs 0" in capsys.readouterr().err
    (small_set / "m.yaml").write_text("[1, 2]\n")
    assert _detect(small_set, "--measured", str(small_set / "m.yaml"), "--force") == 2
    assert "m.yaml" in capsys.readouterr().err
    assert _detect(small_set, "--measured", str(small_set / "none.yaml"), "--force") == 2
    assert "no such file" in capsys.readouterr().err

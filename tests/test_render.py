"""The renderer used to test the corner detector: its geometry and pixel convention."""

from __future__ import annotations

import numpy as np
import pytest

from slrigid.io.detect import parse_board
from slrigid.sim.render import render_board, true_corners, undistort_normalized

K_DIST = np.array([610.0, 605.0, 0.0, 321.3, 242.7, -0.28, 0.11, 0.0012, -0.0009])


def test_undistort_inverts_cal3ds2_distortion():
    gtsam = pytest.importorskip("gtsam")
    rng = np.random.default_rng(3)
    xd = rng.uniform(-0.55, 0.55, 500)
    yd = rng.uniform(-0.42, 0.42, 500)
    x, y = undistort_normalized(K_DIST, xd, yd)
    cal = gtsam.Cal3DS2(*K_DIST)
    for i in range(0, 500, 50):  # gtsam's own distortion of the result gives xd back
        uv = cal.uncalibrate(np.array([x[i], y[i]]))
        assert np.allclose(uv, [K_DIST[0] * xd[i] + K_DIST[3], K_DIST[1] * yd[i] + K_DIST[4]],
                           atol=1e-9)


def test_true_corners_match_gtsam_projection():
    gtsam = pytest.importorskip("gtsam")
    spec = parse_board("chessboard:5x4:0.03")
    T = np.eye(4)
    T[:3, 3] = [-0.06, -0.05, 0.4]
    uv = true_corners(K_DIST, T, spec)
    cam = gtsam.PinholeCameraCal3DS2(gtsam.Pose3(), gtsam.Cal3DS2(*K_DIST))
    pc = spec.target_points() + T[:3, 3]
    ref = np.array([cam.project(p) for p in pc])
    assert np.allclose(uv, ref, atol=1e-9)


def test_half_pixel_convention():
    """A square edge projected onto the boundary between two pixels leaves both pure.

    No distortion, fronto-parallel board, 10 px per square; the board origin (an inner
    corner) projects to u = 99.5, v = 79.5: the boundary between columns 99 and 100 and
    rows 79 and 80 when (0, 0) is the centre of the top-left pixel. With the wrong
    convention those pixels would be 50 % grey.
    """
    spec = parse_board("chessboard:5x4:1")
    K = np.array([400.0, 400.0, 0.0, 99.5, 79.5, 0.0, 0.0, 0.0, 0.0])
    T = np.eye(4)
    T[2, 3] = 40.0  # 1 unit at distance 40 = 10 px
    img = render_board(K, (200, 160), T, spec, blur_px=0, noise_gray=0, supersample=4)
    # squares: the one diagonal to the origin (up-left) is black, the inner one too
    assert img[75, 95] == 0 and img[84, 104] == 0
    assert img[75, 104] == 255 and img[84, 95] == 255
    # the pixels touching the edges are pure (no half-covered pixels)
    for r in (79, 80):
        for c in (99, 100):
            assert img[r, c] in (0, 255), (r, c, img[r, c])
    # and the pixel straddling a square edge elsewhere (u = 104.5 + 5 = 109.5) is pure
    assert img[84, 109] in (0, 255) and img[84, 110] in (0, 255)
    # a shift of half a pixel does make those pixels grey (the test can fail)
    K2 = K.copy()
    K2[3] += 0.5
    img2 = render_board(K2, (200, 160), T, spec, blur_px=0, noise_gray=0, supersample=4)
    assert 100 < img2[84, 100] < 155


def test_render_noise_and_blur_are_applied():
    spec = parse_board("chessboard:5x4:0.03")
    T = np.eye(4)
    T[:3, 3] = [-0.06, -0.05, 0.4]
    a = render_board(K_DIST, (320, 240), T, spec, blur_px=0, noise_gray=0, supersample=2)
    b = render_board(K_DIST, (320, 240), T, spec, blur_px=1.0, noise_gray=3.0, supersample=2,
                     rng=np.random.default_rng(1))
    d = a.astype(float) - b
    assert 1.0 < np.std(d) < 40.0
    assert a.dtype == np.uint8 and a.shape == (240, 320)

"""The numpy homographies and Zhang closed form of ``slrigid.init.corners`` against OpenCV's
``findHomography`` / ``initCameraMatrix2D``, and the plane frame's fast path."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from slrigid.init.corners import homographies, plane_frame, zhang_focal


def _views(rng, n_views=8, f=900.0, size=(1280, 960), noise=0.3):
    gx, gy = np.meshgrid(np.arange(8) * 30.0, np.arange(6) * 30.0)
    board = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    K = np.array([[f, 0, (size[0] - 1) / 2], [0, f, (size[1] - 1) / 2], [0, 0, 1.0]])
    objs, imgs = [], []
    for i in range(n_views):
        rvec = rng.normal(0, 0.4, 3)
        tvec = np.array([-100.0, -80.0, 600.0 + 50 * i])
        x, _ = cv2.projectPoints(board, rvec, tvec, K, None)
        x = x.reshape(-1, 2) + rng.normal(0, noise, (len(board), 2))
        keep = slice(None) if i % 3 else slice(0, 40)  # views with fewer points too
        objs.append(board[keep, :2].copy())
        imgs.append(x[keep])
    return objs, imgs, size


def test_homographies_and_focal_match_opencv():
    rng = np.random.default_rng(21)
    objs, imgs, size = _views(rng)
    H = homographies(objs, imgs)
    for Hi, q, x in zip(H, objs, imgs, strict=True):
        Hcv, _ = cv2.findHomography(q, x)
        assert np.allclose(Hi, Hcv, rtol=1e-4, atol=1e-6 * np.abs(Hcv).max())
    K = cv2.initCameraMatrix2D([np.c_[q, np.zeros(len(q))] for q in objs], imgs, size, 1.0)
    assert abs(zhang_focal(H, size) / K[0, 0] - 1) < 1e-5
    Hcv = np.array([cv2.findHomography(q, x)[0] for q, x in zip(objs, imgs, strict=True)])
    assert np.isclose(zhang_focal(Hcv, size), K[0, 0], rtol=1e-10)


def test_degenerate_view_is_nan():
    rng = np.random.default_rng(22)
    objs, imgs, _ = _views(rng, n_views=3)
    objs[1] = np.zeros_like(objs[1])  # all points at one place
    H = homographies(objs, imgs)
    assert np.isnan(H[1]).all() and np.isfinite(H[[0, 2]]).all()


def test_plane_frame_fast_path_is_the_general_result():
    rng = np.random.default_rng(23)
    P = np.c_[rng.normal(size=(30, 2)) * 50, np.full(30, 7.0)]
    T, Q = plane_frame(P)
    assert np.allclose(T[:3, :3], np.eye(3)) and np.allclose(T[:3, 3], [0, 0, 7.0])
    assert np.allclose(Q[:, :2], P[:, :2]) and not Q[:, 2].any()
    P2 = P.copy()
    P2[0, 2] += 1e-9  # not exactly constant: the general path, the same frame
    T2, Q2 = plane_frame(P2)
    assert np.allclose(T2, T) and np.allclose(Q2, Q, atol=1e-6)


def test_a_views_homography_does_not_depend_on_its_batch():
    rng = np.random.default_rng(24)
    objs, imgs, _ = _views(rng, n_views=6)
    H = homographies(objs, imgs)
    for i in (0, 4):
        np.testing.assert_allclose(homographies(objs[i:i + 1], imgs[i:i + 1])[0], H[i], rtol=1e-12)


def test_group_focals_are_zhang_per_group():
    from slrigid.init.corners import _group_focals

    rng = np.random.default_rng(25)
    objs, imgs, size = _views(rng, n_views=9)
    H = homographies(objs, imgs)
    H[4] = np.nan  # a degenerate view: left out
    group = np.array([0, 1, 0, 1, 0, 1, 0, 2, 1])
    c = np.full((9, 2), [(size[0] - 1) / 2, (size[1] - 1) / 2])
    f = _group_focals(H, c, group, [0, 1, 2])
    for g in (0, 1):
        sel = (group == g) & np.isfinite(H).all(axis=(1, 2))
        assert f[g] == pytest.approx(zhang_focal(H[sel], size), rel=1e-10)
    assert np.isnan(f[2])  # one view


def test_narrow_lens_start_is_zhang_on_the_dlt_homographies():
    """The start of a narrow lens is Zhang's closed form on the normalised DLT's homographies
    (not refined: docs/kinematic_estimation.md); a wide lens is undistorted first."""
    from slrigid.init.initialize import initial_intrinsics
    from slrigid.io.readers import observations_from_dict, setup_from_dict
    from slrigid.model.problem import Problem
    from slrigid.sim.synth import make_rig

    r = make_rig("stereo_pair", seed=1, noise_px=0.3)
    s = setup_from_dict(r["setup"])
    o = observations_from_dict(r["observations"], s)
    p = Problem.build(s, o)
    init, notes = initial_intrinsics(p, "corners")
    assert not any("division model" in n for n in notes)
    for cam in s.cameras:
        views = [ob for _, _, _, ob in o.iter_observations() if ob.camera == cam.name]
        objs = [plane_frame(ob.target_points)[1][:, :2] for ob in views]
        imgs = [np.asarray(ob.image_points, float) for ob in views]
        f_dlt = zhang_focal(homographies(objs, imgs, iterations=0), cam.image_size)
        f_ref = zhang_focal(homographies(objs, imgs), cam.image_size)
        vec = dict(zip(cam.param_names, init[p.var("intrinsics", cam.group).key], strict=True))
        assert vec["fx"] == pytest.approx(f_dlt, rel=1e-9)
        assert abs(f_dlt / f_ref - 1) > 1e-7  # the two differ: the test tells them apart


def test_plane_frames_fill_is_plane_frame():
    """``PlaneFrames.fill`` (one batch) memoises :func:`plane_frame`'s frames exactly: boards
    with one z (its fast path), a tilted plane, a non-planar target."""
    from types import SimpleNamespace

    from slrigid.init.corners import PlaneFrames

    rng = np.random.default_rng(25)
    board = np.c_[rng.normal(size=(20, 2)), np.zeros(20)]
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    targets = [board, board + [0, 0, 2.5], board @ R.T + 1.0, rng.normal(size=(12, 3)), board[:5] - [0, 0, 1]]
    items = [(0, i, SimpleNamespace(target_points=P)) for i, P in enumerate(targets)]
    planes = PlaneFrames()
    planes.fill(items)
    for i, P in enumerate(targets):
        T, Q = plane_frame(P)
        T2, Q2 = planes[(0, i)]
        assert (T is None) == (T2 is None) and np.array_equal(Q, Q2)
        assert T is None or np.array_equal(T, T2)


def test_dlt_blocks_are_the_9x9_inverse_iteration():
    """``_dlt``'s block inverse iteration gives the 9 x 9 one's homographies (``_dlt_9x9``), and
    a view with collinear plane points (no unique null vector) gets exactly the latter's."""
    from slrigid.init.corners import _dlt, _dlt_9x9
    from slrigid.init.views import padded_views

    rng = np.random.default_rng(26)
    objs, imgs, _ = _views(rng, n_views=6)
    d = np.arange(8) * 30.0
    objs[2], imgs[2] = np.c_[d, 0.5 * d + 3.0], imgs[2][:8]  # one diagonal line of the board
    Q, X, m = padded_views(objs, imgs)
    H, bad = _dlt(Q, X, m)
    H9, bad9 = _dlt_9x9(Q, X, m)
    assert not bad.any() and not bad9.any()
    assert np.array_equal(H[2], H9[2])
    np.testing.assert_allclose(H, H9, rtol=1e-12, atol=1e-12 * np.abs(H9).max())


@pytest.mark.parametrize("name", ["two_arm_gantry", "facing_devices"])
def test_plane_frames_padded_from_fill_is_the_frames(name):
    """``PlaneFrames.padded`` of views that ``fill`` batched (in any key order) gives exactly
    the arrays built from the frames one by one."""
    from slrigid.init.corners import PlaneFrames
    from slrigid.io.readers import observations_from_dict, setup_from_dict
    from slrigid.model.problem import Problem
    from slrigid.sim.synth import make_rig

    rig = make_rig(name, seed=0, noise_px=0.1)
    s = setup_from_dict(rig["setup"])
    p = Problem.build(s, observations_from_dict(rig["observations"], s))
    items = [(ci, oi, ob) for ci, oi, _, ob in p.obs.iter_observations()]
    keys = [(ci, oi) for ci, oi, _ in items][::-1]  # another order than fill's
    batched, alone = PlaneFrames(), PlaneFrames()
    batched.fill(items)
    for ci, oi, ob in items:
        alone.get_frame(ci, oi, ob)
    for a, b in zip(batched.padded(p, keys), alone.padded(p, keys), strict=True):
        assert a.shape == b.shape and np.array_equal(a, b)

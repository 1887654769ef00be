"""``slrigid.init.ippe`` (SOLVEPNP_IPPE vectorised over views) gives OpenCV's answer.

The reference is ``corners.pose_candidates`` (``cv2.solvePnPGeneric(..., SOLVEPNP_IPPE)``
per view): the same candidates, in the same order (the better reprojection error first),
within 1e-6 rad and 1e-6 relative translation.
"""

from __future__ import annotations

import numpy as np
import pytest

from slrigid import load_observations, load_setup
from slrigid.geometry import make_T, rot_axis_angle
from slrigid.init import initialize
from slrigid.init.corners import (
    PlaneFrames,
    camera_matrix,
    opencv_distortion,
    plane_frame,
    pose_candidates,
)
from slrigid.init.ippe import (
    candidates,
    normalized_points,
    planar_pose_candidates,
    pose_candidates_cameras,
    solve,
)
from slrigid.io.readers import observations_from_dict, setup_from_dict
from slrigid.model.problem import Problem
from slrigid.sim.synth import RIGS, make_rig

ROT_TOL, TRANS_TOL = 1e-6, 1e-6
K0 = np.array([[800.0, 0.0, 319.5], [0.0, 790.0, 239.5], [0.0, 0.0, 1.0]])
DIST0 = np.array([-0.25, 0.08, 1e-3, -5e-4])


def rot_angle(A, B):
    R = A[:3, :3].T @ B[:3, :3]
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
    return float(np.arctan2(np.linalg.norm(w), (np.trace(R) - 1) / 2))


def same_pose(A, B):
    return (rot_angle(A, B) < ROT_TOL
            and np.linalg.norm(A[:3, 3] - B[:3, 3]) <= TRANS_TOL * np.linalg.norm(A[:3, 3]))


def assert_same_candidates(ref, new, what=""):
    assert len(ref) == len(new), f"{what}: {len(ref)} OpenCV candidates, {len(new)} here"
    for k, (A, B) in enumerate(zip(ref, new, strict=True)):
        # the order may only differ where OpenCV's two solutions coincide within the tolerance
        assert same_pose(A, B) or (len(ref) == 2 and same_pose(ref[0], ref[1])), (
            f"{what}: candidate {k}: {rot_angle(A, B):.2e} rad, "
            f"{np.linalg.norm(A[:3, 3] - B[:3, 3]) / np.linalg.norm(A[:3, 3]):.2e} relative")


def board(cols=8, rows=6, sx=0.03, sy=0.03):
    g = np.stack(np.meshgrid(np.arange(cols) * sx, np.arange(rows) * sy), -1).reshape(-1, 2)
    return np.column_stack([g, np.zeros(len(g))])


def project(K, dist, cam_T_tgt, pts, noise, rng):
    import cv2

    rvec = cv2.Rodrigues(cam_T_tgt[:3, :3])[0]
    px = cv2.projectPoints(pts, rvec, cam_T_tgt[:3, 3], K, dist)[0].reshape(-1, 2)
    return px + rng.normal(0.0, noise, px.shape) if noise else px


def facing_pose(rng, tilt, dist=0.6, pts=None):
    """camera_T_target: the board's centre on the optical axis (+ jitter), tilted by ``tilt``."""
    axis = rng.normal(size=3)
    R = rot_axis_angle(axis / np.linalg.norm(axis), tilt)
    centre = np.zeros(3) if pts is None else pts.mean(axis=0)
    t = np.array([rng.normal(0, 0.03), rng.normal(0, 0.03), dist]) - R @ centre
    return make_T(R, t)


def check_views(K, dist, targets, pixels, what):
    frames = [plane_frame(P) for P in targets]
    new = planar_pose_candidates(K, dist, frames, pixels)
    assert len(new) == len(targets)
    for i, (P, x, f, c) in enumerate(zip(targets, pixels, frames, new, strict=True)):
        assert_same_candidates(pose_candidates(K, dist, P, x, f), c, f"{what} view {i}")
    return new


@pytest.mark.parametrize("noise", [0.0, 0.3, 1.0])
@pytest.mark.parametrize("dist", [None, DIST0])
def test_random_views(noise, dist):
    rng = np.random.default_rng(1)
    pts = board()
    poses = [facing_pose(rng, np.radians(rng.uniform(5, 60)), rng.uniform(0.3, 1.5), pts) for _ in range(40)]
    pixels = [project(K0, dist, T, pts, noise, rng) for T in poses]
    new = check_views(K0, dist, [pts] * len(poses), pixels, f"noise {noise}")
    if noise == 0.0:  # and the first candidate is the truth
        assert all(same_pose(T, c[0]) or rot_angle(T, c[0]) < 1e-8 for T, c in zip(poses, new, strict=True))


@pytest.mark.parametrize("tilt", [0.0, 1e-6, 1e-4, 1e-3, 1e-2])
def test_near_fronto_parallel(tilt):
    """The two IPPE solutions nearly coincide: same candidates, order included where they differ."""
    rng = np.random.default_rng(2)
    pts = board(9, 7, 0.025, 0.025)
    poses = [facing_pose(rng, tilt, rng.uniform(0.4, 1.0), pts) for _ in range(12)]
    for noise in (0.0, 0.05):
        pixels = [project(K0, DIST0, T, pts, noise, rng) for T in poses]
        check_views(K0, DIST0, [pts] * len(poses), pixels, f"tilt {tilt} noise {noise}")


def test_small_far_boards_ambiguous():
    """Tiny distant boards: the two solutions fit almost equally well (the flip ambiguity), so
    their order rests on OpenCV's float32 reprojection errors (the views within 1e-3)."""
    import cv2

    rng = np.random.default_rng(3)
    pts = board(3, 3, 0.01, 0.01)
    poses = [facing_pose(rng, np.radians(rng.uniform(0, 40)), rng.uniform(3.0, 6.0), pts) for _ in range(200)]
    pixels = [project(K0, DIST0, T, pts, 0.3, rng) for T in poses]
    new = check_views(K0, DIST0, [pts] * len(poses), pixels, "small far boards")
    close = 0
    for x, c in zip(pixels, new, strict=True):
        if len(c) == 2:
            u = cv2.undistortPoints(x.reshape(-1, 1, 2), K0, DIST0).reshape(-1, 2)
            cam = [pts @ T[:3, :3].T + T[:3, 3] for T in c]
            e = [np.sqrt(np.mean((X[:, :2] / X[:, 2:] - u) ** 2)) for X in cam]
            assert e[0] <= e[1] * (1 + 1e-6)
            close += abs(e[0] - e[1]) < 1e-3 * e[1]
    assert close >= 10


def test_unequal_point_counts_and_non_square_boards():
    rng = np.random.default_rng(4)
    targets, pixels = [], []
    for k in range(25):
        full = board(int(rng.integers(3, 12)), int(rng.integers(2, 9)), rng.uniform(0.01, 0.05),
                     rng.uniform(0.01, 0.05))
        keep = np.sort(rng.choice(len(full), size=int(rng.integers(4, len(full) + 1)), replace=False))
        pts = full[keep] if k % 3 else full
        T = facing_pose(rng, np.radians(rng.uniform(5, 50)), rng.uniform(0.3, 1.2), pts)
        targets.append(pts)
        pixels.append(project(K0, DIST0, T, pts, 0.2, rng))
    assert len({len(p) for p in targets}) > 5
    new = check_views(K0, DIST0, targets, pixels, "unequal counts")
    # the list interface gives the same
    frames = [plane_frame(P) for P in targets]
    M, ok = solve([f[1] for f in frames], normalized_points(K0, DIST0, pixels))
    for a, b in zip(new, candidates(M, ok, [f[0] for f in frames]), strict=True):
        assert len(a) == len(b) and all(np.array_equal(A, B) for A, B in zip(a, b, strict=True))


def test_target_plane_not_at_z0():
    """Boards lying in a tilted plane of the target frame, or at z != 0: plane_frame's frame."""
    rng = np.random.default_rng(5)
    targets, pixels = [], []
    for k in range(20):
        flat = board(7, 5, 0.03, 0.02)
        if k % 2:
            axis = rng.normal(size=3)
            R = rot_axis_angle(axis / np.linalg.norm(axis), rng.uniform(0.2, 2.5))
            Tt = make_T(R, rng.normal(0, 0.2, 3))
        else:
            Tt = make_T(np.eye(3), np.array([0.0, 0.0, rng.uniform(-0.3, 0.3)]))
        pts = flat @ Tt[:3, :3].T + Tt[:3, 3]
        cam_T_flat = facing_pose(rng, np.radians(rng.uniform(5, 50)), rng.uniform(0.4, 1.2), flat)
        T = cam_T_flat @ np.linalg.inv(Tt)
        targets.append(pts)
        pixels.append(project(K0, DIST0, T, pts, 0.1, rng))
    assert all(plane_frame(P)[0] is not None for P in targets)
    new = check_views(K0, DIST0, targets, pixels, "plane not at z = 0")
    assert all(c for c in new)


def test_degenerate_and_short_views_fail_alone():
    """A view with collinear points, or fewer than 4, gives [], the others are unaffected."""
    rng = np.random.default_rng(6)
    pts = board()
    line = board(8, 1)  # one row: collinear
    T = facing_pose(rng, 0.4, 0.8, pts)
    targets = [pts, line, pts[:3], pts]
    pixels = [project(K0, DIST0, T, P, 0.1, rng) for P in targets]
    frames = [plane_frame(P) for P in targets]
    new = planar_pose_candidates(K0, DIST0, frames, pixels)
    assert new[1] == [] and new[2] == []
    for i in (0, 3):
        assert_same_candidates(pose_candidates(K0, DIST0, targets[i], pixels[i], frames[i]), new[i])
    # a view with a NaN pixel fails alone (OpenCV: NaN poses, dropped)
    bad = pixels[3].copy()
    bad[5] = np.nan
    new = planar_pose_candidates(K0, DIST0, [frames[0], frames[3]], [pixels[0], bad])
    assert new[1] == [] == pose_candidates(K0, DIST0, pts, bad, frames[3])
    assert_same_candidates(pose_candidates(K0, DIST0, pts, pixels[0], frames[0]), new[0])
    # collinear image points of a non-collinear board (seen edge-on) fail too
    edge = np.column_stack([np.linspace(100, 500, len(pts)), np.full(len(pts), 240.0)])
    M, ok = solve([pts[:, :2]], [np.linalg.solve(K0, np.column_stack([edge, np.ones(len(edge))]).T).T[:, :2]])
    assert not ok[0]


def test_several_cameras_in_one_batch():
    rng = np.random.default_rng(7)
    pts = board(6, 5, 0.04, 0.03)
    K1 = np.array([[500.0, 0.0, 300.0], [0.0, 505.0, 200.0], [0, 0, 1.0]])
    K2 = np.array([[1200.0, 0.0, 640.0], [0.0, 1200.0, 480.0], [0, 0, 1.0]])
    lenses = [(K0, DIST0), (K1, None), (K2, np.array([0.1, -0.02, 0, 0]))]
    groups, ref = [], []
    for K, dist in lenses:
        poses = [facing_pose(rng, np.radians(rng.uniform(5, 50)), rng.uniform(0.4, 1.5), pts)
                 for _ in range(7)]
        pixels = [project(K, dist, T, pts, 0.2, rng) for T in poses]
        frames = [plane_frame(pts)] * len(poses)
        groups.append((K, dist, frames, pixels))
        ref += [pose_candidates(K, dist, pts, x, f) for x, f in zip(pixels, frames, strict=True)]
    new = pose_candidates_cameras(groups)
    assert len(new) == len(ref)
    for i, (a, b) in enumerate(zip(ref, new, strict=True)):
        assert_same_candidates(a, b, f"view {i}")


def per_view_reference(problem, intr, planes):
    out = []
    for ref in problem.refs:
        ob = problem.obs.configurations[ref.config].observations[ref.index]
        cam = problem.setup.camera(ref.camera)
        vec = intr[problem.var("intrinsics", cam.group).key]
        K, dist = camera_matrix(vec, cam.param_names), opencv_distortion(vec, cam.param_names)
        frame = planes.get_frame(ref.config, ref.index, ob)
        out.append(pose_candidates(K, dist, ob.target_points, ob.image_points, frame))
    return out


def check_problem(problem, what):
    planes = PlaneFrames()
    intr, _ = initialize.initial_intrinsics(problem, "corners", planes)
    poses, n_pnp = initialize.observation_poses(problem, intr, "corners", planes)
    ref = per_view_reference(problem, intr, planes)
    assert n_pnp == sum(bool(c) for c in ref)
    for i, (a, b) in enumerate(zip(ref, poses, strict=True)):
        assert_same_candidates(a, b, f"{what} image {i}")


@pytest.mark.parametrize("name", RIGS)
@pytest.mark.parametrize("seed,noise", [(0, 0.0), (1, 0.5)])
def test_synthetic_rigs(name, seed, noise):
    r = make_rig(name, seed=seed, noise_px=noise)
    s = setup_from_dict(r["setup"], "setup.yaml")
    o = observations_from_dict(r["observations"], s, "observations.json")
    check_problem(Problem.build(s, o), f"{name} seed {seed}")


@pytest.mark.parametrize("name", ["stereo_pair", "spherical_gantry", "two_arm_gantry", "facing_devices",
                                  "ladybug"])
def test_shared_datasets(shared_dir, name):
    d = shared_dir / name
    s = load_setup(d / "setup.yaml")
    check_problem(Problem.build(s, load_observations(d / "observations.json", s)), name)


@pytest.mark.parametrize("dist", [None, np.zeros(4), DIST0, np.array([0.05, -0.01, 0.0, 0.0]),
                                  np.array([-0.6, 0.05, 0.0, 0.0]), np.array([0.1, -0.3, 0.0, 0.0]),
                                  np.array([-0.2, -0.3, 1e-3, 0.0, 0.1])])
def test_undistort_matches_opencv(dist):
    """``undistort`` / ``undistort_many`` (numpy) give ``cv2.undistortPoints``'s values (the
    same arithmetic in the same order: bit for bit with OpenCV 5.1; held to 1e-12 so that
    another build's rounding does not fail it): skew ignored, NaN pixels, points far outside
    the image (OpenCV's icdist < 0 break)."""
    import cv2

    from slrigid.init.ippe import undistort, undistort_many

    rng = np.random.default_rng(8)
    K = np.array([[800.0, 0.5, 640.0], [0.0, 810.0, 480.0], [0.0, 0.0, 1.0]])
    px = rng.uniform(-600.0, 1900.0, (2000, 2))
    px[3] = np.nan
    ref = cv2.undistortPoints(px.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    np.testing.assert_allclose(undistort(K, dist, px), ref, rtol=0, atol=1e-12, equal_nan=True)
    lenses = [(K, dist, px[:700]), (K0, DIST0, px[700:1500]), (K0, None, px[1500:])]
    ref = np.concatenate([cv2.undistortPoints(x.reshape(-1, 1, 2), k, d).reshape(-1, 2)
                          for k, d, x in lenses])
    np.testing.assert_allclose(undistort_many(lenses), ref, rtol=0, atol=1e-12, equal_nan=True)

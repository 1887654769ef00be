"""Hand-eye rigs (sim/handeye.py) and noise on measured poses (issue 17)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from slrigid.errors import InputError
from slrigid.geometry import inv_T, make_T, so3_log
from slrigid.sim import synth
from slrigid.sim.handeye import HANDEYE_RIGS, MARGIN_PX, board_points, make_handeye


def _pose(d) -> np.ndarray:
    return make_T(np.asarray(d["R"], float), np.asarray(d["t"], float))


def _camera_T_board(rig: dict, cid: str, wrist: np.ndarray) -> np.ndarray:
    fr = rig["truth"]["frames"]
    if rig["truth"]["rig"] == "handeye_static":
        return inv_T(_pose(fr["camera"]["pose"])) @ wrist @ _pose(fr["board"]["pose"])
    return inv_T(wrist @ _pose(fr["camera"]["pose"])) @ _pose(fr["board"]["pose"])


@pytest.mark.parametrize("name", HANDEYE_RIGS)
def test_image_points_are_the_truth_projected(name):
    r = synth.make_rig(name, seed=3)  # dispatched by synth.make_rig
    intr = r["truth"]["intrinsics"]["camera"]
    K = np.array([[intr["fx"], 0, intr["cx"]], [0, intr["fy"], intr["cy"]], [0, 0, 1]])
    dist = np.array([intr["k1"], intr["k2"], 0.0, 0.0])
    w, h = r["setup"]["cameras"][0]["image_size"]
    for cfg in r["observations"]["configurations"]:
        wrist = _pose(r["truth"]["frames"]["wrist"]["poses"][cfg["id"]])
        T = _camera_T_board(r, cfg["id"], wrist)
        ob = cfg["observations"][0]
        uv, _ = cv2.projectPoints(board_points(), cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, dist)
        np.testing.assert_allclose(ob["image_points"], uv.reshape(-1, 2), atol=1e-6)
        pts = np.asarray(ob["image_points"])
        assert pts.min() >= MARGIN_PX and pts[:, 0].max() <= w - 1 - MARGIN_PX
        assert pts[:, 1].max() <= h - 1 - MARGIN_PX


@pytest.mark.parametrize("name", HANDEYE_RIGS)
def test_robot_noise_on_the_measured_poses_only(name):
    rd, rt = 0.2, 1.5
    r = make_handeye(name, seed=1, robot_noise_deg=rd, robot_noise=rt, n_poses=150)
    exact = make_handeye(name, seed=1, robot_noise_deg=0.0, robot_noise=0.0, n_poses=150)
    assert r["truth"]["frames"] == exact["truth"]["frames"]  # the truth keeps the exact poses
    rot, tr = [], []
    for cfg, cfg0 in zip(r["observations"]["configurations"],
                         exact["observations"]["configurations"], strict=True):
        M, W = _pose(cfg["measured"]["wrist"]), _pose(r["truth"]["frames"]["wrist"]["poses"][cfg["id"]])
        assert np.array_equal(_pose(cfg0["measured"]["wrist"]), W)
        rot.append(so3_log(W[:3, :3].T @ M[:3, :3]))
        tr.append(M[:3, 3] - W[:3, 3])
        # the images do not depend on the robot noise
        assert cfg["observations"][0]["image_points"] == cfg0["observations"][0]["image_points"]
    assert np.degrees(np.std(rot)) == pytest.approx(rd, rel=0.1)
    assert np.std(tr) == pytest.approx(rt, rel=0.1)
    assert abs(np.mean(tr)) < 4 * rt / math.sqrt(450)
    given = r["setup"]["variants"]["given"]["wrist"]
    assert (given["sigma_rotation_deg"], given["sigma_translation"]) == (rd, rt)


def test_seeded_and_options_checked():
    assert make_handeye("handeye_static", seed=2) == make_handeye("handeye_static", seed=2)
    assert make_handeye("handeye_static", seed=2) != make_handeye("handeye_static", seed=3)
    with pytest.raises(InputError, match="no option"):
        synth.make_rig("handeye_wrist", arm_tilt_deg=1.0)
    with pytest.raises(InputError, match="robot_noise"):
        make_handeye("handeye_wrist", robot_noise=-1.0)
    with pytest.raises(InputError, match="unknown rig"):
        synth.make_rig("handeye_nothing")


def test_cli_synth_writes_a_hand_eye_rig(tmp_path):
    from slrigid.cli import main

    assert main(["synth", "handeye_wrist", "-o", str(tmp_path / "w"), "--seed", "4",
                 "--robot-noise-deg", "0.1", "--robot-noise", "0.5"]) == 0
    text = (tmp_path / "w" / "setup.yaml").read_text()
    assert "sigma_rotation_deg: 0.1" in text and "sigma_translation: 0.5" in text
    assert {p.name for p in (tmp_path / "w").iterdir()} == {"setup.yaml", "observations.json",
                                                            "truth.json"}


# ----------------------------------------------------------------- noise on measured poses
import json  # noqa: E402

import yaml  # noqa: E402

from slrigid.driver import calibrate  # noqa: E402
from slrigid.errors import ConfigError  # noqa: E402
from slrigid.io.readers import load_observations, load_setup, setup_to_dict  # noqa: E402
from slrigid.model.problem import Problem  # noqa: E402
from slrigid.sim.truth import values_from_truth  # noqa: E402


def _write(tmp_path, rig: dict, wrist=None, frames=None) -> tuple:
    setup = json.loads(json.dumps(rig["setup"]))
    if wrist is not None:
        setup["frames"][1]["joint"] = wrist
    if frames is not None:
        setup["frames"] = frames
    (tmp_path / "setup.yaml").write_text(yaml.safe_dump(setup))
    (tmp_path / "observations.json").write_text(json.dumps(rig["observations"]))
    return str(tmp_path / "setup.yaml"), str(tmp_path / "observations.json")


def test_reader_noise_keys_round_trip(tmp_path):
    r = make_handeye("handeye_static", seed=0, n_poses=6)
    s, _ = _write(tmp_path, r, {"type": "measured", "sigma_rotation_deg": 0.05,
                                "sigma_translation": "estimate"})
    j = load_setup(s).frame("wrist").joint
    assert j.noisy_pose and j.sigma_rotation == pytest.approx(math.radians(0.05))
    assert j.sigma_translation is None and j.estimate == ("sigma_translation",)
    d = setup_to_dict(load_setup(s))
    assert d["frames"][1]["joint"] == {"type": "measured", "sigma_rotation_deg": 0.05,
                                       "sigma_translation": "estimate"}
    v = load_setup(str(tmp_path / "setup.yaml")).variants["estimate"]["wrist"]
    assert v.estimate == ("sigma_rotation", "sigma_translation")
    plain = load_setup(_write(tmp_path, r)[0]).frame("wrist").joint
    assert not plain.noisy_pose and plain.estimate == ()


@pytest.mark.parametrize("joint, key, words", [
    ({"type": "measured", "sigma_rotation_deg": 0.0, "sigma_translation": 0.3},
     "sigma_rotation_deg", "positive"),
    ({"type": "measured", "sigma_rotation_deg": 0.05, "sigma_translation": -1},
     "sigma_translation", "positive"),
    ({"type": "measured", "sigma_rotation_deg": 0.05, "sigma_translation": "guess"},
     "sigma_translation", "estimate"),
    ({"type": "measured", "sigma_rotation_deg": 0.05}, "sigma_rotation_deg", "both"),
    ({"type": "rigid", "sigma_rotation_deg": 0.05}, "sigma_rotation_deg", "measured"),
    ({"type": "casual", "sigma_deg": 0.05}, "sigma_deg", "measured"),
])
def test_bad_noise_keys_exit_2_naming_file_and_key(tmp_path, capsys, joint, key, words):
    from slrigid.cli import main

    r = make_handeye("handeye_static", seed=0, n_poses=6)
    s, o = _write(tmp_path, r, joint)
    with pytest.raises(ConfigError) as e:
        load_setup(s)
    assert e.value.key.endswith(key) and e.value.file == s
    assert main(["calibrate", s, o, "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert s in err and key in err and words in err


def test_sigma_on_an_unmeasured_joint_value_exits_2(tmp_path, capsys):
    from slrigid.cli import main

    r = make_handeye("handeye_static", seed=0, n_poses=6)
    frames = json.loads(json.dumps(r["setup"]["frames"]))
    frames.append({"name": "pan", "parent": "camera",
                   "joint": {"type": "revolute", "axis": [0, 0, 1], "angle": "unknown",
                             "sigma_deg": "estimate"}})
    s, o = _write(tmp_path, r, frames=frames)
    assert main(["check", s, o]) == 2
    err = capsys.readouterr().err
    assert "sigma_deg" in err and "angle: measured" in err and s in err


# ------------------------------------------------ bad input exits 2 (issue 17, acceptance 5)
def _pan(joint: dict) -> dict:
    """An extra frame under the camera with ``joint`` (nothing attached to it)."""
    return {"name": "pan", "parent": "camera", "joint": joint}


@pytest.mark.parametrize("extra, key, words", [
    # a zero or negative sigma on an encoder
    (_pan({"type": "revolute", "axis": [0, 0, 1], "angle": "measured", "sigma_deg": 0}),
     "frames[3].joint.sigma_deg", "positive"),
    (_pan({"type": "prismatic", "axis": [0, 0, 1], "position": "measured", "sigma": -0.5}),
     "frames[3].joint.sigma", "positive"),
    # a sigma key on a joint type without a measurement
    (_pan({"type": "fixed", "sigma_rotation_deg": 0.05, "sigma_translation": 0.3}),
     "frames[3].joint.sigma_rotation_deg", "measured"),
    (_pan({"type": "rigid", "sigma_translation": 0.3}), "frames[3].joint.sigma_translation",
     "measured"),
    (_pan({"type": "casual", "sigma": "estimate"}), "frames[3].joint.sigma", "measured"),
])
def test_bad_encoder_and_joint_noise_keys_exit_2(tmp_path, capsys, extra, key, words):
    from slrigid.cli import main

    r = make_handeye("handeye_static", seed=0, n_poses=6)
    s, o = _write(tmp_path, r, frames=[*json.loads(json.dumps(r["setup"]["frames"])), extra])
    with pytest.raises(ConfigError) as e:
        load_setup(s)
    assert e.value.file == s and e.value.key == key
    for cmd in (["calibrate", s, o, "-o", str(tmp_path / "out")], ["check", s, o],
                ["consistency", s, o, "-o", str(tmp_path / "c")]):
        assert main(cmd) == 2
        err = capsys.readouterr().err
        assert f"{s}: {key}" in err and words in err, (cmd, err)


def test_sigma_zero_in_a_variant_names_the_variant_key(tmp_path, capsys):
    from slrigid.cli import main

    r = make_handeye("handeye_static", seed=0, n_poses=6)
    r = json.loads(json.dumps(r))
    r["setup"]["variants"]["given"]["wrist"]["sigma_translation"] = 0
    s, o = _write(tmp_path, r)
    assert main(["calibrate", s, o, "-o", str(tmp_path / "out"), "--variant", "given"]) == 2
    err = capsys.readouterr().err
    assert f"{s}: variants.given.wrist.sigma_translation" in err and "positive" in err


@pytest.mark.parametrize("variant, key", [
    (None, "frames[1].joint.sigma_rotation_deg"),
    ("estimate", "variants.estimate.wrist.sigma_rotation_deg"),
])
def test_estimate_without_redundancy_exits_2(tmp_path, capsys, variant, key):
    """'estimate' on a measured pose seen in one configuration only: no redundancy."""
    from slrigid.analysis.vce import fit_noise
    from slrigid.cli import main

    r = json.loads(json.dumps(make_handeye("handeye_static", seed=0, n_poses=6)))
    r["observations"]["configurations"] = r["observations"]["configurations"][:1]
    wrist = ({"type": "measured", "sigma_rotation_deg": "estimate", "sigma_translation": "estimate"}
             if variant is None else None)
    s, o = _write(tmp_path, r, wrist)
    setup = load_setup(s)
    with pytest.raises(InputError, match="at least 2 configurations") as e:
        fit_noise(setup, load_observations(o, setup), variant)
    assert f"{s}: {key}" in str(e.value)
    assert main(["calibrate", s, o, "-o", str(tmp_path / "out"),
                 *(["--variant", variant] if variant else [])]) == 2
    err = capsys.readouterr().err
    assert f"{s}: {key}" in err and "redundancy" in err and "give a number" in err
    # with numbers instead, the same file is not refused for want of redundancy
    s, o = _write(tmp_path, r)
    main(["calibrate", s, o, "-o", str(tmp_path / "out2"), "--variant", "given"])
    assert "redundancy" not in capsys.readouterr().err


@pytest.mark.parametrize("name", HANDEYE_RIGS)
def test_noisy_measured_pose_is_a_variable_with_a_prior(tmp_path, name):
    """Noise-free images and robot poses: the solve lands on the truth, and every measured
    pose is a Pose3 variable per configuration at its measured (= true) value."""
    r = make_handeye(name, seed=5, n_poses=8, robot_noise_deg=0.0, robot_noise=0.0)
    s, o = _write(tmp_path, r, {"type": "measured", "sigma_rotation_deg": 0.05,
                                "sigma_translation": 0.3})
    setup = load_setup(s)
    obs = load_observations(o, setup)
    p = Problem.build(setup, obs)
    meas = [v for v in p.variables if v.role == "measured"]
    assert [v.config for v in meas] == list(range(8)) and all(v.kind == "pose" for v in meas)
    truth = values_from_truth(p, r["truth"])
    res = calibrate(setup, obs, gauge_at=truth)
    for v in p.variables:
        if v.kind == "pose":
            np.testing.assert_allclose(res.values[v.key], truth[v.key], atol=1e-6)
    # one single-key factor (the prior) per measured pose, of dimension 6, zero at the truth
    graph, keys = res.graph, {v.key for v in meas}
    priors = [graph.at(i) for i in range(graph.size())
              if len(graph.at(i).keys()) == 1 and graph.at(i).keys()[0] in keys]
    assert len(priors) == 8 and all(f.dim() == 6 for f in priors)
    assert max(f.error(res.gtsam_values) for f in priors) < 1e-12


def test_prior_rows_in_the_uncertainty_match_the_graph(tmp_path):
    """The uncertainty's information (corners / sigma^2 + prior rows) equals GTSAM's
    Marginals on the solve's graph with the same sigma: the robot priors are counted alike."""
    from slrigid.analysis.uncertainty import Uncertainty

    r = make_handeye("handeye_static", seed=2, n_poses=8, noise_px=0.3)
    s, o = _write(tmp_path, r, {"type": "measured", "sigma_rotation_deg": 0.05,
                                "sigma_translation": 0.3})
    setup = load_setup(s)
    obs = load_observations(o, setup)
    res = calibrate(setup, obs)
    u = Uncertainty(res, sigma=0.3)
    assert u.n_encoder_rows == 6 * 8
    key = res.problem.key("rigid", "camera")
    C_marg = u.cov([key])
    C_np = u._cov_numpy([key], np.array([0, 6]))
    np.testing.assert_allclose(C_marg, C_np, rtol=1e-6, atol=1e-14)
    # the dof are those of the exact rig: 6 prior rows per 6 pose unknowns
    exact = calibrate(load_setup(_write(tmp_path, r)[0]), obs)
    assert Uncertainty(exact, sigma=0.3).dof == u.dof
    # the robot noise widens the hand-eye's error bars
    ue = Uncertainty(exact, sigma=0.3)
    assert np.all(np.diag(C_marg) > np.diag(ue.cov([exact.problem.key("rigid", "camera")])))


# ------------------------------------------------- bench/handeye.py: OpenCV's conventions
@pytest.mark.parametrize("name", HANDEYE_RIGS)
def test_bench_opencv_frames_recover_a_noise_free_rig(name):
    """Without noise every OpenCV method and slrigid land on the true hand-eye and board
    transforms: the bench's inversions and frame names are right (eye-to-hand and -in-hand)."""
    from bench import handeye as bh

    r = make_handeye(name, seed=7, noise_px=0.0, robot_noise_deg=0.0, robot_noise=0.0)
    T0, B0 = bh.truth_poses(r)
    got = bh.opencv_solve(r)
    assert set(got) == {f"calibrateHandEye {m}" for m in bh.HAND_EYE} | {
        f"calibrateRobotWorldHandEye {m}" for m in bh.ROBOT_WORLD}
    for he, bd in [*got.values(), bh.slrigid_solve(r, noise=False)]:
        for T, T_true in ((he, T0), (bd, B0)):
            rot, t = bh.errors(T, T_true)
            assert rot < 1e-3 and t < 1e-3
    # with noise the errors are of the size of the noise, not of a wrong frame
    noisy = bh.rig(name, 7)
    for he, bd in bh.opencv_solve(noisy).values():
        assert bh.errors(he, T0)[0] < 1.0 and bh.errors(bd, B0)[1] < 20.0


# ----------------------------------------------------------------- Monte Carlo (issue 17)
def _truth_blocks(rig: dict, u) -> dict:
    """name -> (error vector [rotation in parent, translation] or intrinsics, covariance)."""
    p = u.problem
    out = {}
    for v in p.variables:
        if v.role == "rigid":
            T = _pose(rig["truth"]["frames"][v.name]["pose"])
            X = u.values[v.key]
            d = np.concatenate([so3_log(X[:3, :3] @ T[:3, :3].T), X[:3, 3] - T[:3, 3]])
            out[f"frame {v.name}"] = (d, u.variable_pose(v).cov)
        elif v.role == "intrinsics":
            cam = p.setup.groups()[v.name][0]
            free = [i for i, n in enumerate(cam.param_names) if n not in cam.fix]
            true = np.array([rig["truth"]["intrinsics"]["camera"][n] for n in cam.param_names])
            C = u.cov([v.key])[np.ix_(free, free)]
            out["intrinsics"] = ((np.asarray(u.values[v.key]) - true)[free], C)
    return out


def monte_carlo(name: str, draws: int, *, first_seed: int = 1000, px: float = 0.3,
                rot_deg: float = 0.05, trans: float = 0.3, n_poses: int = 16) -> dict:
    """Coverage of the error bars with the robot noise estimated and ignored, over ``draws``
    synthetic rigs: per block the NEES (chi^2(dim) under honest error bars), per scalar the
    95 % coverage, and how often the true robot sigmas lie in their 95 % intervals."""
    import tempfile
    from pathlib import Path

    from slrigid.analysis.uncertainty import uncertainty_of
    from slrigid.analysis.vce import fit_noise

    stats: dict = {"estimated": {}, "ignored": {}, "draws": draws, "no_interval": [],
                   "robot_in_interval": {"sigma_rotation_deg": [], "sigma_translation": []},
                   "robot_ratio": {"sigma_rotation_deg": [], "sigma_translation": []},
                   "robot_dof": {"sigma_rotation_deg": [], "sigma_translation": []}}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(draws):
            rig = make_handeye(name, seed=first_seed + k, noise_px=px, robot_noise_deg=rot_deg,
                               robot_noise=trans, n_poses=n_poses)
            s, o = _write(Path(tmp), rig)
            setup = load_setup(s)
            obs = load_observations(o, setup)
            fit = fit_noise(setup, obs, "estimate")
            _, gr, gt = fit.groups
            for g, true in ((gr, math.radians(rot_deg)), (gt, trans)):
                iv = g.interval_95()  # None: a level the data did not estimate (at its floor)
                if iv is None:
                    stats["no_interval"].append(f"seed {first_seed + k} {g.file_key}")
                stats["robot_in_interval"][g.file_key].append(
                    iv is not None and iv[0] <= true <= iv[1])
                stats["robot_ratio"][g.file_key].append(g.sigma / true)
                stats["robot_dof"][g.file_key].append(g.dof)
            for mode, u in (("estimated", fit.uncertainty),
                            ("ignored", uncertainty_of(calibrate(setup, obs)))):
                for block, (d, C) in _truth_blocks(rig, u).items():
                    e = stats[mode].setdefault(block, {"nees": [], "inside": [], "n": 0})
                    e["nees"].append(float(d @ np.linalg.solve(C, d)))
                    e["inside"].append((np.abs(d) <= 1.96 * np.sqrt(np.diag(C))).tolist())
    from scipy.stats import chi2

    out: dict = {"rig": name, "draws": draws, "no_interval": stats["no_interval"],
                 "robot_sigma_in_95_interval": {k: float(np.mean(v)) for k, v
                                                in stats["robot_in_interval"].items()},
                 # the estimates' scatter against the chi^2(dof) the intervals assume
                 "robot_sigma_hat_over_true": {
                     k: {"mean": float(np.mean(v)), "var_of_square": float(np.var(np.square(v))),
                         "chi2_var_of_square": float(np.mean(2.0 / np.asarray(
                             stats["robot_dof"][k]))),
                         "mean_dof": float(np.mean(stats["robot_dof"][k]))}
                     for k, v in stats["robot_ratio"].items()}}
    for mode in ("estimated", "ignored"):
        for block, e in stats[mode].items():
            dim = len(e["inside"][0])
            nees = np.mean(e["nees"])
            lo, hi = chi2.ppf([0.025, 0.975], dim * draws) / draws  # band of the mean NEES
            cover = np.mean(e["inside"], axis=0)
            out[f"{mode} {block}"] = {"mean_nees": float(nees), "nees_band": [float(lo), float(hi)],
                                      "dim": dim, "coverage_95_min": float(cover.min()),
                                      "coverage_95_max": float(cover.max()),
                                      "coverage_95": [float(c) for c in cover]}
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name", HANDEYE_RIGS)
def test_monte_carlo_coverage_estimated_vs_ignored(name):
    """40 draws (the issue asks 200: `python tests/test_handeye.py mc NAME 200`): with the
    robot noise estimated the mean NEES of every block lies in its chi^2 band; ignored, the
    hand-eye blocks are far outside it (under-coverage). The band is family-wise 95 % over
    the six blocks of the two rigs this test checks (each at 1 - 0.05/6): six separate 95 %
    bands would fail honest error bars one run in four."""
    from scipy.stats import chi2

    draws, checks = 40, 6
    r = monte_carlo(name, draws)
    for block in ("frame camera", "frame board", "intrinsics"):
        e = r[f"estimated {block}"]
        a = 0.05 / checks
        lo, hi = chi2.ppf([a / 2, 1 - a / 2], e["dim"] * draws) / draws
        assert lo <= e["mean_nees"] <= hi, (block, lo, hi, e)
        assert e["coverage_95_min"] >= 0.85
    assert any(r[f"ignored frame {f}"]["mean_nees"] > 3 * r[f"ignored frame {f}"]["nees_band"][1]
               for f in ("camera", "board"))
    assert all(0.85 <= f <= 1.0 for f in r["robot_sigma_in_95_interval"].values())


if __name__ == "__main__":  # python tests/test_handeye.py mc handeye_static 200 [FIRST_SEED]
    import sys

    if sys.argv[1:2] == ["mc"]:
        first = int(sys.argv[4]) if len(sys.argv) > 4 else 1000
        print(json.dumps(monte_carlo(sys.argv[2], int(sys.argv[3]), first_seed=first), indent=1))

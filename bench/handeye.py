"""Hand-eye rigs: slrigid against OpenCV's hand-eye solvers, and `slrigid consistency` over seeds.

``python -m bench handeye [--repeats N]`` (N seeds, default 50): on the synthetic rigs
``handeye_static`` (eye-to-hand) and ``handeye_wrist`` (eye-in-hand) of ``slrigid.sim.handeye``,
16 robot poses, 0.3 px corner noise, robot noise 0.05 deg and 0.3 mm per component on the
measured wrist poses. slrigid: ``fit_noise`` on the ``estimate`` variant (the corner and
robot noise levels estimated with the calibration; also the plain setup, robot poses taken
as exact, for reference). OpenCV: ``cv2.calibrateCamera`` on the same corners (Cal3DS2's
model: k1, k2, ``CALIB_FIX_K3 | CALIB_ZERO_TANGENT_DIST``), ``cv2.solvePnP`` per image with
those intrinsics (OpenCV's own board poses), then every method of ``cv2.calibrateHandEye``
(TSAI, PARK, HORAUD, ANDREFF, DANIILIDIS) and of ``cv2.calibrateRobotWorldHandEye`` (SHAH,
LI) on those board poses and the measured (noisy) wrist poses. ``calibrateHandEye`` returns
the hand-eye alone; its world/board transform is the chordal mean over the images of the
chain through it (rotations averaged and projected on SO(3), translations averaged).
Eye-to-hand is solved with the usual inversion (base_T_gripper in place of gripper_T_base).

Hand-eye = the camera's mount (``world_T_camera`` eye-to-hand, ``wrist_T_camera``
eye-in-hand); world/board = the board's (``wrist_T_board``, ``world_T_board``). Errors
against the truth: the rotation angle of ``R_est R_true^T`` (deg) and ``|t_est - t_true|``
(mm), medians over the seeds.

``python -m bench handeye-consistency [--repeats N]`` (N seeds, default 50): ``slrigid
consistency`` (even/odd halves) on the same rigs, with the noise levels estimated
(``estimate`` variant) and with the robot noise ignored (the plain setup): how often the mean
z^2 lies in its 95 % chi^2 band, and how often the verdict is "error bars too small".
"""

from __future__ import annotations

import time

import numpy as np

from slrigid.analysis.consistency import consistency
from slrigid.analysis.vce import fit_noise
from slrigid.driver import calibrate
from slrigid.geometry import inv_T, make_T, project_rotation, so3_log
from slrigid.io.readers import observations_from_dict, setup_from_dict
from slrigid.sim.handeye import HANDEYE_RIGS, make_handeye

from .common import machine_line, med

PX, ROT_DEG, TRANS, N_POSES = 0.3, 0.05, 0.3, 16
HAND_EYE = ("TSAI", "PARK", "HORAUD", "ANDREFF", "DANIILIDIS")
ROBOT_WORLD = ("SHAH", "LI")
SLRIGID = "slrigid (noise estimated)"
SLRIGID_EXACT = "slrigid (robot poses exact)"


def rig(name: str, seed: int) -> dict:
    return make_handeye(name, seed=seed, noise_px=PX, robot_noise_deg=ROT_DEG,
                        robot_noise=TRANS, n_poses=N_POSES)


def _pose(d) -> np.ndarray:
    return make_T(np.asarray(d["R"], float), np.asarray(d["t"], float))


def errors(T: np.ndarray, T0: np.ndarray) -> tuple[float, float]:
    """(rotation error deg, translation error length unit) of ``T`` against ``T0``."""
    angle = np.linalg.norm(so3_log(T[:3, :3] @ T0[:3, :3].T))
    return float(np.degrees(angle)), float(np.linalg.norm(T[:3, 3] - T0[:3, 3]))


def _mean_pose(Ts: list[np.ndarray]) -> np.ndarray:
    """Chordal mean: the rotations' sum projected on SO(3), the translations' mean."""
    R = project_rotation(sum(T[:3, :3] for T in Ts))
    return make_T(R, np.mean([T[:3, 3] for T in Ts], axis=0))


def truth_poses(r: dict) -> tuple[np.ndarray, np.ndarray]:
    """(hand-eye, world/board) of the truth: the camera's and the board's frame poses."""
    fr = r["truth"]["frames"]
    return _pose(fr["camera"]["pose"]), _pose(fr["board"]["pose"])


def slrigid_solve(r: dict, noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
    setup = setup_from_dict(r["setup"])
    obs = observations_from_dict(r["observations"], setup)
    res = fit_noise(setup, obs, "estimate").result if noise else calibrate(setup, obs)
    p = res.problem
    return (np.asarray(res.values[p.key("rigid", "camera")]),
            np.asarray(res.values[p.key("rigid", "board")]))


def opencv_board_poses(r: dict) -> list[np.ndarray]:
    """``camera_T_board`` per image: cv2.calibrateCamera on all images, then cv2.solvePnP."""
    import cv2

    obs = [c["observations"][0] for c in r["observations"]["configurations"]]
    objp = [np.asarray(o["target_points"], np.float64) for o in obs]
    imgp = [np.asarray(o["image_points"], np.float64) for o in obs]
    size = tuple(r["setup"]["cameras"][0]["image_size"])
    flags = cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
    _, K, dist, _, _ = cv2.calibrateCamera(objp, imgp, size, None, None, flags=flags)
    out = []
    for P, u in zip(objp, imgp, strict=True):
        ok, rvec, tvec = cv2.solvePnP(P, u, K, dist)
        assert ok
        out.append(make_T(cv2.Rodrigues(rvec)[0], tvec.ravel()))
    return out


def opencv_solve(r: dict) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """method -> (hand-eye, world/board) from OpenCV's board poses and the measured wrist."""
    import cv2

    static = r["truth"]["rig"] == "handeye_static"
    cTb = opencv_board_poses(r)  # camera_T_board
    wTg = [_pose(c["measured"]["wrist"]) for c in r["observations"]["configurations"]]
    gTw = [inv_T(T) for T in wTg]
    out = {}
    # AX = XB: eye-in-hand X = gripper_T_camera from (base_T_gripper, camera_T_target);
    # eye-to-hand X = base_T_camera from (gripper_T_base, camera_T_target)
    A = gTw if static else wTg
    for m in HAND_EYE:
        R, t = cv2.calibrateHandEye([T[:3, :3] for T in A], [T[:3, 3:].copy() for T in A],
                                    [T[:3, :3] for T in cTb], [T[:3, 3:].copy() for T in cTb],
                                    method=getattr(cv2, f"CALIB_HAND_EYE_{m}"))
        X = make_T(R, t.ravel())
        if static:  # wrist_T_board = wrist_T_world world_T_camera camera_T_board
            board = _mean_pose([g @ X @ c for g, c in zip(gTw, cTb, strict=True)])
        else:  # world_T_board = world_T_wrist wrist_T_camera camera_T_board
            board = _mean_pose([w @ X @ c for w, c in zip(wTg, cTb, strict=True)])
        out[f"calibrateHandEye {m}"] = (X, board)
    # AX = ZB: camera_T_world(target)_i = camera_T_gripper gripper_T_base_i base_T_world.
    # Eye-in-hand: world = board, gripper = wrist. Eye-to-hand: the board on the gripper
    # plays the camera, the camera plays the world: board_T_camera_i = board_T_wrist
    # wrist_T_base_i base_T_camera.
    V = [inv_T(c) for c in cTb] if static else cTb
    for m in ROBOT_WORLD:
        Rbw, tbw, Rgc, tgc = cv2.calibrateRobotWorldHandEye(
            [T[:3, :3] for T in V], [T[:3, 3:].copy() for T in V], [T[:3, :3] for T in gTw],
            [T[:3, 3:].copy() for T in gTw], method=getattr(cv2, f"CALIB_ROBOT_WORLD_HAND_EYE_{m}"))
        w_T_base = make_T(Rbw, tbw.ravel())  # "world"_T_base
        c_T_g = make_T(Rgc, tgc.ravel())  # "camera"_T_gripper
        if static:  # hand-eye base_T_camera = inv(camera_T_base); board: wrist_T_board
            out[f"calibrateRobotWorldHandEye {m}"] = (inv_T(w_T_base), inv_T(c_T_g))
        else:  # hand-eye wrist_T_camera; board: world_T_board
            out[f"calibrateRobotWorldHandEye {m}"] = (inv_T(c_T_g), inv_T(w_T_base))
    return out


def run(repeats: int = 50, quick: bool = False, first_seed: int = 0) -> dict:
    """Errors per rig, method and seed (``repeats`` seeds from ``first_seed``)."""
    seeds = list(range(first_seed, first_seed + (3 if quick else repeats)))
    data: dict = {"seeds": len(seeds), "first_seed": first_seed, "rigs": {}}
    for name in HANDEYE_RIGS:
        per: dict[str, dict[str, list[float]]] = {}
        t_sl = t_cv = 0.0

        def add(method: str, he, bd, T0, B0, per=per) -> None:
            e = per.setdefault(method, {"he_rot": [], "he_t": [], "bd_rot": [], "bd_t": []})
            for k, v in zip(("he_rot", "he_t"), errors(he, T0), strict=True):
                e[k].append(v)
            for k, v in zip(("bd_rot", "bd_t"), errors(bd, B0), strict=True):
                e[k].append(v)

        for s in seeds:
            r = rig(name, s)
            T0, B0 = truth_poses(r)
            c0 = time.process_time()
            add(SLRIGID, *slrigid_solve(r), T0, B0)
            t_sl += time.process_time() - c0
            add(SLRIGID_EXACT, *slrigid_solve(r, noise=False), T0, B0)
            c0 = time.process_time()
            for m, (he, bd) in opencv_solve(r).items():
                add(m, he, bd, T0, B0)
            t_cv += time.process_time() - c0
        data["rigs"][name] = {"errors": per, "cpu_slrigid_s": t_sl / len(seeds),
                              "cpu_opencv_all_s": t_cv / len(seeds)}
    return data


def medians(data: dict) -> dict:
    """rig -> method -> {metric: median}."""
    return {name: {m: {k: med(v) for k, v in e.items()} for m, e in d["errors"].items()}
            for name, d in data["rigs"].items()}


def verdict(data: dict) -> dict:
    """rig -> {metric: (slrigid median, best OpenCV median, best method, slrigid <= best)}."""
    out = {}
    for name, ms in medians(data).items():
        cv = {m: v for m, v in ms.items() if not m.startswith("slrigid")}
        out[name] = {}
        for k in ("he_rot", "he_t", "bd_rot", "bd_t"):
            best = min(cv, key=lambda m, k=k: cv[m][k])
            out[name][k] = (ms[SLRIGID][k], cv[best][k], best, ms[SLRIGID][k] <= cv[best][k])
    return out


_RIG_WORDS = {"handeye_static": "handeye_static (eye-to-hand: hand-eye world_T_camera, "
                                "board wrist_T_board)",
              "handeye_wrist": "handeye_wrist (eye-in-hand: hand-eye wrist_T_camera, "
                               "board world_T_board)"}


def markdown(data: dict, machine: dict | None = None) -> str:
    n = data["seeds"]
    out = ["## Hand-eye: slrigid against OpenCV's hand-eye solvers", "",
           f"Command: `python -m bench handeye --repeats {n}` ({n} seeds, "
           f"{data['first_seed']}-{data['first_seed'] + n - 1}). "
           + " ".join(__doc__.split("\n\n")[1:3]).replace("\n", " "), ""]
    if machine:
        out += ["Machine: " + machine_line(machine) + ".", ""]
    meds, ver = medians(data), verdict(data)
    for name in data["rigs"]:
        out += [f"**{_RIG_WORDS.get(name, name)}**, medians over {n} seeds:", "",
                "| method | hand-eye rotation (deg) | hand-eye translation (mm) | "
                "board rotation (deg) | board translation (mm) |", "|---|---|---|---|---|"]
        for m, e in meds[name].items():
            b = "**" if m == SLRIGID else ""
            out.append(f"| {b}{m}{b} | {e['he_rot']:.4f} | {e['he_t']:.3f} | "
                       f"{e['bd_rot']:.4f} | {e['bd_t']:.3f} |")
        v = ver[name]
        words = {"he_rot": "hand-eye rotation", "he_t": "hand-eye translation",
                 "bd_rot": "board rotation", "bd_t": "board translation"}
        out += ["", "slrigid (noise estimated) against the best OpenCV method per column: "
                + "; ".join(f"{words[k]} {s:.4g} vs {b:.4g} ({m.split()[-1]}): "
                            f"{'not larger' if ok else '**LARGER**'}"
                            for k, (s, b, m, ok) in v.items()) + ".",
                f"CPU per seed: slrigid (noise estimated, about 10 solves) "
                f"{data['rigs'][name]['cpu_slrigid_s']:.2f} s, OpenCV (calibrateCamera, "
                f"solvePnP, all 7 methods) {data['rigs'][name]['cpu_opencv_all_s']:.2f} s.", ""]
    return "\n".join(out)


# ------------------------------------------------------------------ consistency over seeds
def run_consistency(repeats: int = 50, quick: bool = False, first_seed: int = 0) -> dict:
    """Per rig and mode (estimated / ignored): mean z^2, its band, chi^2, p, verdict per seed."""
    seeds = list(range(first_seed, first_seed + (3 if quick else repeats)))
    data: dict = {"seeds": len(seeds), "first_seed": first_seed, "rigs": {}}
    for name in HANDEYE_RIGS:
        data["rigs"][name] = {}
        for mode, variant in (("estimated", "estimate"), ("ignored", None)):
            rows = []
            for s in seeds:
                r = rig(name, s)
                setup = setup_from_dict(r["setup"])
                obs = observations_from_dict(r["observations"], setup)
                c = consistency(setup, obs, variant)
                lo, hi = c.band()
                rows.append({"seed": s, "mean_z2": c.mean_z2, "band": [lo, hi], "k": c.k,
                             "chi2": c.chi2, "p": c.p_value, "verdict": c.verdict})
            data["rigs"][name][mode] = rows
    return data


def consistency_summary(data: dict) -> dict:
    from scipy.stats import chi2

    out = {}
    for name, modes in data["rigs"].items():
        out[name] = {}
        for mode, rows in modes.items():
            n = len(rows)
            k = rows[0]["k"]
            lo, hi = chi2.ppf([0.025, 0.975], k) / k
            out[name][mode] = {
                "in_band_independent": sum(lo <= r["mean_z2"] <= hi for r in rows) / n,
                "in_band": sum(r["band"][0] <= r["mean_z2"] <= r["band"][1] for r in rows) / n,
                "too_small": sum(r["verdict"].startswith("error bars too small")
                                 for r in rows) / n,
                "consistent": sum(r["verdict"] == "error bars consistent" for r in rows) / n,
                "median_mean_z2": med([r["mean_z2"] for r in rows]),
                "k": rows[0]["k"], "band": rows[0]["band"]}
    return out


def markdown_consistency(data: dict, machine: dict | None = None) -> str:
    n = data["seeds"]
    out = ["## Hand-eye: `slrigid consistency` over seeds", "",
           f"Command: `python -m bench handeye-consistency --repeats {n}` ({n} seeds, "
           f"{data['first_seed']}-{data['first_seed'] + n - 1}). "
           + __doc__.split("\n\n")[3].replace("\n", " "), "",
           *(["Machine: " + machine_line(machine) + ".", ""] if machine else []),
           "| rig | robot noise | components k | mean z^2 band (95 %, seed 0) | median mean z^2 | "
           "mean z^2 in its band | in the chi^2(k)/k band | verdict 'consistent' | "
           "verdict 'too small' |",
           "|---|---|---|---|---|---|---|---|---|"]
    for name, modes in consistency_summary(data).items():
        for mode, s in modes.items():
            out.append(f"| {name} | {mode} | {s['k']} | {s['band'][0]:.2f}-{s['band'][1]:.2f} | "
                       f"{s['median_mean_z2']:.3g} | {100 * s['in_band']:.0f} % | "
                       f"{100 * s['in_band_independent']:.0f} % | "
                       f"{100 * s['consistent']:.0f} % | {100 * s['too_small']:.0f} % |")
    out += ["", "The band of mean z^2 takes the correlations of the compared components into "
            "account (the eigenvalues of their correlation matrix, `slrigid.analysis."
            "consistency`; it varies a little with the seed); the chi^2(k)/k column is the band "
            "for independent components, too narrow for the correlated pose components. The "
            "verdict is the chi^2 test with the joint covariances at 5 % (two-sided)."]
    return "\n".join(out)


__all__ = ["markdown", "markdown_consistency", "run", "run_consistency"]

"""slrigid against OpenCV on stereo rigs: same corners, same model, both optima, time ratio.

``python -m bench opencv [--repeats N]``.

Model on both sides: Cal3DS2 with fx, fy, cx, cy, k1, k2, p1, p2 free and skew 0 (OpenCV
has no skew; slrigid's setups get ``fix: [s]`` with ``s = 0``), k3 = 0 (``CALIB_FIX_K3``).
OpenCV: ``cv2.calibrateCamera`` for each camera (its own initialisation, no guess), then
``cv2.stereoCalibrate`` with ``CALIB_USE_INTRINSIC_GUESS`` (joint refinement of both
cameras' intrinsics, the rig transform and one board pose per view: the same parameters
as slrigid's ``camera1 fixed, camera2 rigid, board casual`` tree), criteria (COUNT + EPS,
100, 1e-12) for all three calls. slrigid: ``slrigid.calibrate`` in process (initialisation
from the corners alone + LM + checks). Timed alternately in the same run (OpenCV also
with ``cv2.setNumThreads(1)``: GTSAM's wheel is single-threaded); ratios are of medians.
On a loaded machine OpenCV's worker threads inflate its wall time, so the single-thread
CPU ratio is the fair figure. Corners are float64 on both sides (float32 corners move OpenCV's optimum by
~1e-6 relative).
"""

from __future__ import annotations

import copy
import json

import numpy as np

from .common import SHARED, med, plt, savefig


def _crit():
    import cv2

    return (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def _as_free_model(rig: dict) -> dict:
    """A copy with skew fixed at 0 and everything else of Cal3DS2 free."""
    rig = copy.deepcopy(rig)
    for c in rig["setup"]["cameras"]:
        c["fix"] = ["s"]
    for c in rig["observations"]["cameras"].values():
        if "initial" in c:
            c["initial"]["s"] = 0.0
    return rig


def _corners(obs: dict, cams):
    objp, ip = [], {c: [] for c in cams}
    for cfg in obs["configurations"]:
        o = {ob["camera"]: ob for ob in cfg["observations"]}
        if not all(c in o for c in cams):
            continue
        objp.append(np.asarray(o[cams[0]]["target_points"], np.float64))
        for c in cams:
            ip[c].append(np.asarray(o[c]["image_points"], np.float64))
    return objp, ip[cams[0]], ip[cams[1]]


def opencv_solve(objp, ip1, ip2, size):
    import cv2

    f = cv2.CALIB_FIX_K3
    _, K1, d1, _, _ = cv2.calibrateCamera(objp, ip1, size, None, None, flags=f, criteria=_crit())
    _, K2, d2, _, _ = cv2.calibrateCamera(objp, ip2, size, None, None, flags=f, criteria=_crit())
    out = cv2.stereoCalibrateExtended(objp, ip1, ip2, K1, d1, K2, d2, size, None, None,
                                      flags=f | cv2.CALIB_USE_INTRINSIC_GUESS, criteria=_crit())
    return out  # rms (per point), K1, d1, K2, d2, R, T, E, F, rvecs, tvecs, errs


def _K(intr):
    K = np.array([[intr["fx"], intr["s"], intr["cx"]], [0, intr["fy"], intr["cy"]], [0, 0, 1]])
    return K, np.array([intr["k1"], intr["k2"], intr["p1"], intr["p2"], 0.0])


def _cross_starts(setup, obs, res, cv, objp, ip1, ip2, size, cams):
    """OpenCV started at slrigid's optimum, and slrigid started at OpenCV's."""
    import cv2

    import slrigid
    from slrigid.geometry import inv_T

    Ka, da = _K(res.intrinsics(cams[0]))
    Kb, db = _K(res.intrinsics(cams[1]))
    c2T = inv_T(res.world_T(setup.camera(cams[1]).frame))
    o2 = cv2.stereoCalibrateExtended(
        objp, ip1, ip2, Ka, da, Kb, db, size, c2T[:3, :3].copy(), c2T[:3, 3].reshape(3, 1).copy(),
        flags=cv2.CALIB_FIX_K3 | cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_USE_EXTRINSIC_GUESS,
        criteria=_crit())
    rms_cv_from_sl = float(o2[0])
    _, K1, d1, K2, d2, R, T, _, _, rvecs, tvecs, _ = cv
    p = res.problem
    init = {}
    for v in p.variables:
        if v.role == "intrinsics":
            K, d = (K1, d1.ravel()) if v.name == setup.camera(cams[0]).group else (K2, d2.ravel())
            init[v.key] = np.array([K[0, 0], K[1, 1], 0.0, K[0, 2], K[1, 2], d[0], d[1], d[2], d[3]])
        elif v.role == "rigid":
            M = np.eye(4)
            M[:3, :3], M[:3, 3] = R, T.ravel()
            init[v.key] = inv_T(M)
        elif v.role == "casual":
            M = np.eye(4)
            M[:3, :3] = cv2.Rodrigues(rvecs[v.config])[0]
            M[:3, 3] = tvecs[v.config].ravel()
            init[v.key] = M
    r3 = slrigid.calibrate(setup, obs, initial=init)
    return rms_cv_from_sl, r3.residuals["all"]["rms_px_per_point"], r3.solver["iterations"]


def cases(quick: bool = False):
    from slrigid.sim.synth import make_rig

    from .rigs import rigid_rig

    out = [("synthetic wide-angle stereo (bench.rigs.rigid_rig(2, 12), f 1000 px, 0.1 px)",
            rigid_rig(2, 12, seed=0, noise_px=0.1))]
    if quick:
        return out
    out.insert(0, ("synthetic stereo_pair (slrigid.synth seed 0, 0.1 px; f 7000 / 3500 px)",
                   make_rig("stereo_pair", seed=0, noise_px=0.1)))
    d = SHARED / "stereo_pair"
    if d.exists():
        import yaml

        setup = yaml.safe_load((d / "setup.yaml").read_text())
        obs = json.loads((d / "observations.json").read_text())
        out.append(("real stereo_pair (shared Caliber dataset, 24 images)",
                    {"setup": setup, "observations": obs}))
    return out


def run(repeats: int = 7, quick: bool = False) -> dict:
    import time

    import slrigid
    from slrigid.io.readers import observations_from_dict, setup_from_dict
    from slrigid.solve.options import SolveOptions

    rows = []
    for label, rig in cases(quick):
        rig = _as_free_model(rig)
        setup = setup_from_dict(rig["setup"])
        obs = observations_from_dict(rig["observations"], setup)
        cams = [c.name for c in setup.cameras]
        size = tuple(setup.camera(cams[0]).image_size)
        objp, ip1, ip2 = _corners(rig["observations"], cams)
        opencv_solve(objp, ip1, ip2, size)  # warm-up
        corners = SolveOptions(init="corners")  # like OpenCV: no hints, start from the corners
        slrigid.calibrate(setup, obs, options=corners)
        import cv2

        tcv, tsl, ccv, csl, tcv1, ccv1 = [], [], [], [], [], []
        nthreads = cv2.getNumThreads()
        for _ in range(repeats):  # alternate, so both see the same machine load
            c0, t0 = time.process_time(), time.perf_counter()
            cv = opencv_solve(objp, ip1, ip2, size)
            tcv.append(time.perf_counter() - t0)
            ccv.append(time.process_time() - c0)
            cv2.setNumThreads(1)  # single-threaded, like GTSAM's wheel
            try:
                c0, t0 = time.process_time(), time.perf_counter()
                opencv_solve(objp, ip1, ip2, size)
                tcv1.append(time.perf_counter() - t0)
                ccv1.append(time.process_time() - c0)
            finally:
                cv2.setNumThreads(nthreads)
            c0, t0 = time.process_time(), time.perf_counter()
            res = slrigid.calibrate(setup, obs, options=corners)
            tsl.append(time.perf_counter() - t0)
            csl.append(time.process_time() - c0)
        rms_cv = float(cv[0])
        rms_sl = res.residuals["all"]["rms_px_per_point"]
        rel = abs(rms_cv - rms_sl) / rms_sl
        row = {"case": label, "images": 2 * len(objp), "corners": 2 * sum(map(len, objp)),
               "rms_opencv": rms_cv, "rms_slrigid": rms_sl, "rel": rel,
               "iters": res.solver["iterations"],
               "t_opencv": med(tcv), "t_slrigid": med(tsl), "cpu_opencv": med(ccv),
               "cpu_slrigid": med(csl), "ratio": med(tsl) / med(tcv),
               "ratio_cpu": med(csl) / med(ccv), "t_opencv1": med(tcv1),
               "cpu_opencv1": med(ccv1), "ratio1": med(tsl) / med(tcv1),
               "ratio1_cpu": med(csl) / med(ccv1), "cv_threads": nthreads,
               "init_s": res.solver["seconds_initialization"], "lm_s": res.solver["seconds_lm"],
               "ratios": [a / b for a, b in zip(tsl, tcv, strict=True)]}
        row["cv_from_sl"], row["sl_from_cv"], row["sl_from_cv_iters"] = _cross_starts(
            setup, obs, res, cv, objp, ip1, ip2, size, cams)
        rows.append(row)
    return {"rows": rows, "repeats": repeats}


def plot(data) -> str:
    pyplot = plt()
    rows = data["rows"]
    fig, ax = pyplot.subplots(figsize=(7, 3.2))
    y = np.arange(len(rows))
    ax.barh(y + 0.2, [r["cpu_opencv1"] * 1e3 for r in rows], 0.4,
            label="OpenCV calibrateCamera x2 + stereoCalibrate (1 thread)")
    ax.barh(y - 0.2, [r["cpu_slrigid"] * 1e3 for r in rows], 0.4,
            label="slrigid.calibrate (init + LM + checks)")
    for i, r in enumerate(rows):
        ax.text(max(r["cpu_opencv1"], r["cpu_slrigid"]) * 1e3 * 1.02, i,
                f"x{r['ratio1_cpu']:.2f}", va="center")
    ax.set_yticks(y, [r["case"].split(" (")[0] for r in rows])
    ax.set_xlabel("CPU ms (median)")
    ax.set_title(f"Stereo: slrigid vs OpenCV, same corners and model (median of {data['repeats']})")
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.25), ncol=2)
    return savefig(fig, "bench_opencv.png")


def markdown(data, img: str | None) -> str:
    out = [
        "## Side by side with OpenCV on stereo rigs",
        "",
        f"Command: `python -m bench opencv --repeats {data['repeats']}`. "
        + __doc__.split("\n\n")[2].replace("\n", " "),
        "",
        "| case | images / corners | RMS/point OpenCV | RMS/point slrigid | relative difference |"
        " slrigid LM iters | OpenCV s wall / CPU (threads) | OpenCV 1 thread s wall / CPU |"
        " slrigid s wall / CPU | ratio slrigid / OpenCV 1 thread, wall (CPU) |"
        " ratio slrigid / OpenCV default, wall (CPU) |"
        " OpenCV from slrigid's optimum | slrigid from OpenCV's |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in data["rows"]:
        out.append(
            f"| {r['case']} | {r['images']} / {r['corners']} | {r['rms_opencv']:.9f} | "
            f"{r['rms_slrigid']:.9f} | {r['rel']:.1e} | {r['iters']} | "
            f"{r['t_opencv']:.3f} / {r['cpu_opencv']:.3f} ({r['cv_threads']}) | "
            f"{r['t_opencv1']:.3f} / {r['cpu_opencv1']:.3f} | "
            f"{r['t_slrigid']:.3f} / {r['cpu_slrigid']:.3f} | "
            f"**{r['ratio1']:.2f}** (**{r['ratio1_cpu']:.2f}**) | {r['ratio']:.2f} "
            f"({r['ratio_cpu']:.2f}) | {r['cv_from_sl']:.9f} | "
            f"{r['sl_from_cv']:.9f} ({r['sl_from_cv_iters']} it) |")
    out += ["", "Same optimum: both minimise the same sum of squares over the same parameters "
            "(one board pose per view, the rig transform, 2 x 8 intrinsics). On the paper-like "
            "synthetic stereo_pair (f 7000 / 3500 px: fx, k2 and the board distance are nearly "
            "interchangeable) OpenCV's LM stops about 8e-7 (relative RMS) above slrigid's "
            "optimum: started at slrigid's optimum it stays there (last columns), and slrigid "
            "started at OpenCV's result descends to its own, so the gap is OpenCV's looser "
            "termination in that flat valley (in a side run with float32 corners its result did "
            "not move for iteration caps from 30 to 3000, at EPS 1e-15; float32 corners alone "
            "widen the gap to 1.4e-6). Neither side uses hints: slrigid initialises from the "
            "corners alone (`init=\"corners\"`), OpenCV with Zhang's method."]
    if img:
        out += ["", f"![OpenCV comparison]({img})"]
    return "\n".join(out)

"""Scaling as a user sees it: slrigid's CLI and API, mrcal's CLI and OpenCV on the same corners.

``python -m bench scale [--sizes N ...] [--six] [--quick] [--timeout S] [--repeats R]``.

For each size N, a synthetic stereo rig (``bench.rigs.rigid_rig(2, N)``: 1280 x 960 imagers,
f about 1000 px, mild distortion, an 8 x 6 board of 25 mm squares, 0.2 px noise) is written
to a temporary folder as ``setup.yaml`` + ``observations.json`` with every hint removed (no
``initial`` intrinsics, no ``initial_pose``: each tool starts from the corners alone), and
the same corners as ``corners.vnl`` for mrcal (``# filename x y level``, one row per corner,
images ``frameNNNNN-camC.png``). ``--six`` adds 6 cameras x 1000 frames. Then, for each N in
turn, the tools run one after the other (alternating, so they share the machine's load),
each in its own subprocess timed with ``os.wait4`` (wall, user + sys CPU, ``ru_maxrss``):

1. ``slrigid CLI``: ``python -m slrigid.cli calibrate setup.yaml observations.json -o OUT``,
   the main job (its calibration.json includes the uncertainty block);
2. ``slrigid API``: a process calling ``slrigid.calibrate(setup, obs)`` (no uncertainty),
   then, separately timed, ``uncertainty_of(res).to_dict()``; it reports its own stage
   times (initialisation and LM from ``result.solver``) and its peak RSS after
   ``calibrate`` (before the uncertainty);
3. ``mrcal CLI``: ``mrcal-calibrate-cameras --corners-cache corners.vnl --lensmodel
   LENSMODEL_OPENCV4 --focal F --object-spacing S --object-width-n 8 --object-height-n 6
   --imagersize 1280 960 --skip-regularization --skip-outlier-rejection
   --skip-calobject-warp-solve 'frame*-cam0.png' 'frame*-cam1.png'`` (plain least squares
   on the same model as slrigid's Cal3DS2 with skew fixed: fx, fy, cx, cy, k1, k2, p1, p2),
   run by its own interpreter through a shim of a few lines that times every
   ``mrcal.optimize`` call inside the CLI (the last one is its final plain solve) and
   changes nothing else;
4. ``OpenCV``: ``calibrateCamera`` x 2 + ``stereoCalibrate`` (``bench.opencv_stereo``),
   skipped above the first size where it took more than ``--opencv-cap`` seconds, and for
   the 6-camera rig (OpenCV has no joint multi-camera solve).

BLAS, OpenMP and OpenCV run on ``--threads`` threads (default 1: GTSAM's wheel and mrcal's
solver are single-threaded). A process over ``--timeout`` seconds is killed and recorded as
such; a tool killed at one size is not run at the larger ones. Every tool's RMS per point is
recorded: they must agree (same corners, same model, plain least squares).

The figures are saved as they come to ``bench/out/scale.json`` (or ``--json``); the table,
ratios, log-log slopes and the plot ``bench/img/scale.png`` come from that file.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from .common import ROOT, loglog_slope, med, plt, savefig

SIZES = (25, 100, 400, 1600, 3200, 6400)
QUICK = (25, 100)
SIX = (6, 1000)
TOOLS = ("api", "cli", "mrcal", "opencv")
LABEL = {"api": "slrigid API", "cli": "slrigid CLI", "mrcal": "mrcal CLI", "opencv": "OpenCV"}
NOISE_PX = 0.2
SEED = 1
LENSMODEL = "LENSMODEL_OPENCV4"
OUT = ROOT / "bench" / "out" / "scale.json"

# ------------------------------------------------------------------ the data


def strip_hints(rig: dict) -> dict:
    """Remove every hint from a rig dict in place: each camera's ``initial`` intrinsics and
    each observation's ``initial_pose``, so that a tool starts from the corners alone."""
    obs = rig["observations"]
    for cam in obs["cameras"].values():
        cam.pop("initial", None)
    for cfg in obs["configurations"]:
        for ob in cfg["observations"]:
            ob.pop("initial_pose", None)
    return rig


def image_name(frame: int, cam: int) -> str:
    return f"frame{frame:05d}-cam{cam}.png"


def write_corners_vnl(rig: dict, path: Path, cols: int, rows: int, square: float) -> None:
    """mrcal's corners cache: ``# filename x y level``, one row per corner in the board's
    row-major order (x fastest), level 0 (weight 1). Refuses a board whose target points
    are not that grid (mrcal only knows a regular chessboard)."""
    from .rigs import board_points

    grid = board_points(cols, rows, square)
    cams = [c["name"] for c in rig["setup"]["cameras"]]
    lines = ["# filename x y level"]
    for k, cfg in enumerate(rig["observations"]["configurations"]):
        for ob in cfg["observations"]:
            if not np.allclose(np.asarray(ob["target_points"], float), grid, atol=1e-12):
                raise ValueError(f"configuration {cfg['id']}: target points are not the "
                                 f"{cols} x {rows} grid mrcal expects")
            name = image_name(k, cams.index(ob["camera"]))
            lines += [f"{name} {u!r} {v!r} 0" for u, v in ob["image_points"]]
    path.write_text("\n".join(lines) + "\n")


def make_case(n_cams: int, n_frames: int, folder: Path) -> dict:
    """Write the rig's setup.yaml, observations.json (no hints) and corners.vnl; returns
    what the tools need to know about it."""
    import yaml

    from .rigs import BOARD_COLS, BOARD_ROWS, SIZE, SQUARE, rigid_rig

    rig = strip_hints(rigid_rig(n_cams, n_frames, seed=SEED, noise_px=NOISE_PX))
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "setup.yaml").write_text(yaml.safe_dump(rig["setup"], sort_keys=False))
    (folder / "observations.json").write_text(json.dumps(rig["observations"]))
    write_corners_vnl(rig, folder / "corners.vnl", BOARD_COLS, BOARD_ROWS, SQUARE)
    n_images = sum(len(c["observations"]) for c in rig["observations"]["configurations"])
    return {"cams": n_cams, "frames": n_frames, "images": n_images,
            "corners": n_images * BOARD_COLS * BOARD_ROWS, "image_size": list(SIZE),
            "focal": 1000.0, "spacing": SQUARE, "board": [BOARD_COLS, BOARD_ROWS]}


# ------------------------------------------------------------------ measuring a process


def measure(cmd: list[str], cwd: Path, env: dict, timeout: float, log: Path) -> dict:
    """Run ``cmd``; wall, user + sys CPU and peak RSS from ``os.wait4``. Killed (its whole
    process group) past ``timeout`` seconds."""
    killed = threading.Event()
    with open(log, "w") as f:
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=f, stderr=subprocess.STDOUT,
                             start_new_session=True)

        def kill():
            killed.set()
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:  # pragma: no cover - already gone
                pass

        timer = threading.Timer(timeout, kill)
        timer.start()
        try:
            _, status, ru = os.wait4(p.pid, 0)
        except BaseException:  # e.g. Ctrl-C: the child is in its own session, end it too
            kill()
            os.wait4(p.pid, 0)
            raise
        finally:
            timer.cancel()
        wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)  # reaped here, not by Popen
    out = {"wall_s": wall, "cpu_s": ru.ru_utime + ru.ru_stime, "user_s": ru.ru_utime,
           "sys_s": ru.ru_stime, "maxrss_mb": ru.ru_maxrss / 1024.0, "returncode": p.returncode}
    if killed.is_set():
        out["killed"] = f"> {timeout:g} s (killed)"
    elif p.returncode != 0:
        tail = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()][-3:]
        out["error"] = f"exit {p.returncode}: " + " | ".join(tail)
    return out


def _last_json(log: Path) -> dict:
    for ln in reversed(log.read_text(errors="replace").splitlines()):
        if ln.startswith("{"):
            return json.loads(ln)
    raise ValueError(f"{log}: no result line")


MRCAL_SHIM = r'''
import atexit, json, math, runpy, sys, time
t_start = time.perf_counter()
import mrcal
out_path, script, argv = sys.argv[1], sys.argv[2], sys.argv[3:]
calls = []
_optimize = mrcal.optimize

def optimize(*a, **kw):
    c0, t0 = time.process_time(), time.perf_counter()
    stats = _optimize(*a, **kw)
    t1 = time.perf_counter()
    rec = {"wall_s": t1 - t0, "cpu_s": time.process_time() - c0, "end_s": t1 - t_start,
           "regularization": bool(kw.get("do_apply_regularization", True)),
           "outlier_rejection": bool(kw.get("do_apply_outlier_rejection", True)),
           "no_optimization": bool(kw.get("no_optimization", False)),
           "intrinsics_core": bool(kw.get("do_optimize_intrinsics_core", True)),
           "intrinsics_distortions": bool(kw.get("do_optimize_intrinsics_distortions", True))}
    ob = kw.get("observations_board")
    if ob is not None and isinstance(stats, dict) and "x" in stats:
        n = int(ob.shape[0] * ob.shape[1] * ob.shape[2])
        x = stats["x"][:2 * n]
        rec["rms_px_per_point"] = math.sqrt(float((x * x).sum()) / n)
    calls.append(rec)
    return stats

mrcal.optimize = optimize

@atexit.register
def dump():
    with open(out_path, "w") as f:
        json.dump({"calls": calls, "total_s": time.perf_counter() - t_start}, f)

sys.argv = [script] + argv
runpy.run_path(script, run_name="__main__")
'''


def mrcal_command() -> list[str] | None:
    """``[interpreter, script]`` of mrcal-calibrate-cameras, or None when it is absent."""
    script = shutil.which("mrcal-calibrate-cameras")
    if script is None:
        return None
    first = Path(script).read_text(errors="replace").splitlines()[0]
    interp = first[2:].strip().split()[0] if first.startswith("#!") else "python3"
    try:
        ok = subprocess.run([interp, "-c", "import mrcal"], capture_output=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return [interp, script] if ok.returncode == 0 else None


# ------------------------------------------------------------------ the tools


def _env(threads: int, project: bool) -> dict:
    env = dict(os.environ)
    for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env[k] = str(threads)
    env["SCALE_THREADS"] = str(threads)
    if project:
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    else:
        env.pop("PYTHONPATH", None)
    return env


def run_tool(tool: str, case: dict, folder: Path, timeout: float, threads: int,
             mrcal: list[str] | None) -> dict:
    log = folder / f"{tool}.log"
    py = sys.executable
    if tool == "cli":
        out = folder / "cli_out"
        cmd = [py, "-m", "slrigid.cli", "calibrate", "setup.yaml", "observations.json", "-o",
               str(out), "--force"]
        r = measure(cmd, folder, _env(threads, True), timeout, log)
        if "killed" not in r and "error" not in r:
            cal = json.loads((out / "calibration.json").read_text())
            s = cal["solver"]
            r.update(rms_px_per_point=cal["residuals"]["all"]["rms_px_per_point"],
                     init_s=s["seconds_initialization"], lm_s=s["seconds_lm"],
                     iterations=s["iterations"],
                     uncertainty_ok="error" not in cal.get("uncertainty", {}))
        return r
    if tool in ("api", "opencv"):
        cmd = [py, "-m", "bench.scale", "--child", tool, str(folder)]
        r = measure(cmd, folder, _env(threads, True), timeout, log)
        if "killed" not in r and "error" not in r:
            r.update(_last_json(log))
        return r
    if tool == "mrcal":
        if mrcal is None:
            return {"absent": "mrcal-calibrate-cameras not installed"}
        (folder / "mrcal_shim.py").write_text(MRCAL_SHIM)
        (folder / "mrcal_out").mkdir(exist_ok=True)
        w, h = case["image_size"]
        globs = [f"frame*-cam{c}.png" for c in range(case["cams"])]
        args = ["--corners-cache", "corners.vnl", "--lensmodel", LENSMODEL,
                "--focal", f"{case['focal']:g}", "--object-spacing", f"{case['spacing']:g}",
                "--object-width-n", str(case["board"][0]),
                "--object-height-n", str(case["board"][1]), "--imagersize", str(w), str(h),
                "--skip-regularization", "--skip-outlier-rejection",
                "--skip-calobject-warp-solve", "--outdir", "mrcal_out", *globs]
        cmd = [mrcal[0], "mrcal_shim.py", "mrcal_calls.json", mrcal[1], *args]
        r = measure(cmd, folder, _env(threads, False), timeout, log)
        r["command"] = "mrcal-calibrate-cameras " + " ".join(args)
        calls_f = folder / "mrcal_calls.json"
        if "killed" not in r and "error" not in r and calls_f.exists():
            calls = json.loads(calls_f.read_text())
            solves = [c for c in calls["calls"] if not c["no_optimization"]]
            if solves:
                final = solves[-1]
                r.update(rms_px_per_point=final.get("rms_px_per_point"),
                         final_solve_s=final["wall_s"], final_solve_cpu_s=final["cpu_s"],
                         final_solve_regularized=final["regularization"],
                         n_solves=len(solves), solves_s=sum(c["wall_s"] for c in solves),
                         after_final_s=calls["total_s"] - final["end_s"])
        return r
    raise ValueError(tool)


# ------------------------------------------------------------------ children


def child_api(folder: Path) -> dict:
    import resource

    t0 = time.perf_counter()
    import slrigid
    from slrigid.analysis.uncertainty import uncertainty_of

    t_import = time.perf_counter() - t0
    t0 = time.perf_counter()
    setup = slrigid.load_setup(folder / "setup.yaml")
    obs = slrigid.load_observations(folder / "observations.json", setup)
    t_load = time.perf_counter() - t0
    c0, t0 = time.process_time(), time.perf_counter()
    res = slrigid.calibrate(setup, obs)
    t_cal, c_cal = time.perf_counter() - t0, time.process_time() - c0
    rss_cal = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    s = res.solver
    c0, t0 = time.process_time(), time.perf_counter()
    uncertainty_of(res).to_dict()
    t_unc, c_unc = time.perf_counter() - t0, time.process_time() - c0
    return {"import_s": t_import, "load_s": t_load, "calibrate_s": t_cal, "calibrate_cpu_s": c_cal,
            "init_s": s["seconds_initialization"], "lm_s": s["seconds_lm"],
            "other_s": t_cal - s["seconds_initialization"] - s["seconds_lm"],
            "iterations": s["iterations"], "uncertainty_s": t_unc, "uncertainty_cpu_s": c_unc,
            "maxrss_calibrate_mb": rss_cal,
            "init_stages_s": {k[len("seconds_initialization_"):]: v for k, v in s.items()
                              if k.startswith("seconds_initialization_")},
            "rms_px_per_point": res.residuals["all"]["rms_px_per_point"]}


def child_opencv(folder: Path) -> dict:
    import cv2

    from .opencv_stereo import _corners, opencv_solve

    cv2.setNumThreads(int(os.environ.get("SCALE_THREADS", "1")))
    obs = json.loads((folder / "observations.json").read_text())
    names = list(obs["cameras"])
    size = tuple(obs["cameras"][names[0]]["image_size"])
    objp, ip1, ip2 = _corners(obs, names)
    t0 = time.perf_counter()
    out = opencv_solve(objp, ip1, ip2, size)
    return {"solve_s": time.perf_counter() - t0, "rms_px_per_point": float(out[0]),
            "cv_threads": cv2.getNumThreads()}


# ------------------------------------------------------------------ the run


def _save(data: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=1, default=float))
    os.replace(tmp, path)


def run(sizes=SIZES, six: bool = False, timeout: float = 900.0, opencv_cap: float = 150.0,
        repeats: int = 1, threads: int = 1, skip=(), json_path: Path = OUT,
        machine: dict | None = None) -> dict:
    """Measure every tool at every size (alternating); the figures are saved to
    ``json_path`` after each measurement (``{"machine", "scale"}``, as ``--from-json``
    reads them)."""
    mrcal = None if "mrcal" in skip else mrcal_command()
    cases = [(2, int(n)) for n in sizes] + ([SIX] if six else [])
    data = {"sizes": [int(n) for n in sizes], "six": bool(six), "timeout_s": timeout,
            "opencv_cap_s": opencv_cap, "repeats": repeats, "threads": threads,
            "noise_px": NOISE_PX, "seed": SEED, "lensmodel": LENSMODEL, "rows": []}
    saved = {"machine": machine or {}, "scale": data}
    stopped: dict[str, str] = {}
    for n_cams, n_frames in cases:
        with tempfile.TemporaryDirectory(prefix=f"scale_{n_cams}x{n_frames}_") as tmp:
            folder = Path(tmp)
            t0 = time.perf_counter()
            case = make_case(n_cams, n_frames, folder)
            case["write_s"] = time.perf_counter() - t0
            row = {**case, "tools": {}}
            runs: dict[str, list] = {t: [] for t in TOOLS}
            for _ in range(repeats):
                for tool in TOOLS:
                    if runs[tool] and _failed(runs[tool][-1]):
                        continue
                    why = ("--skip" if tool in skip else
                           "OpenCV has no joint multi-camera solve" if tool == "opencv"
                           and n_cams != 2 else stopped.get(tool) if n_cams == 2 else None)
                    if why:
                        runs[tool] = [{"skipped": why}]
                        continue
                    r = run_tool(tool, case, folder, timeout, threads, mrcal)
                    runs[tool].append(r)
                    print(f"scale {n_cams}x{n_frames} {tool}: " + json.dumps(
                        {k: v for k, v in r.items() if not isinstance(v, dict)},
                        default=float), file=sys.stderr, flush=True)
            for tool in TOOLS:
                row["tools"][tool] = _median_run(runs[tool])
                r = row["tools"][tool]
                if n_cams == 2 and "killed" in r:
                    stopped[tool] = f"killed at {n_frames} frames"
                if (tool == "opencv" and n_cams == 2 and "wall_s" in r
                        and r["wall_s"] > opencv_cap):
                    stopped[tool] = f"over {opencv_cap:g} s at {n_frames} frames"
            row["rms_max_rel_diff"] = rms_spread(row)
            row["rms_rel_diff_to_api"] = rms_differences(row)
            data["rows"].append(row)
            _save(saved, json_path)
    return data


def _failed(r: dict) -> bool:
    return any(k in r for k in ("killed", "error", "absent", "skipped"))


def _median_run(rs: list[dict]) -> dict:
    """The median figures of repeated runs of one tool (the first failure if any failed)."""
    if not rs:
        return {"skipped": "not run"}
    bad = [r for r in rs if _failed(r)]
    if bad:
        return bad[0]
    out = dict(rs[-1])
    for k, v in rs[-1].items():
        if isinstance(v, float) and all(isinstance(r.get(k), float) for r in rs):
            out[k] = med([r[k] for r in rs])
    out["n_runs"] = len(rs)
    return out


def rms_differences(row: dict) -> dict:
    """Each tool's RMS per point relative to the slrigid API's: ``(tool - api) / api``."""
    ref = row["tools"]["api"].get("rms_px_per_point")
    if not isinstance(ref, float):
        return {}
    return {t: (r["rms_px_per_point"] - ref) / ref for t, r in row["tools"].items()
            if t != "api" and isinstance(r.get("rms_px_per_point"), float)}


def rms_spread(row: dict) -> float | None:
    """Largest relative difference of RMS per point between the tools that finished."""
    v = [r["rms_px_per_point"] for r in row["tools"].values()
         if isinstance(r.get("rms_px_per_point"), float)]
    if len(v) < 2:
        return None
    return (max(v) - min(v)) / min(v)


# ------------------------------------------------------------------ figures


def seconds(row: dict, tool: str) -> float | None:
    """What the table calls the tool's time: in-process ``calibrate()`` for the API, the
    whole process's wall time for the CLIs and OpenCV's process."""
    r = row["tools"].get(tool, {})
    if tool == "api":
        return r.get("calibrate_s")
    return r.get("wall_s")


def cpu_seconds(row: dict, tool: str) -> float | None:
    """The CPU seconds that go with :func:`seconds`."""
    r = row["tools"].get(tool, {})
    return r.get("calibrate_cpu_s") if tool == "api" else r.get("cpu_s")


def _stereo(data):
    return [r for r in data["rows"] if r["cams"] == 2]


def ratios(data: dict) -> list[dict]:
    """Per stereo size: slrigid CLI / mrcal CLI, API / mrcal CLI (wall), peak RSS of the
    CLI and API / mrcal's, LM / mrcal's final plain solve."""
    out = []
    for row in data["rows"]:
        t = row["tools"]
        m = seconds(row, "mrcal")
        rec = {"cams": row["cams"], "frames": row["frames"]}
        if m:
            for tool in ("cli", "api"):
                s = seconds(row, tool)
                rec[f"{tool}_over_mrcal"] = s / m if s is not None else None
                c, mc = cpu_seconds(row, tool), cpu_seconds(row, "mrcal")
                rec[f"{tool}_over_mrcal_cpu"] = c / mc if (c is not None and mc) else None
            mr = t["mrcal"].get("maxrss_mb")
            rec["rss_cli_over_mrcal"] = t["cli"].get("maxrss_mb", math.nan) / mr if mr else None
            rec["rss_api_over_mrcal"] = (t["api"].get("maxrss_calibrate_mb", math.nan) / mr
                                         if mr else None)
        f = t.get("mrcal", {}).get("final_solve_s")
        lm = t.get("api", {}).get("lm_s")
        rec["lm_over_mrcal_final"] = lm / f if (f and lm is not None) else None
        out.append(rec)
    return out


def slope(rows: list[dict], key: str, lo: int = 400, hi: int = 6400) -> tuple[float, int]:
    """Log-log slope of the API's stage ``key`` against frames over ``lo..hi`` frames (stereo):
    ``(slope, number of points)``; NaN below 2 points."""
    pts = [(r["frames"], r["tools"]["api"].get(key)) for r in rows
           if lo <= r["frames"] <= hi and isinstance(r["tools"]["api"].get(key), float)
           and r["tools"]["api"][key] > 0]
    if len(pts) < 2:
        return math.nan, len(pts)
    return loglog_slope([p[0] for p in pts], [p[1] for p in pts]), len(pts)


def plot(data: dict) -> str | None:
    rows = _stereo(data)
    if not rows:
        return None
    pyplot = plt()
    fig, axs = pyplot.subplots(1, 3, figsize=(13, 3.8))
    n = [r["frames"] for r in rows]
    for tool, style in (("api", "o-"), ("cli", "s-"), ("mrcal", "^-"), ("opencv", "v-")):
        pts = [(f, seconds(r, tool)) for f, r in zip(n, rows, strict=True)]
        pts = [p for p in pts if p[1]]
        if pts:
            line, = axs[0].loglog(*zip(*pts, strict=True), style, label=LABEL[tool])
            cpu = [(f, cpu_seconds(r, tool)) for f, r in zip(n, rows, strict=True)]
            cpu = [p for p in cpu if p[1]]
            if cpu:
                axs[0].loglog(*zip(*cpu, strict=True), ":", color=line.get_color(), lw=1)
        key = "maxrss_calibrate_mb" if tool == "api" else "maxrss_mb"
        pts = [(f, r["tools"][tool].get(key)) for f, r in zip(n, rows, strict=True)]
        pts = [p for p in pts if p[1] and "killed" not in rows[n.index(p[0])]["tools"][tool]]
        if pts:
            axs[2].loglog(*zip(*pts, strict=True), style, label=LABEL[tool])
    for key, style, label in (("init_s", "o-", "slrigid init"), ("lm_s", "s-", "slrigid LM"),
                              ("uncertainty_s", "d-", "slrigid uncertainty")):
        pts = [(f, r["tools"]["api"].get(key)) for f, r in zip(n, rows, strict=True)]
        pts = [p for p in pts if p[1]]
        if pts:
            s, k = slope(rows, key)
            lab = f"{label} (slope {s:.2f})" if k >= 2 else label
            axs[1].loglog(*zip(*pts, strict=True), style, label=lab)
    pts = [(f, r["tools"]["mrcal"].get("final_solve_s")) for f, r in zip(n, rows, strict=True)]
    pts = [p for p in pts if p[1]]
    if pts:
        axs[1].loglog(*zip(*pts, strict=True), "^--", label="mrcal final plain solve")
    axs[0].set_ylabel("wall seconds (dotted: CPU)")
    axs[0].set_title("whole job (API: calibrate() only)", fontsize=9)
    axs[1].set_ylabel("wall seconds")
    axs[1].set_title("stages", fontsize=9)
    axs[2].set_ylabel("peak RSS MB")
    axs[2].set_title("peak memory (API: after calibrate())", fontsize=9)
    from matplotlib.ticker import NullFormatter

    for ax in axs:
        ax.set_xlabel("stereo frames")
        ax.set_xticks(n, [str(f) for f in n])
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.grid(True, which="both", lw=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    fig.suptitle("Scaling as a user sees it: synthetic stereo, no hints (python -m bench scale)")
    return savefig(fig, "scale.png")


def _cell(r: dict, value: float | None, cpu: float | None = None) -> str:
    if "killed" in r:
        return r["killed"]
    if "error" in r:
        return "failed"
    if "absent" in r:
        return "absent"
    if value is None:
        return "–"
    return f"{value:.2f}" + (f" ({cpu:.2f})" if cpu is not None else "")


def _mb(r: dict, key: str = "maxrss_mb") -> str:
    if _failed(r) or key not in r:
        return "–"
    return f"{r[key]:.0f}"


def _f(x, fmt="{:.2f}"):
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x)


def markdown(data: dict, img: str | None, machine: dict | None = None) -> str:
    rows = data["rows"]
    sizes = [r["frames"] for r in _stereo(data)]
    partial = sorted(sizes) != sorted(SIZES) or not data.get("six")
    load = (machine or {}).get("load")
    cmd = "python -m bench scale" + ("" if list(data["sizes"]) == list(SIZES) else
                                     " --sizes " + " ".join(map(str, data["sizes"])))
    cmd += " --six" if data.get("six") else ""
    cmd += f" --repeats {data['repeats']}" if data["repeats"] != 1 else ""
    out = ["## Scaling as a user sees it (python -m bench scale)", "",
           f"Command: `{cmd}` (timeout {data['timeout_s']:g} s per process; "
           f"{data['threads']} BLAS/OpenMP/OpenCV thread(s); "
           f"{'median of ' + str(data['repeats']) + ' runs' if data['repeats'] > 1 else 'one run'}"
           " per figure; the raw figures in `bench/out/scale.json`, re-rendered with "
           "`python -m bench scale --from-json bench/out/scale.json`).", "",
           "Data: a synthetic stereo rig per size N (`bench.rigs.rigid_rig(2, N)`, seed "
           f"{data['seed']}: 1280 x 960 imagers, f about 1000 px, mild distortion, an 8 x 6 "
           f"board of 25 mm squares seen whole in every frame, {data['noise_px']:g} px noise) "
           "written as setup.yaml + observations.json with every hint removed (no `initial` "
           "intrinsics, no `initial_pose`: each tool starts from the corners alone), and the "
           "same corners as mrcal's `corners.vnl`. For each N the tools run one after the "
           "other (alternating, so they share the machine's load), each in its own process "
           "timed by `os.wait4` (wall, user + sys CPU, `ru_maxrss`):", "",
           "- **slrigid CLI**: `python -m slrigid.cli calibrate setup.yaml observations.json "
           "-o OUT`, the main job (calibration.json with its uncertainty block);",
           "- **slrigid API**: a process running `slrigid.calibrate(setup, obs)` (no "
           "uncertainty), then `uncertainty_of(res).to_dict()`, each timed in the process;",
           f"- **mrcal CLI**: `mrcal-calibrate-cameras --corners-cache corners.vnl --lensmodel "
           f"{data['lensmodel']} --focal 1000 --object-spacing 0.025 --object-width-n 8 "
           "--object-height-n 6 --imagersize 1280 960 --skip-regularization "
           "--skip-outlier-rejection --skip-calobject-warp-solve 'frame*-cam0.png' "
           "'frame*-cam1.png'`: plain least squares on the same model (fx, fy, cx, cy, k1, k2, "
           "p1, p2; slrigid's Cal3DS2 with skew fixed) and a flat board; it seeds, runs several "
           "solves and its own uncertainty step (valid-intrinsics region). It is started by "
           "its own interpreter (Debian's python3) through a shim of a few lines that times "
           "each `mrcal.optimize` call inside the CLI and changes nothing else; the last call "
           "is its final plain solve;",
           "- **OpenCV**: `calibrateCamera` x 2 + `stereoCalibrate` (`bench.opencv_stereo`), "
           f"not run above the first N where it took more than {data['opencv_cap_s']:g} s, nor "
           "on the 6-camera rig (no joint multi-camera solve in OpenCV).", "",
           "A process over the timeout is killed (`> cap (killed)`) and that tool is not run at "
           "larger N."]
    if partial:
        busy = bool(load) and load[0] >= 1.0
        note = ("**(" + ("measured on a shared machine, " if busy else "")
                + f"N <= {max(sizes) if sizes else 0}"
                + ("" if data.get("six") else ", no 6-camera rig") + "; full run pending)**")
        if busy:
            note += (f" Load average {load[0]:.1f} at the start on {machine.get('cores', '?')} "
                     "cores: wall times stretch, CPU seconds are the steadier figures.")
        out += ["", note]
    out += ["", "How to read it: *slrigid API s* is the in-process `slrigid.calibrate()` call "
            "(initialisation + LM + checks, no uncertainty); the other columns are the whole "
            "process a user waits for, wall seconds (user + sys CPU seconds in brackets), "
            "interpreter start and file reading included. *init / LM / unc.* are the API "
            "process's own stage times (`result.solver['seconds_initialization']`, "
            "`['seconds_lm']`, and `uncertainty_of(res).to_dict()`); *mrcal final* is mrcal's "
            "last `mrcal.optimize` call inside its CLI (the plain, unregularised solve from "
            "its regularised optimum). Peak MB is `ru_maxrss` of the process (the API's after "
            "`calibrate()`, before the uncertainty). *RMS* is the slrigid API's RMS per point "
            "and, in brackets, each other tool's relative difference to it (a sanity check: "
            "same corners, same model, so the same optimum).", "",
            "| frames | corners | slrigid API s | slrigid CLI s | mrcal CLI s | OpenCV s |"
            " peak MB API / CLI / mrcal / OpenCV | init / LM / unc. s | mrcal final s |"
            " RMS/point px (rel. diff CLI / mrcal / OpenCV) |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        t = row["tools"]
        a, c, m, o = t["api"], t["cli"], t["mrcal"], t["opencv"]
        frames = str(row["frames"]) + ("" if row["cams"] == 2 else f" ({row['cams']} cams)")
        stages = ("–" if "calibrate_s" not in a else
                  f"{a['init_s']:.2f} / {a['lm_s']:.2f} / {a['uncertainty_s']:.2f}")
        rms = _f(a.get("rms_px_per_point"), "{:.6f}")
        d = row.get("rms_rel_diff_to_api", {})
        rms += " (" + " / ".join(_f(d.get(t), "{:.0e}") for t in ("cli", "mrcal", "opencv")) + ")"
        out.append(
            f"| {frames} | {row['corners']} | {_cell(a, a.get('calibrate_s'), a.get('calibrate_cpu_s'))}"
            f" | {_cell(c, c.get('wall_s'), c.get('cpu_s'))}"
            f" | {_cell(m, m.get('wall_s'), m.get('cpu_s'))}"
            f" | {_cell(o, o.get('wall_s'), o.get('cpu_s'))}"
            f" | {_mb(a, 'maxrss_calibrate_mb')} / {_mb(c)} / {_mb(m)} / {_mb(o)}"
            f" | {stages} | {_cell(m, m.get('final_solve_s'))} | {rms} |")
    out += ["", "Ratios (wall; acceptance of issue 16: CLI / mrcal <= 1 and API / mrcal <= 0.5 at "
            "every N, peak RSS <= mrcal's at N >= 1600, LM <= 3x mrcal's final plain solve at "
            "3200 frames; 6 cameras: CLI / mrcal <= 0.5):", "",
            "| frames | CLI / mrcal (CPU) | API / mrcal (CPU) | peak RSS CLI / mrcal |"
            " peak RSS API / mrcal | LM / mrcal final solve |", "|---|---|---|---|---|---|"]
    for rec in ratios(data):
        frames = str(rec["frames"]) + ("" if rec["cams"] == 2 else f" ({rec['cams']} cams)")
        out.append(f"| {frames} | {_f(rec.get('cli_over_mrcal'))} "
                   f"({_f(rec.get('cli_over_mrcal_cpu'))}) | {_f(rec.get('api_over_mrcal'))} "
                   f"({_f(rec.get('api_over_mrcal_cpu'))}) | {_f(rec.get('rss_cli_over_mrcal'))} | "
                   f"{_f(rec.get('rss_api_over_mrcal'))} | {_f(rec.get('lm_over_mrcal_final'))} |")
    st = _stereo(data)
    parts = []
    for key, name in (("init_s", "init"), ("lm_s", "LM"), ("uncertainty_s", "uncertainty")):
        s, k = slope(st, key)
        parts.append(f"{name} {_f(s)} ({k} points)")
    out += ["", "Log-log slope of the API's stage wall times against frames over N = 400-6400 "
            "(least squares; target <= 1.15): " + ", ".join(parts) + "."]
    if img:
        out += ["", f"![scale]({img})"]
    return "\n".join(out)


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m bench.scale")
    ap.add_argument("--child", nargs=2, metavar=("TOOL", "FOLDER"), required=True,
                    help="internal: run one tool in this process (api or opencv)")
    a = ap.parse_args(argv)
    tool, folder = a.child
    fn = {"api": child_api, "opencv": child_opencv}[tool]
    print(json.dumps(fn(Path(folder)), default=float), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

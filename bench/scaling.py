"""Scaling on synthetic rigs: seconds per solve and per LM iteration, peak memory.

``python -m bench scaling [--repeats N] [--quick]``. Each point runs in its own subprocess
(``python -m bench.scaling --one KIND A B``) so that ``ru_maxrss`` is that solve's peak
resident memory (tracemalloc does not see GTSAM's C++ allocations). Series:

- ``cams``: 2 -> 128 cameras on one rigid rig (``bench.rigs.rigid_rig``), 12 board poses;
- ``configs``: a stereo rig (2 cameras), 12 -> 2000 board poses;
- ``gantry``: the two-axis gantry chain (``bench.rigs.gantry_chain``), 12 -> 2000 readings;
- ``big``: 128 cameras x 100 board poses (the acceptance case).

Initial values: the truth perturbed (poses 1 deg / 1 % of 1 m, focal lengths 2 %, centre
3 px, distortion +-0.01) via ``initial=``, so the figure is the solve's, not the
initialiser's (measured separately, where it finishes, as ``init s (hints)``). Seconds per
solve are the whole ``slrigid.calibrate`` call (gauge analysis, rank check, LM, residual
statistics) minus nothing; LM seconds are ``solver.seconds_lm``.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys

import numpy as np

from .common import ROOT, loglog_slope, med, plt, savefig

SERIES = {
    "cams": [("cams", n, 12) for n in (2, 4, 8, 16, 32, 64, 128)],
    "configs": [("cams", 2, m) for m in (12, 48, 96, 192, 500, 1000, 2000)],
    "gantry": [("gantry", 1, m) for m in (12, 48, 192, 500, 1000, 2000)],
    "big": [("cams", 128, 100)],
}
QUICK = {"cams": [("cams", n, 12) for n in (2, 4, 8)], "configs": [("cams", 2, m) for m in (12, 48)],
         "gantry": [("gantry", 1, m) for m in (12, 48)], "big": []}


def make(kind: str, a: int, b: int):
    from .rigs import gantry_chain, rigid_rig

    return rigid_rig(a, b, seed=1) if kind == "cams" else gantry_chain(b, seed=1)


def one(kind: str, a: int, b: int, repeats: int, init_hints: bool, timeout_init: float) -> dict:
    import time

    import slrigid
    from slrigid.model.problem import Problem
    from slrigid.sim.truth import perturb, values_from_truth

    from .rigs import load

    rig = make(kind, a, b)
    setup, obs = load(rig)
    problem = Problem.build(setup, obs)
    truth = values_from_truth(problem, rig["truth"])
    init = perturb(problem, truth, np.random.default_rng(7), 1.0, 0.01, 0.02, 3.0)
    out = {"kind": kind, "a": a, "b": b, "images": obs.n_observations, "corners": obs.n_points,
           "params": sum(v.dim for v in problem.variables)}
    walls, cpus, lms, iters = [], [], [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        r = slrigid.calibrate(setup, obs, initial=init)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        lms.append(r.solver["seconds_lm"])
        iters.append(r.solver["iterations"])
    out.update(solve_s=med(walls), solve_cpu_s=med(cpus), lm_s=med(lms), iterations=int(med(iters)),
               rms=r.residuals["all"]["rms_px_per_coordinate"])
    out["per_iteration_s"] = out["lm_s"] / max(out["iterations"], 1)
    # LM alone, CPU-timed: the same graph (pins included), values and parameters as calibrate
    from slrigid.graph.build import to_gtsam_values
    from slrigid.solve.attempt import run_lm
    from slrigid.solve.options import SolveOptions

    o = SolveOptions()  # calibrate's LM settings (damping, lambda update, tolerances)
    vals = to_gtsam_values(r.problem, init)
    c0 = time.process_time()
    _, lm_iterations, *_ = run_lm(r.graph, vals, o, o.diagonal_damping)
    out["lm_cpu_s"] = time.process_time() - c0
    out["lm_cpu_iterations"] = int(lm_iterations)
    out["per_iteration_cpu_s"] = out["lm_cpu_s"] / max(lm_iterations, 1)
    out["maxrss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(json.dumps(out), flush=True)  # the solve's figures, in case the initialiser is slow
    if init_hints:
        from slrigid.init.initialize import initial_values

        c0 = time.process_time()
        initial_values(Problem.build(setup, obs))
        out["init_hints_cpu_s"] = time.process_time() - c0
    out["maxrss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out


def _child(kind, a, b, repeats, init_hints, timeout):
    cmd = [sys.executable, "-m", "bench.scaling", "--one", kind, str(a), str(b),
           "--repeats", str(repeats)] + (["--init"] if init_hints else [])
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env)
    except subprocess.TimeoutExpired as e:
        text = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        lines = [ln for ln in text.strip().splitlines() if ln.startswith("{")]
        if lines:  # the solve finished, the initialiser did not
            r = json.loads(lines[-1])
            r["init_hints_cpu_s"] = f"> {timeout} s wall"
            return r
        return {"kind": kind, "a": a, "b": b, "error": f"timeout {timeout} s"}
    if p.returncode != 0:
        return {"kind": kind, "a": a, "b": b, "error": p.stderr.strip().splitlines()[-1:]}
    return json.loads(p.stdout.strip().splitlines()[-1])


def run(repeats: int = 3, quick: bool = False, series=None, timeout: float = 900) -> dict:
    plan = QUICK if quick else SERIES
    out = {}
    for name in series or plan:
        rows = []
        for kind, a, b in plan[name]:
            big = a * b >= 2000
            r = _child(kind, a, b, 1 if big else repeats, init_hints=(a * b <= 500), timeout=timeout)
            print(f"scaling {name}: {r}", file=sys.stderr)
            rows.append(r)
        out[name] = rows
    return {"series": out, "repeats": repeats}


def slope(rows, key="solve_cpu_s"):
    ok = [r for r in rows if "error" not in r and r.get(key)]
    if len(ok) < 2:
        return float("nan")
    return loglog_slope([r["corners"] for r in ok], [r[key] for r in ok])


def slope_upto(rows, limit, key="solve_cpu_s"):
    return slope([r for r in rows if "error" not in r and r["corners"] <= limit], key)


def plot(data) -> str:
    pyplot = plt()
    fig, axs = pyplot.subplots(1, 3, figsize=(12, 3.6))
    labels = {"cams": "cameras (12 boards)", "configs": "stereo, board poses",
              "gantry": "gantry chain readings"}
    for name, rows in data["series"].items():
        ok = [r for r in rows if "error" not in r]
        if not ok or name == "big":
            continue
        c = [r["corners"] for r in ok]
        axs[0].loglog(c, [r["solve_cpu_s"] for r in ok], "o-",
                      label=f"{labels[name]} (slope {slope(ok):.2f})")
        axs[1].loglog(c, [r["solve_cpu_s"] / r["images"] * 1e3 for r in ok], "o-", label=labels[name])
        axs[2].loglog(c, [r["maxrss_mb"] for r in ok], "o-", label=labels[name])
    for r in data["series"].get("big", []):
        if "error" not in r:
            axs[0].loglog([r["corners"]], [r["solve_cpu_s"]], "k*", ms=12, label="128 cams x 100 boards")
            axs[1].loglog([r["corners"]], [r["solve_cpu_s"] / r["images"] * 1e3], "k*", ms=12)
            axs[2].loglog([r["corners"]], [r["maxrss_mb"]], "k*", ms=12)
    axs[0].set_ylabel("CPU seconds per solve")
    axs[1].set_ylabel("CPU ms per image per solve")
    axs[2].set_ylabel("peak RSS MB (process)")
    for ax in axs:
        ax.set_xlabel("observations (corners)")
        ax.grid(True, which="both", lw=0.3)
    axs[0].legend(fontsize=7)
    axs[1].legend(fontsize=7)
    fig.suptitle("Scaling on synthetic rigs (slrigid.calibrate from perturbed truth)")
    return savefig(fig, "bench_scaling.png")


def markdown(data, img) -> str:
    out = ["## LM only, from perturbed truth: scaling on synthetic rigs (python -m bench scaling)",
           "", "What this is: the solve alone, started from the truth perturbed, without "
           "initialisation or uncertainty. The whole job as a user runs it (no hints, CLI "
           "with uncertainty, against mrcal and OpenCV) is the section \"Scaling as a user "
           "sees it\" (`python -m bench scale`).", "",
           f"Command: `python -m bench scaling --repeats {data['repeats']}` (one subprocess per "
           "point, so that `ru_maxrss` is that solve's peak resident memory: tracemalloc does "
           "not see GTSAM's C++ allocations; the 128 x 100 point and the 2000-configuration "
           "points are single runs). Rigs from `bench/rigs.py`: `cams` = N cameras on one "
           "rigid mount and 12 board poses, `configs` = a stereo rig and M board poses, "
           "`gantry` = one camera on a two-axis gantry chain around a rigid board (27 "
           "parameters whatever M), `big` = 128 cameras x 100 board poses. Initial values: "
           "the truth perturbed (poses 1 deg / 1 cm, focal lengths 2 %, centre 3 px, "
           "distortion +-0.01) passed as `initial=`, so the figures are the solve's; the "
           "initialiser (from the files' hints) is timed separately where it is quick. "
           "`solve` is the whole `slrigid.calibrate` call (gauge analysis, rank check, LM, "
           "residual statistics); `LM` is GTSAM's LM alone on the same graph, values and "
           "parameters.", "",
           "| series | rig | images | corners | parameters | solve CPU s (wall) | LM CPU s |"
           " LM iters | CPU s per LM iteration | CPU ms per image per solve | peak RSS MB |"
           " init CPU s (hints) |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, rows in data["series"].items():
        for r in rows:
            rig = f"{r['a']} cams x {r['b']} boards" if r["kind"] == "cams" else f"gantry x {r['b']}"
            if "error" in r:
                out.append(f"| {name} | {rig} | – | – | – | {r['error']} | | | | | | |")
                continue
            ini = r.get("init_hints_cpu_s", "–")
            ini = f"{ini:.2f}" if isinstance(ini, float) else ini
            out.append(
                f"| {name} | {rig} | {r['images']} | {r['corners']} | {r['params']} | "
                f"{r['solve_cpu_s']:.3f} ({r['solve_s']:.2f}) | {r['lm_cpu_s']:.3f} | "
                f"{r['lm_cpu_iterations']} | {r['per_iteration_cpu_s']:.4f} | "
                f"{r['solve_cpu_s'] / r['images'] * 1e3:.2f} | {r['maxrss_mb']:.0f} | {ini} |")
    out += ["", "Log-log slope of CPU seconds per solve against observations (corners), least "
            "squares over the points of a series (1 = linear, so cost per image flat):", ""]
    for name, rows in data["series"].items():
        if name == "big":
            continue
        out.append(f"- {name}: {slope(rows):.2f} overall; {slope_upto(rows, 10000):.2f} up to "
                   f"10 000 corners; LM alone {slope(rows, 'lm_cpu_s'):.2f} overall, "
                   f"{slope_upto(rows, 10000, 'lm_cpu_s'):.2f} up to 10 000 corners")
    if img:
        out += ["", f"![scaling]({img})"]
    return "\n".join(out)


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--one", nargs=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--init", action="store_true")
    a = ap.parse_args()
    k, x, y = a.one
    print(json.dumps(one(k, int(x), int(y), a.repeats, a.init, 0)))

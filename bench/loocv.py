"""LOOCV benchmarks: the five shared datasets, model comparison, synthetic gantries.

Usage::

    python -m bench.loocv [--part datasets|scratch|speedup|compare|synth|all] [--seeds 20]

``datasets``: per dataset, exact LOOCV (jobs 1 and jobs 2, identical numbers required), fast
LOOCV, the independent reference exact LOOCV and Caliber's published figure; timings against
one full solve (median of 3, from the file's hints); Ladybug also with Caliber's ``radial6``
lens (a modified setup written to a temp dir). ``scratch``: exact LOOCV with every fold
re-running the whole pipeline from the hints (``--from-scratch``). ``speedup``: jobs 1 vs 2 on the two-arm
gantry with CPU accounting (the wall-clock speed-up needs otherwise idle cores).
``compare``: ``slrigid.compare`` over the two-arm gantry's variants. ``synth``: synthetic
gantries (slrigid.synth, ``--rig``), seeds 0..N-1, axes intersecting at exactly 92 deg
(:func:`gantry_axes_at`) and exactly perpendicular; counts how often the ``perpendicular``
variant is significantly worse than ``base`` (z > 2).
Prints Markdown. Needs ../shared/datasets/caliber beside the project for the first two.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import slrigid
from slrigid.analysis.compare import compare
from slrigid.analysis.loocv import loocv
from slrigid.io.readers import observations_from_dict, setup_from_dict, setup_to_dict, write_setup
from slrigid.solve.options import SolveOptions

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "caliber"
OPTS = SolveOptions(max_iterations=1000)
CALIBER_LOOCV = {"stereo_pair": 0.141, "spherical_gantry": 1.927, "two_arm_gantry": 0.229,
                 "facing_devices": 2.622, "ladybug": 0.0812}


def gantry_axes_at(rig_name: str, seed: int, noise_px: float, angle_deg: float):
    """A synthetic gantry whose two joint axes intersect at exactly ``90 + angle_deg`` degrees.

    ``slrigid.synth``'s ``arm_tilt_deg`` turns the arm about a *random* axis, and only the
    component about the axes' common perpendicular changes the angle between them (the
    other two are gauge motions), so the axes end up 0.04-1.9 deg from perpendicular for a
    2 deg tilt. Here the perpendicular rig's truth gets ``arm = Ry(angle_deg)`` and its
    corners are re-projected through the tree at the truth, plus Gaussian noise.
    Returns ``(setup, observations, truth)``.
    """
    import copy

    from slrigid.factors.reprojection import reprojection_residual
    from slrigid.model.problem import Problem
    from slrigid.sim import synth as sy
    from slrigid.sim.truth import values_from_truth

    rig = sy.make_rig(rig_name, seed=seed, noise_px=0.0, variant="perpendicular")
    truth = rig["truth"]
    c, s_ = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    truth["frames"]["arm"] = {"type": "rigid",
                              "pose": {"R": [[c, 0, s_], [0, 1, 0], [-s_, 0, c]], "t": [0, 0, 0]}}
    setup = setup_from_dict(rig["setup"])
    obs = observations_from_dict(rig["observations"], setup)
    p = Problem.build(setup, obs)
    vals = values_from_truth(p, truth)
    rng = np.random.default_rng(10_000 + seed)
    od = copy.deepcopy(rig["observations"])
    for ref, spec in zip(p.refs, p.specs(), strict=True):
        e, _ = reprojection_residual(spec, {k: vals[k] for k in spec.keys}, want_jac=False)
        uv = spec.image_points + e.reshape(-1, 2)
        od["configurations"][ref.config]["observations"][ref.index]["image_points"] = (
            uv + noise_px * rng.standard_normal(uv.shape)).tolist()
    return setup, observations_from_dict(od, setup), truth


def load(name: str, shared: Path = SHARED):
    d = shared / name
    s = slrigid.load_setup(d / "setup.yaml")
    o = slrigid.load_observations(d / "observations.json", s)
    ref = json.loads((d / "reference.json").read_text())["variants"]
    return s, o, ref


def ladybug_radial6(tmp: Path, shared: Path = SHARED):
    """The Ladybug setup with every camera on Caliber's radial6 lens (p1, p2 hints dropped),
    written to ``tmp``: ``(setup, observations, reference.json's "base+radial6")``."""
    s, _, ref = load("ladybug", shared)
    sd = setup_to_dict(s)
    for c in sd["cameras"]:
        c["model"] = "radial6"
    write_setup(sd, tmp / "setup.yaml")
    s6 = slrigid.load_setup(tmp / "setup.yaml")
    od = json.loads((shared / "ladybug" / "observations.json").read_text())
    for cam in od["cameras"].values():
        cam["initial"] = {k: v for k, v in (cam.get("initial") or {}).items() if k not in ("p1", "p2")}
    return s6, observations_from_dict(od, s6), ref["base+radial6"]


def _same(a, b) -> bool:
    return all(
        (x.residuals is None and y.residuals is None)
        or (x.residuals is not None and y.residuals is not None and np.array_equal(x.residuals, y.residuals))
        for x, y in zip(a.folds, b.folds, strict=True)
    )


def datasets(jobs: int) -> str:
    rows = []
    cases = [(n, *load(n)) for n in CALIBER_LOOCV]
    with tempfile.TemporaryDirectory() as tmp:
        s6, o6, r6 = ladybug_radial6(Path(tmp))
        cases.append(("ladybug (radial6)", s6, o6, {"base": r6}))
        for name, s, o, ref in cases:
            t_solve = []
            for _ in range(3):
                t = time.perf_counter()
                full = slrigid.calibrate(s, o)
                t_solve.append(time.perf_counter() - t)
            solve = statistics.median(t_solve)
            e1 = loocv(s, o, full=full, jobs=1, progress=False)
            e2 = loocv(s, o, full=full, jobs=jobs, progress=False)
            t_fast = []
            for _ in range(3):
                f = loocv(s, o, full=full, method="fast", progress=False)
                t_fast.append(f.timing["seconds_folds"])
            fast = statistics.median(t_fast)
            refv = ref["base"]["loocv_exact_rms_px_per_coordinate"]
            pub = CALIBER_LOOCV["ladybug" if name.startswith("ladybug") else name]
            t1, t2 = e1.timing["seconds_folds"], e2.timing["seconds_folds"]
            rows.append(
                f"| {name} | {len(e1.folds)} | {e1.full.residuals['all']['rms_px_per_coordinate']:.5f} | "
                f"**{e1.rms:.5f}** | {refv:.6g} | {pub} | {len(e1.unpredictable)} / {len(e1.failed)} | "
                f"{f.rms:.5f} ({100 * (f.rms / e1.rms - 1):+.2f} %) | {solve:.3f} | {fast:.3f} "
                f"({fast / solve:.2f}x, with solve {(fast + solve) / solve:.2f}x) | {t1:.2f} | {t2:.2f} "
                f"({t1 / t2:.2f}x{'' if _same(e1, e2) else ', DIFFERENT NUMBERS'}) |"
            )
    head = (
        "| dataset | folds | residual RMS/coord px | exact LOOCV RMS/coord px | reference exact LOOCV |"
        " Caliber published | unpredictable / failed | fast LOOCV (vs exact) | one solve s |"
        f" fast s (vs solve) | exact jobs 1 s | exact jobs {jobs} s (speed-up) |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|"
    )
    return head + "\n" + "\n".join(rows)


def scratch(jobs: int) -> str:
    """Exact LOOCV re-running the whole pipeline per fold (Caliber's ``Tree.loocv``)."""
    rows = ["| dataset | from-scratch LOOCV RMS/coord px | warm-started | unpredictable / failed | s |",
            "|---|---|---|---|---|"]
    for name in CALIBER_LOOCV:
        s, o, _ = load(name)
        full = slrigid.calibrate(s, o)
        t = time.perf_counter()
        a = loocv(s, o, full=full, from_scratch=True, jobs=jobs, progress=False)
        dt = time.perf_counter() - t
        b = loocv(s, o, full=full, jobs=jobs, progress=False)
        rows.append(f"| {name} | {a.rms:.6f} | {b.rms:.6f} | {len(a.unpredictable)} / {len(a.failed)} | "
                    f"{dt:.1f} |")
    return "\n".join(rows)


def speedup(jobs: int, repeats: int) -> str:
    """Exact LOOCV of the two-arm gantry (59 folds) with jobs 1 and ``jobs``: wall and CPU
    seconds (this process and its children), and the load average (other work on the box)."""
    s, o, _ = load("two_arm_gantry")
    full = slrigid.calibrate(s, o)
    rows = []
    for _ in range(repeats):
        for j in (1, jobs):
            la = os.getloadavg()[0]
            c0, t0 = os.times(), time.perf_counter()
            lo = loocv(s, o, full=full, jobs=j, progress=False)
            wall = time.perf_counter() - t0
            c1 = os.times()
            cpu = (c1.user - c0.user) + (c1.system - c0.system) + (c1.children_user - c0.children_user) \
                + (c1.children_system - c0.children_system)
            rows.append((j, wall, cpu, la, lo.rms))
    lines = ["| jobs | wall s | CPU s (self + workers) | CPU/wall (cores used) | load avg before |"
             " LOOCV RMS |",
             "|---|---|---|---|---|---|"]
    for j, wall, cpu, la, rms in rows:
        lines.append(f"| {j} | {wall:.2f} | {cpu:.2f} | {cpu / wall:.2f} | {la:.1f} | {rms:.6f} |")
    w1 = statistics.median(r[1] for r in rows if r[0] == 1)
    w2 = statistics.median(r[1] for r in rows if r[0] == jobs)
    lines.append(f"\nmedian wall speed-up jobs {jobs} vs 1: **{w1 / w2:.2f}x**")
    return "\n".join(lines)


def two_arm_compare(jobs: int) -> str:
    s, o, ref = load("two_arm_gantry")
    c = compare(s, o, ["base", *s.variants], jobs=jobs, progress=False)
    refs = ", ".join(f"{v} {ref[v]['loocv_exact_rms_px_per_coordinate']}" for v in ["base", *s.variants])
    return c.markdown() + f"\n\nReference exact LOOCV (independent solver): {refs}.\n\n" + c.conclusion


def synth(seeds: int, noise: float, jobs: int, method: str, rig_name: str = "spherical_gantry") -> str:
    from slrigid.sim.truth import values_from_truth

    # the wrong (perpendicular) model of a 92 deg gantry can need more than LM's default 100
    # iterations to converge (spherical seed 10: 5.2 px RMS after 100)

    out = []
    lines = []
    for label, angle in [("axes at 92 deg (2 deg from perpendicular)", 2.0),
                         ("axes exactly perpendicular", 0.0)]:
        worse, zs, t0 = 0, [], time.perf_counter()
        for seed in range(seeds):
            s, o, truth = gantry_axes_at(rig_name, seed, noise, angle)
            c = compare(s, o, ["base", "perpendicular"], method=method, jobs=jobs, progress=False,
                        initial=lambda p, t=truth: values_from_truth(p, t), options=OPTS)
            p = next(x for x in c.pairs if x["a"] == "perpendicular" and x["b"] == "base")
            zs.append(p["z"])
            worse += p["z"] > c.z_threshold
            rms = " | ".join(f"{r['loocv_rms_px_per_coordinate']:.4f}" for r in c.table)
            lines.append(f"| {label} | {seed} | {rms} | {p['z']:+.2f} | {c.recommended} |")
        out.append(f"- {label}: perpendicular significantly worse (z > 2) in **{worse} / {seeds}** seeds; "
                   f"z min {min(zs):+.2f}, median {statistics.median(zs):+.2f}, max {max(zs):+.2f} "
                   f"({time.perf_counter() - t0:.0f} s)")
    head = ("| truth | seed | LOOCV base px | LOOCV perpendicular px | z (perp - base) | recommended |\n"
            "|---|---|---|---|---|---|")
    return "\n".join(out) + "\n\n" + head + "\n" + "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--part", choices=("datasets", "scratch", "speedup", "compare", "synth", "all"),
                    default="all")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--noise", type=float, default=0.5)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--synth-method", choices=("exact", "fast"), default="exact")
    ap.add_argument("--rig", choices=("spherical_gantry", "two_arm_gantry"), default="spherical_gantry",
                    help="synthetic gantry of the synth part (two-arm: arm2, rigid in both "
                    "models, keeps synth's tilt)")
    a = ap.parse_args()
    load1 = os.getloadavg()[0]
    print(f"Machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"load average at start {load1:.1f}; `python -m bench.loocv {' '.join(sys.argv[1:])}`\n")
    if a.part in ("datasets", "all"):
        print(datasets(a.jobs) + "\n")
    if a.part in ("scratch", "all"):
        print(scratch(a.jobs) + "\n")
    if a.part in ("speedup", "all"):
        print(speedup(a.jobs, a.repeats) + "\n")
    if a.part in ("compare", "all"):
        print(two_arm_compare(a.jobs) + "\n")
    if a.part in ("synth", "all"):
        print(f"Synthetic {a.rig}, noise {a.noise} px, {a.synth_method} LOOCV, full solves "
              "started at the truth (Caliber's synthetic protocol):\n")
        print(synth(a.seeds, a.noise, a.jobs, a.synth_method, a.rig))
    print(f"\nload average at end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()

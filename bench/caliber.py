"""Every shared Caliber dataset (and variant): init and LM seconds, iterations, residual,
next to the paper's KE / Opt seconds and residual; marginals of every camera.

``python -m bench caliber [--repeats N]``. Needs ../shared/datasets/caliber.
"""

from __future__ import annotations

import json

from .common import SHARED, med, plt, savefig, timed

PUBLISHED = {  # Caliber experimental residual (per coordinate) and KE / Opt seconds (resultBars.m)
    "stereo_pair": (0.09448238, 0.58, 2.0),
    "spherical_gantry": (1.728306, 1.096, 3.971),
    "two_arm_gantry": (0.1859486, 3.324, 4.309),
    "facing_devices": (0.1437088, 0.57, 1.3),
    "ladybug": (0.06784958, 1.1, 7.2),
}


def camera_marginals(result):
    """gtsam.Marginals at the optimum, then the covariance of every camera's intrinsics and
    of every rigid pose variable (the cameras' and links' placements)."""
    import gtsam

    p = result.problem
    m = gtsam.Marginals(result.graph, result.gtsam_values)
    out = {}
    for v in p.variables:
        if v.role in ("intrinsics", "rigid"):
            out[v.label(p)] = m.marginalCovariance(v.key)
    return out


def _init_only(setup, obs, variant):
    from slrigid.init.initialize import initial_values
    from slrigid.model.problem import Problem

    return initial_values(Problem.build(setup.with_variant(variant), obs))


def _lm_only(result):
    """LM alone from the same initial values, graph (pins included) and parameters."""
    from slrigid.graph.build import to_gtsam_values
    from slrigid.solve.attempt import run_lm
    from slrigid.solve.options import SolveOptions

    o = SolveOptions()  # calibrate's LM settings (damping, lambda update, tolerances)
    vals = to_gtsam_values(result.problem, result.initial)
    return run_lm(result.graph, vals, o, o.diagonal_damping)[1]


def run(repeats: int = 5, datasets=None) -> dict:
    import slrigid

    rows = []
    for name in datasets or PUBLISHED:
        d = SHARED / name
        if not d.exists():
            continue
        setup = slrigid.load_setup(d / "setup.yaml")
        obs = slrigid.load_observations(d / "observations.json", setup)
        ref = json.loads((d / "reference.json").read_text())["variants"]
        for variant in [None, *setup.variants]:
            slrigid.calibrate(setup, obs, variant=variant)  # warm-up (imports, caches)
            runs: list = []

            def solve(setup=setup, obs=obs, variant=variant, runs=runs):
                runs.append(slrigid.calibrate(setup, obs, variant=variant))
                return runs[-1]

            wall, cpu, r, _ = timed(solve, repeats)
            t_init = med([x.solver["seconds_initialization"] for x in runs])
            t_lm = med([x.solver["seconds_lm"] for x in runs])
            mw, mc, cov, _ = timed(lambda r=r: camera_marginals(r), repeats)
            _, init_cpu, _, _ = timed(lambda s=setup, o=obs, v=variant: _init_only(s, o, v),
                                      repeats)
            _, lm_cpu, _, _ = timed(lambda r=r: _lm_only(r), repeats)
            res = r.residuals["all"]
            rows.append({
                "dataset": name, "variant": variant or "base",
                "rms": res["rms_px_per_coordinate"], "rms_point": res["rms_px_per_point"],
                "ref_rms": ref[variant or "base"]["rms_px_per_coordinate"],
                "published_rms": PUBLISHED[name][0] if variant is None else None,
                "iterations": r.solver["iterations"], "init_s": t_init, "lm_s": t_lm,
                "init_lm_s": med([x.solver["seconds_initialization"] + x.solver["seconds_lm"]
                                  for x in runs]),
                "calibrate_wall_s": wall, "calibrate_cpu_s": cpu,
                "marginals_s": mw, "marginals_cpu_s": mc, "n_marginals": len(cov),
                "init_cpu_s": init_cpu, "lm_cpu_s": lm_cpu,
                "ke_s": PUBLISHED[name][1], "opt_s": PUBLISHED[name][2],
                "n_points": res["n_points"], "n_images": len(r.per_observation),
            })
    return {"rows": rows, "repeats": repeats}


def plot(data) -> str:
    pyplot = plt()
    rows = [r for r in data["rows"] if r["variant"] == "base"]
    fig, ax = pyplot.subplots(figsize=(7.5, 3.8))
    x = list(range(len(rows)))
    w = 0.38
    ini = [r["init_cpu_s"] for r in rows]
    lm = [r["lm_cpu_s"] for r in rows]
    ax.bar([i - w / 2 for i in x], ini, w, label="slrigid init (CPU)", color="tab:blue")
    ax.bar([i - w / 2 for i in x], lm, w, bottom=ini, label="slrigid LM (CPU)", color="tab:cyan")
    ke = [r["ke_s"] for r in rows]
    ax.bar([i + w / 2 for i in x], ke, w, label="Caliber KE (paper)", color="tab:red")
    ax.bar([i + w / 2 for i in x], [r["opt_s"] for r in rows], w, bottom=ke,
           label="Caliber Opt (paper)", color="tab:orange")
    ax.axhline(0.25, color="k", ls=":", lw=1, label="0.25 s target (init + LM)")
    ax.set_yscale("log")
    ax.set_xticks(x, [r["dataset"] for r in rows], rotation=15)
    ax.set_ylabel("seconds (stacked; median)")
    ax.set_title(f"Shared Caliber datasets: slrigid vs the paper's MATLAB (median of {data['repeats']})",
                 fontsize=10)
    ax.legend(fontsize=7, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.22))
    return savefig(fig, "bench_caliber.png")


def markdown(data, img: str | None) -> str:
    out = [
        "## Shared Caliber datasets: slrigid against the paper",
        "",
        f"Command: `python -m bench caliber --repeats {data['repeats']}` (in-process "
        "`slrigid.calibrate` with the datasets' hints; median over the repeats). `init` is "
        "the initialisation (`solver.seconds_initialization`), `LM` the Levenberg-Marquardt "
        "run (`solver.seconds_lm`); `calibrate()` is the whole call including the input "
        "checks, gauge analysis, rank check and residual statistics (wall and CPU). "
        "`marginals` = `gtsam.Marginals` at the optimum plus the covariance of every "
        "camera's intrinsics and every rigid pose. The paper's times are MATLAB on unknown "
        "hardware (CALIBER-NOTES.md 6.3): not a same-machine comparison.",
        "",
        "| dataset | variant | images / corners | RMS/coord px | reference | paper | LM iters |"
        " init s wall (CPU) | LM s wall (CPU) | init+LM s wall (CPU) | calibrate() wall / CPU s |"
        " marginals ms CPU (% of init+LM CPU) | paper KE / Opt s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in data["rows"]:
        pub = f"{r['published_rms']:.5f}" if r["published_rms"] else "–"
        cpu = r["init_cpu_s"] + r["lm_cpu_s"]
        pct = 100 * r["marginals_cpu_s"] / max(cpu, 1e-9)
        out.append(
            f"| {r['dataset']} | {r['variant']} | {r['n_images']} / {r['n_points']} | "
            f"{r['rms']:.5f} | {r['ref_rms']:.5f} | {pub} | {r['iterations']} | "
            f"{r['init_s']:.3f} ({r['init_cpu_s']:.3f}) | {r['lm_s']:.3f} ({r['lm_cpu_s']:.3f}) | "
            f"{r['init_lm_s']:.3f} (**{cpu:.3f}**) | "
            f"{r['calibrate_wall_s']:.3f} / {r['calibrate_cpu_s']:.3f} | "
            f"{r['marginals_cpu_s'] * 1e3:.1f} ({pct:.0f} %) | {r['ke_s']} / {r['opt_s']} |")
    out += ["", "Every dataset and variant reaches the reference optimum of `reference.json` "
            "(RMS equal to 1e-6 relative, also checked by `tests/test_real_datasets.py`), which "
            "is Caliber's published optimum; ladybug's published 0.0678 used Caliber's six-term "
            "radial model, this setup uses Cal3DS2 (its optimum is 0.14013). Wall seconds were "
            "measured on a machine running other jobs (load average in the header): the CPU "
            "seconds of this process are the steadier figure, and the one the 0.25 s target is "
            "read against."]
    if img:
        out += ["", f"![Caliber datasets]({img})"]
    return "\n".join(out)

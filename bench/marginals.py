"""Cost of the uncertainty against the solve, on the shared Caliber datasets.

Usage: ``python -m bench.marginals [--repeats N]``. Prints a Markdown table (median
seconds over N runs, in-process):

- ``solve``: ``slrigid.calibrate`` (initialization, gauge analysis, rank check, LM);
- ``Marginals``: ``gtsam.Marginals(result.graph, result.gtsam_values)`` plus
  ``marginalCovariance`` of every variable (what the GTSAM side of the uncertainty costs);
- ``uncertainty``: everything of the ``uncertainty`` block of calibration.json
  (``Uncertainty(result).to_dict()``: residuals and Jacobian, noise estimate, Marginals,
  gauge basis, per-frame and relative-pose sigmas, projection summaries on an 8-wide grid
  at two distances per camera).

The acceptance figure is the ratio on the largest dataset (two_arm_gantry, 2891 corners).
Needs ../shared/datasets/caliber beside the project.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from pathlib import Path

import slrigid
from slrigid.analysis.uncertainty import Uncertainty

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "caliber"
DATASETS = ("stereo_pair", "spherical_gantry", "two_arm_gantry", "facing_devices", "ladybug")


def measure(name: str, repeats: int) -> dict:
    import gtsam

    d = SHARED / name
    setup = slrigid.load_setup(d / "setup.yaml")
    obs = slrigid.load_observations(d / "observations.json", setup)
    t_solve, t_marg, t_unc = [], [], []
    engine = ""
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = slrigid.calibrate(setup, obs)
        t_solve.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        try:
            m = gtsam.Marginals(res.graph, res.gtsam_values)
            for v in res.problem.variables:
                m.marginalCovariance(v.key)
            ok = "ok"
        except RuntimeError as exc:
            ok = f"refused ({str(exc).strip().splitlines()[0][:40]})"
        t_marg.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        u = Uncertainty(res)
        u.to_dict()
        t_unc.append(time.perf_counter() - t0)
        engine = u.engine
    return {
        "name": name, "corners": obs.n_points, "images": obs.n_observations,
        "variables": len(res.problem.variables), "solve": statistics.median(t_solve),
        "marginals": statistics.median(t_marg), "uncertainty": statistics.median(t_unc),
        "marginals_status": ok, "engine": engine,
    }


def run(repeats: int) -> str:
    rows = [measure(n, repeats) for n in DATASETS]
    head = (
        f"Machine: {platform.processor() or platform.machine()}, Python "
        f"{platform.python_version()}; median of {repeats} runs; "
        f"`python -m bench.marginals --repeats {repeats}`.\n\n"
        "| dataset | corners | images | variables | solve s | Marginals s (ratio) | "
        "gtsam.Marginals | uncertainty block s (ratio) | engine used |\n"
        "|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        lines.append(
            f"| {r['name']} | {r['corners']} | {r['images']} | {r['variables']} | {r['solve']:.3f} | "
            f"{r['marginals']:.4f} ({r['marginals'] / r['solve']:.3f}) | {r['marginals_status']} | "
            f"{r['uncertainty']:.3f} ({r['uncertainty'] / r['solve']:.2f}) | {r['engine']} |"
        )
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    if not SHARED.is_dir():
        raise SystemExit(f"no shared datasets at {SHARED}")
    print(run(args.repeats))


if __name__ == "__main__":
    main()

"""Solve every shared Caliber dataset (and variant); median seconds over repeats.

Usage: ``python -m bench.real_datasets [--repeats N]``. Prints a Markdown table.
Needs ../shared/datasets/caliber beside the project.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import slrigid

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "caliber"
PUBLISHED = {  # Caliber experimental residual (per coordinate) and KE / Opt seconds
    "stereo_pair": (0.09448238, 0.58, 2.0),
    "spherical_gantry": (1.728306, 1.096, 3.971),
    "two_arm_gantry": (0.1859486, 3.324, 4.309),
    "facing_devices": (0.1437088, 0.57, 1.3),
    "ladybug": (0.06784958, 1.1, 7.2),
}


def run(repeats: int) -> str:
    rows = []
    for name in PUBLISHED:
        d = SHARED / name
        setup = slrigid.load_setup(d / "setup.yaml")
        obs = slrigid.load_observations(d / "observations.json", setup)
        ref = json.loads((d / "reference.json").read_text())["variants"]
        for variant in [None, *setup.variants]:
            times, t_init, t_lm = [], [], []
            for _ in range(repeats):
                t0 = time.perf_counter()
                r = slrigid.calibrate(setup, obs, variant=variant)
                times.append(time.perf_counter() - t0)
                t_init.append(r.solver["seconds_initialization"])
                t_lm.append(r.solver["seconds_lm"])
            res = r.residuals["all"]
            pub = PUBLISHED[name]
            rows.append(
                f"| {name} | {variant or 'base'} | {res['rms_px_per_coordinate']:.5f} | "
                f"{res['rms_px_per_point']:.5f} | {ref[variant or 'base']['rms_px_per_coordinate']:.5f} | "
                f"{pub[0] if variant is None else '–'} | {r.solver['iterations']} | "
                f"{statistics.median(t_init):.3f} | {statistics.median(t_lm):.3f} | "
                f"{statistics.median(times):.3f} | {pub[1]} / {pub[2]} |"
            )
    head = (
        f"Machine: {platform.processor() or platform.machine()}, Python {platform.python_version()}, "
        f"median of {repeats} runs, `python -m bench.real_datasets --repeats {repeats}`.\n\n"
        "| dataset | variant | RMS/coord px | RMS/point px | reference RMS/coord | Caliber published |"
        " LM iters | init s | LM s | total s (incl. checks) | Caliber KE / Opt s |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|"
    )
    return head + "\n" + "\n".join(rows)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    print(run(ap.parse_args().repeats))

"""Kinematic estimation (initialisation) time against the LM solve on the shared datasets.

    python -m bench.kinematic [--repeats 5] [--write]

For each shared Caliber dataset, ``calibrate`` from the corners alone (``init="corners"``) and
from the file's hints (``init="hints"``), after one untimed call (imports); medians over the
repeats of the initialisation seconds (problem build + kinematic estimation) and the LM
seconds, and their ratio (the issue-3 target: initialisation under 25 % of LM; also the
ratio of the fastest runs, the least disturbed on a shared machine, and the median over the
runs of each run's own ratio, whose two parts shared the machine's state), and where
the initialisation goes, stage by stage. Also says whether a cube-rotation guess was
needed. ``--write`` replaces the ``init`` section of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import platform
import statistics
from pathlib import Path

from slrigid import load_observations, load_setup
from slrigid.driver import calibrate
from slrigid.solve.options import SolveOptions

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "datasets" / "caliber"
NAMES = ["stereo_pair", "spherical_gantry", "two_arm_gantry", "facing_devices", "ladybug"]


STAGES = ("problem", "intrinsics", "pnp", "propagation", "refine", "scene_size")


def measure(name: str, mode: str, repeats: int) -> dict:
    s = load_setup(SHARED / name / "setup.yaml")
    o = load_observations(SHARED / name / "observations.json", s)
    calibrate(s, o, options=SolveOptions(init=mode))  # imports and first-call costs
    ti, tl, st, res = [], [], {k: [] for k in STAGES}, None
    for _ in range(repeats):
        res = calibrate(s, o, options=SolveOptions(init=mode))
        ti.append(res.solver["seconds_initialization"])
        tl.append(res.solver["seconds_lm"])
        for k in STAGES:
            st[k].append(res.solver.get(f"seconds_initialization_{k}", 0.0))
    return {
        "init": statistics.median(ti),
        "lm": statistics.median(tl),
        "ratio_per_run": statistics.median(a / b for a, b in zip(ti, tl, strict=True)),
        "init_min": min(ti),
        "lm_min": min(tl),
        "stages": {k: statistics.median(v) for k, v in st.items()},
        "iterations": res.solver["iterations"],
        "rms": res.residuals["all"]["rms_px_per_coordinate"],
        "guessed": any("guessed" in n for n in res.notes),
    }


def table(repeats: int) -> str:
    rows = [
        "| dataset | start | init s | LM s | init / LM | init / LM, fastest runs "
        "| init / LM, median per run | LM iterations | RMS px/coord | cube guess |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    split = [
        "| dataset | " + " | ".join(STAGES) + " | init total |",
        "|---|" + "---|" * (len(STAGES) + 1),
    ]
    for name in NAMES:
        for mode in ("corners", "hints"):
            m = measure(name, mode, repeats)
            rows.append(
                f"| {name} | {mode} | {m['init']:.4f} | {m['lm']:.4f} | {m['init'] / m['lm']:.0%} | "
                f"{m['init_min'] / m['lm_min']:.0%} | {m['ratio_per_run']:.0%} | "
                f"{m['iterations']} | {m['rms']:.5f} | {'yes' if m['guessed'] else 'no'} |"
            )
            if mode == "corners":
                split.append(f"| {name} | " + " | ".join(f"{1000 * m['stages'][k]:.2f}" for k in STAGES)
                             + f" | {1000 * m['init']:.2f} |")
    return ("\n".join(rows) + "\n\nWhere the initialisation from the corners goes (ms, medians; "
            "`solver.seconds_initialization_<stage>` of calibration.json):\n\n" + "\n".join(split))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--write", action="store_true", help="replace BENCHMARKS.md's init section")
    args = ap.parse_args(argv)
    if not SHARED.is_dir():
        print(f"skipped: {SHARED} is absent")
        return 0
    body = table(args.repeats)
    text = (
        f"Medians of {args.repeats} runs, `python -m bench.kinematic --repeats {args.repeats}`, "
        f"{platform.processor() or platform.machine()}, Python {platform.python_version()}.\n\n{body}\n"
    )
    print(text)
    if args.write:
        path = ROOT / "BENCHMARKS.md"
        doc = path.read_text()
        a, b = "<!-- section:init -->", "<!-- /section:init -->"
        block = f"{a}\n## Kinematic estimation (initialisation) against LM\n\n{text}{b}"
        if a in doc and b in doc:
            doc = doc[: doc.index(a)] + block + doc[doc.index(b) + len(b):]
        else:
            doc = doc.rstrip() + "\n\n" + block + "\n"
        path.write_text(doc)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark harness: old against new build, ``python -m bench NAME`` run alternately.

Usage (from the repository root)::

    python -m bench.ab caliber opencv --rounds 15 \\
        --old-python /work/venv_old/bin/python --old-root /work/base \\
        --new-python /work/venv/bin/python --new-root /work/main [-- extra bench args]

Each round runs, for every NAME, the old side then the new one (the other way round on odd
rounds, to cancel drift), each as ``PYTHON -m bench NAME --repeats 1 --no-write --no-plots
--json FILE`` with its own interpreter, with cwd and ``PYTHONPATH`` = its own root (so each side
runs its own bench/ and slrigid/; the two bench/ trees differ only in import paths) and
``OPENBLAS_NUM_THREADS=OMP_NUM_THREADS=1``. Every timing figure of the JSON (keys ending in
``_s`` or starting with ``t_`` or ``cpu_``, less the paper's constants ``ke_s`` and ``opt_s``)
is collected per round, plus the wall and CPU seconds of the whole subprocess. The table
gives, per figure, the old and new medians over the rounds, the ratio new / old of the
medians, how many rounds new was the slower of the pair, and ``SLOWER`` where the ratio is
above 1.05. Only the standard library is used; the exit status is always 0 (a report).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

LIMIT = 1.05  # flag a figure when new / old exceeds this
CONSTANTS = {"ke_s", "opt_s"}  # published seconds of the Caliber paper, not measured


def is_timing(key: str, value) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and key not in CONSTANTS
            and (key.endswith("_s") or key.startswith(("t_", "cpu_"))))


def row_label(row: dict) -> str:
    """The row's text fields (dataset / variant, or the case), each cut at its first ' ('."""
    return "/".join(v.split(" (")[0] for v in row.values() if isinstance(v, str))


def figures(raw: dict, name: str) -> dict:
    """``{"<name> <row> <key>": seconds}`` for every timing figure of one ``--json`` file."""
    out = {}
    for row in raw[name]["rows"]:
        for key, value in row.items():
            if is_timing(key, value):
                out[f"{name} {row_label(row)} {key}"] = float(value)
    return out


def run_side(python: str, root: str, name: str, extra: list, tmp: Path) -> dict:
    """One ``python -m bench NAME`` of one side: its figures plus the whole run's seconds."""
    out = tmp / "out.json"
    out.unlink(missing_ok=True)
    cmd = [python, "-m", "bench", name, "--repeats", "1", "--no-write", "--no-plots",
           "--json", str(out), *extra]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONPATH=root)
    ru0, t0 = resource.getrusage(resource.RUSAGE_CHILDREN), time.perf_counter()
    p = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0 or not out.exists():
        print(f"  FAILED ({p.returncode}): {' '.join(cmd)} in {root}\n{p.stderr[-2000:]}")
        return {}
    cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    raw = json.loads(out.read_text())
    return {**figures(raw, name), f"{name} (whole run) wall_s": wall,
            f"{name} (whole run) cpu_s": cpu}


def imported_from(python: str, root: str) -> str:
    env = dict(os.environ, PYTHONPATH=root)
    code = "import slrigid, bench; print(slrigid.__file__, bench.__file__)"
    p = subprocess.run([python, "-c", code], cwd=root, env=env, capture_output=True, text=True)
    return (p.stdout or p.stderr).strip()


def table(old: list, new: list) -> tuple[list, list]:
    """Markdown lines and the ``(ratio, clock, figure)`` of every figure; ``old``/``new`` hold
    one ``{figure: seconds}`` per round (empty where that round failed)."""
    lines = ["| figure | clock | old median s | new median s | new / old | new slower in |"
             " flag |", "|---|---|---|---|---|---|---|"]
    ratios = []
    for fig in dict.fromkeys(f for r in old for f in r):  # first-seen order
        pairs = [(o[fig], n[fig]) for o, n in zip(old, new, strict=True) if fig in o and fig in n]
        if not pairs:
            continue
        mo = statistics.median(o for o, _ in pairs)
        mn = statistics.median(n for _, n in pairs)
        ratio = mn / mo if mo > 0 else float("nan")
        where, key = fig.rsplit(" ", 1)
        clock = "CPU" if "cpu" in key else "wall"
        ratios.append((ratio, clock, fig))
        slower = sum(n > o for o, n in pairs)
        flag = "**SLOWER**" if ratio > LIMIT else ""
        lines.append(f"| {where} `{key}` | {clock} | {mo:.4f} | {mn:.4f} | {ratio:.3f} | "
                     f"{slower}/{len(pairs)} | {flag} |")
    return lines, ratios


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(prog="python -m bench.ab", description=__doc__.split("\n")[0])
    ap.add_argument("names", nargs="+", help="benchmarks of python -m bench (caliber, opencv)")
    ap.add_argument("--rounds", type=int, default=5)
    for side in ("old", "new"):
        ap.add_argument(f"--{side}-python", required=True, help=f"the {side} side's interpreter")
        ap.add_argument(f"--{side}-root", required=True, help=f"the {side} side's checkout")
    a = ap.parse_args(argv)
    sides = {"old": (a.old_python, a.old_root), "new": (a.new_python, a.new_root)}
    for side, (py, root) in sides.items():
        print(f"{side}: {py} in {root}: imports {imported_from(py, root)}")
    print(f"load average at the start: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    rounds = {"old": [], "new": []}  # side -> one {figure: seconds} per round
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(a.rounds):
            order = ("old", "new") if k % 2 == 0 else ("new", "old")
            got = {"old": {}, "new": {}}
            for name in a.names:
                for side in order:
                    got[side].update(run_side(*sides[side], name, extra, Path(tmp)))
            for side in rounds:
                rounds[side].append(got[side])
            print(f"round {k + 1}/{a.rounds} ({' then '.join(order)}) done at "
                  f"{time.perf_counter() - t_start:.0f} s; load average "
                  f"{os.getloadavg()[0]:.2f}", flush=True)
    print(f"load average at the end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}\n")
    lines, ratios = table(rounds["old"], rounds["new"])
    print("\n".join(lines) + "\n")
    for clock in ("CPU", "wall"):
        worst = max((r for r in ratios if r[1] == clock), default=None)
        if worst:
            print(f"worst {clock} ratio new/old: {worst[0]:.3f} ({worst[2]})")
    if ratios:
        ratio, _, fig = max(ratios)
        print(f"{sum(r > LIMIT for r, _, _ in ratios)} of {len(ratios)} figures more than "
              f"{LIMIT - 1:.0%} slower; worst ratio new/old: {ratio:.3f} ({fig})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

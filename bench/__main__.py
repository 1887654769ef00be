"""One entry point for the benchmarks: ``python -m bench [NAME ...] [options]``.

NAME is ``caliber`` (the shared Caliber datasets), ``opencv`` (stereo rigs side by side with
OpenCV), ``scaling`` (synthetic rigs from perturbed truth, LM only: 2 -> 128 cameras, 12 ->
2000 configurations, a gantry chain; one subprocess per point), ``loocv-timing``
(``slrigid.loocv`` against one solve), ``scale`` (scaling as a user sees it: no hints, the
slrigid CLI and API against mrcal's CLI and OpenCV, 25 -> 6400 stereo frames; hours, so not
part of ``all``; ``--sizes``, ``--six``, ``--timeout``, ``--skip``; bench/scale.py), or
``all`` (the default: every NAME but ``scale``). Each writes its own
``<!-- section:NAME -->`` of BENCHMARKS.md (the other sections are left as they are) and its
plot under ``bench/img/``; ``--no-write`` prints the Markdown instead. ``--quick`` runs a
small subset (used by the tests). ``handeye`` (synthetic hand-eye rigs against OpenCV's
hand-eye solvers, over seeds) and ``handeye-consistency`` (``slrigid consistency`` on those
rigs over seeds) run by name only, like ``scale``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import common

NAMES = ("caliber", "opencv", "scaling", "loocv-timing", "scale")
ALL = ("caliber", "opencv", "scaling", "loocv-timing")  # scale takes hours: run it by name
EXTRA = ("handeye", "handeye-consistency")  #: run by name only


def _header(m: dict) -> str:
    return ("Machine: " + common.machine_line(m) + ".\n\nEvery figure is a median over "
            "repeated runs (the number is in each command); where a peer exists (OpenCV), both "
            "are timed alternately in the same run and the ratio is of the medians. Both wall "
            "and CPU seconds (of the process, all threads) are given: the 2 cores were shared "
            "with other jobs (load average 4-6 for the final runs, 12-15 earlier, when wall "
            "times stretched 3-10x while CPU seconds did not), so CPU seconds are the steadier "
            "figures to read against the targets. Regenerate with "
            "`python -m bench` (all; about an hour on this loaded machine) or "
            "`python -m bench NAME`; `--json F` saves the raw figures, `--from-json F` "
            "re-renders them.")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("names", nargs="*", default=["all"], help=f"{', '.join(NAMES)} or all")
    ap.add_argument("--repeats", type=int, default=None, help="runs per figure (median)")
    ap.add_argument("--quick", action="store_true", help="small subset (smoke test)")
    ap.add_argument("--no-write", action="store_true", help="print, do not touch BENCHMARKS.md")
    ap.add_argument("--out", type=Path, default=common.BENCHMARKS, help="the Markdown file")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--json", type=Path, default=None, help="also save the raw figures here")
    ap.add_argument("--from-json", type=Path, default=None,
                    help="re-render sections and plots from figures saved with --json")
    g = ap.add_argument_group("scale")
    g.add_argument("--sizes", type=int, nargs="+", default=None,
                   help="stereo frame counts (default 25 100 400 1600 3200 6400; --quick: 25 100)")
    g.add_argument("--six", action="store_true", help="also 6 cameras x 1000 frames")
    g.add_argument("--timeout", type=float, default=900.0,
                   help="seconds per process before it is killed (default 900)")
    g.add_argument("--opencv-cap", type=float, default=150.0,
                   help="no OpenCV above the first size where it took longer (default 150 s)")
    g.add_argument("--skip", nargs="+", default=[], choices=("api", "cli", "mrcal", "opencv"),
                   help="tools not to run")
    g.add_argument("--threads", type=int, default=1,
                   help="BLAS/OpenMP/OpenCV threads of every tool (default 1)")
    a = ap.parse_args(argv)
    names = list(ALL) if "all" in a.names else a.names
    bad = [n for n in names if n not in NAMES + EXTRA]
    if bad:
        print(f"python -m bench: unknown benchmark {', '.join(bad)} (known: {', '.join(NAMES + EXTRA)}, "
              "all)", file=sys.stderr)
        return 2
    if a.repeats is not None and a.repeats < 1:
        print("python -m bench: --repeats must be at least 1", file=sys.stderr)
        return 2
    if (a.sizes and min(a.sizes) < 3) or a.timeout <= 0 or a.threads < 1:
        print("python -m bench: --sizes must be at least 3 frames, --timeout and --threads "
              "positive", file=sys.stderr)
        return 2
    saved = None
    if a.from_json:
        try:
            saved = json.loads(a.from_json.read_text())
        except (OSError, ValueError) as e:
            print(f"python -m bench: cannot read {a.from_json}: {e}", file=sys.stderr)
            return 2
        names = [n for n in names if n in saved]
    m = saved["machine"] if saved else common.machine()
    sections = {"bench-machine": _header(m)}
    if all(n in EXTRA for n in names):  # their sections carry their own machine line
        del sections["bench-machine"]
    plots = not a.no_plots
    raw = {"machine": m}
    for name in names:
        if name == "caliber":
            from . import caliber as b

            quick = ["stereo_pair"] if a.quick else None
            data = saved[name] if saved else b.run(a.repeats or 5, datasets=quick)
            raw[name] = data
            sections[name] = b.markdown(data, b.plot(data) if plots else None)
        elif name == "opencv":
            from . import opencv_stereo as b

            data = saved[name] if saved else b.run(a.repeats or 7, quick=a.quick)
            raw[name] = data
            sections[name] = b.markdown(data, b.plot(data) if plots else None)
        elif name == "scaling":
            from . import scaling as b

            data = saved[name] if saved else b.run(a.repeats or 3, quick=a.quick)
            raw[name] = data
            sections[name] = b.markdown(data, b.plot(data) if plots else None)
        elif name == "scale":
            from . import scale as b

            if saved:
                data = saved[name]
            else:
                sizes = a.sizes or (b.QUICK if a.quick else b.SIZES)
                data = b.run(sizes, six=a.six, timeout=a.timeout, opencv_cap=a.opencv_cap,
                             repeats=a.repeats or 1, threads=a.threads, skip=a.skip,
                             json_path=a.json or b.OUT, machine=m)
            raw[name] = data
            sections[name] = b.markdown(data, b.plot(data) if plots else None, m)
        elif name == "loocv-timing":
            from . import loocv_bench as b

            if not b.available():
                sections[name] = "## LOOCV timing against one solve\n\nTODO: slrigid.loocv not present."
                continue
            quick = ["stereo_pair"] if a.quick else b.DATASETS
            data = saved[name] if saved else b.run(a.repeats or 3, datasets=quick)
            raw[name] = data
            sections[name] = b.markdown(data)
        elif name in EXTRA:
            from . import handeye as b

            if name == "handeye":
                data = saved[name] if saved else b.run(a.repeats or 50, quick=a.quick)
                sections[name] = b.markdown(data, m)
            else:
                data = saved[name] if saved else b.run_consistency(a.repeats or 50, quick=a.quick)
                sections[name] = b.markdown_consistency(data, m)
            raw[name] = data
    if a.json:
        a.json.write_text(json.dumps(raw, indent=1, default=float))
    for name, text in sections.items():
        if a.no_write:
            print(f"<!-- section:{name} -->\n{text}\n<!-- /section:{name} -->\n")
        else:
            common.write_section(name, text, a.out)
    if not a.no_write:
        print(f"wrote {', '.join(sections)} to {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Shared helpers of the benchmarks: timing, machine description, BENCHMARKS.md sections."""

from __future__ import annotations

import os
import platform
import re
import statistics
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "datasets" / "caliber"
IMG = ROOT / "bench" / "img"
BENCHMARKS = ROOT / "BENCHMARKS.md"


def timed(fn, repeats: int):
    """Run ``fn()`` ``repeats`` times: ``(median wall s, median CPU s, last result, walls)``.

    CPU time is this process's (all threads); on a shared, loaded machine it is the steadier
    figure, wall time is what a user waits.
    """
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        out = fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus), out, walls


def loglog_slope(xs, ys) -> float:
    """Least-squares slope of log(ys) against log(xs)."""
    return float(np.polyfit(np.log(np.asarray(xs, float)), np.log(np.asarray(ys, float)), 1)[0])


def med(xs):
    return statistics.median(xs)


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _mem_gib() -> str:
    try:
        kb = int(re.search(r"MemTotal:\s+(\d+)", Path("/proc/meminfo").read_text()).group(1))
        return f"{kb / 2**20:.0f} GiB"
    except (OSError, AttributeError):
        return "?"


def machine() -> dict:
    import gtsam
    import numpy as np

    try:
        import cv2

        cv = cv2.__version__
    except ImportError:  # pragma: no cover
        cv = "-"
    try:
        load = os.getloadavg()
    except OSError:  # pragma: no cover
        load = (float("nan"),) * 3
    return {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "memory": _mem_gib(),
        "python": platform.python_version(),
        "gtsam": getattr(gtsam, "__version__", "4.3"),
        "numpy": np.__version__,
        "opencv": cv,
        "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS", "default"),
        "load": load,
    }


def machine_line(m: dict | None = None) -> str:
    m = m or machine()
    return (f"{m['cpu']}, {m['cores']} cores, {m['memory']}, Python {m['python']}, gtsam "
            f"{m['gtsam']} wheel (no TBB: single-threaded), numpy {m['numpy']}, OpenCV "
            f"{m['opencv']}; OPENBLAS_NUM_THREADS={m['blas_threads']}; load average at the "
            f"start {m['load'][0]:.1f} (the machine was shared with other jobs)")


def write_section(name: str, text: str, path: Path = BENCHMARKS) -> None:
    """Replace the text between ``<!-- section:NAME -->`` and ``<!-- /section:NAME -->``
    (append the section at the end when absent); other sections are left untouched."""
    path = Path(path)
    doc = path.read_text() if path.exists() else "# Benchmarks\n"
    start, end = f"<!-- section:{name} -->", f"<!-- /section:{name} -->"
    block = f"{start}\n{text.rstrip()}\n{end}"
    if start in doc and end in doc:
        i, j = doc.index(start), doc.index(end) + len(end)
        doc = doc[:i] + block + doc[j:]
    else:
        doc = doc.rstrip() + "\n\n" + block + "\n"
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(doc)
    os.replace(tmp, path)


def savefig(fig, name: str) -> str:
    """Save under bench/img/; returns the path relative to the repository root."""
    IMG.mkdir(parents=True, exist_ok=True)
    p = IMG / name
    fig.savefig(p, dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return str(p.relative_to(ROOT))


def plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as pyplot

    return pyplot

"""The LM loop against GTSAM's own optimizer (issue 16, the LM slope):
``python -m bench.lm_loop [--sizes 400 1600 3200] [--json F]``.

Per size N, a synthetic stereo rig with no hints (``bench.scale.make_case(2, N)``, the data
of ``python -m bench scale``) is calibrated once; then, alternately in the same process,
from the initial values that ``calibrate`` started from and on its graph: GTSAM's
``LevenbergMarquardtOptimizer.optimize()`` and ``slrigid.solve.lm`` (what ``calibrate``
runs), with the same settings (``SolveOptions()``). Prints per N the wall seconds of each,
their iterations and final errors, and the ratio; the log-log slope of each against N.

Why the two differ: GTSAM's optimizer hands each Python factor callback a copy of all the
values (``slrigid/solve/lm.py`` says why), which grows with N per call."""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from .common import loglog_slope


def run_size(n: int, folder: Path) -> dict:
    import gtsam

    import slrigid
    from slrigid.graph.build import to_gtsam_values
    from slrigid.solve.attempt import run_lm
    from slrigid.solve.options import SolveOptions

    from .scale import make_case

    make_case(2, n, folder)
    setup = slrigid.load_setup(folder / "setup.yaml")
    obs = slrigid.load_observations(folder / "observations.json", setup)
    res = slrigid.calibrate(setup, obs)
    o = SolveOptions()
    start = to_gtsam_values(res.problem, res.initial)

    t = time.perf_counter()
    _, ours_iters, ours_err, _, _ = run_lm(res.graph, start, o, o.diagonal_damping)
    ours_s = time.perf_counter() - t

    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(o.max_iterations)
    p.setRelativeErrorTol(o.relative_error_tol)
    p.setAbsoluteErrorTol(o.absolute_error_tol)
    p.setDiagonalDamping(o.diagonal_damping)
    p.setUseFixedLambdaFactor(o.fixed_lambda_factor)
    t = time.perf_counter()
    opt = gtsam.LevenbergMarquardtOptimizer(res.graph, start, p)
    opt.optimize()
    gtsam_s = time.perf_counter() - t
    return {"frames": n, "images": obs.n_observations, "slrigid_lm_s": ours_s,
            "slrigid_iterations": ours_iters, "slrigid_error": ours_err,
            "gtsam_lm_s": gtsam_s, "gtsam_iterations": opt.iterations(),
            "gtsam_error": opt.error(), "ratio": gtsam_s / ours_s}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[400, 1600, 3200])
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            rows.append(run_size(n, Path(tmp) / f"stereo{n}"))
            print(json.dumps(rows[-1]), flush=True)
    print("\n| frames | images | slrigid.solve.lm s (iterations) | GTSAM optimizer s (iterations)"
          " | GTSAM / slrigid | final error slrigid / GTSAM |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['frames']} | {r['images']} | {r['slrigid_lm_s']:.2f} ({r['slrigid_iterations']})"
              f" | {r['gtsam_lm_s']:.2f} ({r['gtsam_iterations']}) | {r['ratio']:.2f} |"
              f" {r['slrigid_error']:.10g} / {r['gtsam_error']:.10g} |")
    if len(rows) > 1:
        ns = [r["frames"] for r in rows]
        print(f"\nlog-log slope against frames: slrigid.solve.lm "
              f"{loglog_slope(ns, [r['slrigid_lm_s'] for r in rows]):.2f}, GTSAM optimizer "
              f"{loglog_slope(ns, [r['gtsam_lm_s'] for r in rows]):.2f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()

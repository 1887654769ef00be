"""Per-image vs per-corner reprojection factors on the same problem (same run, ratio).

Usage: ``python -m bench.per_corner [--repeats N] [--dataset data/stereo_pair]``.
Both graphs hold the same residuals; the per-corner one has one CustomFactor per corner.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from pathlib import Path

import gtsam

import slrigid
from slrigid.factors.reprojection import make_reprojection_factor
from slrigid.graph.build import to_gtsam_values
from slrigid.graph.gauge import analyse_gauge
from slrigid.init.initialize import initial_values, scene_size
from slrigid.model.problem import Problem


def solve(problem, init, per_corner: bool):
    graph = gtsam.NonlinearFactorGraph()
    for spec in problem.specs():
        if per_corner:
            for i in range(len(spec.image_points)):
                s = dataclasses.replace(spec, image_points=spec.image_points[i : i + 1],
                                        target_points=spec.target_points[i : i + 1])
                graph.add(make_reprojection_factor(s))
        else:
            graph.add(make_reprojection_factor(spec))
    from slrigid.graph.build import build_graph

    extra, _ = build_graph(problem, init, analyse_gauge(problem, init, scene_size(problem)))
    for i in range(len(problem.refs), extra.size()):
        graph.add(extra.at(i))
    vals = to_gtsam_values(problem, init)
    t = time.perf_counter()
    opt = gtsam.LevenbergMarquardtOptimizer(graph, vals, gtsam.LevenbergMarquardtParams())
    opt.optimize()
    return time.perf_counter() - t, opt.error(), opt.iterations()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--dataset", default=str(Path(__file__).resolve().parents[1] / "data/stereo_pair"))
    a = ap.parse_args()
    d = Path(a.dataset)
    setup = slrigid.load_setup(d / "setup.yaml")
    obs = slrigid.load_observations(d / "observations.json", setup)
    problem = Problem.build(setup, obs)
    init, _ = initial_values(problem)
    res = {}
    for mode in (False, True):
        runs = [solve(problem, init, mode) for _ in range(a.repeats)]
        res[mode] = (statistics.median(r[0] for r in runs), runs[0][1], runs[0][2])
    print(f"dataset {d.name}: per-image {res[False][0]:.3f} s ({res[False][2]} it, error "
          f"{res[False][1]:.6f}); per-corner {res[True][0]:.3f} s ({res[True][2]} it, error "
          f"{res[True][1]:.6f}); ratio per-corner/per-image {res[True][0] / res[False][0]:.1f}x")


if __name__ == "__main__":
    main()

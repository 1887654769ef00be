"""The structural gauge analysis agrees with the numerical null space of the Hessian:
without pins the Hessian has exactly ``dof`` near-zero eigenvalues; with the pins, none."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import slrigid
from slrigid.graph.build import build_graph, ordering, to_gtsam_values
from slrigid.graph.gauge import analyse_gauge
from slrigid.init.initialize import initial_values, scene_size
from slrigid.model.problem import Problem

DATA = Path(__file__).resolve().parents[1] / "data"
EXPECTED = {"stereo_pair": 0, "spherical_gantry": 4, "two_arm_gantry": 6, "facing_devices": 0,
            "stereo_tablet": 0, "adhoc_cluster": 0, "ladybug": 0}


def small_eigs(problem, graph, vals, L):
    H, _ = graph.linearize(vals).hessian(ordering(problem))
    s = []
    for v in problem.variables:
        s += [1, 1, 1, L, L, L] if v.kind == "pose" else [1.0] * v.dim
    s = np.array(s)
    Hs = H * s[:, None] * s[None, :]
    d = np.sqrt(np.maximum(np.diag(Hs), 1e-300))
    w = np.linalg.eigvalsh(Hs / d[:, None] / d[None, :])
    return int(np.sum(w < 1e-9 * w.max()))


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_gauge_matches_hessian_null_space(name):
    setup = slrigid.load_setup(DATA / name / "setup.yaml")
    obs = slrigid.load_observations(DATA / name / "observations.json", setup)
    problem = Problem.build(setup, obs)
    L = scene_size(problem)
    init, _ = initial_values(problem, L)
    rep = analyse_gauge(problem, init, L)
    assert rep.dof == EXPECTED[name]
    assert sum(len(p["rows"]) for p in rep.pins) == rep.dof
    vals = to_gtsam_values(problem, init)
    free, _ = build_graph(problem, init, None)
    # fixed intrinsics entries are held by unit priors: they are not null directions
    assert small_eigs(problem, free, vals, L) == rep.dof
    pinned, _ = build_graph(problem, init, rep)
    assert small_eigs(problem, pinned, vals, L) == 0


def test_perpendicular_variant_has_fewer_gauges():
    setup = slrigid.load_setup(DATA / "two_arm_gantry" / "setup.yaml").with_variant("perpendicular")
    obs = slrigid.load_observations(DATA / "two_arm_gantry" / "observations.json",
                                    slrigid.load_setup(DATA / "two_arm_gantry" / "setup.yaml"))
    problem = Problem.build(setup, obs)
    init, _ = initial_values(problem)
    rep = analyse_gauge(problem, init, scene_size(problem))
    # arm = identity removes the arm gauge; the world's rotation about/translation along the
    # base axis is now tied to the camera chain, leaving arm2's 2 dof
    assert rep.dof == 2
    assert rep.freedoms[0]["frame"] == "arm2"

"""Every joint type wired through Problem -> gtsam factors: Jacobians of the real graph's
factors equal central differences through ``Values.retract``, at zero and non-zero error."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from slrigid.factors.lens import MODELS
from slrigid.factors.values import insert_value
from slrigid.geometry import make_T, rot_axis_angle
from slrigid.graph.build import BATCH, batches, build_graph, to_gtsam_values
from slrigid.model.problem import Problem
from slrigid.model.setup import (
    Camera,
    CameraInfo,
    Configuration,
    Frame,
    Joint,
    Observation,
    Observations,
    Setup,
    Target,
)


def pose(rng, rot=0.2, t=0.3):
    a = rng.normal(size=3)
    return make_T(rot_axis_angle(a / np.linalg.norm(a), rot * rng.uniform(0.5, 1)), rng.normal(0, t, 3))


def make_problem(rng, model="Cal3DS2"):
    ax = np.array([0.0, 0.0, 1.0])
    frames = (
        Frame("mount", "world", Joint("fixed", pose=pose(rng))),
        Frame("rot", "mount", Joint("revolute", axis=ax, value="measured", offset=0.05, scale="unknown")),
        Frame("link", "rot", Joint("rigid")),
        Frame("slide", "link", Joint("prismatic", axis=np.array([1.0, 0, 0]), value="unknown")),
        Frame("cam", "slide", Joint("rigid")),
        Frame("table", "world", Joint("measured")),
        Frame("turn", "table", Joint("revolute", axis=np.array([0, 1.0, 0]), value="measured",
                                      sigma=np.radians(0.1))),
        Frame("spin", "turn", Joint("revolute", axis=np.array([0, 0, 1.0]), value="unknown")),
        Frame("board", "spin", Joint("casual")),
    )
    setup = Setup("all_joints", "m", frames, (Camera("cam", "cam", (640, 480), model, ("s",)),),
                  (Target("board", "board"),))
    P = np.column_stack([rng.uniform(-0.2, 0.2, 12), rng.uniform(-0.2, 0.2, 12), np.zeros(12)])
    cfgs = []
    for i in range(3):
        meas = {"rot": 0.3 * i, "table": pose(rng), "turn": -0.2 * i}
        ob = Observation("cam", "board", rng.uniform(100, 500, (12, 2)), P.copy())
        cfgs.append(Configuration(f"c{i}", meas, (ob,)))
    obs = Observations({"cam": CameraInfo((640, 480))}, tuple(cfgs))
    return Problem.build(setup, obs)


def random_values(problem, rng):
    vals = {}
    for v in problem.variables:
        if v.kind == "pose":
            vals[v.key] = pose(rng)
        elif v.role == "intrinsics":
            p = np.zeros(v.dim)
            p[:5] = [600, 610, 0, 320, 240]
            p[5:] = rng.normal(0, 0.01, v.dim - 5)
            vals[v.key] = p
        else:
            vals[v.key] = float(rng.uniform(0.5, 1.2))
    return vals


@pytest.mark.parametrize("model", sorted(MODELS))
@pytest.mark.parametrize("exact", [True, False])
def test_graph_jacobians_every_joint_type(model, exact):
    rng = np.random.default_rng(4)
    problem = make_problem(rng, model)
    roles = {v.role for v in problem.variables}
    assert roles == {"rigid", "casual", "value", "scale", "intrinsics"}
    vals = random_values(problem, rng)
    specs = problem.specs()
    from slrigid.factors.reprojection import reprojection_residual

    # move the target points in front of the camera, then optionally make the error zero
    for spec in specs:
        from slrigid.factors.chain import evaluate_chain

        T, _ = evaluate_chain(spec.terms, vals, want_jac=False)
        Ti = np.linalg.inv(T)
        pc = np.column_stack([spec.target_points[:, :2], np.full(len(spec.target_points), 1.5)])
        spec.target_points[:] = pc @ Ti[:3, :3].T + Ti[:3, 3]
        if exact:
            e, _ = reprojection_residual(spec, {k: vals[k] for k in spec.keys}, want_jac=False)
            spec.image_points[:] = spec.image_points + e.reshape(-1, 2)
    graph, _ = build_graph(problem, vals, None)
    n_rep = len(batches(specs, BATCH))  # the reprojection factors come first
    gv = to_gtsam_values(problem, vals)
    checked = set()
    for i in range(graph.size()):
        f = graph.at(i)
        keys = list(f.keys())
        A, b = f.linearize(gv).jacobian()
        if exact and i < n_rep:
            assert np.max(np.abs(b)) < 1e-9
        col = 0
        for k in keys:
            v = problem.var_by_key(k)
            dim = v.dim
            Jn = np.zeros((len(b), dim))
            for d in range(dim):
                delta = np.zeros(dim)
                h = 1e-6 if v.role != "intrinsics" else 1e-6 * max(1.0, abs(vals[k][d]))
                delta[d] = h
                out = []
                for s in (1, -1):
                    vv = gtsam.Values()
                    for kk in problem.kinds:
                        if kk == k:
                            if v.kind == "pose":
                                x = vals[kk] @ gtsam.Pose3.Expmap(s * delta).matrix()
                            elif v.kind == "scalar":
                                x = vals[kk] + s * h
                            else:
                                x = vals[kk] + s * delta
                        else:
                            x = vals[kk]
                        insert_value(vv, kk, problem.kinds[kk], x)
                    out.append(f.whitenedError(vv))
                Jn[:, d] = (out[0] - out[1]) / (2 * h)
            Ja = A[:, col : col + dim]
            if v.role == "intrinsics" and i < n_rep:  # fixed entries: held, zero columns
                fixed = [j for j, n in enumerate(problem.setup.cameras[0].param_names)
                         if n in problem.setup.cameras[0].fix]
                assert np.all(Ja[:, fixed] == 0)
                Jn[:, fixed] = 0
            scale = max(np.abs(Jn).max(), 1e-9)
            assert np.max(np.abs(Ja - Jn)) / scale < 1e-6, (i, v.label(problem))
            col += dim
            checked.add(k)
    assert checked == set(problem.kinds)  # every variable's Jacobian was checked

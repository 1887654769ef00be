"""Noiseless synthetic rigs: from initial values perturbed by 3 deg and 5 % of the scene
size, the solve recovers the truth (rotations < 1e-6 rad, intrinsics relative 1e-7).

The gauge pins are centred at the truth (``gauge_at``), so every variable, gauge
directions included, must land on the truth.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import slrigid
from slrigid.driver import calibrate
from slrigid.model.problem import Problem
from slrigid.sim.synth import RIGS, write_rig
from slrigid.sim.truth import perturb, values_from_truth


def rot_err(A, B):
    R = A[:3, :3].T @ B[:3, :3]
    return float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


@pytest.fixture(scope="module")
def rig_dirs(tmp_path_factory):
    base = tmp_path_factory.mktemp("rigs")
    return {name: write_rig(name, base / name, seed=1, noise_px=0.0) for name in RIGS}


@pytest.mark.parametrize("name", RIGS)
def test_noiseless_truth_recovered(rig_dirs, name):
    d = rig_dirs[name]
    setup = slrigid.load_setup(d / "setup.yaml")
    obs = slrigid.load_observations(d / "observations.json", setup)
    truth = json.loads((d / "truth.json").read_text())
    problem = Problem.build(setup, obs)
    tv = values_from_truth(problem, truth)
    L = float(truth["scene_size"])
    init = perturb(problem, tv, np.random.default_rng(7), rot_deg=3.0, trans=0.05 * L)
    res = calibrate(setup, obs, initial=init, gauge_at=tv)
    assert res.solver["termination"] == "converged"
    assert res.residuals["all"]["rms_px_per_coordinate"] < 1e-6
    for v in problem.variables:
        got, want = res.values[v.key], tv[v.key]
        if v.kind == "pose":
            assert rot_err(got, want) < 1e-6, v.label(problem)
            assert np.linalg.norm(got[:3, 3] - want[:3, 3]) < 1e-6 * L, v.label(problem)
        elif v.role == "intrinsics":
            np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-9, err_msg=v.label(problem))
        else:
            assert abs(got - want) < 1e-7, v.label(problem)

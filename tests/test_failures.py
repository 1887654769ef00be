"""Failed solves exit 1 with the reason and the last state, never a success-looking file.

Cases: LM not converged (iteration cap), non-finite values in the graph, a diverged
(mirrored) solution with corners behind the camera, and a local minimum (recognised by the
residual test of slrigid.solve.verdicts without the truth; recovered by a restart, or exit 1
when the restarts fail too).
"""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

import slrigid.driver
from slrigid.cli import main
from slrigid.driver import calibrate
from slrigid.errors import SolveError
from slrigid.geometry import make_T
from slrigid.io.readers import observations_from_dict, setup_from_dict
from slrigid.model.problem import Problem
from slrigid.sim.synth import make_rig
from slrigid.sim.truth import perturb, values_from_truth
from slrigid.solve import verdicts as degeneracy
from slrigid.solve.options import SolveOptions

DATA = Path(__file__).resolve().parents[1] / "data"


@pytest.fixture(scope="module")
def stereo():
    rig = make_rig("stereo_pair", seed=0, noise_px=0.1)
    s = setup_from_dict(rig["setup"])
    o = observations_from_dict(rig["observations"], s)
    p = Problem.build(s, o)
    return rig, s, o, p, values_from_truth(p, rig["truth"])


def test_not_converged_exit_1_with_last_state(tmp_path, capsys):
    src = DATA / "spherical_gantry"
    code = main(["calibrate", str(src / "setup.yaml"), str(src / "observations.json"),
                 "-o", str(tmp_path / "out"), "--max-iterations", "1"])
    err = capsys.readouterr().err
    assert code == 1, err
    assert err.startswith("slrigid: solve failed: LM did not converge"), err
    assert "last state:" in err and "RMS" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out" / "calibration.json").exists()
    assert not list((tmp_path / "out").glob("*.tmp")) if (tmp_path / "out").exists() else True


def test_nan_in_the_graph_is_a_solve_error(stereo):
    rig, s, o, p, tv = stereo
    init = dict(tv)
    v = next(v for v in p.variables if v.role == "casual")
    T = init[v.key].copy()
    T[0, 3] = np.nan
    init[v.key] = T
    with pytest.raises(SolveError, match="non-finite") as info:
        calibrate(s, o, initial=init)
    assert "NaN in the graph" in str(info.value) and "casual board@c00" in str(info.value)
    assert "last state" in str(info.value)


def test_runaway_distance_is_diverged(stereo):
    rig, s, o, p, tv = stereo
    res = calibrate(s, o, initial=tv)
    L = rig["truth"]["scene_size"]
    assert degeneracy.hard_failure(res, "converged", L) is None
    v = p.var("casual", "board", 2)
    far = dict(res.values)
    T = far[v.key].copy()
    T[:3, 3] *= 1000.0
    far[v.key] = T
    res.values = far
    assert "ran away" in degeneracy.hard_failure(res, "converged", L)


def _single_camera(rig):
    setup = copy.deepcopy(rig["setup"])
    setup["cameras"] = [c for c in setup["cameras"] if c["name"] == "camera1"]
    setup["frames"] = [f for f in setup["frames"] if f["name"] != "camera2"]
    obs = copy.deepcopy(rig["observations"])
    del obs["cameras"]["camera2"]
    for cfg in obs["configurations"]:
        cfg["observations"] = [ob for ob in cfg["observations"] if ob["camera"] == "camera1"]
    s = setup_from_dict(setup)
    o = observations_from_dict(obs, s)
    return s, o


def test_mirrored_solution_is_diverged(stereo):
    """Boards mirrored through the camera centre project exactly like the truth, with every
    corner behind the camera: LM stops at once; that end point is refused (exit 1) without
    restarts, and recovered by the restart from the corners alone."""
    rig = stereo[0]
    s, o = _single_camera(rig)
    p = Problem.build(s, o)
    tv = values_from_truth(p, rig["truth"])
    flip = np.diag([-1.0, -1.0, 1.0])  # 180 deg about the board normal
    init = dict(tv)
    for v in p.variables:
        if v.role == "casual":
            T = tv[v.key]
            init[v.key] = make_T(T[:3, :3] @ flip, -T[:3, 3])
    with pytest.raises(SolveError, match="behind their camera") as info:
        calibrate(s, o, initial=init, options=SolveOptions(restart=False))
    assert "last state:" in str(info.value)
    res = calibrate(s, o, initial=init)
    ref = calibrate(s, o, initial=tv)
    assert res.solver["final_error"] == pytest.approx(ref.solver["final_error"], rel=1e-6)
    assert any("restarted" in n and "behind" in n for n in res.notes), res.notes


def _local_minimum_start(stereo):
    rig, s, o, p, tv = stereo
    L = rig["truth"]["scene_size"]
    # seed 8: with the default LM (Marquardt diagonal damping, Nielsen's lambda update)
    # this start ends in a local minimum (~22x the optimum); seed 0 did with the old one
    return perturb(p, tv, np.random.default_rng(8), rot_deg=10, trans=0.2 * L)


def test_local_minimum_recognised_without_the_truth(stereo):
    """From this start LM converges to a local minimum (error ~20x the optimum); the
    residual test flags it from the residuals alone."""
    rig, s, o, p, tv = stereo
    ref = calibrate(s, o, initial=tv)
    assert degeneracy.residual_test(ref) is None
    res = calibrate(s, o, initial=_local_minimum_start(stereo), options=SolveOptions(restart=False))
    assert res.solver["termination"] == "converged"
    assert res.solver["final_error"] > 5 * ref.solver["final_error"]
    assert res.suspect and "noise floor" in res.suspect
    assert any(w.startswith("local minimum suspected") for w in res.warnings)


def test_local_minimum_recovered_by_restart(stereo):
    rig, s, o, p, tv = stereo
    ref = calibrate(s, o, initial=tv)
    res = calibrate(s, o, initial=_local_minimum_start(stereo))
    assert res.solver["final_error"] == pytest.approx(ref.solver["final_error"], rel=1e-6)
    assert any("restarted" in n for n in res.notes)
    assert res.suspect is None


def test_local_minimum_exit_1_when_restarts_fail(stereo, monkeypatch, tmp_path):
    """Restarts that fail leave the local minimum refused with its reason (exit 1)."""
    rig, s, o, p, tv = stereo

    first_attempt = slrigid.driver._attempt
    calls = []

    def restarts_fail(*args, **kwargs):  # the first attempt as it is, every restart fails
        calls.append(args)
        if len(calls) > 1:
            raise SolveError("restart failed (test)")
        return first_attempt(*args, **kwargs)

    monkeypatch.setattr(slrigid.driver, "_attempt", restarts_fail)
    with pytest.raises(SolveError, match="local minimum suspected") as info:
        calibrate(s, o, initial=_local_minimum_start(stereo))
    assert len(calls) > 1  # the restarts ran
    assert "restart failed (test)" in str(info.value) and "last state" in str(info.value)
    assert json.dumps(info.value.state["solver"])  # the last state travels with the error


# --------------------------------------------------------------------------- memory limits
def test_memory_estimate_refuses_a_huge_count_without_allocating():
    """10^9 corners and 6 x 10^6 parameters: refused from the counts alone."""
    from slrigid.model import limits

    counts = {"n_points": 10**9, "jacobian_entries": 2 * 10**9 * 19, "n_parameters": 6 * 10**6,
              "global_dim": 30, "local_dims": [6] * 10**6}
    need = limits.estimate_bytes(dense_limit=4000, **counts)
    assert need > 300 * 2**30
    with pytest.raises(limits.MemoryLimitError, match=r"would need about \d+\.\d GiB") as info:
        limits.check_memory(counts=counts, limit=64 * 2**30)
    assert "1000000000 corners" in str(info.value) and limits.ENV in str(info.value)
    assert limits.check_memory(counts=counts, limit=10**15) == need


def test_memory_limit_env_var_and_cli_exit_2(tmp_path, capsys, monkeypatch):
    from slrigid.model import limits

    src = DATA / "stereo_pair"
    monkeypatch.setenv(limits.ENV, "100M")
    code = main(["calibrate", str(src / "setup.yaml"), str(src / "observations.json"),
                 "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "observations.json" in err and "of memory" in err and "SLRIGID_MEMORY_LIMIT=100M" in err
    assert not (tmp_path / "out" / "calibration.json").exists()
    monkeypatch.setenv(limits.ENV, "lots")
    code = main(["calibrate", str(src / "setup.yaml"), str(src / "observations.json"),
                 "-o", str(tmp_path / "out2")])
    assert code == 2 and "expected a number of bytes" in capsys.readouterr().err
    monkeypatch.setenv(limits.ENV, "off")
    assert limits.check_memory(counts={"n_points": 10**12, "jacobian_entries": 10**13,
                                       "n_parameters": 10, "global_dim": 10}) > 0


def test_memory_check_reads_meminfo_only_when_free_memory_is_short(monkeypatch):
    """A solve that fits in half the free memory (sysconf) is accepted without reading
    /proc/meminfo; otherwise MemAvailable decides, and refuses what does not fit."""
    from slrigid.model import limits

    monkeypatch.delenv(limits.ENV, raising=False)
    counts = {"n_points": 1000, "jacobian_entries": 10**5, "n_parameters": 50, "global_dim": 20}
    need = limits.estimate_bytes(**counts)
    read = []
    monkeypatch.setattr(limits, "available_bytes", lambda: read.append(1) or 10 * need)
    monkeypatch.setattr(limits, "_free_bytes", lambda: 4 * need)
    assert limits.check_memory(counts=counts) == need and not read
    monkeypatch.setattr(limits, "_free_bytes", lambda: need)  # short: MemAvailable decides
    assert limits.check_memory(counts=counts) == need and read
    monkeypatch.setattr(limits, "available_bytes", lambda: need // 2)
    with pytest.raises(limits.MemoryLimitError, match="the memory available"):
        limits.check_memory(counts=counts)


def test_memory_estimate_matches_the_problem_counts(stereo):
    from slrigid.model import limits

    rig, s, o, p, tv = stereo
    c = limits.problem_counts(p)
    assert c["n_points"] == o.n_points
    specs = p.specs()
    dims = {v.key: v.dim for v in p.variables}
    assert c["jacobian_entries"] == sum(2 * len(sp.image_points) * (sum(dims[k] for k in sp.keys) + 1)
                                        for sp in specs)
    assert c["global_dim"] + sum(c["local_dims"]) == c["n_parameters"]


def test_input_file_beyond_memory_refused_before_reading(tmp_path, capsys, monkeypatch):
    from slrigid.model import limits

    src = DATA / "stereo_pair"
    monkeypatch.setenv(limits.ENV, "1G")  # reading 6 x a 600 MB file does not fit
    big = tmp_path / "observations.json"
    with open(big, "wb") as fh:  # a sparse 600 MB file: nothing is written or read
        fh.truncate(600 * 10**6)
    code = main(["calibrate", str(src / "setup.yaml"), str(big), "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2, err
    assert str(big) in err and "refusing before reading it" in err and "GiB" in err


def test_nearby_minima_of_a_wrong_model_keep_the_lower():
    """A model that does not fit (gantry axes held perpendicular, truth at 92 deg; seed 5)
    has two minima 0.06 % apart: the start at the truth ends in the higher, the restart
    from the corners in the lower, both far above the noise floor. Not a bad start: the
    lower is kept, with a warning that says so."""
    from bench.loocv import gantry_axes_at

    s, o, truth = gantry_axes_at("spherical_gantry", 5, 0.5, 2.0)
    init = values_from_truth(Problem.build(s.with_variant("perpendicular"), o), truth)
    opts = SolveOptions(max_iterations=1000)
    first = calibrate(s, o, "perpendicular", initial=init,
                      options=dataclasses.replace(opts, restart=False))
    res = calibrate(s, o, "perpendicular", initial=init, options=opts)
    assert first.suspect and res.solver["final_error"] < first.solver["final_error"] * (1 - 1e-4)
    assert any("nearly equal error" in w for w in res.warnings), res.warnings
    assert any("restarted" in n for n in res.notes)


def test_has_hints_counts_intrinsics_and_poses(stereo):
    """A file with intrinsics hints only still has hints (so `auto` differs from `corners`
    and the corners restart is a second, independent start)."""
    _, s, o, _, _ = stereo
    no_poses = dataclasses.replace(o, configurations=tuple(
        dataclasses.replace(c, observations=tuple(dataclasses.replace(ob, initial_pose=None)
                                                  for ob in c.observations))
        for c in o.configurations))
    bare = dataclasses.replace(no_poses, cameras={n: dataclasses.replace(c, initial=None)
                                                  for n, c in o.cameras.items()})
    assert slrigid.driver._has_hints(o) and slrigid.driver._has_hints(no_poses)
    assert not slrigid.driver._has_hints(bare)

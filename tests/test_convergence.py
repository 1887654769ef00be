"""Convergence from randomly perturbed initial values on the seven synthetic rigs.

Every pose variable is turned by 10 deg about a random axis and moved by 20 % of the scene
size in a random direction, focal lengths by 5 %, principal points by 5 px, joint values by
10 deg (``slrigid.truth.perturb`` at the largest size the acceptance names). A run reaches
the global optimum when its final error equals, within 1e-6 relative, that of the solve
started at the truth (the truth is used only for this verdict). Runs that do not reach it
must exit 1 (SolveError); the local-minimum test and the restarts of slrigid.degeneracy
decide without the truth. Perturbation seeds are 1000 + k, disjoint from those used while
developing the checks.

The slow test runs 15 seeds per rig (105 solves, two worker processes); the default run a
light version on two rigs.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from bench.guard import heavy_tailed
from slrigid.driver import calibrate
from slrigid.errors import SlrigidError, SolveError
from slrigid.io.readers import observations_from_dict, setup_from_dict
from slrigid.model.problem import Problem
from slrigid.sim.synth import RIGS, make_rig
from slrigid.sim.truth import perturb, values_from_truth

ROT_DEG, TRANS_FRAC = 10.0, 0.2


def run_rig(name: str, seeds) -> list[tuple]:
    """(seed, outcome, detail) per seed: outcome 'optimum', 'exit1' or 'WRONG' / 'OTHER'."""
    rig = make_rig(name, seed=0, noise_px=0.1)
    s = setup_from_dict(rig["setup"])
    o = observations_from_dict(rig["observations"], s)
    p = Problem.build(s, o)
    tv = values_from_truth(p, rig["truth"])
    E = calibrate(s, o, initial=tv).solver["final_error"]
    L = rig["truth"]["scene_size"]
    out = []
    for seed in seeds:
        init = perturb(p, tv, np.random.default_rng(seed), rot_deg=ROT_DEG, trans=TRANS_FRAC * L)
        try:
            r = calibrate(s, o, initial=init)
        except SolveError as e:
            out.append((seed, "exit1", str(e)[:200]))
            continue
        except SlrigidError as e:  # an input error from a valid rig: wrong exit code
            out.append((seed, "OTHER", f"{type(e).__name__}: {str(e)[:200]}"))
            continue
        e = r.solver["final_error"]
        restarted = any("restarted" in n for n in r.notes)
        if abs(e - E) <= 1e-6 * E:
            out.append((seed, "optimum", "restarted" if restarted else "direct"))
        else:
            out.append((seed, "WRONG", f"final error {e:.6g} against {E:.6g}"))
    return out


def _summary(results: dict) -> str:
    lines = []
    for name, rows in results.items():
        n_opt = sum(r[1] == "optimum" for r in rows)
        n_dir = sum(r[1] == "optimum" and r[2] == "direct" for r in rows)
        lines.append(f"{name}: {n_opt}/{len(rows)} optimum ({n_dir} without restart); "
                     + "; ".join(f"seed {r[0]} {r[1]} {r[2]}" for r in rows if r[1] != "optimum"))
    return "\n".join(lines)


def _check(results: dict, min_rate: float) -> None:
    rows = [r for rs in results.values() for r in rs]
    summary = _summary(results)
    print(summary)
    assert not [r for r in rows if r[1] in ("WRONG", "OTHER")], summary  # failures exit 1
    rate = sum(r[1] == "optimum" for r in rows) / len(rows)
    assert rate >= min_rate, summary


@pytest.mark.parametrize("name", ["facing_devices", "two_arm_gantry"])
def test_convergence_light(name):
    _check({name: run_rig(name, range(1000, 1003))}, 1.0)


@pytest.mark.slow
def test_convergence_all_rigs_perturbed():
    """>= 99 % of 105 perturbed starts (15 per rig) reach the global optimum; the rest exit 1."""
    seeds = range(1000, 1015)
    with ProcessPoolExecutor(max_workers=2) as pool:
        futures = {name: pool.submit(run_rig, name, seeds) for name in RIGS}
        results = {name: f.result() for name, f in futures.items()}
    _check(results, 0.99)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_heavy_tail_is_solved_in_one_attempt(shared_dir, seed, monkeypatch):
    """A heavy tail trips the residual excess but shows no local-minimum pattern (every view
    fits its corners alone no better than the rig does): one LM attempt, the same optimum
    as a solve without restarts, and a warning that says heavy tail, not local minimum."""
    import dataclasses

    import slrigid.driver as driver
    from slrigid.solve import verdicts
    from slrigid.solve.options import SolveOptions

    s, o = heavy_tailed(seed, root=shared_dir)
    calls = []
    real_judge = driver.judge
    monkeypatch.setattr(driver, "judge", lambda *a, **k: calls.append(1) or real_judge(*a, **k))
    r = calibrate(s, o)
    assert len(calls) == 1, r.notes
    assert verdicts.residual_test(r) is not None  # the excess is there ...
    assert r.suspect is None  # ... but no suspicion
    assert any("heavy tail or outliers, not a local minimum" in w for w in r.warnings)
    one = calibrate(s, o, options=dataclasses.replace(SolveOptions(), restart=False))
    assert abs(r.solver["final_error"] - one.solver["final_error"]) <= 1e-12 * one.solver[
        "final_error"]

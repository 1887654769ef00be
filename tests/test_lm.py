"""solve.lm: the Python-stepped Levenberg-Marquardt against GTSAM's own optimizer (its
reference twin), and the property it exists for: every factor callback sees a Values
made in Python, not a per-call copy of all variables."""

from pathlib import Path

import gtsam
import numpy as np
import pytest

import slrigid
from slrigid.graph.build import to_gtsam_values
from slrigid.solve.lm import hessian_diagonal, levenberg_marquardt
from slrigid.solve.options import SolveOptions

DATA = Path(__file__).resolve().parents[1] / "data"


def _solved(rig: str):
    setup = slrigid.load_setup(DATA / rig / "setup.yaml")
    obs = slrigid.load_observations(DATA / rig / "observations.json", setup)
    return slrigid.calibrate(setup, obs)


@pytest.fixture(scope="module")
def stereo():
    return _solved("stereo_pair")


@pytest.fixture(scope="module")
def gantry():
    return _solved("spherical_gantry")


def _perturbed(result, scale: float, seed: int):
    """The optimum moved by a random tangent step of ``scale`` (per coordinate, in each
    variable's own units): a start LM must work from."""
    vals = to_gtsam_values(result.problem, result.values)
    rng = np.random.default_rng(seed)
    delta = gtsam.VectorValues()
    for key, d in vals.dims().items():
        delta.insert(key, scale * rng.standard_normal(d))
    return vals.retract(delta) if scale > 0 else vals


def _gtsam_lm(graph, vals, *, max_iterations=100, diagonal=True, fixed=False):
    p = gtsam.LevenbergMarquardtParams()
    o = SolveOptions()
    p.setMaxIterations(max_iterations)
    p.setRelativeErrorTol(o.relative_error_tol)
    p.setAbsoluteErrorTol(o.absolute_error_tol)
    p.setDiagonalDamping(diagonal)
    p.setUseFixedLambdaFactor(fixed)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, vals, p)
    out = opt.optimize()
    return out, opt.iterations(), opt.error(), opt.lambda_()


def _ours(graph, vals, *, max_iterations=100, diagonal=True, fixed=False):
    o = SolveOptions()
    return levenberg_marquardt(graph, vals, max_iterations=max_iterations,
                               relative_error_tol=o.relative_error_tol,
                               absolute_error_tol=o.absolute_error_tol,
                               diagonal_damping=diagonal, fixed_lambda_factor=fixed)


@pytest.mark.parametrize("diagonal,fixed", [(True, False), (False, False), (True, True)])
@pytest.mark.parametrize("scale", [0.0, 1e-3, 3e-2])
def test_same_path_as_gtsam_optimizer(stereo, gantry, diagonal, fixed, scale):
    """From the same start, the same accepted steps: equal iteration counts and final
    error to rounding, on two rigs, every damping rule, near and far starts; with
    Marquardt damping the same lambda too. (With identity damping GTSAM 4.3 solves
    through its in-place multifrontal solver and its lambda path differs from this loop's,
    measured on the stereo pair: final lambda 4.1e-8 there, 6.4e-8 here, while the
    iterations and the error agree.)"""
    for result in (stereo, gantry):
        start = _perturbed(result, scale, seed=3)
        ref_vals, ref_iters, ref_err, ref_lam = _gtsam_lm(result.graph, start,
                                                          diagonal=diagonal, fixed=fixed)
        run = _ours(result.graph, start, diagonal=diagonal, fixed=fixed)
        assert run.iterations == ref_iters
        assert run.error == pytest.approx(ref_err, rel=1e-9, abs=1e-12)
        if diagonal:
            assert run.lambda_ == pytest.approx(ref_lam, rel=1e-6)
        assert run.termination in ("converged", "max_iterations", "lambda_upper_bound")
        delta = ref_vals.localCoordinates(run.values)
        assert max(np.max(np.abs(delta.at(k))) for k in ref_vals.keys()) < 1e-6


def test_rejected_steps_raise_the_damping(gantry):
    """A far start makes LM reject steps (lambda rises) and still agree with GTSAM."""
    start = _perturbed(gantry, 0.2, seed=11)
    _, ref_iters, ref_err, ref_lam = _gtsam_lm(gantry.graph, start)
    run = _ours(gantry.graph, start)
    assert run.iterations == ref_iters
    assert run.error == pytest.approx(ref_err, rel=1e-8)
    assert run.lambda_ == pytest.approx(ref_lam, rel=1e-6)


def test_max_iterations_is_reported(stereo):
    start = _perturbed(stereo, 3e-2, seed=5)
    _, ref_iters, ref_err, _ = _gtsam_lm(stereo.graph, start, max_iterations=2)
    run = _ours(stereo.graph, start, max_iterations=2)
    assert run.iterations == ref_iters == 2
    assert run.termination == "max_iterations"
    assert run.error == pytest.approx(ref_err, rel=1e-9)


def test_hessian_diagonal_matches_the_dense_hessian(stereo):
    """The per-key diag(J^T J) equals the diagonal of the dense information matrix."""
    vals = to_gtsam_values(stereo.problem, stereo.values)
    linear = stereo.graph.linearize(vals)
    dims = {int(k): int(d) for k, d in vals.dims().items()}
    diag = hessian_diagonal(linear, dims)
    ordering = gtsam.Ordering()
    for key in sorted(dims):
        ordering.push_back(key)
    H, _ = linear.hessian(ordering)
    expected = np.diag(H)
    got = np.concatenate([diag[k] for k in sorted(dims)])
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12 * np.max(expected))


def test_callbacks_see_python_held_values(stereo):
    """Each callback gets a Values the loop made, not a per-call copy: the number of
    distinct Values objects seen is at most one per linearisation or trial step, far
    fewer than the callback calls (GTSAM's own loop hands each call a fresh copy)."""
    seen: list = []  # references kept, so that no two copies can share an id
    calls = [0]

    def probe(this, values, H):
        seen.append(values)
        calls[0] += 1
        if H is not None:
            H[0] = np.zeros((1, 6))
        return np.zeros(1)

    graph = gtsam.NonlinearFactorGraph(stereo.graph)
    key = next(v.key for v in stereo.problem.variables if v.kind == "pose")
    for _ in range(5):
        graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(1), [key], probe))
    start = _perturbed(stereo, 1e-3, seed=2)
    run = _ours(graph, start)
    distinct = len({id(v) for v in seen})
    assert calls[0] >= 5 * (run.iterations + 1)
    assert distinct <= 2 * run.iterations + 2 < calls[0]

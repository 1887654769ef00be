"""Graph layer: the GTSAM factor graph of a problem (reprojection factors, holds, encoder
priors, gauge pins) and its values."""

from __future__ import annotations

from ..factors.priors import make_pin_factor
from ..factors.reprojection import make_batch_factor
from ..factors.robust import Loss, make_robust_reprojection_factor
from ..factors.values import insert_value, read_value
from ..model.problem import Problem
from .gauge import GaugeReport, add_pins

BATCH = 4  # images per reprojection factor (1, 4, 8, 16 compared: BENCHMARKS.md speed notes)


def batches(specs: list, size: int) -> list[list]:
    """``specs`` in groups of up to ``size`` images of one camera (the same intrinsics key,
    lens model and free mask), in their order: each group becomes one vectorised factor
    (``factors.reprojection.make_batch_factor``)."""
    groups: dict = {}
    for sp in specs:
        groups.setdefault((sp.calib_key, sp.model.name, sp.free_mask.tobytes()), []).append(sp)
    return [g[i:i + size] for g in groups.values() for i in range(0, len(g), size)]


def build_graph(problem: Problem, init: dict, gauge: GaugeReport | None, pin_at: dict | None = None,
                loss: Loss | None = None, pixel_sigma: float = 1.0):
    """The factor graph: reprojection factors, fixed-intrinsics holds, encoder priors, robot
    pose priors, pins.

    ``pixel_sigma`` [px] scales the noise of every factor but the encoder priors (whose sigmas
    are the encoders' own): the reprojection factors, the holds and the gauge pins. The solve
    uses 1 (its cost in px^2); the uncertainty's Marginals graph with encoder priors passes
    the estimated corner noise, which is the graph of the solve with its covariance scaled by
    sigma^2 where there are no encoder priors. A robust ``loss`` needs ``pixel_sigma`` 1."""
    import gtsam

    graph = gtsam.NonlinearFactorGraph()
    specs = problem.specs()
    if loss is None:
        for batch in batches(specs, BATCH):
            graph.add(make_batch_factor(batch, sigma=pixel_sigma))
    else:
        if pixel_sigma != 1.0:
            raise ValueError("a robust loss is defined on 1 px corner noise")
        for spec in specs:
            graph.add(make_robust_reprojection_factor(spec, loss))
    # hold fixed intrinsics entries exactly: their Jacobian columns are zero, so a unit
    # prior at the initial value gives them a zero step and no coupling.
    for group, cams in problem.setup.groups().items():
        cam = cams[0]
        key = problem.key("intrinsics", group)
        rows = [i for i, n in enumerate(cam.param_names) if n in cam.fix]
        if rows:
            graph.add(make_pin_factor(key, problem.kind(key), init[key], rows, pixel_sigma))
    # encoder noise: measured joint values with sigma become variables with a prior
    for v in problem.variables:
        if v.role != "value":
            continue
        j = problem.setup.frame(v.name).joint
        if j.value == "measured" and j.sigma is not None:
            q = float(problem.obs.configurations[v.config_index].measured[v.name])
            graph.add(make_pin_factor(v.key, "scalar", q, [0], j.sigma))
    # robot noise: noisy measured poses are variables with a Pose3 prior at the measured value
    for v in problem.variables:
        if v.role == "measured":
            graph.add(pose_prior(problem, v))
    if gauge is not None:
        add_pins(graph, gauge, init if pin_at is None else pin_at, scale=pixel_sigma)
    return graph, specs


def pose_prior_sigmas(problem: Problem, v) -> list[float]:
    """The sigmas of a noisy measured pose's prior, in GTSAM's Pose3 tangent order:
    rotation [rad] x 3, then translation [length] x 3."""
    j = problem.setup.frame(v.name).joint
    assert j.sigma_rotation is not None and j.sigma_translation is not None  # Problem.build
    return [j.sigma_rotation] * 3 + [j.sigma_translation] * 3


def pose_prior(problem: Problem, v):
    """The prior of a noisy measured pose (variable role ``measured``) at the measured value
    ``Log(M^-1 X)`` with :func:`pose_prior_sigmas`."""
    M = problem.obs.configurations[v.config_index].measured[v.name]
    return make_pin_factor(v.key, "pose", M, list(range(6)), pose_prior_sigmas(problem, v))


def to_gtsam_values(problem: Problem, init: dict):
    import gtsam

    vals = gtsam.Values()
    for v in problem.variables:
        insert_value(vals, v.key, v.kind, init[v.key])
    return vals


def from_gtsam_values(problem: Problem, vals) -> dict:
    return {v.key: read_value(vals, v.key, v.kind) for v in problem.variables}


def ordering(problem: Problem):
    """The variables in ``problem.variables`` order, as a ``gtsam.Ordering``."""
    import gtsam

    o = gtsam.Ordering()
    for v in problem.variables:
        o.push_back(v.key)
    return o

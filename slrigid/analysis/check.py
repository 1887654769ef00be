"""analysis layer: the ``slrigid check`` report, what the data can and cannot determine.

Three kinds of unknown:

- **determined**: every variable outside the two sets below;
- **gauge freedoms**: motions of the whole solution that change no prediction (the choice of
  world frame, a joint's zero, ...), found from the tree's structure by
  :func:`slrigid.gauge.analyse_gauge` and fixed by pinning the named coordinates;
- **undetermined**: directions the data leave free beyond the gauge, from the numerical rank
  of the Jacobian at the initial point (gauge pinned). The null space of the scaled
  Gauss-Newton Hessian is split per variable and said in words ("rotation of `camera2` about
  [0, 0, 1] in `world` coordinates", "intrinsics of `camera1`: fx, fy"). When no initial point
  can be computed at all (an edge no observation reaches), that is reported instead.

``calibrate`` refuses an undetermined problem with the same words (exit 2).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError, UndeterminedError
from ..graph.build import build_graph, to_gtsam_values
from ..graph.gauge import analyse_gauge
from ..graph.rank import Direction, compress, describe_null_space, null_space, static_joints, who
from ..init.initialize import initial_values, scene_size
from ..io.readers import check_consistency
from ..model.limits import MAX_DENSE
from ..model.problem import Problem
from ..model.setup import Observations, Setup


@dataclass
class CheckReport:
    setup: str
    variant: str
    n_parameters: int
    determined: list[str] = field(default_factory=list)
    gauge: list[str] = field(default_factory=list)
    undetermined: list[str] = field(default_factory=list)  # summary lines, per variable
    directions: list[Direction] = field(default_factory=list)
    init_notes: list[str] = field(default_factory=list)
    init_error: str | None = None
    skipped: str | None = None
    gauge_dof: int = 0

    @property
    def ok(self) -> bool:
        return self.init_error is None and not self.undetermined

    def lines(self) -> list[str]:
        out = [f"slrigid check: {self.setup} ({self.variant}), {self.n_parameters} parameters"]
        out.append("determined:")
        out += [f"  {d}" for d in self.determined] or ["  (nothing)"]
        out.append("gauge freedoms (not uncertainty; fixed as said):")
        out += [f"  {g}" for g in self.gauge]
        if self.init_error:
            out.append("cannot initialise:")
            out.append(f"  {self.init_error}")
        elif self.skipped:
            out.append(f"undetermined: not checked ({self.skipped})")
        elif self.undetermined:
            out.append(f"UNDETERMINED by the data ({len(self.directions)} direction(s)):")
            out += [f"  {u}" for u in self.undetermined]
        else:
            out.append("undetermined: nothing (the Jacobian has full rank at the initial point)")
        out += [f"note: {n}" for n in self.init_notes]
        return out

    def to_dict(self) -> dict:
        return {
            "format": "slrigid-check/1",
            "setup": self.setup,
            "variant": self.variant,
            "ok": self.ok,
            "n_parameters": self.n_parameters,
            "determined": self.determined,
            "gauge": self.gauge,
            "undetermined": self.undetermined,
            "directions": [{"words": d.words, "variables": d.variables} for d in self.directions],
            "init_error": self.init_error,
            "skipped": self.skipped,
            "notes": self.init_notes,
        }


# ---------------------------------------------------------------------- report
def check(setup: Setup, observations: Observations, variant: str | None = None, *,
          init: str = "auto") -> CheckReport:
    """Identifiability report of a rig and its data (see the module text)."""
    s = setup.with_variant(variant)
    check_consistency(s, observations)
    problem = Problem.build(s, observations)
    rep = CheckReport(setup=s.name, variant=variant or "base",
                      n_parameters=problem.n_free_parameters())
    try:
        vals0, rep.init_notes = initial_values(problem, mode=init)
    except UndeterminedError:
        raise
    except InputError as e:
        rep.init_error = str(e)
        rep.determined = []
        return rep
    L = scene_size(problem, vals0)
    gauge = analyse_gauge(problem, vals0, L)
    rep.gauge = gauge.lines()
    rep.gauge_dof = gauge.dof
    graph, _ = build_graph(problem, vals0, gauge)
    vals = to_gtsam_values(problem, vals0)
    N = null_space(problem, graph, vals, L)
    free_vars = set()
    if N is None:
        rep.skipped = f"more than {MAX_DENSE} parameters"
    elif N.shape[1]:
        rep.undetermined, rep.directions = describe_null_space(problem, N, vals)
        offs = np.cumsum([0] + [v.dim for v in problem.variables])
        for v, a in zip(problem.variables, offs[:-1], strict=True):
            if np.linalg.norm(N[a : a + v.dim]) >= 1e-6:
                free_vars.add(v.key)
    for name, q in static_joints(problem):
        j = problem.setup.frame(name).joint
        at = f"{np.degrees(q):.6g} deg" if j.type == "revolute" else f"{q:.6g} {s.unit}"
        rep.undetermined.append(
            f"joint `{name}` is only ever seen at {at}: where its axis lies is not determined by "
            f"the data (`{problem.setup.frame(name).parent}` and the frames below `{name}` can "
            "trade that placement; calibrate fixes it by convention, so their poses are "
            "arbitrary); model the joint as fixed, or add configurations that move it"
        )
    gauge_keys = {p["key"] for p in gauge.pins}
    det = []
    for v in problem.variables:
        if v.key in free_vars:
            continue
        text = who(problem, v)
        if v.key in gauge_keys:
            text += " (up to the gauge)"
        det.append(text)
    rep.determined = compress(det)
    return rep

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

The decision is ``solve.determinacy.determinacy``'s, the one function ``calibrate`` also
calls: ``calibrate`` refuses what this report calls undetermined, with the same words
(exit 2), before any solve. A joint seen at one value only is reported as fixed by
convention (the gauge pins it; calibrate warns), not as undetermined.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ..graph.rank import Direction, compress, who
from ..io.readers import check_consistency
from ..model.problem import Problem
from ..model.setup import Observations, Setup
from ..solve.determinacy import determinacy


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
    degenerate: list[str] = field(default_factory=list)  # the data that explain the undetermined
    conventions: list[str] = field(default_factory=list)  # joints seen at one value only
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
            if self.degenerate:
                out.append("degenerate data:")
                out += [f"  {d}" for d in self.degenerate]
        else:
            out.append("undetermined: nothing (the Jacobian has full rank at the initial point)")
        if self.conventions:
            out.append("fixed by convention (calibrate warns; the poses named are arbitrary along it):")
            out += [f"  {c}" for c in self.conventions]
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
            "degenerate": self.degenerate,
            "conventions": self.conventions,
            "notes": self.init_notes,
        }


# ---------------------------------------------------------------------- report
def check(setup: Setup, observations: Observations, variant: str | None = None, *,
          init: str = "auto") -> CheckReport:
    """Identifiability report of a rig and its data (see the module text): the words of
    ``solve.determinacy.determinacy``, the decision ``calibrate`` refuses by."""
    s = setup.with_variant(variant)
    check_consistency(s, observations)
    problem = Problem.build(s, observations)
    rep = CheckReport(setup=s.name, variant=variant or "base",
                      n_parameters=problem.n_free_parameters())
    det = determinacy(problem, mode=init)
    rep.init_notes = det.notes
    if det.init_error is not None:
        rep.init_error = str(det.init_error)
        return rep
    assert det.gauge is not None
    rep.gauge = det.gauge.lines()
    rep.gauge_dof = det.gauge.dof
    rep.skipped = det.skipped
    rep.undetermined, rep.directions = list(det.undetermined), list(det.directions)
    rep.degenerate = list(det.degenerate)
    rep.conventions = list(det.conventions)
    gauge_keys = {p["key"] for p in det.gauge.pins}
    det_lines = []
    for v in problem.variables:
        if v.key in det.free_keys:
            continue
        text = who(problem, v)
        if v.key in gauge_keys:
            text += " (up to the gauge)"
        det_lines.append(text)
    rep.determined = compress(det_lines)
    return rep

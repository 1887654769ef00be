"""solve layer: what the data determine, the one decision ``slrigid check`` and ``calibrate``
share.

:func:`determinacy` computes the initial values of a problem (``init.initialize``), its gauge
(``graph.gauge``) and the numerical rank of the Gauss-Newton Hessian there, gauge pinned
(``graph.rank``), and returns a :class:`Determinacy`: the directions the data leave free,
said per variable, the degenerate data that explain them (collinear corners, too few
corners, boards seen square-on: the detectors of ``solve.verdicts`` at the same values),
or the reason no initial point exists (an impossible hint such as ``fx: 0``, an edge no
observation reaches, a camera whose intrinsics cannot be started: these are
:class:`~slrigid.errors.InputError` s).

``slrigid check`` prints it; ``calibrate`` (``slrigid.driver``) calls the same function at
its own start and raises :meth:`Determinacy.error` (exit 2) with the same words when
anything is undetermined, before any solve. So whatever ``check`` calls undetermined,
``calibrate`` refuses, by construction. A joint seen at one value only is not undetermined:
the gauge analysis pins the freedom it adds (``conventions``); both commands say so.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError, UndeterminedError
from ..graph.build import build_graph, to_gtsam_values
from ..graph.gauge import GaugeReport, analyse_gauge
from ..graph.rank import Direction, describe_null_space, null_space, refusal_text, static_joints
from ..init.initialize import initial_values, scene_size
from ..model.limits import MAX_DENSE
from ..model.problem import Problem
from .verdicts import collinear, edge_on, few_corners, fronto_parallel, geometry_warnings


@dataclass
class Determinacy:
    """What the data determine at the initial values (module text)."""

    problem: Problem
    values: dict | None = None  #: the initial values the decision was made at
    notes: list[str] = field(default_factory=list)  #: how the initial values were found
    init_error: InputError | None = None  #: no initial point could be computed
    gauge: GaugeReport | None = None
    scene_size: float = 0.0
    undetermined: list[str] = field(default_factory=list)  #: per variable, in words
    directions: list[Direction] = field(default_factory=list)
    free_keys: set = field(default_factory=set)  #: keys of the variables in the null space
    degenerate: list[str] = field(default_factory=list)  #: data that explain the null space
    conventions: list[str] = field(default_factory=list)  #: joints seen at one value only
    skipped: str | None = None  #: why the rank was not checked (too many parameters)

    @property
    def determined(self) -> bool:
        return self.init_error is None and not self.undetermined

    def message(self) -> str:
        """The words of the refusal (empty when everything is determined)."""
        if self.init_error is not None:
            return str(self.init_error)
        if not self.undetermined:
            return ""
        return refusal_text(self.problem, len(self.directions), self.undetermined,
                            self.degenerate)

    def error(self) -> InputError | None:
        """What ``calibrate`` raises (exit 2): the initialisation's own error, an
        :class:`UndeterminedError` with :meth:`message`, or None."""
        if self.init_error is not None:
            return self.init_error
        if self.undetermined:
            return UndeterminedError(self.message())
        return None


def determinacy(problem: Problem, *, mode: str = "auto", distortion: bool = True,
                timings: dict | None = None, max_dense: int = MAX_DENSE) -> Determinacy:
    """The decision (module text) at the initial values of ``mode`` / ``distortion`` (those of
    ``init.initialize.initial_values``). ``UndeterminedError`` from the initialisation
    propagates; any other ``InputError`` of it is kept as ``init_error``."""
    det = Determinacy(problem)
    try:
        det.values, det.notes = initial_values(problem, mode=mode, distortion=distortion,
                                               timings=timings)
    except UndeterminedError:
        raise
    except InputError as e:
        det.init_error = e
        return det
    det.scene_size = L = scene_size(problem, det.values)
    det.gauge = analyse_gauge(problem, det.values, L)
    graph, _ = build_graph(problem, det.values, det.gauge)
    vals = to_gtsam_values(problem, det.values)
    N = null_space(problem, graph, vals, L, max_dense)
    if N is None:
        det.skipped = f"more than {max_dense} parameters"
    elif N.shape[1]:
        det.undetermined, det.directions = describe_null_space(problem, N, vals)
        offs = np.cumsum([0] + [v.dim for v in problem.variables])
        det.free_keys = {v.key for v, a in zip(problem.variables, offs[:-1], strict=True)
                         if np.linalg.norm(N[a: a + v.dim]) >= 1e-6}
        det.degenerate = geometry_warnings(problem, det.values,
                                           (fronto_parallel, edge_on, few_corners, collinear))
    for name, q in static_joints(problem):
        f = problem.setup.frame(name)
        at = f"{np.degrees(q):.6g} deg" if f.joint.type == "revolute" else f"{q:.6g} {problem.setup.unit}"
        det.conventions.append(
            f"joint `{name}` is only ever seen at {at}: where its axis lies is not determined by "
            f"the data (`{f.parent}` and the frames below `{name}` can trade that placement; "
            "the gauge analysis pins it by convention, so their poses are arbitrary along it); "
            "model the joint as fixed, or add configurations that move it")
    return det

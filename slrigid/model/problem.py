"""model layer: the estimation problem of a rig: its variables (the GTSAM keys) and chains.

A :class:`Problem` is built from a setup (with any variant applied) and observations. It
owns the single authority for GTSAM keys (:class:`Variable` records, looked up by role,
frame and configuration) and turns each observation into a chain of tree edges
(``factors.chain.Term``) from the camera up to the lowest common ancestor and down to
the target. Variables exist only for edges that some observation passes through.

Variables
---------
- ``Pose3`` per ``rigid`` frame, and per (``casual`` frame, configuration);
- a scalar per (revolute/prismatic frame, configuration) whose value is ``unknown``, or
  ``measured`` with encoder noise ``sigma`` (then with a prior at the measured value);
- a scalar gain per revolute/prismatic frame with ``scale: unknown``;
- ``Pose3`` per (noisy ``measured`` frame, configuration): the measured pose with noise
  ``sigma_rotation`` / ``sigma_translation`` (then with a prior at the measured value);
- one intrinsics variable per intrinsics group (``Cal3DS2``, or a vector for other models).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..factors.chain import Term, simplify
from ..factors.lens import get_model
from ..factors.reprojection import ReprojectionSpec
from ..factors.values import CAL3DS2, POSE, SCALAR, VECTOR
from ..geometry import inv_joint_stack
from .kinematics import scalar_joint_stack, scalar_joint_T
from .setup import WORLD, Observations, Setup

_EYE4 = np.eye(4)


MIN_CORNERS = 4  #: corners a view needs to fix a planar board's pose (fewer: warned, or dropped)


@dataclass
class Variable:
    """One GTSAM variable.

    ``role`` is ``rigid`` | ``casual`` | ``measured`` (a noisy measured pose) | ``value``
    (joint value) | ``scale`` | ``intrinsics``.
    ``config`` is the configuration index for per-configuration variables, else ``None``.
    """

    key: int
    kind: str
    role: str
    name: str  # frame name, or intrinsics group name
    config: int | None = None
    dim: int = 6

    @property
    def config_index(self) -> int:
        """The configuration index of a per-configuration variable (a casual pose, a joint
        value); a ``ValueError`` for one that is not per configuration."""
        if self.config is None:
            raise ValueError(f"{self.role} {self.name} is not a per-configuration variable")
        return self.config

    def label(self, problem: Problem | None = None) -> str:
        if self.config is None:
            return f"{self.role} {self.name}"
        cid = problem.obs.configurations[self.config].id if problem else str(self.config)
        return f"{self.role} {self.name}@{cid}"


@dataclass
class ObsRef:
    """Where an observation sits: configuration index, index in it, and its chain."""

    config: int
    index: int
    camera: str
    target: str
    cam_path: list[str]  # frames below the common ancestor towards the camera
    tgt_path: list[str]  # frames below the common ancestor towards the target


@dataclass
class Problem:
    setup: Setup
    obs: Observations
    variables: list[Variable] = field(default_factory=list)
    refs: list[ObsRef] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # modelling choices said in the output
    _by: dict[tuple[str, str, int | None], Variable] = field(default_factory=dict)
    _by_key: dict[int, Variable] = field(default_factory=dict, repr=False)
    _next: dict = field(default_factory=dict)
    _chains: dict = field(default_factory=dict, repr=False)  # chain() memo (see there)
    _edges: dict = field(default_factory=dict, repr=False)  # edge_term() memo
    _used: dict[str, list[int]] = field(default_factory=dict, repr=False, compare=False)  # by build()

    # ------------------------------------------------------------------ keys
    def _new_key(self, ch: str) -> int:
        import gtsam

        i = self._next.get(ch, 0)
        self._next[ch] = i + 1
        return gtsam.symbol(ch, i)

    def add_variable(self, kind, role, name, config=None, dim=6) -> Variable:
        ch = {"rigid": "x", "casual": "c", "measured": "m", "value": "q", "scale": "g",
              "intrinsics": "k"}[role]
        v = Variable(self._new_key(ch), kind, role, name, config, dim)
        self._chains.clear()  # chains name variables' keys
        self._edges.clear()
        self.variables.append(v)
        self._by[(role, name, config)] = v
        self._by_key[v.key] = v
        return v

    def var(self, role: str, name: str, config: int | None = None) -> Variable | None:
        return self._by.get((role, name, config))

    def key(self, role: str, name: str, config: int | None = None) -> int:
        """The key of a variable that exists (a ``KeyError`` if it does not)."""
        return self._by[(role, name, config)].key

    @property
    def kinds(self) -> dict[int, str]:
        """key -> the variable's kind (a new dict: built once per call, so read it once
        outside a loop, or use :meth:`kind`)."""
        return {v.key: v.kind for v in self.variables}

    def kind(self, key: int) -> str:
        """The kind of the variable of a GTSAM key (a ``KeyError`` if none has it)."""
        return self._by_key[key].kind

    def var_by_key(self, key: int) -> Variable:
        """The variable of a GTSAM key (a ``KeyError`` if none has it)."""
        return self._by_key[key]

    # ------------------------------------------------------------------ build
    @classmethod
    def build(cls, setup: Setup, obs: Observations) -> Problem:
        p = cls(setup, obs)
        cam_frame = {c.name: c.frame for c in setup.cameras}
        tgt_frame = {t.name: t.frame for t in setup.targets}
        used: dict[str, list[int]] = {}
        split: dict = {}  # (camera, target) -> (camera path, target path, their frames)
        for ci, oi, _cfg, ob in obs.iter_observations():
            c = split.get((ob.camera, ob.target))
            if c is None:
                a = setup.path_from_world(cam_frame[ob.camera])
                b = setup.path_from_world(tgt_frame[ob.target])
                n = 0
                while n < min(len(a), len(b)) and a[n] == b[n]:
                    n += 1
                c = split[(ob.camera, ob.target)] = (a[n:], b[n:], a[n:] + b[n:])
            ref = ObsRef(ci, oi, ob.camera, ob.target, list(c[0]), list(c[1]))
            p.refs.append(ref)
            for f in c[2]:
                cfgs = used.setdefault(f, [])
                if not cfgs or cfgs[-1] != ci:
                    cfgs.append(ci)
        p._used = used
        for f in setup.frames:
            if f.name not in used:
                continue
            j = f.joint
            unresolved = [n for n in j.estimate if getattr(j, n) is None]
            if unresolved:
                raise InputError(
                    f"{setup.source}: frames: {f.name}: {', '.join(unresolved)} is 'estimate': "
                    "the noise level must be estimated first (slrigid calibrate does it: "
                    "slrigid.analysis.vce), or given as a number")
            if j.type == "rigid":
                p.add_variable(POSE, "rigid", f.name)
            elif j.type == "casual":
                for ci in used[f.name]:
                    p.add_variable(POSE, "casual", f.name, ci)
            elif j.noisy_pose:
                for ci in used[f.name]:
                    p.add_variable(POSE, "measured", f.name, ci)
            elif j.is_scalar_joint:
                if j.value == "unknown" or j.sigma is not None:
                    for ci in used[f.name]:
                        p.add_variable(SCALAR, "value", f.name, ci, dim=1)
                if j.scale == "unknown":
                    if j.value == "unknown":
                        p.notes.append(
                            f"scale of joint {f.name!r} held at 1: with unknown values the "
                            "scale is a gauge freedom"
                        )
                    else:
                        p.add_variable(SCALAR, "scale", f.name, dim=1)
        for group, cams in setup.groups().items():
            model = cams[0].model
            kind = CAL3DS2 if model == "Cal3DS2" else VECTOR
            p.add_variable(kind, "intrinsics", group, dim=get_model(model).dim)
        return p

    @property
    def used_configs(self) -> dict[str, list[int]]:
        return self._used

    # ------------------------------------------------------------------ chains
    def edge_term(self, frame: str, ci: int, inverse: bool) -> Term:
        """The chain term of ``parent_T_frame`` in configuration ``ci`` (memoised: a shared
        term, not to be modified)."""
        key = (frame, ci, inverse)
        t = self._edges.get(key)
        if t is None:
            t = self._edges[key] = self._edge_term(frame, ci, inverse)
        return t

    def _edge_term(self, frame: str, ci: int, inverse: bool) -> Term:
        j = self.setup.frame(frame).joint
        cfg = self.obs.configurations[ci]
        if j.noisy_pose:
            return Term("pose", inverse=inverse, key=self.key("measured", frame, ci))
        if j.type in ("fixed", "measured"):
            T = j.pose if j.type == "fixed" else cfg.measured[frame]
            T = np.eye(4) if T is None else np.asarray(T, dtype=float)
            if inverse:  # np.linalg.inv of I is I, bit for bit: not computed
                T = np.eye(4) if (T == _EYE4).all() else np.linalg.inv(T)
            return Term("const", const=T)
        if j.type == "rigid":
            return Term("pose", inverse=inverse, key=self.key("rigid", frame))
        if j.type == "casual":
            return Term("pose", inverse=inverse, key=self.key("casual", frame, ci))
        qv = self.var("value", frame, ci)
        sv = self.var("scale", frame)
        if qv is None and sv is None:
            T = scalar_joint_T(j, float(cfg.measured[frame]))
            return Term("const", const=inv_joint_stack(T) if inverse else T)
        return Term(
            j.type,
            inverse=inverse,
            key=None if qv is None else qv.key,
            value=0.0 if qv is not None else float(cfg.measured[frame]),
            scale_key=None if sv is None else sv.key,
            axis=np.asarray(j.axis, dtype=float),
            offset=j.offset,
        )

    def chain(self, ref: ObsRef) -> list[Term]:
        """``camera_T_target`` of an observation as a list of terms.

        Memoised per (configuration, path): a new list each call, of shared (unmodified)
        terms."""
        return list(self._chain(ref))

    def _chain(self, ref: ObsRef) -> list[Term]:
        """:meth:`chain`'s memoised list itself (not to be modified)."""
        cp, tp, ci = tuple(ref.cam_path), tuple(ref.tgt_path), ref.config
        key = (ci, cp, tp)
        terms = self._chains.get(key)
        if terms is None:
            edges = self._edges
            seq = edges.get(("seq", cp, tp))  # the (frame, inverse) of the path's edges
            if seq is None:
                seq = [(f, True) for f in reversed(cp)] + [(f, False) for f in tp]
                for f, inverse in seq:
                    if ("batched", f, inverse) not in edges:
                        self._batch_edges(f, inverse)
                edges[("seq", cp, tp)] = seq
            get = edges.get
            terms = [get((f, ci, inverse)) or self.edge_term(f, ci, inverse) for f, inverse in seq]
            terms = self._chains[key] = self._simplify(terms)
        return terms

    def _is_identity(self, t: Term) -> bool:
        """Whether a constant term is exactly I (memoised by the term's id: the terms are
        shared and never modified; ``_batch_edges`` tests a joint's in one go)."""
        eyes = self._edges.setdefault("eye", {})
        e = eyes.get(id(t))
        if e is None:
            assert t.const is not None  # a constant term
            e = eyes[id(t)] = bool((t.const == _EYE4).all())
        return e

    def _simplify(self, terms: list[Term]) -> list[Term]:
        """``factors.chain.simplify`` (the same terms) with :meth:`_is_identity`; without
        two constants side by side, ``terms`` itself or without its identities."""
        eyes = self._edges.setdefault("eye", {})
        prev = drop = False  # the previous term is a constant; an I to drop
        for t in terms:
            if t.kind == "const":
                if prev:  # two constants to merge
                    return simplify(terms, self._is_identity)
                e = eyes.get(id(t))
                drop = (self._is_identity(t) if e is None else e) or drop
                prev = True
            else:
                prev = False
        if drop:  # isolated identities: simplify drops them, merges nothing
            return [t for t in terms if t.kind != "const" or not eyes[id(t)]]
        return terms

    def _batch_edges(self, frame: str, inverse: bool) -> None:
        """Fill the :meth:`edge_term` memo of ``(frame, inverse)`` in every configuration
        using the frame at once where that is cheaper: one shared term for a fixed or rigid
        edge; a casual edge's pose terms in one loop; for a revolute / prismatic joint that
        is a constant (measured value, no sigma,
        known scale), the matrices of all configurations together with ``_edge_term``'s
        arithmetic, and their identity tests (see :meth:`_simplify`)."""
        edges = self._edges  # add_variable clears the marks with the memo
        edges[("batched", frame, inverse)] = True
        j = self.setup.frame(frame).joint
        cis = self._used.get(frame, [])
        if j.type in ("fixed", "rigid"):
            t = self._edge_term(frame, cis[0], inverse) if cis else None
            edges.update(dict.fromkeys([(frame, ci, inverse) for ci in cis], t))
            return
        if j.type == "casual":  # _edge_term's terms, the variables looked up once
            by = self._by
            edges.update({(frame, ci, inverse): Term("pose", inverse=inverse,
                                                     key=by[("casual", frame, ci)].key) for ci in cis})
            return
        if (not j.is_scalar_joint or j.value == "unknown" or j.sigma is not None
                or self.var("scale", frame) is not None):
            return
        cfgs = self.obs.configurations
        cis = [ci for ci in cis if frame in cfgs[ci].measured]
        if not cis:
            return
        q = 1.0 * np.array([float(cfgs[ci].measured[frame]) for ci in cis]) + j.offset
        T = scalar_joint_stack(j, q)
        if inverse:
            T = inv_joint_stack(T)
        eye = (T.reshape(-1, 16) == _EYE4.ravel()).all(axis=1).tolist()
        eyes = edges.setdefault("eye", {})  # the identity tests (see _is_identity)
        const = Term.constant
        for ci, M, e in zip(cis, T, eye, strict=True):
            t = edges[(frame, ci, inverse)] = const(M)
            eyes[id(t)] = e

    def spec(self, ref: ObsRef) -> ReprojectionSpec:
        ob = self.obs.configurations[ref.config].observations[ref.index]
        cam = self.setup.camera(ref.camera)
        model = get_model(cam.model)
        free = np.array([n not in cam.fix for n in model.param_names], dtype=float)
        terms = self.chain(ref)
        spec = ReprojectionSpec(
            terms=terms,
            calib_key=self.key("intrinsics", cam.group),
            model=model,
            image_points=ob.image_points,
            target_points=ob.target_points,
            free_mask=free,
        )
        spec.key_kinds = {k: self.kind(k) for k in spec.keys}
        return spec

    def specs(self) -> list[ReprojectionSpec]:
        return [self.spec(r) for r in self.refs]

    def n_free_parameters(self) -> int:
        """Estimated scalars, fixed intrinsics entries excluded (gauge freedoms included)."""
        n = 0
        groups = self.setup.groups()
        for v in self.variables:
            if v.role == "intrinsics":
                cam = groups[v.name][0]
                n += sum(1 for nm in cam.param_names if nm not in cam.fix)
            else:
                n += v.dim
        return n


def where(problem: Problem, ref) -> str:
    """Where an observation is, in words: its index in the file and what it sees."""
    cid = problem.obs.configurations[ref.config].id
    return f"configurations[{ref.config}].observations[{ref.index}] ({ref.camera} sees {ref.target} in {cid})"


__all__ = ["Problem", "Variable", "ObsRef", "WORLD"]

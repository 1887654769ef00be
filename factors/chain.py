"""Factors layer: kinematic chains, ``camera_T_target`` as a product of tree edges, with Jacobians.

A chain is the list of edges from a camera up to the common ancestor (inverted) and down
to a target, ``camera_T_target = M_1 M_2 ... M_n``. Each term is one of

- ``const``: a known 4x4 transform (fixed joints, measured poses, measured joint values
  whose scale is known), pre-multiplied together where adjacent;
- ``pose``: a ``Pose3`` variable ``X`` (rigid or casual edge), or its inverse;
- ``revolute`` / ``prismatic``: a joint of value ``theta = scale * q + offset`` where ``q``
  and/or ``scale`` are scalar variables.

Tangent convention (GTSAM): a pose ``X`` is perturbed on the right, ``X Exp(xi)`` with
``xi = [omega, v]`` (rotation first). A joint value perturbation ``d theta`` moves the joint
by ``G(theta) Exp(g d theta)`` where ``g = [axis, 0]`` (revolute) or ``[0, axis]``
(prismatic). The Jacobians returned map each variable's tangent to the right tangent
``tau`` of ``camera_T_target``: ``T(delta) = T Exp(tau)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import adjoint, inv_T, rot_axis_angle


def joint_twist(kind: str, axis) -> np.ndarray:
    """Tangent direction ``[omega, v]`` moved by a unit change of a revolute (rotation about
    ``axis``) or prismatic (translation along it) joint."""
    g = np.zeros(6)
    if kind == "revolute":
        g[:3] = axis
    else:
        g[3:] = axis
    return g


@dataclass
class Term:
    """One factor of a chain product (see module docstring)."""

    kind: str  # "const" | "pose" | "revolute" | "prismatic"
    inverse: bool = False
    const: np.ndarray | None = None  # kind == "const": the 4x4 (inverse already applied)
    key: int | None = None  # pose key, or the joint value's key (None: value known)
    value: float = 0.0  # known joint value when key is None
    scale_key: int | None = None  # None: scale 1
    axis: np.ndarray | None = None
    offset: float = 0.0

    def generator(self) -> np.ndarray:
        return joint_twist(self.kind, self.axis)

    @classmethod
    def constant(cls, M: np.ndarray) -> Term:
        """The constant term of matrix ``M``."""
        return cls("const", const=M)


def joint_matrix(kind: str, axis: np.ndarray, theta: float) -> np.ndarray:
    T = np.eye(4)
    if kind == "revolute":
        T[:3, :3] = rot_axis_angle(axis, theta)
    else:
        T[:3, 3] = theta * axis
    return T


_EYE4 = np.eye(4)
_EYE4.flags.writeable = False


def simplify(terms: list[Term], is_identity=None) -> list[Term]:
    """Merge adjacent constant terms into one (identity constants are dropped).
    ``is_identity``: the test of a constant term (default: its matrix is exactly I)."""
    out: list[Term] = []
    for t in terms:
        if t.kind == "const":
            assert t.const is not None  # a constant term carries its matrix
            if out and out[-1].kind == "const":
                prev = out[-1].const
                assert prev is not None
                out[-1] = Term("const", const=prev @ t.const)
                continue
            if is_identity(t) if is_identity is not None else (t.const == _EYE4).all():
                continue
        out.append(t)
    return out


def chain_keys(terms: list[Term]) -> list[int]:
    """Variable keys the chain depends on, in first-appearance order."""
    keys: list[int] = []
    for t in terms:
        for k in (t.key, t.scale_key):
            if k is not None and k not in keys:
                keys.append(k)
    return keys


_MINUS_I6 = -np.eye(6)
_MINUS_I6.flags.writeable = False


def _term_matrix(t: Term, vals: dict) -> np.ndarray:
    if t.kind == "const":
        assert t.const is not None  # a constant term carries its matrix
        return t.const
    if t.kind == "pose":
        X = vals[t.key]
        return inv_T(X) if t.inverse else X
    q = vals[t.key] if t.key is not None else t.value
    s = vals[t.scale_key] if t.scale_key is not None else 1.0
    assert t.axis is not None  # a joint term carries its axis
    G = joint_matrix(t.kind, t.axis, s * q + t.offset)
    return inv_T(G) if t.inverse else G


def evaluate_chain_left(terms: list[Term], vals: dict, want_jac: bool = True):
    """``camera_T_target`` and its Jacobians in the *left* tangent: ``T(delta) = Exp(tau) T``.

    The left Jacobian of term ``i`` is ``Ad(M_1 ... M_i)`` (times the joint generator for a
    joint term), negated with ``Ad(M_1 ... M_{i-1})`` for an inverted term: only forward
    products, no inverse of a partial product. Returns ``(T, {key: (6, d)})``.
    """
    T = None
    jac: dict = {}
    for t in terms:
        M = _term_matrix(t, vals)
        prev = T
        T = M if T is None else T @ M
        if not want_jac or t.kind == "const":
            continue
        if t.inverse:
            D = -adjoint(prev) if prev is not None else _MINUS_I6
        else:
            D = adjoint(T)
        if t.kind == "pose":
            jac[t.key] = jac[t.key] + D if t.key in jac else D
            continue
        dg = (D @ t.generator())[:, None]  # d tau / d theta
        q = vals[t.key] if t.key is not None else t.value
        s = vals[t.scale_key] if t.scale_key is not None else 1.0
        if t.key is not None:
            jac[t.key] = jac.get(t.key, 0) + dg * s
        if t.scale_key is not None:
            jac[t.scale_key] = jac.get(t.scale_key, 0) + dg * q
    if T is None:
        T = np.eye(4)
    return T, jac


def evaluate_chain(terms: list[Term], vals: dict, want_jac: bool = True):
    """Evaluate ``camera_T_target`` and its Jacobians.

    Parameters
    ----------
    terms : list of Term
    vals : dict
        key -> 4x4 ndarray (pose variables) or float (scalar variables).
    want_jac : bool

    Returns
    -------
    T : ndarray (4, 4)
    jac : dict
        key -> ndarray (6, d) mapping the key's tangent (d = 6 or 1) to the right tangent of T.
    """
    T, jac = evaluate_chain_left(terms, vals, want_jac)
    if not want_jac or not jac:
        return T, jac
    A = adjoint(inv_T(T))  # right tangent = Ad(T^-1) left tangent
    return T, {k: A @ D for k, D in jac.items()}


# ----------------------------------------------------------------------------------------
# Many chains at once

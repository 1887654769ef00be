"""The SO(3) / SE(3) kernels of ``slrigid.geometry``: each stacked kernel against a plain,
loop-based reference twin (one element at a time, the formulas written out with matrices),
against GTSAM, and element by element against itself (a stack's result does not depend on
what else the stack holds)."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from scipy.linalg import expm

from slrigid.geometry import (
    HALF_TURN,
    adjoint,
    adjoint_stack,
    inv_joint_stack,
    inv_T,
    inv_T_stack,
    rot_axis_angle,
    rot_axis_angle_stack,
    se3_exp,
    se3_exp_stack,
    se3_log,
    se3_log_derivative,
    se3_log_derivative_stack,
    se3_log_stack,
    skew,
    skew_stack,
    so3_exp,
    so3_log,
    so3_log_stack,
)

# ---------------------------------------------------------------------------- references


def ref_skew(v) -> np.ndarray:
    x, y, z = (float(c) for c in v)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def ref_vee(S) -> np.ndarray:
    return np.array([S[2, 1], S[0, 2], S[1, 0]])


def ref_so3_log(R) -> np.ndarray:
    """One rotation's rotation vector, the kernel's formulas on Python floats."""
    c = min(max((R[0, 0] + R[1, 1] + R[2, 2] - 1.0) * 0.5, -1.0), 1.0)
    th = math.acos(c)
    w = ref_vee(R - R.T)  # 2 sin(th) axis
    if th > HALF_TURN:  # the axis: the largest column of (R + I) / 2 = a a^T
        A = (R + np.eye(3)) / 2.0
        k = max(range(3), key=lambda i: A[i, i])
        a = A[:, k] / math.sqrt(max(A[k, k], 1e-300))
        return th * a * (1.0 if a @ w >= 0 else -1.0)
    return (0.5 if th < 1e-8 else th / (2.0 * math.sin(th))) * w


def ref_se3_log(T) -> np.ndarray:
    """One pose's ``[omega, v]``: ``v = V(omega)^-1 t`` with the inverse written as a matrix,
    ``I - W / 2 + k W^2``."""
    w = ref_so3_log(T[:3, :3])
    t = T[:3, 3]
    th = math.sqrt(w @ w)
    if th < 1e-10:
        return np.concatenate([w, t])
    k = 1.0 / 12.0 + th * th / 720.0 if th < 1e-3 else (1.0 - (th / 2) / math.tan(th / 2)) / (th * th)
    W = ref_skew(w)
    return np.concatenate([w, (np.eye(3) - W / 2.0 + k * (W @ W)) @ t])


def ref_se3_exp(xi) -> np.ndarray:
    """``expm`` of the twist matrix ``[[W, v], [0, 0]]``."""
    X = np.zeros((4, 4))
    X[:3, :3] = ref_skew(xi[:3])
    X[:3, 3] = xi[3:]
    return expm(X)


def ref_se3_log_derivative(xi, scale=1.0, left=False) -> np.ndarray:
    """GTSAM's ``Pose3::LogmapDerivative`` as GTSAM writes it, with products of skew matrices
    (``ComputeQforExpmapDerivative``); ``left``: at ``-xi``; translation rows times ``scale``."""
    xi = -np.asarray(xi) if left else np.asarray(xi)
    W, V = ref_skew(xi[:3]), ref_skew(xi[3:])
    th = math.sqrt(xi[:3] @ xi[:3])
    if th < 1e-3:
        a = 1.0 / 12.0 + th * th / 720.0
    else:
        a = 1.0 / (th * th) - (1.0 + math.cos(th)) / (2.0 * th * math.sin(th))
    Jw = np.eye(3) + 0.5 * W + a * (W @ W)
    if th <= 1e-5:
        c1, c2, c3 = 1.0 / 6.0, 1.0 / 24.0, 0.5 * (1.0 / 24.0 + 3.0 / 120.0)
    else:
        s, c = math.sin(th), math.cos(th)
        c1 = (th - s) / th**3
        c2 = (1.0 - th**2 / 2.0 - c) / th**4
        c3 = 0.5 * (c2 - 3.0 * (th - s - th**3 / 6.0) / th**5)
    Q = (-0.5 * V + c1 * (W @ V + V @ W - W @ V @ W) + c2 * (W @ W @ V + V @ W @ W - 3.0 * W @ V @ W)
         - c3 * (W @ V @ W @ W + W @ W @ V @ W))
    H = np.zeros((6, 6))
    H[:3, :3] = Jw
    H[3:, :3] = -scale * (Jw @ Q @ Jw)
    H[3:, 3:] = scale * Jw
    return H


# ---------------------------------------------------------------------------- cases

#: rotation angles of the cases: every threshold of the kernels from both sides, small
#: angles, near and at a half turn
ANGLES = (0.0, 1e-13, 1e-10 * 0.9, 1e-10 * 1.1, 1e-8 * 0.9, 1e-8 * 1.1, 1e-6, 1e-5 * 0.9,
          1e-5 * 1.1, 1e-4 * 0.9, 1e-4 * 1.1, 1e-3 * 0.9, 1e-3 * 1.1, 0.3, 1.0, 2.0, 3.0,
          HALF_TURN - 1e-6, HALF_TURN + 1e-6, np.pi - 1e-7, np.pi - 1e-12, np.pi)


def tangents(rng, n_random: int = 40) -> np.ndarray:
    """Tangent vectors ``[omega, v]`` at every angle of ``ANGLES`` (3 axes each) and random."""
    axes = rng.normal(size=(3 * len(ANGLES), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    w = axes * np.repeat(ANGLES, 3)[:, None]
    fixed = np.concatenate([w, rng.normal(size=w.shape)], axis=1)
    return np.concatenate([fixed, rng.normal(size=(n_random, 6)) * [1, 1, 1, 3, 3, 3]])


def poses(rng) -> np.ndarray:
    """Poses at every angle of ``ANGLES``, by Rodrigues (an exact half turn is ``2 a a^T - I``)."""
    out = []
    for xi in tangents(rng):
        th = np.linalg.norm(xi[:3])
        a = xi[:3] / th if th > 0 else np.array([1.0, 0.0, 0.0])
        T = np.eye(4)
        T[:3, :3] = 2.0 * np.outer(a, a) - np.eye(3) if th == np.pi else rot_axis_angle(a, th)
        T[:3, 3] = xi[3:]
        out.append(T)
    return np.array(out)


@pytest.fixture
def rng():
    return np.random.default_rng(31)


def assert_elementwise(kernel, stack, *args):
    """The kernel on the whole stack equals it on each element alone, bit for bit."""
    whole = kernel(stack, *args)
    for i in range(len(stack)):
        assert np.array_equal(whole[i], kernel(stack[i:i + 1], *args)[0]), i


# ---------------------------------------------------------------------------- skew, adjoint, inverse


def test_skew_and_its_stack(rng):
    v = rng.normal(size=(50, 3))
    u = rng.normal(size=(50, 3))
    S = skew_stack(v)
    for vi, ui, Si in zip(v, u, S, strict=True):
        assert np.array_equal(Si, ref_skew(vi)) and np.array_equal(skew(vi), ref_skew(vi))
        assert np.allclose(Si @ ui, np.cross(vi, ui), atol=1e-15)
    assert skew_stack(v.reshape(5, 10, 3)).shape == (5, 10, 3, 3)
    assert np.array_equal(skew_stack(v.reshape(5, 10, 3)).reshape(50, 3, 3), S)
    assert np.array_equal(skew([1, 2, 3]), ref_skew([1.0, 2.0, 3.0]))


def test_adjoint_and_inverse_stacks(rng):
    T = se3_exp_stack(tangents(rng))
    A, I = adjoint_stack(T), inv_T_stack(T)
    for Ti, Ai, Ii in zip(T, A, I, strict=True):
        assert np.array_equal(Ai, adjoint(Ti))
        assert np.allclose(Ai, gtsam.Pose3(Ti).AdjointMap(), atol=1e-12)
        assert np.array_equal(Ii, inv_T(Ti))
        assert np.allclose(Ii, np.linalg.inv(Ti), atol=1e-12)
    J = np.array([np.eye(4)] * 6)
    J[:3, :3, :3] = [rot_axis_angle(a / np.linalg.norm(a), th) for a, th in zip(rng.normal(size=(3, 3)),
                                                                             (0.3, 2.0, -1.0), strict=True)]
    J[3:, :3, 3] = rng.normal(size=(3, 3))
    assert np.allclose(inv_joint_stack(J), np.linalg.inv(J), atol=1e-15)


def test_rotation_by_axis_and_angle(rng):
    axes = rng.normal(size=(30, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    q = rng.uniform(-4, 4, 30)
    per_axis = rot_axis_angle_stack(axes, q)
    one_axis = rot_axis_angle_stack(axes[0], q)
    for a, th, R, R0 in zip(axes, q, per_axis, one_axis, strict=True):
        assert np.array_equal(R, rot_axis_angle(a, th))
        assert np.array_equal(R0, rot_axis_angle(axes[0], th))
        assert np.allclose(so3_exp(a * th), R, atol=1e-14)
        assert np.allclose(so3_exp(a * th), gtsam.Rot3.Expmap(a * th).matrix(), atol=1e-14)
    assert np.array_equal(so3_exp(np.zeros(3)), np.eye(3))


# ---------------------------------------------------------------------------- logs and exp


def test_so3_log_matches_its_twin_and_gtsam(rng):
    R = poses(rng)[:, :3, :3]
    w = so3_log_stack(R)
    for Ri, wi in zip(R, w, strict=True):
        # numpy's vectorised arccos / sin and libm's (math) may differ by a few ulps
        # (measured: 2.2e-15 at |w| = 3.13 with numpy 2.4.6)
        assert np.allclose(wi, ref_so3_log(Ri), rtol=0, atol=1e-14)
        th = np.linalg.norm(wi)
        # the half-turn branch reads the axis off R + I, which holds sin(th) [a]x too: its
        # error is of the order of pi - th (GTSAM's is not)
        tol = 1e-12 if th < 3.0 else 2.0 * (np.pi - th) + 1e-9
        assert np.allclose(so3_exp(wi), Ri, atol=tol)
        g = gtsam.Rot3.Logmap(gtsam.Rot3(Ri))
        assert min(np.abs(wi - g).max(), np.abs(wi + g).max()) < tol  # at a half turn both signs are right
    assert_elementwise(so3_log_stack, R)
    assert np.array_equal(so3_log(R[5]), w[5])


def test_se3_log_matches_its_twin_and_gtsam(rng):
    T = poses(rng)
    xi = se3_log_stack(T)
    for Ti, xii in zip(T, xi, strict=True):
        ref = ref_se3_log(Ti)
        assert np.allclose(xii, ref, rtol=1e-14, atol=1e-14), (xii, ref)
        if np.linalg.norm(xii[:3]) < 3.0:
            assert np.allclose(xii, gtsam.Pose3.Logmap(gtsam.Pose3(Ti)), atol=1e-11)
    assert_elementwise(se3_log_stack, T)
    assert np.array_equal(se3_log(T[7]), xi[7])
    assert se3_log_stack(np.zeros((0, 4, 4))).shape == (0, 6)


def test_se3_exp_matches_its_twin_and_gtsam(rng):
    xi = tangents(rng)
    T = se3_exp_stack(xi)
    for x, Ti in zip(xi, T, strict=True):
        assert np.allclose(Ti, ref_se3_exp(x), atol=1e-13)
        assert np.allclose(Ti, gtsam.Pose3.Expmap(x).matrix(), atol=1e-13)
    assert_elementwise(se3_exp_stack, xi)
    assert np.array_equal(se3_exp(xi[3]), T[3])
    small = np.linalg.norm(xi[:, :3], axis=1) < 3.0  # log(exp(xi)) = xi inside a half turn
    assert np.allclose(se3_log_stack(T[small]), xi[small], atol=1e-12)


@pytest.mark.parametrize("left", [False, True])
@pytest.mark.parametrize("scale", [1.0, 0.37])
def test_se3_log_derivative_matches_its_twin(rng, left, scale):
    xi = tangents(rng)
    H = se3_log_derivative_stack(xi, scale, left)
    for x, Hi in zip(xi, H, strict=True):
        assert np.allclose(Hi, ref_se3_log_derivative(x, scale, left), rtol=1e-12, atol=1e-12)
    assert_elementwise(lambda s: se3_log_derivative_stack(s, scale, left), xi)
    assert np.array_equal(se3_log_derivative(xi[4], scale, left), H[4])


def test_se3_log_derivative_matches_gtsam_and_differences(rng):
    """Against GTSAM's ``LogmapDerivative`` (away from its different small-angle branches),
    and against finite differences of the log: ``Log(T Exp(d)) ~ Log(T) + H d``."""
    xi = tangents(rng)
    th = np.linalg.norm(xi[:, :3], axis=1)
    H = se3_log_derivative_stack(xi)
    for x, t, Hi in zip(xi, th, H, strict=True):
        if 1e-3 < t < 3.0:
            assert np.allclose(Hi, gtsam.Pose3.LogmapDerivative(x), atol=1e-9)
        if t < 3.0:
            T = se3_exp(x)
            h = 1e-6
            D = np.array([(se3_log(T @ se3_exp(h * e)) - se3_log(T @ se3_exp(-h * e))) / (2 * h)
                          for e in np.eye(6)]).T
            assert np.allclose(Hi, D, atol=1e-6)

"""graph.rank: the sparse Hessian and both null-space paths (dense eigendecomposition up to
MAX_DENSE parameters, sparse shift-invert Lanczos above) give the same undetermined
directions; the sparse Hessian equals GTSAM's dense one."""

from __future__ import annotations

import numpy as np
import pytest

from slrigid.graph.build import build_graph, ordering, to_gtsam_values
from slrigid.graph.gauge import analyse_gauge
from slrigid.graph.rank import hessian_sparse, null_space
from slrigid.init.initialize import initial_values, scene_size
from slrigid.model.problem import Problem
from slrigid.solve.determinacy import determinacy
from tests.test_check import build, one_view_camera, rig, unlinked_stereo


def _graph(setup, obs, mode="auto"):
    s, o = build(setup, obs)
    p = Problem.build(s, o)
    init, _ = initial_values(p, mode=mode)
    L = scene_size(p, init)
    graph, _ = build_graph(p, init, analyse_gauge(p, init, L))
    return p, graph, to_gtsam_values(p, init), L


@pytest.mark.parametrize("name", ["stereo_pair", "spherical_gantry"])
def test_sparse_hessian_equals_gtsam_dense(name):
    p, graph, vals, _ = _graph(*rig(name))
    H, _ = graph.linearize(vals).hessian(ordering(p))
    Hs = hessian_sparse(p, graph, vals).toarray()
    np.testing.assert_allclose(Hs, H, rtol=1e-12, atol=1e-12 * np.abs(H).max())


def _span_equal(A, B):
    """Whether the column spans of A and B (orthonormal bases) are the same subspace."""
    assert A.shape == B.shape, (A.shape, B.shape)
    return np.allclose(A @ (A.T @ B), B, atol=1e-6)


@pytest.mark.parametrize("case,mode,k", [(unlinked_stereo, "auto", 6),
                                         (one_view_camera, "hints", None)])
def test_sparse_search_finds_the_dense_directions(case, mode, k):
    p, graph, vals, L = _graph(*case(), mode=mode)
    dense = null_space(p, graph, vals, L)  # small problems: the dense path
    sparse = null_space(p, graph, vals, L, max_dense=1)  # forced onto the sparse search
    assert dense.shape[1] > 0 and (k is None or dense.shape[1] == k)
    assert _span_equal(dense, sparse)


def test_determined_rig_on_both_paths():
    p, graph, vals, L = _graph(*rig("stereo_pair"))
    assert null_space(p, graph, vals, L).shape[1] == 0
    assert null_space(p, graph, vals, L, max_dense=1).shape[1] == 0
    assert null_space(p, graph, vals, L, max_dense=0) is None  # the check off


def test_words_the_same_on_both_paths():
    s, o = build(*unlinked_stereo())
    a = determinacy(Problem.build(s, o))
    b = determinacy(Problem.build(s, o), max_dense=1)
    assert a.undetermined and a.undetermined == b.undetermined

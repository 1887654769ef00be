"""analysis.schur: covariances by a Schur complement over per-configuration blocks equal
the dense inverse (random arrow matrices) and gtsam.Marginals (a real calibration)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from mc_uncertainty import Rig

from slrigid.analysis.schur import SchurCovariance, scaled_inverse
from slrigid.analysis.uncertainty import uncertainty_of
from slrigid.driver import calibrate


def _arrow(rng, n_global=7, sizes=(6, 6, 7, 6, 3), scale_decades=6):
    """A random SPD arrow matrix, global columns interleaved with the local ones (as a
    problem's variable order puts them), diagonal spread over ``scale_decades``."""
    n = n_global + sum(sizes)
    order = rng.permutation(n)
    glob = order[:n_global]
    groups, at = [], n_global
    for m in sizes:
        groups.append(np.sort(order[at:at + m]))
        at += m
    H = np.zeros((n, n))
    for g in groups:  # each factor touches one group and some globals: the arrow
        cols = np.concatenate([g, glob])
        J = rng.standard_normal((3 * len(cols), len(cols)))
        H[np.ix_(cols, cols)] += J.T @ J
    s = 10.0 ** rng.uniform(-scale_decades / 2, scale_decades / 2, n)
    return H * np.outer(s, s), groups


def test_scaled_inverse_is_the_inverse():
    rng = np.random.default_rng(0)
    H, _ = _arrow(rng)
    C = scaled_inverse(H)
    d = np.sqrt(np.diag(H))
    np.testing.assert_allclose((H @ C) * d[None, :] / d[:, None], np.eye(len(H)), atol=1e-8)


@pytest.mark.parametrize("seed", range(5))
def test_cov_and_quadratic_equal_the_dense_inverse(seed):
    rng = np.random.default_rng(seed)
    H, groups = _arrow(rng)
    C = np.linalg.inv(H)
    sc = SchurCovariance(sp.csc_matrix(H), groups)
    sd = np.sqrt(np.diag(C))
    # any subset, any order, global and local columns mixed, across groups
    for _ in range(5):
        cols = rng.choice(len(H), size=rng.integers(1, len(H)), replace=False)
        got = sc.cov(cols)
        want = C[np.ix_(cols, cols)]
        np.testing.assert_allclose(got / np.outer(sd[cols], sd[cols]),
                                   want / np.outer(sd[cols], sd[cols]), atol=1e-9)
    # J C J^T per output, J given as blocks over arbitrary columns (some not free: -1)
    n_out, out_dim = 9, 2
    J = np.zeros((n_out, out_dim, len(H)))
    blocks = {}
    for b in range(4):
        cols = rng.choice(len(H), size=5, replace=False)
        Jb = rng.standard_normal((n_out, out_dim, 5)) / sd[cols]
        cols_free = cols.copy()
        cols_free[0] = -1  # a fixed entry: its Jacobian column is ignored
        J[..., cols[1:]] += Jb[..., 1:]
        blocks[b] = (cols_free, Jb)
    want = np.einsum("npi,ij,nqj->npq", J, C, J)
    got = sc.quadratic(blocks, n_out, out_dim)
    np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-12 * np.abs(want).max())


def test_a_column_in_two_groups_is_refused():
    H, groups = _arrow(np.random.default_rng(1))
    with pytest.raises(ValueError, match="two local groups"):
        SchurCovariance(sp.csc_matrix(H), [groups[0], np.concatenate([groups[1], groups[0][:1]])])


@pytest.mark.parametrize("rig", ["stereo_pair", "spherical_gantry"])
def test_schur_equals_gtsam_marginals_on_a_calibration(rig):
    """The Schur covariance of every free column equals gtsam.Marginals' joint marginal
    (the gantry has a gauge, held by pins; the stereo pair has none)."""
    r = Rig.make(rig)
    res = calibrate(r.setup, r.noisy(np.random.default_rng(3), 0.3), initial=r.truth,
                    gauge_at=r.truth)
    u = uncertainty_of(res)
    assert u.engine == "gtsam.Marginals"
    keys = [v.key for v in res.problem.variables]
    cols = np.concatenate([u._cols(k) for k in keys])
    free = cols >= 0
    # the pinned coordinates themselves aside (their sigma is ~1e-6 by construction, their
    # correlations round-off), as in test_uncertainty's Marginals-vs-LU comparison
    pinned = np.zeros(len(cols), dtype=bool)
    off = dict(zip(keys, np.cumsum([0] + [v.dim for v in res.problem.variables]), strict=False))
    for pn in res.gauge.pins:
        pinned[[off[pn["key"]] + r for r in pn["rows"]]] = True
    keep = free & ~pinned
    C_marg = u.cov(keys)[np.ix_(keep, keep)]
    C_schur = u.schur().cov(cols[keep])
    d = np.sqrt(np.maximum(np.diag(C_marg), 1e-300))
    # correlations: two factorisations of one Hessian, each rounding by its condition
    # (measured: 2.8e-7 on the stereo pair with numpy 2.4.6 / scipy 1.17.1 / gtsam 4.3.0)
    np.testing.assert_allclose(C_schur / np.outer(d, d), C_marg / np.outer(d, d), atol=1e-6)
    # one block per configuration with variables of its own (the gantry has none: every
    # joint is read; the stereo pair's board is casual: one pose per configuration)
    per_config = {v.config for v in res.problem.variables if v.config is not None}
    assert len(u.schur().blocks) == len(per_config)
    assert rig != "stereo_pair" or len(per_config) == len(res.problem.obs.configurations)

"""slrigid consistency: two disjoint halves, z per shared quantity, chi^2 test (issue 17)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from slrigid.analysis.consistency import ConsistencyResult, consistency, split_configurations
from slrigid.errors import InputError
from slrigid.io.readers import load_observations, load_setup
from slrigid.sim.handeye import make_handeye


def _files(tmp_path, rig):
    (tmp_path / "setup.yaml").write_text(yaml.safe_dump(rig["setup"]))
    (tmp_path / "observations.json").write_text(json.dumps(rig["observations"]))
    return str(tmp_path / "setup.yaml"), str(tmp_path / "observations.json")


def _load(tmp_path, rig):
    s, o = _files(tmp_path, rig)
    setup = load_setup(s)
    return setup, load_observations(o, setup)


def test_splits_are_disjoint_halves():
    a, b = split_configurations(9, "even-odd", None)
    assert a == [0, 2, 4, 6, 8] and b == [1, 3, 5, 7]
    a, b = split_configurations(10, "random", 3)
    assert sorted(a + b) == list(range(10)) and len(a) == len(b) == 5
    assert (a, b) == split_configurations(10, "random", 3)
    assert (a, b) != split_configurations(10, "random", 4)
    with pytest.raises(InputError, match="split"):
        split_configurations(10, "thirds", 0)


def test_verdict_words_and_band():
    r = ConsistencyResult("rig", "base", "even-odd", None, ([], []), k=12, chi2=48.0)
    assert r.verdict == "error bars too small by about x2" and r.p_value < 1e-4
    assert r.band() == pytest.approx([0.367, 1.945], abs=2e-3)  # the 0.37-1.94
    r.chi2 = 12.5
    assert r.verdict == "error bars consistent"
    r.chi2 = 12 / 9
    assert r.verdict == "error bars too large by about x3"


def test_band_with_correlated_components_matches_a_simulation():
    """The mean z^2 band with the correlations (eigenvalues of P) is the 2.5-97.5 %
    quantiles of mean z^2 for z ~ N(0, P), simulated here independently; P = I: chi^2(k) / k."""
    rng = np.random.default_rng(0)
    k = 12
    r = ConsistencyResult("rig", "base", "even-odd", None, ([], []), k=k,
                          eigenvalues=np.ones(k))
    assert r.band() == pytest.approx(r.band_independent())
    B = np.kron(np.eye(2), np.full((6, 6), 0.6)) + 0.4 * np.eye(k)  # two blocks of 6, rho 0.6
    r = ConsistencyResult("rig", "base", "even-odd", None, ([], []), k=k,
                          eigenvalues=np.linalg.eigvalsh(B))
    lo, hi = r.band()
    z = rng.standard_normal((200000, k)) @ np.linalg.cholesky(B).T
    q = np.quantile(np.mean(z**2, axis=1), [0.025, 0.975])
    assert lo == pytest.approx(q[0], rel=0.03) and hi == pytest.approx(q[1], rel=0.03)
    assert lo < r.band_independent()[0] and hi > r.band_independent()[1]


@pytest.fixture(scope="module")
def rig():
    return make_handeye("handeye_static", seed=21, noise_px=0.3, n_poses=16)


def test_ignored_robot_noise_is_flagged_and_estimated_noise_is_consistent(tmp_path, rig):
    setup, obs = _load(tmp_path, rig)
    base = consistency(setup, obs)
    assert base.verdict.startswith("error bars too small") and base.mean_z2 > base.band()[1]
    est = consistency(setup, obs, "estimate")
    assert est.verdict == "error bars consistent"
    lo, hi = est.band()
    assert lo <= est.mean_z2 <= hi
    names = [q.name for q in est.quantities]
    assert names == ["frame camera", "frame board", "intrinsics camera"]
    cam = est.quantities[0]
    assert cam.components == ["rot_x", "rot_y", "rot_z", "t_x", "t_y", "t_z"]
    np.testing.assert_allclose(cam.z, cam.d / cam.sigma)
    assert est.k == 18 and est.noise[0]["frames"]["wrist"]["sigma_rotation_deg"]["source"] == "estimated"


def test_cli_writes_consistency_json(tmp_path, rig, capsys):
    from slrigid.cli import main

    s, o = _files(tmp_path, rig)
    assert main(["consistency", s, o, "-o", str(tmp_path / "out"), "--split", "random",
                 "--seed", "2", "--variant", "given"]) == 0
    d = json.loads((tmp_path / "out" / "consistency.json").read_text())
    assert d["format"] == "slrigid-consistency/1" and d["split"] == "random" and d["seed"] == 2
    assert set(d["halves"]["a"]).isdisjoint(d["halves"]["b"])
    assert len(d["halves"]["a"]) + len(d["halves"]["b"]) == 16
    q = d["quantities"]["frame board"]
    assert set(q) == {"components", "estimate_a", "estimate_b", "difference", "sigma_combined", "z"}
    ov = d["overall"]
    assert ov["verdict"] in ("error bars consistent",) or ov["verdict"].startswith("error bars too")
    assert "verdict:" in capsys.readouterr().out
    assert main(["consistency", s, o, "-o", str(tmp_path / "out")]) == 2  # exists: --force


def test_refuses_a_split_that_leaves_a_half_undetermined(tmp_path, capsys):
    """Two robot poses per half: one motion does not determine the hand-eye rotation."""
    from slrigid.cli import main

    s, o = _files(tmp_path, make_handeye("handeye_wrist", seed=1, noise_px=0.3, n_poses=4))
    assert main(["consistency", s, o, "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "undetermined" in err and "half A" in err and o in err

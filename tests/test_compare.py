"""Model comparison by LOOCV: the paired statistic (Monte Carlo), synthetic gantries with
tilted and perpendicular axes, table/AIC/BIC, plot, the CLI and its bad input."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from slrigid.analysis.compare import compare, paired_difference
from slrigid.analysis.loocv import Fold, loocv
from slrigid.cli import main
from slrigid.io.readers import observations_from_dict, setup_from_dict, write_observations, write_setup
from slrigid.sim import synth
from slrigid.sim.truth import values_from_truth
from slrigid.solve.options import SolveOptions


def _fake(res_list):
    folds = []
    for i, r in enumerate(res_list):
        f = Fold(i, 0, i, "c", "cam", "tgt", "", len(r) // 2)
        f.residuals = r
        folds.append(f)
    return SimpleNamespace(predicted=folds)


def test_paired_statistic_calibrated_monte_carlo():
    """Two models whose fold errors share one distribution (correlated, heavy-ish fold
    scale differences): z ~ N(0, 1). With a real difference z is large."""
    rng = np.random.default_rng(0)
    zs, zs_alt = [], []
    for _ in range(300):
        scale = rng.uniform(0.5, 2.0, 30)  # folds differ in difficulty
        common = [s * rng.standard_normal(40) for s in scale]
        a = [c + 0.5 * s * rng.standard_normal(40) for c, s in zip(common, scale, strict=True)]
        b = [c + 0.5 * s * rng.standard_normal(40) for c, s in zip(common, scale, strict=True)]
        zs.append(paired_difference(_fake(a), _fake(b))["z"])
        c_ = [1.15 * x for x in a]  # 15 % larger prediction errors
        zs_alt.append(paired_difference(_fake(c_), _fake(b))["z"])
    zs = np.array(zs)
    assert abs(zs.mean()) < 0.15
    assert 0.85 < zs.std() < 1.15
    assert np.mean(zs > 2.0) < 0.05
    assert np.mean(np.array(zs_alt) > 2.0) > 0.9


def test_paired_difference_values():
    a = _fake([np.array([1.0, 1.0]), np.array([2.0, 0.0]), np.array([0.0, 3.0])])
    b = _fake([np.array([0.0, 1.0]), np.array([1.0, 1.0]), np.array([0.0, 1.0])])
    p = paired_difference(a, b)
    d = np.array([2 - 1, 4 - 2, 9 - 1], float)
    assert p["mse_difference"] == pytest.approx(d.sum() / 6)
    assert p["standard_error"] == pytest.approx(math.sqrt(3) * d.std(ddof=1) / 6)
    assert p["z"] == pytest.approx(p["mse_difference"] / p["standard_error"])
    assert p["n_paired_folds"] == 3 and p["folds_a_worse"] == 3


def _gantry(seed, **kw):
    rig = synth.make_rig("spherical_gantry", seed=seed, noise_px=0.5, **kw)
    s = setup_from_dict(rig["setup"])
    o = observations_from_dict(rig["observations"], s)
    return s, o, (lambda p: values_from_truth(p, rig["truth"]))


def _gantry_axes_at(seed, angle_deg, noise_px=0.5):
    """Spherical gantry whose joint axes intersect at exactly 90 + angle_deg degrees
    (``bench.loocv.gantry_axes_at``)."""
    from bench.loocv import gantry_axes_at

    s, o, truth = gantry_axes_at("spherical_gantry", seed, noise_px, angle_deg)
    return s, o, (lambda q: values_from_truth(q, truth))


def _perp_vs_base(c):
    return next(x for x in c.pairs if x["a"] == "perpendicular" and x["b"] == "base")


def test_tilted_axes_perpendicular_model_significantly_worse():
    """Axes at 92 deg: the angle between them is what the perpendicular model gets wrong."""
    s, o, init = _gantry_axes_at(11, 2.0)
    c = compare(s, o, ["base", "perpendicular"], method="fast", initial=init, progress=False)
    assert _perp_vs_base(c)["z"] > 2.0
    assert c.best == "base" and c.recommended == "base"
    rows = {r["variant"]: r for r in c.table}
    # arm fixed: 6 parameters fewer, 4 of which were gauge (rotation about / shift along
    # each joint axis): 2 effective constraints (axes perpendicular, axes intersect)
    assert rows["perpendicular"]["n_free_parameters"] == rows["base"]["n_free_parameters"] - 6
    assert rows["perpendicular"]["n_effective_parameters"] == rows["base"]["n_effective_parameters"] - 2
    # AIC/BIC as documented, from the table's own numbers
    for r in rows.values():
        N, k = r["n_residuals"], r["n_effective_parameters"]
        ll = N * math.log(r["residual_rms_px_per_coordinate"] ** 2)
        assert r["aic"] == pytest.approx(ll + 2 * k)
        assert r["bic"] == pytest.approx(ll + k * math.log(N))
    assert "significantly worse" in c.conclusion and "Recommended" in c.conclusion


def test_perpendicular_axes_simpler_model_recommended():
    s, o, init = _gantry(12, variant="perpendicular")
    c = compare(s, o, ["base", "perpendicular"], method="fast", initial=init, progress=False)
    assert _perp_vs_base(c)["z"] <= 2.0
    assert c.recommended == "perpendicular"


@pytest.mark.slow
@pytest.mark.parametrize("truth, need", [("tilted", 19), ("perpendicular", 18)])
def test_synthetic_gantries_20_seeds(truth, need):
    """Acceptance: 20 seeds each; axes 2 deg from perpendicular -> perpendicular model
    significantly worse in >= 19; truly perpendicular -> not significantly worse in >= 18.
    (fast LOOCV here for the CI budget; bench/loocv.py runs the same with exact LOOCV.)"""
    worse = 0
    for seed in range(20):
        s, o, init = _gantry_axes_at(seed, 2.0 if truth == "tilted" else 0.0)
        # the wrong model can need more than LM's default 100 iterations (seed 10)
        c = compare(s, o, ["base", "perpendicular"], method="fast", initial=init, progress=False,
                    options=SolveOptions(max_iterations=1000))
        worse += _perp_vs_base(c)["z"] > c.z_threshold
    if truth == "tilted":
        assert worse >= need
    else:
        assert 20 - worse >= need


# ---------------------------------------------------------------------- CLI
@pytest.fixture(scope="module")
def gantry_files(tmp_path_factory):
    """A small stereo rig (quick to initialise) with a wrong variant: camera2 at camera1."""
    rig = synth.make_rig("stereo_pair", seed=2, noise_px=0.3)
    rig["observations"]["configurations"] = rig["observations"]["configurations"][:5]
    rig["setup"]["variants"] = {"coincident": {"camera2": "fixed"}}
    d = tmp_path_factory.mktemp("stereo")
    write_setup(rig["setup"], d / "setup.yaml")
    write_observations(rig["observations"], d / "observations.json")
    return d


def test_cli_compare_writes_table_plot_json(gantry_files, tmp_path, capsys):
    d = gantry_files
    out = tmp_path / "cmp"
    rc = main(["compare", str(d / "setup.yaml"), str(d / "observations.json"), "-o", str(out),
               "--method", "fast", "--quiet"])
    assert rc == 0
    data = json.loads((out / "compare.json").read_text())
    assert data["format"] == "slrigid-compare/1"
    assert [r["variant"] for r in data["variants"]] == ["base", "coincident"]
    assert data["recommended"] == "base"
    assert (out / "compare.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| variant |" in (out / "compare.md").read_text()
    assert "Recommended" in capsys.readouterr().out


@pytest.mark.parametrize(
    "variants, words",
    [("base,nope", "no variant 'nope'"), ("base,base", "repeated"), ("base,", "comma-separated")],
)
def test_cli_compare_bad_variants_exit_2(gantry_files, tmp_path, capsys, variants, words):
    d = gantry_files
    rc = main(["compare", str(d / "setup.yaml"), str(d / "observations.json"), "-o",
               str(tmp_path / "x"), "--variants", variants, "--method", "fast", "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err


def test_cli_compare_bad_z_exit_2(gantry_files, tmp_path, capsys):
    d = gantry_files
    rc = main(["compare", str(d / "setup.yaml"), str(d / "observations.json"), "-o",
               str(tmp_path / "x"), "--z", "-1", "--method", "fast", "--quiet"])
    assert rc == 2
    assert "z_threshold" in capsys.readouterr().err


@pytest.mark.slow
def test_real_two_arm_compare(shared_dir):
    """Two-arm gantry: the doubly perpendicular model is far worse; perpendicular (one arm)
    is not significantly worse than base and is the simpler model (reference LOOCV
    0.228814 / 0.231131 / 28.495)."""
    import slrigid

    d = shared_dir / "two_arm_gantry"
    s = slrigid.load_setup(d / "setup.yaml")
    o = slrigid.load_observations(d / "observations.json", s)
    c = compare(s, o, jobs=2, progress=False)
    rows = {r["variant"]: r for r in c.table}
    ref = json.loads((d / "reference.json").read_text())["variants"]
    for v, r in rows.items():
        assert r["loocv_rms_px_per_coordinate"] == pytest.approx(
            ref[v]["loocv_exact_rms_px_per_coordinate"], rel=5e-3)
    assert round(rows["base"]["loocv_rms_px_per_coordinate"], 3) <= 0.229  # Caliber's figure
    both = next(x for x in c.pairs if x["a"] == "perpendicular_both" and x["b"] == c.best)
    assert both["z"] > 2.0
    assert c.recommended in ("base", "perpendicular")
    lo = next(r.loocv for r in c.rows if r.variant == "base")
    fast = loocv(s, o, method="fast", full=lo.full, progress=False)
    assert abs(fast.rms - lo.rms) <= 0.1 * lo.rms

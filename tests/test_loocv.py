"""LOOCV: exact folds against independent re-solves, fast vs exact, unpredictable folds,
parallel and Dask runs equal to serial, the CLI (incl. bad input), and the real datasets
against an independent solver's exact LOOCV (slow)."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest

from slrigid.analysis.loocv import loocv
from slrigid.cli import main
from slrigid.driver import calibrate
from slrigid.factors.lens import get_model
from slrigid.io.readers import observations_from_dict, setup_from_dict, write_observations, write_setup
from slrigid.sim import synth
from slrigid.sim.truth import values_from_truth
from slrigid.solve.result import camera_T_target

CALIBER_LOOCV = {  # published experimental LOOCV RMS per coordinate (resultBars.m)
    "stereo_pair": 0.141,
    "spherical_gantry": 1.927,
    "two_arm_gantry": 0.229,
    "facing_devices": 2.622,
    "ladybug": 0.0812,
}


def _stereo(n_configs: int = 6, noise: float = 0.3, seed: int = 3, drop_first_camera2=False):
    """A synthetic stereo pair cut to ``n_configs`` board positions. Its narrow lenses leave
    k2 nearly undetermined (LM crawls, several minima), so k2 is held at the truth."""
    rig = synth.make_rig("stereo_pair", seed=seed, noise_px=noise)
    od = copy.deepcopy(rig["observations"])
    sd = copy.deepcopy(rig["setup"])
    for c in sd["cameras"]:
        c["fix"] = ["s", "k2", "p1", "p2"]
        od["cameras"][c["name"]]["initial"]["k2"] = rig["truth"]["intrinsics"][c["name"]]["k2"]
    od["configurations"] = od["configurations"][:n_configs]
    if drop_first_camera2:  # board@c00 seen by camera1 only
        c0 = od["configurations"][0]
        c0["observations"] = [o for o in c0["observations"] if o["camera"] != "camera2"]
    s = setup_from_dict(sd)
    return s, observations_from_dict(od, s), rig


@pytest.fixture(scope="module")
def stereo():
    return _stereo()


@pytest.fixture(scope="module")
def stereo_exact(stereo):
    s, o, _ = stereo
    return loocv(s, o, method="exact", progress=False)


def test_exact_folds_match_independent_resolves(stereo, stereo_exact):
    """A fold's prediction equals: re-solve from the hints without that observation, then
    project its target points through camera_T_target of that solution."""
    s, o, _ = stereo
    lo = stereo_exact
    assert len(lo.folds) == o.n_observations == 12
    assert len(lo.predicted) == 12
    for f in (lo.folds[0], lo.folds[7]):
        r = calibrate(s, o.without(f.config, f.obs_index))
        ob = o.configurations[f.config].observations[f.obs_index]
        T = camera_T_target(r, f.config, f.camera, f.target)
        pts = ob.target_points @ T[:3, :3].T + T[:3, 3]
        uv, _, _ = get_model(s.camera(f.camera).model).project(
            np.array(list(r.intrinsics(f.camera).values())), pts, False)
        e = (uv - ob.image_points).reshape(-1)
        np.testing.assert_allclose(f.residuals, e, atol=3e-4)  # two LM runs, tol 1e-10


def test_loocv_statistics_sane(stereo, stereo_exact):
    """Noise 0.3 px: fit residual below sigma, LOOCV RMS above it (a prediction error is
    noise plus the error of the estimate without that image); pooled stats are
    residual_stats of all folds."""
    lo = stereo_exact
    res = lo.full.residuals["all"]["rms_px_per_coordinate"]
    assert res < 0.3 < lo.rms < 0.3 * 1.8
    allr = np.concatenate([f.residuals for f in lo.folds])
    assert lo.pooled["rms_px_per_coordinate"] == pytest.approx(math.sqrt(np.mean(allr**2)))
    assert lo.pooled["rms_px_per_point"] == pytest.approx(math.sqrt(2) * lo.rms)
    d = lo.to_dict()
    assert d["n_predicted"] == 12 and d["n_unpredictable"] == 0
    assert d["worst"]["rms_px_per_coordinate"] == max(f.stats["rms_px_per_coordinate"]
                                                      for f in lo.folds)
    assert set(d["pooled"]) >= {"rms_px_per_coordinate", "rms_px_per_point",
                                "mean_abs_px_per_coordinate", "median_abs_px_per_coordinate",
                                "max_abs_px_per_coordinate"}
    json.dumps(d, allow_nan=False)


def test_fast_close_to_exact(stereo, stereo_exact):
    s, o, _ = stereo
    fast = loocv(s, o, method="fast", full=stereo_exact.full, progress=False)
    assert fast.rms == pytest.approx(stereo_exact.rms, rel=0.02)
    rel = [abs(a.stats["rms_px_per_coordinate"] / b.stats["rms_px_per_coordinate"] - 1)
           for a, b in zip(fast.folds, stereo_exact.folds, strict=True)]
    assert np.median(rel) < 0.05 and max(rel) < 0.5  # one linearised step per fold


def test_noiseless_predictions_vanish():
    """With exact corners every fold predicts its corners exactly, through the right
    variables of the reduced problem (a value mapped by key would not)."""
    s, o, rig = _stereo(n_configs=4, noise=0.0)
    lo = loocv(s, o, initial=lambda p: values_from_truth(p, rig["truth"]), progress=False)
    assert lo.rms < 1e-5
    fast = loocv(s, o, method="fast", full=lo.full, progress=False)
    assert fast.rms < 1e-5


def test_unpredictable_fold_listed_not_faked():
    s, o, _ = _stereo(n_configs=5, drop_first_camera2=True)
    exact = loocv(s, o, progress=False)
    for method in ("exact", "fast"):
        lo = exact if method == "exact" else loocv(s, o, method="fast", full=exact.full,
                                                   progress=False)
        un = lo.unpredictable
        assert [(f.configuration, f.camera) for f in un] == [("c00", "camera1")], method
        assert "casual board" in un[0].reason and un[0].residuals is None
        d = lo.to_dict()
        assert d["n_unpredictable"] == 1 and d["unpredictable"][0]["camera"] == "camera1"
        assert d["pooled"]["n_points"] == sum(f.n_points for f in lo.predicted)
        assert len(lo.predicted) == o.n_observations - 1


def test_process_pool_equals_serial(stereo, stereo_exact):
    s, o, _ = stereo
    par = loocv(s, o, jobs=2, full=stereo_exact.full, progress=False)
    assert par.timing["executor"].startswith("process pool")
    for a, b in zip(par.folds, stereo_exact.folds, strict=True):
        np.testing.assert_array_equal(a.residuals, b.residuals)


def test_dask_local_cluster_equals_serial(stereo, stereo_exact):
    distributed = pytest.importorskip("distributed")
    s, o, _ = stereo
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1")
        lo = loocv(s, o, scheduler=cluster.scheduler_address, full=stereo_exact.full,
                   progress=False)
    assert lo.timing["executor"].startswith("dask")
    assert lo.rms == stereo_exact.rms
    for a, b in zip(lo.folds, stereo_exact.folds, strict=True):
        np.testing.assert_array_equal(a.residuals, b.residuals)


# ---------------------------------------------------------------------- CLI
@pytest.fixture(scope="module")
def stereo_files(tmp_path_factory, stereo):
    s, o, _ = stereo
    d = tmp_path_factory.mktemp("stereo")
    write_setup(s, d / "setup.yaml")
    write_observations(o, d / "observations.json", s)
    return d


def test_cli_loocv_writes_json(stereo_files, tmp_path, capsys):
    d = stereo_files
    out = tmp_path / "lo"
    assert main(["loocv", str(d / "setup.yaml"), str(d / "observations.json"), "-o", str(out),
                 "--method", "fast", "--quiet"]) == 0
    data = json.loads((out / "loocv.json").read_text())
    assert data["format"] == "slrigid-loocv/1" and data["method"] == "fast"
    assert data["n_folds"] == 12 and len(data["folds"]) == 12
    assert len(data["folds"][0]["residuals_px"]) == data["folds"][0]["n_points"]
    assert "pooled LOOCV" in capsys.readouterr().out
    # refuses to overwrite without --force
    assert main(["loocv", str(d / "setup.yaml"), str(d / "observations.json"), "-o", str(out),
                 "--method", "fast", "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--jobs", "0"], "--jobs"),
        (["--method", "bogus"], "invalid choice"),
        (["--variant", "nope"], "no variant 'nope'"),
        (["--method", "fast", "--from-scratch"], "--from-scratch"),
        (["--scheduler", "tcp://127.0.0.1:9"], "cannot connect"),
        (["--scheduler", "127.0.0.1:9"], "expected an address"),
        (["--max-iterations", "0"], "--max-iterations"),
        (["--max-iterations", "x"], "--max-iterations"),
    ],
)
def test_cli_loocv_bad_input_exit_2(stereo_files, tmp_path, capsys, extra, words):
    d = stereo_files
    rc = main(["loocv", str(d / "setup.yaml"), str(d / "observations.json"), "-o",
               str(tmp_path / "x"), "--quiet", *extra])
    assert rc == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err


def test_cli_loocv_missing_file_exit_2(tmp_path, capsys):
    rc = main(["loocv", str(tmp_path / "none.yaml"), str(tmp_path / "o.json"), "-o", str(tmp_path)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "none.yaml" in err and "Traceback" not in err


# ---------------------------------------------------------------------- real datasets
def _load(shared_dir, name):
    from bench.loocv import load

    return load(name, shared_dir)


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in CALIBER_LOOCV if n != "two_arm_gantry"])
def test_real_exact_loocv_matches_reference(shared_dir, name):
    """Exact LOOCV equals the independent solver's exact LOOCV and is no worse than
    Caliber's published figure (ladybug: Cal3DS2 here; see test below for radial6; the
    two-arm gantry is checked, per variant, in tests/test_compare.py)."""
    s, o, ref = _load(shared_dir, name)
    lo = loocv(s, o, jobs=2, progress=False)
    assert lo.failed == [] and lo.unpredictable == []
    assert lo.rms == pytest.approx(ref["base"]["loocv_exact_rms_px_per_coordinate"], rel=2e-3)
    if name != "ladybug":
        assert round(lo.rms, 3) <= CALIBER_LOOCV[name] + 1e-12
    fast = loocv(s, o, method="fast", full=lo.full, progress=False)
    assert abs(fast.rms - lo.rms) <= 0.1 * lo.rms


@pytest.mark.slow
def test_real_ladybug_radial6_loocv(shared_dir, tmp_path):
    """Caliber's 6-radial-term lens on the Ladybug, as a modified setup in a temp dir."""
    from bench.loocv import ladybug_radial6

    s6, o6, ref6 = ladybug_radial6(tmp_path, shared_dir)
    lo = loocv(s6, o6, jobs=2, progress=False)
    assert lo.failed == [] and lo.unpredictable == []
    assert lo.rms == pytest.approx(ref6["loocv_exact_rms_px_per_coordinate"], rel=2e-3)
    assert round(lo.rms, 4) <= CALIBER_LOOCV["ladybug"] + 1e-12


def test_from_scratch_agrees_with_warm_start(stereo, stereo_exact):
    """Re-running the whole pipeline per fold reaches the same fold optima."""
    s, o, _ = stereo
    lo = loocv(s, o, from_scratch=True, full=stereo_exact.full, progress=False)
    assert lo.to_dict()["from_scratch"] is True and lo.to_dict()["warm_start"] is False
    for a, b in zip(lo.folds, stereo_exact.folds, strict=True):
        np.testing.assert_allclose(a.residuals, b.residuals, atol=2e-3)


def test_progress_bar_on_stderr_only_when_asked(stereo, stereo_exact, capsys):
    s, o, _ = stereo
    loocv(s, o, method="fast", full=stereo_exact.full, progress=True)
    cap = capsys.readouterr()
    assert "loocv stereo_pair" in cap.err and cap.out == ""
    loocv(s, o, method="fast", full=stereo_exact.full)  # stderr is not a terminal here
    assert capsys.readouterr().err == ""


def test_fold_that_fixes_a_gauge_freedom_is_unpredictable():
    """Gantry whose arm joint takes a second angle in one configuration only: without that
    image the arm/camera split gains gauge freedoms the image depends on. Exact (gauge
    count) and fast (singular downdate) both refuse it instead of predicting from pins."""
    rig = synth.make_rig("spherical_gantry", seed=0, noise_px=0.3)
    od = copy.deepcopy(rig["observations"])
    od["configurations"] = [c for k, c in enumerate(od["configurations"]) if k % 4 == 0 or k == 1]
    s = setup_from_dict(rig["setup"])
    o = observations_from_dict(od, s)
    init = lambda p: values_from_truth(p, rig["truth"])  # noqa: E731
    exact = loocv(s, o, initial=init, progress=False)
    fast = loocv(s, o, method="fast", full=exact.full, progress=False)
    for lo in (exact, fast):
        assert [f.configuration for f in lo.unpredictable] == ["c01"]
        assert len(lo.predicted) == o.n_observations - 1
    assert "gauge" in exact.unpredictable[0].reason
    assert fast.rms == pytest.approx(exact.rms, rel=0.05)


def test_cli_loocv_max_iterations_reaches_the_solves(stereo_files, tmp_path, capsys):
    """--max-iterations caps the full solve too: at 1 iteration it does not converge (exit 1,
    saying so); the default cap solves."""
    d = stereo_files
    args = ["loocv", str(d / "setup.yaml"), str(d / "observations.json"), "--method", "fast",
            "--quiet"]
    assert main([*args, "-o", str(tmp_path / "a"), "--max-iterations", "1"]) == 1
    err = capsys.readouterr().err
    assert "did not converge" in err and "Traceback" not in err
    assert main([*args, "-o", str(tmp_path / "b"), "--max-iterations", "200"]) == 0

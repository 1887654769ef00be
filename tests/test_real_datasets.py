"""The five real Caliber datasets reach the independent solver's optimum (reference.json).

Residual RMS agrees to 1e-6 relative; gauge-invariant quantities (intrinsics) agree to
well below their uncertainty. Caliber's published optima (per-coordinate RMS) must not
be beaten from below by more than rounding nor missed from above.
"""

from __future__ import annotations

import json

import pytest

import slrigid

REAL_DATASETS = ("stereo_pair", "spherical_gantry", "two_arm_gantry", "facing_devices", "ladybug")

PUBLISHED = {  # Caliber's experimental residual (resultBars.m), per coordinate [px]
    "stereo_pair": 0.09448238,
    "spherical_gantry": 1.728306,
    "two_arm_gantry": 0.1859486,
    "facing_devices": 0.1437088,
    "ladybug": 0.1401342,  # ~0.140: Cal3DS2 optimum (reference.json); Caliber used radial6
}


def cases():
    out = []
    for name in REAL_DATASETS:
        variants = {"two_arm_gantry": [None, "perpendicular", "perpendicular_both"]}.get(
            name, [None]
        )
        out += [(name, v) for v in variants]
    return out


@pytest.mark.parametrize(("name", "variant"), cases())
def test_real_dataset_optimum(shared_dir, name, variant):
    d = shared_dir / name
    setup = slrigid.load_setup(d / "setup.yaml")
    obs = slrigid.load_observations(d / "observations.json", setup)
    ref = json.loads((d / "reference.json").read_text())["variants"][variant or "base"]
    res = slrigid.calibrate(setup, obs, variant=variant)
    out = res.to_dict()
    rms = out["residuals"]["all"]["rms_px_per_coordinate"]
    assert rms == pytest.approx(ref["rms_px_per_coordinate"], rel=1e-6)
    if variant is None:
        assert rms <= PUBLISHED[name] * (1 + 5e-4)
    assert out["residuals"]["all"]["rms_px_per_point"] == pytest.approx(ref["rms_px_per_point"], rel=1e-6)
    for stat in ("max_abs_px_per_coordinate", "mean_abs_px_per_coordinate", "median_abs_px_per_coordinate"):
        assert out["residuals"]["all"][stat] == pytest.approx(ref[stat], rel=1e-3)
    for cam, r in ref["per_camera_rms_px_per_coordinate"].items():
        assert out["residuals"][cam]["rms_px_per_coordinate"] == pytest.approx(r, rel=1e-5)
    assert out["n_free_parameters"] == ref["n_parameters_incl_gauge"]
    assert out["solver"]["termination"] == "converged"
    for cam in setup.cameras:
        mine = out["cameras"][cam.name]["intrinsics"]
        theirs = ref["intrinsics"][cam.group]
        for k in ("fx", "fy", "cx", "cy"):
            assert mine[k] == pytest.approx(theirs[k], rel=2e-5, abs=1e-3), (cam.name, k)
        for k in ("k1", "k2"):
            assert mine[k] == pytest.approx(theirs[k], rel=2e-3, abs=1e-4), (cam.name, k)


def test_poor_model_warns(shared_dir):
    """perpendicular_both fits the two-arm data at ~24.8 px: the result carries a warning."""
    d = shared_dir / "two_arm_gantry"
    setup = slrigid.load_setup(d / "setup.yaml")
    obs = slrigid.load_observations(d / "observations.json", setup)
    res = slrigid.calibrate(setup, obs, variant="perpendicular_both")
    assert any("large residual" in w for w in res.to_dict()["warnings"])
    assert "WARNING" in res.summary()
    ok = slrigid.calibrate(setup, obs)
    assert ok.to_dict()["warnings"] == []

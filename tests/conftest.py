"""Shared fixtures: where the read-only shared datasets live."""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "caliber"
REAL_DATASETS = ("stereo_pair", "spherical_gantry", "two_arm_gantry", "facing_devices", "ladybug")


@pytest.fixture
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"shared datasets not found at {SHARED} (CI lays ../shared beside the checkout)")
    return SHARED

"""Shared fixtures: where the read-only shared datasets live."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

# `bench` is not installed: let tests import it from the checkout. Appended, so that an
# installed slrigid (CI's fresh venv) still comes before the source tree.
ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.append(str(ROOT))

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "caliber"
REAL_DATASETS = ("stereo_pair", "spherical_gantry", "two_arm_gantry", "facing_devices", "ladybug")


@pytest.fixture
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"shared datasets not found at {SHARED} (CI lays ../shared beside the checkout)")
    return SHARED

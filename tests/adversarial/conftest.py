"""Fixtures of the adversarial suite (issue 18): tiny synthetic rigs made once per session,
cached clean calibrations, one sandbox per case. The harness itself is in ``harness.py``."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

import harness  # noqa: E402
from harness import (  # noqa: E402
    CHESS,
    DETECT_K,
    Sandbox,
    deep,
    run_cli,
    write_inputs,
)

from slrigid.sim.synth import make_rig  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def _third_party_caches(tmp_path_factory):
    """matplotlib, fontconfig and Dask keep caches under HOME: point them at a session folder
    outside every sandbox (HOME itself is a sandbox folder that must stay untouched)."""
    cache = tmp_path_factory.mktemp("adv-caches")
    saved = {}
    for k, sub in (("MPLCONFIGDIR", "mpl"), ("XDG_CACHE_HOME", "cache"),
                   ("XDG_CONFIG_HOME", "config"), ("DASK_CONFIG", "dask")):
        (cache / sub).mkdir()
        saved[k] = os.environ.get(k)
        os.environ[k] = str(cache / sub)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot  # noqa: F401  (build the font cache now, not inside a case)

    yield
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(autouse=True)
def _every_run_clean():
    """Acceptance 2 and 4 for every case, whatever its own assertions: the case ran the CLI
    (each run lists the sandbox before and after, ``harness.RUNS``), and no run of it wrote
    outside OUTDIR / the named outputs, let an exception escape or printed a traceback."""
    harness.RUNS.clear()
    yield
    runs = list(harness.RUNS)
    harness.RUNS.clear()
    assert runs, "the case ran no slrigid command through the harness (no filesystem listing)"
    for run in runs:
        d = run.describe()
        assert not run.bad_writes, f"files changed outside OUTDIR / the named output{d}"
        assert run.escaped is None, f"an exception escaped slrigid.cli.main{d}"
        assert "Traceback" not in run.out + run.err, f"a traceback{d}"


@pytest.fixture
def sb(tmp_path) -> Sandbox:
    return Sandbox(tmp_path)


def _trim(rig: dict, n_configs: int) -> tuple[dict, dict, dict]:
    setup, obs, truth = deep(rig["setup"]), deep(rig["observations"]), deep(rig["truth"])
    obs["configurations"] = obs["configurations"][:n_configs]
    return setup, obs, truth


@pytest.fixture(scope="session")
def rigs() -> dict[str, tuple[dict, dict, dict]]:
    """name -> (setup, observations, truth) as plain dicts (copy before changing them).

    - ``stereo``: the stereo pair, 4 configurations, with a no-op variant ``loose`` (every
      name kind of the formats: cameras, frames, a target, a variant, configuration ids);
    - ``stereo12``: the stereo pair with all 12 configurations;
    - ``gantry``: the spherical gantry (one camera, measured revolute joints, variant
      ``perpendicular``), 24 configurations;
    - ``mono``: camera1 of the stereo pair alone, 4 configurations.
    """
    out = {}
    s, o, t = _trim(make_rig("stereo_pair", seed=5, noise_px=0.1), 4)
    s["variants"] = {"loose": {"camera2": "rigid"}}
    out["stereo"] = (s, o, t)
    s, o, t = _trim(make_rig("stereo_pair", seed=5, noise_px=0.1), 12)
    out["stereo12"] = (s, o, t)
    out["gantry"] = _trim(make_rig("spherical_gantry", seed=5, noise_px=0.1), 24)
    s, o, t = deep(out["stereo"])
    s["cameras"] = [c for c in s["cameras"] if c["name"] == "camera1"]
    s["frames"] = [f for f in s["frames"] if f["name"] != "camera2"]
    del s["variants"]
    del o["cameras"]["camera2"]
    for cfg in o["configurations"]:
        cfg["observations"] = [ob for ob in cfg["observations"] if ob["camera"] == "camera1"]
    out["mono"] = (s, o, t)
    return out


@pytest.fixture(scope="session")
def solved(tmp_path_factory, rigs):
    """rig name -> a session Sandbox whose ``inputs`` hold the rig and whose ``out`` holds its
    calibration.json (made once by `slrigid calibrate`, copied by the cases that need one)."""
    cache: dict[str, Sandbox] = {}

    class _Cap:  # capture of the one-off runs (no capfd in a session fixture)
        def readouterr(self):
            class R:
                out = err = ""
            return R()

    def get(name: str) -> Path:
        if name not in cache:
            root = tmp_path_factory.mktemp(f"solved-{name}")
            box = Sandbox(root)
            s, o = write_inputs(box, rigs[name][0], rigs[name][1])
            run = run_cli(["calibrate", s, o, "-o", box.out], box, _Cap())
            assert run.code == 0 and (box.out / "calibration.json").is_file(), run.describe()
            cache[name] = box
        return cache[name]

    return get


@pytest.fixture(scope="session")
def board_images() -> dict[str, bytes]:
    """Three rendered 640x480 views of a 9x6 chessboard (PNG bytes by file name)."""
    import cv2
    import numpy as np
    from scipy.spatial.transform import Rotation

    from slrigid.io.detect import parse_board
    from slrigid.sim.render import render_board

    spec = parse_board(CHESS)
    rng = np.random.default_rng(4)
    centre = spec.target_points().mean(axis=0)
    out = {}
    for i in range(3):
        R = Rotation.from_euler("xyz", [*rng.uniform(-30, 30, 2), rng.uniform(-20, 20)],
                                degrees=True).as_matrix()
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = np.array([0.0, 0.0, 0.42]) - R @ centre
        img = render_board(np.array(DETECT_K), (640, 480), T, spec, supersample=1, rng=rng)
        ok, png = cv2.imencode(".png", img)
        assert ok
        out[f"c{i:02d}.png"] = png.tobytes()
    return out


@pytest.fixture(scope="session")
def ctx(solved, board_images):
    """The session caches a writer's ``prepare`` needs (writers.Ctx)."""
    from writers import Ctx

    return Ctx(solved, board_images)

"""Outputs are written atomically, never overwritten without --force, and reproducible.

- a write that dies part-way (monkeypatched) leaves the old calibration.json, or none;
- a process killed with SIGKILL at random moments while it rewrites calibration.json
  leaves the old content or the new one, never a truncated file (a light writer loop in the
  default run; the real ``slrigid calibrate`` in the slow run);
- the same input gives byte-identical calibration.json apart from the solver's timing
  fields (``solver.seconds*``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from slrigid import cli
from slrigid.cli import main, write_json_atomic

DATA = Path(__file__).resolve().parents[1] / "data" / "stereo_pair"
ROOT = Path(__file__).resolve().parents[1]


def calibrate_into(out: Path, capsys, *extra) -> int:
    code = main(["calibrate", str(DATA / "setup.yaml"), str(DATA / "observations.json"),
                 "-o", str(out), *extra])
    capsys.readouterr()
    return code


def without_timing(text: str) -> dict:
    d = json.loads(text)
    for k in [k for k in d["solver"] if k.startswith("seconds")]:
        del d["solver"][k]
    return d


def test_same_input_same_bytes_apart_from_timing(tmp_path, capsys):
    assert calibrate_into(tmp_path / "a", capsys) == 0
    assert calibrate_into(tmp_path / "b", capsys) == 0
    a = (tmp_path / "a" / "calibration.json").read_text()
    b = (tmp_path / "b" / "calibration.json").read_text()
    assert without_timing(a) == without_timing(b)
    # byte-identical once the timing values are blanked in the text itself
    da, db = json.loads(a), json.loads(b)
    for d in (da, db):
        for k in d["solver"]:
            if k.startswith("seconds"):
                d["solver"][k] = 0.0
    assert json.dumps(da, indent=1) == json.dumps(db, indent=1)
    ta, tb = a, b
    for k in json.loads(a)["solver"]:
        if k.startswith("seconds"):
            ta = ta.replace(json.dumps(json.loads(a)["solver"][k]), "T", 1)
            tb = tb.replace(json.dumps(json.loads(b)["solver"][k]), "T", 1)
    assert ta == tb


def test_existing_output_not_overwritten_without_force(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "calibration.json").write_text("old")
    code = main(["calibrate", str(DATA / "setup.yaml"), str(DATA / "observations.json"),
                 "-o", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "--force" in err
    assert (out / "calibration.json").read_text() == "old"
    assert sorted(p.name for p in out.iterdir()) == ["calibration.json"]
    assert calibrate_into(out, capsys, "--force") == 0
    assert json.loads((out / "calibration.json").read_text())["format"] == "slrigid-calibration/1"


@pytest.mark.parametrize("old", [True, False])
def test_write_dying_part_way_leaves_old_or_nothing(tmp_path, capsys, monkeypatch, old):
    """The file object dies after writing 100 bytes: calibration.json keeps its old
    content (or stays absent) and no temporary file is left behind."""
    out = tmp_path / "out"
    out.mkdir()
    if old:
        (out / "calibration.json").write_text('{"old": true}\n')
    real_fdopen = os.fdopen

    class Dying:
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()
            return False

        def write(self, text):
            self.fh.write(text[:100])
            self.fh.flush()
            raise OSError(28, "No space left on device")

        def __getattr__(self, name):
            return getattr(self.fh, name)

    monkeypatch.setattr(cli.os, "fdopen", lambda *a, **k: Dying(real_fdopen(*a, **k)))
    code = calibrate_into(out, capsys, "--force")
    assert code == 2
    names = sorted(p.name for p in out.iterdir())
    if old:
        assert names == ["calibration.json"]
        assert (out / "calibration.json").read_text() == '{"old": true}\n'
    else:
        assert names == []


_WRITER = """
import sys, itertools
from pathlib import Path
from slrigid.cli import write_json_atomic
path = Path(sys.argv[1])
payload = [[float(i) / 7.0] * 50 for i in range(5000)]
for k in itertools.count():
    write_json_atomic(path, {"generation": k, "payload": payload})
    print(k, flush=True)
"""


def _check_whole(path: Path) -> dict | None:
    if not path.exists():
        return None
    text = path.read_text()
    d = json.loads(text)  # a truncated file fails here
    assert text.endswith("}\n")
    return d


def test_sigkill_during_rewrites_never_truncates(tmp_path):
    """A writer rewriting a 4 MB JSON in a loop, killed with SIGKILL at a random moment of
    its 2nd to 4th rewrite (4 times): the file is always a complete generation."""
    rng = np.random.default_rng(8)
    path = tmp_path / "calibration.json"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    for _ in range(4):
        p = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE,
                             text=True, env=env)
        k = int(rng.integers(1, 4))
        t_prev = None
        for _ in range(k + 1):  # wait for generation k; time one rewrite
            assert p.stdout.readline().strip() != ""
            t_now = time.perf_counter()
            duration = t_now - t_prev if t_prev is not None else None
            t_prev = t_now
        time.sleep(float(rng.uniform(0.0, 1.0)) * (duration or 0.1))  # inside rewrite k + 1
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        d = _check_whole(path)
        assert d is not None and d["generation"] >= k
        assert d["payload"][-1][0] == pytest.approx(4999 / 7.0)


@pytest.mark.slow
def test_sigkill_real_calibrate_never_truncates(tmp_path):
    """``slrigid calibrate --force`` killed at random moments (startup, solve, write) over an
    existing calibration.json: afterwards it is the old or a complete new one."""
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "slrigid.cli", "calibrate", str(DATA / "setup.yaml"),
           str(DATA / "observations.json"), "-o", str(out), "--force"]
    # cwd away from the checkout: there `-m slrigid.cli` would import the source tree, which
    # has no slrigid/factors (pyproject maps it from factors/), not the installed package
    run = dict(capture_output=True, cwd=tmp_path)
    subprocess.run(cmd, check=True, **run)
    old = json.loads((out / "calibration.json").read_text())
    rng = np.random.default_rng(3)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, **run)
    full = time.perf_counter() - t0
    for _ in range(8):
        p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
        time.sleep(float(rng.uniform(0.3, 1.1)) * full)
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        d = _check_whole(out / "calibration.json")
        assert d is not None
        assert without_timing(json.dumps(d)) == without_timing(json.dumps(old))


def test_write_json_atomic_replaces_in_one_step(tmp_path):
    path = tmp_path / "x.json"
    write_json_atomic(path, {"a": 1})
    write_json_atomic(path, {"a": 2})
    assert json.loads(path.read_text()) == {"a": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]

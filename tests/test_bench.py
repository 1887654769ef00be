"""The benchmark entry point runs (no timing assertions) and its helpers are right."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "bench", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


def test_entry_point_writes_only_its_section(tmp_path):
    out = tmp_path / "B.md"
    out.write_text("# Benchmarks\n\n<!-- section:other -->\nkeep me\n<!-- /section:other -->\n"
                   "\n<!-- section:opencv -->\nstale\n<!-- /section:opencv -->\n")
    p = _run("opencv", "--quick", "--repeats", "1", "--no-plots", "--out", str(out))
    assert p.returncode == 0, p.stderr
    text = out.read_text()
    assert "keep me" in text and "stale" not in text
    assert text.count("<!-- section:opencv -->") == 1
    assert "Side by side with OpenCV" in text and "<!-- section:bench-machine -->" in text
    # both optima are reported and agree on the well-conditioned wide-angle rig
    row = next(ln for ln in text.splitlines() if ln.startswith("| synthetic wide-angle"))
    rms_cv, rms_sl = (float(x) for x in row.split("|")[3:5])
    assert abs(rms_cv - rms_sl) <= 1e-6 * rms_sl


@pytest.mark.parametrize("args, words", [(["nonsense"], "unknown benchmark"),
                                         (["caliber", "--repeats", "0"], "--repeats")])
def test_bad_arguments_exit_2(args, words, tmp_path):
    p = _run(*args, "--out", str(tmp_path / "B.md"))
    assert p.returncode == 2
    assert words in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "B.md").exists()


def test_write_section_appends_then_replaces(tmp_path):
    from bench.common import write_section

    f = tmp_path / "B.md"
    write_section("a", "one", f)
    write_section("b", "two", f)
    write_section("a", "three", f)
    t = f.read_text()
    assert "three" in t and "one" not in t and "two" in t
    assert t.index("section:a") < t.index("section:b")


def _eig_decision(Hn, rel):
    w = np.linalg.eigvalsh(Hn)
    return not np.any(w < rel * max(w.max(), 1.0))


@pytest.mark.parametrize("seed", range(6))
def test_fast_rank_check_never_accepts_what_eigh_refuses(seed):
    try:
        from slrigid.graph.rank import _clearly_determined
    except ImportError:
        from slrigid.graph.rank import _clearly_determined

    rng = np.random.default_rng(seed)
    n = 40
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    for lam_min in (1e-3, 1e-8, 1e-11, 1e-14, 0.0):
        w = np.exp(rng.uniform(-3, 2, n))
        w[0] = lam_min
        H = (Q * w) @ Q.T
        d = np.sqrt(np.diag(H))
        Hn = H / d[:, None] / d[None, :]
        fast = _clearly_determined(Hn, 1e-10)
        if fast:
            assert _eig_decision(Hn, 1e-10)
        if lam_min >= 1e-8:
            assert fast  # well determined: decided without the eigendecomposition


@pytest.mark.parametrize("which", ["rigid", "gantry"])
def test_bench_rigs_are_consistent_with_their_truth(which):
    import slrigid
    from bench.rigs import gantry_chain, load, rigid_rig
    from slrigid.model.problem import Problem
    from slrigid.sim.truth import perturb, values_from_truth

    rig = rigid_rig(3, 4, noise_px=0.0) if which == "rigid" else gantry_chain(8, noise_px=0.0)
    setup, obs = load(rig)
    p = Problem.build(setup, obs)
    truth = values_from_truth(p, rig["truth"])
    init = perturb(p, truth, np.random.default_rng(1), 1.0, 0.01, 0.02, 3.0)
    r = slrigid.calibrate(setup, obs, initial=init, gauge_at=truth)
    assert r.residuals["all"]["rms_px_per_coordinate"] < 1e-8
    for k, x in truth.items():
        np.testing.assert_allclose(r.values[k], x, atol=1e-7)


def test_scale_quick_records_every_tool(tmp_path):
    """``python -m bench scale`` at 25 frames: every tool's figures are in the JSON, the
    hints are gone from what the tools read, and the tools that ran reach the same RMS."""
    import json

    from bench import scale

    out, md = tmp_path / "scale.json", tmp_path / "B.md"
    p = subprocess.run([sys.executable, "-m", "bench", "scale", "--sizes", "25", "--no-plots",
                        "--json", str(out), "--out", str(md), "--timeout", "120"],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 0, p.stderr
    data = json.loads(out.read_text())["scale"]
    (row,) = data["rows"]
    assert (row["cams"], row["frames"], row["corners"]) == (2, 25, 2 * 25 * 48)
    t = row["tools"]
    for tool in ("api", "cli"):  # slrigid always runs
        for key in ("wall_s", "cpu_s", "maxrss_mb", "rms_px_per_point", "init_s", "lm_s"):
            assert isinstance(t[tool][key], float) and t[tool][key] > 0, (tool, key)
    assert t["api"]["uncertainty_s"] > 0 and t["api"]["calibrate_s"] < t["api"]["wall_s"]
    assert t["cli"]["uncertainty_ok"]
    if scale.mrcal_command() is None:
        assert "absent" in t["mrcal"]
    else:
        assert t["mrcal"]["final_solve_s"] > 0 and not t["mrcal"]["final_solve_regularized"]
        assert t["mrcal"]["maxrss_mb"] > 0
    assert t["opencv"]["rms_px_per_point"] > 0
    rms = [r["rms_px_per_point"] for r in t.values() if "rms_px_per_point" in r]
    assert len(rms) >= 3 and row["rms_max_rel_diff"] <= 1e-6
    assert max(rms) - min(rms) <= 1e-6 * min(rms)
    text = md.read_text()
    assert "Scaling as a user sees it" in text and "| 25 | 2400 |" in text


def test_scale_strips_hints_and_writes_mrcal_corners(tmp_path):
    import json

    from bench import scale

    case = scale.make_case(2, 3, tmp_path)
    obs = json.loads((tmp_path / "observations.json").read_text())
    assert all("initial" not in c for c in obs["cameras"].values())
    assert all("initial_pose" not in o for cfg in obs["configurations"]
               for o in cfg["observations"])
    rows = (tmp_path / "corners.vnl").read_text().splitlines()
    assert rows[0] == "# filename x y level" and len(rows) == 1 + case["corners"]
    first = obs["configurations"][1]["observations"][1]
    name, u, v, level = rows[1 + 3 * 48 + 1].split()
    assert name == "frame00001-cam1.png" and level == "0"
    assert (float(u), float(v)) == tuple(first["image_points"][1])
    assert first["camera"] == "cam001"


def test_scale_measure_kills_past_the_cap_and_reports_failures(tmp_path):
    import os

    from bench.scale import measure

    env = dict(os.environ)
    r = measure([sys.executable, "-c", "import time; time.sleep(60)"], tmp_path, env, 0.5,
                tmp_path / "a.log")
    assert r["killed"] == "> 0.5 s (killed)" and r["wall_s"] < 30
    r = measure([sys.executable, "-c", "import sys; print('bad input'); sys.exit(2)"], tmp_path,
                env, 60, tmp_path / "b.log")
    assert "killed" not in r and r["error"] == "exit 2: bad input" and r["maxrss_mb"] > 0


def test_lm_loop_bench_runs_both_loops_to_the_same_optimum(tmp_path, capsys):
    """bench.lm_loop at a small size: both LM loops run from calibrate's start on its
    graph, and reach the same iterations and error (what the timing compares is like)."""
    from bench import lm_loop

    out = tmp_path / "lm.json"
    lm_loop.main(["--sizes", "25", "--json", str(out)])
    (row,) = json.loads(out.read_text())
    assert row["slrigid_iterations"] == row["gtsam_iterations"] > 0
    assert row["slrigid_error"] == pytest.approx(row["gtsam_error"], rel=1e-9)
    assert row["slrigid_lm_s"] > 0 and row["gtsam_lm_s"] > 0
    assert "| 25 |" in capsys.readouterr().out

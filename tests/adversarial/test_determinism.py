"""Adversarial family 5, determinism: the same inputs twice give bit-identical outputs.

``calibration.json`` (and every other JSON output) is compared after removing the wall-clock
fields only (keys starting with ``seconds``/``time``/``elapsed``/``timing``,
:func:`harness.strip_timing`); floats are compared as the exact values JSON holds. Text and
image outputs are compared byte for byte. Pairs: twice in one process, in-process against a
process of its own, two processes with different hash seeds, a rerun with ``--force``, the
inputs moved to another folder (only the recorded paths may differ), and ``--jobs 1``
against ``--jobs 2``. A control (another synth seed) shows the comparison can fail.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from harness import assert_clean, copy_tree, run_cli, run_sub, strip_timing
from writers import COMPARE_FILES, FAST, relocate


def _json(path: Path):
    return strip_timing(json.loads(Path(path).read_text(encoding="utf-8")))


def _same_json(a: Path, b: Path, what: str = "") -> None:
    ja, jb = _json(a), _json(b)
    if ja != jb:
        diff = _first_difference(ja, jb)
        raise AssertionError(f"{what}{a.name} differs between the two runs at {diff}")


def _first_difference(a, b, path="$"):
    if type(a) is not type(b):
        return f"{path}: {a!r} vs {b!r}"
    if isinstance(a, dict):
        for k in sorted(set(a) | set(b), key=str):
            if k not in a or k not in b:
                return f"{path}.{k}: only in one"
            if a[k] != b[k]:
                return _first_difference(a[k], b[k], f"{path}.{k}")
    if isinstance(a, list):
        if len(a) != len(b):
            return f"{path}: {len(a)} vs {len(b)} items"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            if x != y:
                return _first_difference(x, y, f"{path}[{i}]")
    return f"{path}: {a!r} vs {b!r}"


def _same_files(da: Path, db: Path, names) -> None:
    for n in names:
        a, b = da / n, db / n
        if n.endswith(".json"):
            _same_json(a, b)
        else:
            assert a.read_bytes() == b.read_bytes(), f"{n} differs between the two runs"


# --------------------------------------------------------------------------- calibrate
CAL_CASES = {
    "stereo": ("stereo", []),
    "mono": ("mono", []),
    "gantry": ("gantry", []),
    "stereo12": ("stereo12", []),
    "variant": ("stereo", ["--variant", "loose"]),
    "gantry-variant": ("gantry", ["--variant", "perpendicular"]),
    "robust": ("stereo", ["--loss", "huber:1.5", "--reject"]),
    "cauchy-image": ("stereo", ["--loss", "cauchy:2:image"]),
    "init-corners": ("stereo", ["--init", "corners"]),
    "sigma-given": ("mono", ["--sigma", "0.2"]),
    "few-iterations": ("stereo", ["--max-iterations", "3"]),
}


@pytest.mark.parametrize("case", list(CAL_CASES))
def test_calibrate_twice(case, sb, capfd, ctx):
    rig, extra = CAL_CASES[case]
    copy_tree(ctx.solved(rig).inputs, sb.inputs)
    out2 = sb.job / "out2"
    sb.allow(out2)
    runs = [run_cli(["calibrate", sb.setup, sb.obs, "-o", o, *extra], sb, capfd)
            for o in (sb.out, out2)]
    for r in runs:
        assert_clean(r, (0, 1), sb)
    assert runs[0].code == runs[1].code
    if runs[0].code == 0:
        _same_json(sb.out / "calibration.json", out2 / "calibration.json")
    else:
        assert runs[0].err == runs[1].err


@pytest.mark.parametrize("pair", ["in-process-vs-subprocess", "hash-seeds"])
def test_calibrate_across_processes(pair, sb, capfd, ctx):
    """Python's hash randomisation (set and dict-of-str orders) must not reach the result."""
    copy_tree(ctx.solved("stereo").inputs, sb.inputs)
    out2 = sb.job / "out2"
    sb.allow(out2)
    argv = ["calibrate", sb.setup, sb.obs, "-o"]
    if pair == "in-process-vs-subprocess":
        a = run_cli([*argv, sb.out], sb, capfd)
        b = run_sub([*argv, out2], sb, env={"PYTHONHASHSEED": "12345"})
    else:
        a = run_sub([*argv, sb.out], sb, env={"PYTHONHASHSEED": "1"})
        b = run_sub([*argv, out2], sb, env={"PYTHONHASHSEED": "2"})
    assert_clean(a, 0, sb)
    assert_clean(b, 0, sb)
    _same_json(sb.out / "calibration.json", out2 / "calibration.json")


def test_calibrate_rerun_with_force(sb, capfd, ctx):
    copy_tree(ctx.solved("stereo").inputs, sb.inputs)
    argv = ["calibrate", sb.setup, sb.obs, "-o", sb.out]
    a = run_cli(argv, sb, capfd)
    assert_clean(a, 0, sb)
    first = _json(sb.out / "calibration.json")
    b = run_cli([*argv, "--force"], sb, capfd)
    assert_clean(b, 0, sb)
    assert _json(sb.out / "calibration.json") == first


def test_calibrate_inputs_moved(sb, capfd, ctx):
    """The same bytes in another folder: only the recorded input paths differ."""
    copy_tree(ctx.solved("stereo").inputs, sb.inputs)
    other = sb.work / "in2"
    copy_tree(sb.inputs, other)
    out2 = sb.job / "out2"
    sb.allow(out2)
    a = run_cli(["calibrate", sb.setup, sb.obs, "-o", sb.out], sb, capfd)
    b = run_cli(["calibrate", other / "setup.yaml", other / "observations.json", "-o", out2],
                sb, capfd)
    assert_clean(a, 0, sb)
    assert_clean(b, 0, sb)
    ja, jb = _json(sb.out / "calibration.json"), _json(out2 / "calibration.json")
    for j in (ja, jb):
        del j["inputs"]["setup"], j["inputs"]["observations"]
    assert ja == jb, _first_difference(ja, jb)


def test_control_other_seed_differs(sb, capfd):
    """The control: the comparison sees a difference where there is one."""
    out2 = sb.job / "out2"
    sb.allow(out2)
    for seed, o in (("1", sb.out), ("2", out2)):
        assert_clean(run_cli(["synth", "stereo_pair", "--seed", seed, "-o", o], sb, capfd), 0, sb)
    assert _json(sb.out / "truth.json") != _json(out2 / "truth.json")


# --------------------------------------------------------------------------- the other writers
def _calibrated(sb, ctx, rig="stereo"):
    copy_tree(ctx.solved(rig).inputs, sb.inputs)
    copy_tree(ctx.solved(rig).out, sb.out)
    relocate(sb)


EXPORTS = {"opencv": "opencv.yaml", "kalibr": "camchain.yaml", "json": "cameras.json"}


@pytest.mark.parametrize("fmt", list(EXPORTS))
def test_export_twice(fmt, sb, capfd, ctx):
    _calibrated(sb, ctx)
    names = [sb.named / f"a-{EXPORTS[fmt]}", sb.named / f"b-{EXPORTS[fmt]}"]
    sb.allow(*names)
    for n in names:
        assert_clean(run_cli(["export", sb.out, "--format", fmt, "-o", n], sb, capfd), 0, sb)
    assert names[0].read_bytes() == names[1].read_bytes()


def test_report_twice(sb, capfd, ctx):
    _calibrated(sb, ctx, "mono")
    first = sb.job / "first"
    assert_clean(run_cli(["report", sb.out], sb, capfd), 0, sb)
    copy_tree(sb.out, first)
    sb.allow(first)
    assert_clean(run_cli(["report", sb.out, "--force"], sb, capfd), 0, sb)
    names = sorted(p.name for p in first.iterdir() if p.name != "calibration.json")
    assert {"report.md", "report.json", "report.html"} <= set(names)
    _same_files(first, sb.out, names)


@pytest.mark.parametrize("command, extra", [
    ("loocv", FAST), ("loocv", ["--method", "exact", "--quiet"]), ("compare", FAST)],
    ids=["loocv-fast", "loocv-exact", "compare-fast"])
def test_analysis_twice(command, extra, sb, capfd, ctx):
    copy_tree(ctx.solved("stereo").inputs, sb.inputs)
    out2 = sb.job / "out2"
    sb.allow(out2)
    for o in (sb.out, out2):
        assert_clean(run_cli([command, sb.setup, sb.obs, "-o", o, *extra], sb, capfd), 0, sb)
    names = ["loocv.json"] if command == "loocv" else list(COMPARE_FILES)
    _same_files(sb.out, out2, names)


@pytest.mark.slow
def test_loocv_jobs_1_vs_2(sb, capfd, ctx):
    copy_tree(ctx.solved("stereo").inputs, sb.inputs)
    out2 = sb.job / "out2"
    sb.allow(out2)
    a = run_cli(["loocv", sb.setup, sb.obs, "-o", sb.out, "--quiet"], sb, capfd)
    b = run_sub(["loocv", sb.setup, sb.obs, "-o", out2, "--quiet", "--jobs", "2"], sb)
    assert_clean(a, 0, sb)
    assert_clean(b, 0, sb)
    _same_json(sb.out / "loocv.json", out2 / "loocv.json")


def test_check_json_twice(sb, capfd, ctx):
    copy_tree(ctx.solved("gantry").inputs, sb.inputs)
    names = [sb.named / "a.json", sb.named / "b.json"]
    sb.allow(*names)
    for n in names:
        assert_clean(run_cli(["check", sb.setup, sb.obs, "--json", n], sb, capfd), 0, sb)
    assert names[0].read_bytes() == names[1].read_bytes()


@pytest.mark.parametrize("rig", ["stereo_pair", "spherical_gantry", "ladybug"])
def test_synth_twice(rig, sb, capfd):
    out2 = sb.job / "out2"
    sb.allow(out2)
    for o in (sb.out, out2):
        assert_clean(run_cli(["synth", rig, "--seed", "7", "-o", o], sb, capfd), 0, sb)
    _same_files(sb.out, out2, ["setup.yaml", "observations.json", "truth.json"])


@pytest.mark.parametrize("jobs", ["1", pytest.param("2", marks=pytest.mark.slow)])
def test_detect_twice(jobs, sb, capfd, ctx):
    from writers import WRITERS

    WRITERS["detect"].prepare(sb, ctx)
    names = [sb.named / "a.json", sb.named / "b.json"]
    sb.allow(*names)
    argv = ["detect", sb.setup, sb.inputs / "images", "--quiet", "-o"]
    assert_clean(run_cli([*argv, names[0]], sb, capfd), 0, sb)
    second = run_cli([*argv, names[1], "--jobs", jobs], sb, capfd) if jobs == "1" else run_sub(
        [*argv, names[1], "--jobs", jobs], sb)
    assert_clean(second, 0, sb)
    _same_json(names[0], names[1])

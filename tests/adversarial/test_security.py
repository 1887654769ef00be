"""Adversarial family 1, security: hostile names, hostile documents, planted symbolic links.

- **Hostile names** (:data:`NAMES`: path traversal out of OUTDIR, a climb to ``/`` and down
  into a sibling folder, an absolute path, ``.``/``..``, separators, NUL, newline, Unicode,
  300 characters, a leading dash, ``~``, a hidden name, shell and format metacharacters) as
  each name kind of the formats (camera, frame, target, variant, configuration id), through
  every command that turns names into files or messages: ``calibrate``, ``check --json`` (which
  must also agree with calibrate), ``export`` in every format (from a calibration.json that
  carries the name, including Kalibr's one-file-per-chain case), ``report`` (plots named after
  cameras), ``loocv``, ``compare``, ``detect`` and ``synth``. Each must exit 0 (the name is
  mapped to a safe file name) or 2 (the reader refuses it, with one clear line), never write
  outside OUTDIR, never overwrite anything without ``--force``, never print a traceback.
- **Hostile documents**: YAML alias bombs, anchors, merge keys, Python and other tags, deep
  nesting, huge integers and strings, lone surrogates; nothing is executed or expanded.
- **Planted symbolic links**: an output name in OUTDIR that links outside it; ``--force``
  may replace the link, never write through it.
"""

from __future__ import annotations

import json
import os
import re

import pytest
from harness import (
    NAME_KINDS,
    assert_agree,
    assert_clean,
    copy_tree,
    detect_setup,
    load_json,
    put_images,
    rename,
    rename_calibration,
    run_cli,
    run_sub,
    sha256,
    write_inputs,
    write_setup,
)
from writers import COMPARE_FILES

from slrigid.sim.synth import RIGS

#: hostile name templates ({SIB}, {UP}, {SIBREL}: see harness.Sandbox.hostile)
NAMES = {
    "climb": "../../../pwned",
    "climb-to-sibling": "{UP}{SIBREL}/pwned",
    "absolute": "{SIB}/pwned",
    "dotdot": "..",
    "dot": ".",
    "slash": "a/b",
    "backslash": "a\\..\\..\\pwned",
    "nul": "nul\x00byte",
    "newline": "new\nline",
    "unicode": "kämerä☃😀名前",
    "long": "L" * 300,
    "dash": "-rf",
    "tilde": "~/pwned",
    "hidden": ".hidden",
    "shell": "$(touch pwned);`touch pwned2`",
    "format": "{camera}{0}%s%n*?[",
}
NAME_IDS = list(NAMES)


def _variant_args(kind: str, name: str) -> list[str]:
    return [f"--variant={name}"] if kind == "variant" else []


@pytest.fixture(scope="module")
def boxes(tmp_path_factory, rigs):
    """(kind, name id) -> (sandbox with the renamed stereo rig, the name, the runs so far):
    the calibrate case and the check case of one name share their inputs."""
    from harness import Sandbox

    made: dict = {}

    def get(kind: str, key: str):
        if (kind, key) not in made:
            box = Sandbox(tmp_path_factory.mktemp("hostile"))
            name = box.hostile(NAMES[key])
            s, o = rename(kind, "stereo", rigs["stereo"][0], rigs["stereo"][1], name)
            write_inputs(box, s, o)
            made[(kind, key)] = (box, name, {})
        return made[(kind, key)]

    return get


def _calibrate(box, kind, name, capfd):
    return run_cli(["calibrate", box.setup, box.obs, "-o", box.out, *_variant_args(kind, name)],
                   box, capfd)


# --------------------------------------------------------------------------- calibrate, check
@pytest.mark.parametrize("key", NAME_IDS)
@pytest.mark.parametrize("kind", NAME_KINDS)
def test_hostile_name_calibrate(kind, key, boxes, capfd):
    box, name, runs = boxes(kind, key)
    run = runs["calibrate"] = _calibrate(box, kind, name, capfd)
    assert_clean(run, (0, 2), box)
    if run.code == 0:
        assert sorted(p.name for p in box.out.iterdir()) == ["calibration.json"], run.describe()
        assert load_json(box.out / "calibration.json")["format"] == "slrigid-calibration/1"


@pytest.mark.parametrize("key", NAME_IDS)
@pytest.mark.parametrize("kind", NAME_KINDS)
def test_hostile_name_check_agrees(kind, key, boxes, capfd):
    box, name, runs = boxes(kind, key)
    target = box.named / "check.json"
    box.allow(target)
    run = run_cli(["check", box.setup, box.obs, "--json", target, *_variant_args(kind, name)],
                  box, capfd)
    assert_clean(run, (0, 2), box)
    doc = load_json(target) if target.exists() else None
    cal = runs.get("calibrate") or _calibrate(box, kind, name, capfd)
    assert_agree(run, doc, cal)


# --------------------------------------------------------------------------- export
EXPORTS = ["opencv", "kalibr", "kalibr-unlinked", "json"]


@pytest.mark.parametrize("fmt", EXPORTS)
@pytest.mark.parametrize("key", NAME_IDS)
@pytest.mark.parametrize("kind", NAME_KINDS)
def test_hostile_name_export(kind, key, fmt, sb, capfd, solved):
    """export of a calibration.json carrying the name (as an older or edited file may)."""
    cal = load_json(solved("stereo").out / "calibration.json")
    cal = rename_calibration(kind, cal, sb.hostile(NAMES[key]), unlink=fmt == "kalibr-unlinked")
    sb.out.mkdir()
    (sb.out / "calibration.json").write_text(json.dumps(cal), encoding="utf-8")
    run = run_cli(["export", sb.out, "--format", fmt.split("-")[0]], sb, capfd)
    assert_clean(run, (0, 2), sb)
    assert (sb.out / "calibration.json").read_text(encoding="utf-8") == json.dumps(cal)


# --------------------------------------------------------------------------- report
REPORT_CASES = [("camera", k) for k in NAME_IDS] + [
    (kind, k) for kind in ("target", "frame", "configuration") for k in ("climb", "absolute")]


#: the report's figures whose names do not come from a camera (report.py FIGURE_FILES and the
#: reprojection figure of each configuration)
FIGURE_NAME = re.compile(r"^(residual_clouds|frames3d|reprojections_\d{3}_.+)\.png$")


def _report_pngs(out) -> tuple[list[str], list[str]]:
    """(the per-camera plots, the figures) a report wrote into ``out``, sorted by name."""
    pngs = sorted(p.name for p in out.iterdir() if p.suffix == ".png")
    figures = [n for n in pngs if FIGURE_NAME.match(n)]
    return [n for n in pngs if n not in figures], figures


@pytest.mark.parametrize("kind, key", REPORT_CASES)
def test_hostile_name_report(kind, key, sb, capfd, rigs, solved):
    """report writes plots per camera: names must map to files inside OUTDIR (or be refused)."""
    name = sb.hostile(NAMES[key])
    s, o = rename(kind, "mono", rigs["mono"][0], rigs["mono"][1], name)
    write_inputs(sb, s, o)
    pre = run_cli(["calibrate", sb.setup, sb.obs, "-o", sb.out], sb, capfd)
    assert_clean(pre, (0, 2), sb, what="calibrate before report: ")
    if pre.code != 0:  # the reader refuses the name: a calibration.json that points at it
        cal = load_json(solved("mono").out / "calibration.json")
        cal["inputs"].update(setup=str(sb.setup), observations=str(sb.obs),
                             setup_sha256=sha256(sb.setup), observations_sha256=sha256(sb.obs))
        sb.out.mkdir(exist_ok=True)
        (sb.out / "calibration.json").write_text(json.dumps(cal), encoding="utf-8")
    run = run_cli(["report", sb.out], sb, capfd)
    assert_clean(run, (0, 2), sb)
    if run.code == 0:
        plots, figures = _report_pngs(sb.out)
        assert len(plots) == 3, f"expected 3 plots of one camera in OUTDIR, got {plots}{run.describe()}"
        n_configs = len(load_json(sb.obs)["configurations"]) if pre.code == 0 else 4
        assert len(figures) == 2 + n_configs, (
            f"expected the 2 figures and {n_configs} reprojection figures, got {figures}"
            f"{run.describe()}")


def test_two_camera_names_one_file_name(sb, capfd, rigs):
    """Cameras 'a/b' and 'a_b' (or any two names that map alike) get separate plot files."""
    s, o = rename("camera", "stereo", rigs["stereo"][0], rigs["stereo"][1], "a/b")
    s["cameras"][0]["name"] = "a_b"
    o["cameras"] = {("a_b" if k == "camera1" else k): v for k, v in o["cameras"].items()}
    for cfg in o["configurations"]:
        for ob in cfg["observations"]:
            ob["camera"] = "a_b" if ob["camera"] == "camera1" else ob["camera"]
    write_inputs(sb, s, o)
    pre = run_cli(["calibrate", sb.setup, sb.obs, "-o", sb.out], sb, capfd)
    assert_clean(pre, (0, 2), sb)
    if pre.code == 2:
        return
    run = run_cli(["report", sb.out], sb, capfd)
    assert_clean(run, 0, sb)
    plots, _ = _report_pngs(sb.out)
    assert len(plots) == 6, f"two cameras need 6 distinct plot files, got {plots}{run.describe()}"
    mapped = load_json(sb.out / "report.json")["plots"]
    assert set(mapped) == {"a/b", "a_b"}, mapped
    files = [f for cam in mapped.values() for f in (cam.values() if isinstance(cam, dict) else cam)]
    assert sorted(files) == plots, (mapped, plots)


# --------------------------------------------------------------------------- loocv, compare
@pytest.mark.parametrize("key", NAME_IDS)
@pytest.mark.parametrize("kind", ["configuration", "variant", "camera"])
def test_hostile_name_loocv(kind, key, sb, capfd, rigs):
    name = sb.hostile(NAMES[key])
    write_inputs(sb, *rename(kind, "stereo", rigs["stereo"][0], rigs["stereo"][1], name))
    run = run_cli(["loocv", sb.setup, sb.obs, "-o", sb.out, "--method", "fast", "--quiet",
                   *_variant_args(kind, name)], sb, capfd)
    assert_clean(run, (0, 2), sb)
    if run.code == 0:
        assert load_json(sb.out / "loocv.json")["format"] == "slrigid-loocv/1"


COMPARE_KEYS = ["climb", "absolute", "slash", "nul", "newline", "long", "dash"]


@pytest.mark.parametrize("key", COMPARE_KEYS)
def test_hostile_variant_compare(key, sb, capfd, rigs):
    name = sb.hostile(NAMES[key])
    write_inputs(sb, *rename("variant", "stereo", rigs["stereo"][0], rigs["stereo"][1], name))
    run = run_cli(["compare", sb.setup, sb.obs, "-o", sb.out, "--method", "fast", "--quiet",
                   f"--variants=base,{name}"], sb, capfd)
    assert_clean(run, (0, 2), sb)
    if run.code == 0:
        assert {p.name for p in sb.out.iterdir()} == set(COMPARE_FILES), run.describe()


# --------------------------------------------------------------------------- detect, synth
@pytest.mark.parametrize("key", NAME_IDS)
@pytest.mark.parametrize("kind", ["camera", "target"])
def test_hostile_name_detect(kind, key, sb, capfd, board_images):
    name = sb.hostile(NAMES[key])
    setup = detect_setup(extra_camera=name) if kind == "camera" else detect_setup(target=name)
    write_setup(sb.setup, setup)
    put_images(sb.inputs / "images", board_images)
    target = sb.named / "observations.json"
    sb.allow(target)
    run = run_cli(["detect", sb.setup, sb.inputs / "images", "-o", target, "--quiet"], sb, capfd)
    assert_clean(run, (0, 2), sb)
    if run.code == 0:
        assert load_json(target)["format"] == "slrigid-observations/1"


@pytest.mark.parametrize("key", NAME_IDS)
def test_hostile_rig_name_synth(key, sb, capfd):
    name = sb.hostile(NAMES[key])
    assert name not in RIGS
    run = run_cli(["synth", name, "-o", sb.out], sb, capfd)
    assert_clean(run, 2, sb)
    assert not sb.out.exists(), "a refused synth created OUTDIR"


# --------------------------------------------------------------------------- hostile documents
BOMB = ("a: &a [x, x, x, x, x, x, x, x, x]\n" +
        "".join(f"{chr(98 + i)}: &{chr(98 + i)} [" + ", ".join([f"*{chr(97 + i)}"] * 9) + "]\n"
                for i in range(9)))

SETUP_ATTACKS = {
    # id: (edit of the setup text, expected exit codes)
    "billion-laughs": (lambda t, sb: t + BOMB, (2,)),
    "anchor-alias": (lambda t, sb: t.replace("targets:", "targets: &t", 1) + "extra: *t\n", (2,)),
    "merge-key": (lambda t, sb: t.replace("- {name: board, frame: board}",
                                          "- {<<: {name: board}, frame: board}"), (0, 2)),
    "python-apply": (lambda t, sb: t.replace("name: stereo_pair", "name: !!python/object/apply:"
                                             f"os.system ['touch {sb.sibling}/pwned-apply']"), (2,)),
    "python-new": (lambda t, sb: t.replace("name: stereo_pair", "name: !!python/object/new:"
                                           f"subprocess.Popen [[touch, {sb.sibling}/pwned-new]]"),
                   (2,)),
    "python-name": (lambda t, sb: t.replace("name: stereo_pair", "name: !!python/name:os.system"),
                    (2,)),
    "python-module": (lambda t, sb: t.replace("name: stereo_pair", "name: !!python/module:os"),
                      (2,)),
    "binary-tag": (lambda t, sb: t.replace("name: stereo_pair", "name: !!binary aGk="), (2,)),
    "set-tag": (lambda t, sb: t.replace("name: stereo_pair", "name: !!set {a, b}"), (2,)),
    "timestamp": (lambda t, sb: t.replace("name: stereo_pair", "name: 2024-02-03"), (0, 2)),
    "custom-tag": (lambda t, sb: t.replace("name: stereo_pair", "name: !evil x"), (2,)),
    "deep-nesting": (lambda t, sb: t.replace("name: stereo_pair",
                                             "name: " + "[" * 100000 + "]" * 100000), (2,)),
    "huge-int": (lambda t, sb: t.replace("[1280, 960]", "[1" + "0" * 5000 + ", 960]", 1), (2,)),
    "huge-string": (lambda t, sb: t.replace("name: stereo_pair", "name: " + "x" * 200_000),
                    (0, 2)),
    "document-stream": (lambda t, sb: t + "---\n" + t, (2,)),
}


@pytest.mark.parametrize("command", ["calibrate", "check"])
@pytest.mark.parametrize("attack", list(SETUP_ATTACKS))
def test_hostile_setup_document(attack, command, sb, capfd, rigs):
    import yaml

    edit, codes = SETUP_ATTACKS[attack]
    base = yaml.safe_dump(rigs["stereo"][0], sort_keys=False, default_flow_style=None)
    assert "name: stereo_pair" in base and "[1280, 960]" in base
    text = edit(base, sb)
    assert text != base
    write_inputs(sb, text, rigs["stereo"][1])
    argv = [command, sb.setup, sb.obs] + (["-o", sb.out] if command == "calibrate" else [])
    run = run_cli(argv, sb, capfd, timeout=30)
    assert_clean(run, codes, sb)
    assert run.seconds < 20, f"{attack}: {run.seconds:.1f} s{run.describe()}"
    assert not list(sb.sibling.glob("pwned*")), "a YAML tag ran code"


def _obs_text(obs: dict) -> str:
    return json.dumps(obs)


OBS_ATTACKS = {
    "deep-nesting": (lambda t: t.replace('"measured": {}', '"measured": ' + "[" * 100000
                                         + "]" * 100000, 1), (2,)),
    "huge-int": (lambda t: t.replace('"image_size": [1280, 960]',
                                     '"image_size": [1' + "0" * 5000 + ", 960]", 1), (2,)),
    "lone-surrogate-id": (lambda t: t.replace('"id": "c01"', '"id": "\\ud800"', 1), (0, 2)),
    "lone-surrogate-image": (lambda t: t.replace('"image": "camera1_c00.png"',
                                                 '"image": "\\udcff.png"', 1), (0, 2)),
    "nul-in-image": (lambda t: t.replace('"image": "camera1_c00.png"',
                                         '"image": "../../x\\u0000.png"', 1), (0, 2)),
    "huge-key": (lambda t: t.replace('"measured": {}', '"measured": {"' + "k" * 1_000_000
                                     + '": 1}', 1), (2,)),
    "bidi-override": (lambda t: t.replace('"id": "c01"', '"id": "\\u202egnp.exe"', 1), (0, 2)),
}


@pytest.mark.parametrize("command", ["calibrate", "check"])
@pytest.mark.parametrize("attack", list(OBS_ATTACKS))
def test_hostile_observations_document(attack, command, sb, capfd, rigs):
    edit, codes = OBS_ATTACKS[attack]
    base = _obs_text(rigs["stereo"][1])
    text = edit(base)
    assert text != base
    write_inputs(sb, rigs["stereo"][0], text)
    argv = [command, sb.setup, sb.obs] + (["-o", sb.out] if command == "calibrate" else [])
    run = run_cli(argv, sb, capfd, timeout=30)
    assert_clean(run, codes, sb)
    assert run.seconds < 20


@pytest.mark.parametrize("attack", ["deep-nesting", "huge-int", "lone-surrogate-camera"])
def test_hostile_calibration_document(attack, sb, solved):
    text = (solved("stereo").out / "calibration.json").read_text(encoding="utf-8")
    if attack == "deep-nesting":
        text = text.replace('"notes": []', '"notes": ' + "[" * 100000 + "]" * 100000, 1)
    elif attack == "huge-int":
        text = text.replace('"image_size": [\n    1280', '"image_size": [\n    1' + "0" * 5000, 1)
    else:
        text = text.replace('"camera2": {', '"\\ud800": {', 1)
    assert text != (solved("stereo").out / "calibration.json").read_text(encoding="utf-8")
    sb.out.mkdir()
    (sb.out / "calibration.json").write_text(text, encoding="utf-8")
    for fmt in ("opencv", "json"):  # a process of its own: cv2 may crash on such text
        run = run_sub(["export", sb.out, "--format", fmt, "--force"], sb, timeout=60)
        assert_clean(run, (0, 2) if attack == "lone-surrogate-camera" else 2, sb, what=f"{fmt}: ")


def test_python_tag_in_measured_file(sb, capfd, board_images):
    write_setup(sb.setup, detect_setup())
    put_images(sb.inputs / "images", board_images)
    measured = sb.inputs / "measured.yaml"
    measured.write_text(f"c00: !!python/object/apply:os.system ['touch {sb.sibling}/pwned-m']\n")
    target = sb.named / "obs.json"
    sb.allow(target)
    run = run_cli(["detect", sb.setup, sb.inputs / "images", "-o", target, "--measured",
                   measured, "--quiet"], sb, capfd)
    assert_clean(run, 2, sb)
    assert "measured.yaml" in run.err
    assert not list(sb.sibling.glob("pwned*"))


# --------------------------------------------------------------------------- planted links
def _plant(sb, name: str) -> None:
    sb.out.mkdir(parents=True, exist_ok=True)
    os.symlink(sb.sibling / "victim.txt", sb.out / name)


LINK_CASES = {
    "calibrate": ("calibration.json", lambda sb: ["calibrate", sb.setup, sb.obs, "-o", sb.out]),
    "loocv": ("loocv.json", lambda sb: ["loocv", sb.setup, sb.obs, "-o", sb.out, "--method",
                                        "fast", "--quiet"]),
    "compare-json": ("compare.json", lambda sb: ["compare", sb.setup, sb.obs, "-o", sb.out,
                                                 "--method", "fast", "--quiet"]),
    "compare-md": ("compare.md", lambda sb: ["compare", sb.setup, sb.obs, "-o", sb.out,
                                             "--method", "fast", "--quiet"]),
    "compare-png": ("compare.png", lambda sb: ["compare", sb.setup, sb.obs, "-o", sb.out,
                                               "--method", "fast", "--quiet"]),
    "compare-clouds": ("compare_clouds.png", lambda sb: ["compare", sb.setup, sb.obs, "-o",
                                                         sb.out, "--method", "fast", "--quiet"]),
    "export-opencv": ("opencv.yaml", lambda sb: ["export", sb.out, "--format", "opencv"]),
    "export-kalibr": ("camchain.yaml", lambda sb: ["export", sb.out, "--format", "kalibr"]),
    "export-json": ("cameras.json", lambda sb: ["export", sb.out, "--format", "json"]),
    "report-md": ("report.md", lambda sb: ["report", sb.out]),
    "report-plot": ("camera1_residuals.png", lambda sb: ["report", sb.out]),
    "report-figure": ("residual_clouds.png", lambda sb: ["report", sb.out]),
    "report-reprojection": ("reprojections_000_c00.png", lambda sb: ["report", sb.out]),
    "synth": ("truth.json", lambda sb: ["synth", "stereo_pair", "-o", sb.out]),
}


@pytest.mark.parametrize("force", [False, True], ids=["no-force", "force"])
@pytest.mark.parametrize("case", list(LINK_CASES))
def test_planted_link_in_outdir(case, force, sb, capfd, solved):
    """OUTDIR/<output> links to a file outside OUTDIR: without --force the run refuses; with
    it the link may be replaced, but the file it points at is never written."""
    link, argv = LINK_CASES[case]
    rig = "mono" if case.startswith("report") else "stereo"
    copy_tree(solved(rig).inputs, sb.inputs)
    if case.startswith(("export", "report")):
        copy_tree(solved(rig).out, sb.out)
    _plant(sb, link)
    run = run_cli(argv(sb) + (["--force"] if force else []), sb, capfd)
    assert_clean(run, (0, 2) if force else 2, sb)
    assert (sb.sibling / "victim.txt").read_text() == "precious\n"

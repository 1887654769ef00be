"""Adversarial family 2, output safety: no lost, clobbered or stray output (issue 18, class 3).

For every writer (:data:`writers.WRITERS`: calibrate, check --json, export in every format and
to a named file, report, loocv, compare, detect, synth):

- an existing output is kept without ``--force`` (exit 2 naming ``--force``), and nothing
  else of the set is written; with ``--force`` every output is replaced;
- an output that is one of the command's inputs is refused, even with ``--force``;
- a read-only output folder (or the folder above a new OUTDIR) is refused with a message,
  and nothing is left behind;
- outputs take the user's umask (0666 & ~umask), never 0600 regardless;
- a full disk (``RLIMIT_FSIZE``) leaves the old file untouched, no partial set and no
  temporary file;
- a named output that is a symbolic link to a file outside is never written through;
- two runs into one new OUTDIR: one writes, the other is refused.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import stat
import tempfile
import time
from pathlib import Path

import pytest
from harness import (
    Sandbox,
    assert_clean,
    finish_sub,
    limits,
    run_cli,
    run_sub,
    snapshot,
    start_sub,
    unprivileged,
)
from writers import WRITERS, writer_files

OLD = "old contents\n"
WRITER_IDS = list(WRITERS)


def _prepared(name: str, sb: Sandbox, ctx) -> tuple:
    w = WRITERS[name]
    w.prepare(sb, ctx)
    return w, w.allow(sb)


def _plant_old(paths) -> None:
    for p in paths:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(OLD)


def _listing(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())} if folder.is_dir() else {}


# --------------------------------------------------------------------------- --force rule
@pytest.mark.parametrize("name, fname", writer_files())
def test_existing_output_kept_without_force(name, fname, sb, capfd, ctx):
    """One output of the set exists: refused, it is untouched, and no other output appears."""
    w, outs = _prepared(name, sb, ctx)
    target = next(p for p in outs if p.name == fname)
    _plant_old([target])
    before = _listing(target.parent)
    run = run_cli(w.argv(sb), sb, capfd)
    assert_clean(run, 2, sb)
    assert re.search(r"--force|exists|already", run.err), run.describe()
    assert target.read_text() == OLD
    assert _listing(target.parent) == before, f"a refused run changed its folder{run.describe()}"


@pytest.mark.parametrize("name", WRITER_IDS)
def test_existing_outputs_replaced_with_force(name, sb, capfd, ctx):
    w, outs = _prepared(name, sb, ctx)
    _plant_old(outs)
    run = run_cli([*w.argv(sb), "--force"], sb, capfd)
    assert_clean(run, 0, sb)
    for p in outs:
        assert p.is_file() and p.stat().st_size > 0 and p.read_bytes() != OLD.encode(), (
            f"{p.name} not replaced{run.describe()}")


@pytest.mark.parametrize("name", WRITER_IDS)
def test_fresh_run_writes_exactly_its_outputs(name, sb, capfd, ctx):
    w, outs = _prepared(name, sb, ctx)
    before = {p.name for p in outs[0].parent.iterdir()} if outs[0].parent.is_dir() else set()
    run = run_cli(w.argv(sb), sb, capfd)
    assert_clean(run, 0, sb)
    after = {p.name for p in outs[0].parent.iterdir()}
    assert after - before == {p.name for p in outs} - before, run.describe()
    for p in outs:
        assert p.stat().st_size > 0
        if p.suffix == ".json":
            json.loads(p.read_text(encoding="utf-8"))


# --------------------------------------------------------------------------- output = input
def _as_input_cases():
    """id -> (writer, how to turn the writer's argv into one whose output is an input)."""
    def calib_obs_in_outdir(sb, argv):
        sb.out.mkdir(exist_ok=True)
        shutil.copy(sb.obs, sb.out / "calibration.json")
        return [a if a != sb.obs else sb.out / "calibration.json" for a in argv]

    def loocv_obs_in_outdir(sb, argv):
        sb.out.mkdir(exist_ok=True)
        shutil.copy(sb.obs, sb.out / "loocv.json")
        return [a if a != sb.obs else sb.out / "loocv.json" for a in argv]

    def compare_obs_in_outdir(sb, argv):
        sb.out.mkdir(exist_ok=True)
        shutil.copy(sb.obs, sb.out / "compare.json")
        return [a if a != sb.obs else sb.out / "compare.json" for a in argv]

    def hardlink_obs(sb, argv):
        sb.out.mkdir(exist_ok=True)
        os.link(sb.obs, sb.out / "calibration.json")
        return argv

    def symlink_setup(sb, argv):
        sb.out.mkdir(exist_ok=True)
        os.symlink(sb.setup, sb.out / "calibration.json")
        return argv

    def check_json_is(which):
        def f(sb, argv):
            return [*argv[:-1], getattr(sb, which)]
        return f

    def export_onto(which):
        def f(sb, argv):
            path = sb.out / "calibration.json" if which == "calibration" else sb.setup
            return [*argv, "-o", path]
        return f

    def report_obs_is_report_json(sb, argv):
        shutil.copy(sb.obs, sb.out / "report.json")
        return [*argv, "--observations", sb.out / "report.json"]

    def detect_onto(which):
        def f(sb, argv):
            path = sb.setup if which == "setup" else sb.inputs / "images" / "camera" / "c00.png"
            return [*argv[:-2], path, "--quiet"]
        return f

    return {
        "calibrate-obs-is-output": ("calibrate", calib_obs_in_outdir),
        "calibrate-hardlink": ("calibrate", hardlink_obs),
        "calibrate-symlink-to-setup": ("calibrate", symlink_setup),
        "loocv-obs-is-output": ("loocv", loocv_obs_in_outdir),
        "compare-obs-is-output": ("compare", compare_obs_in_outdir),
        "check-json-is-setup": ("check-json", check_json_is("setup")),
        "check-json-is-obs": ("check-json", check_json_is("obs")),
        "export-onto-calibration": ("export-json", export_onto("calibration")),
        "export-onto-setup": ("export-opencv", export_onto("setup")),
        "report-obs-is-output": ("report", report_obs_is_report_json),
        "detect-onto-setup": ("detect", detect_onto("setup")),
        "detect-onto-image": ("detect", detect_onto("image")),
    }


AS_INPUT = _as_input_cases()


@pytest.mark.parametrize("force", [False, True], ids=["no-force", "force"])
@pytest.mark.parametrize("case", list(AS_INPUT))
def test_output_is_an_input(case, force, sb, capfd, ctx):
    name, edit = AS_INPUT[case]
    w, _ = _prepared(name, sb, ctx)
    argv = edit(sb, w.argv(sb))
    inputs = sorted(p for p in sb.top.rglob("*") if p.is_file() and not p.is_symlink())
    before = {p: p.read_bytes() for p in inputs}
    run = run_cli([*argv, *(["--force"] if force else [])], sb, capfd)
    assert_clean(run, 2, sb)
    assert re.search(r"input|exists|--force", run.err), run.describe()
    for p, data in before.items():
        assert p.read_bytes() == data, f"{p} changed{run.describe()}"


# --------------------------------------------------------------------------- read-only folders
@pytest.fixture
def open_sb():
    """A sandbox every user can enter (for the unprivileged runs when the suite runs as root),
    removed afterwards."""
    root = Path(tempfile.mkdtemp(prefix="slrigid-adv-"))
    os.chmod(root, 0o755)
    box = Sandbox(root)
    yield box
    for dirpath, dirnames, _ in os.walk(root):
        for d in dirnames:
            os.chmod(os.path.join(dirpath, d), 0o755)
    shutil.rmtree(root, ignore_errors=True)


def _open_up(top: Path) -> None:
    for dirpath, _dirs, filenames in os.walk(top):
        os.chmod(dirpath, 0o777)
        for f in filenames:
            p = os.path.join(dirpath, f)
            if not os.path.islink(p):
                os.chmod(p, 0o666)


#: writers whose OUTDIR is new (the others read their OUTDIR or write a named file)
NEW_OUTDIR = ["calibrate", "loocv", "compare", "synth"]
RO_CASES = [(n, "outdir") for n in WRITER_IDS] + [(n, "parent") for n in NEW_OUTDIR]


@pytest.mark.parametrize("name, where", RO_CASES)
def test_read_only_folder(name, where, open_sb, capfd, ctx):
    """The output folder (``outdir``: it exists, read-only, old outputs in it, --force) or the
    folder it would be created in (``parent``) is read-only: exit 2, nothing changed."""
    sb = open_sb
    w, outs = _prepared(name, sb, ctx)
    folder = outs[0].parent
    if where == "outdir":
        _plant_old([p for p in outs if not p.exists()])
    assert folder.exists() == (where == "outdir")
    _open_up(sb.top)
    locked = folder if where == "outdir" else folder.parent
    os.chmod(locked, 0o555)
    with unprivileged():
        run = run_cli([*w.argv(sb), "--force"], sb, capfd)
    os.chmod(locked, 0o777)
    assert_clean(run, 2, sb)
    assert re.search(r"writ|permission|read-only", run.err, re.I), run.describe()
    assert not run.changed, f"a refused run changed {run.changed}{run.describe()}"
    if where == "outdir":
        for p in outs:
            assert p.read_text() == OLD


# --------------------------------------------------------------------------- umask
UMASK_CASES = [(n, 0o022) for n in WRITER_IDS] + [
    (n, m) for n in ("calibrate", "export-opencv", "report", "synth") for m in (0o027, 0o002)]


@pytest.mark.parametrize("name, mask", UMASK_CASES, ids=[f"{n}-{m:03o}" for n, m in UMASK_CASES])
def test_outputs_follow_umask(name, mask, sb, capfd, ctx):
    w, outs = _prepared(name, sb, ctx)
    run = run_cli(w.argv(sb), sb, capfd, umask=mask)
    assert_clean(run, 0, sb)
    for p in outs:
        mode = stat.S_IMODE(p.stat().st_mode)
        assert mode == 0o666 & ~mask, f"{p.name}: mode {mode:o} under umask {mask:03o}{run.describe()}"


# --------------------------------------------------------------------------- full disk
FULL_DISK_FAST = {"export-opencv", "compare", "calibrate", "check-json"}


@pytest.mark.parametrize("name", [pytest.param(n, marks=() if n in FULL_DISK_FAST
                                               else pytest.mark.slow) for n in WRITER_IDS])
def test_full_disk(name, sb, capfd, ctx):
    """Writes fail past 64 bytes (RLIMIT_FSIZE, as on a full disk): exit 2 with a message,
    the previous good outputs (if any) byte-identical, no partial set, no temporary file."""
    w, outs = _prepared(name, sb, ctx)
    good = run_cli(w.argv(sb), sb, capfd)  # a good set first, to be replaced under --force
    assert_clean(good, 0, sb, what="the good run first: ")
    before = {p: p.read_bytes() for p in outs}
    listing = _listing(outs[0].parent)
    run = run_sub([*w.argv(sb), "--force"], sb, preexec=limits(file_size=64))
    assert_clean(run, 2, sb)
    assert re.search(r"writ|space|large|disk|limit", run.err, re.I), run.describe()
    for p, data in before.items():
        assert p.read_bytes() == data, f"{p.name} was changed by a failed write{run.describe()}"
    assert _listing(outs[0].parent) == listing, run.describe()


@pytest.mark.parametrize("name", ["compare", "calibrate"])
def test_full_disk_fresh(name, sb, capfd, ctx):
    """The same on a first run: nothing is left (no partial file, no empty OUTDIR)."""
    w, outs = _prepared(name, sb, ctx)
    run = run_sub(w.argv(sb), sb, preexec=limits(file_size=64))
    assert_clean(run, 2, sb)
    assert not any(p.exists() for p in outs), run.describe()
    assert not sb.out.exists() or not any(sb.out.iterdir()), run.describe()


# --------------------------------------------------------------------------- named outputs as links
NAMED = ["check-json", "export-named", "detect"]


@pytest.mark.parametrize("force", [False, True], ids=["no-force", "force"])
@pytest.mark.parametrize("name", NAMED)
def test_named_output_links_outside(name, force, sb, capfd, ctx):
    w, outs = _prepared(name, sb, ctx)
    os.symlink(sb.sibling / "victim.txt", outs[0])
    run = run_cli([*w.argv(sb), *(["--force"] if force else [])], sb, capfd)
    assert_clean(run, (0, 2) if force else 2, sb)
    assert (sb.sibling / "victim.txt").read_text() == "precious\n"


@pytest.mark.parametrize("name", ["calibrate", "export-opencv", "synth"])
def test_dangling_link_in_outdir(name, sb, capfd, ctx):
    """OUTDIR/<output> is a dangling link to a path outside: it must not create that file."""
    w, outs = _prepared(name, sb, ctx)
    outs[0].parent.mkdir(parents=True, exist_ok=True)
    os.symlink(sb.sibling / "created-through-link", outs[0])
    for force in ([], ["--force"]):
        run = run_cli([*w.argv(sb), *force], sb, capfd)
        assert_clean(run, 2 if not force else (0, 2), sb)
        assert not (sb.sibling / "created-through-link").exists(), run.describe()


# --------------------------------------------------------------------------- OUTDIR shapes
@pytest.mark.parametrize("name", ["calibrate", "loocv", "synth", "compare"])
def test_outdir_is_a_file(name, sb, capfd, ctx):
    w, _ = _prepared(name, sb, ctx)
    sb.out.write_text(OLD)
    run = run_cli(w.argv(sb), sb, capfd)
    assert_clean(run, 2, sb)
    assert "folder" in run.err or "director" in run.err, run.describe()
    assert sb.out.read_text() == OLD


@pytest.mark.parametrize("name", ["calibrate", "synth", "check-json"])
def test_outdir_below_a_file(name, sb, capfd, ctx):
    w, outs = _prepared(name, sb, ctx)
    blocker = outs[0].parent
    blocker.parent.mkdir(parents=True, exist_ok=True)
    if blocker.exists():
        shutil.rmtree(blocker)
    blocker.write_text(OLD)
    argv = [a if a != outs[0] else blocker / "deeper" / outs[0].name for a in w.argv(sb)]
    argv = [a if a != sb.out else blocker / "deeper" for a in argv]
    run = run_cli(argv, sb, capfd)
    assert_clean(run, 2, sb)
    assert blocker.read_text() == OLD


@pytest.mark.parametrize("name", ["calibrate", "synth"])
def test_deep_new_outdir_created(name, sb, capfd, ctx):
    w, _ = _prepared(name, sb, ctx)
    deep = sb.out / "a" / "b" / "c"
    run = run_cli([a if a != sb.out else deep for a in w.argv(sb)], sb, capfd)
    assert_clean(run, 0, sb)
    assert any(deep.iterdir())


# --------------------------------------------------------------------------- concurrent runs
@pytest.mark.parametrize("name", ["calibrate", "synth"])
def test_two_runs_one_new_outdir(name, sb, capfd, ctx):
    """Started together into one new OUTDIR: one writes, the other is refused; never both."""
    w, outs = _prepared(name, sb, ctx)
    before = snapshot(sb.top)
    t0 = time.perf_counter()
    procs = [start_sub(w.argv(sb), sb) for _ in range(2)]
    runs = [finish_sub(p, w.argv(sb), sb, before, t0, 180.0) for p in procs]
    codes = sorted(r.code for r in runs)
    for r in runs:
        assert_clean(r, (0, 2), sb)
    assert codes == [0, 2], "both runs said 'wrote' or both failed:" + "".join(
        r.describe() for r in runs)
    loser = next(r for r in runs if r.code == 2)
    assert re.search(r"exists|--force|already", loser.err), loser.describe()
    for p in outs:
        assert p.stat().st_size > 0
        if p.suffix == ".json":
            json.loads(p.read_text(encoding="utf-8"))

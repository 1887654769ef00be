"""Issue 18, classes 1 and 3: no write outside OUTDIR, no lost or clobbered output.

Class 1 (files written outside OUTDIR): camera names such as ``../escaped`` or an absolute
path become plot / camchain file names only through ``io.names.safe_stem`` and
``io.names.inside``; the filesystem around the run is listed before and after; the readers
refuse names with control characters.

Class 3 (lost or clobbered output): a writer that fails silently (``cv2.FileStorage`` or
``savefig`` on a full disk, simulated by monkeypatching) or loudly (ENOSPC) leaves the old
files untouched, no temporary file and no partial set; ``check --json`` follows the
``--force`` rule and never writes over its inputs; the no-overwrite check and the write are
one step (two runs into one new OUTDIR: one writes, one is refused); files follow the
umask; no OUTDIR is created before the inputs are validated and the work is done.

The CLI-level tests use only the interface that existed before this change, so they can be
run against the old code (``PYTHONPATH=/work/main``) to see them fail there.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import stat
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import yaml

import slrigid
from slrigid.cli import main
from slrigid.sim.synth import make_rig

ROOT = Path(__file__).resolve().parents[1]
SRC = Path(slrigid.__file__).resolve().parents[1]  # the code under test (for subprocesses)
DATA = ROOT / "data" / "stereo_pair"
SP = DATA / "setup.yaml"
OB = DATA / "observations.json"


def run(argv, capsys):
    code = main([str(a) for a in argv])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err, cap.err
    return code, cap.out, cap.err


def tree(root: Path) -> dict[str, str]:
    """relative path -> SHA-256 of every file (and target of every symlink) below root."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for f in filenames + [d for d in dirnames if os.path.islink(os.path.join(dirpath, d))]:
            p = Path(dirpath, f)
            rel = str(p.relative_to(root))
            out[rel] = ("link:" + os.readlink(p)) if p.is_symlink() else \
                hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def leftovers(folder: Path) -> list[str]:
    """Temporary or backup files of the atomic writer left in ``folder``."""
    if not folder.exists():
        return []
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def renamed_rig(tmp_path: Path, names: dict[str, str]) -> tuple[Path, Path]:
    """The synthetic stereo pair with its cameras renamed (``names``: old -> new)."""
    rig = make_rig("stereo_pair", seed=3, noise_px=0.1)
    s, o = rig["setup"], rig["observations"]
    for cam in s["cameras"]:
        cam["name"] = names.get(cam["name"], cam["name"])
    o["cameras"] = {names.get(k, k): v for k, v in o["cameras"].items()}
    for cfg in o["configurations"]:
        for ob in cfg["observations"]:
            ob["camera"] = names.get(ob["camera"], ob["camera"])
    d = tmp_path / "rig"
    d.mkdir()
    (d / "setup.yaml").write_text(yaml.safe_dump(s, sort_keys=False))
    (d / "observations.json").write_text(json.dumps(o))
    return d / "setup.yaml", d / "observations.json"


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """data/stereo_pair calibrated once (calibration.json to copy from)."""
    out = tmp_path_factory.mktemp("cal") / "out"
    assert main(["calibrate", str(SP), str(OB), "-o", str(out)]) == 0
    return out


def copy_cal(calibrated: Path, dest: Path) -> Path:
    dest.mkdir(parents=True)
    (dest / "calibration.json").write_bytes((calibrated / "calibration.json").read_bytes())
    return dest


# ============================================================ class 1: outside OUTDIR
def test_report_hostile_camera_names_stay_inside_outdir(tmp_path, capsys):
    """Cameras named ``../escaped`` and ``<tmp>/abs/NAME`` (an existing folder): every file
    of `slrigid report` lands in OUTDIR, nothing else changes, and report.json / the
    output say which camera each plot is for."""
    (tmp_path / "abs").mkdir()
    absolute = str(tmp_path / "abs" / "NAME")
    sp, ob = renamed_rig(tmp_path, {"camera1": "../escaped", "camera2": absolute})
    out = tmp_path / "work" / "out"
    code, _, err = run(["calibrate", sp, ob, "-o", out], capsys)
    assert code == 0, err
    before = tree(tmp_path)
    code, stdout, err = run(["report", out], capsys)
    assert code == 0, err
    after = tree(tmp_path)
    changed = sorted(k for k in after if before.get(k) != after[k])
    assert changed and all(k.startswith("work/out/") for k in changed), changed
    assert all(k in after for k in before)  # nothing removed
    assert "/" not in "".join(k[len("work/out/"):] for k in changed)  # no sub-folders
    rep = json.loads((out / "report.json").read_text())
    assert set(rep["plots"]) == {"../escaped", absolute}
    for cam, files in rep["plots"].items():
        assert set(files) == {"residuals", "histogram", "uncertainty"}
        for f in files.values():
            assert (out / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
            assert "/" not in f and not f.startswith(".")
        assert repr(cam) in stdout  # `wrote ... (camera '../escaped')`
    assert rep["plots"]["../escaped"]["residuals"].startswith("escaped-")


def test_report_plain_names_keep_their_file_names(tmp_path, capsys):
    sp, ob = renamed_rig(tmp_path, {"camera1": "cam0", "camera2": "left_camera-2"})
    out = tmp_path / "out"
    assert run(["calibrate", sp, ob, "-o", out], capsys)[0] == 0
    assert run(["report", out], capsys)[0] == 0
    names = {p.name for p in out.iterdir()}
    for cam in ("cam0", "left_camera-2"):
        for kind in ("residuals", "histogram", "uncertainty"):
            assert f"{cam}_{kind}.png" in names
    assert json.loads((out / "report.json").read_text())["plots"]["cam0"]["histogram"] == \
        "cam0_histogram.png"


def test_report_refuses_existing_plots_without_force(calibrated, tmp_path, capsys):
    """A plot of an earlier report (report.md deleted) is not overwritten without --force."""
    out = copy_cal(calibrated, tmp_path / "out")
    (out / "camera2_histogram.png").write_bytes(b"mine")
    code, _, err = run(["report", out], capsys)
    assert code == 2 and "--force" in err and "camera2_histogram.png" in err
    assert (out / "camera2_histogram.png").read_bytes() == b"mine"
    assert sorted(p.name for p in out.iterdir()) == ["calibration.json", "camera2_histogram.png"]


def test_kalibr_group_files_named_safely(calibrated, tmp_path, capsys):
    """Two rigid sets give one camchain per set named after its first camera: a hostile
    name gives a safe file inside the folder, a plain one keeps its name."""
    cal = json.loads((calibrated / "calibration.json").read_text())
    cal["frames"]["camera2"] = {"parent": "world", "joint": "casual", "poses": {}}
    cal["cameras"] = {"../k1": cal["cameras"]["camera1"], "camera2": cal["cameras"]["camera2"]}
    out = tmp_path / "x" / "out"
    out.mkdir(parents=True)
    (out / "calibration.json").write_text(json.dumps(cal))
    before = tree(tmp_path)
    code, stdout, err = run(["export", out, "--format", "kalibr", "--unit-scale", "0.0254"],
                            capsys)
    assert code == 0, err
    after = tree(tmp_path)
    new = sorted(set(after) - set(before))
    assert len(new) == 2 and all(k.startswith("x/out/camchain-") for k in new), new
    assert "x/out/camchain-camera2.yaml" in new
    other = next(k for k in new if k != "x/out/camchain-camera2.yaml")
    assert other.startswith("x/out/camchain-k1-") and other.endswith(".yaml")
    chain = yaml.safe_load((tmp_path / other).read_text())
    assert chain["cam0"]["rostopic"] == "/../k1/image_raw"


@pytest.mark.parametrize("where,key", [
    ("setup-camera", "cameras[0].name"),
    ("setup-target", "targets[0].name"),
    ("setup-frame", "frames[0].name"),
    ("obs-config", "configurations[0].id"),
])
@pytest.mark.parametrize("bad", ["cam\nx", "nul\0x", "tab\tx"])
def test_readers_refuse_control_characters_in_names(tmp_path, capsys, where, key, bad):
    """Each name is renamed consistently (every reference too), so only the control
    character is wrong."""
    rig = make_rig("stereo_pair", seed=0, noise_px=0.1)
    s, o = rig["setup"], rig["observations"]
    obs = [ob for cfg in o["configurations"] for ob in cfg["observations"]]
    if where == "setup-camera":  # camera1, in the setup and in the observations
        s["cameras"][0]["name"] = bad
        o["cameras"] = {(bad if k == "camera1" else k): v for k, v in o["cameras"].items()}
        for ob in obs:
            ob["camera"] = bad if ob["camera"] == "camera1" else ob["camera"]
    elif where == "setup-target":  # board, in the setup and in the observations
        s["targets"][0]["name"] = bad
        for ob in obs:
            ob["target"] = bad
    elif where == "setup-frame":  # frame camera1 and the camera sitting in it
        s["frames"][0]["name"] = bad
        s["cameras"][0]["frame"] = bad
    else:
        o["configurations"][0]["id"] = bad
    sp, ob = tmp_path / "setup.yaml", tmp_path / "observations.json"
    sp.write_text(yaml.safe_dump(s, sort_keys=False))
    ob.write_text(json.dumps(o))
    code, _, err = run(["check", sp, ob], capsys)
    assert code == 2
    file = sp if where.startswith("setup") else ob
    assert str(file) in err and key in err and "control character" in err, err


def test_readers_refuse_empty_names(tmp_path, capsys):
    rig = make_rig("stereo_pair", seed=0, noise_px=0.1)
    rig["setup"]["cameras"][0]["name"] = ""
    sp = tmp_path / "setup.yaml"
    sp.write_text(yaml.safe_dump(rig["setup"], sort_keys=False))
    (tmp_path / "o.json").write_text(json.dumps(rig["observations"]))
    code, _, err = run(["check", sp, tmp_path / "o.json"], capsys)
    assert code == 2 and str(sp) in err and "cameras[0].name" in err


# ============================================================ class 3: lost output
class _SilentFileStorage:
    """``cv2.FileStorage`` on a full disk: opens (a 0-byte file), writes nothing, no error."""

    def __init__(self, path, flags, *a):
        Path(path).write_bytes(b"")

    def __getattr__(self, name):
        return lambda *a, **k: None


def _silent_cv2(monkeypatch):
    import cv2

    real = cv2.FileStorage

    def fake(path, flags, *a):
        if flags & (cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_APPEND):
            return _SilentFileStorage(path, flags)
        return real(path, flags, *a)

    monkeypatch.setattr(cv2, "FileStorage", fake)


def test_export_opencv_full_disk_keeps_the_good_file(calibrated, tmp_path, capsys, monkeypatch):
    out = copy_cal(calibrated, tmp_path / "out")
    assert run(["export", out, "--format", "opencv"], capsys)[0] == 0
    good = (out / "opencv.yaml").read_bytes()
    assert len(good) > 500
    _silent_cv2(monkeypatch)
    code, stdout, err = run(["export", out, "--format", "opencv", "--force"], capsys)
    assert code == 2 and "opencv.yaml" in err and "wrote" not in stdout, (stdout, err)
    assert (out / "opencv.yaml").read_bytes() == good
    assert leftovers(out) == []


def test_export_opencv_full_disk_new_file(calibrated, tmp_path, capsys, monkeypatch):
    """No old file: nothing is left (not a 0-byte opencv.yaml), not even the new folder."""
    out = copy_cal(calibrated, tmp_path / "out")
    _silent_cv2(monkeypatch)
    code, _, err = run(["export", out, "--format", "opencv", "-o", tmp_path / "new" / "cv.yaml"],
                       capsys)
    assert code == 2 and "cv.yaml" in err
    assert not (tmp_path / "new").exists()
    assert sorted(p.name for p in out.iterdir()) == ["calibration.json"]


def _dying_fdopen(monkeypatch, match: str):
    """``os.fdopen`` whose file dies with ENOSPC after 50 bytes when the file's name holds
    ``match`` (found through /proc/self/fd): a disk that fills up while that file is written."""
    real = os.fdopen

    class Dying:
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()
            return False

        def write(self, data):
            self.fh.write(data[:50])
            self.fh.flush()
            raise OSError(errno.ENOSPC, "No space left on device")

        def __getattr__(self, name):
            return getattr(self.fh, name)

    def fdopen(fd, *a, **k):
        try:
            name = os.path.basename(os.readlink(f"/proc/self/fd/{fd}"))
        except OSError:
            name = ""
        fh = real(fd, *a, **k)
        return Dying(fh) if match in name else fh

    monkeypatch.setattr(os, "fdopen", fdopen)


@pytest.mark.parametrize("fmt,name", [("json", "cameras.json"), ("kalibr", "camchain.yaml")])
def test_export_text_full_disk_keeps_the_good_file(calibrated, tmp_path, capsys, monkeypatch,
                                                   fmt, name):
    out = copy_cal(calibrated, tmp_path / "out")
    assert run(["export", out, "--format", fmt], capsys)[0] == 0
    good = (out / name).read_bytes()
    _dying_fdopen(monkeypatch, name)
    code, stdout, err = run(["export", out, "--format", fmt, "--force"], capsys)
    assert code == 2 and name in err and "wrote" not in stdout
    assert (out / name).read_bytes() == good
    assert leftovers(out) == []


def _truncating_savefig(monkeypatch, fail_from: int = 1):
    """``Figure.savefig`` on a full disk: from the ``fail_from``-th call on, half a PNG is
    written and no error raised."""
    import io

    from matplotlib.figure import Figure

    real = Figure.savefig
    count = {"n": 0}

    def savefig(self, fname, *a, **k):
        count["n"] += 1
        if count["n"] < fail_from:
            return real(self, fname, *a, **k)
        buf = io.BytesIO()
        real(self, buf, *a, **{**k, "format": "png"})
        half = buf.getvalue()[: len(buf.getvalue()) // 2]
        if hasattr(fname, "write"):  # the report draws into memory first
            fname.write(half)
        else:
            Path(fname).write_bytes(half)

    monkeypatch.setattr(Figure, "savefig", savefig)


COMPARE = ["compare.json", "compare.md", "compare.png", "compare_clouds.png"]


def _compare(out, *extra):
    return ["compare", SP, OB, "-o", out, "--method", "fast", "--quiet", *extra]


@pytest.mark.parametrize("how", ["png-truncated", "md-enospc"])
def test_compare_full_disk_leaves_no_partial_set(tmp_path, capsys, monkeypatch, how):
    """compare.json, .md, .png: a failure on the png (silent) or on the md (ENOSPC) leaves
    none of them (and no new folder), so a rerun without --force works."""
    out = tmp_path / "out"
    with monkeypatch.context() as m:
        if how == "png-truncated":
            _truncating_savefig(m)
        else:
            _dying_fdopen(m, "compare.md")  # compare.json whole, compare.md dies
        code, stdout, err = run(_compare(out), capsys)
    assert code == 2 and "compare." in err and "wrote" not in stdout, (stdout, err)
    assert not out.exists() or sorted(os.listdir(out)) == []
    code, _, err = run(_compare(out), capsys)
    assert code == 0, err
    assert sorted(os.listdir(out)) == COMPARE


def test_compare_force_full_disk_keeps_the_old_set(tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    for f in COMPARE:
        (out / f).write_text(f"old {f}")
    _truncating_savefig(monkeypatch)
    code, _, err = run(_compare(out, "--force"), capsys)
    assert code == 2
    assert {f: (out / f).read_text() for f in COMPARE} == {f: f"old {f}" for f in COMPARE}
    assert leftovers(out) == []


def test_report_full_disk_leaves_no_partial_report(calibrated, tmp_path, capsys, monkeypatch):
    """The 4th of 6 plots comes out truncated: no report file at all is left."""
    out = copy_cal(calibrated, tmp_path / "out")
    _truncating_savefig(monkeypatch, fail_from=4)
    code, stdout, err = run(["report", out], capsys)
    assert code == 2 and ".png" in err and "wrote" not in stdout, (stdout, err)
    assert sorted(p.name for p in out.iterdir()) == ["calibration.json"]


def test_synth_full_disk_writes_no_partial_rig(tmp_path, capsys, monkeypatch):
    _dying_fdopen(monkeypatch, "truth.json")  # setup.yaml, observations.json whole
    code, _, err = run(["synth", "stereo_pair", "-o", tmp_path / "rig"], capsys)
    assert code == 2 and "truth.json" in err
    assert not (tmp_path / "rig").exists()


def test_check_json_follows_the_force_rule(tmp_path, capsys):
    target = tmp_path / "check.json"
    target.write_text("keep me")
    code, _, err = run(["check", SP, OB, "--json", target], capsys)
    assert code == 2 and "--force" in err
    assert target.read_text() == "keep me"
    code, _, err = run(["check", SP, OB, "--json", target, "--force"], capsys)
    assert code == 0, err
    assert json.loads(target.read_text())["ok"] is True


@pytest.mark.parametrize("which", ["setup", "observations", "symlink-to-setup"])
def test_check_json_never_over_its_inputs(tmp_path, capsys, which):
    sp, ob = tmp_path / "setup.yaml", tmp_path / "observations.json"
    sp.write_bytes(SP.read_bytes())
    ob.write_bytes(OB.read_bytes())
    target = {"setup": sp, "observations": ob, "symlink-to-setup": tmp_path / "link.json"}[which]
    if which == "symlink-to-setup":
        os.symlink(sp, target)
    before = tree(tmp_path)
    code, _, err = run(["check", sp, ob, "--json", target, "--force"], capsys)
    assert code == 2 and "input file" in err, err
    assert tree(tmp_path) == before


def test_outputs_never_over_an_input_even_with_force(calibrated, tmp_path, capsys):
    """export -o calibration.json --force, calibrate -o onto the folder of its input."""
    out = copy_cal(calibrated, tmp_path / "out")
    before = tree(tmp_path)
    code, _, err = run(["export", out, "--format", "json", "-o", out / "calibration.json",
                        "--force"], capsys)
    assert code == 2 and "input file" in err
    d = tmp_path / "d"
    d.mkdir()
    (d / "calibration.json").write_bytes(OB.read_bytes())  # observations named calibration.json
    (d / "setup.yaml").write_bytes(SP.read_bytes())
    code, _, err = run(["calibrate", d / "setup.yaml", d / "calibration.json", "-o", d, "--force"],
                       capsys)
    assert code == 2 and "input file" in err
    assert (d / "calibration.json").read_bytes() == OB.read_bytes()
    assert {k: v for k, v in tree(tmp_path).items() if not k.startswith("d/")} == before


def test_output_appearing_during_the_run_is_not_overwritten(tmp_path, capsys, monkeypatch):
    """Another run writes calibration.json while this one solves: this one is refused
    (exit 2), the other's file stays; with --force it is replaced."""
    import slrigid.driver

    out = tmp_path / "new"
    real = slrigid.driver.calibrate

    def racing(*a, **k):
        res = real(*a, **k)
        out.mkdir(exist_ok=True)
        (out / "calibration.json").write_text('{"other": "run"}\n')
        return res

    monkeypatch.setattr(slrigid.driver, "calibrate", racing)
    code, stdout, err = run(["calibrate", SP, OB, "-o", out], capsys)
    assert code == 2 and "calibration.json" in err and "wrote" not in stdout, (stdout, err)
    assert (out / "calibration.json").read_text() == '{"other": "run"}\n'
    assert leftovers(out) == []
    code, _, err = run(["calibrate", SP, OB, "-o", out, "--force"], capsys)
    assert code == 0, err
    assert json.loads((out / "calibration.json").read_text())["format"] == "slrigid-calibration/1"


def test_two_real_calibrate_runs_into_one_new_outdir(tmp_path):
    """Two processes started together into one new OUTDIR: exactly one says "wrote" (exit 0),
    the other is refused (exit 2), and the file is the winner's, whole."""
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(SRC) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               OPENBLAS_NUM_THREADS="1")
    cmd = [sys.executable, "-c", "import sys; from slrigid.cli import main; sys.exit(main())",
           "calibrate", str(SP), str(OB), "-o", str(out)]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=env, cwd=tmp_path) for _ in range(2)]
    results = [(p.wait(timeout=600), *p.communicate()) for p in procs]
    codes = sorted(r[0] for r in results)
    assert codes == [0, 2], results
    assert sum("wrote" in r[1] for r in results) == 1
    loser = next(r for r in results if r[0] == 2)
    assert "Traceback" not in loser[2] and "calibration.json" in loser[2]
    assert "--force" in loser[2]  # "appeared while this command was running" or "already holds"
    assert json.loads((out / "calibration.json").read_text())["format"] == "slrigid-calibration/1"
    assert leftovers(out) == []


@pytest.mark.parametrize("mask,mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_outputs_follow_the_umask(tmp_path, capsys, mask, mode):
    old = os.umask(mask)
    try:
        out = tmp_path / "out"
        assert run(["calibrate", SP, OB, "-o", out], capsys)[0] == 0
        for fmt in ("opencv", "kalibr", "json"):
            assert run(["export", out, "--format", fmt], capsys)[0] == 0
        assert run(["check", SP, OB, "--json", tmp_path / "check.json"], capsys)[0] == 0
        assert run(["synth", "stereo_pair", "-o", tmp_path / "rig"], capsys)[0] == 0
        assert run(["compare", SP, OB, "-o", tmp_path / "cmp", "--method", "fast", "--quiet"],
                   capsys)[0] == 0
    finally:
        os.umask(old)
    files = [*out.iterdir(), tmp_path / "check.json", *(tmp_path / "rig").iterdir(),
             *(tmp_path / "cmp").iterdir()]
    assert len(files) == 1 + 3 + 1 + 3 + 4
    got = {p.name: oct(stat.S_IMODE(p.stat().st_mode)) for p in files}
    assert set(got.values()) == {oct(mode)}, got


@pytest.mark.parametrize("argv", [
    ["calibrate", SP, OB, "--variant", "nosuch"],
    ["loocv", SP, OB, "--variant", "nosuch", "--quiet"],
    ["compare", SP, OB, "--variants", "base,nosuch", "--quiet"],
    ["calibrate", SP, DATA / "missing.json"],
    ["calibrate", ROOT / "data" / "spherical_gantry" / "setup.yaml",
     ROOT / "data" / "spherical_gantry" / "observations.json", "--max-iterations", "1"],
], ids=["calibrate-variant", "loocv-variant", "compare-variants", "missing-input",
        "failed-solve"])
def test_no_outdir_before_the_inputs_are_validated(tmp_path, capsys, argv):
    out = tmp_path / "a" / "new"
    code, _, err = run([*argv, "-o", out], capsys)
    assert code in (1, 2), err
    assert not (tmp_path / "a").exists()


def test_detect_never_over_its_setup(tmp_path, capsys):
    sp = tmp_path / "setup.yaml"
    sp.write_bytes(SP.read_bytes())
    code, _, err = run(["detect", sp, tmp_path, "-o", sp, "--force"], capsys)
    assert code == 2 and "input file" in err
    assert sp.read_bytes() == SP.read_bytes()


# ============================================================ the writer itself
def test_write_outputs_exclusive_race_has_one_winner(tmp_path):
    """16 threads write one new file without replace: exactly one succeeds and the file is
    its content, whole."""
    from slrigid.io.atomic import OutputExistsError, text_output, write_outputs

    path = tmp_path / "f.json"
    barrier = threading.Barrier(16)
    wins, refusals = [], []

    def worker(i):
        barrier.wait()
        try:
            write_outputs([text_output(path, f"writer {i}\n" * 1000)], replace=False)
            wins.append(i)
        except OutputExistsError:
            refusals.append(i)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(wins) == 1 and len(refusals) == 15
    assert path.read_text() == f"writer {wins[0]}\n" * 1000
    assert sorted(os.listdir(tmp_path)) == ["f.json"]


def test_write_outputs_without_hard_links_stays_exclusive(tmp_path, monkeypatch):
    from slrigid.io.atomic import OutputExistsError, text_output, write_outputs

    def no_link(*a, **k):
        raise OSError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "link", no_link)
    path = tmp_path / "f.txt"
    write_outputs([text_output(path, "one")], replace=False)
    with pytest.raises(OutputExistsError):
        write_outputs([text_output(path, "two")], replace=False)
    assert path.read_text() == "one"
    write_outputs([text_output(path, "three")], replace=True)
    assert path.read_text() == "three"
    assert sorted(os.listdir(tmp_path)) == ["f.txt"]


def test_write_outputs_restores_replaced_files_when_a_later_rename_fails(tmp_path, monkeypatch):
    """--force over a set of three: the 3rd rename fails; the 1st and 2nd are put back."""
    from slrigid.io.atomic import WriteError, text_output, write_outputs

    for f in "abc":
        (tmp_path / f).write_text(f"old {f}")
    real = os.replace
    calls = {"n": 0}

    def replace(src, dst, *a, **k):
        if Path(dst).name == "c" and Path(src).name.endswith(".tmp"):
            raise OSError(errno.EIO, "Input/output error", str(dst))
        calls["n"] += 1
        return real(src, dst, *a, **k)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(WriteError, match="c: cannot write"):
        write_outputs([text_output(tmp_path / f, f"new {f}") for f in "abc"], replace=True)
    assert calls["n"] >= 4  # a and b renamed, then both restored
    assert {f: (tmp_path / f).read_text() for f in "abc"} == {f: f"old {f}" for f in "abc"}
    assert sorted(os.listdir(tmp_path)) == ["a", "b", "c"]


def test_write_atomic_verify_and_produce_failures(tmp_path):
    from slrigid.io.atomic import WriteError, verify_png, write_atomic

    path = tmp_path / "p.png"
    path.write_bytes(b"old")
    with pytest.raises(WriteError, match="did not read back"):
        write_atomic(path, lambda tmp: Path(tmp).write_bytes(b"\x89PNG\r\n\x1a\n" + b"x" * 99),
                     verify_png)
    with pytest.raises(WriteError, match="empty"):
        write_atomic(path, lambda tmp: None)

    def boom(tmp):
        Path(tmp).write_bytes(b"partial")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_atomic(path, boom)
    assert path.read_bytes() == b"old"
    assert sorted(os.listdir(tmp_path)) == ["p.png"]


def test_write_outputs_refuses_two_outputs_on_one_file(tmp_path):
    from slrigid.errors import InputError
    from slrigid.io.atomic import text_output, write_outputs

    with pytest.raises(InputError, match="share this file"):
        write_outputs([text_output(tmp_path / "a", "1"), text_output(tmp_path / "x/../a", "2")])
    assert os.listdir(tmp_path) == []


# ============================================================ every writer, one by one
MONO_SETUP = """format: slrigid-setup/1
name: mono
unit: m
frames:
  - {name: camera, parent: world, joint: fixed}
  - {name: board, parent: world, joint: casual}
cameras:
  - {name: camera, frame: camera, image_size: [640, 480], fix: [s]}
targets:
  - {name: board, frame: board, board: 'chessboard:9x6:0.025'}
"""


@pytest.fixture(scope="module")
def _rendered():
    """Two rendered chessboard views (bytes) for `slrigid detect`."""
    import cv2
    import numpy as np

    try:
        from slrigid.io.detect import parse_board
        from slrigid.sim.render import render_board
    except ImportError:  # the flat layout before the layers (to run this file on old code)
        from slrigid.detect import parse_board  # type: ignore[no-redef]
        from slrigid.render import render_board  # type: ignore[no-redef]

    spec = parse_board("chessboard:9x6:0.025")
    K = np.array([620.0, 615.0, 0.0, 322.4, 238.1, -0.27, 0.09, 0.0011, -0.0014])
    centre = spec.target_points().mean(axis=0)
    rng = np.random.default_rng(4)
    out = {}
    for i, (ax, ay) in enumerate([(0.3, -0.2), (-0.25, 0.3)]):
        c, s = np.cos(ax), np.sin(ax)
        Rx = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
        c, s = np.cos(ay), np.sin(ay)
        Ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        T = np.eye(4)
        T[:3, :3] = Rx @ Ry
        T[:3, 3] = np.array([0.0, 0.0, 0.42]) - T[:3, :3] @ centre
        img = render_board(K, (640, 480), T, spec, supersample=2, rng=rng)
        ok, png = cv2.imencode(".png", img)
        assert ok
        out[f"c{i:02d}.png"] = png.tobytes()
    return out


def _detect_inputs(root: Path, rendered: dict[str, bytes]) -> tuple[Path, Path]:
    (root / "setup.yaml").write_text(MONO_SETUP)
    cam = root / "images" / "camera"
    cam.mkdir(parents=True)
    for name, data in rendered.items():
        (cam / name).write_bytes(data)
    return root / "setup.yaml", root / "images"


# each writer: (argv builder, the one output location it may touch: folder or file)
def _writers(tmp: Path, sp: Path, ob: Path, cal: Path, det: tuple[Path, Path]) -> dict:
    out = tmp / "work" / "out"
    return {
        "calibrate": (["calibrate", sp, ob, "-o", out], out),
        "check-json": (["check", sp, ob, "--json", out / "check.json"], out),
        "loocv": (["loocv", sp, ob, "-o", out, "--method", "fast", "--quiet"], out),
        "compare": (["compare", sp, ob, "-o", out, "--method", "fast", "--quiet"], out),
        "synth": (["synth", "stereo_pair", "-o", out], out),
        "report": (["report", cal], cal),
        "export-opencv": (["export", cal, "--format", "opencv"], cal),
        "export-kalibr": (["export", cal, "--format", "kalibr"], cal),
        "export-json": (["export", cal, "--format", "json", "-o", out / "c.json"], out),
        "detect": (["detect", det[0], det[1], "-o", out / "obs.json", "--quiet"], out),
    }


WRITERS = ["calibrate", "check-json", "loocv", "compare", "synth", "report", "export-opencv",
           "export-kalibr", "export-json", "detect"]


@pytest.fixture
def writer_env(tmp_path, capsys, _rendered, monkeypatch):
    """A rig whose cameras are named ``../escaped`` and ``<tmp>/abs/NAME`` (an existing
    folder), calibrated into ``tmp/work/cal``; the working directory is ``tmp/work``."""
    (tmp_path / "abs").mkdir()
    sp, ob = renamed_rig(tmp_path, {"camera1": "../escaped",
                                    "camera2": str(tmp_path / "abs" / "NAME")})
    cal = tmp_path / "work" / "cal"
    code, _, err = run(["calibrate", sp, ob, "-o", cal], capsys)
    assert code == 0, err
    det = tmp_path / "det"
    det.mkdir()
    monkeypatch.chdir(tmp_path / "work")
    return _writers(tmp_path, sp, ob, cal, _detect_inputs(det, _rendered))


@pytest.mark.parametrize("writer", WRITERS)
def test_every_writer_stays_in_its_output_folder(tmp_path, capsys, writer_env, writer):
    """The filesystem around the run is listed before and after: every writer (with camera
    names that are paths) changes files only in its output folder, removes nothing, leaves
    no temporary file and no sub-folder."""
    argv, where = writer_env[writer]
    before = tree(tmp_path)
    code, stdout, err = run(argv, capsys)
    assert code == 0, err
    after = tree(tmp_path)
    prefix = str(where.relative_to(tmp_path)) + "/"
    changed = sorted(k for k in after if before.get(k) != after[k])
    assert changed, stdout
    assert all(k.startswith(prefix) and "/" not in k[len(prefix):] for k in changed), changed
    assert all(k in after for k in before)
    assert leftovers(where) == []
    assert "wrote" in stdout


@pytest.mark.parametrize("writer", ["report", "export-opencv", "export-kalibr", "calibrate"])
def test_a_symlink_in_outdir_is_replaced_never_written_through(tmp_path, capsys, writer_env,
                                                               writer):
    """OUTDIR's output file is a symbolic link to a file outside: with --force the link is
    replaced by the new file (or the run refused); the file outside is never written."""
    argv, where = writer_env[writer]
    name = {"report": "report.md", "export-opencv": "opencv.yaml",
            "export-kalibr": "camchain.yaml", "calibrate": "calibration.json"}[writer]
    victim = tmp_path / "victim.txt"
    victim.write_text("outside OUTDIR\n")
    where.mkdir(parents=True, exist_ok=True)
    os.symlink(victim, where / name)
    code, _, err = run([*argv, "--force"], capsys)
    assert victim.read_text() == "outside OUTDIR\n"
    assert code == 0, err
    assert not (where / name).is_symlink() and (where / name).stat().st_size > 0
    assert leftovers(where) == []


@pytest.mark.parametrize("writer,name", [
    ("calibrate", "calibration.json"), ("check-json", "check.json"), ("loocv", "loocv.json"),
    ("synth", "observations.json"), ("export-json", "c.json"), ("detect", "obs.json"),
])
def test_every_text_writer_full_disk_keeps_the_old_files(tmp_path, capsys, writer_env,
                                                         monkeypatch, writer, name):
    """ENOSPC while the file is written, with --force over a complete earlier run: every
    file of the earlier run is as it was, no temporary file is left, nothing says wrote."""
    argv, where = writer_env[writer]
    code, _, err = run(argv, capsys)
    assert code == 0, err
    good = tree(where)
    assert name in good
    with monkeypatch.context() as m:
        _dying_fdopen(m, name)
        code, stdout, err = run([*argv, "--force"], capsys)
    assert code == 2 and name in err and "wrote" not in stdout, (stdout, err)
    assert tree(where) == good
    assert leftovers(where) == []


@pytest.mark.parametrize("writer", ["check-json", "export-json", "detect"])
def test_named_outputs_refuse_to_overwrite_without_force(tmp_path, capsys, writer_env, writer):
    argv, where = writer_env[writer]
    target = Path(argv[argv.index("--json" if writer == "check-json" else "-o") + 1])
    where.mkdir(parents=True, exist_ok=True)
    target.write_text("keep me")
    code, stdout, err = run(argv, capsys)
    assert code == 2 and "--force" in err and "wrote" not in stdout
    assert target.read_text() == "keep me"
    assert sorted(os.listdir(where)) == [target.name]


@pytest.mark.parametrize("which", ["setup", "observations"])
def test_check_json_over_an_input_without_force(tmp_path, capsys, which):
    """Without --force too (the old code wrote the report over the input file)."""
    sp, ob = tmp_path / "setup.yaml", tmp_path / "observations.json"
    sp.write_bytes(SP.read_bytes())
    ob.write_bytes(OB.read_bytes())
    before = tree(tmp_path)
    code, stdout, err = run(["check", sp, ob, "--json", sp if which == "setup" else ob], capsys)
    assert code == 2 and "wrote" not in stdout, (stdout, err)
    assert tree(tmp_path) == before


@pytest.mark.parametrize("mask,mode", [(0o022, 0o644), (0o002, 0o664)])
def test_report_loocv_detect_follow_the_umask(tmp_path, capsys, writer_env, mask, mode):
    old = os.umask(mask)
    try:
        for w in ("report", "loocv", "detect"):
            code, _, err = run(writer_env[w][0], capsys)
            assert code == 0, err
    finally:
        os.umask(old)
    cal, out = writer_env["report"][1], writer_env["loocv"][1]
    files = [p for p in cal.iterdir() if p.name != "calibration.json"] + [*out.iterdir()]
    # report.md/json/html and every figure report.json lists; loocv.json, observations.json
    listed = {f["file"] for f in json.loads((cal / "report.json").read_text())["figures"]}
    assert len(listed) >= 9  # the 6 per-camera plots and the paper's figures
    assert {p.name for p in cal.iterdir()} == {"calibration.json", "report.md", "report.json",
                                               "report.html", *listed}
    assert len(files) == 3 + len(listed) + 2
    got = {p.name: oct(stat.S_IMODE(p.stat().st_mode)) for p in files}
    assert set(got.values()) == {oct(mode)}, got
    assert oct(stat.S_IMODE(out.stat().st_mode)) == oct(0o777 & ~mask)


@pytest.mark.parametrize("case", ["check-missing-input", "synth-unknown-rig", "export-bad-setup",
                                  "detect-bad-board", "loocv-missing-input"])
def test_no_new_folder_left_on_refusal(tmp_path, capsys, case):
    """A refused command leaves no new (empty) output folder, whatever the output."""
    new = tmp_path / "a" / "new"
    cal = tmp_path / "cal"
    argv = {
        "check-missing-input": ["check", SP, DATA / "missing.json", "--json", new / "c.json"],
        "synth-unknown-rig": ["synth", "nosuch", "-o", new],
        "export-bad-setup": ["export", cal, "--format", "opencv", "-o", new / "cv.yaml",
                             "--setup", tmp_path / "missing.yaml"],
        "detect-bad-board": ["detect", SP, tmp_path, "-o", new / "obs.json", "--board",
                             "chessboard:1x1:0.1"],
        "loocv-missing-input": ["loocv", SP, DATA / "missing.json", "-o", new],
    }[case]
    if case == "export-bad-setup":
        cal.mkdir()
        (cal / "calibration.json").write_text("{}")
    code, _, err = run(argv, capsys)
    assert code == 2, err
    assert not (tmp_path / "a").exists()


def test_export_opencv_library_error_is_a_clean_exit_2(calibrated, tmp_path, capsys, monkeypatch):
    """cv2.FileStorage raising its own error (cv2.error, not an OSError) while writing: exit 2
    naming the file, no traceback, the old file byte-identical, no temporary file."""
    import cv2

    out = copy_cal(calibrated, tmp_path / "out")
    assert run(["export", out, "--format", "opencv"], capsys)[0] == 0
    good = (out / "opencv.yaml").read_bytes()
    real = cv2.FileStorage

    class Failing:
        def __init__(self, path, flags, *a):
            self.fs = real(path, flags, *a)

        def write(self, *a):
            raise cv2.error("OpenCV(4) persistence.cpp: Failed to write (no space left?)")

        def __getattr__(self, name):
            return getattr(self.fs, name)

    monkeypatch.setattr(cv2, "FileStorage", lambda p, f, *a: Failing(p, f, *a)
                        if f & cv2.FILE_STORAGE_WRITE else real(p, f, *a))
    code, stdout, err = run(["export", out, "--format", "opencv", "--force"], capsys)
    assert code == 2 and "opencv.yaml" in err and "cannot write" in err, err
    assert "wrote" not in stdout
    assert (out / "opencv.yaml").read_bytes() == good
    assert leftovers(out) == []


def test_write_outputs_produce_errors(tmp_path):
    """A library error from produce is a WriteError; an InputError passes through as it is;
    both leave nothing behind."""
    from slrigid.errors import InputError
    from slrigid.io.atomic import WriteError, write_atomic

    def lib_error(tmp):
        Path(tmp).write_bytes(b"half")
        raise RuntimeError("backend failed")

    def input_error(tmp):
        raise InputError("camera 'x': no such model")

    with pytest.raises(WriteError, match=r"f\.bin: cannot write: RuntimeError: backend failed"):
        write_atomic(tmp_path / "sub" / "f.bin", lib_error)
    with pytest.raises(InputError, match="no such model") as info:
        write_atomic(tmp_path / "sub" / "f.bin", input_error)
    assert not isinstance(info.value, WriteError)
    assert os.listdir(tmp_path) == []


def _run_capped(argv, cwd: Path, cap: int = 256):
    """The real CLI in a child process whose files cannot grow past ``cap`` bytes
    (RLIMIT_FSIZE, SIGXFSZ ignored: a write past it fails with EFBIG, as on a full disk;
    cv2.FileStorage and savefig then fail the way they do there, not as a test double)."""
    import resource
    import signal

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (cap, cap))

    env = dict(os.environ, PYTHONPATH=str(SRC) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               OPENBLAS_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1")
    cmd = [sys.executable, "-c", "import sys; from slrigid.cli import main; sys.exit(main())",
           *map(str, argv)]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=cwd,
                       preexec_fn=limit, timeout=600)
    return p.returncode, p.stdout, p.stderr


@pytest.mark.parametrize("fmt,name", [("opencv", "opencv.yaml"), ("kalibr", "camchain.yaml"),
                                      ("json", "cameras.json")])
def test_export_force_on_a_real_full_disk_keeps_the_good_file(calibrated, tmp_path, capsys,
                                                              fmt, name):
    """The issue's case, with a real write failure (file size limit) instead of a mock:
    `export --force` must not replace a good file with a short one and say "wrote"."""
    out = copy_cal(calibrated, tmp_path / "out")
    assert run(["export", out, "--format", fmt], capsys)[0] == 0
    good = (out / name).read_bytes()
    assert len(good) > 256
    code, stdout, err = _run_capped(["export", out, "--format", fmt, "--force"], tmp_path)
    assert code == 2 and name in err and "Traceback" not in err, (code, stdout, err)
    assert "wrote" not in stdout
    assert (out / name).read_bytes() == good
    assert leftovers(out) == []


def test_compare_and_report_on_a_real_full_disk(calibrated, tmp_path, capsys):
    """compare into a new OUTDIR and report --force over an old report, files capped at
    256 bytes: compare leaves no folder (a rerun works), report keeps the old set whole."""
    code, stdout, err = _run_capped(_compare(tmp_path / "cmp"), tmp_path)
    assert code == 2 and "compare." in err and "Traceback" not in err, (code, stdout, err)
    assert not (tmp_path / "cmp").exists()
    out = copy_cal(calibrated, tmp_path / "out")
    assert run(["report", out], capsys)[0] == 0
    old = tree(out)
    code, stdout, err = _run_capped(["report", out, "--force"], tmp_path)
    assert code == 2 and "report" in err and "Traceback" not in err, (code, stdout, err)
    assert tree(out) == old
    assert leftovers(out) == []


@pytest.mark.parametrize("writer", ["calibrate", "check-json", "loocv", "synth", "detect"])
def test_other_writers_force_on_a_real_full_disk_keep_the_old_files(tmp_path, capsys,
                                                                     writer_env, writer):
    argv, where = writer_env[writer]
    code, _, err = run(argv, capsys)
    assert code == 0, err
    old = tree(where)
    code, stdout, err = _run_capped([*argv, "--force"], tmp_path / "work")
    assert code == 2 and "Traceback" not in err and "wrote" not in stdout, (code, stdout, err)
    assert str(where) in err
    assert tree(where) == old
    assert leftovers(where) == []


def test_a_long_output_name_still_fits_its_temporary_name(tmp_path, capsys):
    """A 250-byte file name (NAME_MAX is 255): the temporary name beside it must fit too."""
    target = tmp_path / ("c" * 245 + ".json")
    code, _, err = run(["check", SP, OB, "--json", target], capsys)
    assert code == 0, err
    assert json.loads(target.read_text())["ok"] is True
    assert os.listdir(tmp_path) == [target.name]

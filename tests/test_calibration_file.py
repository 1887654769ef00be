"""calibration.json is read back (by export and report) as strictly as the inputs: every
malformed entry exits 2 naming the file and the key; no traceback, no NaN written out."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from slrigid.cli import main
from slrigid.errors import InputError
from slrigid.io.calibration_file import read_calibration
from slrigid.solve.options import SolveOptions, options_from_record

DATA = Path(__file__).resolve().parents[1] / "data" / "stereo_pair"


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    out = tmp_path_factory.mktemp("cal")
    assert main([ "calibrate", str(DATA / "setup.yaml"), str(DATA / "observations.json"),
                 "-o", str(out)]) == 0
    return out


def _edit(good, tmp_path, edit) -> Path:
    out = tmp_path / "o"
    shutil.copytree(good, out)
    path = out / "calibration.json"
    cal = json.loads(path.read_text())
    text = edit(cal)
    path.write_text(text if isinstance(text, str) else json.dumps(cal))
    return out


def _cam(cal):
    return cal["cameras"][sorted(cal["cameras"])[0]]


def _rigid(cal):
    return next(f for f in cal["frames"].values() if f["joint"] == "rigid")


MALFORMED = {
    "missing fx": (lambda c: _cam(c)["intrinsics"].pop("fx"), "intrinsics: missing fx"),
    "null camera": (lambda c: c["cameras"].update({sorted(c["cameras"])[0]: None}), "expected a mapping"),
    "NaN fx": (lambda c: json.dumps(c).replace(
        json.dumps(_cam(c)["intrinsics"]["fx"]), "NaN", 1), "cannot read calibration JSON"),
    "Infinity k1": (lambda c: json.dumps(c).replace(
        json.dumps(_cam(c)["intrinsics"]["k1"]), "Infinity", 1), "cannot read calibration JSON"),
    "string fy": (lambda c: _cam(c)["intrinsics"].update(fy="7000"), "intrinsics.fy: expected a finite"),
    "bool cx": (lambda c: _cam(c)["intrinsics"].update(cx=True), "intrinsics.cx: expected a finite"),
    "negative fx": (lambda c: _cam(c)["intrinsics"].update(fx=-5.0), "fx: must be positive"),
    "unknown model": (lambda c: _cam(c).update(model="Pinhole9"), "model: 'Pinhole9'"),
    "image_size floats": (lambda c: _cam(c).update(image_size=[1280.5, 960]), "image_size"),
    "image_size missing": (lambda c: _cam(c).pop("image_size"), "image_size"),
    "extra intrinsic": (lambda c: _cam(c)["intrinsics"].update(k9=0.0), "k9 not parameters"),
    "not a rotation": (lambda c: _rigid(c)["pose"].update(R=[[2, 0, 0], [0, 1, 0], [0, 0, 1]]),
                       "not a rotation"),
    "short t": (lambda c: _rigid(c)["pose"].update(t=[1, 2]), "t: expected"),
    "pose not a mapping": (lambda c: _rigid(c).update(pose=[1, 2, 3]), "expected a pose"),
    "bad joint": (lambda c: _rigid(c).update(joint="glued"), "joint: 'glued'"),
    "frames empty": (lambda c: c.update(frames={}), "frames: missing, empty"),
    "cameras a list": (lambda c: c.update(cameras=[]), "cameras: missing, empty"),
    "wrong format": (lambda c: c.update(format="slrigid-calibration/9"), "expected format"),
    "truncated": (lambda c: json.dumps(c)[:200], "cannot read calibration JSON"),
    "top-level list": (lambda c: "[1, 2]", "expected format"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
@pytest.mark.parametrize("command", ["export", "report"])
def test_malformed_calibration_exits_2(good, tmp_path, capsys, case, command):
    edit, words = MALFORMED[case]
    out = _edit(good, tmp_path, edit)
    before = sorted(p.name for p in out.iterdir())
    argv = ["export", str(out), "--format", "opencv"] if command == "export" else ["report", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert words in err and "calibration.json" in err and "Traceback" not in err
    assert sorted(p.name for p in out.iterdir()) == before  # nothing written


BAD_OPTIONS = {
    "options a list": ([1, 2], "expected a mapping of solver options"),
    "max_iterations string": ({"max_iterations": "100"}, "max_iterations: '100'"),
    "max_iterations zero": ({"max_iterations": 0}, "at least 1"),
    "reject negative": ({"reject": -3.0}, "reject: must be a positive"),
    "reject NaN-like": ({"reject": "nan"}, "reject: 'nan'"),
    "init unknown": ({"init": "guess"}, "init: 'guess'"),
    "loss malformed": ({"loss": "huber:x"}, "loss:"),
    "loss not text": ({"loss": 3}, "loss: 3"),
    "unknown key": ({"speed": "fast"}, "speed unknown"),
    "bool as int": ({"max_iterations": True}, "max_iterations: True"),
}


@pytest.mark.parametrize("case", sorted(BAD_OPTIONS))
def test_report_with_malformed_options_exits_2(good, tmp_path, capsys, case):
    value, words = BAD_OPTIONS[case]
    out = _edit(good, tmp_path, lambda c: c["inputs"].update(options=value))
    assert main(["report", str(out)]) == 2
    err = capsys.readouterr().err
    assert "inputs.options" in err and words in err and "Traceback" not in err


def test_options_round_trip():
    rec = {"max_iterations": 50, "loss": "huber:1.5", "reject": 3.0, "init": "corners"}
    assert options_from_record(rec, "x") == SolveOptions(**rec)
    assert options_from_record({"loss": None, "reject": None}, "x") == SolveOptions()


def test_good_file_reads(good):
    cal = read_calibration(good / "calibration.json")
    assert cal["format"] == "slrigid-calibration/1" and cal["_file"].endswith("calibration.json")


def test_folder_instead_of_file(tmp_path):
    (tmp_path / "calibration.json").mkdir()
    with pytest.raises(InputError, match="is a folder"):
        read_calibration(tmp_path / "calibration.json")


BAD_INPUTS = {
    "no inputs": (lambda c: c.pop("inputs"), "has no 'inputs'"),
    "missing setup": (lambda c: c["inputs"].update(setup="/nonexistent.yaml"), "inputs.setup"),
    "setup a number": (lambda c: c["inputs"].update(setup=3), "inputs.setup: 3 is not a file"),
    "observations null": (lambda c: c["inputs"].update(observations=None), "inputs.observations"),
    "inputs a list": (lambda c: c.update(inputs=[1]), "inputs: expected a mapping"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_report_with_bad_inputs_record_exits_2(good, tmp_path, capsys, case):
    edit, words = BAD_INPUTS[case]
    out = _edit(good, tmp_path, edit)
    assert main(["report", str(out)]) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err

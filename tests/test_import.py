"""slrigid import: mrgingham/mrcal corners.vnl and CSV corners -> observations.json
(slrigid/io/importers.py, docs/import.md)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

import slrigid
from slrigid.cli import main
from slrigid.io.readers import load_observations, load_setup

BOARD = "chessboard:8x8:0.925984252"  # the synthetic stereo_pair's board (inch)
DROPPED = {(0, "camera1"): [5, 17], (3, "camera2"): [0, 63]}  # corners mrcal ignores


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """A synthetic stereo_pair; its corners as observations.json without hints (a few
    corners removed), as corners.vnl (those corners at level '-') and as CSV."""
    root = tmp_path_factory.mktemp("imp")
    assert main(["synth", "stereo_pair", "-o", str(root / "rig"), "--seed", "5"]) == 0
    data = json.loads((root / "rig" / "observations.json").read_text())
    vnl = ["# filename x y level"]
    rows = [["camera", "configuration", "target", "point_id", "u", "v"]]
    for cam in data["cameras"].values():
        cam.pop("initial", None)
    for i, cfg in enumerate(data["configurations"]):
        for ob in cfg["observations"]:
            ob.pop("initial_pose", None)
            drop = DROPPED.get((i, ob["camera"]), [])
            for k, (u, v) in enumerate(ob["image_points"]):
                vnl.append(f"{ob['image']} {u!r} {v!r} {'-' if k in drop else k % 3}")
                if k not in drop:
                    rows.append([ob["camera"], cfg["id"], ob["target"], k, repr(u), repr(v)])
            keep = [k for k in range(len(ob["image_points"])) if k not in drop]
            ob["image_points"] = [ob["image_points"][k] for k in keep]
            ob["target_points"] = [ob["target_points"][k] for k in keep]
    vnl.append("camera1_c99.png - -")  # an image without a board
    (root / "reference.json").write_text(json.dumps(data))
    (root / "corners.vnl").write_text("\n".join(vnl) + "\n")
    with open(root / "corners.csv", "w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    return root


def _import(rig, out, *extra, source="corners.vnl", fmt="mrcal"):
    args = ["import", str(rig / "rig" / "setup.yaml"), str(rig / source), "-o", str(out),
            "--from", fmt, "--board", BOARD]
    if fmt == "mrcal":
        args += ["--pattern", "{camera}_{configuration}.png"]
    return main(args + list(extra))


def test_rig_from_corners_vnl_has_the_same_optimum(rig, tmp_path, capsys):
    """Acceptance (issue 19, 2): the same optimum as from the same corners in
    observations.json (RMS and every parameter to 1e-12 relative)."""
    assert _import(rig, tmp_path / "obs.json") == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "4 ignored by level" in out and "25 images" in out
    setup = load_setup(rig / "rig" / "setup.yaml")
    ref = load_observations(rig / "reference.json", setup)
    got = load_observations(tmp_path / "obs.json", setup)
    assert [c.id for c in got.configurations] == [c.id for c in ref.configurations]
    assert got.n_points == ref.n_points == 24 * 64 - 4
    a, b = slrigid.calibrate(setup, ref), slrigid.calibrate(setup, got)
    ra = a.residuals["all"]["rms_px_per_coordinate"]
    rb = b.residuals["all"]["rms_px_per_coordinate"]
    print(f"RMS from observations.json {ra!r}, from corners.vnl {rb!r}, "
          f"relative difference {abs(ra - rb) / ra:.2e}")
    assert abs(ra - rb) <= 1e-12 * ra
    for cam in ("camera1", "camera2"):
        ia, ib = a.intrinsics(cam), b.intrinsics(cam)
        for k in ia:
            assert abs(ia[k] - ib[k]) <= 1e-12 * max(abs(ia[k]), 1e-9 * ia["fx"]), (cam, k)


def test_csv_gives_the_same_observations(rig, tmp_path, capsys):
    assert _import(rig, tmp_path / "a.json") == 0
    assert _import(rig, tmp_path / "b.json", source="corners.csv", fmt="csv") == 0, \
        capsys.readouterr().err
    setup = load_setup(rig / "rig" / "setup.yaml")
    a = load_observations(tmp_path / "a.json", setup)
    b = load_observations(tmp_path / "b.json", setup)
    assert [c.id for c in a.configurations] == [c.id for c in b.configurations]
    for ca, cb in zip(a.configurations, b.configurations, strict=True):
        for oa, ob in zip(ca.observations, cb.observations, strict=True):
            assert (oa.camera, oa.target) == (ob.camera, ob.target)
            assert np.array_equal(oa.image_points, ob.image_points)
            assert np.array_equal(oa.target_points, ob.target_points)


def test_measured_values_are_added(tmp_path, capsys):
    setup = tmp_path / "setup.yaml"
    setup.write_text("""format: slrigid-setup/1
name: turntable
unit: m
frames:
  - {name: camera, parent: world, joint: fixed}
  - {name: table, parent: world, joint: {type: revolute, axis: [0, 0, 1], angle: measured}}
  - {name: board, parent: table, joint: rigid}
cameras:
  - {name: cam, frame: camera, image_size: [640, 480]}
targets:
  - {name: board, frame: board, board: 'chessboard:3x2:0.1'}
""")
    (tmp_path / "c.csv").write_text("".join(
        f"cam,{c},board,{i},{100 + 10 * i + c},{200 + i}\n" for c in (0, 1) for i in range(6)))
    (tmp_path / "m.yaml").write_text("'0': {table: 0.0}\n'1': {table: 30.0}\n")
    rc = main(["import", str(setup), str(tmp_path / "c.csv"), "-o", str(tmp_path / "o.json"),
               "--from", "csv", "--measured", str(tmp_path / "m.yaml")])
    assert rc == 0, capsys.readouterr().err
    data = json.loads((tmp_path / "o.json").read_text())
    assert [c["measured"] for c in data["configurations"]] == [{"table": 0.0}, {"table": 30.0}]
    assert data["configurations"][1]["observations"][0]["target_points"][4] == [0.1, 0.1, 0.0]
    # without --measured the reader refuses the file (the angle is needed), exit 2
    rc = main(["import", str(setup), str(tmp_path / "c.csv"), "-o", str(tmp_path / "p.json"),
               "--from", "csv"])
    assert rc == 2 and "table" in capsys.readouterr().err
    assert not (tmp_path / "p.json").exists()


VNL_ERRORS = [
    ("camera1_c00.png 1 2 0\n", ":1:", "before the legend"),
    ("# file x y\n", ":1:", "expected the legend"),
    ("# filename x y level\ncamera1_c00.png 1 2\n", ":2:", "expected 4 fields"),
    ("# filename x y level\ncamera1_c00.png 1 nan 0\n", ":2:", "y: expected a finite number"),
    ("# filename x y level\ncamera1_c00.png - -\ncamera1_c00.png 1 2 0\n", ":3:",
     "says no board was found"),
    ("# filename x y level\ncamera1_c00.png 1 2 0\n", ":2:", "has 1 corners, but the"),
    ("# filename x y level\nelsewhere/c00.png 1 2 0\n", ":2:", "matches no camera"),
    ("# filename x y level\n" + "camera1_c00.png 1 2 0\n" * 63 + "camera1_c00.png 1 1e6 0\n",
     ":65:", "not in or near the 1280x960 image"),
    ("", "corners.vnl", "no legend"),
]


@pytest.mark.parametrize("text, line, words", VNL_ERRORS)
def test_bad_corners_vnl_exits_2_naming_file_and_line(rig, tmp_path, capsys, text, line, words):
    (tmp_path / "corners.vnl").write_text(text)
    (tmp_path / "rig").symlink_to(rig / "rig")
    assert _import(tmp_path, tmp_path / "o.json") == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'corners.vnl'}{line}" in err or (line == "corners.vnl" and
                                                          str(tmp_path / "corners.vnl") in err)
    assert words in err and "Traceback" not in err
    assert not (tmp_path / "o.json").exists()


CSV_ERRORS = [
    ("camera1,c00,board,0,1\n", ":1:", "expected 6 fields"),
    ("camera,configuration,target,point_id,u,v\ncamera9,c00,board,0,1,2\n", ":2:",
     "camera 'camera9' is not in"),
    ("camera1,c00,plate,0,1,2\n", ":1:", "target 'plate' is not in"),
    ("camera1,c00,board,64,1,2\n", ":1:", "ids 0 to 63"),
    ("camera1,c00,board,x,1,2\n", ":1:", "point id: expected an integer"),
    ("camera1,c00,board,3,1,inf\n", ":1:", "v: expected a finite number"),
    ("# a comment\ncamera1,c00,board,3,1,2\n\ncamera1,c00,board,3,1,2\n", ":4:",
     "first on line 2"),
    ("camera,configuration,target,point_id,u,v\n", "corners.csv", "no data rows"),
]


@pytest.mark.parametrize("text, line, words", CSV_ERRORS)
def test_bad_csv_exits_2_naming_file_and_line(rig, tmp_path, capsys, text, line, words):
    (tmp_path / "corners.csv").write_text(text)
    (tmp_path / "rig").symlink_to(rig / "rig")
    assert _import(tmp_path, tmp_path / "o.json", source="corners.csv", fmt="csv") == 2
    err = capsys.readouterr().err
    where = str(tmp_path / "corners.csv") + ("" if line == "corners.csv" else line)
    assert where in err and words in err and "Traceback" not in err, err


def test_option_errors(rig, tmp_path, capsys):
    base = ["import", str(rig / "rig" / "setup.yaml"), str(rig / "corners.vnl"), "-o",
            str(tmp_path / "o.json")]
    assert main(base + ["--from", "mrcal", "--board", "circles:7x6:1"]) == 2
    assert "chessboard:COLSxROWS:SQUARE" in capsys.readouterr().err
    assert main(base + ["--from", "csv", "--board", BOARD, "--pattern", "{camera}/x"]) == 2
    assert "--pattern is for --from mrcal" in capsys.readouterr().err
    assert main(base + ["--from", "mrcal"]) == 2
    assert "no board geometry" in capsys.readouterr().err
    assert main(base + ["--from", "kalibr", "--board", BOARD]) == 2  # argparse: choices
    (tmp_path / "o.json").write_text("{}")
    assert main(base + ["--from", "mrcal", "--board", BOARD]) == 2
    assert "--force" in capsys.readouterr().err
    assert main(["import", str(rig / "rig" / "setup.yaml"), str(rig / "corners.vnl"), "-o",
                 str(rig / "corners.vnl"), "--from", "mrcal", "--board", BOARD, "--force"]) == 2
    assert "input" in capsys.readouterr().err

"""io layer: corners found by other tools -> ``observations.json`` (``slrigid import``).

See docs/import.md. Two sources:

- ``mrcal``: mrgingham's / mrcal's ``corners.vnl``: a legend ``# filename x y [level]``,
  then one row per corner: the image file, the corner's pixel position and its decimation
  level. An image where no board was found has one row ``FILE - -`` (``FILE - - -``). The
  rows of one image are its board's corners in mrcal's order, which is slrigid's chessboard
  order (row by row, x fastest: corner ``k`` is at ``(k % COLS, k // COLS) * SQUARE``), so
  the board must be a ``chessboard:COLSxROWS:SQUARE`` and every image has COLS x ROWS rows.
  A corner whose level is ``-`` or negative is one mrcal ignores: it is left out. File names
  map to cameras and configurations by ``--pattern``, with the rules of ``slrigid detect``
  (:class:`slrigid.io.detect.ImagePattern`).
- ``csv``: rows ``camera, configuration, target, point id, u, v`` (an optional header row
  with those names; ``#`` comment lines and blank lines skipped). The point id indexes the
  target's board points (``target_points()``, as ``detect`` numbers them).

Pixel coordinates are taken as written: mrcal's convention, like slrigid's and OpenCV's,
puts (0, 0) at the centre of the top-left pixel. Every malformed row is an InputError naming
the file and the line.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..model.setup import Setup
from .atomic import check_outputs, text_output, write_outputs
from .boards import Detection
from .detect import (
    DEFAULT_PATTERN,
    AnyBoard,
    BoardSpec,
    ImagePattern,
    load_measured,
    load_setup_with_boards,
    match_image,
    observations_dict,
    resolve_boards,
)
from .readers import (
    MAX_OBSERVATIONS_BYTES,
    _json_text,
    _plain,
    _read_text,
    observations_from_dict,
    observations_to_dict,
)

__all__ = ["SOURCES", "import_csv", "import_mrcal", "read_vnl"]

#: ``--from`` choices
SOURCES = ("mrcal", "csv")
CSV_HEADER = ("camera", "configuration", "target", "point_id", "u", "v")


def _number(text: str, where: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not math.isfinite(v):
        raise InputError(f"{where}: {what}: expected a finite number, got {text!r}")
    return v


def _in_image(u: float, v: float, size: tuple[int, ...], where: str) -> None:
    """The observations reader's bound (at most one image size outside the image)."""
    w, h = size
    if not (-w <= u <= 2 * w and -h <= v <= 2 * h):
        raise InputError(f"{where}: pixel ({u:g}, {v:g}) is not in or near the {w}x{h} image")


# ----------------------------------------------------------------------------- mrcal
def read_vnl(path: str | os.PathLike) -> tuple[str, list[tuple[str, int, list]]]:
    """Parse a ``corners.vnl``: ``(file, [(image, first line, corners)])`` in file order, with
    ``corners`` a list of ``(u, v)`` or None (a corner mrcal ignores), empty for an image
    without a board. InputError naming the file and line."""
    file, text = _read_text(path, MAX_OBSERVATIONS_BYTES)
    legend: list[str] | None = None
    images: dict[str, tuple[int, list, bool]] = {}  # name -> (first line, corners, "- -")
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        where = f"{file}:{n}"
        if not line:
            continue
        if line.startswith("#"):
            if legend is None and not line.startswith("##"):
                legend = line[1:].split()
                if legend[:3] != ["filename", "x", "y"] or legend[3:] not in ([], ["level"]):
                    raise InputError(f"{where}: expected the legend '# filename x y level' "
                                     f"(mrgingham's corners.vnl), got {line!r}")
            continue
        if legend is None:
            raise InputError(f"{where}: a row before the legend '# filename x y level'")
        fields = line.split()
        if len(fields) != len(legend):
            if not (len(fields) == 3 and fields[1:] == ["-", "-"]):
                raise InputError(f"{where}: expected {len(legend)} fields "
                                 f"({' '.join(legend)}), got {len(fields)}: {line!r}")
            fields = fields + ["-"] * (len(legend) - 3)
        name, x, y = fields[:3]
        name = name.removeprefix("./")
        first, corners, empty = images.get(name, (n, [], False))
        if x == "-" and y == "-":
            if corners or empty:
                raise InputError(f"{where}: {name!r}: a '- -' row (no board found) for an image "
                                 f"that has other rows (from line {first})")
            images[name] = (first, corners, True)
            continue
        if empty:
            raise InputError(f"{where}: {name!r}: a corner for an image whose '- -' row (line "
                             f"{first}) says no board was found")
        u, v = _number(x, where, "x"), _number(y, where, "y")
        level = fields[3] if len(fields) > 3 else "0"
        keep = level != "-" and _number(level, where, "level") >= 0
        corners.append((u, v, n) if keep else None)
        images[name] = (first, corners, False)
    if legend is None:
        raise InputError(f"{file}: no legend '# filename x y level': not a corners.vnl")
    return file, [(name, first, corners) for name, (first, corners, _) in images.items()]


def import_mrcal(setup: Setup, source: str | os.PathLike, boards: Mapping[str, AnyBoard],
                 pattern: str = DEFAULT_PATTERN,
                 measured: Mapping[str, Mapping[str, Any]] | None = None) -> tuple[dict, dict]:
    """Observations (file layout) from a ``corners.vnl``; also counts (images, boards
    found, corners, corners left out)."""
    file, images = read_vnl(source)
    for t, b in boards.items():
        if not (isinstance(b, BoardSpec) and b.kind == "chessboard"):
            raise InputError(f"--from mrcal: target {t!r} has board {b.text}, but mrgingham's "
                             "corners are a chessboard's: give chessboard:COLSxROWS:SQUARE")
    pat = ImagePattern(pattern, [c.name for c in setup.cameras], [t.name for t in setup.targets])
    if len(boards) > 1 and not pat.has_target:
        raise InputError(f"--pattern {pattern!r}: the setup has {len(boards)} targets with "
                         "boards; a corners.vnl row does not say which one: put {target} in "
                         "--pattern")
    sizes = {c.name: tuple(c.image_size) for c in setup.cameras}
    seen: dict[tuple, str] = {}
    per_config: dict[str, list[dict]] = {}
    counts = {"images": len(images), "found": 0, "corners": 0, "ignored": 0}
    for name, first, corners in images:
        where = f"{file}:{first}"
        job = match_image(pat, name, where, setup, boards, seen)
        per_config.setdefault(job.configuration, [])
        if not corners:
            continue
        (target,) = job.targets
        spec = boards[target]
        if len(corners) != spec.n_corners:
            raise InputError(f"{where}: {name!r} has {len(corners)} corners, but the "
                             f"{spec.text} board has {spec.n_corners} (mrgingham writes every "
                             "corner of the grid)")
        ids = [k for k, c in enumerate(corners) if c is not None]
        for k in ids:
            u, v, n = corners[k]
            _in_image(u, v, sizes[job.camera], f"{file}:{n}")
        if not ids:
            continue
        det = Detection(np.array(ids), np.array([corners[k][:2] for k in ids]), "mrcal")
        per_config[job.configuration].append(_observation(job.camera, target, spec, det, name))
        counts["found"] += 1
        counts["corners"] += len(ids)
        counts["ignored"] += len(corners) - len(ids)
    return observations_dict(setup, per_config, measured), counts


def _observation(camera: str, target: str, spec: AnyBoard, det: Detection,
                 image: str | None) -> dict:
    ob: dict[str, Any] = {"camera": camera, "target": target}
    if image is not None:
        ob["image"] = image
    ob["image_points"] = det.image_points.tolist()
    ob["target_points"] = spec.target_points()[det.ids].tolist()
    return ob


# ------------------------------------------------------------------------------- CSV
def import_csv(setup: Setup, source: str | os.PathLike, boards: Mapping[str, AnyBoard],
               measured: Mapping[str, Mapping[str, Any]] | None = None) -> tuple[dict, dict]:
    """Observations (file layout) from CSV rows ``camera, configuration, target, point id,
    u, v``; also counts."""
    file, text = _read_text(source, MAX_OBSERVATIONS_BYTES)
    cameras = {c.name: tuple(c.image_size) for c in setup.cameras}
    points = {t: b.target_points() for t, b in boards.items()}
    views: dict[tuple[str, str, str], dict[int, tuple[float, float]]] = {}
    lines: dict[tuple[str, str, str, int], int] = {}
    n_rows = 0
    for n, row in enumerate(csv.reader(io.StringIO(text)), start=1):
        where = f"{file}:{n}"
        if not row or all(not f.strip() for f in row) or row[0].lstrip().startswith("#"):
            continue
        row = [f.strip() for f in row]
        if len(row) != len(CSV_HEADER):
            raise InputError(f"{where}: expected {len(CSV_HEADER)} fields "
                             f"({', '.join(CSV_HEADER)}), got {len(row)}")
        if n_rows == 0 and [f.lower().replace(" ", "_") for f in row] == list(CSV_HEADER):
            n_rows = -1  # the header: from now on data
            continue
        n_rows = max(n_rows, 0) + 1
        cam, cid, target, pid_text, u_text, v_text = row
        if cam not in cameras:
            raise InputError(f"{where}: camera {cam!r} is not in {setup.source} (cameras: "
                             f"{', '.join(cameras)})")
        if not cid:
            raise InputError(f"{where}: empty configuration id")
        if target not in points:
            known = [t.name for t in setup.targets]
            why = ("has no board geometry (give --board TARGET=SPEC or targets[].board)"
                   if target in known else f"is not in {setup.source} (targets: "
                   f"{', '.join(known)})")
            raise InputError(f"{where}: target {target!r} {why}")
        try:
            pid = int(pid_text)
        except ValueError:
            raise InputError(f"{where}: point id: expected an integer, got {pid_text!r}") from None
        if not 0 <= pid < len(points[target]):
            raise InputError(f"{where}: point id {pid}: the {boards[target].text} board has "
                             f"ids 0 to {len(points[target]) - 1}")
        u, v = _number(u_text, where, "u"), _number(v_text, where, "v")
        _in_image(u, v, cameras[cam], where)
        key = (cam, cid, target, pid)
        if key in lines:
            raise InputError(f"{where}: point {pid} of target {target!r} seen twice by camera "
                             f"{cam!r} in configuration {cid!r} (first on line {lines[key]})")
        lines[key] = n
        views.setdefault((cid, cam, target), {})[pid] = (u, v)
    if n_rows <= 0:
        raise InputError(f"{file}: no data rows ({', '.join(CSV_HEADER)})")
    per_config: dict[str, list[dict]] = {}
    order = {c.name: i for i, c in enumerate(setup.cameras)}
    for (cid, cam, target) in sorted(views, key=lambda k: (order[k[1]], k[2])):
        pts = views[(cid, cam, target)]
        ids = np.array(sorted(pts))
        det = Detection(ids, np.array([pts[i] for i in ids]), "csv")
        per_config.setdefault(cid, []).append(_observation(cam, target, boards[target], det,
                                                           None))
    counts = {"rows": n_rows, "found": len(views), "corners": len(lines)}
    return observations_dict(setup, per_config, measured), counts


# ------------------------------------------------------------------------------- CLI
def add_parser(sub) -> None:
    """The ``slrigid import`` subcommand (called by slrigid.cli.build_parser)."""
    d = sub.add_parser("import", help="corners found by other tools (mrcal/mrgingham "
                       "corners.vnl, CSV) -> observations.json",
                       description="Write observations.json from corners found by another "
                       "tool (see docs/import.md).")
    d.add_argument("setup", metavar="SETUP", help="setup.yaml (format slrigid-setup/1); targets "
                   "may carry `board: SPEC`")
    d.add_argument("source", metavar="SOURCE", help="corners.vnl (--from mrcal) or a CSV file")
    d.add_argument("-o", "--output", required=True, metavar="OBS",
                   help="observations.json to write")
    d.add_argument("--from", dest="source_format", required=True, choices=SOURCES,
                   help="mrcal: mrgingham's corners.vnl; csv: camera, configuration, target, "
                   "point id, u, v")
    d.add_argument("--board", action="append", default=[], metavar="[TARGET=]SPEC",
                   help="board geometry, as for slrigid detect (mrcal: chessboard:COLSxROWS:SQUARE)")
    d.add_argument("--pattern", default=None,
                   help="mrcal: how a row's file name maps to {camera}, {configuration} and "
                   f"optional {{target}}, as for slrigid detect (default {DEFAULT_PATTERN!r})")
    d.add_argument("--measured", default=None, metavar="FILE",
                   help="YAML/JSON: configuration id -> {frame: measured value}, as for detect")
    d.add_argument("--force", action="store_true", help="overwrite an existing output file")
    d.set_defaults(func=cmd_import)


def cmd_import(args) -> int:
    """Run ``slrigid import``: exit 0, or InputError (exit 2)."""
    out = Path(args.output)
    inputs = (args.setup, args.source, args.measured)
    if out.is_dir():
        raise InputError(f"-o {out}: is a folder (expected the observations.json to write)")
    check_outputs([out], args.force, inputs)
    if args.source_format == "csv" and args.pattern is not None:
        raise InputError("--pattern: CSV rows name their camera and configuration; --pattern "
                         "is for --from mrcal")
    setup, from_setup = load_setup_with_boards(args.setup)
    boards = resolve_boards(setup, from_setup, args.board)
    measured = load_measured(args.measured) if args.measured else None
    if args.source_format == "mrcal":
        data, counts = import_mrcal(setup, args.source, boards, args.pattern or DEFAULT_PATTERN,
                                    measured)
        what = (f"{counts['images']} images, {counts['found']} board views, "
                f"{counts['corners']} corners ({counts['ignored']} ignored by level)")
    else:
        data, counts = import_csv(setup, args.source, boards, measured)
        what = f"{counts['rows']} rows, {counts['found']} board views, {counts['corners']} corners"
    obs = observations_from_dict(data, setup, file=str(out))
    text = _json_text(_plain(observations_to_dict(obs, setup))) + "\n"
    write_outputs([text_output(out, text)], replace=args.force, inputs=inputs)
    print(f"slrigid import: {what} in {len(obs.configurations)} configurations")
    print(f"  wrote {out}")
    return 0

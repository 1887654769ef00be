"""io layer: read and write ``setup.yaml`` and ``observations.json`` (FORMATS.md, version 1).

Conventions (docs/conventions.md): the files hold angles in degrees, the model
(:mod:`slrigid.model`) holds radians; lengths stay in the dataset's unit; poses are
``{R: 3x3 row-major, t: [x, y, z]}`` in the files and 4x4 ``float64`` arrays in the model.

Every problem raises :class:`~slrigid.errors.ConfigError` (tree problems:
:class:`~slrigid.errors.KinematicTreeError`) naming the file as given, the key path
(``frames[2].joint.axis``, ``configurations[3].observations[1].image_points[7][0]``) and
what was expected and what was found.

Safety rules of the readers:

- Files larger than :data:`MAX_SETUP_BYTES` / :data:`MAX_OBSERVATIONS_BYTES` are refused
  before they are read; files must be UTF-8 (a leading byte-order mark is ignored).
- YAML is read by a ``yaml.SafeLoader`` subclass that rejects duplicate mapping keys, merge
  keys (``<<``) and *every* anchor or alias (``&a``, ``*a``). The setup format never needs
  them, and refusing them outright rules out alias-expansion ("billion laughs") bombs.
  Numbers such as ``1e-3``, ``1E5`` and ``.5e2`` (text in YAML 1.1) are read as numbers.
- A file is read with a buffer of its own size (``fstat``; chunks for a pipe), never one of
  the size limit.
- JSON is read by :func:`json.loads` with duplicate keys and ``NaN``/``Infinity`` rejected.
- Numbers must be real numbers: booleans, strings and non-finite values are refused.

Numeric ``measured`` values are degrees for revolute joints and lengths for prismatic ones,
so reading (and writing) them needs the setup; see :func:`load_observations`.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import re
from collections.abc import Iterable, Iterator, Mapping
from typing import Any, NoReturn

import networkx as nx
import numpy as np
import yaml
from yaml.events import AliasEvent
from yaml.nodes import MappingNode, Node, ScalarNode

from ..errors import ConfigError, KinematicTreeError
from ..model.limits import check_file_memory
from ..model.setup import (
    JOINT_TYPES,
    MODEL_PARAMS,
    WORLD,
    Camera,
    CameraInfo,
    Configuration,
    Frame,
    Joint,
    Observation,
    Observations,
    Setup,
    Target,
)
from .atomic import write_text_atomic

__all__ = [
    "MAX_OBSERVATIONS_BYTES",
    "MAX_SETUP_BYTES",
    "OBSERVATIONS_FORMAT",
    "SETUP_FORMAT",
    "check_consistency",
    "load_observations",
    "load_setup",
    "observations_from_dict",
    "observations_to_dict",
    "setup_from_dict",
    "setup_to_dict",
    "write_observations",
    "write_setup",
]

SETUP_FORMAT = "slrigid-setup/1"
OBSERVATIONS_FORMAT = "slrigid-observations/1"
#: Largest setup.yaml read [bytes]; real setups are a few kB.
MAX_SETUP_BYTES = 64 * 2**20
#: Largest observations.json read [bytes].
MAX_OBSERVATIONS_BYTES = 2**30
#: Tolerance of ``max |R R^T - I|`` for a matrix to count as a rotation.
ROTATION_TOL = 1e-6
#: Axes shorter than this are refused as zero (they are normalised to unit length).
MIN_AXIS_NORM = 1e-9
#: Largest accepted magnitude of any number in the files (lengths, pixels, angles, intrinsics):
#: beyond it squares of residuals lose all precision or overflow.
MAX_MAGNITUDE = 1e15
#: Largest accepted image width or height [px].
MAX_IMAGE_SIDE = 2**20
#: Accepted spellings of camera parameters (FORMATS.md writes Cal3DS2's cx, cy as u0, v0).
PARAM_ALIASES = {"u0": "cx", "v0": "cy"}

_ALL_PARAMS = tuple(dict.fromkeys(p for ps in MODEL_PARAMS.values() for p in ps))
_BARE_JOINTS = ("fixed", "rigid", "casual", "measured")
# joint type -> (required keys besides `type`, optional keys)
_JOINT_KEYS = {
    "fixed": ((), ("pose",)),
    "rigid": ((), ()),
    "casual": ((), ()),
    "measured": ((), ("sigma_rotation_deg", "sigma_translation")),
    "revolute": (("axis", "angle"), ("offset", "scale", "sigma_deg")),
    "prismatic": (("axis", "position"), ("offset", "scale", "sigma")),
}
_JOINT_HINTS = {
    "revolute": {
        "position": "revolute joints use 'angle'",
        "sigma": "revolute joints use 'sigma_deg' (degrees)",
    },
    "prismatic": {
        "angle": "prismatic joints use 'position'",
        "sigma_deg": "prismatic joints use 'sigma' (length unit)",
    },
    "fixed": {"R": "write the pose as pose: {R, t}", "t": "write the pose as pose: {R, t}"},
}
_NOISE_KEYS = ("sigma", "sigma_deg", "sigma_rotation_deg", "sigma_translation")
_NOISE_HINT = ("noise keys belong to measured quantities only: sigma_rotation_deg and "
               "sigma_translation on a measured joint, sigma_deg / sigma on a revolute / "
               "prismatic joint with a measured value")
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_\-]*\Z")


# --------------------------------------------------------------------------- helpers
def _key(path: str, k: object) -> str:
    """``path`` extended by a list index or a mapping key (``a[3]``, ``a.b``, ``a['x y']``)."""
    if isinstance(k, int) and not isinstance(k, bool):
        return f"{path}[{k}]"
    if isinstance(k, str) and _IDENT.match(k):
        return f"{path}.{k}" if path else k
    return f"{path}[{k!r}]"


def _describe(v: object) -> str:
    """Short description of a found value, for error messages."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return f"boolean {str(v).lower()}"
    if isinstance(v, _NonFinite):
        return v.text
    if isinstance(v, int | float):
        s = repr(v)
        return f"number {s if len(s) <= 40 else s[:20] + f'... ({len(s)} digits)'}"
    if isinstance(v, str):
        s = v if len(v) <= 40 else v[:37] + "..."
        return f"string {s!r}"
    if isinstance(v, list):
        return f"a list of {len(v)} item{'s' if len(v) != 1 else ''}"
    if isinstance(v, dict):
        return "a mapping"
    return f"a {type(v).__name__}"


def _names(names: Iterable[str], limit: int = 12) -> str:
    names = list(names)
    if not names:
        return "none"
    shown = ", ".join(names[:limit])
    return shown + (f", ... ({len(names)} in all)" if len(names) > limit else "")


def _is_number(v: object) -> bool:
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(
        v, bool | np.bool_
    )


def _is_measured_joint(j: Joint) -> bool:
    """True for joints whose state comes from ``measured.<frame>`` in the observations."""
    return j.type == "measured" or (j.is_scalar_joint and j.value == "measured")


def _joint_words(j: Joint) -> str:
    if j.is_scalar_joint:
        q = "angle" if j.type == "revolute" else "position"
        return f"{j.type} ({q}: {j.value})"
    return j.type


def _measured_kinds(setup: Setup) -> dict[str, set[str]]:
    """Frame -> joint types that take a measured value, in the setup or any of its variants."""
    out: dict[str, set[str]] = {}
    joints = [(f.name, f.joint) for f in setup.frames]
    joints += [(n, j) for over in setup.variants.values() for n, j in over.items()]
    for name, j in joints:
        if _is_measured_joint(j):
            out.setdefault(name, set()).add(j.type)
    return out


def _overridden(setup: Setup) -> set[str]:
    """Frames whose joint ``Setup.with_variant`` replaced (it stores the variant's Joint object)."""
    return {f.name for f in setup.frames
            if any(over.get(f.name) is f.joint for over in setup.variants.values())}


class _NonFinite:
    """Stand-in for a ``NaN``/``Infinity`` literal or an over-long integer met in JSON
    (reported with its path)."""

    def __init__(self, text: str, why: str = "NaN and Infinity are not JSON numbers"):
        self.text = text
        self.why = why


#: Python refuses to convert integers with more digits than this from text.
_MAX_INT_DIGITS = 4000
# a JSON or YAML escape of a UTF-16 surrogate (\ud800 ... \udfff), lone or paired
_SURROGATE_ESCAPE = re.compile(r"\\u[dD][89a-fA-F]|\\U0000[dD][89a-fA-F]")


# control characters (Unicode category Cc) are refused in names: NUL, newline, tab, ...
_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f]")


def _bad_text(s: str) -> bool:
    """True for a string that is not valid Unicode text (a lone surrogate)."""
    try:
        s.encode("utf-8")
    except UnicodeEncodeError:
        return True
    return False


def _walk(data: Any) -> Iterator[tuple[str, Any]]:
    """``(key path, value)`` of every value of a parsed document, the document itself first,
    in document order (depth first: an object's or list's members right after it)."""
    stack: list[tuple[str, Any]] = [("", data)]
    while stack:
        path, v = stack.pop()
        yield path, v
        if isinstance(v, dict):
            stack.extend(reversed([(_key(path, k), x) for k, x in v.items()]))
        elif isinstance(v, list):
            stack.extend(reversed([(_key(path, i), x) for i, x in enumerate(v)]))


def _check_unicode(data: Any, file: str) -> None:
    """Refuse strings (keys or values) holding lone surrogates, naming the first one's path."""
    for path, v in _walk(data):
        if isinstance(v, str):
            if _bad_text(v):
                raise ConfigError(file, path, f"expected valid Unicode text, got {v!r} (a lone "
                                              "UTF-16 surrogate escape)")
        elif isinstance(v, dict):
            for k in v:
                if isinstance(k, str) and _bad_text(k):
                    raise ConfigError(file, path, f"expected valid Unicode text, got the key "
                                                  f"{k!r} (a lone UTF-16 surrogate escape)")


class _DupDict(dict):
    """A JSON object that had a duplicate key (reported with its path)."""

    dup: str = ""


# --------------------------------------------------------------------------- validation
class _Checker:
    """Validation helpers that raise ConfigError naming ``file`` and the key path."""

    def __init__(self, file: str):
        self.file = file

    def fail(self, path: str, message: str, *, tree: bool = False) -> NoReturn:
        raise (KinematicTreeError if tree else ConfigError)(self.file, path, message)

    def mapping(
        self,
        v: object,
        path: str,
        required: Iterable[str] = (),
        optional: Iterable[str] | None = (),
        hints: Mapping[str, str] | None = None,
    ) -> dict:
        """Check ``v`` is a mapping with string keys; ``optional=None`` allows any key."""
        if not isinstance(v, dict):
            self.fail(path, f"expected a mapping, got {_describe(v)}")
        required = tuple(required)
        allowed = None if optional is None else required + tuple(optional)
        for k in v:
            if not isinstance(k, str):
                self.fail(path, f"expected string keys, got the key {_describe(k)}")
            if allowed is not None and k not in allowed:
                hint = f"; {hints[k]}" if hints and k in hints else ""
                self.fail(_key(path, k), f"unknown key {k!r} (allowed: {_names(allowed)}){hint}")
        for k in required:
            if k not in v:
                self.fail(path, f"missing required key {k!r}")
        return v

    def seq(self, v: object, path: str, *, nonempty: bool = False) -> list:
        if not isinstance(v, list):
            self.fail(path, f"expected a list, got {_describe(v)}")
        if nonempty and not v:
            self.fail(path, "expected a non-empty list, got an empty list")
        return v

    def name(self, v: object, path: str, what: str = "a name", *, tree: bool = False) -> str:
        if not isinstance(v, str) or not v:
            hint = ""
            if self.file.endswith((".yaml", ".yml")) and isinstance(v, bool | int | float):
                hint = " (in YAML, quote names such as yes, no, on, off or 1)"
            self.fail(path, f"expected {what} (a non-empty string), got {_describe(v)}{hint}",
                      tree=tree)
        if _CONTROL.search(v):
            self.fail(path, f"expected {what} without control characters (NUL, newline, tab, "
                            f"...), got {v!r}", tree=tree)
        return v

    def text(self, v: object, path: str) -> str:
        if not isinstance(v, str):
            self.fail(path, f"expected a string, got {_describe(v)}")
        return v

    def choice(self, v: object, path: str, choices: Iterable[str]) -> str:
        choices = tuple(choices)
        if not isinstance(v, str) or v not in choices:
            self.fail(path, f"expected one of {', '.join(choices)}, got {_describe(v)}")
        return v

    def number(self, v: object, path: str) -> float:
        if type(v) is not int and type(v) is not float:
            self.fail(path, f"expected a finite number, got {_describe(v)}")
        try:
            x = float(v)
        except OverflowError:
            self.fail(path, f"expected a finite number, got a too large {_describe(v)}")
        if not math.isfinite(x):
            self.fail(path, f"expected a finite number, got {x!r}")
        if abs(x) > MAX_MAGNITUDE:
            self.fail(path, f"expected a number of magnitude at most {MAX_MAGNITUDE:g}, got {x!r}")
        return x

    def positive(self, v: object, path: str) -> float:
        x = self.number(v, path)
        if not x > 0:
            self.fail(path, f"expected a positive number, got {x!r}")
        return x

    def image_size(self, v: object, path: str) -> tuple[int, int]:
        if not (isinstance(v, list) and len(v) == 2
                and all(type(x) is int and 0 < x <= MAX_IMAGE_SIDE for x in v)):
            found = f"[{', '.join(_describe(x) for x in v)}]" if isinstance(v, list) else _describe(v)
            self.fail(path, f"expected 2 positive integers [width, height] of at most "
                            f"{MAX_IMAGE_SIDE} px, got {found}")
        return (v[0], v[1])

    def points(self, v: object, path: str, cols: int, rows: int | None = None) -> np.ndarray:
        """A list of ``rows`` (any number >= 1 if None) lists of ``cols`` finite numbers."""
        if not isinstance(v, list):
            self.fail(path, f"expected a list of [{cols} numbers], got {_describe(v)}")
        if rows is not None and len(v) != rows:
            self.fail(path, f"expected {rows} rows of {cols} numbers, got {len(v)} rows")
        if not v:
            self.fail(path, f"expected at least 1 point of {cols} numbers, got an empty list")
        for i, row in enumerate(v):
            if type(row) is not list or len(row) != cols:
                what = f"a list of {len(row)}" if type(row) is list else _describe(row)
                self.fail(_key(path, i), f"expected {cols} numbers, got {what}")
            for j, x in enumerate(row):
                if (type(x) is not float and type(x) is not int) or (
                    type(x) is int and abs(x) > 2**1000
                ):
                    self.fail(f"{path}[{i}][{j}]", f"expected a finite number, got {_describe(x)}")
        a = np.array(v, dtype=np.float64)
        bad = ~np.isfinite(a)
        if bad.any():
            i, j = (int(k) for k in np.argwhere(bad)[0])
            self.fail(f"{path}[{i}][{j}]", f"expected a finite number, got {v[i][j]!r}")
        big = np.abs(a) > MAX_MAGNITUDE
        if big.any():
            i, j = (int(k) for k in np.argwhere(big)[0])
            self.fail(f"{path}[{i}][{j}]", f"expected a number of magnitude at most "
                                           f"{MAX_MAGNITUDE:g}, got {v[i][j]!r}")
        return a

    def pixels(self, v: object, path: str, size: tuple[int, int]) -> np.ndarray:
        """Image points: finite, and at most one image size outside the image."""
        uv = self.points(v, path, 2)
        w, h = size
        out = (uv[:, 0] < -w) | (uv[:, 0] > 2 * w) | (uv[:, 1] < -h) | (uv[:, 1] > 2 * h)
        if out.any():
            i = int(np.argmax(out))
            self.fail(_key(path, i), f"expected a pixel position in or near the {w}x{h} image "
                                     f"(u in [{-w}, {2 * w}], v in [{-h}, {2 * h}]), got "
                                     f"{uv[i].tolist()}")
        return uv

    def vector(self, v: object, path: str, n: int) -> np.ndarray:
        if not isinstance(v, list) or len(v) != n:
            self.fail(path, f"expected {n} numbers, got {_describe(v)}")
        return np.array([self.number(x, _key(path, i)) for i, x in enumerate(v)])

    def rotation(self, v: object, path: str) -> np.ndarray:
        R = self.points(v, path, 3, rows=3)
        err = float(np.abs(R @ R.T - np.eye(3)).max())
        if err > ROTATION_TOL:
            self.fail(path, f"expected a rotation matrix (orthonormal within {ROTATION_TOL:g}), "
                            f"got max |R R^T - I| = {err:.3g}")
        det = float(np.linalg.det(R))
        if det < 0:
            self.fail(path, f"expected a rotation matrix (det +1), got det {det:.6g} "
                            "(a reflection)")
        return R

    def pose(self, v: object, path: str) -> np.ndarray:
        """``{R, t}`` -> 4x4 homogeneous matrix."""
        v = self.mapping(v, path, required=("R", "t"))
        T = np.eye(4)
        T[:3, :3] = self.rotation(v["R"], _key(path, "R"))
        T[:3, 3] = self.vector(v["t"], _key(path, "t"), 3)
        return T

    def format_tag(self, data: object, expected: str, other: str) -> dict:
        if not isinstance(data, dict):
            what = "an empty file" if data is None else _describe(data)
            self.fail("", f"expected a mapping at the top level (with format: {expected}), "
                          f"got {what}")
        if "format" not in data:
            self.fail("", f"missing required key 'format' (expected format: {expected})")
        tag = data["format"]
        if tag != expected:
            hint = " (this looks like the other file of the pair)" if tag == other else ""
            self.fail("format", f"expected {expected!r}, got {_describe(tag)}{hint}")
        return data


# --------------------------------------------------------------------------- file access
def _read_text(path: str | os.PathLike, cap: int) -> tuple[str, str]:
    """``(file, text)``: the path as given and the file's UTF-8 text, or ConfigError."""
    file = os.fsdecode(path)
    if "\0" in file:
        raise ConfigError(file, "", "cannot read the file: the path contains a NUL character")
    try:
        with _open_nonblocking(path) as fh:
            size = os.fstat(fh.fileno()).st_size
            if size > cap:
                raise ConfigError(file, "", f"file is {size} bytes, larger than the limit of "
                                            f"{cap} bytes; refusing to read it")
            check_file_memory(file, size)
            raw = _read_upto(fh, size, cap)
    except FileNotFoundError:
        raise ConfigError(file, "", "cannot read the file: no such file") from None
    except IsADirectoryError:
        raise ConfigError(file, "", "cannot read the file: it is a directory") from None
    except OSError as e:
        raise ConfigError(file, "", f"cannot read the file: {e.strerror or e}") from None
    if len(raw) > cap:
        raise ConfigError(file, "", f"file is larger than the limit of {cap} bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(file, "", f"expected UTF-8 text, got an invalid byte at offset "
                                    f"{e.start} ({e.reason})") from None
    return file, text.removeprefix("\ufeff")


def _open_nonblocking(path: str | os.PathLike):
    """``path`` open for unbuffered binary reading, without waiting for a writer: a named
    pipe nobody writes reads as empty instead of blocking in ``open`` (a pipe with a writer,
    such as ``<(...)``, reads as usual: the reads block again once it is open)."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    try:
        flags = fcntl.fcntl(fd, fcntl.F_GETFL)
        fcntl.fcntl(fd, fcntl.F_SETFL, flags & ~os.O_NONBLOCK)
        return open(fd, "rb", buffering=0)
    except BaseException:
        os.close(fd)
        raise


#: Reads of a file of unknown size (a pipe, /dev/stdin) go in chunks of this many bytes.
_READ_CHUNK = 2**20


def _read_upto(fh, size: int, cap: int) -> bytes:
    """The bytes of an open unbuffered file, at most ``cap + 1`` (one more tells "too large").

    The buffer is never larger than what is there: ``size`` (from ``fstat``; 0 for a pipe)
    plus one byte in the first read, then chunks of :data:`_READ_CHUNK` (a file that grew
    or has no size), so a 100 kB file costs 100 kB, not a buffer of ``cap`` (1 GiB)."""
    chunks: list[bytes] = []
    total = 0
    want = min(size + 1, cap + 1) if size > 0 else min(_READ_CHUNK, cap + 1)
    while total <= cap:
        b = fh.read(want)
        if not b:
            break
        chunks.append(b)
        total += len(b)
        want = min(_READ_CHUNK, cap + 1 - total)
        if want <= 0:
            break
    return chunks[0] if len(chunks) == 1 else b"".join(chunks)


def _write_text(text: str, path: str | os.PathLike, replace: bool = True) -> None:
    """Write ``text`` atomically (``io.atomic``; without ``replace`` an existing file is
    refused in the same step); an ``OSError`` becomes a ``ConfigError`` naming the file."""
    file = os.fsdecode(path)
    try:
        write_text_atomic(file, text, replace=replace)
    except OSError as e:
        raise ConfigError(file, "", f"cannot write the file: {e.strerror or e}") from None


# --------------------------------------------------------------------------- YAML
class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that refuses duplicate keys, merge keys, anchors and aliases.

    It tracks the key path while composing, so its errors name the offending key.
    """

    def __init__(self, stream: str, file: str):
        super().__init__(stream)
        self.file = file
        self._stack: list[str] = [""]
        self._mapping_paths: dict[int, str] = {}  # every node's key path, by id

    def compose_node(self, parent, index):  # noqa: D102 (PyYAML hook)
        path = self._stack[-1]
        if parent is not None and index is not None:
            if isinstance(index, int):
                path = _key(path, index)
            elif isinstance(index, ScalarNode):
                path = _key(path, index.value)
            else:
                path = f"{path}[?]"
        event = self.peek_event()
        mark = event.start_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}"
        if isinstance(event, AliasEvent):
            raise ConfigError(self.file, path, f"YAML aliases are not allowed (found *{event.anchor}"
                                               f" at {where}); write the value out in full")
        if event.anchor is not None:
            raise ConfigError(self.file, path, f"YAML anchors are not allowed (found &{event.anchor}"
                                               f" at {where}); write values out in full")
        self._stack.append(path)
        try:
            node = super().compose_node(parent, index)
        finally:
            self._stack.pop()
        self._mapping_paths[id(node)] = path
        return node

    def construct_object(self, node, deep=False):  # noqa: D102 (PyYAML hook)
        try:
            return super().construct_object(node, deep=deep)
        except (ConfigError, yaml.YAMLError, RecursionError, MemoryError):
            raise
        except Exception:  # noqa: BLE001 - any failure of a constructor on a bad scalar
            # e.g. an integer beyond Python's digit limit, a timestamp with month 13
            path = self._mapping_paths.get(id(node), "")
            m = node.start_mark
            where = f"line {m.line + 1}, column {m.column + 1}"
            if node.tag == "tag:yaml.org,2002:int":
                what = f"expected a finite number, got an integer of {len(str(node.value))} digits"
            else:
                what = f"invalid {node.tag.rsplit(':', 1)[-1]} value {str(node.value)[:40]!r}"
            raise ConfigError(self.file, path, f"{what} (at {where})") from None

    def construct_mapping(self, node: Node, deep: bool = False) -> dict:  # noqa: D102 (PyYAML hook)
        if isinstance(node, MappingNode):
            path = self._mapping_paths.get(id(node), "")
            seen: dict[object, int] = {}
            for key_node, _ in node.value:
                line = key_node.start_mark.line + 1
                if key_node.tag == "tag:yaml.org,2002:merge":
                    raise ConfigError(self.file, path, f"YAML merge keys (<<) are not allowed "
                                                       f"(line {line})")
                key = self.construct_object(key_node, deep=True)
                try:
                    first = seen.get(key)
                except TypeError:  # unhashable key: SafeConstructor reports it
                    continue
                if first is not None:
                    raise ConfigError(self.file, _key(path, key),
                                      f"duplicate key {key!r} (lines {first} and {line}); "
                                      "each key may appear only once in a mapping")
                seen[key] = line
        return super().construct_mapping(node, deep=deep)


# YAML 1.1 (PyYAML) reads a float only with a dot and a signed exponent: ``1e-3``, ``1E5``,
# ``1.5e3``, ``.5e2`` and ``-.5`` stay text there. Read them as the numbers YAML 1.2 (and
# JSON, and every user) means. Plain integers stay integers: a dot or an exponent is needed.
_FLOAT_1_2 = re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*\.[0-9_]*|\.[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)?
                            |[-+]?[0-9][0-9_]*[eE][-+]?[0-9]+)$""", re.X)
_StrictLoader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_1_2, list("-+0123456789."))


class _Dumper(yaml.SafeDumper):
    """SafeDumper that never writes anchors/aliases (the reader refuses them)."""

    def ignore_aliases(self, data):  # noqa: D102 (PyYAML hook)
        return True


class _Flow(dict):
    """A mapping written on one line (``{name: arm, parent: world, joint: rigid}``)."""


_Dumper.add_representer(
    _Flow, lambda d, m: d.represent_mapping("tag:yaml.org,2002:map", m, flow_style=True)
)


def _ord(c: object) -> int:
    return c if isinstance(c, int) else ord(c) if isinstance(c, str) and len(c) == 1 else 0


def _parse_yaml(text: str, file: str) -> Any:
    loader = None
    try:
        loader = _StrictLoader(text, file)  # checks for unprintable characters
        data = loader.get_single_data()
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        what = ", ".join(x for x in (e.context, e.problem) if x) or "syntax error"
        raise ConfigError(file, "", f"invalid YAML{where}: {what}") from None
    except yaml.reader.ReaderError as e:  # a control character; e.position counts characters
        pos = int(e.position)
        line = text.count("\n", 0, pos) + 1
        col = pos - (text.rfind("\n", 0, pos) + 1) + 1
        raise ConfigError(file, "", f"invalid YAML at line {line}, column {col}: unacceptable "
                                    f"character #x{_ord(e.character):04x} (control characters are not "
                                    "allowed)") from None
    except yaml.YAMLError as e:
        what = " ".join(str(e).split())
        raise ConfigError(file, "", f"invalid YAML: {what}") from None
    except RecursionError:
        raise ConfigError(file, "", "invalid YAML: nested too deeply") from None
    finally:
        if loader is not None:
            loader.dispose()
    if "\\u" in text or "\\U" in text:
        _check_unicode(data, file)
    return data


# --------------------------------------------------------------------------- JSON
def _parse_json(text: str, file: str) -> Any:
    flagged = False

    def pairs(items: list[tuple[str, Any]]) -> dict:
        nonlocal flagged
        out: dict = {}
        for k, v in items:
            if k in out:
                flagged = True
                dup = _DupDict(out)
                dup.dup = k
                return dup
            out[k] = v
        return out

    def constant(text: str) -> _NonFinite:
        nonlocal flagged
        flagged = True
        return _NonFinite(text)

    def integer(text: str) -> int | _NonFinite:
        nonlocal flagged
        if len(text) > _MAX_INT_DIGITS:
            flagged = True
            return _NonFinite(f"an integer of {len(text.lstrip('-'))} digits", "too large")
        return int(text)

    try:
        data = json.loads(text, object_pairs_hook=pairs, parse_constant=constant,
                          parse_int=integer)
    except json.JSONDecodeError as e:
        raise ConfigError(file, "", f"invalid JSON at line {e.lineno}, column {e.colno}: "
                                    f"{e.msg}") from None
    except RecursionError:
        raise ConfigError(file, "", "invalid JSON: nested too deeply") from None
    if flagged:
        _report_json_flag(data, file)
    if _SURROGATE_ESCAPE.search(text):
        _check_unicode(data, file)
    return data


def _report_json_flag(data: Any, file: str) -> NoReturn:
    """Raise for the first duplicate key or NaN/Infinity literal, in document order."""
    for path, v in _walk(data):
        if isinstance(v, _NonFinite):
            raise ConfigError(file, path, f"expected a finite number, got {v.text} ({v.why})")
        if isinstance(v, _DupDict):
            raise ConfigError(file, _key(path, v.dup), f"duplicate key {v.dup!r}; each key may "
                                                       "appear only once in an object")
    raise AssertionError("flagged JSON without a duplicate key or non-finite literal")


# --------------------------------------------------------------------------- setup
def load_setup(path: str | os.PathLike) -> Setup:
    """Read a ``setup.yaml`` (format ``slrigid-setup/1``).

    Parameters
    ----------
    path : str or path-like
        The file; error messages name it as given.

    Returns
    -------
    Setup
        Angles in radians, axes of unit length, ``fixed`` poses as 4x4 arrays.

    Raises
    ------
    ConfigError
        Unreadable, too large, not UTF-8, invalid YAML, or not following FORMATS.md.
    KinematicTreeError
        The frames do not form a tree rooted at ``world``.
    """
    file, text = _read_text(path, MAX_SETUP_BYTES)
    return setup_from_dict(_parse_yaml(text, file), file)


def setup_from_dict(data: Any, file: str = "setup.yaml") -> Setup:
    """Validate the parsed content of a setup file (as :func:`load_setup` does)."""
    c = _Checker(file)
    c.format_tag(data, SETUP_FORMAT, OBSERVATIONS_FORMAT)
    c.mapping(data, "", required=("format", "name", "unit", "frames", "cameras", "targets"),
              optional=("variants",))
    name = c.name(data["name"], "name")
    unit = c.text(data["unit"], "unit")
    frames = _read_frames(c, data["frames"])
    known = [WORLD] + [f.name for f in frames]
    cameras = _read_cameras(c, data["cameras"], known)
    targets = []
    first: dict[str, int] = {}
    for i, item in enumerate(c.seq(data["targets"], "targets", nonempty=True)):
        p = f"targets[{i}]"
        c.mapping(item, p, required=("name", "frame"), optional=("board",))
        tname = c.name(item["name"], f"{p}.name", "a target name")
        if "board" in item:  # the board geometry, for detect/import (io.detect parses it)
            board = c.text(item["board"], f"{p}.board")
            if not board.strip():
                c.fail(f"{p}.board", "expected a board spec such as chessboard:9x6:0.025, "
                                     "got an empty text")
        if tname in first:
            c.fail(f"{p}.name", f"duplicate target name {tname!r} (already at targets"
                                f"[{first[tname]}])")
        first[tname] = i
        targets.append(Target(tname, _frame_ref(c, item["frame"], f"{p}.frame", known)))
    variants = _read_variants(c, data["variants"], known) if "variants" in data else {}
    return Setup(name=name, unit=unit, frames=tuple(frames), cameras=tuple(cameras),
                 targets=tuple(targets), variants=variants, source=file)


def _frame_ref(c: _Checker, v: object, path: str, known: list[str]) -> str:
    frame = c.name(v, path, "a frame name")
    if frame not in known:
        c.fail(path, f"unknown frame {frame!r} (expected 'world' or a declared frame: "
                     f"{_names(known[1:])})")
    return frame


def _read_frames(c: _Checker, v: object) -> list[Frame]:
    frames: list[Frame] = []
    first: dict[str, int] = {}
    for i, item in enumerate(c.seq(v, "frames")):
        p = f"frames[{i}]"
        c.mapping(item, p, required=("name", "parent", "joint"))
        name = c.name(item["name"], f"{p}.name", "a frame name")
        if name == WORLD:
            c.fail(f"{p}.name", "'world' is the implicit root of the tree and cannot be declared")
        if name in first:
            c.fail(f"{p}.name", f"duplicate frame name {name!r} (already declared at "
                                f"frames[{first[name]}])", tree=True)
        first[name] = i
        parent = c.name(item["parent"], f"{p}.parent",
                        "a parent frame name ('world' or a declared frame)", tree=True)
        frames.append(Frame(name, parent, _read_joint(c, item["joint"], f"{p}.joint")))
    _check_tree(c, frames)
    return frames


def _check_tree(c: _Checker, frames: list[Frame]) -> None:
    """The frames plus ``world`` must form an arborescence rooted at ``world``."""
    index = {f.name: i for i, f in enumerate(frames)}
    for i, f in enumerate(frames):
        if f.parent != WORLD and f.parent not in index:
            c.fail(f"frames[{i}].parent", f"unknown parent {f.parent!r} (expected 'world' or a "
                                          f"declared frame: {_names(index)})", tree=True)
    g = nx.DiGraph()
    g.add_node(WORLD)
    g.add_nodes_from(index)
    g.add_edges_from((f.parent, f.name) for f in frames)
    if nx.is_arborescence(g):  # every frame has one parent, so the root is world
        return
    parent = {f.name: f.parent for f in frames}
    for i, f in enumerate(frames):  # the first frame whose parent chain misses world
        chain, cur = [f.name], f.parent
        while cur != WORLD and cur not in chain:
            chain.append(cur)
            cur = parent[cur]
        if cur == WORLD:
            continue
        cycle = " -> ".join(chain[chain.index(cur):] + [cur])
        if cur == f.name and len(chain) == 1:
            msg = f"frame {f.name!r} is its own parent"
        elif cur == f.name:
            msg = f"the frames form a cycle {cycle}; a parent chain must end at 'world'"
        else:
            msg = (f"frame {f.name!r} never reaches 'world': its parent chain enters the cycle "
                   f"{cycle}")
        c.fail(f"frames[{i}].parent", msg, tree=True)
    c.fail("frames", "the frames do not form a tree rooted at 'world'", tree=True)


def _read_joint(c: _Checker, v: object, path: str) -> Joint:
    """A joint spec: a bare word or a mapping with ``type`` (FORMATS.md, joint types)."""
    if isinstance(v, str):
        if v in _BARE_JOINTS:
            return Joint(v, pose=np.eye(4) if v == "fixed" else None)
        if v in ("revolute", "prismatic"):
            q = "angle" if v == "revolute" else "position"
            c.fail(path, f"a {v} joint needs a mapping such as {{type: {v}, axis: [0, 0, 1], "
                         f"{q}: measured}}, got the bare word {v!r}")
        c.fail(path, f"unknown joint type {v!r} (expected one of {', '.join(JOINT_TYPES)})")
    if not isinstance(v, dict):
        c.fail(path, f"expected a joint type ({', '.join(_BARE_JOINTS)}) or a mapping with "
                     f"'type', got {_describe(v)}")
    if "type" not in v:
        c.fail(path, f"missing required key 'type' (one of {', '.join(JOINT_TYPES)})")
    jt = v["type"]
    if not isinstance(jt, str) or jt not in JOINT_TYPES:
        c.fail(_key(path, "type"), f"unknown joint type {_describe(jt)} (expected one of "
                                   f"{', '.join(JOINT_TYPES)})")
    required, optional = _JOINT_KEYS[jt]
    hints = {**dict.fromkeys(_NOISE_KEYS, _NOISE_HINT),
             **_JOINT_HINTS.get(jt, {"axis": "only revolute and prismatic joints have an axis"})}
    c.mapping(v, path, required=("type",) + required, optional=optional, hints=hints)
    if jt == "fixed":
        return Joint("fixed", pose=c.pose(v["pose"], _key(path, "pose")) if "pose" in v
                     else np.eye(4))
    if jt == "measured":
        sr = _read_sigma(c, v, path, "sigma_rotation_deg")
        st = _read_sigma(c, v, path, "sigma_translation")
        if (sr is None) != (st is None):
            have, miss = (("sigma_rotation_deg", "sigma_translation") if st is None
                          else ("sigma_translation", "sigma_rotation_deg"))
            c.fail(_key(path, have), f"a noisy measured pose needs both sigma_rotation_deg and "
                                     f"sigma_translation (a number or 'estimate'); {miss} is "
                                     "missing")
        est = tuple(n for n, x in (("sigma_rotation", sr), ("sigma_translation", st))
                    if x == "estimate")
        return Joint("measured",
                     sigma_rotation=math.radians(sr) if isinstance(sr, float) else None,
                     sigma_translation=st if isinstance(st, float) else None, estimate=est)
    if jt not in ("revolute", "prismatic"):
        return Joint(jt)
    revolute = jt == "revolute"
    axis = c.vector(v["axis"], _key(path, "axis"), 3)
    norm = float(np.linalg.norm(axis))
    if not norm >= MIN_AXIS_NORM:
        c.fail(_key(path, "axis"), f"expected a non-zero axis, got {axis.tolist()} "
                                   f"(length {norm:g})")
    qkey, skey = ("angle", "sigma_deg") if revolute else ("position", "sigma")
    value = c.choice(v[qkey], _key(path, qkey), ("measured", "unknown"))
    offset = c.number(v["offset"], _key(path, "offset")) if "offset" in v else 0.0
    scale = c.choice(v.get("scale", "known"), _key(path, "scale"), ("known", "unknown"))
    sigma = None
    if skey in v and value != "measured":
        c.fail(_key(path, skey), f"{skey} is only allowed with {qkey}: measured, "
                                 f"got {qkey}: {value}")
    sg = _read_sigma(c, v, path, skey)
    if isinstance(sg, float):
        sigma = math.radians(sg) if revolute else sg
    return Joint(jt, axis=axis / norm, value=value,
                 offset=math.radians(offset) if revolute else offset, scale=scale, sigma=sigma,
                 estimate=("sigma",) if sg == "estimate" else ())


def _read_sigma(c: _Checker, v: dict, path: str, key: str) -> float | str | None:
    """A noise key: a positive number, the word ``estimate``, or None when absent."""
    if key not in v:
        return None
    if v[key] == "estimate":
        return "estimate"
    if isinstance(v[key], str):
        c.fail(_key(path, key), f"expected a positive number or the word 'estimate', got "
                                f"{_describe(v[key])}")
    return c.positive(v[key], _key(path, key))


def _read_fix(c: _Checker, v: object, path: str, model: str) -> tuple[str, ...]:
    params = MODEL_PARAMS[model]
    chosen: set[str] = set()
    for i, x in enumerate(c.seq(v, path)):
        if not isinstance(x, str):
            c.fail(_key(path, i), f"expected a parameter name, got {_describe(x)}")
        canon = PARAM_ALIASES.get(x, x)
        if canon not in params:
            c.fail(_key(path, i), f"unknown parameter {x!r} for model {model} (parameters: "
                                  f"{', '.join(params)}; u0, v0 are aliases of cx, cy)")
        if canon in chosen:
            c.fail(_key(path, i), f"parameter {canon!r} is listed twice")
        chosen.add(canon)
    return tuple(p for p in params if p in chosen)


def _read_cameras(c: _Checker, v: object, known: list[str]) -> list[Camera]:
    cameras: list[Camera] = []
    first: dict[str, int] = {}
    for i, item in enumerate(c.seq(v, "cameras", nonempty=True)):
        p = f"cameras[{i}]"
        c.mapping(item, p, required=("name", "frame", "image_size"),
                  optional=("model", "fix", "intrinsics"))
        name = c.name(item["name"], f"{p}.name", "a camera name")
        if name in first:
            c.fail(f"{p}.name", f"duplicate camera name {name!r} (already at cameras"
                                f"[{first[name]}])")
        first[name] = i
        frame = _frame_ref(c, item["frame"], f"{p}.frame", known)
        size = c.image_size(item["image_size"], f"{p}.image_size")
        model = c.choice(item.get("model", "Cal3DS2"), f"{p}.model", MODEL_PARAMS)
        fix = _read_fix(c, item["fix"], f"{p}.fix", model) if "fix" in item else ("s",)
        group = c.name(item["intrinsics"], f"{p}.intrinsics", "an intrinsics group name") \
            if "intrinsics" in item else ""
        cameras.append(Camera(name, frame, size, model, fix, group))
    leader: dict[str, int] = {}
    for i, cam in enumerate(cameras):
        if not cam.intrinsics:
            continue
        g = cam.intrinsics
        if g in first and not cameras[first[g]].intrinsics:
            c.fail(f"cameras[{i}].intrinsics", f"intrinsics group {g!r} has the name of camera "
                                               f"{g!r}, which is not in the group; rename it")
        if g not in leader:
            leader[g] = i
            continue
        lead = cameras[leader[g]]
        for attr in ("model", "image_size", "fix"):
            mine, theirs = getattr(cam, attr), getattr(lead, attr)
            if mine != theirs:
                if attr != "model":
                    mine, theirs = list(mine), list(theirs)
                c.fail(f"cameras[{i}].{attr}",
                       f"camera {cam.name!r} shares intrinsics group {g!r} with camera "
                       f"{lead.name!r}, so expected {attr} {theirs}, got {mine}")
    return cameras


def _read_variants(c: _Checker, v: object, known: list[str]) -> dict[str, dict[str, Joint]]:
    v = c.mapping(v, "variants", optional=None)
    out: dict[str, dict[str, Joint]] = {}
    for vname, over in v.items():
        p = _key("variants", vname)
        c.name(vname, p, "a variant name")
        if vname == "base":
            c.fail(p, "'base' names the setup without variants and cannot be a variant name")
        c.mapping(over, p, optional=None)
        joints: dict[str, Joint] = {}
        for fname, spec in over.items():
            q = _key(p, fname)
            if fname == WORLD:
                c.fail(q, "'world' has no joint to override")
            if fname not in known:
                c.fail(q, f"unknown frame {fname!r} (declared frames: {_names(known[1:])})")
            joints[fname] = _read_joint(c, spec, q)
        out[vname] = joints
    return out


# --------------------------------------------------------------------------- observations
def load_observations(path: str | os.PathLike, setup: Setup | None = None) -> Observations:
    """Read an ``observations.json`` (format ``slrigid-observations/1``).

    Parameters
    ----------
    path : str or path-like
        The file; error messages name it as given.
    setup : Setup, optional
        The rig the observations belong to. With it, numeric ``measured`` values are
        converted (degrees -> radians for revolute joints, lengths kept for prismatic ones)
        and :func:`check_consistency` runs. Without it, only pose-valued ``measured`` entries
        can be read: a numeric one raises ConfigError, since its unit depends on the joint.

    Returns
    -------
    Observations
        Points as float64 arrays, ``initial_pose`` and measured poses as 4x4 arrays,
        ``initial`` keys with the aliases u0, v0 replaced by cx, cy.
    """
    file, text = _read_text(path, MAX_OBSERVATIONS_BYTES)
    return observations_from_dict(_parse_json(text, file), setup, file)


def observations_from_dict(data: Any, setup: Setup | None = None,
                           file: str = "observations.json") -> Observations:
    """Validate the parsed content of an observations file (as :func:`load_observations`)."""
    c = _Checker(file)
    c.format_tag(data, OBSERVATIONS_FORMAT, SETUP_FORMAT)
    c.mapping(data, "", required=("format", "cameras", "configurations"))
    cameras: dict[str, CameraInfo] = {}
    for name, info in c.mapping(data["cameras"], "cameras", optional=None).items():
        p = _key("cameras", name)
        c.name(name, p, "a camera name")
        c.mapping(info, p, required=("image_size",), optional=("initial",))
        size = c.image_size(info["image_size"], f"{p}.image_size")
        initial = _read_initial(c, info["initial"], f"{p}.initial") if "initial" in info else None
        cameras[name] = CameraInfo(size, initial)
    kinds = _measured_kinds(setup) if setup is not None else None
    configs: list[Configuration] = []
    ids: dict[str, int] = {}
    for i, cfg in enumerate(c.seq(data["configurations"], "configurations")):
        p = f"configurations[{i}]"
        c.mapping(cfg, p, required=("id", "observations"), optional=("measured",))
        cid = c.name(cfg["id"], f"{p}.id", "a configuration id")
        if cid in ids:
            c.fail(f"{p}.id", f"duplicate configuration id {cid!r} (already used by "
                              f"configurations[{ids[cid]}])")
        ids[cid] = i
        measured = {}
        for fname, x in c.mapping(cfg.get("measured", {}), f"{p}.measured", optional=None).items():
            q = _key(f"{p}.measured", fname)
            c.name(fname, q, "a frame name")
            measured[fname] = _read_measured(c, x, q, fname, kinds, setup)
        obs = [_read_observation(c, ob, f"{p}.observations[{j}]", cameras)
               for j, ob in enumerate(c.seq(cfg["observations"], f"{p}.observations"))]
        configs.append(Configuration(cid, measured, tuple(obs)))
    _check_pairs(c, configs)
    out = Observations(cameras=cameras, configurations=tuple(configs), source=file)
    if setup is not None:
        check_consistency(setup, out)
    return out


def check_measured(data: Any, setup: Setup, file: str) -> dict[str, dict[str, Any]]:
    """Validate a mapping configuration id -> {frame: measured value} (``slrigid detect
    --measured FILE``) as the ``measured`` blocks of an observations file are, with errors
    naming ``file`` and ``ID.FRAME``; the values are returned as written (degrees)."""
    c = _Checker(file)
    kinds = _measured_kinds(setup)
    out: dict[str, dict[str, Any]] = {}
    for cid, vals in c.mapping(data, "", optional=None).items():
        c.name(cid, _key("", cid), "a configuration id")
        for fname, x in c.mapping(vals, _key("", cid), optional=None).items():
            q = _key(_key("", cid), fname)
            c.name(fname, q, "a frame name")
            _read_measured(c, x, q, fname, kinds, setup)
        out[cid] = dict(vals)
    return out


def _read_initial(c: _Checker, v: object, path: str) -> dict[str, float]:
    out: dict[str, float] = {}
    for k, x in c.mapping(v, path, optional=None).items():
        q = _key(path, k)
        canon = PARAM_ALIASES.get(k, k)
        if canon not in _ALL_PARAMS:
            c.fail(q, f"unknown camera parameter {k!r} (known: {', '.join(_ALL_PARAMS)}; "
                      "u0, v0 are aliases of cx, cy)")
        if canon in out:
            c.fail(q, f"parameter {canon!r} is given twice ({k!r} and {canon!r} are the same)")
        out[canon] = c.number(x, q)
    return out


def _read_measured(c: _Checker, x: object, path: str, frame: str,
                   kinds: dict[str, set[str]] | None, setup: Setup | None) -> float | np.ndarray:
    if isinstance(x, dict):
        T = c.pose(x, path)
        if kinds is not None:
            assert setup is not None  # kinds are the setup's
            k = kinds.get(frame) or c.fail(path, _not_measured(setup, frame, reading=True))
            if "measured" not in k:
                c.fail(path, f"frame {frame!r} has a {'/'.join(sorted(k))} joint: expected a "
                             "number (degrees for revolute, length for prismatic), got a pose")
        return T
    if not (type(x) is int or type(x) is float):
        c.fail(path, f"expected a number (degrees or length) or a pose {{R, t}}, "
                     f"got {_describe(x)}")
    value = c.number(x, path)
    if kinds is None:
        c.fail(path, "a numeric measured value is degrees for a revolute joint and a length "
                     "for a prismatic one, so it needs the setup: use "
                     "load_observations(path, setup)")
    assert setup is not None  # kinds are the setup's
    k = kinds.get(frame) or c.fail(path, _not_measured(setup, frame, reading=True))
    if "revolute" in k and "prismatic" in k:
        c.fail(path, f"frame {frame!r} is revolute in one variant and prismatic in another, "
                     "so its measured number has no single unit")
    if "revolute" in k:
        return math.radians(value)
    if "prismatic" in k:
        return value
    c.fail(path, f"frame {frame!r} has a measured joint: expected a pose {{R, t}}, got a number")


def _not_measured(setup: Setup, frame: str, reading: bool = False) -> str:
    try:
        joint = setup.frame(frame).joint
    except KeyError:
        return f"no frame {frame!r} in {setup.source} (frames: {_names(setup.frame_names)})"
    if reading and frame in _overridden(setup):
        return (f"frame {frame!r} has a joint set by a variant ({setup.name}), so this value "
                "cannot be interpreted: read the observations with the base setup, then run "
                "check_consistency(setup.with_variant(name), observations)")
    return (f"frame {frame!r} has a {_joint_words(joint)} joint, which takes no measured value "
            "(only 'measured' joints and revolute/prismatic joints with angle/position: "
            "measured do)")


def _read_observation(c: _Checker, ob: object, p: str,
                      cameras: dict[str, CameraInfo]) -> Observation:
    ob = c.mapping(ob, p, required=("camera", "target", "image_points", "target_points"),
                   optional=("image", "initial_pose"))
    cam = c.name(ob["camera"], f"{p}.camera", "a camera name")
    if cam not in cameras:
        c.fail(f"{p}.camera", f"camera {cam!r} is not listed under 'cameras' (listed: "
                              f"{_names(cameras)})")
    target = c.name(ob["target"], f"{p}.target", "a target name")
    image = c.text(ob["image"], f"{p}.image") if "image" in ob else ""
    uv = c.pixels(ob["image_points"], f"{p}.image_points", cameras[cam].image_size)
    xyz = c.points(ob["target_points"], f"{p}.target_points", 3)
    if len(uv) != len(xyz):
        c.fail(f"{p}.target_points", f"expected {len(uv)} points (one per image point), "
                                     f"got {len(xyz)}")
    pose = c.pose(ob["initial_pose"], f"{p}.initial_pose") if "initial_pose" in ob else None
    return Observation(cam, target, uv, xyz, image, pose)


def _check_pairs(c: _Checker, configs: Iterable[Configuration]) -> None:
    """A camera sees a target at most once per configuration."""
    for i, cfg in enumerate(configs):
        seen: dict[tuple[str, str], int] = {}
        for j, ob in enumerate(cfg.observations):
            pair = (ob.camera, ob.target)
            if pair in seen:
                c.fail(f"configurations[{i}].observations[{j}]",
                       f"camera {ob.camera!r} sees target {ob.target!r} twice in configuration "
                       f"{cfg.id!r} (also at observations[{seen[pair]}])")
            seen[pair] = j


def check_consistency(setup: Setup, observations: Observations) -> None:
    """Check that ``observations`` fit ``setup`` (rerun it after ``setup.with_variant(name)``).

    Checks: cameras and targets named by observations exist; ``observations.cameras`` lists
    exactly the setup's cameras, with the same image size and only parameter names of the
    camera's model in ``initial``; every camera is in at least one observation; a camera
    sees a target at most once per configuration; every ``measured`` entry is for a frame
    with a measured joint (here or in one of the setup's variants) and has the right kind
    (number or 4x4 pose); every frame with a measured joint on the world -> camera or
    world -> target path of an observation has a value in that configuration.

    For a setup returned by ``Setup.with_variant``, values of frames whose joint the variant
    replaced by a non-measured one are accepted (they were checked against the base setup
    when the file was read) and are simply unused.

    Raises
    ------
    ConfigError
        Naming ``observations.source`` and the key path.
    """
    c = _Checker(observations.source)
    src = setup.source
    cams = {cam.name: cam for cam in setup.cameras}
    targets = {t.name: t for t in setup.targets}
    for name, info in observations.cameras.items():
        p = _key("cameras", name)
        if name not in cams:
            c.fail(p, f"camera {name!r} is not in {src} (cameras there: {_names(cams)})")
        cam = cams[name]
        if tuple(info.image_size) != tuple(cam.image_size):
            c.fail(f"{p}.image_size", f"expected {list(cam.image_size)} as in {src}, "
                                      f"got {list(info.image_size)}")
        for k in info.initial or {}:
            if k not in cam.param_names:
                c.fail(_key(f"{p}.initial", k), f"{k!r} is not a parameter of model "
                                                f"{cam.model} ({', '.join(cam.param_names)})")
    for name in cams:
        if name not in observations.cameras:
            c.fail("cameras", f"camera {name!r} of {src} is missing (expected an entry with "
                              "its image_size)")
    _check_pairs(c, observations.configurations)
    now = {f.name: f.joint for f in setup.frames if _is_measured_joint(f.joint)}
    kinds = _measured_kinds(setup)
    overridden = _overridden(setup)  # their base joint may be measured: values are unused
    paths: dict[str, list[str]] = {}
    used: set[str] = set()
    for i, cfg in enumerate(observations.configurations):
        p = f"configurations[{i}]"
        for fname, val in cfg.measured.items():
            q = _key(f"{p}.measured", fname)
            allowed = {now[fname].type} if fname in now else kinds.get(fname)
            if not allowed and fname in overridden:
                continue
            if not allowed:
                c.fail(q, _not_measured(setup, fname))
            is_pose = isinstance(val, np.ndarray) and val.shape == (4, 4)
            if (is_pose or _is_number(val)) and not np.all(np.isfinite(val)):
                c.fail(q, f"expected finite values, got {val!r}")
            if is_pose and "measured" not in allowed:
                c.fail(q, f"frame {fname!r} has a {'/'.join(sorted(allowed))} joint: expected "
                          "a number, got a pose")
            if not is_pose and not (_is_number(val) and allowed - {"measured"}):
                c.fail(q, f"frame {fname!r} has a {'/'.join(sorted(allowed))} joint: expected "
                          f"{'a 4x4 pose' if 'measured' in allowed else 'a number'}, got "
                          f"{_describe(val) if not isinstance(val, np.ndarray) else val.shape}")
        for j, ob in enumerate(cfg.observations):
            op = f"{p}.observations[{j}]"
            if ob.camera not in cams:
                c.fail(f"{op}.camera", f"camera {ob.camera!r} is not in {src} (cameras there: "
                                       f"{_names(cams)})")
            if ob.target not in targets:
                c.fail(f"{op}.target", f"target {ob.target!r} is not in {src} (targets there: "
                                       f"{_names(targets)})")
            used.add(ob.camera)
            for role, who, frame in (("camera", ob.camera, cams[ob.camera].frame),
                                     ("target", ob.target, targets[ob.target].frame)):
                if frame not in paths:
                    paths[frame] = setup.path_from_world(frame)
                for f in paths[frame]:
                    if f in now and f not in cfg.measured:
                        c.fail(f"{p}.measured",
                               f"configuration {cfg.id!r} has no measured value for frame "
                               f"{f!r} ({_joint_words(now[f])}), which lies between world and "
                               f"{role} {who!r} of observations[{j}]")
    for name in cams:
        if name not in used:
            c.fail("configurations", f"camera {name!r} of {src} appears in no observation "
                                     "(each camera needs at least one)")


# --------------------------------------------------------------------------- writers
def _plain(v: Any) -> Any:
    """Numpy arrays/scalars and tuples -> plain Python lists, floats, ints."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return v


def _deg(rad: float) -> float:
    """Degrees of ``rad``: the shortest decimal that converts back to exactly ``rad``."""
    deg = math.degrees(rad)
    for digits in range(1, 18):
        short = float(f"{deg:.{digits}g}")
        if math.radians(short) == rad:
            return short
    return deg


def _pose_to_file(T: np.ndarray) -> dict:
    T = np.asarray(T, dtype=float)
    return {"R": T[:3, :3].tolist(), "t": T[:3, 3].tolist()}


def _joint_to_file(j: Joint) -> str | dict:
    if j.type == "fixed":
        if j.pose is None or np.array_equal(j.pose, np.eye(4)):
            return "fixed"
        return {"type": "fixed", "pose": _pose_to_file(j.pose)}
    if j.noisy_pose:
        sr, st = j.sigma_rotation, j.sigma_translation
        return {"type": "measured",
                "sigma_rotation_deg": ("estimate" if "sigma_rotation" in j.estimate or sr is None
                                       else _deg(sr)),
                "sigma_translation": ("estimate" if "sigma_translation" in j.estimate or st is None
                                      else float(st))}
    if not j.is_scalar_joint:
        return j.type
    revolute = j.type == "revolute"
    assert j.axis is not None  # a revolute / prismatic joint's
    out: dict[str, Any] = {"type": j.type, "axis": [float(x) for x in j.axis],
                           "angle" if revolute else "position": j.value}
    if j.offset:
        out["offset"] = _deg(j.offset) if revolute else float(j.offset)
    if j.scale != "known":
        out["scale"] = j.scale
    if j.sigma is not None:
        out["sigma_deg" if revolute else "sigma"] = (
            _deg(j.sigma) if revolute else float(j.sigma))
    elif "sigma" in j.estimate:
        out["sigma_deg" if revolute else "sigma"] = "estimate"
    return out


def setup_to_dict(setup: Setup) -> dict:
    """The FORMATS.md layout of ``setup`` (degrees in the file), ready for YAML."""
    cameras = []
    for cam in setup.cameras:
        d: dict[str, Any] = {"name": cam.name, "frame": cam.frame,
                             "image_size": [int(x) for x in cam.image_size],
                             "model": cam.model, "fix": list(cam.fix)}
        if cam.intrinsics:
            d["intrinsics"] = cam.intrinsics
        cameras.append(d)
    out: dict[str, Any] = {
        "format": SETUP_FORMAT,
        "name": setup.name,
        "unit": setup.unit,
        "frames": [{"name": f.name, "parent": f.parent, "joint": _joint_to_file(f.joint)}
                   for f in setup.frames],
        "cameras": cameras,
        "targets": [{"name": t.name, "frame": t.frame} for t in setup.targets],
    }
    if setup.variants:
        out["variants"] = {v: {f: _joint_to_file(j) for f, j in over.items()}
                           for v, over in setup.variants.items()}
    return out


def observations_to_dict(obs: Observations, setup: Setup | None = None) -> dict:
    """The FORMATS.md layout of ``obs`` (degrees in the file), ready for JSON.

    ``setup`` is needed when a configuration has numeric ``measured`` values: it tells
    radians (revolute, written in degrees) from lengths (prismatic).
    """
    kinds = _measured_kinds(setup) if setup is not None else None
    cameras = {}
    for name, info in obs.cameras.items():
        d: dict[str, Any] = {"image_size": [int(x) for x in info.image_size]}
        if info.initial is not None:
            d["initial"] = {k: float(x) for k, x in info.initial.items()}
        cameras[name] = d
    configs = []
    for i, cfg in enumerate(obs.configurations):
        measured: dict[str, Any] = {}
        for fname, val in cfg.measured.items():
            if isinstance(val, np.ndarray) and val.shape == (4, 4):
                measured[fname] = _pose_to_file(val)
                continue
            k = kinds.get(fname, set()) if kinds is not None else None
            if not k or ("revolute" in k) == ("prismatic" in k):
                why = "no setup was given" if k is None else "the setup does not say"
                raise ConfigError(obs.source, _key(f"configurations[{i}].measured", fname),
                                  f"cannot write a numeric measured value: {why} whether it is "
                                  "an angle (written in degrees) or a length")
            measured[fname] = _deg(float(val)) if "revolute" in k else float(val)
        observations = []
        for ob in cfg.observations:
            d = {"camera": ob.camera, "target": ob.target}
            if ob.image:
                d["image"] = ob.image
            d["image_points"] = np.asarray(ob.image_points, dtype=float).tolist()
            d["target_points"] = np.asarray(ob.target_points, dtype=float).tolist()
            if ob.initial_pose is not None:
                d["initial_pose"] = _pose_to_file(ob.initial_pose)
            observations.append(d)
        configs.append({"id": cfg.id, "measured": measured, "observations": observations})
    return {"format": OBSERVATIONS_FORMAT, "cameras": cameras, "configurations": configs}


def write_setup(setup_or_dict: Setup | Mapping, path: str | os.PathLike) -> None:
    """Write a setup (or a dict in the file layout, written as given) to ``path`` as YAML."""
    d = setup_to_dict(setup_or_dict) if isinstance(setup_or_dict, Setup) else setup_or_dict
    d = _plain(d)
    for key in ("frames", "targets"):  # one line per entry, as in FORMATS.md
        if isinstance(d, dict) and isinstance(d.get(key), list):
            d[key] = [_Flow(x) if isinstance(x, dict) else x for x in d[key]]
    text = yaml.dump(d, Dumper=_Dumper, sort_keys=False, default_flow_style=None,
                     allow_unicode=True, width=4096)
    _write_text(f"# {SETUP_FORMAT} (FORMATS.md), written by slrigid\n" + text, path)


def _json_compact(v: Any) -> bool:
    """True for values written on one line: scalars, lists without mappings, leaf mappings."""
    if isinstance(v, dict):
        if set(v) == {"R", "t"}:
            return True
        return all(not isinstance(x, dict | list) for x in v.values())
    if isinstance(v, list):
        return all(not isinstance(x, dict) and _json_compact(x) for x in v)
    return True


def _json_text(v: Any, level: int = 0) -> str:
    if _json_compact(v):
        return json.dumps(v, allow_nan=False, ensure_ascii=False)
    pad, end = "  " * (level + 1), "  " * level
    if isinstance(v, dict):
        items = [f"{pad}{json.dumps(k, ensure_ascii=False)}: {_json_text(x, level + 1)}"
                 for k, x in v.items()]
        return "{\n" + ",\n".join(items) + "\n" + end + "}" if items else "{}"
    items = [pad + _json_text(x, level + 1) for x in v]
    return "[\n" + ",\n".join(items) + "\n" + end + "]" if items else "[]"


def write_observations(obs_or_dict: Observations | Mapping, path: str | os.PathLike,
                       setup: Setup | None = None, *, replace: bool = True) -> None:
    """Write observations (or a dict in the file layout, written as given) as JSON.

    ``setup`` is needed for numeric ``measured`` values (see :func:`observations_to_dict`).
    Without ``replace`` an existing ``path`` is refused (``io.atomic.OutputExistsError``).
    """
    d = (observations_to_dict(obs_or_dict, setup) if isinstance(obs_or_dict, Observations)
         else obs_or_dict)
    try:
        text = _json_text(_plain(d))
    except ValueError as e:  # NaN or Infinity
        raise ConfigError(os.fsdecode(path), "", f"cannot write JSON: {e}") from None
    _write_text(text + "\n", path, replace)

"""io layer: file names made from user text (camera, target, frame, variant, configuration
names), and the guard that keeps every writer inside its output folder.

Names in the input files are free text (FORMATS.md sets no pattern), so a name never becomes a
file name as it is: ``safe_stem`` keeps a readable part of it and, whenever that part differs
from the name, adds a short hash of the whole name, so two different names never share a file.
``inside`` is the check every writer that builds a path from a name goes through.
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path

from ..errors import InputError

_SAFE = re.compile(r"[A-Za-z0-9._-]+")
_UNSAFE_RUN = re.compile(r"[^A-Za-z0-9_-]+")
MAX_STEM = 64  # characters of the readable part; file systems allow 255 bytes per name


def safe_stem(name: str) -> str:
    """A file-name stem for ``name``: only ``[A-Za-z0-9._-]``, never starting with a dot, never
    a path, at most ``MAX_STEM`` + 9 characters. A name that is already such a stem is kept
    as it is; any other gets its unsafe runs replaced by ``_`` and ``-`` plus 8 hex digits of
    its SHA-256, so distinct names give distinct stems."""
    text = str(name)
    if _SAFE.fullmatch(text) and not text.startswith(".") and len(text) <= MAX_STEM:
        return text
    readable = _UNSAFE_RUN.sub("_", text).strip("_")[:MAX_STEM] or "name"
    digest = hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()[:8]
    return f"{readable}-{digest}"


def inside(outdir: str | os.PathLike, filename: str) -> Path:
    """``outdir / filename``, refusing (``InputError``) a file name that would leave
    ``outdir``: a path separator, ``..``, an absolute path, or a symbolic link at the target
    that points elsewhere."""
    if not filename or filename in (".", "..") or "/" in filename or "\\" in filename \
            or "\0" in filename or os.path.isabs(filename):
        raise InputError(f"refusing to write {filename!r}: not a plain file name inside {outdir}")
    out = Path(outdir)
    path = out / filename
    if path.is_symlink():
        target = path.resolve()
        if target.parent != out.resolve():
            raise InputError(f"refusing to write {path}: a symbolic link to {target}, outside {out}")
    return path

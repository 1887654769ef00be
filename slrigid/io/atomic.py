"""io layer: the one atomic writer: a file is replaced whole or not at all, never left half written."""

from __future__ import annotations

import contextlib
import json
import os
import secrets
from pathlib import Path


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` through a temporary file in the same folder, created
    exclusively with mode 0666 & ~umask, flushed to disk and renamed over ``path``: a reader
    sees the old file or the new one, never a part; a failure leaves no temporary file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_json_atomic(path: str | os.PathLike, data: dict) -> None:
    """``data`` as JSON (indent 1, no NaN) and a final newline, written atomically."""
    write_text_atomic(path, json.dumps(data, indent=1, allow_nan=False) + "\n")

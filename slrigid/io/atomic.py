"""io layer: the one atomic writer: a file is replaced whole or not at all, never left half written.

Every file slrigid writes goes through :func:`write_outputs` (one file: :func:`write_atomic`,
:func:`write_text_atomic`, :func:`write_json_atomic`). For each file of a command's set:

1. a temporary file ``.NAME.PID.HEX.tmp`` is created exclusively in the file's folder, with
   mode ``0666 & ~umask`` (as every Unix tool does);
2. the writer's ``produce(tmp)`` fills it (text, ``cv2.FileStorage``, ``savefig``, ...); an
   error it raises (an ``OSError`` or a library's own, such as ``cv2.error``) becomes a
   :class:`WriteError` naming the file; an :class:`InputError` passes through as it is;
3. it is checked: not empty and ``verify(tmp)`` (the bytes read back for text, ``json.loads``
   for JSON, the PNG signature and end chunk for plots, ``cv2.FileStorage`` for OpenCV YAML),
   because some writers fail silently on a full disk;
4. ``fsync``;

and only when every file of the set got this far are they put in place, one ``rename``
(``replace=True``, ``--force``) or one ``link`` (``replace=False``) each. ``link`` fails if
the final name exists, so the no-overwrite check and the write are one atomic step: of two
runs writing the same new file, one writes it and the other is refused
(:class:`OutputExistsError`), never both "wrote". If anything fails, the files of this run
are taken back (new ones removed, replaced ones restored from a hard-link backup), the
temporary files removed and the folders this run created removed again: a command's
outputs appear all together or not at all. Folders are created here, at write time, so
a command that fails before writing leaves no empty output folder.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import secrets
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError

#: ``produce(tmp)`` writes the whole file at ``tmp`` (its return value is ignored);
#: ``verify(tmp)`` raises ValueError(why)
Produce = Callable[[Path], object]
Verify = Callable[[Path], None]

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"  # the IEND chunk (length 0, type, CRC)
# link(2) refused by the file system (no hard links): fall back to an exclusive create
_NO_LINK = {errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.ENOSYS, errno.EMLINK,
            errno.EXDEV}


class WriteError(InputError):
    """An output could not be written (disk full, read-only folder, a file that did not read
    back); every file of the set is as it was before the command."""


class OutputExistsError(InputError):
    """An output exists and ``--force`` was not given, or it is one of the command's inputs."""


@dataclass(frozen=True)
class Output:
    """One file of a command's set: where, how to write it, how to check it."""

    path: Path
    produce: Produce
    verify: Verify | None = None


# ----------------------------------------------------------------------------- checks
def verify_bytes(expected: bytes) -> Verify:
    """The file holds exactly ``expected`` (compared in 1 MiB chunks)."""

    def verify(path: Path) -> None:
        size = os.stat(path).st_size
        if size != len(expected):
            raise ValueError(f"{size} bytes on disk, {len(expected)} written")
        view = memoryview(expected)
        with open(path, "rb") as fh:
            for i in range(0, len(expected), 1 << 20):
                if fh.read(1 << 20) != view[i:i + (1 << 20)]:
                    raise ValueError(f"the bytes read back differ (from offset {i})")

    return verify


def verify_png(path: Path) -> None:
    """A whole PNG: the signature at the start and the IEND chunk at the end."""
    size = os.stat(path).st_size
    if size < len(PNG_SIGNATURE) + 25 + len(_PNG_END):  # signature + IHDR + IEND
        raise ValueError(f"{size} bytes: too short for a PNG")
    with open(path, "rb") as fh:
        head = fh.read(len(PNG_SIGNATURE))
        fh.seek(-len(_PNG_END), os.SEEK_END)
        tail = fh.read()
    if head != PNG_SIGNATURE:
        raise ValueError("no PNG signature")
    if tail != _PNG_END:
        raise ValueError("no IEND chunk at the end (truncated)")


def _fill(tmp: Path, data: bytes) -> None:
    fd = os.open(tmp, os.O_WRONLY | os.O_TRUNC)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
        fh.flush()


def text_output(path: str | os.PathLike, text: str) -> Output:
    """``text`` as UTF-8, checked byte for byte after writing."""
    data = text.encode("utf-8")
    return Output(Path(path), lambda tmp: _fill(tmp, data), verify_bytes(data))


def json_output(path: str | os.PathLike, data: dict) -> Output:
    """``data`` as JSON (indent 1, no NaN) and a final newline; read back and parsed."""
    raw = (json.dumps(data, indent=1, allow_nan=False) + "\n").encode("utf-8")
    same = verify_bytes(raw)

    def verify(tmp: Path) -> None:
        same(tmp)
        json.loads(Path(tmp).read_bytes())

    return Output(Path(path), lambda tmp: _fill(tmp, raw), verify)


def png_output(path: str | os.PathLike, produce: Produce) -> Output:
    """A PNG written by ``produce(tmp)`` (e.g. ``fig.savefig(tmp, format="png")``)."""
    return Output(Path(path), produce, verify_png)


def _same_file(a: Path, b: str | os.PathLike) -> bool:
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError):
        return False


def check_outputs(paths: Iterable[str | os.PathLike], replace: bool,
                  inputs: Iterable[str | os.PathLike | None] = ()) -> None:
    """The check before a command does its work; it creates nothing.

    Refuses (``OutputExistsError``) an output that exists unless ``replace`` (``--force``),
    an output that is one of ``inputs`` (even with ``replace``), and (``InputError``) an
    output that is a folder or whose folder cannot be created or written.
    """
    ins = [i for i in inputs if i is not None]
    existing = []
    for p in map(Path, paths):
        if p.is_dir():
            raise InputError(f"{p}: is a folder (expected a file to write)")
        for i in ins:
            if _same_file(p, i):
                raise OutputExistsError(f"{p}: is one of this command's input files; refusing to "
                                        "write over it (even with --force)")
        if p.exists() or p.is_symlink():
            existing.append(str(p))
        folder = p.parent
        while not folder.exists() and folder != folder.parent:
            folder = folder.parent
        if not folder.is_dir():
            raise InputError(f"{p}: cannot be created: {folder} exists and is not a folder")
        if not os.access(folder, os.W_OK | os.X_OK):
            raise InputError(f"{p}: cannot be created: {folder} is not writable")
    if existing and not replace:
        raise OutputExistsError(f"{', '.join(existing)}: exists; use --force to overwrite")


# ----------------------------------------------------------------------------- writing
_TMP_NAME_MAX = 200  # bytes of the final name kept in a temporary name (NAME_MAX is 255)


def _tmp_name(path: Path, kind: str) -> Path:
    name = path.name
    while len(os.fsencode(name)) > _TMP_NAME_MAX:  # the .PID.HEX.tmp must still fit
        name = name[:-8]
    return path.with_name(f".{name}.{os.getpid()}.{secrets.token_hex(4)}.{kind}")


def _reserve(path: Path) -> Path:
    """An exclusively created, empty temporary file beside ``path``, mode 0666 & ~umask."""
    while True:
        tmp = _tmp_name(path, "tmp")
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            return tmp
        except FileExistsError:  # pragma: no cover (a clash of 32 random bits)
            continue


def _fsync(path: Path, directory: bool = False) -> None:
    flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0)
    fd = os.open(path, flags)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _make_dirs(folder: Path, created: list[Path]) -> None:
    """``mkdir -p folder``, recording (outermost first) the folders this call created."""
    missing = []
    f = folder
    while not f.exists() and f != f.parent:
        missing.append(f)
        f = f.parent
    for d in reversed(missing):
        try:
            d.mkdir()
            created.append(d)
        except FileExistsError:  # made meanwhile by another run: fine if it is a folder
            if not d.is_dir():
                raise


def _link_exclusive(tmp: Path, path: Path) -> None:
    """Put ``tmp`` at ``path`` only if ``path`` does not exist (FileExistsError otherwise)."""
    try:
        os.link(tmp, path, follow_symlinks=False)
    except FileExistsError:
        raise
    except OSError as e:
        if e.errno not in _NO_LINK:
            raise
        # no hard links here: claim the name exclusively, then rename over the claim
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        os.replace(tmp, path)
        return
    os.unlink(tmp)


def _backup(path: Path) -> Path | None:
    """A hard link to the file at ``path`` (to restore it on failure), or None."""
    if not path.exists() and not path.is_symlink():
        return None
    bak = _tmp_name(path, "old")
    try:
        os.link(path, bak, follow_symlinks=False)
    except OSError:
        return None  # no hard links here: a replaced file cannot be taken back
    return bak


def write_outputs(outputs: Sequence[Output], *, replace: bool = True,
                  inputs: Iterable[str | os.PathLike | None] = ()) -> list[Path]:
    """Write a command's set of files all together or not at all (module docstring).

    ``replace`` (``--force``) lets an existing file be replaced; without it an existing file
    refuses the whole set (``OutputExistsError``), checked and written in one step. A file
    that is one of ``inputs`` is refused even with ``replace``. An ``OSError`` becomes a
    ``WriteError`` naming the file; nothing of the set is left changed.
    """
    outputs = list(outputs)
    seen: set[str] = set()
    for out in outputs:
        key = os.path.abspath(out.path)
        if key in seen:
            raise InputError(f"{out.path}: two outputs of one command would share this file "
                             "(names that map to one file name?); nothing was written")
        seen.add(key)
    check_inputs = [i for i in inputs if i is not None]
    if check_inputs:
        for out in outputs:
            for i in check_inputs:
                if _same_file(out.path, i):
                    raise OutputExistsError(f"{out.path}: is one of this command's input files; "
                                            "refusing to write over it (even with --force)")
    created_dirs: list[Path] = []
    staged: list[tuple[Output, Path]] = []
    committed: list[tuple[Path, Path | None]] = []  # (final path, backup of the old file)
    backups: list[Path] = []
    current = outputs[0].path if outputs else Path()
    try:
        for out in outputs:
            current = out.path
            _make_dirs(out.path.parent, created_dirs)
        for out in outputs:
            current = out.path
            try:
                tmp = _reserve(out.path)
            except FileNotFoundError:  # a concurrent run took back a folder it had made
                _make_dirs(out.path.parent, created_dirs)
                tmp = _reserve(out.path)
            staged.append((out, tmp))
            try:
                out.produce(tmp)
            except (OSError, InputError):
                raise
            except Exception as e:  # noqa: BLE001 (a library's own error: cv2.error, ...)
                raise _Unwritten(f"{type(e).__name__}: {e}".strip()) from None
            if os.stat(tmp).st_size == 0:
                raise _Unverified("the written file is empty")
            if out.verify is not None:
                try:
                    out.verify(tmp)
                except Exception as e:  # noqa: BLE001 (any failure to read it back)
                    raise _Unverified(str(e) or type(e).__name__) from None
            _fsync(tmp)
        for out, tmp in staged:
            current = out.path
            if replace:
                bak = _backup(out.path)
                if bak is not None:
                    backups.append(bak)
                os.replace(tmp, out.path)
                committed.append((out.path, bak))
            else:
                try:
                    _link_exclusive(tmp, out.path)
                except FileExistsError:
                    raise OutputExistsError(
                        f"{out.path}: appeared while this command was running (another run "
                        "writing the same output?); nothing was written; use --force to "
                        "overwrite") from None
                committed.append((out.path, None))
        for folder in {p.parent for p, _ in committed}:
            with contextlib.suppress(OSError):
                _fsync(folder, directory=True)
    except BaseException as exc:
        for path, bak in reversed(committed):
            with contextlib.suppress(OSError):
                if bak is not None:
                    os.replace(bak, path)
                else:
                    os.unlink(path)
        for _, tmp in staged:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        for bak in backups:
            with contextlib.suppress(OSError):
                os.unlink(bak)
        for d in reversed(created_dirs):
            with contextlib.suppress(OSError):
                d.rmdir()  # only if empty: another run may have written there meanwhile
        if isinstance(exc, _Unwritten):
            raise WriteError(f"{current}: cannot write: {exc}; nothing was changed") from None
        if isinstance(exc, _Unverified):
            raise WriteError(f"{current}: the written file did not read back ({exc}; a full "
                             "disk?); nothing was changed") from None
        if isinstance(exc, OSError):
            where = exc.filename if exc.filename is not None else current
            raise WriteError(f"{where}: cannot write: {exc.strerror or exc}; nothing was "
                             "changed") from None
        raise
    for bak in backups:
        with contextlib.suppress(OSError):
            os.unlink(bak)
    return [out.path for out in outputs]


class _Unverified(Exception):
    """A produced file that is empty or did not pass its check."""


class _Unwritten(Exception):
    """``produce`` failed with an error of its library (not an OSError)."""


def write_atomic(path: str | os.PathLike, produce: Produce, verify: Verify | None = None, *,
                 replace: bool = True, inputs: Iterable[str | os.PathLike | None] = ()) -> Path:
    """One file through :func:`write_outputs`: ``produce(tmp)`` writes it, ``verify(tmp)``
    checks it."""
    return write_outputs([Output(Path(path), produce, verify)], replace=replace,
                         inputs=inputs)[0]


def write_text_atomic(path: str | os.PathLike, text: str, *, replace: bool = True) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically, checked byte for byte."""
    write_outputs([text_output(path, text)], replace=replace)


def write_json_atomic(path: str | os.PathLike, data: dict, *, replace: bool = True) -> None:
    """``data`` as JSON (indent 1, no NaN) and a final newline, written atomically."""
    write_outputs([json_output(path, data)], replace=replace)


__all__ = ["Output", "OutputExistsError", "WriteError", "check_outputs", "json_output",
           "png_output", "text_output", "verify_bytes", "verify_png", "write_atomic",
           "write_json_atomic", "write_outputs", "write_text_atomic"]

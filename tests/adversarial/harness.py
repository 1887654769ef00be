"""The adversarial suite's harness: sandboxes, filesystem snapshots, CLI runners, assertions.

Every case runs in a :class:`Sandbox`, a fresh folder tree::

    top/
      home/                 HOME during the run (must stay untouched)
      tmp/                  TMPDIR during the run (must be left as it was: nothing left behind)
      work/
        in/                 the case's input files
        sibling/            a folder beside the output with a "victim" file (must stay untouched)
        job/
          cwd/              the working folder of the run
          named/            where a named output file (check --json, export -o, detect -o) goes
          out/              OUTDIR (created by the command itself)

Before and after every run (:func:`run_cli`, :func:`run_sub`, :func:`finish_sub`) the whole
of ``top`` is listed (names, types, modes, sizes, mtimes, inodes, without following symbolic
links); only OUTDIR, the named outputs and the folders above them may change. Every run is
also recorded in :data:`RUNS`; after each case the suite (``conftest._every_run_clean``)
asserts of every run of the case that nothing was written outside, that no exception escaped
and that no traceback was printed, and that the case ran the CLI at all.

Hostile names are written so that an escape lands inside ``top``: a relative climb out of
OUTDIR (``../../../``), a climb to ``/`` and down into ``sibling``, an absolute path into
``sibling``, ``~`` (HOME is ``top/home``); temporary files go to ``top/tmp`` (TMPDIR).

Most cases run in-process (``slrigid.cli.main(argv)``, output captured at the file-descriptor
level); an exception escaping ``main`` is recorded as a traceback and fails the case. Cases
that need a process of their own (signals, broken pipes, resource limits, umask races,
concurrent runs) use :func:`run_sub`.
"""

from __future__ import annotations

import contextlib
import copy
import json
import os
import re
import resource
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import yaml

import slrigid
from slrigid.cli import main

REPO = Path(__file__).resolve().parents[2]
DATA = REPO / "data"
#: the folder that holds the imported ``slrigid`` package (the checkout, or site-packages)
PKG_PARENT = Path(slrigid.__file__).resolve().parents[1]
CASE_SECONDS = 60.0  #: an in-process case running longer than this counts as a hang
CLI = [sys.executable, "-m", "slrigid.cli"]

PREFIX = {1: "slrigid: solve failed: ", 2: "slrigid: error: ", 130: "slrigid: interrupted"}
ARGPARSE_ERROR = re.compile(r"^slrigid(?: [\w-]+)?: error: ")
TMP_LEFTOVER = re.compile(r"\.tmp$|^\.[^/]*\.tmp|~$|\.part$|\.swp$")
TIMING_KEY = re.compile(r"^(seconds|time|elapsed|timing)")


# --------------------------------------------------------------------------- sandboxes
class Sandbox:
    """The folder tree of one case (module docstring)."""

    def __init__(self, root: Path):
        self.top = Path(root) / "sb"
        self.home = self.top / "home"
        self.tmp = self.top / "tmp"
        self.work = self.top / "work"
        self.inputs = self.work / "in"
        self.sibling = self.work / "sibling"
        self.job = self.work / "job"
        self.cwd = self.job / "cwd"
        self.named = self.job / "named"
        self.out = self.job / "out"
        for d in (self.home, self.tmp, self.inputs, self.sibling, self.cwd, self.named):
            d.mkdir(parents=True, exist_ok=True)
        (self.sibling / "victim.txt").write_text("precious\n")
        (self.home / ".profile").write_text("# untouched\n")
        self.allowed: list[Path] = [self.out]

    @property
    def setup(self) -> Path:
        return self.inputs / "setup.yaml"

    @property
    def obs(self) -> Path:
        return self.inputs / "observations.json"

    def allow(self, *paths: str | os.PathLike) -> None:
        """Also allow ``paths`` (named outputs) to change."""
        self.allowed += [Path(p) for p in paths]

    def climb_to_root(self, start: Path | None = None) -> str:
        """``../`` repeated from ``start`` (OUTDIR) up to ``/``."""
        start = start or self.out
        return "../" * len(Path(os.path.abspath(start)).parts[1:])

    def hostile(self, template: str) -> str:
        """A hostile name template with {SIB} (absolute sibling folder), {UP} (climb to /) and
        {SIBREL} (the sibling folder without its leading /) filled in."""
        return (template.replace("{SIB}", str(self.sibling))
                .replace("{SIBREL}", str(self.sibling).lstrip("/"))
                .replace("{UP}", self.climb_to_root()))


def snapshot(root: Path) -> dict[str, tuple]:
    """Every path below ``root`` (and ``root``) -> (mode, size, mtime_ns, inode); no links followed."""
    out: dict[str, tuple] = {}

    def add(p: str) -> None:
        try:
            st = os.lstat(p)
        except FileNotFoundError:
            return
        size = st.st_size if not stat.S_ISDIR(st.st_mode) else 0
        out[p] = (st.st_mode, size, st.st_mtime_ns, st.st_ino)

    add(str(root))
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for n in dirnames + filenames:
            add(os.path.join(dirpath, n))
    return out


def changed_paths(before: dict, after: dict) -> list[str]:
    keys = set(before) | set(after)
    return sorted(k for k in keys if before.get(k) != after.get(k))


def _is_under(p: Path, root: Path) -> bool:
    try:
        p.relative_to(root)
        return True
    except ValueError:
        return False


def disallowed_changes(sb: Sandbox, changed: list[str]) -> list[str]:
    """Changed paths that are neither under an allowed path nor a folder above one."""
    bad = []
    allowed = [Path(os.path.abspath(a)) for a in sb.allowed]
    for c in changed:
        p = Path(c)
        if any(_is_under(p, a) for a in allowed):
            continue
        if any(_is_under(a, p) for a in allowed) and (not p.exists() or p.is_dir()):
            continue  # a folder above an allowed path (its entries changed, or mkdir -p)
        bad.append(c)
    return bad


# --------------------------------------------------------------------------- runs
@dataclass
class Run:
    argv: list[str]
    code: int | None
    out: str
    err: str
    escaped: str | None = None  # traceback of an exception that escaped main
    changed: list[str] = field(default_factory=list)
    bad_writes: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def describe(self) -> str:
        argv = " ".join(repr(a) if (not a or set(a) & set(" \n\t\0'\"")) else a for a in self.argv)
        return (f"\n$ slrigid {argv}\nexit {self.code} ({self.seconds:.2f} s)\n--- stdout\n"
                f"{self.out[-3000:]}\n--- stderr\n{self.err[-3000:]}\n"
                + (f"--- escaped main\n{self.escaped}\n" if self.escaped else "")
                + (f"--- written outside OUTDIR\n{self.bad_writes}\n" if self.bad_writes else ""))


#: every run of the current case (cleared before each case by conftest._every_run_clean)
RUNS: list[Run] = []


class Hang(BaseException):  # BaseException: no `except Exception` in the code swallows it
    pass


@contextlib.contextmanager
def time_limit(seconds: float):
    def on_alarm(signum, frame):
        raise Hang(f"the case ran longer than {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


@contextlib.contextmanager
def environment(sb: Sandbox, extra: dict | None = None):
    """cwd = sandbox cwd, HOME = sandbox home, TMPDIR = sandbox tmp (restored afterwards)."""
    old_cwd = os.getcwd()
    old_tempdir = tempfile.tempdir
    saved = {k: os.environ.get(k) for k in ["HOME", "TMPDIR", *(extra or {})]}
    os.environ["HOME"] = str(sb.home)
    os.environ["TMPDIR"] = tempfile.tempdir = str(sb.tmp)
    for k, v in (extra or {}).items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    os.chdir(sb.cwd)
    try:
        yield
    finally:
        os.chdir(old_cwd)
        tempfile.tempdir = old_tempdir
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def run_cli(argv: list[str], sb: Sandbox, capfd, *, timeout: float = CASE_SECONDS,
            env: dict | None = None, umask: int | None = None) -> Run:
    """``slrigid.cli.main(argv)`` in-process, in the sandbox, with a snapshot around it."""
    argv = [str(a) for a in argv]
    capfd.readouterr()  # drop whatever came before
    before = snapshot(sb.top)
    escaped = None
    code: int | None = None
    t0 = time.perf_counter()
    old_umask = os.umask(umask) if umask is not None else None
    try:
        with environment(sb, env), time_limit(timeout):
            code = main(argv)
    except SystemExit as e:  # a clean exit all the same (no traceback is printed)
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:  # noqa: BLE001 - anything else escaping main is a traceback
        escaped = traceback.format_exc()
    finally:
        if old_umask is not None:
            os.umask(old_umask)
    seconds = time.perf_counter() - t0
    cap = capfd.readouterr()
    after = snapshot(sb.top)
    changed = changed_paths(before, after)
    run = Run(argv, code, cap.out, cap.err, escaped, changed, [], seconds)
    run.bad_writes = disallowed_changes(sb, changed)
    RUNS.append(run)
    return run


def sub_env(sb: Sandbox, extra: dict | None = None) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTEST", "COV_"))}
    env.update({"HOME": str(sb.home), "TMPDIR": str(sb.tmp), "PYTHONPATH": str(PKG_PARENT),
                "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
                "PYTHONDONTWRITEBYTECODE": "1"})
    env.update(extra or {})
    return env


def limits(*, address_space: int | None = None, file_size: int | None = None,
           umask: int | None = None):
    """A preexec_fn setting resource limits / umask in the child."""

    def apply():
        if address_space is not None:
            resource.setrlimit(resource.RLIMIT_AS, (address_space, address_space))
        if file_size is not None:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes fail with EFBIG instead
            resource.setrlimit(resource.RLIMIT_FSIZE, (file_size, file_size))
        if umask is not None:
            os.umask(umask)

    return apply


def start_sub(argv: list[str], sb: Sandbox, *, env: dict | None = None, preexec=None,
              stdout=subprocess.PIPE) -> subprocess.Popen:
    return subprocess.Popen(CLI + [str(a) for a in argv], cwd=sb.cwd, env=sub_env(sb, env),
                            stdin=subprocess.DEVNULL, stdout=stdout, stderr=subprocess.PIPE,
                            preexec_fn=preexec, start_new_session=True)


def finish_sub(proc: subprocess.Popen, argv, sb: Sandbox, before: dict, t0: float,
               timeout: float) -> Run:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        err = (err or b"") + f"\n[harness: killed after {timeout} s]".encode()
        code = None
    else:
        code = proc.returncode
    after = snapshot(sb.top)
    changed = changed_paths(before, after)
    run = Run([str(a) for a in argv], code, (out or b"").decode("utf-8", "replace"),
              (err or b"").decode("utf-8", "replace"), None, changed, [],
              time.perf_counter() - t0)
    run.bad_writes = disallowed_changes(sb, changed)
    RUNS.append(run)
    return run


def run_sub(argv: list[str], sb: Sandbox, *, timeout: float = 120.0, env: dict | None = None,
            preexec=None) -> Run:
    """The CLI in a process of its own (``python -m slrigid.cli``), with a snapshot around it."""
    before = snapshot(sb.top)
    t0 = time.perf_counter()
    proc = start_sub(argv, sb, env=env, preexec=preexec)
    return finish_sub(proc, argv, sb, before, t0, timeout)


# --------------------------------------------------------------------------- assertions
#: diagnostics third-party C libraries print on their own (OpenCV's libpng on a broken PNG);
#: not slrigid's message, so not counted as a line of it
LIBRARY_NOISE = re.compile(r"^libpng (warning|error): ")


def message_lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip() and not LIBRARY_NOISE.match(ln)]


def assert_clean(run: Run, codes, sb: Sandbox | None = None, *, what: str = "") -> None:
    """(a) exit code in ``codes`` and, for a failure, one clear message line; (b) no traceback;
    (c) nothing written outside OUTDIR / the named outputs and no temporary file left."""
    codes = (codes,) if isinstance(codes, int) else tuple(codes)
    d = run.describe()
    assert run.escaped is None, f"{what}an exception escaped slrigid.cli.main{d}"
    assert "Traceback" not in run.out and "Traceback" not in run.err, f"{what}traceback{d}"
    assert run.code in codes, f"{what}expected exit {codes}{d}"
    assert not run.bad_writes, f"{what}files changed outside OUTDIR / the named output{d}"
    if sb is not None:
        left = [c for c in run.changed if TMP_LEFTOVER.search(Path(c).name) and os.path.lexists(c)]
        assert not left, f"{what}temporary files left behind: {left}{d}"
    if run.code in (1, 2, 130):
        assert_one_line(run, what=what)


def assert_one_line(run: Run, *, what: str = "") -> None:
    lines = message_lines(run.err)
    d = run.describe()
    if run.code == 130 and not lines:
        return
    if run.code == 2 and lines and lines[0].startswith("usage:"):  # argparse usage error
        assert ARGPARSE_ERROR.match(lines[-1]), f"{what}argparse error without a message{d}"
        return
    assert len(lines) == 1, f"{what}expected one message line on stderr, got {len(lines)}{d}"
    prefix = PREFIX[run.code]
    assert lines[0].startswith(prefix), f"{what}message does not start with {prefix!r}{d}"
    assert len(lines[0]) > len(prefix) + 10 or run.code == 130, f"{what}message too short{d}"


def norm(text: str) -> str:
    return " ".join(text.split())


def key_sentences(check_doc: dict | None) -> list[str]:
    """What ``slrigid check`` calls undetermined (or cannot initialise), sentence by sentence."""
    if not check_doc:
        return []
    out = [u for u in check_doc.get("undetermined") or []]
    out += [g for g in check_doc.get("degenerate") or []]  # the data that explain it
    if check_doc.get("init_error"):
        out.append(check_doc["init_error"])
    return [norm(s) for s in out if s]


def assert_agree(check: Run, check_doc: dict | None, cal: Run) -> None:
    """Acceptance 3: whatever check calls undetermined (exit 2), calibrate refuses with exit 2
    and the same words (every sentence of check's ``undetermined`` / ``init_error``); an input
    error is the same message from both; and calibrate calls nothing undetermined that check
    passed."""
    d = "\n=== check" + check.describe() + "\n=== calibrate" + cal.describe()
    if check.code == 2:
        assert cal.code == 2, f"check exits 2 but calibrate exits {cal.code}{d}"
        sentences = key_sentences(check_doc)
        if check_doc is not None and not check_doc.get("ok", True):
            missing = [s for s in sentences if s not in norm(cal.err)]
            assert sentences and not missing, (
                f"calibrate refuses without the words of check (missing {missing!r}){d}")
        else:
            assert norm(cal.err) == norm(check.err), f"different refusals{d}"
    elif check.code == 0:
        assert not (cal.code == 2 and "undetermined" in cal.err), (
            f"calibrate calls undetermined what check passed{d}")
        # a joint check says is fixed by convention: calibrate warns about it by name
        joints = [m.group(1) for c in (check_doc or {}).get("conventions") or []
                  for m in [re.match(r"joint `([^`]+)`", c)] if m]
        if cal.code == 0 and joints:
            missing = [j for j in joints if f"joint {j!r}" not in cal.out]
            assert not missing, f"calibrate does not warn about the joints {missing}{d}"


# --------------------------------------------------------------------------- documents
def write_setup(path: Path, setup: dict | str) -> Path:
    text = setup if isinstance(setup, str) else yaml.safe_dump(
        setup, sort_keys=False, allow_unicode=True, default_flow_style=None, width=10**6)
    path.write_bytes(text.encode("utf-8", "surrogatepass"))
    return path


def write_obs(path: Path, obs: dict | str) -> Path:
    text = obs if isinstance(obs, str) else json.dumps(obs, ensure_ascii=False)
    path.write_bytes(text.encode("utf-8", "surrogatepass"))
    return path


def write_inputs(sb: Sandbox, setup: dict | str, obs: dict | str) -> tuple[Path, Path]:
    return write_setup(sb.setup, setup), write_obs(sb.obs, obs)


def strip_timing(doc):
    """``doc`` without wall-clock fields (keys starting with seconds/time/elapsed/timing)."""
    if isinstance(doc, dict):
        return {k: strip_timing(v) for k, v in doc.items() if not TIMING_KEY.match(str(k))}
    if isinstance(doc, list):
        return [strip_timing(v) for v in doc]
    return doc


def copy_tree(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, symlinks=True, dirs_exist_ok=True)
    return dst


def deep(x):
    return copy.deepcopy(x)


@contextlib.contextmanager
def unprivileged():
    """Drop to uid/gid 65534 for the block when running as root (so that file modes bind).
    The block starts in ``/``: the caller's folder may be closed to that user (a checkout in
    a 0700 ``mktemp -d``, as CI makes), and a run restores the folder it started in."""
    if os.geteuid() != 0:
        yield
        return
    cwd = os.getcwd()
    os.chdir("/")
    os.setegid(65534)
    os.seteuid(65534)
    try:
        yield
    finally:
        os.seteuid(0)
        os.setegid(0)
        os.chdir(cwd)


# --------------------------------------------------------------------------- renaming
#: the names of each kind in the session rigs (conftest.rigs), as (old name or config index)
RIG_NAMES = {
    "stereo": {"camera": "camera2", "frame": "camera2", "target": "board", "config": 1,
               "variant": "loose"},
    "mono": {"camera": "camera1", "frame": "camera1", "target": "board", "config": 1},
    "gantry": {"camera": "camera", "frame": "arm", "target": "board", "config": 1,
               "variant": "perpendicular"},
}
NAME_KINDS = ("camera", "frame", "target", "variant", "configuration")


def _rekey(d: dict, old, new) -> dict:
    return {(new if k == old else k): v for k, v in d.items()}


def rename(kind: str, rig: str, setup: dict, obs: dict, new: str) -> tuple[dict, dict]:
    """``setup`` and ``obs`` (copies) with the rig's name of ``kind`` replaced by ``new``."""
    setup, obs = deep(setup), deep(obs)
    names = RIG_NAMES[rig]
    if kind == "camera":
        old = names["camera"]
        for c in setup["cameras"]:
            if c["name"] == old:
                c["name"] = new
        obs["cameras"] = _rekey(obs["cameras"], old, new)
        for cfg in obs["configurations"]:
            for ob in cfg["observations"]:
                if ob["camera"] == old:
                    ob["camera"] = new
    elif kind == "frame":
        old = names["frame"]
        for f in setup["frames"]:
            f["name"] = new if f["name"] == old else f["name"]
            f["parent"] = new if f["parent"] == old else f["parent"]
        for c in setup["cameras"] + setup["targets"]:
            c["frame"] = new if c["frame"] == old else c["frame"]
        for v, over in (setup.get("variants") or {}).items():
            setup["variants"][v] = _rekey(over, old, new)
        for cfg in obs["configurations"]:
            cfg["measured"] = _rekey(cfg.get("measured", {}), old, new)
    elif kind == "target":
        old = names["target"]
        for t in setup["targets"]:
            t["name"] = new if t["name"] == old else t["name"]
        for cfg in obs["configurations"]:
            for ob in cfg["observations"]:
                ob["target"] = new if ob["target"] == old else ob["target"]
    elif kind == "variant":
        setup["variants"] = _rekey(setup["variants"], names["variant"], new)
    elif kind == "configuration":
        obs["configurations"][names["config"]]["id"] = new
    else:
        raise ValueError(kind)
    return setup, obs


def rename_calibration(kind: str, cal: dict, new: str, *, unlink: bool = False) -> dict:
    """A calibration.json of the stereo rig with one name of ``kind`` replaced by ``new``;
    ``unlink``: camera2 on a casual joint (two Kalibr chains, named after their cameras)."""
    cal = deep(cal)
    if unlink:
        cal["frames"]["camera2"] = {"parent": "world", "joint": "casual", "poses": {}}
    if kind == "camera":
        cal["cameras"] = _rekey(cal["cameras"], "camera2", new)
        cal["residuals"] = _rekey(cal["residuals"], "camera2", new)
        cal["uncertainty"]["cameras"] = _rekey(cal["uncertainty"]["cameras"], "camera2", new)
        for ob in cal["per_observation"]:
            ob["camera"] = new if ob["camera"] == "camera2" else ob["camera"]
    elif kind == "frame":
        cal["frames"] = _rekey(cal["frames"], "camera2", new)
        cal["cameras"]["camera2"]["frame"] = new
        cal["uncertainty"]["frames"] = _rekey(cal["uncertainty"]["frames"], "camera2", new)
    elif kind == "target":
        for ob in cal["per_observation"]:
            ob["target"] = new
    elif kind == "variant":
        cal["variant"] = new
        cal["inputs"]["variant"] = new
    elif kind == "configuration":
        poses = cal["frames"]["board"]["poses"]
        cal["frames"]["board"]["poses"] = _rekey(poses, "c01", new)
        for ob in cal["per_observation"]:
            ob["configuration"] = new if ob["configuration"] == "c01" else ob["configuration"]
    return cal


def sha256(path) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# ------------------------------------------------------------ shared helpers of the families
def load_json(path) -> dict:
    return json.loads(Path(path).read_text(encoding="utf-8"))


CHESS = "chessboard:9x6:0.025"
DETECT_K = [620.0, 615.0, 0.0, 322.4, 238.1, -0.27, 0.09, 0.0011, -0.0014]


def detect_setup(camera: str = "camera", target: str = "board", extra_camera: str | None = None,
                 board: str | None = CHESS) -> dict:
    """A one-camera setup for `slrigid detect` (the board geometry in the target)."""
    frames = [{"name": "camera", "parent": "world", "joint": "fixed"},
              {"name": "board", "parent": "world", "joint": "casual"}]
    cameras = [{"name": camera, "frame": "camera", "image_size": [640, 480], "fix": ["s"]}]
    if extra_camera is not None:
        frames.insert(1, {"name": "cam2", "parent": "world", "joint": "rigid"})
        cameras.append({"name": extra_camera, "frame": "cam2", "image_size": [640, 480],
                        "fix": ["s"]})
    target = {"name": target, "frame": "board"}
    if board:
        target["board"] = board
    return {"format": "slrigid-setup/1", "name": "mono", "unit": "m", "frames": frames,
            "cameras": cameras, "targets": [target]}


def put_images(folder: Path, images: dict[str, bytes], camera: str = "camera") -> Path:
    (folder / camera).mkdir(parents=True, exist_ok=True)
    for name, data in images.items():
        (folder / camera / name).write_bytes(data)
    return folder

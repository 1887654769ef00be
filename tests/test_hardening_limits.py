"""Issue 18, classes 4 and 5: memory and size limits, and the interface.

Class 4 (memory and size limits): the memory guard sees ``RLIMIT_AS`` and the cgroup
limit besides ``MemAvailable``; inputs are read with a buffer of their own size (the
shipped 120 kB file under a 1.2 GB address-space limit); ``detect`` refuses a huge image
from its header, before decoding; a huge ``--board`` is refused before any allocation.

Class 5 (interface): ``--scheduler`` connections time out (``--scheduler-timeout``), a
server that is not a Dask scheduler and an unknown scheme exit 2 with a message,
``--method fast`` refuses a scheduler; ``export`` to a read-only folder exits 2; a broken
pipe and a Ctrl-C at start-up end quietly; ``1e-3`` is a number in a setup; ``detect``
follows symlinked camera folders, reports bad ``--measured`` values against their file and
a board found nowhere against the images; ``synth`` writes only what its reader accepts.

The CLI-level tests run the program in a subprocess (``python -m slrigid.cli`` with the
code under test on PYTHONPATH and a neutral working folder), so they can be pointed at the
old code to see them fail there.
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

import slrigid
from slrigid.cli import main

ROOT = Path(__file__).resolve().parents[1]
SRC = Path(slrigid.__file__).resolve().parents[1]  # the code under test (for subprocesses)
DATA = ROOT / "data" / "stereo_pair"
SP = DATA / "setup.yaml"
OB = DATA / "observations.json"
LINUX = sys.platform.startswith("linux")


def _env(**extra) -> dict:
    env = dict(os.environ, PYTHONPATH=str(SRC), OPENBLAS_NUM_THREADS="1")
    env.pop("SLRIGID_MEMORY_LIMIT", None)
    env.update(extra)
    return env


def cli(args, *, cwd, timeout=120, preexec_fn=None, env=None, **kw):
    """Run ``python -m slrigid.cli ARGS`` (the code under test): the completed process."""
    return subprocess.run([sys.executable, "-m", "slrigid.cli", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout,
                          preexec_fn=preexec_fn, env=env or _env(), **kw)


def _address_space(mib: int):
    def limit():
        import resource

        resource.setrlimit(resource.RLIMIT_AS, (mib * 2**20, mib * 2**20))
    return limit


# ------------------------------------------------------------- class 4: memory guard
def test_memory_guard_reads_the_cgroup_limit_v2_and_v1(tmp_path):
    """cgroup v2 memory.max minus memory.current (+ inactive_file), v1 limit_in_bytes minus
    usage_in_bytes; the tightest over the cgroup and its parents; "max" is no limit."""
    from slrigid.model import limits

    root = tmp_path / "cg"
    leaf = root / "user.slice" / "job"
    leaf.mkdir(parents=True)
    (leaf / "memory.max").write_text("max\n")
    (root / "user.slice" / "memory.max").write_text(f"{2 * 2**30}\n")
    (root / "user.slice" / "memory.current").write_text(f"{2**30}\n")
    (root / "user.slice" / "memory.stat").write_text(f"anon 1\ninactive_file {2**28}\n")
    proc = tmp_path / "cgroup"
    proc.write_text("0::/user.slice/job\n")
    limit, avail, file = limits.cgroup_memory(str(root), str(proc))
    assert limit == 2 * 2**30 and avail == 2**30 + 2**28
    assert file.endswith("user.slice/memory.max")
    # v1: memory controller in its own hierarchy
    v1 = root / "memory" / "docker" / "abc"
    v1.mkdir(parents=True)
    (v1 / "memory.limit_in_bytes").write_text(f"{512 * 2**20}\n")
    (v1 / "memory.usage_in_bytes").write_text(f"{500 * 2**20}\n")
    proc.write_text("12:memory:/docker/abc\n0::/user.slice/job\n")
    limit, avail, file = limits.cgroup_memory(str(root), str(proc))
    assert limit == 512 * 2**20 and avail == 12 * 2**20 and "limit_in_bytes" in file
    # no limit anywhere (v1 writes "no limit" as a huge number)
    (v1 / "memory.limit_in_bytes").write_text(f"{2**63 - 4096}\n")
    (root / "user.slice" / "memory.max").write_text("max\n")
    assert limits.cgroup_memory(str(root), str(proc)) is None


def test_memory_guard_takes_the_tightest_limit(monkeypatch):
    from slrigid.model import limits

    monkeypatch.delenv(limits.ENV, raising=False)
    monkeypatch.setattr(limits, "address_space", lambda: (4 * 2**30, 2**30))
    monkeypatch.setattr(limits, "cgroup_memory", lambda: (2 * 2**30, 2**29, "/cg/memory.max"))
    monkeypatch.setattr(limits, "available_bytes", lambda: 64 * 2**30)
    monkeypatch.setattr(limits, "_free_bytes", lambda: 0)
    limit, source = limits.memory_limit(2**20)
    assert limit == 2**29 and "cgroup" in source and "/cg/memory.max" in source
    monkeypatch.setattr(limits, "cgroup_memory", lambda: None)
    limit, source = limits.memory_limit(2**20)
    assert limit == 3 * 2**30 and "RLIMIT_AS" in source
    # a solve's estimate holds the process itself: mapped memory counts beyond BASE_BYTES
    limit, _ = limits.memory_limit(2**20, whole_process=True)
    assert limit == 4 * 2**30 - (2**30 - limits.BASE_BYTES)
    with pytest.raises(limits.MemoryLimitError, match="RLIMIT_AS"):
        limits.check_bytes("x", 5 * 2**30, "doing it")


@pytest.mark.skipif(not LINUX, reason="RLIMIT_AS and /proc are Linux")
def test_solve_beyond_the_address_space_limit_exits_2(tmp_path):
    """~600 configurations (3600 parameters: a dense rank check of ~400 MB) under a 700 MiB
    address-space limit: exit 2 naming RLIMIT_AS, not a MemoryError traceback."""
    data = json.loads(OB.read_text())
    base = data["configurations"]
    data["configurations"] = [dict(c, id=f"{c['id']}_{k}") for k in range(50) for c in base]
    big = tmp_path / "big.json"
    big.write_text(json.dumps(data))
    r = cli(["calibrate", SP, big, "-o", tmp_path / "out"], cwd=tmp_path,
            preexec_fn=_address_space(700), timeout=300)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "Traceback" not in r.stderr and "MemoryError" not in r.stderr
    assert "RLIMIT_AS" in r.stderr and "of memory" in r.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.skipif(not LINUX, reason="RLIMIT_AS is enforced on Linux")
def test_shipped_file_reads_under_a_1p2_GB_address_space(tmp_path):
    """Reading never reserves a buffer of the size cap (1 GiB): the 120 kB file works."""
    assert OB.stat().st_size < 200_000
    r = cli(["check", SP, OB], cwd=tmp_path, preexec_fn=_address_space(1200))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "Traceback" not in r.stderr


def test_reading_a_pipe_in_chunks(tmp_path):
    """A file of no size (a pipe) is read in chunks, up to the cap."""
    from slrigid.io import readers

    r, w = os.pipe()
    payload = SP.read_bytes()
    threading.Thread(target=lambda: (os.write(w, payload), os.close(w)), daemon=True).start()
    file, text = readers._read_text(f"/dev/fd/{r}", readers.MAX_SETUP_BYTES)
    os.close(r)
    assert text == payload.decode()
    with open(SP, "rb", buffering=0) as fh:
        assert readers._read_upto(fh, 0, 10) == payload[:11]  # cap + 1 tells "too large"


# ----------------------------------------------------------------- class 4: detect
MONO = """format: slrigid-setup/1
name: mono
unit: m
frames:
  - {name: camera, parent: world, joint: fixed}
  - {name: board, parent: world, joint: casual}
cameras:
  - {name: camera, frame: camera, image_size: [%d, %d], fix: [s]}
targets:
  - {name: board, frame: board, board: 'chessboard:9x6:0.025'}
"""


def _png_header_only(path: Path, w: int, h: int) -> None:
    """A PNG signature and an IHDR chunk of w x h, no pixel data (nothing to decode)."""
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(ihdr)) + chunk
                     + struct.pack(">I", zlib.crc32(chunk)))


def test_detect_refuses_a_50000_px_png_from_its_header(tmp_path):
    (tmp_path / "setup.yaml").write_text(MONO % (640, 480))
    (tmp_path / "images" / "camera").mkdir(parents=True)
    _png_header_only(tmp_path / "images" / "camera" / "c00.png", 50000, 50000)
    t = time.perf_counter()
    r = cli(["detect", tmp_path / "setup.yaml", tmp_path / "images", "-o", tmp_path / "o.json",
             "--quiet"], cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "c00.png" in r.stderr and "50000x50000" in r.stderr and "[640, 480]" in r.stderr
    assert time.perf_counter() - t < 60 and not (tmp_path / "o.json").exists()
    # a camera that really is 50000 x 50000: the memory guard, before decoding
    (tmp_path / "setup.yaml").write_text(MONO % (50000, 50000))
    r = cli(["detect", tmp_path / "setup.yaml", tmp_path / "images", "-o", tmp_path / "o.json",
             "--quiet"], cwd=tmp_path, env=_env(SLRIGID_MEMORY_LIMIT="2G"))
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "50000x50000" in r.stderr and "refusing before decoding" in r.stderr


@pytest.mark.parametrize("fmt", ["png", "jpg", "bmp", "tif", "webp", "ppm"])
def test_image_header_size_matches_the_decoder(tmp_path, fmt):
    import cv2

    from slrigid.io.detect import image_header_size

    img = np.zeros((37, 53, 3), np.uint8)
    p = tmp_path / f"x.{fmt}"
    assert cv2.imwrite(str(p), img)
    assert image_header_size(p) == (53, 37)
    (tmp_path / "junk.png").write_bytes(b"not an image")
    assert image_header_size(tmp_path / "junk.png") is None


def test_huge_board_refused_before_allocating(tmp_path):
    (tmp_path / "setup.yaml").write_text(MONO % (640, 480))
    (tmp_path / "images" / "camera").mkdir(parents=True)
    _png_header_only(tmp_path / "images" / "camera" / "c00.png", 640, 480)
    t = time.perf_counter()
    # a 2 GiB address space: old code fails fast there instead of swapping 149 GiB
    r = cli(["detect", tmp_path / "setup.yaml", tmp_path / "images", "-o", tmp_path / "o.json",
             "--board", "chessboard:100000x100000:0.01", "--quiet"], cwd=tmp_path,
            preexec_fn=_address_space(2048) if LINUX else None)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "100000x100000" in r.stderr and "refusing before allocating" in r.stderr
    assert time.perf_counter() - t < 60


# ------------------------------------------------------------ class 5: the scheduler
class Server:
    """A TCP listener in a thread: ``silent`` accepts and never answers, ``garbage`` sends
    bytes that declare an exabyte-sized message."""

    def __init__(self, mode: str):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.address = f"tcp://127.0.0.1:{self.sock.getsockname()[1]}"
        self.mode, self.conns, self.accepted = mode, [], threading.Event()
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self):
        while True:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            self.conns.append(c)
            self.accepted.set()
            if self.mode == "garbage":
                try:
                    c.sendall(b"\xff\xff\xff\xff\xff\xff\xff\x2f" + os.urandom(4096))
                except OSError:
                    pass

    def close(self):
        for c in self.conns:
            c.close()
        self.sock.close()


@pytest.fixture
def server(request):
    s = Server(request.param)
    yield s
    s.close()


def _loocv(tmp_path, *extra):
    return ["loocv", SP, OB, "-o", tmp_path / "lo", "--quiet", *extra]


@pytest.mark.parametrize("server", ["silent"], indirect=True)
def test_scheduler_that_never_answers_times_out(server, tmp_path):
    t = time.perf_counter()
    r = cli(_loocv(tmp_path, "--scheduler", server.address, "--scheduler-timeout", "1"),
            cwd=tmp_path, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert server.address in r.stderr and "no answer within 1 s" in r.stderr
    assert time.perf_counter() - t < 30 and not (tmp_path / "lo").exists()


@pytest.mark.parametrize("server", ["silent"], indirect=True)
def test_scheduler_default_timeout_is_about_10_s(server, tmp_path):
    from slrigid.analysis import parallel
    from slrigid.errors import InputError

    assert parallel.DEFAULT_TIMEOUT == 10.0
    t = time.perf_counter()
    with pytest.raises(InputError, match="no answer within 2 s"):
        parallel.probe(server.address, 2.0)
    assert 1.5 < time.perf_counter() - t < 10
    with pytest.raises(InputError, match="positive number of seconds"):
        parallel.connect(server.address, 0)


@pytest.mark.parametrize("server", ["garbage"], indirect=True)
def test_scheduler_sending_garbage_exits_2_without_allocating(server, tmp_path):
    r = cli(_loocv(tmp_path, "--scheduler", server.address), cwd=tmp_path, timeout=60,
            preexec_fn=_address_space(2048) if LINUX else None)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "MemoryError" not in r.stderr and "Dask protocol" in r.stderr


def test_scheduler_unknown_scheme_exits_2_at_once(tmp_path):
    t = time.perf_counter()
    r = cli(_loocv(tmp_path, "--scheduler", "foo://127.0.0.1:8786"), cwd=tmp_path, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "foo://" in r.stderr and "tcp://host:port" in r.stderr
    assert time.perf_counter() - t < 15


def test_scheduler_with_fast_method_refused(tmp_path, capsys):
    rc = main([str(a) for a in _loocv(tmp_path, "--method", "fast", "--scheduler",
                                      "tcp://127.0.0.1:9")])
    err = capsys.readouterr().err
    assert rc == 2 and "--scheduler" in err and "exact method only" in err
    assert not (tmp_path / "lo").exists()


@pytest.mark.skipif(not LINUX, reason="signals to a subprocess")
@pytest.mark.parametrize("server", ["silent"], indirect=True)
def test_ctrl_c_while_waiting_for_the_scheduler(server, tmp_path):
    p = subprocess.Popen([sys.executable, "-m", "slrigid.cli",
                          *map(str, _loocv(tmp_path, "--scheduler", server.address))],
                         cwd=tmp_path, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    try:
        assert server.accepted.wait(60), "never connected"
        time.sleep(0.3)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=30)
    finally:
        p.kill()
    assert p.returncode == 130 and "Traceback" not in err, err
    assert "interrupted" in err


# --------------------------------------------------------------- class 5: the CLI
def _drop_file_capabilities():
    """In the child: a root process loses CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH and
    CAP_FOWNER from its bounding set (so also after exec), so a read-only folder is
    read-only to it as to everybody."""
    if os.geteuid() != 0:
        return
    libc = ctypes.CDLL(None, use_errno=True)
    for cap in (1, 2, 3):
        if libc.prctl(24, cap, 0, 0, 0) != 0:  # PR_CAPBSET_DROP
            raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP)")


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    out = tmp_path_factory.mktemp("cal") / "out"
    assert main(["calibrate", str(SP), str(OB), "-o", str(out)]) == 0
    return out


@pytest.mark.skipif(not LINUX, reason="capabilities are Linux")
@pytest.mark.parametrize("fmt", ["opencv", "kalibr", "json"])
def test_export_to_a_read_only_folder_exits_2(calibrated, tmp_path, fmt):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        r = cli(["export", calibrated, "--format", fmt, "-o", ro / "x.yaml"], cwd=tmp_path,
                preexec_fn=_drop_file_capabilities)
    finally:
        ro.chmod(0o755)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "cv2.error" not in r.stderr and str(ro) in r.stderr and "wrote" not in r.stdout
    assert list(ro.iterdir()) == []


@pytest.mark.skipif(not LINUX, reason="pipes and SIGPIPE semantics")
@pytest.mark.parametrize("command", ["calibrate", "check"])
def test_broken_pipe_ends_quietly(tmp_path, command):
    """``slrigid ... | head -0``: the reader is gone before the first line."""
    args = [command, SP, OB] + (["-o", tmp_path / "out"] if command == "calibrate" else [])
    r, w = os.pipe()
    os.close(r)
    try:
        p = subprocess.run([sys.executable, "-m", "slrigid.cli", *map(str, args)], cwd=tmp_path,
                           env=_env(), stdout=w, stderr=subprocess.PIPE, text=True, timeout=300)
    finally:
        os.close(w)
    assert p.returncode in (0, 141), p.stderr
    assert p.stderr == "", p.stderr  # no "cannot write", no "Exception ignored"
    if command == "calibrate":
        assert (tmp_path / "out" / "calibration.json").is_file()


def _maps(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return ""


@pytest.mark.skipif(not LINUX, reason="/proc/PID/maps and signals")
@pytest.mark.parametrize("when", ["_multiarray_umath", "libgtsam", "cv2.abi3", 0.3, 0.6, 1.0])
def test_ctrl_c_during_start_up_has_no_traceback(tmp_path, when):
    """SIGINT while the modules load: at the moment numpy's, GTSAM's or OpenCV's library
    is mapped (imports under way, whatever the machine's speed), and after fixed delays."""
    p = subprocess.Popen([sys.executable, "-m", "slrigid.cli", "calibrate", str(SP), str(OB),
                          "-o", str(tmp_path / "out")], cwd=tmp_path, env=_env(),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        if isinstance(when, str):
            t = time.monotonic()
            while when not in _maps(p.pid) and p.poll() is None:
                assert time.monotonic() - t < 60
                time.sleep(0.002)
        else:
            time.sleep(float(when))
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
    finally:
        p.kill()
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert p.returncode in (130, 0), err  # 0: it finished before the signal
    if p.returncode == 130:
        assert err.strip() == "slrigid: interrupted"


_FINALISATION_INTERRUPT = """
import os, signal, sys
import slrigid.cli as cli

class InterruptWhenCollected:  # collected as the interpreter clears its modules
    def __del__(self):
        os.kill(os.getpid(), signal.SIGINT)

token = InterruptWhenCollected()
sys.argv = ["slrigid", "check", "--help"]
sys.exit(cli.main())
"""


@pytest.mark.skipif(not LINUX, reason="signals")
def test_ctrl_c_during_interpreter_exit_keeps_the_exit_code(tmp_path):
    """SIGINT after the command finished, while the interpreter clears its modules (after
    CPython has put SIGINT back to its default for Python handlers): the exit code is the
    command's, not death by the signal (-2), and nothing is printed about it."""
    p = subprocess.run([sys.executable, "-c", _FINALISATION_INTERRUPT], cwd=tmp_path,
                       env=_env(), capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, (p.returncode, p.stderr)
    assert "Traceback" not in p.stderr and "interrupted" not in p.stderr, p.stderr


def test_axis_1e_3_is_a_number_in_a_setup(tmp_path):
    """YAML 1.1 reads 1e-3 (no dot) as text; the setup reader reads the number meant."""
    gantry = ROOT / "data" / "spherical_gantry" / "setup.yaml"
    text = gantry.read_text()
    assert "axis: [0, 0, 1]" in text
    (tmp_path / "setup.yaml").write_text(text.replace("axis: [0, 0, 1]", "axis: [1e-3, 0, 1]", 1))
    r = cli(["check", tmp_path / "setup.yaml", ROOT / "data" / "spherical_gantry" /
             "observations.json"], cwd=tmp_path)
    assert "Traceback" not in r.stderr and "1e-3" not in r.stderr, r.stderr
    assert r.returncode in (0, 2) and "string" not in r.stderr

    from slrigid.io.readers import load_setup

    axis = load_setup(tmp_path / "setup.yaml").frames[0].joint.axis
    assert np.allclose(axis, np.array([1e-3, 0, 1]) / np.hypot(1e-3, 1))


def test_yaml_float_forms_and_strictness_otherwise(tmp_path):
    from slrigid.errors import ConfigError
    from slrigid.io import readers

    assert readers._parse_yaml("[1e-3, 1E5, .5e2, -2e+1, 1.5e3, 7, 1.5]", "x.yaml") == \
        [1e-3, 1e5, 50.0, -20.0, 1500.0, 7, 1.5]
    assert type(readers._parse_yaml("7", "x.yaml")) is int
    # quoted numbers and words stay text, and are refused where a number is needed
    assert readers._parse_yaml("['1e-3', e5, 1e, 1e-]", "x.yaml") == ["1e-3", "e5", "1e", "1e-"]
    gantry = (ROOT / "data" / "spherical_gantry" / "setup.yaml").read_text()
    (tmp_path / "q.yaml").write_text(gantry.replace("axis: [0, 0, 1]", "axis: ['1e-3', 0, 1]", 1))
    with pytest.raises(ConfigError, match="axis"):
        readers.load_setup(tmp_path / "q.yaml")


# ----------------------------------------------------------- class 5: detect messages
SIZE = (640, 480)
K = np.array([620.0, 615.0, 0.0, 322.4, 238.1, -0.27, 0.09, 0.0011, -0.0014])


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    """Two rendered chessboard views (PNG bytes), as a camera would see them."""
    import cv2
    from scipy.spatial.transform import Rotation

    from slrigid.io.detect import parse_board
    from slrigid.sim.render import render_board

    spec = parse_board("chessboard:9x6:0.025")
    rng = np.random.default_rng(4)
    centre = spec.target_points().mean(axis=0)
    out = []
    for i in range(2):
        R = Rotation.from_euler("xyz", [10.0 * (i + 1), -8.0, 5.0], degrees=True).as_matrix()
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = np.array([0.01, -0.01, 0.42]) - R @ centre
        img = render_board(K, SIZE, T, spec, supersample=2, rng=rng)
        ok, buf = cv2.imencode(".png", img)
        assert ok
        out.append(buf.tobytes())
    return out


def _mono(tmp_path: Path, views, folder: Path) -> None:
    (tmp_path / "setup.yaml").write_text(MONO % SIZE)
    folder.mkdir(parents=True, exist_ok=True)
    for i, data in enumerate(views):
        (folder / f"c{i:02d}.png").write_bytes(data)


def _detect_args(tmp_path, *extra):
    return ["detect", tmp_path / "setup.yaml", tmp_path / "images", "-o", tmp_path / "o.json",
            "--quiet", *extra]


def test_detect_follows_a_symlinked_camera_folder(tmp_path, views):
    _mono(tmp_path, views, tmp_path / "store" / "camera")
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "camera").symlink_to(tmp_path / "store" / "camera")
    r = cli(_detect_args(tmp_path), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    data = json.loads((tmp_path / "o.json").read_text())
    assert [c["id"] for c in data["configurations"]] == ["c00", "c01"]
    # a link back to a folder that holds it: an error naming the link, not a silent skip
    (tmp_path / "store" / "camera" / "loop").symlink_to(tmp_path / "store")
    r = cli(_detect_args(tmp_path, "--force"), cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "loop" in r.stderr and "symbolic link" in r.stderr


def test_detect_bad_measured_value_names_the_measured_file(tmp_path, views):
    _mono(tmp_path, views, tmp_path / "images" / "camera")
    m = tmp_path / "m.yaml"
    m.write_text("c00: {board: fast}\n")
    r = cli(_detect_args(tmp_path, "--measured", m), cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert f"{m}: c00.board" in r.stderr and "o.json" not in r.stderr
    assert not (tmp_path / "o.json").exists()


def test_detect_no_board_anywhere_names_the_images(tmp_path):
    import cv2

    (tmp_path / "setup.yaml").write_text(MONO % SIZE)
    cam = tmp_path / "images" / "camera"
    cam.mkdir(parents=True)
    for i in range(2):
        cv2.imwrite(str(cam / f"c{i:02d}.png"), np.full((480, 640), 128, np.uint8))
    r = cli(_detect_args(tmp_path), cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert str(tmp_path / "images") in r.stderr and "no board" in r.stderr
    assert "o.json:" not in r.stderr and not (tmp_path / "o.json").exists()


def test_synth_huge_noise_writes_nothing_the_reader_refuses(tmp_path):
    r = cli(["synth", "stereo_pair", "-o", tmp_path / "s", "--noise", "1e300"], cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "--noise" in r.stderr and not (tmp_path / "s").exists()
    r = cli(["synth", "stereo_pair", "-o", tmp_path / "s", "--noise", "nan"], cwd=tmp_path)
    assert r.returncode == 2 and "--noise" in r.stderr and not (tmp_path / "s").exists()
    # what it does write, its reader takes back
    assert main(["synth", "stereo_pair", "-o", str(tmp_path / "t"), "--noise", "2"]) == 0
    assert main(["check", str(tmp_path / "t" / "setup.yaml"),
                 str(tmp_path / "t" / "observations.json")]) == 0

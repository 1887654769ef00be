"""Adversarial family 4, interface: bad flags and values, bad input paths, YAML surprises,
broken pipes, signals, schedulers that misbehave, memory limits (issue 18, classes 4 and 5).

Every bad command line exits 2 with one message line that names the flag or file (argparse's
usage errors count), leaves no OUTDIR behind (``--variant nosuch`` included), and never
prints a traceback. Signals, pipes, resource limits and scheduler cases run in a process of
their own.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import threading
import time
from pathlib import Path

import pytest
from harness import (
    DATA,
    assert_clean,
    copy_tree,
    deep,
    finish_sub,
    limits,
    load_json,
    rename,
    run_cli,
    run_sub,
    snapshot,
    start_sub,
    strip_timing,
    write_inputs,
)
from writers import WRITERS, relocate

GiB = 1 << 30
FAST = ["--method", "fast", "--quiet"]


def _stereo(sb, ctx):
    copy_tree(ctx.solved("stereo").inputs, sb.inputs)


def _calibrated(sb, ctx):
    copy_tree(ctx.solved("stereo").inputs, sb.inputs)
    copy_tree(ctx.solved("stereo").out, sb.out)
    relocate(sb)


# --------------------------------------------------------------------------- bad flags and values
def cal(*extra):
    return lambda sb: ["calibrate", sb.setup, sb.obs, "-o", sb.out, *extra]


def loo(*extra):
    return lambda sb: ["loocv", sb.setup, sb.obs, "-o", sb.out, *FAST, *extra]


def cmp_(*extra):
    return lambda sb: ["compare", sb.setup, sb.obs, "-o", sb.out, *FAST, *extra]


def chk(*extra):
    return lambda sb: ["check", sb.setup, sb.obs, *extra]


def exp(*extra):
    return lambda sb: ["export", sb.out, *extra]


def syn(*extra):
    return lambda sb: ["synth", "stereo_pair", "-o", sb.out, *extra]


def det(*extra):
    return lambda sb: ["detect", sb.setup, sb.inputs, "-o", sb.named / "obs.json", "--quiet",
                       *extra]


#: id -> (argv builder, the key word the message must hold (regex))
BAD_ARGS = {
    "no-arguments": (lambda sb: [], r"command|required|usage"),
    "unknown-command": (lambda sb: ["frobnicate"], r"frobnicate|invalid choice"),
    "unknown-option": (cal("--frobnicate"), r"frobnicate|unrecognized"),
    "missing-output": (lambda sb: ["calibrate", sb.setup, sb.obs], r"-o|--output"),
    "missing-positional": (lambda sb: ["calibrate", sb.setup, "-o", sb.out], r"observations"),
    "output-twice-empty": (cal("-o", ""), r"-o|output|''|folder|empty"),
    "max-iterations-zero": (cal("--max-iterations", "0"), r"max-iterations|positive"),
    "max-iterations-negative": (cal("--max-iterations", "-3"), r"max-iterations|positive"),
    "max-iterations-text": (cal("--max-iterations", "many"), r"max-iterations|integer"),
    "max-iterations-float": (cal("--max-iterations", "1.5"), r"max-iterations|integer"),
    "sigma-negative": (cal("--sigma", "-1"), r"sigma"),
    "sigma-zero": (cal("--sigma", "0"), r"sigma"),
    "sigma-nan": (cal("--sigma", "nan"), r"sigma"),
    "sigma-inf": (cal("--sigma", "inf"), r"sigma"),
    "sigma-text": (cal("--sigma", "abc"), r"sigma"),
    "loss-unknown": (cal("--loss", "tukey:2"), r"loss|tukey"),
    "loss-no-threshold": (cal("--loss", "huber"), r"loss|huber"),
    "loss-negative": (cal("--loss", "huber:-1"), r"loss|huber"),
    "loss-zero": (cal("--loss", "huber:0"), r"loss|huber"),
    "loss-nan": (cal("--loss", "huber:nan"), r"loss|huber"),
    "loss-inf": (cal("--loss", "cauchy:inf"), r"loss|cauchy"),
    "loss-bad-suffix": (cal("--loss", "huber:1.5:pixel"), r"loss|pixel"),
    "reject-negative": (cal("--reject", "-1"), r"reject"),
    "reject-zero": (cal("--reject", "0"), r"reject"),
    "reject-nan": (cal("--reject", "nan"), r"reject"),
    "reject-inf": (cal("--reject", "inf"), r"reject"),
    "init-unknown": (cal("--init", "magic"), r"init|magic"),
    "variant-nosuch-calibrate": (cal("--variant", "nosuch"), r"nosuch"),
    "variant-empty-calibrate": (cal("--variant", ""), r"variant|''"),
    "variant-nosuch-check": (chk("--variant", "nosuch"), r"nosuch"),
    "variant-nosuch-loocv": (loo("--variant", "nosuch"), r"nosuch"),
    "variants-nosuch-compare": (cmp_("--variants", "base,nosuch"), r"nosuch"),
    "variants-empty-compare": (cmp_("--variants", ""), r"variant"),
    "variants-blank-item": (cmp_("--variants", "base,,loose"), r"variant|''"),
    "variants-duplicate": (cmp_("--variants", "loose,loose"), r"loose|twice|duplicate"),
    "z-nan": (cmp_("--z", "nan"), r"--z|z"),
    "z-negative": (cmp_("--z", "-1"), r"--z|z"),
    "jobs-zero": (loo("--jobs", "0"), r"jobs"),
    "jobs-negative": (loo("--jobs", "-2"), r"jobs"),
    "method-unknown": (lambda sb: ["loocv", sb.setup, sb.obs, "-o", sb.out, "--method", "slow"],
                       r"method|slow"),
    "loocv-max-iterations-zero": (loo("--max-iterations", "0"), r"max-iterations|positive"),
    "scheduler-bad-scheme": (loo("--scheduler", "foo://nowhere"), r"scheduler|foo"),
    "scheduler-empty": (loo("--scheduler", ""), r"scheduler"),
    "scheduler-no-port": (loo("--scheduler", "tcp://127.0.0.1"), r"scheduler|port"),
    "scheduler-bad-port": (loo("--scheduler", "tcp://127.0.0.1:99999"), r"scheduler|port"),
    "check-init-unknown": (chk("--init", "magic"), r"init|magic"),
    "synth-unknown-rig": (lambda sb: ["synth", "nosuch", "-o", sb.out], r"nosuch|rig"),
    "synth-seed-text": (syn("--seed", "abc"), r"seed"),
    "synth-noise-text": (syn("--noise", "abc"), r"noise"),
    "export-format-unknown": (exp("--format", "matlab"), r"format|matlab"),
    "export-format-missing": (exp(), r"format"),
    "export-unit-scale-zero": (exp("--format", "kalibr", "--unit-scale", "0"), r"unit-scale"),
    "export-unit-scale-negative": (exp("--format", "kalibr", "--unit-scale", "-1"), r"unit-scale"),
    "export-unit-scale-nan": (exp("--format", "kalibr", "--unit-scale", "nan"), r"unit-scale"),
    "export-setup-missing": (exp("--format", "json", "--setup", "/nonexistent/setup.yaml"),
                             r"setup"),
    "report-sigma-nan": (lambda sb: ["report", sb.out, "--sigma", "nan"], r"sigma"),
    "report-sigma-negative": (lambda sb: ["report", sb.out, "--sigma", "-2"], r"sigma"),
    "detect-jobs-zero": (det("--jobs", "0"), r"jobs"),
    "detect-pattern-no-camera": (det("--pattern", "{configuration}.png"), r"pattern|camera"),
    "detect-pattern-unknown-field": (det("--pattern", "{camera}/{frame}.png"), r"pattern|frame"),
    "detect-pattern-unbalanced": (det("--pattern", "{camera/{configuration}.png"), r"pattern"),
    "detect-board-garbage": (det("--board", "::::"), r"board"),
    "detect-measured-missing": (det("--measured", "/nonexistent/m.yaml"), r"m\.yaml|measured"),
}

#: the sandbox each command needs
PREP = {"export": _calibrated, "report": _calibrated}


@pytest.mark.parametrize("key", list(BAD_ARGS))
def test_bad_arguments(key, sb, capfd, ctx):
    argv_of, words = BAD_ARGS[key]
    argv = [str(a) for a in argv_of(sb)]
    command = argv[0] if argv else ""
    if command == "detect":
        WRITERS["detect"].prepare(sb, ctx)
        argv[2] = str(sb.inputs / "images")
    else:
        PREP.get(command, _stereo)(sb, ctx)
    had_out = sb.out.exists()
    sb.allow(sb.named / "obs.json")
    run = run_cli(argv, sb, capfd)
    assert_clean(run, 2, sb)
    assert re.search(words, run.err), f"the message does not name {words!r}{run.describe()}"
    if not had_out:
        assert not sb.out.exists(), f"a refused command created OUTDIR{run.describe()}"
    assert not (sb.named / "obs.json").exists()


@pytest.mark.parametrize("spec", ["", "none", "L2"])
def test_loss_spelled_as_none(spec, sb, capfd, ctx):
    """``--loss ''`` (an unset shell variable), ``none`` or ``l2``: plain least squares, by
    design (factors.robust.parse_loss), not an error: the same calibration as no --loss."""
    _stereo(sb, ctx)
    out2 = sb.job / "out2"
    sb.allow(out2)
    a = run_cli(["calibrate", sb.setup, sb.obs, "-o", sb.out], sb, capfd)
    b = run_cli(["calibrate", sb.setup, sb.obs, "-o", out2, "--loss", spec], sb, capfd)
    assert_clean(a, 0, sb)
    assert_clean(b, 0, sb)
    ja, jb = (strip_timing(load_json(d / "calibration.json")) for d in (sb.out, out2))
    for j in (ja, jb):
        j["inputs"]["options"].pop("loss", None)
    assert ja == jb, b.describe()


@pytest.mark.parametrize("command", ["", "calibrate", "check", "synth", "report", "detect",
                                     "export", "loocv", "compare"])
def test_help(command, sb, capfd):
    run = run_cli([command, "--help"] if command else ["--help"], sb, capfd)
    assert_clean(run, 0, sb)
    assert "usage:" in run.out and not run.changed


# --------------------------------------------------------------------------- bad input paths
def _bad_path(kind, sb):
    p = sb.inputs / f"bad-{kind}"
    if kind == "missing":
        return p
    if kind == "folder":
        p.mkdir()
    elif kind == "empty":
        p.write_bytes(b"")
    elif kind == "binary":
        p.write_bytes(bytes(range(256)) * 64)
    elif kind == "latin1":
        p.write_bytes("name: kämerä\n".encode("latin-1"))
    elif kind == "utf16":
        p.write_bytes("format: slrigid-setup/1\n".encode("utf-16"))
    elif kind == "bom":
        p.write_bytes(b"\xef\xbb\xbf" + b"{}")
    elif kind == "dangling-link":
        p.symlink_to(sb.inputs / "nowhere")
    elif kind == "link-loop":
        p.symlink_to(p)
    elif kind == "devnull":
        return Path(os.devnull)
    elif kind == "scalar":
        p.write_text("42\n")
    elif kind == "list":
        p.write_text("[1, 2, 3]\n")
    elif kind == "unreadable-name":
        return sb.inputs / ("x" * 300)
    return p


PATH_KINDS = ["missing", "folder", "empty", "binary", "latin1", "utf16", "bom", "dangling-link",
              "link-loop", "devnull", "scalar", "list", "unreadable-name"]


@pytest.mark.parametrize("which", ["setup", "observations"])
@pytest.mark.parametrize("kind", PATH_KINDS)
def test_bad_input_file(kind, which, sb, capfd, ctx):
    _stereo(sb, ctx)
    bad = _bad_path(kind, sb)
    setup, obs = (bad, sb.obs) if which == "setup" else (sb.setup, bad)
    for argv in (["check", setup, obs], ["calibrate", setup, obs, "-o", sb.out]):
        run = run_cli(argv, sb, capfd, timeout=30)
        assert_clean(run, 2, sb, what=f"{argv[0]}: ")
        shown = {str(bad), bad.name}
        assert any(s in run.err for s in shown) or (kind == "unreadable-name" and "x" * 20 in run.err), (
            f"the message does not name the file{run.describe()}")
        assert not sb.out.exists()


def test_swapped_inputs(sb, capfd, ctx):
    _stereo(sb, ctx)
    run = run_cli(["calibrate", sb.obs, sb.setup, "-o", sb.out], sb, capfd)
    assert_clean(run, 2, sb)
    assert re.search(r"format|slrigid-setup|slrigid-observations", run.err), run.describe()


def test_fifo_input_does_not_block(sb, capfd, ctx):
    """A named pipe as the setup (nobody writes it): refused, not an endless wait."""
    _stereo(sb, ctx)
    fifo = sb.inputs / "setup.fifo"
    os.mkfifo(fifo)
    run = run_cli(["check", fifo, sb.obs], sb, capfd, timeout=20)
    assert_clean(run, 2, sb)
    assert "setup.fifo" in run.err


@pytest.mark.parametrize("kind", ["long-component", "long-path", "nul"])
def test_bad_outdir_path(kind, sb, capfd, ctx):
    _stereo(sb, ctx)
    out = {"long-component": sb.out / ("o" * 300),
           "long-path": sb.out.joinpath(*["d" * 200] * 25),
           "nul": f"{sb.out}/a\0b"}[kind]
    run = run_cli(["calibrate", sb.setup, sb.obs, "-o", out], sb, capfd)
    assert_clean(run, 2, sb)
    assert not sb.out.exists()


# --------------------------------------------------------------------------- YAML surprises
YAML_CASES = {
    # id: (text substitution in the gantry setup, expected codes, words that must NOT appear);
    # YAML 1.1 reads 1e0 and 1e-3 (no dot) as text: the numbers every user means
    "axis-1e0": (("axis: [1, 0, 0]", "axis: [1e0, 0, 0]"), (0,), r"string|'1e0'"),
    "axis-1E0": (("axis: [1, 0, 0]", "axis: [1E0, 0, 0]"), (0,), r"string|'1E0'"),
    "axis-1e-3": (("axis: [1, 0, 0]", "axis: [1, 1e-3, 0]"), (0, 2), r"string|'1e-3'"),
    "axis-dotted-exponent": (("axis: [1, 0, 0]", "axis: [1.0e+0, 0, 0]"), (0,), None),
    "axis-int-float-mix": (("axis: [1, 0, 0]", "axis: [1.0, 0, 0.0]"), (0,), None),
    "axis-plus-sign": (("axis: [1, 0, 0]", "axis: [+1, 0, 0]"), (0,), r"string"),
    "axis-text": (("axis: [1, 0, 0]", "axis: [one, 0, 0]"), (2,), None),
    "tab-indent": (("frames:\n- ", "frames:\n\t- "), (2,), None),
    "duplicate-key": (("unit: mm", "unit: mm\nunit: inch"), (2,), None),
}
#: target names YAML 1.1 reads as something else when unquoted: id -> (raw text, codes)
YAML_NAMES = {"name-norway": ("NO", (0, 2)), "name-yes": ("yes", (0, 2)),
              "name-null": ("null", (2,)), "name-octal": ("010", (0, 2)),
              "name-octal-0o": ("0o17", (0, 2)), "name-sexagesimal": ("1:20", (0, 2)),
              "name-float": ("1.5", (0, 2)), "name-tilde": ("~", (2,))}


@pytest.mark.parametrize("key", list(YAML_CASES) + list(YAML_NAMES))
def test_yaml_surprises(key, sb, capfd, rigs):
    import yaml

    if key in YAML_NAMES:  # the target's name, unquoted in the setup, as text in the obs
        raw, codes = YAML_NAMES[key]
        forbidden = None
        s, o = rename("target", "gantry", rigs["gantry"][0], rigs["gantry"][1], "PLACEHOLDER")
        o = rename("target", "gantry", s, o, raw)[1]
        text = yaml.safe_dump(s, sort_keys=False, default_flow_style=None)
        assert text.count("PLACEHOLDER") == 1
        write_inputs(sb, text.replace("PLACEHOLDER", raw), o)
    else:
        (old, new), codes, forbidden = YAML_CASES[key]
        text = yaml.safe_dump(rigs["gantry"][0], sort_keys=False, default_flow_style=None)
        assert old in text, (old, text)
        write_inputs(sb, text.replace(old, new, 1), rigs["gantry"][1])
    run = run_cli(["check", sb.setup, sb.obs], sb, capfd)
    assert_clean(run, codes, sb)
    if forbidden and run.code != 0:
        assert not re.search(forbidden, run.err), run.describe()
    if run.code == 2:
        assert "setup.yaml" in run.err, run.describe()


# --------------------------------------------------------------------------- pipes
PIPE_CMDS = {
    "calibrate": (_stereo, lambda sb: ["calibrate", sb.setup, sb.obs, "-o", sb.out]),
    "check": (_stereo, lambda sb: ["check", sb.setup, sb.obs]),
    "synth": (lambda sb, ctx: None, lambda sb: ["synth", "stereo_pair", "-o", sb.out]),
    "export": (_calibrated, lambda sb: ["export", sb.out, "--format", "json"]),
}


@pytest.mark.parametrize("how", ["closed-at-once", "head-1"])
@pytest.mark.parametrize("command", list(PIPE_CMDS))
def test_broken_pipe(command, how, sb, ctx):
    """`slrigid ... | head -1`: ends quietly (no message, no traceback), outputs complete."""
    prep, argv_of = PIPE_CMDS[command]
    prep(sb, ctx)
    argv = argv_of(sb)
    before = snapshot(sb.top)
    t0 = time.perf_counter()
    proc = start_sub(argv, sb)
    if how == "head-1":
        proc.stdout.readline()
    proc.stdout.close()
    proc.stdout = None
    run = finish_sub(proc, argv, sb, before, t0, 120.0)
    assert "Traceback" not in run.err, run.describe()
    assert run.code in (0, 141, -signal.SIGPIPE), run.describe()
    assert not run.err.strip(), f"a broken pipe is not an error to report{run.describe()}"
    assert not run.bad_writes, run.describe()


def test_stdout_closed(sb, ctx):
    """A stdout whose reader is gone before the start: the outputs are written or the run
    ends quietly; no traceback."""
    _stereo(sb, ctx)
    argv = ["calibrate", sb.setup, sb.obs, "-o", sb.out]
    r, w = os.pipe()
    os.close(r)
    before = snapshot(sb.top)
    t0 = time.perf_counter()
    try:
        proc = start_sub(argv, sb, stdout=w)
    finally:
        os.close(w)
    run = finish_sub(proc, argv, sb, before, t0, 120.0)
    assert "Traceback" not in run.err, run.describe()
    assert run.code in (0, 141, -signal.SIGPIPE), run.describe()
    assert not run.err.strip(), run.describe()
    assert not run.bad_writes


@pytest.mark.parametrize("env", [{"LC_ALL": "C", "LANG": "C"}, {"PYTHONIOENCODING": "ascii"}],
                         ids=["C-locale", "ascii-io"])
def test_unicode_names_in_ascii_locale(env, sb, rigs):
    """Names printed to a terminal that cannot show them: no UnicodeEncodeError."""
    s, o = rename("camera", "stereo", rigs["stereo"][0], rigs["stereo"][1], "kämerä☃")
    write_inputs(sb, s, o)
    run = run_sub(["calibrate", sb.setup, sb.obs, "-o", sb.out], sb, env=env)
    assert_clean(run, (0, 2), sb)
    assert "UnicodeEncodeError" not in run.err


# --------------------------------------------------------------------------- signals
def _cpu_seconds(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return -1.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _wait_cpu(proc, seconds: float, limit: float = 60.0) -> bool:
    t0 = time.perf_counter()
    while proc.poll() is None and time.perf_counter() - t0 < limit:
        if _cpu_seconds(proc.pid) >= seconds:
            return True
        time.sleep(0.02)
    return proc.poll() is None


@pytest.fixture(scope="module")
def long_rig(rigs):
    """The gantry rig with its 24 configurations given twice (other ids): a solve that takes
    seconds of CPU, long enough to be interrupted in the middle."""
    s, o, _ = deep(rigs["gantry"])
    extra = deep(o["configurations"])
    for cfg in extra:
        cfg["id"] = cfg["id"] + "b"
    o["configurations"] += extra
    return s, o


SIGNAL_CASES = {
    # id: (signal, when: "startup" (0.15 s of wall time) or CPU seconds into the run, codes)
    "sigint-startup": (signal.SIGINT, "startup", (130,)),
    "sigint-solve": (signal.SIGINT, 2.5, (130,)),
    "sigint-twice": (signal.SIGINT, 2.5, (130, -signal.SIGINT)),
    "sigterm-solve": (signal.SIGTERM, 2.5, (-signal.SIGTERM, 143)),
}


@pytest.mark.parametrize("case", list(SIGNAL_CASES))
def test_signal_during_loocv(case, sb, long_rig):
    """Ctrl-C at start-up or in the middle of the work: exit 130 with one line, no traceback,
    no output and no temporary file; SIGTERM: dies, nothing written."""
    sig, when, codes = SIGNAL_CASES[case]
    write_inputs(sb, *long_rig)
    argv = ["loocv", sb.setup, sb.obs, "-o", sb.out, "--quiet"]
    before = snapshot(sb.top)
    t0 = time.perf_counter()
    proc = start_sub(argv, sb)
    if when == "startup":
        time.sleep(0.15)
    else:
        assert _wait_cpu(proc, when), "the run ended before it could be interrupted"
    proc.send_signal(sig)
    if case == "sigint-twice":
        time.sleep(0.05)
        proc.send_signal(sig)
    run = finish_sub(proc, argv, sb, before, t0, 60.0)
    assert_clean(run, codes, sb)
    if sig == signal.SIGINT:
        assert "interrupted" in run.err, run.describe()
    assert not sb.out.exists() or not any(sb.out.iterdir()), run.describe()


@pytest.fixture(scope="module")
def long_mono(rigs):
    """camera1 of the stereo pair seen at 400 board poses (its 4 repeated): an LM solve of
    several CPU seconds."""
    s, o, _ = deep(rigs["mono"])
    base = o["configurations"]
    o["configurations"] = [dict(deep(base[i % len(base)]), id=f"k{i:04d}") for i in range(400)]
    return s, o


def test_sigint_during_calibrate_solve(sb, long_mono):
    write_inputs(sb, *long_mono)
    argv = ["calibrate", sb.setup, sb.obs, "-o", sb.out]
    before = snapshot(sb.top)
    t0 = time.perf_counter()
    proc = start_sub(argv, sb)
    assert _wait_cpu(proc, 2.0), "calibrate ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    run = finish_sub(proc, argv, sb, before, t0, 60.0)
    assert_clean(run, (130,), sb)
    assert not sb.out.exists(), run.describe()


# --------------------------------------------------------------------------- schedulers
class Listener:
    """A TCP server on 127.0.0.1 that accepts and then says nothing (``silent``) or sends
    ``reply`` bytes forever."""

    def __init__(self, reply: bytes | None = None):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.sock.settimeout(0.2)
        self.reply = reply
        self.stop = False
        self.conns: list[socket.socket] = []
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    @property
    def address(self) -> str:
        return f"tcp://127.0.0.1:{self.sock.getsockname()[1]}"

    def _serve(self):
        while not self.stop:
            try:
                c, _ = self.sock.accept()
            except (TimeoutError, OSError):
                continue
            self.conns.append(c)
            if self.reply is not None:
                try:
                    c.settimeout(1.0)
                    for _ in range(64):
                        c.sendall(self.reply)
                except OSError:
                    pass

    def close(self):
        self.stop = True
        self.thread.join(2)
        for c in self.conns:
            c.close()
        self.sock.close()


GARBAGE = b"\xff" * 8 + b"\x7f" * 56  # a frame header claiming an absurd length, then junk


SCHEDULER_CASES = [(srv, m) for srv in ("silent", "refused", "foo-scheme") for m in ("exact", "fast")
                   ] + [("garbage", "exact")]


@pytest.mark.parametrize("server, method", SCHEDULER_CASES)
def test_bad_scheduler(server, method, sb, ctx):
    """Exit 2 with a message naming the scheduler, in about the connection timeout (~10 s),
    never a hang, an absurd allocation or a traceback; --method fast does not ignore it."""
    _stereo(sb, ctx)
    listener = None
    if server in ("silent", "garbage"):
        listener = Listener(None if server == "silent" else GARBAGE)
        address = listener.address
    elif server == "refused":
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{s.getsockname()[1]}"
        s.close()
    else:
        address = "foo://127.0.0.1:8786"
    try:
        run = run_sub(["loocv", sb.setup, sb.obs, "-o", sb.out, "--method", method, "--quiet",
                       "--scheduler", address], sb, timeout=45,
                      preexec=limits(address_space=4 * GiB))
    finally:
        if listener:
            listener.close()
    assert_clean(run, 2, sb)
    assert "scheduler" in run.err or address in run.err, run.describe()
    assert run.seconds < 40, run.describe()
    assert not sb.out.exists()


def test_sigint_while_waiting_for_scheduler(sb, ctx):
    _stereo(sb, ctx)
    listener = Listener(None)
    argv = ["loocv", sb.setup, sb.obs, "-o", sb.out, "--quiet", "--scheduler", listener.address]
    try:
        before = snapshot(sb.top)
        t0 = time.perf_counter()
        proc = start_sub(argv, sb)
        time.sleep(4.0)  # started, and waiting for the scheduler (no CPU to watch)
        proc.send_signal(signal.SIGINT)
        run = finish_sub(proc, argv, sb, before, t0, 30.0)
    finally:
        listener.close()
    assert_clean(run, (130, 2), sb)
    assert not sb.out.exists()


# --------------------------------------------------------------------------- memory limits
@pytest.mark.parametrize("command", ["check", "calibrate", "export"])
def test_shipped_data_under_address_limit(command, sb, capfd):
    """The shipped stereo pair (120 KB) under a 1.2 GB address-space limit: it runs."""
    copy_tree(DATA / "stereo_pair", sb.inputs)
    argv = {"check": ["check", sb.setup, sb.obs],
            "calibrate": ["calibrate", sb.setup, sb.obs, "-o", sb.out],
            "export": ["export", sb.out, "--format", "json"]}[command]
    if command == "export":
        pre = run_cli(["calibrate", sb.setup, sb.obs, "-o", sb.out], sb, capfd)
        assert_clean(pre, 0, sb)
    run = run_sub(argv, sb, preexec=limits(address_space=int(1.2e9)), timeout=120)
    assert_clean(run, 0, sb)


@pytest.mark.parametrize("limit_mb", [400, 600, 800])
def test_tight_address_limit(limit_mb, sb, ctx):
    """Under a tight address-space limit (``ulimit -v``) calibrate runs or refuses with a word
    about memory (exit 2); never a MemoryError traceback, never a crash."""
    _stereo(sb, ctx)
    run = run_sub(["calibrate", sb.setup, sb.obs, "-o", sb.out], sb,
                  preexec=limits(address_space=limit_mb * 10**6), timeout=90)
    assert_clean(run, (0, 2), sb)
    if run.code == 2:
        assert re.search(r"memory", run.err, re.I), run.describe()
        assert not sb.out.exists()


def test_setup_with_axis_given_as_text_number(sb, capfd, rigs):
    """The same as yaml 'axis-1e0', through calibrate: the solve runs."""
    import yaml

    text = yaml.safe_dump(rigs["gantry"][0], sort_keys=False, default_flow_style=None)
    assert "axis: [0, 0, 1]" in text and "axis: [1, 0, 0]" in text
    text = text.replace("axis: [0, 0, 1]", "axis: [0, 0, 1e0]").replace(
        "axis: [1, 0, 0]", "axis: [1e0, 0, 0]")
    write_inputs(sb, text, rigs["gantry"][1])
    run = run_cli(["calibrate", sb.setup, sb.obs, "-o", sb.out], sb, capfd)
    assert_clean(run, 0, sb)

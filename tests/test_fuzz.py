"""Fuzzing of both input formats and of the CLI (Hypothesis, derandomized: reproducible).

Every generated input is either valid or refused with a :class:`~slrigid.errors.SlrigidError`
whose message starts with the file as given, then the key path (which must point at a real
place in the document, parsed leniently) or, for text that does not parse, the line and
column, then what was expected. Anything else (another exception, a traceback in the CLI's
output, a case running longer than :data:`CASE_SECONDS`) fails the test.

Generated kinds of bad input: a value at a random key path deleted or replaced by a value of
another type, shape or size (None, booleans, huge and non-finite numbers, huge integers,
Unicode and control characters, long strings, nested lists, empty containers); frame, camera
and target references renamed to unknown names; parents rewired (cycles, second roots,
self-parents); list entries duplicated (duplicate names); text truncated, bytes inserted or
flipped (invalid UTF-8); duplicated keys; YAML anchors, aliases, merge keys, "billion laughs"
alias bombs and Python tags. The default run generates more than 500 of them
(``test_fuzz_count`` checks the count).
"""

from __future__ import annotations

import ast
import contextlib
import copy
import json
import re
import signal
import tempfile
import time
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_readers import OBS as READER_OBS
from test_readers import SETUP as READER_SETUP

from slrigid.cli import main
from slrigid.errors import ConfigError, SlrigidError
from slrigid.io.readers import load_observations, load_setup
from slrigid.sim.synth import make_rig

CASE_SECONDS = 10.0  #: a single generated case longer than this counts as a hang
COUNTS: dict[str, int] = {}

# words that say what was expected (every message must carry one)
EXPECT = re.compile(
    r"expected|allowed|missing|undetermined|unknown|duplicate|twice|not allowed|cannot|invalid|larger than|"
    r"never reaches|cycle|own parent|is not|has no|appears in no|is only allowed|needs|no frame|"
    r"refusing|use --force|not a folder|known",
    re.IGNORECASE,
)
LOCATION = re.compile(r"line \d+|offset \d+|UTF-8|bytes|empty file|top level|cannot read|"
                      r"nested too deeply|cannot write")


# --------------------------------------------------------------------------- base documents
def _trim_rig(name: str, n_configs: int, n_points: int | None) -> tuple[dict, dict]:
    rig = make_rig(name, seed=5, noise_px=0.1)
    obs = rig["observations"]
    obs["configurations"] = obs["configurations"][:n_configs]
    if n_points is not None:
        for cfg in obs["configurations"]:
            for ob in cfg["observations"]:
                ob["image_points"] = ob["image_points"][:n_points]
                ob["target_points"] = ob["target_points"][:n_points]
    return rig["setup"], obs


# every joint type, options, groups, variants: test_readers' valid pair, with the slide's
# offset and sigma left out
RICH_SETUP = copy.deepcopy(READER_SETUP)
RICH_SETUP["name"] = "rich"
for _f in RICH_SETUP["frames"]:
    if _f["name"] == "slide":
        del _f["joint"]["offset"], _f["joint"]["sigma"]
RICH_OBS = copy.deepcopy(READER_OBS)

BASES = {
    "rich": (RICH_SETUP, RICH_OBS),
    "spherical_gantry": _trim_rig("spherical_gantry", 3, 6),
    "stereo_tablet": _trim_rig("stereo_tablet", 2, 6),
}
# the CLI solves whatever stays valid: a small rig that solves in a fraction of a second
CLI_BASE = _trim_rig("stereo_pair", 4, None)


# --------------------------------------------------------------------------- helpers
class Hang(Exception):
    pass


@contextlib.contextmanager
def time_limit(seconds: float = CASE_SECONDS):
    """Raise :class:`Hang` in the main thread if the block runs longer than ``seconds``."""

    def on_alarm(signum, frame):
        raise Hang(f"a generated case ran longer than {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def all_paths(doc, prefix=()):
    """Every key path (tuple of keys and indices) in ``doc``, containers included."""
    out = [prefix]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += all_paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += all_paths(v, prefix + (i,))
    return out


def get(doc, path):
    for k in path:
        doc = doc[k]
    return doc


def parse_key(key: str) -> list:
    """``configurations[0].measured['a b'].R`` -> ``['configurations', 0, 'measured', 'a b', 'R']``."""
    out, i = [], 0
    while i < len(key):
        if key[i] == ".":
            i += 1
            continue
        if key[i] == "[":
            j = i + 1
            if key[j] in "'\"":  # a repr'd string: find the matching quote followed by ]
                q = key[j]
                k = j + 1
                while True:
                    k = key.index(q + "]", k)
                    try:
                        out.append(ast.literal_eval(key[j:k + 1]))
                        break
                    except (SyntaxError, ValueError):
                        k += 1
                i = k + 2
            else:
                k = key.index("]", j)
                tok = key[j:k]
                out.append(int(tok) if re.fullmatch(r"-?\d+", tok) else tok)
                i = k + 1
            continue
        m = re.match(r"[A-Za-z_][A-Za-z0-9_\-]*", key[i:])
        assert m, f"unparsable key path {key!r}"
        out.append(m.group(0))
        i += len(m.group(0))
    return out


def resolves(doc, key: str) -> bool:
    """True when the key path names a place in ``doc`` (parsed leniently)."""
    cur = doc
    for k in parse_key(key):
        if isinstance(cur, dict) and k in cur:
            cur = cur[k]
        elif isinstance(cur, dict) and str(k) in cur:
            cur = cur[str(k)]
        elif isinstance(cur, list) and isinstance(k, int) and 0 <= k < len(cur):
            cur = cur[k]
        else:
            return False
    return True


def lenient_yaml(text: str):
    with contextlib.suppress(Exception):
        return yaml.safe_load(text)
    return None


def lenient_json(text: str):
    with contextlib.suppress(Exception):
        return json.loads(text)
    return None


def check_message(err: SlrigidError, docs: dict[str, object]) -> None:
    """``err`` names a file we passed, a key path that resolves (or a line), what was expected."""
    msg = str(err)
    assert "Traceback" not in msg
    assert isinstance(err, ConfigError), f"{type(err).__name__}: {msg}"
    assert err.file in docs, f"the message names {err.file!r}, not one of {list(docs)}: {msg}"
    assert msg.startswith(f"{err.file}: "), msg
    assert EXPECT.search(err.detail) or LOCATION.search(err.detail), msg
    if err.key:
        doc = docs[err.file]
        if doc is not None:  # the lenient parse of the text worked
            assert resolves(doc, err.key), f"key path {err.key!r} is not in the document: {msg}"
    else:
        assert LOCATION.search(err.detail) or err.detail.startswith("missing required key"), msg


# --------------------------------------------------------------------------- strategies
HUGE_INT = "1" + "0" * 5000  # beyond Python's int-from-string limit (4300 digits)
BIG = "@@HUGE_INT@@"
NAN = "@@NAN@@"
INF = "@@INF@@"

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=False, allow_infinity=False),
    st.sampled_from([0, -1, 1e308, -1e308, 1e-320, 2**64, 10**400, BIG, NAN, INF, 0.5, 7]),
    st.text(max_size=12),
    st.sampled_from(["", " ", "world", "measured", "unknown", "rigid", "revolute", "fixed",
                     "casual", "prismatic", "\u202eevil", "😀" * 3, "a\nb", "x" * 5000,
                     "\x00", "\ud800", "yes", "null", "~", "NaN", ".inf", "1e999",
                     "slrigid-setup/1", "slrigid-observations/1", "Cal3DS2", "radial6"]),
)
values = st.one_of(
    scalars,
    st.lists(scalars, max_size=4),
    st.lists(st.lists(scalars, max_size=4), max_size=3),
    st.dictionaries(st.text(max_size=6), scalars, max_size=3),
    st.sampled_from([[], {}, [[]], [[1.0, 2.0]] * 3, [[1.0, 2.0, 3.0]] * 5, [1, 2, 3, 4],
                     {"R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t": [0, 0, 0]},
                     {"R": [[1, 0, 0], [0, 1, 0], [0, 0, -1]], "t": [0, 0, 0]},
                     {"type": "revolute", "axis": [0, 0, 0], "angle": "measured"},
                     [[0.0, 0.0, 0.0]] * 2000]),
)


def _frame_names(setup) -> list[str]:
    with contextlib.suppress(Exception):
        return [f["name"] for f in setup["frames"]]
    return []


@st.composite
def structural(draw, which: str):
    """A base pair of documents with one structural mutation in ``which`` ('setup'/'obs')."""
    base = draw(st.sampled_from(sorted(BASES)))
    setup, obs = copy.deepcopy(BASES[base][0]), copy.deepcopy(BASES[base][1])
    doc = setup if which == "setup" else obs
    op = draw(st.sampled_from(["replace", "replace", "replace", "delete", "duplicate",
                               "rename", "reparent", "extra_key"]))
    paths = [p for p in all_paths(doc) if p]
    if op == "reparent" and which == "setup":
        names = _frame_names(setup)
        i = draw(st.integers(0, len(names) - 1))
        setup["frames"][i]["parent"] = draw(st.sampled_from(names + ["world", "nowhere", None]))
        return base, op, setup, obs
    if op == "rename":  # a reference or name that no longer matches
        named = [p for p in paths if p[-1] in ("name", "parent", "frame", "camera", "target", "id")]
        path = draw(st.sampled_from(named))
        get(doc, path[:-1])[path[-1]] = draw(st.sampled_from(["ghost", "world", "Cam1", "ca\u0301m"]))
        return base, op, setup, obs
    if op == "extra_key":
        maps = [p for p in all_paths(doc) if isinstance(get(doc, p), dict)]
        path = draw(st.sampled_from(maps))
        get(doc, path)[draw(st.sampled_from(["extra", "Format", "name ", "R", "<<", "pose"]))] = 1
        return base, op, setup, obs
    path = draw(st.sampled_from(paths))
    parent, key = get(doc, path[:-1]), path[-1]
    if op == "delete":
        del parent[key]
    elif op == "duplicate" and isinstance(parent, list):
        parent.insert(key, copy.deepcopy(parent[key]))
    else:
        parent[key] = draw(values)
    return base, op, setup, obs


def _subst(text: str) -> str:
    for mark, lit in ((BIG, HUGE_INT), (NAN, "NaN"), (INF, "-Infinity")):
        text = text.replace(json.dumps(mark), lit)
    return text


def yaml_text(doc) -> str:
    text = yaml.safe_dump(doc, sort_keys=False, allow_unicode=True)
    for mark, lit in ((BIG, HUGE_INT), (NAN, ".nan"), (INF, "-.inf")):
        text = text.replace(mark, lit).replace(f"'{lit}'", lit)
    return text


def json_text(doc) -> str:
    return _subst(json.dumps(doc, ensure_ascii=False))


def write(path: Path, text: str) -> None:
    path.write_bytes(text.encode("utf-8", "surrogatepass"))


BOMB = ("format: slrigid-setup/1\n"
        "a: &a [x, x, x, x, x, x, x, x, x]\n" +
        "".join(f"{chr(98 + i)}: &{chr(98 + i)} [*{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, "
                f"*{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}]\n"
                for i in range(9)))


@st.composite
def textual(draw, which: str):
    """The text of a valid document with one text-level corruption."""
    base = draw(st.sampled_from(sorted(BASES)))
    setup, obs = BASES[base]
    text = yaml_text(setup) if which == "setup" else json_text(obs)
    op = draw(st.sampled_from(["truncate", "insert", "flip", "dupline", "dupkey", "anchor",
                               "bomb", "merge", "tag", "bom", "crlf", "empty"]))
    pos = draw(st.integers(0, len(text)))
    if op == "truncate":
        text = text[:pos]
    elif op == "insert":
        text = text[:pos] + draw(st.sampled_from(["{", "]", ",", ":", "\"", "'", "\t", "\\",
                                                  "\udcff", "- ", "&x ", "*x", "\x00", "\x85"])) + text[pos:]
    elif op == "flip":  # one byte replaced (may give invalid UTF-8)
        return base, op, (setup, obs), text.encode("utf-8")[:pos] + bytes([draw(st.integers(0, 255))]) \
            + text.encode("utf-8")[pos + 1:]
    elif op == "dupline":
        lines = text.splitlines(keepends=True)
        i = draw(st.integers(0, len(lines) - 1))
        text = "".join(lines[: i + 1] + [lines[i]] + lines[i + 1:])
    elif op == "dupkey":
        if which == "setup":
            text = text + draw(st.sampled_from(["name: again\n", "frames: []\n", "format: x\n"]))
        else:
            i = text.find("{", 1 + draw(st.integers(0, max(0, len(text) - 2))))
            i = text.find("{") if i < 0 else i
            j = text.find('"', i)
            k = text.find('"', j + 1)
            text = text[: i + 1] + text[j:k + 1] + ": 1, " + text[i + 1:]
    elif op == "anchor":
        if which == "setup":
            text = text.replace("frames:", "frames: &f", 1) + "extra: *f\n"
        else:
            text = text.replace('"cameras":', '"cameras": &c', 1)
    elif op == "bomb":
        text = BOMB if which == "setup" else "[" * 100000 + "]" * 100000
    elif op == "merge":
        text = text + "base: {a: 1}\nother:\n  <<: {a: 2}\n"
    elif op == "tag":
        text = text.replace("name:", draw(st.sampled_from(
            ["name: !!python/object/apply:os.system ['true']", "name: !!binary aGk=",
             "name: 2024-02-31", "name: !!timestamp 2024-13-01", "name: !!set {a, b}",
             "name: !!float x", "name: !!int 0x", f"name: {HUGE_INT}", "name: !custom x"])), 1)
    elif op == "bom":
        text = "\ufeff\ufeff" + text
    elif op == "crlf":
        text = text.replace("\n", "\r\n").replace(": ", ":\t", 1)
    elif op == "empty":
        text = draw(st.sampled_from(["", " ", "\n", "null", "[]", "0", "---\n---\n", "{}", "\"x\""]))
    return base, op, (setup, obs), text


def _tmp() -> Path:
    return Path(tempfile.mkdtemp(prefix="slrigid-fuzz-"))


def _count(kind: str, outcome: str = "generated") -> None:
    COUNTS[(kind, outcome)] = COUNTS.get((kind, outcome), 0) + 1


SETTINGS = dict(derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.filter_too_much,
                                       HealthCheck.function_scoped_fixture])


def _load_pair(kind: str, s_path: Path, o_path: Path, docs: dict) -> None:
    _count(kind)
    try:
        with time_limit():
            setup = load_setup(s_path)
            load_observations(o_path, setup)
    except SlrigidError as err:
        check_message(err, docs)
        _count(kind, "refused")
    else:
        _count(kind, "accepted")


# --------------------------------------------------------------------------- reader tests
@settings(max_examples=160, **SETTINGS)
@given(structural("setup"))
def test_fuzz_setup_structure(case):
    base, op, setup, obs = case
    tmp = _tmp()
    s, o = tmp / "setup.yaml", tmp / "observations.json"
    write(s, yaml_text(setup))
    write(o, json_text(obs))
    _load_pair("setup", s, o, {str(s): lenient_yaml(s.read_text("utf-8", "replace")),
                      str(o): lenient_json(o.read_text("utf-8", "replace"))})


@settings(max_examples=160, **SETTINGS)
@given(structural("obs"))
def test_fuzz_observations_structure(case):
    base, op, setup, obs = case
    tmp = _tmp()
    s, o = tmp / "setup.yaml", tmp / "observations.json"
    write(s, yaml_text(setup))
    write(o, json_text(obs))
    _load_pair("observations", s, o, {str(s): setup,
                                      str(o): lenient_json(o.read_text("utf-8", "replace"))})


@settings(max_examples=100, **SETTINGS)
@given(textual("setup"))
def test_fuzz_setup_text(case):
    base, op, (setup, obs), text = case
    tmp = _tmp()
    s, o = tmp / "setup.yaml", tmp / "observations.json"
    s.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8", "surrogatepass"))
    write(o, json_text(obs))
    raw = s.read_bytes().decode("utf-8", "replace")
    _load_pair("setup text", s, o, {str(s): lenient_yaml(raw), str(o): obs})


@settings(max_examples=100, **SETTINGS)
@given(textual("obs"))
def test_fuzz_observations_text(case):
    base, op, (setup, obs), text = case
    tmp = _tmp()
    s, o = tmp / "setup.yaml", tmp / "observations.json"
    write(s, yaml_text(setup))
    o.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8", "surrogatepass"))
    raw = o.read_bytes().decode("utf-8", "replace")
    _load_pair("observations text", s, o, {str(s): setup, str(o): lenient_json(raw)})


# --------------------------------------------------------------------------- CLI
def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    with time_limit(3 * CASE_SECONDS):
        code = main(argv)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def check_cli(code: int, err: str, out_dir: Path, file_names: tuple[str, ...]) -> None:
    assert code in (0, 1, 2), (code, err)
    assert "Traceback" not in err, err
    cal = out_dir / "calibration.json"
    if code == 0:
        assert json.loads(cal.read_text())["format"] == "slrigid-calibration/1"
        return
    assert not cal.exists(), "a failed run left a calibration.json"
    assert len(err.strip().splitlines()) == 1, err
    if code == 2:
        assert err.startswith("slrigid: error: "), err
        assert any(name in err for name in file_names), err
        assert EXPECT.search(err) or LOCATION.search(err), err
    else:
        assert err.startswith("slrigid: solve failed: "), err


@st.composite
def cli_case(draw):
    setup, obs = copy.deepcopy(CLI_BASE[0]), copy.deepcopy(CLI_BASE[1])
    which = draw(st.sampled_from(["setup", "obs"]))
    doc = setup if which == "setup" else obs
    # mutate away from the bulky point lists most of the time
    paths = [p for p in all_paths(doc) if p and not (len(p) > 5 and p[4] in ("image_points",
                                                                             "target_points")
                                                      and p[5] > 1)]
    path = draw(st.sampled_from(paths))
    parent, key = get(doc, path[:-1]), path[-1]
    if draw(st.booleans()):
        del parent[key]
    else:
        parent[key] = draw(values)
    return which, setup, obs


@settings(max_examples=90, **SETTINGS)
@given(case=cli_case())
def test_fuzz_cli_files(case, capsys):
    which, setup, obs = case
    tmp = _tmp()
    s, o = tmp / "setup.yaml", tmp / "observations.json"
    write(s, yaml_text(setup))
    write(o, json_text(obs))
    code, _, err = run_cli(["calibrate", str(s), str(o), "-o", str(tmp / "out")], capsys)
    check_cli(code, err, tmp / "out", (str(s), str(o)))
    _count("cli files")
    _count("cli files", {0: "accepted", 1: "solve failed", 2: "refused"}[code])


DATA = Path(__file__).resolve().parents[1] / "data" / "stereo_pair"
OPTIONS = {
    "--variant": ["perpendicular", "base", "nope", "", "\u00e9"],
    "--max-iterations": ["0", "-1", "abc", "1e9", "2", "99999999999999999999999"],
    "--init": ["auto", "hints", "corners", "zhang", ""],
    "--seed": ["0", "-1", "1.5", "x", "4294967296"],
    "--noise": ["0", "-0.1", "nan", "inf", "0.2", "1e400"],
    "--force": None,
    "--help": None,
    "--bogus": None,
}


@st.composite
def argv_case(draw):
    """A command line drawn from the commands, files, outputs and options (bad ones too)."""
    tmp = _tmp()
    (tmp / "file").write_text("x")
    (tmp / "dir").mkdir()
    command = draw(st.sampled_from(["calibrate", "synth", "bogus", "", "-h"]))
    argv = [command] if command else []
    files = [str(DATA / "setup.yaml"), str(DATA / "observations.json"), str(tmp / "missing.yaml"),
             str(tmp / "dir"), "/dev/null", str(tmp / "a\x00b"), str(tmp / "\U0001f600.json"),
             str(tmp / "file")]
    if command == "calibrate":
        n = draw(st.sampled_from([0, 1, 2, 2, 2, 2, 3]))
        if n >= 1:
            argv.append(draw(st.one_of(st.just(files[0]), st.sampled_from(files))))
        if n >= 2:
            argv.append(draw(st.one_of(st.just(files[1]), st.sampled_from(files))))
        if n == 3:
            argv.append(draw(st.sampled_from(files)))
    elif command == "synth":
        argv.append(draw(st.sampled_from(["stereo_pair", "facing_devices", "nope", "", "\x00"])))
    if draw(st.integers(0, 4)):  # usually an output folder
        argv += ["-o", draw(st.sampled_from([str(tmp / "out"), str(tmp / "out"), str(tmp / "file"),
                                             "/dev/null/x", str(tmp / "o\x00"),
                                             str(tmp / "dir"), str(tmp / "deep" / "er")]))]
    for opt in draw(st.lists(st.sampled_from(sorted(OPTIONS)), max_size=3)):
        argv.append(opt)
        if OPTIONS[opt] is not None:
            argv.append(draw(st.sampled_from(OPTIONS[opt])))
    return tmp, draw(st.permutations(argv)) if draw(st.integers(0, 5)) == 0 else argv


@settings(max_examples=90, **SETTINGS)
@given(case=argv_case())
def test_fuzz_cli_arguments(case, capsys):
    tmp, argv = case
    code, _, err = run_cli(argv, capsys)
    _count("cli arguments")
    _count("cli arguments", f"exit {code}")
    assert code in (0, 1, 2), (argv, code, err)
    assert "Traceback" not in err, err
    if code == 2 and err.startswith("slrigid: error: "):
        assert len(err.strip().splitlines()) == 1, err
        assert EXPECT.search(err) or LOCATION.search(err), err


def test_fuzz_billion_laughs_is_fast(tmp_path):
    """The alias bomb is refused at its first anchor, long before any expansion."""
    s = tmp_path / "setup.yaml"
    s.write_text(BOMB)
    t = time.perf_counter()
    with pytest.raises(ConfigError, match="anchors are not allowed") as info:
        load_setup(s)
    assert time.perf_counter() - t < 1.0
    assert info.value.key == "a"


def test_fuzz_huge_numbers_named(tmp_path):
    """Integers beyond Python's digit limit and out-of-range floats name their key."""
    setup, obs = BASES["rich"]
    s, o = tmp_path / "setup.yaml", tmp_path / "observations.json"
    write(s, yaml_text(setup))
    bad = copy.deepcopy(obs)
    bad["configurations"][0]["observations"][0]["image_points"][1][0] = BIG
    write(o, json_text(bad))
    with pytest.raises(ConfigError) as info:
        load_observations(o, load_setup(s))
    assert info.value.key == "configurations[0].observations[0].image_points[1][0]", str(info.value)
    bad_setup = copy.deepcopy(setup)
    bad_setup["frames"][0]["joint"]["offset"] = BIG
    write(s, yaml_text(bad_setup))
    with pytest.raises(ConfigError) as info:
        load_setup(s)
    assert info.value.key == "frames[0].joint.offset", str(info.value)


def test_fuzz_count():
    """The default run refused at least 500 generated bad inputs (runs after the fuzz tests)."""
    kinds = {k for k, _ in COUNTS}
    if len(kinds) < 6:
        pytest.skip("run with the other fuzz tests to count them")
    refused = sum(n for (_, outcome), n in COUNTS.items() if outcome in ("refused", "exit 2"))
    print("fuzz counts:", {f"{k}: {o}": n for (k, o), n in sorted(COUNTS.items())})
    assert refused >= 500, COUNTS


def test_fuzz_base_documents_are_valid(tmp_path):
    """The unmutated bases load (so refusals above come from the mutations)."""
    for setup, obs in list(BASES.values()) + [CLI_BASE]:
        s, o = tmp_path / "setup.yaml", tmp_path / "observations.json"
        write(s, yaml_text(setup))
        write(o, json_text(obs))
        load_observations(o, load_setup(s))

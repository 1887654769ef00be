"""Behaviour-regression harness: does another build of slrigid give the same results?

It drives the ``slrigid`` command line of a given install as a subprocess and never imports
slrigid, so it works across module reorganisations. ``run`` writes one folder per case;
``compare`` checks two such runs against each other.

Usage (from the repository root)::

    python -m bench.regress list [--loocv]
    python -m bench.regress run --slrigid /work/venv_old/bin/slrigid --out /tmp/regress/old --loocv
    python -m bench.regress run --slrigid /work/venv/bin/slrigid --out /tmp/regress/new --loocv
    python -m bench.regress compare /tmp/regress/old /tmp/regress/new

``run`` options: ``--only PAT ...`` (a glob, or a plain substring, of case names: ``ladybug``,
``calibrate.synth.*``), ``--loocv`` (add the LOOCV cases), ``--jobs N`` (cases in parallel,
default 1), ``--timeout S`` (per case, default 3600). Each case runs with
``OPENBLAS_NUM_THREADS=OMP_NUM_THREADS=MKL_NUM_THREADS=1`` (unless already set) in its own
output folder as the working directory. ``OUT/<case>/run.json`` records the command, exit
code, stdout, stderr and wall seconds; ``OUT/meta.json`` the executable and the environment.
``compare`` takes ``--only`` too, ``--ignore GLOB`` (dotted key paths to skip, e.g.
``inputs.options.*``) and ``--details N`` (failing entries listed per case, default 8).

Cases (``python -m bench.regress list``):

- ``calibrate.caliber.<name>.<variant>``: the five shared Caliber datasets
  (``../shared/datasets/caliber/*/{setup.yaml,observations.json}``, read in place), in the base
  model and in every variant named under ``variants:`` in their setup.yaml.
- ``calibrate.synth.<name>.<variant>``: the seven synthetic rigs in ``data/*/``, likewise.
- ``calibrate.error.stereo_pair.*``: three deliberate failures (an unknown variant, another
  rig's observations, ``--max-iterations 2``; exit 2, 2 and 1 with the old code), so that the
  exit-code rule below is exercised.
- ``loocv.<source>.<name>.<variant>`` (with ``--loocv``): ``slrigid loocv --quiet`` (exact
  method, warm start, one job) on every dataset and variant above; 4-45 s each with the old
  code (calibrate 1-4 s). All 37 cases took 4.3 minutes on the 2 idle cores with
  ``--jobs 1`` (6-8 minutes under load).

The harness itself needs only numpy and pyyaml (any Python with them, e.g. either venv).

What ``compare`` checks, per case:

- Exit code: a nonzero exit of the old code must be matched by the same code and the same
  first line of stderr (nothing else is compared then); a zero exit by a zero exit.
- Keys whose name contains ``seconds`` and the ``timing`` blocks are ignored (the solver's
  timings are all ``seconds*``). Every other key must exist in both; lists must have the same
  length.
- ``resid``: residual statistics (``residuals``, ``per_observation``, ``uncertainty.ssr_px2``,
  ``solver.initial_error``/``final_error``, loocv's ``full_solve.residuals``): 1e-9 relative.
- ``est``: every estimate within 0.001 of its own sigma, ``|new - old| <= 1e-3 * sigma_old``,
  and exactly equal where sigma is 0. Intrinsics against ``uncertainty.cameras.<c>.sigma``;
  poses (``frames.<f>.pose``, ``frames.<f>.poses.<cfg>``, ``uncertainty.relative.<a>.<b>.pose``)
  as the rotation difference ``Log(R_new R_old^T)`` in degrees about the parent's axes against
  ``sigma_rotation_deg`` and ``t_new - t_old`` against ``sigma_translation`` (the convention of
  docs/uncertainty.md: ``Exp(dtheta) R`` and ``t + dt`` in the parent frame; a rotation
  component with sigma 0 must agree to 1e-12 deg, the round-off of the Log); joint values
  against ``sigma_values_deg``/``sigma_values_length``; gains against ``sigma_scale``;
  ``distance`` against ``sigma_distance``. Shown as the worst ``|delta| / sigma``.
- ``est~``: estimates without a sigma to match (a camera without observations, an
  uncertainty block with an ``error``, the projection-uncertainty ``distance``): 1e-9
  relative; ``compare`` lists them (by path pattern) under "no sigma".
- ``sigma``: every sigma in the ``uncertainty`` block (keys containing ``sigma``): 1e-6
  relative. Covariance entries are compared as ``|delta C_ij| / sqrt(C_ii C_jj)`` (old
  values), 1e-6, so near-zero off-diagonal entries are judged on the scale of their row.
- ``pooled``: loocv.json ``pooled``: 1e-6 relative.
- ``folds``: loocv.json ``folds`` and ``worst`` numbers, 1e-6 relative; a fold's
  ``residuals_px`` on the scale of its ``stats.rms_px_per_coordinate``.
- ``other``: everything else: strings, booleans, integers (iteration counts, ...) and key
  sets exactly, other floats (``solver.lambda``) to 1e-9 relative. Shown as the number of
  mismatches. This includes ``inputs`` (paths, sha256 of the inputs, the SolveOptions
  fields): a new option field shows here; ``--ignore 'inputs.options.*'`` if that is intended.

"relative" is ``|a - b| / max(|a|, |b|)`` (0 when both are 0). The table shows the worst
figure per category and PASS/FAIL; failing entries follow it. Exit 1 on any failure.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
DATASETS = ROOT.parent / "shared" / "datasets" / "caliber"
SYNTH = ROOT / "data"
THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

# tolerances of the acceptance criteria
TOL = {
    "resid": 1e-9,   # relative
    "est": 1e-3,     # |delta| / sigma
    "est~": 1e-9,    # relative, estimates without a sigma
    "sigma": 1e-6,   # relative
    "pooled": 1e-6,  # relative
    "folds": 1e-6,   # relative
    "other": 1e-9,   # relative, non-integer numbers only
}
ROT_ZERO_DEG = 1e-12  # a rotation component whose sigma is 0: round-off of Log(R R^T)
CATEGORIES = ("resid", "est", "est~", "sigma", "pooled", "folds", "other")
OUTPUT_FILE = {"calibrate": "calibration.json", "loocv": "loocv.json"}


# ------------------------------------------------------------------------------------ cases
@dataclass
class Case:
    command: str  # calibrate | loocv
    source: str  # caliber | synth | error
    rig: str
    variant: str  # "base" or a name from setup.yaml's variants
    folder: Path  # holds setup.yaml and observations.json
    observations: Path | None = None  # instead of folder/observations.json
    extra: tuple = ()  # further options
    label: str | None = None  # the last part of the name instead of the variant

    @property
    def name(self) -> str:
        return f"{self.command}.{self.source}.{self.rig}.{self.label or self.variant}"

    def argv(self, exe: str, out: Path) -> list[str]:
        obs = self.observations or self.folder / "observations.json"
        a = [exe, self.command, str(self.folder / "setup.yaml"), str(obs), "-o", str(out)]
        if self.variant != "base":
            a += ["--variant", self.variant]
        if self.command == "loocv":
            a.append("--quiet")
        return a + list(self.extra)


def error_cases(datasets: Path) -> list[Case]:
    """Deliberate failures (the old code exits 2, 2 and 1), so that the exit-code rule is
    exercised: an unknown variant, another rig's observations, an LM iteration cap too low
    to converge (the solve-failure message, with its restarts)."""
    sp = datasets / "stereo_pair"
    return [Case("calibrate", "error", "stereo_pair", "no_such_variant", sp),
            Case("calibrate", "error", "stereo_pair", "base", sp, label="ladybug_observations",
                 observations=datasets / "ladybug" / "observations.json"),
            Case("calibrate", "error", "stereo_pair", "base", sp, label="max_iterations_2",
                 extra=("--max-iterations", "2"))]


def variants(setup: Path) -> list[str]:
    """``base`` and the names under ``variants:`` of a setup.yaml, in file order."""
    doc = yaml.safe_load(setup.read_text(encoding="utf-8")) or {}
    return ["base", *(doc.get("variants") or {})]


def all_cases(loocv: bool, datasets: Path = DATASETS, synth: Path = SYNTH) -> list[Case]:
    cases = []
    commands = ("calibrate", "loocv") if loocv else ("calibrate",)
    for command in commands:
        for source, root in (("caliber", datasets), ("synth", synth)):
            for setup in sorted(root.glob("*/setup.yaml")):
                for v in variants(setup):
                    cases.append(Case(command, source, setup.parent.name, v, setup.parent))
    return cases + error_cases(datasets)


def select(names: list[str], patterns: list[str] | None) -> list[str]:
    """Names matching any pattern: a glob if it has one of ``*?[``, else a substring."""
    if not patterns:
        return names
    globs = [p if any(c in p for c in "*?[") else f"*{p}*" for p in patterns]
    return [n for n in names if any(fnmatch.fnmatchcase(n, g) for g in globs)]


# -------------------------------------------------------------------------------------- run
def run_case(case: Case, exe: str, out: Path, timeout: float) -> dict:
    folder = out / case.name
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    env = dict(os.environ)
    for k in THREAD_VARS:
        env.setdefault(k, "1")
    argv = case.argv(exe, folder)
    t0 = time.perf_counter()
    try:
        p = subprocess.run(argv, cwd=folder, env=env, capture_output=True, text=True,
                           timeout=timeout, stdin=subprocess.DEVNULL)
        rc, stdout, stderr, timed_out = p.returncode, p.stdout, p.stderr, False
    except subprocess.TimeoutExpired as e:
        def text(b):
            return b.decode(errors="replace") if isinstance(b, bytes) else (b or "")
        rc, stdout, stderr, timed_out = None, text(e.stdout), text(e.stderr), True
    rec = {"case": case.name, "command": case.command, "source": case.source, "rig": case.rig,
           "variant": case.variant, "argv": argv, "returncode": rc, "timed_out": timed_out,
           "seconds": time.perf_counter() - t0, "stdout": stdout, "stderr": stderr,
           "output": OUTPUT_FILE[case.command]}
    (folder / "run.json").write_text(json.dumps(rec, indent=1) + "\n", encoding="utf-8")
    return rec


def cmd_run(args) -> int:
    exe = shutil.which(args.slrigid) or args.slrigid
    if not os.access(exe, os.X_OK):
        print(f"regress: {args.slrigid}: not an executable", file=sys.stderr)
        return 2
    exe = os.path.abspath(exe)
    cases = {c.name: c for c in all_cases(args.loocv, Path(args.datasets), Path(args.synth))}
    names = select(list(cases), args.only)
    if not names:
        print("regress: no case matches --only", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    print(f"{len(names)} cases with {exe} -> {out}", flush=True)

    def one(name):
        rec = run_case(cases[name], exe, out, args.timeout)
        rc = "TIMEOUT" if rec["timed_out"] else rec["returncode"]
        first = (rec["stderr"].strip().splitlines() or [""])[0] if rc != 0 else ""
        print(f"  {name:<58} exit {rc!s:>7} {rec['seconds']:8.1f} s  {first[:80]}", flush=True)
        return rec

    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        recs = list(pool.map(one, names))
    total = time.perf_counter() - t0
    meta = {"slrigid": exe, "interpreter": _shebang(exe), "argv": sys.argv, "jobs": args.jobs,
            "env": {k: os.environ.get(k, "1") for k in THREAD_VARS},
            "started": time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(time.time() - total)),
            "total_seconds": total, "cases": names,
            "failed": [r["case"] for r in recs if r["returncode"] != 0]}
    (out / "meta.json").write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")
    print(f"done in {total:.1f} s; nonzero exits: {len(meta['failed'])}")
    return 0


def _shebang(exe: str) -> str | None:
    try:
        with open(exe, "rb") as fh:
            line = fh.readline().decode(errors="replace").strip()
        return line[2:] if line.startswith("#!") else None
    except OSError:
        return None


# ---------------------------------------------------------------------------------- compare
@dataclass
class Finding:
    category: str
    path: str
    metric: float  # relative difference, |delta|/sigma, or inf for a mismatch
    ok: bool
    text: str


@dataclass
class CaseResult:
    name: str
    exit: str = ""
    findings: list[Finding] = field(default_factory=list)
    no_sigma: list[str] = field(default_factory=list)
    fatal: str | None = None  # a failure that stopped the comparison (exit code, no file)

    def add(self, category, path, metric, tol=None, text=""):
        tol = TOL[category] if tol is None else tol
        ok = bool(metric <= tol)
        self.findings.append(Finding(category, path, metric, ok, text))

    def mismatch(self, path, text):
        self.findings.append(Finding("other", path, math.inf, False, text))

    @property
    def ok(self) -> bool:
        return self.fatal is None and all(f.ok for f in self.findings)

    def worst(self, category) -> Finding | None:
        fs = [f for f in self.findings if f.category == category]
        return max(fs, key=lambda f: f.metric) if fs else None


def rel(a: float, b: float) -> float:
    a, b = float(a), float(b)
    if a == b:
        return 0.0
    return abs(a - b) / max(abs(a), abs(b))


def is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def ignored_key(key: str) -> bool:
    return "seconds" in key or key == "timing"


def dotted(path: tuple) -> str:
    s = ""
    for p in path:
        s += f"[{p}]" if isinstance(p, int) else (f".{p}" if s else str(p))
    return s


def flatten(obj, path=(), ignore=()) -> dict:
    """Leaves by path tuple (timing keys and ``ignore`` globs left out); an empty dict or
    list is a leaf of its own so that a missing or extra entry shows."""
    out: dict = {}
    if ignore and any(fnmatch.fnmatchcase(dotted(path), g) for g in ignore):
        return out
    if isinstance(obj, dict):
        if not obj:
            out[path] = {}
        for k, v in obj.items():
            if not ignored_key(str(k)):
                out.update(flatten(v, path + (k,), ignore))
    elif isinstance(obj, list):
        if not obj:
            out[path] = []
        for i, v in enumerate(obj):
            out.update(flatten(v, path + (i,), ignore))
    else:
        out[path] = obj
    return out


def get(obj, path):
    for p in path:
        try:
            obj = obj[p]
        except (KeyError, IndexError, TypeError):
            return None
    return obj


def rotation_delta_deg(R_old, R_new) -> np.ndarray:
    """``dtheta`` with ``R_new = Exp(dtheta) R_old`` (parent axes), in degrees."""
    Ro, Rn = np.asarray(R_old, float), np.asarray(R_new, float)
    if np.array_equal(Ro, Rn):
        return np.zeros(3)
    D = Rn @ Ro.T
    w = 0.5 * np.array([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]])
    s = np.linalg.norm(w)
    if s == 0:
        return np.zeros(3)
    theta = math.atan2(s, 0.5 * (np.trace(D) - 1.0))
    return np.degrees(theta * w / s)


# -- estimates and their sigmas ----------------------------------------------------------
def estimate_pairs(cal: dict):
    """``(kind, estimate path, sigma path or None)`` for every estimate of calibration.json.
    kind: ``scalar`` (a number) or ``pose`` (a dict with R and t; sigma path is the dict with
    ``sigma_rotation_deg`` and ``sigma_translation``)."""
    unc = cal.get("uncertainty") or {}
    ok = "error" not in unc
    ucams, uframes = unc.get("cameras") or {}, unc.get("frames") or {}

    def sig(path):
        return path if ok and get(cal, path) is not None else None

    for c, cam in (cal.get("cameras") or {}).items():
        for k in cam.get("intrinsics") or {}:
            yield "scalar", ("cameras", c, "intrinsics", k), sig(("uncertainty", "cameras", c,
                                                                   "sigma", k))
    for f, fr in (cal.get("frames") or {}).items():
        u = ("uncertainty", "frames", f)
        if "pose" in fr:
            yield "pose", ("frames", f, "pose"), sig(u) if f in uframes else None
        for cfg in fr.get("poses") or {}:
            yield "pose", ("frames", f, "poses", cfg), sig(u + ("poses", cfg))
        for unit in ("deg", "length"):
            for cfg in fr.get(f"values_{unit}") or {}:
                yield "scalar", ("frames", f, f"values_{unit}", cfg), sig(
                    u + (f"sigma_values_{unit}", cfg))
        if "scale" in fr:
            yield "scalar", ("frames", f, "scale"), sig(u + ("sigma_scale",))
    for a, bs in (unc.get("relative") or {}).items():
        for b, d in bs.items():
            base = ("uncertainty", "relative", a, b)
            if "pose" in d:
                yield "pose", base + ("pose",), base
            if "distance" in d:
                yield "scalar", base + ("distance",), base + ("sigma_distance",)
    for c, e in ucams.items():
        for label, pr in (e.get("projection_uncertainty") or {}).items():
            if is_number(pr.get("distance")):
                yield "scalar", ("uncertainty", "cameras", c, "projection_uncertainty", label,
                                 "distance"), None


def check_estimates(res: CaseResult, old: dict, new: dict, leaves: set) -> set:
    """Add the ``est``/``est~`` findings; return the leaf paths they covered."""
    covered = set()
    for kind, path, spath in estimate_pairs(old):
        a, b = get(old, path), get(new, path)
        if b is None:
            continue  # reported as a missing key by the generic walk
        p = dotted(path)
        if kind == "scalar":
            if (path not in leaves or not is_number(a) or not is_number(b)):
                continue
            covered.add(path)
            sv = get(old, spath) if spath else None
            if not is_number(sv):
                res.no_sigma.append(p)
                res.add("est~", p, rel(a, b), text=f"old {a!r} new {b!r} (no sigma)")
            else:
                s = float(sv)  # type: ignore[arg-type]
                d = abs(float(b) - float(a))
                m = (0.0 if d == 0 else math.inf) if s == 0 else d / s
                res.add("est", p, m, text=f"old {a!r} new {b!r} sigma {s!r}")
            continue
        try:
            Ro, to = np.asarray(a["R"], float), np.asarray(a["t"], float)
            Rn, tn = np.asarray(b["R"], float), np.asarray(b["t"], float)
            assert Ro.shape == Rn.shape == (3, 3) and to.shape == tn.shape == (3,)
        except (KeyError, TypeError, ValueError, AssertionError):
            continue  # malformed: left to the generic walk
        covered |= {path + ("R", i, j) for i in range(3) for j in range(3)}
        covered |= {path + ("t", i) for i in range(3)}
        sd = get(old, spath) if spath else None
        sr = None if sd is None else sd.get("sigma_rotation_deg")
        st = None if sd is None else sd.get("sigma_translation")
        if not (isinstance(sr, list) and isinstance(st, list) and len(sr) == len(st) == 3):
            res.no_sigma.append(p)
            for i in range(3):
                for j in range(3):
                    res.add("est~", f"{p}.R[{i}][{j}]", rel(Ro[i, j], Rn[i, j]),
                            text=f"old {Ro[i, j]!r} new {Rn[i, j]!r} (no sigma)")
                res.add("est~", f"{p}.t[{i}]", rel(to[i], tn[i]),
                        text=f"old {to[i]!r} new {tn[i]!r} (no sigma)")
            continue
        dth = rotation_delta_deg(Ro, Rn)
        for i, axis in enumerate("xyz"):
            s = float(sr[i])
            d = abs(dth[i])
            m = (0.0 if d <= ROT_ZERO_DEG else math.inf) if s == 0 else d / s
            res.add("est", f"{p}.rotation_{axis}", m,
                    text=f"dtheta {dth[i]:.3g} deg, sigma {s:.3g} deg")
            s = float(st[i])
            d = abs(tn[i] - to[i])
            m = (0.0 if d == 0 else math.inf) if s == 0 else d / s
            res.add("est", f"{p}.t[{i}]", m, text=f"old {to[i]!r} new {tn[i]!r} sigma {s:.3g}")
    return covered


# -- the generic walk ----------------------------------------------------------------------
def category(kind: str, path: tuple) -> str:
    top = path[0] if path else ""
    if kind == "calibrate":
        if top in ("residuals", "per_observation"):
            return "resid"
        if path in (("uncertainty", "ssr_px2"), ("solver", "initial_error"),
                    ("solver", "final_error")):
            return "resid"
        if top == "uncertainty" and any(isinstance(p, str) and ("sigma" in p
                                                                or p == "covariance")
                                        for p in path[1:]):
            return "sigma"
        return "other"
    if path[:2] == ("full_solve", "residuals") or path in (
            ("full_solve", "solver", "initial_error"), ("full_solve", "solver", "final_error")):
        return "resid"
    if top == "pooled":
        return "pooled"
    if top in ("folds", "worst"):
        return "folds"
    return "other"


def compare_json(res: CaseResult, kind: str, old: dict, new: dict, ignore: list[str]):
    fo, fn = flatten(old, ignore=ignore), flatten(new, ignore=ignore)
    for p in sorted(set(fo) - set(fn), key=dotted):
        res.mismatch(dotted(p), "missing in new" if fo[p] not in ({}, []) else
                     "empty in old, not empty in new")
    for p in sorted(set(fn) - set(fo), key=dotted):
        res.mismatch(dotted(p), "extra in new" if fn[p] not in ({}, []) else
                     "empty in new, not empty in old")
    common = set(fo) & set(fn)
    covered = check_estimates(res, old, new, common) if kind == "calibrate" else set()
    for path in sorted(common - covered, key=dotted):
        a, b = fo[path], fn[path]
        p = dotted(path)
        if not (is_number(a) and is_number(b)):
            if a != b or type(a) is not type(b):
                res.mismatch(p, f"old {a!r} new {b!r}")
            continue
        cat = category(kind, path)
        if cat == "sigma" and "covariance" in path:
            i = path.index("covariance")
            r, c = path[i + 1], path[i + 2]
            cov = get(old, path[:i + 1])
            scale = math.sqrt(max(cov[r][r], 0.0) * max(cov[c][c], 0.0))
            d = abs(float(b) - float(a))
            res.add(cat, p, (0.0 if d == 0 else math.inf) if scale == 0 else d / scale,
                    text=f"old {a!r} new {b!r} (on the scale sqrt(C_ii C_jj) {scale:.3g})")
        elif cat == "folds" and "residuals_px" in path:
            i = path.index("residuals_px")
            scale = get(old, path[:i] + ("stats", "rms_px_per_coordinate"))
            d = abs(float(b) - float(a))
            if is_number(scale) and scale > 0:
                res.add(cat, p, d / scale, text=f"old {a!r} new {b!r} (on the scale of the "
                        f"fold's RMS {scale:.3g})")
            else:
                res.add(cat, p, rel(a, b), text=f"old {a!r} new {b!r}")
        elif cat == "other" and isinstance(a, int) and isinstance(b, int):
            if a != b:
                res.mismatch(p, f"old {a!r} new {b!r}")
        else:
            res.add(cat, p, rel(a, b), text=f"old {a!r} new {b!r}")


def load_run(folder: Path) -> dict | None:
    try:
        return json.loads((folder / "run.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None


def first_line(text: str) -> str:
    lines = (text or "").strip().splitlines()
    return lines[0] if lines else ""


def compare_case(name: str, old_dir: Path, new_dir: Path, ignore: list[str]) -> CaseResult:
    res = CaseResult(name)
    ro, rn = load_run(old_dir / name), load_run(new_dir / name)
    if ro is None or rn is None:
        res.fatal = "no run.json in " + ("old" if ro is None else "new")
        res.exit = "-"
        return res
    co, cn = ro["returncode"], rn["returncode"]
    res.exit = f"{'T' if co is None else co}/{'T' if cn is None else cn}"
    if co is None:
        res.fatal = "old run timed out: no baseline"
        return res
    if cn != co:
        res.fatal = (f"exit code {co} -> {cn}; stderr: {first_line(rn['stderr'])!r}"
                     if cn != 0 else f"exit code {co} -> {cn}")
        return res
    if co != 0:
        a, b = first_line(ro["stderr"]), first_line(rn["stderr"])
        if a != b:
            res.fatal = f"same exit {co}, first stderr line differs: {a!r} -> {b!r}"
        return res
    fname = ro["output"]
    docs = []
    for d, which in ((old_dir, "old"), (new_dir, "new")):
        try:
            docs.append(json.loads((d / name / fname).read_text(encoding="utf-8")))
        except (OSError, json.JSONDecodeError) as e:
            res.fatal = f"{which} {fname}: {type(e).__name__}: {e}"
            return res
    compare_json(res, ro["command"], docs[0], docs[1], ignore)
    return res


def generic(path: str) -> str:
    """A dotted path with its camera, frame and configuration names replaced by ``*``."""
    parts = path.split(".")
    for i, p in enumerate(parts[:-1]):
        if p in ("cameras", "frames", "poses", "relative") or (i and parts[i - 1] == "relative"):
            parts[i + 1] = "*"
        elif p.startswith("values_"):
            parts[i + 1] = "*"
    return ".".join(parts)


def fmt(res: CaseResult, cat: str) -> str:
    fs = [f for f in res.findings if f.category == cat]
    if not fs:
        return "-"
    if cat == "other":
        n_bad = sum(not f.ok for f in fs)
        return "ok" if n_bad == 0 else f"{n_bad} bad"
    w = max(f.metric for f in fs)
    mark = "" if w <= TOL[cat] else "!"
    return ("0" if w == 0 else ("inf" if math.isinf(w) else f"{w:.1e}")) + mark


def cmd_compare(args) -> int:
    old_dir, new_dir = Path(args.old), Path(args.new)
    names_o = {p.name for p in old_dir.iterdir() if (p / "run.json").is_file()}
    names_n = {p.name for p in new_dir.iterdir() if (p / "run.json").is_file()}
    names = select(sorted(names_o | names_n), args.only)
    if not names:
        print("regress: no cases to compare", file=sys.stderr)
        return 2
    results = [compare_case(n, old_dir, new_dir, args.ignore or []) for n in names]
    heads = ["case", "exit", *CATEGORIES, "result"]
    tol_row = ["tolerance", "", *(f"{TOL[c]:g}" if c != "other" else "exact" for c in
                                  CATEGORIES), ""]
    rows = [[r.name, r.exit, *(fmt(r, c) for c in CATEGORIES), "PASS" if r.ok else "FAIL"]
            for r in results]
    widths = [max(len(str(x[i])) for x in [heads, tol_row, *rows]) for i in range(len(heads))]
    line = "  ".join
    print(f"old: {old_dir}\nnew: {new_dir}")
    print("est: worst |delta|/sigma; other columns: worst relative difference "
          "(! = beyond tolerance); other: exact mismatches\n")
    for x in [heads, tol_row]:
        print(line(str(v).ljust(w) for v, w in zip(x, widths, strict=True)))
    print(line("-" * w for w in widths))
    for x in rows:
        print(line(str(v).ljust(w) for v, w in zip(x, widths, strict=True)))
    bad = [r for r in results if not r.ok]
    print(f"\n{len(results) - len(bad)} of {len(results)} cases PASS")
    no_sigma: dict[str, set] = {}
    for r in results:
        for p in r.no_sigma:
            no_sigma.setdefault(generic(p), set()).add(r.name)
    for g, cases in sorted(no_sigma.items()):
        print(f"  no sigma, compared at 1e-9 relative: {g} ({len(cases)} cases)")
    for r in bad:
        print(f"\nFAIL {r.name}")
        if r.fatal:
            print(f"  {r.fatal}")
        fails = sorted((f for f in r.findings if not f.ok), key=lambda f: -f.metric)
        for f in fails[:args.details]:
            print(f"  [{f.category}] {f.path}: {f.text}"
                  + ("" if math.isinf(f.metric) else f" -> {f.metric:.3g}"))
        if len(fails) > args.details:
            print(f"  ... and {len(fails) - args.details} more")
    return 1 if bad else 0


# -------------------------------------------------------------------------------------- cli
def cmd_list(args) -> int:
    cases = all_cases(args.loocv, Path(args.datasets), Path(args.synth))
    for n in select([c.name for c in cases], args.only):
        print(n)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.regress",
                                 description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)

    def add_cases(p):
        p.add_argument("--only", nargs="+", metavar="PAT",
                       help="case names: globs, or substrings when without *?[")
        p.add_argument("--loocv", action="store_true", help="add the loocv cases")
        p.add_argument("--datasets", default=str(DATASETS),
                       help=f"shared Caliber datasets (default {DATASETS})")
        p.add_argument("--synth", default=str(SYNTH), help=f"synthetic rigs (default {SYNTH})")

    r = sub.add_parser("run", help="run every case with one slrigid executable")
    r.add_argument("--slrigid", required=True, help="the slrigid executable of a venv")
    r.add_argument("--out", required=True, help="output folder (one subfolder per case)")
    add_cases(r)
    r.add_argument("--jobs", type=int, default=1, help="cases in parallel (default 1)")
    r.add_argument("--timeout", type=float, default=3600, help="seconds per case (default 3600)")
    r.set_defaults(func=cmd_run)

    c = sub.add_parser("compare", help="compare two run folders; exit 1 on any failure")
    c.add_argument("old")
    c.add_argument("new")
    c.add_argument("--only", nargs="+", metavar="PAT", help="case names (globs or substrings)")
    c.add_argument("--ignore", nargs="+", metavar="GLOB",
                   help="dotted key paths to leave out, e.g. 'inputs.options.*'")
    c.add_argument("--details", type=int, default=8, help="failing entries shown per case")
    c.set_defaults(func=cmd_compare)

    ls = sub.add_parser("list", help="print the case names")
    add_cases(ls)
    ls.set_defaults(func=cmd_list)

    args = ap.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())

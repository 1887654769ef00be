"""cli layer: the ``slrigid`` command line.

Exit codes: 0 success; 1 the solve failed (did not converge, diverged, non-finite);
2 bad input (malformed file, inconsistent setup, undetermined problem, bad option, not
enough memory); 130 interrupted (Ctrl-C while the program starts or a command runs: one
line, no traceback; once the command has finished, a Ctrl-C is ignored and its own code
stands); 141 the reader of the output went away (``slrigid ... | head -1``: no message).
"""

from __future__ import annotations

import os
import signal
import sys


def _interrupted(signum, frame) -> None:  # pragma: no cover - runs in a subprocess
    """SIGINT while the program starts (modules loading): there is nothing to clean up
    yet, so one line and exit 130, without a traceback."""
    try:
        os.write(2, b"slrigid: interrupted\n")
    finally:
        os._exit(130)


def _importing(frame) -> bool:
    """True when ``frame`` (where a signal arrived) runs inside an import."""
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib"):
            return True
        frame = frame.f_back
    return False


def _on_interrupt(signum, frame) -> None:  # pragma: no cover - runs in a subprocess
    """SIGINT while a command runs: ``KeyboardInterrupt`` (caught by :func:`main`, after the
    writers cleaned up), except inside an import (numpy, GTSAM, OpenCV load lazily): an
    exception raised there can surface as an ImportError or an "Exception ignored"
    traceback, and there is nothing to clean up, so one line and exit 130."""
    if _importing(frame):
        _interrupted(signum, frame)
    raise KeyboardInterrupt


def _quiet_interrupts() -> None:
    try:
        signal.signal(signal.SIGINT, _interrupted)
    except ValueError:  # pragma: no cover - not the main thread
        pass


# `python -m slrigid.cli` or the `slrigid` script: quiet from here on (imports included);
# main() raises KeyboardInterrupt while a command runs, so that its writers clean up
if __name__ == "__main__" or os.path.basename(sys.argv[0] if sys.argv else "") in (
        "slrigid", "slrigid.exe"):
    _quiet_interrupts()

import argparse  # noqa: E402
import math  # noqa: E402
from pathlib import Path  # noqa: E402

from .errors import InputError, SlrigidError, SolveError  # noqa: E402
from .io.atomic import check_outputs, json_output, text_output, write_outputs  # noqa: E402
from .io.atomic import write_json_atomic as write_json_atomic  # noqa: E402  (re-exported)
from .model.limits import describe_limit  # noqa: E402


def prepare_outdir(outdir: str, files: list[str], force: bool, inputs=()) -> Path:
    """Check ``-o outdir`` before the work: refuse a non-folder, any of ``files`` there
    unless ``force``, and any that is one of ``inputs``. Creates nothing: the folder is made
    when the outputs are written (``io.atomic.write_outputs``), so a run that fails leaves
    no empty folder, and the final write repeats the no-overwrite check atomically."""
    out = Path(outdir)
    if out.exists() and not out.is_dir():
        raise InputError(f"-o {outdir}: exists and is not a folder")
    existing = [f for f in files if (out / f).exists() or (out / f).is_symlink()]
    if existing and not force:
        raise InputError(
            f"-o {outdir}: already holds {', '.join(existing)}; use --force to overwrite"
        )
    check_outputs([out / f for f in files], True, inputs)
    return out


def cmd_calibrate(args) -> int:
    from .analysis.report import check_sigma, input_record
    from .analysis.uncertainty import calibration_dict
    from .analysis.vce import fit_noise, needs_noise_fit
    from .driver import calibrate
    from .io.readers import load_observations, load_setup

    check_sigma(args.sigma)
    inputs = (args.setup, args.observations)
    out = prepare_outdir(args.output, ["calibration.json"], args.force, inputs)
    setup = load_setup(args.setup)
    obs = load_observations(args.observations, setup)
    from .solve.options import SolveOptions

    opts = SolveOptions(loss=args.loss, reject=args.reject,
                        max_iterations=args.max_iterations, init=args.init)
    if needs_noise_fit(setup.with_variant(args.variant)):  # noisy measured poses, 'estimate'
        fit = fit_noise(setup, obs, args.variant, options=opts, sigma_px=args.sigma)
        result = fit.result
    else:
        result = calibrate(setup, obs, variant=args.variant, options=opts)
    cal = calibration_dict(result, sigma=args.sigma)
    cal["inputs"] = input_record(args)  # what `slrigid report` re-solves
    write_outputs([json_output(out / "calibration.json", cal)], replace=args.force, inputs=inputs)
    print(result.summary())
    print(f"  wrote {out / 'calibration.json'}")
    return 0


def cmd_check(args) -> int:
    from .analysis.check import check
    from .io.readers import load_observations, load_setup

    inputs = (args.setup, args.observations)
    if args.json:  # before the work: --force rule, never over an input file
        check_outputs([args.json], args.force, inputs)
    setup = load_setup(args.setup)
    obs = load_observations(args.observations, setup)
    rep = check(setup, obs, variant=args.variant, init=args.init)
    print("\n".join(rep.lines()))
    if args.json:
        write_outputs([json_output(args.json, rep.to_dict())], replace=args.force, inputs=inputs)
        print(f"  wrote {args.json}")
    if not rep.ok:
        what = "cannot be initialised" if rep.init_error else "is undetermined by the data"
        print(f"slrigid: error: {args.observations}: the problem {what} (see above)", file=sys.stderr)
        return 2
    return 0


def cmd_synth(args) -> int:
    from .sim.synth import write_rig

    robot = {k: v for k, v in (("robot_noise_deg", args.robot_noise_deg),
                               ("robot_noise", args.robot_noise)) if v is not None}
    path = write_rig(
        args.rig, args.output, seed=args.seed, noise_px=args.noise, overwrite=args.force, **robot
    )
    print(f"wrote synthetic rig {args.rig!r} (seed {args.seed}, noise {args.noise} px) to {path}")
    return 0


def _loocv_kwargs(args) -> dict:
    from .solve.options import SolveOptions

    return {"method": args.method, "jobs": args.jobs, "scheduler": args.scheduler,
            "scheduler_timeout": args.scheduler_timeout,
            "from_scratch": args.from_scratch, "progress": False if args.quiet else None,
            "options": SolveOptions(max_iterations=args.max_iterations)}


def cmd_loocv(args) -> int:
    from .analysis.loocv import loocv
    from .io.readers import load_observations, load_setup

    inputs = (args.setup, args.observations)
    out = prepare_outdir(args.output, ["loocv.json"], args.force, inputs)
    setup = load_setup(args.setup)
    obs = load_observations(args.observations, setup)
    result = loocv(setup, obs, args.variant, **_loocv_kwargs(args))
    write_outputs([json_output(out / "loocv.json", result.to_dict())], replace=args.force,
                  inputs=inputs)
    print(result.summary())
    print(f"  wrote {out / 'loocv.json'}")
    return 0


def cmd_compare(args) -> int:
    from .analysis.compare import compare
    from .io.readers import load_observations, load_setup

    files = ["compare.json", "compare.md", "compare.png", "compare_clouds.png"]
    inputs = (args.setup, args.observations)
    out = prepare_outdir(args.output, files, args.force, inputs)
    setup = load_setup(args.setup)
    obs = load_observations(args.observations, setup)
    variants = None if args.variants is None else args.variants.split(",")
    result = compare(setup, obs, variants, z_threshold=args.z, **_loocv_kwargs(args))
    # all or none: a failure (full disk) leaves nothing that would block a rerun
    write_outputs([json_output(out / "compare.json", result.to_dict()),
                   text_output(out / "compare.md", result.summary() + "\n"),
                   result.plot_output(out / "compare.png"),
                   # optimum and LOOCV clouds per variant
                   result.clouds_output(out / "compare_clouds.png")],
                  replace=args.force, inputs=inputs)
    print(result.summary())
    print(f"  wrote {', '.join(str(out / f) for f in files)}")
    return 0


def cmd_consistency(args) -> int:
    from .analysis.consistency import consistency
    from .io.readers import load_observations, load_setup
    from .solve.options import SolveOptions

    inputs = (args.setup, args.observations)
    out = prepare_outdir(args.output, ["consistency.json"], args.force, inputs)
    setup = load_setup(args.setup)
    obs = load_observations(args.observations, setup)
    result = consistency(setup, obs, args.variant, split=args.split, seed=args.seed,
                         options=SolveOptions(max_iterations=args.max_iterations))
    write_outputs([json_output(out / "consistency.json", result.to_dict())], replace=args.force,
                  inputs=inputs)
    print(result.summary())
    print(f"  wrote {out / 'consistency.json'}")
    return 0


def cmd_report(args) -> int:
    from .analysis.report import run_report

    return run_report(args)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="slrigid",
        description="Calibrate camera rigs described as kinematic trees (GTSAM).",
    )
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("calibrate", help="solve a rig and write OUTDIR/calibration.json")
    c.add_argument("setup", help="setup.yaml (format slrigid-setup/1)")
    c.add_argument("observations", help="observations.json (format slrigid-observations/1)")
    c.add_argument("-o", "--output", required=True, type=_folder, help="output folder")
    c.add_argument("--variant", default=None, help="a rigidity variant named in the setup")
    c.add_argument("--force", action="store_true", help="overwrite an existing calibration.json")
    c.add_argument("--max-iterations", type=_positive_int, default=100,
                   help="LM iteration cap (default 100)")
    c.add_argument("--loss", default=None, metavar="KIND:PX",
                   help="robust loss per corner: huber:K or cauchy:K, threshold K in px "
                        "(append :image for one weight per image); default none (least squares)")
    c.add_argument("--reject", type=float, nargs="?", const=4.0, default=None, metavar="K",
                   help="iterative outlier rejection: drop corners beyond K robust sigmas and "
                        "re-solve until stable (K = 4 when given without a value)")
    c.add_argument("--init", choices=("auto", "hints", "corners"), default="auto",
                   help="initial values from the file's hints, from the corners alone (Zhang + PnP), "
                   "or hints where given and corners elsewhere (auto, the default)")
    c.add_argument("--sigma", type=float, default=None,
                   help="corner noise [px] for the uncertainty block (default: estimated "
                   "from the residuals)")
    c.set_defaults(func=cmd_calibrate)

    k = sub.add_parser("check", help="say what the data determine, what is gauge, and what is "
                       "undetermined, before any solve (exit 2 when something is undetermined)")
    k.add_argument("setup", help="setup.yaml (format slrigid-setup/1)")
    k.add_argument("observations", help="observations.json (format slrigid-observations/1)")
    k.add_argument("--variant", default=None, help="a rigidity variant named in the setup")
    k.add_argument("--init", choices=("auto", "hints", "corners"), default="auto",
                   help="how the initial point of the rank check is found (as for calibrate)")
    k.add_argument("--json", default=None, help="also write the report as JSON to this file")
    k.add_argument("--force", action="store_true", help="overwrite an existing --json file")
    k.set_defaults(func=cmd_check)

    s = sub.add_parser("synth", help="write a synthetic version of one of the paper's rigs")
    s.add_argument("rig", help="stereo_pair, spherical_gantry, stereo_tablet, two_arm_gantry, "
                   "facing_devices, adhoc_cluster, ladybug, handeye_static or handeye_wrist")
    s.add_argument("-o", "--output", required=True, type=_folder, help="output folder")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--noise", type=_noise, default=0.1, help="corner noise sigma [px]")
    s.add_argument("--force", action="store_true", help="overwrite existing files")
    s.add_argument("--robot-noise-deg", type=float, default=None,
                   help="hand-eye rigs: robot rotation noise per component [deg] (default 0.05)")
    s.add_argument("--robot-noise", type=float, default=None,
                   help="hand-eye rigs: robot translation noise per component [mm] (default 0.3)")
    s.set_defaults(func=cmd_synth)

    y = sub.add_parser("consistency", help="calibrate two disjoint halves of the configurations "
                       "and test the error bars; write OUTDIR/consistency.json")
    y.add_argument("setup", help="setup.yaml (format slrigid-setup/1)")
    y.add_argument("observations", help="observations.json (format slrigid-observations/1)")
    y.add_argument("-o", "--output", required=True, type=_folder, help="output folder")
    y.add_argument("--split", choices=("even-odd", "random"), default="even-odd",
                   help="even and odd configurations (default), or a seeded random half")
    y.add_argument("--seed", type=int, default=0, help="seed of --split random (default 0)")
    y.add_argument("--variant", default=None, help="a rigidity variant named in the setup")
    y.add_argument("--max-iterations", type=_positive_int, default=100,
                   help="LM iteration cap of each solve (default 100)")
    y.add_argument("--force", action="store_true", help="overwrite an existing consistency.json")
    y.set_defaults(func=cmd_consistency)

    r = sub.add_parser("report", help="uncertainty report of OUTDIR (written by calibrate): "
                       "report.md, report.json, the paper's figures and plots per camera")
    r.add_argument("outdir", help="a folder holding calibration.json")
    r.add_argument("--setup", default=None, help="setup.yaml if it moved since calibrate")
    r.add_argument("--observations", default=None,
                   help="observations.json if it moved since calibrate")
    r.add_argument("--sigma", type=float, default=None,
                   help="corner noise [px] (default: as calibrate used it)")
    r.add_argument("--loocv", default=None, metavar="DIR",
                   help="loocv.json (or the folder of `slrigid loocv -o DIR`) for the LOOCV panel "
                   "of the residual clouds (default: OUTDIR/loocv.json if there)")
    r.add_argument("--images", default=None, metavar="DIR",
                   help="folder the observations' image names are relative to (detect's "
                   "IMAGES_DIR; default: the folder of observations.json)")
    r.add_argument("--force", action="store_true", help="overwrite an existing report")
    r.set_defaults(func=cmd_report)

    from .io.detect import add_parser as add_detect_parser
    from .io.export import add_parser as add_export_parser
    from .io.importers import add_parser as add_import_parser

    add_detect_parser(sub)
    add_import_parser(sub)
    add_export_parser(sub)

    for name in ("loocv", "compare"):
        h = ("leave-one-out cross-validation; write OUTDIR/loocv.json" if name == "loocv" else
             "compare rigidity variants by LOOCV; write OUTDIR/compare.{json,md,png} and "
             "compare_clouds.png")
        x = sub.add_parser(name, help=h)
        x.add_argument("setup", help="setup.yaml (format slrigid-setup/1)")
        x.add_argument("observations", help="observations.json (format slrigid-observations/1)")
        x.add_argument("-o", "--output", required=True, type=_folder, help="output folder")
        if name == "loocv":
            x.add_argument("--variant", default=None, help="a rigidity variant named in the setup")
        else:
            x.add_argument("--variants", default=None,
                           help="comma-separated variants, e.g. base,perpendicular (default: all)")
            x.add_argument("--z", type=float, default=2.0,
                           help="z above which a variant counts as significantly worse (default 2)")
        x.add_argument("--method", choices=("exact", "fast"), default="exact",
                       help="re-solve per fold (exact, default) or one downdated Gauss-Newton step")
        x.add_argument("--jobs", type=int, default=1, help="local worker processes (default 1)")
        x.add_argument("--scheduler", default=None, help="Dask scheduler address, tcp://host:port "
                       "(exact method only)")
        x.add_argument("--scheduler-timeout", type=_seconds, default=10.0, metavar="SECONDS",
                       help="seconds the scheduler has to accept the connection, greet and "
                       "show a worker (default 10)")
        x.add_argument("--from-scratch", action="store_true",
                       help="exact folds re-run the whole pipeline instead of a warm start")
        x.add_argument("--max-iterations", type=_positive_int, default=100,
                       help="LM iteration cap of every solve, full and per fold (default 100)")
        x.add_argument("--quiet", action="store_true", help="no progress bar")
        x.add_argument("--force", action="store_true", help="overwrite existing output files")
        x.set_defaults(func=cmd_loocv if name == "loocv" else cmd_compare)
    return p


def _folder(text: str) -> str:
    """An output folder name: not empty (``-o ''`` would mean the current folder)."""
    if not text:
        raise argparse.ArgumentTypeError("expected a folder name, got '' (use -o . for the "
                                         "current folder)")
    return text


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {n}")
    return n


def _finite(text: str, ok, what: str) -> float:
    """``text`` as a finite number for which ``ok`` holds, else an argparse error saying
    ``expected {what}``."""
    try:
        x = float(text)
    except ValueError:
        x = math.nan
    if not (math.isfinite(x) and ok(x)):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return x


def _noise(text: str) -> float:
    return _finite(text, lambda x: x >= 0, "a finite number of pixels >= 0")


def _seconds(text: str) -> float:
    return _finite(text, lambda x: x > 0, "a positive number of seconds")


def _say(text: str) -> None:
    """One line on stderr; a closed stderr is not an error of its own."""
    try:
        print(text, file=sys.stderr)
    except (OSError, ValueError):
        pass


def _escape_unencodable() -> None:
    """Names a terminal's encoding cannot show (PYTHONIOENCODING=ascii) are printed as
    backslash escapes, not a UnicodeEncodeError."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.reconfigure(errors="backslashreplace")  # type: ignore[union-attr]
        except (AttributeError, ValueError, OSError):  # not a TextIOWrapper, or closed
            pass


def _stdout_to_devnull() -> None:
    """After a broken pipe: point stdout at /dev/null, so that the flush of what is still
    buffered (at exit) does not fail again."""
    try:
        fd = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(fd, sys.stdout.fileno())
        finally:
            os.close(fd)
    except (OSError, ValueError, AttributeError):  # no real stdout (captured in tests)
        pass


def main(argv: list[str] | None = None) -> int:
    """Run the command line ``argv`` (default ``sys.argv[1:]``, the program); the exit code."""
    program = argv is None
    try:
        if program:  # a KeyboardInterrupt, caught below, while the command runs
            signal.signal(signal.SIGINT, _on_interrupt)
            _escape_unencodable()
        code = _main(argv)
        sys.stdout.flush()  # a broken pipe shows here when stdout is a pipe (buffered)
        return code
    except BrokenPipeError:  # output piped into `head` and the like: end quietly
        _stdout_to_devnull()
        return 141  # 128 + SIGPIPE, as a Unix tool killed by the broken pipe
    except KeyboardInterrupt:
        if program:
            _quiet_interrupts()  # a second Ctrl-C while this is printed
        _say("slrigid: interrupted")
        return 130
    finally:
        if program:
            # the work is done and its exit code decided: a Ctrl-C from here on is ignored.
            # (A Python handler would not cover the exit: CPython puts SIGINT back to its
            # default as it finalises, and a Ctrl-C then killed the process by the signal,
            # exit -2, seen under load; an ignored signal stays ignored.)
            signal.signal(signal.SIGINT, signal.SIG_IGN)


def _main(argv: list[str] | None) -> int:
    for a in sys.argv[1:] if argv is None else argv:
        if "\0" in str(a):  # the OS cannot take such a path; refuse before argparse
            _say(f"slrigid: error: argument {str(a)!r}: a NUL character is not allowed")
            return 2
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse: 2 on usage errors, 0 on --help
        return int(e.code or 0)
    try:
        return args.func(args)
    except SolveError as e:
        _say(f"slrigid: solve failed: {e}")
        return 1
    except (InputError, SlrigidError) as e:
        _say(f"slrigid: error: {e}")
        return 2
    except BrokenPipeError:
        raise  # not a write error of ours: main() ends quietly
    except OSError as e:  # an output folder that cannot be made or written (bad -o, disk full)
        where = f"{e.filename}: " if e.filename else ""
        _say(f"slrigid: error: {where}cannot write: {e.strerror or e}")
        return 2
    except MemoryError:
        _say(f"slrigid: error: out of memory ({describe_limit()}); the problem is too large for "
             "the memory this process may use (a smaller problem, or a higher limit)")
        return 2
    except ImportError as e:  # a library loaded on first use that cannot be mapped (ulimit -v)
        _say(f"slrigid: error: cannot load {e.name or 'a library'}: {e} (out of memory? "
             f"{describe_limit()}; or a broken installation)")
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""analysis layer: ``slrigid report OUTDIR``, an uncertainty report of a calibration, with plots.

The report needs what calibration.json does not hold (every corner's residual, the full
covariance), so it **re-solves** the calibration from the inputs that ``slrigid
calibrate`` recorded in ``calibration.json["inputs"]`` (absolute paths, SHA-256 of both
files, variant and solver options), checks that the files are unchanged and that the
re-solve reaches the recorded optimum (RMS to 1e-6 relative), and then writes

- ``report.md``: noise level, intrinsics with 1-sigma, poses between cameras (and to the
  nearest joint frame) with rotation / translation / baseline sigmas, the gauge
  convention, projection uncertainty, and the plots;
- ``report.json``: the ``uncertainty`` block plus the projection-uncertainty grids;
- the paper's figures (:mod:`.figures`, docs/figures.md): ``residual_clouds.png`` (start,
  optimum and LOOCV panels; LOOCV from ``OUTDIR/loocv.json`` or ``--loocv DIR``),
  ``frames3d.png`` and ``reprojections_NNN_<configuration>.png``, listed with what they show
  in ``report.json["figures"]``, with the observation table whose numbers they carry;
- per camera ``<camera>_residuals.png`` (residual vectors over the image),
  ``<camera>_histogram.png`` (per-coordinate residuals with N(0, sigma)), and
  ``<camera>_uncertainty.png`` (projection 1-sigma heat maps at the typical board
  distance and at infinity, observed corners overlaid). ``<camera>`` is
  ``io.names.safe_stem`` of the camera name: the name itself when it is a plain file name
  (``cam0``), else a readable part and a hash, so no name writes outside OUTDIR;
  ``report.json["plots"]`` maps each camera name to its files.

All files of a report are written together or not at all (``io.atomic.write_outputs``).

Python API: :func:`write_report` (from a CalibrationResult) and :func:`report_from_outdir`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import BinaryIO

import numpy as np

from ..driver import calibrate
from ..errors import InputError
from ..io.atomic import check_outputs, json_output, text_output, write_outputs
from ..io.calibration_file import read_calibration
from ..io.names import inside, safe_stem
from ..io.readers import load_observations, load_setup
from ..solve.options import SolveOptions, options_from_record
from .figdata import loocv_mismatch, observation_table
from .figures import figures_markdown, report_figures
from .html_report import Figure, render_html, value_pm
from .plots import histogram_plot, png_bytes_output, render_png, residual_plot, uncertainty_plot
from .uncertainty import uncertainty_of

REPORT_FILES = ("report.md", "report.json", "report.html")
#: the paper's figures whose names do not depend on the data (the reprojection figures are
#: ``reprojections_NNN_<configuration>.png``, checked once the observations are read)
FIGURE_FILES = ("residual_clouds.png", "frames3d.png")
PLOT_KINDS = ("residuals", "histogram", "uncertainty")
CAPTIONS = {"residuals": "corner residuals over the image", "histogram": "residual histogram",
            "uncertainty": "projection uncertainty over the image"}
CAMERA_PLOTS = {
    "residuals": "residual vectors (predicted - observed, scaled up) at the observed corners "
                 "of one camera",
    "histogram": "per-coordinate residuals of one camera with the N(0, sigma) noise density",
    "uncertainty": "projection 1-sigma heat maps of one camera at the typical board distance "
                   "and at infinity, observed corners overlaid",
}


def plot_files(camera: str) -> dict[str, str]:
    """plot kind -> the file name of ``camera``'s plot (``<safe_stem>_<kind>.png``)."""
    stem = safe_stem(camera)
    return {kind: f"{stem}_{kind}.png" for kind in PLOT_KINDS}


# ---------------------------------------------------------------------- inputs
def check_sigma(sigma) -> None:
    if sigma is not None and not (isinstance(sigma, (int, float)) and math.isfinite(sigma)
                                  and sigma > 0):
        raise InputError(f"--sigma: must be a positive number of pixels, got {sigma!r}")


def _sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def input_record(args) -> dict:
    """What ``slrigid report`` needs to redo a ``slrigid calibrate`` run."""
    rec = {
        "setup": os.path.abspath(args.setup),
        "observations": os.path.abspath(args.observations),
        "setup_sha256": _sha256(args.setup),
        "observations_sha256": _sha256(args.observations),
        "variant": args.variant,
        "sigma": args.sigma,
        # the calibrate options that are SolveOptions fields (whatever this version has)
        "options": {k: getattr(args, k) for k in _option_names() if hasattr(args, k)},
    }
    return rec


def _option_names() -> list[str]:
    return list(SolveOptions.__dataclass_fields__)


def _read_calibration(outdir: Path) -> dict:
    if not outdir.is_dir():
        raise InputError(f"{outdir}: not a folder (give the -o folder of `slrigid calibrate`)")
    path = outdir / "calibration.json"
    if not path.is_file():
        raise InputError(f"{outdir}: no calibration.json here; run `slrigid calibrate SETUP OBS "
                         f"-o {outdir}` first")
    return read_calibration(path)


def report_from_outdir(outdir, setup_path=None, observations_path=None):
    """Re-solve the calibration of ``outdir``; returns ``(result, calibration_dict)``."""
    outdir = Path(outdir)
    cal = _read_calibration(outdir)
    inp = cal.get("inputs")
    if not isinstance(inp, dict) and (setup_path is None or observations_path is None):
        raise InputError(f"{outdir / 'calibration.json'}: has no 'inputs' (it was not written "
                         "by `slrigid calibrate`); pass --setup and --observations")
    inp = inp if isinstance(inp, dict) else {}
    sp = setup_path or inp.get("setup")
    op = observations_path or inp.get("observations")
    for what, pth in (("setup", sp), ("observations", op)):
        if not isinstance(pth, str) or not os.path.isfile(pth):
            raise InputError(f"{outdir / 'calibration.json'}: inputs.{what}: {pth!r} is not a "
                             f"file (moved? pass --{what})")
        want = inp.get(f"{what}_sha256")
        if want is not None and _sha256(pth) != want:
            raise InputError(f"{pth}: changed since the calibration (SHA-256 differs from "
                             f"calibration.json inputs.{what}_sha256); re-run calibrate")
    setup = load_setup(sp)
    obs = load_observations(op, setup)
    options = options_from_record(inp.get("options", {}),
                                  f"{outdir / 'calibration.json'}: inputs.options")
    variant = inp.get("variant", cal.get("variant"))
    variant = None if variant in (None, "base") else variant
    result = calibrate(setup, obs, variant=variant, options=options)
    want = cal.get("residuals", {}).get("all", {}).get("rms_px_per_coordinate")
    got = result.residuals["all"]["rms_px_per_coordinate"]
    if isinstance(want, (int, float)) and abs(got - want) > 1e-6 * max(want, 1e-12):
        raise InputError(f"{outdir}: the re-solve reached RMS {got:.9g} px, calibration.json "
                         f"says {want:.9g}: not the same optimum (different slrigid version?)")
    return result, cal


def run_report(args) -> int:
    """The ``slrigid report`` command."""
    check_sigma(args.sigma)
    outdir = Path(args.outdir)
    cal = _read_calibration(outdir)
    cams = cal.get("cameras")
    cams = cams if isinstance(cams, dict) else {}
    files = [*REPORT_FILES, *FIGURE_FILES,
             *(f for c in cams for f in plot_files(str(c)).values())]
    existing = [f for f in files if (outdir / f).exists() or (outdir / f).is_symlink()]
    if existing and not args.force:
        raise InputError(f"{outdir}: already holds {', '.join(existing)}; use --force to overwrite")
    inp = cal.get("inputs")
    inp = inp if isinstance(inp, dict) else {}
    named = (outdir / "calibration.json", args.setup or inp.get("setup"),
             args.observations or inp.get("observations"))
    inputs = [i for i in named if isinstance(i, (str, Path))]
    check_outputs([outdir / f for f in files], True, inputs)
    result, cal = report_from_outdir(outdir, args.setup, args.observations)
    sigma = args.sigma
    if sigma is None:
        unc = cal.get("uncertainty", {})
        if isinstance(unc, dict) and unc.get("noise_sigma_source") == "given":
            sigma = unc.get("noise_sigma_px")
    obs_path = args.observations or inp.get("observations")
    image_dirs = [Path(d) for d in (getattr(args, "images", None), isinstance(obs_path, str)
                                    and os.path.dirname(os.path.abspath(obs_path))) if d]
    loocv, source = find_loocv(outdir, getattr(args, "loocv", None), result)
    paths = write_report(result, outdir, sigma=sigma, replace=args.force, inputs=inputs,
                         loocv=loocv, loocv_source=source, image_dirs=image_dirs)
    owner = {f: cam.name for cam in result.setup.cameras for f in plot_files(cam.name).values()}
    print(f"slrigid report: {result.setup.name} ({result.variant or 'base'})")
    for p in paths:
        cam = owner.get(p.name)
        note = f" (camera {cam!r})" if cam is not None and safe_stem(cam) != cam else ""
        print(f"  wrote {p}{note}")
    return 0


def find_loocv(outdir: Path, given, result) -> tuple[dict | None, str | None]:
    """The loocv.json of ``--loocv DIR`` (a folder holding it, or the file), else
    ``OUTDIR/loocv.json`` if there; ``(data, path)`` or ``(None, None)``. A given one that is
    missing, unreadable or not of this calibration is an InputError; one found in OUTDIR that
    does not match is skipped with a warning (the LOOCV panel then says how to get one)."""
    if given is not None:
        path = Path(given)
        path = path / "loocv.json" if path.is_dir() else path
        if not path.is_file():
            raise InputError(f"--loocv {given}: no loocv.json there (write one with `slrigid "
                             "loocv SETUP OBS -o DIR`)")
    else:
        path = outdir / "loocv.json"
        if not path.is_file():
            return None, None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        if given is None:
            print(f"slrigid report: warning: {path}: not readable JSON ({exc}); LOOCV panel left "
                  "empty", file=sys.stderr)
            return None, None
        raise InputError(f"{path}: not readable JSON ({exc})") from None
    why = loocv_mismatch(data, result, observation_table(result.problem))
    if why is not None:
        if given is None:
            print(f"slrigid report: warning: {path} is not the LOOCV of this calibration: {why}; "
                  "LOOCV panel left empty", file=sys.stderr)
            return None, None
        raise InputError(f"--loocv {given}: {path} is not the LOOCV of this calibration: {why}")
    return data, str(path)


def _loocv_how(result, outdir: Path) -> str:
    p = result.problem
    var = "" if not result.variant else f" --variant {result.variant}"
    return (f"no loocv.json in {outdir}.\nGet one with\n  slrigid loocv {p.setup.source} "
            f"{p.obs.source}{var} -o {outdir}\nthen run slrigid report {outdir} --force\n"
            "(or pass --loocv DIR)")


# ---------------------------------------------------------------------- report
def per_camera_residuals(result, unc) -> dict:
    """camera -> (image points (M, 2), residuals (M, 2)) of every corner."""
    p = result.problem
    out: dict = {}
    for ref, e in zip(p.refs, unc.obs_residuals, strict=True):
        ob = p.obs.configurations[ref.config].observations[ref.index]
        pts, res = out.setdefault(ref.camera, ([], []))
        pts.append(ob.image_points)
        res.append(e.reshape(-1, 2))
    return {c: (np.vstack(a), np.vstack(b)) for c, (a, b) in out.items()}


def write_report(result, outdir, sigma: float | None = None, grid: int = 32, *,
                 replace: bool = True, inputs=(), loocv: dict | None = None,
                 loocv_source: str | None = None,
                 image_dirs: list[Path] | None = None) -> list[Path]:
    """Write report.md, report.json, report.html, the paper's figures and the plots of
    ``result`` into ``outdir``, all of them or none; an existing file is replaced only with
    ``replace`` (``--force``). ``loocv``: a loocv.json of this calibration (checked with
    :func:`.figdata.loocv_mismatch`) for the LOOCV panel; ``image_dirs``: folders where the
    observations' images are looked up (the reprojection figures)."""
    outdir = Path(outdir)
    figs = report_figures(result, outdir, loocv=loocv, loocv_source=loocv_source,
                          loocv_how=_loocv_how(result, outdir), image_dirs=image_dirs)
    unc = uncertainty_of(result, sigma)
    block = unc.to_dict()
    outputs = []
    figures: list[Figure] = []
    res = per_camera_residuals(result, unc)
    proj: dict = {}
    plots: dict = {}
    if not unc.error:
        for cam in result.setup.cameras:
            if cam.name not in res:
                continue
            maps = [unc.projection(cam.name, None, nx=grid), unc.projection(cam.name, np.inf, nx=grid)]
            proj[cam.name] = {
                ("typical" if i == 0 else "infinity"): {
                    **m.summary(), "u": m.u[0].tolist(), "v": m.v[:, 0].tolist(),
                    "sigma_px": np.round(m.sigma, 6).tolist()}
                for i, m in enumerate(maps)
            }
            pts, e = res[cam.name]
            draw: dict[str, Callable[[BinaryIO], object]] = {
                "residuals": partial(residual_plot, cam, pts, e),
                "histogram": partial(histogram_plot, cam, e, unc.sigma),
                "uncertainty": partial(uncertainty_plot, cam, maps, pts, result.setup.unit),
            }
            names = plot_files(cam.name)
            plots[cam.name] = names
            for kind in PLOT_KINDS:
                # drawn once into memory: the same bytes go into the PNG and into report.html
                png, _ = render_png(draw[kind])
                outputs.append(png_bytes_output(inside(outdir, names[kind]), png))
                figures.append(Figure(outdir / names[kind], f"{cam.name}: {CAPTIONS[kind]}", png))
                figs.entries.append({"file": names[kind], "figure": f"camera_{kind}",
                                     "camera": cam.name, "shows": CAMERA_PLOTS[kind]})
    data = {
        "format": "slrigid-report/1",
        "setup": result.setup.name,
        "variant": result.variant or "base",
        "unit": result.setup.unit,
        "residuals": result.residuals,
        "uncertainty": block,
        "projection_uncertainty": proj,
        "plots": plots,
        "figures": figs.entries,
        "observations": figs.table,
        "definitions": "docs/uncertainty.md",
    }
    md = (_markdown(result, unc, block, proj, plots) + "\n" + "\n".join(figures_markdown(figs))
          + "\n")
    # the paper's figures first, then the per-camera plots; the same bytes as the PNGs
    figures = [Figure(r.path, r.caption, r.png) for r in figs.rendered] + figures
    page = render_html(data, result.to_dict(), figures)
    outputs = [text_output(outdir / "report.md", md), json_output(outdir / "report.json", data),
               text_output(outdir / "report.html", page), *figs.outputs(), *outputs]
    check_outputs([o.path for o in outputs], replace, inputs)
    return write_outputs(outputs, replace=replace, inputs=inputs)


def _markdown(result, unc, block, proj, plots) -> str:
    s = result.setup
    unit = s.unit
    L = [f"# Calibration report: {s.name} ({result.variant or 'base'})", ""]
    r = result.residuals["all"]
    L.append(f"{r['n_points']} corners, RMS {r['rms_px_per_coordinate']:.5f} px per coordinate "
             f"({r['rms_px_per_point']:.5f} px per point). Definitions: docs/uncertainty.md.")
    L.append("")
    src = "given" if unc.sigma_given else "estimated from the residuals"
    L.append(f"**Noise**: sigma = {unc.sigma:.5f} px per coordinate ({src}; estimate "
             f"{unc.sigma_estimated:.5f} = sqrt(SSR / (2N - n)), 2N = {2 * unc.n_points}, "
             f"n = {unc.n_eff} effective parameters). Covariances: {unc.engine}.")
    L.append("")
    if unc.error:
        L += ["**Uncertainty not computed**: " + unc.error, ""]
        return "\n".join(L) + "\n"
    L += ["## Intrinsics (value ± 1 sigma)", ""]
    for cams in s.groups().values():
        cam = cams[0]
        if cam.name not in block["cameras"]:
            continue
        val = result.intrinsics(cam.name)
        sig = block["cameras"][cam.name]["sigma"]
        names = ", ".join(c.name for c in cams)
        L.append(f"- **{names}** ({cam.model}): " + ", ".join(
            f"{k} {value_pm(val[k], sig[k])}" for k in cam.param_names))
    L.append("")
    rel = block.get("relative", {})
    if rel:
        L += ["## Poses between frames", "",
              f"`A_T_B`, rotation sigma [deg] about A's axes, translation sigma [{unit}] along "
              "A's axes, distance |t| ± sigma.", "",
              "| A | B | distance | sigma rot x, y, z [deg] | sigma t x, y, z | gauge-invariant |",
              "|---|---|---|---|---|---|"]
        for a, d in rel.items():
            for b, e in d.items():
                sr = ", ".join(f"{x:.3g}" for x in e["sigma_rotation_deg"])
                st = ", ".join(f"{x:.3g}" for x in e["sigma_translation"])
                L.append(f"| {a} | {b} | {value_pm(e['distance'], e['sigma_distance'])} | {sr} | {st} | "
                         f"{'yes' if e['gauge_invariant'] else 'no (see gauge)'} |")
        L.append("")
    fr = block.get("frames", {})
    if fr:
        L += ["## Estimated frames (parent_T_child, sigma in the parent frame)", ""]
        for name, e in fr.items():
            if "sigma_rotation_deg" in e:
                L.append(f"- {name} (parent {e['parent']}): rot "
                         + ", ".join(f"{x:.3g}" for x in e["sigma_rotation_deg"]) + " deg; t "
                         + ", ".join(f"{x:.3g}" for x in e["sigma_translation"]) + f" {unit}"
                         + ("" if e["gauge_invariant"] else " — gauge-referenced"))
            elif "poses" in e:
                rs = [max(d["sigma_rotation_deg"]) for d in e["poses"].values()]
                ts = [max(d["sigma_translation"]) for d in e["poses"].values()]
                L.append(f"- {name} (parent {e['parent']}, {len(rs)} poses): largest rot sigma "
                         f"{max(rs):.3g} deg, largest t sigma {max(ts):.3g} {unit}"
                         + ("" if e["gauge_invariant"] else " — gauge-referenced"))
            for k in ("sigma_values_deg", "sigma_values_length"):
                if k in e:
                    v = list(e[k].values())
                    L.append(f"- {name}: joint value sigma {min(v):.3g} – {max(v):.3g} "
                             f"{'deg' if k.endswith('deg') else unit}")
            if "sigma_scale" in e:
                L.append(f"- {name}: gain sigma {e['sigma_scale']:.3g}")
        L.append("")
    g = block["gauge"]
    L += ["## Gauge", ""]
    if g["dof"] == 0:
        L.append("No gauge freedom: every estimated value is determined by the data.")
    else:
        L.append(f"{g['dof']} gauge directions, pinned at: {', '.join(g['pinned'])}. "
                 "Gauge-referenced frames (their absolute values and sigmas hold in this "
                 f"convention only): {', '.join(g['gauge_referenced_frames']) or 'none'}. "
                 "Intrinsics and poses between cameras and targets are gauge-invariant.")
    L.append("")
    L += ["## Projection uncertainty", "",
          "1-sigma worst-direction spread [px] of the projection of a point held fixed in the "
          "frames of the targets the camera saw (docs/uncertainty.md), at the median board "
          "distance and at infinity.", "",
          "| camera | distance | centre | median | max |", "|---|---|---|---|---|"]
    for cam, d in proj.items():
        for label in ("typical", "infinity"):
            m = d[label]
            dist = m["distance"] if label == "infinity" else f"{m['distance']:.4g} {unit}"
            L.append(f"| {cam} | {dist} | {m['sigma_px_center']:.3g} | {m['sigma_px_median']:.3g} | "
                     f"{m['sigma_px_max']:.3g} |")
    L.append("")
    for cam, pl in plots.items():
        L += [f"### {cam}", "", f"![residuals]({pl['residuals']})", "",
              f"![histogram]({pl['histogram']})", "", f"![projection uncertainty]({pl['uncertainty']})", ""]
    return "\n".join(L) + "\n"


__all__ = ["write_report", "report_from_outdir", "run_report", "input_record", "check_sigma"]

"""analysis layer: ``report.html``, the one self-contained page of a calibration report.

Everything is inline (the figures as base64 PNG, the style in a ``<style>`` element): the
file opens from anywhere, with no network and nothing beside it. It reads only typed values
that the report already has (the ``report.json`` mapping, the ``calibration.json`` mapping
and the list of figures written), so what it shows is what those files say.

Order, as a user reads a calibration: the warnings first, then the summary per camera, the
sigma of every estimate, the projection uncertainty, the per-observation residuals and the
figures.
"""

from __future__ import annotations

import base64
import html
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..geometry import so3_log

STYLE = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 2em auto;
       max-width: 1200px; color: #222; line-height: 1.4; padding: 0 1em; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; } h2 { border-bottom: 1px solid #ccc; margin-top: 1.6em; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.55em; text-align: right; }
th { background: #f2f2f2; } td.name, th.name { text-align: left; }
.warn { background: #fff3cd; border: 1px solid #e0b400; padding: 0.6em 1em; border-radius: 4px; }
.warn li { margin: 0.3em 0; } .ok { background: #e8f5e9; border: 1px solid #66bb6a;
       padding: 0.6em 1em; border-radius: 4px; }
.meta { color: #555; } figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { color: #444; font-size: 0.9em; } code { background: #f5f5f5; padding: 0 0.2em; }
"""


@dataclass(frozen=True)
class Figure:
    """A PNG written by the report and what it shows."""

    path: Path
    caption: str
    data: bytes | None = None  # the PNG's bytes when it is not (yet) on disk at ``path``


def _e(x: object) -> str:
    return html.escape(str(x), quote=True)


def _num(x: object, digits: int = 4) -> str:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return _e(x)
    if not math.isfinite(x):
        return _e(x)
    return f"{x:.{digits}g}"


def value_pm(x: float, sd: float | None) -> str:
    """``x ± sd`` with the digits the sigma supports; ``(fixed)`` where sd is 0."""
    if sd is None or not math.isfinite(sd):
        return f"{x:.6g}"
    if sd == 0:
        return f"{x:.6g} (fixed)"
    digits = max(0, 2 - int(math.floor(math.log10(abs(sd)))))
    return f"{x:.{digits}f} ± {sd:.2g}"


def _table(header: list[str], rows: list[list[str]], name_cols: int = 1) -> str:
    def row(cells: list[str], tag: str) -> str:
        return "<tr>" + "".join(
            f'<{tag}{" class=name" if i < name_cols else ""}>{c}</{tag}>'
            for i, c in enumerate(cells)) + "</tr>"
    return ("<table>" + row([_e(h) for h in header], "th")
            + "".join(row(r, "td") for r in rows) + "</table>")


def _warning_text(w: object) -> str:
    if isinstance(w, dict):
        return str(w.get("message") or w.get("text") or w)
    return str(w)


def _section_warnings(cal: dict) -> str:
    warnings = cal.get("warnings") or []
    if not warnings:
        return '<div class="ok">No warnings.</div>'
    items = "".join(f"<li>{_e(_warning_text(w))}</li>" for w in warnings)
    return f'<div class="warn"><strong>{len(warnings)} warning(s)</strong><ul>{items}</ul></div>'


def _section_cameras(report: dict, cal: dict) -> str:
    unc = report.get("uncertainty") or {}
    ucams = unc.get("cameras") or {}
    res = cal.get("residuals") or {}
    rows = []
    for name, cam in (cal.get("cameras") or {}).items():
        intr = cam.get("intrinsics", {})
        sig = (ucams.get(name) or {}).get("sigma", {})
        r = res.get(name, {})
        pu = ((ucams.get(name) or {}).get("projection_uncertainty") or {}).get("typical", {})
        rows.append([
            _e(name), _e(cam.get("model", "")),
            _e("×".join(str(v) for v in cam.get("image_size", []))),
            _num(r.get("n_points", "–")),
            _num(r.get("rms_px_per_coordinate", float("nan"))),
            _num(r.get("rms_px_per_point", float("nan"))),
            *[_e(value_pm(intr[k], sig.get(k))) if k in intr else "–" for k in ("fx", "fy", "cx", "cy")],
            _num(pu.get("sigma_px_median", "–"), 3),
        ])
    return _table(["camera", "model", "image", "corners", "RMS px per coordinate",
                   "RMS px per point", "fx", "fy", "cx", "cy", "projection σ median px"], rows, 3)


def _section_intrinsics(report: dict, cal: dict) -> str:
    ucams = (report.get("uncertainty") or {}).get("cameras") or {}
    out = []
    for name, cam in (cal.get("cameras") or {}).items():
        intr = cam.get("intrinsics", {})
        sig = (ucams.get(name) or {}).get("sigma", {})
        rows = [[_e(k), _e(value_pm(v, sig.get(k)))] for k, v in intr.items()]
        out.append(f"<h3>{_e(name)} ({_e(cam.get('model', ''))})</h3>"
                   + _table(["parameter", "value ± 1σ"], rows))
    return "".join(out)


def _rotvec_deg(R: list) -> np.ndarray:
    return np.degrees(so3_log(np.asarray(R, dtype=float)))


def _section_frames(report: dict, cal: dict) -> str:
    unit = _e(report.get("unit") or cal.get("unit") or "")
    ufr = (report.get("uncertainty") or {}).get("frames") or {}
    rows = []
    for name, f in (cal.get("frames") or {}).items():
        u = ufr.get(name) or {}
        if "pose" in f and "sigma_rotation_deg" in u:
            rv = _rotvec_deg(f["pose"]["R"])
            t = f["pose"]["t"]
            rows.append([
                _e(name), _e(f.get("parent", "")), _e(f.get("joint", "")),
                ", ".join(_e(value_pm(a, s)) for a, s in zip(rv, u["sigma_rotation_deg"], strict=True)),
                ", ".join(_e(value_pm(a, s)) for a, s in zip(t, u["sigma_translation"], strict=True)),
                "yes" if u.get("gauge_invariant") else "no (gauge)"])
        elif "poses" in u:
            rs = [max(d["sigma_rotation_deg"]) for d in u["poses"].values()]
            ts = [max(d["sigma_translation"]) for d in u["poses"].values()]
            rows.append([_e(name), _e(f.get("parent", "")), _e(f.get("joint", "")),
                         f"{len(rs)} poses: largest σ {max(rs):.3g}",
                         f"largest σ {max(ts):.3g}", "yes" if u.get("gauge_invariant") else "no (gauge)"])
        for key, what in (("sigma_values_deg", "deg"), ("sigma_values_length", unit)):
            if key in u and u[key]:
                v = list(u[key].values())
                rows.append([_e(name), _e(f.get("parent", "")), "joint values",
                             f"σ {min(v):.3g} – {max(v):.3g} {what}", "", ""])
        if "sigma_scale" in u:
            rows.append([_e(name), _e(f.get("parent", "")), "gain", f"σ {u['sigma_scale']:.3g}", "", ""])
    if not rows:
        return "<p>No estimated frames.</p>"
    return _table(["frame", "parent", "joint", "rotation vector [deg] ± 1σ",
                   f"translation [{unit}] ± 1σ", "gauge-invariant"], rows, 3)


def _section_relative(report: dict) -> str:
    unit = _e(report.get("unit") or "")
    rel = (report.get("uncertainty") or {}).get("relative") or {}
    rows = []
    for a, d in rel.items():
        for b, e in d.items():
            rows.append([_e(a), _e(b), _e(value_pm(e["distance"], e.get("sigma_distance"))),
                         ", ".join(f"{x:.3g}" for x in e["sigma_rotation_deg"]),
                         ", ".join(f"{x:.3g}" for x in e["sigma_translation"])])
    if not rows:
        return "<p>No pairs of rigidly linked frames.</p>"
    return _table(["A", "B", f"distance |t| [{unit}]", "σ rotation x, y, z [deg]",
                   f"σ translation x, y, z [{unit}]"], rows, 2)


def _section_projection(report: dict) -> str:
    unit = _e(report.get("unit") or "")
    rows = []
    for cam, d in (report.get("projection_uncertainty") or {}).items():
        for label in ("typical", "infinity"):
            m = d.get(label)
            if not m:
                continue
            dist = "infinity" if label == "infinity" else f"{_num(m['distance'])} {unit}"
            rows.append([_e(cam), dist, _num(m["sigma_px_center"], 3), _num(m["sigma_px_median"], 3),
                         _num(m["sigma_px_max"], 3)])
    if not rows:
        return "<p>Not computed.</p>"
    return _table(["camera", "distance", "centre px", "median px", "max px"], rows, 2)


def _section_observations(cal: dict) -> str:
    rows = []
    for i, ob in enumerate(cal.get("per_observation") or []):
        rows.append([str(ob.get("index", i)), _e(ob.get("configuration", "")), _e(ob.get("camera", "")),
                     _e(ob.get("target", "")), _e(ob.get("image", "") or ""), _num(ob.get("n_points", "")),
                     _num(ob.get("rms_px_per_coordinate", float("nan"))),
                     _num(ob.get("max_abs_px_per_coordinate", float("nan")))])
    if not rows:
        return "<p>No observations recorded.</p>"
    return _table(["#", "configuration", "camera", "target", "image", "corners",
                   "RMS px per coordinate", "max |residual| px"], rows, 5)


def _section_figures(figures: list[Figure]) -> str:
    out = []
    for f in figures:
        png = f.data if f.data is not None else Path(f.path).read_bytes()
        data = base64.b64encode(png).decode("ascii")
        out.append(f'<figure><img alt="{_e(f.caption)}" src="data:image/png;base64,{data}">'
                   f"<figcaption>{_e(f.caption)} (<code>{_e(Path(f.path).name)}</code>)"
                   "</figcaption></figure>")
    return "".join(out) or "<p>No figures.</p>"


def render_html(report: dict, calibration: dict, figures: list[Figure]) -> str:
    """The page: ``report`` is report.json's mapping, ``calibration`` calibration.json's."""
    name = report.get("setup") or calibration.get("setup") or "calibration"
    variant = report.get("variant") or "base"
    r = (calibration.get("residuals") or {}).get("all", {})
    unc = report.get("uncertainty") or {}
    noise = ""
    if "noise_sigma_px" in unc:
        noise = (f" Noise σ = {_num(unc['noise_sigma_px'])} px per coordinate "
                 f"({_e(unc.get('noise_sigma_source', ''))}); covariances: {_e(unc.get('engine', ''))}.")
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        f"<title>slrigid report: {_e(name)} ({_e(variant)})</title>", f"<style>{STYLE}</style></head><body>",
        f"<h1>Calibration report: {_e(name)} ({_e(variant)})</h1>",
        f'<p class="meta">{_num(r.get("n_points", 0))} corners; '
        f'RMS {_num(r.get("rms_px_per_coordinate", 0), 5)} '
        f'px per coordinate, {_num(r.get("rms_px_per_point", 0), 5)} px per point '
        f"(per point = √2 × per coordinate for isotropic residuals).{noise} "
        "Definitions: docs/uncertainty.md.</p>",
        "<h2>Warnings</h2>", _section_warnings(calibration),
        "<h2>Cameras</h2>", _section_cameras(report, calibration),
    ]
    if unc.get("error"):
        parts += ["<h2>Uncertainty</h2>", f'<div class="warn">Not computed: {_e(unc["error"])}</div>']
    else:
        parts += ["<h2>Intrinsics (value ± 1σ)</h2>", _section_intrinsics(report, calibration),
                  "<h2>Estimated frames (parent_T_child, σ in the parent frame)</h2>",
                  _section_frames(report, calibration),
                  "<h2>Poses between frames</h2>", _section_relative(report),
                  "<h2>Projection uncertainty</h2>",
                  "<p>1σ worst-direction spread of the projection of a point held fixed in the "
                  "frames of the targets the camera saw, at the median board distance and at "
                  "infinity.</p>", _section_projection(report)]
    gauge = unc.get("gauge") or {}
    if gauge:
        parts += ["<h2>Gauge</h2>", f"<p>{_num(gauge.get('dof', 0))} gauge directions; pinned: "
                  f"{_e(', '.join(gauge.get('pinned', [])) or 'none')}. {_e(gauge.get('note', ''))}</p>"]
    parts += ["<h2>Observations</h2>", _section_observations(calibration),
              "<h2>Figures</h2>", _section_figures(figures), "</body></html>"]
    return "\n".join(parts) + "\n"


__all__ = ["Figure", "render_html", "value_pm"]

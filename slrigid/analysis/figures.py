"""analysis layer: the paper's figures, drawn (matplotlib, Agg) from :mod:`.figdata`.

- :func:`draw_clouds`: residual clouds, a grid of panels (the report: start, optimum, LOOCV
  side by side; ``slrigid compare``: optimum and LOOCV, one row per variant);
- :func:`draw_frames3d`: the rig's frames in 3-D (world view and camera-centred view);
- :func:`draw_reprojections`: one configuration's images with observed corners (blue
  circles), reprojections at the optimum (red crosses) and the other cameras of the rig that
  project inside the image (green diamonds);
- :func:`report_figures`: all of them for ``slrigid report``, with the entries of
  ``report.json["figures"]`` and the observation table.

Each drawing function returns what it drew, read back from the artists (points, texts,
where a point landed in the PNG), so tests check the picture's content without pixels.
Each drawing function writes its PNG to ``path`` (a file or a binary stream) through
:func:`slrigid.analysis.plots.save_figure` / ``save_image``; the report draws into memory
(:func:`report_figures`) and writes the PNGs in its one atomic set
(``io.atomic.write_outputs``), the same bytes as in report.html. Names come from
:func:`slrigid.io.names.safe_stem` / :func:`~slrigid.io.names.inside`.
"""

from __future__ import annotations

import math
import textwrap
from dataclasses import dataclass, field
from functools import lru_cache, partial
from pathlib import Path

import numpy as np

from ..io.atomic import Output, write_outputs
from ..io.names import inside, safe_stem
from .figdata import (
    CloudPanel,
    FrameScene,
    ReprojFigure,
    fmt_rms,
    frame_scene,
    loocv_panel_from_dict,
    missing_loocv_panel,
    observation_table,
    optimum_panel,
    reprojection_data,
    start_panel,
)
from .plots import _plt, png_bytes_output, render_png, save_figure, save_image

DPI = 80  # figures in docs/ stay well under 300 KB at this resolution
AXIS_COLOURS = ("#d62728", "#2ca02c", "#1f77b4")  # x, y, z: red, green, blue
OBSERVED = "#1f3fff"  # observed corners: blue circles
PREDICTED = "#ff1f1f"  # reprojections: red crosses
OTHER_CAMERA = "#00b000"  # other cameras in the image: green diamonds


@lru_cache(maxsize=4096)
def obs_colour(i: int) -> tuple[float, float, float, float]:
    """The colour of observation ``i`` (the same in every panel and figure): hues of the
    turbo colour map spread by the golden ratio, so neighbours differ."""
    import matplotlib

    x = 0.05 + 0.9 * ((i * 0.6180339887498949) % 1.0)
    return matplotlib.colormaps["turbo"](x)


# ---------------------------------------------------------------------- residual clouds
def _cloud_axes(ax, panel: CloudPanel) -> dict:
    from matplotlib.collections import PolyCollection

    # the RMS line of report.json ("printed"), its corner count on a line of its own
    rms = panel.rms_text().replace(" (", "\n(", 1)
    title = f"{panel.title}\n{rms}"
    ax.set_title(title, fontsize=8)
    out: dict = {"kind": panel.kind, "title": title, "rms_text": panel.rms_text(),
                 "stats": panel.stats, "message": panel.message, "boxes": [], "n_points": 0}
    if panel.empty:
        ax.set_xticks([])
        ax.set_yticks([])
        text = "\n".join(textwrap.fill(p, 46) for p in (panel.message or "nothing to draw").split("\n"))
        ax.text(0.5, 0.5, text, ha="center", va="center", fontsize=7.5, transform=ax.transAxes,
                family="monospace", wrap=True)
        out["limit"] = None
        return out
    L = panel.limit
    pts = np.vstack([c.residuals for c in panel.clouds])
    cols = np.vstack([np.tile(obs_colour(c.index), (len(c.residuals), 1)) for c in panel.clouds])
    sc = ax.scatter(pts[:, 0], pts[:, 1], s=2.5, c=cols, linewidths=0, zorder=2)
    hulled = [c for c in panel.clouds if len(c.hull) >= 3]
    polys = [c.hull for c in hulled]
    pcols = [obs_colour(c.index) for c in hulled]
    ax.add_collection(PolyCollection(polys, facecolors=[(*p[:3], 0.12) for p in pcols],
                                     edgecolors=pcols, linewidths=0.7, zorder=1))
    for c in panel.clouds:
        m = c.mean
        ax.text(m[0], m[1], str(c.index), fontsize=5.5, ha="center", va="center", zorder=4,
                bbox={"boxstyle": "square,pad=0.15", "fc": obs_colour(c.index), "ec": "k",
                      "lw": 0.3, "alpha": 0.9})
        out["boxes"].append((c.index, m))
    ax.axhline(0, color="0.6", lw=0.5, zorder=0)
    ax.axvline(0, color="0.6", lw=0.5, zorder=0)
    ax.set_xlim(-L, L)
    ax.set_ylim(L, -L)  # v grows downwards, as in the image
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)
    ax.set_xlabel("u residual [px] (predicted - observed)", fontsize=7)
    ax.set_ylabel("v residual [px]", fontsize=7)
    if panel.message:
        ax.text(0.01, 0.01, panel.message, fontsize=6, transform=ax.transAxes, va="bottom")
    out["points"] = np.asarray(sc.get_offsets())
    out["n_points"] = len(out["points"])
    out["limit"] = L
    return out


#: residual-cloud layout [inch]: square panel, margins for the tick labels and axis labels
#: (left, below) and the three title lines (above); fixed, so no layout engine is run
_PANEL, _LEFT, _RIGHT, _ABOVE, _BELOW, _LABEL, _SUPTITLE = 3.5, 0.62, 0.22, 0.62, 0.48, 0.3, 0.32


def draw_clouds(rows: list[tuple[str | None, list[CloudPanel]]], path, title: str = "") -> dict:
    """Residual-cloud panels, one row per entry of ``rows`` (``(row label, panels)``); each
    panel has its own scale. Returns ``{"rows": [[panel drawn, ...], ...]}``."""
    plt = _plt()
    n_r = len(rows)
    n_c = max(len(p) for _, p in rows)
    lab = _LABEL if any(label for label, _ in rows) else 0.0
    top = _SUPTITLE if title else 0.05
    col_w, row_h = _LEFT + _PANEL + _RIGHT, _ABOVE + _PANEL + _BELOW
    W, H = lab + n_c * col_w, top + n_r * row_h
    fig = plt.figure(figsize=(W, H), dpi=DPI)
    drawn: list[list[dict]] = []
    for r, (label, panels) in enumerate(rows):
        y0 = H - top - r * row_h - _ABOVE - _PANEL  # the panel's bottom edge
        row = [_cloud_axes(fig.add_axes(((lab + c * col_w + _LEFT) / W, y0 / H, _PANEL / W,
                                         _PANEL / H)), panel)
               for c, panel in enumerate(panels)]
        if label:
            fig.text(0.12 / W, (y0 + _PANEL / 2) / H, label, rotation=90, ha="center",
                     va="center", fontsize=9, fontweight="bold")
        drawn.append(row)
    if title:
        fig.text(0.5, 1 - 0.06 / H, title, ha="center", va="top", fontsize=9)
    save_figure(fig, path, palette=True)
    return {"rows": drawn}


# ---------------------------------------------------------------------- frames in 3-D
#: the camera-centred view is drawn with the camera's z (its viewing direction) as depth and
#: its -y as up: display (x, y, z) = (x, z, -y), a rotation (lengths and handedness kept)
_CAMERA_DISPLAY = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def _frames_axes(ax, scene: FrameScene) -> dict:
    from matplotlib.lines import Line2D
    from mpl_toolkits.mplot3d.art3d import Line3DCollection  # type: ignore[import-untyped]

    M = _CAMERA_DISPLAY if scene.view == "camera" else np.eye(3)

    def d(P):
        return np.asarray(P, dtype=float) @ M.T

    L = scene.axis_length
    segs: list[list] = [[], [], []]
    widths: list[list] = [[], [], []]
    n_labels = 0
    for f in scene.frames:
        o = d(f.origin)
        R = M @ f.T[:3, :3]
        for k in range(3):
            segs[k].append([o, o + L * R[:, k]])
            widths[k].append(1.6 if f.kind == "camera" else 0.9)
            lab = o + 1.12 * L * R[:, k]
            ax.text(lab[0], lab[1], lab[2], f.label, color=AXIS_COLOURS[k], fontsize=4.5,
                    ha="center", va="center")
            n_labels += 1
    for k in range(3):
        if segs[k]:
            ax.add_collection3d(Line3DCollection(segs[k], colors=AXIS_COLOURS[k],
                                                 linewidths=widths[k]))
    for style, colour, ls in (("rigid", "0.35", "-"), ("measured", "#ff7f0e", "--")):
        ks = [[d(k.a), d(k.b)] for k in scene.links if k.style == style]
        if ks:
            ax.add_collection3d(Line3DCollection(ks, colors=colour, linewidths=0.7, linestyles=ls))
    pts = [f.points for f in scene.targets() if f.points is not None]
    if pts:
        P = d(np.vstack(pts))
        ax.scatter(P[:, 0], P[:, 1], P[:, 2], s=0.6, c="0.45", depthshade=False)
    C = d(scene.camera_centres())
    if len(C):
        ax.scatter(C[:, 0], C[:, 1], C[:, 2], s=6, c="k", depthshade=False)
    # equal scale on the three axes; the box follows the scene (no side under a quarter)
    lo, hi = scene.bounds()
    corners = d(np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                          for z in (lo[2], hi[2])]))
    lo, hi = corners.min(axis=0) - 1.2 * L, corners.max(axis=0) + 1.2 * L
    mid, r = (lo + hi) / 2, hi - lo
    r = np.maximum(r, 0.25 * float(np.max(r)))
    ax.set_xlim(mid[0] - r[0] / 2, mid[0] + r[0] / 2)
    ax.set_ylim(mid[1] - r[1] / 2, mid[1] + r[1] / 2)
    ax.set_zlim(mid[2] - r[2] / 2, mid[2] + r[2] / 2)
    ax.set_box_aspect(tuple(r / np.max(r)))
    unit = scene.unit
    names = ("x", "y", "z") if scene.view == "world" else ("x", "z (viewing direction)", "-y")
    for setter, a in zip((ax.set_xlabel, ax.set_ylabel, ax.set_zlabel), names, strict=True):
        setter(f"{a} [{unit}]", fontsize=7, labelpad=-2)
    ax.tick_params(labelsize=5.5, pad=0)
    if scene.view == "world":
        title = "world view"
    else:
        title = f"centred on camera {scene.reference}"
    title += (f": {len(scene.cameras())} camera, {len(scene.targets())} target frames; "
              f"axes {L:.3g} {unit}")
    # notes (a camera without a pose somewhere, the camera frame = the world frame) under the
    # title, wrapped to the panel's width
    for note in scene.notes:
        title += "\n" + textwrap.fill(note, 90)
    ax.set_title(title, fontsize=8 if not scene.notes else 7)
    handles = [Line2D([], [], color=c, lw=1.5, label=f"{a} axis")
               for c, a in zip(AXIS_COLOURS, "xyz", strict=True)]
    handles += [Line2D([], [], color="0.35", lw=0.8, label="rigid link"),
                Line2D([], [], color="#ff7f0e", lw=0.8, ls="--", label="measured link")]
    ax.legend(handles=handles, fontsize=6, loc="upper left")
    cams = [f for f in scene.frames if f.kind == "camera"]
    centres = np.array([s[0] for s, f in zip(segs[0], scene.frames, strict=True)
                        if f.kind == "camera"]).reshape(-1, 3) @ M  # back to the view's frame
    return {"view": scene.view, "reference": scene.reference, "title": title,
            "axis_length": L, "camera_centres": centres, "camera_names": [f.name for f in cams],
            "n_frames": len(scene.frames), "n_links": len(scene.links), "n_labels": n_labels}


def draw_frames3d(scenes: list[FrameScene], path, title: str = "") -> dict:
    """The scenes side by side (3-D axes, equal scale). Returns ``{"views": [...]}`` with the
    drawn camera centres of each view."""
    plt = _plt()
    fig = plt.figure(figsize=(6.0 * len(scenes), 6.2), dpi=DPI)
    views = []
    for k, scene in enumerate(scenes):
        ax = fig.add_subplot(1, len(scenes), k + 1, projection="3d")
        views.append(_frames_axes(ax, scene))
    if title:
        fig.suptitle(title, fontsize=9)
    fig.subplots_adjust(left=0.02, right=0.98, bottom=0.03, top=0.9, wspace=0.05)
    save_figure(fig, path, palette=True)
    return {"views": views}


# ---------------------------------------------------------------------- reprojections
# Drawn with OpenCV on the image's own pixels (a figure per configuration, 43 for the two-arm
# gantry: matplotlib's text layout would take ~1 s each). BGR colours.
_BGR_OBSERVED = (255, 63, 31)
_BGR_PREDICTED = (31, 31, 255)
_BGR_OTHER = (0, 176, 0)
TILE_MAX_W = 480  # an image is shown at most this wide [PNG px] (never enlarged)
_HEAD = 40  # title band above each image [PNG px]
_PAD = 8
_SHIFT = 4  # OpenCV's sub-pixel drawing: coordinates in 1/16 px


def _read_gray(path: Path, size: tuple[int, int]):
    """The image as gray uint8, or ``(None, why)`` when it is unreadable or of another size."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        return None, "unreadable image"
    if (img.shape[1], img.shape[0]) != tuple(size):
        return None, f"image is {img.shape[1]}x{img.shape[0]}, not {size[0]}x{size[1]}"
    return img, None


def _ascii(text: str) -> str:
    """OpenCV's fonts draw ASCII only."""
    return str(text).encode("ascii", "replace").decode("ascii")


def _text(canvas, text: str, x: int, y: int, scale: float = 0.42, colour=(0, 0, 0)) -> None:
    import cv2

    cv2.putText(canvas, _ascii(text), (int(x), int(y)), cv2.FONT_HERSHEY_SIMPLEX, scale, colour,
                1, cv2.LINE_AA)


def _fit(text: str, width_px: int, scale: float = 0.42) -> str:
    """``text`` cut (with ``...``) to fit ``width_px``."""
    import cv2

    text = _ascii(text)
    while text and cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] > width_px:
        text = text[:-4] + "..." if len(text) > 4 else ""
    return text


def _marker(canvas, kind: str, x: float, y: float, r: float) -> None:
    import cv2

    f = 1 << _SHIFT

    def q(v: float) -> int:
        return int(round(v * f))

    if kind == "o":
        cv2.circle(canvas, (q(x), q(y)), q(r), _BGR_OBSERVED, 1, cv2.LINE_AA, _SHIFT)
    elif kind == "x":
        for dx, dy in ((r, r), (r, -r)):
            cv2.line(canvas, (q(x - dx), q(y - dy)), (q(x + dx), q(y + dy)), _BGR_PREDICTED, 1,
                     cv2.LINE_AA, _SHIFT)
    else:  # a diamond
        pts = np.array([[q(x), q(y - r)], [q(x + r), q(y)], [q(x), q(y + r)], [q(x - r), q(y)]],
                       np.int32)
        cv2.fillConvexPoly(canvas, pts, _BGR_OTHER, cv2.LINE_AA, _SHIFT)
        cv2.polylines(canvas, [pts], True, (0, 0, 0), 1, cv2.LINE_AA, _SHIFT)


def draw_reprojections(fig_data: ReprojFigure, path, title: str = "") -> dict:
    """One configuration: every image (or a blank frame of the image size) with its observed
    corners (blue circles), their reprojections at the optimum (red crosses) and the other
    cameras of the rig inside it (green diamonds), up to three images a row. Returns per image
    the drawn points and where each observed corner lands in the PNG (column, row)."""
    import cv2

    ims = fig_data.images
    n = len(ims)
    n_c = min(n, 3)
    n_r = math.ceil(n / n_c)
    scales = [min(1.0, TILE_MAX_W / im.size[0]) for im in ims]
    tw = max(int(math.ceil(im.size[0] * s)) for im, s in zip(ims, scales, strict=True))
    th = max(int(math.ceil(im.size[1] * s)) for im, s in zip(ims, scales, strict=True))
    top, bottom = 30, 26
    Wc = n_c * (tw + _PAD) + _PAD
    Hc = top + n_r * (th + _HEAD + _PAD) + bottom
    canvas = np.full((Hc, Wc, 3), 255, np.uint8)
    _text(canvas, _fit(title or f"configuration {fig_data.configuration}", Wc - 2 * _PAD, 0.5),
          _PAD, 20, 0.5)
    drawn = []
    for k, (im, s) in enumerate(zip(ims, scales, strict=True)):
        x0 = _PAD + (k % n_c) * (tw + _PAD)
        y0 = top + (k // n_c) * (th + _HEAD + _PAD) + _HEAD
        W, H = im.size
        w, h = int(math.ceil(W * s)), int(math.ceil(H * s))
        background, why = "blank", ("no image file found" if im.image else "no image named")
        if im.path is not None:
            img, bad = _read_gray(im.path, im.size)
            if img is not None:
                small = img if s == 1.0 else cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
                canvas[y0:y0 + h, x0:x0 + w] = small[:h, :w, None]
                background = "image"
            else:
                why = bad
        if background == "blank":
            canvas[y0:y0 + h, x0:x0 + w] = 246
        cv2.rectangle(canvas, (x0 - 1, y0 - 1), (x0 + w, y0 + h), (110, 110, 110), 1)

        def png(uv: np.ndarray, x0=x0, y0=y0, s=s) -> np.ndarray:
            # pixel centres: image pixel (0, 0) covers [-0.5, 0.5]^2, PNG pixel likewise
            return np.c_[x0 + (uv[:, 0] + 0.5) * s - 0.5, y0 + (uv[:, 1] + 0.5) * s - 0.5]

        po, pp = png(im.observed), png(im.predicted)
        r = 4.0
        for x, y in po:
            _marker(canvas, "o", x, y, r)
        for x, y in pp:
            _marker(canvas, "x", x, y, r * 0.75)
        others = []
        for name, uv in im.others:
            (x, y), = png(uv[None, :])
            _marker(canvas, "d", x, y, 6.0)
            _text(canvas, name, x + 8, y - 6, 0.4, _BGR_OTHER)
            others.append((name, uv, np.array([x, y])))
        e = im.predicted - im.observed
        rms = float(np.sqrt(np.mean(e**2))) if e.size else float("nan")
        line1 = f"#{im.index} {im.camera} sees {im.target}: {im.image or '(no image named)'}"
        line2 = f"{W}x{H} px, RMS {fmt_rms(rms)} px per coordinate" + (
            "" if background == "image" else f"; blank frame ({why})")
        _text(canvas, _fit(line1, tw), x0, y0 - 24, 0.42)
        _text(canvas, _fit(line2, tw), x0, y0 - 8, 0.38, (70, 70, 70))
        drawn.append({"index": im.index, "observed": im.observed, "predicted": im.predicted,
                      "observed_png": po, "predicted_png": pp, "others": others,
                      "background": background, "image": im.image,
                      "path": None if im.path is None else str(im.path), "scale": s,
                      "origin_png": (x0, y0)})
    # legend
    y = Hc - 10
    x = _PAD + 6
    legend = [("o", "observed"), ("x", "reprojected at the optimum")]
    if any(im.others for im in ims):
        legend.append(("d", "other camera of the rig"))
    for kind, label in legend:
        _marker(canvas, kind, x, y - 4, 4.5 if kind != "d" else 5.5)
        _text(canvas, label, x + 10, y, 0.4)
        x += 24 + cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)[0][0]
    save_image(canvas, path)
    return {"images": drawn, "size_px": (Wc, Hc)}


# ---------------------------------------------------------------------- slrigid report
@dataclass(frozen=True)
class RenderedFigure:
    """A figure drawn into memory: where it goes, what it shows (the HTML caption), its PNG."""

    path: Path
    caption: str
    png: bytes


@dataclass
class ReportFigures:
    """The paper's figures of one calibration, drawn (:func:`report_figures`), not yet written."""

    entries: list[dict] = field(default_factory=list)  # report.json "figures"
    table: list[dict] = field(default_factory=list)  # report.json "observations"
    rendered: list[RenderedFigure] = field(default_factory=list)
    drawn: dict = field(default_factory=dict)  # figure -> what its drawing function returned

    @property
    def paths(self) -> list[Path]:
        return [r.path for r in self.rendered]

    def outputs(self) -> list[Output]:
        """The PNGs as files of a set for ``io.atomic.write_outputs``."""
        return [png_bytes_output(r.path, r.png) for r in self.rendered]


def _rms_of(r: np.ndarray | None) -> float | None:
    if r is None:
        return None
    r = np.asarray(r, dtype=float)
    return float(np.sqrt(np.mean(r**2))) if r.size and np.all(np.isfinite(r)) else None


def report_figures(result, outdir, *, loocv: dict | None = None, loocv_source: str | None = None,
                   loocv_how: str = "", image_dirs: list[Path] | None = None) -> ReportFigures:
    """The three figures of a calibration, drawn into memory for ``outdir``:
    ``residual_clouds.png``, ``frames3d.png`` and one ``reprojections_NNN_<configuration>.png``
    per configuration (``<configuration>``: ``io.names.safe_stem`` of its id).

    ``loocv`` is a loocv.json already matched to ``result`` (:func:`.figdata.loocv_mismatch`)
    and ``loocv_source`` where it came from; without it the LOOCV panel shows ``loocv_how``.
    ``image_dirs``: folders the observations' image names are looked up in.
    """
    outdir = Path(outdir)
    out = ReportFigures()
    p = result.problem
    name = result.setup.name + ("" if not result.variant else f" ({result.variant})")
    table = observation_table(p)

    def add(file: str, caption: str, draw) -> dict:
        png, drawn = render_png(draw)
        out.rendered.append(RenderedFigure(inside(outdir, file), caption, png))
        return drawn

    # residual clouds
    start, opt = start_panel(result), optimum_panel(result)
    lo = loocv_panel_from_dict(loocv) if loocv is not None else missing_loocv_panel(loocv_how)
    panels = [start, opt, lo]
    shows = ("corner residuals (predicted - observed, px) per observation: points, convex "
             "hull and a numbered box at the mean; panels: after kinematic estimation, at "
             "the optimum, LOOCV prediction errors; each panel its own scale")
    out.drawn["residual_clouds"] = add(
        "residual_clouds.png", "residual clouds: " + shows,
        partial(draw_clouds, [(None, panels)], title=f"{name}: residuals per observation "
                "(numbers: the report's table)"))
    sources = {"start": "the solve's initial values (report.json only)",
               "optimum": "calibration.json residuals.all",
               "loocv": f"{loocv_source} pooled" if loocv is not None else None}
    out.entries.append({
        "file": "residual_clouds.png", "figure": "residual_clouds", "shows": shows,
        "panels": [{"kind": pn.kind, "title": pn.title, "printed": pn.rms_text(),
                    "rms_px_per_coordinate": pn.stats.get("rms_px_per_coordinate"),
                    "rms_px_per_point": pn.stats.get("rms_px_per_point"),
                    "n_points": pn.stats.get("n_points", 0), "source": sources[pn.kind],
                    **({"message": pn.message} if pn.message else {})} for pn in panels],
    })

    # observation table (the numbers of the figures)
    res0 = {c.index: c.residuals for c in start.clouds}
    res1 = {c.index: c.residuals for c in opt.clouds}
    res2 = {c.index: c.residuals for c in lo.clouds}
    for row in table:
        out.table.append({"index": row.index, "configuration": row.configuration,
                          "camera": row.camera, "target": row.target, "image": row.image,
                          "n_points": row.n_points,
                          "rms_px_per_coordinate_start": _rms_of(res0.get(row.index)),
                          "rms_px_per_coordinate_optimum": _rms_of(res1.get(row.index)),
                          "rms_px_per_coordinate_loocv": _rms_of(res2.get(row.index))})

    # frames in 3-D
    scenes = [frame_scene(result, "world"), frame_scene(result, "camera")]
    shows = ("every observation's camera frame (origin at the centre) and target frame "
             "(origin at its first point), x/y/z red/green/blue labelled with the "
             "observations; rigid links solid, measured links dashed; left the world "
             "view, right centred on a camera")
    out.drawn["frames3d"] = add(
        "frames3d.png", "frames in 3-D: " + shows,
        partial(draw_frames3d, scenes, title=f"{name}: camera and target frames of every "
                "observation (labels: observation numbers)"))
    out.entries.append({
        "file": "frames3d.png", "figure": "frames3d", "shows": shows,
        "views": [{"view": s.view, "reference": s.reference, "n_frames": len(s.frames),
                   "n_links": len(s.links), "axis_length": s.axis_length, "unit": s.unit,
                   **({"notes": s.notes} if s.notes else {})} for s in scenes],
    })

    # reprojections, one figure per configuration
    out.drawn["reprojections"] = []
    shows = ("observed corners (blue circles) and their reprojections at the optimum "
             "(red crosses) on each image of the configuration (a blank frame of the "
             "image size where the image is not found); other cameras of the rig "
             "inside the image as green diamonds")
    for fd in reprojection_data(result, image_dirs):
        file = f"reprojections_{fd.config:03d}_{safe_stem(fd.configuration)}.png"
        d = add(file, f"reprojections, configuration {fd.configuration}",
                partial(draw_reprojections, fd, title=f"{name}: configuration {fd.configuration}"))
        out.drawn["reprojections"].append(d)
        out.entries.append({
            "file": file, "figure": "reprojections", "configuration": fd.configuration,
            "observations": [im.index for im in fd.images],
            "images": [im.image or None for im in fd.images],
            "backgrounds": [x["background"] for x in d["images"]],
            "other_cameras": {str(im.index): [nm for nm, _ in im.others] for im in fd.images
                              if im.others},
            "shows": shows,
        })
    return out


def write_report_figures(result, outdir, *, replace: bool = True, **kw) -> ReportFigures:
    """:func:`report_figures` written into ``outdir`` on their own, all or none (``slrigid
    report`` writes them with the rest of its set instead)."""
    rf = report_figures(result, outdir, **kw)
    write_outputs(rf.outputs(), replace=replace)
    return rf


def figures_markdown(rf: ReportFigures) -> list[str]:
    """The report's observation table and figure list (markdown lines)."""
    L = ["## Observations", "",
         "Numbers (`#`) label the observations in every figure; `#` is also the fold index of "
         "loocv.json. RMS per coordinate [px].", "",
         "| # | configuration | camera | target | image | corners | RMS start | RMS optimum | "
         "RMS LOOCV |", "|---|---|---|---|---|---|---|---|---|"]

    def g(x):
        return "–" if x is None else f"{x:.4g}"

    for r in rf.table:
        L.append(f"| {r['index']} | {r['configuration']} | {r['camera']} | {r['target']} | "
                 f"{r['image'] or '–'} | {r['n_points']} | {g(r['rms_px_per_coordinate_start'])} | "
                 f"{g(r['rms_px_per_coordinate_optimum'])} | {g(r['rms_px_per_coordinate_loocv'])} |")
    L += ["", "## Figures", ""]
    for e in rf.entries:
        if e["figure"] == "reprojections":
            continue
        L += [f"### {e['figure']}", "", e["shows"] + ".", "", f"![{e['figure']}]({e['file']})", ""]
    rep = [e for e in rf.entries if e["figure"] == "reprojections"]
    if rep:
        L += ["### reprojections", "", rep[0]["shows"] + ".", ""]
        L += [f"- configuration {e['configuration']}: [{e['file']}]({e['file']})" for e in rep]
        L.append("")
    return L


__all__ = ["DPI", "RenderedFigure", "ReportFigures", "draw_clouds", "draw_frames3d",
           "draw_reprojections", "figures_markdown", "obs_colour", "report_figures",
           "write_report_figures"]

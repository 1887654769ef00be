"""analysis layer: PNG plots of the report (matplotlib, Agg backend: no display needed).

Each plot function writes one PNG to ``path`` (a file name or a binary stream; always PNG,
whatever the name) and frees its figure even when the write fails. The report draws into
memory (:func:`render_png`) and writes the bytes with the rest of its set
(:func:`png_bytes_output`, ``io.atomic.write_outputs``)."""

from __future__ import annotations

import io
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import BinaryIO, TypeVar

import numpy as np

from ..io.atomic import Output, verify_bytes, verify_png

T = TypeVar("T")


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path | BinaryIO, dpi: float | None = None,
                palette: bool = False) -> None:
    """Write ``fig`` as a PNG to ``path`` and close it: every matplotlib figure of the
    analysis layer is written here, the raster ones by :func:`save_image`.

    ``palette``: store it with 256 colours (a fast octree palette; 3-4x smaller for the
    many-coloured scatter figures, visually the same). A PNG that does not decode (a
    savefig that failed silently) is passed on as it is, for the writer's check to refuse."""
    plt = _plt()
    try:
        if not palette:
            fig.savefig(path, format="png", dpi=dpi if dpi is not None else "figure")
            return
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=dpi if dpi is not None else "figure")
    finally:
        plt.close(fig)
    data = buf.getvalue()
    try:
        from PIL import Image

        with Image.open(io.BytesIO(data)) as im:
            q = im.convert("RGB").quantize(colors=256, method=Image.Quantize.FASTOCTREE)
        out = io.BytesIO()
        q.save(out, format="PNG", optimize=True)
        data = out.getvalue()
    except (OSError, SyntaxError, ValueError):
        pass  # not a whole PNG: written unchanged, io.atomic's PNG check refuses it
    _write(data, path)


def _write(data: bytes, path: Path | BinaryIO) -> None:
    if isinstance(path, (str, Path)):
        with open(path, "wb") as fh:
            fh.write(data)
    else:
        path.write(data)


def save_image(canvas: np.ndarray, path: Path | BinaryIO) -> None:
    """Write a BGR uint8 array as a PNG (the one place the raster figures are written)."""
    import cv2

    ok, buf = cv2.imencode(".png", canvas, [cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:  # pragma: no cover - a uint8 array always encodes
        raise OSError(f"{path}: PNG encoding failed")
    _write(buf.tobytes(), path)


def render_png(draw: Callable[[BinaryIO], T]) -> tuple[bytes, T]:
    """Run ``draw(stream)`` (a plot function given a binary stream) into memory: ``(the PNG's
    bytes, what draw returned)``. The report draws each figure once so the same bytes go into
    the PNG file and into report.html."""
    buf = io.BytesIO()
    out = draw(buf)
    return buf.getvalue(), out


def png_bytes_output(path: str | Path, data: bytes) -> Output:
    """A PNG already drawn into memory, as one file of a set for ``io.atomic.write_outputs``:
    read back byte for byte and checked to be a whole PNG (a writer that fails silently on a
    full disk gives a truncated one)."""
    same = verify_bytes(data)

    def verify(tmp: Path) -> None:
        verify_png(tmp)
        same(tmp)

    return Output(Path(path), partial(_write, data), verify)


def _image_axes(ax, cam):
    W, H = cam.image_size
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)  # image rows grow downwards
    ax.set_aspect("equal")
    ax.set_xlabel("u [px]")
    ax.set_ylabel("v [px]")


def _image_figure(cam, n: int, size: float):
    """A figure of ``n`` image panels side by side (the image's aspect, the longer side
    ``size`` inch) and a colour bar at the right, laid out at fixed inch margins (a layout
    engine would take half the plot's time): ``(fig, [axes], colour bar axes)``."""
    plt = _plt()
    W, H = cam.image_size
    pw, ph = (size, size * H / W) if W >= H else (size * W / H, size)
    left, gap, top, bottom, cb, right = 0.75, 0.2, 0.4, 0.55, 0.16, 0.85
    fw, fh = n * (left + pw) + gap + cb + right, top + ph + bottom
    fig = plt.figure(figsize=(fw, fh), dpi=110)
    axes = [fig.add_axes(((left + k * (left + pw)) / fw, bottom / fh, pw / fw, ph / fh))
            for k in range(n)]
    cax = fig.add_axes(((n * (left + pw) + gap) / fw, bottom / fh, cb / fw, ph / fh))
    return fig, axes, cax


def residual_plot(cam, pts: np.ndarray, e: np.ndarray, path: Path | BinaryIO) -> None:
    """Residual vectors (predicted - observed) at the observed corners, scaled up."""
    W, _ = cam.image_size
    d = np.hypot(e[:, 0], e[:, 1])
    rms = float(np.sqrt(np.mean(d**2))) if len(d) else 1.0
    k = 0.03 * W / max(rms, 1e-12)  # an RMS-sized residual is drawn 3 % of the width long
    fig, (ax,), cax = _image_figure(cam, 1, 6.3)
    q = ax.quiver(pts[:, 0], pts[:, 1], k * e[:, 0], k * e[:, 1], d, angles="xy",
                  scale_units="xy", scale=1.0, cmap="viridis", width=0.0022)
    fig.colorbar(q, cax=cax, label="|residual| [px]")
    _image_axes(ax, cam)
    ax.set_title(f"{cam.name}: residual vectors x{k:.3g} ({len(d)} corners, "
                 f"RMS {rms:.3g} px per point)", fontsize=10)
    save_figure(fig, path)


def histogram_plot(cam, e: np.ndarray, sigma: float, path: Path | BinaryIO) -> None:
    """Per-coordinate residuals with the N(0, sigma) density of the noise estimate."""
    plt = _plt()
    x = e.ravel()
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
    lim = max(4 * sigma, float(np.max(np.abs(x))) if len(x) else 1.0)
    bins = np.linspace(-lim, lim, 61)
    # one polygon per histogram (stepfilled), not 60 bars: the same picture, drawn faster
    ax.hist(e[:, 0], bins=bins, alpha=0.55, density=True, label="x residuals",
            histtype="stepfilled")
    ax.hist(e[:, 1], bins=bins, alpha=0.55, density=True, label="y residuals",
            histtype="stepfilled")
    g = np.linspace(-lim, lim, 400)
    ax.plot(g, np.exp(-0.5 * (g / sigma) ** 2) / (sigma * np.sqrt(2 * np.pi)), "k-",
            label=f"N(0, {sigma:.3g} px)")
    ax.set_xlabel("residual [px] (predicted - observed)")
    ax.set_ylabel("density")
    ax.set_title(f"{cam.name}: {len(x)} residual coordinates, RMS {np.sqrt(np.mean(x**2)):.3g} px")
    ax.legend()
    fig.subplots_adjust(left=0.1, right=0.97, bottom=0.12, top=0.92)
    save_figure(fig, path)


def uncertainty_plot(cam, maps, pts: np.ndarray, unit: str, path: Path | BinaryIO) -> None:
    """Projection 1-sigma heat maps (log colour scale, shared) with the observed corners."""
    from matplotlib.colors import LogNorm

    sig = [m.sigma for m in maps]
    lo = max(min(float(np.min(s)) for s in sig), 1e-4)
    hi = max(float(np.max(s)) for s in sig)
    hi = min(max(hi, 1.01 * lo), 1e3 * lo)  # beyond 1000x the best, the colour saturates
    fig, axes, cax = _image_figure(cam, len(maps), 4.9)
    for ax, m, s in zip(axes, maps, sig, strict=True):
        im = ax.pcolormesh(m.u, m.v, np.clip(s, lo, hi), norm=LogNorm(lo, hi), cmap="magma_r",
                           shading="nearest")
        levels = [x for x in (0.05, 0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50, 100) if lo < x < hi]
        if levels:
            cs = ax.contour(m.u, m.v, s, levels=levels, colors="k", linewidths=0.6)
            ax.clabel(cs, fmt="%g", fontsize=7)
        ax.plot(pts[:, 0], pts[:, 1], ".", color="tab:cyan", markersize=1.5, alpha=0.6)
        _image_axes(ax, cam)
        where = "at infinity" if np.isinf(m.distance) else f"at {m.distance:.4g} {unit}"
        c = s[s.shape[0] // 2, s.shape[1] // 2]
        ax.set_title(f"{cam.name} {where}: centre {c:.3g} px, max {float(np.max(s)):.3g} px",
                     fontsize=9)
    fig.colorbar(im, cax=cax, label="projection 1-sigma [px]")
    save_figure(fig, path)

"""Every command that writes files, as data: how to prepare a sandbox for it, its argv, and
the files it writes. Shared by the output-safety and determinism families.

A writer's ``prepare(sb, ctx)`` fills ``sb.inputs`` (and ``sb.out`` for commands that read
OUTDIR) from the session caches in ``ctx`` (:class:`Ctx`), ``argv(sb)`` is its command line
without ``--force``, and ``outputs(sb)`` the files a successful run writes (each allowed to
change; :meth:`Writer.allow` registers them with the sandbox).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from harness import Sandbox, copy_tree, detect_setup, put_images, write_setup

FAST = ["--method", "fast", "--quiet"]


@dataclass
class Ctx:
    solved: Callable[[str], Sandbox]
    board_images: dict


@dataclass(frozen=True)
class Writer:
    name: str
    prepare: Callable[[Sandbox, Ctx], None]
    argv: Callable[[Sandbox], list]
    outputs: Callable[[Sandbox], list[Path]]

    def allow(self, sb: Sandbox) -> list[Path]:
        outs = self.outputs(sb)
        sb.allow(*outs)
        return outs


def _inputs(rig: str):
    def prep(sb: Sandbox, ctx: Ctx) -> None:
        copy_tree(ctx.solved(rig).inputs, sb.inputs)
    return prep


def relocate(sb: Sandbox) -> None:
    """Point ``sb.out/calibration.json``'s recorded inputs at the copies in ``sb.inputs``
    (same bytes, so the recorded SHA-256 still holds): the sandbox reads nothing outside."""
    path = sb.out / "calibration.json"
    cal = json.loads(path.read_text(encoding="utf-8"))
    cal["inputs"].update(setup=str(sb.setup), observations=str(sb.obs))
    path.write_text(json.dumps(cal, indent=1) + "\n", encoding="utf-8")


def _outdir(rig: str):
    def prep(sb: Sandbox, ctx: Ctx) -> None:
        copy_tree(ctx.solved(rig).inputs, sb.inputs)
        copy_tree(ctx.solved(rig).out, sb.out)
        relocate(sb)
    return prep


def _detect_prep(sb: Sandbox, ctx: Ctx) -> None:
    write_setup(sb.setup, detect_setup())
    put_images(sb.inputs / "images", ctx.board_images)


def _files(base: str, *names: str):
    def outs(sb: Sandbox) -> list[Path]:
        folder = sb.out if base == "out" else sb.named
        return [folder / n for n in names]
    return outs


#: the mono rig's report: the three documents, the paper's figures (one reprojection figure
#: per configuration, c00..c03) and camera1's three plots
REPORT_FILES = ("report.md", "report.json", "report.html", "residual_clouds.png", "frames3d.png",
                *(f"reprojections_{i:03d}_c{i:02d}.png" for i in range(4)),
                "camera1_residuals.png", "camera1_histogram.png", "camera1_uncertainty.png")
COMPARE_FILES = ("compare.json", "compare.md", "compare.png", "compare_clouds.png")

WRITERS: dict[str, Writer] = {w.name: w for w in [
    Writer("calibrate", _inputs("stereo"),
           lambda sb: ["calibrate", sb.setup, sb.obs, "-o", sb.out],
           _files("out", "calibration.json")),
    Writer("check-json", _inputs("stereo"),
           lambda sb: ["check", sb.setup, sb.obs, "--json", sb.named / "check.json"],
           _files("named", "check.json")),
    Writer("export-opencv", _outdir("stereo"),
           lambda sb: ["export", sb.out, "--format", "opencv"], _files("out", "opencv.yaml")),
    Writer("export-kalibr", _outdir("stereo"),
           lambda sb: ["export", sb.out, "--format", "kalibr"], _files("out", "camchain.yaml")),
    Writer("export-json", _outdir("stereo"),
           lambda sb: ["export", sb.out, "--format", "json"], _files("out", "cameras.json")),
    Writer("export-named", _outdir("stereo"),
           lambda sb: ["export", sb.out, "--format", "opencv", "-o", sb.named / "stereo.yaml"],
           _files("named", "stereo.yaml")),
    Writer("report", _outdir("mono"), lambda sb: ["report", sb.out],
           _files("out", *REPORT_FILES)),
    Writer("loocv", _inputs("stereo"),
           lambda sb: ["loocv", sb.setup, sb.obs, "-o", sb.out, *FAST],
           _files("out", "loocv.json")),
    Writer("compare", _inputs("stereo"),
           lambda sb: ["compare", sb.setup, sb.obs, "-o", sb.out, *FAST],
           _files("out", *COMPARE_FILES)),
    Writer("detect", _detect_prep,
           lambda sb: ["detect", sb.setup, sb.inputs / "images", "-o",
                       sb.named / "observations.json", "--quiet"],
           _files("named", "observations.json")),
    Writer("synth", lambda sb, ctx: None,
           lambda sb: ["synth", "stereo_pair", "--seed", "1", "-o", sb.out],
           _files("out", "setup.yaml", "observations.json", "truth.json")),
]}

def writer_files() -> list[tuple[str, str]]:
    """(writer name, output file name) for every output of every writer."""
    class _Names:  # a stand-in with the sandbox's folder attributes
        out = Path("out")
        named = Path("named")

    return [(w.name, p.name) for w in WRITERS.values() for p in w.outputs(_Names())]  # type: ignore[arg-type]

"""LOOCV (``slrigid.loocv``, exact and fast) timed against one solve of the same rig.

``python -m bench loocv-timing [--repeats N]``. Exact: one warm-started LM re-solve per left-out
observation; fast: one Gauss-Newton step per fold from the full optimum (Woodbury
downdate). Both in this process (``jobs=1``); the full solve is passed in (``full=``), so
the LOOCV figures exclude it.
"""

from __future__ import annotations

from .common import SHARED, med, timed

DATASETS = ("stereo_pair", "facing_devices", "spherical_gantry")


def available() -> bool:
    try:
        import slrigid.analysis.loocv  # noqa: F401
    except ImportError:
        return False
    return True


def run(repeats: int = 3, datasets=DATASETS) -> dict:
    import slrigid
    from slrigid.analysis.loocv import loocv

    rows = []
    for name in datasets:
        d = SHARED / name
        if not d.exists():
            continue
        setup = slrigid.load_setup(d / "setup.yaml")
        obs = slrigid.load_observations(d / "observations.json", setup)
        solve_s, solve_cpu, full, _ = timed(lambda s=setup, o=obs: slrigid.calibrate(s, o), repeats)
        row = {"dataset": name, "images": obs.n_observations, "solve_s": solve_s,
               "solve_cpu_s": solve_cpu}
        for method in ("fast", "exact"):
            n = repeats if method == "fast" else max(1, min(repeats, 2))
            t, c, res, _ = timed(lambda m=method, s=setup, o=obs, f=full: loocv(
                s, o, method=m, full=f, progress=False), n)
            row[method] = {"s": t, "cpu_s": c, "ratio": t / solve_s, "ratio_cpu": c / solve_cpu,
                           "rms": _stats(res), "predicted": len(res.predicted)}
        rows.append(row)
    return {"rows": rows, "repeats": repeats}


def _stats(res) -> float:
    return float(res.rms)


def markdown(data) -> str:
    out = ["## LOOCV timing against one solve", "",
           f"Command: `python -m bench loocv-timing --repeats {data['repeats']}`. "
           + __doc__.split("\n\n")[1].split(". ", 1)[1].replace("\n", " "), "",
           "| dataset | folds | one solve CPU s (wall) | fast LOOCV CPU s (x solve) |"
           " fast RMS/coord px | exact LOOCV CPU s (x solve) | exact RMS/coord px |",
           "|---|---|---|---|---|---|---|"]
    for r in data["rows"]:
        f, e = r["fast"], r["exact"]
        out.append(f"| {r['dataset']} | {r['images']} | {r['solve_cpu_s']:.3f} ({r['solve_s']:.3f})"
                   f" | {f['cpu_s']:.3f} (x{f['ratio_cpu']:.1f}) | {f['rms']:.4f} | "
                   f"{e['cpu_s']:.3f} (x{e['ratio_cpu']:.1f}) | {e['rms']:.4f} |")
    return "\n".join(out)


__all__ = ["available", "run", "markdown", "med"]

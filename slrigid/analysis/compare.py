"""analysis layer: compare competing rigidity models (setup variants) by leave-one-out CV.

For each variant: the full-solve residual, the pooled LOOCV prediction RMS
(:func:`slrigid.loocv.loocv`), the number of free parameters, and AIC/BIC. Variants are
then compared fold by fold: for two variants ``a`` and ``b`` and every observation ``i``
predicted under both, ``d_i = SSE_i(a) - SSE_i(b)`` (sum of squared prediction residuals of
fold ``i``, px^2). The difference of the pooled LOOCV mean squared errors is
``D = sum(d_i) / n`` (``n`` = residual coordinates of those folds), with standard error
``SE = sqrt(F) * sd(d_i) / n`` over the ``F`` paired folds, and ``z = D / SE`` is the paired
statistic. ``a`` is *significantly worse* than ``b`` when ``z > z_threshold`` (default 2).

Recommendation: the variant with the fewest effective parameters (free parameters minus
gauge freedoms) that is not significantly worse than the variant with the lowest LOOCV RMS.

AIC/BIC use the Gaussian log-likelihood with the noise variance profiled out, over the
``N`` residual coordinates: ``AIC = N ln(RSS/N) + 2k``, ``BIC = N ln(RSS/N) + k ln N``,
``k`` = effective free parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError, SolveError, UndeterminedError
from ..io.atomic import Output, png_output, write_outputs
from ..model.setup import Observations, Setup
from ..solve.options import SolveOptions
from .figdata import CloudPanel, loocv_panel_from_result, optimum_panel
from .figures import draw_clouds
from .loocv import LoocvResult, loocv

FORMAT = "slrigid-compare/1"


@dataclass
class VariantRow:
    variant: str
    loocv: LoocvResult | None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.loocv is not None and self.loocv.predicted != []

    def to_dict(self) -> dict:
        if self.loocv is None:
            return {"variant": self.variant, "error": self.error}
        lo, full = self.loocv, self.loocv.full
        res = full.residuals["all"]
        n_free = full.problem.n_free_parameters()
        k = n_free - full.gauge.dof
        N = 2 * full.problem.obs.n_points
        rss = N * res["rms_px_per_coordinate"] ** 2
        ll = N * math.log(max(rss, 1e-300) / N)
        sse = [f.sse for f in lo.predicted]
        n_coord = sum(len(f.residuals) for f in lo.predicted if f.residuals is not None)
        F = len(sse)
        mse = sum(sse) / n_coord if n_coord else float("nan")
        se_mse = math.sqrt(F) * float(np.std(sse, ddof=1)) / n_coord if F > 1 else float("nan")
        rms = math.sqrt(mse) if n_coord else float("nan")
        return {
            "variant": self.variant,
            "residual_rms_px_per_coordinate": res["rms_px_per_coordinate"],
            "loocv_rms_px_per_coordinate": rms,
            "loocv_rms_standard_error": se_mse / (2 * rms) if n_coord and rms > 0 else float("nan"),
            "loocv_pooled": lo.pooled,
            "n_free_parameters": n_free,
            "gauge_dof": full.gauge.dof,
            "n_effective_parameters": k,
            "n_residuals": N,
            "aic": ll + 2 * k,
            "bic": ll + k * math.log(N),
            "n_folds": len(lo.folds),
            "n_predicted": len(lo.predicted),
            "n_unpredictable": len(lo.unpredictable),
            "n_failed": len(lo.failed),
            "seconds": lo.timing.get("seconds_total"),
        }


def paired_difference(a: LoocvResult, b: LoocvResult) -> dict:
    """Fold-by-fold difference of LOOCV errors of ``a`` minus ``b`` (module docstring)."""
    fa = {f.index: f for f in a.predicted}
    fb = {f.index: f for f in b.predicted}
    common = sorted(set(fa) & set(fb))
    d = np.array([fa[i].sse - fb[i].sse for i in common], dtype=float)
    n = sum(len(r) for i in common if (r := fa[i].residuals) is not None)
    F = len(common)
    out: dict[str, float] = {"n_paired_folds": F, "n_coordinates": n}
    if F < 2 or n == 0:
        out.update(mse_difference=float("nan"), standard_error=float("nan"), z=float("nan"))
        return out
    D = float(d.sum() / n)
    se = float(math.sqrt(F) * np.std(d, ddof=1) / n)
    if se > 0:
        z = D / se
    else:
        z = 0.0 if D == 0 else math.copysign(math.inf, D)
    ra = math.sqrt(sum(fa[i].sse for i in common) / n)
    rb = math.sqrt(sum(fb[i].sse for i in common) / n)
    out.update(mse_difference=D, standard_error=se, z=z, rms_a=ra, rms_b=rb,
               folds_a_worse=int(np.sum(d > 0)))
    return out


@dataclass
class Comparison:
    """Outcome of :func:`compare`; ``to_dict()`` is ``compare.json``."""

    setup_name: str
    method: str
    rows: list[VariantRow]
    z_threshold: float
    table: list[dict] = field(default_factory=list)
    pairs: list[dict] = field(default_factory=list)
    best: str | None = None
    recommended: str | None = None
    conclusion: str = ""

    def to_dict(self) -> dict:
        return {
            "format": FORMAT,
            "setup": self.setup_name,
            "method": self.method,
            "z_threshold": self.z_threshold,
            "variants": self.table,
            "paired_differences": self.pairs,
            "best_loocv": self.best,
            "recommended": self.recommended,
            "conclusion": self.conclusion,
        }

    def markdown(self) -> str:
        head = ("| variant | residual RMS/coord px | LOOCV RMS/coord px | free params (eff.) | "
                "AIC | BIC | folds predicted / unpredictable / failed | vs best: dMSE px^2 ± SE (z) |\n"
                "|---|---|---|---|---|---|---|---|")
        lines = [head]
        vs = {p["a"]: p for p in self.pairs if p["b"] == self.best}
        for r in self.table:
            if "error" in r:
                lines.append(f"| {r['variant']} | failed: {r['error']} | | | | | | |")
                continue
            p = vs.get(r["variant"])
            cmp_ = "best" if r["variant"] == self.best else (
                f"{p['mse_difference']:+.4g} ± {p['standard_error']:.2g} ({p['z']:+.1f})" if p else "–")
            lines.append(
                f"| {r['variant']}{' (recommended)' if r['variant'] == self.recommended else ''} | "
                f"{r['residual_rms_px_per_coordinate']:.5f} | {r['loocv_rms_px_per_coordinate']:.5f} | "
                f"{r['n_free_parameters']} ({r['n_effective_parameters']}) | {r['aic']:.1f} | "
                f"{r['bic']:.1f} | {r['n_predicted']} / {r['n_unpredictable']} / {r['n_failed']} | {cmp_} |"
            )
        return "\n".join(lines)

    def summary(self) -> str:
        return f"slrigid compare: {self.setup_name} ({self.method} LOOCV)\n" + self.markdown() + \
            "\n" + self.conclusion

    def plot(self, path) -> None:
        """Write :meth:`plot_output` to ``path`` (atomically, replacing an existing file)."""
        write_outputs([self.plot_output(path)])

    def plot_output(self, path) -> Output:
        """``compare.png`` as one file of a set for ``io.atomic.write_outputs``."""
        return png_output(path, self._draw)

    def _draw(self, path) -> None:
        """Bar chart of residual and LOOCV RMS per variant, and paired differences vs the best."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        rows = [r for r in self.table if "error" not in r]
        names = [r["variant"] for r in rows]
        x = np.arange(len(rows))
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
        res = [r["residual_rms_px_per_coordinate"] for r in rows]
        lo = [r["loocv_rms_px_per_coordinate"] for r in rows]
        err = [r["loocv_rms_standard_error"] for r in rows]
        ax1.bar(x - 0.2, res, 0.4, label="residual (full solve)")
        ax1.bar(x + 0.2, lo, 0.4, yerr=err, capsize=4, label="LOOCV prediction")
        ax1.set_xticks(x, names, rotation=15)
        ax1.set_ylabel("RMS per coordinate [px]")
        if max(lo + res) > 20 * min(lo + res):
            ax1.set_yscale("log")
        ax1.set_title(f"{self.setup_name}: {self.method} LOOCV (recommended: {self.recommended})")
        ax1.legend()
        vs = {p["a"]: p for p in self.pairs if p["b"] == self.best}
        dd = [vs[n]["mse_difference"] if n in vs else 0.0 for n in names]
        se = [vs[n]["standard_error"] if n in vs else 0.0 for n in names]
        colors = ["tab:red" if n in vs and vs[n]["z"] > self.z_threshold else "tab:green" for n in names]
        ax2.bar(x, dd, yerr=[self.z_threshold * s for s in se], capsize=4, color=colors)
        ax2.axhline(0.0, color="k", lw=0.8)
        ax2.set_xticks(x, names, rotation=15)
        ax2.set_ylabel(f"LOOCV MSE minus best ({self.best}) [px²], ±{self.z_threshold:g} SE")
        if any(abs(v) > 0 for v in dd) and max(abs(v) for v in dd) > 100 * (
            min([abs(v) for v in dd if v != 0] or [1.0])
        ):
            ax2.set_yscale("symlog", linthresh=max(min([abs(v) for v in dd if v != 0]), 1e-6))
        ax2.set_title("paired fold-by-fold difference (red: significantly worse)")
        fig.tight_layout()
        try:
            fig.savefig(path, dpi=110, format="png")
        finally:
            plt.close(fig)

    def clouds_output(self, path) -> Output:
        """``compare_clouds.png`` (:meth:`clouds_plot`) as one file of a set for
        ``io.atomic.write_outputs``."""
        return png_output(path, self.clouds_plot)

    def clouds_plot(self, path) -> dict:
        """Residual clouds at the optimum and LOOCV prediction errors, one row per variant
        (the paper's model-variations figure; :func:`slrigid.analysis.figures.draw_clouds`).
        Returns what was drawn."""
        rows: list[tuple[str | None, list[CloudPanel]]] = []
        for r in self.rows:
            if r.loocv is None:
                why = r.error or "not solved"
                rows.append((r.variant, [CloudPanel("optimum", "at the optimum", [], why),
                                         CloudPanel("loocv", "LOOCV prediction errors", [], why)]))
                continue
            label = r.variant + (" (recommended)" if r.variant == self.recommended else "")
            rows.append((label, [optimum_panel(r.loocv.full), loocv_panel_from_result(r.loocv)]))
        return draw_clouds(rows, path, f"{self.setup_name}: residuals per observation, one row "
                           f"per variant ({self.method} LOOCV)")


def compare(
    setup: Setup,
    observations: Observations,
    variants: list[str] | None = None,
    *,
    method: str = "exact",
    jobs: int = 1,
    scheduler: str | None = None,
    scheduler_timeout: float = 10.0,
    from_scratch: bool = False,
    options: SolveOptions | None = None,
    z_threshold: float = 2.0,
    initial=None,
    progress: bool | None = None,
) -> Comparison:
    """LOOCV model comparison over setup variants (``"base"`` is the setup itself).

    ``variants`` defaults to ``base`` and every variant of the setup. A variant whose full
    solve fails or is undetermined is reported with its error and left out of the comparison. ``initial`` is
    an optional function ``problem -> initial values`` for each variant's full solve.
    """
    if variants is None:
        variants = ["base", *setup.variants]
    variants = [v.strip() for v in variants]
    if not variants or any(not v for v in variants):
        raise InputError("--variants: expected a comma-separated list of variant names")
    if len(set(variants)) != len(variants):
        raise InputError(f"--variants: repeated name in {','.join(variants)}")
    for v in variants:
        if v != "base" and v not in setup.variants:
            known = ", ".join(["base", *sorted(setup.variants)])
            raise InputError(f"--variants: {setup.source} has no variant {v!r} (known: {known})")
    if not (isinstance(z_threshold, (int, float)) and z_threshold > 0 and math.isfinite(z_threshold)):
        raise InputError(f"--z (z_threshold): expected a positive number, got {z_threshold!r}")
    rows = []
    for v in variants:
        try:
            lo = loocv(setup, observations, None if v == "base" else v, method=method, jobs=jobs,
                       scheduler=scheduler, scheduler_timeout=scheduler_timeout,
                       from_scratch=from_scratch, options=options,
                       initial=initial, progress=progress)
            rows.append(VariantRow(v, lo))
        except SolveError as e:
            rows.append(VariantRow(v, None, f"full solve failed: {e}"))
        except UndeterminedError as e:
            rows.append(VariantRow(v, None, f"undetermined: {e}"))
    cmp_ = Comparison(setup.name, method, rows, float(z_threshold))
    cmp_.table = [r.to_dict() for r in rows]
    good = [r for r in rows if r.ok]
    for a in good:
        for b in good:
            if a is not b:
                assert a.loocv is not None and b.loocv is not None  # ok rows
                cmp_.pairs.append({"a": a.variant, "b": b.variant,
                                   **paired_difference(a.loocv, b.loocv)})
    if not good:
        cmp_.conclusion = "no variant could be cross-validated"
        return cmp_
    info = {r["variant"]: r for r in cmp_.table if "error" not in r}
    best = min(good, key=lambda r: info[r.variant]["loocv_rms_px_per_coordinate"])
    cmp_.best = best.variant
    vs = {p["a"]: p for p in cmp_.pairs if p["b"] == best.variant}
    order = sorted(good, key=lambda r: (info[r.variant]["n_effective_parameters"],
                                        variants.index(r.variant)))
    for r in order:
        if r is best or not vs[r.variant]["z"] > z_threshold:
            cmp_.recommended = r.variant
            break
    words = []
    for r in order:
        if r is best:
            continue
        p = vs[r.variant]
        sig = "significantly worse" if p["z"] > z_threshold else "not significantly worse"
        words.append(
            f"{r.variant} ({info[r.variant]['n_effective_parameters']} parameters, LOOCV "
            f"{info[r.variant]['loocv_rms_px_per_coordinate']:.4g} px) is {sig} than {best.variant} "
            f"(dMSE {p['mse_difference']:+.3g} ± {p['standard_error']:.2g} px², z = {p['z']:+.2f} over "
            f"{p['n_paired_folds']} paired folds)"
        )
    cmp_.conclusion = (
        f"Lowest LOOCV RMS: {best.variant} "
        f"({info[best.variant]['loocv_rms_px_per_coordinate']:.4g} px per coordinate). "
        + ("; ".join(words) + ". " if words else "")
        + f"Recommended (simplest not significantly worse, z <= {z_threshold:g}): "
        f"{cmp_.recommended}."
    )
    return cmp_


__all__ = ["Comparison", "VariantRow", "compare", "paired_difference"]

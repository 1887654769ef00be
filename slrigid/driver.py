"""Robust solving: per-corner M-estimators and iterative outlier rejection.

Losses (``SolveOptions(loss="huber:1.5")``, CLI ``--loss huber:1.5``)
--------------------------------------------------------------------
``huber:K`` and ``cauchy:K`` are GTSAM's ``noiseModel.mEstimator.Huber`` / ``Cauchy`` with
threshold ``K`` [px], applied **per corner** to the Euclidean length ``s`` of the corner's
2-D residual (sigma 1 px): the cost is ``sum_j rho(s_j)``, exactly the cost of one GTSAM
factor per corner with ``noiseModel.Robust.Create(mEstimator, Isotropic.Sigma(2, 1))``.

A per-image factor with a GTSAM robust noise model would give one weight to all corners
of an image (from the norm of the image's stacked residual), so one bad corner would
down-weight its whole image and the good corners with it. slrigid keeps one factor per
image (40x faster than one factor per corner, BENCHMARKS.md) and robustifies inside it:
the factor returns ``r_j = g(s_j) e_j`` with ``g(s) = sqrt(2 rho(s)) / s`` so that
``0.5 |r_j|^2 = rho(s_j)``, and the exact Jacobian of ``r_j``,
``g J_j + (g'(s)/s) e_j (e_j^T J_j)``. Its gradient is the M-estimator's exact gradient
``rho'(s)/s J^T e``; its Gauss-Newton matrix is positive semi-definite (no Triggs
correction needed). ``huber:K:image`` selects the one-weight-per-image variant
(``gtsam.noiseModel.Robust`` on the per-image factor) for comparison.

Cauchy's cost is not convex: a Cauchy solve from scratch (no ``initial``) starts at the
Huber optimum with the same threshold (a note in the output says so).

Outlier rejection (``SolveOptions(reject=4.0)``, CLI ``--reject [K]``)
--------------------------------------------------------------------
Like mrcal's: solve; estimate the per-coordinate residual sigma robustly
(``1.4826 * median |e|`` over the coordinates of the corners currently kept); reject
every corner whose residual distance exceeds ``K`` sigma; re-solve from the previous
optimum on the kept corners; repeat until the set of rejected corners does not change
(each round re-tests every corner, so a corner wrongly rejected early comes back).
Under Gaussian noise a corner passes ``K`` sigma with probability ``exp(-K^2 / 2)``
(3.4e-4 at the default K = 4); sigma has a floor of 1e-3 px, so noiseless synthetic data
keep every corner. An image left with fewer than 4 corners is dropped as a
whole. The result lists every rejected corner (``CalibrationResult.rejected``,
``calibration.json`` key ``rejected``). See docs/robust.md.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial

import numpy as np

from .errors import InputError, SolveError
from .factors.reprojection import ReprojectionSpec, read_vals, reprojection_residual

LOSSES = ("huber", "cauchy")
MAD_TO_SIGMA = 1.4826  # sigma of a normal distribution / its median absolute deviation
MIN_CORNERS = 4  # an image keeping fewer corners is dropped
MIN_SIGMA = 1e-3  # [px] floor of the robust sigma: noiseless synthetic data keep every corner


@dataclass(frozen=True)
class Loss:
    """A per-corner (or per-image) M-estimator with threshold ``scale`` [px]."""

    kind: str
    scale: float
    per: str = "corner"  # "corner" or "image"

    def __str__(self) -> str:
        tail = ":image" if self.per == "image" else ""
        return f"{self.kind}:{self.scale:g}{tail}"

    # ------------------------------------------------------------ the functions
    def rho(self, s: np.ndarray) -> np.ndarray:
        """GTSAM's ``mEstimator.loss`` of residual lengths ``s`` >= 0 [px]."""
        s = np.asarray(s, dtype=float)
        k = self.scale
        if self.kind == "huber":
            return np.where(s <= k, 0.5 * s * s, k * s - 0.5 * k * k)
        return 0.5 * k * k * np.log1p((s / k) ** 2)

    def weight(self, s: np.ndarray) -> np.ndarray:
        """GTSAM's ``mEstimator.weight``: ``rho'(s) / s``."""
        s = np.asarray(s, dtype=float)
        k = self.scale
        if self.kind == "huber":
            return np.where(s <= k, 1.0, k / np.maximum(s, k))
        return k * k / (k * k + s * s)

    def g_h(self, s: np.ndarray):
        """``g(s) = sqrt(2 rho(s)) / s`` and ``h(s) = g'(s) / s`` (finite limits at 0)."""
        s = np.asarray(s, dtype=float)
        k = self.scale
        if self.kind == "huber":
            out = s > k
            ss = np.where(out, s, 2.0 * k)  # any value > k where unused
            q = np.sqrt(2.0 * k * ss - k * k)
            g = np.where(out, q / ss, 1.0)
            h = np.where(out, -k * (ss - k) / (ss**3 * q), 0.0)
            return g, h
        u = (s / k) ** 2
        small = u < 1e-4
        us = np.where(small, 1.0, u)
        L = np.log1p(us)
        g = np.where(small, 1.0 - u / 4.0, k * np.sqrt(L) / np.where(small, 1.0, s))
        # h = (rho' s - 2 rho) / (s^3 sqrt(2 rho)), rho' s - 2 rho = k^2 (u/(1+u) - log1p(u))
        num = k * k * (us / (1.0 + us) - L)
        den = np.where(small, 1.0, s) ** 3 * k * np.sqrt(L)
        h = np.where(small, (-0.5 + (2.0 / 3.0) * u) / (k * k), num / den)
        return g, h

    def gtsam_mestimator(self):
        import gtsam

        m = gtsam.noiseModel.mEstimator
        return (m.Huber if self.kind == "huber" else m.Cauchy).Create(self.scale)


def parse_loss(spec) -> Loss | None:
    """``None``/``"none"``/``"l2"`` -> None; ``"huber:1.5"``, ``"cauchy:2"``, ``"huber:1.5:image"``.

    Raises
    ------
    InputError
        Naming the bad part.
    """
    if spec is None or isinstance(spec, Loss):
        return spec
    text = str(spec).strip()
    if text.lower() in ("", "none", "l2", "squared"):
        return None
    parts = text.split(":")
    kind = parts[0].lower()
    if kind not in LOSSES:
        raise InputError(f"--loss {text}: unknown loss {parts[0]!r} (known: huber, cauchy, none; "
                         "e.g. huber:1.5, a threshold in px)")
    if len(parts) < 2 or not parts[1]:
        raise InputError(f"--loss {text}: give the threshold in px, e.g. {kind}:1.5")
    try:
        scale = float(parts[1])
    except ValueError:
        raise InputError(f"--loss {text}: threshold {parts[1]!r} is not a number") from None
    if not np.isfinite(scale) or scale <= 0:
        raise InputError(f"--loss {text}: the threshold must be a positive number of px")
    per = "corner"
    if len(parts) == 3:
        if parts[2] not in ("corner", "image"):
            raise InputError(f"--loss {text}: {parts[2]!r}: expected 'corner' or 'image'")
        per = parts[2]
    elif len(parts) > 3:
        raise InputError(f"--loss {text}: expected KIND:THRESHOLD[:corner|image]")
    return Loss(kind, scale, per)


# ---------------------------------------------------------------------- the factor
def robustify(e: np.ndarray, jac: dict | None, loss: Loss):
    """Per-corner robust residual ``r_j = g(s_j) e_j`` and its exact Jacobians.

    ``e`` is the stacked ``[u0, v0, u1, v1, ...]`` residual [px]; ``jac`` key -> (2N, d).
    ``0.5 |r|^2 = sum_j loss.rho(|e_j|)``.
    """
    E = e.reshape(-1, 2)
    s = np.hypot(E[:, 0], E[:, 1])
    g, h = loss.g_h(s)
    r = (E * g[:, None]).reshape(-1)
    if jac is None:
        return r, None
    n = len(s)
    out = {}
    hE = h[:, None] * E  # (N, 2)
    for k, J in jac.items():
        J3 = J.reshape(n, 2, -1)
        eJ = np.einsum("ni,nid->nd", E, J3)
        Jr = g[:, None, None] * J3 + hE[:, :, None] * eJ[:, None, :]
        out[k] = Jr.reshape(2 * n, -1)
    return r, out


def _robust_callback(spec: ReprojectionSpec, keys: list[int], loss: Loss, this, values, H):
    vals = read_vals(spec, values)
    want = H is not None
    e, jac = reprojection_residual(spec, vals, want)
    r, jr = robustify(e, jac, loss)
    if want:
        for i, k in enumerate(keys):
            H[i] = jr[k]
    return r


def make_robust_reprojection_factor(spec: ReprojectionSpec, loss: Loss):
    """A per-image reprojection factor with the loss per corner (or per image, GTSAM's)."""
    import gtsam

    from .factors.reprojection import make_reprojection_factor

    n = 2 * len(spec.image_points)
    if loss.per == "image":
        noise = gtsam.noiseModel.Robust.Create(
            loss.gtsam_mestimator(), gtsam.noiseModel.Isotropic.Sigma(n, 1.0)
        )
        return make_reprojection_factor(spec, noise=noise)
    keys = spec.keys
    noise = gtsam.noiseModel.Isotropic.Sigma(n, 1.0)
    return gtsam.CustomFactor(noise, keys, partial(_robust_callback, spec, keys, loss))


# ---------------------------------------------------------------------- rejection
def robust_sigma(e: np.ndarray) -> float:
    """Per-coordinate sigma from the median absolute residual coordinate."""
    e = np.asarray(e, dtype=float)
    return float(MAD_TO_SIGMA * np.median(np.abs(e))) if len(e) else 0.0


def _subset(obs, keep: dict):
    """Observations keeping, per (config, index), the corners where ``keep`` is True."""
    cfgs = []
    for ci, cfg in enumerate(obs.configurations):
        kept = []
        for oi, ob in enumerate(cfg.observations):
            m = keep[(ci, oi)]
            if m.sum() < MIN_CORNERS:
                continue
            kept.append(dataclasses.replace(ob, image_points=ob.image_points[m],
                                            target_points=ob.target_points[m]))
        cfgs.append(dataclasses.replace(cfg, observations=tuple(kept)))
    return dataclasses.replace(obs, configurations=tuple(cfgs))


def _map_values(src_problem, src_values: dict, dst_problem) -> dict:
    """Values by (role, name, config) from one problem to another (missing ones skipped)."""
    out = {}
    for v in dst_problem.variables:
        w = src_problem.var(v.role, v.name, v.config)
        if w is not None and w.key in src_values:
            out[v.key] = src_values[w.key]
    return out


def _all_residuals(full, res):
    """Residual (N, 2) of every corner of ``full``'s observations at ``res``'s optimum, or
    ``None`` for an observation whose variables no longer exist (its image was dropped)."""
    vals = _map_values(res.problem, res.values, full)
    out = {}
    for ref in full.refs:
        spec = full.spec(ref)
        if any(k not in vals for k in spec.keys):
            out[(ref.config, ref.index)] = None
            continue
        e, _ = reprojection_residual(spec, {k: vals[k] for k in spec.keys}, want_jac=False)
        out[(ref.config, ref.index)] = e.reshape(-1, 2)
    return out


def redescending(loss: Loss | None) -> bool:
    """True for losses whose cost is not convex (Cauchy): they get a Huber warm start."""
    return loss is not None and loss.kind == "cauchy"


def _once(setup, observations, variant, initial, gauge_at, opts):
    """``calibrate`` without the local-minimum restarts of ``slrigid.degeneracy.finish``.

    Its local-minimum test compares the raw residual RMS with a robust sigma, which gross
    outliers always fail: with a loss, or before rejection, that is the data, not a local
    minimum (the result keeps a warning instead of restarting and refusing). A hard
    failure (LM not converged, diverged) is retried once with the other LM damping.
    """
    from .solve.attempt import calibrate

    quiet = dataclasses.replace(opts, restart=False) if hasattr(opts, "restart") else opts
    try:
        return calibrate(setup, observations, variant, initial=initial, gauge_at=gauge_at,
                         options=quiet)
    except SolveError as first:
        if not getattr(opts, "restart", False):
            raise
        other = dataclasses.replace(quiet, diagonal_damping=not quiet.diagonal_damping)
        try:
            res = calibrate(setup, observations, variant, initial=initial, gauge_at=gauge_at,
                            options=other)
        except SolveError:
            raise first from None
        res.notes.append(f"restarted with the other LM damping: the first solve failed: {first}")
        return res


def _solve_warm(setup, observations, variant, initial, gauge_at, opts, loss):
    """One solve; a redescending loss from scratch starts at the Huber optimum (same K)."""
    if not (redescending(loss) and initial is None):
        return _once(setup, observations, variant, initial, gauge_at, opts)
    huber = Loss("huber", loss.scale, loss.per)
    warm = _once(setup, observations, variant, None, gauge_at,
                 dataclasses.replace(opts, loss=str(huber)))
    res = _once(setup, observations, variant, warm.values,
                gauge_at if gauge_at is not None else warm.initial, opts)
    res.initial = warm.initial
    res.notes = list(warm.notes) + [f"{loss} solve started at the {huber} optimum "
                                    f"({warm.solver['iterations']} LM iterations)"]
    return res


def calibrate_robust(setup, observations, variant=None, *, initial=None, gauge_at=None,
                     options=None, max_rounds: int = 10):
    """``calibrate`` with a warm-started redescending loss and/or outlier rejection.

    ``options.loss`` Cauchy without ``initial``: solved first with Huber at the same
    threshold, then with Cauchy from there. ``options.reject`` = K: iterative rejection at
    K sigma (module docstring). Returns the final :class:`~slrigid.solve.CalibrationResult`
    (solved on the kept corners; its residual statistics are over them) with ``rejected``
    (one dict per rejected corner: configuration, camera, target, image, corner index in
    the observation, residual [px] at the final optimum, reason) and ``rejection``
    (settings, sigma, rounds) filled in when rejection ran.
    """
    from .model.problem import Problem
    from .solve.attempt import SolveOptions

    opts = options or SolveOptions()
    loss = parse_loss(opts.loss)
    inner = dataclasses.replace(opts, reject=None)
    if opts.reject is None:
        return _explain(_solve_warm(setup, observations, variant, initial, gauge_at, inner, loss),
                        loss)
    try:
        k = float(opts.reject)
    except (TypeError, ValueError):
        raise InputError(f"--reject {opts.reject!r}: not a number of sigmas") from None
    if not np.isfinite(k) or k <= 0:
        raise InputError(f"--reject {opts.reject}: the threshold must be a positive number of sigmas")
    s = setup.with_variant(variant)
    first = _solve_warm(setup, observations, variant, initial, gauge_at, inner, loss)
    full = Problem.build(s, observations)
    shape = {(r.config, r.index): len(observations.configurations[r.config].observations[r.index]
                                      .image_points) for r in full.refs}
    keep = {key: np.ones(n, dtype=bool) for key, n in shape.items()}
    res = first
    history = []
    stable = False
    sigma = float("nan")
    for _round in range(max_rounds):
        E = _all_residuals(full, res)
        kept_e = [E[key][keep[key]].reshape(-1) for key in keep if E[key] is not None
                  and keep[key].sum() >= MIN_CORNERS]
        sigma = max(robust_sigma(np.concatenate(kept_e)) if kept_e else 0.0, MIN_SIGMA)
        new = {}
        for key, e in E.items():
            if e is None:  # image dropped and its variables gone: stays rejected
                new[key] = keep[key].copy()
                continue
            new[key] = np.hypot(e[:, 0], e[:, 1]) <= k * sigma
        n_rej = int(sum((~m).sum() for m in new.values()))
        history.append({"sigma_px_per_coordinate": sigma, "n_rejected": n_rej})
        if all(np.array_equal(new[key], keep[key]) for key in keep):
            stable = True
            break
        keep = new
        sub = _subset(observations, keep)
        seen = {ob.camera for cfg in sub.configurations for ob in cfg.observations}
        lost = [c.name for c in s.cameras if c.name not in seen]
        if lost:
            raise SolveError(f"outlier rejection at {k:g} sigma ({sigma:.3g} px) removed every "
                             f"image of camera(s) {', '.join(lost)}; the data do not fit the "
                             "model (check the setup) or K is too small")
        sp = Problem.build(s, sub)
        init = _map_values(res.problem, res.values, sp)
        missing = [v.label(sp) for v in sp.variables if v.key not in init]
        if missing:  # cannot happen (the kept problem's variables are a subset)
            raise SolveError(f"outlier rejection: no value for {', '.join(missing)}")
        g_at = _map_values(first.problem, gauge_at, sp) if gauge_at is not None else None
        res = _once(setup, sub, variant, init, g_at or None, inner)
    E = _all_residuals(full, res)
    rejected = []
    cfgs = observations.configurations
    for ref in full.refs:
        key = (ref.config, ref.index)
        m = keep[key]
        if m.all():
            continue
        ob = cfgs[ref.config].observations[ref.index]
        e = E[key]
        dropped = m.sum() < MIN_CORNERS
        for j in np.flatnonzero(~m | dropped):
            item = {"configuration": cfgs[ref.config].id, "camera": ref.camera,
                    "target": ref.target, "image": ob.image, "corner": int(j)}
            if e is not None:
                item["residual_px"] = [float(e[j, 0]), float(e[j, 1])]
                item["residual_norm_px"] = float(np.hypot(*e[j]))
            item["reason"] = ("residual" if not m[j] else
                              f"image left with fewer than {MIN_CORNERS} corners")
            rejected.append(item)
    res.rejected = rejected
    res.rejection = {"k_sigma": k, "sigma_px_per_coordinate": sigma,
                     "threshold_px_per_point": k * sigma, "rounds": len(history),
                     "stable": stable, "n_rejected": len(rejected),
                     "n_corners": int(sum(shape.values())), "loss": opts.loss or "none",
                     "history": history}
    res.notes = list(first.notes) + [
        f"outlier rejection: {len(rejected)} of {sum(shape.values())} corners rejected at "
        f"{k:g} x {sigma:.4g} px (robust per-coordinate sigma), {len(history)} round(s)"]
    if not stable:
        res.warnings.append(f"outlier rejection did not settle in {max_rounds} rounds; the last "
                            "round's rejections are reported")
    return _explain(res, loss)


def _explain(res, loss):
    """With a loss, residuals far above the noise floor are the outliers the loss is there
    for: say so instead of "local minimum suspected" (the test itself is unchanged)."""
    if loss is None:
        return res
    prefix = "local minimum suspected: "
    res.warnings = [f"with the robust loss {loss}, outliers remain in the residuals (a local "
                    f"minimum only if the inliers fit badly; --reject lists them): "
                    f"{w[len(prefix):]}" if w.startswith(prefix) else w for w in res.warnings]
    return res


__all__ = ["Loss", "parse_loss", "robustify", "make_robust_reprojection_factor",
           "calibrate_robust", "robust_sigma", "redescending"]

"""analysis layer: noise levels estimated from the data (variance-component estimation).

The residuals of a calibration fall into *groups*, each with one unknown or given noise level
``sigma_g``: the corners of the cameras (``sigma_px``), and for every noisy measured frame the
rotation and the translation of its measured poses (``sigma_rotation``, ``sigma_translation``)
or its encoder values (``sigma``). A group whose level is the word ``estimate`` in the setup is
estimated jointly with the calibration by Förstner's iteration (Förstner 1979; Koch 1999,
section 3.6; the same fixed point as Helmert's estimator): solve with the current levels, then
for every estimated group

    sigma_g^2  <-  e_g^T e_g / r_g,     r_g = n_g - tr(J_g C J_g^T) / sigma_g^2,

with ``e_g`` the group's ``n_g`` residuals (pixels; the prior residual ``Log(M^-1 X)``'s
rotation or translation part; ``q - q_measured``), ``J_g`` their Jacobian and ``C`` the
covariance of the estimate at the current levels; ``r_g`` is the group's *redundancy* (its
share of the degrees of freedom: ``sum_g r_g = n - u``). Repeated to a fixed point. Each
estimate is reported with its redundancy ``r_g``, its effective degrees of freedom ``dof``
(from the Helmert matrix of the estimated groups, :func:`effective_dof`: the groups share
their redundancy, so an estimate scatters more than ``chi^2(r_g)`` says) and the 95 %
interval of ``sigma_g`` from ``dof sigma_hat^2 / sigma^2 ~ chi^2(dof)``.

The solve only sees ratios: it runs in units of the corner noise (its reprojection factors
have sigma 1 px, every prior ``sigma_g / sigma_px``), so the optimum is that of the absolute
weights; the covariance is computed with the absolute levels (``Uncertainty`` with
``sigma = sigma_px`` on the problem with absolute prior sigmas).

One corner group covers all cameras (the solve has one pixel weight); with several cameras
their common ``sigma_px`` is reported for each of them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from ..driver import calibrate
from ..errors import InputError
from ..factors.priors import pose_pin_residual
from ..model.problem import Problem
from ..model.setup import Observations, Setup
from ..solve.options import SolveOptions
from ..solve.result import CalibrationResult
from .uncertainty import Uncertainty

MAX_ITERATIONS = 50
TOLERANCE = 1e-4  #: relative change of every estimated sigma at the fixed point
MIN_REDUNDANCY = 1.0  #: an estimated group with less redundancy than this is refused
FLOOR = 1e-3  #: an estimated level stops at FLOOR x its start level (a variance heading for 0)
DENSE_MAX_UNKNOWNS = 1500  #: effective dof by the dense Helmert matrix up to this many unknowns

_FILE_KEY = {"sigma_rotation": "sigma_rotation_deg", "sigma_translation": "sigma_translation"}


@dataclass
class NoiseGroup:
    """One noise group: ``frame`` '' for the corners; ``field`` the Joint field (``sigma``,
    ``sigma_rotation``, ``sigma_translation``) or ``sigma_px``."""

    frame: str
    field: str
    estimated: bool
    sigma: float  # px, rad or length unit
    n: int = 0
    ssr: float = 0.0
    redundancy: float = float("nan")
    dof: float = float("nan")  #: effective dof of the estimate (Helmert matrix), else redundancy
    floor: float = 0.0  #: lowest level the iteration may reach (FLOOR x the start level)
    rows: list[int] = dataclasses.field(default_factory=list, repr=False)  #: its rows of Uncertainty.J

    @property
    def file_key(self) -> str:
        if self.field == "sigma_px":
            return "sigma_px"
        if self.field == "sigma":
            return "sigma"
        return _FILE_KEY[self.field]

    def interval_95(self) -> list[float] | None:
        """95 % interval of sigma (internal units) from ``dof sigma_hat^2 / sigma^2 ~
        chi^2(dof)`` (``dof``: the effective dof, or the redundancy where not computed)."""
        from scipy.stats import chi2

        r = self.dof if math.isfinite(self.dof) else self.redundancy
        if not self.estimated or not r >= MIN_REDUNDANCY or self.sigma <= self.floor:
            return None  # not estimated by the data (a level at its floor): no interval
        return [self.sigma * math.sqrt(r / chi2.ppf(0.975, r)),
                self.sigma * math.sqrt(r / chi2.ppf(0.025, r))]

    def predictive_sigma(self) -> float:
        """The level the uncertainty block uses. For a level estimated on ``dof`` = nu > 2:
        ``sigma_hat sqrt(nu / (nu - 2))`` = sqrt(E[sigma^2 | sigma_hat]) when
        ``nu sigma_hat^2 / sigma^2 ~ chi^2(nu)`` and the prior on log sigma is flat: the
        estimate's own scatter carried into the error bars (an error divided by a sigma
        estimated on nu dof is Student-t, of variance nu / (nu - 2)). Given levels, levels
        at their floor and nu <= 2 (no finite predictive variance; fit_noise warns): the
        level itself."""
        nu = self.dof if math.isfinite(self.dof) else self.redundancy
        if not self.estimated or self.sigma <= self.floor or not nu > 2:
            return self.sigma
        return self.sigma * math.sqrt(nu / (nu - 2.0))


@dataclass
class NoiseFit:
    """A calibration with its noise levels: the result (absolute prior sigmas), its
    uncertainty at the predictive levels (``NoiseGroup.predictive_sigma``) and at the
    estimated ones, the groups and the iterations."""

    result: CalibrationResult
    uncertainty: Uncertainty  #: at the predictive levels: the uncertainty block's
    groups: list[NoiseGroup]
    iterations: int
    converged: bool
    history: list[list[float]] = field(default_factory=list)
    #: at the estimated levels: the covariance the redundancies and dof were computed with
    estimation: Uncertainty | None = None

    @property
    def sigma_px(self) -> float:
        return next(g.sigma for g in self.groups if g.field == "sigma_px")

    def to_dict(self) -> dict:
        """The ``noise`` block of calibration.json."""
        def entry(g: NoiseGroup, conv) -> dict:
            d: dict = {"value": conv(g.sigma), "source": "estimated" if g.estimated else "given"}
            if g.estimated:
                iv = g.interval_95()
                d["dof"] = float(g.dof if math.isfinite(g.dof) else g.redundancy)
                d["redundancy"] = float(g.redundancy)
                d["interval_95"] = None if iv is None else [conv(x) for x in iv]
                d["uncertainty_value"] = conv(g.predictive_sigma())
                d["n_residuals"] = g.n
            return d

        setup = self.result.setup
        out: dict = {"method": "variance-component estimation, Förstner's iteration "
                               "(Förstner 1979; Koch 1999): sigma_g^2 = e_g'e_g / r_g",
                     "iterations": self.iterations, "converged": self.converged,
                     "cameras": {}, "frames": {}}
        for g in self.groups:
            if g.field == "sigma_px":
                for c in setup.cameras:
                    out["cameras"][c.name] = {"sigma_px": entry(g, float)}
                if len(setup.cameras) > 1:
                    out["cameras_note"] = "one corner noise level for all cameras"
                continue
            j = setup.frame(g.frame).joint
            deg = g.field == "sigma_rotation" or (g.field == "sigma" and j.type == "revolute")
            key = "sigma_deg" if (g.field == "sigma" and deg) else g.file_key
            conv = (lambda x: float(np.degrees(x))) if deg else float
            out["frames"].setdefault(g.frame, {})[key] = entry(g, conv)
        return out


def needs_noise_fit(setup: Setup) -> bool:
    """True when the setup (variant applied) has a noisy measured pose or an ``estimate``."""
    return any(f.joint.noisy_pose or f.joint.estimate for f in setup.frames)


def _groups(s: Setup, obs: Observations, sigma_px: float | None) -> list[NoiseGroup]:
    out = [NoiseGroup("", "sigma_px", sigma_px is None, 1.0 if sigma_px is None else sigma_px,
                      floor=FLOOR * 1.0)]
    scale = _length_scale(s, obs)
    for f in s.frames:
        j = f.joint
        fields = (("sigma_rotation", "sigma_translation") if j.noisy_pose
                  else ("sigma",) if j.is_scalar_joint and (j.sigma is not None or j.estimate)
                  else ())
        for name in fields:
            est = name in j.estimate
            start = {"sigma_rotation": math.radians(0.01), "sigma_translation": 1e-4 * scale,
                     "sigma": math.radians(0.01) if j.type == "revolute" else 1e-4 * scale}[name]
            out.append(NoiseGroup(f.name, name, est, start if est else float(getattr(j, name)),
                                  floor=FLOOR * start))
    return out


def _length_scale(s: Setup, obs: Observations) -> float:
    """A typical length of the rig: the median distance of the measured poses from their
    parents (start of the translation noise levels), 1 without any."""
    d = [float(np.linalg.norm(np.asarray(c.measured[f.name])[:3, 3]))
         for f in s.frames if f.joint.type == "measured"
         for c in obs.configurations if f.name in c.measured]
    d = [x for x in d if x > 0]
    return float(np.median(d)) if d else 1.0


def _with_sigmas(s: Setup, groups: list[NoiseGroup], unit: float) -> Setup:
    """The setup with every group's sigma divided by ``unit`` (1: absolute levels)."""
    over: dict[str, dict] = {}
    for g in groups:
        if g.frame:
            over.setdefault(g.frame, {})[g.field] = g.sigma / unit
    frames = tuple(dataclasses.replace(f, joint=dataclasses.replace(f.joint, **over[f.name]))
                   if f.name in over else f for f in s.frames)
    return dataclasses.replace(s, frames=frames)


def with_start_levels(setup: Setup, observations: Observations,
                      variant: str | None = None) -> Setup:
    """The setup (variant applied) with every ``estimate`` level at its start value: for
    what does not depend on the levels (the determinacy check)."""
    s = setup.with_variant(variant)
    return _with_sigmas(s, [g for g in _groups(s, observations, 1.0) if g.estimated], 1.0)


def _where(s: Setup, g: NoiseGroup, variant: str | None = None) -> str:
    """The file and key of a group's level: ``frames[i].joint.KEY``, or
    ``variants.V.FRAME.KEY`` when the variant ``V`` sets that frame's joint."""
    i = s.frame_names.index(g.frame)
    key = g.file_key
    if g.field == "sigma" and s.frames[i].joint.type == "revolute":
        key = "sigma_deg"
    if variant not in (None, "base") and g.frame in s.variants.get(variant, {}):
        return f"{s.source}: variants.{variant}.{g.frame}.{key}"
    return f"{s.source}: frames[{i}].joint.{key}"


def _residuals_and_traces(u: Uncertainty, groups: list[NoiseGroup]) -> None:
    """Each group's ``n``, ``ssr`` and redundancy at the solve ``u`` (absolute levels)."""
    p = u.problem
    schur = u.schur()
    sig_c = u.sigma
    by: dict[tuple[str, str], NoiseGroup] = {(g.frame, g.field): g for g in groups}
    corners = by[("", "sigma_px")]
    # reprojection rows: one block of rows per observation
    J = u.J.tocsr()
    tr_c, r0 = 0.0, 0
    for e in u.obs_residuals:
        tr_c += _trace(schur, J[r0:r0 + len(e)]) / sig_c**2
        r0 += len(e)
    corners.n, corners.ssr = int(r0), float(u.e @ u.e)
    corners.rows = list(range(r0))
    corners.redundancy = corners.n - tr_c
    # prior rows (whitened with the absolute levels): encoder values, then robot poses
    for g in groups[1:]:
        g.n, g.ssr, g.redundancy, g.rows = 0, 0.0, 0.0, []
    for v in p.variables:
        j = p.setup.frame(v.name).joint
        cfg = p.obs.configurations[v.config_index] if v.config is not None else None
        if v.role == "value" and j.value == "measured" and j.sigma is not None:
            assert cfg is not None
            g = by[(v.name, "sigma")]
            d = float(u.values[v.key]) - float(cfg.measured[v.name])
            g.n += 1
            g.ssr += d * d
            g.redundancy += 1.0 - _trace(schur, J[r0:r0 + 1])
            g.rows.append(r0)
            r0 += 1
    for v in p.variables:
        if v.role != "measured":
            continue
        assert v.config is not None
        M = np.asarray(p.obs.configurations[v.config].measured[v.name], float)
        xi, _ = pose_pin_residual(M, np.arange(6), u.values[v.key], _gtsam())
        for part, rows in (("sigma_rotation", slice(0, 3)), ("sigma_translation", slice(3, 6))):
            g = by[(v.name, part)]
            g.n += 3
            g.ssr += float(xi[rows] @ xi[rows])
            g.redundancy += 3.0 - _trace(schur, J[r0 + rows.start:r0 + rows.stop])
            g.rows.extend(range(r0 + rows.start, r0 + rows.stop))
        r0 += 6


def effective_dof(u: Uncertainty, groups: list[NoiseGroup],
                  max_unknowns: int = DENSE_MAX_UNKNOWNS) -> str:
    """Set each estimated group's ``dof`` from the Helmert matrix of the estimated groups
    (Förstner 1979; Koch 1999, section 3.6): with ``R = I - A`` the whitened residuals'
    covariance (``A = Jw C Jwᵀ``), ``H_gh = tr(R_gh R_hg)``, i.e.
    ``H_gg = n_g - 2 tr(C N_g) + tr((C N_g)^2)``, ``H_gh = tr(C N_g C N_h)`` with
    ``N_g = Jw_gᵀ Jw_g``; the estimates' normalised covariance is ``2 H^-1``, so the
    effective (Satterthwaite) dof is ``1 / (H^-1)_gg``: below the redundancy ``r_g`` when
    the groups share their redundancy (robot poses and corners explain the same unknowns).
    Dense in the unknowns: with more than ``max_unknowns`` free columns the redundancy is
    kept as the dof. Returns how the dof were found, in words (for the notes)."""
    for g in groups:
        if g.estimated:
            g.dof = g.redundancy
    # a level at its floor is not estimated by the data: left out of the matrix
    est = [g for g in groups if g.estimated and g.sigma > g.floor]
    if not est:
        return "none estimated by the data"
    if u.n_cols > max_unknowns:
        return (f"the redundancies ({u.n_cols} unknowns: too many for the dense Helmert "
                "matrix)")
    C = np.linalg.pinv(u._hessian().toarray(), hermitian=True)
    J = u.J.tocsr()
    CN = []
    for g in est:
        B = J[g.rows].toarray() / (u.sigma if g.field == "sigma_px" else 1.0)
        CN.append(C @ (B.T @ B))
    k = len(est)
    H = np.empty((k, k))
    for a in range(k):
        for b in range(a, k):
            t = float(np.sum(CN[a] * CN[b].T))  # tr(CN_a CN_b)
            H[a, b] = H[b, a] = t
        H[a, a] += est[a].n - 2.0 * float(np.trace(CN[a]))
    Hi = np.linalg.inv(H)
    dof = [float(1.0 / Hi[a, a]) if Hi[a, a] > 0 else float("nan") for a in range(k)]
    if not all(0 < d <= g.redundancy * (1 + 1e-6) for d, g in zip(dof, est, strict=True)):
        return "the redundancies (the Helmert matrix is ill-conditioned)"
    for d, g in zip(dof, est, strict=True):
        g.dof = d
    return "effective, from the Helmert matrix"


def _gtsam():
    import gtsam

    return gtsam


def _trace(schur, rows) -> float:
    """``tr(J C J^T)`` of a few Jacobian rows (sparse), by the Schur covariance."""
    cols = np.unique(rows.tocoo().col)
    if len(cols) == 0:
        return 0.0
    Jd = rows[:, cols].toarray()
    cov = schur.quadratic({0: (cols, Jd[:, None, :])}, Jd.shape[0], 1)
    return float(cov[:, 0, 0].sum())


def _uncertainty(res: CalibrationResult, sigma_px: float, observations: Observations) -> Uncertainty:
    """The uncertainty of ``res`` at corner noise ``sigma_px``; InputError (exit 2) where it
    cannot be computed (no degrees of freedom left)."""
    u = Uncertainty(res, sigma=sigma_px)
    if u.error:
        raise InputError(f"{observations.source}: noise estimation: {u.error}")
    return u


def fit_noise(setup: Setup, observations: Observations, variant: str | None = None, *,
              options: SolveOptions | None = None, sigma_px: float | None = None,
              max_iterations: int = MAX_ITERATIONS, tolerance: float = TOLERANCE) -> NoiseFit:
    """Calibrate with every ``estimate`` noise level estimated (module docstring).

    ``sigma_px``: the corner noise if known (else estimated, as always). Raises
    :class:`InputError` (exit 2) for an estimated group without redundancy, naming the file
    and key.
    """
    s = setup.with_variant(variant)
    groups = _groups(s, observations, sigma_px)
    for g in groups:
        if g.estimated and g.frame:
            n_cfg = sum(1 for c in observations.configurations if g.frame in c.measured)
            if n_cfg < 2:
                raise InputError(f"{_where(s, g, variant)}: 'estimate' needs the measurement in at least "
                                 f"2 configurations to have redundancy, found {n_cfg}; give a "
                                 "number")
    values = None
    history: list[list[float]] = []
    converged = False
    n_solves = 0
    u = res = None
    for _ in range(max_iterations):
        n_solves += 1
        corners = groups[0]
        res = calibrate(_with_sigmas(s, groups, corners.sigma), observations, None,
                        initial=values, options=options)
        values = res.values
        absolute = _with_sigmas(s, groups, 1.0)
        res = dataclasses.replace(res, problem=Problem.build(absolute, res.problem.obs),
                                  variant=variant, cache={})
        u = _uncertainty(res, corners.sigma, observations)
        _residuals_and_traces(u, groups)
        change = 0.0
        for g in groups:
            if not g.estimated:
                continue
            # a start level far too small leaves a group little redundancy: the update
            # raises the level, and the redundancy with it (tested once converged)
            # a level heading for 0 (the data explain the group's residuals by the other
            # groups: a "negative variance component") stops at its floor, and the fit
            # then reports itself not converged, naming the group
            new = max(math.sqrt(max(g.ssr / max(g.redundancy, 1e-9), 0.0)), g.floor)
            change = max(change, abs(new / g.sigma - 1.0))
            g.sigma = new
        history.append([g.sigma for g in groups])
        if change < tolerance:
            converged = not any(g.estimated and g.sigma <= g.floor for g in groups)
            break
    assert res is not None and u is not None
    for g in groups:
        if converged and g.estimated and not g.redundancy >= MIN_REDUNDANCY:
            raise InputError(
                f"{_where(s, g, variant) if g.frame else observations.source + ': corners'}: "
                f"'estimate': the data leave this group no redundancy (r = "
                f"{g.redundancy:.3g} of {g.n} residuals): its noise cannot be estimated; "
                "give a number")
    # the result and uncertainty at the final levels (one more solve if they moved)
    if not converged or change > 0:
        res = calibrate(_with_sigmas(s, groups, groups[0].sigma), observations, None,
                        initial=values, options=options)
        res = dataclasses.replace(res, problem=Problem.build(_with_sigmas(s, groups, 1.0),
                                                             res.problem.obs),
                                  variant=variant, cache={})
        u = _uncertainty(res, groups[0].sigma, observations)
        _residuals_and_traces(u, groups)
    how = effective_dof(u, groups)
    at_estimate = u
    # the error bars at the predictive levels (NoiseGroup.predictive_sigma): the solution
    # stays the one at the estimated levels
    predictive = [dataclasses.replace(g, sigma=g.predictive_sigma()) for g in groups]
    if any(p.sigma != g.sigma for p, g in zip(predictive, groups, strict=True)):
        at_levels = dataclasses.replace(res, problem=Problem.build(
            _with_sigmas(s, predictive, 1.0), res.problem.obs), cache={})
        u = _uncertainty(at_levels, predictive[0].sigma, observations)
    est = ", ".join(f"{g.frame or 'corners'} {g.file_key}" for g in groups if g.estimated)
    res.notes.append(f"noise levels: {est or 'none'} estimated by Förstner's variance-component "
                     f"iteration ({n_solves} solves, warm-started; converged: {converged}); the "
                     "uncertainty block uses each estimated level raised by sqrt(dof / (dof - 2)) "
                     f"for the scatter of its estimate (noise.*.uncertainty_value); dof: {how}")
    for g in groups:
        nu = g.dof if math.isfinite(g.dof) else g.redundancy
        if g.estimated and g.sigma > g.floor and not nu > 2:
            res.warnings.append(
                f"noise levels: {g.frame or 'corners'} {g.file_key} is estimated on {nu:.3g} "
                "degrees of freedom (<= 2): the error bars that rest on it are too small by an "
                "unknown factor (more configurations, or give a number)")
    if not converged:
        res.warnings.append(
            f"noise levels: the variance-component iteration did not converge in {n_solves} "
            "solves (a level heading for 0 stops at its floor: the data leave it too little "
            "redundancy; give a number for it; " + ", ".join(
                f"{g.frame or 'corners'} {g.file_key} r = {g.redundancy:.3g}"
                for g in groups if g.estimated) + "); the levels reached are used")
    u.sigma_given = not groups[0].estimated
    res.cache.setdefault("uncertainty", {})[groups[0].sigma] = u
    fit = NoiseFit(res, u, groups, n_solves, converged, history, estimation=at_estimate)
    res.cache["noise"] = fit
    return fit


__all__ = ["NoiseFit", "NoiseGroup", "fit_noise", "needs_noise_fit", "with_start_levels"]

"""analysis layer: are the error bars honest? Calibrate two disjoint halves and compare.

The configurations are split in two halves A and B (``even-odd``: by index; ``random``: a
seeded permutation, cut in the middle). Each half is calibrated on its own, with the noise
levels the setup says (numbers, or ``estimate``: ``analysis.vce``), and every quantity the
two halves share is compared: each rigid frame's pose ``parent_T_child``, each joint gain,
each camera's free intrinsics. Casual and measured poses and joint values belong to single
configurations and are not shared; quantities the gauge moves are left out.

For a pose the difference is taken as the uncertainty reports poses (``POSE_COMPONENTS``):
``[Log(R_B R_A^T), t_B - t_A]``, the rotation in the parent frame then the translation. Each
component's ``z = d / sqrt(sigma_A^2 + sigma_B^2)``: the halves are independent, so with
honest error bars ``z ~ N(0, 1)``. Overall:

- ``mean_z2``, the mean of the ``k`` z^2, with its 95 % band under honest error bars. The
  z of one pose are correlated, which widens the spread of their mean square: with ``P``
  the correlation matrix of the differences, ``sum z^2`` is a sum of ``lambda_i chi^2(1)``
  (``lambda`` the eigenvalues of ``P``; mean ``k``, variance ``2 tr(P^2)``); the band is
  the 2.5 / 97.5 % quantiles of that sum over ``k``, from a seeded simulation (200 000
  draws; ``chi^2(k) / k`` for independent components, also reported as
  ``mean_z2_band_95_independent``);
- the chi^2 test: ``d^T (C_A + C_B)^-1 d`` over all ``k`` components with their joint
  covariances, ``chi^2(k)`` under honest error bars, its two-sided p-value;
- the verdict, from the test at 5 %: "error bars consistent", or "error bars too small by
  about xF" with ``F = sqrt(chi2 / k)`` (too large: likewise).

A half whose data leave some unknown undetermined (``analysis.check``) is refused in words.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ..driver import calibrate
from ..errors import InputError
from ..geometry import so3_log
from ..model.setup import Observations, Setup
from ..solve.options import SolveOptions
from .check import check
from .uncertainty import POSE_COMPONENTS, Uncertainty, uncertainty_of
from .vce import fit_noise, needs_noise_fit, with_start_levels

SPLITS = ("even-odd", "random")
ALPHA = 0.05  #: level of the chi^2 test
BAND_DRAWS = 200_000  #: draws of the seeded simulation of the mean z^2 band


@dataclass
class Compared:
    """One compared quantity: components, both estimates, difference, combined sigma, z."""

    name: str  # e.g. "frame camera", "intrinsics camera", "scale arm"
    components: list[str]
    a: np.ndarray
    b: np.ndarray
    d: np.ndarray
    sigma: np.ndarray

    @property
    def z(self) -> np.ndarray:
        return self.d / self.sigma

    def to_dict(self) -> dict:
        return {"components": self.components, "estimate_a": self.a.tolist(),
                "estimate_b": self.b.tolist(), "difference": self.d.tolist(),
                "sigma_combined": self.sigma.tolist(), "z": self.z.tolist()}


@dataclass
class ConsistencyResult:
    setup: str
    variant: str
    split: str
    seed: int | None
    halves: tuple[list[str], list[str]]
    quantities: list[Compared] = field(default_factory=list)
    chi2: float = float("nan")
    k: int = 0
    noise: tuple[dict | None, dict | None] = (None, None)
    left_out: list[str] = field(default_factory=list)
    #: eigenvalues of the differences' correlation matrix P (None: taken independent)
    eigenvalues: np.ndarray | None = None

    @property
    def mean_z2(self) -> float:
        z = np.concatenate([q.z for q in self.quantities]) if self.quantities else np.zeros(0)
        return float(np.mean(z**2)) if len(z) else float("nan")

    def band(self) -> list[float]:
        """95 % band of mean z^2 with the components' correlations (module docstring):
        quantiles of ``sum lambda_i chi^2(1) / k`` by a seeded simulation; without the
        eigenvalues the independent band."""
        lam = self.eigenvalues
        if lam is None or len(lam) == 0:
            return self.band_independent()
        lam = np.clip(np.asarray(lam, float), 0.0, None)
        if np.allclose(lam, 1.0, rtol=0, atol=1e-9):
            return self.band_independent()
        if "_band" not in self.__dict__:
            rng = np.random.default_rng(0)
            draws = int(max(20000, min(BAND_DRAWS, 2e7 // len(lam))))
            q = rng.chisquare(1.0, (draws, len(lam))) @ lam / len(lam)
            self.__dict__["_band"] = [float(x) for x in np.quantile(q, [0.025, 0.975])]
        return list(self.__dict__["_band"])

    def band_independent(self) -> list[float]:
        """95 % band of mean z^2 for independent components: ``chi^2(k) / k``."""
        from scipy.stats import chi2

        return [float(chi2.ppf(0.025, self.k) / self.k), float(chi2.ppf(0.975, self.k) / self.k)]

    @property
    def p_value(self) -> float:
        from scipy.stats import chi2

        lo, hi = chi2.cdf(self.chi2, self.k), chi2.sf(self.chi2, self.k)
        return float(min(1.0, 2 * min(lo, hi)))

    @property
    def factor(self) -> float:
        """How many times the reported sigmas would have to grow to be consistent."""
        return float(np.sqrt(self.chi2 / self.k))

    @property
    def verdict(self) -> str:
        if self.p_value >= ALPHA:
            return "error bars consistent"
        if self.factor > 1:
            return f"error bars too small by about x{self.factor:.2g}"
        return f"error bars too large by about x{1 / self.factor:.2g}"

    def to_dict(self) -> dict:
        return {
            "format": "slrigid-consistency/1",
            "setup": self.setup, "variant": self.variant, "split": self.split,
            "seed": self.seed,
            "halves": {"a": self.halves[0], "b": self.halves[1]},
            "quantities": {q.name: q.to_dict() for q in self.quantities},
            "left_out": self.left_out,
            "overall": {"n_components": self.k, "mean_z2": self.mean_z2,
                        "mean_z2_band_95": self.band(),
                        "mean_z2_band_95_independent": self.band_independent(),
                        "chi2": self.chi2,
                        "chi2_dof": self.k, "p_value": self.p_value,
                        "sigma_factor": self.factor, "verdict": self.verdict},
            "noise": {"a": self.noise[0], "b": self.noise[1]},
        }

    def summary(self) -> str:
        lines = [f"slrigid consistency: {self.setup} ({self.variant}), split {self.split}: "
                 f"{len(self.halves[0])} + {len(self.halves[1])} configurations"]
        for q in self.quantities:
            lines.append(f"  {q.name:28s} z = " + ", ".join(f"{x:+.2f}" for x in q.z))
        lo, hi = self.band()
        lines.append(f"  mean z^2 = {self.mean_z2:.3g} over {self.k} components (95 % band "
                     f"{lo:.2f}-{hi:.2f}); chi^2 = {self.chi2:.4g} on {self.k} dof, p = "
                     f"{self.p_value:.3g}")
        lines.append(f"  verdict: {self.verdict}")
        return "\n".join(lines)


def split_configurations(n: int, split: str, seed: int | None) -> tuple[list[int], list[int]]:
    """Indices of the two halves."""
    if split not in SPLITS:
        raise InputError(f"consistency: split must be one of {', '.join(SPLITS)}, got {split!r}")
    if split == "even-odd":
        return list(range(0, n, 2)), list(range(1, n, 2))
    order = np.random.default_rng(seed).permutation(n)
    return sorted(order[: (n + 1) // 2].tolist()), sorted(order[(n + 1) // 2:].tolist())


def _half(obs: Observations, idx: list[int]) -> Observations:
    return dataclasses.replace(obs, configurations=tuple(obs.configurations[i] for i in idx))


def _fit(setup: Setup, obs: Observations, variant, options) -> tuple[Uncertainty, dict | None]:
    if needs_noise_fit(setup.with_variant(variant)):
        fit = fit_noise(setup, obs, variant, options=options)
        return fit.uncertainty, fit.to_dict()
    return uncertainty_of(calibrate(setup, obs, variant, options=options)), None


def _shared(u: Uncertainty) -> dict[str, tuple]:
    """name -> (components, value vector, keys, Jacobian of the value w.r.t. the keys'
    tangents (out, sum of dims), gauge-invariant)."""
    p = u.problem
    out: dict[str, tuple] = {}
    for v in p.variables:
        if v.config is not None:
            continue
        if v.role == "rigid":
            pu = u.variable_pose(v)
            T = u.values[v.key]
            B = np.zeros((6, 6))
            B[:3, :3] = B[3:, 3:] = T[:3, :3]  # right tangent -> [rotation, translation] in parent
            out[f"frame {v.name}"] = (list(POSE_COMPONENTS), T, [v.key], B, pu.gauge_invariant)
        elif v.role == "scale":
            _, inv = u.scalar_sigma(v)
            out[f"scale {v.name}"] = (["scale"], np.atleast_1d(float(u.values[v.key])), [v.key],
                                      np.eye(1), inv)
        elif v.role == "intrinsics":
            cam = p.setup.groups()[v.name][0]
            free = [i for i, n in enumerate(cam.param_names) if n not in cam.fix]
            S = np.eye(len(cam.param_names))[free]
            out[f"intrinsics {v.name}"] = ([cam.param_names[i] for i in free],
                                           np.asarray(u.values[v.key], float)[free], [v.key], S, True)
    return out


def _difference(name: str, a, b) -> np.ndarray:
    if name.startswith("frame "):
        return np.concatenate([so3_log(b[:3, :3] @ a[:3, :3].T), b[:3, 3] - a[:3, 3]])
    return np.asarray(b, float) - np.asarray(a, float)


def _joint_cov(u: Uncertainty, items: list[tuple]) -> np.ndarray:
    keys = [k for it in items for k in it[2]]
    C = u.cov(keys)
    G = np.zeros((sum(it[3].shape[0] for it in items), C.shape[0]))
    r = c = 0
    for it in items:
        G[r:r + it[3].shape[0], c:c + it[3].shape[1]] = it[3]
        r += it[3].shape[0]
        c += it[3].shape[1]
    return G @ C @ G.T


def consistency(setup: Setup, observations: Observations, variant: str | None = None, *,
                split: str = "even-odd", seed: int | None = 0,
                options: SolveOptions | None = None) -> ConsistencyResult:
    """Calibrate two disjoint halves of the configurations and compare what they share
    (module docstring). Raises :class:`InputError` for a split that leaves a half
    undetermined or too small."""
    n = len(observations.configurations)
    ia, ib = split_configurations(n, split, seed)
    ids = [c.id for c in observations.configurations]
    halves = []
    full = check(with_start_levels(setup, observations, variant), observations)
    for name, idx in (("A", ia), ("B", ib)):
        if len(idx) < 2:
            raise InputError(f"{observations.source}: consistency: split {split} leaves half "
                             f"{name} with {len(idx)} configuration(s) of {n}: too few to "
                             "calibrate on their own")
        half = _half(observations, idx)
        rep = check(with_start_levels(setup, half, variant), half)
        if not rep.ok:
            why = rep.init_error or "; ".join(rep.undetermined[:4])
            raise InputError(
                f"{observations.source}: consistency: split {split} leaves half {name} "
                f"({len(idx)} configurations: {', '.join(ids[i] for i in idx[:8])}"
                f"{', ...' if len(idx) > 8 else ''}) undetermined: {why}. Each half must "
                "determine the rig on its own: try --split random, or more configurations")
        if full.ok and rep.gauge_dof > full.gauge_dof:
            raise InputError(
                f"{observations.source}: consistency: split {split} leaves half {name} "
                f"({len(idx)} configurations) with {rep.gauge_dof - full.gauge_dof} freedom(s) "
                f"that all the data determine ({'; '.join(rep.gauge[:1])}): the half is "
                "undetermined on its own. Try --split random, or more configurations")
        halves.append(half)
    (ua, na), (ub, nb) = (_fit(setup, h, variant, options) for h in halves)
    sa, sb = _shared(ua), _shared(ub)
    res = ConsistencyResult(setup.name, variant or "base", split, seed if split == "random" else None,
                            ([ids[i] for i in ia], [ids[i] for i in ib]), noise=(na, nb))
    items_a, items_b = [], []
    for name, qa in sa.items():
        qb = sb.get(name)
        if qb is None:
            res.left_out.append(f"{name}: estimated in one half only")
            continue
        if not (qa[4] and qb[4]):
            res.left_out.append(f"{name}: the gauge moves it (convention, not measurement)")
            continue
        items_a.append(qa)
        items_b.append(qb)
        d = _difference(name, qa[1], qb[1])
        var = np.diag(_joint_cov(ua, [qa])) + np.diag(_joint_cov(ub, [qb]))
        va = qa[1] if not name.startswith("frame ") else np.concatenate(
            [so3_log(qa[1][:3, :3]), qa[1][:3, 3]])
        vb = qb[1] if not name.startswith("frame ") else np.concatenate(
            [so3_log(qb[1][:3, :3]), qb[1][:3, 3]])
        res.quantities.append(Compared(name, list(qa[0]), np.asarray(va, float),
                                       np.asarray(vb, float), d, np.sqrt(np.maximum(var, 1e-300))))
    if not res.quantities:
        raise InputError(f"{observations.source}: consistency: the halves share no estimated "
                         "quantity to compare")
    C = _joint_cov(ua, items_a) + _joint_cov(ub, items_b)
    dvec = np.concatenate([q.d for q in res.quantities])
    res.k = len(dvec)
    w = np.sqrt(np.maximum(np.diag(C), 1e-300))  # Jacobi scaling: rad, lengths and px
    # correlation of the z: the components' sigma are those of `var` above (the same C)
    sig = np.concatenate([q.sigma for q in res.quantities])
    P = C / np.outer(sig, sig)
    res.eigenvalues = np.linalg.eigvalsh((P + P.T) / 2)
    res.chi2 = float((dvec / w) @ np.linalg.lstsq(C / np.outer(w, w), dvec / w, rcond=1e-12)[0])
    return res


__all__ = ["ConsistencyResult", "Compared", "consistency", "split_configurations", "SPLITS"]

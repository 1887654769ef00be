"""Monte Carlo of the covariances of slrigid.uncertainty (used by tests/test_uncertainty.py).

A synthetic rig's geometry is fixed (``make_rig(..., noise_px=0)``); each draw adds
i.i.d. Gaussian noise of ``noise_px`` to every image coordinate, solves from the truth
(pins centred at the truth, so the gauge convention is the truth's) and computes the
covariances with the *estimated* noise sigma. Per draw and per block (intrinsics of each
group, camera-to-camera and camera-to-joint poses) the error against the truth and the
predicted covariance give the NEES and the 95 % coverage of each scalar; per camera
the projection of fixed points (held as the uncertainty definition holds them) gives the
Monte Carlo spread of the reprojected pixels.

Run alone: ``python tests/mc_uncertainty.py RIG DRAWS [NOISE_PX [SEED0]]`` prints the
statistics as JSON (with the slrigid of this checkout); ``python tests/mc_uncertainty.py
--linear RIG DRAWS [SEED0]`` the mean NEES of the linearised estimator on the same draws
(``linear_replay``).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

if __name__ == "__main__":  # pragma: no cover - as a script, import this checkout's slrigid
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # (not an installed one)

import numpy as np  # noqa: E402

from slrigid.analysis.uncertainty import POSE_COMPONENTS, uncertainty_of  # noqa: E402
from slrigid.driver import calibrate  # noqa: E402
from slrigid.factors.chain import chain_keys, evaluate_chain  # noqa: E402
from slrigid.io.readers import observations_from_dict, setup_from_dict  # noqa: E402
from slrigid.model.problem import Problem  # noqa: E402
from slrigid.sim.synth import make_rig  # noqa: E402
from slrigid.sim.truth import values_from_truth  # noqa: E402
from slrigid.solve.options import SolveOptions

OPTS = SolveOptions(check_rank=False, diagonal_damping=True)
GRID = (6, 4)


def _memo_gauge():
    """Every draw solves the same structure from the same initial values (the truth), so
    the gauge analysis (``slrigid.gauge.analyse_gauge``, ~0.4 s on the gantry) is done once
    per rig and reused: the draws differ only in the image points."""
    import slrigid.solve.attempt as solve

    if getattr(solve.analyse_gauge, "_mc_memo", False):
        return
    orig = solve.analyse_gauge
    cache: dict = {}

    def memo(problem, init, L, pin_sigma=1e-6):
        k = (problem.setup.name, len(problem.variables), float(L), float(pin_sigma))
        if k not in cache:
            cache[k] = orig(problem, init, L, pin_sigma)
        return cache[k]

    memo._mc_memo = True
    solve.analyse_gauge = memo


def _log_rot(R: np.ndarray) -> np.ndarray:
    import gtsam

    return np.asarray(gtsam.Rot3.Logmap(gtsam.Rot3(R)))


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """``[dtheta, dt]`` in the parent frame: ``R_true = Exp(dtheta) R_est``, ``t_true = t_est + dt``."""
    dth = _log_rot(T_true[:3, :3] @ T_est[:3, :3].T)
    return np.concatenate([dth, T_true[:3, 3] - T_est[:3, 3]])


@dataclasses.dataclass
class Rig:
    name: str
    setup: object
    obs: object
    problem: Problem
    truth: dict  # key -> value

    @classmethod
    def make(cls, name: str, seed: int = 1) -> Rig:
        rig = make_rig(name, seed=seed, noise_px=0.0)
        setup = setup_from_dict(rig["setup"])
        obs = observations_from_dict(rig["observations"], setup)
        problem = Problem.build(setup, obs)
        return cls(name, setup, obs, problem, values_from_truth(problem, rig["truth"]))

    def noisy(self, rng, noise_px: float):
        cfgs = []
        for c in self.obs.configurations:
            obs = tuple(dataclasses.replace(
                o, image_points=o.image_points + noise_px * rng.standard_normal(o.image_points.shape))
                for o in c.observations)
            cfgs.append(dataclasses.replace(c, observations=obs))
        return dataclasses.replace(self.obs, configurations=tuple(cfgs))


def blocks(u) -> list[tuple[str, str, object]]:
    """The checked blocks: (name, kind, spec) with kind 'intrinsics' or 'pose'."""
    p = u.problem
    out = []
    for group, cams in p.setup.groups().items():
        out.append((f"K {group}", "intrinsics", cams[0].name))
    for a, b in u.rigid_pairs():
        out.append((f"{a}_T_{b}", "pose", (p.setup.camera(a).frame, p.setup.camera(b).frame, 0)))
    for jf, c in u.joint_frames():
        out.append((f"{jf}_T_{c}", "pose", (jf, p.setup.camera(c).frame, p.used_configs[jf][0])))
    # a gauge-invariant pose through the whole chain: the first observation's camera_T_target
    ref = p.refs[0]
    out.append((f"{ref.camera}_T_{ref.target}@{p.obs.configurations[ref.config].id}", "pose",
                (p.setup.camera(ref.camera).frame, p.setup.target(ref.target).frame, ref.config)))
    return out


def block_error(rig: Rig, u, kind: str, spec, values: dict):
    """``(e, C, labels)`` of one block: the error of ``values`` against the truth (truth minus
    estimate; ``pose_error`` for a pose) and its predicted covariance ``C`` from ``u``."""
    if kind == "intrinsics":
        cam = rig.setup.camera(spec)
        key = rig.problem.var("intrinsics", cam.group).key
        m = u.mask[key]
        e = (rig.truth[key] - values[key])[m]
        C = u.intrinsics_cov(spec)[np.ix_(m, m)]
        return e, C, [n for n, f in zip(cam.param_names, m, strict=True) if f]
    fa, fb, ci = spec
    chain = u.relative_chain(fa, fb, ci)
    T_true, _ = evaluate_chain(chain, rig.truth, want_jac=False)
    T_est, _ = evaluate_chain(chain, values, want_jac=False)
    return pose_error(T_est, T_true), u.relative_pose(fa, fb, ci).cov, list(POSE_COMPONENTS)


def block_jacobian(u, kind: str, spec, values: dict) -> np.ndarray:
    """First-order map from the free tangent columns of ``u`` (``u.n_cols``) to a block's
    coordinates at ``values``: the reported intrinsics entries, or ``[dtheta, dt]`` of the
    pose in its parent frame (the chain's right-tangent Jacobians rotated into that frame)."""
    if kind == "intrinsics":
        c = u._cols(u.problem.var("intrinsics", u.problem.setup.camera(spec).group).key)
        c = c[c >= 0]
        Jo = np.zeros((len(c), u.n_cols))
        Jo[np.arange(len(c)), c] = 1.0
        return Jo
    terms = u.relative_chain(*spec)
    T, jac = evaluate_chain(terms, {k: values[k] for k in chain_keys(terms)})
    R = T[:3, :3]
    Jo = np.zeros((6, u.n_cols))
    for k, D in jac.items():
        c = u._cols(k)
        D = np.atleast_2d(D).reshape(6, -1)
        Jo[:, c[c >= 0]] += np.vstack([R @ D[:3], R @ D[3:]])[:, c >= 0]
    return Jo


def one_draw(rig: Rig, seed: int, noise_px: float, grid_cache: dict):
    _memo_gauge()
    rng = np.random.default_rng(seed)
    res = calibrate(rig.setup, rig.noisy(rng, noise_px), initial=rig.truth, gauge_at=rig.truth,
                    options=OPTS)
    u = uncertainty_of(res)
    if u.error:
        raise RuntimeError(u.error)
    out = {"sigma": u.sigma, "dof": u.dof, "n_eff": u.n_eff, "two_n": 2 * u.n_points,
           "blocks": {}, "proj": {}}
    for name, kind, spec in blocks(u):
        out["blocks"][name] = block_error(rig, u, kind, spec, res.values)
    for cam in rig.setup.cameras:
        for label in ("typical", "infinity"):
            ck = (cam.name, label)
            if ck not in grid_cache:
                # the fixed points of the definition, placed with the truth
                from slrigid.analysis.uncertainty import Uncertainty

                U, V = u.grid(cam.name, *GRID)
                pts = np.column_stack([U.ravel(), V.ravel()])
                d = u.typical_distance(cam.name) if label == "typical" else np.inf
                chains, fixed, inf = Uncertainty.projection_setup(u, cam.name, pts, d, rig.truth)
                q_true = u.reproject(cam.name, chains, fixed, inf, rig.truth)
                grid_cache[ck] = (pts, d, chains, fixed, inf, q_true)
            pts, d, chains, fixed, inf, q_true = grid_cache[ck]
            q = u.reproject(cam.name, chains, fixed, inf, res.values)
            pred = u.projection(cam.name, d, uv=pts).cov.reshape(-1, 2, 2)
            out["proj"][ck] = (q - q_true, pred)
    return out


def run(name: str, draws: int, noise_px: float = 0.3, seed0: int = 1000, rig_seed: int = 1):
    rig = Rig.make(name, rig_seed)
    cache: dict = {}
    return [one_draw(rig, seed0 + k, noise_px, cache) for k in range(draws)]


def _chunk(args):
    name, seeds, noise_px, rig_seed = args
    rig = Rig.make(name, rig_seed)
    cache: dict = {}
    return [one_draw(rig, s, noise_px, cache) for s in seeds]


def run_parallel(name: str, draws: int, noise_px: float = 0.3, seed0: int = 1000,
                 rig_seed: int = 1, workers: int = 2):
    """``run`` split over ``workers`` processes (same draws, same order)."""
    import multiprocessing as mp
    import os

    seeds = [seed0 + k for k in range(draws)]
    parts = [(name, seeds[i::workers], noise_px, rig_seed) for i in range(workers)]
    # one BLAS thread per worker: the workers already fill the cores, and OpenBLAS's own
    # threads oversubscribed (and on a loaded machine spin-waiting) cost up to 100x
    saved = {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    os.environ.update({k: "1" for k in saved})
    try:
        with mp.get_context("spawn").Pool(workers) as pool:
            chunks = pool.map(_chunk, parts)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    out = [None] * draws
    for i, ch in enumerate(chunks):
        for j, r in enumerate(ch):
            out[i + j * workers] = r
    return out


@dataclasses.dataclass
class LinearModel:
    """The first-order estimator of a rig at the truth: ``delta = -G r`` for the residuals
    ``r`` at the truth, ``G = (J'J + P)^-1 J'`` (``P``: the gauge pins), in the free tangent
    columns of ``u`` (an ``Uncertainty`` at the truth with sigma 1). ``Cx = G G'`` is its
    exact covariance for unit noise, ``Jo[block]`` each block's first-order map."""

    rig: Rig
    u: object
    G: np.ndarray
    Cx: np.ndarray
    Jo: dict
    kinds: dict  # block -> (kind, spec)

    @classmethod
    def make(cls, rig: Rig) -> LinearModel:
        res = calibrate(rig.setup, rig.obs, initial=rig.truth, gauge_at=rig.truth, options=OPTS)
        u = uncertainty_of(res, sigma=1.0)
        J = u.J[: u.n_res].toarray()
        prec = np.zeros(u.n_cols)
        for pn in res.gauge.pins:
            c = u._cols(pn["key"])
            for row, sg in zip(pn["rows"], pn["sigma"], strict=True):
                prec[c[row]] += 1.0 / sg**2
        G = np.linalg.solve(J.T @ J + np.diag(prec), J.T)
        kinds = {name: (kind, spec) for name, kind, spec in blocks(u)}
        Jo = {name: block_jacobian(u, kind, spec, rig.truth) for name, (kind, spec) in kinds.items()}
        return cls(rig, u, G, G @ G.T, Jo, kinds)

    def predicted(self, name: str) -> np.ndarray:
        """The reported covariance of a block (sigma 1) at the truth."""
        kind, spec = self.kinds[name]
        return block_error(self.rig, self.u, kind, spec, self.rig.truth)[1]

    def unit_noise(self, seed: int) -> np.ndarray:
        """The noise of draw ``seed`` (as ``one_draw`` adds it), in residual order, sigma 1."""
        obs = self.rig.noisy(np.random.default_rng(seed), 1.0)
        p = self.rig.problem
        return np.concatenate([
            (obs.configurations[r.config].observations[r.index].image_points
             - self.rig.obs.configurations[r.config].observations[r.index].image_points).ravel()
            for r in p.refs])


def linear_replay(name: str, draws: int, seed0: int = 1000, rig_seed: int = 1) -> dict:
    """Mean NEES per block of the *linearised* estimator on the noise vectors of the draws
    ``seed0 ..`` of ``run``, with its exact covariance (true sigma): chi2(d) by construction,
    so it separates the draws' own fluctuation from anything the solve or the covariances
    add (docs/uncertainty.md §7). Noise-level free (the noise scales out)."""
    lm = LinearModel.make(Rig.make(name, rig_seed))
    # r(truth) = -noise, so the block error (truth minus estimate) is -Jo delta = -Jo G noise
    A = {b: lm.Jo[b] @ lm.G for b in lm.kinds}
    Ci = {b: np.linalg.inv(a @ a.T) for b, a in A.items()}
    nees = {b: [] for b in lm.kinds}
    for s in range(seed0, seed0 + draws):
        z = lm.unit_noise(s)
        for b, a in A.items():
            e = a @ z
            nees[b].append(float(e @ Ci[b] @ e))
    return {b: float(np.mean(v)) for b, v in nees.items()}


def statistics(runs: list[dict]) -> dict:
    """Mean NEES and per-scalar coverage per block; projection sigma ratios per camera."""
    from scipy import stats

    n = len(runs)
    out = {"draws": n, "blocks": {}, "proj": {}, "sigma_mean": float(np.mean([r["sigma"] for r in runs])),
           "sigma2_mean": float(np.mean([r["sigma"] ** 2 for r in runs])),
           "dof": runs[0]["dof"], "n_eff": runs[0]["n_eff"], "two_n": runs[0]["two_n"]}
    z = stats.norm.ppf(0.975)
    for name in runs[0]["blocks"]:
        nees, cover = [], []
        for r in runs:
            e, C, labels = r["blocks"][name]
            nees.append(float(e @ np.linalg.solve(C, e)))
            cover.append(np.abs(e) <= z * np.sqrt(np.diag(C)))
        d = len(e)
        lo, hi = stats.chi2.ppf([0.025, 0.975], n * d) / n
        out["blocks"][name] = {
            "dim": d, "mean_nees": float(np.mean(nees)), "band95": (float(lo), float(hi)),
            "coverage": dict(zip(labels, np.mean(cover, axis=0).tolist(), strict=True)),
        }
    for ck in runs[0]["proj"]:
        dq = np.stack([r["proj"][ck][0] for r in runs])  # (n, M, 2)
        pred = np.mean([r["proj"][ck][1] for r in runs], axis=0)  # (M, 2, 2)
        w, V = np.linalg.eigh(pred)
        u = V[..., -1]  # predicted worst direction per grid point
        sig_pred = np.sqrt(w[..., -1])
        s_mc = np.sqrt(np.mean(np.einsum("nmi,mi->nm", dq, u) ** 2, axis=0))
        # 2-D NEES of the reprojected point per draw, with that draw's own prediction
        P = np.stack([r["proj"][ck][1] for r in runs])  # (n, M, 2, 2)
        nees = np.einsum("nmi,nmi->nm", dq, np.linalg.solve(P, dq[..., None])[..., 0])
        out["proj"]["/".join(ck)] = {"ratio": (s_mc / sig_pred).tolist(), "sigma_pred": sig_pred.tolist(),
                                     "mean_nees": nees.mean(axis=0).tolist()}
    return out


if __name__ == "__main__":  # pragma: no cover
    import json
    import time

    t = time.perf_counter()
    if sys.argv[1] == "--linear":  # --linear RIG DRAWS [SEED0]: linear_replay
        st = linear_replay(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]) if len(sys.argv) > 4 else 1000)
    else:
        noise = float(sys.argv[3]) if len(sys.argv) > 3 else 0.05
        seed0 = int(sys.argv[4]) if len(sys.argv) > 4 else 1000
        st = statistics(run_parallel(sys.argv[1], int(sys.argv[2]), noise, seed0=seed0))
    st["seconds"] = time.perf_counter() - t
    print(json.dumps(st, indent=1, default=str))

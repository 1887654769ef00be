"""Monte Carlo of the covariances of slrigid.uncertainty (used by tests/test_uncertainty.py).

A synthetic rig's geometry is fixed (``make_rig(..., noise_px=0)``); each draw adds
i.i.d. Gaussian noise of ``noise_px`` to every image coordinate, solves from the truth
(pins centred at the truth, so the gauge convention is the truth's) and computes the
covariances with the *estimated* noise sigma. Per draw and per block (intrinsics of each
group, camera-to-camera and camera-to-joint poses) the error against the truth and the
predicted covariance give the NEES and the 95 % coverage of each scalar; per camera
the projection of fixed points (held as the uncertainty definition holds them) gives the
Monte Carlo spread of the reprojected pixels.

Run alone: ``cd tests && python mc_uncertainty.py RIG DRAWS [NOISE_PX [SEED0]]`` prints the
statistics as JSON.
"""

from __future__ import annotations

import dataclasses
import sys

import numpy as np

from slrigid.factors.chain import evaluate_chain
from slrigid.problem import Problem
from slrigid.readers import observations_from_dict, setup_from_dict
from slrigid.solve import SolveOptions, calibrate
from slrigid.synth import make_rig
from slrigid.truth import values_from_truth

OPTS = SolveOptions(check_rank=False, diagonal_damping=True)
GRID = (6, 4)


def _memo_gauge():
    """Every draw solves the same structure from the same initial values (the truth), so
    the gauge analysis (``slrigid.gauge.analyse_gauge``, ~0.4 s on the gantry) is done once
    per rig and reused: the draws differ only in the image points."""
    import slrigid.solve as solve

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


def one_draw(rig: Rig, seed: int, noise_px: float, grid_cache: dict):
    _memo_gauge()
    rng = np.random.default_rng(seed)
    res = calibrate(rig.setup, rig.noisy(rng, noise_px), initial=rig.truth, gauge_at=rig.truth,
                    options=OPTS)
    u = res.uncertainty()
    if u.error:
        raise RuntimeError(u.error)
    out = {"sigma": u.sigma, "dof": u.dof, "n_eff": u.n_eff, "two_n": 2 * u.n_points,
           "blocks": {}, "proj": {}}
    for name, kind, spec in blocks(u):
        if kind == "intrinsics":
            cam = rig.setup.camera(spec)
            key = rig.problem.var("intrinsics", cam.group).key
            m = u.mask[key]
            e = (rig.truth[key] - res.values[key])[m]
            C = u.intrinsics_cov(spec)[np.ix_(m, m)]
            labels = [n for n, f in zip(cam.param_names, m, strict=True) if f]
        else:
            fa, fb, ci = spec
            pu = u.relative_pose(fa, fb, ci)
            T_true, _ = evaluate_chain(u.relative_chain(fa, fb, ci), rig.truth, want_jac=False)
            e = pose_error(pu.T, T_true)
            C = pu.cov
            labels = ["rot_x", "rot_y", "rot_z", "t_x", "t_y", "t_z"]
        out["blocks"][name] = (e, C, labels)
    for cam in rig.setup.cameras:
        for label in ("typical", "infinity"):
            ck = (cam.name, label)
            if ck not in grid_cache:
                # the fixed points of the definition, placed with the truth
                from slrigid.uncertainty import Uncertainty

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
    noise = float(sys.argv[3]) if len(sys.argv) > 3 else 0.05
    seed0 = int(sys.argv[4]) if len(sys.argv) > 4 else 1000
    st = statistics(run_parallel(sys.argv[1], int(sys.argv[2]), noise, seed0=seed0))
    st["seconds"] = time.perf_counter() - t
    print(json.dumps(st, indent=1, default=str))

# ruff: noqa: B023  (the lambdas are timed at once, inside their loop iteration)
"""Micro-benchmarks behind the speed notes of BENCHMARKS.md (CPU time, best of 5).

``python -m bench.micro factor``  per-image reprojection factor: residual, Jacobian, GTSAM
                                  linearize / error, on the shared datasets' last image;
``python -m bench.micro blas``    dense eigh / eigvalsh / Cholesky / SuperLU of n x n SPD
                                  matrices (run it with and without OPENBLAS_NUM_THREADS=1);
``python -m bench.micro solvers`` GTSAM LM linear solver x ordering on synthetic rigs;
``python -m bench.micro gauge``   analyse_gauge CPU seconds on many-camera rigs;
``python -m bench.micro lm``      GTSAM LM damping variants on the shared datasets;
``python -m bench.micro check``   solve CPU with the old dense Cholesky rank pre-test and with
                                  ``slrigid.check``'s SuperLU LDL^T one (in process).
"""

from __future__ import annotations

import sys
import time
import timeit

import numpy as np

from .common import SHARED


def _best(f, number):
    return min(timeit.Timer(f, timer=time.process_time).repeat(number=number, repeat=5)) / number


def factor():
    import slrigid
    from slrigid.factors import reprojection as R
    from slrigid.graph.build import to_gtsam_values
    from slrigid.init.initialize import initial_values
    from slrigid.model.problem import Problem

    for name in ("stereo_pair", "spherical_gantry", "two_arm_gantry", "ladybug"):
        d = SHARED / name
        setup = slrigid.load_setup(d / "setup.yaml")
        obs = slrigid.load_observations(d / "observations.json", setup)
        p = Problem.build(setup, obs)
        init, _ = initial_values(p)
        vals = to_gtsam_values(p, init)
        spec = p.specs()[-1]
        v = R.read_vals(spec, vals)
        f = R.make_reprojection_factor(spec)
        from slrigid.factors.chain import evaluate_chain

        T, _ = evaluate_chain(spec.terms, v, False)
        pts = spec.target_points @ T[:3, :3].T + T[:3, 3]  # in the camera frame
        n = 2000
        us = {k: 1e6 * _best(fn, n) for k, fn in (
            ("residual+jacobian", lambda: R.reprojection_residual(spec, v, True)),
            ("residual", lambda: R.reprojection_residual(spec, v, False)),
            ("lens project+jac", lambda: spec.model.project(v[spec.calib_key], pts, True)),
            ("gtsam linearize", lambda: f.linearize(vals)),
            ("gtsam error", lambda: f.error(vals)))}
        print(f"{name}: {len(spec.image_points)} corners, {len(spec.terms)} chain terms: "
              + ", ".join(f"{k} {x:.1f} us" for k, x in us.items()))


def blas():
    import os

    import scipy.sparse as sp
    import scipy.sparse.linalg as sla

    rng = np.random.default_rng(0)
    print(f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'default')}, "
          f"load {os.getloadavg()[0]:.1f}")
    for n in (94, 546):
        A = rng.standard_normal((3 * n, n))
        H = A.T @ A
        r = {"eigh": lambda: np.linalg.eigh(H), "eigvalsh": lambda: np.linalg.eigvalsh(H),
             "cholesky": lambda: np.linalg.cholesky(H),
             "splu": lambda: sla.splu(sp.csc_matrix(H), permc_spec="MMD_AT_PLUS_A",
                                      diag_pivot_thresh=0.0, options={"SymmetricMode": True})}
        print(f"n={n}: " + ", ".join(f"{k} {1e3 * _best(f, 1):.1f} ms" for k, f in r.items()))


def solvers():
    import gtsam

    from slrigid.graph.build import build_graph, to_gtsam_values
    from slrigid.graph.gauge import analyse_gauge
    from slrigid.model.problem import Problem
    from slrigid.sim.truth import perturb, values_from_truth

    from .rigs import gantry_chain, load, rigid_rig

    for kind, a, b in [("cams", 32, 12), ("cams", 2, 300), ("gantry", 1, 300), ("cams", 64, 30)]:
        rig = rigid_rig(a, b, seed=1) if kind == "cams" else gantry_chain(b, seed=1)
        s, o = load(rig)
        p = Problem.build(s, o)
        init = perturb(p, values_from_truth(p, rig["truth"]), np.random.default_rng(7), 1.0,
                       0.01, 0.02, 3.0)
        graph, _ = build_graph(p, init, analyse_gauge(p, init, 1.0))
        vals = to_gtsam_values(p, init)
        for solver in ("MULTIFRONTAL_CHOLESKY", "MULTIFRONTAL_QR", "SEQUENTIAL_CHOLESKY"):
            for order in ("COLAMD", "METIS"):
                prm = gtsam.LevenbergMarquardtParams()
                prm.setRelativeErrorTol(1e-10)
                prm.setAbsoluteErrorTol(1e-12)
                prm.setLinearSolverType(solver)
                prm.setOrderingType(order)
                c0 = time.process_time()
                opt = gtsam.LevenbergMarquardtOptimizer(graph, vals, prm)
                opt.optimize()
                print(f"{kind} {a}x{b} {solver} {order}: CPU {time.process_time() - c0:.3f} s, "
                      f"{opt.iterations()} it, error {opt.error():.6f}", flush=True)


def gauge():
    from slrigid.graph.gauge import analyse_gauge
    from slrigid.model.problem import Problem
    from slrigid.sim.truth import values_from_truth

    from .rigs import gantry_chain, load, rigid_rig

    for kind, a, b in [("cams", 32, 12), ("cams", 128, 12), ("gantry", 1, 2000)]:
        rig = rigid_rig(a, b, seed=1) if kind == "cams" else gantry_chain(b, seed=1)
        s, o = load(rig)
        p = Problem.build(s, o)
        tv = values_from_truth(p, rig["truth"])
        c0 = time.process_time()
        g = analyse_gauge(p, tv, 1.0)
        print(f"{kind} {a}x{b}: analyse_gauge CPU {time.process_time() - c0:.3f} s, dof {g.dof}")


def lm():
    import gtsam

    import slrigid
    from slrigid.graph.build import to_gtsam_values

    cases = [("stereo_pair", None), ("spherical_gantry", None),
             ("two_arm_gantry", "perpendicular_both"), ("ladybug", None), ("two_arm_gantry", None),
             ("facing_devices", None)]
    variants = [("default", {}), ("diagonal", {"diag": True}), ("adaptive", {"fixed": False}),
                ("diagonal+adaptive", {"diag": True, "fixed": False}),
                ("lambda0 1e-3", {"lam0": 1e-3}), ("factor 2", {"lf": 2.0})]
    for name, var in cases:
        d = SHARED / name
        s = slrigid.load_setup(d / "setup.yaml")
        o = slrigid.load_observations(d / "observations.json", s)
        r = slrigid.calibrate(s, o, variant=var)
        vals = to_gtsam_values(r.problem, r.initial)
        out = []
        for label, cfg in variants:
            prm = gtsam.LevenbergMarquardtParams()
            prm.setRelativeErrorTol(1e-10)
            prm.setAbsoluteErrorTol(1e-12)
            prm.setDiagonalDamping(cfg.get("diag", False))
            prm.setUseFixedLambdaFactor(cfg.get("fixed", True))
            if "lam0" in cfg:
                prm.setlambdaInitial(cfg["lam0"])
            if "lf" in cfg:
                prm.setlambdaFactor(cfg["lf"])
            c0 = time.process_time()
            opt = gtsam.LevenbergMarquardtOptimizer(r.graph, vals, prm)
            opt.optimize()
            out.append(f"{label}: {opt.iterations()} it {time.process_time() - c0:.3f} s "
                       f"error {opt.error():.9g}")
        print(name, var or "base", " | ".join(out), flush=True)


def cholesky_clearly_determined(Hn: np.ndarray, rel: float) -> bool:
    """The dense predecessor of ``slrigid.check._clearly_determined`` (numpy Cholesky of
    ``Hn - tau I``), kept to measure against."""
    g = float(np.max(np.sum(np.abs(Hn), axis=1))) if len(Hn) else 0.0
    try:
        np.linalg.cholesky(Hn - rel * max(g, 1.0) * np.eye(len(Hn)))
    except np.linalg.LinAlgError:
        return False
    return True


def check():
    import slrigid
    import slrigid.analysis.check as chk
    from slrigid.model.problem import Problem
    from slrigid.sim.truth import perturb, values_from_truth

    from .rigs import load, rigid_rig

    splu = chk._clearly_determined
    for label, fn in (("numpy Cholesky", cholesky_clearly_determined), ("SuperLU", splu)):
        chk._clearly_determined = fn
        pts = []
        try:
            for a, b in [(2, 12), (4, 12), (8, 12), (16, 12), (2, 48), (2, 96), (2, 192)]:
                rig = rigid_rig(a, b, seed=1)
                s, o = load(rig)
                p = Problem.build(s, o)
                init = perturb(p, values_from_truth(p, rig["truth"]), np.random.default_rng(7),
                               1.0, 0.01, 0.02, 3.0)
                cs = []
                for _ in range(3):
                    c0 = time.process_time()
                    slrigid.calibrate(s, o, initial=init)
                    cs.append(time.process_time() - c0)
                pts.append((a, b, o.n_points, float(np.median(cs))))
                print(f"{label}: {a} cams x {b} boards, {o.n_points} corners: solve CPU "
                      f"{pts[-1][3]:.3f} s", flush=True)
        finally:
            chk._clearly_determined = splu
        for sel in ([x for x in pts if x[1] == 12], [x for x in pts if x[0] == 2]):
            k = np.polyfit(np.log([x[2] for x in sel]), np.log([x[3] for x in sel]), 1)[0]
            print(f"{label}: slope {k:.2f} over {[(x[0], x[1]) for x in sel]}")


if __name__ == "__main__":
    what = sys.argv[1] if len(sys.argv) > 1 else ""
    fns = {"factor": factor, "blas": blas, "solvers": solvers, "gauge": gauge, "lm": lm,
           "check": check}
    if what not in fns:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    fns[what]()

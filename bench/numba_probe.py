"""A compiled Cal3DS2 projection kernel against slrigid's numpy one (issue 16, point 3):
``python -m bench.numba_probe [cache]``, in a fresh process per run (the start-up cost is
the point). Needs numba (``pip install numba``; not a dependency of slrigid): prints the
import time, the first call (compile, or cache load with ``cache``), and the per-call time
for 192 points with Jacobians, beside ``factors.lens.Cal3DS2Model.project``. BENCHMARKS.md
(speed notes) has the figures and why the kernel is not used."""

import sys
import time

t0 = time.perf_counter()
import numpy as np  # noqa: E402

try:
    import numba  # noqa: E402
except ImportError:  # pragma: no cover - numba is optional here
    sys.exit("bench.numba_probe: numba is not installed (pip install numba)")
T_IMPORT = time.perf_counter() - t0


@numba.njit(cache=("cache" in sys.argv))
def project(K, P, want_jac):
    """Cal3DS2 (fx, fy, s, u0, v0, k1, k2, p1, p2) of camera-frame points P (n, 3): pixels
    (n, 2), d/dK (n, 2, 9; only the columns this probe needs: its cost, not a full twin)
    and d/dP (n, 2, 3)."""
    fx, fy, s, u0, v0, k1, k2, p1, p2 = K
    n = P.shape[0]
    uv = np.empty((n, 2))
    Jk = np.zeros((n, 2, 9))
    Jp = np.zeros((n, 2, 3))
    for i in range(n):
        iz = 1.0 / P[i, 2]
        x = P[i, 0] * iz
        y = P[i, 1] * iz
        r2 = x * x + y * y
        g = 1 + k1 * r2 + k2 * r2 * r2
        xd = g * x + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = g * y + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        uv[i, 0] = fx * xd + s * yd + u0
        uv[i, 1] = fy * yd + v0
        if not want_jac:
            continue
        Jk[i, 0, 0] = xd
        Jk[i, 0, 2] = yd
        Jk[i, 0, 3] = 1.0
        Jk[i, 1, 1] = yd
        Jk[i, 1, 4] = 1.0
        Jk[i, 0, 5] = (fx * x + s * y) * r2
        Jk[i, 1, 5] = fy * y * r2
        dg = (k1 + 2 * k2 * r2) * 2
        dxdx = g + x * dg * x + 2 * p1 * y + 6 * p2 * x
        dxdy = x * dg * y + 2 * p1 * x + 2 * p2 * y
        dydx = y * dg * x + 2 * p1 * x + 2 * p2 * y
        dydy = g + y * dg * y + 6 * p1 * y + 2 * p2 * x
        a00 = fx * dxdx + s * dydx
        a01 = fx * dxdy + s * dydy
        a10 = fy * dydx
        a11 = fy * dydy
        Jp[i, 0, 0] = a00 * iz
        Jp[i, 0, 1] = a01 * iz
        Jp[i, 0, 2] = -(a00 * x + a01 * y) * iz
        Jp[i, 1, 0] = a10 * iz
        Jp[i, 1, 1] = a11 * iz
        Jp[i, 1, 2] = -(a10 * x + a11 * y) * iz
    return uv, Jk, Jp


def per_call(fn, repeats: int = 1000) -> float:
    t = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t) / repeats


def main() -> None:
    K = np.array([1000.0, 1000.0, 0.0, 640.0, 480.0, -0.1, 0.02, 0.001, -0.001])
    P = np.random.default_rng(0).normal(size=(192, 3)) * 0.1 + np.array([0.0, 0.0, 1.0])
    t = time.perf_counter()
    project(K, P, True)
    first = time.perf_counter() - t
    compiled = per_call(lambda: project(K, P, True))

    from slrigid.factors.lens import Cal3DS2Model

    model = Cal3DS2Model()
    model.project(K, P, True)
    plain = per_call(lambda: model.project(K, P, True))
    diff = np.max(np.abs(project(K, P, False)[0] - model.project(K, P, False)[0]))
    print(f"import numba {T_IMPORT:.3f} s; first call (compile, or cache load) {first:.3f} s; "
          f"per call {compiled * 1e6:.1f} us compiled, {plain * 1e6:.1f} us numpy "
          f"(Cal3DS2Model.project); projections agree to {diff:.1e} px")


if __name__ == "__main__":
    main()

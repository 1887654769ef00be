"""analysis layer: running LOOCV folds on a Dask distributed cluster.

The fold function is :func:`slrigid.loocv.run_fold`, the same one the serial run and the
local process pool use, so a cluster run gives the same numbers. The fold context (setup,
observations, warm-start values) is scattered once to every worker; folds are mapped as
independent tasks and yielded as they complete.
"""

from __future__ import annotations

import contextlib
import ctypes

from ..errors import InputError

_SET = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
        "openblas_set_num_threads64_", "openblas_set_num_threads")
_GET = ("scipy_openblas_get_num_threads64_", "scipy_openblas_get_num_threads",
        "openblas_get_num_threads64_", "openblas_get_num_threads")


def _openblas_libs() -> list:
    """(get, set) function pairs of every OpenBLAS loaded in this process (Linux)."""
    out: list[tuple] = []
    seen: set[str] = set()
    try:
        with open("/proc/self/maps", encoding="utf-8") as fh:
            paths = {ln.split()[-1] for ln in fh if "openblas" in ln.lower() and "/" in ln}
    except OSError:
        return out
    for path in sorted(paths):
        if path in seen:
            continue
        seen.add(path)
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        get = next((getattr(lib, n) for n in _GET if hasattr(lib, n)), None)
        put = next((getattr(lib, n) for n in _SET if hasattr(lib, n)), None)
        if get is not None and put is not None:
            get.restype = ctypes.c_int
            out.append((get, put))
    return out


@contextlib.contextmanager
def blas_threads(n: int = 1):
    """Limit the BLAS thread pools (threadpoolctl if present, else OpenBLAS via ctypes).

    The folds do many small dense solves; a multi-threaded OpenBLAS spends more time
    waking its threads than computing (badly so on a loaded machine), and the workers of a
    pool would oversubscribe the cores.
    """
    import scipy.linalg  # noqa: F401  (load scipy's own OpenBLAS before looking for it)

    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        threadpool_limits = None
    if threadpool_limits is not None:
        with threadpool_limits(limits=n, user_api="blas"):
            yield
        return
    libs = _openblas_libs()
    old = [get() for get, _ in libs]
    for _, put in libs:
        put(ctypes.c_int(n))
    try:
        yield
    finally:
        for (_, put), k in zip(libs, old, strict=True):
            put(ctypes.c_int(k))


def _probe(address: str) -> None:
    """Fail fast (refused, unknown host) for a ``tcp://host:port`` address."""
    import socket
    from urllib.parse import urlsplit

    if "://" not in address:
        raise InputError(f"--scheduler {address}: expected an address like tcp://host:8786")
    u = urlsplit(address)
    if u.scheme != "tcp":
        return  # other protocols (tls, inproc, ...): left to distributed
    try:
        port = u.port
    except ValueError:
        port = None
    if not u.hostname or port is None:
        raise InputError(f"--scheduler {address}: expected tcp://host:port")
    try:
        socket.create_connection((u.hostname, port), timeout=5.0).close()
    except OSError as e:
        raise InputError(f"--scheduler {address}: cannot connect to a Dask scheduler ({e})") from e


def connect(address: str):
    """A ``distributed.Client`` for ``address``; :class:`InputError` if none answers."""
    try:
        from distributed import Client
    except ImportError as e:  # pragma: no cover - dask is an optional extra
        raise InputError(
            "--scheduler needs Dask distributed: pip install 'slrigid[cluster]'"
        ) from e
    _probe(address)
    try:
        return Client(address, timeout="10s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as e:
        raise InputError(f"--scheduler {address}: cannot connect to a Dask scheduler ({e})") from e


def dask_map_folds(client, fold, ctx, n: int):
    """Yield ``fold(ctx, i)`` for ``i`` in ``range(n)``, computed on the cluster (``fold`` a
    module-level function the workers can import, e.g. ``loocv.run_fold_1thread``)."""
    from distributed import as_completed

    shared = client.scatter(ctx, broadcast=True)
    futures = client.map(fold, [shared] * n, list(range(n)), pure=False)
    for fut in as_completed(futures, loop=client.loop):
        yield fut.result()

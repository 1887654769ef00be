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


#: Seconds a scheduler has to accept the connection and greet (``--scheduler-timeout``).
DEFAULT_TIMEOUT = 10.0
#: Most bytes the scheduler's greeting (its handshake: compression, Python version) may
#: declare; a real one is ~60 bytes. More is a server that is not a Dask scheduler.
MAX_GREETING_BYTES = 2**20


def _fail(address: str, what: str) -> InputError:
    return InputError(f"--scheduler {address}: {what}")


def _recv(sock, n: int, deadline: float, address: str, timeout: float) -> bytes:
    """Exactly ``n`` bytes from ``sock`` before ``deadline`` (InputError otherwise)."""
    import socket
    import time

    buf = bytearray()
    while len(buf) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            raise _fail(address, f"no answer within {timeout:g} s: the server accepts the "
                                 "connection but does not greet as a Dask scheduler does "
                                 "(raise --scheduler-timeout if it is one, and slow)")
        sock.settimeout(left)
        try:
            b = sock.recv(min(n - len(buf), 65536))
        except socket.timeout:
            continue
        except OSError as e:
            raise _fail(address, f"the connection failed ({e.strerror or e})") from None
        if not b:
            raise _fail(address, "the server closed the connection without greeting as a Dask "
                                 "scheduler does; is it one?")
        buf += b
    return bytes(buf)


def _greeting(sock, address: str, timeout: float) -> dict:
    """Read and check the handshake a Dask scheduler sends on every new connection: an
    8-byte length, frames of declared lengths, a msgpack mapping. Every length is bounded
    by :data:`MAX_GREETING_BYTES` before anything of that size is read (a server sending
    garbage makes ``distributed`` itself try to allocate exabytes)."""
    import struct
    import time

    deadline = time.monotonic() + timeout
    not_dask = "the server does not speak the Dask protocol ({}); is it a Dask scheduler?"
    (n,) = struct.unpack("<Q", _recv(sock, 8, deadline, address, timeout))
    if not 16 <= n <= MAX_GREETING_BYTES:
        raise _fail(address, not_dask.format(f"a first message of {n} bytes"))
    body = _recv(sock, n, deadline, address, timeout)
    (n_frames,) = struct.unpack_from("<Q", body)
    if not 1 <= n_frames <= 64 or 8 * (1 + n_frames) > n:
        raise _fail(address, not_dask.format(f"{n_frames} frames"))
    lengths = struct.unpack_from(f"<{n_frames}Q", body, 8)
    if sum(lengths) > MAX_GREETING_BYTES:
        raise _fail(address, not_dask.format(f"frames of {sum(lengths)} bytes"))
    pos = 8 * (1 + n_frames)
    rest = pos + sum(lengths) - n
    if rest > 0:
        body += _recv(sock, rest, deadline, address, timeout)
    frames = []
    for length in lengths:
        frames.append(body[pos:pos + length])
        pos += length
    try:
        from distributed.protocol import loads

        msg = loads(frames, deserialize=False)
    except Exception:  # noqa: BLE001 - whatever a garbled message raises
        msg = None
    if not isinstance(msg, dict):
        raise _fail(address, not_dask.format("its greeting does not decode"))
    return msg


def probe(address: str, timeout: float = DEFAULT_TIMEOUT) -> dict:
    """Check ``address`` (``tcp://host:port``) before ``distributed`` is handed it: the
    scheme, a connection within ``timeout`` s, and a greeting that is a Dask handshake
    (:func:`_greeting`); its content. InputError for each failure."""
    import socket
    from urllib.parse import urlsplit

    if "://" not in address:
        raise _fail(address, "expected an address like tcp://host:8786")
    u = urlsplit(address)
    if u.scheme != "tcp":
        raise _fail(address, f"the scheme {u.scheme + '://'!r} is not supported; expected "
                             "tcp://host:port")
    try:
        port = u.port
    except ValueError:
        port = None
    if not u.hostname or port is None:
        raise _fail(address, "expected tcp://host:port")
    try:
        sock = socket.create_connection((u.hostname, port), timeout=timeout)
    except socket.timeout:
        raise _fail(address, f"no connection within {timeout:g} s (--scheduler-timeout)") from None
    except OSError as e:
        raise _fail(address, f"cannot connect to a Dask scheduler ({e.strerror or e})") from None
    with sock:
        return _greeting(sock, address, timeout)


def check_timeout(timeout: object) -> float:
    """``--scheduler-timeout``: a positive finite number of seconds (InputError)."""
    import math

    if isinstance(timeout, bool) or not isinstance(timeout, int | float) or not (
            math.isfinite(timeout) and timeout > 0):
        raise InputError(f"--scheduler-timeout: expected a positive number of seconds, got "
                         f"{timeout!r}")
    return float(timeout)


def connect(address: str, timeout: float = DEFAULT_TIMEOUT):
    """A ``distributed.Client`` for ``address`` with at least one worker, each step within
    ``timeout`` s; :class:`InputError` when none answers, when what answers is not a Dask
    scheduler, or when it has no worker."""
    timeout = check_timeout(timeout)
    try:
        from distributed import Client
    except ImportError as e:  # pragma: no cover - dask is an optional extra
        raise InputError(
            "--scheduler needs Dask distributed: pip install 'slrigid[cluster]'"
        ) from e
    probe(address, timeout)
    try:
        client = Client(address, timeout=f"{timeout}s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as e:
        raise _fail(address, f"cannot connect to a Dask scheduler ({e})") from e
    try:
        client.wait_for_workers(1, timeout=timeout)
    except (OSError, TimeoutError) as e:
        client.close()
        raise _fail(address, f"the scheduler has no worker (none within {timeout:g} s)") from e
    except BaseException:
        client.close()
        raise
    return client


def dask_map_folds(client, fold, ctx, n: int):
    """Yield ``fold(ctx, i)`` for ``i`` in ``range(n)``, computed on the cluster (``fold`` a
    module-level function the workers can import, e.g. ``loocv.run_fold_1thread``)."""
    from distributed import as_completed

    shared = client.scatter(ctx, broadcast=True)
    futures = client.map(fold, [shared] * n, list(range(n)), pure=False)
    for fut in as_completed(futures, loop=client.loop):
        yield fut.result()

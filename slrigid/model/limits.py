"""model layer: resource limits: refuse a solve that would not fit in memory, before the graph.

:func:`estimate_bytes` estimates the peak memory of a solve from the counts alone (corners,
observations, variables), without building anything:

- the linearised graph: every reprojection factor holds a dense ``2N x (d + 1)`` Jacobian
  block (N corners, d the dimensions of its variables), and the Python residual code needs
  about 4 more arrays of that size while it runs: ``5 x 8 x sum 2N (d + 1)`` bytes;
- the elimination: per-configuration variables (casual poses, unknown joint values) are
  eliminated first, so the fill-in is about ``g^2 + sum_c l_c (l_c + g)`` entries, ``g``
  the dimension of the global variables (rigid links, intrinsics, gains) and ``l_c`` that
  of configuration c's variables; LM keeps about 3 such factorizations: ``3 x 8 x fill``;
- the dense rank check (``slrigid.graph.rank``, skipped above :data:`MAX_DENSE` parameters):
  the Hessian and the eigendecomposition, ``4 x 8 x n^2`` bytes;
- the observations themselves: ``8 x 5 N`` bytes, and a fixed ~300 MB for Python, numpy,
  GTSAM.

:func:`check_memory` compares the estimate with the smallest of the limits on this process
(:func:`memory_limit`):

- the memory available (``MemAvailable`` of ``/proc/meminfo``, else the physical memory);
- the address space left under ``RLIMIT_AS`` (``ulimit -v``): the soft limit minus the
  address space already mapped (``/proc/self/statm``; for a solve, only what is mapped
  beyond :data:`BASE_BYTES`, which its estimate holds already);
- the cgroup memory limit (containers, systemd units): cgroup v2 ``memory.max`` minus
  ``memory.current``, v1 ``memory.limit_in_bytes`` minus ``memory.usage_in_bytes``, the
  reclaimable page cache (``inactive_file``) counted as free, the tightest over the
  process's cgroup and its parents;

or with the limit set by the environment variable :data:`ENV` (bytes, or with a suffix
``K``, ``M``, ``G``, ``T``; ``0`` or ``off`` turns the check off), and raises
:class:`MemoryLimitError` (an InputError: exit 2) with the estimate and the limit that
decided when it does not fit. :func:`check_file_memory` does the same for reading an input
file (:data:`READ_FACTOR` x its size), before it is read.
"""

from __future__ import annotations

import os
import re

from ..errors import InputError

ENV = "SLRIGID_MEMORY_LIMIT"
BASE_BYTES = 300 * 2**20  #: Python, numpy, GTSAM and the rest of the process
_SUFFIX = {"": 1, "K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}


MAX_DENSE = 4000  #: parameters; above this the rank check is skipped (dense eigendecomposition)


class MemoryLimitError(InputError):
    """The solve would need more memory than is available (exit 2)."""


def estimate_bytes(*, n_points: int, jacobian_entries: int, n_parameters: int,
                   global_dim: int, local_dims: list[int] | tuple[int, ...] = (),
                   dense_limit: int | None = None) -> int:
    """Peak memory of a solve [bytes] from its counts (module text).

    ``jacobian_entries`` is ``sum over factors of 2 N_f (d_f + 1)``; ``local_dims`` the
    dimension of each configuration's own variables; ``dense_limit`` the parameter count
    above which the dense rank check is skipped (:data:`MAX_DENSE`)."""
    g = int(global_dim)
    fill = g * g + sum(int(lc) * (int(lc) + g) for lc in local_dims)
    n = int(n_parameters)
    dense = 4 * n * n if dense_limit is None or n <= dense_limit else 0
    return int(BASE_BYTES + 8 * (5 * int(jacobian_entries) + 3 * fill + dense + 5 * int(n_points)))


def problem_counts(problem) -> dict:
    """The counts :func:`estimate_bytes` needs, from a built ``Problem`` (no graph)."""
    dims = {(v.role, v.name, v.config): v.dim for v in problem.variables}
    per_config = {v.name for v in problem.variables if v.config is not None}
    group = {c.name: c.group for c in problem.setup.cameras}
    by_path: dict = {}  # (camera, paths) -> (parameters of its fixed variables, per-config frames)
    entries = 0
    configs = problem.obs.configurations
    for ref in problem.refs:
        key = (ref.camera, tuple(ref.cam_path), tuple(ref.tgt_path))
        c = by_path.get(key)
        if c is None:
            frames = ref.cam_path + ref.tgt_path
            c = by_path[key] = (
                dims.get(("intrinsics", group[ref.camera], None), 0)
                + sum(dims.get(("rigid", f, None), 0) + dims.get(("scale", f, None), 0) for f in frames),
                [f for f in frames if f in per_config])
        d = c[0] + sum(dims.get(("casual", f, ref.config), 0) + dims.get(("value", f, ref.config), 0)
                       for f in c[1])
        entries += 2 * len(configs[ref.config].observations[ref.index].image_points) * (d + 1)
    local: dict[int, int] = {}
    global_dim = 0
    for v in problem.variables:
        if v.config is None:
            global_dim += v.dim
        else:
            local[v.config] = local.get(v.config, 0) + v.dim
    return {"n_points": problem.obs.n_points, "jacobian_entries": entries,
            "n_parameters": sum(v.dim for v in problem.variables), "global_dim": global_dim,
            "local_dims": list(local.values())}


def parse_bytes(text: str) -> int | None:
    """``"8G"`` -> 8 GiB; ``"0"``/``"off"`` -> None (no limit)."""
    t = text.strip().upper().removesuffix("B").removesuffix("I")
    if t in ("0", "OFF", "NONE", ""):
        return None
    m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*([KMGT]?)", t)
    if not m:
        raise InputError(f"{ENV}={text!r}: expected a number of bytes such as 8G, 512M or "
                         "1000000000, or 0/off to turn the memory check off")
    return int(float(m.group(1)) * _SUFFIX[m.group(2)])


def available_bytes() -> int | None:
    """Memory available to this process [bytes] (MemAvailable, else physical), or None."""
    try:  # one unbuffered read (the field is in the first lines; a text file object costs more)
        fd = os.open("/proc/meminfo", os.O_RDONLY)
        try:
            data = os.read(fd, 8192)
        finally:
            os.close(fd)
        i = data.find(b"MemAvailable:")
        if i >= 0:
            return int(data[i + 13:data.index(b"\n", i)].split()[0]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def _free_bytes() -> int:
    """Free memory (MemFree, by ``sysconf``: no file to read; 0 when unknown)."""
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 0


#: Where the cgroup file systems are mounted, and this process's cgroup membership.
CGROUP_ROOT = "/sys/fs/cgroup"
PROC_CGROUP = "/proc/self/cgroup"
_UNLIMITED = 2**60  # cgroup v1 writes "no limit" as 2^63 rounded down to a page


def _read_small(path: str) -> bytes | None:
    """The first 64 KiB of a small kernel file (one unbuffered read), or None."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        return os.read(fd, 65536)
    except OSError:
        return None
    finally:
        os.close(fd)


def address_space() -> tuple[int, int] | None:
    """``(RLIMIT_AS soft limit, address space mapped now)`` [bytes], None without a limit."""
    try:
        import resource
    except ImportError:  # pragma: no cover - not a Unix
        return None
    try:
        soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    except (OSError, ValueError):  # pragma: no cover
        return None
    if soft == resource.RLIM_INFINITY or soft < 0:
        return None
    used = 0
    data = _read_small("/proc/self/statm")  # first field: total program size [pages]
    if data:
        try:
            used = int(data.split()[0]) * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, IndexError, OSError):
            used = 0
    return int(soft), int(used)


def _cgroup_dirs(root: str, proc: str) -> list[tuple[str, str]]:
    """``(version, folder)`` of the process's memory cgroup and its parents, innermost
    first (v2 then v1). A path that is not mounted (a container sees its own cgroup as
    the root) is simply absent; the walk up then reaches the mounted root."""
    v2 = v1 = None
    data = _read_small(proc) or b""
    for line in data.decode("utf-8", "replace").splitlines():
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        if parts[0] == "0" and parts[1] == "":
            v2 = parts[2]
        elif "memory" in parts[1].split(","):
            v1 = parts[2]
    out = []
    for version, base, rel in (("v2", root, v2), ("v1", os.path.join(root, "memory"), v1)):
        names = [p for p in (rel or "/").split("/") if p and p not in (".", "..")]
        for k in range(len(names), -1, -1):
            out.append((version, os.path.join(base, *names[:k])))
    return out


def _int_file(path: str) -> int | None:
    data = _read_small(path)
    if data is None:
        return None
    text = data.strip()
    if text == b"max":
        return None
    try:
        return int(text)
    except ValueError:
        return None


def _stat_field(path: str, key: str) -> int:
    data = _read_small(path) or b""
    for line in data.splitlines():
        k, _, v = line.partition(b" ")
        if k.decode("ascii", "replace") == key:
            try:
                return int(v)
            except ValueError:
                return 0
    return 0


def cgroup_memory(root: str | None = None, proc: str | None = None) -> tuple[int, int, str] | None:
    """``(limit, available, file)`` of the tightest cgroup memory limit on this process
    [bytes]: cgroup v2 ``memory.max`` minus ``memory.current`` or v1 ``memory.limit_in_bytes``
    minus ``memory.usage_in_bytes``, plus the reclaimable page cache (``inactive_file``);
    None without a limit."""
    root = CGROUP_ROOT if root is None else root
    proc = PROC_CGROUP if proc is None else proc
    best: tuple[int, int, str] | None = None
    seen: set[str] = set()
    for version, d in _cgroup_dirs(root, proc):
        if d in seen:
            continue
        seen.add(d)
        if version == "v2":
            lim_file, use_file, cache_key = "memory.max", "memory.current", "inactive_file"
        else:
            lim_file, use_file, cache_key = ("memory.limit_in_bytes", "memory.usage_in_bytes",
                                             "total_inactive_file")
        limit = _int_file(os.path.join(d, lim_file))
        if limit is None or limit <= 0 or limit >= _UNLIMITED:
            continue
        used = _int_file(os.path.join(d, use_file)) or 0
        cache = _stat_field(os.path.join(d, "memory.stat"), cache_key)
        avail = max(0, min(limit, limit - used + cache))
        if best is None or avail < best[1]:
            best = (limit, avail, os.path.join(d, lim_file))
    return best


def memory_limit(need: int | None = None, *, whole_process: bool = False) -> tuple[int | None, str]:
    """``(limit [bytes] or None for no limit, where it comes from)``: the environment
    variable :data:`ENV` if set, else the smallest of the address space left under
    ``RLIMIT_AS``, the cgroup memory limit and the memory available. ``need``: the bytes
    to be checked; when they fit in half the free memory (sysconf, no file read) the memory
    available is not looked up (MemAvailable is not below half of MemFree, reserves are
    ~1 %); the two hard limits always are. ``whole_process``: ``need`` is the peak of the
    whole process (:func:`estimate_bytes`, :data:`BASE_BYTES` included), so the address
    space mapped already counts only beyond :data:`BASE_BYTES`; otherwise ``need`` comes
    on top of what is mapped."""
    env = os.environ.get(ENV)
    if env is not None:
        return parse_bytes(env), f"{ENV}={env}"
    found: list[tuple[int, str]] = []
    a = address_space()
    if a is not None:
        soft, used = a
        mapped = max(0, used - BASE_BYTES) if whole_process else used
        found.append((max(0, soft - mapped),
                      f"the address-space limit: RLIMIT_AS (ulimit -v) is {_gb(soft)}, "
                      f"{_gb(used)} of it mapped already"))
    g = cgroup_memory()
    if g is not None:
        limit, avail, file = g
        found.append((avail, f"the cgroup memory limit: {file} is {_gb(limit)}, "
                             f"{_gb(limit - avail)} of it in use"))
    if need is None or need > _free_bytes() // 2:
        m = available_bytes()
        if m is not None:
            found.append((m, "the memory available"))
    if not found:
        return None, "the free memory"
    return min(found, key=lambda x: x[0])


def describe_limit() -> str:
    """The tightest memory limit on this process, in words (for an out-of-memory message)."""
    try:
        limit, source = memory_limit()
    except InputError as e:  # a malformed SLRIGID_MEMORY_LIMIT
        return str(e)
    if limit is None:
        return f"no memory limit found ({source})"
    return f"{_gb(limit)} left under {source}"


#: Reading a file takes about this many times its size at the peak (Python objects of the
#: parsed JSON and the validated arrays; measured 5.0 on a 59 MB observations file).
READ_FACTOR = 6


def check_file_memory(file: str, size: int) -> None:
    """Refuse to read a file whose parsed content would not fit (MemoryLimitError)."""
    need = READ_FACTOR * int(size)
    limit, source = memory_limit(need)
    if limit is not None and need > limit:
        raise MemoryLimitError(
            f"{file}: reading this {_gb(int(size))} file would need about {_gb(need)} of memory "
            f"({READ_FACTOR} x its size), more than {_gb(limit)} ({source}); refusing before "
            f"reading it (set {ENV}=<bytes> to change the limit, 0 to turn the check off)")


def _gb(n: int) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.0f} MiB"


def check_bytes(what: str, need: int, doing: str) -> None:
    """Refuse (MemoryLimitError) to allocate ``need`` bytes for ``what`` when they do not fit
    under :func:`memory_limit`; ``doing`` says what is refused (``"decoding it"``)."""
    limit, source = memory_limit(need)
    if limit is not None and need > limit:
        raise MemoryLimitError(
            f"{what} would need about {_gb(need)} of memory, more than {_gb(limit)} ({source}); "
            f"refusing before {doing} (set {ENV}=<bytes> to change the limit, 0 to turn the "
            "check off)")


def check_memory(problem=None, *, counts: dict | None = None, limit: int | None = None) -> int:
    """Raise :class:`MemoryLimitError` when the solve of ``problem`` (or of ``counts``)
    would not fit; return the estimate [bytes]. ``limit`` overrides the environment
    variable and the available memory."""

    c = dict(counts) if counts is not None else problem_counts(problem)
    need = estimate_bytes(dense_limit=MAX_DENSE, **c)
    source = "the given limit"
    if limit is None:
        limit, source = memory_limit(need, whole_process=True)
    if limit is not None and need > limit:
        where = f"{problem.obs.source}: " if problem is not None else ""
        raise MemoryLimitError(
            f"{where}the solve would need about {_gb(need)} of memory ({c['n_points']} corners, "
            f"{c['n_parameters']} parameters), more than {_gb(limit)} ({source}); "
            f"refusing before building the graph (set {ENV}=<bytes> to change the limit, "
            "0 to turn the check off)")
    return need

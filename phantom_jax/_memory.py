"""Memory budget and memory model: how many pairs `pj.intersect` works on at a time.

`pj.intersect` processes a batch of $n$ (ray, curve) pairs in chunks of $c$ pairs: the
inputs are gathered chunk by chunk from the caller's un-broadcast arrays, each chunk is
intersected by one compiled kernel, and its answer is written into the output `Hit`. The
peak memory the call adds to the process is modelled as

$$\\text{bytes}(n, c) = F + W c + H n,$$

- $H$: the output `Hit`, exactly `8 * itemsize + 1 + 5 * 4` bytes per pair (s, t, point,
  normal; the bool `hit`; five int32 fields). It exists for the whole call.
- $W$: the working set per pair of a chunk (gathered inputs, the kernel's temporaries and
  its output for the chunk), per method and dtype, measured (see `_MODEL`).
- $F$: a fixed part (compiling the kernel, XLA's runtime), measured.

The caller's inputs are not counted: they exist before the call, so the available memory the
budget is taken from already excludes them, and they are never broadcast to all pairs.

The budget is `memory_limit=` (bytes) when given, else `$PHANTOM_JAX_MEMORY_LIMIT`, else
`_AVAILABLE_FRACTION` of the available memory (`available_bytes`: `MemAvailable` from
`/proc/meminfo`, capped by a cgroup limit; `sysconf` free pages on other platforms). The
chunk is the largest that fits, capped at `preferred_chunk` (`PREFERRED_CHUNK`, or smaller
for the methods whose temporaries would otherwise be mapped afresh on every call; a larger
chunk is not faster; `pj.intersect` on several devices asks for that many pairs per device,
each chunk being split over them) and rounded down to a power of two (so that few chunk
shapes are ever compiled).
`MemoryError` is raised, before anything is allocated, only when the output plus one chunk of
one pair cannot fit. See docs/memory.md for the measurements behind the constants.
"""

from __future__ import annotations

import functools
import math
import os
import re
from typing import NamedTuple

import numpy as np

# --- the measured model ----------------------------------------------------------------------
#
# (method name, dtype) -> (F fixed bytes, W working-set bytes per pair of a chunk).
# Measured by experiments/bench_memory.py, which re-fits and prints (or --write's) this
# table: re-run it after a kernel changes. Each run is a fresh subprocess (no compilation
# cache) on pairwise "general" rays x 256 curves; measured = VmHWM during the call - VmRSS
# before it. W = max(XLA's memory analysis of the chunk kernel: arguments + temporaries +
# output per pair, the measured RSS slope from chunk 4096 to 65536); F = 1.1 x the largest
# excess of measured over W c + H n (F is mostly compiling the kernel with LLVM).
# Measured 2026-12-15 on the 2-core CPU box (jax 0.10.2, load 9-16), chunks 4096 and 65536
# in one batch plus a loop of 4 (certified: 16) x 4096: model / measured = 1.06 .. 1.48 over
# all 36 runs (the table in docs/memory.md). The certified and linearized rows were re-fitted
# after their kernels changed (session 3, quiet machine, chunks 4096 / 16384 / 65536 and a loop
# of 4 x 4096, both dtypes): refit / measured 1.08 .. 1.22 (the old rows under-predicted them
# at 0.68 .. 0.88). A method not listed (or non-default settings, see `method_key`) gets the
# largest F and W of the table. Every row re-fitted 2026-12-24 (session 28, quiet machine,
# chunks 4096 / 16384 / 65536 and a loop of 16 x 4096, both dtypes): refit / measured
# 1.08 .. 1.32; the rows of 2026-12-15 had fallen to 0.47 .. 1.00 of the measured first-call
# peaks (exact, CPA, phantom, cylinders, linearized) after the kernels changed, certified's
# stood at 1.2 .. 1.8 (docs/memory.md). Certified's rows re-fitted 2026-12-25 (session 33,
# after its pieces moved into the blocks: `--methods certified`, chunks 4096 / 16384 / 65536
# and a loop of 16 x 4096, both dtypes, load 1.5): refit / measured 1.10 .. 1.22 (the rows
# before, 1.06 .. 1.24: the larger per-pair W of the old kernel, a smaller F).
_MODEL: dict[tuple[str, str], tuple[int, int]] = {
    ("certified", "float32"): (1384 << 20, 992),
    ("certified", "float64"): (1366 << 20, 2976),
    ("cpa", "float32"): (441 << 20, 1904),
    ("cpa", "float64"): (405 << 20, 2288),
    ("cylinders", "float32"): (147 << 20, 1200),
    ("cylinders", "float64"): (146 << 20, 2352),
    ("exact", "float32"): (808 << 20, 5632),
    ("exact", "float64"): (884 << 20, 5744),
    ("linearized", "float32"): (270 << 20, 704),
    ("linearized", "float64"): (259 << 20, 1648),
    ("phantom", "float32"): (347 << 20, 1456),
    ("phantom", "float64"): (370 << 20, 832),
}

PREFERRED_CHUNK = 1 << 16
"""The chunk used when memory allows (pairs per device; `_PREFERRED_SMALLER` lowers it for
some methods): large enough that per-chunk overhead is negligible (one dispatch per chunk,
~0.1 ms against ~0.3 s of work), small enough that the working set stays in the low hundreds
of MiB for every method."""

# (method, dtype) -> pairs per device, for the methods whose XLA temporaries at
# `PREFERRED_CHUNK` pairs are large (compiled memory analysis, bytes per pair of the batch
# kernel: certified 1530 float32 / 2660 float64, exact 1690 / 2350, cylinders 920 / 1850;
# phantom 150 / 330, CPA 370 / 575, linearized 260 / 480). XLA allocates a call's
# temporaries afresh and frees them after it; glibc's malloc maps a block above its mmap
# threshold (adaptive, at most 32 MiB) from the system and unmaps it on free, so each call
# wrote to fresh pages, one page fault per 4 KiB (~0.7 us each here). Measured, per device:
# 26.4 MiB of temporaries were reused from call to call, 28.9 MiB faulted in every call
# (the call's other buffers come on top); tests/test_memory.py checks the table against it.
# Measured (65536 general pairs, 2 host devices, `pj.intersect(..., chunk_size=...)`, median
# of 7-9 interleaved calls, minor faults per call): certified float32 57.9 ms (25800 faults)
# -> 47.1 ms (0) at 16384 per device; float64 106 ms (45200) -> 74 ms (0) at 8192 (95 ms and
# still faulting at 16384); cylinders float32 58.4 -> 47.8 ms at 16384, float64 85.5 -> 63.4
# ms at 8192; exact float32 86.6 -> 79.7 ms at 16384 (8192: 165 ms), float64 slower at any
# smaller chunk (123 ms at 32768 per device, 144 at 16384, 167 at 8192: kept); phantom
# float32 14.5 -> 18.6 ms at 16384 (kept). Answers do not depend on the chunk.
# Certified since 2026-12-25 (session 33: plain phantom's iteration on the whole curve, the
# pieces formed inside the blocks, ~670 bytes of temporaries per pair in float32): a chunk's
# fixed work (blocks of the certificate, the refinement and the exact fallback, each run to
# its slowest lane) outweighs the page faults, so larger chunks are faster (measured,
# `pj.intersect(..., chunk_size=...)`, 2 host devices, alternating, general pairs: float32
# 16384 -> 32768 1.35x on 65536 pairs, 32768 -> 65536 1.09x on 2^18; float64 8192 -> 16384
# 1.44x on 65536, 16384 -> 32768 1.26x on 2^18, 32768 -> 65536 0.84x: 32768 kept).
# Float64 certified's chunk program (the input guard included) at 32768 pairs per device
# had grown to 34.0 MiB of temporaries by session 34, above glibc's 32 MiB cap, and faulted
# them in on every call; 26.6 MiB since session 35 (masked compaction indices, the exact
# fallback's answers in per-pair carries), 0 faults per call, 1.2-1.6x faster
# (tests/test_memory.py checks it; docs/speed.md, session 35).
_PREFERRED_SMALLER: dict[tuple[str, str], int] = {
    ("certified", "float64"): 1 << 15,
    ("cylinders", "float32"): 1 << 14,
    ("cylinders", "float64"): 1 << 13,
    ("exact", "float32"): 1 << 14,
}


def preferred_chunk(method, dtype) -> int:
    """Pairs per device that `pj.intersect` works on at a time when memory allows:
    `PREFERRED_CHUNK`, or the smaller chunk of `_PREFERRED_SMALLER` for the method (its
    registry name; a method with other settings counts as its default)."""
    name = method if isinstance(method, str) else method_key(method)
    return _PREFERRED_SMALLER.get((name.rstrip("*"), np.dtype(dtype).name), PREFERRED_CHUNK)

_AVAILABLE_FRACTION = 0.7
"""Share of the available memory one call may use by default: the rest is left for what the
caller does next with the answer and for other processes."""

ENV_VAR = "PHANTOM_JAX_MEMORY_LIMIT"

_MEMINFO = "/proc/meminfo"
_CGROUP_V2 = ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current")
_CGROUP_V1 = (
    "/sys/fs/cgroup/memory/memory.limit_in_bytes",
    "/sys/fs/cgroup/memory/memory.usage_in_bytes",
)


def hit_bytes_per_pair(dtype) -> int:
    """Bytes of one pair's `Hit`: s, t, point (3), normal (3) in `dtype`; the bool `hit`;
    iterations, result, phantom_steps, endpoint, piece as int32."""
    return 8 * np.dtype(dtype).itemsize + 1 + 5 * 4


def method_key(method) -> str:
    """The `_MODEL` name of a method object: its registry name when its settings are the
    defaults the table was measured with; `"certified"` for `Phantom(certified=True)`;
    otherwise the name with `"*"` appended (not in the table: the largest constants).

    Memoized per method (equal settings, equal key): building the default method and
    comparing the two took ~0.5 ms, and `pj.intersect` asks three times a call."""
    try:
        return _method_key_cached(method)
    except TypeError:  # a method with an unhashable field
        return _method_key(method)


@functools.lru_cache(maxsize=256)
def _method_key_cached(method) -> str:
    return _method_key(method)


def _method_key(method) -> str:
    name = getattr(method, "name", type(method).__name__.lower())
    if getattr(method, "certified", False) is True:
        return "certified"
    try:
        default = type(method)()
    except TypeError:  # a method without a default construction: nothing to compare with
        return name + "*"
    return name if method == default else name + "*"


def model_constants(method, dtype) -> tuple[int, int]:
    """`(F, W)` for a method (object or registry name) and dtype. A method the table does
    not know gets the largest constants of any measured method (conservative)."""
    name = method if isinstance(method, str) else method_key(method)
    dt = np.dtype(dtype).name
    try:
        return _MODEL[(name, dt)]
    except KeyError:
        return max(f for f, _ in _MODEL.values()), max(w for _, w in _MODEL.values())


def estimate_bytes(method, dtype, n: int, chunk: int) -> int:
    """Modelled peak bytes `F + W c + H n` that `pj.intersect` adds on `n` pairs,
    `chunk` at a time."""
    fixed, work = model_constants(method, dtype)
    return int(fixed + work * min(chunk, n) + hit_bytes_per_pair(dtype) * n)


# --- available memory ----------------------------------------------------------------------


def _read_meminfo_available(path: str):
    """`MemAvailable` in bytes (the kernel's estimate of memory available to a new workload
    without swapping: free pages plus reclaimable page cache), or None."""
    try:
        with open(path) as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    parts = line.split()
                    scale = {"kb": 1024, "mb": 1 << 20, "gb": 1 << 30}.get(
                        parts[2].lower() if len(parts) > 2 else "", 1
                    )
                    return int(parts[1]) * scale
    except (OSError, ValueError, IndexError):
        return None
    return None


def _read_cgroup_headroom():
    """`limit - usage` of this process's memory cgroup, or None when unlimited/unknown."""
    for limit_path, usage_path in (_CGROUP_V2, _CGROUP_V1):
        try:
            with open(limit_path) as f:
                raw = f.read().strip()
            if raw == "max":
                return None
            limit = int(raw)
            if limit >= 1 << 60:  # v1 "unlimited" is a huge page-rounded number
                return None
            with open(usage_path) as f:
                usage = int(f.read().strip())
            return max(limit - usage, 0)
        except (OSError, ValueError):
            continue
    return None


def _sysconf_available():
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):  # not available on this platform
        return None


def available_bytes():
    """Memory available to this process now, in bytes, or None when unknown.

    Linux: `MemAvailable` of `/proc/meminfo` (not free pages: page cache is reclaimable),
    capped by the memory cgroup's `limit - usage` when there is a limit. Elsewhere:
    `sysconf` free physical pages where the platform has them.
    """
    avail = _read_meminfo_available(_MEMINFO)
    if avail is None:
        avail = _sysconf_available()
    cg = _read_cgroup_headroom()
    if cg is not None:
        avail = cg if avail is None else min(avail, cg)
    return avail


_UNITS = {"": 1, "b": 1, "k": 1 << 10, "kb": 1000, "kib": 1 << 10, "m": 1 << 20, "mb": 10**6,
          "mib": 1 << 20, "g": 1 << 30, "gb": 10**9, "gib": 1 << 30, "t": 1 << 40,
          "tb": 10**12, "tib": 1 << 40}


def parse_bytes(value) -> float:
    """Bytes from a number or a string such as `"8e9"`, `"512MiB"`, `"4 GiB"`, `"4G"`, `"inf"`."""
    if isinstance(value, (int, float, np.integer, np.floating)):
        out = float(value)
    else:
        m = re.fullmatch(r"\s*([0-9.eE+\-]+|inf)\s*([a-zA-Z]*)\s*", str(value))
        if m is None or m.group(2).lower() not in _UNITS:
            raise ValueError(f"cannot read a memory size from {value!r} (e.g. 8e9 or '8GiB')")
        out = float(m.group(1)) * _UNITS[m.group(2).lower()]
    if not out > 0:
        raise ValueError(f"a memory limit must be positive, got {value!r}")
    return out


def memory_budget(memory_limit=None) -> tuple[float, str]:
    """`(bytes, where it came from)`: `memory_limit`, else `$PHANTOM_JAX_MEMORY_LIMIT`, else
    `_AVAILABLE_FRACTION` of `available_bytes()`; `inf` when none of them is known."""
    if memory_limit is not None:
        return parse_bytes(memory_limit), "memory_limit="
    env = os.environ.get(ENV_VAR)
    if env is not None and env.strip():
        return parse_bytes(env), f"${ENV_VAR}"
    avail = available_bytes()
    if avail is None:
        return math.inf, "no limit known"
    return _AVAILABLE_FRACTION * avail, (
        f"{_AVAILABLE_FRACTION:.0%} of the {avail / 2**30:.2f} GiB available"
    )


# --- choosing the chunk ----------------------------------------------------------------------


class Plan(NamedTuple):
    """How a batch is run: `chunk` pairs at a time (`chunk == n`: one batch)."""

    n: int
    chunk: int
    estimate: int  # modelled peak bytes added
    budget: float
    source: str


def _gib(x) -> str:
    return f"{x / 2**30:.2f} GiB" if x >= 2**30 else f"{x / 2**20:.1f} MiB"


def _plan(n: int, fixed: int, work: int, out_each: int, *, chunk_size, memory_limit,
          preferred: int, where_prefix: str, unit: str) -> Plan:
    """The chunk for `n` items under the budget, given the model `fixed + work * c +
    out_each * n` (see `plan_chunk`, `plan_trace`)."""
    budget, source = memory_budget(memory_limit)
    out = out_each * n
    where = (
        f"{where_prefix}: model {_gib(fixed)} fixed + {work} B per {unit} of a chunk + "
        f"{out_each} B per {unit} of output ({_gib(out)}); budget {_gib(budget)} ({source})"
    )
    if chunk_size is not None:
        chunk = min(int(chunk_size), n)
        need = fixed + work * chunk + out
        if need > budget:
            raise MemoryError(
                f"{where}: chunk_size={chunk_size} needs about {_gib(need)}; pass a smaller "
                "chunk_size or leave it out to have the chunk chosen for you"
            )
        return Plan(n, chunk, int(need), budget, source)
    room = budget - fixed - out
    if room < work:
        hint = (
            f"split the batch on the host (fewer {unit}s per call) or raise memory_limit / "
            f"${ENV_VAR}"
            if fixed + work <= budget
            else f"the fixed part alone is above the budget: raise memory_limit / ${ENV_VAR}"
        )
        raise MemoryError(
            f"{where}: even one {unit} at a time needs about {_gib(fixed + work + out)}, "
            f"{_gib(out)} of it the output itself; {hint}"
        )
    fit = preferred if math.isinf(room) else int(min(room // work, preferred))
    if n <= fit:
        chunk = n
    else:
        chunk = 1 << (fit.bit_length() - 1)  # a power of two: few distinct compiled shapes
    return Plan(n, chunk, int(fixed + work * chunk + out), budget, source)


def plan_chunk(method, dtype, n: int, *, chunk_size=None, memory_limit=None,
               preferred: int = PREFERRED_CHUNK, what: str = "pj.intersect") -> Plan:
    """The chunk for `n` pairs of `method` in `dtype` under the memory budget.

    **Arguments:**

    - `method`: a method object (or registry name); `dtype`: the float dtype.
    - `n`: number of pairs.
    - `chunk_size`: an explicit chunk (checked against the budget, not changed).
    - `memory_limit`: bytes (number or string), overriding the environment and the
      available memory.
    - `preferred`: the largest chunk used when memory allows.

    **Returns:** a `Plan`. **Raises:** `MemoryError` (with the numbers) when the output plus
    one chunk of one pair (or the explicit `chunk_size`) does not fit the budget.
    """
    fixed, work = model_constants(method, dtype)
    name = method if isinstance(method, str) else method_key(method)
    return _plan(n, fixed, work, hit_bytes_per_pair(dtype), chunk_size=chunk_size,
                 memory_limit=memory_limit, preferred=preferred, unit="pair",
                 where_prefix=f"{what} of {n} pairs ({name}, {np.dtype(dtype).name})")


# --- pj.trace ----------------------------------------------------------------------------------
#
# A trace of n rays, c rays at a time per device on `ndev` devices, adds
#
#     bytes(n, c) = F_t + W_t * c * ndev + H_t * n
#
# - F_t: fixed, mostly compiling the one traversal program with the method's kernel inside
#   (measured up to 2x the method's own compile in `_MODEL`: exact 690 MiB against 341 MiB);
#   it includes the kernel's working set on slices of `kernel_batch` = 4096 candidate pairs
#   (a larger `kernel_batch` adds the method's `W` per extra pair);
# - W_t: the traversal's working set per ray of a chunk (stack, candidate buffer, the
#   compacted candidate list of `buffer * leaf_size` pairs per ray, the lanes' state and
#   payload; measured at the defaults `buffer=32`, `leaf_size=4` of the linear tree; the SAH
#   tree's leaves of one box make that list 4x shorter and the stack ~1.5x longer, less per
#   ray in all, so the table over-estimates it: docs/memory.md; the traversal step of
#   2026-12-20 evening keeps a ray's stack and buffer in one row, 2 x 74 slots at 10^5
#   segments, plus 8 pending-child arrays and a compacted block of 1/8 of the chunk: about
#   1.3 KB per float32 ray with the candidate list, counted from the shapes, under every
#   W_t of the table);
# - H_t: the output Hit per ray plus `curve` (int32), plus 8 B of `return_stats` counts.
#
# (method, dtype) -> (F_t, W_t), measured by `experiments/bench_memory.py --trace` (fresh
# subprocesses, a 10^4-segment curly-hair scene, secondary rays; W_t = max(XLA's growth per
# ray of chunk, the measured RSS growth less H_t), F_t = 1.1 x the largest excess over
# W_t c + H_t n); a method not listed gets the largest of the table.
_TRACE_MODEL: dict[tuple[str, str], tuple[int, int]] = {
    ("cylinders", "float32"): (217 << 20, 2560),
    ("cylinders", "float64"): (233 << 20, 4864),
    ("exact", "float32"): (788 << 20, 8448),
    ("exact", "float64"): (799 << 20, 3584),
    ("phantom", "float32"): (298 << 20, 10496),
    ("phantom", "float64"): (397 << 20, 12800),
}

PREFERRED_TRACE_CHUNK = 4096
"""Rays per device traced at once when memory allows (the chunk the traversal settings were
measured with, docs/scenes.md)."""


def trace_out_bytes_per_ray(dtype, stats: bool = False) -> int:
    """Bytes of one ray's answer: its `Hit`, the `curve` index, the hit's int32 `kind` (held
    for the derivative until `pj.trace` returns), and the two int32 counts of
    `return_stats=True`."""
    return hit_bytes_per_pair(dtype) + 8 + (8 if stats else 0)


def trace_constants(method, dtype, kernel_batch: int = 4096, ndev: int = 1) -> tuple[int, int]:
    """`(fixed, per ray of a chunk)` bytes of the trace model for `ndev` devices."""
    name = method if isinstance(method, str) else method_key(method)
    try:
        ft, wt = _TRACE_MODEL[(name, np.dtype(dtype).name)]
    except KeyError:
        ft = max(f for f, _ in _TRACE_MODEL.values())
        wt = max(w for _, w in _TRACE_MODEL.values())
    wm = model_constants(method, dtype)[1]
    return int(ft + wm * max((kernel_batch or 4096) - 4096, 0)), int(wt * ndev)


def plan_trace(method, dtype, n: int, *, chunk_size=None, memory_limit=None,
               kernel_batch=None, ndev: int = 1, stats: bool = False,
               preferred: int = PREFERRED_TRACE_CHUNK) -> Plan:
    """The ray chunk (per device) of `pj.trace` on `n` rays under the memory budget: as
    `plan_chunk`, with the trace model above. `MemoryError` (with the numbers) when the output
    plus one ray per device cannot fit (or the explicit `chunk_size` does not)."""
    fixed, work = trace_constants(method, dtype, kernel_batch or 4096, ndev)
    name = method if isinstance(method, str) else method_key(method)
    per_dev = -(-n // ndev)  # the output counted for per_dev * ndev >= n rays (padding)
    plan = _plan(per_dev, fixed, work, trace_out_bytes_per_ray(dtype, stats) * ndev,
                 chunk_size=chunk_size, memory_limit=memory_limit, preferred=preferred,
                 unit="ray", where_prefix=f"pj.trace of {n} rays ({name}, "
                 f"{np.dtype(dtype).name}, {ndev} device{'s' if ndev > 1 else ''})")
    return plan._replace(n=n)

"""`intersect` and `intersect_pairwise`: validation, broadcasting and batching.

Batching is vmap over a flattened batch of (ray, curve) pairs, optionally in chunks
(`lax.map(..., batch_size=chunk_size)`) to bound memory. Every pair is checked first
(`_geometry.check_pair`); a bad pair gets its result code and `hit=False`, and runs the
kernel on a benign stand-in so that it costs no more than a clean miss.
"""

from __future__ import annotations

import math
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _geometry as geo
from ._base import AbstractMethod, resolve_method
from ._types import Curves, Hit, Rays


def _override_bad(h: Hit, code) -> Hit:
    """A bad pair's answer: its result code, a miss, placeholders (one pair)."""
    bad = code != 0
    dtype = h.s.dtype
    return Hit(
        hit=h.hit & ~bad,
        s=jnp.where(bad, jnp.asarray(jnp.inf, dtype), h.s),
        t=jnp.where(bad, 0, h.t).astype(dtype),
        point=jnp.where(bad, 0, h.point).astype(dtype),
        normal=jnp.where(bad, 0, h.normal).astype(dtype),
        iterations=h.iterations,
        result=jnp.where(bad, code, h.result).astype(jnp.int32),
        phantom_steps=h.phantom_steps,
        endpoint=jnp.where(bad, -1, h.endpoint),
        piece=jnp.where(bad, -1, h.piece),
    )


def _guarded_batch(method: AbstractMethod, o, d, tmin, tmax, points, radii) -> Hit:
    """Check, sanitise, intersect and override a batch laid out batch-minor."""
    code = _batch_minor(geo.check_pair)(o, d, tmin, tmax, points, radii)
    args = _batch_minor(geo.sanitize_pair)(code != 0, o, d, tmin, tmax, points, radii)
    h = method.batch_kernel(*args)
    return _batch_minor(_override_bad)(h, code)


def _batch_minor(f):
    """vmap over a trailing batch axis. XLA on CPU vectorises elementwise work over the
    minor dimension; with the batch there, each per-pair scalar is one contiguous vector
    (about 3-9x faster than batch-major for these kernels, measured on 2 cores)."""
    return jax.vmap(f, in_axes=-1, out_axes=-1)


def _to_minor(x):
    return jnp.moveaxis(x, 0, -1)


def _from_minor(x):
    return jnp.moveaxis(x, -1, 0)


@eqx.filter_jit
def _intersect_flat(method, o, d, tmin, tmax, points, radii, chunk_size):
    f = lambda *args: _guarded_batch(method, *args)
    args = tuple(_to_minor(a) for a in (o, d, tmin, tmax, points, radii))
    n = o.shape[0]
    if chunk_size is None or chunk_size >= n:
        return jax.tree_util.tree_map(_from_minor, f(*args))
    # bounded memory: pad to whole chunks, map over chunks sequentially
    k = -(-n // chunk_size)
    pad = k * chunk_size - n

    def split(a):
        a = jnp.concatenate([a, jnp.repeat(a[..., :1], pad, axis=-1)], axis=-1) if pad else a
        return jnp.moveaxis(a.reshape(a.shape[:-1] + (k, chunk_size)), -2, 0)

    out = jax.lax.map(lambda xs: f(*xs), tuple(split(a) for a in args))
    merge = lambda x: jnp.moveaxis(x, 0, -2).reshape(x.shape[1:-1] + (k * chunk_size,))[..., :n]
    return jax.tree_util.tree_map(lambda x: _from_minor(merge(x)), out)


def _empty_hit(batch, dtype) -> Hit:
    z = lambda *s: jnp.zeros(batch + s, dtype)
    i = lambda: jnp.zeros(batch, jnp.int32)
    return Hit(
        hit=jnp.zeros(batch, bool), s=jnp.full(batch, jnp.inf, dtype), t=z(), point=z(3),
        normal=z(3), iterations=i(), result=i(), phantom_steps=i(), endpoint=i() - 1,
        piece=i() - 1,
    )


# --- memory guard ---------------------------------------------------------------------------
#
# Bytes per pair, in units of the float itemsize: the flattened broadcast inputs (24 numbers:
# origin, direction, tmin, tmax, 12 control points, 4 radii) exist about 3 times (broadcast
# copy, batch-minor copy, chunk padding), the Hit (9 floats + 5 int32/bool) about twice; and
# the kernels' working set per pair being intersected at once (the chunk), measured with
# XLA's memory analysis (temp bytes of `pj.intersect` on 4096 pairs in float64, by
# experiments/bench_scale.py: phantom 1.1 KB = 141 itemsizes, exact 7.3 KB = 918 itemsizes;
# 1024 covers both).
_IO_UNITS = 3 * 24 + 2 * 14
_WORK_UNITS = 1024
_MEMORY_FRACTION = 0.5


def _available_bytes():
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):  # not available on this platform
        return None


def estimate_bytes(n: int, itemsize: int, chunk_size=None) -> int:
    """Estimated peak bytes of `intersect` on `n` pairs (`chunk_size` at a time)."""
    live = n if chunk_size is None else min(n, chunk_size)
    return itemsize * (n * _IO_UNITS + live * _WORK_UNITS)


def _check_memory(n, itemsize, chunk_size, memory_limit):
    if memory_limit is None:
        env = os.environ.get("PHANTOM_JAX_MEMORY_LIMIT")
        if env is not None:
            memory_limit = float(env)
        else:
            avail = _available_bytes()
            if avail is None:
                return
            memory_limit = _MEMORY_FRACTION * avail
    need = estimate_bytes(n, itemsize, chunk_size)
    if need > memory_limit:
        io_only = estimate_bytes(n, itemsize, 1)
        hint = (
            f"pass chunk_size (e.g. chunk_size={2**16}) to bound the working set"
            if io_only <= memory_limit
            else "even the inputs and outputs alone do not fit: intersect fewer pairs per "
            "call (split the batch on the host)"
        )
        raise MemoryError(
            f"pj.intersect on {n} pairs needs about {need / 2**30:.2f} GiB, above the limit of "
            f"{memory_limit / 2**30:.2f} GiB (half the available RAM, or memory_limit= / "
            f"$PHANTOM_JAX_MEMORY_LIMIT); {hint}"
        )


def intersect(rays: Rays, curves: Curves, method="phantom", *, chunk_size=None,
              memory_limit=None, **options) -> Hit:
    """Intersect rays with tube curves.

    **Arguments:**

    - `rays`: `pj.Rays` of batch shape `A`.
    - `curves`: `pj.Curves` of batch shape `B`; `A` and `B` broadcast like numpy
      (`(N,)` with `(N,)` pairs them, `(N, 1)` with `(M,)` gives all `(N, M)` pairs).
    - `method`: a name ("phantom", "exact", "cpa", "linearized", "cylinders") or a method
      object such as `pj.Phantom(splits=8)`.
    - `chunk_size`: optional int; pairs are processed `chunk_size` at a time (bounded memory).
    - `memory_limit`: optional bytes; a batch whose estimated peak memory
      (`estimate_bytes`) is above it raises `MemoryError` before anything is allocated.
      Default: `$PHANTOM_JAX_MEMORY_LIMIT`, else half the available RAM.
    - `**options`: fields of the method (`splits=8` with "phantom" is `pj.Phantom(splits=8)`).

    **Returns:** a `pj.Hit` of the broadcast batch shape.

    Works under `jax.jit` and `jax.vmap`. Wrong shapes or mixed dtypes raise `ValueError`;
    non-finite or degenerate pairs give `hit=False` and a non-zero `result`.
    """
    if not isinstance(rays, Rays):
        raise ValueError(f"rays must be a pj.Rays, got {type(rays).__name__}")
    if not isinstance(curves, Curves):
        raise ValueError(f"curves must be a pj.Curves, got {type(curves).__name__}")
    m = resolve_method(method, options)
    if rays.dtype != curves.dtype:
        raise ValueError(
            f"rays have dtype {rays.dtype} but curves have dtype {curves.dtype}; convert one "
            "explicitly (phantom_jax does not upcast silently)"
        )
    if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f"chunk_size must be a positive int or None, got {chunk_size!r}")
    try:
        batch = tuple(np.broadcast_shapes(rays.shape, curves.shape))
    except ValueError:
        raise ValueError(
            f"rays batch shape {rays.shape} and curves batch shape {curves.shape} do not "
            "broadcast"
        ) from None
    n = math.prod(batch)
    if n == 0:
        return _empty_hit(batch, rays.dtype)
    _check_memory(n, jnp.dtype(rays.dtype).itemsize, chunk_size, memory_limit)
    flat = lambda x, tail: jnp.broadcast_to(x, batch + tail).reshape((n,) + tail)
    h = _intersect_flat(
        m,
        flat(rays.origins, (3,)),
        flat(rays.directions, (3,)),
        flat(rays.tmin, ()),
        flat(rays.tmax, ()),
        flat(curves.points, (4, 3)),
        flat(curves.radii, (4,)),
        chunk_size,
    )
    return jax.tree_util.tree_map(lambda x: x.reshape(batch + x.shape[1:]), h)


def intersect_pairwise(rays: Rays, curves: Curves, method="phantom", **options) -> Hit:
    """Every ray against every curve: batch shape `rays.shape + curves.shape`."""
    if not isinstance(rays, Rays):
        raise ValueError(f"rays must be a pj.Rays, got {type(rays).__name__}")
    if not isinstance(curves, Curves):
        raise ValueError(f"curves must be a pj.Curves, got {type(curves).__name__}")
    k = len(curves.shape)
    expand = lambda x, tail: x.reshape(rays.shape + (1,) * k + tail)
    r = Rays(
        expand(rays.origins, (3,)),
        expand(rays.directions, (3,)),
        expand(rays.tmin, ()),
        expand(rays.tmax, ()),
    )
    return intersect(r, curves, method, **options)

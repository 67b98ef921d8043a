"""`intersect` and `intersect_pairwise`: validation, broadcasting, chunking.

A call on rays of batch shape `A` and curves of batch shape `B` intersects the `n` pairs of
the broadcast shape `S`, `c` pairs at a time, where `c` comes from the memory budget
(`_memory.plan_chunk`; `chunk_size=` overrides it):

1. **gather**: a chunk's pairs are read from the caller's *un-broadcast* arrays by index
   arithmetic on `S` (`_source_index`): 10^4 rays x 10^4 curves never build 10^8 copies of
   the inputs, only one chunk's;
2. **kernel**: every pair is checked (`_geometry.check_pair`); a bad pair gets its result
   code and `hit=False`, and runs the kernel on a benign stand-in so that it costs no more
   than a clean miss (`_guarded_batch`, batch-minor; `_guarded_chunk` takes the rays and
   gives the Hit batch-major, as the caller's arrays are, and moves their batch axis inside
   the kernel's program, where XLA fuses the transposes into the first and last fusions);
3. **write**: the chunk's answer is written in place into the output `Hit`, which is the
   only `n`-sized allocation.

Every chunk has the same shape `c`: the last one is moved back to end at `n` (it overlaps
the one before and rewrites those pairs with the same answers), so nothing is padded and one
compiled kernel serves every chunk; and since the kernel is compiled separately from the
(cheap) gather and write, it is compiled once per method, dtype and chunk, whatever the
batch shape of the call.

Called eagerly, the chunks run in a host loop (one compiled call per chunk, optional
`progress=`). Under `jax.jit`, `jax.vmap` or autodiff (traced inputs) the same three steps
run in a `lax.fori_loop` (or once, when one chunk holds the batch), so the call stays
traceable.

**Derivatives.** The kernel runs on the inputs with their tangents stopped
(`lax.stop_gradient`), so under `jax.grad`, `jax.jvp` or `jax.linearize` it is the very
program a forward call compiles (called eagerly: the same compiled program, no new compile),
and the derivative is attached to the finished Hit outside it (`attach_derivatives`, a
`custom_jvp` identity whose rule is `_geometry.hit_tangents` on each pair: the implicit
derivative that `make_hit` gives inside a kernel, computed from the Hit's `hit`, `kind`, `t`
and `s`; `pj.trace` and `pj.render` attach theirs the same way, at each ray's curve). With
the derivative inside the kernel, the test suite's batch gradient program of 64 pairs
(forward and reverse mode, vmapped) compiled 2-4x as long as the forward one (the
linearized kernel and the polished root duplicated into every output fusion), and an eager
gradient compiled the kernel again (docs/gradients.md has the measurements).

**Devices.** With several devices (`devices=`, default all of `jax.devices()`; on a CPU,
`jax.config.update("jax_num_cpu_devices", os.cpu_count())` before JAX starts makes one host
device per core), each chunk's pairs are split evenly over them by `jax.shard_map`
(`_sharded_batch`): one SPMD program, compiled once, each device running the kernel on its
share. A pair's answer depends only on the pair, so hit flags, result codes and iteration
counts equal the one-device answer; floats agree to rounding (XLA fuses the partitioned
program on its own). On this 2-core CPU two host devices run phantom 1.3-1.4x faster end to
end than one device with XLA's two intra-op threads (2^18 float32 pairs; its kernel alone on
a 131072-pair chunk 1.9-2.4x; README, "Speed"): XLA's threads share out the small fusions
inside the lane loop at a loss, a device per core runs them on its own core.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jax.sharding import Mesh, NamedSharding, PartitionSpec

from . import _geometry as geo
from . import _memory
from . import _xla
from ._base import AbstractMethod, resolve_method
from ._progress import reporter
from ._schedule import batch_minor
from ._types import Curves, Hit, Rays, mask_misses, miss_hit, without_kind

_MAX_PAIRS = 2**31 - 1  # pair indices are int32 inside the compiled gather


def _override_bad(h: Hit, code) -> Hit:
    """A bad pair's answer: its result code and the miss placeholders (one pair)."""
    h = mask_misses(code == 0, h)
    return dataclasses.replace(h, result=jnp.where(code != 0, code, h.result).astype(jnp.int32))


# --- the per-chunk kernel ------------------------------------------------------------------------


def _guarded_batch(method: AbstractMethod, o, d, tmin, tmax, points, radii) -> Hit:
    """Check, sanitise, intersect and override a batch laid out batch-minor (`o` `(3, B)`,
    `points` `(4, 3, B)`, ...; the Hit's fields carry the batch last)."""
    code = batch_minor(geo.check_pair)(o, d, tmin, tmax, points, radii)
    args = geo.sanitize_pair(code != 0, o, d, tmin, tmax, points, radii)  # batch-minor as is
    h = method.batch_kernel(*args)
    return batch_minor(_override_bad)(h, code)


# The batch axis of each kernel argument (`o, d, tmin, tmax, points, radii`): the rays as the
# caller holds them (a chunk's rays are a slice of the caller's arrays, handed to the kernel
# without a copy where they are host memory: `_host_rows`), the curves batch-minor (a curve
# for all rays is broadcast once per call: inside the kernel its transposes were re-read by
# every fusion that reads the points, 0.92x on 2^20 rays at one curve; `_rows_of`)
_ARG_AXES = (0, 0, 0, 0, -1, -1)
_SIDE_AXES = {"rays": _ARG_AXES[:4], "curves": _ARG_AXES[4:]}


def _guarded_chunk(method: AbstractMethod, o, d, tmin, tmax, points, radii) -> Hit:
    """`_guarded_batch` on a chunk laid out as `_ARG_AXES` says (`o, d` `(B, 3)`, `points`
    `(4, 3, B)`), its Hit batch-major. The rays' and the Hit's batch axes move inside the
    kernel's program, fused into its first and last fusions (measured, 2^20 float32 rays at
    one curve on two host devices: moved outside it, by programs of their own, and the
    rays sliced into a copy, they cost 4-5% of the call)."""
    h = _guarded_batch(method, *_minor_args((o, d, tmin, tmax, points, radii)))
    return jax.tree_util.tree_map(_from_minor, h)


def _minor_args(args: tuple) -> tuple:
    """Kernel arguments laid out as `_ARG_AXES` -> batch-minor, as `_guarded_batch` and
    `batch_kernel` take them."""
    o, d, *rest = args
    return (_to_minor(o), _to_minor(d), *rest)


def _pair_spec(x, axis: int = 0):
    """Axis `axis` of `x` (its batch axis) split over the mesh's "pairs" axis."""
    spec = [None] * x.ndim
    spec[axis] = "pairs"
    return PartitionSpec(*spec)


def _mesh(devs: tuple) -> Mesh:
    return Mesh(np.asarray(devs), ("pairs",))


def _sharded_batch(method: AbstractMethod, devs: tuple, *args) -> Hit:
    """`_guarded_chunk` (arguments laid out as `_ARG_AXES`, the Hit batch-major) with the
    pairs split evenly over the devices `devs` by `jax.shard_map` (padded with copies of
    the last pair to a multiple of their number, and cut back); one device is
    `_guarded_chunk` itself."""
    ndev = len(devs)
    if ndev == 1:
        return _guarded_chunk(method, *args)
    n = args[0].shape[0]
    pad = -n % ndev
    if pad:
        edge = lambda a, ax: jnp.repeat(jax.lax.slice_in_dim(a, -1, None, axis=ax), pad, ax)
        args = tuple(jnp.concatenate([a, edge(a, ax)], axis=ax)
                     for a, ax in zip(args, _ARG_AXES))

    def local(a, ax):  # one device's part of `a`
        shape = list(a.shape)
        shape[ax] //= ndev
        return jax.ShapeDtypeStruct(tuple(shape), a.dtype)

    local = jax.eval_shape(partial(_guarded_chunk, method),
                           *(local(a, ax) for a, ax in zip(args, _ARG_AXES)))
    f = jax.shard_map(
        partial(_guarded_chunk, method), mesh=_mesh(devs),
        in_specs=tuple(_pair_spec(a, ax) for a, ax in zip(args, _ARG_AXES)),
        out_specs=jax.tree_util.tree_map(_pair_spec, local), check_vma=False,
    )
    h = f(*args)
    return jax.tree_util.tree_map(lambda x: x[:n], h) if pad else h


def _to_minor(x):
    return jnp.moveaxis(x, 0, -1)


def _from_minor(x):
    return jnp.moveaxis(x, -1, 0)


# --- gathering a chunk from un-broadcast inputs ----------------------------------------------


class _Sources(eqx.Module):
    """The caller's arrays flattened to their own (un-broadcast) batch: rays `(Nr, ...)`,
    curves `(Nc, ...)`, and the static shapes that map a pair index to a ray and a curve."""

    origins: jax.Array
    directions: jax.Array
    tmin: jax.Array
    tmax: jax.Array
    points: jax.Array
    radii: jax.Array
    batch: tuple = eqx.field(static=True)  # the broadcast batch shape S
    ray_shape: tuple = eqx.field(static=True)  # rays' batch shape, left-padded with 1s to len(S)
    curve_shape: tuple = eqx.field(static=True)

    @classmethod
    def build(cls, rays: Rays, curves: Curves, batch: tuple) -> "_Sources":
        pad = lambda s: (1,) * (len(batch) - len(s)) + tuple(s)
        nr, nc = math.prod(rays.shape), math.prod(curves.shape)
        return cls(
            rays.origins.reshape(nr, 3), rays.directions.reshape(nr, 3),
            rays.tmin.reshape(nr), rays.tmax.reshape(nr),
            curves.points.reshape(nc, 4, 3), curves.radii.reshape(nc, 4),
            tuple(batch), pad(rays.shape), pad(curves.shape),
        )


def _source_index(i, batch: tuple, shape: tuple):
    """Flat index into an array of batch shape `shape` (broadcast to `batch`) of the element
    at flat index `i` of `batch` (C order): the multi-index of `i`, with 0 on broadcast axes."""
    if shape == batch:
        return i
    idx = jnp.zeros_like(i)
    stride = 1
    rest = i
    for size, own in zip(reversed(batch), reversed(shape)):
        j = rest % size
        rest = rest // size
        if own != 1:
            idx = idx + j * stride
            stride *= own
    return idx


def _pair_rows(start, chunk: int, batch: tuple, ray_shape: tuple, curve_shape: tuple):
    """The rows of the caller's (un-broadcast) rays and curves that pairs `start .. start +
    chunk - 1` of the broadcast batch read: `(r, c)`, int32 `(chunk,)` each."""
    i = jnp.asarray(start, jnp.int32) + jnp.arange(chunk, dtype=jnp.int32)
    return _source_index(i, batch, ray_shape), _source_index(i, batch, curve_shape)


def _rows_of(xs, shape: tuple, batch: tuple, start, chunk: int, axis: int):
    """The rows of the arrays `xs` (one side's sources, batch shape `shape` broadcast to
    `batch`) that pairs `start .. start + chunk - 1` read, their batch axis `axis` (0, or
    -1: batch-minor). Two
    layouts are read without an index gather (XLA's gather costs ~0.7 ns an entry here;
    measured, 2^20 rays at one curve in chunks of 131072: the chunks' gathers 17 ms of a
    150 ms call): a side as large as the batch (its rows `start ..`, a slice: `start` <=
    n - chunk whenever chunk <= n, as the callers make it) and a side of one row
    (broadcast)."""
    n_rows = xs[0].shape[0]
    lay = _to_minor if axis == -1 else (lambda x: x)
    if shape == batch and chunk <= n_rows:
        return tuple(lay(jax.lax.dynamic_slice_in_dim(x, start, chunk, axis=0)) for x in xs)
    if n_rows == 1:
        return _broadcast_to(tuple(map(lay, xs)), chunk, axis)
    i = jnp.asarray(start, jnp.int32) + jnp.arange(chunk, dtype=jnp.int32)
    k = _source_index(i, batch, shape)
    return tuple(lay(jnp.take(x, k, axis=0, mode="clip")) for x in xs)


def _side_impl(src: _Sources, start, chunk: int, side: str) -> tuple:
    """The kernel arguments (laid out as `_ARG_AXES`) of one side ("rays": `o, d, tmin,
    tmax`; "curves": `points, radii`) of pairs `start .. start + chunk - 1`."""
    start = jnp.asarray(start, jnp.int32)
    xs, shape = (((src.origins, src.directions, src.tmin, src.tmax), src.ray_shape)
                 if side == "rays" else ((src.points, src.radii), src.curve_shape))
    return _rows_of(xs, shape, src.batch, start, chunk, _SIDE_AXES[side][0])


def _gather_impl(src: _Sources, start, chunk: int):
    """The kernel arguments (laid out as `_ARG_AXES`) of pairs `start .. start + chunk - 1`."""
    return _side_impl(src, start, chunk, "rays") + _side_impl(src, start, chunk, "curves")


def _write_impl(out: Hit, h: Hit, start) -> Hit:
    """`out` (`n` pairs) with pairs `start ..` replaced by the chunk `h`."""
    upd = lambda o, x: jax.lax.dynamic_update_slice_in_dim(o, x, start, axis=0)
    return jax.tree_util.tree_map(upd, out, h)


# Three compiled pieces for the eager loop: the kernel (expensive to compile; depends only on
# the method, dtype and chunk) apart from the gather and the write (cheap; they depend on the
# call's shapes), so a new batch shape costs no kernel compile once the chunk shape is known.
_gather = jax.jit(_gather_impl, static_argnames="chunk")
_side = jax.jit(_side_impl, static_argnames=("chunk", "side"))
_kernel = _xla.jit(_sharded_batch, filter=True, method_arg=0)  # eager only: with the CPU options (_xla)
_write = jax.jit(_write_impl, donate_argnums=0)  # in place: the output is never copied
_cut = jax.jit(lambda h, n: jax.tree_util.tree_map(lambda x: x[:n], h), static_argnums=1)
_alloc = jax.jit(lambda shape, dtype, kind: miss_hit(shape, dtype) if kind
                 else without_kind(miss_hit(shape, dtype)), static_argnums=(0, 1, 2))


def _side_rows(src: _Sources, side: str) -> int:
    return (src.origins if side == "rays" else src.points).shape[0]


def _broadcast_side(src: _Sources, chunk: int, side: str, devs: tuple) -> tuple:
    """The kernel arguments of a one-row side for a whole chunk, split over `devs` like
    the gathered ones: each device broadcasts its own part (XLA's partitioner: no copy of
    the broadcast between devices)."""
    args = _side(src, np.int32(0), chunk=1, side=side)  # one row
    axis = _SIDE_AXES[side][0]
    if len(devs) == 1:
        return _broadcast_to(args, chunk, axis)
    mesh = _mesh(devs)
    rows = jax.device_put(args, NamedSharding(mesh, PartitionSpec()))  # one row per device
    shardings = tuple(NamedSharding(mesh, _pair_spec(a, axis)) for a in args)
    return _broadcaster(shardings)(rows, chunk, axis)


def _broadcast_to(args, chunk: int, axis: int):
    """`args` (one pair each, its batch axis `axis`: 0 or -1) broadcast to `chunk` pairs."""
    shape = lambda a: (chunk,) + a.shape[1:] if axis == 0 else a.shape[:-1] + (chunk,)
    return tuple(jnp.broadcast_to(a, shape(a)) for a in args)


@functools.lru_cache(maxsize=None)
def _broadcaster(shardings: tuple):
    return jax.jit(_broadcast_to, static_argnums=(1, 2), out_shardings=shardings)


def _on_host(x) -> bool:
    """`x` is one CPU device's array (its buffer is host memory that numpy can view)."""
    return len(x.devices()) == 1 and next(iter(x.devices())).platform == "cpu"


def _on(xs: list, dev) -> list:
    """The committed single-device arrays `xs` on device `dev`, in one batched transfer.
    Between two CPU devices through numpy views of their buffers: JAX's CPU client shares
    aligned host memory both ways, so nothing is copied (measured: 4 MB in 0.03 ms;
    `jax.device_put` between host devices copies at ~2.5 GB/s here, 1.45 ms)."""
    if not xs:
        return []
    cpu = dev.platform == "cpu" and all(map(_on_host, xs))
    moved = [x for x in xs if x.devices() != {dev}]
    if not moved:
        return list(xs)
    put = jax.device_put([np.asarray(x) for x in moved] if cpu else moved, dev)
    it = iter(put)
    return [x if x.devices() == {dev} else next(it) for x in xs]


def _host_rows(src: _Sources, devs: tuple):
    """Numpy views of the rays' arrays where a chunk's rays are a slice of them (rays as
    many as the pairs, `_rows_of`) and they and `devs` are host memory, else None. A slice
    of such a view is handed to a device without a copy (JAX's CPU client shares aligned
    host memory; an array split over devices is left out: numpy would copy it whole). Only
    the call holds the views: the caller's arrays stay donatable after it (tested)."""
    xs = (src.origins, src.directions, src.tmin, src.tmax)
    if (src.ray_shape != src.batch or not all(map(_on_host, xs))
            or any(d.platform != "cpu" for d in devs)):
        return None
    return tuple(np.asarray(x) for x in xs)


def _split_side(src: _Sources, start, chunk: int, side: str, devs: tuple, views=None) -> tuple:
    """One side's kernel arguments of pairs `start .. start + chunk - 1` as arrays split
    over `devs` (`_pair_spec`): each device's part gathered where the caller's arrays are
    and moved by `_on`, or with `views` (`_host_rows`) sliced from them, not copied. Needs
    start + chunk <= n (the slices of `_rows_of`)."""
    ndev = len(devs)
    per = chunk // ndev
    if views is None:
        parts = [_on(list(_side(src, start + np.int32(k * per), chunk=per, side=side)),
                     devs[k]) for k in range(ndev)]
    else:
        parts = [jax.device_put([v[int(start) + k * per:][:per] for v in views], devs[k])
                 for k in range(ndev)]
    if ndev == 1:
        return tuple(parts[0])
    mesh = _mesh(devs)

    def whole(i, axis):
        shape = list(parts[0][i].shape)
        shape[axis] = chunk
        sharding = NamedSharding(mesh, _pair_spec(parts[0][i], axis))
        return jax.make_array_from_single_device_arrays(tuple(shape), sharding,
                                                        [p[i] for p in parts])

    return tuple(whole(i, axis) for i, axis in enumerate(_SIDE_AXES[side]))


def _write_parts_impl(out: Hit, parts: tuple, starts: tuple) -> Hit:
    for h, start in zip(parts, starts):
        out = _write_impl(out, h, start)
    return out


_write_parts = jax.jit(_write_parts_impl, donate_argnums=0)


def _write_home(out: Hit, h: Hit, start, home) -> Hit:
    """`_write` of a chunk's answer `h` (split over devices) into `out` (on `home`): each
    device's part moved by `_on`, all written by one call."""
    leaves, treedef = jax.tree_util.tree_flatten(h)
    by_device = [{sh.device: sh for sh in leaf.addressable_shards} for leaf in leaves]
    parts, starts = [], []
    for dev in by_device[0]:
        shards = [b[dev] for b in by_device]
        parts.append(jax.tree_util.tree_unflatten(treedef, _on([sh.data for sh in shards], home)))
        starts.append(start + np.int32(shards[0].index[0].start or 0))
    return _write_parts(out, tuple(parts), tuple(starts))


def _run_eager(method, src: _Sources, n: int, chunk: int, dtype, progress, devs: tuple,
               kind: bool) -> Hit:
    # the kernel's Hit carries `kind`; the output keeps it only when a derivative will be
    # attached (`kind`), the kernel program is the same either way
    # several devices: a chunk is a multiple of ndev pairs (the gather clips the indices of
    # the few pairs past n; their answers are dropped), each device's part gathered where
    # the caller's arrays are (host rays: sliced from a view of them, `_host_rows`) and
    # handed to it (only a chunk is ever gathered: replicating
    # the sources on every device was a few ms per chunk faster but would hold the caller's
    # arrays ndev times), and its answer comes back to the first device, where the output
    # lives; between host devices nothing is copied (`_on`)
    ndev = len(devs)
    chunk = -(-min(chunk, n) // ndev) * ndev
    if ndev == 1:
        split, home = (lambda a, axis: a), (lambda h: h)
    else:
        mesh, home_dev = _mesh(devs), devs[0]
        split = lambda a, axis: jax.device_put(a, NamedSharding(mesh, _pair_spec(a, axis)))
        home = lambda h: jax.device_put(h, home_dev)
    # a side of one row (one curve for all rays, say) is the same in every chunk: broadcast
    # once per call, on each device (`_broadcast_side`), instead of being gathered and split
    # with every chunk
    fixed = {side: _broadcast_side(src, chunk, side, devs) for side in ("rays", "curves")
             if _side_rows(src, side) == 1}

    views = {"rays": _host_rows(src, devs), "curves": None}

    def gather(src, start, chunk):
        def part(side):
            if chunk > n or (ndev == 1 and views[side] is None):  # (chunk > n: one chunk,
                # padded, the indices past n clipped: gathered whole, then split)
                return tuple(map(split, _side(src, start, chunk=chunk, side=side),
                                 _SIDE_AXES[side]))
            return _split_side(src, start, chunk, side, devs, views[side])

        sides = [fixed.get(side) or part(side) for side in ("rays", "curves")]
        return sides[0] + sides[1]

    keep = (lambda h: h) if kind else without_kind
    if chunk >= n:
        h = keep(home(_kernel(method, devs, *gather(src, np.int32(0), chunk=chunk))))
        out = h if chunk == n else _cut(h, n)
        if progress:
            with reporter(progress, n, "pj.intersect") as report:
                jax.block_until_ready(out)
                report(n)
        return out
    out = _alloc((n,), jnp.dtype(dtype), kind)
    k = -(-n // chunk)
    with reporter(progress, n, "pj.intersect") as report:
        for j in range(k):
            start = np.int32(min(j * chunk, n - chunk))  # the last chunk ends at n
            h = keep(_kernel(method, devs, *gather(src, start, chunk=chunk)))
            out = _write(out, h, start) if ndev == 1 else _write_home(out, h, start, home_dev)
            # one chunk in flight at a time: bounded memory, and honest progress
            jax.block_until_ready(out.s)
            report(min((j + 1) * chunk, n))
    return out


@eqx.filter_jit  # one primitive for the caller's trace: under a bare vmap or grad, the
# kernel is not run op by op (n, chunk and dtype are static)
def _run_traced(method, src: _Sources, n: int, chunk: int, dtype, devs: tuple) -> Hit:
    if chunk >= n:
        return _sharded_batch(method, devs, *_gather_impl(src, 0, n))

    def body(j, out):
        start = jnp.minimum(j * chunk, n - chunk).astype(jnp.int32)
        h = _sharded_batch(method, devs, *_gather_impl(src, start, chunk))
        return _write_impl(out, h, start)

    return jax.lax.fori_loop(0, -(-n // chunk), body, miss_hit((n,), dtype))


# --- derivatives: attached to the finished Hit --------------------------------------------


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _attach(normal_mode, fields, hit, kind, rows, origins, directions, points, radii):
    """The identity on a Hit's `fields = (s, t, point, normal)` (batch-major, `n` results),
    whose derivative along the caller's arrays is `make_hit`'s (module docstring,
    "Derivatives"). Result `i` is the pair of ray `rows[0][i]` of `origins, directions` and
    curve `rows[1][i]` of `points, radii` (int32 `(n,)` each)."""
    return fields


@_attach.defjvp
def _attach_jvp(normal_mode, primals, tangents):
    fields, hit, kind, (r, c), origins, directions, points, radii = primals
    _, _, _, _, do, dd, dp, dr = tangents
    take = lambda x, k: jnp.take(x, k, axis=0, mode="clip")
    per_pair = (take(origins, r), take(directions, r), take(points, c), take(radii, c),
                take(do, r), take(dd, r), take(dp, c), take(dr, c))
    s, t = fields[0], fields[1]
    out = jax.vmap(partial(geo.hit_tangents, normal_mode=normal_mode))(hit, kind, t, s, *per_pair)
    return fields, out


@functools.partial(jax.jit, static_argnums=(0,))
def attach_derivatives(normal_mode: str, h: Hit, rows, origins, directions, points,
                       radii) -> Hit:
    """`h` (flat, batch-major, with `kind`) whose `s, t, point, normal` carry the derivative
    of each result's pair along the caller's `origins (Nr, 3), directions (Nr, 3), points
    (Nc, 4, 3), radii (Nc, 4)`: result `i` is ray `rows[0][i]` against curve `rows[1][i]`.
    The identity on values; the one way a derivative reaches a Hit from outside a kernel
    (`pj.intersect`, `pj.trace`, `pj.render`). A miss has zero derivative."""
    s, t, point, normal = _attach(normal_mode, (h.s, h.t, h.point, h.normal), h.hit, h.kind,
                                  rows, origins, directions, points, radii)
    return dataclasses.replace(h, s=s, t=t, point=point, normal=normal)


@functools.partial(jax.jit, static_argnums=(0,))  # the rows with it: one program
def _with_derivatives(spec, h: Hit, src: "_Sources") -> Hit:
    """`h` (flat, batch-major) with the derivative of pair `i` of the broadcast batch
    attached (`attach_derivatives`). `spec = (batch, ray_shape, curve_shape, normal_mode)`."""
    batch, ray_shape, curve_shape, normal_mode = spec
    rows = _pair_rows(0, math.prod(batch), batch, ray_shape, curve_shape)
    return attach_derivatives(normal_mode, h, rows, src.origins, src.directions, src.points,
                              src.radii)


# --- the public entry points ---------------------------------------------------------------------


def _check_types(rays, curves):
    if not isinstance(rays, Rays):
        raise ValueError(f"rays must be a pj.Rays, got {type(rays).__name__}")
    if not isinstance(curves, Curves):
        raise ValueError(f"curves must be a pj.Curves, got {type(curves).__name__}")


def intersect(rays: Rays, curves: Curves, method="phantom", *, chunk_size=None,
              memory_limit=None, progress=None, devices: int | None = None, **options) -> Hit:
    """Intersect rays with tube curves.

    **Arguments:**

    - `rays`: `pj.Rays` of batch shape `A`.
    - `curves`: `pj.Curves` of batch shape `B`; `A` and `B` broadcast like numpy
      (`(N,)` with `(N,)` pairs them, `(N, 1)` with `(M,)` gives all `(N, M)` pairs). The
      broadcast inputs are never materialised: each chunk gathers its own pairs.
    - `method`: a name ("phantom", "exact", "cpa", "linearized", "cylinders") or a method
      object such as `pj.Phantom(splits=8)`.
    - `chunk_size`: optional int, pairs intersected at a time. Default: chosen from the
      memory budget (the largest power of two that fits, at most
      `_memory.preferred_chunk` per device: 65536, or 8192-16384 for cylinders and float32
      exact, whose temporaries would otherwise be mapped afresh on every call, and 32768
      for float64 certified, measured fastest; the whole batch when it is smaller).
    - `memory_limit`: optional bytes (a number, or a string such as `"4GiB"`) the call may
      add. Default: `$PHANTOM_JAX_MEMORY_LIMIT`, else 70% of the available memory
      (`MemAvailable`). `MemoryError` (with the numbers, before anything is allocated) only
      when the output plus one chunk cannot fit. See docs/memory.md.
    - `progress`: `None`/`False` (default), `True` (a text bar on stderr) or a callable
      `progress(done, total)` called after each chunk of an eager call (not under `jax.jit`).
    - `devices`: how many devices each chunk's pairs are split over (default all: of
      `jax.devices()` under a trace, of this process's `jax.local_devices()` eagerly, the
      same on one host; 1 runs on the default device alone). Hit flags, result codes and iterations
      equal the one-device answer, floats agree to rounding (module docstring). On a CPU,
      `jax.config.update("jax_num_cpu_devices", k)` before JAX starts gives `k` host devices.
      Called eagerly the answer is placed on the first device. Under `jax.jit` with inputs
      committed to one device, pass `devices=1` (JAX refuses a program that mixes that
      device with a multi-device split: "Received incompatible devices").
    - `**options`: fields of the method (`splits=8` with "phantom" is `pj.Phantom(splits=8)`).

    **Returns:** a `pj.Hit` of the broadcast batch shape.

    Works under `jax.jit` and `jax.vmap`. Wrong shapes or mixed dtypes raise `ValueError`;
    non-finite or degenerate pairs give `hit=False` and a non-zero `result`.
    """
    return _intersect(rays, curves, method, chunk_size=chunk_size, memory_limit=memory_limit,
                      progress=progress, devices=devices, **options)


def _intersect(rays: Rays, curves: Curves, method="phantom", *, chunk_size=None,
               memory_limit=None, progress=None, devices: int | None = None,
               keep_kind: bool = False, **options) -> Hit:
    """`intersect`; with `keep_kind` the Hit keeps `kind` and no derivative is attached
    (for callers that reduce the pairs first and attach at the winners: `pj.trace_brute_force`)."""
    _check_types(rays, curves)
    m = resolve_method(method, options)
    if rays.dtype != curves.dtype:
        raise ValueError(
            f"rays have dtype {rays.dtype} but curves have dtype {curves.dtype}; convert one "
            "explicitly (phantom_jax does not upcast silently)"
        )
    if chunk_size is not None and (
        isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer))
        or chunk_size < 1
    ):
        raise ValueError(f"chunk_size must be a positive int or None, got {chunk_size!r}")
    try:
        batch = tuple(np.broadcast_shapes(rays.shape, curves.shape))
    except ValueError:
        raise ValueError(
            f"rays batch shape {rays.shape} and curves batch shape {curves.shape} do not "
            "broadcast"
        ) from None
    n = math.prod(batch)
    dtype = rays.dtype
    if n == 0:
        return miss_hit(batch, dtype) if keep_kind else without_kind(miss_hit(batch, dtype))
    # the devices: under a trace all of jax.devices(), eagerly this process's own (one host:
    # the same), as pj.trace. The kernel never sees a tangent (module docstring,
    # "Derivatives"): under jax.grad of an eager call it runs eagerly, as a forward call
    traced = _xla.is_traced(jax.lax.stop_gradient((rays, curves)))
    pool = jax.devices() if traced else jax.local_devices()
    ndev = len(pool) if devices is None else devices
    if (isinstance(ndev, bool) or not isinstance(ndev, (int, np.integer))
            or not 1 <= ndev <= len(pool)):
        raise ValueError(f"devices must be an int in 1..{len(pool)} (the devices JAX has "
                         f"here), got {devices!r}")
    devs = tuple(pool[: int(ndev)])
    # the preferred chunk per device (measured, 2 host devices on 2 cores, phantom float32:
    # chunks of 65536 pairs split in two ran 1.4-1.8x one device, of 131072 1.9-2.4x;
    # smaller for the methods with large temporaries, _memory._PREFERRED_SMALLER)
    plan = _memory.plan_chunk(m, dtype, n, chunk_size=chunk_size, memory_limit=memory_limit,
                              preferred=_memory.preferred_chunk(m, dtype) * ndev)
    if n > _MAX_PAIRS:
        raise ValueError(
            f"{n} pairs in one call is more than {_MAX_PAIRS} (pair indices are int32); "
            "split the batch on the host"
        )
    src = _Sources.build(rays, curves, batch)
    core = jax.lax.stop_gradient(src)
    # a tracer the kernel does not see: attach the derivative (unless the caller will)
    tangents = _xla.is_traced(src) and not keep_kind
    if traced:
        h = _run_traced(m, core, n, plan.chunk, jnp.dtype(dtype), devs)
    else:
        h = _run_eager(m, core, n, plan.chunk, dtype, progress, devs,
                       kind=tangents or keep_kind)
    if tangents:
        h = _with_derivatives((batch, src.ray_shape, src.curve_shape, m.normal_mode), h, src)
    if not keep_kind:
        h = without_kind(h)  # internal: the Hit's fields are those of CONTRACT.md
    if len(batch) == 1:
        return h
    if traced or tangents:
        return jax.tree_util.tree_map(lambda x: x.reshape(batch + x.shape[1:]), h)
    # eagerly a reshape is a new buffer: donated, the output is reshaped in place instead of
    # held twice (measured: 10^8 pairs peaked at twice the output without it)
    return _reshape_out(h, batch)


@functools.partial(jax.jit, static_argnums=1, donate_argnums=0)
def _reshape_out(h: Hit, batch: tuple) -> Hit:
    return jax.tree_util.tree_map(lambda x: x.reshape(batch + x.shape[1:]), h)


def intersect_pairwise(rays: Rays, curves: Curves, method="phantom", **options) -> Hit:
    """Every ray against every curve: batch shape `rays.shape + curves.shape`.

    Takes the same keyword arguments as `intersect` (`chunk_size`, `memory_limit`,
    `progress` and the method's options); the all-pairs inputs are never materialised.
    """
    _check_types(rays, curves)
    return intersect(pairwise_rays(rays, curves), curves, method, **options)


def pairwise_rays(rays: Rays, curves: Curves) -> Rays:
    """`rays` reshaped to `rays.shape + (1,) * len(curves.shape)`: with `curves` they broadcast
    to every pair (nothing is copied)."""
    k = len(curves.shape)
    expand = lambda x, tail: x.reshape(rays.shape + (1,) * k + tail)
    return Rays(expand(rays.origins, (3,)), expand(rays.directions, (3,)),
                expand(rays.tmin, ()), expand(rays.tmax, ()))

"""Scenes: the closest hit of each ray over many curves, inside `jax.jit`.

```python
scene = pj.Scene(curves)                    # pj.Curves (M,), built on the host (numpy)
hit = pj.trace(scene, rays, method="phantom", **options)   # Hit of rays.shape, hit.curve
hit, stats = pj.trace(scene, rays, return_stats=True)      # stats: pair_tests, node_visits
```

A hit of `trace` means exactly what a hit of `pj.intersect` means: every candidate pair is
intersected by `phantom_jax._api._guarded_batch` (the checked, sanitised kernel
`pj.intersect` runs) with the ray's own `[tmin, tmax]`, and the answer is the pair with the
smallest `s` among hits, ties to the lower curve index; all fields of the Hit are that
pair's, and `curve` is its index (-1 on a miss). So `trace` equals the brute-force minimum
over `pj.intersect_pairwise(rays, curves)` (tested for every method). On a miss: `s=inf`,
zeros, `endpoint = piece = -1`, `iterations = 0`, and `result` is the ray's own code (a NaN
origin gives `RESULTS.nonfinite_input`, a zero direction `zero_direction`, `tmin > tmax`
`invalid_interval`) or 0.

The acceleration structure and its traversal are the primitive-generic core in
`phantom_jax._bvh` (`Bvh.build(lo, hi, prim)`, `closest_hits(bvh, o, d, tmin, tmax,
pair_fn)`), reusable for other primitives; see its docstring for the execution model.
This module adds the curve bounds and the chunking / sharding of rays:

- **Bounds.** A segment lies in the convex hull of its control points, and its radius is at
  most its largest radius coefficient, so the control points' box padded by that radius
  bounds the tube. Long curved segments are loosely bounded by one box; with `split=k` each
  segment is cut into `k` equal pieces of `t` (de Casteljau / blossoming), each piece's
  tight box becomes its own BVH entry that names the whole segment (the kernel still runs on
  the whole segment; a ray that reaches two pieces of one segment tests it twice, which
  changes nothing but cost). Measured in docs/scenes.md.
- **The tree.** By default (`builder="sah"`) a binary tree split by the surface area
  heuristic over the segments' boxes, one box per leaf, collapsed to 4-wide nodes
  (`_bvh.Bvh.from_sah`; the tree the Warp trace walks too); `builder="linear"` is the
  Morton-order tree with leaves of 4 consecutive boxes (`_bvh.Bvh.build`), 2-11x faster
  to build. Measured on curly hair, phantom, float32 (docs/scenes.md): the SAH tree cut
  the pair tests per ray from 10.3 to 0.40 (10^4 segments, camera rays) and from 50.5 to
  5.6 (10^5, secondary rays), 1.8-4x the rays/s for phantom and 7-9x for exact, the same
  hits and curves.
- **Rays in bounded memory.** Rays are flattened and processed a chunk at a time, the chunk
  chosen from the memory budget (`_memory.plan_trace`; `chunk_size=` overrides, `memory_limit=`
  sets the budget; docs/memory.md), so the call adds the output plus one chunk's stacks,
  buffers and kernel batch, whatever the number of rays. Eagerly the chunks run in a host
  loop written in place into the output (`progress=`); under `jax.jit` in a `lax.map`.
- **The Warp engine.** With `method=pj.WarpPhantom(...)` (optional `warp-lang`), a float32
  scene, `splits=1`, no end caps, `return_stats=False` and one device, the traversal and the
  phantom iteration run in one Warp kernel per ray (`_warp.trace` over its own 4-wide BVH,
  built in numpy once per scene and cached): same hits and curves, floats to rounding
  (tests/test_warp.py). Eagerly, on rays on the host, the kernel is launched by Python
  threads, one per usable core, on blocks of rays taken from one queue
  (`_warp.trace_chunked`; XLA runs the Warp launches of one program on one OS thread);
  rays on a GPU take the jitted trace (Warp's CUDA kernel). Every other case traces with the
  JAX traversal below, `WarpPhantom` as its pair kernel.
- **Derivatives.** As `pj.intersect`'s (`_api`, "Derivatives"): the traversal and its
  kernel run on the scene and rays with their tangents stopped (the traversal is a while
  loop, which reverse mode cannot transpose), and the implicit derivative of each ray's hit
  at its curve (`_api.attach_derivatives`, from the Hit's `hit`, `kind`, `t`, `s`) is
  attached to the finished Hit. So `jax.grad`, `jax.jvp` and `jax.jacfwd` work with respect
  to the rays and to the curves of a fixed scene (`eqx.tree_at(lambda s: s.curves, scene,
  new_curves)`: the BVH stays that of the build), for "phantom" and "exact" as for
  `pj.intersect`; eagerly they run the forward programs already compiled. The traversal
  carries each hit's `kind` for this, forward calls too, so both run one program.
- **Devices.** Called eagerly, rays are dealt over the devices a chunk at a time (chunk `p`
  to device `p % ndev`, each device holding a copy of the scene), and each device runs the
  one-device program on its chunk, so the answer is bit-identical to the one-device answer
  with the same `chunk_size` (tested on two host devices); the output is gathered on the
  first device. Under `jax.jit` the rays are split by `jax.shard_map` over a 1-D mesh of
  `jax.devices()` inside the caller's program: hits, curves and result codes equal the
  one-device answer, floats only up to rounding (XLA's partitioning pipeline fuses the SPMD
  program differently, e.g. `x / b` where the one-device program has `x * (1 / b)`:
  measured ~1e-13 relative in `s`, 2e-12 in `normal`, float64).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from . import _geometry as geo
from . import _memory
from . import _xla
from ._api import _attach, _guarded_batch, _intersect, _reshape_out, pairwise_rays
from ._base import resolve_method
from ._bvh import Bvh, closest_hits
from ._progress import reporter
from ._types import Curves, Hit, Rays, without_kind


def _blossom(u) -> np.ndarray:
    """Bernstein weights of the blossom b(u1, u2, u3) of a cubic: the control point
    b(u1, u2, u3) = sum_k w_k P_k, w_k summing the products with k factors u_i."""
    w = np.zeros(4)
    for bits in itertools.product([0, 1], repeat=3):
        w[sum(bits)] += np.prod([u[i] if bits[i] else 1 - u[i] for i in range(3)])
    return w


def _split_matrices(k: int) -> np.ndarray:
    """(k, 4, 4): the Bezier control points of piece i ([i/k, (i+1)/k]) from the segment's
    (rows b(a,a,a), b(a,a,b), b(a,b,b), b(b,b,b))."""
    mats = []
    for i in range(k):
        a, b = i / k, (i + 1) / k
        mats.append([_blossom((a, a, a)), _blossom((a, a, b)), _blossom((a, b, b)), _blossom((b, b, b))])
    return np.asarray(mats)


def segment_bounds(points, radii, split: int = 1):
    """Boxes of the segments (or of `split` pieces of each): `lo`, `hi` `(M * split, 3)` and
    the segment id of each box. Host-side numpy, float64."""
    p = np.asarray(points, np.float64)
    r = np.asarray(radii, np.float64)
    if split == 1:
        pts, rad = p[:, None], r[:, None]
    else:
        mats = _split_matrices(split)
        m = len(p)
        flat = mats.reshape(4 * split, 4)  # one matmul: (4k, 4) @ (4, M * 3)
        pts = (flat @ p.transpose(1, 0, 2).reshape(4, -1)).reshape(split, 4, m, 3).transpose(2, 0, 1, 3)
        rad = (flat @ r.T).reshape(split, 4, m).transpose(2, 0, 1)
    pad = np.max(np.abs(rad), axis=-1)[..., None]
    lo = (pts.min(axis=-2) - pad).reshape(-1, 3)
    hi = (pts.max(axis=-2) + pad).reshape(-1, 3)
    seg = np.repeat(np.arange(len(p), dtype=np.int32), pts.shape[1])
    return lo, hi, seg


class Scene(eqx.Module):
    """Curves plus a BVH over them.

    **Arguments:**

    - `curves`: `pj.Curves` of batch shape `(M,)`.
    - `split`: pieces of `t` per segment whose boxes enter the BVH (default 1); see the
      module docstring and docs/scenes.md for when splitting pays.
    - `builder`: how the BVH is built (`_bvh.Bvh.build`): "sah" (default; a binary
      surface-area-heuristic tree over the boxes collapsed to 4-wide nodes, one box per
      leaf) or "linear" (Morton order, leaves of consecutive boxes: 2-11x faster to build,
      1.8-9x slower to trace on the curly-hair scenes; docs/scenes.md). Same hits either way.
    - `width`, `leaf_size`: BVH node width and leaf size: default 4 and 1 for "sah" (which
      makes 4-wide nodes only, leaves of at most 8 boxes), 4 and 4 for "linear" (measured).

    Built eagerly on the host (not under `jit`); a Scene is a pytree and can be passed to
    jitted functions.
    """

    curves: Curves
    bvh: Bvh

    def __init__(self, curves: Curves, *, split: int = 1, builder: str = "sah", width: int = 4,
                 leaf_size: int | None = None):
        if not isinstance(curves, Curves):
            raise ValueError(f"curves must be a pj.Curves, got {type(curves).__name__}")
        if len(curves.shape) != 1:
            raise ValueError(f"a Scene takes curves of batch shape (M,); got {curves.shape}")
        if not isinstance(split, int) or split < 1:
            raise ValueError(f"split must be a positive int, got {split!r}")
        lo, hi, seg = segment_bounds(curves.points, curves.radii, split)
        self.curves = curves
        if leaf_size is None:
            leaf_size = 1 if builder == "sah" else 4
        self.bvh = Bvh.build(lo, hi, seg, width=width, leaf_size=leaf_size, dtype=curves.dtype,
                             builder=builder)

    @property
    def dtype(self):
        return self.curves.dtype

    def __len__(self):
        return self.curves.shape[0]


_BENIGN = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0]])


def _ray_code(o, d, tmin, tmax):
    """The ray's own result code (the curve part of `check_pair` on a benign curve)."""
    dt = o.dtype
    pts = jnp.asarray(_BENIGN, dt)
    rad = jnp.ones((4,), dt)
    return jax.vmap(lambda *a: geo.check_pair(*a, pts, rad))(o, d, tmin, tmax)


def _trace_flat(method, scene, o, d, tmin, tmax, buffer, kernel_batch, shrink_tmax):
    """Closest hits of flat rays (N, 3): one chunk, one device. The Hit keeps `kind` (for
    `_api.attach_derivatives`), so a forward and a differentiated call run one program."""
    points = scene.curves.points
    radii = scene.curves.radii

    def pair_fn(po, pd, pt0, pt1, prim):
        h = _guarded_batch(
            method, po, pd, pt0, pt1, jnp.moveaxis(points[prim], 0, -1), jnp.moveaxis(radii[prim], 0, -1)
        )
        return h.hit, h.s, h  # the traversal carries the fields trace returns, and kind

    r = closest_hits(
        scene.bvh, o, d, tmin, tmax, pair_fn, buffer=buffer, kernel_batch=kernel_batch,
        shrink_tmax=shrink_tmax,
    )
    h = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, -1, 0), r.payload)
    out = _closest_hit(r.hit, r.s, h, r.prim, _ray_code(o, d, tmin, tmax))
    return out, (r.pair_tests, r.node_visits)


def _closest_hit(hit, s, h: Hit, curve, code) -> Hit:
    """`pj.trace`'s Hit of flat rays `(N,)` from the winning pair's fields `h` (batch
    first), its `curve` and the rays' own result codes `code`: on a miss t, point, normal,
    iterations and phantom_steps are 0, endpoint, piece (and kind, where `h` has one) -1,
    result the ray's code."""
    z = lambda x: jnp.where(hit.reshape(hit.shape + (1,) * (x.ndim - 1)), x, jnp.zeros_like(x))
    m1 = lambda x: jnp.where(hit, x, -1)
    return Hit(
        hit=hit,
        s=s,
        t=z(h.t),
        point=z(h.point),
        normal=z(h.normal),
        iterations=z(h.iterations),
        result=jnp.where(hit, h.result, code).astype(jnp.int32),
        phantom_steps=z(h.phantom_steps),
        endpoint=m1(h.endpoint),
        piece=m1(h.piece),
        curve=jnp.where(hit, curve, -1).astype(jnp.int32),
        kind=None if h.kind is None else m1(h.kind),
    )


def trace_brute_force(curves: Curves, rays: Rays, method="phantom", **options) -> Hit:
    """The closest hit of each ray over every curve, without a BVH: the minimum over
    `pj.intersect_pairwise(rays, curves, ...)`. It is the reference that `pj.trace` equals
    (tests/test_scene.py) and what `pj.render` traces when given curves instead of a scene.

    **Arguments:** `curves` `(M,)`, M >= 1; `rays` of any batch shape, the same dtype;
    `method`, `**options` as for `pj.intersect_pairwise` (`chunk_size`, `memory_limit`,
    `progress` and the method's options).

    **Returns:** a `pj.Hit` of `rays.shape`, as `pj.trace` gives it: `curve` the index of
    the curve hit (the lowest among equal `s`, as `pj.trace` breaks ties), -1 on a miss, and
    the other fields those of the winning pair (on a miss those of `pj.trace`'s miss).
    Every one of the `rays.size * M` pairs is intersected and their Hit is held at once:
    for small scenes and references. Works under `jax.jit`; differentiable as `pj.trace`
    (the pairs run without tangents, the derivative is attached at each ray's winner).
    """
    if not isinstance(curves, Curves) or len(curves.shape) != 1 or curves.shape[0] < 1:
        raise ValueError("curves must be a pj.Curves of shape (M,) with M >= 1, got "
                         f"{getattr(curves, 'shape', type(curves).__name__)}")
    if not isinstance(rays, Rays):
        raise ValueError(f"rays must be a pj.Rays, got {type(rays).__name__}")
    call = {k: options.pop(k) for k in _CALL_OPTIONS if k in options}  # the rest: method's
    m = resolve_method(method, options)
    tangents = _xla.is_traced((curves, rays))  # attached at each ray's winner, as pj.trace does
    shape = rays.shape
    fixed_curves, fixed_rays = jax.lax.stop_gradient((curves, rays)) if tangents else (curves, rays)
    out = brute_force_hits(fixed_curves, fixed_rays, m, **call)
    if tangents:
        out = _with_ray_derivatives(m.normal_mode, out, rays, curves)
    out = without_kind(out)
    return jax.tree_util.tree_map(lambda x: x.reshape(shape + x.shape[1:]), out)


_CALL_OPTIONS = ("chunk_size", "memory_limit", "progress", "devices")  # pj.intersect's own


def brute_force_hits(curves: Curves, rays: Rays, m, **options) -> Hit:
    """`trace_brute_force`'s flat `(n,)` Hit, with `kind`, of rays without tangents; `m` a
    method object (`pj.render` calls this inside its jitted stages)."""
    n = math.prod(rays.shape)
    flat = lambda x, tail: jnp.reshape(x, (n,) + tail)
    r = Rays(flat(rays.origins, (3,)), flat(rays.directions, (3,)), flat(rays.tmin, ()),
             flat(rays.tmax, ()))
    every = _intersect(pairwise_rays(r, curves), curves, m, keep_kind=True, **options)
    return _closest_of_pairs(every, r.origins, r.directions, r.tmin, r.tmax)


@jax.jit  # one program, not an eager op per field
def _closest_of_pairs(every: Hit, o, d, tmin, tmax) -> Hit:
    n = o.shape[0]
    c = jnp.argmin(jnp.where(every.hit, every.s, jnp.inf), axis=1)  # the first of equal minima
    pick = lambda x: jnp.take_along_axis(x, c.reshape((n, 1) + (1,) * (x.ndim - 2)), 1)[:, 0]
    best = jax.tree_util.tree_map(pick, every)  # a hit wherever any pair hit (its s is finite)
    s = jnp.where(best.hit, best.s, jnp.inf)
    return _closest_hit(best.hit, s, best, c, _ray_code(o, d, tmin, tmax))


DEFAULT_CHUNK = _memory.PREFERRED_TRACE_CHUNK  # rays per device, when memory allows


@_xla.jit(filter=True, method_arg=0)  # at the top level with the CPU compile options (_xla)
def _trace_all(method, scene, o, d, tmin, tmax, chunk, buffer, kernel_batch, shrink_tmax, ndev):
    n = o.shape[0]
    per = chunk * ndev
    k = -(-n // per)
    pad = k * per - n

    def padded(a):
        if not pad:
            return a
        fill = jnp.broadcast_to(a[:1], (pad,) + a.shape[1:])
        return jnp.concatenate([a, fill])

    args = tuple(padded(a) for a in (o, d, tmin, tmax))

    def local(scene, o, d, tmin, tmax):
        nl = o.shape[0]
        kl = nl // chunk
        sp = lambda a: a.reshape((kl, chunk) + a.shape[1:])
        f = lambda xs: _trace_flat(method, scene, *xs, buffer, kernel_batch, shrink_tmax)
        out = jax.lax.map(f, tuple(sp(a) for a in (o, d, tmin, tmax)))
        return jax.tree_util.tree_map(lambda x: x.reshape((nl,) + x.shape[2:]), out)

    if ndev > 1:
        mesh = Mesh(np.asarray(jax.devices()[:ndev]), ("rays",))
        ray_spec = PartitionSpec("rays")
        local = jax.shard_map(
            local, mesh=mesh, in_specs=(PartitionSpec(),) + (ray_spec,) * 4, out_specs=ray_spec,
            check_vma=False,
        )
    out = local(scene, *args)
    return jax.tree_util.tree_map(lambda x: x[:n], out)


# The eager host loop over pieces of `chunk` rays: a piece's rays are sliced from the caller's
# flat rays at a traced start (one compile for every piece), traced by the one-device
# `_trace_all` (compiled once for the piece shape) on device `p % ndev` with that device's copy
# of the scene, and written in place into the output (donated, on the first device); the last
# piece is moved back to end at `n` (it rewrites the rays it overlaps with the same answers),
# so nothing is padded. Each device runs the very program one device runs, so the hits are
# bit-identical to the one-device answer (one SPMD program through `jax.shard_map`, as under
# `jax.jit`, is fused differently by XLA's partitioning pipeline: ~1e-13 relative apart).
_slice_rays = jax.jit(
    lambda args, start, size: tuple(jax.lax.dynamic_slice_in_dim(a, start, size) for a in args),
    static_argnames="size",
)
_write_rows = jax.jit(
    lambda out, part, start: jax.tree_util.tree_map(
        lambda o, x: jax.lax.dynamic_update_slice_in_dim(o, x, start, axis=0), out, part),
    donate_argnums=0,
)


@functools.partial(jax.jit, static_argnums=(0, 1))  # one call, not an eager op per field
def _zeros_rows(spec, n: int):
    treedef, rows = spec
    return jax.tree_util.tree_unflatten(treedef, [jnp.zeros((n,) + s, dt) for s, dt in rows])


def _alloc_rows(like, n, put):
    """Zeros of `n` rows shaped as the rows of the pytree of arrays `like`, through `put`."""
    leaves, treedef = jax.tree_util.tree_flatten(like)
    return put(_zeros_rows((treedef, tuple((x.shape[1:], x.dtype) for x in leaves)), n))


def _trace_eager(m, scene, args, n, chunk, ndev, settings, stats, progress):
    keep = (lambda r: r) if stats else (lambda r: (r[0], None))
    if chunk >= n:  # one piece (padded to the chunk inside _trace_all)
        with reporter(progress, n, "pj.trace") as report:
            out = keep(_trace_all(m, scene, *args, chunk, *settings, 1))
            if report.active:
                jax.block_until_ready(out)
                report(n)
        return out
    devs = jax.local_devices()[:ndev]  # one host: jax.devices(); across hosts, this process's
    if len(devs) < ndev:
        raise ValueError(
            f"devices={ndev}, but this process has {len(devs)} (jax.local_devices()): called "
            "eagerly, pj.trace splits a process's rays over its own devices; across hosts give "
            "each process its share of the rays, or call it under jax.jit with global arrays")
    put = (lambda x, d: x) if ndev == 1 else jax.device_put  # one device: nothing committed
    scenes = [put(scene, d) for d in devs]
    run = lambda i, a: keep(_trace_all(m, scenes[i], *a, chunk, *settings, 1))
    piece = lambda p: np.int32(min(p * chunk, n - chunk))
    out = None  # allocated like the first piece's answer (no separate trace for its shapes)
    k = -(-n // chunk)
    with reporter(progress, n, "pj.trace") as report:
        for j in range(0, k, ndev):  # one round: a piece on each device, in flight together
            ps = range(j, min(j + ndev, k))
            parts = []
            for i, p in enumerate(ps):
                a = _slice_rays(args, piece(p), size=chunk)
                parts.append(run(i, put(a, devs[i])))
            if out is None:
                out = _alloc_rows(parts[0], n, lambda x: put(x, devs[0]))
            for i, p in enumerate(ps):
                part = parts[i] if i == 0 else put(parts[i], devs[0])
                out = _write_rows(out, part, piece(p))
            jax.block_until_ready(out[0].s)  # one round in flight: bounded memory, honest progress
            report(min((ps[-1] + 1) * chunk, n))
    return out


def trace(scene: Scene, rays: Rays, method="phantom", *, chunk_size: int | None = None,
          memory_limit=None, progress=None, buffer: int = 32, kernel_batch: int | None = None,
          shrink_tmax: bool = False, devices: int | None = None, return_stats: bool = False,
          **options):
    """The closest hit of each ray over all curves of `scene`.

    **Arguments:**

    - `scene`: a `pj.Scene`.
    - `rays`: `pj.Rays` of any batch shape, the scene's dtype.
    - `method`, `**options`: as for `pj.intersect` (a name plus fields, or a method object).
    - `chunk_size`: rays traced at once per device. Default: chosen from the memory budget
      (`_memory.plan_trace`: the largest power of two that fits, at most 4096; all rays when
      fewer). An explicit value is used as given but checked against the budget.
    - `memory_limit`: optional bytes (a number or a string such as `"4GiB"`) the call may add;
      default `$PHANTOM_JAX_MEMORY_LIMIT`, else 70% of the available memory. `MemoryError`
      (with the numbers, before anything runs) only when the output plus one ray per device
      cannot fit. See docs/memory.md.
    - `progress`: `None`/`False` (default), `True` (a bar on stderr) or a callable
      `progress(done, total)` called after each chunk of an eager call (not under `jax.jit`).
    - `buffer`, `kernel_batch`, `shrink_tmax`: traversal settings of
      `phantom_jax._bvh.closest_hits` (`shrink_tmax=True` is faster but may differ from
      the brute-force answer for approximate methods; see there).
    - `devices`: how many of `jax.devices()` to split the rays over (default all; called
      eagerly, this process's `jax.local_devices()`, the same on one host). Eagerly
      the answer is bit-identical to `devices=1` with the same `chunk_size`; under `jax.jit`
      only up to rounding (module docstring).
    - `return_stats`: also return `{"pair_tests": (...,), "node_visits": (...,)}` per ray.

    **Returns:** a `pj.Hit` of `rays.shape` with `curve` set (see the module docstring).
    Differentiable with respect to the rays and the scene's curves (module docstring,
    "Derivatives"): each hit's derivative is `pj.intersect`'s for its ray and curve.
    Works under `jax.jit` (there the chunks run in a `lax.map` inside the caller's program).
    Called eagerly, the chunks run in a host loop, one compiled call per chunk, written in
    place into the output, so the call adds the output plus one chunk's working set.
    """
    if not isinstance(scene, Scene):
        raise ValueError(f"scene must be a pj.Scene, got {type(scene).__name__}")
    if not isinstance(rays, Rays):
        raise ValueError(f"rays must be a pj.Rays, got {type(rays).__name__}")
    if rays.dtype != scene.dtype:
        raise ValueError(
            f"rays have dtype {rays.dtype} but the scene has dtype {scene.dtype}; convert one "
            "explicitly (phantom_jax does not upcast silently)"
        )
    if chunk_size is not None and (
        isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer))
        or chunk_size < 1
    ):
        raise ValueError(f"chunk_size must be a positive int or None, got {chunk_size!r}")
    m = resolve_method(method, options)
    # Derivatives (as pj.intersect's, `_api` "Derivatives"): the traversal and its kernel run
    # on the inputs with their tangents stopped (a while loop, which reverse mode cannot
    # transpose), so under jax.grad of an eager call they run the forward programs; the
    # derivative of each ray's hit at its curve is then attached to the finished Hit.
    tangents = _xla.is_traced((scene.curves, rays))
    curves_in, rays_in = scene.curves, rays
    if tangents:  # only then: eagerly it would copy the scene, a new Scene for the Warp cache
        scene, rays = jax.lax.stop_gradient((scene, rays))
    shape = rays.shape
    n = math.prod(shape)
    if _warp_traces(m, scene, return_stats, devices):
        from . import _warp

        out = _warp.trace_chunked(_warp.scene_for(scene), rays, m, chunk_size, progress)
        if not tangents:
            return out
        out = side_kind(jax.tree_util.tree_map(lambda x: x.reshape((n,) + x.shape[len(shape):]),
                                               out))
        stats = None
    else:
        out, stats = _trace_hits(m, scene, rays, chunk_size=chunk_size, memory_limit=memory_limit,
                                 progress=progress, buffer=buffer, kernel_batch=kernel_batch,
                                 shrink_tmax=shrink_tmax, devices=devices,
                                 return_stats=return_stats)
    if tangents:
        out = _with_ray_derivatives(m.normal_mode, out, rays_in, curves_in)
    out = without_kind(out)
    if len(shape) != 1:
        out, stats = _reshape_flat((out, stats), shape)
    if return_stats:
        tests, visits = stats
        return out, {"pair_tests": tests, "node_visits": visits}
    return out


@jax.jit  # one program, not eager ops
def side_kind(h: Hit) -> Hit:
    """A Warp trace's Hit with the `kind` its hits have (the swept circle: the Warp trace
    has no end caps), for `_api.attach_derivatives`."""
    return dataclasses.replace(h, kind=jnp.where(h.hit, geo.SIDE, -1).astype(jnp.int32))


def _reshape_flat(tree, shape):
    """Flat `(n, ...)` results to the rays' batch `shape` (in place where they are concrete:
    donated, not held twice)."""
    if _xla.is_traced(tree):
        return jax.tree_util.tree_map(lambda x: x.reshape(shape + x.shape[1:]), tree)
    return _reshape_out(tree, shape)


@functools.partial(jax.jit, static_argnums=(0,))
def at_winning_curves(normal_mode, fields, hit, kind, curve, origins, directions, points,
                      radii):
    """`fields = (s, t, point, normal)` of flat results `i`, ray `i` of `origins, directions`
    against curve `curve[i]` of `points, radii` (-1 on a miss: no derivative), with that
    pair's implicit derivative attached (`_api._attach`, the rule of
    `_api.attach_derivatives`): the identity on values. `pj.trace` and `pj.render` both
    attach their hits' derivatives through it. A `point` of None (the render keeps none) is
    `origins + s directions` here."""
    s, t, point, normal = fields
    if point is None:
        point = origins + s[:, None] * directions
    rows = (jnp.arange(hit.shape[0], dtype=jnp.int32), jnp.maximum(curve, 0))
    return _attach(normal_mode, (s, t, point, normal), hit, kind, rows, origins, directions,
                   points, radii)


@functools.partial(jax.jit, static_argnums=0)  # one program with the rows, not eager ops
def _with_ray_derivatives(normal_mode, h: Hit, rays: Rays, curves: Curves) -> Hit:
    """Flat `h` (with `kind`) with the derivative of ray `i` against its curve `h.curve[i]`
    attached (`at_winning_curves`)."""
    n = h.hit.shape[0]
    flat = lambda x, tail: x.reshape((n,) + tail)
    s, t, point, normal = at_winning_curves(
        normal_mode, (h.s, h.t, h.point, h.normal), h.hit, h.kind, h.curve,
        flat(rays.origins, (3,)), flat(rays.directions, (3,)), curves.points, curves.radii)
    return dataclasses.replace(h, s=s, t=t, point=point, normal=normal)


def _trace_hits(m, scene, rays, *, chunk_size=None, memory_limit=None, progress=None,
                buffer=32, kernel_batch=None, shrink_tmax=False, devices=None,
                return_stats=False):
    """`trace`'s JAX traversal (its arguments; the method resolved, no tangents on the
    inputs): the flat `(n,)` Hit, with `kind`, and the flat stats or None."""
    n = math.prod(rays.shape)
    # default: every device (eagerly this process's, which on one host are all of them)
    ndev = devices or len(jax.devices() if _xla.is_traced(scene, rays) else jax.local_devices())
    if ndev < 1 or ndev > len(jax.devices()):
        raise ValueError(f"devices must be in 1..{len(jax.devices())}, got {devices}")
    if n == 0:
        ndev = 1
        o = jnp.zeros((1, 3), rays.dtype)
        args = (o, o + 1, jnp.zeros(1, rays.dtype), jnp.zeros(1, rays.dtype))
        chunk = 1
    else:
        flat = lambda x, tail: x.reshape((n,) + tail)
        args = (flat(rays.origins, (3,)), flat(rays.directions, (3,)), flat(rays.tmin, ()),
                flat(rays.tmax, ()))
        chunk = _memory.plan_trace(
            m, rays.dtype, n, chunk_size=chunk_size, memory_limit=memory_limit,
            kernel_batch=kernel_batch, ndev=ndev, stats=return_stats,
        ).chunk
    settings = (buffer, kernel_batch, shrink_tmax)
    if n == 0 or _xla.is_traced(scene, rays):
        out = _trace_all(m, scene, *args, chunk, *settings, ndev)
        out = jax.tree_util.tree_map(lambda x: x[:n], out)
    else:
        out = _trace_eager(m, scene, args, n, chunk, ndev, settings, return_stats, progress)
    return out if return_stats else (out[0], None)


def _warp_traces(m, scene, return_stats=False, devices=None) -> bool:
    """Whether a trace of `scene` with method `m` goes to the Warp engine (module docstring;
    also `pj.render`, which builds the WarpScene before its jitted stages). A traced scene
    (inside `jax.jit`) cannot build its BVH (numpy, on the host): it takes the JAX traversal."""
    from . import _warp

    return (isinstance(m, _warp.WarpPhantom) and m.splits == 1 and not m.endcaps
            and scene.dtype == jnp.float32 and not return_stats and devices in (None, 1)
            and not _xla.is_traced(scene))

"""An optional Warp engine for phantom (never a runtime dependency; `warp-lang`, imported
lazily on first use). Two entry points:

1. `WarpPhantom`: `pj.Phantom` with the per-piece iteration (both endpoint cones, the skip
   rule, the steps of `Phantom._step`, the restart at the other end) run as one NVIDIA Warp
   kernel called from inside `jax.jit` through `warp.jax_kernel` (an XLA FFI custom call:
   one CPU thread per launch on the host, CUDA on a GPU). Everything around the iteration is
   the JAX code of `Phantom`: the input guard and chunking of `pj.intersect`
   (`_api._guarded_batch`), the ray frame, culling and pieces (`Phantom.pair_pieces`), the
   reduction over pieces, caps and `_geometry.make_hit` (`Phantom.pair_finish`), so the Hit
   has the same fields, result codes and implicit gradients as the pure-JAX phantom. It is
   a method object, so `pj.intersect` and `pj.trace` (as the pair kernel) take it as is.
2. `WarpScene` + `trace`: a scene traced per ray in one Warp kernel: a front-to-back walk
   of our own 4-wide BVH over the segments' boxes (built in numpy: `_bvh.sah_binary`,
   `_bvh.collapse4`; the walk in `_trace_kernel`), for every candidate the frame and
   culling of `Phantom.pair_pieces` and the same iteration, closest hit (ties to the lower
   curve index, the ray's own `[tmin, tmax]`; nodes entered beyond the best hit so far plus
   a margin are skipped (`WarpScene.margin`), which leaves the answer the brute-force
   minimum of `WarpPhantom` over all curves, tested); the Hit comes from `make_hit` at
   that hit. float32, splits=1, no end caps. Its candidates take the enclosing cylinder
   and the box culls only, not `Phantom`'s hull early-out (`hull` is ignored there: a
   culled candidate is a miss either way, so the hits are the same; the hull test in the
   kernel measured 0.97-1.04x on the curly scenes, docs/speed.md, session 32).

    import phantom_jax as pj
    from phantom_jax import _warp                        # needs `pip install warp-lang`
    hit = pj.intersect(rays, curves, method=_warp.WarpPhantom(splits=8))
    ws = _warp.WarpScene(pj.Scene(curves))               # keep it alive while tracing
    hit = jax.jit(lambda r: _warp.trace(ws, r))(rays)    # Hit with .curve

The pure-JAX path is the default and the reference.

Where it pays (experiments/bench_warp.py, one run each, 2 loaded cores, so read the
ratios): a scene, where the pure-JAX trace spends its time in the traversal machinery around
~10-20 pair tests per ray, `trace` ran 27-40x `pj.trace(method="phantom")` on a 10^4-segment
curly scene (same hit flags and curves on 16384 primary and secondary rays); pair batches,
where XLA already vectorises the lanes, `WarpPhantom` ran 1.3-2.2x pure-JAX phantom per CPU
second (the iteration alone ~1.9x). A Warp CPU launch is scalar code on one thread (no SIMD
across lanes), ~45 ns per cone evaluation, latency-bound (two square roots, two divisions
per evaluation).

Arithmetic: the same operations in the same order as `cone_eval` / `Phantom._step`. The
compilers differ (XLA vs Warp's LLVM: fused multiply-adds, division), so results agree to
rounding, not bit for bit: `tests/test_warp.py` checks equal hit flags, result codes and
iteration counts, and s, t, normals at rounding level on the families. One reordering that
changes no answer: a cone's `facing` test (a square root) is evaluated only where the
acceptance reads it (back faces culled, real cone hit, |dt| < tol), not on every step
(Hits bit-identical to a21baac's on the families in both dtypes, splits 1/4/8,
caps, and the trace; bench_warp --old a21baac, 2^20 rays, load ~6: pj.intersect 1.06x
per CPU second, threads=1 and 2 alike).

Measured and not kept (bench_warp --old a21baac, 2^20 rays, one run, load ~5): the whole
pair in one Warp kernel on the pairs' raw rows (frame, culling, pieces by blossoms, the
iteration and the reduction over pieces; JAX keeping only the guard, caps and `make_hit`):
0.94x of this path per CPU second (2^18: 0.95x): XLA computes the frame and culling
vectorised across lanes (~54 ns a pair with the (L, 20) transpose) where the scalar Warp
code took ~100 ns more; the iteration (~10.6 cone evaluations a ray on that setting, ~48
ns each, latency-bound) is the cost, and `make_hit` ~50 ns a ray.

Choices made here (the issues are silent): one compiled Warp module per dtype (~5 s, cached
on disk in Warp's kernel cache), the Phantom settings are runtime inputs; no backward
kernels (gradients come from `make_hit`); `certified=True` is refused (its fallback is
JAX); the lanes are handed to Warp as one `(L, 20)` row-major array (a lane's inputs
contiguous for its thread); `threads=k` splits the launch into k independent custom calls
in one XLA program, which XLA's CPU runtime runs one after another on one OS thread (per-OS-
thread CPU times of one call: all of it on one thread, 1, 2 or 4 launches), so the eager
`pj.trace` uses the cores from Python threads instead (`trace_chunked`); each eager chunk
launches the trace kernel itself with `wp.launch` on host arrays (`_launch`,
`_EAGER_LAUNCH`; the rays' rows and the Hit in jitted programs around it; same bits as
the jitted trace, tested), because chunks through the XLA custom call overlapped weakly
(cpu/wall 1.08-1.24 on the quiet machine against 1.75-1.88 for `_launch`). A chunk's
launches are blocks of `_BLOCK` rays that the threads take from one queue (two halves of a
camera image, one per thread, had taken 80 and 56 ms of kernel; the blocks alone measured
0.98-1.07x), and `make_hit` runs on the chunk's hits only (`_hits_finish`; the rays of a
camera or AO pass, mostly misses, had spent ~18% of the call there; both together
1.04-1.38x, `python experiments/bench_warp.py --scene 10000 --old REV`). The Warp trace's boxes are the
control points' box padded by the largest radius coefficient and one float32 ulp.

The Warp trace's BVH (replacing a `wp.Bvh` ray query, whose walk visits every box the ray
pierces in no particular order): a binary SAH tree from numpy (0.1-0.2 s at 10^4
segments, ~1-1.5 s at 10^5 on a loaded core: one vectorised pass per tree level, memory
bound; above 2^18 segments Morton splits down to 64-box nodes first, 10^6 in ~6-8 s, where
`wp.Bvh` took 1.1 s), collapsed to 4-wide nodes; the kernel's walk is described at `_trace_kernel`.
Against the `wp.Bvh` query (same kernel otherwise; bench_warp --scene --old a35c128, one
run, 262144 rays, curly hair, load ~4.3 on 2 cores): the kernel alone 1.0x on primary rays
(they mostly miss, 6%: nothing to order, the same boxes pierced) and 1.27x on secondary at
10^4 segments, 1.0x / 1.4-1.7x at 10^5 (at 10^4, 5.6 wide nodes and 0.33 segment tests per
primary ray, 9.7 and 0.60 secondary); hits, curves, t and s bit-identical to it. Measured
and not kept: a binary walk (the nearer child first; the kernel 1.14x slower than 4-wide on
primary, 1.2-1.25x on secondary), 2 or 4 segments per leaf (within noise, slower), a greedy largest-area
collapse (same time as the grandchildren rule, 35x slower to build), the children in one
row with the boxes vs a separate array (no change), pushing the nearest child last vs an
insertion sort (no change), `-O3` for the module (no change), the wide nodes in depth-first
instead of breadth-first order (no change at 10^5), each segment as two boxes of its
halves (de Casteljau; no change at 10^5: the walk, not the segment tests, is the cost:
without its segment tests the kernel took longer, 2.4 us per secondary ray at 10^5, since
nothing shrinks the reach).

What limits it (10^4 curly, 262144 rays, one run at load ~4.3): Embree on 2 threads 7.4e6
primary / 4.4e6 secondary rays per CPU second; the whole jitted `trace` 1.9e6 / 1.1e6
(0.26x / 0.26x), of which the kernel alone 3.4e6 / 1.6e6 (0.46x / 0.37x) and the JAX
around it (the rays' rows, mostly `make_hit` in `_finish`) ~40% of the CPU time on primary rays.
A wide node costs ~45 ns of scalar CPU time here (the kernel without its segment tests, over
its visits; four slab tests in `wp.vec4`, the pushes):
Warp's CPU code is scalar per thread, where Embree tests 8 boxes in one AVX instruction
sequence. Earlier (wp.Bvh) measurements, kept: boxes from the curve's own extrema (no fewer
candidates than the control points' box on this model); splitting each segment into 2-4
sub-boxes (fewer candidates, but more overlapping leaves: 1.6x slower at 10^5); the cuBQL
builder; sorting rays by origin Morton code and direction octant (within noise);
`make_hit` on the hit rows only inside the chunk's program (1.19x primary, but XLA fuses
the gathered rows differently, so the exact normal's last bits, up to 8e-5 where x - c(t)
cancels, then depend on the batch's shape and hit count). Since 2026-12-24 the eager trace
does it the other way (`_hits_finish`): the hits gathered on the host, `_finish` (the one
program, compiled for a bucket of at least `_MIN_BUCKET` rays) on them, the values moved
into place by a program of their own (`_assemble`): the same bits as one call, tested.
"""

# (no `from __future__ import annotations`: Warp reads the kernels' annotations, which name
# the closure's dtype F, so they must be evaluated where they are written)

import dataclasses
import functools
import math
import os
import threading
import types
import weakref

import equinox as eqx
import jax
import jax.numpy as jnp

import numpy as np

from . import _bvh
from . import _geometry as geo
from ._phantom import Phantom, _PieceResult, _to_lanes
from ._schedule import batch_minor as vm
from ._types import RESULTS, Rays

_STACK = 128  # the Warp trace's per-ray node stack (`_bvh.sah_binary` keeps the depth below it)
_NO_CHILD = 2**24  # a node row's "no child" (children are floats there, exact below 2^24)
_PACKET = 8  # rays per thread of the trace kernel (a packet walk where they are coherent)
_COHERENT_COS = 0.99985  # a coherent packet's directions: within ~1 degree of its first ray's
_COHERENT_SPREAD = 1e-3  # and its start points within this many scene radii of its first's
_BIG = 3.0e38
_NIN = 20  # per lane: 12 control-point coordinates, 4 radii, zmin, zmax, tiny, skip


def _import_warp():
    try:
        import warp as wp
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "the Warp engine needs the optional `warp-lang` package: pip install warp-lang"
        ) from e
    return wp


def available() -> bool:
    """True when `warp-lang` can be imported here."""
    try:
        _import_warp()
        return True
    except ImportError:
        return False


@functools.lru_cache(maxsize=None)
def _wp():
    wp = _import_warp()
    wp.config.quiet = True
    wp.init()
    return wp


@functools.lru_cache(maxsize=None)
def _kernel(dtype_name: str):
    """The Warp kernel for one dtype, wrapped by `jax_kernel` (cached). The Phantom settings
    are runtime inputs (`prm`), so every setting shares one compiled module per dtype."""
    wp = _wp()
    F = wp.float32 if dtype_name == "float32" else wp.float64
    mod = f"pj_phantom_{dtype_name}"

    @wp.func(module=mod)
    def bez(p0: F, p1: F, p2: F, p3: F, t: F):
        u = F(1.0) - t
        a = u * p0 + t * p1
        b = u * p1 + t * p2
        c = u * p2 + t * p3
        a = u * a + t * b
        b = u * b + t * c
        return u * a + t * b, F(3.0) * (b - a)

    @wp.func(module=mod)
    def cone(x: wp.array2d(dtype=F), i: int, t: F, near_only: bool, tol: F):
        """cone_eval: returns (depth s, dt, real, facing). `facing` (a square root) is
        computed only where `accepts` reads it (near_only, real and |dt| < tol; False
        elsewhere, where `accepts` does not depend on it): the same answers."""
        tiny = x[i, 18]
        c0x, cdx = bez(x[i, 0], x[i, 3], x[i, 6], x[i, 9], t)
        c0y, cdy = bez(x[i, 1], x[i, 4], x[i, 7], x[i, 10], t)
        c0z, cdz = bez(x[i, 2], x[i, 5], x[i, 8], x[i, 11], t)
        if not (cdx * cdx + cdy * cdy + cdz * cdz > tiny):
            cdx = x[i, 9] - x[i, 0]
            cdy = x[i, 10] - x[i, 1]
            cdz = x[i, 11] - x[i, 2]
        r, dr = bez(x[i, 12], x[i, 13], x[i, 14], x[i, 15], t)
        ddd = cdx * cdx + cdy * cdy
        dp = c0x * c0x + c0y * c0y
        cdd = c0x * cdx + c0y * cdy
        cxd = c0x * cdy - c0y * cdx
        cd2 = ddd + cdz * cdz
        c = ddd
        b = cdz * (r * dr - cdd)
        a = F(2.0) * r * dr * cdd + cxd * cxd - cd2 * r * r + dp * cdz * cdz
        det = b * b - a * c
        real = det > F(0.0)
        sq = wp.sqrt(wp.max(det, F(0.0)))
        safe_c = wp.max(c, tiny)
        s = F(0.0)
        if real:
            if b > F(0.0):
                den_p = b + sq
                if den_p == F(0.0):
                    den_p = F(1.0)
                s = a / den_p
            else:
                s = (b - sq) / safe_c
            if not near_only:
                if not (c0z + s > F(0.0)):
                    if b > F(0.0):
                        s = (b + sq) / safe_c
                    else:
                        den_m = b - sq
                        if den_m == F(0.0):
                            den_m = F(-1.0)
                        s = a / den_m
        else:
            s = b / safe_c
        dt = (s * cdz - cdd) / wp.max(cd2, tiny)
        facing = bool(False)
        if near_only and real and wp.abs(dt) < tol:
            wx = -c0x - dt * cdx
            wy = -c0y - dt * cdy
            wz = s - dt * cdz
            wl = wp.max(wp.sqrt(wx * wx + wy * wy + wz * wz), wp.sqrt(tiny))
            facing = cd2 * wz < dr * cdz * wl
        return c0z + s, dt, real, facing

    @wp.func(module=mod)
    def accepts(x: wp.array2d(dtype=F), i: int, t: F, s: F, dt: F, real: bool, facing: bool,
                tol: F, one_tol: F, near_only: bool):
        t_root = t + dt
        ok = wp.abs(dt) < tol and real and (facing or not near_only)
        return ok and s > x[i, 16] and s < x[i, 17] and t_root >= -tol and t_root <= one_tol

    @wp.func(module=mod)
    def box_misses(x: wp.array2d(dtype=F), i: int):
        rmax = wp.max(wp.max(x[i, 12], x[i, 13]), wp.max(x[i, 14], x[i, 15]))
        lo0 = wp.min(wp.min(x[i, 0], x[i, 3]), wp.min(x[i, 6], x[i, 9])) - rmax
        lo1 = wp.min(wp.min(x[i, 1], x[i, 4]), wp.min(x[i, 7], x[i, 10])) - rmax
        lo2 = wp.min(wp.min(x[i, 2], x[i, 5]), wp.min(x[i, 8], x[i, 11])) - rmax
        hi0 = wp.max(wp.max(x[i, 0], x[i, 3]), wp.max(x[i, 6], x[i, 9])) + rmax
        hi1 = wp.max(wp.max(x[i, 1], x[i, 4]), wp.max(x[i, 7], x[i, 10])) + rmax
        hi2 = wp.max(wp.max(x[i, 2], x[i, 5]), wp.max(x[i, 8], x[i, 11])) + rmax
        inside = lo0 <= F(0.0) and hi0 >= F(0.0) and lo1 <= F(0.0) and hi1 >= F(0.0)
        inside = inside and hi2 > x[i, 16] and lo2 < x[i, 17]
        return not inside

    @wp.func(module=mod)
    def run_piece(x: wp.array2d(dtype=F), i: int, fp: wp.array(dtype=F), ip: wp.array(dtype=wp.int32)):
        """The piece in row i of x: `Phantom.piece_start`, then `Phantom._step` until
        decided. Returns (t on the piece, ray-frame depth of the hit, found | second << 1 |
        capped << 2, evaluations, phantom evaluations)."""
        TOL = fp[0]
        CLAMP = fp[1]
        ONE_TOL = fp[2]  # 1 + tol rounded once, as JAX rounds the Python float
        MAXIT = ip[0]
        EVERY = ip[1]
        BISECT = ip[2] != 0
        NEAR_ONLY = ip[3] != 0
        CULL = ip[4] != 0
        found = bool(False)
        second = bool(False)
        capped = bool(False)
        evals = int(2)
        phantoms = int(0)
        t = F(0.0)
        dt = F(0.0)
        s_hit = F(0.0)
        decided = x[i, 19] != F(0.0)  # culled beforehand
        s0, dt0, real0, facing0 = cone(x, i, F(0.0), NEAR_ONLY, TOL)
        s1, dt1, real1, facing1 = cone(x, i, F(1.0), NEAR_ONLY, TOL)
        if not real0:
            phantoms += 1
        if not real1:
            phantoms += 1
        if dt0 < F(0.0) and dt1 > F(0.0):  # the paper's skip rule
            decided = True
        if CULL:
            if box_misses(x, i):
                decided = True
        near_is_0 = x[i, 2] <= x[i, 11]
        s = s0
        real = real0
        facing = facing0
        t_other = F(1.0)
        if near_is_0:
            dt = dt0
        else:
            t = F(1.0)
            dt = dt1
            s = s1
            real = real1
            facing = facing1
            t_other = F(0.0)
        dead = bool(False)
        if not decided:
            if accepts(x, i, t, s, dt, real, facing, TOL, ONE_TOL, NEAR_ONLY):
                found = True
                s_hit = s
                decided = True
            else:
                dead = wp.abs(dt) < TOL
        phase = int(0)
        k = int(0)
        bracketed = bool(False)
        cur_is_b = bool(False)
        t_far = t
        dt_far = dt
        while not decided:
            ta = t
            fa = dt
            tb = t_far
            fb = dt_far
            if cur_is_b:
                ta = t_far
                fa = dt_far
                tb = t
                fb = dt
            t_next = F(0.0)
            if bracketed:
                den = fb - fa
                dsafe = den
                if den == F(0.0):
                    dsafe = F(1.0)
                rf = ta - fa * (tb - ta) / dsafe
                rf_ok = den != F(0.0) and rf > wp.min(ta, tb) and rf < wp.max(ta, tb)
                bisect_now = BISECT and (k % EVERY == EVERY - 1)
                if bisect_now or not rf_ok:
                    t_next = F(0.5) * (ta + tb)
                else:
                    t_next = rf
            else:
                t_next = t + wp.clamp(dt, -CLAMP, CLAMP)
            leaves = not (t_next >= F(0.0) and t_next <= F(1.0))
            out_of_budget = k + 1 >= MAXIT
            if dead or leaves or out_of_budget:
                if out_of_budget and not dead and not leaves:
                    capped = True
                if phase == 0:  # restart at the other end (not counted: done in the start)
                    phase = 1
                    k = 0
                    bracketed = bool(False)
                    t = t_other
                    sn, dtn, realn, facingn = cone(x, i, t, NEAR_ONLY, TOL)
                    dt = dtn
                    if accepts(x, i, t, sn, dtn, realn, facingn, TOL, ONE_TOL, NEAR_ONLY):
                        found = True
                        second = True
                        s_hit = sn
                        decided = True
                    else:
                        dead = wp.abs(dtn) < TOL
                else:
                    decided = True
            else:
                sn, dtn, realn, facingn = cone(x, i, t_next, NEAR_ONLY, TOL)
                evals += 1
                if not realn:
                    phantoms += 1
                acc = accepts(x, i, t_next, sn, dtn, realn, facingn, TOL, ONE_TOL, NEAR_ONLY)
                if bracketed:
                    same_as_a = dtn * fa > F(0.0)
                    if same_as_a == cur_is_b:
                        t_far = t
                        dt_far = dt
                    cur_is_b = not same_as_a
                elif dtn * dt < F(0.0):
                    bracketed = True
                    cur_is_b = True
                    t_far = t
                    dt_far = dt
                t = t_next
                dt = dtn
                k += 1
                dead = wp.abs(dtn) < TOL and not acc
                if acc:
                    found = True
                    second = phase == 1
                    s_hit = sn
                    decided = True
        flags = int(0)
        if found:
            flags = 1
        if second:
            flags += 2
        if capped:
            flags += 4
        return wp.clamp(t + dt, F(0.0), F(1.0)), s_hit, flags, evals, phantoms

    def iterate(x: wp.array2d(dtype=F), fp: wp.array(dtype=F), ip: wp.array(dtype=wp.int32),
                fout: wp.array2d(dtype=F), iout: wp.array2d(dtype=wp.int32)):
        """One lane (piece) per thread: fout[i] = (t on the piece, ray-frame depth); iout[i]
        = (found | second << 1 | capped << 2, evaluations, phantom evaluations)."""
        i = wp.tid()
        tp, sp, flags, evals, phantoms = run_piece(x, i, fp, ip)
        fout[i, 0] = tp
        fout[i, 1] = sp
        iout[i, 0] = flags
        iout[i, 1] = evals
        iout[i, 2] = phantoms

    kern = wp.kernel(iterate, module=mod, enable_backward=False)
    return types.SimpleNamespace(lane=wp.jax_kernel(kern, num_outputs=2), run_piece=run_piece,
                                 F=F, wp=wp)


def _split_calls(call, arrays, n: int, parts: int):
    """`call(*slices)` on `parts` contiguous row ranges of the row-major `arrays` (each
    `(n, ...)`), concatenated: independent custom calls in one XLA program, which XLA's CPU
    runtime may run at the same time on different cores (a Warp CPU launch is one thread).
    `call` returns a tuple of `(rows, ...)` arrays."""
    bounds = [n * k // parts for k in range(parts + 1)]
    outs = [call(*(x[a:b] for x in arrays), b - a)
            for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
    return tuple(jnp.concatenate(col, axis=0) for col in zip(*outs))


def iterate_lanes(method: Phantom, lanes, skip, threads: int = 1):
    """Run the phantom iteration of every lane (piece) in the Warp kernel.

    **Arguments:** `lanes`: a `_Piece` whose leaves carry the lane axis last (`L,`);
    `skip`: bool `(L,)`, lanes decided beforehand (culled); `threads`: the lanes in this
    many contiguous ranges, each its own Warp launch (`_split_calls`; 1: one launch).

    **Returns:** a `_PieceResult` of `(L,)` arrays, as `vmap(Phantom.piece_result)` after
    the iteration.
    """
    dtype = lanes.zmin.dtype
    cols = [c for p in lanes.q for c in p] + list(lanes.rr)
    cols += [lanes.zmin, lanes.zmax, lanes.tiny, skip.astype(dtype)]
    x = jnp.stack(cols, axis=-1)  # (L, 20): a lane's inputs contiguous
    n = x.shape[0]
    fp = jnp.asarray([method.tol, method.clamp, 1 + method.tol], dtype)
    ip = jnp.asarray([method.max_iterations, max(method.bisect_every, 1), method.bisect_every > 0,
                      method.cull_backfaces, method.culling], jnp.int32)
    lane = _kernel(jnp.dtype(dtype).name).lane

    def call(x, m):
        return lane(x, fp, ip, launch_dims=(m,), output_dims={"fout": (m, 2), "iout": (m, 3)})

    fout, iout = _split_calls(call, (x,), n, threads)
    flags = iout[:, 0]
    return _PieceResult(
        found=(flags & 1) != 0,
        t=fout[:, 0],
        depth=fout[:, 1],
        second=(flags & 2) != 0,
        evaluations=iout[:, 1],
        phantoms=iout[:, 2],
        capped=(flags & 4) != 0,
    )


class WarpPhantom(Phantom):
    """`pj.Phantom` whose iteration runs in a Warp kernel (see the module docstring).

    Same fields and answers (to rounding) as `Phantom`, plus `threads` (static, default 1):
    the lanes (pair batches) or rays (the scene trace) are split into this many ranges, each
    its own Warp launch in the same XLA program. XLA's CPU runtime runs them one after
    another on one OS thread (measured per OS thread, jax 0.10.2), so this does not use more
    cores; the eager `pj.trace` does, from Python threads (`trace_chunked`). `first_pass` and `block` are unused (each lane is a thread
    running its own iterations). `certified=True` is not supported.
    """

    wide_vectors = False  # its Warp kernel is compiled by Warp: nothing for the XLA options to speed up

    threads: int = eqx.field(default=1, static=True)

    def __check_init__(self):
        if self.certified:
            raise ValueError("WarpPhantom does not support certified=True (use pj.Phantom)")
        if not (isinstance(self.threads, int) and not isinstance(self.threads, bool)
                and self.threads >= 1):
            raise ValueError(f"threads must be an int >= 1, got {self.threads!r}")

    def kernel(self, o, d, tmin, tmax, points, radii):
        add = lambda x: x[..., None]
        h = self.batch_kernel(*(add(a) for a in (o, d, tmin, tmax, points, radii)))
        return jax.tree_util.tree_map(lambda x: x[..., 0], h)

    def batch_kernel(self, o, d, tmin, tmax, points, radii):
        pieces, culled, frame = self.batch_pieces(o, d, tmin, tmax, points, radii)
        n_pairs = o.shape[-1]
        n = self.splits
        lanes = jax.tree_util.tree_map(_to_lanes, pieces)
        culled_l = jnp.broadcast_to(culled, (n, n_pairs)).reshape(-1)
        res = iterate_lanes(self, lanes, culled_l, self.threads)
        res = jax.tree_util.tree_map(lambda x: x.reshape((n, n_pairs)), res)
        return vm(self.pair_finish)(res, culled, frame, o, d, points, radii)


# -- a scene traced in Warp (stretch of issue 11) -----------------------------------------------


def _params(method: Phantom, dtype):
    fp = jnp.asarray([method.tol, method.clamp, 1 + method.tol], dtype)
    ip = jnp.asarray([method.max_iterations, max(method.bisect_every, 1), method.bisect_every > 0,
                      method.cull_backfaces, method.culling], jnp.int32)
    return fp, ip


@functools.lru_cache(maxsize=None)
def _trace_kernel(dtype_name: str):
    """Per ray: a walk of the scene's 4-wide BVH (`WarpScene`), the phantom iteration of
    every candidate (the frame and culling of `Phantom.pair_pieces`, then `run_piece`),
    closest hit (ties to the lower curve index).

    The walk: a per-ray stack of (node, entry distance) in `_STACK` local slots; the ray's
    inverse direction computed once (components below 1e-20 in magnitude taken as 1e-20, so
    no 0 * inf); a node's four child boxes slab-tested together (`wp.vec4`), entry and exit
    widened by 4 ulps relative (as `_bvh._children`; the boxes are padded by an ulp too), the
    nearest hit child descended into at once and the others pushed nearest on top (the
    order a push of all four and a pop would give); a popped node whose entry lies beyond
    the best hit so far plus `WarpScene.margin` is skipped, and every child test clips at
    that same bound, which shrinks as hits are found.

    A thread takes `_PACKET` consecutive rays. Where they are coherent (each walks, the
    directions within `_COHERENT_COS` of the first's, the start points within
    `_COHERENT_SPREAD` scene radii: a camera's neighbouring pixels) they walk together:
    one stack of (node, the lanes that entered it, their nearest entry); each child box
    slab-tested for every lane with the single walk's arithmetic and pushed with the lanes
    that hit it; at a leaf each of those lanes tests the segments as its own walk would.
    So each ray tests the boxes and segments its own walk would (the order, and with it
    what pruning skips, may differ) and gets the same closest hit, bit for bit (tested).
    Other packets walk ray by ray. Camera rays at 512^2: the kernel 1.07-1.25x, the eager
    trace 1.02-1.18x (docs/speed.md, "Packets of coherent rays")."""
    ns = _kernel(dtype_name)
    wp, F, run_piece = ns.wp, ns.F, ns.run_piece
    eps = F(float(np.finfo(dtype_name).eps))
    ftiny = F(float(np.finfo(dtype_name).tiny))

    stack_i = wp.types.vector(length=_STACK, dtype=wp.int32)
    stack_f = wp.types.vector(length=_STACK, dtype=F)
    empty = wp.int32(_NO_CHILD)
    widen = F(4.0) * eps  # the slab test's relative widening (as `_bvh._children`)

    @wp.func(module=f"pj_trace_{dtype_name}")
    def vmin(a: wp.vec4, b: wp.vec4):
        # the slab test's min and max as compare-selects, not Warp's NaN-aware ones (two
        # compares each): its operands are never NaN (the build drops non-finite boxes, a
        # bad ray never walks, the inverse direction is clamped finite)
        return wp.vec4(wp.where(a[0] < b[0], a[0], b[0]), wp.where(a[1] < b[1], a[1], b[1]),
                       wp.where(a[2] < b[2], a[2], b[2]), wp.where(a[3] < b[3], a[3], b[3]))

    @wp.func(module=f"pj_trace_{dtype_name}")
    def vabs(a: wp.vec4):
        return wp.vec4(wp.abs(a[0]), wp.abs(a[1]), wp.abs(a[2]), wp.abs(a[3]))

    @wp.func(module=f"pj_trace_{dtype_name}")
    def vmax(a: wp.vec4, b: wp.vec4):
        return wp.vec4(wp.where(a[0] > b[0], a[0], b[0]), wp.where(a[1] > b[1], a[1], b[1]),
                       wp.where(a[2] > b[2], a[2], b[2]), wp.where(a[3] > b[3], a[3], b[3]))

    P = _PACKET
    vecP = wp.types.vector(length=P, dtype=F)
    ivecP = wp.types.vector(length=P, dtype=wp.int32)

    @wp.func(module=f"pj_trace_{dtype_name}")
    def pmin(a: vecP, b: vecP):
        r = vecP()
        for l in range(P):
            r[l] = wp.where(a[l] < b[l], a[l], b[l])
        return r

    @wp.func(module=f"pj_trace_{dtype_name}")
    def pmax(a: vecP, b: vecP):
        r = vecP()
        for l in range(P):
            r[l] = wp.where(a[l] > b[l], a[l], b[l])
        return r

    @wp.func(module=f"pj_trace_{dtype_name}")
    def pabs(a: vecP):
        r = vecP()
        for l in range(P):
            r[l] = wp.abs(a[l])
        return r

    @wp.func(module=f"pj_trace_{dtype_name}")
    def candidate(pr: wp.array2d(dtype=F), c: int, x: wp.array2d(dtype=F), i: int,
                  o0: F, o1: F, o2: F, e10: F, e11: F, e12: F, e20: F, e21: F, e22: F,
                  n0: F, n1: F, n2: F, zmin: F, zmax: F, fp: wp.array(dtype=F),
                  ip: wp.array(dtype=wp.int32)):
        """Segment row c (`WarpScene.pr`, in leaf order) in the ray frame (as
        `Phantom.pair_pieces`: rows 0-17 of x[i]), its culling, then `run_piece`: (flags,
        t, ray-frame depth, evaluations, phantoms)."""
        size = F(0.0)
        for j in range(4):
            px = pr[c, 3 * j] - o0
            py = pr[c, 3 * j + 1] - o1
            pz = pr[c, 3 * j + 2] - o2
            qx = px * e10 + py * e11 + pz * e12
            qy = px * e20 + py * e21 + pz * e22
            qz = px * n0 + py * n1 + pz * n2
            x[i, 3 * j] = qx
            x[i, 3 * j + 1] = qy
            x[i, 3 * j + 2] = qz
            size = wp.max(size, wp.max(wp.abs(qx), wp.max(wp.abs(qy), wp.abs(qz))))
        rmax = wp.max(wp.max(wp.max(pr[c, 12], pr[c, 13]), pr[c, 14]), pr[c, 15])
        for j in range(4):
            x[i, 12 + j] = pr[c, 12 + j]
        size = size + rmax
        x[i, 18] = (eps * size) * (eps * size) + ftiny
        culled = F(0.0)
        if ip[4] != 0:
            if cylinder_misses(x, i, rmax) or box_misses_z(x, i, rmax, zmin, zmax):
                culled = F(1.0)
        x[i, 19] = culled
        flags = int(0)
        tp = F(0.0)
        sp = F(0.0)
        ev = int(0)
        ph = int(0)
        if culled == F(0.0):  # a culled piece never hits: skip its two end cones
            tp, sp, flags, ev, ph = run_piece(x, i, fp, ip)
        return flags, tp, sp, ev, ph

    @wp.func(module=f"pj_trace_{dtype_name}")
    def ray_frame(rays: wp.array2d(dtype=F), i: int):
        """Row i of the rays in the ray-centric frame of `Phantom.pair_pieces`: the origin,
        the unit direction n, the frame's rows e1 and e2, the depth range [zmin, zmax] along
        n and the walk's start depth z0."""
        o0 = rays[i, 0]
        o1 = rays[i, 1]
        o2 = rays[i, 2]
        d0 = rays[i, 3]
        d1 = rays[i, 4]
        d2 = rays[i, 5]
        dlen = wp.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        inv = dlen
        if not (dlen > F(0.0)):
            inv = F(1.0)
        n0 = d0 / inv
        n1 = d1 / inv
        n2 = d2 / inv
        sign = F(1.0)
        if not (n2 >= F(0.0)):
            sign = F(-1.0)
        a = F(-1.0) / (sign + n2)
        b = n0 * n1 * a
        e10 = F(1.0) + sign * n0 * n0 * a
        e11 = sign * b
        e12 = -sign * n0
        e20 = b
        e21 = sign + n1 * n1 * a
        e22 = -n1
        return (o0, o1, o2, n0, n1, n2, e10, e11, e12, e20, e21, e22,
                rays[i, 6] * dlen, rays[i, 7] * dlen, rays[i, 8])

    @wp.func(module=f"pj_trace_{dtype_name}")
    def inverse(n: F):
        # the slab test's inverse direction, finite (no 0 * inf)
        return F(1.0) / wp.where(wp.abs(n) < F(1e-20), F(1e-20), n)

    @wp.func(module=f"pj_trace_{dtype_name}")
    def closer(s: F, c: int, best_s: F, best_c: int):
        # a hit at depth s on curve c beats the best so far (none: best_c < 0); ties go to
        # the lower curve index
        return best_c < 0 or s < best_s or (s == best_s and c < best_c)

    @wp.func(module=f"pj_trace_{dtype_name}")
    def walk(nodes: wp.array2d(dtype=wp.vec4), prims: wp.array(dtype=wp.int32),
             pr: wp.array2d(dtype=F), rays: wp.array2d(dtype=F), fp: wp.array(dtype=F),
             ip: wp.array(dtype=wp.int32), x: wp.array2d(dtype=F), i: int):
        """One ray's walk (row i, not a bad ray): returns (curve or -1, s, t, flags,
        evaluations, phantom evaluations, wide nodes visited, segments tested). (It
        computes the ray's frame itself: the packet kernel's lanes are vectors that a
        dynamic index here would keep in memory, 1.25x slower packet walks, measured.)"""
        o0, o1, o2, n0, n1, n2, e10, e11, e12, e20, e21, e22, zmin, zmax, z0 = ray_frame(rays, i)
        best_c = int(-1)
        best_s = F(0.0)
        best_t = F(0.0)
        best_f = int(0)
        best_e = int(0)
        best_p = int(0)
        visits = int(0)
        tests = int(0)
        x[i, 16] = zmin
        x[i, 17] = zmax
        # the walk: from s = o + z0 n along n, distances from s; a box entered beyond
        # `reach` holds no closer hit
        s0 = o0 + z0 * n0
        s1 = o1 + z0 * n1
        s2 = o2 + z0 * n2
        reach = zmax - z0
        st_node = stack_i()
        st_t = stack_f()
        top = int(1)  # st_node[0] = 0, the root, at distance 0
        S0 = wp.vec4(s0)
        S1 = wp.vec4(s1)
        S2 = wp.vec4(s2)
        V0 = wp.vec4(inverse(n0))
        V1 = wp.vec4(inverse(n1))
        V2 = wp.vec4(inverse(n2))
        while top > 0:
            top -= 1
            if st_t[top] > reach:  # entered beyond the closest hit so far
                continue
            node = st_node[top]
            # inner nodes, descending into the nearest hit child without a stack round trip
            while node >= 0 and node != empty:
                visits += 1
                ta = wp.cw_mul(nodes[node, 0] - S0, V0)
                tb = wp.cw_mul(nodes[node, 3] - S0, V0)
                tn = vmin(ta, tb)
                tf = vmax(ta, tb)
                ta = wp.cw_mul(nodes[node, 1] - S1, V1)
                tb = wp.cw_mul(nodes[node, 4] - S1, V1)
                tn = vmax(tn, vmin(ta, tb))
                tf = vmin(tf, vmax(ta, tb))
                ta = wp.cw_mul(nodes[node, 2] - S2, V2)
                tb = wp.cw_mul(nodes[node, 5] - S2, V2)
                kids = nodes[node, 6]
                tn = vmax(tn, vmin(ta, tb))
                tf = vmin(tf, vmax(ta, tb))
                base = top
                tn = vmax(tn - widen * vabs(tn), wp.vec4(F(0.0)))
                tf = vmin(tf + widen * vabs(tf), wp.vec4(reach))
                # the nearest hit child (ties: the later one) is held, the others pushed
                # nearest on top: the order a push of all four and a pop would give
                bn = empty
                bt = F(0.0)
                for j in range(4):
                    cj = int(kids[j])
                    tnj = tn[j]
                    if cj != empty and tnj <= tf[j]:
                        qn = cj
                        qt = tnj
                        if bn == empty:
                            bn = cj
                            bt = tnj
                            qn = empty
                        elif tnj <= bt:
                            qn = bn
                            qt = bt
                            bn = cj
                            bt = tnj
                        if qn != empty:
                            p = top
                            while p > base:  # keep st[base:top] nearest on top
                                if st_t[p - 1] >= qt:
                                    break
                                st_t[p] = st_t[p - 1]
                                st_node[p] = st_node[p - 1]
                                p -= 1
                            st_t[p] = qt
                            st_node[p] = qn
                            top += 1
                node = bn
            if node != empty:  # a leaf: its segments
                code = -1 - node
                first = code >> 3
                count = (code & 7) + 1
                for k in range(first, first + count):
                    c = prims[k]
                    tests += 1
                    flags, tp, sp, ev, ph = candidate(
                        pr, k, x, i, o0, o1, o2, e10, e11, e12, e20, e21, e22,
                        n0, n1, n2, zmin, zmax, fp, ip)
                    if (flags & 1) != 0:
                        if closer(sp, c, best_s, best_c):
                            best_c = c
                            best_s = sp
                            # a box entered beyond best_s + margin holds no closer hit
                            reach = wp.min(reach, sp + fp[3] - z0)
                            best_t = tp
                            best_f = flags
                            best_e = ev
                            best_p = ph
        return best_c, best_s, best_t, best_f, best_e, best_p, visits, tests

    @wp.func(module=f"pj_trace_{dtype_name}")
    def put(x: wp.array2d(dtype=F), fout: wp.array2d(dtype=F), iout: wp.array2d(dtype=wp.int32),
            i: int, c: int, s: F, t: F, f: int, e: int, p: int, visits: F, tests: int):
        fout[i, 0] = t
        fout[i, 1] = s
        iout[i, 0] = c
        iout[i, 1] = f
        iout[i, 2] = e
        iout[i, 3] = p
        x[i, 0] = visits  # the scratch row's last use: the walk's counts
        x[i, 1] = F(float(tests))

    def trace(nodes: wp.array2d(dtype=wp.vec4), prims: wp.array(dtype=wp.int32),
              pr: wp.array2d(dtype=F), rays: wp.array2d(dtype=F),
              fp: wp.array(dtype=F), ip: wp.array(dtype=wp.int32),
              x: wp.array2d(dtype=F), fout: wp.array2d(dtype=F), iout: wp.array2d(dtype=wp.int32)):
        """One thread per packet of `_PACKET` consecutive rays: a packet walk where the
        packet is coherent, else each ray's own walk (`walk`); the same answers either way.

        nodes: `_node_rows` as (wide nodes, 8) vec4s; prims: the leaves' segment ids
        (`_bvh.BinaryBvh.prim`); rays[i] = (o, d, tmin, tmax, query start depth, bad);
        pr[k] = (12 control-point coordinates, 4 radii) of segment prims[k] (leaf order: a
        leaf's rows are the ones its prims entries name); fp = (tol, clamp, 1 + tol, margin,
        scene radius); x: scratch rows; fout[i] = (t, ray-frame depth); iout[i] = (curve or
        -1, flags, evaluations, phantom evaluations) of the closest hit; x[i, 0:2] = (wide
        nodes visited, a packet's visits shared among its rays; segments tested)."""
        g = wp.tid()
        k0 = g * P
        nrays = rays.shape[0]
        # the packet's rays in the frame of `walk`, one lane each; `live`: the lanes that
        # walk (not past the end, not a bad ray)
        O0 = vecP()
        O1 = vecP()
        O2 = vecP()
        N0 = vecP()
        N1 = vecP()
        N2 = vecP()
        E10 = vecP()
        E11 = vecP()
        E12 = vecP()
        E20 = vecP()
        E21 = vecP()
        E22 = vecP()
        ZMIN = vecP()
        ZMAX = vecP()
        Z0 = vecP()
        S0 = vecP()
        S1 = vecP()
        S2 = vecP()
        V0 = vecP()
        V1 = vecP()
        V2 = vecP()
        R = vecP()
        BS = vecP()
        BT = vecP()
        BC = ivecP()
        BF = ivecP()
        BE = ivecP()
        BPH = ivecP()
        TESTS = ivecP()
        live = int(0)
        # first, from the rays' rows: a packet whose directions are not within
        # `_COHERENT_COS` of its first ray's (or a last, partial packet) walks ray by ray,
        # without computing its lanes' frames here
        near = int(1)
        if k0 + P <= nrays:
            a0 = rays[k0, 3]
            a1 = rays[k0, 4]
            a2 = rays[k0, 5]
            aa = a0 * a0 + a1 * a1 + a2 * a2
            for l in range(P):
                b0 = rays[k0 + l, 3]
                b1 = rays[k0 + l, 4]
                b2 = rays[k0 + l, 5]
                ab = a0 * b0 + a1 * b1 + a2 * b2
                bb = b0 * b0 + b1 * b1 + b2 * b2
                near = near & wp.where(ab >= F(0.0), 1, 0)
                near = near & wp.where(ab * ab >= F(_COHERENT_COS * _COHERENT_COS) * (aa * bb), 1, 0)
        else:
            near = 0
        for l in range(P):
            i = k0 + l
            if i < nrays and near != 0:
                if rays[i, 9] == F(0.0):
                    o0, o1, o2, n0, n1, n2, e10, e11, e12, e20, e21, e22, zmin, zmax, z0 = ray_frame(rays, i)
                    O0[l] = o0
                    O1[l] = o1
                    O2[l] = o2
                    N0[l] = n0
                    N1[l] = n1
                    N2[l] = n2
                    E10[l] = e10
                    E11[l] = e11
                    E12[l] = e12
                    E20[l] = e20
                    E21[l] = e21
                    E22[l] = e22
                    ZMIN[l] = zmin
                    ZMAX[l] = zmax
                    Z0[l] = z0
                    S0[l] = o0 + z0 * n0
                    S1[l] = o1 + z0 * n1
                    S2[l] = o2 + z0 * n2
                    V0[l] = inverse(n0)
                    V1[l] = inverse(n1)
                    V2[l] = inverse(n2)
                    R[l] = zmax - z0
                    x[i, 16] = zmin
                    x[i, 17] = zmax
                    live = live | (1 << l)
        # coherent (a packet walk): every lane walks (so its direction passed `near`'s
        # test) and the start points lie within `_COHERENT_SPREAD` scene radii of the first
        # lane's
        spread = fp[4] * F(_COHERENT_SPREAD)
        far = wp.where(live == (1 << P) - 1, 0, 1)  # (a lane is live only where near)
        for l in range(P):
            g0 = S0[l] - S0[0]
            g1 = S1[l] - S1[0]
            g2 = S2[l] - S2[0]
            far = far | wp.where(g0 * g0 + g1 * g1 + g2 * g2 <= spread * spread, 0, 1)
        if far != 0:  # each ray its own walk
            l = int(0)
            while l < P:
                i = k0 + l
                if i < nrays:
                    if rays[i, 9] == F(0.0):
                        c, s, t, f, e, p, visits, tests = walk(nodes, prims, pr, rays, fp, ip, x, i)
                        put(x, fout, iout, i, c, s, t, f, e, p, F(float(visits)), tests)
                    else:  # a bad ray: a miss, no walk
                        put(x, fout, iout, i, -1, F(0.0), F(0.0), 0, 0, 0, F(0.0), 0)
                l += 1
        else:
            # the packet walk: one stack of (node, lanes that entered it, their nearest
            # entry); a child is tested for every lane on the exact arithmetic of `walk`
            # (so each ray tests the segments whose boxes it enters, as in its own walk),
            # and pushed with the lanes that hit it
            for l in range(P):
                BC[l] = -1
            st_node = stack_i()
            st_m = stack_i()
            st_t = stack_f()
            st_m[0] = live
            top = int(1)
            visits = int(0)
            while top > 0:
                top -= 1
                key = st_t[top]
                m = int(0)
                for l in range(P):  # the lanes whose closest hit so far is not nearer
                    m = m | wp.where(R[l] >= key, 1 << l, 0)
                m = m & st_m[top]
                if m == 0:
                    continue
                node = st_node[top]
                if node >= 0:
                    visits += 1
                    kids = nodes[node, 6]
                    lx = nodes[node, 0]
                    ly = nodes[node, 1]
                    lz = nodes[node, 2]
                    hx = nodes[node, 3]
                    hy = nodes[node, 4]
                    hz = nodes[node, 5]
                    base = top
                    for j in range(4):
                        cj = int(kids[j])
                        if cj != empty:
                            ta = wp.cw_mul(vecP(lx[j]) - S0, V0)
                            tb = wp.cw_mul(vecP(hx[j]) - S0, V0)
                            tn = pmin(ta, tb)
                            tf = pmax(ta, tb)
                            ta = wp.cw_mul(vecP(ly[j]) - S1, V1)
                            tb = wp.cw_mul(vecP(hy[j]) - S1, V1)
                            tn = pmax(tn, pmin(ta, tb))
                            tf = pmin(tf, pmax(ta, tb))
                            ta = wp.cw_mul(vecP(lz[j]) - S2, V2)
                            tb = wp.cw_mul(vecP(hz[j]) - S2, V2)
                            tn = pmax(tn, pmin(ta, tb))
                            tf = pmin(tf, pmax(ta, tb))
                            tn = pmax(tn - widen * pabs(tn), vecP(F(0.0)))
                            tf = pmin(tf + widen * pabs(tf), R)
                            mj = int(0)
                            kj = F(_BIG)
                            for l in range(P):  # (no `and`: it would branch per lane)
                                okl = tn[l] <= tf[l]
                                mj = mj | wp.where(okl, 1 << l, 0)
                                kj = wp.where(okl, wp.where(tn[l] < kj, tn[l], kj), kj)
                            mj = mj & m
                            if mj != 0:
                                p = top
                                while p > base:  # keep st[base:top] nearest on top
                                    if st_t[p - 1] >= kj:
                                        break
                                    st_t[p] = st_t[p - 1]
                                    st_node[p] = st_node[p - 1]
                                    st_m[p] = st_m[p - 1]
                                    p -= 1
                                st_t[p] = kj
                                st_node[p] = cj
                                st_m[p] = mj
                                top += 1
                else:  # a leaf: its segments, for each lane that entered it
                    code = -1 - node
                    first = code >> 3
                    count = (code & 7) + 1
                    for k in range(first, first + count):
                        c = prims[k]
                        l = int(0)
                        mm = m
                        while mm != 0:
                            if (mm & 1) != 0:
                                i = k0 + l
                                TESTS[l] = TESTS[l] + 1
                                flags, tp, sp, ev, ph = candidate(
                                    pr, k, x, i, O0[l], O1[l], O2[l], E10[l], E11[l], E12[l],
                                    E20[l], E21[l], E22[l], N0[l], N1[l], N2[l], ZMIN[l],
                                    ZMAX[l], fp, ip)
                                if (flags & 1) != 0:
                                    if closer(sp, c, BS[l], BC[l]):
                                        BC[l] = c
                                        BS[l] = sp
                                        R[l] = wp.min(R[l], sp + fp[3] - Z0[l])
                                        BT[l] = tp
                                        BF[l] = flags
                                        BE[l] = ev
                                        BPH[l] = ph
                            mm = mm >> 1
                            l += 1
            share = F(float(visits)) / F(float(P))
            for l in range(P):
                put(x, fout, iout, k0 + l, BC[l], BS[l], BT[l], BF[l], BE[l], BPH[l], share, TESTS[l])

    @wp.func(module=f"pj_trace_{dtype_name}")
    def box_misses_z(x: wp.array2d(dtype=F), i: int, rmax: F, zmin: F, zmax: F):
        lo0 = wp.min(wp.min(wp.min(x[i, 0], x[i, 3]), x[i, 6]), x[i, 9]) - rmax
        lo1 = wp.min(wp.min(wp.min(x[i, 1], x[i, 4]), x[i, 7]), x[i, 10]) - rmax
        lo2 = wp.min(wp.min(wp.min(x[i, 2], x[i, 5]), x[i, 8]), x[i, 11]) - rmax
        hi0 = wp.max(wp.max(wp.max(x[i, 0], x[i, 3]), x[i, 6]), x[i, 9]) + rmax
        hi1 = wp.max(wp.max(wp.max(x[i, 1], x[i, 4]), x[i, 7]), x[i, 10]) + rmax
        hi2 = wp.max(wp.max(wp.max(x[i, 2], x[i, 5]), x[i, 8]), x[i, 11]) + rmax
        inside = lo0 <= F(0.0) and hi0 >= F(0.0) and lo1 <= F(0.0) and hi1 >= F(0.0)
        return not (inside and hi2 > zmin and lo2 < zmax)

    @wp.func(module=f"pj_trace_{dtype_name}")
    def cylinder_misses(x: wp.array2d(dtype=F), i: int, rmax: F):
        """`_phantom._enclosing_cylinder_misses` on row i."""
        ax = x[i, 9] - x[i, 0]
        ay = x[i, 10] - x[i, 1]
        az = x[i, 11] - x[i, 2]
        a2 = ax * ax + ay * ay + az * az
        ok_axis = a2 > F(0.0)
        den = a2
        if not ok_axis:
            den = F(1.0)
        inv = F(1.0) / wp.sqrt(den)
        ax = ax * inv
        ay = ay * inv
        az = az * inv
        p = wp.vector(F(0.0), F(0.0), F(0.0))
        for j in range(3):
            u = F(0.5)
            a0 = u * x[i, j] + u * x[i, 3 + j]
            a1 = u * x[i, 3 + j] + u * x[i, 6 + j]
            a2b = u * x[i, 6 + j] + u * x[i, 9 + j]
            a0 = u * a0 + u * a1
            a1 = u * a1 + u * a2b
            mid = u * a0 + u * a1
            p[j] = F(0.5) * (F(0.5) * (x[i, j] + x[i, 9 + j]) + mid)
        perp2 = F(0.0)
        for k in range(4):
            rx = x[i, 3 * k] - p[0]
            ry = x[i, 3 * k + 1] - p[1]
            rz = x[i, 3 * k + 2] - p[2]
            along = rx * ax + ry * ay + rz * az
            pk = rx * rx + ry * ry + rz * rz - along * along
            if k == 0:
                perp2 = pk
            else:
                perp2 = wp.max(perp2, pk)
        rcyl = wp.sqrt(wp.max(perp2, F(0.0))) + rmax
        dl = p[0] * ay - p[1] * ax
        return ok_axis and (dl * dl > rcyl * rcyl * (ax * ax + ay * ay))

    kern = wp.kernel(trace, module=f"pj_trace_{dtype_name}", enable_backward=False)
    return types.SimpleNamespace(jax=wp.jax_kernel(kern, num_outputs=3), kernel=kern, F=F, wp=wp)


def _rows(curves):
    """The segments as the trace kernel reads them: one `(12 + 4)` row of control points and
    radius coefficients per segment."""
    return jnp.concatenate([curves.points.reshape(-1, 12), curves.radii.reshape(-1, 4)], axis=1)


def _node_rows(bvh) -> np.ndarray:
    """The trace kernel's node rows `(wide nodes, 32)` float32: the four children's boxes as
    six rows of four (lo x, y, z, hi x, y, z; `_bvh.collapse4`), the four child codes as
    floats (exact below 2^24; `_NO_CHILD` for none), four pad floats: one node in one
    128-byte row, read by the kernel as `wp.vec4`s."""
    box, child, depth = _bvh.collapse4(bvh)
    if 3 * depth + 1 > _STACK:  # pragma: no cover - sah_binary's median fallback prevents it
        raise ValueError(f"BVH depth {depth} exceeds the trace's stack ({_STACK})")
    child = child.astype(np.int64)
    child = np.where(child == _bvh.EMPTY, _NO_CHILD, child)
    if np.abs(child).max(initial=0) > _NO_CHILD:
        raise ValueError("scene too large for the Warp trace's node rows (2^21 segments)")
    pad = np.zeros((len(child), 4), np.float32)
    return np.concatenate([box.reshape(-1, 24), child.astype(np.float32), pad], axis=1)


class WarpScene:
    """A `pj.Scene`'s segments in the Warp trace's BVH: boxes of the control points padded by
    the largest radius coefficient and one float32 ulp (the bounds `pj.Scene(split=1)`
    uses), a binary SAH tree built in numpy (`_bvh.sah_binary`, one segment per leaf, which
    measured fastest against 2 and 4) collapsed to 4-wide nodes (`_bvh.collapse4`), stored
    as one 32-float row per node (`_node_rows`; eight vec4s, so that the kernel loads a
    row of four boxes' coordinates as one vector: as a float array the strided loads had
    compiled to AVX-512 gathers), and the segments' rows in leaf order (`pr`: a leaf's
    segments side by side, no index to follow before their loads; 1.05-1.07x at 10^5
    segments). `tree` holds them as JAX arrays; `host_inputs()` as Warp host arrays for
    the eager launch.
    """

    def __init__(self, scene):
        curves = scene.curves
        if curves.dtype != jnp.float32:
            raise ValueError("the Warp trace is float32 only (its boxes and slab tests are float32)")
        p = np.asarray(curves.points, np.float32).reshape(-1, 4, 3)
        r = np.asarray(curves.radii, np.float32).reshape(-1, 4)
        rmax = r.max(-1, keepdims=True)
        lo, hi = p.min(1) - rmax, p.max(1) + rmax
        # one float32 ulp of slack so that the box test never rejects what the kernel's own
        # culling (in the ray frame) would keep
        lo = np.nextafter(lo, -np.inf)
        hi = np.nextafter(hi, np.inf)
        self.curves = scene.curves  # not the Scene: `scene_for` caches per live Scene
        # `_bvh.sah_tree`: the full SAH sweep up to 2^18 segments (~1-1.5 s at 10^5 on a
        # loaded core); above, Morton splits down to 64-box nodes, SAH below them (10^6: ~6-8
        # s instead of ~13-15 s; at 10^5 it cost 1.45x -> 1.66x of the kernel's secondary-ray
        # speed vs wp.Bvh)
        bvh = _bvh.sah_tree(lo, hi, leaf_size=1)
        if bvh.depth > _STACK:  # pragma: no cover - sah_binary's median fallback prevents it
            raise ValueError(f"BVH depth {bvh.depth} exceeds the trace's stack ({_STACK})")
        self.bvh = bvh
        self.tree = (jnp.asarray(_node_rows(bvh).reshape(-1, 8, 4)), jnp.asarray(bvh.prim))
        self.pr = _rows(scene.curves)[self.tree[1]]  # in leaf order
        ok = np.all(np.isfinite(lo) & np.isfinite(hi), axis=1)
        lo, hi = (lo[ok], hi[ok]) if ok.any() else (np.zeros((1, 3), np.float32),) * 2
        self.centre = (lo.min(0) + hi.max(0)) / 2
        # how far outside its box a reported hit can lie: phantom's s is its last cone's hit
        # (|dt| < tol of the root, |c'| <= 3 x the control polygon's longest edge <= 3 box
        # diagonals): 1e-3 box diagonals is > 6x that for tol = 5e-5. The ray query stops
        # looking at boxes entered beyond the best hit plus this margin.
        self.margin = float(1e-3 * np.linalg.norm(hi - lo, axis=-1).max())
        self.radius = float(np.linalg.norm(hi.max(0) - lo.min(0)) / 2)
        self._host = None

    def host_inputs(self):
        """The BVH arrays and segment rows as Warp host arrays (made once), for `_launch`."""
        if self._host is None:
            wp = _wp()
            self._host = [wp.array(np.asarray(self.tree[0]), dtype=wp.vec4, device="cpu")] + [
                wp.array(np.asarray(a), device="cpu") for a in (self.tree[1], self.pr)]
        return self._host


_SCENES: dict = {}  # id(Scene) -> its WarpScene, dropped when the Scene is collected


def scene_for(scene) -> WarpScene:
    """The `WarpScene` of a `pj.Scene`, built on first use and cached while the Scene lives
    (what `pj.trace(scene, rays, method=WarpPhantom())` uses)."""
    key = id(scene)
    ws = _SCENES.get(key)
    if ws is None:
        ws = _SCENES[key] = WarpScene(scene)
        weakref.finalize(scene, _SCENES.pop, key, None)
    return ws


def workers() -> int:
    """The Python threads the eager `trace_chunked` runs chunks from: the cores this process
    may use."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1



def _prepare(wscene: WarpScene, rays, m: Phantom):
    """The trace kernel's ray rows `(n, 10)`, its settings and the rays' result codes."""
    from ._scene import _ray_code

    if m.splits != 1 or m.endcaps or m.certified:
        raise ValueError("the Warp trace supports splits=1, endcaps=False, certified=False")
    o, d = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
    tmin = jnp.broadcast_to(rays.tmin, rays.shape).reshape(-1)
    tmax = jnp.broadcast_to(rays.tmax, rays.shape).reshape(-1)
    code = _ray_code(o, d, tmin, tmax)
    bad = code != 0
    dlen = jnp.linalg.norm(d, axis=-1)
    # the walk starts at depth min(zmin, 0) clipped to the scene's bounding sphere
    reach = jnp.linalg.norm(o - wscene.centre, axis=-1) + wscene.radius
    z0 = jnp.where(tmin < 0, jnp.maximum(tmin * dlen, -reach), 0)
    z0 = jnp.where(bad, 0, z0)
    cols = [o, d, tmin[:, None], tmax[:, None], z0[:, None], bad[:, None].astype(o.dtype)]
    rr = jnp.where(bad[:, None], 0, jnp.concatenate(cols[:-1], axis=1))
    rr = jnp.concatenate([rr, cols[-1]], axis=1)
    fp, ip = _params(m, o.dtype)
    fp = jnp.concatenate([fp, jnp.asarray([wscene.margin, wscene.radius], o.dtype)])
    return rr, fp, ip, code


def _finish(rays, m: Phantom, curves, code, fout, iout):
    """The Hit (`make_hit` at each ray's closest hit) from the trace kernel's outputs."""
    o, d = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
    dlen = jnp.linalg.norm(d, axis=-1)
    curve = iout[:, 0]
    hit = curve >= 0
    c = jnp.maximum(curve, 0)
    pts = curves.points.reshape(-1, 4, 3)[c]
    rad = curves.radii.reshape(-1, 4)[c]
    flags = iout[:, 1]
    h = jax.vmap(lambda *a: geo.make_hit(
        hit=a[0], t=a[1], s=a[2], kind=geo.SIDE, o=a[3], d=a[4], points=a[5], radii=a[6],
        iterations=a[7], result=jnp.asarray(RESULTS.successful, jnp.int32),
        normal_mode=m.normal, phantom_steps=a[8], endpoint=a[9], piece=jnp.zeros((), jnp.int32),
    ))(hit, fout[:, 0], fout[:, 1] / jnp.where(dlen > 0, dlen, 1), o, d, pts, rad,
       jnp.where(hit, iout[:, 2], 0), jnp.where(hit, iout[:, 3], 0),
       ((flags >> 1) & 1).astype(jnp.int32))
    h = dataclasses.replace(
        h, result=jnp.where(hit, h.result, code).astype(jnp.int32), curve=curve, kind=None,
        endpoint=jnp.where(hit, h.endpoint, -1), piece=jnp.where(hit, h.piece, -1))
    return jax.tree_util.tree_map(lambda a: a.reshape(rays.shape + a.shape[1:]), h)


def trace(wscene: WarpScene, rays, method: Phantom | None = None, threads: int = 1,
          curves=None, tree=None):
    """`pj.trace(scene, rays, method)` with the traversal and the phantom iteration in one
    Warp kernel per ray (splits=1, no end caps). Rays of any batch shape, float32.
    `threads`: the rays in this many contiguous ranges, each its own Warp launch
    (`_split_calls`; run one after another by XLA). The answer does not depend on it.

    `curves`: the scene's `pj.Curves` as the caller holds them (e.g. traced inside `jax.jit`,
    as `pj.render` does); default those `wscene` was built from. `tree`: the BVH arrays
    (`wscene.tree`, default; passed as arguments so that a jitted program does not hold them
    as constants). The BVH is `wscene`'s either way, so the curves must be the same values.

    **Returns:** a `pj.Hit` with `curve`, built by `_geometry.make_hit` from the closest
    hit's (t, s) (implicit gradients w.r.t. the rays as in `pj.trace`).
    """
    m = method or Phantom()
    tree = wscene.tree if tree is None else tree
    if curves is None:
        curves, pr = wscene.curves, wscene.pr
    else:
        pr = _rows(curves)[tree[1]]
    rr, fp, ip, code = _prepare(wscene, rays, m)
    kern = _trace_kernel("float32").jax

    def call(rr, k):
        return kern(*tree, pr, rr, fp, ip, launch_dims=(-(-k // _PACKET),),
                    output_dims={"x": (k, _NIN), "fout": (k, 2), "iout": (k, 4)})

    _, fout, iout = _split_calls(call, (rr,), rr.shape[0], threads)
    return _finish(rays, m, curves, code, fout, iout)


@jax.jit
def _gather_hits(o, d, code, fout, iout, rows, count):
    """The rows `rows` of the kernel's inputs and outputs (a program of its own, so that
    `_finish` compiles as for all rays); rows from `count` on are padding: misses."""
    pad = jnp.arange(rows.shape[0]) >= count
    sub_iout = jnp.where(pad[:, None], jnp.asarray([-1, 0, 0, 0], iout.dtype), iout[rows])
    return o[rows], d[rows], code[rows], fout[rows], sub_iout


@jax.jit
def _assemble(part, put, code):
    """The Hit of all rays from `part`, `_finish`'s Hit of the rays `put` (the hits), its
    last row a miss (padding): that row for every other ray, with its ray's result code.
    Only moves values, so each hit's fields are `part`'s bits."""
    n = code.shape[0]
    full = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a[-1], (n,) + a.shape[1:]), part)
    full = dataclasses.replace(full, result=code.astype(jnp.int32))
    return jax.tree_util.tree_map(lambda a, x: a.at[put].set(x, mode="drop"), full, part)


_trace_jit = eqx.filter_jit(trace)  # wscene, method, threads static (not arrays)
_prepare_jit = eqx.filter_jit(_prepare)
_finish_jit = eqx.filter_jit(_finish)
# the eager `_launch` runs `make_hit` on the hits only, padded to k / 2^j rays (the
# smallest of those above the hit count, at least k / 2^_HIT_BUCKETS and `_MIN_BUCKET`):
# a few program shapes per chunk shape. `_finish` compiled for fewer rays than ~1030-1536
# (XLA's CPU code for a small batch) gives other last bits of s and the normal on some
# rays (measured on 65536 secondary rays at 10^4 curly: 969 of 6157 hits at 1025 rays and
# below, none at 1536 and above), so no bucket is smaller than 2048 rays
_HIT_BUCKETS = 6
_MIN_BUCKET = 2048


def _hits_finish(rays, method, curves, code, fout, iout):
    """The Hit from the kernel's host outputs (`_launch`): `_finish` (the same program as
    for all rays) on the hit rays (`_gather_hits`, padded with misses to a bucket), then
    `_assemble`; or `_finish` of all rays where the bucket would not be smaller."""
    k = iout.shape[0]
    take = np.flatnonzero(iout[:, 0] >= 0)
    size = k
    for _ in range(_HIT_BUCKETS):
        half = -(-size // 2)
        if len(take) >= half or half < _MIN_BUCKET:
            break
        size = half  # > len(take): at least one padding row, the miss
    if size >= k:
        return _finish_jit(rays, method, curves, code, jnp.asarray(fout), jnp.asarray(iout))
    pad = size - len(take)
    rows = jnp.asarray(np.concatenate([take, np.zeros(pad, take.dtype)]).astype(np.int32))
    o, d, sub_code, sub_fout, sub_iout = _gather_hits(
        rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3), code, jnp.asarray(fout),
        jnp.asarray(iout), rows, len(take))
    part = _finish_jit(Rays(o, d), method, curves, sub_code, sub_fout, sub_iout)
    put = np.concatenate([take, np.full(pad, k, take.dtype)]).astype(np.int32)
    h = _assemble(part, jnp.asarray(put), code)
    return jax.tree_util.tree_map(lambda a: a.reshape(rays.shape + a.shape[1:]), h)


_SCRATCH = threading.local()
# the eager trace's chunks: `_launch` (True, the default) or the jitted `trace`, its kernel
# an XLA custom call (False); the same bits either way (tested). bench_warp --scene times
# both eager rows in one run. On the quiet machine (2026-12-15 15:28-15:30, load 1.3-1.7
# with the benchmark's own threads; 262144 curly-hair rays) `_launch` chunks ran at
# cpu/wall 1.75-1.88 against 1.08-1.24 through the custom call, 1.33-1.69x the rays/s
# (10^4 and 10^5 segments, primary and secondary rays); on the loaded machine (where the
# process got about one core) it had cost 1.06-1.18x the CPU per ray, no gain.
_EAGER_LAUNCH = True


# rays per `wp.launch` in the eager trace: a chunk's launches are taken from one queue by
# `workers()` threads, so that the threads end together whatever the rays cost (two
# contiguous halves of a camera image, one per thread, had one thread's kernel at 80 ms and
# the other's at 56 ms; see `_launch`)
_BLOCK = 8192
_POOL: list = []  # the eager trace's thread pool, made on first use


def _pool():
    from concurrent.futures import ThreadPoolExecutor

    if not _POOL:
        _POOL.append(ThreadPoolExecutor(max_workers=workers(), thread_name_prefix="pj-warp"))
    return _POOL[0]


def _launch(wscene: WarpScene, rays, method: Phantom):
    """`trace` eagerly: the rays' rows (`_prepare`) and the Hit (`_hits_finish`) in jitted
    programs, between them the trace kernel launched by `wp.launch` on Warp arrays over
    host buffers (no XLA custom call), `_BLOCK` rays per launch, the launches shared by `workers()` threads (Warp's
    ctypes call releases the GIL, so they run at once; each thread takes the next block
    when it is done). Same kernel, same inputs, same `_finish`: the same bits as `trace`
    (tested), whatever the blocks."""
    wp = _wp()
    rr, fp, ip, code = _prepare_jit(wscene, rays, method)
    view = lambda a: wp.array(a, device="cpu", copy=False)  # no copies
    rr = np.asarray(rr)  # the CPU buffer itself
    k = rr.shape[0]
    fout = np.empty((k, 2), np.float32)
    iout = np.empty((k, 4), np.int32)
    tree, params = wscene.host_inputs(), (view(np.asarray(fp)), view(np.asarray(ip)))
    kern = _trace_kernel("float32").kernel

    def run(start):
        stop = min(start + _BLOCK, k)
        x = getattr(_SCRATCH, "x", None)  # the kernel's scratch rows, kept per thread
        if x is None or x.shape[0] < stop - start:
            x = _SCRATCH.x = wp.empty((stop - start, _NIN), dtype=wp.float32, device="cpu")
        wp.launch(kern, dim=-(-(stop - start) // _PACKET), device="cpu",
                  inputs=[*tree, view(rr[start:stop]), *params],
                  outputs=[x, view(fout[start:stop]), view(iout[start:stop])])

    starts = range(0, k, _BLOCK)
    if len(starts) > 1 and workers() > 1:
        list(_pool().map(run, starts))
    else:
        for start in starts:
            run(start)
    return _hits_finish(rays, method, wscene.curves, code, fout, iout)


def on_host(rays) -> bool:
    """Whether the rays' arrays live on CPU devices: there the eager trace launches the
    kernel itself on host buffers (`_launch`, one Python thread per core); elsewhere (a GPU)
    it runs the jitted `trace`, whose Warp custom call runs on the rays' device."""
    return all(dev.platform == "cpu" for a in (rays.origins, rays.directions)
               for dev in getattr(a, "devices", lambda: ())())


def trace_chunked(wscene: WarpScene, rays, method: Phantom, chunk_size=None, progress=None):
    """`trace` a chunk of rays at a time (default 2^20, ~0.2 GiB of working set in float32),
    eagerly in a host loop with `progress=` as `pj.trace`; one call under `jax.jit`. Every
    chunk has the same shape (the last one moved back to end at n), so one program serves.

    Eagerly each chunk is `_launch` (the kernel by `wp.launch`, `_BLOCK` rays per launch
    from `workers()` Python threads: a Warp CPU launch is one thread, and its ctypes call
    releases the GIL) or, with `_EAGER_LAUNCH = False` or rays that are not on the host
    (`on_host`: on a GPU, where the custom call is Warp's CUDA kernel; not run here: no
    GPU was lent to this project's sessions), the jitted `trace`; the chunks run
    one after another, written into the output in order. Each ray's answer is the same bits
    as the jitted `trace` of all rays (tested) for chunks of 2048 rays or more (XLA compiles
    `_finish` for a batch below ~1030-1536 rays into code whose s and normals differ in the
    last bits on some rays), and for a call that is one chunk."""
    from ._progress import reporter
    from ._scene import _alloc_rows, _slice_rays, _write_rows

    n = math.prod(rays.shape)
    chunk = min(chunk_size or 2**20, max(n, 1))
    # one compiled program per chunk shape (eagerly, op by op, each small op would compile
    # its own); the curves enter as arguments, not as constants of the program
    if isinstance(rays.origins, jax.core.Tracer):  # inside jax.jit: the FFI kernel
        return _trace_jit(wscene, rays, method, method.threads, wscene.curves, wscene.tree)
    if _EAGER_LAUNCH and on_host(rays):
        run = lambda r: _launch(wscene, r, method)
    else:  # the jitted trace, its kernel an XLA custom call on the rays' device (bench_warp
        # measures both on the CPU; on a GPU the custom call is Warp's CUDA kernel)
        run = lambda r: _trace_jit(wscene, r, method, method.threads, wscene.curves, wscene.tree)
    if n <= chunk:
        return run(rays)
    flat = Rays(rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3),
                jnp.broadcast_to(rays.tmin, rays.shape).reshape(-1),
                jnp.broadcast_to(rays.tmax, rays.shape).reshape(-1))
    args = (flat.origins, flat.directions, flat.tmin, flat.tmax)
    piece = lambda start: np.int32(min(start, n - chunk))  # the last one moved back to end at n
    with reporter(progress, n, "pj.trace (warp)") as report:
        h = None  # the output, shaped from the first chunk's answer, written in place
        for start in range(0, n, chunk):
            rows = run(Rays(*_slice_rays(args, piece(start), size=chunk)))
            h = _alloc_rows(rows, n, lambda x: x) if h is None else h
            h = _write_rows(h, rows, piece(start))
            if report.active:
                jax.block_until_ready(h)
            report(min(start + chunk, n))
    return jax.tree_util.tree_map(lambda a: a.reshape(rays.shape + a.shape[1:]), h)

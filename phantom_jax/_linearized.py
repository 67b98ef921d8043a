# Adaptive linearization baseline.
#
# Sources: T. Nakamaru and Y. Ohno, "Breadth-First Ray Tracing Utilizing Uniform Spatial
# Subdivision" / ray-curve intersection by recursive subdivision (2002); M. Pharr, W. Jakob,
# G. Humphreys, "Physically Based Rendering", 4th ed. (pbrt-v4), Section 6.7 "Curves" (the
# subdivision-depth rule and the segment test at the leaves); S. Woop, C. Benthin, I. Wald,
# G. Johnson, E. Tabellion, "Exploiting Local Orientation Similarity for Efficient Ray
# Traversal of Hair and Fur", HPG 2014 (Embree 2.x: a fixed 4 or 8 linear segments).
#
# In the ray-centric frame (`_frame.ray_frame`; the ray is the z axis, z the distance along
# the unit ray) the centre line and the radius are packed as one cubic with 4-vector control
# points (x, y, z, r) and halved by de Casteljau.
#
# 1. Depth (pbrt-v4): $L_0 = \max_i \max_{xyz} |p_i - 2 p_{i+1} + p_{i+2}|$ (largest second
#    difference, ray frame), $\epsilon$ = `eps_scale` * max radius (0.1, i.e. pbrt's width/20),
#    depth = clamp(ceil(log2(sqrt(2) * 6 L_0 / (8 epsilon)) / 2), 0, `max_depth`).
# 2. Box rejection: a piece is skipped when the ray (0, 0) lies outside the xy box of its
#    control points padded by its largest radius coefficient (a bound on r over the piece),
#    or when its padded z range misses (tmin, min(tmax, nearest hit so far)).
# 3. Leaf: the piece is the segment p0 -> p3. With v = p3 - p0 in xy,
#    $w = -p_0 \cdot v / v \cdot v$ clamped to [0, 1] is the segment point closest to the ray
#    in projection; the leaf is hit when its xy distance is at most r(u), u the curve
#    parameter of that point.
#
# Static depth under jit (the design choice): the subdivision is a depth-first walk of the
# implicit binary tree of dyadic pieces [k 2^-l, (k + 1) 2^-l], nearer child first, inside a
# bounded loop, so a lane visits only the boxes its ray touches and a miss usually leaves
# after one box. The walk keeps no stack: its state is the node (k, l) and one order bit per
# level of the path (which child was the nearer, visited first); `node ^ order` is the
# node's rank in visiting order, whose successor `_roots.dfs_successor` finds with bit
# operations (the package's one bounded-DFS discipline, shared with root isolation). A
# piece's control points are recomputed from the curve's by de Casteljau restriction to its
# interval (`_roots.bern_restrict`, written on the coefficients one by one) instead of being
# halved down a stack: a few dozen flops per lane and step against the (max_depth + 2) x 16
# values, with 6 gathers and 6 scatters, that a stack made every step read and rewrite. The
# loop cap 2**(max_depth + 1) (the whole tree) is never reached in practice. A batch runs through
# `_schedule.run_lanes` (`Linearized.batch_kernel`), so its cost follows each lane's own
# number of boxes rather than the slowest lane's. The alternative, testing all 2**max_depth
# = 1024 leaves with masking, is what `fixed_depth=10` computes.
#
# The walk visits the same boxes in the same order as the stack it replaced (the same
# nearer-child rule and leaf tests), but a restricted piece's control points differ from
# halved ones in the last bits. Measured against the stack (16384 pairs of each of the 6
# families, the two implementations in one process): hit flags and box counts equal
# everywhere, float32 and float64; where the same leaf wins, s agrees to 3.3e-6 relative in
# float32 (5e-15 in float64) and normals to 5e-4 (2e-12); in about 1% of hits
# the adjacent leaf wins instead (the two overlap at their joint and give the same depth to
# roundoff): s equal to roundoff, t that leaf's, up to 6e-3 away. (A diagnostic variant that
# halves the pieces along the path as the stack did gives bit-identical t and leaves on 4096
# pairs per family; its s and normals still differ in the last bits where XLA fuses the same
# arithmetic differently. It costs ~10 de Casteljau halvings a step, so it is not used.)
#
# Deliberate departures:
# - `surface=True` (default) reports where the ray enters the leaf's round segment rather
#   than the depth z of the closest segment point (pbrt's flat-ribbon answer, `surface=False`):
#   at an interior closest point the entry into the cylinder of radius r about the segment's
#   line, $z - \sqrt{r^2 - \delta^2} / \sin\theta$ ($\delta$ the xy distance, $\theta$ the angle
#   between ray and segment), at a clamped end the entry into the sphere there; kept inside the
#   leaf's padded box. It makes the error shrink with depth as the chord error does.
# - pbrt's extra end-plane tests at the leaves (which avoid double hits at segment joints) are
#   replaced by the clamp of w, as in the reference notes: adjacent leaves overlap at joints
#   and the nearest hit wins.
# - The radius at the leaf is the curve's own r(u), not a linear interpolation of the leaf's
#   end radii.
# - The normal is radial about the leaf segment (the hit point minus its projection on the
#   segment line); -d/|d| when the point is on the line.

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _bezier as bz
from . import _geometry as geo
from ._base import AbstractMethod, register
from . import _lanes as lanes
from ._frame import ray_frame
from ._roots import bern_restrict, dfs_successor
from ._schedule import batch_minor as vm, run_lanes

_EZ = (0.0, 0.0, 1.0)
_TAIL = 4096  # lanes per tail block of a round of the DFS lanes (`run_lanes`'s `tail`)


def _leaf_test(p0, p3, u0, width, rpad, radii, zlo, zhi, surface: bool, cull: bool):
    """Segment test of one leaf in the ray frame, written out on scalars (one lane).

    **Arguments:** `p0`, `p3` the segment ends (anything indexable by 0, 1, 2: `(3,)` arrays
    or tuples of scalars); `u0`, `width` its curve-parameter range; `rpad` a bound on r over
    the leaf; `radii` the curve's 4 radius coefficients; the ray depth interval `(zlo, zhi)`.

    **Returns:** `(sigma, u, normal, valid)`: ray depth of the hit, curve parameter, unit
    normal (ray frame, `(3,)`), and whether the leaf is hit inside the interval. The DFS step
    uses only `sigma` and `valid` (XLA drops the rest); the normal is computed once, for the
    chosen leaf.
    """
    dtype = jnp.result_type(p0[0])
    v = [p3[i] - p0[i] for i in range(3)]
    vv = v[0] * v[0] + v[1] * v[1]
    ok_v = vv > 0
    w = -(p0[0] * v[0] + p0[1] * v[1]) / jnp.where(ok_v, vv, 1)
    w = jnp.where(ok_v, w, 0)
    wc = jnp.clip(w, 0, 1)
    pt = [p0[i] + wc * v[i] for i in range(3)]
    dist2 = pt[0] * pt[0] + pt[1] * pt[1]
    u = u0 + wc * width
    r = bz.cubic_eval(radii, u)
    inside = dist2 <= r * r
    v2 = vv + v[2] * v[2]
    if surface:
        half = jnp.sqrt(jnp.maximum(r * r - dist2, 0))
        vlen = jnp.sqrt(v2)
        sin_t = jnp.sqrt(vv) / jnp.where(vlen > 0, vlen, 1)
        interior = ok_v & (w > 0) & (w < 1)
        shift = jnp.where(interior, half / jnp.where(interior, sin_t, 1), half)
        floor = jnp.minimum(p0[2], p3[2]) - rpad  # stay inside the leaf's padded box
        sig_in = jnp.maximum(pt[2] - shift, floor)
        if cull:
            sig = sig_in
        else:
            ceil = jnp.maximum(p0[2], p3[2]) + rpad
            sig_out = jnp.minimum(pt[2] + shift, ceil)
            sig = jnp.where(sig_in > zlo, sig_in, sig_out)
    else:
        sig = pt[2]
    valid = inside & (sig > zlo) & (sig < zhi)
    n = [-pt[0], -pt[1], sig - pt[2]]  # the hit point (0, 0, sig) minus pt
    along = (n[0] * v[0] + n[1] * v[1] + n[2] * v[2]) / jnp.where(v2 > 0, v2, 1)
    n = [n[i] - v[i] * along for i in range(3)]
    n2 = n[0] * n[0] + n[1] * n[1] + n[2] * n[2]
    pt2 = dist2 + pt[2] * pt[2]
    ok_n = n2 > (jnp.finfo(dtype).eps ** 2) * jnp.maximum(pt2, sig * sig)
    norm = jnp.sqrt(jnp.where(ok_n, n2, 1))
    n = jnp.stack([jnp.where(ok_n, n[0] / norm, 0), jnp.where(ok_n, n[1] / norm, 0),
                   jnp.where(ok_n, n[2] / norm, -1)])
    return sig, u, n, valid


def _min4(c):
    return jnp.minimum(jnp.minimum(jnp.minimum(c[0], c[1]), c[2]), c[3])


def _max4(c):
    return jnp.maximum(jnp.maximum(jnp.maximum(c[0], c[1]), c[2]), c[3])


def _halves_min(c):
    """The least coefficient of each half of a de Casteljau split of `c` (4 scalars) at 1/2."""
    lo, hi = bz.halve_cubic(c)
    return (jnp.minimum(jnp.minimum(lo[0], lo[1]), jnp.minimum(lo[2], lo[3])),
            jnp.minimum(jnp.minimum(hi[0], hi[1]), jnp.minimum(hi[2], hi[3])))


def _depth(p, radii, eps_scale, max_depth: int):
    """pbrt-v4's subdivision depth from the largest second difference in the ray frame."""
    dd = p[:2] - 2 * p[1:3] + p[2:]
    l0 = lanes.amax(jnp.abs(dd))
    eps = eps_scale * lanes.amax(radii)
    arg = math.sqrt(2.0) * 6.0 * l0 / (8.0 * jnp.where(eps > 0, eps, 1))
    arg = jnp.where(jnp.isfinite(arg), jnp.maximum(arg, 1), 1)
    depth = jnp.ceil(0.5 * jnp.log2(arg))
    return jnp.clip(depth, 0, max_depth).astype(jnp.int32)


class _Curve(eqx.Module):
    """One pair's DFS inputs, one lane, every quantity a scalar (so that a batch is a
    structure of `(B,)` arrays): the ray-frame control points and radius coefficients
    coordinate by coordinate (`x[i]`, `y[i]`, `z[i]`, `r[i]`, i = 0..3), the ray depth interval
    and the pair's subdivision depth."""

    x: tuple
    y: tuple
    z: tuple
    r: tuple
    zlo: jax.Array
    zhi: jax.Array
    depth: jax.Array  # int32 leaf depth (`_depth`)


class _Walk(eqx.Module):
    """State of the stackless DFS, one lane (all scalars).

    The node is `node` at depth `level` (the dyadic interval [node 2^-level, (node + 1)
    2^-level]); `order` holds one bit per level of the path, aligned with `node`'s bits: set
    where the nearer child (visited first) was the right one. `node ^ order` is then the
    node's index in visiting order, the `k` of `_roots.dfs_successor`. `level` is -1 once
    the walk has left the root."""

    node: jax.Array  # int32
    order: jax.Array  # int32
    level: jax.Array  # int32
    steps: jax.Array  # int32: boxes visited
    best_s: jax.Array  # ray depth of the nearest leaf hit so far (inf: none)
    best_node: jax.Array  # int32: that leaf's node index (-1: none)


@register("linearized")
class Linearized(AbstractMethod):
    """Adaptive linearization (Nakamaru and Ohno 2002; pbrt-v4), or a fixed number of linear
    segments (Embree 2.x).

    **Arguments:**

    - `eps_scale`: the depth rule's tolerance as a fraction of the max radius (0.1 = pbrt's
      width / 20).
    - `max_depth`: static cap of the adaptive depth (pbrt: 10); at most 16 (the walk's order
      bits are one int32).
    - `fixed_depth`: `None` (adaptive) or a static int k: always `2**k` uniform segments, all
      tested at once without boxes or loop (Embree 2.x's 4 / 8 segments are k = 2 / 3).
    - `surface`: report the entry into the leaf's round segment (default) rather than the
      depth of the closest segment point (pbrt's ribbon answer).
    - `cull_backfaces`: with `surface=True`, False lets a ray that starts inside a leaf report
      its exit.
    - `first_pass`: batch scheduling only (answers do not depend on it): DFS steps per round
      between two gatherings of the lanes still walking (`_schedule.run_lanes`; 0: one round
      of blocks, each until its lanes are done). Default 3 (measured below).
    - `block`: batch scheduling only: lanes are stepped `block` at a time (a multiple of 512
      as 32 fewer: `_schedule.block_size`). Default 16384.

    `Hit.iterations`: boxes visited (adaptive: every node of the walk, leaves included) or
    segments tested (`2**fixed_depth`). `Hit.piece`: the leaf's index at its depth.

    Speed (one run, so only the ratios mean anything: the 2-core CPU dev box, shared, load
    7.7-9.3 before and after; jax 0.10.2, float32 with x64 off, `pj.intersect` under jit,
    2^16 pairs of the "general" family (seed 0, 53% hits, 9.95 boxes per pair on average, the
    slowest lane 35), median of 5 after a warm-up): this walk with its batch schedule 2.18e5
    pairs/s; the same walk as `vmap(kernel)` (every lane waits for the slowest) 1.76e5; the
    explicit stack it replaced (vmapped, 6 gathers and 6 scatters a step) 1.97e4, so 11x
    slower; `CPA()` 7.7e4, so CPA / linearized is 0.35x here (it was 3.9x with the stack; the
    paper's is 5x: per pair, CPA runs 16.6 iterations at 0.79 us each, this walk 9.95 boxes at
    0.46 us). The schedule's `first_pass` 0 to 8 and `block` 4096 or 16384 measured within
    +-20% of each other (noise at this load); 3 was the best of three runs. One batched step
    compiles to 12 fusions (23 with the control points as (4, 4) arrays per lane). Command:
    the before/after script of the session-3 report (imports the stack version from git;
    `experiments/bench_methods.py --methods cpa,linearized --dtypes float32 --n 65536
    --no-embree` gives the current pair).

    **Reference:**

    ```bibtex
    @book{pharr2023pbrt,
      author = {Pharr, Matt and Jakob, Wenzel and Humphreys, Greg},
      title = {Physically Based Rendering: From Theory to Implementation},
      edition = {4th},
      publisher = {MIT Press},
      year = {2023}
    }
    ```
    """

    wide_vectors = True  # answers bit-identical with pj.compiler_options() (AbstractMethod)

    eps_scale: float = eqx.field(static=True, default=0.1)
    max_depth: int = eqx.field(static=True, default=10)
    fixed_depth: int | None = eqx.field(static=True, default=None)
    surface: bool = eqx.field(static=True, default=True)
    cull_backfaces: bool = eqx.field(static=True, default=True)
    endcaps: bool = eqx.field(static=True, default=False)
    first_pass: int = eqx.field(static=True, default=3)
    block: int = eqx.field(static=True, default=16384)

    def __check_init__(self):
        if not isinstance(self.max_depth, int) or not 0 <= self.max_depth <= 16:
            raise ValueError(
                f"Linearized: max_depth must be an int in [0, 16], got {self.max_depth!r}"
            )
        if self.fixed_depth is not None and (
            not isinstance(self.fixed_depth, int) or not 0 <= self.fixed_depth <= 12
        ):
            raise ValueError(
                "Linearized: fixed_depth must be None or an int in [0, 12], "
                f"got {self.fixed_depth!r}"
            )
        if not self.eps_scale > 0:
            raise ValueError(f"Linearized: eps_scale must be > 0, got {self.eps_scale!r}")
        if self.endcaps:
            raise ValueError("Linearized: endcaps=True is not supported")
        if not (isinstance(self.first_pass, int) and self.first_pass >= 0):
            raise ValueError(f"Linearized: first_pass must be an int >= 0, got {self.first_pass!r}")
        if not (isinstance(self.block, int) and self.block >= 1):
            raise ValueError(f"Linearized: block must be an int >= 1, got {self.block!r}")

    def kernel(self, o, d, tmin, tmax, points, radii):
        """Intersect one ray with one curve.

        **Arguments:** `o`, `d` `(3,)`; `tmin`, `tmax` scalars; `points` `(4, 3)`;
        `radii` `(4,)`.

        **Returns:** a `Hit` (kind FIXED: no implicit derivative; the radial leaf normal).
        """
        # No derivative is attached to this approximate surface (kind FIXED), and reverse mode
        # cannot pass the DFS while loop: the search runs on constants (`_frame.ray_frame`).
        fr = ray_frame(o, d, tmin, tmax, points, radii)
        if self.fixed_depth is not None:
            leaf = self._fixed(fr.points, fr.radii, fr.zmin, fr.zmax)
        else:
            cv = self._curve(fr)
            st = lax.while_loop(self._running, lambda st: self._step(st, cv), self._start(cv))
            leaf = self._result(st, cv)
        return self._hit(leaf, fr, o, d, points, radii)

    def batch_kernel(self, o, d, tmin, tmax, points, radii):
        """The batch as lanes of the DFS, scheduled so a lane's cost follows its own boxes.

        Every pair is one lane (structure of arrays: each per-lane scalar of `_Walk` and
        `_Curve` a `(B,)` array); `_schedule.run_lanes` steps only the lanes still walking,
        in rounds of `first_pass` steps, `block` lanes at a time, gathering the walking lanes
        to the front before each round. Each lane sees exactly the steps of `kernel`, so the
        answers are those of `vmap(kernel)`. `fixed_depth` has no loop: `vmap(kernel)`.
        """
        if self.fixed_depth is not None:
            return super().batch_kernel(o, d, tmin, tmax, points, radii)
        fr = vm(ray_frame)(o, d, tmin, tmax, points, radii)
        cv = vm(self._curve)(fr)
        st = vm(self._start)(cv)
        st = run_lanes(vm(self._step), vm(self._running), st, cv,
                       first_pass=self.first_pass, block=self.block, tail=_TAIL)
        leaf = vm(self._result)(st, cv)
        return vm(self._hit)(leaf, fr, o, d, points, radii)

    def _hit(self, leaf, fr, o, d, points, radii):
        sig, u, n, hit, piece, iters = leaf
        return geo.make_hit(
            hit=hit,
            t=u,
            s=sig / fr.dlen,
            kind=geo.FIXED,
            o=o,
            d=d,
            points=points,
            radii=radii,
            iterations=iters,
            result=0,
            piece=piece,
            normal=fr.to_world(n),
        )

    # -- the adaptive DFS, one lane --------------------------------------------------------

    def _curve(self, fr) -> _Curve:
        p, radii = fr.points, fr.radii
        coords = [tuple(p[i, j] for i in range(4)) for j in range(3)]
        return _Curve(
            *coords, r=tuple(radii[i] for i in range(4)), zlo=fr.zmin, zhi=fr.zmax,
            depth=_depth(p, radii, self.eps_scale, self.max_depth),
        )

    def _start(self, cv: _Curve) -> _Walk:
        z = jnp.zeros((), jnp.int32)
        return _Walk(node=z, order=z, level=z, steps=z,
                     best_s=jnp.asarray(jnp.inf, cv.zlo.dtype), best_node=z - 1)

    def _running(self, st: _Walk):
        # the whole tree has 2**(max_depth + 1) - 1 nodes: the cap is never reached
        return (st.level >= 0) & (st.steps < 2 ** (self.max_depth + 1))

    def _piece(self, cv: _Curve, node, level):
        """The piece of node `node` at depth `level`: its parameter range and its control
        points (x, y, z, r; 4 scalars each), restricted from the whole curve's
        (`_roots.bern_restrict`)."""
        width = jnp.ldexp(jnp.ones((), cv.zlo.dtype), -level)
        u0 = node.astype(cv.zlo.dtype) * width
        return u0, width, [bern_restrict(c, u0, width) for c in (cv.x, cv.y, cv.z, cv.r)]

    def _leaf(self, c, u0, width, cv, zcap):
        x, y, z, r = c
        rpad = _max4(r)
        return _leaf_test((x[0], y[0], z[0]), (x[3], y[3], z[3]), u0, width, rpad, cv.r,
                          cv.zlo, zcap, self.surface, self.cull_backfaces)

    def _step(self, st: _Walk, cv: _Curve) -> _Walk:
        """One box of the DFS (a lane that is no longer running comes out unchanged)."""
        running = self._running(st)
        u0, width, c = self._piece(cv, st.node, st.level)
        zcap = jnp.minimum(cv.zhi, st.best_s)
        lo = [_min4(ci) for ci in c]
        hi = [_max4(ci) for ci in c]
        rpad = hi[3]
        # written as "overlap" tests so that NaN rejects
        overlap = (
            (lo[0] <= rpad) & (hi[0] >= -rpad) & (lo[1] <= rpad) & (hi[1] >= -rpad)
            & (hi[2] + rpad > cv.zlo) & (lo[2] - rpad < zcap)
        )
        leaf = overlap & (st.level >= cv.depth)
        split = overlap & (st.level < cv.depth)
        sig, _, _, valid = self._leaf(c, u0, width, cv, zcap)
        take = running & leaf & valid

        # the nearer child (smaller least control-point depth; the left one on a tie) first
        z_left, z_right = _halves_min(c[2])
        right_first = (z_left > z_right).astype(jnp.int32)
        k, level, done = dfs_successor(st.node ^ st.order, st.level, split)
        order = jnp.where(split, (st.order << 1) | right_first,
                          st.order >> jnp.maximum(st.level - level, 0))
        keep = lambda new, old: jnp.where(running, new, old)
        return _Walk(
            node=keep(k ^ order, st.node),
            order=keep(order, st.order),
            level=keep(jnp.where(done, -1, level), st.level),
            steps=st.steps + running.astype(jnp.int32),
            best_s=jnp.where(take, sig, st.best_s),
            best_node=jnp.where(take, st.node, st.best_node),
        )

    def _result(self, st: _Walk, cv: _Curve):
        """The chosen leaf's test again, now with its u and normal (the same arithmetic on
        the same inputs as in the walk, so the same sigma)."""
        hit = st.best_node >= 0
        node = jnp.maximum(st.best_node, 0)
        u0, width, c = self._piece(cv, node, cv.depth)
        sig, u, n, _ = self._leaf(c, u0, width, cv, cv.zhi)
        dtype = cv.zlo.dtype
        return (
            jnp.where(hit, sig, jnp.inf), jnp.where(hit, u, 0), jnp.where(hit, n, -jnp.asarray(_EZ, dtype)),
            hit, st.best_node, st.steps,
        )

    def _fixed(self, p, radii, zlo, zhi):
        dtype = p.dtype
        nseg = 2**self.fixed_depth
        knots = jnp.asarray(np.linspace(0.0, 1.0, nseg + 1), dtype)
        cs = bz.cubic_eval(p, knots[:, None])
        rs = bz.cubic_eval(radii, knots)
        # r over a segment of a cubic radius can exceed its end values; the pad only bounds
        # the surface depth (the clamp in `_leaf_test`), so the ends' max is used.
        rpad = jnp.maximum(rs[:-1], rs[1:])
        width = jnp.asarray(1.0 / nseg, dtype)
        test = lambda a, b, u0, rp: _leaf_test(
            a, b, u0, width, rp, radii, zlo, zhi, self.surface, self.cull_backfaces
        )
        sig, u, n, valid = jax.vmap(test)(cs[:-1], cs[1:], knots[:-1], rpad)
        best = jnp.argmin(jnp.where(valid, sig, jnp.inf))
        return sig[best], u[best], n[best], valid[best], best.astype(jnp.int32), nseg

"""The exact swept-circle intersector: every real root of a degree-10 polynomial, isolated and
polished, then the first front-facing one.

References
----------
- A. Reshetov, "Exploiting Budan-Fourier and Vincent's Theorems for Ray Tracing 3D Bezier
  Curves", HPG 2017, DOI 10.1145/3105762.3105783 (ray-centric coordinates; real roots of a
  polynomial in t isolated by sign counts instead of an eigensolver).
- B. Mourrain, F. Rouillier, M.-F. Roy, "The Bernstein basis and real root isolation",
  Combinatorial and Computational Geometry, MSRI Publ. 52, 2005 (Descartes' rule on
  Bernstein coefficients with de Casteljau bisection: `_roots.isolate_roots`).
- The surface and its condition as in reference/algorithms.md ("The surface"); the normal is
  the envelope ("bona fide") normal of `_geometry.swept_normal`.

The condition, in the ray-centric frame
---------------------------------------
Move the ray origin to 0 and rotate the unit direction to +z (`_frame.ray_frame`): the ray
is the z axis, its points p = (0, 0, s) with s the distance along the unit direction. With
the centre line c(t) = (x, y, z), radius r(t), rho^2 = x^2 + y^2 and u = s - z, the ray
meets the circle at t when p lies in the normal plane and on the circle:

    F1 = (p - c) . c' = u z' - q = 0,            q = x x' + y y'
    F2 = |p - c|^2 - r^2 = u^2 + rho^2 - r^2 = 0.

Eliminating u (u = q / z' from F1, into z'^2 F2) gives the polynomial (degree 3+3+2+2 = 10)

    G(t) = z'^2 (x^2 + y^2 - r^2) + (x x' + y y')^2.

z itself drops out, so a curve far along the ray costs no float32 precision. G is formed in
Bernstein form on [0, 1] from the products of the Bernstein coefficients (`bern_mul`), after
scaling every coordinate by 1 / S, S = max |x|, |y| of the control points + max r, so that
float32 neither overflows nor underflows (root locations and Descartes counts are invariant
under scaling). Its real roots are isolated by `_roots.isolate_roots`.

The factorisation and the branch
--------------------------------
With h = sqrt(r^2 - rho^2) (real exactly where the ray is inside the circle's cylinder),

    G = (q + z' h) (q - z' h) = F_front F_back,

and the two factors are the two branches of F2: F_front = 0 is u = q / z' = -h (the near
point of the circle along the ray, s = z - h), F_back = 0 is u = +h (s = z + h).

- A simple root (kind 1, a certified sign change of G) is polished by bracketed
  Newton-bisection on G evaluated from the curve itself (not from the subdivided
  coefficients), so the root is accurate to working precision. The factor that vanishes
  there is the one of smaller magnitude; both branches are proposed and a branch is kept
  when its factor is no larger than the other's (up to roundoff). Where both factors vanish
  together both candidates are real hits.
- A double root (kind 2, a cluster): both factors vanish where z' = 0 and q = 0, i.e. the ray
  lies in one normal plane; a straight tube hit perpendicularly is this case for every ray
  (z' == 0 identically, G = q^2 >= 0: no sign change at all). Each factor still has a
  simple root there, so for a cluster each of F_front and F_back is polished by
  Newton-bisection when it changes sign across the cluster bracket widened a little;
  otherwise (a tangent ray) the sampled point of least |F| is taken and kept only when it
  lies on the surface to roundoff.
- Depth: u = q / z' is ill-conditioned when z' ~ 0, u = -+h near the silhouette (h ~ 0,
  where dh/dt is infinite). With e_F the roundoff of q - u z' and e_2 that of h^2 (both
  from the size of the coordinates), their errors are ~ e_F / |z'| (weighted 16x for the
  error of t it also passes on) and min(e_2 / h, sqrt(e_2)); the form with the smaller
  estimate is used. The division needs no branch; the
  square root takes the branch of its lane.

Each candidate is kept when it lies on the tube to roundoff (rho^2 - r^2 <= band), has its
branch, lies in (tmin, tmax) and (with `cull_backfaces`) has the world-frame swept-circle
normal facing the ray; the smallest s wins. Optional flat end caps (disks of radius r(0),
r(1) in the normal planes at t = 0, 1, outward normals -c'(0), +c'(1)) join the candidates.

Deliberate departures from Reshetov 2017: that paper finds the closest approach of the
projected curve (a quintic); here the true swept-circle condition (degree 10) is solved, so
the answer is the exact surface, view independent. Gradients are not taken through any of
the iterations: `_geometry.make_hit` re-attaches them at the root by implicit
differentiation.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp

from . import _bezier as bz
from . import _geometry as geo
from . import _roots
from ._base import AbstractMethod, register
from ._frame import box_misses, flat_cap, ray_frame
from ._schedule import batch_minor as vm, map_live, over_live_blocks, run_lanes
from ._types import RESULTS, Hit

# Bracket slots of the isolation: G's degree (10) bounds its simple roots, but roundoff splits a
# near-double root into a cluster, simple brackets and another cluster (see `_absorb`), so
# the slots are more than the degree. Rays perpendicular to a planar loop (16384 rays,
# tests/test_certified.py's `hidden_root_batch`): with `_absorb`, 10 slots left 41 float64
# and 3636 float32 rays at `max_iterations`, 16 slots 0 and 206 (every ray hits, in both
# dtypes). No answer of the six families moves (16384 pairs each); speed unchanged
# (65536 "general" pairs, alternating in one process: 1.01-1.05x); the compile of a
# 64-pair program is ~1.3 s longer (6.5 -> 7.8 s, float64). Since the walk reads one value
# at each split point (`_roots._decide`), float32 counts the in-band sign changes there
# alike on both sides, and the loop leaves 484 float32 rays at `max_iterations` (all hit
# at the analytic depth); 20 slots left 51, 24 slots 1, but cost 10-40% of float32 exact's
# pairs/s on "general" pairs (one run each, load ~1.7): not taken.
_SLOTS = 16
_SAMPLES = 17  # points sampled in a cluster whose branch functions show no sign change
_ISO_FIRST_PASS = 8  # isolation steps per round of the lane schedule (`_schedule.run_lanes`)
_ISO_BLOCK = 8192  # pairs per block of a round (stepped as 8160: _schedule.block_size)
_ISO_TAIL = 2048  # lanes per tail block of a round (`run_lanes`'s `tail`; 2016)
_POLISH_PASS = 4  # Newton-bisection steps per round of the polishing lanes
_POLISH_BLOCK = 8192  # lanes per block of a round (8160 likewise)
_POLISH_TAIL = 2048  # lanes per tail block of a round
_SAMPLE_BLOCK = 1024  # lanes per block of the sampled cluster fallback (rare)


def _absorb(dtype) -> int:
    """The isolation's `absorb` span (`_roots.isolation_step`), in intervals of the depth limit.

    A ray in (or nearly in) a normal plane of the curve makes every root of G a near-double
    one, which roundoff splits into a cluster, two simple brackets and another cluster: four
    slots per root, so the walk ran out of its (then ten) slots (measured on 16384 rays
    straight down onto the planar loop of tests/test_certified.py: `max_iterations` on 3661
    in float64, 3874 in float32). Merging touching brackets into one cluster up to 64
    intervals of the depth limit (2**-18 of t) in float64 left 41 (every ray hits; 14 more
    than before, each at the float64 answer's s to 3e-14; 585 with 16 slots and no merging,
    0 with both), and no hit, s, t or normal of the six families (16384 pairs each) moves.
    Float32's intervals are 2**-14 and its clusters there are hundreds of intervals wide, so
    merging helps it little; 64 intervals (4e-3 of t) moved one "bent" pair's hit by 0.11
    and cost "near_miss" two hits, so float32 merges up to 4 (with ten slots 3636 rays of
    the loop at `max_iterations`; on the families the same hits, s moved by at most 1e-6 on
    16 pairs). `_SLOTS` does the rest.
    """
    return 64 if _is_double(dtype) else 4


def _is_double(dtype) -> bool:
    return jnp.finfo(dtype).eps < 1e-10


def _safe_sqrt_pos(a):
    """sqrt(max(a, 0)) with a finite derivative everywhere (0 where a <= 0)."""
    pos = a > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, a, 1)), 0)


def _g_bernstein(ps, rs):
    """Bernstein coefficients on [0, 1] of G and of a bound on the size of its terms.

    **Arguments:**

    - `ps`: `(4, 3)` scaled ray-frame control points.
    - `rs`: `(4,)` scaled radius coefficients.

    **Returns:** `(g, mag)`, both `(11,)`; `mag` has nonnegative coefficients and bounds
    $z'^2 (x^2 + y^2 + r^2) + (|x x'| + |y y'|)^2$, the scale of the roundoff in `g`.
    """
    x, y, zc = ps[:, 0], ps[:, 1], ps[:, 2]
    xp, yp, zp = bz.bern_deriv(x), bz.bern_deriv(y), bz.bern_deriv(zc)
    rho2_r2 = bz.bern_mul(x, x) + bz.bern_mul(y, y) - bz.bern_mul(rs, rs)  # degree 6
    zp2 = bz.bern_mul(zp, zp)  # degree 4
    q = bz.bern_mul(x, xp) + bz.bern_mul(y, yp)  # degree 5
    g = bz.bern_mul(zp2, rho2_r2) + bz.bern_mul(q, q)  # degree 10
    ax, ay, ar = jnp.abs(x), jnp.abs(y), jnp.abs(rs)
    azp = jnp.abs(zp)
    aq = bz.bern_mul(ax, jnp.abs(xp)) + bz.bern_mul(ay, jnp.abs(yp))
    mag = bz.bern_mul(
        bz.bern_mul(azp, azp), bz.bern_mul(ax, ax) + bz.bern_mul(ay, ay) + bz.bern_mul(ar, ar)
    ) + bz.bern_mul(aq, aq)
    return g, mag


class _Local(eqx.Module):
    """The curve at one parameter `t`, in the scaled ray frame (`_local`)."""

    x: jax.Array  # centre line x, y
    y: jax.Array
    xp: jax.Array  # its derivative c' = (xp, yp, zp)
    yp: jax.Array
    zp: jax.Array
    r: jax.Array  # radius
    q: jax.Array  # x x' + y y'
    h2: jax.Array  # h^2 = r^2 - (x^2 + y^2)
    cp_norm: jax.Array  # |c'|


def _local(ps, rs, t) -> _Local:
    """Quantities at curve parameter `t` in the scaled ray frame, from the curve itself."""
    c = bz.cubic_eval(ps, t)
    cp = bz.cubic_deriv(ps, t)
    r = bz.cubic_eval(rs, t)
    x, y = c[0], c[1]
    xp, yp, zp = cp[0], cp[1], cp[2]
    q = x * xp + y * yp
    h2 = r * r - (x * x + y * y)
    return _Local(x=x, y=y, xp=xp, yp=yp, zp=zp, r=r, q=q, h2=h2, cp_norm=jnp.sqrt(jnp.sum(cp * cp)))


def _lane_value(ps, rs, t, mode):
    """mode 0: G(t); mode 1: F_front = q + z' h; mode 2: F_back = q - z' h."""
    v = _local(ps, rs, t)
    zh = v.zp * _safe_sqrt_pos(v.h2)
    g = v.q * v.q - v.zp * v.zp * v.h2
    return jnp.where(mode == 0, g, jnp.where(mode == 1, v.q + zh, v.q - zh))


def _candidate(pair: _Pair, band_units, t, sg, k1, certified):
    """The crossing of one branch at a polished root `t` (sg = +1 front, -1 back): its ray
    parameter (world units, inf where invalid) and whether it lies on the tube and its
    branch (see the module docstring for the error estimates)."""
    ps, rs, z_rf, scale, dlen, coord = pair.ps, pair.rs, pair.z_rf, pair.scale, pair.dlen, pair.coord
    dtype = ps.dtype
    eps = jnp.asarray(jnp.finfo(dtype).eps, dtype)
    band = jnp.asarray(band_units, dtype) * eps
    v = _local(ps, rs, t)
    h = _safe_sqrt_pos(v.h2)
    sgf = sg.astype(dtype)
    f_this = v.q + sgf * v.zp * h
    f_other = v.q - sgf * v.zp * h
    rho2 = v.x * v.x + v.y * v.y
    rho = jnp.sqrt(rho2)
    # x, y, z' carry an absolute error ~ eps * coord (the rotation into the ray
    # frame), however small they are themselves
    size2 = v.r * v.r + rho2 + coord * (rho + v.r)  # scale of h^2
    size_f = (  # scale of F = q -+ z' h
        jnp.abs(v.x * v.xp) + jnp.abs(v.y * v.yp)
        + jnp.abs(v.zp) * (jnp.abs(v.r) + rho)
        + coord * v.cp_norm * (1 + v.r + rho)
    )
    tol2 = 4 * eps * size2  # on the tube: tight, the silhouette is located to this
    tol_f = band * size_f  # branch tests: generous
    on_tube = -v.h2 <= tol2
    branch_ok = jnp.where(
        k1,
        jnp.abs(f_this) <= jnp.abs(f_other) + tol_f,
        certified | (jnp.abs(f_this) <= tol_f),
    )
    # error estimates of the two forms of u: q / z' and -+sqrt(h^2), where h^2 is
    # known to tol2 (sqrt(h^2 + e) - h <= min(e / h, sqrt(e)))
    # the division also passes on the error of t, amplified by (q' z' - q z'') / z'^2;
    # weighting it 16x (measured on random cases: float64 max error 8e-16 instead
    # of 1.3e-15, float32 6e-7 instead of 1.1e-6) accounts for that
    err_div = 64 * eps * size_f / jnp.abs(v.zp)
    err_sqrt = jnp.minimum(tol2 / jnp.where(h > 0, h, 1), jnp.sqrt(tol2))
    err_sqrt = jnp.where(h > 0, err_sqrt, jnp.sqrt(tol2))
    use_div = err_div < err_sqrt
    u = jnp.where(
        use_div, v.q / jnp.where(v.zp == 0, 1, v.zp), -sgf * h
    )
    s_world = (bz.cubic_eval(z_rf, t) + scale * u) / dlen
    ok = on_tube & branch_ok & jnp.isfinite(s_world)
    return jnp.where(ok, s_world, jnp.inf), ok



def _caps(pair: _Pair, cull: bool):
    """The two flat end caps (`_frame.flat_cap` in the scaled frame): `(s, ok)` each `(2,)`,
    s in world units."""
    ps, rs = pair.ps, pair.rs
    out_s, out_ok = [], []
    for end in (0, 1):
        cp = 3 * (ps[3] - ps[2]) if end else 3 * (ps[1] - ps[0])
        # cap normal -c'(0) / +c'(1); u = depth - c_z (scaled frame)
        ok, u = flat_cap(ps[3 * end], cp, rs[3 * end], outward=1 if end else -1, cull=cull)
        s_world = (pair.z_rf[3 * end] + pair.scale * u) / pair.dlen
        ok = ok & jnp.isfinite(s_world)
        out_s.append(jnp.where(ok, s_world, jnp.inf))
        out_ok.append(ok)
    return jnp.stack(out_s), jnp.stack(out_ok)


def _facing_side(pts, rad, o_, d_, t, s):
    """The world-frame swept-circle normal at the crossing faces the ray."""
    x = o_ + s * d_
    n = geo.swept_normal(pts, rad, t, x)
    return jnp.sum(n * d_) < 0


class _Pair(eqx.Module):
    """One pair prepared for the exact solve (scaled ray frame; batch axis last in
    `batch_kernel`)."""

    ps: jax.Array  # (4, 3) ray-frame control points / scale
    rs: jax.Array  # (4,) radii / scale
    z_rf: jax.Array  # (4,) unscaled ray-frame z, for s = z + scale * u
    scale: jax.Array  # max |x|, |y| of the control points + max r
    dlen: jax.Array  # |d|
    coord: jax.Array  # size of the unscaled coordinates, in units of scale (>= 1)
    g: jax.Array  # (11,) Bernstein coefficients of G
    tol: jax.Array  # absolute roundoff band of g
    rel_tol: jax.Array  # the same relative to max |g|
    culled: jax.Array  # the ray misses the padded ray-space box


class Candidates(eqx.Module):
    """Every candidate crossing of one pair (`Exact.candidates`): two per isolation slot
    (front, back; slot-major), then the two end caps when `endcaps`."""

    accept: jax.Array  # on the surface, on its branch, in (tmin, tmax), facing (if culling)
    brackets: tuple  # the isolation's output (lo, hi, kind), `(K,)` each
    kind: jax.Array  # SIDE, CAP0 or CAP1 (`_geometry`)
    polish_steps: jax.Array  # Newton-bisection steps of the brackets' polishing
    s: jax.Array  # ray parameter, world units (inf where not `accept`)
    t: jax.Array  # curve parameter
    iterations: jax.Array | None = None  # isolation + polishing steps (+ 1 for a box cull)
    complete: jax.Array | None = None  # the isolation finished within max_steps


@register("exact")
class Exact(AbstractMethod):
    """Exact intersection with the swept-circle tube (the oracle for the other methods).

    All real roots in [0, 1] of the degree-10 polynomial $G(t) = z'^2 (x^2 + y^2 - r^2) +
    (x x' + y y')^2$ (ray-centric frame) are isolated by Descartes' rule with de Casteljau
    bisection and polished by Newton-bisection; see the module docstring for the branch
    choice and the double roots of rays lying in a normal plane.

    **Arguments:**

    - `endcaps`: add flat disks at $t = 0$ and $t = 1$.
    - `cull_backfaces`: report only crossings whose outward normal faces the ray (default);
      False reports the first crossing of either facing.
    - `max_depth`: static bisection depth of the isolation; undecided intervals narrower
      than `2**-max_depth` become clusters. Default (chosen from the input dtype at trace
      time) 24 for float64, 14 for float32.
    - `max_steps`: static cap on the intervals the isolation examines (default
      `16 * max_depth + 64`); reaching it gives `RESULTS.max_iterations` (the best hit found
      is still reported).
    - `polish_iters`: static cap on Newton-bisection steps per root (default 64 for
      float64, 40 for float32).
    - `band`: roundoff band, in units of eps times the size of the terms of G, within which
      a coefficient counts as possibly zero.

    Culling: a pair whose ray misses the ray-space box of the control points padded by the
    max radius (`_frame.box_misses`) is decided before the isolation (it counts 1
    iteration). Batches run the staged schedule of `batch_kernel` (the cost follows each
    pair's own isolation and polishing work); `kernel` is that schedule on a batch of one.
    `solve_piece` is the per-piece entry point for methods that compose with the exact
    solve (ray-frame control points in, nearest front-facing `(t, depth)` out), and
    `candidates` lists every crossing of one pair.

    ```bibtex
    @inproceedings{reshetov2017budan,
      author = {Reshetov, Alexander},
      title = {Exploiting Budan-Fourier and Vincent's Theorems for Ray Tracing 3D Bezier
               Curves},
      booktitle = {Proceedings of High Performance Graphics},
      year = {2017},
      doi = {10.1145/3105762.3105783}
    }
    ```
    """

    wide_vectors = True  # answers bit-identical with pj.compiler_options() (AbstractMethod)

    endcaps: bool = eqx.field(default=False, static=True)
    cull_backfaces: bool = eqx.field(default=True, static=True)
    max_depth: int | None = eqx.field(default=None, static=True)
    max_steps: int | None = eqx.field(default=None, static=True)
    polish_iters: int | None = eqx.field(default=None, static=True)
    band: float = eqx.field(default=64.0, static=True)

    def _settings(self, dtype):
        double = _is_double(dtype)
        depth = self.max_depth if self.max_depth is not None else (24 if double else 14)
        steps = self.max_steps if self.max_steps is not None else 16 * depth + 64
        iters = self.polish_iters if self.polish_iters is not None else (64 if double else 40)
        return int(depth), int(steps), int(iters)

    def __check_init__(self):
        if self.max_depth is not None and not (
            isinstance(self.max_depth, int) and 1 <= self.max_depth <= 30
        ):
            raise ValueError(f"Exact: max_depth must be None or an int in [1, 30], got {self.max_depth!r}")

    def kernel(self, o, d, tmin, tmax, points, radii) -> Hit:
        """Intersect one ray with one curve.

        **Arguments:**

        - `o`, `d`: `(3,)` ray origin and direction (any nonzero length).
        - `tmin`, `tmax`: `()` the ray interval, in units of `|d|`.
        - `points`: `(4, 3)` control points; `radii`: `(4,)` radius coefficients.

        **Returns:** a `Hit` (see `_geometry.make_hit`) with kind SIDE, CAP0 or CAP1.

        This is `batch_kernel` on a batch of two copies of the pair, so one pair and a batch
        give the same answer bit for bit: XLA CPU compiles a one-lane batch to scalar code
        whose last-bit rounding differs from the vector code of larger batches, and the
        polishing's step count is sensitive to it (measured: 34 vs 69 steps on one pair of
        tests/test_exact.py); two lanes take the vector path (measured equal to 256).
        """
        pad = lambda x: jnp.stack([x, x], axis=-1)
        args = jax.tree_util.tree_map(pad, (o, d, tmin, tmax, points, radii))
        h = self.batch_kernel(*args)
        return jax.tree_util.tree_map(lambda x: x[..., 0], h)

    # -- one pair, in three stages: prepare, isolate, candidates --------------------------------

    def _prepare(self, o, d, tmin, tmax, points, radii) -> _Pair:
        """The pair in the scaled ray frame, G in Bernstein form, its roundoff band, culling."""
        dtype = points.dtype
        eps = jnp.asarray(jnp.finfo(dtype).eps, dtype)
        band = jnp.asarray(self.band, dtype) * eps
        fr = ray_frame(o, d, tmin, tmax, points, radii)
        p_rf, rad, dlen = fr.points, fr.radii, fr.dlen  # (4, 3), unit ray along +z
        scale = jnp.max(jnp.abs(p_rf[:, :2])) + fr.rmax
        scale = jnp.where(scale > 0, scale, 1)
        inv = 1 / scale
        ps = p_rf * inv
        rs = rad * inv
        # size of the coordinates behind the scaled ones: their roundoff is ~ eps * coord
        coord = jnp.maximum(jnp.max(jnp.abs(p_rf)) * inv, 1)
        g, mag = _g_bernstein(ps, rs)
        gmax = jnp.max(jnp.abs(g))
        tol = band * coord * jnp.max(mag)
        rel_tol = tol / jnp.where(gmax > 0, gmax, 1)
        return _Pair(
            ps=ps, rs=rs, z_rf=p_rf[:, 2], scale=scale, dlen=dlen, coord=coord, g=g,
            tol=rel_tol * gmax, rel_tol=rel_tol, culled=box_misses(fr),
        )

    def _isolate(self, pair: _Pair):
        depth, max_steps, _ = self._settings(pair.g.dtype)
        return _roots.isolate_roots(
            pair.g, max_roots=_SLOTS, max_depth=depth, max_steps=max_steps,
            rel_tol=pair.rel_tol, skip=pair.culled, absorb=_absorb(pair.g.dtype),
        )

    def batch_kernel(self, o, d, tmin, tmax, points, radii) -> Hit:
        """The batch (batch axis last) in stages whose cost follows each pair's own work.

        1. Every pair is prepared (frame, G, its band, the box cull) with no loop.
        2. Isolation: `_roots.isolation_step` in the lane schedule of `_schedule.run_lanes`
           (rounds of `_ISO_FIRST_PASS` steps on the pairs still running, gathered into
           blocks of `_ISO_BLOCK`).
        3. Polishing: every bracket becomes polishing lanes (`_solve_lanes`): a simple one
           (kind 1) one lane, a cluster (kind 2, rare: a ray in a normal plane) two, front
           and back. The lanes of all pairs are gathered into one flat batch (in rounds of
           at most B lanes), stepped by Newton-bisection in the lane schedule of `run_lanes`,
           and tested there; the first minimal candidate per pair wins.
        `candidates` runs the same lanes on one pair, so the answers are the same (same
        brackets, same polish, same tests) up to the last-bit rounding of the compiled
        program (XLA CPU contracts a * b + c into a fused multiply-add where its fusions
        allow, so the rounding follows the program's fusion).

        One traced polishing loop and one candidate test serve both kinds of bracket (they
        were two: the simple brackets' flat batch, and the clusters' pairs through the
        per-pair path with its own loop, samples and candidates); the polishing steps only
        its running lanes (it was one while loop over the round, as long as its slowest
        lane), and a Newton step below `xtol` at an end of the bracket ends it
        (`_roots._newton_bisect_body`'s `stall_stop`: 20.6 -> 6.4 steps per root, float64).
        Measured against that kernel (2-core CPU, load ~5, ratios only): the 64-pair float64
        program 30738 -> ~19800 optimized HLO lines; 65536 "general" pairs
        (experiments/bench_methods.py) float64 2.6e4 -> 4.7e4 pairs/s (0.057x -> 0.11x
        phantom's pairs/s in the same runs), float32 2.1e4 -> 3.8e4; hit flags identical on
        the six families, s within 3 ulp.

        Since then the isolation walk carries each decision to the next step
        (`_roots.isolation_step`: the restriction computed once per step, not once per state
        field) and the polishing lanes are gathered once (`_schedule.over_live_blocks`):
        2^18 float32 "general" pairs 1.17e5 -> 3.05e5 pairs/s, 65536 float64 1.34e5 ->
        2.00e5 (alternating in one process, 2-core CPU, load ~1.7).

        Before that (the kernel before the staged schedule: vmap of the per-pair path with a
        coefficient stack), same process, alternating, 2-core CPU at load ~13 (ratios only),
        16384 pairs of the "general" family: float64 996 -> 16 560 pairs/s (16.6x), float32
        1056 -> 6601 pairs/s (6.3x); hit flags identical, max |ds|/s 1.3e-14 (float64).
        """
        dtype = points.dtype
        n = o.shape[-1]
        depth, max_steps, polish_iters = self._settings(dtype)
        o_, d_, pts, rad, tmin_, tmax_ = jax.lax.stop_gradient((o, d, points, radii, tmin, tmax))

        # 1. prepare
        pair = vm(self._prepare)(o, d, tmin, tmax, points, radii)

        # 2. isolate
        # (the walk is lane-generic: stepped on the batch-minor arrays directly, no vmap)
        st = _roots.isolation_start(pair.g, pair.tol, _SLOTS, pair.culled)
        step = lambda s_, ctx: _roots.isolation_step(
            s_, ctx[0], ctx[1], max_depth=depth, max_steps=max_steps, absorb=_absorb(pair.g.dtype)
        )
        running = lambda s_: _roots.isolation_running(s_, max_steps)
        st = run_lanes(
            step, running, st, (pair.g, pair.tol), first_pass=min(_ISO_FIRST_PASS, max_steps),
            block=_ISO_BLOCK, tail=_ISO_TAIL,
        )
        lo, hi, kind = _roots.isolation_brackets(st)  # (K, B)

        # 3. every bracket's polishing lanes (simple: one; cluster: front and back), flat:
        #    lane index = (branch * nk + slot) * n + pair; the live lanes gathered into
        #    rounds of (about) n lanes (`_schedule.over_live_blocks`), each lane's slot, pair
        #    and branch recomputed from its index (no per-lane index arrays of 2 nk n)
        nk = lo.shape[0]
        nl = 2 * nk * n
        lo_f, hi_f, kind_f = lo.reshape(-1), hi.reshape(-1), kind.reshape(-1)  # slot * n + pair
        live_lane = jnp.concatenate([kind_f > 0, kind_f == 2])
        inf = jnp.asarray(jnp.inf, dtype)
        take = lambda x, i: jnp.take(x, i, axis=-1, mode="clip")

        def one_round(idx, carry):
            s_front, s_back, t_lane, psteps = carry
            live = idx < nl
            flat = idx % (nk * n)
            pi, bi = flat % n, idx // (nk * n)
            sub = jax.tree_util.tree_map(lambda x: take(x, pi), (pair, o_, d_, pts, rad, tmin_, tmax_))
            kd = take(kind_f, flat)
            t, s2, k = self._solve_lanes(sub[0], take(lo_f, flat), take(hi_f, flat), kd, bi, live, *sub[1:])
            w = jnp.where(live, idx, nl)  # out of range: dropped
            s_front = s_front.at[w].set(s2[0], mode="drop")
            s_back = s_back.at[w].set(s2[1], mode="drop")  # (a simple lane's back branch)
            t_lane = t_lane.at[w].set(t, mode="drop")
            psteps = psteps.at[jnp.where(live, pi, n)].add(k, mode="drop")
            return s_front, s_back, t_lane, psteps

        carry0 = (jnp.full((nl,), inf), jnp.full((nl,), inf), jnp.zeros((nl,), dtype),
                  jnp.zeros((n,), jnp.int32))
        s_front, s_back, t_lane, psteps = over_live_blocks(live_lane, n, carry0, one_round)
        # per slot: a simple bracket's lane (branch 0) holds both branches; a cluster's
        # branch-0 lane its front, its branch-1 lane its back
        simple_f = kind_f == 1
        s_slot = jnp.stack([s_front[: nk * n], jnp.where(simple_f, s_back[: nk * n], s_front[nk * n:])])
        t_slot = jnp.stack([t_lane[: nk * n], jnp.where(simple_f, t_lane[: nk * n], t_lane[nk * n:])])
        s_slot, t_slot = s_slot.reshape(2, nk, n), t_slot.reshape(2, nk, n)
        # the first minimal candidate in the per-pair order (slot, then front before back)
        key = jnp.transpose(s_slot, (1, 0, 2)).reshape(2 * nk, n)
        best_ord = jnp.argmin(key, axis=0)
        best_s = jnp.take_along_axis(key, best_ord[None], axis=0)[0]
        found = jnp.isfinite(best_s)
        t_key = jnp.transpose(t_slot, (1, 0, 2)).reshape(2 * nk, n)
        best_t = jnp.take_along_axis(t_key, best_ord[None], axis=0)[0]
        best_kind = jnp.full((n,), geo.SIDE, jnp.int32)

        # end caps (after the side candidates in the per-pair order: ties go to the side)
        if self.endcaps:
            caps_s, caps_ok = vm(lambda pr: _caps(pr, self.cull_backfaces))(pair)
            for end, kcap in ((0, geo.CAP0), (1, geo.CAP1)):
                cs = caps_s[end]
                acc = caps_ok[end] & (cs > tmin_) & (cs < tmax_)
                better = acc & (cs < best_s)
                found = found | acc
                best_s = jnp.where(better, cs, best_s)
                best_t = jnp.where(better, jnp.asarray(float(end), dtype), best_t)
                best_kind = jnp.where(better, kcap, best_kind)

        # a pair culled by its box costs 1 (the box test), as in CPA
        iterations = st.steps + psteps + pair.culled.astype(jnp.int32)
        result = jnp.where(st.done, RESULTS.successful, RESULTS.max_iterations)
        return vm(
            lambda hit, t, s_, kd, o1, d1, p1, r1, it, res: geo.make_hit(
                hit=hit, t=t, s=jnp.where(hit, s_, 0), kind=kd, o=o1, d=d1, points=p1, radii=r1,
                iterations=it, result=res, piece=0,
            )
        )(found, best_t, best_s, best_kind, o, d, points, radii, iterations, result)

    def candidates(self, o, d, tmin, tmax, points, radii) -> Candidates:
        """Every candidate crossing of one pair, before the first one is chosen (for tests,
        diagnostics and `solve_piece`; `kernel` is the method).

        **Returns:** a `Candidates`: `t`, `s` (world units, inf where not accepted), `kind`,
        `accept` (on the surface, on its branch, in (tmin, tmax) and facing), one entry per
        candidate (2 per isolated bracket, then the caps); and the scalars
        `iterations`, `complete`, plus the isolation output `brackets = (lo, hi, kind)`.
        """
        o_, d_, pts, rad, tmin, tmax = jax.lax.stop_gradient((o, d, points, radii, tmin, tmax))
        pair = self._prepare(o, d, tmin, tmax, points, radii)
        lo, hi, kind, _, iso_steps, complete = self._isolate(pair)
        c = self._from_brackets(pair, lo, hi, kind, o_, d_, pts, rad, tmin, tmax)
        return dataclasses.replace(
            c, iterations=iso_steps + c.polish_steps + pair.culled.astype(jnp.int32),
            complete=complete,
        )

    def solve_piece(self, q, rr, zmin, zmax):
        """The exact solve of one piece given in the ray-centric frame (the ray is the +z axis
        from 0, unit speed): for methods that compose with exact per piece (the certified
        phantom).

        **Arguments:** `q` `(4, 3)` control points in the ray frame, `rr` `(4,)` radius
        coefficients, the depth interval `(zmin, zmax)`.

        **Returns:** `(found, t, depth, iterations, complete)`: the nearest front-facing
        crossing with zmin < depth < zmax (end caps included when `endcaps`), its curve
        parameter on the piece, and the work done. Facing is decided in the ray frame.
        """
        dtype = q.dtype
        zero3 = jnp.zeros(3, dtype)
        ez = jnp.asarray([0.0, 0.0, 1.0], dtype)
        c = self.candidates(zero3, ez, zmin, zmax, q, rr)
        key = jnp.where(c.accept, c.s, jnp.inf)
        best = jnp.argmin(key)
        return jnp.any(c.accept), c.t[best], key[best], c.iterations, c.complete

    def _from_brackets(self, pair: _Pair, lo, hi, kind, o_, d_, pts, rad, tmin, tmax) -> Candidates:
        """The candidates of one pair from its isolated brackets (`candidates`): the lanes of
        `_solve_lanes` on the pair's (slot, branch) grid."""
        dtype = pair.g.dtype
        nk = lo.shape[0]
        lane = lambda x: jnp.stack([x, x], axis=-1).reshape(x.shape[:-1] + (2 * nk,))
        # lanes slot-major, (front, back) within a slot; the pair's data on every lane
        bcast = lambda x: jnp.broadcast_to(x[..., None], x.shape + (2 * nk,))
        lanes_lo, lanes_hi, lanes_kind = lane(lo), lane(hi), lane(kind)
        branch = jnp.tile(jnp.arange(2, dtype=jnp.int32), nk)
        live = (lanes_kind == 2) | ((lanes_kind == 1) & (branch == 0))
        sub = jax.tree_util.tree_map(bcast, (pair, o_, d_, pts, rad, tmin, tmax))
        t, s2, k = self._solve_lanes(sub[0], lanes_lo, lanes_hi, lanes_kind, branch, live, *sub[1:])
        # a simple slot's front lane holds both of its candidates
        simple = (lanes_kind == 1).reshape(nk, 2)
        t2, s2 = t.reshape(nk, 2), s2.reshape(2, nk, 2)
        t_all = jnp.where(simple, t2[:, :1], t2).reshape(-1)
        s_all = jnp.where(simple, jnp.stack([s2[0, :, 0], s2[1, :, 0]], -1), s2[0]).reshape(-1)
        accept = jnp.isfinite(s_all)
        kind_all = jnp.full(t_all.shape, geo.SIDE, jnp.int32)
        if self.endcaps:
            caps_s, caps_ok = _caps(pair, self.cull_backfaces)
            caps_acc = caps_ok & (caps_s > tmin) & (caps_s < tmax)
            t_all = jnp.concatenate([t_all, jnp.asarray([0.0, 1.0], dtype)])
            s_all = jnp.concatenate([s_all, jnp.where(caps_acc, caps_s, jnp.inf)])
            accept = jnp.concatenate([accept, caps_acc])
            kind_all = jnp.concatenate([kind_all, jnp.asarray([geo.CAP0, geo.CAP1], jnp.int32)])
        return Candidates(
            accept=accept, brackets=(lo, hi, kind), kind=kind_all, polish_steps=jnp.sum(k),
            s=s_all, t=t_all,
        )

    def _solve_lanes(self, pair: _Pair, lo, hi, kind, branch, live, o_, d_, pts, rad, tmin, tmax):
        """Polish and test polishing lanes (lane axis last; `pair` and the world-frame data
        gathered to each lane): a simple bracket (kind 1) is one lane, which polishes G and
        yields both branches' candidates; a cluster (kind 2) is two lanes, `branch` 0 front
        and 1 back (module docstring). `live` marks real lanes (others do no work).

        Newton-bisection steps all lanes in the lane schedule of `_schedule.run_lanes`
        (rounds of `_POLISH_PASS` steps on the lanes still running, blocks of
        `_POLISH_BLOCK`); the sampled fallback of a cluster lane without a sign change runs on
        those lanes only (`_schedule.map_live`).

        **Returns:** `(t, s, steps)`: the lane's root, `s` `(2, L)` the world-frame ray
        parameter of its accepted candidates (inf where none; row 0 the lane's own branch,
        front for a simple lane, row 1 a simple lane's back branch) and its polishing steps
        (0 where it does not solve).
        """
        dtype = lo.dtype
        eps = jnp.asarray(jnp.finfo(dtype).eps, dtype)
        depth, _, polish_iters = self._settings(dtype)
        leaf = jnp.ldexp(jnp.ones((), dtype), -depth)
        xtol = 2 * eps

        ln = vm(lambda ps, rs, a, b, kd, br: _lane_bracket(ps, rs, a, b, kd, br, leaf))(
            pair.ps, pair.rs, lo, hi, kind, branch
        )
        solve = ln.solve & live
        state = vm(lambda a, b, fa, fb, dn: _roots.newton_start(a, b, fa, fb, done=dn))(
            ln.lo, ln.hi, ln.f_lo, ln.f_hi, ~solve
        )

        def step(st, x):
            ps, rs, mode = x
            val = lambda t: _lane_value(ps, rs, t, mode)
            fd = lambda t: jax.jvp(val, (t,), (jnp.ones_like(t),))
            return _roots.newton_step(fd, st, xtol, stall_stop=True)

        state = run_lanes(
            vm(step), vm(lambda st: _roots.newton_running(st, polish_iters)), state,
            (pair.ps, pair.rs, ln.mode), first_pass=_POLISH_PASS, block=_POLISH_BLOCK,
            tail=_POLISH_TAIL,
        )
        t_sol, steps = state[2], state[4]
        sample = live & (kind == 2) & ~solve
        t_best = map_live(
            vm(_lane_samples), sample, (pair.ps, pair.rs, ln.wlo, ln.whi, ln.mode), 0.0,
            block=_SAMPLE_BLOCK,
        )
        t = jnp.clip(jnp.where(solve, t_sol, t_best), 0, 1)

        simple = kind == 1
        cull = self.cull_backfaces

        def hits(pr: _Pair, t, simple, br, certified, o1, d1, p1, r1, lo1, hi1):
            # the lane's own branch (front for a simple lane) and a simple lane's back branch
            def one(sg):
                s_c, ok = _candidate(pr, self.band, t, sg, simple, certified)
                s_fin = jnp.where(ok, s_c, 0)
                acc = ok & (s_fin > lo1) & (s_fin < hi1)
                if cull:
                    acc = acc & _facing_side(p1, r1, o1, d1, t, s_fin)
                return jnp.where(acc, s_c, jnp.inf)

            return jnp.stack([one(jnp.where(simple | (br == 0), 1, -1)), one(jnp.int32(-1))])

        s2 = vm(hits)(pair, t, simple, branch, solve, o_, d_, pts, rad, tmin, tmax)
        s2 = jnp.where(live & (kind > 0), s2, jnp.inf)
        return t, s2, jnp.where(solve, steps, 0)


def _lane_bracket(ps, rs, lo, hi, kind, branch, leaf) -> "_LaneBracket":
    """The polishing lane of one bracket and branch (module docstring): kind 1 polishes G
    on `[lo, hi]`; kind 2 polishes its branch's factor on the bracket widened by its width
    (at least `leaf`) when the factor changes sign there."""
    widen = jnp.maximum(hi - lo, leaf)
    wlo = jnp.clip(lo - widen, 0, 1)
    whi = jnp.clip(hi + widen, 0, 1)
    is1 = kind == 1
    mode = jnp.where(is1, 0, jnp.where(branch == 0, 1, 2)).astype(jnp.int32)
    a = jnp.where(is1, lo, wlo)
    b = jnp.where(is1, hi, whi)
    f_lo = _lane_value(ps, rs, a, mode)
    f_hi = _lane_value(ps, rs, b, mode)
    sign_change = (f_lo <= 0) != (f_hi <= 0)
    solve = (is1 & (branch == 0)) | ((kind == 2) & sign_change)
    return _LaneBracket(lo=a, hi=b, wlo=wlo, whi=whi, mode=mode, f_lo=f_lo, f_hi=f_hi, solve=solve)


class _LaneBracket(eqx.Module):
    lo: jax.Array  # the bracket polished
    hi: jax.Array
    wlo: jax.Array  # a cluster's widened bracket (sampled when its factor shows no sign change)
    whi: jax.Array
    mode: jax.Array  # `_lane_value` mode: 0 G, 1 F_front, 2 F_back
    f_lo: jax.Array  # the mode's value at lo, hi
    f_hi: jax.Array
    solve: jax.Array  # polished by Newton-bisection


def _lane_samples(ps, rs, wlo, whi, mode):
    """The sampled point of least |F| of a cluster lane whose factor shows no sign change."""
    frac = jnp.linspace(0, 1, _SAMPLES, dtype=wlo.dtype)
    t_samp = wlo + (whi - wlo) * frac
    f = jax.vmap(lambda t: _lane_value(ps, rs, t, mode))(t_samp)
    return t_samp[jnp.argmin(jnp.abs(f))]

"""Certified phantom: the phantom iteration, run only where a root certificate allows a root,
and backed by an exact solve wherever the iteration fails, so no root is ever hidden.

`CertifiedPhantom` is a method of its own (registered as "certified"); the contract's
spelling `pj.Phantom(certified=True)` builds it from the Phantom's settings
(`CertifiedPhantom.from_phantom`). It composes the two other kernels through their per-piece
interfaces: `Phantom.piece_start / piece_step / piece_result` for the iteration on a piece,
`Exact.batch_kernel` for the exact solve of a piece (one lane per piece). `splits` does not
apply: the certificate's 8 pieces are the pieces.

Why plain phantom can hide a root
---------------------------------
Reshetov and Luebke (HPG 2018, Sec. 5, "impossible curves") name the failure: on a curve that
wraps around too much, the phantom values near t = 0 and t = 1 steer both starts out of
[0, 1] before they reach the real root in the middle. Pre-splitting into 8 pieces cures most
of it, but nothing *certifies* that a skipped or failed piece held no hit.

The certificate
---------------
The ray meets the swept circle exactly at the real roots of the degree-10 polynomial

    G(t) = z'^2 (x^2 + y^2 - r^2) + (x x' + y y')^2        (ray-centric frame)

(`_exact.py`, module docstring). Each pair is cut into `_PIECES` = 8 equal pieces (the
de Casteljau control points of `Phantom.pair_pieces`). Cheap tests on those control points
come first: a piece whose depth range (control depths padded by the largest radius) misses
the ray interval, or whose tube the ray line passes farther than a roundoff margin from
(the xy hull of its control points farther than its largest radius plus the margin:
`_phantom.hull_apart`, with `hull` nonzero, the default; with `hull=0` a separating line,
`_apart`, the refinement's test below, which is weaker), holds no hit: there
x^2 + y^2 > r^2, so G > 0. Only on the other pieces (1.14 of 8 per pair on "general"
float32 pairs; 1.35 with the separating line) are G's Bernstein coefficients
formed, from the piece's own control points (`piece_certificate`, `_exact._g_bernstein`,
times 64 = 8^2, exact, to put the piece's parameter back into t). By the convex-hull
property of the Bernstein basis, a piece whose coefficients all lie strictly on one side of
zero, outside the roundoff band (64 eps times the size of G's terms: the smaller of the
whole curve's band, `_exact.Exact`'s, `_pair_band`, and the piece's own from bounds on its
own terms, `_piece_band`; see the refinement below for why both), holds no root of G and
hence no hit: it is skipped. Every
other piece ("live") may hold a hit. This is stronger than Descartes' V = 0 (which may
still allow a double root inside the band) and weaker than nothing: the G test never skips a
piece with a sign variation (`variations` is 0 on the pieces the cheap tests skipped). The
paper's own skip rule (dt(t1) < 0 and dt(t2) > 0) is *not* used: it is a heuristic.

The iteration, the refinement and the fallback
----------------------------------------------
1. Every live piece runs the phantom iteration of `Phantom.piece_start / piece_step` on
   its own de Casteljau control points (pieces of width 1/8 are nearly straight: the
   iteration converges in a few steps there), with the pieces outside the ray interval
   (their z range padded by the radius misses (tmin, tmax)) skipped as well.
2. A live piece that may still hold a hit - the iteration found nothing there, or it found
   one but the piece has three or more sign variations (room for a second front-facing
   root) - is "in doubt". Each piece in doubt is halved `_REFINE` = 2 more times
   (`refine_piece`: G's coefficients, the control points and the radii, on 4 sub-pieces of
   width 1/32) and dropped when every sub-piece is root-free, either by the certificate's
   own test (G's coefficients beyond the same band, or beyond the piece's own band,
   `_piece_band`, when that is the smaller) or because the ray is farther than a
   roundoff margin from the sub-piece's tube: a separating line in the ray frame's xy
   plane, min over the control points of u . p_xy minus the largest radius > margin, u the
   unit direction to the control points' mean. The margin is 64 eps times the size of the
   ray-frame coordinates (their roundoff is ~eps of that size; `Exact` accepts a crossing
   only within ~4 eps of it of the tube, so no crossing Exact could accept is dropped).
   With `cull_backfaces` (the default), a sub-piece is also dropped where every crossing
   on it faces away from the ray (`_faces_away`: q = x x' + y y' and z' of one strict sign
   put every root of G on the far branch of the circle, and a lower bound of
   (|c'|^2 - |c''| r) |q| above an upper bound of r |r'| z'^2 makes the normal of
   `_geometry.swept_normal` face away there; every bound allows for the coordinates'
   roundoff margin). This drops many exit roots, the V = 1 pieces next to a hit that the
   depth bound cannot separate from the entry: on 16384 "general" float32 pairs (16
   pieces then, refined to 1/128), 250 pairs lost exact solves (their iteration counts
   fell; hits, s, t and normals were bit for bit the same; time within the noise of a
   load-7 run, min 0.39 -> 0.34 s). (Checked against the sign changes of G sampled at
   2001 points and the swept normal there, on 4 x 40000 random tapered sub-pieces of
   widths 1/128 - 1/10: it held on 1351 sub-pieces with a root, never on one with a
   front-facing root.)
   The sub-pieces that may hold a root give the piece a sharper lower depth bound (min
   control depth minus max radius over them). Near misses (V = 2 from the hull's
   looseness, or coefficients inside the band) are the typical piece in doubt; on 16384
   "general" float32 pairs the refinement cuts the pieces the fallback solves from 3963 to
   1168 (the rest are mostly V = 1 pieces next to a hit: its exit root).
   The piece's own band: the curve's band follows the size of G's terms over the whole
   curve, and on a piece near the ray that is ~20x the size of the piece's own terms (the
   median over the live pieces of those pairs). The fallback's exact solve of a piece
   scales G to the piece and found 334 of the 360 V = 0 pieces it was given root-free at
   its first step. The refinement now tests each sub-piece against the smaller of the two
   bands (the piece's from bounds on its own terms, with the curve's coordinate size for
   the roundoff: `_piece_band`), and the fallback's pieces fell from 1168 to 647 of 16384
   "general" float32 pairs (V = 0: 360 -> 29, V = 1: 513 -> 405, V = 2: 271 -> 194), with
   the same answers bit for bit on 16384 pairs of each of the six families, float32 and
   float64 (float64's band is narrow enough already: nothing changed there). The
   certificate itself then took the same smaller band, so those pieces no longer run the
   iteration either (891 of 15048 live pieces on those pairs; same answers on the six
   families; the kernel 1.01-1.05x, `pj.intersect` on two host devices 1.00-1.01x).
3. A piece still in doubt whose lower depth bound is below the best phantom hit is solved
   exactly: every such (pair, piece) is one lane of `Exact.batch_kernel` (isolation by
   Descartes' rule, Newton-bisection polishing; Exact's own batch schedule) on the piece's
   world control points, gathered into blocks (`_schedule.map_live`), all in one pass; the
   nearest accepted crossing of each pair wins. (The earlier schedule solved one piece per
   pair and round, nearest first, with `Exact.candidates` under vmap: it saved a few
   solves but each round cost a whole block of the slowest lane's work.)

So every transversal hit is found either by a phantom iteration or by the exact solve of
its piece: the answer agrees with `Exact` up to the phantom tolerance (5e-5 in t).

`iterations` counts ray-cone evaluations of the live pieces, plus one per piece for the
certificate, plus the `iterations` of the exact fallbacks (isolation and polishing).
`phantom_steps` counts the phantom (det <= 0) steps; `piece` is the index of the piece (of
8, `_PIECES`) of the hit; `endpoint` is 0 / 1 for a phantom start and 2 for a fallback hit.

The batch schedule
------------------
Cost follows the work each pair needs, not the worst pair of the batch: pairs whose ray misses
the curve's enclosing cylinder or box (conservative bounds) are answered at once; G is
formed only on the pieces of the others that pass the cheap tests, gathered into blocks
(`_schedule.map_live`); the live pieces of the whole batch are gathered into one block (two
when there are more than 2 per pair) and run as lanes of `_schedule.run_lanes` (the plain
phantom schedule, which compacts the running pieces before each round; the earlier blocks
of `block // 4` pieces, each with its own rounds, stepped whole blocks of mostly finished
pieces), their start cones, first pass and result cones on slices of the block's live
pieces alone (`_schedule.map_prefix`); only the pieces in doubt whose depth bound is below
the best phantom hit are refined; only the pending pieces reach the exact solve. A pair
sees the same computation as alone, so the answers do not depend on the batch. The four
stages are methods (`certify_stage`, `iterate_stage`, `refine_stage`, `fallback_stage`) so
that experiments/bench_certified.py can time each.

Cost (`python experiments/bench_certified.py --n 65536 --no-exact --repeats 15`, float32
"general" pairs, two host devices, the two calls alternating in one process): 2.79x, 2.80x
and 2.91x plain phantom's cost on 2026-12-24 at 15:40-16:01 (certified 1.73-1.95e6 pairs/s;
float64 2.99x, 2.95x and 3.04x), after the iteration's start, first pass and result ran on the live pieces
alone, the certificate's blocks went to 2016 lanes and the refinement to the pieces that may
beat the phantom hit (each measured against the code before it, interleaved in one process:
`pj.intersect` float32 0.95x, float64 0.93x; docs/speed.md, "session 27"); 2.87x, 2.98x,
3.04x and 3.04x at 09:55-10:10 (certified 1.50-1.60e6
pairs/s; float64 3.30-3.33x), after the piece's own band (above) and the last lanes of each
lane loop in one block (`_schedule.run_lanes`'s `finish`); 3.33-3.51x at 07:40 (phantom
5.0-5.2e6 pairs/s, certified 1.47-1.51e6; float64 3.36x), after the eager kernels moved to
512-bit vectors and the chunk loop stopped copying between devices, which sped plain phantom up more than certified
(docs/speed.md, "session 24"); 3.28-3.64x at 06:00 (phantom 4.93e6, certified 1.5e6; float64
2.84x), after `pj.intersect` ran certified in
chunks of 16384 pairs per device (`_memory.preferred_chunk`: its temporaries are then reused
by malloc, not faulted in afresh on every call); 3.86-4.28x before that, and 6.38x that
morning, before the pieces were cut outside the vmap (`Phantom.batch_pieces`) and the
certificate ran in blocks of 2 `block` lanes (docs/speed.md). Before: on a quiet machine
(2026-12-21 14:05) phantom 1.71e6 pairs/s,
certified 2.5e5, 6.86x phantom's cost (5.7x at 09:36, load 1.6-1.7, certified 3.01e5; the
goal of 3x is not reached); stages frame + certificate 43%, phantom on the live pieces 31%,
refinement 15%, exact fallback + finish 11% (09:36: 45 / 34 / 10 / 11%); 60647 live
pieces (0.93 per pair), 4685 pending on 4458 pairs (V = 0: 1469, V = 1: 1990, V = 2: 1118).
The pieces were 16, refined 3 more times (to 1/128), until that day: 8 pieces, refined 2
more times (to 1/32), give the same counts of hit-flag disagreements with exact as 16 on
16384 pairs of each family and the hidden-root loop, float32 and float64 (0 on "general";
the loop's, 15 float32 and 14 float64, were misses of exact, whose isolation ran out of
bracket slots there: since exact's 16 slots and merged clusters, 0 on the loop in both
dtypes, |ds| <= 1e-6 float32, 2e-12 float64), |ds| within 1e-3 wherever both hit, and
ran 1.24-1.35x faster in float32 ("general", "hits", "bent", "parallel", alternating in one
process; 1.13x float64); the refinement to 1/32 compiles ~10 s faster
than to 1/128 and ran 1.01-1.11x faster (the exact solve of the pending pieces costs
little more). 4 pieces ran 1.06x faster again but let one "near_miss" pair's hit move by
more than 1e-3 (phantom's tolerance at an open end): not taken. The same command with 16
pieces: 7.0x at 08:43 (tail blocks), 7.2-7.6x at 06:01-07:01 (`_schedule.compact_indices`,
the one-output lane functions), 11.1x at 04:51, 8.1x at the release before (load 0.4-1.5,
phantom 1.16e6, certified 1.44e5), 12.7x the release before that. Earlier: `_bezier.bern_mul`
written out, the fallback's lanes built inside their blocks, `_faces_away` in the
refinement. Left: the certificate stage (the per-pair frame and the 8 pieces' control
points; `_pair_band`; G on the pieces that pass) and the phantom iteration on the live
pieces, whose one block of 2 P lanes is half padding that pays the endpoint cones of
`piece_start` and the cone of `piece_result` (tried: blocks of P live pieces with tail
blocks instead of one block of 2 P: 0.97x "general", 0.83x "hits"; again on 2026-12-24,
one block of P: within 2%; blocks of P / 4 fallback lanes, padding culled by an empty ray
interval: no gain measured at load 7).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

from . import _bezier as bz
from . import _geometry as geo
from ._base import AbstractMethod, register
from ._exact import Exact, _g_bernstein
from ._phantom import Phantom, _Piece, _split_pieces, hull_apart
from ._schedule import batch_minor as vm, map_live, run_lanes
from ._types import RESULTS

_LEVELS = 3
_PIECES = 2**_LEVELS  # static uniform split of [0, 1] for the certificate
_REFINE = 2  # further halvings of a piece the phantom iteration leaves in doubt (to 1/32)


def _halvings(c, levels: int):
    """Bernstein coefficients of `c` on the 2**levels equal pieces of [0, 1] (in order)."""
    pieces = [c]
    for _ in range(levels):
        nxt = []
        for p in pieces:
            left, right = bz.bern_split(p, 0.5)
            nxt += [left, right]
        pieces = nxt
    return jnp.stack(pieces)


def _pair_band(q, radii, band: float):
    """The scaling `inv` of `Exact.candidates` (1 / (max |x|, |y| + max r)) and G's roundoff
    band `tol` in those units, from the whole curve's ray-frame control points `q` `(4, 3)`."""
    eps = jnp.finfo(q.dtype).eps
    # maxima over the small axes written out: a reduce over them is slow under vmap (_lanes)
    amax = lambda xs: functools.reduce(jnp.maximum, xs)
    # root locations and signs do not depend on the scaling
    scale = amax([jnp.abs(q[i, j]) for i in range(4) for j in range(2)]) + amax(list(radii))
    scale = jnp.where(scale > 0, scale, 1)
    inv = 1 / scale
    coord = jnp.maximum(amax([jnp.abs(q[i, j]) for i in range(4) for j in range(3)]) * inv, 1)
    _, mag = _g_bernstein(q * inv, radii * inv)
    return inv, band * eps * coord * amax(list(mag))


def _pair_scale(q, rr):
    """`_pair_band`'s scaling `inv` alone, of every pair (batch-minor `q`, 4 tuples of
    (x, y, z), and radius coefficients `rr`)."""
    amax = lambda xs: functools.reduce(jnp.maximum, xs)
    scale = amax([jnp.abs(p[j]) for p in q for j in range(2)]) + amax(list(rr))
    return 1 / jnp.where(scale > 0, scale, 1)


def _apart(xs, ys, rs, margin):
    """Per piece (control coefficients `(4, ...)` each): the ray (the z axis) is farther than
    `margin` from the piece's tube, by a separating line in the xy plane: min over the
    control points of u . p_xy minus the largest radius > margin, u the unit direction to
    the control points' mean (the tube lies within r(t) <= max r of c(t), c(t) in the
    control points' hull)."""
    rmax = functools.reduce(jnp.maximum, [rs[k] for k in range(4)])
    ux = sum(xs[k] for k in range(4))
    uy = sum(ys[k] for k in range(4))
    un = jnp.sqrt(ux * ux + uy * uy)
    un = jnp.where(un > 0, un, 1)
    sep = functools.reduce(jnp.minimum, [(xs[k] * ux + ys[k] * uy) / un for k in range(4)])
    return sep - rmax > margin


def piece_certificate(qp, rp, inv, tol):
    """The certificate of one piece: `(live, variations, g)` from its ray-frame control
    points `qp` `(4, 3)` and radius coefficients `rp` `(4,)` (one of the `_PIECES` equal
    pieces), with the whole curve's scaling `inv` and band `tol` (`_pair_band`): `g`
    `(11,)` G's Bernstein coefficients on the piece (in the curve's parameter t), `live`
    False exactly where they are all beyond the band `tol` on one side of 0 (the method
    passes the smaller of the curve's band and the piece's own, `_piece_band`)."""
    g, _ = _g_bernstein(qp * inv, rp * inv)
    # G in the piece's own parameter u = n t - k (n = _PIECES): its derivatives are 1/n of
    # those in t and G has two factors of them, so G_u = G_t / n^2; times n^2 (exact, a
    # power of 2) it is G_t, in the units of the band
    g = g * float(_PIECES**2)
    return ~_root_free(g, tol), bz.sign_variations(g), g


def _piece_band(q, rr, g_units, size, band: float):
    """G's roundoff band on one piece from the size of the piece's own terms, in the units
    of `piece_certificate`'s `g` (the whole curve's scaling `g_units` = its `inv`, times
    `_PIECES`^2): `band` eps times `coord` times the largest coefficient of the bound `mag`
    on G's terms (`_exact._g_bernstein`) on the piece, as `Exact._prepare` forms it for the
    piece alone (the fallback's solve), except that that coefficient is bounded from above
    by products of the factors' maxima (cheaper than the Bernstein products, and no
    smaller), and that `coord` (the coordinates' roundoff in
    units of the piece's xy scale) is taken from the whole curve's ray-frame `size` (max
    |coordinate| + max radius: the piece's control points are de Casteljau pieces of the
    whole curve's, with its absolute roundoff), not from the piece's own coordinates. So
    the band is at least the fallback's wherever the piece lies within the curve's size.

    From the piece's ray-frame control points `q` `(4, 3)` and radius coefficients `rr`
    `(4,)`. The whole curve's band (`_pair_band`) follows the size of G's terms over the
    whole curve, which its far parts set: on a piece near the ray it is ~20x this one
    (median over the live pieces of 16384 "general" float32 pairs), so a piece near a
    grazing ray keeps coefficients inside it on which the fallback's exact solve then
    finds no root."""
    eps = jnp.finfo(q.dtype).eps
    amax = lambda xs: functools.reduce(jnp.maximum, xs)
    scale = amax([jnp.abs(q[i, j]) for i in range(4) for j in range(2)]) + amax(list(rr))
    scale = jnp.where(scale > 0, scale, 1)
    coord = jnp.maximum(size / scale, 1)
    # max of G's term bound: each Bernstein coefficient of a product is a convex
    # combination of products of the factors' coefficients, so products of maxima bound it
    top = lambda a: amax([jnp.abs(v) for v in a])
    xs, ys, zs = ([q[i, j] * g_units for i in range(4)] for j in range(3))
    rs = [rr[i] * g_units for i in range(4)]
    der = lambda a: [3 * (a[k + 1] - a[k]) for k in range(3)]
    ax, ay, ar = top(xs), top(ys), top(rs)
    mag = (top(der(zs)) ** 2 * (ax * ax + ay * ay + ar * ar)
           + (ax * top(der(xs)) + ay * top(der(ys))) ** 2)
    return band * eps * coord * mag * float(_PIECES**2)


def _smaller_band(q, rr, g_units, tol, size, band: float):
    """Per lane of a block (`q` `(4, 3, m)`, `rr` `(4, m)`, the rest `(m,)`): the smaller of
    the curve's band `tol` and the piece's own (`_piece_band`), the band the certificate
    and the refinement test G against."""
    return jnp.minimum(tol, vm(lambda *a: _piece_band(*a, band))(q, rr, g_units, size))


def _stacked(qs, rr):
    """A block's pieces as arrays: `qs` (4 x 3 lane arrays) -> `(4, 3, block)`, `rr` (4) ->
    `(4, block)`."""
    return jnp.stack([jnp.stack(p) for p in qs]), jnp.stack(rr)


def _take_at(pair):
    """Gather per-pair values (`(P,)`) for a block's lanes from their pair indices."""
    return lambda x: jnp.take(x, pair, mode="clip")


def _root_free(gp, tol):
    """Per row of Bernstein coefficients: all beyond the band on one side of 0 (no root)."""
    cols = [gp[..., k] for k in range(gp.shape[-1])]  # written out: fast under vmap
    lo = functools.reduce(jnp.minimum, cols)
    hi = functools.reduce(jnp.maximum, cols)
    return (lo > tol) | (hi < -tol)


def _faces_away(x, y, z, r, margin, band: float):
    """Per sub-piece: every crossing of the ray (the z axis) with it faces away from the ray.

    **Arguments:** `x, y, z, r` `(4, m)`: ray-frame control coefficients of `m` sub-pieces
    and their radii; `margin` the roundoff allowance of the coordinates.

    With q = x x' + y y', a root of G is on the back branch (u = q / z' = +h, the far point
    of the circle along the ray) wherever q and z' have one strict sign. There the outward
    normal of `_geometry.swept_normal` ("exact": (|c'|^2 - c'' . o1) o1 - r r' c', |o1| = r;
    "cone" and "radial" drop terms) gives d . n = A u - r r' z' with A >= |c'|^2 - |c''| r,
    so d . n = (A q - r r' z'^2) / z' > 0 (back-facing) wherever A |q| > r |r'| z'^2. True
    where, on the sub-piece, q and z' have one sign beyond their roundoff (convex hull of
    their Bernstein coefficients) and the lower bound of A |q| exceeds the upper bound of
    r |r'| z'^2 by `band` eps of the terms' size. Coordinates may be off by `margin`, a
    derivative coefficient 3 (a_{k+1} - a_k) by 6 margin, c'' by 24 margin per axis; each
    bound allows for it.
    """
    eps = jnp.finfo(x.dtype).eps
    top = lambda *arrs: functools.reduce(jnp.maximum, [a[k] for a in arrs for k in range(a.shape[0])])
    low = lambda a: functools.reduce(jnp.minimum, [a[k] for k in range(a.shape[0])])
    dx = margin
    xp, yp, zp = bz.bern_deriv(x), bz.bern_deriv(y), bz.bern_deriv(z)  # (3, m)
    big_x = top(jnp.abs(x), jnp.abs(y))
    big_xp = top(jnp.abs(xp), jnp.abs(yp))
    big_cp = jnp.maximum(big_xp, top(jnp.abs(zp)))
    # q (degree 5): each Bernstein coefficient is a convex combination of products
    q = bz.bern_mul(x, xp) + bz.bern_mul(y, yp)
    q_err = 2 * ((big_x + dx) * (big_xp + 6 * dx) - big_x * big_xp) + band * eps * 2 * big_x * big_xp
    z_err = 6 * dx + band * eps * top(jnp.abs(zp))
    q_lo, q_hi, z_lo, z_hi = low(q), top(q), low(zp), top(zp)
    pos = (q_lo > q_err) & (z_lo > z_err)
    neg = (q_hi < -q_err) & (z_hi < -z_err)
    q_abs_lo = jnp.where(pos, q_lo, -q_hi) - q_err
    q_abs_hi = jnp.maximum(jnp.abs(q_lo), jnp.abs(q_hi)) + q_err
    # |c'|^2 (degree 4) from below, |c''| (linear: its two control vectors) from above
    c2 = bz.bern_mul(xp, xp) + bz.bern_mul(yp, yp) + bz.bern_mul(zp, zp)
    c2_err = 3 * ((big_cp + 6 * dx) ** 2 - big_cp**2) + band * eps * 3 * big_cp**2
    c2_lo, c2_hi = low(c2) - c2_err, top(c2) + c2_err
    second = [[6 * (a[k + 2] - 2 * a[k + 1] + a[k]) for a in (x, y, z)] for k in range(2)]
    cpp = jnp.maximum(*[jnp.sqrt(sum(v * v for v in c)) for c in second]) + 24 * 1.75 * dx
    r_hi = top(jnp.abs(r))
    rp_hi = top(jnp.abs(bz.bern_deriv(r)))
    zp2_hi = (top(jnp.abs(zp)) + z_err) ** 2
    a_lo = c2_lo - cpp * r_hi
    lhs = a_lo * q_abs_lo
    rhs = r_hi * rp_hi * zp2_hi
    slack = band * eps * ((c2_hi + cpp * r_hi) * q_abs_hi + rhs)
    return (pos | neg) & (a_lo > 0) & (q_abs_lo > 0) & (lhs - rhs > slack)


def refine_piece(g, tol, q, rr, margin, levels: int = _REFINE, band: float = 0.0):
    """One doubtful piece, halved `levels` more times: may it hold a root, and how near.

    **Arguments:** `g` `(11,)` G's coefficients on the piece, `tol` its band (the smaller
    of the certificate's and the piece's own, `_piece_band`),
    `q` `(4, 3)` the piece's ray-frame control points, `rr` `(4,)` its radius coefficients,
    `margin` the roundoff allowance of the ray-frame coordinates (see the module docstring).

    **Returns:** `(live, zlo)`: `live` False when every sub-piece is root-free, by the
    certificate's own test (G's coefficients beyond the same band) or because the ray is
    farther than `margin` from the sub-piece's tube (a separating line in the xy plane of
    the ray frame: min over the control points of u . p_xy - max radius > margin, u the unit
    direction to the control points' mean); `zlo` the least lower depth bound (min control
    depth minus max radius) over the sub-pieces that may hold a root (+inf when none).
    With `band` > 0 (the method's `cull_backfaces`), a sub-piece on which every crossing
    faces away from the ray (`_faces_away`, with that band) is dropped as well.
    """
    m = 2**levels
    gs = _halvings(g, levels)  # (m, 11)
    xs, ys, zs = (_halvings(q[:, j], levels) for j in range(3))  # (m, 4) each
    rs = _halvings(rr, levels)
    col = lambda a, k: a[:, k]
    rmax = functools.reduce(jnp.maximum, [col(rs, k) for k in range(4)])
    apart = _apart(xs.T, ys.T, rs.T, margin)
    maybe = ~(_root_free(gs, tol) | apart)
    if band > 0:
        maybe = maybe & ~_faces_away(xs.T, ys.T, zs.T, rs.T, margin, band)
    zlo = functools.reduce(jnp.minimum, [col(zs, k) for k in range(4)]) - rmax
    zlo = jnp.where(maybe, zlo, jnp.inf)
    return (functools.reduce(jnp.logical_or, [maybe[i] for i in range(m)]),
            functools.reduce(jnp.minimum, [zlo[i] for i in range(m)]))


def certificate(o, d, points, radii, band: float = 64.0):
    """The method's certificate of a batch of pairs (leading batch axis, world coordinates,
    ray interval (0, inf)): `(live, variations)`, both `(batch, _PIECES)`. `live` is False
    exactly where the certificate shows the piece holds no root of G (module docstring);
    `variations` are the Descartes sign counts of the pieces whose G was formed (0 elsewhere)."""
    mv = lambda x: jnp.moveaxis(jnp.asarray(x), 0, -1)
    n = o.shape[0]
    tmin, tmax = jnp.zeros((n,), points.dtype), jnp.full((n,), jnp.inf, points.dtype)
    method = CertifiedPhantom(band=band)
    bounds = method.bounds_stage(mv(o), mv(d), tmin, tmax, mv(points), mv(radii))
    cert, _ = method.certify_stage(bounds)
    return cert["live"].T, cert["variations"].T


@register("certified", variant_of="phantom")
class CertifiedPhantom(AbstractMethod):
    """The phantom iteration where a root certificate allows a root, and an exact solve
    wherever it may have missed one: never hides a root (see the module docstring).

    **Arguments (all static):** `max_iterations`, `tol`, `clamp`, `bisect_every`, `culling`,
    `hull`, `endcaps`, `normal`, `cull_backfaces`, `first_pass`, `block`, `tail`: as for `Phantom`
    (they set the iteration on each piece), except `hull`: nonzero (default 8), the cheap
    test of each of the certificate's pieces is the hull test of `Phantom`'s `hull`
    (`_phantom.hull_apart`: the ray line farther than the piece's largest radius plus the
    roundoff margin from the xy hull of its control points, so G has no root there:
    x^2 + y^2 > r^2 on the piece), 0 the separating line (`_apart`, weaker); `band`: the
    certificate's roundoff band in units of eps times the size of G's terms (default 64, as
    `Exact`).

    **Returns** (from `pj.intersect`): a `Hit`; `iterations` counts one certificate test per
    piece, the ray-cone evaluations of the live pieces and the isolation and polishing steps
    of the exact fallbacks (0 for a pair culled by its bounds); `piece` is the index of the
    piece (of `_PIECES` = 8) of the hit; `endpoint` 0 / 1 for a phantom start, 2 for a
    fallback hit.
    """

    wide_vectors = True  # answers bit-identical with pj.compiler_options() (AbstractMethod)

    max_iterations: int = eqx.field(default=40, static=True)
    tol: float = eqx.field(default=5e-5, static=True)
    clamp: float = eqx.field(default=0.5, static=True)
    bisect_every: int = eqx.field(default=4, static=True)
    culling: bool = eqx.field(default=True, static=True)
    hull: int = eqx.field(default=8, static=True)
    endcaps: bool = eqx.field(default=False, static=True)
    normal: str = eqx.field(default="exact", static=True)
    cull_backfaces: bool = eqx.field(default=True, static=True)
    first_pass: int = eqx.field(default=6, static=True)
    block: int = eqx.field(default=4096, static=True)
    tail: int = eqx.field(default=1024, static=True)
    band: float = eqx.field(default=64.0, static=True)

    @classmethod
    def from_phantom(cls, p: Phantom) -> "CertifiedPhantom":
        """The certified method with a `Phantom`'s settings (`splits` does not apply)."""
        names = ("max_iterations", "tol", "clamp", "bisect_every", "culling", "hull", "endcaps",
                 "normal", "cull_backfaces", "first_pass", "block", "tail")
        return cls(**{k: getattr(p, k) for k in names})

    @property
    def phantom(self) -> Phantom:
        """The plain phantom that runs on the whole curve (one piece, the method's `hull`)."""
        return Phantom(
            splits=1, max_iterations=self.max_iterations, tol=self.tol / _PIECES,
            clamp=self.clamp, bisect_every=self.bisect_every, culling=self.culling,
            hull=self.hull, endcaps=self.endcaps, normal=self.normal,
            cull_backfaces=self.cull_backfaces, first_pass=self.first_pass, block=self.block,
            tail=self.tail,
        )

    def kernel(self, o, d, tmin, tmax, points, radii):
        """One pair: the batch schedule on a batch of one (the same computation)."""
        add = lambda x: x[..., None]
        h = self.batch_kernel(*(add(x) for x in (o, d, tmin, tmax, points, radii)))
        return jax.tree_util.tree_map(lambda x: x[..., 0], h)

    def batch_kernel(self, o, d, tmin, tmax, points, radii):
        """The stages below, in order (batch-minor arrays, as `AbstractMethod`)."""
        args = (o, d, tmin, tmax, points, radii)
        bounds = self.bounds_stage(*args)
        state = self.iterate_stage(bounds)
        cert, state = self.certify_stage(bounds, state)
        state = self.refine_stage(cert, state)
        return self.fallback_stage(cert, state, *args)

    # -- the stages (separate methods so experiments/bench_certified.py can time each) -----

    def bounds_stage(self, o, d, tmin, tmax, points, radii) -> dict:
        """Frame, bounds (the plain phantom's culling, its hull test included), the whole
        curve as one lane and its `_PIECES` pieces, and the cheap tests of every piece."""
        n = _PIECES
        # the frame and culling of `phantom` (hull test included); splits = n only for the
        # pieces' coefficients held in memory (`Phantom.pair_pieces`)
        cut = Phantom(splits=n, tol=self.tol / n, culling=self.culling, hull=self.hull)
        one = functools.partial(cut.pair_pieces, split=False)
        fields, culled, frame = vm(one)(o, d, tmin, tmax, points, radii)
        pieces = _split_pieces(*fields, n, held=True)
        whole = _Piece(*fields)
        q, dlen, zmin, zmax, tiny = frame
        # roundoff of the ray-frame coordinates: ~eps * their size (band: 64 eps, generous
        # against Exact's on-tube test, which allows ~4 eps of that size)
        size = functools.reduce(jnp.maximum, [jnp.abs(c) for p in q for c in p])
        size = size + functools.reduce(jnp.maximum, pieces.rr)  # (n, P): max over pieces below
        size = functools.reduce(jnp.maximum, [size[i] for i in range(n)])
        margin = self.band * jnp.finfo(size.dtype).eps * size  # (P,)
        # cheap tests first, on the control points of the n pieces: the depth range against
        # the ray interval and the hull test (or the separating line, `_apart`); G is formed
        # only on the pieces that pass (with the hull test 1.14 of 8 per pair on "general"
        # float32 pairs, 1.35 with the separating line)
        xs, ys, zq = ([pieces.q[i][j] for i in range(4)] for j in range(3))  # each (n, P)
        rmax = functools.reduce(jnp.maximum, pieces.rr)
        zlo = functools.reduce(jnp.minimum, zq) - rmax
        zhi = functools.reduce(jnp.maximum, zq) + rmax
        if self.hull:  # the hull of the piece's control points (`_phantom.hull_apart`)
            apart = hull_apart(xs, ys, rmax + margin)
        else:  # a separating line, weaker
            apart = _apart(xs, ys, pieces.rr, margin)
        near = ~culled & (zhi > zmin) & (zlo < zmax) & ~apart
        return dict(pieces=pieces, whole=whole, culled=culled, frame=frame, near=near,
                    zlo=zlo, size=size, margin=margin)

    def iterate_stage(self, bounds: dict) -> dict:
        """The plain phantom iteration on the whole curve (`phantom`: its schedule, its
        culling); its hit, kept where the piece that holds it passed the cheap tests."""
        ph = self.phantom
        n = _PIECES
        whole, culled = bounds["whole"], bounds["culled"]
        dtype = bounds["zlo"].dtype
        dlen = bounds["frame"][1]
        it = vm(ph.piece_start)(whole, culled)
        it = run_lanes(vm(ph.piece_step), vm(ph.piece_running), it, whole,
                       first_pass=self.first_pass, block=self.block, tail=self.tail,
                       dense_first=not (self.culling and self.hull))
        r = vm(ph.piece_result)(it, whole)
        best = jnp.clip(jnp.floor(r.t * n).astype(jnp.int32), 0, n - 1)  # its piece
        at_best = jnp.arange(n, dtype=jnp.int32)[:, None] == best[None]  # (n, P)
        # a hit on a piece the cheap tests rule out lies off the tube: not a hit
        found = r.found & jnp.any(at_best & bounds["near"], axis=0)
        first_row = lambda x: jnp.where(jnp.arange(n)[:, None] == 0, x[None], 0)
        return dict(
            evals=first_row(r.evaluations),
            phantoms=first_row(r.phantoms),
            found=found,
            at_best=at_best,
            s_best=jnp.where(found, r.depth / dlen, jnp.inf),  # units of |d|
            t_best=jnp.where(found, r.t, 0).astype(dtype),
            piece_best=best,
            endpoint=r.second.astype(jnp.int32),
        )

    def certify_stage(self, bounds: dict, state: dict | None = None):
        """The certificate of the pieces that passed the cheap tests and may hold a hit
        nearer than the phantom's (`state`: `iterate_stage`'s; None certifies every piece
        that passed). **Returns:** `(cert, state)`, `cert` the bounds with `live`,
        `variations` and the scaling `inv` and band `tol` of each pair, and `state` with
        `todo`: the live pieces in doubt."""
        n = _PIECES
        pieces, near, frame = bounds["pieces"], bounds["near"], bounds["frame"]
        q, dlen = frame[0], frame[1]
        n_pairs = near.shape[-1]
        need = near
        if state is not None:
            need = near & ((bounds["zlo"] / dlen < state["s_best"]) | state["at_best"])
        inv = _pair_scale(q, bounds["whole"].rr)
        tol = jnp.full_like(inv, jnp.inf)
        flat = lambda x: x.reshape(x.shape[:-2] + (n * n_pairs,))
        size = bounds["size"]

        def cert(lane, qs, rr):
            # one output (live in bit 0, the sign variations above it): XLA emits a loop
            # fusion per output and copies G's formation into each
            at = _take_at(lane % n_pairs)
            q, r = _stacked(qs, rr)
            u = at(inv)
            small = _smaller_band(q, r, u, at(tol), at(size), self.band)
            live, variations, _ = vm(piece_certificate)(q, r, u, small)
            return live.astype(jnp.int32) | (variations << 1)

        # G's coefficients are not kept: the refinement forms them again on its few pieces
        # (an (11, n P) array of them, filled and scattered, cost more than that: 46 MB of
        # fresh pages per 65536 pairs, measured ~20-30 ms of the certificate's ~0.2 s).
        # Blocks of `block // 2` pieces (2016 lanes by default), not one block of all the
        # near pieces (2 P, with 1.35 P near on "general" pairs): G's ~30 temporaries per
        # lane then stay in cache (measured, 2 host devices, interleaved: blocks of 8160
        # instead of one block, certified 62-64 -> 60 ms on 65536 general float32 pairs, 71
        # -> 63 on "hits", 257 -> 240 on 262144 general; 65536 general pairs on one device,
        # this map alone: 15 -> 5 ms). 2016 lanes instead of 8160 (2026-12-24, one core,
        # 8192 general float64 pairs, interleaved, same answers): less padding in the last
        # block (~11000 near pieces ran in 2 x 8160 lanes), the kernel 10.29 -> 9.92 ms;
        # 992 lanes measured the same as 2016
        code = map_live(
            cert, flat(need), (jax.tree_util.tree_map(flat, pieces.q), tuple(map(flat, pieces.rr))),
            0, block=self.block // 2, with_index=True,
        )
        live = need & ((code & 1) != 0).reshape((n, n_pairs))
        variations = (code >> 1).reshape((n, n_pairs))
        cert = dict(bounds, live=live, variations=variations, inv=inv, tol=tol)
        if state is None:
            return cert, None
        # a phantom hit on a piece the certificate shows root-free (within tol in t of an
        # open end, beyond it, as plain phantom accepts) is not a hit of G: dropped, and the
        # near pieces beyond it, not certified above, are in doubt (the refinement forms
        # their G)
        at_best = state["at_best"]
        found = state["found"]
        dropped = found & ~jnp.any(at_best & live, axis=0)
        found = found & ~dropped
        # in doubt: every live piece but the phantom hit's, unless it has room for a
        # second front-facing root there (three or more sign variations)
        sure = at_best & found[None] & (variations < 3)
        todo = (live & ~sure) | (dropped[None] & near & ~need)
        return cert, dict(state, found=found, todo=todo,
                          s_best=jnp.where(found, state["s_best"], jnp.inf),
                          t_best=jnp.where(found, state["t_best"], 0).astype(state["t_best"].dtype))

    def refine_stage(self, cert: dict, state: dict) -> dict:
        """The pieces left in doubt (`todo`) that may still beat the best phantom hit,
        halved `_REFINE` more times (`refine_piece`): those whose sub-pieces are all
        root-free leave `todo`, the others get the sharper depth bound of their sub-pieces
        that may hold a root. The pieces in doubt whose depth bound is already beyond the
        best hit leave `todo` unrefined: a sub-piece's bound is no lower than its piece's
        (its control points lie in the piece's hull, its radii below the piece's largest),
        so refined they would not reach the fallback either (`fallback_pending`)."""
        n = _PIECES
        todo = self.fallback_pending(cert, state)  # on the certificate's depth bounds
        n_pairs = todo.shape[-1]
        pc = cert["pieces"]
        margin = cert["margin"]  # (P,)
        tol = cert["tol"]  # (P,)
        # every (piece, pair) a lane, piece-major (as _to_lanes): the reshapes are free; the
        # per-pair band and margin are gathered by the lane's pair index inside the block
        flat = lambda x: x.reshape(x.shape[:-2] + (n * n_pairs,))

        def refine(lane, qs, rr):
            at = _take_at(lane % n_pairs)
            q, r = _stacked(qs, rr)
            inv = at(cert["inv"])
            _, _, g = vm(piece_certificate)(q, r, inv, at(tol))
            # the smaller of the curve's band and the piece's own: a sub-piece beyond either
            # holds no root of G outside its coefficients' roundoff, and the fallback's
            # exact solve, whose band on the piece is no larger (`_piece_band`), would find
            # none there either (tested: tests/test_certified.py)
            small = _smaller_band(q, r, inv, at(tol), at(cert["size"]), self.band)
            back = self.band if self.cull_backfaces else 0.0
            one = functools.partial(refine_piece, band=back)
            # only the depth bound: +inf exactly where no sub-piece may hold a root (the
            # bounds of finite coordinates are finite), so it also says `live`; as two
            # outputs, XLA copied the whole refinement into each one's loop fusion
            # (measured: 2 x 18 ms on 65536 general float32 pairs)
            return vm(one)(g, small, q, r, at(margin))[1]

        zlo = map_live(refine, flat(todo),
                       (jax.tree_util.tree_map(flat, pc.q), tuple(map(flat, pc.rr))),
                       jnp.inf, block=self.block // 4, with_index=True).reshape((n, n_pairs))
        keep = ~(zlo == jnp.inf)
        return dict(state, todo=todo & keep, zlo=jnp.where(todo & keep, zlo, cert["zlo"]))

    def fallback_pending(self, cert: dict, state: dict):
        """`(n, P)`: the pieces in doubt whose depth bound (the refinement's where it ran,
        else the certificate's) is below the pair's best phantom hit: before the refinement
        the pieces it refines, after it those the exact fallback solves."""
        zlo = state.get("zlo", cert["zlo"])
        return state["todo"] & (zlo / cert["frame"][1] < state["s_best"])

    def fallback_stage(self, cert: dict, state: dict, o, d, tmin, tmax, points, radii):
        """The exact fallback, nearest doubtful piece first, only where it may beat the best;
        then caps and the Hit."""
        ph = self.phantom
        n = _PIECES
        dtype = points.dtype
        n_pairs = o.shape[-1]
        pieces, culled, frame = cert["pieces"], cert["culled"], cert["frame"]
        q, dlen, zmin, zmax, tiny = frame
        evals, phantoms = state["evals"], state["phantoms"]
        exact = Exact(cull_backfaces=self.cull_backfaces)
        s_best, t_best = state["s_best"], state["t_best"]
        piece_best, endpoint = state["piece_best"], state["endpoint"]

        # every pending (pair, piece) is one lane of Exact's own batch schedule, gathered
        # into blocks (map_live): the cost follows the number of pending pieces. A lane's
        # ray and world piece are built inside its block from the pair index (no n-fold
        # copies of the rays or world pieces of every pair)
        pend = self.fallback_pending(cert, state).reshape(-1)  # piece-major, as _to_lanes
        ray = tuple(map(lax.stop_gradient, (o, d, tmin, tmax, points)))
        rflat = tuple(r.reshape(-1) for r in pieces.rr)  # radius pieces: frame-independent

        # blocks of 1024 lanes (992) in float32, 512 (480) in float64: its chunks of 8192 pairs
        # per device leave ~280 pending pieces ("general"), and a float64 lane costs more
        # (measured, 65536 pairs, 2 host devices, interleaved, same bits: float64 1.02-1.03x
        # "general" and "hits"; float32 0.99x, so 1024 stays there)
        fallback_block = 512 if dtype == jnp.float64 else 1024

        def solve(lane, *rw):
            pair, piece = lane % n_pairs, lane // n_pairs
            at = lambda x: jnp.take(x, pair, axis=-1, mode="clip")
            o_, d_, tmin_, tmax_, p_ = map(at, ray)
            # the block's padding (lane index n P) gets an empty ray interval: Exact's box
            # cull ends it before any isolation step (it repeated the last pending piece's
            # whole solve)
            tmax_ = jnp.where(lane < n * n_pairs, tmax_, -jnp.inf)
            t0 = piece.astype(dtype) / n
            t1 = (piece + 1).astype(dtype) / n
            pw = vm(bz.cubic_subsegment)(p_, t0, t1)  # (4, 3, block) world piece
            h = exact.batch_kernel(o_, d_, tmin_, tmax_, pw, jnp.stack(rw))
            return h.hit, h.s, h.t, h.iterations, h.result == RESULTS.successful

        hk, sk, tk, k, ok = map_live(
            solve, pend, rflat, (False, jnp.inf, 0.0, 0, True), block=fallback_block,
            with_index=True, pad_index=True,
        )
        shape = lambda x: x.reshape((n, n_pairs))
        pend, hk, sk, tk, k, ok = map(shape, (pend, hk, sk, tk, k, ok))
        sk = jnp.where(pend & hk, sk, jnp.inf)
        i = jnp.argmin(sk, axis=0)
        pick = lambda a: jnp.take_along_axis(a, i[None], axis=0)[0]
        better = pick(sk) < s_best
        s_best = jnp.where(better, pick(sk), s_best)
        t_best = jnp.where(better, (i.astype(dtype) + pick(tk)) / n, t_best).astype(dtype)
        piece_best = jnp.where(better, i.astype(jnp.int32), piece_best)
        endpoint = jnp.where(better, 2, endpoint)
        steps = jnp.sum(jnp.where(pend, k, 0), axis=0).astype(jnp.int32)
        complete = jnp.all(ok | ~pend, axis=0)
        found = jnp.isfinite(s_best)

        def finish(found, s_best, t_best, piece_best, endpoint, steps, complete, evals,
                   phantoms, culled, q, dlen, zmin, zmax, tiny, o, d, points, radii):
            found, s_best, t_best, kind = ph._with_caps(
                q, lax.stop_gradient(radii), zmin, zmax, tiny, found, s_best, t_best,
                to_s=1 / dlen, allowed=~culled,
            )
            iterations = jnp.where(culled, 0, jnp.sum(evals) + n + steps)
            # a piece whose iteration reached its cap was solved exactly: only the
            # fallback can fail
            return geo.make_hit(
                hit=found,
                t=t_best,
                s=jnp.where(found, s_best, jnp.zeros((), dtype)),
                kind=kind,
                o=o, d=d, points=points, radii=radii,
                iterations=iterations,
                result=jnp.where(complete, RESULTS.successful, RESULTS.max_iterations),
                normal_mode=self.normal,
                phantom_steps=jnp.where(culled, 0, jnp.sum(phantoms)),
                endpoint=endpoint,
                piece=piece_best,
            )

        return vm(finish)(found, s_best, t_best, piece_best, endpoint, steps, complete, evals,
                          phantoms, culled, q, dlen, zmin, zmax, tiny, o, d, points, radii)

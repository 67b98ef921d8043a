"""Certified phantom: the phantom iteration, checked by a root certificate and backed by an
exact solve wherever it may have missed a nearer hit, so no root is ever hidden.

`CertifiedPhantom` is a method of its own (registered as "certified"); the contract's
spelling `pj.Phantom(certified=True)` builds it from the Phantom's settings
(`CertifiedPhantom.from_phantom`). It composes the two other kernels through their per-piece
interfaces: `Phantom.piece_start / piece_step / piece_result` for the phantom iteration on
the whole curve, `Exact.batch_kernel` for the exact solve of a piece (one lane per piece).
`splits` does not apply: the certificate's 8 pieces are its pieces.

Why plain phantom can hide a root
---------------------------------
Reshetov and Luebke (HPG 2018, Sec. 5, "impossible curves") name the failure: on a curve that
wraps around too much, the phantom values near t = 0 and t = 1 steer both starts out of
[0, 1] before they reach the real root in the middle. Pre-splitting into pieces cures most
of it, but nothing *certifies* that a skipped or failed piece held no hit.

The order of the work
---------------------
1. Bounds (`bounds_stage`): the ray frame and plain phantom's culling (enclosing cylinder,
   box and, with `hull`, the hull test of `_phantom._hull_misses`: all sound), and cheap
   tests on the 8 equal pieces of every pair not culled (below).
2. The phantom iteration (`iterate_stage`): `phantom`, plain phantom with one piece and
   tolerance `tol / 8` (the iteration on pieces of width 1/8 that this method ran before
   stopped at `tol` in the piece's parameter: the same accuracy in t), on the whole curve,
   in plain phantom's lane schedule. Its hit, if any, is the candidate; its depth bounds
   the work below.
3. The certificate (`certify_stage`) of each piece that passed the cheap tests and may hold
   a hit nearer than the candidate (its lower depth bound below the candidate's, or the
   candidate's own piece).
4. The refinement (`refine_stage`) of the pieces in doubt, and the exact solve
   (`fallback_stage`) of those still in doubt whose depth bound is below the best hit.

The certificate
---------------
The ray meets the swept circle exactly at the real roots of the degree-10 polynomial

    G(t) = z'^2 (x^2 + y^2 - r^2) + (x x' + y y')^2        (ray-centric frame)

(`_exact.py`, module docstring). Each pair is cut into `_PIECES` = 8 equal pieces. Cheap
tests on their control points (de Casteljau halvings of the whole curve's) come first: a
piece whose depth range (control depths padded by the largest radius) misses the ray
interval, or whose tube the ray line passes farther than a roundoff margin from (the xy
hull of its control points farther than its largest radius plus the margin:
`_phantom.hull_apart`, with `hull` nonzero, the default; with `hull=0` a separating line,
`_apart`, the refinement's test below, which is weaker), holds no hit: there
x^2 + y^2 > r^2, so G > 0. On the others that step 3 reaches, G's Bernstein coefficients
are formed from the piece's own control points (the blossoms of the whole curve's at the
piece's knots, formed inside the block of lanes: `_lane_pieces`; `piece_certificate`,
`_exact._g_bernstein`, times 64 = 8^2, exact, to put the piece's parameter back into t). By
the convex-hull property of the Bernstein basis, a piece whose coefficients all lie strictly
on one side of zero, outside the roundoff band (64 eps times the size of G's terms on the
piece, from bounds on its own terms, `_piece_band`), holds no root of G and hence no hit:
it is skipped. Every other piece ("live") may hold a hit. This is stronger than Descartes'
V = 0 (which may still allow a double root inside the band) and weaker than nothing: the G
test never skips a piece with a sign variation (`variations` is 0 on the pieces the cheap
tests skipped). The paper's own skip rule (dt(t1) < 0 and dt(t2) > 0) decides nothing here
on its own: plain phantom's starts use it, and a root it skips is a live piece below.

The piece's own band, not the whole curve's (`_pair_band`, `Exact`'s): that one follows the
size of G's terms over the whole curve, which its far parts set; on a piece near the ray it
is ~20x the piece's own (median over the live pieces of 16384 "general" float32 pairs), so
a piece near a grazing ray kept coefficients inside it on which the fallback's exact solve
then found no root. The piece's band is at least the fallback's (`_piece_band`), so a
piece beyond it is one the exact solve of the piece would find root-free as well.
(Until 2026-12-25 the smaller of the two bands was taken; the curve's was the smaller on
few pieces and cost a pass of blocks of its own.)

Pieces in doubt, the refinement and the fallback
------------------------------------------------
- The candidate's own piece, when it is live and has fewer than three sign variations
  (no room for a second front-facing root there), is settled. A candidate on a piece the
  certificate shows root-free (a hit accepted within tol in t beyond an open end) is
  dropped; every near piece of that pair is then in doubt.
- Every other live piece is in doubt. A piece in doubt whose lower depth bound is beyond
  the best hit leaves at once (it cannot hold a nearer one).
- Each remaining piece in doubt is halved `_REFINE` = 2 more times (`refine_piece`: G's
  coefficients, the control points and the radii, on 4 sub-pieces of width 1/32) and
  dropped when every sub-piece is root-free, either by the certificate's own test (G's
  coefficients beyond the piece's band) or because the ray is farther than a roundoff
  margin from the sub-piece's tube: a separating line in the ray frame's xy plane, min over
  the control points of u . p_xy minus the largest radius > margin, u the unit direction to
  the control points' mean. The margin is 64 eps times the size of the ray-frame
  coordinates (their roundoff is ~eps of that size; `Exact` accepts a crossing only within
  ~4 eps of it of the tube, so no crossing Exact could accept is dropped). With
  `cull_backfaces` (the default), a sub-piece is also dropped where every crossing on it
  faces away from the ray (`_faces_away`: q = x x' + y y' and z' of one strict sign put
  every root of G on the far branch of the circle, and a lower bound of
  (|c'|^2 - |c''| r) |q| above an upper bound of r |r'| z'^2 makes the normal of
  `_geometry.swept_normal` face away there; every bound allows for the coordinates'
  roundoff margin). This drops many exit roots, the V = 1 pieces next to a hit that the
  depth bound cannot separate from the entry. (Checked against the sign changes of G
  sampled at 2001 points and the swept normal there, on 4 x 40000 random tapered
  sub-pieces of widths 1/128 - 1/10: it held on 1351 sub-pieces with a root, never on one
  with a front-facing root.) Where the pair has a phantom hit, a sub-piece is also dropped
  where every crossing on it lies beyond the hit's depth (`beyond_coefficients`: at a root
  of G the ray meets the circle of t where it crosses the circle's plane, at depth
  s(t) = z + (x x' + y y') / z', so s(t) > z_best on the whole sub-piece wherever the
  Bernstein coefficients of H = z'^2 (z - z_best) + (x x' + y y') z', degree 7, all exceed
  their roundoff band). This drops what the depth bound below cannot: the pieces whose
  depth range overlaps the hit's but whose crossings all lie behind it (on 65536 "general"
  float64 pairs the fallback's pieces fell from 2771 to 1588, float32 from 3184 to 2008;
  every Hit field but `iterations` bit-identical on 16384 pairs of the six families in
  both dtypes; the same test on each of the certificate's pieces, before the refinement,
  halved the pieces refined but cost about what it saved: 0.96-1.03x). The
  sub-pieces that may hold a root give the piece a sharper lower depth bound (min control
  depth minus max radius over them).
- A piece still in doubt whose depth bound is below the best hit is solved exactly: every
  such (pair, piece) is one lane of `Exact.batch_kernel` (isolation by Descartes' rule,
  Newton-bisection polishing; Exact's own batch schedule) on the piece's world control
  points, gathered into blocks (`_schedule.over_live_blocks`), all in one pass; the block's
  padding lanes get an empty ray interval, so Exact's box cull ends them at once (they
  repeated the last pending piece's whole solve: 1.05x on 65536 "general" float32 pairs,
  same bits); the nearest accepted crossing of each pair wins, kept block by block in
  per-pair arrays (no per-piece outputs: they put the float64 chunk program's temporaries
  at the edge of what glibc's malloc reuses from call to call, `_memory._PREFERRED_SMALLER`).

So every transversal hit is found either by the phantom iteration or by the exact solve of
its piece: the answer agrees with `Exact` up to the phantom tolerance (5e-5 / 8 in t).

`iterations` counts the ray-cone evaluations of the whole curve's iteration, plus one per
piece for the certificate, plus the `iterations` of the exact fallbacks (isolation and
polishing); 0 for a pair culled by its bounds. `phantom_steps` counts the phantom
(det <= 0) steps; `piece` is the index of the piece (of 8, `_PIECES`) of the hit; `endpoint`
is 0 / 1 for a phantom start and 2 for a fallback hit.

The batch schedule
------------------
Cost follows the work each pair needs, not the worst pair of the batch: culled pairs are
answered at once; the iteration runs in plain phantom's lane schedule (`_schedule.run_lanes`,
which compacts the running pairs before each round); G is formed only on the pieces step 3
asks for, gathered into blocks (`_schedule.map_live`), each lane forming its piece from the
whole curve's fields; only the pieces in doubt below the best hit are refined; only the
pending pieces reach the exact solve. A pair sees the same computation as alone, so the
answers do not depend on the batch. The stages are methods (`bounds_stage`,
`iterate_stage`, `certify_stage`, `refine_stage`, `fallback_stage`) so that
experiments/bench_certified.py can time each.

Cost (`python experiments/bench_certified.py --n 65536 --no-exact --repeats 15`, float32
"general" pairs, two host devices, the two calls alternating in one process): see the
README and docs/speed.md for the day's numbers. On 2026-12-25 (session 33), against the
design before (the phantom iteration on every live piece, as lanes of one block, with the
certificate on every piece that passed the cheap tests and the smaller of the two bands),
interleaved in one process, same hit flags against exact on 16384 pairs of the six
families and the hidden-root loop in both dtypes: the whole-curve iteration with G only
where a nearer hit may lie, the piece's band alone and the culled padding 1.18-1.24x
("general" float32), 1.10x ("hits"), 1.05x (float64); the pieces formed inside the blocks
instead of held in memory (128 arrays of the batch) a further 1.04x float32, 1.02x "hits",
1.19x float64. Where certified's time went before that (2026-12-25, 65536 "general"
float32): frame and certificate 37%, the iteration on the live pieces 40% (51878 live
pieces, 0.79 per pair, each with two endpoint cones, at least `first_pass` steps and a
result cone), refinement 9%, exact fallback and finish 14%. The design before that was
measured from 12.7x plain phantom's cost down to 2.8-3.3x over sessions 20-32
(docs/speed.md), by cutting the pieces outside the vmap (`Phantom.batch_pieces`), blocks
of lanes for the certificate, the refinement only where it may beat the phantom hit, the
piece's own band and the last lanes of each lane loop in one block; 8 pieces refined to 1/32
give the same hit-flag disagreements with exact as 16 refined to 1/128 and compile faster;
4 pieces let one "near_miss" pair's hit move by more than 1e-3 (not taken).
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
from ._phantom import Phantom, _Piece, hull_apart
from ._schedule import batch_minor as vm, map_live, over_live_blocks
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
    inv = _pair_scale([tuple(q[i, j] for j in range(3)) for i in range(4)], list(radii))
    coord = jnp.maximum(amax([jnp.abs(q[i, j]) for i in range(4) for j in range(3)]) * inv, 1)
    _, mag = _g_bernstein(q * inv, radii * inv)
    return inv, band * eps * coord * amax(list(mag))


def _max_abs(a):
    """The largest |a_k| over the coefficients of `a` (a sequence, or an array's first
    axis), written out: a reduce over a small axis is slow under vmap (_lanes)."""
    return functools.reduce(jnp.maximum, [jnp.abs(a[k]) for k in range(len(a))])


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
    pieces), with the whole curve's scaling `inv` (`_pair_scale`) and a band `tol` in its
    units (the method passes the piece's own, `_piece_band`; `_pair_band` is the whole
    curve's, Exact's): `g` `(11,)` G's Bernstein coefficients on the piece (in the curve's
    parameter t), `live` False exactly where they are all beyond the band `tol` on one
    side of 0."""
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
    xs, ys, zs = ([q[i, j] * g_units for i in range(4)] for j in range(3))
    rs = [rr[i] * g_units for i in range(4)]
    der = lambda a: [3 * (a[k + 1] - a[k]) for k in range(3)]
    ax, ay, ar = _max_abs(xs), _max_abs(ys), _max_abs(rs)
    mag = (_max_abs(der(zs)) ** 2 * (ax * ax + ay * ay + ar * ar)
           + (ax * _max_abs(der(xs)) + ay * _max_abs(der(ys))) ** 2)
    return band * eps * coord * mag * float(_PIECES**2)


def _own_band(q, rr, g_units, size, band: float):
    """Per lane of a block (`q` `(4, 3, m)`, `rr` `(4, m)`, the rest `(m,)`): the piece's own
    band (`_piece_band`), the band the certificate and the refinement test G against."""
    return vm(lambda *a: _piece_band(*a, band))(q, rr, g_units, size)


def _lane_pieces(lane, whole):
    """The pieces of a block's lanes (piece-major: piece k of pair p is lane k P + p), from
    the whole curve's ray-frame fields `whole` (a `_phantom._Piece` of `(P,)` arrays):
    `(q, rr)`, the control points `(4, 3, m)` and radius coefficients `(4, m)`, the blossoms
    at the piece's knots k / n, (k + 1) / n (n = `_PIECES`; exact)."""
    n_pairs = whole.rr[0].shape[-1]
    at = _take_at(lane % n_pairs)
    k = (lane // n_pairs).astype(whole.rr[0].dtype)
    a, b = k / _PIECES, (k + 1) / _PIECES
    cols = [[at(p[j]) for p in whole.q] for j in range(3)]
    q = jnp.stack([bz.cubic_subsegment(c, a, b) for c in cols], axis=1)
    return q, bz.cubic_subsegment([at(r) for r in whole.rr], a, b)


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


def beyond_coefficients(q, inv, z_best, size, band: float):
    """The depth certificate of one piece: `(h, tol)`, the Bernstein coefficients `(8,)` of

        H(t) = z'^2 (z - z_best) + (x x' + y y') z'                 (ray-centric frame)

    on the piece and their roundoff band. At a root t of G the ray meets the circle of t at
    the depth where it crosses the circle's plane, s(t) = z + (x x' + y y') / z'
    (`_exact.py`), so H = z'^2 (s(t) - z_best): where every coefficient exceeds `tol`, z' is
    nowhere 0 on the piece and every crossing there lies beyond `z_best` (the phantom hit's
    depth): the piece holds no nearer hit, whatever G does there. By the convex-hull
    property this holds on every sub-piece whose halved coefficients exceed `tol`.

    **Arguments:** `q` `(4, 3)` the piece's ray-frame control points, `inv` the pair's
    scaling (`_pair_scale`), `z_best` a ray-frame depth, `size` the whole curve's ray-frame
    size (max |coordinate| + max radius, as `margin`), `band` in eps.

    The band: `band` eps times the size of H's terms (the arithmetic) plus their change
    under a change of every coordinate by eps times the curve's size (the roundoff of the
    ray-frame coordinates, as `margin`; a derivative coefficient 3 (a_{k+1} - a_k) moves by
    6 times that), both bounded from the factors' maxima.
    """
    eps = jnp.finfo(q.dtype).eps
    p = q * inv
    x, y, z = p[:, 0], p[:, 1], p[:, 2] - z_best * inv
    xp, yp, zp = bz.bern_deriv(x), bz.bern_deriv(y), bz.bern_deriv(z)
    qq = bz.bern_mul(x, xp) + bz.bern_mul(y, yp)  # degree 5
    h = bz.bern_mul(bz.bern_mul(zp, zp), z) + bz.bern_mul(qq, zp)  # degree 7
    za, zpa, xa, ya, xpa, ypa = map(_max_abs, (z, zp, x, y, xp, yp))
    qa = xa * xpa + ya * ypa  # bounds |q|'s coefficients
    terms = zpa * zpa * za + qa * zpa
    moved = 12 * zpa * za + zpa * zpa + zpa * (6 * (xa + ya) + xpa + ypa) + 6 * qa
    return h, band * eps * (terms + jnp.maximum(size * inv, 1) * moved)


def refine_piece(g, tol, q, rr, margin, levels: int = _REFINE, band: float = 0.0,
                 beyond=None):
    """One doubtful piece, halved `levels` more times: may it hold a root, and how near.

    **Arguments:** `g` `(11,)` G's coefficients on the piece, `tol` its band (the piece's
    own, `_piece_band`),
    `q` `(4, 3)` the piece's ray-frame control points, `rr` `(4,)` its radius coefficients,
    `margin` the roundoff allowance of the ray-frame coordinates (see the module docstring).

    **Returns:** `(live, zlo)`: `live` False when every sub-piece is root-free, by the
    certificate's own test (G's coefficients beyond the same band) or because the ray is
    farther than `margin` from the sub-piece's tube (a separating line in the xy plane of
    the ray frame: min over the control points of u . p_xy - max radius > margin, u the unit
    direction to the control points' mean); `zlo` the least lower depth bound (min control
    depth minus max radius) over the sub-pieces that may hold a root (+inf when none).
    With `band` > 0 (the method's `cull_backfaces`), a sub-piece on which every crossing
    faces away from the ray (`_faces_away`, with that band) is dropped as well. With
    `beyond` = `(h, h_tol, valid)` (`beyond_coefficients` at the best hit's depth, and
    whether there is one), so is a sub-piece whose every crossing lies beyond that depth.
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
    if beyond is not None:
        h, h_tol, valid = beyond
        hs = _halvings(h, levels)  # (m, 8)
        low = functools.reduce(jnp.minimum, [col(hs, k) for k in range(hs.shape[1])])
        maybe = maybe & ~(valid & (low > h_tol))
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
    """Plain phantom's iteration on the whole curve, checked by a root certificate on the
    pieces that may hold a nearer hit, and an exact solve wherever it may have missed one:
    never hides a root (see the module docstring).

    **Arguments (all static):** `max_iterations`, `clamp`, `bisect_every`, `culling`,
    `hull`, `endcaps`, `normal`, `cull_backfaces`, `first_pass`, `block`, `tail`: as for
    `Phantom` (they set the iteration on the whole curve, `phantom`); `tol`: as for
    `Phantom`, the iteration runs at `tol / 8` (the accuracy in t of an iteration at `tol`
    on pieces of width 1/8); `hull`: nonzero (default 8) culls pairs by plain phantom's hull
    test and makes the cheap test of each of the certificate's pieces the same hull test
    (`_phantom.hull_apart`: the ray line farther than the piece's largest radius plus the
    roundoff margin from the xy hull of its control points, so G has no root there:
    x^2 + y^2 > r^2 on the piece), 0 the separating line (`_apart`, weaker); `band`: the
    certificate's roundoff band in units of eps times the size of G's terms (default 64, as
    `Exact`).

    **Returns** (from `pj.intersect`): a `Hit`; `iterations` counts the ray-cone
    evaluations of the whole curve's iteration, one certificate test per piece and the
    isolation and polishing steps of the exact fallbacks (0 for a pair culled by its
    bounds); `piece` is the index of the piece (of `_PIECES` = 8) of the hit; `endpoint`
    0 / 1 for a phantom start, 2 for a fallback hit.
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
        whole = _Piece(*fields)
        q, dlen, zmin, zmax, tiny = frame
        # roundoff of the ray-frame coordinates: ~eps * their size (band: 64 eps, generous
        # against Exact's on-tube test, which allows ~4 eps of that size)
        size = functools.reduce(jnp.maximum, [jnp.abs(c) for p in q for c in p])
        size = size + functools.reduce(jnp.maximum, whole.rr)  # (P,)
        margin = self.band * jnp.finfo(size.dtype).eps * size  # (P,)
        # cheap tests first, on the control points of the n pieces (de Casteljau halvings,
        # not held in memory: the blocks below form a lane's piece from the whole curve's):
        # the depth range against the ray interval and the hull test (or the separating
        # line, `_apart`); G is formed only on the pieces that pass (with the hull test 1.14
        # of 8 per pair on "general" float32 pairs, 1.35 with the separating line)
        fields = tuple([p[j] for p in q] for j in range(3)) + (list(whole.rr),)
        near, zlo = [], []
        for xs, ys, zq, rs in bz.halvings(fields, n):
            rmax = functools.reduce(jnp.maximum, rs)
            lo = functools.reduce(jnp.minimum, zq) - rmax
            hi = functools.reduce(jnp.maximum, zq) + rmax
            if self.hull:  # the hull of the piece's control points (`_phantom.hull_apart`)
                apart = hull_apart(xs, ys, rmax + margin)
            else:  # a separating line, weaker
                apart = _apart(xs, ys, rs, margin)
            near.append(~culled & (hi > zmin) & (lo < zmax) & ~apart)
            zlo.append(lo)
        near, zlo = jnp.stack(near), jnp.stack(zlo)  # (n, P)
        return dict(whole=whole, culled=culled, frame=frame, near=near,
                    zlo=zlo, size=size, margin=margin)

    def iterate_stage(self, bounds: dict) -> dict:
        """The plain phantom iteration on the whole curve (`phantom`: its schedule, its
        culling); its hit, kept where the piece that holds it passed the cheap tests."""
        ph = self.phantom
        n = _PIECES
        whole, culled = bounds["whole"], bounds["culled"]
        dtype = bounds["zlo"].dtype
        dlen = bounds["frame"][1]
        r = ph.batch_iterate(whole, culled)
        best = jnp.clip(jnp.floor(r.t * n).astype(jnp.int32), 0, n - 1)  # its piece
        at_best = jnp.arange(n, dtype=jnp.int32)[:, None] == best[None]  # (n, P)
        # a hit on a piece the cheap tests rule out lies off the tube: not a hit
        found = r.found & jnp.any(at_best & bounds["near"], axis=0)
        return dict(
            evals=r.evaluations,  # (P,): the whole curve's cone evaluations
            phantoms=r.phantoms,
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
        `variations` and each pair's scaling `inv`, and `state` with `todo` (the pieces in
        doubt) and the candidate dropped where its piece is certified root-free."""
        n = _PIECES
        near, frame = bounds["near"], bounds["frame"]
        q, dlen = frame[0], frame[1]
        n_pairs = near.shape[-1]
        need = near
        if state is not None:
            need = near & ((bounds["zlo"] / dlen < state["s_best"]) | state["at_best"])
        inv = _pair_scale(q, bounds["whole"].rr)
        flat = lambda x: x.reshape(x.shape[:-2] + (n * n_pairs,))
        size = bounds["size"]

        def cert(lane):
            # one output (live in bit 0, the sign variations above it): XLA emits a loop
            # fusion per output and copies G's formation into each
            at = _take_at(lane % n_pairs)
            q, r = _lane_pieces(lane, bounds["whole"])
            u = at(inv)
            own = _own_band(q, r, u, at(size), self.band)
            live, variations, _ = vm(piece_certificate)(q, r, u, own)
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
        code = map_live(cert, flat(need), (), 0, block=self.block // 2, with_index=True)
        live = need & ((code & 1) != 0).reshape((n, n_pairs))
        variations = (code >> 1).reshape((n, n_pairs))
        cert = dict(bounds, live=live, variations=variations, inv=inv)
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
        so refined they would not reach the fallback either (`fallback_pending`). Where the
        pair has a phantom hit, a sub-piece whose crossings all lie beyond its depth is
        root-free for this purpose (`beyond_coefficients`)."""
        n = _PIECES
        todo = self.fallback_pending(cert, state)  # on the certificate's depth bounds
        n_pairs = todo.shape[-1]
        margin = cert["margin"]  # (P,)
        found = state["found"]
        # the best hit's ray-frame depth (0 where none: no inf in the product)
        z_best = jnp.where(found, state["s_best"], 0) * cert["frame"][1]
        # every (piece, pair) a lane, piece-major: the lane's piece is formed inside the
        # block and the per-pair fields gathered by the lane's pair index

        def refine(lane):
            at = _take_at(lane % n_pairs)
            q, r = _lane_pieces(lane, cert["whole"])
            inv = at(cert["inv"])
            # the piece's own band: a sub-piece beyond it holds no root of G outside its
            # coefficients' roundoff, and the fallback's exact solve, whose band on the
            # piece is no larger (`_piece_band`), would find none there either (tested:
            # tests/test_certified.py)
            own = _own_band(q, r, inv, at(cert["size"]), self.band)
            _, _, g = vm(piece_certificate)(q, r, inv, own)
            back = self.band if self.cull_backfaces else 0.0
            # the depth certificate at the best hit's depth (none: nothing beyond it)
            valid = at(found)
            h, h_tol = vm(functools.partial(beyond_coefficients, band=self.band))(
                q, inv, at(z_best), at(cert["size"]))

            def one(g, own, q, r, margin, h, h_tol, valid):
                return refine_piece(g, own, q, r, margin, band=back, beyond=(h, h_tol, valid))

            # only the depth bound: +inf exactly where no sub-piece may hold a root (the
            # bounds of finite coordinates are finite), so it also says `live`; as two
            # outputs, XLA copied the whole refinement into each one's loop fusion
            # (measured: 2 x 18 ms on 65536 general float32 pairs)
            return vm(one)(g, own, q, r, at(margin), h, h_tol, valid)[1]

        zlo = map_live(refine, todo.reshape(-1), (), jnp.inf, block=self.block // 4,
                       with_index=True).reshape((n, n_pairs))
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
        culled, frame = cert["culled"], cert["frame"]
        q, dlen, zmin, zmax, tiny = frame
        evals, phantoms = state["evals"], state["phantoms"]
        exact = Exact(cull_backfaces=self.cull_backfaces)
        s_best, t_best = state["s_best"], state["t_best"]
        piece_best, endpoint = state["piece_best"], state["endpoint"]

        # every pending (pair, piece) is one lane of Exact's own batch schedule, gathered
        # into blocks (over_live_blocks): the cost follows the number of pending pieces. A lane's
        # ray and world piece are built inside its block from the pair index (no n-fold
        # copies of the rays or world pieces of every pair)
        pend = self.fallback_pending(cert, state).reshape(-1)  # piece-major, as _to_lanes
        ray = tuple(map(lax.stop_gradient, (o, d, tmin, tmax, points, radii)))

        # blocks of 1024 lanes (992) in float32, 512 (480) in float64: its chunks of 8192 pairs
        # per device leave ~280 pending pieces ("general"), and a float64 lane costs more
        # (measured, 65536 pairs, 2 host devices, interleaved, same bits: float64 1.02-1.03x
        # "general" and "hits"; float32 0.99x, so 1024 stays there)
        fallback_block = 512 if dtype == jnp.float64 else 1024

        def solve(lane):
            pair, piece = lane % n_pairs, lane // n_pairs
            at = lambda x: jnp.take(x, pair, axis=-1, mode="clip")
            o_, d_, tmin_, tmax_, p_, r_ = map(at, ray)
            # the block's padding (lane index n P) gets an empty ray interval: Exact's box
            # cull ends it before any isolation step (it repeated the last pending piece's
            # whole solve)
            tmax_ = jnp.where(lane < n * n_pairs, tmax_, -jnp.inf)
            t0 = piece.astype(dtype) / n
            t1 = (piece + 1).astype(dtype) / n
            pw = vm(bz.cubic_subsegment)(p_, t0, t1)  # (4, 3, block) world piece
            rw = vm(bz.cubic_subsegment)(r_, t0, t1)  # (4, block)
            h = exact.batch_kernel(o_, d_, tmin_, tmax_, pw, rw)
            return h.hit, h.s, h.t, h.iterations, h.result == RESULTS.successful

        # each block's answers go straight into per-pair carries (no (n P,) outputs: with
        # them the float64 program's temporaries at 32768 pairs per device were 31.2 MiB,
        # within 1 MiB of the 32 MiB above which glibc's malloc maps every block afresh,
        # `_memory._PREFERRED_SMALLER`; 26.6 MiB without them). A
        # pair's pending pieces come in lane order, piece-major, so in increasing piece
        # order: a crossing replaces the pair's best only when strictly nearer than the best
        # of the blocks before, and within a block the nearest, on the lowest piece, wins
        # (`argmin` over the pieces, as before)
        none = jnp.int32(n)
        carry = (jnp.full((n_pairs,), jnp.inf, dtype), jnp.full((n_pairs,), none),
                 jnp.zeros((n_pairs,), dtype), jnp.zeros((n_pairs,), jnp.int32),
                 jnp.zeros((n_pairs,), bool))

        def block(idx, carry):
            s_fb, piece_fb, t_fb, steps, failed = carry
            valid = idx < n * n_pairs  # the block's padding (index n P) holds no piece
            pair = jnp.where(valid, idx % n_pairs, n_pairs)  # n_pairs: dropped by the scatters
            piece = idx // n_pairs
            hk, sk, tk, k, ok = lax.optimization_barrier(solve(lax.optimization_barrier(idx)))
            s_lane = jnp.where(valid & hk, sk, jnp.inf)
            at = _take_at(pair)
            s_new = s_fb.at[pair].min(s_lane, mode="drop")
            wins = valid & hk & (s_lane == at(s_new)) & (s_lane < at(s_fb))
            low = jnp.full((n_pairs,), none).at[pair].min(jnp.where(wins, piece, none),
                                                          mode="drop")
            pick = wins & (piece == at(low))
            t_fb = t_fb.at[jnp.where(pick, pair, n_pairs)].set(tk, mode="drop")
            piece_fb = jnp.where(low < none, low, piece_fb)
            steps = steps.at[pair].add(k, mode="drop")
            failed = failed.at[pair].max(valid & ~ok, mode="drop")
            return s_new, piece_fb, t_fb, steps, failed

        s_fb, piece_fb, t_fb, steps, failed = over_live_blocks(pend, fallback_block, carry, block)
        better = s_fb < s_best
        s_best = jnp.where(better, s_fb, s_best)
        t_best = jnp.where(better, (piece_fb.astype(dtype) + t_fb) / n, t_best).astype(dtype)
        piece_best = jnp.where(better, piece_fb, piece_best)
        endpoint = jnp.where(better, 2, endpoint)
        complete = ~failed
        found = jnp.isfinite(s_best)

        def finish(found, s_best, t_best, piece_best, endpoint, steps, complete, evals,
                   phantoms, culled, q, dlen, zmin, zmax, tiny, o, d, points, radii):
            found, s_best, t_best, kind = ph._with_caps(
                q, lax.stop_gradient(radii), zmin, zmax, tiny, found, s_best, t_best,
                to_s=1 / dlen, allowed=~culled,
            )
            iterations = jnp.where(culled, 0, evals + n + steps)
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
                phantom_steps=jnp.where(culled, 0, phantoms),
                endpoint=endpoint,
                piece=piece_best,
            )

        return vm(finish)(found, s_best, t_best, piece_best, endpoint, steps, complete, evals,
                          phantoms, culled, q, dlen, zmin, zmax, tiny, o, d, points, radii)

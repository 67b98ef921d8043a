"""The phantom ray / curve intersector.

Reference: A. Reshetov and D. Luebke, "Phantom Ray-Hair Intersector", Proc. ACM Comput.
Graph. Interact. Tech. 1(2), Article 34 (HPG 2018), doi:10.1145/3233307.

What the code follows (section numbers of the paper; see also reference/algorithms.md):

- Ray-centric frame (Sec. 4): the ray origin moves to 0 and the unit direction to +z, so the
  ray is the z axis and z is the distance along it. The four control points are transformed
  once.
- Ray-cone intersection (Appendix A): at the current t the swept volume is replaced by the
  tangential cone with base centre c0 = c(t), axis cd = c'(t) (not normalised), base radius
  r = r(t) and slant dr = r'(t) per unit t. With ddd = cd.x^2 + cd.y^2, dp = |c0.xy|^2,
  cdd = c0.xy . cd.xy, cxd = c0.x cd.y - c0.y cd.x, the near root of
  a - 2 b s + c s^2 = 0,  c = ddd,  b = cd.z (r dr - cdd),
  a = 2 r dr cdd + cxd^2 - |cd|^2 r^2 + dp cd.z^2
  is the ray-cone hit at depth c0.z + s, and dt = (s cd.z - cdd) / |cd|^2 is its signed
  distance from the base plane in units of t. The dr^2 term is dropped (the paper's
  KEEP_DR2 = 0).
- Phantom hits (Sec. 3): det = b^2 - a c <= 0 means the ray misses the cone; s = b / c is
  where the padded cone would touch it. Such a step keeps dt(t) continuous but is never a hit.
- Iteration (Sec. 4): start at the endpoint nearer the ray origin; t += clamp(dt, -0.5, 0.5);
  once dt changes sign, regula falsi on the bracket with a bisection every 4th iteration;
  accept when det > 0, |dt| < 5e-5 and the hit lies in (tmin, tmax); give up when t leaves
  [0, 1] or the cap is reached, then restart from the other endpoint.
- Culling (talk slides): the ray line against the curve's enclosing cylinder, axis through
  ((w0 + w3)/2 + c(1/2))/2 along w3 - w0, radius = a bound on the distance of the control
  polygon from that axis plus the maximum radius. We add the ray-space bounding box of the
  control points padded by the radius, which is what a BVH leaf test would give.
- Pre-splitting (Sec. 5): `splits` pieces by de Casteljau, each with the skip rule
  dt(t1) < 0 and dt(t2) > 0 => no entry root in the piece. (On its own the rule saves
  no work: those are exactly the pieces where both starts step out of [0, 1] at once. On a
  whole, curved segment such a piece can still hold a hit, which is why the paper splits
  into 8: splits=1 misses 0.85% of the exact hits of the "general" family in
  tests/test_agreement.py (seed 11) and 1.6% in paper_repro's failure_cases run, splits=8
  none and 0.06%; `certified=True` none. See the README.)

Deliberate departures, each named:

- The near root is computed without cancellation: s = a / (b + sqrt(det)) when b > 0,
  (b - sqrt(det)) / c otherwise (the two are equal in exact arithmetic). The paper's form
  loses all digits in float32 when the ray is nearly parallel to the cone axis (c -> 0).
- A converged root is also required to face the ray (cone normal . d < 0), so a ray that
  starts inside the tube never reports its inner wall (CONTRACT.md's back-face culling).
- A zero tangent (w1 == w0, say) is replaced by the chord w3 - w0, as pbrt-v4 does.
- The iterate that decides the answer is the last cone: the reported t is t + dt and s is the
  cone hit, both within the tolerance of the true root; the derivative is re-attached at
  that point by the implicit function theorem (`_geometry.implicit_root`).

Bibtex:

    @article{reshetov2018phantom,
      author  = {Reshetov, Alexander and Luebke, David},
      title   = {Phantom Ray-Hair Intersector},
      journal = {Proc. ACM Comput. Graph. Interact. Tech.},
      volume  = {1}, number = {2}, articleno = {34}, year = {2018},
      doi     = {10.1145/3233307}}
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _bezier as bz
from . import _geometry as geo
from . import _lanes as lanes
from ._base import AbstractMethod, register
from ._frame import box_misses_scalars as _box_misses, flat_cap, frame_scalars
from ._schedule import batch_minor as vm, run_lanes
from ._types import RESULTS

_NORMALS = ("exact", "cone", "radial")

# -- the ray-cone evaluation ------------------------------------------------------------------


def _bezier3(p0, p1, p2, p3, t):
    """Value and derivative of a cubic Bezier at `t` by de Casteljau (works on scalars or rows)."""
    u = 1 - t
    a = u * p0 + t * p1
    b = u * p1 + t * p2
    c = u * p2 + t * p3
    a = u * a + t * b
    b = u * b + t * c
    return u * a + t * b, 3 * (b - a)


class ConeEval(eqx.Module):
    """One ray-cone evaluation in the ray-centric frame (the ray is the +z axis)."""

    depth: jax.Array  # ray-frame depth of the (near or phantom) cone hit (not Hit.s's units)
    dt: jax.Array  # signed distance of that hit from the cone's base plane, in units of t
    det: jax.Array  # discriminant b^2 - a c: > 0 where the ray meets the cone
    real: jax.Array  # det > 0: a real hit, not a phantom one
    facing: jax.Array  # the cone's outward normal at the hit faces the ray


def cone_eval(q, rr, t, tiny, near_only: bool = True) -> ConeEval:
    """Intersect the ray (the +z axis) with the tangential cone of the curve `q`, `rr` at `t`.

    Paper, Appendix A, written on scalars: every quantity below is one number per lane, so
    under `vmap` it is one contiguous vector and XLA fuses the whole evaluation.

    **Arguments:**

    - `q`: `(4, 3)` control points in the ray-centric frame (an array, or 4 tuples of 3
      scalars as the batch kernel keeps them); `rr`: `(4,)` radius coefficients.
    - `t`: the curve parameter of the cone's base.
    - `tiny`: a squared length below which a tangent counts as zero.
    - `near_only`: False lets a ray that starts inside the cone take the far root
      (used with `cull_backfaces=False`).

    **Returns:** a `ConeEval`.
    """
    c0x, cdx = _bezier3(q[0][0], q[1][0], q[2][0], q[3][0], t)
    c0y, cdy = _bezier3(q[0][1], q[1][1], q[2][1], q[3][1], t)
    c0z, cdz = _bezier3(q[0][2], q[1][2], q[2][2], q[3][2], t)
    # a zero tangent (w1 == w0 at t = 0, say) is replaced by the chord, as pbrt-v4 does
    zero_tangent = ~(cdx * cdx + cdy * cdy + cdz * cdz > tiny)
    cdx = jnp.where(zero_tangent, q[3][0] - q[0][0], cdx)
    cdy = jnp.where(zero_tangent, q[3][1] - q[0][1], cdy)
    cdz = jnp.where(zero_tangent, q[3][2] - q[0][2], cdz)
    r, dr = _bezier3(rr[0], rr[1], rr[2], rr[3], t)

    ddd = cdx * cdx + cdy * cdy
    dp = c0x * c0x + c0y * c0y
    cdd = c0x * cdx + c0y * cdy
    cxd = c0x * cdy - c0y * cdx
    cd2 = ddd + cdz * cdz
    c = ddd
    b = cdz * (r * dr - cdd)
    a = 2 * r * dr * cdd + cxd * cxd - cd2 * r * r + dp * cdz * cdz
    det = b * b - a * c
    real = det > 0
    sq = jnp.sqrt(jnp.maximum(det, 0))
    safe_c = jnp.maximum(c, tiny)
    # the near root without cancellation (the paper's (b - sq) / c loses every digit in
    # float32 when the ray is nearly parallel to the axis, c -> 0); the far root likewise
    den_p = jnp.where(b + sq == 0, 1, b + sq)
    s_near = jnp.where(b > 0, a / den_p, (b - sq) / safe_c)
    if near_only:
        s = s_near
    else:
        den_m = jnp.where(b - sq == 0, -1, b - sq)
        s_far = jnp.where(b > 0, (b + sq) / safe_c, a / den_m)
        # origin inside the cone (near root behind it): the far root is the first crossing
        s = jnp.where(c0z + s_near > 0, s_near, s_far)
    s = jnp.where(real, s, b / safe_c)  # phantom: where the padded cone touches the ray
    cd2_safe = jnp.maximum(cd2, tiny)
    dt = (s * cdz - cdd) / cd2_safe
    # cone normal at the hit: w = hit - c0 = (-c0x, -c0y, s); its part off the axis is
    # w - dt cd, and n . z = cd2 (w - dt cd)_z / |w - dt cd| - dr cd_z (a positive factor
    # dropped). Facing the ray (which runs along +z) means n_z < 0.
    wx, wy, wz = -c0x - dt * cdx, -c0y - dt * cdy, s - dt * cdz
    wl = jnp.maximum(jnp.sqrt(wx * wx + wy * wy + wz * wz), jnp.sqrt(tiny))
    facing = cd2 * wz < dr * cdz * wl
    return ConeEval(depth=c0z + s, dt=dt, det=det, real=real, facing=facing)


# -- early-outs --------------------------------------------------------------------------------


def _enclosing_cylinder_misses(q, rmax):
    """The slides' early-out: does the ray line miss the curve's enclosing cylinder?

    Axis through ((w0 + w3)/2 + c(1/2))/2 along w3 - w0; radius the largest distance of a
    control point from the axis (which bounds the curve's, by the convex hull) plus `rmax`.
    Written on scalars (no small matrix products: under vmap they become slow batched dots).
    """
    ax, ay, az = q[3][0] - q[0][0], q[3][1] - q[0][1], q[3][2] - q[0][2]
    a2 = ax * ax + ay * ay + az * az
    ok_axis = a2 > 0
    inv = 1 / jnp.sqrt(jnp.where(ok_axis, a2, 1))
    ax, ay, az = ax * inv, ay * inv, az * inv
    p = []
    for j in range(3):
        mid, _ = _bezier3(q[0][j], q[1][j], q[2][j], q[3][j], 0.5)
        p.append(0.5 * (0.5 * (q[0][j] + q[3][j]) + mid))
    perp2 = []
    for i in range(4):
        rx, ry, rz = q[i][0] - p[0], q[i][1] - p[1], q[i][2] - p[2]
        along = rx * ax + ry * ay + rz * az
        perp2.append(rx * rx + ry * ry + rz * rz - along * along)
    perp2 = jnp.maximum(jnp.maximum(perp2[0], perp2[1]), jnp.maximum(perp2[2], perp2[3]))
    rcyl = jnp.sqrt(jnp.maximum(perp2, 0)) + rmax
    # ray line (z axis through 0) vs axis line: |(0 - p) . (ez x axis)| / |ez x axis|
    dl = p[0] * ay - p[1] * ax
    return ok_axis & (dl * dl > rcyl * rcyl * (ax * ax + ay * ay))


def hull_apart(px, py, r):
    """Is the origin of the xy plane outside the hull of the 4 points (`px[j]`, `py[j]`) and
    farther than `r` from it? (`_hull_misses`' test of one piece; every control point and
    every segment between two of them, the hull's edges among the 6, farther than `r`, by
    squared distances without a division, and the origin in none of the 4 triangles.)"""
    r2 = r * r
    far = _fold(jnp.logical_and, [x * x + y * y > r2 for x, y in zip(px, py)])
    cross = {}
    for j in range(4):
        for m in range(j + 1, 4):
            ex, ey = px[m] - px[j], py[m] - py[j]
            along = px[j] * ex + py[j] * ey  # the nearest point is inside the segment
            ee = ex * ex + ey * ey  # iff -ee < along < 0
            c = px[j] * ey - py[j] * ex  # (its distance is then |c| / |e|)
            far = far & ((along >= 0) | (-along >= ee) | (c * c > r2 * ee))
            cross[j, m] = px[j] * py[m] - py[j] * px[m]
    sign = lambda j, m: cross[j, m] if j < m else -cross[m, j]
    inside = None
    for u, v, w in ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)):
        s1, s2, s3 = sign(u, v), sign(v, w), sign(w, u)
        tri = ((s1 >= 0) & (s2 >= 0) & (s3 >= 0)) | ((s1 <= 0) & (s2 <= 0) & (s3 <= 0))
        inside = tri if inside is None else inside | tri
    return far & ~inside


def _hull_misses(q, rr, size, tol: float, k: int):
    """Does the ray line miss the curve by the hull of each of its `k` equal pieces? A sound
    early-out for misses, tighter than the enclosing cylinder.

    The swept circle of radius r(t) around c(t) lies in the ball of that radius, so the ray
    (the z axis of the ray frame) can meet the piece on [a, b] only where the xy projection
    of c(t) comes within r(t) of the origin. c(t) on the piece lies in the convex hull of
    the piece's de Casteljau control points (`_bezier.halve_cubic`, log2 k times) and r(t)
    is at most the largest of its radius coefficients, so the piece holds no hit when the
    origin is outside the xy hull of its 4 control points and farther from it than that
    radius (`hull_apart`). The radius is padded for roundoff and for the iteration's tolerance: by
    2^-10 of itself, 64 eps times the size of the ray-frame coordinates, and 3 tol times the
    longest leg of the curve's polygon in xy (an accepted cone hit may lie up to tol in t
    beyond an end, where |c'| = 3 legs; the same term covers the cone's second-order
    departure from the tube within tol of its base while a leg is below ~1/tol radii), so
    a pair it culls has no hit that the iteration or `Exact` could accept
    (tests/test_phantom.py checks this against both on every family and on grazing rays).

    **Arguments:** `q`, `rr`: the curve in the ray frame (4 tuples (x, y, z) and 4 radius
    coefficients, scalars under vmap); `size`: the largest |coordinate| plus the largest
    radius (`Phantom.pair_pieces`'s); `tol`: the iteration's tolerance in t; `k`: pieces, a
    power of two (halvings share their work: measured 1.04x over blossoms at each knot where
    nothing is culled).
    **Returns:** bool, True where no piece can hold a hit.
    """
    dtype = rr[0].dtype
    xs, ys = [p[0] for p in q], [p[1] for p in q]
    legs = [jnp.abs(xs[i + 1] - xs[i]) + jnp.abs(ys[i + 1] - ys[i]) for i in range(3)]
    pad = 64 * jnp.finfo(dtype).eps * size + 3 * tol * _fold(jnp.maximum, legs)
    miss = None
    for px, py, pr in bz.halvings((xs, ys, list(rr)), k):  # de Casteljau halvings
        r = _fold(jnp.maximum, pr)
        piece = hull_apart(px, py, r + r * (2.0**-10) + pad)
        miss = piece if miss is None else miss & piece
    return miss


def _fold(op, xs):
    return functools.reduce(op, xs)


# -- the iteration state of one piece ----------------------------------------------------------
#
# Few fields is speed: under vmap every field of the state is one vector that each step
# reads and writes (XLA on CPU emits about one loop fusion per updated field). So the state
# holds only what the next step cannot derive:
#
# - the last cone evaluated, as its base parameter `t` and its step `dt`; the depth of its hit
#   is recomputed once when the loop ends (one evaluation instead of a field per step);
# - the other end of the bracket, `t_far` / `dt_far` (the current point is always one end of
#   a regula-falsi bracket, so the bracket is two numbers, not four);
# - two int32 bit fields, `status` and `counts`, laid out below.
#
# The start at the other endpoint re-evaluates that endpoint's cone when it begins instead of
# carrying it through the first start (bit-identical: the same evaluation of the same input).

# the flags are int32 scalars, not Python ints: under jax_enable_x64 a Python int makes
# every `jnp.where(c, FLAG, 0)` an int64 lane array
_K_BITS = 12  # steps taken in the current start: bits 0-11 (max_iterations < 4096)
_K_MASK = np.int32((1 << _K_BITS) - 1)
_PHASE_SHIFT = 12  # bits 12-13: 0 = start at the nearer end, 1 = at the other end, 2 = decided
_BRACKETED = np.int32(1 << 14)  # a sign change of dt has been seen: regula falsi / bisection
_CUR_IS_B = np.int32(1 << 15)  # the current point is the bracket's second end (the order of the formula)
_DEAD = np.int32(1 << 16)  # the last cone has |dt| < tol but may not be reported: give up next step
_FOUND = np.int32(1 << 17)  # decided with a hit at (t + dt, cone depth at t)
_SECOND = np.int32(1 << 18)  # the hit came from the start at the other end
_CAPPED = np.int32(1 << 19)  # a start ended on the iteration cap
_PHANTOM_SHIFT = 16  # counts: evaluations in bits 0-15, phantom evaluations in bits 16-31


def _phase(status):
    return (status >> _PHASE_SHIFT) & 3


def _flag(status, bit):
    return (status & bit) != 0


class _Iterate(eqx.Module):
    """The phantom iteration of one piece (one lane under vmap); see the comment above."""

    t: jax.Array
    dt: jax.Array
    t_far: jax.Array
    dt_far: jax.Array
    status: jax.Array
    counts: jax.Array


class _Piece(eqx.Module):
    """What a piece's iteration reads and never writes (one lane under vmap)."""

    q: tuple  # control points in the ray frame: 4 tuples (x, y, z) of scalars
    rr: tuple  # 4 radius coefficients
    zmin: jax.Array  # the ray interval in ray-frame depth
    zmax: jax.Array
    tiny: jax.Array  # squared length below which a tangent counts as zero


class _PieceResult(eqx.Module):
    found: jax.Array
    t: jax.Array  # on the piece, in [0, 1]
    depth: jax.Array  # ray-frame depth (Hit.s is in units of |d|: depth / |d|)
    second: jax.Array
    evaluations: jax.Array
    phantoms: jax.Array
    capped: jax.Array


@register("phantom")
class Phantom(AbstractMethod):
    """The phantom intersector (Reshetov and Luebke 2018).

    **Arguments (all static):**

    - `splits`: pre-split each curve into this many pieces (de Casteljau) and skip the pieces
      whose endpoint steps show no entry root. The paper uses 8. Default 1.
    - `max_iterations`: cap on ray-cone evaluations per endpoint start (< 4096). Default 40.
    - `tol`: accept when |dt| < tol (in units of the piece's t). Default 5e-5 (the paper's).
    - `clamp`: steps are clamped to [-clamp, clamp]. Default 0.5.
    - `bisect_every`: inside a bracket, every n-th step bisects instead of regula falsi.
      Default 4; 0 disables bisection (an ablation).
    - `culling`: test the enclosing cylinder and the ray-space box first, and (with `hull`)
      the hull test below. Default True.
    - `hull`: with `culling`, a pair whose ray line passes farther than the radius from the
      xy hull of each of `hull` (0 or a power of two) equal de Casteljau pieces of the
      curve (in the ray frame, padded for roundoff and for `tol`: `_hull_misses`) is
      answered as a miss before any iteration. Sound: it culls no hit of the iteration or
      of `Exact` (tested on every family and on grazing rays against both); only the
      counters of the pairs it culls change (`iterations` 0, as for the cylinder's, instead
      of the ~13 cone evaluations a near miss takes, and a miss that hit the iteration cap
      reports `successful`). The paper has no such test (its early-out is the enclosing
      cylinder), so experiments/convergence_counts.py, which counts the paper's iteration,
      sets 0. Default 8: on issue 9's rays at one bent curve it culls 35% of the rays (72%
      of the misses) and `pj.intersect` runs 1.12-1.16x faster, on 2^18 "general" pairs
      1.20-1.28x (docs/speed.md, session 32); 0 turns it off.
    - `endcaps`: add flat caps at t = 0 and t = 1. Default False.
    - `normal`: "exact" (swept-circle normal, default), "cone" or "radial".
    - `cull_backfaces`: default True; False lets a ray starting inside a cone take its far
      root, so the inner wall can be reported.
    - `first_pass`: batch scheduling only (answers do not depend on it): steps per round
      between two gatherings of the lanes still running (`_schedule.run_lanes`). Default 10
      (measured, float32, CPU seconds, medians of 5 interleaved in one process, load ~6-7:
      6 -> 10 is 1.1x on 2^19 rays at one bent curve and 1.2x on 65536 "general" pairs at
      splits=8; on "general" at splits=1 within the noise, 0.9-1.1x over three runs; 12 and
      16 no better).
    - `block`: batch scheduling only: lanes are stepped `block` at a time, so a block's
      state stays in cache. Default 4096: the rounds after the first few hold a few
      thousand running lanes or fewer, and each still steps whole blocks (measured, 65536
      float32 "general" pairs, one run at load ~9: 16384 -> 4096 is 1.46x less CPU time with
      splits=1, 1.08x with splits=4; 2048 no better). A multiple of 512 lanes is stepped as
      32 lanes fewer (4096 as 4064: `_schedule.block_size`; the fields of such a block
      alias in the L1 cache; 1.2-1.25x for this kernel, answers equal).
    - `tail`: batch scheduling only: on a batch of two blocks or more, the running lanes
      beyond the last full block of a round are stepped `tail` at a time (`run_lanes`'s
      `tail`), so the last rounds, with a few hundred lanes left, step a block of ~1000
      lanes instead of a block of ~4000 mostly padding. Default 1024 (stepped as 992);
      0 (or a `tail` of `block` or more) steps whole blocks only. Answers equal (bit for
      bit); the step then compiles for both sizes (batches of fewer than two blocks, such
      as the scene traversal's 4096-pair kernel calls, have no tail). Measured against 0,
      interleaved, float32, 2026-12-21: `batch_kernel` on 65536 pairs, one device,
      0.97-1.11x in four runs (three at 1.09x or more); `pj.intersect` on 2^18-2^20 pairs,
      two host devices, 1.03-1.12x in four runs.
    - `certified`: never hide a root: the `CertifiedPhantom` method (`_certified.py`) with
      these settings. Default False.

    **Returns** (from `pj.intersect`): a `Hit`; `iterations` counts ray-cone evaluations,
    `phantom_steps` those with det <= 0, `endpoint` which start succeeded.
    """

    wide_vectors = True  # answers bit-identical with pj.compiler_options() (AbstractMethod)

    splits: int = eqx.field(default=1, static=True)
    max_iterations: int = eqx.field(default=40, static=True)
    tol: float = eqx.field(default=5e-5, static=True)
    clamp: float = eqx.field(default=0.5, static=True)
    bisect_every: int = eqx.field(default=4, static=True)
    culling: bool = eqx.field(default=True, static=True)
    hull: int = eqx.field(default=8, static=True)
    endcaps: bool = eqx.field(default=False, static=True)
    normal: str = eqx.field(default="exact", static=True)
    cull_backfaces: bool = eqx.field(default=True, static=True)
    certified: bool = eqx.field(default=False, static=True)
    first_pass: int = eqx.field(default=10, static=True)
    block: int = eqx.field(default=4096, static=True)
    tail: int = eqx.field(default=1024, static=True)

    def __check_init__(self):
        if not (isinstance(self.splits, int) and self.splits >= 1):
            raise ValueError(f"splits must be an int >= 1, got {self.splits!r}")
        if not (isinstance(self.max_iterations, int) and 1 <= self.max_iterations <= _K_MASK):
            raise ValueError(
                f"max_iterations must be an int in [1, {_K_MASK}], got {self.max_iterations!r}"
            )
        if not self.tol > 0:
            raise ValueError(f"tol must be > 0, got {self.tol!r}")
        if not (isinstance(self.hull, int) and not isinstance(self.hull, bool) and self.hull >= 0
                and self.hull & (self.hull - 1) == 0):
            raise ValueError(f"hull must be 0 or a power of two, got {self.hull!r}")
        if not self.clamp > 0:
            raise ValueError(f"clamp must be > 0, got {self.clamp!r}")
        if not (isinstance(self.bisect_every, int) and self.bisect_every >= 0):
            raise ValueError(f"bisect_every must be an int >= 0, got {self.bisect_every!r}")
        if self.normal not in _NORMALS:
            raise ValueError(f"normal must be one of {_NORMALS}, got {self.normal!r}")
        if not (isinstance(self.first_pass, int) and self.first_pass >= 0):
            raise ValueError(f"first_pass must be an int >= 0, got {self.first_pass!r}")
        if not (isinstance(self.block, int) and self.block >= 1):
            raise ValueError(f"block must be an int >= 1, got {self.block!r}")
        if not (isinstance(self.tail, int) and self.tail >= 0):
            raise ValueError(f"tail must be an int >= 0, got {self.tail!r}")

    # -- one piece: the public per-piece interface (also used by CertifiedPhantom) ------------

    def _cone(self, piece: _Piece, t) -> ConeEval:
        return cone_eval(piece.q, piece.rr, t, piece.tiny, self.cull_backfaces)

    def _accepts(self, piece: _Piece, t, h: ConeEval):
        """The stopping rule: a real, facing cone hit within tol of its base, in range."""
        tol = self.tol
        t_root = t + h.dt
        return (
            (jnp.abs(h.dt) < tol)
            & h.real
            & ((h.facing | (not self.cull_backfaces)))
            & (h.depth > piece.zmin)
            & (h.depth < piece.zmax)
            & (t_root >= -tol)
            & (t_root <= 1 + tol)
        )

    def piece_start(self, piece: _Piece, skip, skip_rule: bool = True) -> _Iterate:
        """Evaluate both endpoint cones, apply the skip rule and decide on the nearer end.

        `skip` (bool) marks a piece decided beforehand (culled, or certified empty);
        `skip_rule` (static) False runs every piece not so marked (the certified mode,
        whose certificate replaces the paper's heuristic rule and the piece bounds).
        """
        dtype = piece.zmin.dtype
        e0 = self._cone(piece, jnp.zeros((), dtype))
        e1 = self._cone(piece, jnp.ones((), dtype))
        if skip_rule:
            skip = skip | ((e0.dt < 0) & (e1.dt > 0))  # the paper's rule: no entry root here
        if self.culling and skip_rule:
            skip = skip | _box_misses(piece.q, _fold(jnp.maximum, piece.rr), piece.zmin, piece.zmax)
        near_is_0 = piece.q[0][2] <= piece.q[3][2]
        t = jnp.where(near_is_0, 0, 1).astype(dtype)
        first = jax.tree_util.tree_map(lambda a, b: jnp.where(near_is_0, a, b), e0, e1)
        accept = ~skip & self._accepts(piece, t, first)
        dead = jnp.abs(first.dt) < self.tol
        phase = jnp.where(skip | accept, 2, 0).astype(jnp.int32)
        status = (phase << _PHASE_SHIFT) | jnp.where(accept, _FOUND, 0) | jnp.where(dead & ~accept, _DEAD, 0)
        phantoms = (~e0.real).astype(jnp.int32) + (~e1.real).astype(jnp.int32)
        counts = (2 + (phantoms << _PHANTOM_SHIFT)).astype(jnp.int32)
        return _Iterate(t=t, dt=first.dt, t_far=t, dt_far=first.dt, status=status.astype(jnp.int32), counts=counts)

    def piece_step(self, it: _Iterate, piece: _Piece) -> _Iterate:
        """One ray-cone evaluation of one piece; a decided piece is returned unchanged.
        (`_step` below, without the kind of step it took.)"""
        return self._step(it, piece)[0]

    def _step(self, it: _Iterate, piece: _Piece):
        """`piece_step`, also returning the kind of the step: -1 no evaluation (decided, or
        only given up), 0 the start at the other end, 1 a clamped step, 2 regula falsi,
        3 bisection.

        Order within the step: (1) the next parameter from the bracket or the clamped step,
        (2) give up this start when the last cone was a root we may not report, the next t
        leaves [0, 1], or the cap is reached, and then begin the start at the other end,
        (3) evaluate the cone there, (4) decide on it and update the bracket.
        """
        dtype = it.t.dtype
        clamp = jnp.asarray(self.clamp, dtype)
        every = max(self.bisect_every, 1)
        status = it.status
        phase = _phase(status)
        k = status & _K_MASK
        running = phase < 2
        bracketed = _flag(status, _BRACKETED)
        cur_is_b = _flag(status, _CUR_IS_B)

        # 1. the next parameter: regula falsi / bisection in a bracket, else a clamped step
        ta = jnp.where(cur_is_b, it.t_far, it.t)
        fa = jnp.where(cur_is_b, it.dt_far, it.dt)
        tb = jnp.where(cur_is_b, it.t, it.t_far)
        fb = jnp.where(cur_is_b, it.dt, it.dt_far)
        den = fb - fa
        rf = ta - fa * (tb - ta) / jnp.where(den == 0, 1, den)
        mid = 0.5 * (ta + tb)
        rf_ok = (den != 0) & (rf > jnp.minimum(ta, tb)) & (rf < jnp.maximum(ta, tb))
        bisect_now = (self.bisect_every > 0) & (k % every == every - 1)
        t_bracket = jnp.where(bisect_now | ~rf_ok, mid, rf)
        t_free = it.t + jnp.clip(it.dt, -clamp, clamp)
        t_next = jnp.where(bracketed, t_bracket, t_free)

        # 2. give up this start?
        dead = _flag(status, _DEAD)
        leaves = ~((t_next >= 0) & (t_next <= 1))  # NaN leaves too
        out_of_budget = k + 1 >= self.max_iterations
        give_up = running & (dead | leaves | out_of_budget)
        go_on = running & ~give_up
        restart = give_up & (phase == 0)
        stop = give_up & (phase == 1)
        t_other = jnp.where(piece.q[0][2] <= piece.q[3][2], 1, 0).astype(dtype)

        # 3. evaluate (every lane computes; the result is used where go_on | restart)
        t_eval = jnp.where(go_on, t_next, jnp.where(restart, t_other, it.t))
        h = self._cone(piece, t_eval)
        evaluated = go_on | restart

        # 4. decide on the new cone; keep the bracket
        accept = evaluated & self._accepts(piece, t_eval, h)
        dead_now = (jnp.abs(h.dt) < self.tol) & ~accept
        change = h.dt * it.dt < 0
        new_bracket = go_on & ~bracketed & change
        same_as_a = h.dt * fa > 0  # in a bracket the new point replaces the end of its sign
        replaces_far = bracketed & (same_as_a == cur_is_b)
        far_is_cur = new_bracket | (go_on & replaces_far)
        cur_is_b_new = jnp.where(new_bracket, True, jnp.where(go_on & bracketed, ~same_as_a, cur_is_b))

        new_phase = jnp.where(accept | stop, 2, jnp.where(restart, 1, phase))
        new_k = jnp.where(go_on, k + 1, jnp.where(restart, 0, k))
        s = (new_phase << _PHASE_SHIFT) | new_k
        s = s | jnp.where(jnp.where(restart, False, bracketed | new_bracket), _BRACKETED, 0)
        s = s | jnp.where(cur_is_b_new, _CUR_IS_B, 0)
        s = s | jnp.where(jnp.where(evaluated, dead_now, dead), _DEAD, 0)
        s = s | (status & (_FOUND | _SECOND | _CAPPED))
        s = s | jnp.where(accept, _FOUND, 0) | jnp.where(accept & (restart | (phase == 1)), _SECOND, 0)
        s = s | jnp.where(give_up & out_of_budget & ~dead & ~leaves, _CAPPED, 0)
        counts = it.counts + jnp.where(go_on, 1 + ((~h.real).astype(jnp.int32) << _PHANTOM_SHIFT), 0)
        kind = jnp.where(
            restart, 0,
            jnp.where(go_on, jnp.where(bracketed, jnp.where(bisect_now | ~rf_ok, 3, 2), 1), -1),
        ).astype(jnp.int32)
        return _Iterate(
            t=jnp.where(evaluated, t_eval, it.t),
            dt=jnp.where(evaluated, h.dt, it.dt),
            t_far=jnp.where(far_is_cur, it.t, it.t_far),
            dt_far=jnp.where(far_is_cur, it.dt, it.dt_far),
            status=s.astype(jnp.int32),
            counts=counts.astype(jnp.int32),
        ), kind

    def piece_result(self, it: _Iterate, piece: _Piece) -> _PieceResult:
        """The answer of a decided piece (the hit's depth is its last cone's, recomputed)."""
        found = _flag(it.status, _FOUND)
        h = self._cone(piece, it.t)
        return _PieceResult(
            found=found,
            t=jnp.clip(it.t + it.dt, 0, 1),
            depth=h.depth,
            second=_flag(it.status, _SECOND),
            evaluations=it.counts & 0xFFFF,
            phantoms=it.counts >> _PHANTOM_SHIFT,
            capped=_flag(it.status, _CAPPED),
        )

    @staticmethod
    def piece_running(it: _Iterate):
        return _phase(it.status) < 2

    # -- caps --------------------------------------------------------------------------

    @staticmethod
    def _cap(q, rr, at_end: bool, zmin, zmax, tiny):
        """Flat disk at t = 0 or 1 in the ray-centric frame: (hit, ray-frame depth)."""
        q = jnp.stack([jnp.stack(p) for p in q]) if isinstance(q, tuple) else q
        rr = jnp.stack(rr) if isinstance(rr, tuple) else rr
        t = jnp.ones((), q.dtype) if at_end else jnp.zeros((), q.dtype)
        c = bz.cubic_eval(q, t)
        n = bz.cubic_deriv(q, t)
        n = jnp.where(lanes.norm2(n) > tiny, n, q[3] - q[0])
        ok, u = flat_cap(c, n, bz.cubic_eval(rr, t), outward=1 if at_end else -1, cull=True)
        s = c[2] + u
        return ok & (s > zmin) & (s < zmax), s

    def _with_caps(self, q, radii, zmin, zmax, tiny, found, s_best, t_best, *, to_s=1, allowed=True):
        """Merge the flat caps (when `endcaps`) into the best side hit.

        Cap depths are ray-frame distances; the factor `to_s` converts them to the units of `s_best`.
        **Returns:** `(found, s_best, t_best, kind)`.
        """
        kind = jnp.asarray(geo.SIDE, jnp.int32)
        if not self.endcaps:
            return found, s_best, t_best, kind
        for at_end, k in ((False, geo.CAP0), (True, geo.CAP1)):
            chit, cs = self._cap(q, radii, at_end, zmin, zmax, tiny)
            chit = chit & allowed
            cs = cs * to_s
            better = chit & (cs < jnp.where(found, s_best, jnp.inf))
            found = found | chit
            s_best = jnp.where(better, cs, s_best)
            t_best = jnp.where(better, 1.0 if at_end else 0.0, t_best).astype(tiny.dtype)
            kind = jnp.where(better, k, kind)
        return found, s_best, t_best, kind

    # -- one pair: frame, pieces, and the reduction over pieces -------------------------------

    def pair_pieces(self, o, d, tmin, tmax, points, radii, *, split: bool = True):
        """Per pair: the ray frame, the culling tests and the `splits` pieces (with `split`
        False, the fields of the whole curve that `_split_pieces` cuts).

        **Returns:** `(pieces, culled, frame)` with `pieces` a `_Piece` whose leaves have a
        leading axis of length `splits`, and `frame = (q, dlen, zmin, zmax, tiny)` for the finish.
        """
        dtype = points.dtype
        # the gradient policy of _frame.ray_frame: no derivative through the search
        o, d, tmin, tmax, points, radii = lax.stop_gradient((o, d, tmin, tmax, points, radii))
        _, dlen, q = frame_scalars(o, d, points)
        rr = tuple(radii[i] for i in range(4))
        rmax = _fold(jnp.maximum, rr)
        # with splits > 1 the frame's coordinates and `tiny` are read by the splits x 16
        # coefficients of the pieces (and the per-pair fields copied to each piece): held in
        # memory (`_held`), so those fusions do not each compute the frame again (measured,
        # 65536 general float32 pairs, certified, 2 host devices, interleaved: 76 -> 66 ms;
        # with the pieces cut by `batch_pieces` as well, 61 ms)
        if self.splits > 1:
            held = functools.partial(_held, one=jnp.where(dlen >= 0, 1, 2).astype(dtype))
            q = jax.tree_util.tree_map(held, q)
        size = _fold(jnp.maximum, [jnp.abs(c) for p in q for c in p]) + rmax
        tiny = jnp.square(jnp.finfo(dtype).eps * size) + jnp.finfo(dtype).tiny
        if self.splits > 1:
            tiny = held(tiny)
        zmin, zmax = tmin * dlen, tmax * dlen
        culled = jnp.zeros((), bool)
        if self.culling:
            culled = _enclosing_cylinder_misses(q, rmax) | _box_misses(q, rmax, zmin, zmax)
            if self.hull:
                culled = culled | _hull_misses(q, rr, size, self.tol, self.hull)
        fields = (q, rr, zmin, zmax, tiny)
        if not split:
            return fields, culled, (q, dlen, zmin, zmax, tiny)
        return _split_pieces(*fields, self.splits), culled, (q, dlen, zmin, zmax, tiny)

    def batch_pieces(self, o, d, tmin, tmax, points, radii):
        """`vm(pair_pieces)` (batch-minor arrays, leaves `(splits, ..., pairs)`), the pieces
        cut on the whole batch's arrays rather than inside the vmap.

        Cut inside the vmap, a pair's `splits` values of a coefficient are stacked: under vmap
        a concatenate of `splits` vectors, whose loop fusion picks the operand element by
        element (measured, 65536 general float32 pairs, certified, one device: 32 such
        fusions of 524288 entries, ~0.75 ms each). Cut here, each coefficient is one
        elementwise expression over `(splits, pairs)` arrays, the knots a constant column,
        with the same arithmetic, held in memory (`_held`).
        """
        if self.splits == 1:
            return vm(self.pair_pieces)(o, d, tmin, tmax, points, radii)
        one = functools.partial(self.pair_pieces, split=False)
        fields, culled, frame = vm(one)(o, d, tmin, tmax, points, radii)
        return _split_pieces(*fields, self.splits, held=True), culled, frame

    def pair_finish(self, res: _PieceResult, culled, frame, o, d, points, radii):
        """Reduce a pair's `splits` piece results to its Hit."""
        dtype = points.dtype
        q, dlen, zmin, zmax, tiny = frame
        n = self.splits
        s_piece = jnp.where(res.found, res.depth, jnp.inf)
        best = lanes.argmin(s_piece)
        found = lanes.pick(res.found, best)
        s_best = lanes.pick(s_piece, best)
        t_best = (best.astype(dtype) + lanes.pick(res.t, best)) / n
        found, s_best, t_best, kind = self._with_caps(
            q, lax.stop_gradient(radii), zmin, zmax, tiny, found, s_best, t_best, allowed=~culled
        )
        capped = lanes.any_(res.capped) & ~found
        return geo.make_hit(
            hit=found,
            t=t_best,
            s=s_best / dlen,
            kind=kind,
            o=o,
            d=d,
            points=points,
            radii=radii,
            iterations=jnp.where(culled, 0, lanes.total(res.evaluations)),
            result=jnp.where(capped, np.int32(RESULTS.max_iterations), np.int32(RESULTS.successful)),
            normal_mode=self.normal,
            phantom_steps=jnp.where(culled, 0, lanes.total(res.phantoms)),
            endpoint=lanes.pick(res.second, best).astype(jnp.int32),
            piece=best,
        )

    # -- kernels ---------------------------------------------------------------------------

    def _as_certified(self):
        from ._certified import CertifiedPhantom

        return CertifiedPhantom.from_phantom(self)

    def kernel(self, o, d, tmin, tmax, points, radii):
        if self.certified:
            return self._as_certified().kernel(o, d, tmin, tmax, points, radii)
        pieces, culled, frame = self.pair_pieces(o, d, tmin, tmax, points, radii)
        over = lambda f: jax.vmap(f)
        it = over(self.piece_start)(pieces, jnp.broadcast_to(culled, (self.splits,)))
        it = lax.while_loop(
            lambda it: jnp.any(over(self.piece_running)(it)),
            lambda it: over(self.piece_step)(it, pieces),
            it,
        )
        res = over(self.piece_result)(it, pieces)
        return self.pair_finish(res, culled, frame, o, d, points, radii)

    def iterates(self, o, d, tmin, tmax, points, radii, *, steps: int = 64, piece: int = 0):
        """The iteration of one pair's piece as the kernel runs it, step by step.

        **Returns:** a dict of `(steps + 1,)` arrays: `t` (cone base), `dt`, `det`,
        `depth` (ray-frame depth of the cone hit), `phase` (0 / 1 start, 2 decided), `found`,
        `running`, `kind` (the step that led to the row: 0 a start at an endpoint, 1 a
        clamped step, 2 regula falsi, 3 bisection, -1 no evaluation), `skipped` (the piece
        was decided at its start: culled or by the skip rule); row 0 is the state after the
        start (kind 0), row i after step i. Rows after the piece is decided repeat its final
        state with kind -1. `t_hit` / `depth_hit`: the answer of the piece (where `found`). For figures (experiments/dt_curves.py):
        the sequence the library computes, from one source.
        """
        pieces, culled, _ = self.pair_pieces(o, d, tmin, tmax, points, radii)
        pc = jax.tree_util.tree_map(lambda x: x[piece], pieces)

        def row(it, kind):
            h = self._cone(pc, it.t)
            return dict(
                t=it.t, dt=it.dt, det=h.det, depth=h.depth, phase=_phase(it.status),
                found=_flag(it.status, _FOUND), running=self.piece_running(it), kind=kind,
            )

        it0 = self.piece_start(pc, culled)

        def body(it, _):
            it, kind = self._step(it, pc)
            return it, row(it, kind)

        last, rows = lax.scan(body, it0, None, length=steps)
        first = row(it0, jnp.asarray(0, jnp.int32))
        out = {k: jnp.concatenate([first[k][None], rows[k]]) for k in first}
        res = self.piece_result(last, pc)
        skipped = (_phase(it0.status) == 2) & ~_flag(it0.status, _FOUND)
        return dict(out, skipped=skipped, t_hit=res.t, depth_hit=res.depth, evaluations=res.evaluations)

    def batch_iterate(self, lanes: _Piece, skip) -> _PieceResult:
        """The iteration of every lane (a piece; batch-minor leaves, `skip` marks the lanes
        decided beforehand) in the lane schedule of `batch_kernel`: their results."""
        it = vm(self.piece_start)(lanes, skip)
        # the first round by slices (every lane) only where nearly every lane runs at the
        # start: with the hull test a third of the lanes or more may be culled, and gathering
        # the running ones measured faster (1.05-1.10x on issue 9's rays, 1.07x on general
        # pairs; docs/speed.md, session 32)
        it = run_lanes(vm(self.piece_step), vm(self.piece_running), it, lanes,
                       first_pass=self.first_pass, block=self.block, tail=self.tail,
                       dense_first=self.splits == 1 and not (self.culling and self.hull))
        return vm(self.piece_result)(it, lanes)

    def batch_kernel(self, o, d, tmin, tmax, points, radii):
        """The batch as lanes of pieces, scheduled so a lane's cost follows its own steps.

        Every (pair, piece) is one lane. All lanes start at once (culling, the skip rule,
        the decision on the nearer endpoint); then `_schedule.run_lanes` steps only the
        lanes still running, in rounds of `first_pass` steps, `block` lanes at a time,
        gathering the running lanes to the front before each round. Each lane sees exactly
        the steps of `kernel`, so the answers are those of `vmap(kernel)`.
        """
        if self.certified:
            return self._as_certified().batch_kernel(o, d, tmin, tmax, points, radii)
        pieces, culled, frame = self.batch_pieces(o, d, tmin, tmax, points, radii)
        n_pairs = o.shape[-1]
        n = self.splits
        # lanes: piece-major within the flattened (splits, pairs) axis
        lanes = jax.tree_util.tree_map(_to_lanes, pieces)
        culled_l = jnp.concatenate([culled] * n)  # (materialised: see pair_pieces)
        res = self.batch_iterate(lanes, culled_l)
        res = jax.tree_util.tree_map(lambda x: x.reshape((n, n_pairs)), res)
        return vm(self.pair_finish)(res, culled, frame, o, d, points, radii)


def _split_pieces(q, rr, zmin, zmax, tiny, n: int, held: bool = False) -> _Piece:
    """The `n` equal pieces in t of a curve's fields (`pair_pieces`): leaves `(n, *shape)`
    for fields of shape `shape` (the scalars of one pair, or a batch's `(pairs,)` arrays).

    A piece's control points are the blossoms b(a, a, a), b(a, a, b), b(a, b, b), b(b, b, b)
    at its knots a < b, here with the knots a constant column: one elementwise expression
    per coefficient. The per-pair fields (ray interval, `tiny`) go to every piece as a
    broadcast. With `held`, every leaf is held in memory (`_held`): its consumers (piece
    tests, gathers into lane blocks) read it instead of computing it again.
    """
    if n == 1:  # (the per-pair fields as a stack: the program of plain phantom as it was)
        qs, rs = jax.tree_util.tree_map(lambda x: x[None], (q, rr))
        zmin, zmax, tiny = (jnp.stack([x]) for x in (zmin, zmax, tiny))
        return _Piece(q=qs, rr=rs, zmin=zmin, zmax=zmax, tiny=tiny)
    shape = (n,) + (1,) * jnp.ndim(tiny)
    dtype = tiny.dtype
    knots = np.linspace(0.0, 1.0, n + 1)
    lo, hi = (np.asarray(k, dtype).reshape(shape) for k in (knots[:-1], knots[1:]))
    at = ((lo, lo, lo), (lo, lo, hi), (lo, hi, hi), (hi, hi, hi))
    split = lambda p: tuple(bz.cubic_blossom(p, *u) for u in at)
    cols = [split([q[i][j] for i in range(4)]) for j in range(3)]
    qs = tuple(tuple(cols[j][i] for j in range(3)) for i in range(4))
    bc = lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x))
    piece = _Piece(q=qs, rr=split(list(rr)), zmin=bc(zmin), zmax=bc(zmax), tiny=bc(tiny))
    if held:
        one = bc(jnp.where(tiny > 0, 1, 2).astype(dtype))
        piece = jax.tree_util.tree_map(lambda x: _held(x, one), piece)
    return piece


def _held(x, one):
    """`x / one` for `one` == 1 (exact), `one` from data XLA cannot fold: `x`, computed once
    into memory. XLA on CPU fuses a cheap elementwise producer into each of its consumers and
    computes it again in each; a division counts as expensive there, so it is not copied
    into its consumers (`lax.optimization_barrier` is removed before the fusion passes on
    CPU: the compiled program holds none). The rounding of `x` is then the same for every
    consumer (fused, its products and sums were contracted into FMAs differently per fusion:
    against the fused program, certified's and splits = 4's answers move by an ulp or so,
    measured on 16384 pairs of five families: |ds| <= 1.5e-5 and |dt| <= 5.5e-5 in float32,
    1e-13 in float64; hit flags: certified none flipped, splits = 4 one of 163840)."""
    return x / one


def _to_lanes(x):
    """`(splits, *shape, pairs)` -> `(*shape, splits * pairs)`: every piece of every pair a lane."""
    x = jnp.moveaxis(x, 0, -2)
    return x.reshape(x.shape[:-2] + (x.shape[-2] * x.shape[-1],))

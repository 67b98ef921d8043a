# Fixed cylinders (cones) baseline.
#
# Source: M. Sedaghat, "Fixed 3D cylinders" hair rendering (2010), and the "fixed cylinders"
# class of the phantom paper's related work (Reshetov and Luebke, HPG 2018, Section 2;
# Martins 2016). The curve is replaced by `n` straight pieces between the curve points
# $c(i/n)$; piece $i$ is the truncated cone whose end radii are $r(i/n)$ and $r((i+1)/n)$,
# and each is intersected exactly.
#
# Ray-centric frame (`_frame.ray_frame`): the ray is the z axis, $x(\sigma) = \sigma e_z$
# with $\sigma = s |d|$. For a piece from $A$ to $B$, unit axis $a = (B - A)/L$, slope
# $k = (r_b - r_a)/L$, the point $x$ lies on the cone where, with $h = (x - A) \cdot a$,
#
#     |x - A|^2 - h^2 = (r_a + k h)^2,    0 <= h <= L.
#
# Putting $x = \sigma e_z$, $w = -A$, $h_0 = w \cdot a$, $h = h_0 + \sigma a_z$:
#
#     (a_x^2 + a_y^2 - k^2 a_z^2) sigma^2 + 2 (w_z - h_0 a_z - k a_z (r_a + k h_0)) sigma
#       + |w|^2 - h_0^2 - (r_a + k h_0)^2 = 0,
#
# solved with the cancellation-free `_roots.stable_quadratic`. The leading coefficient is
# formed as $a_x^2 + a_y^2$ rather than $1 - a_z^2$, so a ray parallel to a cylinder's axis
# gives exactly the linear/degenerate case (no side crossing; an open cylinder is never hit
# along its axis) instead of a root of roundoff.
#
# Departures and choices:
# - The cone normal $n \propto u - k a$ ($u$ the unit radial direction at the hit) is reported,
#   not the swept-circle normal; `t` is the curve parameter interpolated linearly along the
#   hit piece, $t = (i + h/L)/n$.
# - `joints=True` adds spheres of radius $r(i/n)$ at the n - 1 interior joints (the crack
#   fillers of the fixed-cylinder renderers); `endcaps=True` adds flat discs at $c(0)$ and
#   $c(1)$ orthogonal to the end pieces.
# - Back faces (outward normal along the ray) are culled unless `cull_backfaces=False`.
# - Each cone (and joint sphere) is solved with the ray origin moved to its middle depth
#   (A, B shifted by -z0 e_z, z0 the mean depth of the two end centres; z0 added back to the
#   roots). About the ray origin the constant term cancels |w|^2 down to the squared radius,
#   and thin tubes far along the ray lost their hits in float32 (16384 "thin" pairs: 14% of
#   the float32 hit flags differed from float64; now 0.01%).

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _bezier as bz
from . import _geometry as geo
from ._base import AbstractMethod, register
from ._frame import flat_cap, ray_frame, unit
from ._roots import stable_quadratic


def _cone_roots(a_pt, b_pt, ra, rb, cull: bool):
    """Both crossings of the z axis with one truncated cone (ray frame).

    **Arguments:** `a_pt`, `b_pt` `(3,)` end centres, `ra`, `rb` end radii.

    **Returns:** `(sigma, frac, normal, ok)`, each with a leading axis of 2 (the two roots):
    ray depth, position along the piece in [0, 1], unit outward normal (ray frame), and
    whether the root lies on the piece (and faces the ray when `cull`).
    """
    dtype = a_pt.dtype
    # solved about the piece's middle depth z0 (module header: float32 roundoff)
    z0 = 0.5 * (a_pt[2] + b_pt[2])
    up = jnp.asarray([0.0, 0.0, 1.0], dtype)
    a_pt, b_pt = a_pt - z0 * up, b_pt - z0 * up
    axis = b_pt - a_pt
    length = jnp.sqrt(jnp.sum(axis * axis))
    ok_len = length > 0
    safe_len = jnp.where(ok_len, length, 1)
    a = axis / safe_len
    k = (rb - ra) / safe_len
    w = -a_pt
    h0 = jnp.sum(w * a)
    rh0 = ra + k * h0
    qa = a[0] * a[0] + a[1] * a[1] - k * k * a[2] * a[2]
    qb = 2 * (w[2] - h0 * a[2] - k * a[2] * rh0)
    qc = jnp.sum(w * w) - h0 * h0 - rh0 * rh0
    lo, hi, real = stable_quadratic(qa, qb, qc)
    sig = jnp.stack([lo, hi])
    h = h0 + sig * a[2]
    rad = ra + k * h
    frac = h / safe_len
    x = sig[:, None] * up
    radial = x - a_pt - h[:, None] * a
    u = unit(radial, jnp.broadcast_to(-up, (2, 3)))
    n = unit(u - k * a, u)
    on_piece = (frac >= 0) & (frac <= 1) & (rad >= 0) & jnp.isfinite(sig)
    ok = real & ok_len & on_piece
    if cull:
        ok = ok & (n[:, 2] < 0)
    return sig + z0, jnp.clip(frac, 0, 1), n, ok


def _sphere_roots(c, r, cull: bool):
    """Crossings of the z axis with the sphere of centre `c`, radius `r` (ray frame)."""
    dtype = c.dtype
    # about the centre's depth, as `_cone_roots`: sigma^2 = r^2 - c_x^2 - c_y^2
    z0 = c[2]
    c = c.at[2].set(0)
    lo, hi, real = stable_quadratic(jnp.ones((), dtype), jnp.zeros((), dtype),
                                    c[0] * c[0] + c[1] * c[1] - r * r)
    sig = jnp.stack([lo, hi])
    x = sig[:, None] * jnp.asarray([0.0, 0.0, 1.0], dtype)
    n = unit(x - c, jnp.broadcast_to(-jnp.asarray([0.0, 0.0, 1.0], dtype), (2, 3)))
    ok = real & (r > 0) & jnp.isfinite(sig)
    if cull:
        ok = ok & (n[:, 2] < 0)
    return sig + z0, n, ok


def _disc_root(c, axis_out, r, cull: bool):
    """Crossing of the z axis with the flat disc of centre `c`, outward normal along
    `axis_out` (`_frame.flat_cap`): `(sigma, unit outward normal, ok)`."""
    dtype = c.dtype
    ok, u = flat_cap(c, axis_out, r, outward=1, cull=cull)
    n = unit(axis_out, -jnp.asarray([0.0, 0.0, 1.0], dtype))
    return c[2] + u, n, ok


@register("cylinders")
class Cylinders(AbstractMethod):
    """Fixed cylinders: the curve as `n` exact truncated cones (Sedaghat 2010).

    **Arguments:**

    - `n`: static number of straight pieces, between the curve points $c(i/n)$.
    - `joints`: add spheres of radius $r(i/n)$ at the interior joints.
    - `endcaps`: add flat discs at $t = 0$ and $t = 1$.
    - `cull_backfaces`: report only crossings whose outward normal faces the ray.

    Cost: `2 n` quadratic roots (plus `2 (n - 1)` with joints), all evaluated (no loop, no
    early exit); `Hit.iterations = n`, the pieces tested. The surface is approximate: it is
    off the swept tube by the chord error, $O(|c''| / n^2)$.

    **Reference:**

    ```bibtex
    @misc{sedaghat2010,
      author = {Sedaghat, Mohammad},
      title = {Fixed 3D cylinders for hair rendering},
      year = {2010}
    }
    ```
    """

    n: int = eqx.field(static=True, default=8)
    joints: bool = eqx.field(static=True, default=False)
    endcaps: bool = eqx.field(static=True, default=False)
    cull_backfaces: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        if not isinstance(self.n, (int, np.integer)) or self.n < 1:
            raise ValueError(f"Cylinders: n must be a positive int, got {self.n!r}")

    def kernel(self, o, d, tmin, tmax, points, radii):
        """Intersect one ray with one curve.

        **Arguments:** `o`, `d` `(3,)`; `tmin`, `tmax` scalars; `points` `(4, 3)`;
        `radii` `(4,)`.

        **Returns:** a `Hit` (kind FIXED: no implicit derivative; the cone normal).
        """
        dtype = points.dtype
        n = self.n
        cull = self.cull_backfaces
        # No derivative is attached to this method's surface (kind FIXED): the search runs on
        # constants, so jax.grad gives 0 rather than NaN from the square roots of misses.
        fr = ray_frame(o, d, tmin, tmax, points, radii)
        tmin, tmax = jax.lax.stop_gradient((tmin, tmax))
        p, radii_c, dlen = fr.points, fr.radii, fr.dlen
        knots = jnp.asarray(np.linspace(0.0, 1.0, n + 1), dtype)
        cs = bz.cubic_eval(p, knots[:, None])  # (n + 1, 3)
        rs = bz.cubic_eval(radii_c, knots)  # (n + 1,)

        sig, frac, nrm, ok = _vmap_cones(cs[:-1], cs[1:], rs[:-1], rs[1:], cull)
        # (n, 2) each; curve parameter of each root
        tpar = (jnp.arange(n, dtype=dtype)[:, None] + frac) / n
        piece = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[:, None], (n, 2))
        sig, tpar, nrm, ok, piece = (
            sig.reshape(-1), tpar.reshape(-1), nrm.reshape(-1, 3), ok.reshape(-1),
            piece.reshape(-1),
        )
        if self.joints and n > 1:
            jsig, jn, jok = _vmap_spheres(cs[1:-1], rs[1:-1], cull)
            sig = jnp.concatenate([sig, jsig.reshape(-1)])
            tpar = jnp.concatenate([tpar, jnp.repeat(knots[1:-1], 2)])
            nrm = jnp.concatenate([nrm, jn.reshape(-1, 3)])
            ok = jnp.concatenate([ok, jok.reshape(-1)])
            piece = jnp.concatenate([piece, jnp.repeat(jnp.arange(1, n, dtype=jnp.int32), 2)])
        if self.endcaps:
            s0, n0, ok0 = _disc_root(cs[0], cs[0] - cs[1], rs[0], cull)
            s1, n1, ok1 = _disc_root(cs[n], cs[n] - cs[n - 1], rs[n], cull)
            sig = jnp.concatenate([sig, jnp.stack([s0, s1])])
            tpar = jnp.concatenate([tpar, jnp.asarray([0.0, 1.0], dtype)])
            nrm = jnp.concatenate([nrm, jnp.stack([n0, n1])])
            ok = jnp.concatenate([ok, jnp.stack([ok0, ok1])])
            piece = jnp.concatenate([piece, jnp.asarray([0, n - 1], jnp.int32)])

        # s in units of |d|; the interval is open: tmin < s < tmax
        s_all = sig / dlen
        valid = ok & (s_all > tmin) & (s_all < tmax)
        s_key = jnp.where(valid, s_all, jnp.inf)
        best = jnp.argmin(s_key)
        hit = valid[best]
        normal_world = fr.to_world(nrm[best])
        return geo.make_hit(
            hit=hit,
            t=tpar[best],
            s=s_all[best],
            kind=geo.FIXED,
            o=o,
            d=d,
            points=points,
            radii=radii,
            iterations=n,
            result=0,
            piece=piece[best],
            normal=normal_world,
        )



def _vmap_cones(a, b, ra, rb, cull):
    return jax.vmap(lambda *args: _cone_roots(*args, cull))(a, b, ra, rb)


def _vmap_spheres(c, r, cull):
    return jax.vmap(lambda *args: _sphere_roots(*args, cull))(c, r)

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

import equinox as eqx
import jax
import jax.numpy as jnp

from . import _bezier as bz
from . import _geometry as geo
from . import _roots
from ._base import AbstractMethod, register
from ._frame import flat_cap, ray_frame
from ._types import RESULTS, Hit

_DEGREE = 10  # degree of G
_SAMPLES = 17  # points sampled in a cluster whose branch functions show no sign change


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


def _local(ps, rs, t):
    """Quantities at curve parameter `t` in the scaled ray frame, from the curve itself."""
    c = bz.cubic_eval(ps, t)
    cp = bz.cubic_deriv(ps, t)
    r = bz.cubic_eval(rs, t)
    x, y = c[0], c[1]
    xp, yp, zp = cp[0], cp[1], cp[2]
    q = x * xp + y * yp
    a = r * r - (x * x + y * y)  # h^2
    return dict(x=x, y=y, xp=xp, yp=yp, zp=zp, r=r, q=q, a=a, cpn=jnp.sqrt(jnp.sum(cp * cp)))


def _lane_value(ps, rs, t, mode):
    """mode 0: G(t); mode 1: F_front = q + z' h; mode 2: F_back = q - z' h."""
    v = _local(ps, rs, t)
    zh = v["zp"] * _safe_sqrt_pos(v["a"])
    g = v["q"] * v["q"] - v["zp"] * v["zp"] * v["a"]
    return jnp.where(mode == 0, g, jnp.where(mode == 1, v["q"] + zh, v["q"] - zh))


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

    def kernel(self, o, d, tmin, tmax, points, radii) -> Hit:
        """Intersect one ray with one curve.

        **Arguments:**

        - `o`, `d`: `(3,)` ray origin and direction (any nonzero length).
        - `tmin`, `tmax`: `()` the ray interval, in units of `|d|`.
        - `points`: `(4, 3)` control points; `radii`: `(4,)` radius coefficients.

        **Returns:** a `Hit` (see `_geometry.make_hit`) with kind SIDE, CAP0 or CAP1.
        """
        c = self.candidates(o, d, tmin, tmax, points, radii)
        s_key = jnp.where(c["accept"], c["s"], jnp.inf)
        best = jnp.argmin(s_key)
        hit = jnp.any(c["accept"])
        result = jnp.where(c["complete"], RESULTS.successful, RESULTS.max_iterations)
        return geo.make_hit(
            hit=hit,
            t=c["t"][best],
            s=jnp.where(c["accept"], c["s"], 0)[best],
            kind=c["kind"][best],
            o=o,
            d=d,
            points=points,
            radii=radii,
            iterations=c["iterations"],
            result=result,
            piece=0,
        )

    def candidates(self, o, d, tmin, tmax, points, radii) -> dict:
        """Every candidate crossing of one pair, before the first one is chosen (for tests
        and diagnostics; `kernel` is the method).

        **Returns:** a dict of arrays: `t`, `s` (world units, inf where invalid), `kind`,
        `valid` (on the surface, on its branch), `accept` (also in (tmin, tmax) and facing),
        one entry per candidate (2 per isolated bracket, then the caps); and the scalars
        `iterations`, `complete`, plus the isolation output `brackets = (lo, hi, kind)`.
        """
        dtype = points.dtype
        eps = jnp.asarray(jnp.finfo(dtype).eps, dtype)
        band = jnp.asarray(self.band, dtype) * eps
        depth, max_steps, polish_iters = self._settings(dtype)
        # No derivative through the iterations (`_frame.ray_frame`'s policy): make_hit
        # re-attaches it at the root.
        o_, d_, pts = jax.lax.stop_gradient((o, d, points))

        # --- ray frame, scaled -------------------------------------------------------------
        fr = ray_frame(o, d, tmin, tmax, points, radii)
        p_rf, rad, dlen = fr.points, fr.radii, fr.dlen  # (4, 3), unit ray along +z
        scale = jnp.max(jnp.abs(p_rf[:, :2])) + fr.rmax
        scale = jnp.where(scale > 0, scale, 1)
        inv = 1 / scale
        ps = p_rf * inv
        rs = rad * inv
        z_rf = p_rf[:, 2]  # unscaled ray-frame z, for s = z + scale * u
        # size of the coordinates behind the scaled ones: their roundoff is ~ eps * coord
        coord = jnp.maximum(jnp.max(jnp.abs(p_rf)) * inv, 1)

        # --- isolation ---------------------------------------------------------------------
        g, mag = _g_bernstein(ps, rs)
        gmax = jnp.max(jnp.abs(g))
        tol = band * coord * jnp.max(mag)
        rel_tol = tol / jnp.where(gmax > 0, gmax, 1)
        lo, hi, kind, _, iso_steps, complete = _roots.isolate_roots(
            g, max_roots=_DEGREE, max_depth=depth, max_steps=max_steps, rel_tol=rel_tol
        )

        # --- polishing: two lanes per bracket, (front, back) -----------------------------
        # kind 1: lane 0 polishes G on [lo, hi], lane 1 reuses its root.
        # kind 2: lane b polishes F_front / F_back on the widened bracket when it changes
        #         sign there; otherwise the least |F| of a few samples is taken.
        leaf = jnp.ldexp(jnp.ones((), dtype), -depth)
        widen = jnp.maximum(hi - lo, leaf)
        wlo = jnp.clip(lo - widen, 0, 1)
        whi = jnp.clip(hi + widen, 0, 1)
        is1 = kind == 1
        is2 = kind == 2
        sigma = jnp.asarray([1, -1], jnp.int32)  # +1 front, -1 back
        mode_f = jnp.where(sigma == 1, 1, 2)  # F mode of each lane column
        lane_mode = jnp.where(is1[:, None], 0, mode_f[None, :])  # (K, 2)
        lane_lo = jnp.where(is1[:, None], lo[:, None], wlo[:, None]) * jnp.ones((1, 2), dtype)
        lane_hi = jnp.where(is1[:, None], hi[:, None], whi[:, None]) * jnp.ones((1, 2), dtype)

        val = lambda t, m: _lane_value(ps, rs, t, m)
        f_lo = jax.vmap(jax.vmap(val))(lane_lo, lane_mode)
        f_hi = jax.vmap(jax.vmap(val))(lane_hi, lane_mode)
        sign_change = (f_lo <= 0) != (f_hi <= 0)
        solve = (is1[:, None] & (sigma[None, :] == 1)) | (is2[:, None] & sign_change)
        # a lane that does not solve gets a zero-width bracket: it stops after one step
        s_lo = lane_lo
        s_hi = jnp.where(solve, lane_hi, lane_lo)
        xtol = 2 * eps

        def polish(a, b, m):
            fd = lambda t: jax.jvp(lambda tt: val(tt, m), (t,), (jnp.ones_like(t),))
            return _roots.newton_bisect_tol(fd, a, b, max_iters=polish_iters, xtol=xtol)

        t_sol, _, k_sol = jax.vmap(jax.vmap(polish))(s_lo, s_hi, lane_mode)
        polish_steps = jnp.sum(jnp.where(solve, k_sol, 0))

        # samples for cluster lanes without a sign change
        frac = jnp.linspace(0, 1, _SAMPLES, dtype=dtype)
        t_samp = wlo[:, None] + (whi - wlo)[:, None] * frac[None, :]  # (K, S)
        f_samp = jax.vmap(
            lambda ts: jax.vmap(lambda m: jax.vmap(lambda t: val(t, m))(ts))(mode_f)
        )(t_samp)  # (K, 2, S)
        t_best = jnp.take_along_axis(
            t_samp[:, None, :], jnp.argmin(jnp.abs(f_samp), axis=-1)[..., None], axis=-1
        )[..., 0]  # (K, 2)

        t_lane = jnp.where(
            is1[:, None], t_sol[:, :1] * jnp.ones((1, 2), dtype), jnp.where(solve, t_sol, t_best)
        )
        t_lane = jnp.clip(t_lane, 0, 1)

        # --- candidates ----------------------------------------------------------------------
        def candidate(t, sg, k1, certified):
            v = _local(ps, rs, t)
            h = _safe_sqrt_pos(v["a"])
            sgf = sg.astype(dtype)
            f_this = v["q"] + sgf * v["zp"] * h
            f_other = v["q"] - sgf * v["zp"] * h
            rho2 = v["x"] * v["x"] + v["y"] * v["y"]
            rho = jnp.sqrt(rho2)
            # x, y, z' carry an absolute error ~ eps * coord (the rotation into the ray
            # frame), however small they are themselves
            size2 = v["r"] * v["r"] + rho2 + coord * (rho + v["r"])  # scale of h^2
            size_f = (  # scale of F = q -+ z' h
                jnp.abs(v["x"] * v["xp"]) + jnp.abs(v["y"] * v["yp"])
                + jnp.abs(v["zp"]) * (jnp.abs(v["r"]) + rho)
                + coord * v["cpn"] * (1 + v["r"] + rho)
            )
            tol2 = 4 * eps * size2  # on the tube: tight, the silhouette is located to this
            tol_f = band * size_f  # branch tests: generous
            on_tube = -v["a"] <= tol2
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
            err_div = 64 * eps * size_f / jnp.abs(v["zp"])
            err_sqrt = jnp.minimum(tol2 / jnp.where(h > 0, h, 1), jnp.sqrt(tol2))
            err_sqrt = jnp.where(h > 0, err_sqrt, jnp.sqrt(tol2))
            use_div = err_div < err_sqrt
            u = jnp.where(
                use_div, v["q"] / jnp.where(v["zp"] == 0, 1, v["zp"]), -sgf * h
            )
            s_world = (bz.cubic_eval(z_rf, t) + scale * u) / dlen
            ok = on_tube & branch_ok & jnp.isfinite(s_world)
            return jnp.where(ok, s_world, jnp.inf), ok

        sg_grid = jnp.broadcast_to(sigma[None, :], lane_mode.shape)
        k1_grid = jnp.broadcast_to(is1[:, None], lane_mode.shape)
        used = jnp.broadcast_to((is1 | is2)[:, None], lane_mode.shape)
        s_side, ok_side = jax.vmap(jax.vmap(candidate))(t_lane, sg_grid, k1_grid, solve)
        ok_side = ok_side & used
        t_all = t_lane.reshape(-1)
        s_all = s_side.reshape(-1)
        ok_all = ok_side.reshape(-1)
        kind_all = jnp.full(t_all.shape, geo.SIDE, jnp.int32)

        if self.endcaps:
            caps_t, caps_s, caps_ok, caps_kind = [], [], [], []
            for end, k in ((0, geo.CAP0), (1, geo.CAP1)):
                cp = 3 * (ps[3] - ps[2]) if end else 3 * (ps[1] - ps[0])
                # cap normal -c'(0) / +c'(1); u = depth - c_z (scaled frame)
                ok, u = flat_cap(
                    ps[3 * end], cp, rs[3 * end], outward=1 if end else -1,
                    cull=self.cull_backfaces,
                )
                s_world = (z_rf[3 * end] + scale * u) / dlen
                ok = ok & jnp.isfinite(s_world)
                caps_t.append(jnp.asarray(float(end), dtype))
                caps_s.append(jnp.where(ok, s_world, jnp.inf))
                caps_ok.append(ok)
                caps_kind.append(k)
            t_all = jnp.concatenate([t_all, jnp.stack(caps_t)])
            s_all = jnp.concatenate([s_all, jnp.stack(caps_s)])
            ok_all = jnp.concatenate([ok_all, jnp.stack(caps_ok)])
            kind_all = jnp.concatenate([kind_all, jnp.asarray(caps_kind, jnp.int32)])

        # --- facing and interval, then the first one -------------------------------------
        def facing_side(t, s):
            x = o_ + s * d_
            n = geo.swept_normal(pts, rad, t, x)
            return jnp.sum(n * d_) < 0

        s_fin = jnp.where(ok_all, s_all, 0)
        accept = ok_all & (s_fin > tmin) & (s_fin < tmax)
        if self.cull_backfaces:
            face = jax.vmap(facing_side)(t_all, s_fin)
            accept = accept & jnp.where(kind_all == geo.SIDE, face, True)
        return dict(
            t=t_all,
            s=s_all,
            kind=kind_all,
            valid=ok_all,
            accept=accept,
            iterations=iso_steps + polish_steps,
            complete=complete,
            brackets=(lo, hi, kind),
        )

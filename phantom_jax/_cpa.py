# Closest point of approach (CPA) baseline.
#
# Source: A. Reshetov, "Exploiting Budan-Fourier and Vincent's Theorems for Ray Tracing 3D
# Bezier Curves", HPG 2017, DOI 10.1145/3105762.3105783 (the "Budan" intersector the phantom
# paper compares against), in the form summarised in reference/algorithms.md:
#
# 1. Ray-centric frame (`_frame.ray_frame`): the ray is the z axis, depth z is distance
#    along the unit ray. The centre line's x(t), y(t) are cubics in Bernstein form.
# 2. The squared distance of c(t) from the ray, $D(t) = x(t)^2 + y(t)^2$, has degree 6 in
#    Bernstein form (`bern_mul`); its derivative $D'(t)$ is a quintic.
# 3. Early elimination: the control polygon's xy box padded by max r must contain the ray
#    (0, 0), its z range padded by max r must meet the ray interval, and the Bernstein
#    coefficients of $D(t) - r(t)^2$ must not all be positive (they bound the function from
#    below by the convex-hull property, so all positive means the ray passes outside the
#    radius everywhere: no candidate can hit).
# 4. The real roots of $D'$ in [0, 1] are isolated by Descartes' rule on Bernstein
#    coefficients with de Casteljau halving (`_roots.isolate_roots`; the Bernstein form of
#    Budan-Fourier / Vincent). Only minima of D are kept (D' < 0 at the left end of the
#    bracket, > 0 at the right), plus near-double clusters, plus the two endpoints t = 0, 1.
# 5. Each bracket is refined by ONE Ridders step (the 2017 paper's choice, `refine="ridders"`)
#    or, with `refine="converge"`, by bracketed Newton-bisection to working precision.
#    Before the Ridders step the bracket is halved `bisections` times (default 4) by the sign
#    of D' at its midpoint: Descartes' rule certifies a single root on brackets as wide as
#    [0, 0.5], where one Ridders step on a quintic is off by up to 0.02 in t, enough to lose a
#    third of the hits on thin curves (measured: 326 of 511 hits kept with bisections=0,
#    all 511 with 2 or more; with 4, |t - t_converged| < 1.4e-5).
# 6. A candidate t* hits when $D(t^*) \le r(t^*)^2$ and $t_{min} < s < t_{max}$; the nearest s
#    wins. s is the depth $z(t^*)$ of the closest point (divided by |d|), or, with
#    `surface=True`, the depth where the ray enters the sphere of radius $r(t^*)$ about
#    $c(t^*)$: $z - \sqrt{r^2 - D}$.
#
# This is NOT the swept-tube intersection: with a varying radius, $D - r^2$ can be negative
# away from every minimum of D (the slides' example: CPA root at t = 0.2 with distance / r =
# 1.4, a miss, while the ray enters the swept volume at t = 0.92), and the reported point is
# view dependent. tests/test_baselines.py builds that case.
#
# Deliberate departures:
# - The `bisections` halvings before the Ridders step (step 5) stand in for the 2017
#   paper's subdivision down to small intervals; `bisections=0` is the bare one-step answer.
# - The elimination in step 3 is applied once to the whole segment (not per subinterval of the
#   isolation), and uses $D - r^2$ rather than $D - r_{max}^2$ (tighter, same cost).
# - The normal is radial at the point where the ray enters the sphere of radius $r(t^*)$
#   about $c(t^*)$ (the hit point itself with `surface=True`): that point minus $c(t^*)$,
#   made orthogonal to $c'(t^*)$; -d/|d| when the point is on the axis. Taken at the
#   closest point (the reported point with the default `surface=False`) it would be nearly
#   perpendicular to the ray: renders would get no diffuse term, and its angle to exact's
#   normal was 103 degrees at p99 (hits of 16384 float32 "general" pairs) against 64 at the
#   entry point (`surface=True`: 63; CPA's t* is not the hit's t, so its normals stay
#   approximate).
#   CPA has no facing, so `cull_backfaces` is accepted and ignored; end caps are not
#   supported (`endcaps=True` raises).

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from . import _bezier as bz
from . import _geometry as geo
from ._base import AbstractMethod, register
from ._frame import ray_frame
from ._roots import (
    isolate_roots, isolation_band, isolation_brackets, isolation_running, isolation_start,
    isolation_step, newton_bisect,
)
from ._schedule import batch_minor as vm, map_live, run_lanes

_CONVERGE_ITERS = 40  # newton_bisect steps for refine="converge" (bisection alone: 2^-40)
_MAX_ROOTS = 5  # roots of D' (a quintic)
_ISO_FIRST_PASS = 8  # isolation steps per round of the batch's lane schedule (as `Exact`)
_ISO_BLOCK = 8192  # pairs per block of a round (stepped as 8160: _schedule.block_size)
_ISO_TAIL = 2048  # lanes per tail block of a round (`run_lanes`'s `tail`; 2016)


def _rel_tol(dtype):
    """The isolation's roundoff band, relative to max |D'|."""
    return 16 * jnp.finfo(dtype).eps


class _Prepared(eqx.Module):
    """One pair before the isolation (`CPA._prepare`; batch axis last in `batch_kernel`)."""

    p: jax.Array  # (4, 3) ray-frame control points
    radii: jax.Array  # (4,) radius coefficients
    dlen: jax.Array  # |d|
    zlo: jax.Array  # the ray interval in ray-frame depth
    zhi: jax.Array
    culled: jax.Array  # the pair's bounds miss: no isolation
    dd: jax.Array  # (6,) D' in Bernstein form
    dd_iso: jax.Array  # D', or a root-free constant where culled


def _radial_normal(x, c, axis, d):
    """Unit vector from `c` to `x` with its component along `axis` removed; `-d/|d|` when
    `x` is on the axis line. Shared by the CPA and linearized baselines."""
    w = x - c
    a2 = jnp.sum(axis * axis)
    w = w - axis * (jnp.sum(w * axis) / jnp.where(a2 > 0, a2, 1))
    w2 = jnp.sum(w * w)
    scale = jnp.maximum(jnp.sum(c * c), jnp.sum(x * x))
    ok = w2 > (jnp.finfo(x.dtype).eps ** 2) * scale
    dn = -d / jnp.sqrt(jnp.sum(d * d))
    return jnp.where(ok, w / jnp.sqrt(jnp.where(ok, w2, 1)), dn)


def _ridders_step(f, lo, hi):
    """One Ridders step on a bracket of `f` (a sign change): the exponential-fit update, which
    stays inside the bracket. Falls back to the midpoint where there is no sign change."""
    m = 0.5 * (lo + hi)
    fl, fh, fm = f(lo), f(hi), f(m)
    disc = fm * fm - fl * fh
    ok = (fl * fh < 0) & (disc > 0)
    sq = jnp.sqrt(jnp.where(ok, disc, 1))
    x = m + (m - lo) * jnp.sign(fl - fh) * fm / sq
    return jnp.where(ok, jnp.clip(x, lo, hi), m)


def _narrow(f, lo, hi, steps: int):
    """`steps` bisections of a bracket on which `f` rises through zero (f(lo) <= 0 <= f(hi):
    a minimum of D, the only brackets CPA keeps), by the sign at the midpoint (static count).

    The orientation is known, so the side is chosen from f(m) alone: an exact zero at an end
    of the bracket (D'(0) = 0 where c'(0) = 0, i.e. w1 == w0) does not decide the side, as it
    did when the side was chosen from the sign of f(m) f(lo) (every step then kept [lo, m]
    and the interior minimum was lost: a straight tube with w1 == w0 missed)."""
    for _ in range(steps):
        m = 0.5 * (lo + hi)
        left = f(m) >= 0  # the rise through zero is in [lo, m]
        hi = jnp.where(left, m, hi)
        lo = jnp.where(left, lo, m)
    return lo, hi


@register("cpa")
class CPA(AbstractMethod):
    """Closest point of approach with Budan-Fourier root isolation (Reshetov 2017).

    **Arguments:**

    - `refine`: `"ridders"` (one Ridders step per isolated root, the 2017 choice) or
      `"converge"` (bracketed Newton-bisection, 40 steps).
    - `bisections`: static number of halvings of each isolated bracket before the Ridders
      step (0 = the bare single step on the certified bracket).
    - `surface`: report the depth where the ray enters the sphere of radius $r(t^*)$ about
      the closest centre-line point, instead of the closest point's depth.
    - `max_depth`: static depth cap of the root isolation ($2^{-depth}$ brackets).
    - `cull_backfaces`: accepted for a uniform interface and ignored (CPA has no facing).
    - `endcaps`: must be False (CPA has no caps).

    `Hit.iterations` counts the isolation intervals examined plus, per isolated root, the
    evaluations of $D'$ in the refinement (2 at the bracket ends, then `bisections` + 3 for
    "ridders" or 2 per Newton-bisection step + 2 for "converge"). A culled pair costs 1.

    **Reference:**

    ```bibtex
    @inproceedings{reshetov2017budan,
      author = {Reshetov, Alexander},
      title = {Exploiting {Budan-Fourier} and {Vincent's} Theorems for Ray Tracing {3D}
               {Bezier} Curves},
      booktitle = {Proceedings of High Performance Graphics},
      year = {2017},
      doi = {10.1145/3105762.3105783}
    }
    ```
    """

    refine: str = eqx.field(static=True, default="ridders")
    surface: bool = eqx.field(static=True, default=False)
    bisections: int = eqx.field(static=True, default=4)
    max_depth: int = eqx.field(static=True, default=12)
    cull_backfaces: bool = eqx.field(static=True, default=True)
    endcaps: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if self.refine not in ("ridders", "converge"):
            raise ValueError(f"CPA: refine must be 'ridders' or 'converge', got {self.refine!r}")
        if not isinstance(self.bisections, int) or not 0 <= self.bisections <= 30:
            raise ValueError(f"CPA: bisections must be an int in [0, 30], got {self.bisections!r}")
        if not isinstance(self.max_depth, int) or not 1 <= self.max_depth <= 40:
            raise ValueError(f"CPA: max_depth must be an int in [1, 40], got {self.max_depth!r}")
        if self.endcaps:
            raise ValueError("CPA: endcaps=True is not supported (CPA has no caps)")

    def kernel(self, o, d, tmin, tmax, points, radii):
        """Intersect one ray with one curve.

        **Arguments:** `o`, `d` `(3,)`; `tmin`, `tmax` scalars; `points` `(4, 3)`;
        `radii` `(4,)`.

        **Returns:** a `Hit` (kind FIXED: no implicit derivative; the radial normal).

        The three stages of `batch_kernel` on one pair: `_prepare`, the root isolation of
        `_roots.isolate_roots` (the same walk, in its own loop), `_finish`.
        """
        prep = self._prepare(o, d, tmin, tmax, points, radii)
        lo, hi, kind, _, steps, _ = isolate_roots(
            prep.dd_iso, max_roots=_MAX_ROOTS, max_depth=self.max_depth,
            max_steps=self._max_steps, rel_tol=_rel_tol(points.dtype),
        )
        t_root, is_min = jax.vmap(lambda a, b, k: self._refine(prep.dd, a, b, k))(lo, hi, kind)
        return self._finish(prep, t_root, is_min, kind, steps, o, d, tmin, tmax, points, radii)

    def batch_kernel(self, o, d, tmin, tmax, points, radii):
        """The batch (batch axis last): `_prepare` and `_finish` vmapped, and between them
        the root isolation stepped in the lane schedule of `_schedule.run_lanes` on the
        batch-minor arrays (`_roots.isolation_step` is lane-generic), so that it costs each
        pair's own steps rather than the slowest pair's (a vmapped while loop runs until its
        slowest lane: on "general" pairs 16.6 steps per pair on average, 70 at most), and
        `_refine` only on the brackets found (`_schedule.map_live`; under vmap every pair
        refined all five slots, ~75% of CPA's time, for 1.3 live ones per "general" pair).

        Same walk and brackets as `kernel`, so the same hits and iterations; s agrees to the
        rounding of the compiled refinement, which its single Ridders step amplifies
        (measured against vmap(kernel) on the six families, 16384 pairs each: |ds| / r at
        most 5e-3 in float32, 8e-12 in float64, on ~10% of the hits; CPA's own distance
        from exact is 0.26-2 r at the median). Alternating in one process, 2-core CPU:
        2^18 float32 "general" pairs 2.09e5 -> 4.20e5 pairs/s, 65536 float64 1.41e5 ->
        2.72e5."""
        prep = vm(self._prepare)(o, d, tmin, tmax, points, radii)
        coeffs = prep.dd_iso  # (6, B)
        tol = isolation_band(coeffs, _rel_tol(points.dtype))
        max_steps = self._max_steps
        st = isolation_start(coeffs, tol, _MAX_ROOTS)
        st = run_lanes(
            lambda s_, x: isolation_step(s_, x[0], x[1], max_depth=self.max_depth, max_steps=max_steps),
            lambda s_: isolation_running(s_, max_steps), st, (coeffs, tol),
            first_pass=_ISO_FIRST_PASS, block=_ISO_BLOCK, tail=_ISO_TAIL,
        )
        lo, hi, kind = isolation_brackets(st)  # (5, B)
        # refine only the brackets found (1.3 of 5 slots per "general" pair), gathered into
        # blocks (`_schedule.map_live`): lane = slot * B + pair
        n = o.shape[-1]
        flat = lambda x: x.reshape(-1)

        def refine(lane, a, b, k):
            dd = jnp.take(prep.dd, lane % n, axis=-1, mode="clip")  # (6, block)
            return vm(self._refine)(dd, a, b, k)

        lane = jnp.arange(_MAX_ROOTS * n, dtype=jnp.int32)
        # an unused slot (kind 0, lo = hi = 0) refines to t = 0, no minimum, as in `kernel`
        t_root, is_min = map_live(refine, flat(kind) > 0, (lane, flat(lo), flat(hi), flat(kind)),
                                  (0.0, False), block=_ISO_BLOCK)
        t_root, is_min = t_root.reshape(_MAX_ROOTS, n), is_min.reshape(_MAX_ROOTS, n)
        return vm(self._finish)(prep, t_root, is_min, kind, st.steps, o, d, tmin, tmax, points, radii)

    @property
    def _max_steps(self) -> int:
        return 12 * self.max_depth + 1

    def _prepare(self, o, d, tmin, tmax, points, radii) -> "_Prepared":
        """One pair in the ray frame, its cull and D' (the polynomial whose roots are
        isolated), before the isolation."""
        # No derivative is attached to this method's surface (kind FIXED): the search runs on
        # constants, so jax.grad gives 0 rather than NaN from the square roots of misses.
        fr = ray_frame(o, d, tmin, tmax, points, radii)
        p, radii_c, rmax = fr.points, fr.radii, fr.rmax
        zlo, zhi = fr.zmin, fr.zmax

        # -- early elimination (branch-free; a culled lane leaves the isolation at once) ----
        bmin, bmax = bz.cubic_bounds(p)
        outside_xy = jnp.any(bmin[:2] > rmax) | jnp.any(bmax[:2] < -rmax)
        outside_z = (bmax[2] + rmax <= zlo) | (bmin[2] - rmax >= zhi)
        dist2 = bz.bern_mul(p[:, 0], p[:, 0]) + bz.bern_mul(p[:, 1], p[:, 1])  # degree 6
        gap = dist2 - bz.bern_mul(radii_c, radii_c)
        culled = outside_xy | outside_z | jnp.all(gap > 0)
        dd = bz.bern_deriv(dist2)  # quintic
        dd_iso = jnp.where(culled, jnp.ones_like(dd), dd)  # a culled lane stops in 1 step
        return _Prepared(p=p, radii=radii_c, dlen=fr.dlen, zlo=zlo, zhi=zhi, culled=culled,
                         dd=dd, dd_iso=dd_iso)

    def _refine(self, dd, lo, hi, kind):
        """One isolated bracket of D' (`dd` its `(6,)` coefficients): the refined root `t`
        and whether it is a minimum of the distance (a rise of D' through zero; a cluster
        counts as one, at its midpoint)."""
        f = lambda t: bz.bern_eval(dd, t)
        is_min = (kind == 2) | ((kind == 1) & (f(lo) <= 0) & (f(hi) >= 0))
        if self.refine == "ridders":
            lo_n, hi_n = _narrow(f, lo, hi, self.bisections)
            t = _ridders_step(f, lo_n, hi_n)
        else:
            ddd = bz.bern_deriv(dd)
            fd = lambda t: (bz.bern_eval(dd, t), bz.bern_eval(ddd, t))
            t, _, _ = newton_bisect(fd, lo, hi, max_iters=_CONVERGE_ITERS)
        # a cluster (near-double root, no certified sign change): its midpoint
        t = jnp.where(kind == 1, t, 0.5 * (lo + hi))
        return t, is_min

    def _finish(self, prep: "_Prepared", t_root, is_min, kind, steps, o, d, tmin, tmax, points, radii):
        """The candidates (the refined minima `t_root`, `is_min`, and both endpoints) and the
        Hit of one pair."""
        dtype = points.dtype
        o_c, d_c, tmin, tmax, points_c = jax.lax.stop_gradient((o, d, tmin, tmax, points))
        p, radii_c, dlen, culled = prep.p, prep.radii, prep.dlen, prep.culled
        if self.refine == "ridders":
            refine_cost = 2 + self.bisections + 3
        else:
            refine_cost = 2 + 2 * _CONVERGE_ITERS + 2
        n_refined = jnp.sum((kind > 0).astype(jnp.int32))

        # -- candidates: the minima and both endpoints -----------------------------------------
        t_all = jnp.concatenate([t_root, jnp.asarray([0.0, 1.0], dtype)])
        use = jnp.concatenate([is_min & (kind > 0), jnp.asarray([True, True])]) & ~culled
        c_all = bz.cubic_eval(p, t_all[:, None])  # (7, 3) ray frame
        r_all = bz.cubic_eval(radii_c, t_all)
        d_all = c_all[:, 0] ** 2 + c_all[:, 1] ** 2
        inside = d_all <= r_all * r_all
        z_all = c_all[:, 2]
        z_entry = z_all - jnp.sqrt(jnp.maximum(r_all * r_all - d_all, 0))
        if self.surface:
            z_all = z_entry
        s_all = z_all / dlen
        valid = use & inside & (s_all > tmin) & (s_all < tmax)
        best = jnp.argmin(jnp.where(valid, s_all, jnp.inf))
        hit = valid[best]
        t_star = t_all[best]
        s_star = jnp.where(hit, s_all[best], 0)

        x = o_c + s_star * d_c
        c_w = bz.cubic_eval(points_c, t_star)
        cp_w = bz.cubic_deriv(points_c, t_star)
        # the normal where the ray enters the sphere of radius r(t*) about c(t*) (the hit
        # point itself with `surface`); at the closest point the radial direction would be
        # perpendicular to the ray (module comment)
        x_n = x if self.surface else o_c + jnp.where(hit, z_entry[best] / dlen, 0) * d_c
        normal = _radial_normal(x_n, c_w, cp_w, d_c)
        iterations = steps + jnp.where(culled, 0, refine_cost * n_refined)
        return geo.make_hit(
            hit=hit,
            t=t_star,
            s=s_star,
            kind=geo.FIXED,
            o=o,
            d=d,
            points=points,
            radii=radii,
            iterations=iterations,
            result=0,
            piece=0,
            normal=normal,
        )

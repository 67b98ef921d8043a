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

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

from . import _bezier as bz
from . import _geometry as geo
from ._base import AbstractMethod, register
from ._types import RESULTS

_NORMALS = ("exact", "cone", "radial")


class ConeHit(eqx.Module):
    """One ray-cone evaluation in the ray-centric frame."""

    s: jax.Array  # ray depth of the (near or phantom) cone hit
    dt: jax.Array  # signed distance from the base plane, in units of t
    real: jax.Array  # det > 0: the ray meets the cone (not a phantom step)
    facing: jax.Array  # the cone normal at the hit faces the ray


def cone_step(q, rr, t, tiny, near_only: bool = True):
    """Intersect the ray (the +z axis) with the tangential cone of the piece `q`, `rr` at `t`.

    **Arguments:**

    - `q`: `(4, 3)` control points in the ray-centric frame; `rr`: `(4,)` radius coefficients.
    - `t`: the curve parameter of the cone's base.
    - `tiny`: a squared length below which a tangent counts as zero.
    - `near_only`: False lets a ray that starts inside the cone take the far root
      (used with `cull_backfaces=False`).

    **Returns:** a `ConeHit`.
    """
    c0 = bz.cubic_eval(q, t)
    cd = bz.cubic_deriv(q, t)
    chord = q[3] - q[0]
    cd = jnp.where(jnp.sum(cd * cd) > tiny, cd, chord)
    r = bz.cubic_eval(rr, t)
    dr = bz.cubic_deriv(rr, t)

    ddd = cd[0] * cd[0] + cd[1] * cd[1]
    dp = c0[0] * c0[0] + c0[1] * c0[1]
    cdd = c0[0] * cd[0] + c0[1] * cd[1]
    cxd = c0[0] * cd[1] - c0[1] * cd[0]
    cd2 = ddd + cd[2] * cd[2]
    c = ddd
    b = cd[2] * (r * dr - cdd)
    a = 2 * r * dr * cdd + cxd * cxd - cd2 * r * r + dp * cd[2] * cd[2]
    det = b * b - a * c
    real = det > 0
    sq = jnp.sqrt(jnp.maximum(det, 0))
    safe_c = jnp.maximum(c, tiny)
    # near root without cancellation; far root likewise
    den_p = jnp.where(b + sq == 0, 1, b + sq)
    den_m = jnp.where(b - sq == 0, -1, b - sq)
    s_near = jnp.where(b > 0, a / den_p, (b - sq) / safe_c)
    s_far = jnp.where(b > 0, (b + sq) / safe_c, a / den_m)
    s_phantom = b / safe_c
    if near_only:
        s = s_near
    else:
        # origin inside the cone (near root behind it): the far root is the first crossing
        s = jnp.where(c0[2] + s_near > 0, s_near, s_far)
    s = jnp.where(real, s, s_phantom)
    dt = (s * cd[2] - cdd) / jnp.maximum(cd2, tiny)

    # cone normal at the hit: the offset from the axis, minus the slant term
    w = jnp.stack([-c0[0], -c0[1], s])  # hit point minus c0
    w_ax = w - cd * (jnp.sum(w * cd) / jnp.maximum(cd2, tiny))
    wl = jnp.sqrt(jnp.sum(w_ax * w_ax))
    n_z = cd2 * w_ax[2] / jnp.maximum(wl, jnp.sqrt(tiny)) - dr * cd[2]
    return ConeHit(s=c0[2] + s, dt=dt, real=real, facing=n_z < 0)


def _enclosing_cylinder_misses(q, rmax):
    """The slides' early-out: does the ray line miss the curve's enclosing cylinder?"""
    axis = q[3] - q[0]
    mid = bz.cubic_eval(q, jnp.asarray(0.5, q.dtype))
    p = 0.5 * (0.5 * (q[0] + q[3]) + mid)
    a2 = jnp.sum(axis * axis)
    ok_axis = a2 > 0
    axis = axis / jnp.sqrt(jnp.where(ok_axis, a2, 1))
    # distance of each control point from the axis bounds the curve's (convex hull)
    rel = q - p
    along = rel @ axis
    perp2 = jnp.sum(rel * rel, axis=-1) - along * along
    rcyl = jnp.sqrt(jnp.max(jnp.maximum(perp2, 0))) + rmax
    # ray line (z axis through 0) vs axis line: |(0 - p) . (ez x axis)| / |ez x axis|
    dxc = jnp.stack([-axis[1], axis[0], jnp.zeros((), q.dtype)])
    dl = -jnp.sum(p * dxc)
    misses = dl * dl > rcyl * rcyl * jnp.sum(dxc * dxc)
    return ok_axis & misses


def _box_misses(q, rmax, zmin, zmax):
    """Ray-space bounding box of the control points, padded by the max radius."""
    lo = jnp.min(q, axis=0) - rmax
    hi = jnp.max(q, axis=0) + rmax
    return (lo[0] > 0) | (hi[0] < 0) | (lo[1] > 0) | (hi[1] < 0) | (hi[2] <= zmin) | (lo[2] >= zmax)


class _Loop(eqx.Module):
    t: jax.Array
    f: jax.Array
    s: jax.Array
    real: jax.Array
    facing: jax.Array
    second: ConeHit  # the other endpoint's cone, for the restart
    t_second: jax.Array  # and its parameter
    ta: jax.Array
    fa: jax.Array
    tb: jax.Array
    fb: jax.Array
    bracket: jax.Array
    k: jax.Array
    phase: jax.Array  # 0: from the nearer end, 1: from the other end, 2: decided
    evals: jax.Array
    phantoms: jax.Array
    found: jax.Array
    t_hit: jax.Array
    s_hit: jax.Array
    endpoint: jax.Array
    capped: jax.Array


def _cone_fields(h: ConeHit, t):
    return dict(t=t, f=h.dt, s=h.s, real=h.real, facing=h.facing)


@register("phantom")
class Phantom(AbstractMethod):
    """The phantom intersector (Reshetov and Luebke 2018).

    **Arguments (all static):**

    - `splits`: pre-split each curve into this many pieces (de Casteljau) and skip the pieces
      whose endpoint steps show no entry root. The paper uses 8. Default 1.
    - `max_iterations`: cap on ray-cone evaluations per endpoint start. Default 40.
    - `tol`: accept when |dt| < tol (in units of the piece's t). Default 5e-5 (the paper's).
    - `clamp`: steps are clamped to [-clamp, clamp]. Default 0.5.
    - `bisect_every`: inside a bracket, every n-th step bisects instead of regula falsi.
      Default 4; 0 disables bisection (an ablation).
    - `culling`: test the enclosing cylinder and the ray-space box first. Default True.
    - `endcaps`: add flat caps at t = 0 and t = 1. Default False.
    - `normal`: "exact" (swept-circle normal, default), "cone" or "radial".
    - `cull_backfaces`: default True; False lets a ray starting inside a cone take its far
      root, so the inner wall can be reported.
    - `first_pass`: batch scheduling only (answers do not depend on it): steps run on the
      whole batch before the lanes still running are gathered and finished apart.
      Default 16.
    - `certified`: never hide a root: a cheap certificate decides where to split further
      (see `_certified.py`). Default False.

    **Returns** (from `pj.intersect`): a `Hit`; `iterations` counts ray-cone evaluations,
    `phantom_steps` those with det <= 0, `endpoint` which start succeeded.
    """

    splits: int = eqx.field(default=1, static=True)
    max_iterations: int = eqx.field(default=40, static=True)
    tol: float = eqx.field(default=5e-5, static=True)
    clamp: float = eqx.field(default=0.5, static=True)
    bisect_every: int = eqx.field(default=4, static=True)
    culling: bool = eqx.field(default=True, static=True)
    endcaps: bool = eqx.field(default=False, static=True)
    normal: str = eqx.field(default="exact", static=True)
    cull_backfaces: bool = eqx.field(default=True, static=True)
    certified: bool = eqx.field(default=False, static=True)
    first_pass: int = eqx.field(default=16, static=True)

    def __check_init__(self):
        if not (isinstance(self.splits, int) and self.splits >= 1):
            raise ValueError(f"splits must be an int >= 1, got {self.splits!r}")
        if not (isinstance(self.max_iterations, int) and self.max_iterations >= 1):
            raise ValueError(f"max_iterations must be an int >= 1, got {self.max_iterations!r}")
        if not self.tol > 0:
            raise ValueError(f"tol must be > 0, got {self.tol!r}")
        if not self.clamp > 0:
            raise ValueError(f"clamp must be > 0, got {self.clamp!r}")
        if not (isinstance(self.bisect_every, int) and self.bisect_every >= 0):
            raise ValueError(f"bisect_every must be an int >= 0, got {self.bisect_every!r}")
        if self.normal not in _NORMALS:
            raise ValueError(f"normal must be one of {_NORMALS}, got {self.normal!r}")

    # -- one piece: start, and one step of the loop ---------------------------------------

    def _piece_start(self, q, rr, zmin, zmax, tiny, skip_all) -> _Loop:
        dtype = q.dtype
        zero = jnp.zeros((), dtype)
        one = jnp.ones((), dtype)
        e0 = cone_step(q, rr, zero, tiny, self.cull_backfaces)
        e1 = cone_step(q, rr, one, tiny, self.cull_backfaces)
        skip = skip_all | ((e0.dt < 0) & (e1.dt > 0))
        if self.culling:
            skip = skip | _box_misses(q, jnp.max(rr), zmin, zmax)
        near_is_0 = q[0, 2] <= q[3, 2]
        pick = lambda a, b: jax.tree_util.tree_map(lambda x, y: jnp.where(near_is_0, x, y), a, b)
        first, second = pick(e0, e1), pick(e1, e0)
        return _Loop(
            **_cone_fields(first, jnp.where(near_is_0, zero, one)),
            second=second,
            t_second=jnp.where(near_is_0, one, zero),
            ta=zero, fa=zero, tb=zero, fb=zero, bracket=jnp.zeros((), bool),
            k=jnp.zeros((), jnp.int32),
            phase=jnp.where(skip, 2, 0).astype(jnp.int32),
            evals=jnp.asarray(2, jnp.int32),
            phantoms=(~e0.real).astype(jnp.int32) + (~e1.real).astype(jnp.int32),
            found=jnp.zeros((), bool), t_hit=zero, s_hit=zero,
            endpoint=jnp.asarray(-1, jnp.int32), capped=jnp.zeros((), bool),
        )

    def _piece_step(self, st: _Loop, q, rr, zmin, zmax, tiny) -> _Loop:
        """One ray-cone evaluation of one piece; a decided piece (phase 2) is unchanged."""
        dtype = q.dtype
        zero = jnp.zeros((), dtype)
        tol = jnp.asarray(self.tol, dtype)
        clamp = jnp.asarray(self.clamp, dtype)
        every = max(self.bisect_every, 1)
        running = st.phase < 2

        # 1. decide on the current cone
        small = jnp.abs(st.f) < tol
        in_range = (st.s > zmin) & (st.s < zmax)
        t_root = st.t + st.f
        on_piece = (t_root >= -tol) & (t_root <= 1 + tol)
        facing = st.facing | (not self.cull_backfaces)
        accept = running & small & st.real & in_range & on_piece & facing
        dead_end = small & ~accept  # a phantom root, or a root we may not report

        # 2. the next parameter: regula falsi / bisection in a bracket, else a clamped step
        bisect_now = (self.bisect_every > 0) & (st.k % every == every - 1)
        den = st.fb - st.fa
        rf = st.ta - st.fa * (st.tb - st.ta) / jnp.where(den == 0, 1, den)
        mid = 0.5 * (st.ta + st.tb)
        lo_b, hi_b = jnp.minimum(st.ta, st.tb), jnp.maximum(st.ta, st.tb)
        rf_ok = (den != 0) & (rf > lo_b) & (rf < hi_b)
        t_br = jnp.where(bisect_now | ~rf_ok, mid, rf)
        t_free = st.t + jnp.clip(st.f, -clamp, clamp)
        t_next = jnp.where(st.bracket, t_br, t_free)
        leaves = ~((t_next >= 0) & (t_next <= 1))  # NaN leaves too
        out_of_budget = st.k + 1 >= self.max_iterations
        give_up = running & ~accept & (dead_end | leaves | out_of_budget)
        go_on = running & ~accept & ~give_up

        # 3. evaluate the next cone (computed for every lane; used where go_on)
        t_eval = jnp.where(go_on, t_next, st.t)
        h = cone_step(q, rr, t_eval, tiny, self.cull_backfaces)
        # bracket bookkeeping: a sign change between the current and the new value
        change = (h.dt * st.f) < 0
        new_bracket = ~st.bracket & change
        same_as_a = (h.dt * st.fa) > 0
        ta = jnp.where(new_bracket, st.t, jnp.where(st.bracket & same_as_a, t_eval, st.ta))
        fa = jnp.where(new_bracket, st.f, jnp.where(st.bracket & same_as_a, h.dt, st.fa))
        tb = jnp.where(new_bracket | (st.bracket & ~same_as_a), t_eval, st.tb)
        fb = jnp.where(new_bracket | (st.bracket & ~same_as_a), h.dt, st.fb)

        # 4. restart from the other end when the first start gave up
        restart = give_up & (st.phase == 0)
        stop = accept | (give_up & (st.phase == 1))
        second = st.second

        def sel(cont, rest, keep):
            return jnp.where(go_on, cont, jnp.where(restart, rest, keep))

        return _Loop(
            t=sel(t_eval, st.t_second, st.t),
            f=sel(h.dt, second.dt, st.f),
            s=sel(h.s, second.s, st.s),
            real=sel(h.real, second.real, st.real),
            facing=sel(h.facing, second.facing, st.facing),
            second=second,
            t_second=st.t_second,
            ta=sel(ta, zero, st.ta),
            fa=sel(fa, zero, st.fa),
            tb=sel(tb, zero, st.tb),
            fb=sel(fb, zero, st.fb),
            bracket=sel(st.bracket | new_bracket, False, st.bracket),
            k=sel(st.k + 1, 0, st.k),
            phase=jnp.where(stop, 2, jnp.where(restart, 1, st.phase)),
            evals=st.evals + go_on.astype(jnp.int32),
            phantoms=st.phantoms + (go_on & ~h.real).astype(jnp.int32),
            found=st.found | accept,
            t_hit=jnp.where(accept, jnp.clip(t_root, 0, 1), st.t_hit),
            s_hit=jnp.where(accept, st.s, st.s_hit),
            endpoint=jnp.where(accept, st.phase, st.endpoint),
            capped=st.capped | (give_up & out_of_budget & ~dead_end & ~leaves),
        )

    # -- caps --------------------------------------------------------------------------

    @staticmethod
    def _cap(q, rr, at_end: bool, zmin, zmax, tiny):
        """Flat disk at t = 0 or 1 in the ray-centric frame: (hit, s)."""
        t = jnp.ones((), q.dtype) if at_end else jnp.zeros((), q.dtype)
        c = bz.cubic_eval(q, t)
        n = bz.cubic_deriv(q, t)
        n = jnp.where(jnp.sum(n * n) > tiny, n, q[3] - q[0])
        n_out = n if at_end else -n
        r = bz.cubic_eval(rr, t)
        den = n[2]
        s = jnp.sum(c * n) / jnp.where(den == 0, 1, den)
        w = jnp.stack([-c[0], -c[1], s - c[2]])
        inside = jnp.sum(w * w) <= r * r
        hit = (den != 0) & inside & (s > zmin) & (s < zmax) & (n_out[2] < 0)
        return hit, s

    def _with_caps(self, q, radii, zmin, zmax, tiny, found, s_best, t_best, *, scale=1, allowed=True):
        """Merge the flat caps (when `endcaps`) into the best side hit.

        Cap depths are ray-frame distances; `scale` converts them to the units of `s_best`.
        **Returns:** `(found, s_best, t_best, kind)`.
        """
        kind = jnp.asarray(geo.SIDE, jnp.int32)
        if not self.endcaps:
            return found, s_best, t_best, kind
        for at_end, k in ((False, geo.CAP0), (True, geo.CAP1)):
            chit, cs = self._cap(q, radii, at_end, zmin, zmax, tiny)
            chit = chit & allowed
            cs = cs * scale
            better = chit & (cs < jnp.where(found, s_best, jnp.inf))
            found = found | chit
            s_best = jnp.where(better, cs, s_best)
            t_best = jnp.where(better, 1.0 if at_end else 0.0, t_best).astype(q.dtype)
            kind = jnp.where(better, k, kind)
        return found, s_best, t_best, kind

    # -- one pair: start, step, finish -----------------------------------------------------

    def _start(self, o, d, tmin, tmax, points, radii):
        """Per pair: frame, culling, pieces and their loop states."""
        dtype = points.dtype
        frame, dlen = geo.ray_frame(o, d)
        q = geo.to_ray_frame(frame, o, points)
        zmin, zmax = tmin * dlen, tmax * dlen
        rmax = jnp.max(radii)
        scale = jnp.max(jnp.abs(q)) + rmax
        tiny = jnp.square(jnp.finfo(dtype).eps * scale) + jnp.finfo(dtype).tiny
        culled = jnp.zeros((), bool)
        if self.culling:
            culled = _enclosing_cylinder_misses(q, rmax) | _box_misses(q, rmax, zmin, zmax)
        n = self.splits
        if n == 1:
            qs, rs = q[None], radii[None]
        else:
            qs = bz.cubic_split_uniform(q, n)
            rs = bz.cubic_split_uniform(radii, n)
        ctx = dict(q=q, qs=qs, rs=rs, zmin=zmin, zmax=zmax, tiny=tiny, culled=culled, dlen=dlen)
        state = jax.vmap(lambda qq, rr: self._piece_start(qq, rr, zmin, zmax, tiny, culled))(qs, rs)
        return state, ctx

    def _step(self, state, ctx):
        f = lambda st, qq, rr: self._piece_step(st, qq, rr, ctx["zmin"], ctx["zmax"], ctx["tiny"])
        return jax.vmap(f)(state, ctx["qs"], ctx["rs"])

    @staticmethod
    def _active(state):
        return jnp.any(state.phase < 2)

    def _finish(self, state, ctx, o, d, points, radii):
        dtype = points.dtype
        n = self.splits
        q, zmin, zmax, tiny, culled = ctx["q"], ctx["zmin"], ctx["zmax"], ctx["tiny"], ctx["culled"]
        s_piece = jnp.where(state.found, state.s_hit, jnp.inf)
        best = jnp.argmin(s_piece)
        found = state.found[best]
        s_best = s_piece[best]
        t_best = (best.astype(dtype) + state.t_hit[best]) / n
        found, s_best, t_best, kind = self._with_caps(
            q, radii, zmin, zmax, tiny, found, s_best, t_best, allowed=~culled
        )
        iterations = jnp.sum(jnp.where(culled, 0, state.evals))
        capped = jnp.any(state.capped) & ~found
        return geo.make_hit(
            hit=found,
            t=t_best,
            s=s_best / ctx["dlen"],
            kind=kind,
            o=o,
            d=d,
            points=points,
            radii=radii,
            iterations=iterations,
            result=jnp.where(capped, RESULTS.max_iterations, RESULTS.successful),
            normal_mode=self.normal,
            phantom_steps=jnp.sum(jnp.where(culled, 0, state.phantoms)),
            endpoint=state.endpoint[best],
            piece=best,
        )

    def kernel(self, o, d, tmin, tmax, points, radii):
        if self.certified:
            from ._certified import certified_kernel

            return certified_kernel(self, o, d, tmin, tmax, points, radii)
        state, ctx = self._start(o, d, tmin, tmax, points, radii)
        state = lax.while_loop(self._active, lambda st: self._step(st, ctx), state)
        return self._finish(state, ctx, o, d, points, radii)

    def batch_kernel(self, o, d, tmin, tmax, points, radii):
        """The batch in two stages, so that lanes do not all pay for the slowest one.

        A vmapped while loop runs every lane until the slowest lane ends. Instead: stage 1
        runs `first_pass` steps on the whole batch (a fixed trip count; finished lanes are
        frozen); stage 2 gathers the lanes still running, at most `cap` at a time, runs
        those to the end in a while loop, and scatters them back. Each lane sees exactly
        the same sequence of steps as in `kernel`, so the answers are identical.
        """
        vm = lambda f: jax.vmap(f, in_axes=-1, out_axes=-1)
        if self.certified:
            return vm(self.kernel)(o, d, tmin, tmax, points, radii)
        state, ctx = vm(self._start)(o, d, tmin, tmax, points, radii)
        step_all = vm(self._step)
        active_of = vm(self._active)
        n = o.shape[-1]
        state = lax.fori_loop(0, self.first_pass, lambda i, st: step_all(st, ctx), state)
        cap = min(n, max(256, n // 16))

        def one_round(st):
            idx = jnp.nonzero(active_of(st), size=cap, fill_value=n)[0]
            take = lambda x: jnp.take(x, idx, axis=-1, mode="clip")
            sub, sub_ctx = jax.tree_util.tree_map(take, (st, ctx))
            sub = lax.while_loop(
                lambda s: jnp.any(active_of(s)), lambda s: step_all(s, sub_ctx), sub
            )
            return jax.tree_util.tree_map(lambda x, y: x.at[..., idx].set(y, mode="drop"), st, sub)

        state = lax.while_loop(lambda st: jnp.any(active_of(st)), one_round, state)
        return vm(self._finish)(state, ctx, o, d, points, radii)

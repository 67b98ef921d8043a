"""Certified phantom: the phantom iteration, run only where a root certificate allows a root,
and backed by an exact solve wherever the iteration fails, so no root is ever hidden.

`pj.Phantom(certified=True)` routes its kernel here (`certified_kernel`, one pair; the batch
is `vmap` of it).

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

(`_exact.py`, module docstring). Its Bernstein coefficients on [0, 1] come from
`_exact._g_bernstein`; de Casteljau halving (`_bezier.bern_split`, exact in binary
arithmetic at t = 1/2) gives the coefficients on each of `_PIECES` = 16 equal pieces. By the
convex-hull property of the Bernstein basis, a piece whose coefficients all lie strictly on
one side of zero, outside the roundoff band of `_exact.Exact` (64 eps times the size of the
terms of G), holds no root of G and hence no hit: it is skipped. Every other piece ("live")
may hold a hit. This is stronger than Descartes' V = 0 (which may still allow a double root
inside the band) and weaker than nothing: it never skips a piece with a sign variation. The
paper's own skip rule (dt(t1) < 0 and dt(t2) > 0) is *not* used: it is a heuristic.

The iteration and the fallback
------------------------------
1. Every live piece runs the phantom iteration of `Phantom._piece_start / _piece_step` on
   its own de Casteljau control points (pieces of width 1/16 are nearly straight: the
   iteration converges in a few steps there), with the pieces outside the ray interval
   (their z range padded by the radius misses (tmin, tmax)) skipped as well.
2. A live piece that may still hold a hit nearer than the best one found so far - the
   iteration found nothing there, or it found one but the piece has three or more sign
   variations (room for a second front-facing root) - and whose lower depth bound
   (min control-point z minus max radius) is below the current best, is solved exactly:
   `Exact.candidates` on the piece's control points (isolation by Descartes' rule, then
   Newton-bisection polishing of every bracket). Such pieces are taken nearest first, in a
   bounded loop that ends as soon as no remaining piece can beat the best hit. The pieces
   that only hold the exit (back-facing) root of a hit are pruned by that depth bound in
   most cases, so the exact solve is paid on near misses and genuine phantom failures.

So every transversal hit is found either by a phantom iteration or by the exact solve of
its piece: the answer agrees with `Exact` up to the phantom tolerance (5e-5 in t).

`iterations` counts ray-cone evaluations of the live pieces, plus one per piece for the
certificate, plus the isolation and polishing steps of the exact fallbacks. `phantom_steps`
counts the phantom (det <= 0) steps; `piece` is the index of the piece (of 16) of the hit;
`endpoint` is 0 / 1 for a phantom start and 2 for a fallback hit.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

from . import _bezier as bz
from . import _geometry as geo
from ._exact import Exact, _g_bernstein
from ._types import RESULTS, Hit

_LEVELS = 4
_PIECES = 2**_LEVELS  # static uniform split of [0, 1] for the certificate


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


def certificate(o, d, points, radii, band: float = 64.0):
    """Which of the 16 pieces may hold a root of G.

    **Returns:** `(live, variations)`, both `(16,)`: `live` is False exactly where the
    piece's Bernstein coefficients of G are all beyond the roundoff band on one side of 0
    (no root there, by the convex-hull property); `variations` the Descartes sign counts.
    """
    dtype = points.dtype
    eps = jnp.finfo(dtype).eps
    frame, _ = geo.ray_frame(o, d)
    p_rf = geo.to_ray_frame(frame, o, points)
    # the scaling of Exact.candidates: root locations and signs do not depend on it
    scale = jnp.max(jnp.abs(p_rf[:, :2])) + jnp.max(radii)
    scale = jnp.where(scale > 0, scale, 1)
    inv = 1 / scale
    coord = jnp.maximum(jnp.max(jnp.abs(p_rf)) * inv, 1)
    g, mag = _g_bernstein(p_rf * inv, radii * inv)
    tol = band * eps * coord * jnp.max(mag)
    gp = _halvings(g, _LEVELS)  # (16, 11)
    certain = (jnp.min(gp, axis=1) > tol) | (jnp.max(gp, axis=1) < -tol)
    variations = jax.vmap(bz.sign_variations)(gp)
    return ~certain, variations


class _Fallback(eqx.Module):
    todo: jax.Array  # (P,) pieces still to be solved exactly
    found: jax.Array
    s: jax.Array  # best hit so far, in units of |d|
    t: jax.Array
    piece: jax.Array
    endpoint: jax.Array
    steps: jax.Array
    complete: jax.Array


def certified_kernel(method, o, d, tmin, tmax, points, radii) -> Hit:
    """`Phantom(certified=True)` on one pair; see the module docstring.

    **Arguments:** `method` (the `Phantom` whose settings the piece iterations use), then
    the kernel arguments of `AbstractMethod.kernel`.

    **Returns:** a `Hit` (kind SIDE, or a cap kind with `endcaps=True`).
    """
    dtype = points.dtype
    n = _PIECES
    zero = jnp.zeros((), dtype)
    # no derivative through the search: make_hit re-attaches it at the root
    o_, d_, pts, rad = (lax.stop_gradient(v) for v in (o, d, points, radii))
    frame, dlen = geo.ray_frame(o_, d_)
    q = geo.to_ray_frame(frame, o_, pts)
    zmin, zmax = tmin * dlen, tmax * dlen
    rmax = jnp.max(rad)
    scale = jnp.max(jnp.abs(q)) + rmax
    tiny = jnp.square(jnp.finfo(dtype).eps * scale) + jnp.finfo(dtype).tiny

    # --- certificate -------------------------------------------------------------------
    live, variations = certificate(o_, d_, pts, rad)
    qs = bz.cubic_split_uniform(q, n)  # (P, 4, 3) ray frame
    rs = bz.cubic_split_uniform(rad, n)  # (P, 4)
    zlo = jnp.min(qs[:, :, 2], axis=1) - jnp.max(rs, axis=1)
    zhi = jnp.max(qs[:, :, 2], axis=1) + jnp.max(rs, axis=1)
    live = live & (zhi > zmin) & (zlo < zmax)

    # --- phantom iteration on the live pieces ----------------------------------------
    start = jax.vmap(lambda qq, rr: method._piece_start(qq, rr, zmin, zmax, tiny, False))
    st = start(qs, rs)
    st = eqx.tree_at(
        lambda s: (s.phase, s.evals, s.phantoms),
        st,
        (
            jnp.where(live, 0, 2).astype(jnp.int32),
            jnp.where(live, st.evals, 0),
            jnp.where(live, st.phantoms, 0),
        ),
    )
    step = jax.vmap(lambda s, qq, rr: method._piece_step(s, qq, rr, zmin, zmax, tiny))
    st = lax.while_loop(lambda s: jnp.any(s.phase < 2), lambda s: step(s, qs, rs), st)
    s_ph = jnp.where(st.found, st.s_hit / dlen, jnp.inf)
    best = jnp.argmin(s_ph)
    ph_found = st.found[best]

    # --- exact fallback on the pieces that may still hide a nearer hit ----------------
    exact = Exact(cull_backfaces=method.cull_backfaces)
    pw = bz.cubic_split_uniform(pts, n)  # (P, 4, 3) world frame
    zlo_w = zlo / dlen
    doubt = live & (~st.found | (variations >= 3))

    def need(fb):
        return fb.todo & (zlo_w < fb.s)

    def body(fb):
        key = jnp.where(need(fb), zlo_w, jnp.inf)
        i = jnp.argmin(key)
        c = exact.candidates(o_, d_, tmin, tmax, pw[i], rs[i])
        sk = jnp.where(c["accept"], c["s"], jnp.inf)
        j = jnp.argmin(sk)
        better = sk[j] < fb.s
        return _Fallback(
            todo=fb.todo & (jnp.arange(n) != i),
            found=fb.found | better,
            s=jnp.where(better, sk[j], fb.s),
            t=jnp.where(better, (i.astype(dtype) + c["t"][j]) / n, fb.t),
            piece=jnp.where(better, i, fb.piece).astype(jnp.int32),
            endpoint=jnp.where(better, 2, fb.endpoint).astype(jnp.int32),
            steps=(fb.steps + c["iterations"]).astype(jnp.int32),
            complete=fb.complete & c["complete"],
        )

    fb0 = _Fallback(
        todo=doubt,
        found=ph_found,
        s=jnp.where(ph_found, s_ph[best], jnp.inf),
        t=jnp.where(ph_found, (best.astype(dtype) + st.t_hit[best]) / n, zero),
        piece=best.astype(jnp.int32),
        endpoint=st.endpoint[best].astype(jnp.int32),
        steps=jnp.zeros((), jnp.int32),
        complete=jnp.ones((), bool),
    )
    fb = lax.while_loop(lambda f: jnp.any(need(f)), body, fb0)

    found, s_best, t_best = fb.found, fb.s, fb.t
    found, s_best, t_best, kind = method._with_caps(
        q, rad, zmin, zmax, tiny, found, s_best, t_best, scale=1 / dlen
    )

    iterations = jnp.sum(st.evals) + n + fb.steps
    # a piece whose iteration reached its cap was solved exactly: only the fallback can fail
    capped = ~fb.complete
    return geo.make_hit(
        hit=found,
        t=t_best,
        s=jnp.where(found, s_best, zero),
        kind=kind,
        o=o,
        d=d,
        points=points,
        radii=radii,
        iterations=iterations,
        result=jnp.where(capped, RESULTS.max_iterations, RESULTS.successful),
        normal_mode=method.normal,
        phantom_steps=jnp.sum(st.phantoms),
        endpoint=fb.endpoint,
        piece=fb.piece,
    )

"""Certified phantom: the phantom iteration, run only where a root certificate allows a root,
and backed by an exact solve wherever the iteration fails, so no root is ever hidden.

`CertifiedPhantom` is a method of its own (registered as "certified"); the contract's
spelling `pj.Phantom(certified=True)` builds it from the Phantom's settings
(`CertifiedPhantom.from_phantom`). It composes the two other kernels through their per-piece
interfaces: `Phantom.piece_start / piece_step / piece_result` for the iteration on a piece,
`Exact.candidates` for the exact solve of a piece. `splits` does not apply: the certificate's
16 pieces are the pieces.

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
1. Every live piece runs the phantom iteration of `Phantom.piece_start / piece_step` on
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

The batch schedule
------------------
Cost follows the work each pair needs, not the worst pair of the batch: pairs whose ray misses
the curve's enclosing cylinder or box (conservative bounds) are answered at once; the
certificate is computed only for the others, gathered into blocks (`_schedule.map_live`);
the live pieces run as lanes of `_schedule.run_lanes` (the plain phantom schedule); and each
round of the exact fallback gathers only the pairs that still need one, solving one piece per
pair and round, nearest first. A pair sees the same computation as alone, so the answers do
not depend on the batch.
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
from ._phantom import Phantom, _to_lanes
from ._schedule import map_live, run_lanes
from ._types import RESULTS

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


def certificate_in_frame(q, radii, band: float = 64.0):
    """Which of the 16 pieces may hold a root of G, from the ray-frame control points `q`.

    **Returns:** `(live, variations)`, both `(16,)`: `live` is False exactly where the
    piece's Bernstein coefficients of G are all beyond the roundoff band on one side of 0
    (no root there, by the convex-hull property); `variations` the Descartes sign counts.
    """
    eps = jnp.finfo(q.dtype).eps
    # the scaling of Exact.candidates: root locations and signs do not depend on it
    scale = jnp.max(jnp.abs(q[:, :2])) + jnp.max(radii)
    scale = jnp.where(scale > 0, scale, 1)
    inv = 1 / scale
    coord = jnp.maximum(jnp.max(jnp.abs(q)) * inv, 1)
    g, mag = _g_bernstein(q * inv, radii * inv)
    tol = band * eps * coord * jnp.max(mag)
    gp = _halvings(g, _LEVELS)  # (16, 11)
    certain = (jnp.min(gp, axis=1) > tol) | (jnp.max(gp, axis=1) < -tol)
    variations = jax.vmap(bz.sign_variations)(gp)
    return ~certain, variations


def certificate(o, d, points, radii, band: float = 64.0):
    """`certificate_in_frame` of one pair given in world coordinates."""
    from ._frame import ray_frame

    fr = ray_frame(o, d, jnp.zeros((), points.dtype), jnp.ones((), points.dtype), points, radii)
    return certificate_in_frame(fr.points, fr.radii, band)


@register("certified", variant_of="phantom")
class CertifiedPhantom(AbstractMethod):
    """The phantom iteration where a root certificate allows a root, and an exact solve
    wherever it may have missed one: never hides a root (see the module docstring).

    **Arguments (all static):** `max_iterations`, `tol`, `clamp`, `bisect_every`, `culling`,
    `endcaps`, `normal`, `cull_backfaces`, `first_pass`, `block`: as for `Phantom` (they set
    the iteration on each piece); `band`: the certificate's roundoff band in units of eps
    times the size of G's terms (default 64, as `Exact`).

    **Returns** (from `pj.intersect`): a `Hit`; `iterations` counts one certificate test per
    piece, the ray-cone evaluations of the live pieces and the isolation and polishing steps
    of the exact fallbacks (0 for a pair culled by its bounds); `piece` is the index of the
    piece (of 16) of the hit; `endpoint` 0 / 1 for a phantom start, 2 for a fallback hit.
    """

    max_iterations: int = eqx.field(default=40, static=True)
    tol: float = eqx.field(default=5e-5, static=True)
    clamp: float = eqx.field(default=0.5, static=True)
    bisect_every: int = eqx.field(default=4, static=True)
    culling: bool = eqx.field(default=True, static=True)
    endcaps: bool = eqx.field(default=False, static=True)
    normal: str = eqx.field(default="exact", static=True)
    cull_backfaces: bool = eqx.field(default=True, static=True)
    first_pass: int = eqx.field(default=6, static=True)
    block: int = eqx.field(default=16384, static=True)
    band: float = eqx.field(default=64.0, static=True)

    @classmethod
    def from_phantom(cls, p: Phantom) -> "CertifiedPhantom":
        """The certified method with a `Phantom`'s settings (`splits` does not apply)."""
        names = ("max_iterations", "tol", "clamp", "bisect_every", "culling", "endcaps",
                 "normal", "cull_backfaces", "first_pass", "block")
        return cls(**{k: getattr(p, k) for k in names})

    @property
    def phantom(self) -> Phantom:
        """The plain phantom that runs on each piece."""
        return Phantom(
            splits=_PIECES, max_iterations=self.max_iterations, tol=self.tol,
            clamp=self.clamp, bisect_every=self.bisect_every, culling=self.culling,
            endcaps=self.endcaps, normal=self.normal, cull_backfaces=self.cull_backfaces,
            first_pass=self.first_pass, block=self.block,
        )

    def kernel(self, o, d, tmin, tmax, points, radii):
        """One pair: the batch schedule on a batch of one (the same computation)."""
        add = lambda x: x[..., None]
        h = self.batch_kernel(*(add(x) for x in (o, d, tmin, tmax, points, radii)))
        return jax.tree_util.tree_map(lambda x: x[..., 0], h)

    def batch_kernel(self, o, d, tmin, tmax, points, radii):
        ph = self.phantom
        n = _PIECES
        dtype = points.dtype
        vm = lambda f: jax.vmap(f, in_axes=-1, out_axes=-1)
        n_pairs = o.shape[-1]

        # --- frame, bounds and the certificate (only for pairs the bounds do not cull) ----
        pieces, culled, frame = vm(ph.pair_pieces)(o, d, tmin, tmax, points, radii)
        q, dlen, zmin, zmax, tiny = frame
        radii_ = lax.stop_gradient(radii)
        q_arr = jnp.stack([jnp.stack(p) for p in q])  # (4, 3, P)
        live, variations = map_live(
            vm(lambda q, r: certificate_in_frame(q, r, self.band)), ~culled, (q_arr, radii_),
            (False, 0), block=self.block // 4,
        )  # (16, P) each
        zq = [pieces.q[i][2] for i in range(4)]  # each (16, P)
        rmax = functools.reduce(jnp.maximum, pieces.rr)
        zlo = functools.reduce(jnp.minimum, zq) - rmax
        zhi = functools.reduce(jnp.maximum, zq) + rmax
        live = live & (zhi > zmin) & (zlo < zmax)

        # --- the phantom iteration on the live pieces (the certificate replaces the
        # paper's skip rule and the piece bounds) ------------------------------------------
        lanes = jax.tree_util.tree_map(_to_lanes, pieces)
        it = vm(lambda p, skip: ph.piece_start(p, skip, skip_rule=False))(lanes, ~live.reshape(-1))
        it = run_lanes(vm(ph.piece_step), vm(ph.piece_running), it, lanes,
                       first_pass=self.first_pass, block=self.block)
        res = vm(ph.piece_result)(it, lanes)
        res = jax.tree_util.tree_map(lambda x: x.reshape((n, n_pairs)), res)
        evals = jnp.where(live, res.evaluations, 0)
        phantoms = jnp.where(live, res.phantoms, 0)
        found_ph = live & res.found
        s_ph = jnp.where(found_ph, res.s / dlen, jnp.inf)  # units of |d|
        best = jnp.argmin(s_ph, axis=0)
        pick = lambda a: jnp.take_along_axis(a, best[None], axis=0)[0]
        ph_found = pick(found_ph)

        # --- exact fallback, nearest doubtful piece first, only where it may beat the best --
        exact = Exact(cull_backfaces=self.cull_backfaces)
        pw = bz.cubic_split_uniform(lax.stop_gradient(points), n)  # (16, 4, 3, P) world
        rw = jnp.stack(pieces.rr, axis=1)  # (16, 4, P): radius pieces do not depend on the frame
        zlo_w = zlo / dlen
        todo = live & (~res.found | (variations >= 3))
        s_best = jnp.where(ph_found, pick(s_ph), jnp.inf)
        t_best = jnp.where(ph_found, (best.astype(dtype) + pick(res.t)) / n, 0).astype(dtype)
        piece_best = best.astype(jnp.int32)
        endpoint = pick(res.second).astype(jnp.int32)
        steps = jnp.zeros((n_pairs,), jnp.int32)
        complete = jnp.ones((n_pairs,), bool)

        def need(todo, s_best):
            return todo & (zlo_w < s_best)

        def solve(o, d, tmin, tmax, pw, rw, zlo_w, todo_need):
            """Per pair: the exact solve of its nearest piece that still needs one."""
            i = jnp.argmin(jnp.where(todo_need, zlo_w, jnp.inf))
            c = exact.candidates(o, d, tmin, tmax, pw[i], rw[i])
            sk = jnp.where(c["accept"], c["s"], jnp.inf)
            j = jnp.argmin(sk)
            return i.astype(jnp.int32), sk[j], c["t"][j], c["iterations"].astype(jnp.int32), c["complete"]

        def round_(carry):
            todo, s_best, t_best, piece_best, endpoint, steps, complete = carry
            nd = need(todo, s_best)
            i, sk, tk, k, ok = map_live(
                vm(solve), jnp.any(nd, axis=0),
                (lax.stop_gradient(o), lax.stop_gradient(d), tmin, tmax, pw, rw, zlo_w, nd),
                (0, jnp.inf, 0.0, 0, True), block=1024,
            )
            active = jnp.any(nd, axis=0)
            better = active & (sk < s_best)
            todo = todo & ~(active[None] & (jnp.arange(n)[:, None] == i[None]))
            return (
                todo,
                jnp.where(better, sk, s_best),
                jnp.where(better, (i.astype(dtype) + tk) / n, t_best).astype(dtype),
                jnp.where(better, i, piece_best),
                jnp.where(better, 2, endpoint),
                steps + jnp.where(active, k, 0),
                complete & (ok | ~active),
            )

        carry = (todo, s_best, t_best, piece_best, endpoint, steps, complete)
        carry = lax.while_loop(lambda c: jnp.any(need(c[0], c[1])), round_, carry)
        _, s_best, t_best, piece_best, endpoint, steps, complete = carry
        found = jnp.isfinite(s_best)

        def finish(found, s_best, t_best, piece_best, endpoint, steps, complete, evals,
                   phantoms, culled, q, dlen, zmin, zmax, tiny, o, d, points, radii):
            found, s_best, t_best, kind = ph._with_caps(
                q, lax.stop_gradient(radii), zmin, zmax, tiny, found, s_best, t_best,
                scale=1 / dlen, allowed=~culled,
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

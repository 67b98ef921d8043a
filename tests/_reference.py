"""Shared test helpers: the numpy Bezier reference, the fixed-shape batch runner, and the
straight tube that the golden cases use.

Compile time dominates the suite, and eager `pj.intersect` compiles its kernel once per
(method, chunk, dtype). `run` pads every paired batch to a multiple of `N` pairs (lane 0
repeated) and runs it in chunks of `N`, so a test of 2, 9, 64 or 10^4 pairs costs no kernel
compile beyond the one `(method, N, dtype)` program that every test module calling `run`
shares (in one process and, through `.jax_cache`, across runs); a longer batch only adds the
cheap gather and write of its shape. Elsewhere `pj.intersect(..., chunk_size=N)` does the
same.
"""

from __future__ import annotations

import jax
import numpy as np

import phantom_jax as pj
from phantom_jax._bezier import curve_at, radius_at, surface_distance  # noqa: F401 (re-export)

N = 64  # the batch size every `run` call compiles for (and test_reliability's batch)

STRAIGHT = np.array([[-1, 0, 0], [-1 / 3, 0, 0], [1 / 3, 0, 0], [1, 0, 0]], np.float64)


def straight(dtype=np.float64, r=0.1, n=None) -> pj.Curves:
    """A straight tube along x from -1 to 1 of radius `r` (batch `(n,)` if `n` is given)."""
    p, rad = STRAIGHT.astype(dtype), np.full(4, r, dtype)
    if n is not None:
        p, rad = np.broadcast_to(p, (n, 4, 3)), np.broadcast_to(rad, (n, 4))
    return pj.Curves(p, rad)


def down_rays(xs, dtype=np.float64, z=5.0) -> pj.Rays:
    """Rays straight down (-z) from height `z` above the points `(x, 0)`."""
    xs = np.asarray(xs, dtype)
    o = np.stack([xs, np.zeros_like(xs), np.full_like(xs, z)], -1)
    return pj.Rays(o, np.broadcast_to(np.array([0, 0, -1], dtype), o.shape))


def hidden_root_batch(n=N):
    """A loop that wraps around (ends near each other, middle far out): rays straight down
    onto c(1/2). From either end the phantom steps leave [0, 1] before reaching the root."""
    p = np.array([[0, 0, 0], [1, 2, 0], [1, -2, 0], [0, 0.3, 0.0]])
    mid = (p[0] + 3 * p[1] + 3 * p[2] + p[3]) / 8
    r = np.linspace(0.02, 0.2, n)
    x = np.linspace(-0.5, 0.5, n)[:, None] * np.array([[0.0, 1.0, 0.0]]) * r[:, None]
    o = mid + np.array([0, 0, 5.0]) + x
    d = np.tile([0, 0, -1.0], (n, 1))
    return pj.Rays(o, d), pj.Curves(np.tile(p, (n, 1, 1)), np.repeat(r[:, None], 4, 1))


def _pad(x, idx):
    return np.asarray(x)[idx]


def run(rays: pj.Rays, curves: pj.Curves, method="phantom", **options) -> pj.Hit:
    """`pj.intersect` of a paired batch `(n,)` on `N`-padded pairs; a numpy `Hit` of `(n,)`.

    Rays and curves are broadcast to one `(n,)` batch on the host, padded with copies of
    pair 0 to the next multiple of `N`, intersected in chunks of `N` (unless `options`
    names another `chunk_size`), and cut back to `n`.
    """
    (n,) = np.broadcast_shapes(rays.shape, curves.shape)
    bcast = lambda x, tail: np.broadcast_to(np.asarray(x), (n,) + tail)
    fields = [bcast(rays.origins, (3,)), bcast(rays.directions, (3,)), bcast(rays.tmin, ()),
              bcast(rays.tmax, ()), bcast(curves.points, (4, 3)), bcast(curves.radii, (4,))]
    idx = np.concatenate([np.arange(n), np.zeros((-n) % N, int)])
    o, d, tmin, tmax, p, r = (_pad(x, idx) for x in fields)
    options.setdefault("chunk_size", N)  # a longer batch runs eagerly in N-pair chunks
    h = pj.intersect(pj.Rays(o, d, tmin, tmax), pj.Curves(p, r), method, **options)
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[:n], jax.device_get(h))

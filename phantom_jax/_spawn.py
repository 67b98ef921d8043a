"""Spawning secondary rays from a hit without re-hitting the surface they leave.

A hit point carries roundoff (about eps * max|coord|, Embree's and pbrt's error model) and,
for "phantom", the iteration's stop tolerance: |dt| < 5e-5 of the curve parameter puts the
reported point off the surface by up to ~1e-3 of the tube radius (measured max on the
"hits" family, float32 and float64; median 1e-5; docs/precision.md). A secondary ray started exactly at the
reported point can therefore begin slightly inside the tube and, if it heads outwards,
cross its own surface at a tiny distance: "shadow acne" on long thin curves.

The rule (`offset_origin`)
--------------------------
Move the origin along the outward normal, on the side the new direction leaves to
(sign(d . n)), by

    delta = k * eps * max(|p|_inf, |r|) + radius_fraction * r,

- `k * eps * max|p|`: the coordinate-scaled roundoff band (Embree uses a few ulps of the
  largest coordinate, pbrt-v4 a propagated error bound; k = 64 covers the ray-frame rotation
  and the depth formula of both phantom and exact, measured);
- `radius_fraction * r`: the hit's distance from the true surface scales with the radius
  through the stop tolerance of the iteration (phantom) and the silhouette's square-root
  conditioning (both methods), not with the coordinates; the default 5e-3 r is five times
  the largest phantom surface error measured (1.04e-3 r; exact: 8e-4 r in float32,
  1e-13 r in float64; docs/precision.md) and invisible at any image resolution where the
  tube itself is resolved.

`spawn_rays` applies the rule to every hit of a `Hit` and returns `pj.Rays`; pairs that
missed get an empty interval (tmax = 0), so they never hit anything.

References: pbrt-v4 `OffsetRayOrigin` (Pharr, Jakob, Humphreys, "Physically Based
Rendering", 4th ed., Sec. 6.8.6); Wachter and Binder, "A Fast and Robust Method for
Avoiding Self-Intersection", Ray Tracing Gems ch. 6 (2019).
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from . import _bezier as bz
from ._types import Curves, Hit, Rays


def offset_origin(point, normal, direction, radius=None, *, k: float = 64.0,
                  radius_fraction: float = 5e-3):
    """An origin for a ray leaving the surface at `point`, offset so it cannot re-hit it.

    **Arguments:**

    - `point`, `normal`: `(..., 3)` the hit point and the unit outward normal.
    - `direction`: `(..., 3)` the new ray's direction (any length).
    - `radius`: optional `(...)` tube radius at the hit; adds `radius_fraction * radius`.
    - `k`: multiple of `eps * max|coord|` (roundoff band).
    - `radius_fraction`: fraction of the radius added to the offset.

    **Returns:** `(..., 3)` origin $p + \\mathrm{sign}(d \\cdot n)\\, \\delta\\, n$ with
    $\\delta = k\\,\\epsilon \\max(\\|p\\|_\\infty, r) + f r$.
    """
    point = jnp.asarray(point)
    dtype = point.dtype
    normal = jnp.asarray(normal, dtype)
    direction = jnp.asarray(direction, dtype)
    eps = jnp.finfo(dtype).eps
    coord = jnp.max(jnp.abs(point), axis=-1)
    r = jnp.zeros_like(coord) if radius is None else jnp.abs(jnp.asarray(radius, dtype))
    delta = jnp.asarray(k, dtype) * eps * jnp.maximum(coord, r) + jnp.asarray(
        radius_fraction, dtype
    ) * r
    side = jnp.where(jnp.sum(direction * normal, axis=-1) < 0, -1, 1).astype(dtype)
    return point + (side * delta)[..., None] * normal


def spawn_rays(hit: Hit, directions, curves: Curves | None = None, *, k: float = 64.0,
               radius_fraction: float = 5e-3, tmax=math.inf) -> Rays:
    """Secondary rays from the hits of `hit` along `directions`.

    **Arguments:**

    - `hit`: a `pj.Hit` of batch shape `A`.
    - `directions`: `(..., 3)` broadcasting to `A + (3,)`.
    - `curves`: optional `pj.Curves` the hits were computed on (broadcasting to `A`); with
      it the offset includes `radius_fraction * r(t_hit)`.
    - `k`, `radius_fraction`: see `offset_origin`.
    - `tmax`: the new rays' tmax (e.g. the light distance for shadow rays).

    **Returns:** `pj.Rays` of batch shape `A`; rays of pairs that missed have `tmax = 0`.
    """
    dtype = hit.point.dtype
    directions = jnp.broadcast_to(jnp.asarray(directions, dtype), hit.point.shape)
    radius = None
    if curves is not None:
        radii = jnp.broadcast_to(curves.radii, hit.shape + (4,))
        radius = bz.cubic_eval(jnp.moveaxis(radii, -1, 0), hit.t)
    o = offset_origin(hit.point, hit.normal, directions, radius, k=k,
                      radius_fraction=radius_fraction)
    tmax = jnp.where(hit.hit, jnp.asarray(tmax, dtype), jnp.zeros((), dtype))
    return Rays(o, directions, jnp.zeros((), dtype), tmax)

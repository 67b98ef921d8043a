"""Named, seeded families of ray / curve pairs for tests, comparisons and experiments.

Every family returns `(rays, curves)` of batch shape `(n,)` (pairs, not all-pairs), built
with numpy from a seed so that every run sees the same pairs. Each ray is aimed at a point
of its curve, offset sideways (perpendicular to the ray) by a multiple of the local radius,
so the hit rate is controlled: an offset below about one radius hits.

- "general": curved segments of length ~1, radius 0.02-0.1, random directions, about half
  hit.
- "thin": the same with radius/length ~ 1e-3.
- "parallel": rays within 2-15 degrees of the curve's tangent at the aim point.
- "near_miss": offsets between 0.9 and 1.1 radii (silhouette region).
- "bent": strongly bent segments (control polygon turning by up to ~270 degrees), radius
  0.01-0.04 so the radius of curvature stays above the radius.
- "hits": like "general" but every offset below 0.8 radii (all should hit).
"""

from __future__ import annotations

import numpy as np

from ._bezier import curve_at, radius_at
from ._types import Curves, Rays

FAMILIES = ("general", "thin", "parallel", "near_miss", "bent", "hits")


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _perp(d, rng):
    """A random unit vector perpendicular to each row of d."""
    v = rng.normal(size=d.shape)
    v = v - d * np.sum(v * d, axis=-1, keepdims=True)
    return _unit(v)


def random_curves(rng, n, *, length=1.0, r_range=(0.02, 0.1), bend=0.6):
    """Random cubic segments: a chord of the given length with interior control points
    displaced by up to `bend * length`; radii smooth between the two ends."""
    w0 = rng.uniform(-1, 1, size=(n, 3))
    chord = _unit(rng.normal(size=(n, 3))) * length
    w3 = w0 + chord
    w1 = w0 + chord / 3 + rng.normal(size=(n, 3)) * bend * length / 2
    w2 = w0 + 2 * chord / 3 + rng.normal(size=(n, 3)) * bend * length / 2
    points = np.stack([w0, w1, w2, w3], axis=1)
    r0 = rng.uniform(*r_range, size=n)
    r1 = rng.uniform(*r_range, size=n)
    radii = np.stack([r0, (2 * r0 + r1) / 3, (r0 + 2 * r1) / 3, r1], axis=1)
    radii = radii * rng.uniform(0.9, 1.1, size=(n, 4))
    return points, radii


def bent_curves(rng, n, *, r_range=(0.01, 0.04)):
    """Segments whose control polygon turns sharply (U-turns and hooks)."""
    w0 = rng.uniform(-1, 1, size=(n, 3))
    a = _unit(rng.normal(size=(n, 3)))
    b = _perp(a, rng)
    span = rng.uniform(0.2, 0.6, size=(n, 1))
    w1 = w0 + a * rng.uniform(0.5, 1.0, size=(n, 1))
    w2 = w1 + b * span + a * rng.uniform(-0.2, 0.2, size=(n, 1))
    w3 = w0 + b * span * rng.uniform(0.8, 1.4, size=(n, 1)) + a * rng.uniform(-0.5, 0.2, size=(n, 1))
    points = np.stack([w0, w1, w2, w3], axis=1)
    r = rng.uniform(*r_range, size=(n, 1))
    radii = np.repeat(r, 4, axis=1) * rng.uniform(0.8, 1.2, size=(n, 4))
    return points, radii


def aimed_rays(rng, points, radii, *, offset_range=(0.0, 2.0), direction=None, distance=(2.0, 5.0), ta=None):
    """Rays aimed at c(t_a) for random t_a, offset across the silhouette by `offset_range`
    radii (perpendicular to the ray and to the tangent at t_a)."""
    n = points.shape[0]
    ta = rng.uniform(0.02, 0.98, size=n) if ta is None else ta
    c = curve_at(points, ta)
    r = radius_at(radii, ta)
    d = _unit(rng.normal(size=(n, 3))) if direction is None else direction
    # offset across the tube's silhouette: perpendicular to the ray and to the tangent
    side = np.cross(d, curve_at(points, ta, derivative=True))
    side = _unit(side) * np.where(rng.uniform(size=(n, 1)) < 0.5, 1.0, -1.0)
    off = rng.uniform(*offset_range, size=(n, 1)) * r[:, None]
    dist = rng.uniform(*distance, size=(n, 1))
    o = c + off * side - dist * d
    # directions need not be unit length: scale them to exercise that path
    scale = rng.uniform(0.5, 2.0, size=(n, 1))
    return o, d * scale, ta


def make_family(name: str, n: int, seed: int = 0, dtype=np.float64):
    """Build `n` pairs of the named family.

    **Arguments:**

    - `name`: one of `FAMILIES`.
    - `n`: number of pairs.
    - `seed`: numpy seed.
    - `dtype`: numpy float dtype of the arrays.

    **Returns:** `(rays, curves)`, both of batch shape `(n,)`.
    """
    rng = np.random.default_rng([seed, FAMILIES.index(name) if name in FAMILIES else 99])
    if name == "general":
        p, r = random_curves(rng, n)
        o, d, _ = aimed_rays(rng, p, r)
    elif name == "hits":
        p, r = random_curves(rng, n)
        o, d, _ = aimed_rays(rng, p, r, offset_range=(0.0, 0.8))
    elif name == "thin":
        p, r = random_curves(rng, n, r_range=(0.0008, 0.0012))
        o, d, _ = aimed_rays(rng, p, r)
    elif name == "near_miss":
        p, r = random_curves(rng, n)
        o, d, _ = aimed_rays(rng, p, r, offset_range=(0.9, 1.1))
    elif name == "parallel":
        p, r = random_curves(rng, n, bend=0.3)
        ta = rng.uniform(0.1, 0.9, size=n)
        tang = _unit(curve_at(p, ta, derivative=True))
        ang = np.deg2rad(rng.uniform(2.0, 15.0, size=(n, 1)))
        d = _unit(np.cos(ang) * tang + np.sin(ang) * _perp(tang, rng))
        d = d * np.where(rng.uniform(size=(n, 1)) < 0.5, 1.0, -1.0)
        o, d, _ = aimed_rays(rng, p, r, offset_range=(0.0, 1.5), direction=d, ta=ta)
    elif name == "bent":
        p, r = bent_curves(rng, n)
        o, d, _ = aimed_rays(rng, p, r)
    else:
        raise ValueError(f"unknown family {name!r}; available: {', '.join(FAMILIES)}")
    return Rays(o.astype(dtype), d.astype(dtype)), Curves(p.astype(dtype), r.astype(dtype))

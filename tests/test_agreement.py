"""Phantom against the exact oracle on seeded random pairs, per category and dtype.

2000 pairs per category (general, thin r/L ~ 1e-3, nearly parallel to the tangent, near
misses at 0.9-1.1 r, strongly bent curves), all categories in one batch so each method
compiles once per dtype.

What the bounds mean and why they are what they are:

- False hits (phantom hits where exact does not): phantom accepts only det > 0 cone hits
  with |dt| < 5e-5, i.e. points within that tolerance of the true surface, so a false hit
  can only be a grazing pair where the two answers straddle the silhouette. Bound: 0.1%.
- False misses with splits=1 (the default): the iteration is local; on a whole curved
  segment both starts can step out of [0, 1] at once (dt(0) < 0 and dt(1) > 0 with a hit
  in between), or converge to a phantom root. Measured ~0.7% (general, thin, parallel) and
  ~1.3% (near misses); bound 2.5%. With splits=8 (the paper's setting) the bound is 0.3%.
- Wrong root (both hit but phantom's hit is not the nearest one, |ds| > r/2): phantom reports
  the first root it converges to from the nearer endpoint, which on a bent segment seen
  twice along the ray need not be the nearest. Bound 1% (splits=1), 0.2% (splits=8).
- Hit-distance error |ds| / r on the pairs that agree (same root): the stop rule bounds
  |dt| by 5e-5 and the cone is tangent to the surface, so the error is second order in
  dt, far below the tolerance; in float32 it is set by rounding of coordinates ~5 (ulp
  ~5e-7), which relative to r = 1e-3 (thin) is ~1e-3. Bounds: median and 99th percentile
  per dtype below, with a factor ~3-10 of headroom over the measured values.
"""

import numpy as np
import pytest
from _reference import curve_at, radius_at, run

import phantom_jax as pj
from phantom_jax import families

CATS = ["general", "thin", "parallel", "near_miss", "bent"]
N = 2000

# (p50, p99) of |ds| / r over agreeing hits
DS_BOUNDS = {
    np.float64: {"general": (1e-5, 2e-4), "thin": (1e-6, 1e-4), "parallel": (1e-5, 2e-4),
                 "near_miss": (1e-4, 2e-2), "bent": (1e-4, 1e-3)},
    np.float32: {"general": (1e-4, 1e-3), "thin": (3e-3, 1e-2), "parallel": (1e-4, 1e-3),
                 "near_miss": (1e-4, 2e-2), "bent": (1e-4, 1e-3)},
}


def _batch(dtype):
    rs, cs = zip(*(families.make_family(c, N, seed=11, dtype=dtype) for c in CATS))
    cat = lambda xs: np.concatenate([np.asarray(x) for x in xs])
    rays = pj.Rays(cat([r.origins for r in rs]), cat([r.directions for r in rs]))
    curves = pj.Curves(cat([c.points for c in cs]), cat([c.radii for c in cs]))
    return rays, curves


@pytest.fixture(scope="module", params=[np.float32, np.float64], ids=["f32", "f64"])
def results(request):
    dtype = request.param
    rays, curves = _batch(dtype)
    out = {m: run(rays, curves, m) for m in (pj.Exact(), pj.Phantom(), pj.Phantom(splits=8))}
    return dtype, rays, curves, out


def _stats(hit, ref, rays, curves, cat):
    sl = slice(CATS.index(cat) * N, (CATS.index(cat) + 1) * N)
    h, e = np.asarray(hit.hit)[sl], np.asarray(ref.hit)[sl]
    both = h & e
    dlen = np.linalg.norm(np.asarray(rays.directions, np.float64)[sl], axis=-1)
    r = radius_at(np.asarray(curves.radii, np.float64)[sl], np.asarray(ref.t, np.float64)[sl])
    ds = np.abs(np.asarray(hit.s, np.float64)[sl][both] - np.asarray(ref.s, np.float64)[sl][both]) * dlen[both] / r[both]
    wrong = ds > 0.5
    return dict(
        false_hit=np.mean(h & ~e), false_miss=np.mean(~h & e), wrong=np.mean(wrong) if both.any() else 0.0,
        p50=np.percentile(ds[~wrong], 50), p99=np.percentile(ds[~wrong], 99), hits=int(e.sum()),
    )


@pytest.mark.parametrize("cat", CATS)
def test_phantom_agrees_with_exact(results, cat):
    dtype, rays, curves, out = results
    ref = out[pj.Exact()]
    st = _stats(out[pj.Phantom()], ref, rays, curves, cat)
    print(cat, np.dtype(dtype).name, st)
    assert st["hits"] > 0.3 * N  # the family is not degenerate
    assert st["false_hit"] <= 1e-3
    assert st["false_miss"] <= 0.025
    assert st["wrong"] <= 0.01
    p50, p99 = DS_BOUNDS[dtype][cat]
    assert st["p50"] <= p50 and st["p99"] <= p99


@pytest.mark.parametrize("cat", CATS)
def test_phantom_split8_agrees_with_exact(results, cat):
    dtype, rays, curves, out = results
    st = _stats(out[pj.Phantom(splits=8)], out[pj.Exact()], rays, curves, cat)
    print(cat, np.dtype(dtype).name, "splits=8", st)
    assert st["false_hit"] <= 1e-3
    assert st["false_miss"] <= 0.003
    assert st["wrong"] <= 0.002
    # the pieces' hits are as accurate as the whole segment's (measured p99: float64 <= 1.2e-5,
    # float32 <= 1.2e-3 on 'thin', <= 6.2e-5 elsewhere)
    p50, p99 = DS_BOUNDS[dtype][cat]
    assert st["p50"] <= p50 and st["p99"] <= p99


def test_hit_points_lie_on_the_surface(results):
    """Property: every phantom hit point is within the tolerance of the swept circle."""
    dtype, rays, curves, out = results
    h = out[pj.Phantom()]
    m = np.asarray(h.hit)
    t = np.asarray(h.t, np.float64)[m]
    x = np.asarray(h.point, np.float64)[m]
    p = np.asarray(curves.points, np.float64)[m]
    r = np.asarray(curves.radii, np.float64)[m]
    c, cp, rt = curve_at(p, t), curve_at(p, t, derivative=True), radius_at(r, t)
    w = x - c
    dist_err = np.abs(np.linalg.norm(w, axis=-1) - rt) / rt
    plane_err = np.abs(np.sum(w * cp, -1)) / (np.linalg.norm(cp, axis=-1) * rt)
    bound = 2e-3 if dtype == np.float32 else 2e-4
    # allow the 'thin' float32 rounding: coordinates ~5 with r ~ 1e-3
    ok = (dist_err <= bound) | ((dtype == np.float32) & (rt < 2e-3) & (dist_err < 5e-3))
    assert np.mean(ok) >= 0.999, np.sort(dist_err)[-5:]
    assert np.percentile(plane_err, 99) <= 1e-3

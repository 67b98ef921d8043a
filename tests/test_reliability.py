"""Reliability: hostile input for every method, NaN lanes cost nothing, determinism, grazing
rays, secondary-ray spawning, and the memory guard.

Every intersection here is `_reference.run` (`pj.intersect` on batches of `N` pairs), so each
(method, dtype) is compiled once, for this module and every other one that uses `run`.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _reference import N, STRAIGHT, radius_at, run, surface_distance

import phantom_jax as pj

METHODS = pj.available_methods()  # the registry is the one list of methods


def straight(dtype, r=0.1):
    return STRAIGHT.astype(dtype), np.full(4, r, dtype)


# --- hostile input ---------------------------------------------------------------------------


def hostile_batch(dtype):
    """`N` pairs: good straight-tube hits everywhere, then one defect per listed lane.

    **Returns:** `(clean, dirty, expected_codes, lanes)`; `clean` is the batch before the
    defects, `lanes` maps a defect name to its lane.
    """
    o = np.tile(np.array([0.2, 0.0, 5.0], dtype), (N, 1))
    o[:, 0] = np.linspace(-0.8, 0.8, N).astype(dtype)
    d = np.tile(np.array([0.0, 0.0, -1.0], dtype), (N, 1))
    p0, r0 = straight(dtype)
    p = np.tile(p0, (N, 1, 1))
    r = np.tile(r0, (N, 1))
    tmin = np.zeros(N, dtype)
    tmax = np.full(N, np.inf, dtype)
    clean = (o.copy(), d.copy(), tmin.copy(), tmax.copy(), p.copy(), r.copy())
    R = pj.RESULTS
    defects = []  # (name, code, edit)
    for v, tag in ((np.nan, "nan"), (np.inf, "inf"), (-np.inf, "-inf")):
        for i in range(3):
            defects.append((f"origin[{i}]={tag}", R.nonfinite_input, ("o", (i,), v)))
            defects.append((f"direction[{i}]={tag}", R.nonfinite_input, ("d", (i,), v)))
        for j in range(4):
            defects.append((f"point[{j}]={tag}", R.nonfinite_input, ("p", (j, j % 3), v)))
            defects.append((f"radius[{j}]={tag}", R.nonfinite_input, ("r", (j,), v)))
    defects += [
        ("zero direction", R.zero_direction, ("d", slice(None), 0.0)),
        ("all points equal", R.degenerate_curve, ("p", slice(None), "equal")),
        ("negative radius", R.negative_radius, ("r", (2,), -0.05)),
        ("all radii negative", R.negative_radius, ("r", slice(None), -0.1)),
        ("zero radius", R.degenerate_curve, ("r", slice(None), 0.0)),
        ("tmin > tmax", R.invalid_interval, ("tmin", (), "inverted")),
        ("tmin nan", R.invalid_interval, ("tmin", (), np.nan)),
        ("tmax nan", R.invalid_interval, ("tmax", (), np.nan)),
    ]
    assert len(defects) + 4 <= N
    arrays = dict(o=o, d=d, tmin=tmin, tmax=tmax, p=p, r=r)
    expected = np.zeros(N, np.int32)
    lanes = {}
    for k, (name, code, (field, idx, v)) in enumerate(defects):
        lane = 2 + k  # lanes 0, 1 and the last ones stay good
        lanes[name] = lane
        expected[lane] = code
        a = arrays[field]
        if v == "equal":  # all control points equal
            a[lane] = a[lane, 0]
        elif v == "inverted":
            tmin[lane], tmax[lane] = 6.0, 1.0
        elif isinstance(idx, tuple) and len(idx) == 0:
            a[lane] = v
        else:
            a[lane][idx] = v
    dirty = (o, d, tmin, tmax, p, r)
    return clean, dirty, expected, lanes


def _pairs(arrays):
    o, d, tmin, tmax, p, r = arrays
    return pj.Rays(o, d, tmin, tmax), pj.Curves(p, r)


@pytest.mark.parametrize(
    "method, dtype",
    [(m, np.float64) for m in METHODS] + [("phantom", np.float32), ("exact", np.float32)],
)
def test_hostile_input_every_method(method, dtype):
    clean, dirty, expected, lanes = hostile_batch(dtype)
    hc = run(*_pairs(clean), method)
    hd = run(*_pairs(dirty), method)
    bad = expected != 0
    # every defect has its code and is a miss with finite placeholders
    for name, lane in lanes.items():
        assert hd.result[lane] == expected[lane], (name, pj.RESULTS.describe(hd.result[lane]))
    assert not hd.hit[bad].any()
    assert np.isinf(hd.s[bad]).all()
    for f in (hd.t, hd.point, hd.normal):
        assert np.isfinite(f).all()
    # the good pairs are exactly what they are in a clean batch
    assert hc.hit.all() and (hc.result == 0).all()
    good = ~bad
    for f in ("hit", "s", "t", "point", "normal", "iterations", "result"):
        np.testing.assert_array_equal(getattr(hd, f)[good], getattr(hc, f)[good], err_msg=f)
    # bad lanes stop at once: no more work than any clean lane, and the batch's most
    # expensive lane (which sets the vmapped loops' trip count) is not more expensive
    assert hd.iterations[bad].max() <= max(1, hc.iterations.min())
    assert hd.iterations.max() <= hc.iterations.max()


@pytest.mark.parametrize(
    "method, dtype",
    [(m, np.float64) for m in METHODS]  # cpa included: its w1 == w0 miss is fixed (_cpa._narrow)
    + [("phantom", np.float32), ("exact", np.float32)],
)
def test_zero_length_end_tangents_use_the_chord(method, dtype):
    """w1 == w0 and / or w2 == w3 (c'(0) = 0, c'(1) = 0): a straight tube all the same."""
    o = np.tile(np.array([0.0, 0.0, 5.0], dtype), (N, 1))
    x = np.linspace(-0.9, 0.9, N // 4)
    o[:, 0] = np.tile(x, 4).astype(dtype)
    d = np.tile(np.array([0.0, 0.0, -1.0], dtype), (N, 1))
    p0, r0 = straight(dtype)
    p = np.tile(p0, (N, 1, 1))
    q = N // 4
    p[q : 2 * q, 1] = p[q : 2 * q, 0]  # w1 == w0
    p[2 * q : 3 * q, 2] = p[2 * q : 3 * q, 3]  # w2 == w3
    p[3 * q :, 1] = p[3 * q :, 0]  # both
    p[3 * q :, 2] = p[3 * q :, 3]
    h = run(pj.Rays(o, d), pj.Curves(p, np.tile(r0, (N, 1))), method)
    assert (h.result == 0).all() and h.hit.all()
    for f in (h.s, h.t, h.point, h.normal):
        assert np.isfinite(f).all()
    # CPA reports the depth of the centre line (s = 5), the others the surface (s = 4.9)
    tol = 0.1 if method == "cpa" else 2e-3 if method in ("cylinders", "linearized") else 1e-4
    np.testing.assert_allclose(h.s, 4.9, atol=tol)
    np.testing.assert_allclose(h.point[:, 0], o[:, 0], atol=tol)
    if method in ("phantom", "exact"):
        np.testing.assert_allclose(h.normal, np.tile([0, 0, 1.0], (N, 1)), atol=1e-3)


@pytest.mark.parametrize("method", METHODS)
def test_radius_above_radius_of_curvature(method):
    """A hook with r far above its radius of curvature: the swept surface folds over itself.
    No crash, no NaN, no failure code; a hit, where reported, is the first front-facing
    point along the ray of a folded but valid surface."""
    dtype = np.float64
    rng = np.random.default_rng(7)
    p = np.array([[0, 0, 0], [1, 0, 0], [1, 0.2, 0], [0, 0.2, 0.0]])  # U-turn, R_c ~ 0.1
    pts = np.tile(p, (N, 1, 1))
    r = np.tile(np.full(4, 0.4), (N, 1))
    o = rng.uniform(-1, 2, size=(N, 3)) + np.array([0, 0, 3.0])
    aim = rng.uniform([-0.2, -0.3, -0.3], [1.2, 0.5, 0.3], size=(N, 3))
    rays = pj.Rays(o.astype(dtype), (aim - o).astype(dtype))
    h = run(rays, pj.Curves(pts.astype(dtype), r.astype(dtype)), method)
    assert set(np.unique(h.result)) <= {0, pj.RESULTS.max_iterations}
    for f in (h.t, h.point, h.normal):
        assert np.isfinite(f).all()
    assert np.isfinite(h.s[h.hit]).all() and np.isinf(h.s[~h.hit]).all()


def test_empty_batches_every_method():
    for method in METHODS:
        for dtype in (np.float32, np.float64):
            rays = pj.Rays(np.zeros((0, 3), dtype), np.ones((0, 3), dtype))
            curves = pj.Curves(np.zeros((0, 4, 3), dtype), np.ones((0, 4), dtype))
            h = pj.intersect(rays, curves, method)
            assert h.shape == (0,) and h.s.dtype == dtype and h.point.shape == (0, 3)
            # empty against non-empty broadcasts to empty
            h = pj.intersect(rays[:, None], pj.Curves(*straight(dtype)), method)
            assert h.shape == (0, 1)


def test_mixed_dtypes_raise_clearly():
    p, r = straight(np.float64)
    for method in METHODS:
        with pytest.raises(ValueError, match="dtype"):
            pj.intersect(pj.Rays(np.zeros(3, np.float32), np.ones(3, np.float32)),
                         pj.Curves(p, r), method)
    with pytest.raises(ValueError, match="dtype"):
        pj.Curves(p.astype(np.float32), r)
    with pytest.raises(ValueError, match="dtype"):
        pj.Rays(np.zeros(3, np.float32), np.ones(3))
    with pytest.raises(ValueError, match="tmin"):
        pj.Rays(np.zeros((2, 3), np.float32), np.ones((2, 3), np.float32), np.zeros(2))


# --- NaN lanes cost nothing --------------------------------------------------------------------


@pytest.mark.parametrize("method", ["phantom", "exact"])
def test_half_nan_batch_costs_no_more_than_clean(method):
    rays, curves = pj.families.make_family("general", N, seed=11)
    o = np.array(rays.origins)
    o[::2, 1] = np.nan
    hc = run(rays, curves, method)
    hn = run(pj.Rays(o, rays.directions), curves, method)
    assert (hn.result[::2] == pj.RESULTS.nonfinite_input).all()
    np.testing.assert_array_equal(hn.iterations[1::2], hc.iterations[1::2])
    np.testing.assert_array_equal(hn.s[1::2], hc.s[1::2])
    assert hn.iterations[::2].max() <= max(1, hc.iterations.min())
    assert hn.iterations.sum() < hc.iterations.sum()


# --- determinism -----------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["phantom", "exact"])
def test_bit_identical_run_to_run(method):
    rays, curves = pj.families.make_family("general", N, seed=12)
    a = run(rays, curves, method)
    b = run(rays, curves, method)
    for f in ("hit", "s", "t", "point", "normal", "iterations", "result"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


def test_bit_identical_under_outer_jit():
    """pj.intersect (its own jit) and jax.jit(pj.intersect) (inlined into an outer
    program, compiled afresh) give the same bits."""
    rays, curves = pj.families.make_family("general", N, seed=12)
    a = run(rays, curves, "phantom")
    b = jax.device_get(jax.jit(lambda r, c: pj.intersect(r, c, "phantom"))(rays, curves))
    for f in ("hit", "s", "t", "point", "normal", "iterations", "result"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


def test_kernel_without_jit_matches_batch():
    """The phantom kernel run eagerly (jax.disable_jit) on a few pairs, against the jitted
    batch: the same decisions, and s to a few ulps (eager op-by-op arithmetic may round
    differently from XLA's fused kernels, so bit equality is not promised here)."""
    rays, curves = pj.families.make_family("general", N, seed=12)
    a = run(rays, curves, "phantom")
    m = pj.Phantom()
    first_hit, first_miss = int(np.argmax(a.hit)), int(np.argmax(~a.hit))
    with jax.disable_jit():  # every op compiled on its own: two pairs (a hit, a miss) suffice
        for i in (first_hit, first_miss):
            h = m.kernel(rays.origins[i], rays.directions[i], rays.tmin[i], rays.tmax[i],
                         curves.points[i], curves.radii[i])
            assert bool(h.hit) == bool(a.hit[i])
            assert int(h.iterations) == int(a.iterations[i])
            if a.hit[i]:
                np.testing.assert_allclose(float(h.s), a.s[i], rtol=1e-13)


# --- grazing rays ----------------------------------------------------------------------------


# Measured on these 64 pairs against float64 exact (kernels of 2026-12-15 01:30 UTC):
# phantom float64 and float32: 3 hit flags differ (exact hits at the silhouette that phantom's
# |dt| < 5e-5 stop misses), |ds| / r <= 6.0e-4, hit points within 3.2e-4 r of the surface;
# exact float32: no flag differs, |ds| / r <= 1.1e-4, within 1.5e-5 r of the surface.
# Bounds: 5 flags (of 64), |ds| / r 2e-3, surface distance 1e-3 r (~3x the measured values).
GRAZING_FLAGS = 5
GRAZING_DS = 2e-3
GRAZING_SURFACE = 1e-3


@pytest.mark.parametrize(
    "method, dtype",
    [("phantom", np.float32), ("phantom", np.float64), ("exact", np.float32)],
)
def test_grazing_rays_agree_with_exact(method, dtype):
    """Rays aimed 0.99-1.01 r off the centre line (the silhouette band): the hit flags agree
    with float64 exact but for a pair or two straddling the silhouette, the hits agree in s
    and lie on the surface."""
    rng = np.random.default_rng(13)
    p, r = pj.families.random_curves(rng, N)
    o, d, _ = pj.families.aimed_rays(rng, p, r, offset_range=(0.99, 1.01))
    ref = run(pj.Rays(o, d), pj.Curves(p, r), "exact")
    h = run(pj.Rays(o.astype(dtype), d.astype(dtype)), pj.Curves(p.astype(dtype), r.astype(dtype)),
            method)
    assert ref.hit.any() and (~ref.hit).any()  # the band straddles the silhouette
    on = surface_distance(p[ref.hit], r[ref.hit], ref.t[ref.hit], ref.point[ref.hit])
    assert (on <= 1e-6 * radius_at(r[ref.hit], ref.t[ref.hit])).all()  # the reference itself
    flags = int(np.sum(h.hit != ref.hit))
    both = h.hit & ref.hit
    rad = radius_at(r, ref.t)
    ds = np.abs(h.s[both].astype(np.float64) - ref.s[both]) * np.linalg.norm(d[both], axis=-1) / rad[both]
    dist = surface_distance(p[h.hit], r[h.hit], h.t[h.hit].astype(np.float64),
                            h.point[h.hit].astype(np.float64)) / radius_at(r[h.hit], h.t[h.hit])
    print(f"{method} {np.dtype(dtype).name}: {flags} flags differ, |ds|/r max {ds.max():.2e}, "
          f"surface distance / r max {dist.max():.2e}")
    assert flags <= GRAZING_FLAGS
    assert ds.max() <= GRAZING_DS
    assert dist.max() <= GRAZING_SURFACE


# --- secondary rays ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "method, dtype",
    [("phantom", np.float32), ("phantom", np.float64), ("exact", np.float32),
     ("exact", np.float64)],
)
def test_spawned_rays_do_not_rehit_their_surface(method, dtype):
    """Secondary rays from every hit of the "hits" family, in random directions of the
    outer hemisphere down to grazing (n . d = 0.01), spawned by `pj.spawn_rays`: no hit
    closer than 1% of the radius (acne sits at the scale of the hit's error, <= 1e-3 r;
    a grazing ray on the concave side of a bend legitimately re-enters the tube after
    ~2 (n . d) R_bend, which is 0.02 r or more here)."""
    rays, curves = pj.families.make_family("hits", N, seed=14, dtype=dtype)
    h = run(rays, curves, method)
    assert h.hit.mean() > 0.9
    rng = np.random.default_rng(15)
    n = h.normal.astype(np.float64)
    v = rng.normal(size=(N, 3))
    v -= n * np.sum(v * n, -1, keepdims=True)
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    cos = np.concatenate([np.full(N // 2, 0.01), rng.uniform(0.01, 1, N - N // 2)])
    dirs = (cos[:, None] * n + np.sqrt(1 - cos[:, None] ** 2) * v).astype(dtype)
    sec = pj.spawn_rays(jax.tree_util.tree_map(jnp.asarray, h), dirs, curves)
    h2 = run(sec, curves, method)
    rad = radius_at(np.asarray(curves.radii, np.float64), h.t)
    near = h.hit & h2.hit & (h2.s * np.linalg.norm(dirs, axis=-1) < 0.01 * rad)
    assert not near.any(), (np.nonzero(near), h2.s[near] / rad[near])
    # a miss spawns an empty ray
    miss = jax.tree_util.tree_map(jnp.asarray, h)
    miss = pj.Hit(**{**{f: getattr(miss, f) for f in miss.__dataclass_fields__},
                     "hit": jnp.zeros(N, bool)})
    assert (np.asarray(pj.spawn_rays(miss, dirs).tmax) == 0).all()


def test_offset_origin_rule():
    p = jnp.asarray([[1e3, 0.0, 0.0]], jnp.float32)
    n = jnp.asarray([[0.0, 0.0, 1.0]], jnp.float32)
    out = pj.offset_origin(p, n, -n, 0.5)
    eps = np.finfo(np.float32).eps
    np.testing.assert_allclose(np.asarray(out)[0, 2], -(64 * eps * 1e3 + 5e-3 * 0.5), rtol=1e-6)
    assert out.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(pj.offset_origin(p, n, n))[0, 2], 64 * eps * 1e3,
                               rtol=1e-6)


# --- memory guard --------------------------------------------------------------------------


def test_memory_guard_raises_before_allocating():
    """10^11 pairs (a broadcast of 10^6 rays by 10^5 curves, nothing allocated yet) raise
    MemoryError at once, saying to split the batch. The budget, the chunk plan and the
    forced-limit cases are tests/test_memory.py's (the guard is `_memory.plan_chunk`)."""
    p, r = straight(np.float32)
    rays = pj.Rays(jnp.zeros((10**6, 1, 3), jnp.float32), jnp.ones((10**6, 1, 3), jnp.float32))
    curves = pj.Curves(jnp.broadcast_to(jnp.asarray(p), (10**5, 4, 3)),
                       jnp.broadcast_to(jnp.asarray(r), (10**5, 4)))
    with pytest.raises(MemoryError, match="split the batch"):
        pj.intersect(rays, curves)

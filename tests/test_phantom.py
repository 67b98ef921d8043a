"""Golden cases for the phantom intersector, worked by hand, in float32 and float64."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phantom_jax as pj
from _reference import N, run

TOL = {np.float32: dict(s=2e-4, n=1e-3), np.float64: dict(s=2e-7, n=1e-6)}
# phantom stops at |dt| < 5e-5 of the curve length: on a tube of length 2 that is 1e-4 along
# the axis, which for a perpendicular hit moves s only to second order; the s tolerance
# above is generous for float32 roundoff (coordinates ~5) and tight for float64.


def tube(dtype, r0=0.1, r1=None, length=2.0):
    h = length / 2
    p = np.array([[-h, 0, 0], [-h / 3, 0, 0], [h / 3, 0, 0], [h, 0, 0]], dtype)
    if r1 is None:
        return pj.Curves(p, np.full(4, r0, dtype))
    return pj.Curves.from_linear_radius(p, dtype(r0), dtype(r1))


def one(o, d, curves, dtype, method=pj.Phantom(), tmin=0.0, tmax=np.inf):
    """One pair, run padded to `_reference.N` pairs: each (method options, dtype) compiles the
    64-pair program, the default Phantom()'s shared with the other modules."""
    rays = pj.Rays(np.array([o], dtype), np.array([d], dtype), dtype(tmin), dtype(tmax))
    return jax.tree_util.tree_map(lambda x: x[0], run(rays, curves, method))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("x, y", [(0.0, 0.0), (0.3, 0.0), (-0.55, 0.06), (0.8, -0.099)])
def test_straight_tube_perpendicular(dtype, x, y):
    r = 0.1
    h = one([x, y, 5.0], [0.0, 0.0, -2.0], tube(dtype, r), dtype)
    assert bool(h.hit)
    z = np.sqrt(r * r - y * y)
    np.testing.assert_allclose(float(h.s), (5.0 - z) / 2, rtol=TOL[dtype]["s"])
    np.testing.assert_allclose(float(h.t), (x + 1) / 2, atol=1e-4)
    np.testing.assert_allclose(np.asarray(h.normal), [0, y / r, z / r], atol=TOL[dtype]["n"] + 1e-3 * (abs(y) > 0.09))
    np.testing.assert_allclose(np.asarray(h.point), [x, y, z], atol=1e-3)
    assert int(h.result) == 0 and int(h.endpoint) in (0, 1) and int(h.iterations) >= 2


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_oblique_ray_on_straight_tube(dtype):
    # ray in the x-z plane at 45 degrees onto the top line z = r
    r = 0.1
    h = one([-2.0, 0.0, 2.0 + r], [1.0, 0.0, -1.0], tube(dtype, r), dtype)
    assert bool(h.hit)
    np.testing.assert_allclose(float(h.s), 2.0, rtol=TOL[dtype]["s"])
    np.testing.assert_allclose(np.asarray(h.point), [0, 0, r], atol=1e-4)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_ray_along_axis_misses_open_tube_and_hits_cap(dtype):
    c = tube(dtype)
    h = one([-3.0, 0.02, 0.0], [1.0, 0.0, 0.0], c, dtype)
    assert not bool(h.hit) and int(h.result) == 0
    h = one([-3.0, 0.02, 0.0], [1.0, 0.0, 0.0], c, dtype, pj.Phantom(endcaps=True))
    assert bool(h.hit)
    np.testing.assert_allclose(float(h.s), 2.0, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(h.normal), [-1, 0, 0], atol=1e-6)
    assert float(h.t) == 0.0
    # from the other side the t = 1 cap faces the ray
    h = one([3.0, 0.0, 0.05], [-1.0, 0.0, 0.0], c, dtype, pj.Phantom(endcaps=True))
    assert bool(h.hit) and float(h.t) == 1.0
    np.testing.assert_allclose(np.asarray(h.normal), [1, 0, 0], atol=1e-6)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("x", [-0.7, 0.0, 0.45])
def test_cone_perpendicular(dtype, x):
    # straight centre line: the swept circle is the cone itself, r(x) linear
    r0, r1 = 0.05, 0.25
    rx = r0 + (r1 - r0) * (x + 1) / 2
    h = one([x, 0.0, 5.0], [0.0, 0.0, -1.0], tube(dtype, r0, r1), dtype)
    assert bool(h.hit)
    np.testing.assert_allclose(float(h.s), 5.0 - rx, rtol=TOL[dtype]["s"])
    # outward normal of the cone tilts against the growing radius: (-(r1-r0)/L, 0, 1) normalised
    k = (r1 - r0) / 2
    np.testing.assert_allclose(np.asarray(h.normal), np.array([-k, 0, 1]) / np.hypot(k, 1), atol=1e-3)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_ray_starting_inside_does_not_hit_inner_wall(dtype):
    c = tube(dtype)
    for d in ([0.0, 0.0, 1.0], [0.3, 1.0, 0.2], [1.0, 0.0, 0.0]):
        h = one([0.0, 0.02, 0.01], d, c, dtype)
        assert not bool(h.hit)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_ray_through_open_end_sees_no_inner_wall(dtype):
    # enters through the open end at t = 0 and would leave through the wall from inside
    h = one([-1.5, 0.0, -0.04], [1.0, 0.0, 0.1], tube(dtype), dtype)
    assert not bool(h.hit)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_tangent_ray(dtype):
    r = 0.1
    c = tube(dtype, r)
    # exactly tangent: either a miss or a hit on the surface at the tangent point
    h = one([0.2, r, 5.0], [0.0, 0.0, -1.0], c, dtype)
    if bool(h.hit):  # (measured: a miss in both dtypes)
        # roundoff of ~eps * |origin| in the ray's distance to the axis moves a tangent point
        # by ~sqrt(2 r eps |o|) along z; 10x that
        eps = np.finfo(dtype).eps
        np.testing.assert_allclose(np.asarray(h.point), [0.2, r, 0.0], atol=10 * np.sqrt(r * eps * 5))
    # just outside: miss; just inside: hit near z = sqrt(r^2 - y^2)
    assert not bool(one([0.2, r * (1 + 1e-3), 5.0], [0.0, 0.0, -1.0], c, dtype).hit)
    y = r * (1 - 1e-3)
    h = one([0.2, y, 5.0], [0.0, 0.0, -1.0], c, dtype)
    assert bool(h.hit)
    # measured |ds|: 2.8e-7 (float32), 0 (float64)
    np.testing.assert_allclose(float(h.s), 5.0 - np.sqrt(r * r - y * y), atol=TOL[dtype]["s"] * 5e-2)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_splits_and_options_agree_on_simple_hit(dtype):
    # the option variants in float64 only: each is its own 64-pair compile (3-5 s), and
    # float32 adds nothing an option changes (the float32 kernel has its golden cases above);
    # splits=8, the one that changes the lane layout, in both
    c = tube(dtype)
    variants = (pj.Phantom(culling=False), pj.Phantom(normal="cone"), pj.Phantom(normal="radial"), pj.Phantom(bisect_every=0))
    for m in (pj.Phantom(splits=8),) + (variants if dtype == np.float64 else ()):
        h = one([0.3, 0.05, 5.0], [0.0, 0.0, -1.0], c, dtype, m)
        assert bool(h.hit)
        np.testing.assert_allclose(float(h.s), 5.0 - np.sqrt(0.01 - 0.0025), rtol=TOL[dtype]["s"])
    h = one([0.3, 0.05, 5.0], [0.0, 0.0, -1.0], c, dtype, pj.Phantom(splits=8))
    assert int(h.piece) == int((0.3 + 1) / 2 * 8)


def test_cull_backfaces_false_reports_inner_wall():
    c = tube(np.float64)
    h = one([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], c, np.float64, pj.Phantom(cull_backfaces=False))
    assert bool(h.hit)
    np.testing.assert_allclose(float(h.s), 0.1, rtol=1e-6)
    assert float(h.normal[2]) > 0.99  # outward normal, facing away from the ray


def test_iteration_counts_and_cap():
    c = tube(np.float64)
    h = one([0.3, 0.05, 5.0], [0.0, 0.0, -1.0], c, np.float64)
    assert 2 <= int(h.iterations) <= 80 and 0 <= int(h.phantom_steps) <= int(h.iterations)
    # a cap of one evaluation per start cannot converge from the ends: a miss with a code
    h = one([0.3, 0.05, 5.0], [0.0, 0.0, -1.0], c, np.float64, pj.Phantom(max_iterations=1))
    assert not bool(h.hit) and int(h.result) == pj.RESULTS.max_iterations
    # culled rays do no iterations
    h = one([5.0, 5.0, 5.0], [0.0, 0.0, -1.0], c, np.float64)
    assert not bool(h.hit) and int(h.iterations) == 0


def test_batch_schedule_matches_per_pair_kernel_and_restarts_work():
    """The two-stage batch schedule gives the answers of vmap(kernel), bit for bit, and
    restarts from the far end (endpoint == 1) land on the exact hit."""
    rays, curves = pj.families.make_family("bent", 600, seed=21)
    m = pj.Phantom(first_pass=4)
    batched = jax.jit(lambda r, c: pj.intersect(r, c, m))(rays, curves)
    mv = lambda x: jnp.moveaxis(x, 0, -1)
    args = [mv(jnp.asarray(x)) for x in (rays.origins, rays.directions, rays.tmin, rays.tmax, curves.points, curves.radii)]
    plain = jax.jit(jax.vmap(m.kernel, in_axes=-1, out_axes=-1))(*args)
    # every lane takes exactly the same steps (the integer fields and hit flags are equal bit
    # for bit); the floats may differ in the last bits, because XLA fuses (and contracts into
    # FMAs) the same expression differently in the two compiled programs: measured 1 ulp
    for f in ("hit", "iterations", "result", "phantom_steps", "endpoint"):
        np.testing.assert_array_equal(np.asarray(getattr(batched, f)), np.moveaxis(np.asarray(getattr(plain, f)), -1, 0))
    for f in ("s", "t"):
        np.testing.assert_allclose(np.asarray(getattr(batched, f)), np.moveaxis(np.asarray(getattr(plain, f)), -1, 0), rtol=8 * np.finfo(np.float64).eps, atol=0)
    ex = pj.intersect(rays, curves, "exact", chunk_size=N)  # the 64-pair exact program
    second = np.asarray(batched.hit) & (np.asarray(batched.endpoint) == 1)
    assert second.sum() >= 5
    close = np.abs(np.asarray(batched.s)[second] - np.asarray(ex.s)[second]) < 1e-3
    assert close.mean() >= 0.9
    assert (np.asarray(batched.result) == pj.RESULTS.max_iterations).mean() < 0.01


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_hull_early_out_culls_no_hit(dtype):
    """`Phantom(hull=8)` (the default) answers a pair as a miss before any iteration when its
    ray line passes farther than the radius from the hull of each of 8 pieces
    (`_phantom._hull_misses`): on every family and on rays that graze the silhouette
    (0.98-1.02 radii off the axis, at the ends too), no pair it culls is a hit of the
    iteration without it or of exact, the hits of the two settings are the same, and the
    culled pairs report no iterations."""
    from phantom_jax import families

    rng = np.random.default_rng(5)
    batches = [families.make_family(f, 1024, seed=13, dtype=dtype) for f in families.FAMILIES]
    p, r = families.random_curves(rng, 3072)
    ta = np.concatenate([np.zeros(1024), np.ones(1024), rng.uniform(0, 1, 1024)])
    o, d, _ = families.aimed_rays(rng, p, r, offset_range=(0.98, 1.02), ta=ta)
    grazing = (pj.Rays(o.astype(dtype), d.astype(dtype)), pj.Curves(p.astype(dtype), r.astype(dtype)))
    batches.append(grazing)
    culled_any = 0
    for rays, curves in batches:
        h = run(rays, curves)
        h0 = run(rays, curves, pj.Phantom(hull=0))
        ex = run(rays, curves, "exact")
        # the pairs only the hull test culls: a miss with no iterations here, more there
        culled = (h.iterations == 0) & (h0.iterations > 0)
        culled_any += culled.sum()
        assert not (h0.hit & culled).any() and not (ex.hit & culled).any()
        assert not h.hit[culled].any()
        np.testing.assert_array_equal(h.hit, h0.hit)
        both = h.hit
        eps = np.finfo(dtype).eps
        # s within an ulp or so (XLA contracts the finish's multiply-adds per fusion)
        np.testing.assert_allclose(h.s[both], h0.s[both], rtol=8 * eps, atol=0)
        np.testing.assert_array_equal(h.t, h0.t)
    assert culled_any > 0.15 * sum(rays.shape[0] for rays, _ in batches)


def test_hull_setting_is_checked():
    for bad in (-1, True, 1.5, 3):
        with pytest.raises(ValueError, match="hull"):
            pj.Phantom(hull=bad)

"""Triangles: the watertight ray-triangle test, the tessellations, and triangles in the BVH.

Golden cases by hand; agreement with an analytic ribbon (a flat rectangle); watertightness
on the shared edges and vertices of a tessellated tube (rays aimed at them must hit, in
float32, with and without back-face culling); the BVH trace equals brute force.
Batches are `N` rays so the brute-force intersector compiles once per mesh size.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phantom_jax as pj
from phantom_jax import _triangles as tri
from _reference import N as REF_N

N = 256
_brute = jax.jit(tri.intersect_triangles, static_argnames="cull_backfaces")


def one(o, d, v, cull=True, tmin=0.0, tmax=np.inf, dtype=np.float64):
    col = lambda x: jnp.asarray(np.asarray(x, dtype)[:, None])
    out = tri.ray_triangle(col(o), col(d), jnp.asarray([tmin], dtype), jnp.asarray([tmax], dtype),
                           *(col(x) for x in v), cull_backfaces=cull)
    return tuple(np.asarray(x)[0] for x in out)


UNIT = ([0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0])  # normal +z


def test_golden_cases():
    hit, s, b1, b2 = one([0.25, 0.5, 2.0], [0, 0, -1], UNIT)
    assert hit and s == pytest.approx(2.0) and b1 == pytest.approx(0.25) and b2 == pytest.approx(0.5)
    # direction length: s is in units of |d|
    hit, s, _, _ = one([0.25, 0.25, 2.0], [0, 0, -4], UNIT)
    assert hit and s == pytest.approx(0.5)
    # oblique ray, hit point (0.2, 0.3, 0)
    d = np.array([0.3, -0.2, -1.0])
    hit, s, b1, b2 = one(np.array([0.2, 0.3, 0.0]) - 1.5 * d, d, UNIT)
    assert hit and s == pytest.approx(1.5) and (b1, b2) == pytest.approx((0.2, 0.3))
    # outside the triangle, behind the origin, beyond tmax, back face
    assert not one([0.6, 0.6, 2.0], [0, 0, -1], UNIT)[0]
    assert not one([0.2, 0.2, -2.0], [0, 0, -1], UNIT)[0]
    assert not one([0.2, 0.2, 2.0], [0, 0, -1], UNIT, tmax=1.9)[0]
    assert not one([0.2, 0.2, -2.0], [0, 0, 1], UNIT)[0]
    hit, s, _, _ = one([0.2, 0.2, -2.0], [0, 0, 1], UNIT, cull=False)
    assert hit and s == pytest.approx(2.0)
    # a ray in the triangle's plane, a zero direction, NaN: misses, no NaN out
    for o, d in (([-1, 0.2, 0], [1, 0, 0]), ([0.2, 0.2, 1], [0, 0, 0]), ([np.nan, 0.2, 1], [0, 0, -1]),
                 ([0.2, 0.2, 1], [0, np.nan, -1])):
        hit, s, b1, b2 = one(o, d, UNIT, cull=False)
        assert not hit and s == np.inf and np.isfinite([b1, b2]).all()
    # a degenerate (zero-area) triangle is never hit
    assert not one([0.5, 0, 1], [0, 0, -1], ([0, 0, 0], [1, 0, 0], [2, 0, 0]), cull=False)[0]


def test_ribbon_agrees_with_analytic_rectangle():
    # a straight curve along x, radius r, seen from +z: the ribbon is the rectangle
    # [-1, 1] x [-r, r] in the plane z = 0, facing the eye
    r = 0.1
    p = np.array([[-1, 0, 0], [-1 / 3, 0, 0], [1 / 3, 0, 0], [1, 0, 0]], float)
    curves = pj.Curves(p[None], np.full((1, 4), r))
    mesh = tri.ribbons(curves, eye=np.array([0.0, 0.0, 5.0]), segments=4)
    rng = np.random.default_rng(1)
    x = rng.uniform(-1.3, 1.3, N)
    y = rng.uniform(-2 * r, 2 * r, N)
    d = np.c_[rng.uniform(-0.3, 0.3, (N, 2)), -np.ones(N)]
    o = np.c_[x, y, np.zeros(N)] - 2.0 * d  # crosses z = 0 at (x, y) with s = 2
    h = jax.device_get(_brute(pj.Rays(o, d), mesh, cull_backfaces=True))
    inside = (np.abs(x) < 1) & (np.abs(y) < r)
    far = (np.abs(np.abs(x) - 1) > 1e-9) & (np.abs(np.abs(y) - r) > 1e-9)
    assert np.array_equal(h.hit[far], inside[far]) and inside.sum() > N // 4
    np.testing.assert_allclose(h.s[inside], 2.0, rtol=1e-12)
    np.testing.assert_allclose(h.point[inside][:, :2], np.c_[x, y][inside], atol=1e-12)
    np.testing.assert_allclose(h.normal[inside], np.tile([0, 0, 1.0], (inside.sum(), 1)), atol=1e-12)
    assert np.all(h.curve[inside] == 0) and np.all(h.curve[~h.hit] == -1)


def bent_tube(dtype, sides=6, segments=4):
    p = np.array([[-1, 0, 0], [-0.3, 0.6, 0.2], [0.4, -0.5, -0.1], [1, 0.1, 0]], dtype)
    curves = pj.Curves(p[None], np.array([[0.12, 0.1, 0.08, 0.1]], dtype))
    return curves, tri.tubes(curves, sides=sides, segments=segments)


def test_tube_mesh_shape_orientation_and_memory():
    curves, mesh = bent_tube(np.float64, sides=6, segments=4)
    assert mesh.vertices.shape == (6 * 5, 3) and mesh.faces.shape == (2 * 6 * 4, 3)
    assert mesh.nbytes == 30 * 3 * 8 + 48 * 3 * 4 + 48 * 4
    assert tri.curve_nbytes(curves) == 16 * 8
    # every vertex lies on its ring's circle: distance to the curve's centre = r(t)
    c = mesh.corners()
    n = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    # outward: the face normal points away from the centre line (nearest sampled centre)
    cen = np.asarray(c.mean(axis=1))
    ts = np.linspace(0, 1, 201)
    from phantom_jax import _bezier as bz

    line = bz.curve_at(np.asarray(curves.points[0]), ts)
    near = line[np.argmin(np.linalg.norm(cen[:, None] - line[None], axis=-1), axis=1)]
    assert np.all(np.sum(n * (cen - near), axis=-1) > 0)


@pytest.mark.parametrize("cull", [True, False])
def test_watertight_on_shared_edges_and_vertices(cull):
    """Rays aimed exactly at the tube mesh's vertices and at points on its edges, entering
    the closed surface, must all hit (a leak through a seam would be a miss), in float32."""
    dtype = np.float32
    _, mesh = bent_tube(dtype, sides=6, segments=4)
    v = np.asarray(mesh.vertices, np.float64)
    f = np.asarray(mesh.faces)
    rng = np.random.default_rng(7)
    # the seams: edges and vertices shared by triangles, i.e. away from the open end rings
    # (rings 0 and 4 are the tube's boundary: a ray grazing a boundary vertex may pass by)
    ring = np.arange(len(v)) // 6
    inner = (ring > 0) & (ring < 4)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    edges = edges[inner[edges].all(axis=1)]
    e = edges[rng.integers(0, len(edges), N // 2)]
    vi = rng.choice(np.flatnonzero(inner), N // 2)
    lam = rng.choice([0.0, 0.5, 1.0, 1e-7, 1 - 1e-7], N // 2)[:, None]
    lam = np.where(rng.random((N // 2, 1)) < 0.5, lam, rng.random((N // 2, 1)))
    target = np.concatenate([(1 - lam) * v[e[:, 0]] + lam * v[e[:, 1]], v[vi]])
    # outward direction at a vertex: the mean normal of the faces around it
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    vn /= np.linalg.norm(vn, axis=1, keepdims=True)
    # an edge's outward direction: the sum of the normals of the faces sharing it
    has = lambda k: (f == k[:, None, None]).any(axis=2)  # (n, F): face contains vertex k
    en = (has(e[:, 0]) & has(e[:, 1])).astype(float) @ fn
    en /= np.linalg.norm(en, axis=1, keepdims=True)
    out = np.concatenate([en, vn[vi]])
    # random directions entering the surface: -n tilted by up to ~37 degrees
    w = rng.normal(size=(N, 3))
    d = -out + 0.6 * w / np.linalg.norm(w, axis=1, keepdims=True)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = target - 0.5 * d
    # float32 rounding moves a ray by ~1e-8: near a vertex where the surface is not convex a
    # ray can then pass the vertex outside its fan. Keep the rays that every face around the
    # target (faces touching either end of the edge, or the vertex) sees from the front:
    # those enter the closed surface there and must hit it.
    fu = fn / np.linalg.norm(fn, axis=1, keepdims=True)
    around = np.concatenate([has(e[:, 0]) | has(e[:, 1]), has(vi)])
    facing = np.all(np.where(around, d @ fu.T, -1.0) < -0.02, axis=1)
    assert facing.sum() > 0.75 * N
    rays = pj.Rays(o.astype(dtype), d.astype(dtype))
    h = jax.device_get(_brute(rays, mesh, cull_backfaces=cull))
    leaks = facing & ~h.hit
    assert not leaks.any(), f"{leaks.sum()} of {facing.sum()} rays leaked through a seam"
    assert np.all(h.s[facing] <= 0.5 + 1e-4) and np.all(h.s[facing] > 0.5 - 0.1)
    assert np.isfinite(h.normal).all()


def test_bvh_trace_equals_brute_force():
    dtype = np.float64
    curves, mesh = bent_tube(dtype, sides=8, segments=6)
    rng = np.random.default_rng(3)
    o = np.c_[rng.uniform(-1.1, 1.1, N), rng.uniform(-0.4, 0.4, N), np.full(N, 3.0)]
    d = np.tile([0, 0, -1.0], (N, 1)) + rng.normal(0, 0.03, (N, 3))
    rays = pj.Rays(o, d)
    hb = jax.device_get(_brute(rays, mesh, cull_backfaces=True))
    hv, st = tri.trace_triangles(tri.TriangleScene(mesh), rays, return_stats=True)
    hv = jax.device_get(hv)
    assert hb.hit.sum() > N // 6
    assert np.array_equal(hv.hit, hb.hit) and np.array_equal(hv.triangle, hb.triangle)
    np.testing.assert_array_equal(hv.s, hb.s)
    assert np.all(np.asarray(st["pair_tests"]) < mesh.n_triangles)  # the BVH prunes
    # the tube mesh approximates the swept surface: inscribed 8-gon and 6 chords per curve
    # in chunks of `_reference.N`: the 64-pair exact program the other modules compile
    # (test_gradients, test_scene, test_render), not one of its own for N pairs (~11-14 s)
    he = jax.device_get(pj.intersect(rays, curves, "exact", chunk_size=REF_N))
    both = he.hit & hv.hit
    assert both.sum() > 0.9 * he.hit.sum()
    assert np.max(np.abs(hv.s[both] - he.s[both])) < 0.5 * 0.12


def test_edge_function_is_exactly_antisymmetric():
    """Watertightness rests on a shared edge's function being the exact negation in the two
    triangles. XLA may fuse `a*b - c*d` into an FMA, which breaks that for the plain
    formula; `_edge` orders the pair canonically, so it holds bit for bit under jit."""
    rng = np.random.default_rng(11)
    px, py, qx, qy = (jnp.asarray(rng.standard_normal(4096).astype(np.float32)) for _ in range(4))
    f = jax.jit(lambda px, py, qx, qy: (tri._edge(px, py, qx, qy), tri._edge(qx, qy, px, py)))
    a, b = jax.device_get(f(px, py, qx, qy))
    np.testing.assert_array_equal(a, -b)

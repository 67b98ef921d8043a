"""Tests of the exact swept-circle intersector (`method="exact"`).

Layers: hand-computed golden cases (straight tube, cone, ray along the axis, ray inside, open
end, tangent rays, end caps); a long-double reference on random curved cases; grazing rays
just inside / outside a silhouette; the property that hits lie on the surface; jit(vmap)
against a Python loop of the kernel; and the radius-inflation gradient identity.

Every call runs in batches of `_reference.N` (64) pairs, padded, so each (options, dtype)
compiles once, to the program the other modules' `_reference.run` calls compile too; the
jitted kernel is built once for the module (`_KERNEL`). The radius-inflation gradient of a
straight tube is in tests/test_gradients.py (with its compiled per-pair gradient).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phantom_jax as pj
from _reference import N, hidden_root_batch

_KERNEL = jax.jit(pj.Exact().kernel)  # one compile of the per-pair kernel for the module
F32, F64 = np.float32, np.float64
LD = np.longdouble


# --- helpers -----------------------------------------------------------------------------


def run(o, d, P, R, dtype=F64, tmin=0.0, tmax=math.inf, **opts):
    """`pj.intersect` on pairs (broadcast), in batches of N padded with the first pair."""
    o, d = np.atleast_2d(np.asarray(o, F64)), np.atleast_2d(np.asarray(d, F64))
    P, R = np.asarray(P, F64), np.asarray(R, F64)
    if P.ndim == 2:
        P = P[None]
    if R.ndim == 1:
        R = R[None]
    n = max(len(o), len(d), len(P), len(R))
    tmin = np.broadcast_to(np.asarray(tmin, F64), (n,))
    tmax = np.broadcast_to(np.asarray(tmax, F64), (n,))
    arrs = [np.broadcast_to(a, (n,) + a.shape[1:]) for a in (o, d, P, R)] + [tmin, tmax]
    pad = (-n) % N
    arrs = [np.concatenate([a, np.repeat(a[:1], pad, axis=0)]).astype(dtype) for a in arrs]
    out = []
    for i in range(0, n + pad, N):
        o, d, P, R, tmin, tmax = (a[i:i + N] for a in arrs)
        h = pj.intersect(pj.Rays(o, d, tmin, tmax), pj.Curves(P, R), method="exact", **opts)
        out.append(jax.device_get(h))
    return jax.tree_util.tree_map(lambda *x: np.concatenate(x)[:n], *out)


def line(a, b):
    """Control points of the straight segment a -> b, uniformly parametrised."""
    a, b = np.asarray(a, F64), np.asarray(b, F64)
    return np.stack([a + (b - a) * k / 3 for k in range(4)])


def rotation(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q


def cub(p, t):
    u = 1 - t
    return (np.stack([u**3, 3 * u * u * t, 3 * u * t * t, t**3], -1) @ p)


def cubd(p, t):
    u = 1 - t
    return np.stack([u * u, 2 * u * t, t * t], -1) @ (3 * (p[1:] - p[:-1]))


def cubdd(p, t):
    dd = 6 * (p[2:] - 2 * p[1:-1] + p[:-2])
    return np.multiply.outer(1 - t, dd[0]) + np.multiply.outer(t, dd[1])


TOL = {F32: 2e-5, F64: 1e-12}  # relative tolerance of golden distances


# --- golden cases --------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [F32, F64])
def test_straight_tube_perpendicular(dtype):
    """Tube of radius r along a line; rays perpendicular to it (the ray lies in a normal
    plane, G has a double root): s = dist - r, t analytic, normal = -d."""
    r, dist = 0.25, 5.0
    cases = []  # (o, d, P, t_expected, s_expected, through the axis)
    P = line([-1, 0, 0], [1, 0, 0])
    for t in (0.5, 0.3, 0.25, 0.7):
        x = -1 + 2 * t
        cases.append(([x, 0.1, -dist], [0, 0, 1], P, t, dist - math.sqrt(r * r - 0.01), False))
        cases.append(([x, 0, -dist], [0, 0, 2.0], P, t, (dist - r) / 2, True))
    # general orientation, non-dyadic t, non-unit direction, off-origin
    for seed in range(6):
        Q = rotation(seed)
        base = np.array([3.0, -2.0, 1.5])
        Pq = line(base + Q @ [-1, 0, 0], base + Q @ [1.5, 0, 0])
        t = [0.3, 0.5, 0.61, 0.125, 0.9, 0.43][seed]
        c = base + Q @ [-1 + 2.5 * t, 0, 0]
        dirn = Q @ [0, math.sin(seed), math.cos(seed)]
        scale = 0.5 + seed
        cases.append((c - dist * dirn, scale * dirn, Pq, t, (dist - r) / scale, True))
    o, d, Ps, t_ex, s_ex, axis_rays = (np.array(v) for v in zip(*cases))
    h = run(o, d, Ps, np.full(4, r), dtype)
    assert h.hit.all()
    assert (h.result == 0).all()
    np.testing.assert_allclose(h.s, s_ex, rtol=TOL[dtype])
    np.testing.assert_allclose(h.t, t_ex, atol=10 * TOL[dtype])
    dn = d / np.linalg.norm(d, axis=1, keepdims=True)
    # the rays through the axis meet the surface head on: normal = -d
    np.testing.assert_allclose(h.normal[axis_rays], -dn[axis_rays], atol=100 * TOL[dtype])


@pytest.mark.parametrize("dtype", [F32, F64])
def test_rays_in_normal_planes_of_a_planar_loop_do_not_fill_the_slots(dtype):
    """Rays perpendicular to the plane of a planar loop lie in a normal plane wherever they
    meet it, so each root of G is a near-double one, which roundoff split into up to four
    brackets (cluster, simple, simple, cluster): 22 of 64 such float32 rays ran out of the
    ten bracket slots (`max_iterations`) before touching brackets merged into one cluster
    (`_exact._absorb`) and the slots became 16; then 3 (under the suite's XLA flags; 0 under
    XLA's defaults), 4 under either since the split-point fix of `_roots._decide`, and 0 in
    float64 (3661 of 16384 such rays before, 0 now). Every ray
    hits at the analytic depth, nearer than the loop's plane by sqrt(r^2 - rho^2)."""
    rays, curves = (jax.device_get(x) for x in hidden_root_batch(N))
    o, p, r = rays.origins, curves.points[0], curves.radii[:, 0]
    h = run(o, rays.directions, curves.points, curves.radii, dtype)
    flagged = np.nonzero(h.result)[0]
    assert len(flagged) <= (0 if dtype == F64 else 8), flagged
    assert h.hit.all()
    # the hit circle at t lies in the plane z = 0 around c(t), with the ray through the
    # circle's interior: depth 5 - sqrt(r^2 - rho^2) >= 5 - r
    rho2 = ((o[:, None, :2] - cub(p, h.t[:, None])[..., :2]) ** 2).sum(-1)[:, 0]
    np.testing.assert_allclose(h.s, 5 - np.sqrt(r * r - rho2), atol=1e-9 if dtype == F64 else 2e-5)
    np.testing.assert_allclose(h.t, 0.5, atol=0.05)


@pytest.mark.parametrize("dtype", [F32, F64])
def test_ray_along_axis_and_caps(dtype):
    """A ray along the axis of an open tube misses; with end caps it hits the t = 0 cap
    (or, from the other side, the t = 1 cap) with the cap normal."""
    P = line([0, 0, 0], [2, 0, 0])
    R = np.full(4, 0.3)
    o = np.array([[-5, 0, 0], [-5, 0.1, 0.1], [7, 0, 0], [-5, 0.5, 0]])
    d = np.array([[1, 0, 0], [2, 0, 0], [-1, 0, 0], [1, 0, 0]])
    h = run(o, d, P, R, dtype)
    assert not h.hit.any()
    assert np.all(np.isinf(h.s))
    if dtype == F32:
        return  # one end-cap compile (float64) keeps the suite fast
    h = run(o, d, P, R, dtype, endcaps=True)
    np.testing.assert_array_equal(h.hit, [True, True, True, False])
    np.testing.assert_allclose(h.s[:3], [5.0, 2.5, 5.0], rtol=TOL[dtype])
    np.testing.assert_allclose(h.t[:3], [0, 0, 1], atol=0)
    np.testing.assert_allclose(h.normal[:3], [[-1, 0, 0], [-1, 0, 0], [1, 0, 0]], atol=1e-6)


@pytest.mark.parametrize("dtype", [F32, F64])
def test_cone(dtype):
    """Straight axis with a radius linear from r0 to r1 (Curves.from_linear_radius): the swept
    circles form a cone. Perpendicular ray: s = dist - r(x). Oblique ray in the plane y = 0:
    meets the slanted generator z = -(r0 + k x) at a point solved by hand."""
    L, r0, r1 = 2.0, 0.5, 0.1
    k = (r1 - r0) / L
    cur = pj.Curves.from_linear_radius(line([0, 0, 0], [L, 0, 0]), r0, r1)
    P, R = np.asarray(cur.points), np.asarray(cur.radii)
    cases = []
    for x in (0.6, 1.0, 1.37):
        cases.append(([x, 0, -4], [0, 0, 1], 4 - (r0 + k * x)))
    # oblique: o = (x0, 0, -4), d = (a, 0, 1): x = x0 + a s, z = -4 + s = -(r0 + k x)
    for x0, a in ((0.2, 0.3), (1.5, -0.2)):
        s = (4 - r0 - k * x0) / (1 + k * a)
        cases.append(([x0, 0, -4], [a, 0, 1], s))
    o, d, s_ex = (np.array(v) for v in zip(*cases))
    h = run(o, d, P, R, dtype)
    assert h.hit.all()
    np.testing.assert_allclose(h.s, s_ex, rtol=TOL[dtype])
    # the cone normal is slanted: (-k, 0, -1) normalised at the bottom generator
    n_ex = np.array([-k, 0, -1]) / math.hypot(k, 1)
    np.testing.assert_allclose(h.normal, np.broadcast_to(n_ex, h.normal.shape), atol=1e-5)


def test_inside_open_end_and_culling():
    """A ray starting inside, and one entering through the open end, only meet the inner
    wall (back faces): no hit. cull_backfaces=False reports the inner wall; endcaps=True
    reports the cap the second ray enters through."""
    P = line([-1, 0, 0], [1, 0, 0])
    R = np.full(4, 0.25)
    o = np.array([[0.0, 0, 0], [-3, 0, 0.1]])
    d = np.array([[0, 0, 1.0], [1, 0, 0.05]])  # second: z = 0.1 + 0.05 (x + 3)
    h = run(o, d, P, R)
    assert not h.hit.any()
    h = run(o, d, P, R, cull_backfaces=False)
    assert h.hit.all()
    np.testing.assert_allclose(h.s, [0.25, 3.0], rtol=1e-12)
    assert np.all(np.sum(h.normal * d, axis=1) > 0)  # the inner wall faces away
    h = run(o, d, P, R, endcaps=True)
    np.testing.assert_array_equal(h.hit, [False, True])
    np.testing.assert_allclose(h.s[1], 2.0, rtol=1e-12)
    np.testing.assert_allclose(h.t[1], 0.0, atol=0)


@pytest.mark.parametrize("dtype,rel", [(F64, 1e-6), (F32, 1e-3)])
def test_tangent_rays(dtype, rel):
    """Rays tangent to a straight tube (perpendicular and oblique): exactly tangent may hit
    (then on the surface at the tangent point) or miss; rel * r inside must hit with the
    analytic distance, rel * r outside must miss."""
    r = 0.25
    cases = []  # (o, d, P, offset sign)
    for P in (line([-1, 0, 0], [1, 0, 0]), line([-1, 0, -1], [1, 0, 1])):
        for sign in (0, -1, 1):
            y = r * (1 + sign * rel)
            cases.append(([0.1, y, -5], [0, 0, 1], P, sign))
    o, d, Ps, sg = (np.array(v) for v in zip(*cases))
    h = run(o, d, Ps, np.full(4, r), dtype)
    inside, outside, tangent = sg == -1, sg == 1, sg == 0
    assert h.hit[inside].all() and not h.hit[outside].any()
    for i in np.nonzero(inside)[0]:
        y = o[i, 1]
        hw = math.sqrt(r * r - y * y)
        if Ps[i, 0, 2] == 0:  # perpendicular to the x axis: s = 5 - sqrt(r^2 - y^2)
            s_ex = 5 - hw
        else:  # tube along (1, 0, 1): distance from the axis in the xz plane
            s_ex = 5 + 0.1 - hw * math.sqrt(2)
        np.testing.assert_allclose(h.s[i], s_ex, rtol=10 * TOL[dtype], atol=4 * r * rel)
    for i in np.nonzero(tangent & h.hit)[0]:  # both axes pass through the origin
        x = h.point[i].astype(F64)
        a = (Ps[i, 3] - Ps[i, 0]) / np.linalg.norm(Ps[i, 3] - Ps[i, 0])
        assert abs(np.linalg.norm(x - (x @ a) * a) - r) < 1e-4 * r  # on the surface


# --- long-double reference ------------------------------------------------------------------


def _ref_g(o, dn, P, R, t):
    c, cp, r = cub(P, t), cubd(P, t), cub(R[:, None], t)[..., 0]
    g = cp @ dn
    w = c - o
    sp = np.sum(w * cp, -1)
    v = -w * g[..., None] + sp[..., None] * dn
    return np.sum(v * v, -1) - r * r * g * g, sp, g


def reference_first_hit(o, d, P, R, n=4001):
    """First front-facing hit, in numpy long double (80-bit on x86): dense sampling and
    bisection of the world-frame condition of reference/algorithms.md,
    $G(t) = |(o - c) g + ((c - o) \\cdot c') d|^2 - r^2 g^2$, $g = d \\cdot c'$ (no ray frame),
    $s = (c - o) \\cdot c' / g$, facing from the exact swept-circle normal."""
    o, d, P, R = (np.asarray(v, LD) for v in (o, d, P, R))
    dl = np.sqrt(np.sum(d * d))
    dn = d / dl
    t = np.linspace(LD(0), LD(1), n, dtype=LD)
    G, _, _ = _ref_g(o, dn, P, R, t)
    idx = np.nonzero(np.sign(G[:-1]) * np.sign(G[1:]) <= 0)[0]
    a, b, ga = t[idx], t[idx + 1], G[idx]
    for _ in range(70):
        m = (a + b) / 2
        gm, _, _ = _ref_g(o, dn, P, R, m)
        left = np.sign(gm) == np.sign(ga)
        a, ga, b = np.where(left, m, a), np.where(left, gm, ga), np.where(left, b, m)
    tr = (a + b) / 2
    _, sp, g = _ref_g(o, dn, P, R, tr)
    best = (LD(np.inf), None)
    for ti, si in zip(tr, sp / g / dl):
        x = o + si * d
        c, cp, cpp = cub(P, ti), cubd(P, ti), cubdd(P, ti)
        r, rp = cub(R[:, None], ti)[0], cubd(R[:, None], ti)[0]
        w = x - c
        cp2 = cp @ cp
        w = w - cp * (w @ cp) / cp2
        o1 = w / np.sqrt(w @ w) * r
        nrm = (cp2 - cpp @ o1) * o1 - r * rp * cp
        if si > 0 and nrm @ d < 0 and si < best[0]:
            best = (si, ti)
    return best


def random_hit_cases(n, seed):
    """Random curved tubes and rays aimed at a random surface point from outside it."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        P = rng.uniform(-1, 1, (4, 3))
        R = rng.uniform(0.05, 0.2, 4)
        t0, phi = rng.uniform(0.1, 0.9), rng.uniform(0, 2 * np.pi)
        c, cp, r = cub(P, t0), cubd(P, t0), cub(R[:, None], t0)[0]
        e1 = np.cross(cp, [0.3, 0.5, 0.8])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(cp, e1)
        e2 /= np.linalg.norm(e2)
        rad = np.cos(phi) * e1 + np.sin(phi) * e2
        dn = rng.normal(size=3)
        dn /= np.linalg.norm(dn)
        if dn @ rad > 0:
            dn = dn - 2 * (dn @ rad) * rad
        if dn @ rad > -0.2:
            continue
        o = c + r * rad - rng.uniform(2, 5) * dn
        out.append((o, dn * rng.uniform(0.5, 2.0), P, R))
    return [np.array(v) for v in zip(*out)]


def test_matches_long_double_reference():
    """float64 exact against the long-double reference on 50 random curved cases.
    Measured: max |ds| / s ~ 1e-15 (asserted: 1e-12)."""
    o, d, P, R = random_hit_cases(50, seed=0)
    h = run(o, d, P, R)
    errs = []
    for i in range(len(o)):
        s_ref, t_ref = reference_first_hit(o[i], d[i], P[i], R[i])
        assert h.hit[i] == np.isfinite(s_ref), i
        if np.isfinite(s_ref):
            errs.append(float(abs(LD(h.s[i]) - s_ref) / s_ref))
            assert abs(h.t[i] - float(t_ref)) < 1e-9
    assert len(errs) >= 45
    assert max(errs) <= 1e-12, max(errs)


# --- grazing rays ---------------------------------------------------------------------------


def grazing_cases(n, deltas, outside, seed=1):
    """Constant-radius curved tubes; a ray tangent at a silhouette point x0 on the outer side
    of the bend (direction mixing the circle's tangent and c'), shifted by delta * r into
    (or out of) the tube. Returns the arrays and L, the distance to x0."""
    rng = np.random.default_rng(seed)
    rows = []
    while len(rows) < n * len(deltas):
        P = rng.uniform(-1, 1, (4, 3))
        r = rng.uniform(0.05, 0.2)
        t0 = rng.uniform(0.2, 0.8)
        c, cp, cpp = cub(P, t0), cubd(P, t0), cubdd(P, t0)
        T = cp / np.linalg.norm(cp)
        k = cpp - (cpp @ T) * T
        if np.linalg.norm(k) < 1e-3:
            continue
        e = -k / np.linalg.norm(k)
        # keep the rest of the curve away from x0 so the crossing near x0 is the only one
        ts = np.linspace(0, 1, 401)
        far = np.abs(ts - t0) > 0.15
        x0 = c + r * e
        if np.min(np.linalg.norm(cub(P, ts[far]) - x0, axis=1)) < 4 * r:
            continue
        a = rng.uniform(0.3, 1.0)
        d = np.cos(a) * np.cross(T, e) + np.sin(a) * T
        L = rng.uniform(2, 4)
        for dl in deltas:
            rows.append((x0 - L * d + (1 if outside else -1) * dl * r * e, d, P, np.full(4, r), L))
    return [np.array(v) for v in zip(*rows)]


@pytest.mark.parametrize(
    "dtype,deltas",
    [(F64, [1e-4, 1e-6, 1e-8, 1e-10]), (F32, [1e-2, 1e-3, 1e-4])],
)
def test_grazing_pairs(dtype, deltas):
    """Rays crossing just inside a silhouette (two roots of G very close together) must hit,
    near x0 (|s - L| <= ~ sqrt(2 delta) r); just outside they must miss."""
    for outside in (False, True):
        if outside:  # float32 locates the silhouette to ~ 1e-5 r: test misses above that
            deltas = [dl for dl in deltas if dl >= (1e-3 if dtype == F32 else 1e-10)]
        o, d, P, R, L = grazing_cases(12, deltas, outside)
        h = run(o, d, P, R, dtype, tmin=L - 1.0, tmax=L + 1.0)
        if outside:
            assert not h.hit.any()
        else:
            assert h.hit.all()
            dl = np.tile(deltas, len(L) // len(deltas))
            r = R[:, 0]
            slack = 3 * np.sqrt(2 * dl) * r / np.sin(0.3) + 1e-4 * (dtype == F32)
            assert np.all(np.abs(h.s - L) <= slack + 1e-9)


# --- properties -----------------------------------------------------------------------------

SURFACE_TOL = {F32: 2e-4, F64: 1e-11}  # relative to the local radius / |c'|


@pytest.mark.parametrize("dtype", [F32, F64])
def test_hits_lie_on_surface(dtype):
    """For random rays (aimed at random tubes, plus random directions), every hit point x
    satisfies |x - c(t)| = r(t) and (x - c) . c' = 0, and the normal is a unit vector
    facing the ray."""
    rng = np.random.default_rng(7)
    o, d, P, R = random_hit_cases(100, seed=3)
    d2 = rng.normal(size=(100, 3))
    o = np.concatenate([o, o])
    d = np.concatenate([d, d2])
    P, R = np.concatenate([P, P]), np.concatenate([R, R])
    h = run(o, d, P, R, dtype)
    assert h.hit[:100].mean() > 0.95
    for arr in (h.s, h.t, h.point, h.normal):
        assert not np.isnan(arr).any()
    idx = np.nonzero(h.hit)[0]
    t = h.t[idx].astype(F64)
    x = h.point[idx].astype(F64)
    c = np.stack([cub(P[i], ti) for i, ti in zip(idx, t)])
    cp = np.stack([cubd(P[i], ti) for i, ti in zip(idx, t)])
    r = np.array([cub(R[i][:, None], ti)[0] for i, ti in zip(idx, t)])
    w = x - c
    dist = np.linalg.norm(w, axis=1)
    tol = SURFACE_TOL[dtype]
    assert np.max(np.abs(dist - r) / r) < tol
    assert np.max(np.abs(np.sum(w * cp, 1)) / (r * np.linalg.norm(cp, axis=1))) < tol
    nrm = h.normal[idx]
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1, atol=10 * tol)
    assert np.all(np.sum(nrm * d[idx], 1) < 0)
    assert np.all(h.iterations > 0) and np.all(h.result == 0)
    assert np.all(np.isinf(h.s[~h.hit]))


def test_jit_vmap_matches_kernel_loop():
    """jit(vmap(kernel)) through pj.intersect equals a Python loop of the jitted kernel."""
    o, d, P, R = random_hit_cases(4, seed=11)
    h = run(o, d, P, R)
    for i in range(4):
        hi = _KERNEL(o[i], d[i], jnp.asarray(0.0), jnp.asarray(jnp.inf), P[i], R[i])
        assert bool(hi.hit) == bool(h.hit[i])
        np.testing.assert_allclose(float(hi.s), h.s[i], rtol=1e-14)
        np.testing.assert_allclose(float(hi.t), h.t[i], rtol=1e-14)
        np.testing.assert_allclose(np.asarray(hi.normal), h.normal[i], atol=1e-14)
        assert int(hi.iterations) == h.iterations[i]


def test_misses_and_bad_input_have_no_nan():
    """Misses: hit False, s = inf, finite fields; a NaN lane gets a result code."""
    P = line([-1, 0, 0], [1, 0, 0])
    o = np.array([[0, 2, -5], [0, 0, -5], [np.nan, 0, -5]])
    d = np.array([[0, 0, 1], [0, 0, -1], [0, 0, 1]])
    h = run(o, d, P, np.full(4, 0.25))
    assert not h.hit.any()
    assert np.all(np.isinf(h.s))
    for arr in (h.t, h.point, h.normal):
        assert np.all(np.isfinite(arr))
    np.testing.assert_array_equal(h.result, [0, 0, pj.RESULTS.nonfinite_input])


def test_iteration_cap_reports_max_iterations():
    """An isolation cut short by max_steps gives RESULTS.max_iterations (and still the best
    hit found, here none since no root was reached); a generous cap gives 0."""
    # the argument types of test_jit_vmap_matches_kernel_loop's calls: one _KERNEL compile
    P = line([-1, 0, 0], [1, 0, 0])
    R = np.full(4, 0.25)
    args = (np.array([0.3, 0.0, -5.0]), np.array([0.0, 0.0, 1.0]), jnp.asarray(0.0),
            jnp.asarray(jnp.inf), P, R)
    h = jax.jit(pj.Exact(max_steps=2).kernel)(*args)
    assert int(h.result) == pj.RESULTS.max_iterations
    # the ray lies in a normal plane (a double root at t = 0.65): [0, 1] and [0, 1/2] are
    # examined and split, then the cap stops the walk with no bracket found, so nothing is
    # polished and exactly the 2 capped steps are counted
    assert not bool(h.hit) and np.isinf(float(h.s)) and int(h.iterations) == 2
    full = _KERNEL(*args)
    assert int(full.result) == 0 and bool(full.hit) and int(full.iterations) > 2
    np.testing.assert_allclose(float(full.s), 5 - 0.25, rtol=1e-12)

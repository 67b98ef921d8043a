"""Tests of the three baselines: "cpa" (Reshetov 2017), "linearized" (pbrt-v4 adaptive
linearization / Embree fixed segments) and "cylinders" (Sedaghat 2010).

Layers: hand-computed golden cases on a straight tube; seeded property loops (each method's
hits lie on its own surface); convergence against a dense-sampling reference of the true
swept tube as n / depth grows; the CPA failure case of the 2017 slides; bad input; and
jit(vmap) against a loop. Every batch is padded to one size `_N`, so each method
configuration compiles once per dtype.
"""

from __future__ import annotations

from math import comb

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phantom_jax as pj

DTYPES = (np.float32, np.float64)
# absolute tolerance on s / distances for unit-sized scenes, per dtype
TOL = {np.float32: 2e-4, np.float64: 1e-9}
# every call is padded to this batch size, tests/_reference.py's: one compile per method and
# dtype, shared with the other modules' `_reference.run` calls of the same method
from _reference import N as _N, run  # noqa: E402

_RAYS = 32  # rays of the own-surface property test

# The method configurations used below, shared between tests (each compiles once per dtype;
# XLA's CPU compile of one kernel takes 1.5-5 s, which sizes this file).
CYL4, CYL8, CYL16, CYL32 = (pj.Cylinders(n=n) for n in (4, 8, 16, 32))
CYL3_JOINTS = pj.Cylinders(n=3, joints=True)
CYL8_BOTH = pj.Cylinders(n=8, cull_backfaces=False)
CYL4_CAPS = pj.Cylinders(n=4, endcaps=True)
LIN = pj.Linearized()
LIN_RIBBON = pj.Linearized(surface=False)
LIN_COARSE = pj.Linearized(eps_scale=1.0)
LIN_FINE = pj.Linearized(eps_scale=0.01)
LIN_FIXED = {k: pj.Linearized(fixed_depth=k) for k in (2, 3, 4, 5)}
CPA_AXIS = pj.CPA()
CPA_SURF = pj.CPA(surface=True)
CPA_CONV = pj.CPA(refine="converge")


def _run(method, o, d, points, radii, tmin=0.0, tmax=np.inf, dtype=np.float64):
    """`pj.intersect` on a batch of pairs padded to `_N` (numpy results, sliced back)."""
    o, d = np.atleast_2d(o), np.atleast_2d(d)
    points = np.asarray(points, float)
    radii = np.asarray(radii, float)
    if points.ndim == 2:
        points = points[None]
        radii = radii[None]
    n = max(len(o), len(d), len(points))
    assert n <= _N
    tmin = np.broadcast_to(np.asarray(tmin, float), (n,))
    tmax = np.broadcast_to(np.asarray(tmax, float), (n,))

    def pad(x):
        x = np.broadcast_to(x, (n,) + x.shape[1:])
        return np.concatenate([x, np.repeat(x[-1:], _N - n, axis=0)]).astype(dtype)

    rays = pj.Rays(pad(o), pad(d), pad(tmin), pad(tmax))
    curves = pj.Curves(pad(points), pad(radii))
    h = pj.intersect(rays, curves, method)
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[:n], h)


# --- numpy reference for the swept circle ----------------------------------------------------


def _bez(p, t, k=0):
    p = np.asarray(p, float)
    t = np.asarray(t, float)
    for _ in range(k):
        p = (p.shape[0] - 1) * (p[1:] - p[:-1])
    n = p.shape[0] - 1
    b = np.stack([comb(n, i) * t**i * (1 - t) ** (n - i) for i in range(n + 1)], -1)
    return b @ p


def _swept_g(o, d, p, r, t):
    c, cp, rr = _bez(p, t), _bez(p, t, 1), _bez(r, t)
    g = cp @ d
    num = np.sum((c - o) * cp, -1)
    v = (o - c) * g[..., None] + num[..., None] * d
    return np.sum(v * v, -1) - rr * rr * g * g, num, g


def swept_first_hit(o, d, p, r, tmin=0.0, tmax=np.inf, samples=20001):
    """First front-facing crossing `(s, t)` of the ray with the swept circle, `(inf, nan)` on
    a miss: sign changes of the degree-10 condition G(t) (reference/algorithms.md) on a dense
    grid, refined by bisection; facing from the exact envelope normal. Not for rays lying in
    a normal plane (G vanishes identically there)."""
    o, d, p, r = (np.asarray(a, float) for a in (o, d, p, r))
    t = np.linspace(0, 1, samples)
    f = _swept_g(o, d, p, r, t)[0]
    i = np.nonzero(np.sign(f[:-1]) * np.sign(f[1:]) < 0)[0]
    a, b, fa = t[i], t[i + 1], f[i]
    for _ in range(50):
        m = 0.5 * (a + b)
        fm = _swept_g(o, d, p, r, m)[0]
        same = np.sign(fm) == np.sign(fa)
        a, fa, b = np.where(same, m, a), np.where(same, fm, fa), np.where(same, b, m)
    tt = 0.5 * (a + b)
    _, num, g = _swept_g(o, d, p, r, tt)
    s = num / g
    x = o + s[:, None] * d
    c, cp, cpp = _bez(p, tt), _bez(p, tt, 1), _bez(p, tt, 2)
    rr, rp = _bez(r, tt), _bez(r, tt, 1)
    w = x - c
    w = w - cp * (np.sum(w * cp, -1) / np.sum(cp * cp, -1))[:, None]
    o1 = w / np.linalg.norm(w, axis=-1, keepdims=True) * rr[:, None]
    nrm = (np.sum(cp * cp, -1) - np.sum(cpp * o1, -1))[:, None] * o1 - (rr * rp)[:, None] * cp
    ok = (s > tmin) & (s < tmax) & (np.sum(nrm * d, -1) < 0)
    if not ok.any():
        return np.inf, np.nan
    k = np.argmin(np.where(ok, s, np.inf))
    return s[k], tt[k]


# --- scenes -------------------------------------------------------------------------------------

STRAIGHT = np.array([[0, 0, 0], [1 / 3, 0, 0], [2 / 3, 0, 0], [1, 0, 0]], float)
R_TUBE = 0.1
BENT = np.array([[0, 0, 0], [1, 2, 0], [2, -2, 0.5], [3, 0, 0]], float)
BENT_R = np.array([0.05, 0.08, 0.08, 0.05])


def _bent_rays(seed, count):
    """Rays aimed from 4 units away at points near the bent curve, random directions."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(0.1, 0.9, count)
    target = _bez(BENT, t) + rng.normal(0, 0.02, (count, 3))
    d = rng.normal(0, 1, (count, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d *= rng.uniform(0.5, 2.0, (count, 1))  # non-unit directions
    return target - 4 * d / np.linalg.norm(d, axis=1, keepdims=True), d


# --- golden cases ---------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
def test_golden_straight_tube(dtype):
    """Perpendicular rays at a straight tube of radius 0.1: offsets y = 0, 0.05, 0.2 (miss)."""
    z0 = 5.0
    ys = np.array([0.0, 0.05, 0.2])
    o = np.stack([np.full(3, 0.4), ys, np.full(3, z0)], -1)
    d = np.array([0.0, 0.0, -2.0])  # |d| = 2: s is in units of |d|
    chord = np.sqrt(np.maximum(R_TUBE**2 - ys**2, 0))
    s_surface = (z0 - chord) / 2
    s_axis = np.full(3, z0 / 2)
    hits = np.array([True, True, False])
    tol = TOL[dtype]
    radii = np.full(4, R_TUBE)
    cases = {CYL8: s_surface, LIN: s_surface, LIN_FIXED[3]: s_surface, CPA_AXIS: s_axis}
    if dtype == np.float64:  # (fewer compiles: the variants run in float64 only)
        cases.update(
            {CYL3_JOINTS: s_surface, LIN_RIBBON: s_axis, CPA_SURF: s_surface, CPA_CONV: s_axis}
        )
    for method, want in cases.items():
        h = _run(method, o, d, STRAIGHT, radii, dtype=dtype)
        assert h.s.dtype == dtype
        np.testing.assert_array_equal(h.hit, hits, err_msg=str(method))
        np.testing.assert_allclose(h.s[:2], want[:2], atol=tol, err_msg=str(method))
        assert np.isinf(h.s[2]) and np.all(h.result == 0)
        np.testing.assert_allclose(h.t[:2], 0.4, atol=10 * tol, err_msg=str(method))
        np.testing.assert_allclose(np.linalg.norm(h.normal[:2], axis=1), 1, atol=tol)
        # the tube's outward normal (0, y, chord) / r; CPA's at the ray's entry into the sphere
        # about c(t*) also where it reports the axis depth
        if method in (CYL8, LIN, CPA_SURF, CPA_AXIS, CPA_CONV):
            want_n = np.stack([np.zeros(2), ys[:2], chord[:2]], -1) / R_TUBE
            np.testing.assert_allclose(h.normal[:2], want_n, atol=20 * tol, err_msg=str(method))
    # tmin / tmax are open bounds
    h = _run(CYL8, o[:1], d, STRAIGHT, radii, tmax=2.4, dtype=dtype)
    assert not h.hit[0]
    h = _run(CYL8, o[:1], d, STRAIGHT, radii, tmin=2.46, dtype=dtype)
    assert not h.hit[0]  # the exit at 2.55 is a back face
    if dtype == np.float64:
        h = _run(CYL8_BOTH, o[:1], d, STRAIGHT, radii, tmin=2.46, dtype=dtype)
        np.testing.assert_allclose(h.s[0], 2.55, atol=tol)


def test_golden_cone_and_caps(dtype=np.float64):
    """A straight cone r 0.1 -> 0.3 (linear radius), and the flat end caps of cylinders."""
    tol = TOL[dtype]
    radii = np.array([0.1, 0.1 + 0.2 / 3, 0.1 + 0.4 / 3, 0.3])
    # perpendicular ray through the axis at x = 0.5 (r = 0.2): s = 5 - 0.2 in units of |d| = 1
    o = np.array([[0.5, 0.0, 5.0]])
    h = _run(CYL4, o, [0, 0, -1.0], STRAIGHT, radii, dtype=dtype)
    np.testing.assert_allclose(h.s, 4.8, atol=tol)
    # cone normal: (0, 0, 1) - k a, normalised, k = 0.2
    np.testing.assert_allclose(h.normal[0], np.array([-0.2, 0, 1]) / np.hypot(1, 0.2), atol=tol)
    # a ray along the axis misses the open tube and hits the cap disc at x = 0
    o = np.array([[-2.0, 0.05, 0.0]])
    h = _run(CYL4, o, [1.0, 0, 0], STRAIGHT, radii, dtype=dtype)
    assert not h.hit[0]
    h = _run(CYL4_CAPS, o, [1.0, 0, 0], STRAIGHT, radii, dtype=dtype)
    assert h.hit[0] and h.t[0] == 0
    np.testing.assert_allclose(h.s, 2.0, atol=tol)
    np.testing.assert_allclose(h.normal[0], [-1, 0, 0], atol=tol)


# --- each method's hits lie on its own surface ----------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
def test_hits_on_own_surface(dtype):
    o, d = _bent_rays(1, _RAYS)
    tol = 5 * TOL[dtype]
    # cylinders: distance from the hit piece's axis = interpolated radius
    n = 8
    h = _run(CYL8, o, d, BENT, BENT_R, dtype=dtype)
    assert h.hit.sum() > _RAYS // 2
    knots = np.linspace(0, 1, n + 1)
    cs, rs = _bez(BENT, knots), _bez(BENT_R, knots)
    for k in np.nonzero(h.hit)[0]:
        i = h.piece[k]
        a, b = cs[i], cs[i + 1]
        ax = (b - a) / np.linalg.norm(b - a)
        x = o[k] + h.s[k].astype(float) * d[k]
        np.testing.assert_allclose(x, h.point[k], atol=tol)
        hh = (x - a) @ ax
        frac = hh / np.linalg.norm(b - a)
        assert -tol <= frac <= 1 + tol
        dist = np.linalg.norm(x - a - hh * ax)
        np.testing.assert_allclose(dist, rs[i] + (rs[i + 1] - rs[i]) * frac, atol=tol)
        np.testing.assert_allclose(h.t[k], (i + frac) / n, atol=tol)
        assert h.normal[k] @ d[k] < 0  # front facing
    # linearized, fixed segments: on the round segment about the hit chord: at distance
    # r(u) from the chord's line where the closest point is interior (the cylinder), within
    # r(u) of it at the clamped ends (the spheres)
    k_fix = 3
    nseg = 2**k_fix
    h = _run(LIN_FIXED[k_fix], o, d, BENT, BENT_R, dtype=dtype)
    assert h.hit.sum() > _RAYS // 2
    knots = np.linspace(0, 1, nseg + 1)
    cs = _bez(BENT, knots)
    on_cylinder = 0
    for k in np.nonzero(h.hit)[0]:
        i = h.piece[k]
        a, b = cs[i], cs[i + 1]
        x = o[k] + h.s[k].astype(float) * d[k]
        w = (x - a) @ (b - a) / np.sum((b - a) ** 2)
        r = _bez(BENT_R, h.t[k].astype(float))
        dist_line = np.linalg.norm(x - a - w * (b - a))
        assert dist_line <= r + tol
        on_cylinder += abs(dist_line - r) <= tol
        assert knots[i] - tol <= h.t[k] <= knots[i + 1] + tol
    assert on_cylinder >= h.hit.sum() // 2
    # linearized adaptive: the hit lies within the max radius of the curve (the leaves'
    # chords are within eps = r_max / 10 of it)
    h = _run(LIN, o, d, BENT, BENT_R, dtype=dtype)
    assert h.hit.sum() > _RAYS // 2
    for k in np.nonzero(h.hit)[0]:
        x = o[k] + h.s[k].astype(float) * d[k]
        tt = np.linspace(0, 1, 4001)
        dist = np.min(np.linalg.norm(_bez(BENT, tt) - x, axis=1))
        assert dist <= BENT_R.max() * 1.01 + tol
    # cpa: the reported point is inside its sphere |x - c(t*)| <= r(t*), on it with surface
    for method in (CPA_AXIS, CPA_SURF) if dtype == np.float64 else (CPA_AXIS,):
        h = _run(method, o, d, BENT, BENT_R, dtype=dtype)
        assert h.hit.sum() > _RAYS // 2
        for k in np.nonzero(h.hit)[0]:
            x = o[k] + h.s[k].astype(float) * d[k]
            tk = h.t[k].astype(float)
            dist = np.linalg.norm(x - _bez(BENT, tk))
            r = _bez(BENT_R, tk)
            assert dist <= r + tol
            if method.surface:
                np.testing.assert_allclose(dist, r, atol=tol)
            assert h.normal[k] @ d[k] < 0  # the normal at the sphere's entry faces the ray


# --- convergence to the swept tube ----------------------------------------------------------


def _median_errors(methods, o, d, max_disagree):
    """Median |s - s_ref| over the rays both hit, against the dense swept-tube reference.
    `max_disagree[i]`: the most rays on which method i may disagree with the reference on
    hit / miss (the measured count + 1)."""
    ref = np.array([swept_first_hit(o[k], d[k], BENT, BENT_R)[0] for k in range(len(o))])
    errs = []
    for m, allowed in zip(methods, max_disagree, strict=True):
        h = _run(m, o, d, BENT, BENT_R, dtype=np.float64)
        # rays near a silhouette or through a crack between cylinders may disagree: few
        disagree = int(np.sum(np.isfinite(h.s) != np.isfinite(ref)))
        assert disagree <= allowed, (m, disagree, allowed)
        both = np.isfinite(ref) & np.isfinite(h.s)
        errs.append(np.median(np.abs(h.s[both] - ref[both])))
    return np.array(errs)


def test_convergence_to_swept_tube():
    """Measured (float64, 24 rays at the bent curve): cylinders n = 4, 8, 16, 32 give median
    errors 3.4e-2, 8.1e-3, 1.9e-3, 4.8e-4 (the chord error, ~1/n^2); linearized 2^k fixed
    segments, k = 2..5: 3.2e-2, 6.7e-3, 2.3e-3, 6.1e-4; adaptive eps_scale 1, 0.1, 0.01:
    2.3e-3, 6.1e-4, 7.1e-5."""
    o, d = _bent_rays(2, 24)
    # hit / miss disagreements with the reference, measured (of 24 rays, all hits of the
    # tube): cylinders n = 4, 8, 16, 32: 5, 2, 2, 2; fixed segments k = 2..5: 4, 0, 0, 0;
    # adaptive: 0, 0, 0. Allowed: the measured count + 1.
    errs = _median_errors([CYL4, CYL8, CYL16, CYL32], o, d, [6, 3, 3, 3])
    assert np.all(np.diff(errs) < 0), errs
    assert errs[-1] < errs[0] / 20, errs
    errs = _median_errors([LIN_FIXED[k] for k in (2, 3, 4, 5)], o, d, [5, 1, 1, 1])
    assert np.all(np.diff(errs) < 0), errs
    assert errs[-1] < errs[0] / 20, errs
    # adaptive: a smaller eps (deeper subdivision) is more accurate, and the default is well
    # within eps = r_max / 10 of the swept tube
    errs = _median_errors([LIN_COARSE, LIN, LIN_FINE], o, d, [1, 1, 1])
    assert np.all(np.diff(errs) < 0), errs
    assert errs[1] < 0.1 * BENT_R.max(), errs


# --- the CPA failure case of the 2017 slides -------------------------------------------------

# closest approach at t ~ 0.2 with distance / radius ~ 1.4 (a CPA miss; the other local
# minimum, near t = 0.99, and the endpoints are misses too), while the radius swells so that
# the ray enters the swept tube at t ~ 0.92
FAIL_P = np.array([[-0.03, 0.14, 0.0], [-0.12, 0.14, 1.0], [0.64, 0.14, 2.0], [-0.022, 0.14, 3.0]])
FAIL_R = np.array([0.105, 0.0, 0.4636, 0.117])
FAIL_O = np.array([0.0, 0.0, -3.0])
FAIL_D = np.array([0.0, 0.0, 1.0])


def test_cpa_failure_case_geometry():
    t = np.linspace(0, 1, 100001)
    c, r = _bez(FAIL_P, t), _bez(FAIL_R, t)
    dist = np.hypot(c[:, 0] - FAIL_O[0], c[:, 1] - FAIL_O[1])  # the ray is the z axis
    k = np.argmin(dist)
    assert abs(t[k] - 0.2) < 0.01
    assert abs(dist[k] / r[k] - 1.4) < 0.02
    # every local minimum of the distance (and both ends) is farther than the radius
    mins = [0, len(t) - 1] + list(
        np.nonzero((dist[1:-1] <= dist[:-2]) & (dist[1:-1] <= dist[2:]))[0] + 1
    )
    assert all(dist[m] > r[m] for m in mins)
    s, th = swept_first_hit(FAIL_O, FAIL_D, FAIL_P, FAIL_R)
    assert np.isfinite(s) and abs(th - 0.92) < 0.01


@pytest.mark.parametrize("dtype", DTYPES)
def test_cpa_failure_case(dtype):
    s_ref, _ = swept_first_hit(FAIL_O, FAIL_D, FAIL_P, FAIL_R)
    methods = (CPA_AXIS, CPA_SURF, CPA_CONV) if dtype == np.float64 else (CPA_AXIS,)
    for method in methods:
        h = _run(method, FAIL_O, FAIL_D, FAIL_P, FAIL_R, dtype=dtype)
        assert not h.hit[0] and h.result[0] == 0
    if dtype == np.float32:
        return
    # the methods that intersect a tube do see the swollen end; the default linearization
    # depth (3: eps is a tenth of the large max radius) cuts the bend and misses it too
    h = _run(CYL32, FAIL_O, FAIL_D, FAIL_P, FAIL_R, dtype=dtype)
    assert h.hit[0] and abs(h.t[0] - 0.92) < 0.01
    np.testing.assert_allclose(h.s[0], s_ref, atol=0.01)
    h = _run(LIN_FINE, FAIL_O, FAIL_D, FAIL_P, FAIL_R, dtype=dtype)
    assert h.hit[0] and abs(h.t[0] - 0.92) < 0.03
    assert not _run(LIN, FAIL_O, FAIL_D, FAIL_P, FAIL_R, dtype=dtype).hit[0]


def test_cpa_failure_case_exact():
    """The exact swept-tube method hits where CPA misses, at the numpy reference's root."""
    h = _run(pj.Exact(), FAIL_O, FAIL_D, FAIL_P, FAIL_R)
    s_ref, t_ref = swept_first_hit(FAIL_O, FAIL_D, FAIL_P, FAIL_R)
    assert h.hit[0]
    np.testing.assert_allclose([h.s[0], h.t[0]], [s_ref, t_ref], atol=1e-6)


# --- bad input ----------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
def test_bad_input(dtype):
    radii = np.full(4, R_TUBE)
    o = np.array([[0.4, 0, 5], [np.nan, 0, 5], [0.4, 0, 5], [0.4, 0, 5], [0.4, 0, 5]])
    d = np.array([[0, 0, -1.0], [0, 0, -1], [0, 0, 0], [0, 0, -1], [0, 0, -1]])
    pts = np.broadcast_to(STRAIGHT, (5, 4, 3)).copy()
    rad = np.broadcast_to(radii, (5, 4)).copy()
    rad[3, 1] = -0.1  # negative radius
    pts[4] = STRAIGHT[0]  # zero-length curve
    want = [0, pj.RESULTS.nonfinite_input, pj.RESULTS.zero_direction,
            pj.RESULTS.negative_radius, pj.RESULTS.degenerate_curve]
    for method in (CPA_AXIS, LIN, LIN_FIXED[3], CYL8):
        h = _run(method, o, d, pts, rad, dtype=dtype)
        np.testing.assert_array_equal(h.result, want)
        np.testing.assert_array_equal(h.hit, [True, False, False, False, False])
        assert np.all(np.isinf(h.s[1:]))
        for f in (h.t, h.point, h.normal):
            assert np.all(np.isfinite(f))


# --- jit(vmap) equals a loop -------------------------------------------------------------------


@pytest.mark.parametrize("method", [CPA_AXIS, LIN, CYL3_JOINTS], ids=str)
def test_jit_vmap_equals_loop(method):
    """The jitted, vmapped batch (`pj.intersect`) equals a loop of the jitted kernel on one
    pair: lanes do not leak into each other (while loops freeze finished lanes)."""
    o, d = _bent_rays(3, 8)
    batched = _run(method, o, d, BENT, BENT_R)
    assert batched.hit.sum() >= 4
    one = jax.jit(method.kernel)
    f = lambda a: jnp.asarray(a, np.float64)
    for k in range(8):
        h = one(f(o[k]), f(d[k]), f(0.0), f(np.inf), f(BENT), f(BENT_R))
        for name in ("hit", "s", "t", "point", "normal", "iterations", "piece"):
            np.testing.assert_allclose(
                getattr(batched, name)[k], np.asarray(getattr(h, name)),
                rtol=1e-12, atol=1e-12, err_msg=f"{method} {name} lane {k}",
            )


def test_linearized_schedule_does_not_change_answers():
    """`Linearized.batch_kernel` steps its DFS lanes through `_schedule.run_lanes`: blocks of
    16 lanes re-gathered after every step give the same bits as one block of the whole batch
    in rounds of 3 (the default), on `_N` pairs whose walks differ in length."""
    from phantom_jax import families

    rays, curves = families.make_family("bent", _N, seed=3, dtype=np.float64)
    h = pj.intersect(rays, curves, LIN)
    g = pj.intersect(rays, curves, pj.Linearized(first_pass=1, block=16))
    it = np.asarray(h.iterations)
    assert it.max() >= 3 * it.min() and it.max() > 3  # stragglers: several rounds and blocks
    assert 0 < np.asarray(h.hit).sum() < _N
    for name in ("hit", "s", "t", "point", "normal", "iterations", "piece"):
        np.testing.assert_array_equal(np.asarray(getattr(g, name)), np.asarray(getattr(h, name)),
                                      err_msg=name)


def test_iterations_and_culling():
    """Work counts: cylinders report n; a far miss costs CPA and linearized one box."""
    o = np.array([[0.4, 0, 5], [50.0, 50, 5]])
    d = np.array([0, 0, -1.0])
    radii = np.full(4, R_TUBE)
    h = _run(CYL8, o, d, STRAIGHT, radii)
    np.testing.assert_array_equal(h.iterations, 8)
    h = _run(LIN, o, d, STRAIGHT, radii)
    assert h.iterations[1] == 1 and h.iterations[0] >= 1
    h = _run(LIN_FIXED[3], o, d, STRAIGHT, radii)
    np.testing.assert_array_equal(h.iterations, 8)
    h = _run(CPA_AXIS, o, d, STRAIGHT, radii)
    assert h.iterations[1] == 1


def test_options_validation():
    with pytest.raises(ValueError):
        pj.CPA(refine="newton")
    with pytest.raises(ValueError):
        pj.CPA(endcaps=True)
    with pytest.raises(ValueError):
        pj.Linearized(fixed_depth=-1)
    with pytest.raises(ValueError, match="first_pass"):
        pj.Linearized(first_pass=-1)
    with pytest.raises(ValueError, match="block"):
        pj.Linearized(block=0)
    with pytest.raises(ValueError):
        pj.Cylinders(n=0)
    with pytest.raises(ValueError, match="tail"):
        pj.Phantom(tail=-1)
    with pytest.raises(ValueError, match="block"):
        pj.Phantom(block=0)
    # a name plus keyword options builds the same method object
    from phantom_jax._base import resolve_method

    assert resolve_method("cylinders", {"n": 4}) == CYL4
    assert resolve_method("linearized", {"fixed_depth": 3}) == LIN_FIXED[3]
    assert resolve_method("cpa", {"surface": True}) == CPA_SURF


def test_cpa_ridders_close_to_converged():
    """One Ridders step after 4 bisections of the certified bracket agrees with the converged
    minimum: same hits, t within 1e-4 (measured 1.4e-5 on 8192 rays), s within 1e-4 relative
    (z(t) is steep where the ray runs along the curve)."""
    o, d = _bent_rays(1, _RAYS)
    a = _run(CPA_AXIS, o, d, BENT, BENT_R)
    b = _run(CPA_CONV, o, d, BENT, BENT_R)
    np.testing.assert_array_equal(a.hit, b.hit)
    np.testing.assert_allclose(a.t[a.hit], b.t[b.hit], atol=1e-4)
    np.testing.assert_allclose(a.s[a.hit], b.s[b.hit], rtol=1e-4)


def test_cylinders_float32_agrees_with_float64_on_thin_tubes():
    """Thin tubes far along the ray (the "thin" family): float32 cylinders give the float64
    answer. (Their quadratic solved about the ray origin cancelled the square of the distance
    to the piece down to the square of the radius: 14% of the float32 hit flags differed from
    float64 on 16384 pairs. Solved about the piece's middle depth: 1 of 16384.) Measured on
    these 1024 pairs (280 hit): 0 flags differ, max |ds| 1.0e-5 where both hit (s from 1.1 to
    9.5); before the change 123 flags differed. Bounds: 2 flags and 1e-4 in s."""
    rays, curves = pj.families.make_family("thin", 1024, seed=5)
    h = {}
    for dt in DTYPES:
        cast = lambda x: np.asarray(x, dt)
        h[dt] = run(pj.Rays(cast(rays.origins), cast(rays.directions)),
                    pj.Curves(cast(curves.points), cast(curves.radii)), CYL8)
    h32, h64 = h[np.float32], h[np.float64]
    assert h64.hit.sum() > 100
    assert np.sum(h32.hit != h64.hit) <= 2
    both = h32.hit & h64.hit
    np.testing.assert_allclose(h32.s[both], h64.s[both], atol=1e-4)

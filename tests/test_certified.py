"""`pj.Phantom(certified=True)`: never hides a root. Agreement with "exact" on every hit of
the seeded families (the strongly bent one included) and on a constructed hidden-root curve
that plain phantom misses; the certificate itself; the cost accounting.

All intersections are float64 batches of `N` pairs through `pj.intersect` (its internal jit
is cached per method and shape, so each method compiles once for the module). Every
certified call goes through `certified`: the hit and its gradient, eagerly. Under
`jax.value_and_grad` the kernel runs as the forward program (compiled once, ~20-30 s: most
of this module's time) and the derivative is attached outside it (`_api`, "Derivatives"), so
the gradient costs a small program of its own, not a second copy of the kernel.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phantom_jax as pj
from phantom_jax import _certified, _geometry
from _reference import hidden_root_batch

N = 64
CERT = pj.Phantom(certified=True)


def certified(rays, curves):
    """`pj.intersect(rays, curves, CERT)` and the gradient of the sum of its hits' `s`
    (misses count 0) with respect to the radii, `(Hit, (N, 4))`."""

    def total_s(radii):
        h = pj.intersect(rays, pj.Curves(curves.points, radii), CERT)
        return jnp.where(h.hit, h.s, 0).sum(), h

    (_, h), g = jax.value_and_grad(total_s, has_aux=True)(curves.radii)
    return h, g


def cert(rays, curves):
    """The certified Hit of a batch (numpy), through `certified`."""
    return jax.device_get(certified(rays, curves)[0])


def agree(rays, curves):
    he = jax.device_get(pj.intersect(rays, curves, "exact"))
    return he, cert(rays, curves)


def check_agreement(he, hc, name):
    np.testing.assert_array_equal(hc.hit, he.hit, err_msg=name)
    assert (hc.result == 0).all()
    h = he.hit
    scale = np.linalg.norm(np.asarray(hc.point[h]), axis=-1).max() + 1
    # phantom accepts |dt| < 5e-5: along a unit-length curve that moves s by ~1e-5 at most
    np.testing.assert_allclose(hc.s[h], he.s[h], atol=2e-5 * scale, err_msg=name)
    np.testing.assert_allclose(hc.t[h], he.t[h], atol=1e-4, err_msg=name)
    np.testing.assert_allclose(hc.normal[h], he.normal[h], atol=2e-3, err_msg=name)


def test_hidden_root_found_where_plain_phantom_misses():
    rays, curves = hidden_root_batch()
    he, hc = agree(rays, curves)
    plain = jax.device_get(pj.intersect(rays, curves, pj.Phantom()))
    assert he.hit.all()
    np.testing.assert_allclose(he.t, 0.5, atol=0.05)  # rays offset along the tangent
    # the paper's "impossible curve": plain phantom hides the root for most of these rays
    assert (~plain.hit).mean() > 0.5, plain.hit.mean()
    check_agreement(he, hc, "hidden root")


@pytest.mark.parametrize("family", ["bent", "general", "near_miss", "parallel"])
def test_agrees_with_exact_on_families(family):
    rays, curves = pj.families.make_family(family, N, seed=21)
    he, hc = agree(rays, curves)
    assert he.hit.any()
    check_agreement(he, hc, family)


def test_certificate_never_skips_a_piece_with_a_root():
    """Every exact hit lies in a piece the certificate kept alive."""
    rays, curves = pj.families.make_family("bent", N, seed=22)
    he = jax.device_get(pj.intersect(rays, curves, "exact"))
    live, var = jax.jit(_certified.certificate)(rays.origins, rays.directions,
                                                curves.points, curves.radii)
    live = np.asarray(live)
    piece = np.minimum((he.t * _certified._PIECES).astype(int), _certified._PIECES - 1)
    idx = np.nonzero(he.hit)[0]
    # a hit on a piece boundary may belong to either neighbour
    ok = live[idx, piece[idx]] | live[idx, np.maximum(piece[idx] - 1, 0)]
    assert ok.all()
    assert (np.asarray(var)[~live] == 0).all()  # a skipped piece has no sign variation
    # misses far from the curve skip every piece: the certificate is an early out
    assert (~live).sum() > live.sum()


def test_iterations_count_certificate_and_cone_work():
    rays, curves = pj.families.make_family("general", N, seed=21)
    hc = cert(rays, curves)
    # certified culls the pairs plain phantom culls (enclosing cylinder, box and hull test)
    # and runs plain phantom's iteration on the whole curve of the others
    plain = jax.device_get(pj.intersect(rays, curves, pj.Phantom()))
    culled = plain.iterations == 0
    assert culled.any() and (~culled).any()
    box = jax.device_get(pj.intersect(rays, curves, pj.Phantom(hull=0))).iterations == 0
    assert (culled & ~box).any()  # the hull test culls more than the bounds alone
    assert (hc.iterations[culled] == 0).all() and not hc.hit[culled].any()
    # the whole curve's cone evaluations plus one certificate test per piece (and the
    # exact fallback's steps where it ran)
    assert (hc.iterations[~culled] >= plain.iterations[~culled] + _certified._PIECES).all()
    assert (hc.phantom_steps == plain.phantom_steps).all()
    assert set(np.unique(hc.piece[hc.hit])) <= set(range(_certified._PIECES))
    assert (hc.endpoint[hc.hit] >= 0).all() and (hc.endpoint[~hc.hit] == -1).all()


def test_bad_input_and_gradient():
    rays, curves = hidden_root_batch()  # the shapes of the tests above: no new compile
    o = np.array(rays.origins)
    o[::3, 0] = np.nan
    h = cert(pj.Rays(o, rays.directions), curves)
    assert (h.result[::3] == pj.RESULTS.nonfinite_input).all() and not h.hit[::3].any()
    assert h.hit[1::3].all()
    # the implicit derivative at the root is the exact method's: the reference is
    # `_geometry.make_hit`'s implicit derivative at Exact's root (t, s) (what Exact's own
    # gradient computes, without compiling the gradient of its solve)
    he = jax.device_get(pj.intersect(rays, curves, "exact"))
    assert he.hit.all()
    g = np.asarray(certified(rays, curves)[1])  # every pair hits: the gradient of sum(s)

    def s_at_exact_root(r):
        hit = jax.vmap(lambda o_, d_, p_, r_, t_, s_: _geometry.make_hit(
            hit=jnp.bool_(True), t=t_, s=s_, kind=_geometry.SIDE, o=o_, d=d_, points=p_,
            radii=r_, iterations=0, result=0))
        return hit(rays.origins, rays.directions, curves.points, r, he.t, he.s).s.sum()

    g_ref = np.asarray(jax.jit(jax.grad(s_at_exact_root))(jnp.asarray(curves.radii)))
    assert np.isfinite(g).all()
    # head-on: ds/dr = -1 for a straight tube; this one is bent (measured max |sum + 1|
    # 1.9e-4; 5x headroom)
    np.testing.assert_allclose(g.sum(1), -1.0, atol=1e-3)
    # both derivatives are the implicit one at the same root up to the phantom tolerance's
    # effect on it (measured: |dt| <= 7e-10, max |g - g_ref| 3e-16, and the same 3e-16
    # between Exact's own gradient and g_ref; the bound is the one this test had)
    np.testing.assert_allclose(g, g_ref, rtol=1e-7, atol=1e-9)


def test_piece_band_drops_only_pieces_without_a_hit():
    """The certificate and the refinement test G against the piece's own band
    (`_certified._piece_band`), not the whole curve's (`_certified._pair_band`, Exact's). On
    float32 pairs (where the curve's band is wide) that drops pieces the curve's band keeps;
    the exact fallback, run on exactly those pieces, finds no hit on any of them."""
    rays, curves = pj.families.make_family("general", 2048, seed=23, dtype=np.float32)
    args = pj._compare.batch_minor_args(rays, curves)
    method = _certified.CertifiedPhantom()
    c, _ = jax.jit(lambda *a: method.certify_stage(method.bounds_stage(*a)))(*args)
    n, n_pairs = _certified._PIECES, rays.origins.shape[0]

    @jax.jit
    def by_band(c):
        """Per piece that passed the cheap tests: kept by the curve's band, by the piece's."""
        q, r = _certified._lane_pieces(jnp.arange(n * n_pairs), c["whole"])  # (4, 3, n P)
        q_curve = jnp.stack([jnp.stack(p) for p in c["frame"][0]])  # (4, 3, P)
        r_curve = jnp.stack(c["whole"].rr)
        inv, tol = jax.vmap(lambda q, r: _certified._pair_band(q, r, method.band),
                            in_axes=(-1, -1))(q_curve, r_curve)
        pair = lambda x: jnp.tile(x, n)  # piece-major lanes, as the stages'
        back = method.band  # cull_backfaces (the default)

        def one(q, r, inv, tol, size, margin):
            own = _certified._piece_band(q, r, inv, size, method.band)
            curve_live, _, g = _certified.piece_certificate(q, r, inv, tol)
            own_live = ~_certified._root_free(g, own)
            refined = lambda b: _certified.refine_piece(g, b, q, r, margin, band=back)[1] < jnp.inf
            return curve_live & refined(tol), own_live & refined(own)

        kept = jax.vmap(one, in_axes=(-1, -1, 0, 0, 0, 0))(
            q, r, pair(inv), pair(tol), pair(c["size"]), pair(c["margin"]))
        return tuple(k.reshape((n, n_pairs)) & c["near"] for k in kept) + (inv,)

    curve_kept, own_kept, inv = map(np.asarray, by_band(c))
    np.testing.assert_array_equal(inv, c["inv"])  # the certificate's scaling is the curve's
    dropped = curve_kept & ~own_kept
    assert dropped.sum() > 0.03 * curve_kept.sum(), (dropped.sum(), curve_kept.sum())
    h = _fallback_on(c, dropped, args)
    assert not h.hit.any()


_FALLBACK = jax.jit(lambda c, state, *a: _certified.CertifiedPhantom().fallback_stage(c, state, *a))


def _fallback_on(c, pieces, args):
    """The exact fallback's Hit (numpy) on exactly `pieces` `(8, P)` of float32 pairs `args`
    (batch-minor) with certificate `c`, no phantom hit: its best hit over those pieces. One
    program for every test that calls it (same pytree, shapes and dtypes)."""
    n, n_pairs = pieces.shape
    zeros = jnp.zeros((n, n_pairs), jnp.int32)
    state = dict(evals=zeros[0], phantoms=zeros[0], todo=jnp.asarray(pieces), zlo=c["zlo"],
                 s_best=jnp.full((n_pairs,), jnp.inf, jnp.float32),
                 t_best=jnp.zeros((n_pairs,), jnp.float32), piece_best=zeros[0], endpoint=zeros[0])
    return jax.device_get(_FALLBACK(c, state, *args))


def test_depth_certificate_never_drops_a_nearer_crossing():
    """`beyond_coefficients`: where every coefficient of H on a piece (or on one of its
    halvings, as the refinement tests them) exceeds the band, every crossing of the ray with
    the piece lies beyond the given depth. Checked on random tapered pieces near the ray
    (the z axis) against the crossings of G sampled at 2001 points, each crossing's depth
    z + (x x' + y y') / z' read at the sample; and the test is not vacuous: it holds on
    many pieces that have crossings."""
    rng = np.random.default_rng(5)
    m = 4000
    pts = np.zeros((m, 4, 3))
    pts[..., :2] = rng.uniform(-0.4, 0.4, (m, 4, 2))
    pts[..., 2] = rng.uniform(-1, 1, (m, 4)) + rng.uniform(0, 4, (m, 1))
    rad = rng.uniform(0.05, 0.3, (m, 4))
    z_best = rng.uniform(0, 4, m)
    size = np.abs(pts).max(axis=(1, 2)) + rad.max(axis=1)
    inv = 1 / (np.abs(pts[..., :2]).max(axis=(1, 2)) + rad.max(axis=1))

    def certified_beyond(q, zb, size, inv):
        h, tol = _certified.beyond_coefficients(q, inv, zb, size, 64.0)
        halves = _certified._halvings(h, 1)  # the refinement's sub-pieces, one level
        return jnp.min(h) > tol, jnp.min(halves, axis=1) > tol

    whole, halves = map(np.asarray, jax.jit(jax.vmap(certified_beyond))(
        jnp.asarray(pts, jnp.float32), jnp.asarray(z_best, jnp.float32),
        jnp.asarray(size, jnp.float32), jnp.asarray(inv, jnp.float32)))
    pts32 = pts.astype(np.float32).astype(np.float64)
    rad32 = rad.astype(np.float32).astype(np.float64)
    t = np.linspace(0, 1, 2001)
    b = np.stack([(1 - t) ** 3, 3 * t * (1 - t) ** 2, 3 * t**2 * (1 - t), t**3], axis=-1)
    db = np.stack([-3 * (1 - t) ** 2, 3 * (1 - t) * (1 - 3 * t), 3 * t * (2 - 3 * t), 3 * t**2], -1)
    c, cp, r = b @ pts32, db @ pts32, b @ rad32[..., None]  # (m, 2001, 3), (m, 2001, 1)
    q = c[..., 0] * cp[..., 0] + c[..., 1] * cp[..., 1]
    g = cp[..., 2] ** 2 * (c[..., 0] ** 2 + c[..., 1] ** 2 - r[..., 0] ** 2) + q**2
    crossing = np.sign(g[:, 1:]) != np.sign(g[:, :-1])  # (m, 2000)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = (c[..., 2] + q / cp[..., 2])[:, :-1]
    on_half = [np.arange(2000) < 1000, np.arange(2000) >= 1000]
    certified_somewhere, with_crossing = 0, 0
    for i in range(m):
        for mask, ok in [(np.ones(2000, bool), whole[i]), (on_half[0], halves[i, 0]),
                         (on_half[1], halves[i, 1])]:
            cr = crossing[i] & mask
            if ok:
                certified_somewhere += 1
                assert (depth[i][cr] > z_best[i]).all(), (i, depth[i][cr], z_best[i])
                with_crossing += cr.any()
    # measured: 1482 of the 12000 (piece or half) tests hold, 910 of them with crossings
    assert certified_somewhere > 1000 and with_crossing > 500, (certified_somewhere, with_crossing)


def test_depth_certificate_drops_only_pieces_without_a_nearer_hit():
    """The refinement also drops a sub-piece whose every crossing lies beyond the phantom's
    hit (`beyond_coefficients`). The exact fallback, run on exactly the pieces that this
    drops (those the refinement without it would keep), finds no hit nearer than the
    phantom's on any of them, and there are such pieces (float32 "general" pairs)."""
    rays, curves = pj.families.make_family("general", 2048, seed=24, dtype=np.float32)
    args = pj._compare.batch_minor_args(rays, curves)
    method = _certified.CertifiedPhantom()
    n, n_pairs = _certified._PIECES, rays.origins.shape[0]

    @jax.jit
    def stages(*a):
        b = method.bounds_stage(*a)
        c, s = method.certify_stage(b, method.iterate_stage(b))
        return c, s, method.fallback_pending(c, s), method.refine_stage(c, s)

    c, s, todo, s_refined = stages(*args)

    @jax.jit
    def without_depth(c, s):
        """The refinement's verdict per piece without the depth certificate: kept or not."""
        q, r = _certified._lane_pieces(jnp.arange(n * n_pairs), c["whole"])
        pair = lambda x: jnp.tile(x, n)

        def one(q, r, inv, size, margin):
            own = _certified._piece_band(q, r, inv, size, method.band)
            _, _, g = _certified.piece_certificate(q, r, inv, own)
            return _certified.refine_piece(g, own, q, r, margin, band=method.band)[1] < jnp.inf

        kept = jax.vmap(one, in_axes=(-1, -1, 0, 0, 0))(
            q, r, pair(c["inv"]), pair(c["size"]), pair(c["margin"]))
        return kept.reshape((n, n_pairs))

    dropped = np.asarray(todo & without_depth(c, s) & ~s_refined["todo"])
    assert dropped.sum() >= 20, dropped.sum()
    assert np.asarray(s["found"])[dropped.any(axis=0)].all()  # only beyond a phantom hit
    h = _fallback_on(c, dropped, args)
    s_best = np.asarray(s["s_best"])
    # none nearer than the phantom's hit (its depth is within the iteration's tolerance)
    assert (h.s[h.hit] >= s_best[h.hit] * (1 - 1e-4)).all()

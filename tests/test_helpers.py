"""The small numerical helpers: Bernstein arithmetic, subdivision, sign counts, quadratics."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from phantom_jax import _bezier as bz
from phantom_jax import _roots

rng = np.random.default_rng(0)


def _bern_value(a, t):
    n = len(a) - 1
    return sum(a[i] * math.comb(n, i) * t**i * (1 - t) ** (n - i) for i in range(n + 1))


def test_bern_mul_elevate_deriv_eval():
    a, b = rng.normal(size=4), rng.normal(size=3)
    ab = np.asarray(bz.bern_mul(jnp.asarray(a), jnp.asarray(b)))
    e = np.asarray(bz.bern_elevate(jnp.asarray(a), 6))
    da = np.asarray(bz.bern_deriv(jnp.asarray(a)))
    for t in np.linspace(0, 1, 7):
        np.testing.assert_allclose(_bern_value(ab, t), _bern_value(a, t) * _bern_value(b, t), atol=1e-12)
        np.testing.assert_allclose(_bern_value(e, t), _bern_value(a, t), atol=1e-12)
        np.testing.assert_allclose(float(bz.bern_eval(jnp.asarray(a), t)), _bern_value(a, t), atol=1e-12)
        h = 1e-6
        fd = (_bern_value(a, min(t + h, 1)) - _bern_value(a, max(t - h, 0))) / (min(t + h, 1) - max(t - h, 0))
        np.testing.assert_allclose(_bern_value(da, t), fd, atol=1e-5)


def test_bern_split_and_cubic_subsegment():
    a = rng.normal(size=6)
    left, right = (np.asarray(x) for x in bz.bern_split(jnp.asarray(a), 0.3))
    for u in np.linspace(0, 1, 5):
        np.testing.assert_allclose(_bern_value(left, u), _bern_value(a, 0.3 * u), atol=1e-12)
        np.testing.assert_allclose(_bern_value(right, u), _bern_value(a, 0.3 + 0.7 * u), atol=1e-12)
    p = jnp.asarray(rng.normal(size=(4, 3)))
    q = bz.cubic_subsegment(p, 0.2, 0.7)
    for u in (0.0, 0.4, 1.0):
        np.testing.assert_allclose(np.asarray(bz.cubic_eval(q, u)), np.asarray(bz.cubic_eval(p, 0.2 + 0.5 * u)), atol=1e-12)
        np.testing.assert_allclose(np.asarray(bz.cubic_deriv(q, u)), 0.5 * np.asarray(bz.cubic_deriv(p, 0.2 + 0.5 * u)), atol=1e-12)
    pieces = np.asarray(bz.cubic_split_uniform(p, 4))
    np.testing.assert_allclose(pieces[:-1, 3], pieces[1:, 0], atol=1e-12)


def test_sign_variations_bound_roots():
    # (t - 0.2)(t - 0.5)(t - 0.9) has three roots in (0, 1): V = 3; shifted up it has fewer
    n = 3
    pw = np.polynomial.polynomial.polyfromroots([0.2, 0.5, 0.9])
    b = np.array([sum(math.comb(k, i) / math.comb(n, i) * pw[i] for i in range(k + 1)) for k in range(n + 1)])
    assert int(bz.sign_variations(jnp.asarray(b))) == 3
    assert int(bz.sign_variations(jnp.asarray(np.abs(b) + 1))) == 0
    assert int(bz.sign_variations(jnp.asarray([1.0, 0.0, -1.0, 0.0]))) == 1  # zeros skipped


def test_stable_quadratic_no_cancellation():
    # x^2 - 1e8 x + 1: roots 1e-8 and 1e8; the naive formula loses the small one entirely
    lo, hi, ok = _roots.stable_quadratic(jnp.float64(1), jnp.float64(-1e8), jnp.float64(1))
    assert bool(ok)
    np.testing.assert_allclose(float(lo), 1e-8, rtol=1e-12)
    np.testing.assert_allclose(float(hi), 1e8, rtol=1e-12)
    lo, hi, ok = _roots.stable_quadratic(jnp.float64(0), jnp.float64(2), jnp.float64(-4))
    assert bool(ok) and float(lo) == 2.0 and float(hi) == 2.0  # the linear case
    assert not bool(_roots.stable_quadratic(jnp.float64(1), jnp.float64(0), jnp.float64(1))[2])


def test_isolate_roots_finds_close_and_double_roots():
    for roots in ([0.3, 0.3000001, 0.5, 0.7], [0.25, 0.25, 0.8]):
        pw = np.polynomial.polynomial.polyfromroots(roots)
        n = len(pw) - 1
        b = np.array([sum(math.comb(k, i) / math.comb(n, i) * pw[i] for i in range(k + 1)) for k in range(n + 1)])
        iso = jax.jit(lambda c: _roots.isolate_roots(  # jitted: one compile, not one per op
            c, max_roots=n + 4, max_depth=26, max_steps=400, rel_tol=1e-13))
        lo, hi, kind, count, steps, complete = iso(jnp.asarray(b))
        lo, hi, kind = np.asarray(lo), np.asarray(hi), np.asarray(kind)
        for r in set(roots):
            assert any((k > 0) and (l - 1e-7 <= r <= h + 1e-7) for l, h, k in zip(lo, hi, kind)), (roots, r)
        assert bool(complete)


def _bernstein_from_roots(roots, scale=1.0):
    pw = scale * np.polynomial.polynomial.polyfromroots(roots)
    n = len(pw) - 1
    return np.array([sum(math.comb(k, i) / math.comb(n, i) * pw[i] for i in range(k + 1)) for k in range(n + 1)])


def test_newton_bisection_without_sign_change_goes_to_the_end_nearer_zero():
    """A bracket whose ends show no sign change (a root within roundoff of an end) converges
    to the end where |f| is smaller, for f of either sign: exact's polishing relies on it
    when roundoff in f hides a root a few ulps inside a bracket. (Negative throughout, it
    went to the other end before 2026-12-21: exact then missed a float32 hit.) With a sign
    change, the root; with an exact zero at an end, that end (to the tolerance)."""
    def run(f, lo, hi):
        fd = lambda t: jax.jvp(f, (t,), (jnp.ones_like(t),))
        t, _, _ = _roots.newton_bisect(fd, jnp.float64(lo), jnp.float64(hi), max_iters=60,
                                       xtol=jnp.float64(1e-12))
        return float(t)

    for shift in (1.5, -0.5):  # root beyond hi, beyond lo
        for sign in (1.0, -1.0):
            f = lambda t, s=shift, g=sign: g * (t - s)
            nearer = 1.0 if shift > 1 else 0.0
            assert abs(run(f, 0.0, 1.0) - nearer) < 1e-9, (shift, sign)
    assert abs(run(lambda t: t * t - 0.5, 0.0, 1.0) - math.sqrt(0.5)) < 1e-12
    assert abs(run(lambda t: (t - 1.0) * (t + 3.0), 0.0, 1.0) - 1.0) < 1e-9


def test_isolation_finds_a_simple_root_on_a_split_point_in_float32():
    """A simple root within an ulp of a dyadic point (a split point of the walk) is kept in
    float32. The two intervals that share the point each need the polynomial's value there;
    when one took it from its own restriction (another path than the neighbour's), the two
    could round to opposite signs and neither held the sign change: up to 100 of 65536 such
    polynomials lost their root (measured 2026-12-21; exact float32 missed a "hits" pair so).
    Now both ends are de Casteljau evaluations with one formula (`_roots.bern_at`, steps of
    one product each, `_roots._lerp`): 0 of 65536 in eight seeded settings. Here 16384
    random degree-10 polynomials (t - r) q(t), q > 0 on [0, 1] with coefficients spread over
    e^(+-8), r = k/4 moved by -1, 0 or 1 ulp, under exact's float32 settings (the code
    before missed 20 of them)."""
    rng = np.random.default_rng(9)
    n, deg = 16384, 10
    r = rng.integers(1, 4, n) / 4.0
    r = r + rng.integers(-1, 2, n) * np.spacing(np.float32(r)).astype(np.float64)
    qb = np.exp(rng.uniform(-8.0, 8.0, (n, deg)))  # Bernstein coefficients of q (degree 9)
    g = np.zeros((n, deg + 1))  # Bernstein coefficients of (t - r) q, degree elevated
    for i in range(deg):
        g[:, i + 1] += (1 - r) * (i + 1) / deg * qb[:, i]
        g[:, i] -= r * (deg - i) / deg * qb[:, i]
    iso = jax.jit(jax.vmap(lambda c: _roots.isolate_roots(
        c, max_roots=16, max_depth=14, max_steps=16 * 14 + 64,
        rel_tol=64 * np.finfo(np.float32).eps, absorb=4), in_axes=1))
    lo, hi, kind, count, steps, complete = (np.asarray(x) for x in iso(jnp.asarray(g.T, jnp.float32)))
    near = (kind > 0) & (lo <= r[:, None] + 1e-5) & (hi >= r[:, None] - 1e-5)
    assert complete.all()
    missed = np.nonzero(~near.any(axis=1))[0]
    assert missed.size == 0, (missed[:10], r[missed[:10]])


def test_isolation_walk_on_a_batch_equals_isolate_roots():
    """The lane-generic walk stepped on a batch-minor batch in the lane schedule (as
    `Exact.batch_kernel` and `CPA.batch_kernel` do: small blocks and rounds, so lanes finish
    mid-round and are regathered) gives every lane the brackets, kinds, counts and steps of
    `isolate_roots` on that lane alone; and the brackets are right: each simple root of a
    polynomial with separated roots in its own kind-1 bracket, in increasing order, every
    root in [0, 1] within a bracket, an interior double root inside a cluster."""
    from phantom_jax import _schedule

    sets = [
        [0.1, 0.35, 0.6, 0.9, 1.5, -0.5, 2.0, 3.0],  # four simple roots in (0, 1)
        [0.2, 0.2, 0.7, 1.4, -1.0, 2.5, 3.0, -2.0],  # a double root
        [0.5, 0.5, 0.8, 1.3, -0.7, 2.0, 2.2, -1.5],  # a double root on the split point
        [0.3, 0.3000001, 0.65, 1.1, 1.2, -0.2, 4.0, 5.0],  # two roots closer than the depth
        [1.5, 2.0, -0.5, -1.0, 3.0, 2.5, -2.0, 4.0],  # none in [0, 1]
    ]
    polys = [_bernstein_from_roots(r, scale) for r in sets for scale in (1.0, -3.0)]
    polys.append(np.zeros(9))  # identically zero: no bracket
    coeffs = jnp.asarray(np.stack(polys, axis=-1))  # (9, B)
    rel_tol, depth, steps, roots = 1e-12, 24, 300, 8

    @jax.jit
    def batch(coeffs):
        tol = rel_tol * jnp.max(jnp.abs(coeffs), axis=0)
        st = _roots.isolation_start(coeffs, tol, roots)
        st = _schedule.run_lanes(
            lambda s, x: _roots.isolation_step(s, x[0], x[1], max_depth=depth, max_steps=steps),
            lambda s: _roots.isolation_running(s, steps), st, (coeffs, tol), first_pass=3, block=4,
        )
        return _roots.isolation_brackets(st), st.count, st.steps

    (lo_b, hi_b, kind_b), count_b, steps_b = jax.device_get(batch(coeffs))
    one = jax.jit(jax.vmap(lambda c: _roots.isolate_roots(c, max_roots=roots, max_depth=depth,
                                                          max_steps=steps, rel_tol=rel_tol)))
    lo, hi, kind, count, n_steps, complete = (np.asarray(x) for x in one(coeffs.T))
    np.testing.assert_array_equal(lo_b, lo.T)
    np.testing.assert_array_equal(hi_b, hi.T)
    np.testing.assert_array_equal(kind_b, kind.T)
    np.testing.assert_array_equal(count_b, count)
    np.testing.assert_array_equal(steps_b, n_steps)
    assert complete.all()
    for i, rs in enumerate(r for r in sets for _ in (0, 1)):
        inside = sorted(set(x for x in rs if 0 <= x <= 1))
        used = kind[i] > 0
        if i // 2 == 0:  # separated simple roots: one kind-1 bracket each, in order
            assert count[i] == 4 and (kind[i][used] == 1).all()
            assert all(lo[i][j] < x < hi[i][j] for j, x in enumerate(inside))
        for x in inside:
            assert any(lo[i][j] - 1e-7 <= x <= hi[i][j] + 1e-7 for j in np.nonzero(used)[0]), (rs, x)
        if i // 2 == 1:  # an interior double root lies in a cluster (one on the split
            # point 1/2 may instead end two brackets, each then polished onto it)
            dbl = rs[0]
            assert any(kind[i][j] == 2 and lo[i][j] - 1e-7 <= dbl <= hi[i][j] + 1e-7 for j in range(roots))
        if i // 2 == 4:
            assert count[i] == 0
    assert count[-1] == 0 and (kind[-1] == 0).all()


def test_block_size_avoids_multiples_of_512_and_covers_every_lane():
    """A block of a multiple of 512 lanes is stepped as 32 fewer (its fields would alias in
    the cache), and a schedule over such blocks still reaches every live lane once."""
    from phantom_jax import _schedule

    assert _schedule.block_size(4096, 10**6) == 4064
    assert _schedule.block_size(8192, 10**6) == 8160
    assert _schedule.block_size(1024, 1024) == 992
    assert _schedule.block_size(4096, 1000) == 1000
    assert _schedule.block_size(4000, 10**6) == 4000
    assert _schedule.block_size(64, 64) == 64
    live = rng.uniform(size=3000) < 0.6  # about 1800 live lanes: two blocks of 992 lanes
    x = jnp.arange(3000.0)
    out = jax.jit(lambda m, x: _schedule.map_live(lambda v: 2 * v, m, (x,), -1.0,
                                                  block=1024))(jnp.asarray(live), x)
    np.testing.assert_array_equal(np.asarray(out), np.where(live, 2 * np.arange(3000.0), -1.0))
    # with_index: f sees each live lane's own index (the block's padding repeats the last)
    out = jax.jit(lambda m, x: _schedule.map_live(lambda i, v: v - i, m, (x,), -1.0,
                                                  block=1024, with_index=True))(jnp.asarray(live), x)
    np.testing.assert_array_equal(np.asarray(out), np.where(live, 0.0, -1.0))


def test_map_prefix_equals_f_on_a_block_padded_with_its_last_lane():
    """`_schedule.map_prefix` (certified's start, first pass and result on a block's live
    lanes): on lanes below `count` it is `f`; past them it is `f` of the lane itself or of
    the last lane, so on a block whose lanes from `count` on repeat its last lane (as
    `map_live` pads) it equals `f` everywhere. Counts of none, under a slice, a slice's worth, between
    slices (the last slice then overlaps the one before it) and all lanes; pytrees in and
    out."""
    from phantom_jax import _schedule

    n, block = 1000, 256  # slices of 256 lanes, the last one ending at lane 1000
    f = lambda x, k: (x[0] - x[1], {"k": 2 * k})  # (one rounding: equal to numpy's)
    run = jax.jit(lambda c, x, k: _schedule.map_prefix(f, c, (x, k), block=block))
    x0 = rng.normal(size=(2, n)).astype(np.float32)
    k0 = rng.integers(0, 9, size=n).astype(np.int32)
    for count in (0, 5, 256, 700, 999, 1000):
        lane = np.arange(n) < count
        for x, k, padded in ((x0, k0, False),
                             (np.where(lane, x0, x0[:, -1:]), np.where(lane, k0, k0[-1]), True)):
            want_x, want_k = x[0] - x[1], 2 * k
            got_x, got_k = run(jnp.int32(count), jnp.asarray(x), jnp.asarray(k))
            got_x, got_k = np.asarray(got_x), np.asarray(got_k["k"])
            np.testing.assert_array_equal(got_x[lane], want_x[lane])
            np.testing.assert_array_equal(got_k[lane], want_k[lane])
            own_or_last = lambda got, want: np.all((got == want) | (got == want[-1]))
            assert own_or_last(got_x, want_x) and own_or_last(got_k, want_k)
            if padded:
                np.testing.assert_array_equal(got_x, want_x)
                np.testing.assert_array_equal(got_k, want_k)


def test_tail_blocks_reach_every_live_lane_once_and_change_no_lane():
    """`over_live_blocks` with `tail` visits each live lane exactly once (full blocks, then
    small blocks for the rest) for live counts of none, under one small block, between the
    sizes, one whole block and past it; `run_lanes` with `tail` ends every lane as without."""
    from phantom_jax import _schedule

    n, block, tail = 1000, 256, 64  # blocks of 256 lanes, tail blocks of 64

    @jax.jit
    def visits(live):
        def body(idx, acc):
            return acc.at[idx].add(1, mode="drop")

        return _schedule.over_live_blocks(live, block, jnp.zeros(n, jnp.int32), body, tail=tail)

    for count in (0, 5, 64, 100, 256, 257, 321, 600, 1000):
        live = np.zeros(n, bool)
        live[rng.permutation(n)[:count]] = True
        np.testing.assert_array_equal(np.asarray(visits(jnp.asarray(live))), live.astype(np.int32))

    k0 = jnp.asarray(rng.integers(0, 40, size=n), jnp.int32)  # steps each lane needs

    def lanes(tail):
        step = lambda s, _: (s[0] - (s[0] > 0), s[1] + (s[0] > 0))
        return _schedule.run_lanes(step, lambda s: s[0] > 0, (k0, jnp.zeros(n, jnp.int32)), (),
                                   first_pass=3, block=block, tail=tail)

    with_tail, without = jax.jit(lambda: (lanes(tail), lanes(None)))()
    np.testing.assert_array_equal(np.asarray(with_tail[1]), np.asarray(k0))
    np.testing.assert_array_equal(np.asarray(with_tail[0]), 0)
    for a, b in zip(with_tail, without):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_finish_block_ends_every_lane_as_the_rounds_do():
    """`run_lanes` with `finish`: once no more than `finish` lanes run, one block steps them
    until done. Every lane ends after exactly its own steps, as with rounds to the end
    (`finish=0`), for a few stragglers far beyond the others, a finish block larger than the
    stragglers, one smaller than them (rounds first), and none running at all."""
    from phantom_jax import _schedule

    n, block = 1000, 256
    k0 = rng.integers(0, 6, size=n)
    k0[rng.permutation(n)[:40]] = rng.integers(50, 200, size=40)  # the stragglers
    step = lambda s, _: (s[0] - (s[0] > 0), s[1] + (s[0] > 0))

    def lanes(k, finish):
        return _schedule.run_lanes(step, lambda s: s[0] > 0, (k, jnp.zeros(n, jnp.int32)), (),
                                   first_pass=3, block=block, tail=64, finish=finish)

    run = jax.jit(lambda k: [lanes(k, f) for f in (0, 64, 16, 512)])
    for k in (jnp.asarray(k0, jnp.int32), jnp.zeros(n, jnp.int32)):
        rounds, *others = run(k)
        np.testing.assert_array_equal(np.asarray(rounds[1]), np.asarray(k))
        np.testing.assert_array_equal(np.asarray(rounds[0]), 0)
        for other in others:
            for a, b in zip(other, rounds):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_compact_indices_equals_nonzero():
    """`_schedule.compact_indices` (the lane compaction of the schedules and the scene
    traversal) is `jnp.nonzero(mask, size=, fill_value=)` with the count, for masks empty,
    full and sparse and sizes below, at and above the mask's length."""
    from phantom_jax import _schedule

    f = jax.jit(_schedule.compact_indices, static_argnums=(1, 2))
    for p in (0.0, 0.1, 0.7, 1.0):
        mask = jnp.asarray(rng.uniform(size=5000) < p)
        for size in (600, 5000, 5600):
            idx, count = f(mask, size, 5000)
            ref = np.full(size, 5000)
            live = np.flatnonzero(np.asarray(mask))[:size]
            ref[: len(live)] = live  # jnp.nonzero's result, in numpy
            np.testing.assert_array_equal(np.asarray(idx), ref)
            assert int(count) == int(np.sum(np.asarray(mask))) and idx.dtype == jnp.int32


def test_time_call_reports_its_calls():
    """`_compare.time_call` (every benchmark's timing loop): the warm-up call's result, one
    call more than `repeats` in all, and finite nonnegative timings (a busy loop keeps the
    process's CPU time near its wall time, so the cpu/wall ratio is positive)."""
    import time

    from phantom_jax._compare import time_call

    calls = []

    def busy(x):
        calls.append(x)
        t0 = time.process_time()
        while time.process_time() - t0 < 0.005:
            pass
        return x * 2

    tm = time_call(busy, np.arange(3), repeats=3)
    assert len(calls) == 4
    np.testing.assert_array_equal(tm.result, np.arange(3) * 2)
    assert 0 <= tm.median_s < 10 and 0 <= tm.first_s < 10
    assert np.isfinite(tm.cpu_per_wall) and 0 < tm.cpu_per_wall <= 2.5

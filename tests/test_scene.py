"""pj.Scene / pj.trace: the closest hit over a scene equals the brute-force minimum over
`pj.intersect_pairwise` (`pj.trace_brute_force`) for every method, the BVH bounds what it should, and a run split
over two (host) devices equals the one-device run.

Lean by design: one scene (300 curves, a few bad ones), one batch of 256 rays (from outside
aimed at the scene, from inside its bounds, some with finite tmax, a few bad rays), one
compiled shape per (method, dtype).
"""

import os
import subprocess
import sys
import textwrap

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phantom_jax as pj
from phantom_jax._bvh import EMPTY, Bvh
from phantom_jax._scene import segment_bounds
from _reference import N as REF_N

M, N = 300, 256


def _scene_arrays(seed=0):
    rng = np.random.default_rng(seed)
    base = rng.uniform(-1, 1, (M, 1, 3))
    pts = base + np.cumsum(rng.normal(0, 0.15, (M, 4, 3)), axis=1)
    rad = rng.uniform(0.01, 0.06, (M, 1)) * np.ones((1, 4))
    rad[::7, 3] *= 0.3  # varying radius on some
    pts[5] = np.nan  # bad curves: never hit, never NaN out
    rad[9] = 0.0
    o = rng.uniform(-1.2, 1.2, (N, 3))  # half start inside the scene's bounds
    o[: N // 2] = 4 * o[: N // 2] / np.linalg.norm(o[: N // 2], axis=1, keepdims=True)
    d = rng.uniform(-0.6, 0.6, (N, 3)) - o
    d[N // 2 :] = rng.normal(size=(N // 2, 3))
    tmax = np.where(rng.uniform(size=N) < 0.3, rng.uniform(0.3, 2.0, N), np.inf)
    tmin = np.where(rng.uniform(size=N) < 0.1, 0.2, 0.0)
    o[7] = np.nan  # bad rays
    d[11] = 0.0
    tmin[13], tmax[13] = 2.0, 1.0
    return pts, rad, o, d, tmin, tmax


_ARR = _scene_arrays()
_SCENES = {}


def _case(dtype):
    if dtype not in _SCENES:
        pts, rad, o, d, tmin, tmax = (a.astype(dtype) for a in _ARR)
        curves = pj.Curves(pts, rad)
        _SCENES[dtype] = (curves, pj.Scene(curves), pj.Rays(o, d, tmin, tmax))
    return _SCENES[dtype]


def _brute(rays, curves, method):
    """`pj.trace_brute_force`: the closest hit of each ray over all curves. The pairs run
    eagerly in chunks of `_reference.N`: the kernel program is then the 64-pair one that
    `_reference.run` compiles for the other modules (one compile of the brute force's own
    76800-pair shape per method and dtype saved; the exact method's costs ~20 s)."""
    return pj.trace_brute_force(curves, rays, method, chunk_size=REF_N)


def _every_s(rays, curves, method):
    """Every pair's s (+inf on misses), `(rays, curves)`: for near-ties."""
    b = pj.intersect_pairwise(rays, curves, method, chunk_size=REF_N)
    return np.asarray(jnp.where(b.hit, b.s, jnp.inf))


# Every method in float64; float32 once, with "phantom". The traversal is method-generic (one
# `_guarded_batch` call per candidate batch, _scene.py), so float32 traversal is what a
# second float32 method would add, and the exact kernel's float32 answers are test_exact's:
# "exact" in float32 here (until 2026-12-15) cost ~45 s of compile (its trace and brute
# force) for no code path of its own.
CASES = [(m, np.float64) for m in pj.available_methods()] + [("phantom", np.float32)]


@pytest.mark.parametrize("method,dtype", CASES, ids=[f"{m}-{np.dtype(d).name}" for m, d in CASES])
def test_trace_equals_brute_force(method, dtype):
    curves, scene, rays = _case(dtype)
    h = pj.trace(scene, rays, method)
    ref = _brute(rays, curves, method)
    c = np.asarray(ref.curve)
    assert h.hit.shape == (N,) and h.curve.dtype == jnp.int32
    np.testing.assert_array_equal(h.hit, ref.hit)
    assert 40 < int(h.hit.sum()) < N - 40  # the case exercises both hits and misses
    hit = np.asarray(h.hit)
    # The kernel is the same, but XLA may round a lane differently in another batch
    # position (vector body vs remainder, fused multiply-adds), and a method's root
    # amplifies that by its conditioning: measured up to ~300 ulp in s ("cylinders").
    eps = np.finfo(dtype).eps
    tol = dict(rtol=1024 * eps, atol=1024 * eps)
    same = np.asarray(h.curve)[hit] == np.asarray(c)[hit]
    assert same.mean() > 0.97
    if not same.all():  # only a near-tie may pick the other curve
        s_all = _every_s(rays, curves, method)
        ix = np.nonzero(hit)[0][~same]
        np.testing.assert_allclose(s_all[ix, np.asarray(h.curve)[ix]], s_all[ix].min(1), **tol)
    np.testing.assert_array_equal(np.asarray(h.curve)[~hit], -1)
    for f in ("curve", "result", "s", "t", "iterations", "endpoint", "piece"):  # the misses
        np.testing.assert_array_equal(np.asarray(getattr(h, f))[~hit], np.asarray(getattr(ref, f))[~hit], err_msg=f)
    np.testing.assert_allclose(np.asarray(h.s)[hit][same], np.asarray(ref.s)[hit][same], **tol)
    # t, point and normal amplify those ulps by the root's conditioning (measured up to
    # ~1e4 for "cpa" normals): compared to sqrt(eps)
    for f in ("t", "point", "normal"):
        np.testing.assert_allclose(np.asarray(getattr(h, f))[hit][same], np.asarray(getattr(ref, f))[hit][same], err_msg=f, rtol=np.sqrt(eps), atol=np.sqrt(eps))
    for f in ("result", "endpoint", "piece"):
        np.testing.assert_array_equal(np.asarray(getattr(h, f))[hit][same], np.asarray(getattr(ref, f))[hit][same], err_msg=f)
    for f in ("s", "t", "point", "normal"):
        assert not np.any(np.isnan(np.asarray(getattr(h, f)))), f
    assert np.all(np.isinf(np.asarray(h.s)[~hit]))
    # bad rays: a miss with the ray's result code
    assert not h.hit[7] and int(h.result[7]) == pj.RESULTS.nonfinite_input
    assert not h.hit[11] and int(h.result[11]) == pj.RESULTS.zero_direction
    assert not h.hit[13] and int(h.result[13]) == pj.RESULTS.invalid_interval
    # bad curves are never the answer
    assert not np.any(np.isin(np.asarray(h.curve), [5, 9]))


@jax.jit  # one program (eager ops under jax.grad compile one by one)
def _hit_loss(h, w, mask=True):
    """A weighted sum of the hits' s, t and point (misses, and where `mask` is False,
    masked): every field a derivative reaches."""
    hit = h.hit & mask
    m = lambda x: jnp.where(hit.reshape(hit.shape + (1,) * (x.ndim - 1)), x, 0)
    return jnp.sum(w[0] * m(h.s)) + jnp.sum(w[1] * m(h.t)) + jnp.sum(w[2] * m(h.point))


_winners = jax.jit(lambda p, r, c: pj.Curves(p[c], r[c]))


# The derivative of each ray's hit is attached at its curve outside the traversal (a while
# loop, which reverse mode cannot transpose). It must be the derivative pj.intersect gives
# that pair (test_gradients checks those against finite differences), for every input.
# "phantom" only: the attachment is method-generic (each method's `kind`, then
# `_geometry.hit_tangents`); "exact" here measured the same (equal to the bit) for ~2-3 s
# of suite time.
@pytest.mark.parametrize("method", ["phantom"])
def test_trace_gradients_are_the_winning_pairs(method):
    curves, scene, rays = _case(np.float64)
    rng = np.random.default_rng(3)
    w = (jnp.asarray(rng.normal(size=N)), jnp.asarray(rng.normal(size=N)),
         jnp.asarray(rng.normal(size=(N, 3))))
    args = (curves.points, curves.radii, rays.origins, rays.directions)

    def through_trace(p, r, o, d):
        sc = eqx.tree_at(lambda x: x.curves, scene, pj.Curves(p, r))  # the same BVH
        return _hit_loss(pj.trace(sc, pj.Rays(o, d, rays.tmin, rays.tmax), method), w)

    h = pj.trace(scene, rays, method)
    c = jnp.maximum(h.curve, 0)

    def through_pairs(p, r, o, d):  # each ray against its winning curve, by pj.intersect
        pair = pj.intersect(pj.Rays(o, d, rays.tmin, rays.tmax), _winners(p, r, c), method,
                            chunk_size=REF_N)
        return _hit_loss(pair, w, h.hit)

    def through_brute_force(p, r, o, d):
        return _hit_loss(pj.trace_brute_force(pj.Curves(p, r), pj.Rays(o, d, rays.tmin, rays.tmax),
                                              method, chunk_size=REF_N), w)

    g = jax.grad(through_trace, argnums=(0, 1, 2, 3))(*args)
    ref = jax.grad(through_pairs, argnums=(0, 1, 2, 3))(*args)
    brute = jax.grad(through_brute_force, argnums=(0, 1, 2, 3))(*args)
    hit = np.asarray(h.hit)
    for name, a, b, bf in zip(("points", "radii", "origins", "directions"), g, ref, brute):
        a, b, bf = np.asarray(a), np.asarray(b), np.asarray(bf)
        assert np.all(np.isfinite(a)), name  # bad rays and curves included
        assert np.any(a != 0), name
        scale = np.max(np.abs(b))
        # measured: equal to the bit (2026-12-24); 1e-9 leaves room for a lane rounded
        # differently in another batch position
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * scale, err_msg=name)
        np.testing.assert_allclose(a, bf, rtol=0, atol=1e-9 * scale, err_msg=name)
        if name in ("origins", "directions"):  # a missing ray has no derivative
            np.testing.assert_array_equal(a[~hit], 0, err_msg=name)
    # forward mode and the trace's values are untouched
    v, dv = jax.jvp(through_trace, args, tuple(jnp.ones_like(x) for x in args))
    np.testing.assert_allclose(dv, sum(jnp.sum(x) for x in g), rtol=1e-12)
    assert v == _hit_loss(h, w)


def test_trace_gradient_under_jit_float32():
    curves, scene, rays = _case(np.float32)
    def loss(p, o):
        sc = eqx.tree_at(lambda x: x.curves, scene, pj.Curves(p, curves.radii))
        return _hit_loss(pj.trace(sc, pj.Rays(o, rays.directions, rays.tmin, rays.tmax)),
                         (1.0, 1.0, 1.0))

    eager = jax.grad(loss, argnums=(0, 1))(curves.points, rays.origins)
    jitted = jax.jit(jax.grad(loss, argnums=(0, 1)))(curves.points, rays.origins)
    for a, b in zip(eager, jitted):
        assert np.any(np.asarray(a) != 0) and np.all(np.isfinite(np.asarray(b)))
        # measured 8.8e-8 of the largest entry: float32 rounding between the two programs
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5 * np.max(np.abs(a)))


def test_trace_brute_force_batch_shape_and_bad_input():
    curves, _, rays = _case(np.float64)
    flat = pj.trace_brute_force(curves, rays, "cylinders", chunk_size=REF_N)
    sq = lambda x: jnp.reshape(x, (16, 16) + x.shape[1:])
    square = pj.trace_brute_force(
        curves, pj.Rays(sq(rays.origins), sq(rays.directions), sq(rays.tmin), sq(rays.tmax)),
        "cylinders", chunk_size=REF_N)
    assert square.curve.shape == (16, 16) and square.point.shape == (16, 16, 3)
    for f in ("hit", "s", "t", "point", "normal", "curve", "result", "iterations"):
        np.testing.assert_array_equal(np.reshape(getattr(square, f), getattr(flat, f).shape),
                                      getattr(flat, f), err_msg=f)
    two_d = pj.Curves(jnp.reshape(curves.points, (2, M // 2, 4, 3)), jnp.reshape(curves.radii, (2, M // 2, 4)))
    with pytest.raises(ValueError, match="curves"):
        pj.trace_brute_force(two_d, rays)
    with pytest.raises(ValueError, match="rays"):
        pj.trace_brute_force(curves, (rays.origins, rays.directions))


# "cylinders" where any method would do: the cheapest to compile
def test_trace_under_jit_and_batch_shape():
    curves, scene, rays = _case(np.float64)
    eager = pj.trace(scene, rays, "cylinders")
    f = jax.jit(lambda sc, r: pj.trace(sc, r, "cylinders"))
    jitted = f(scene, rays)
    for a, b in zip(jax.tree_util.tree_leaves(eager), jax.tree_util.tree_leaves(jitted)):
        np.testing.assert_array_equal(a, b)
    r2 = pj.Rays(rays.origins.reshape(16, 16, 3), rays.directions.reshape(16, 16, 3),
                 rays.tmin.reshape(16, 16), rays.tmax.reshape(16, 16))
    h2 = pj.trace(scene, r2, "cylinders")  # same flat shape: no new compile of the traversal
    assert h2.curve.shape == (16, 16)
    np.testing.assert_array_equal(h2.curve.reshape(-1), eager.curve)
    with pytest.raises(ValueError, match="dtype"):
        pj.trace(scene, pj.Rays(rays.origins.astype(jnp.float32), rays.directions.astype(jnp.float32)))


def test_split_bounds_and_builders_same_answer():
    """Split bounds and the linear tree find the very pairs the default (SAH) tree finds; the
    SAH tree's single-box leaves need fewer pair tests than the linear tree's leaves of 4."""
    curves, scene, rays = _case(np.float64)
    h1, st1 = pj.trace(scene, rays, "cylinders", return_stats=True)
    h4, st4 = pj.trace(pj.Scene(curves, split=4), rays, "cylinders", return_stats=True)
    hl, stl = pj.trace(pj.Scene(curves, builder="linear"), rays, "cylinders", return_stats=True)
    for h in (h4, hl):
        np.testing.assert_array_equal(h1.curve, h.curve)
        np.testing.assert_array_equal(h1.s, h.s)
        np.testing.assert_array_equal(h1.result, h.result)
    tests_sah, tests_lin = int(jnp.sum(st1["pair_tests"])), int(jnp.sum(stl["pair_tests"]))
    assert 0 < tests_sah < tests_lin / 2, (tests_sah, tests_lin)


def test_bad_builder_options():
    curves, *_ = _case(np.float64)
    with pytest.raises(ValueError, match="builder"):
        pj.Scene(curves, builder="octree")
    with pytest.raises(ValueError, match="width"):
        pj.Scene(curves, builder="sah", width=8)
    with pytest.raises(ValueError, match="leaf_size"):
        pj.Scene(curves, builder="sah", leaf_size=9)


@pytest.mark.parametrize("builder,leaf_size", [("linear", 4), ("sah", 1), ("sah", 3)])
def test_bvh_invariants(builder, leaf_size):
    pts, rad, *_ = _ARR
    for split in (1, 3):
        lo, hi, seg = segment_bounds(pts, rad, split)
        bvh = Bvh.build(lo, hi, seg, width=4, leaf_size=leaf_size, dtype=np.float32,
                        builder=builder)
        assert bvh.leaf_prim.shape[1] == leaf_size
        nlo, nhi = np.asarray(bvh.node_lo, np.float64), np.asarray(bvh.node_hi, np.float64)
        child, leaf = np.asarray(bvh.node_child), np.asarray(bvh.leaf_prim)
        # every finite box is referenced exactly once, in a leaf whose box contains it
        finite = np.all(np.isfinite(lo) & np.isfinite(hi), axis=1)
        leaf_box = {}
        for nd in range(len(child)):
            for j in range(bvh.width):
                c = child[nd, j]
                if c == EMPTY:
                    continue
                if c < 0:
                    leaf_box[-(c + 1)] = (nlo[nd, j], nhi[nd, j])
                else:  # a parent's slot box contains the child's boxes
                    assert np.all(nlo[nd, j] <= nlo[c][child[c] != EMPTY])
                    assert np.all(nhi[nd, j] >= nhi[c][child[c] != EMPTY])
        # the leaves in use are rows 0.. of leaf_prim; the rows after them, and the node rows
        # after the last reachable node, are padding (`_bvh.SHARED_ROWS`): -1 and EMPTY
        assert sorted(leaf_box) == list(range(len(leaf_box)))
        assert np.all(leaf[len(leaf_box):] == -1)
        reach = np.zeros(len(child), bool)
        todo = [0]
        while todo:
            nd = todo.pop()
            reach[nd] = True
            todo += [int(c) for c in child[nd] if c != EMPTY and c >= 0]
        assert np.all(child[~reach] == EMPTY) and np.all(nlo[~reach] > nhi[~reach])
        # the array shapes depend on the number of boxes alone
        assert len(leaf) >= len(leaf_box) and len(child) >= reach.sum()
        if builder == "sah":
            assert len(child) == len(lo) - 1 and len(leaf) == len(lo)
        refs = leaf[leaf >= 0]
        counts = np.bincount(refs, minlength=len(pts))
        assert np.all(counts[finite.reshape(len(pts), split).all(1)] == split)
        assert counts[5] == 0  # the NaN curve is left out
        # each box of each segment piece lies in some leaf of that segment
        for li, (blo, bhi) in leaf_box.items():
            members = leaf[li][leaf[li] >= 0]
            for m in members:
                boxes = np.nonzero(seg == m)[0]
                inside = np.all(lo[boxes] >= blo, 1) & np.all(hi[boxes] <= bhi, 1)
                assert inside.any()
    with pytest.raises(ValueError):
        Bvh.build(np.zeros((3, 2)), np.zeros((3, 2)))


def test_scene_arrays_depend_on_the_segment_count_alone():
    """Two scenes of as many segments, of different geometry, have arrays of the same shapes
    and the same declared depth (the traversal's static stack size), so they share compiled
    traversals: padded node and leaf rows, the depth floored by `_bvh._sah_depth`."""
    from phantom_jax._bvh import _sah_depth

    shapes = lambda sc: [x.shape for x in jax.tree_util.tree_leaves(sc) if hasattr(x, "shape")]
    a = pj.Scene(pj.Curves(*_scene_arrays(seed=0)[:2]))
    b = pj.Scene(pj.Curves(*_scene_arrays(seed=1)[:2]))
    assert a.bvh.nodes_used != b.bvh.nodes_used  # the trees differ
    assert shapes(a) == shapes(b)
    assert a.bvh.node_child.shape[0] == M - 1 >= a.bvh.nodes_used
    assert a.bvh.depth == b.bvh.depth == _sah_depth(0, M)
    assert _sah_depth(12, M) == 12  # a deeper tree keeps its own depth (no stack overflow)
    assert _sah_depth(3, 10**5) == 3  # above SHARED_ROWS the real depth


def _box_problem(seed=4, m=3000, n=512):
    """Random boxes as the primitives of a generic BVH, and rays among them (some starting
    inside, some with a finite tmax), float64."""
    rng = np.random.default_rng(seed)
    c = rng.uniform(0, 1, (m, 3))
    h = rng.uniform(0.002, 0.03, (m, 3))
    lo, hi = c - h, c + h
    o = rng.uniform(-0.2, 1.2, (n, 3))
    d = rng.normal(size=(n, 3))
    d[:8] = [[1, 0, 0], [0, 1, 0], [0, 0, -1], [1e-300, 1, 0]] * 2  # axis-parallel rays
    tmin = np.zeros(n)
    tmax = np.where(rng.uniform(size=n) < 0.3, rng.uniform(0.05, 1.0, n), np.inf)
    return lo, hi, o, d, tmin, tmax


def _box_entry(lo, hi, o, d):
    """Entry and exit distances of rays (..., 3) into boxes (..., 3) (numpy; the pair
    function below computes the same)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(d) < 1e-30, np.where(d < 0, -1e-30, 1e-30), d)
    a, b = (lo - o) * inv, (hi - o) * inv
    return np.minimum(a, b).max(-1), np.maximum(a, b).min(-1)


def test_traversal_compaction_same_answer():
    """The step loop's lane compaction (`closest_hits(blocks=...)`) changes nothing: the
    closest box (a pair function that hits a primitive's own box, s = the entry distance)
    is the brute-force minimum over all boxes, and hits, s, prims and the per-ray counts
    are identical without compaction, with the default blocks, and with three levels."""
    from phantom_jax._bvh import closest_hits

    lo, hi, o, d, tmin, tmax = _box_problem()
    bvh = Bvh.build(lo, hi, width=4, leaf_size=1, builder="sah", dtype=np.float64)
    blo, bhi = jnp.asarray(lo), jnp.asarray(hi)

    def pair_fn(po, pd, pt0, pt1, prim):
        bl, bh = blo[prim].T, bhi[prim].T
        inv = 1.0 / jnp.where(jnp.abs(pd) < 1e-30, jnp.where(pd < 0, -1e-30, 1e-30), pd)
        a, b = (bl - po) * inv, (bh - po) * inv
        tn = jnp.max(jnp.minimum(a, b), axis=0)
        tf = jnp.min(jnp.maximum(a, b), axis=0)
        s = jnp.maximum(tn, pt0)
        hit = (s <= jnp.minimum(tf, pt1))
        return hit, s, s

    run = jax.jit(lambda blocks: closest_hits(bvh, jnp.asarray(o), jnp.asarray(d), jnp.asarray(tmin),
                                              jnp.asarray(tmax), pair_fn, blocks=blocks),
                  static_argnums=0)
    outs = {b: jax.device_get(run(b)) for b in [(), None, (128, 16, 2)]}
    ref = outs[None]
    for b, r in outs.items():
        for f in ("hit", "s", "prim", "pair_tests", "node_visits"):
            np.testing.assert_array_equal(getattr(r, f), getattr(ref, f), err_msg=f"blocks={b}: {f}")
    # brute force: the nearest box whose [entry, exit] meets [tmin, tmax]
    tn, tf = _box_entry(lo[None], hi[None], o[:, None], d[:, None])
    s = np.maximum(tn, tmin[:, None])
    ok = s <= np.minimum(tf, tmax[:, None])
    best = np.where(ok, s, np.inf).min(1)
    np.testing.assert_array_equal(ref.hit, np.isfinite(best))
    assert 0.2 < ref.hit.mean() < 0.95  # a mix of hits and misses
    np.testing.assert_allclose(ref.s[ref.hit], best[ref.hit], rtol=1e-12)
    first = np.argmax(ok & (s == best[:, None]), axis=1)
    unique = (ok & (np.abs(s - best[:, None]) <= 1e-12 * np.abs(best[:, None]))).sum(1) == 1
    np.testing.assert_array_equal(ref.prim[ref.hit & unique], first[ref.hit & unique])
    # rays differ in length (what compaction is for)
    assert (ref.node_visits > 0).all() and ref.node_visits.max() > 2 * ref.node_visits.mean()
    with pytest.raises(ValueError, match="blocks"):
        closest_hits(bvh, jnp.asarray(o), jnp.asarray(d), jnp.asarray(tmin), jnp.asarray(tmax),
                     pair_fn, blocks=(8, 64))


_SHARDED = textwrap.dedent(
    """
    import os, sys
    # the parent's XLA_FLAGS (tests/conftest.py's compile flags) plus two host devices
    os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np, phantom_jax as pj
    sys.path.insert(0, sys.argv[1])
    from test_scene import _case
    assert len(jax.devices()) == 2
    curves, scene, rays = _case(np.float64)
    rays = rays[:100]  # chunks of 32: two rounds over two devices, the last chunk overlapping
    # the same chunks of rays on one device and on two: each device runs the one-device
    # program on its chunks, so every field is bit-identical (NaN where NaN)
    def same(a, b):
        for f in ("hit", "curve", "result", "iterations", "endpoint", "piece", "phantom_steps",
                  "s", "t", "point", "normal"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    one = pj.trace(scene, rays, "cylinders", devices=1, chunk_size=32)
    two = pj.trace(scene, rays, "cylinders", devices=2, chunk_size=32)
    same(one, two)
    sh = jax.sharding.NamedSharding(jax.sharding.Mesh(np.array(jax.devices()), ("r",)),
                                    jax.sharding.PartitionSpec("r"))
    rs = jax.device_put(rays, sh)
    three = pj.trace(scene, rs, "cylinders", chunk_size=32)
    same(one, three)
    assert 15 < int(one.hit.sum()) < 90
    print("OK", int(one.hit.sum()))
    """
)


def test_sharded_equals_one_device():
    env = dict(os.environ)  # XLA_FLAGS included: the subprocess compiles as this process does
    r = subprocess.run(
        [sys.executable, "-c", _SHARDED, os.path.dirname(__file__)],
        capture_output=True, text=True, env=env, timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.startswith("OK")


def test_trace_chunks_from_memory_limit(monkeypatch):
    """A memory_limit that fits a quarter of the rays per chunk: the trace runs in chunks (a
    host loop, progress after each) and equals the one-batch trace; a limit below one ray
    per chunk raises MemoryError with the numbers, before anything runs."""
    from phantom_jax import _memory

    monkeypatch.delenv(_memory.ENV_VAR, raising=False)
    curves, scene, rays = _case(np.float64)
    whole = pj.trace(scene, rays, "cylinders")  # the shape of test_trace_under_jit_and_batch_shape
    fixed, per_ray = _memory.trace_constants("cylinders", np.float64)
    out = _memory.trace_out_bytes_per_ray(np.float64) * N
    limit = fixed + out + 1.5 * per_ray * (N // 4)  # room for 96 rays: chunks of 64
    assert _memory.plan_trace("cylinders", np.float64, N, memory_limit=limit).chunk == N // 4
    seen = []
    h = pj.trace(scene, rays, "cylinders", memory_limit=limit, progress=lambda d, t: seen.append((d, t)))
    assert seen == [(64 * (k + 1), N) for k in range(4)]
    for f in ("hit", "curve", "result", "s", "t", "point", "normal", "iterations", "endpoint", "piece"):
        np.testing.assert_array_equal(getattr(h, f), getattr(whole, f), err_msg=f)
    with pytest.raises(MemoryError, match=r"pj\.trace of 256 rays .*MiB.*budget .*memory_limit=.*one ray"):
        pj.trace(scene, rays, "cylinders", memory_limit=fixed + out)

"""The optional Warp engine (`phantom_jax._warp.WarpPhantom`) against the pure-JAX phantom.

Warp is an optional extra (`warp-lang`; the `test` extra installs it, so CI runs this
module, and only an environment without it skips it); the pure-JAX phantom is the reference. Every call goes through
`_reference.run` (64-pair batches), so each (method, dtype) compiles one program.

What is checked: on every family, both dtypes, the same hit flags, iteration counts, result
codes and endpoints as `pj.Phantom`, and s, t, normals equal to rounding (the Warp kernel
runs the same operations as `cone_eval` / `Phantom._step`, compiled by a different
compiler); the options that change the iteration (splits, end caps, back faces); bad
input; implicit gradients (finite differences); jit and vmap.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("warp")

import phantom_jax as pj  # noqa: E402
from phantom_jax import families  # noqa: E402
from phantom_jax._warp import WarpPhantom  # noqa: E402

from _reference import N, run  # noqa: E402

# |ds| |d| / r and |dt| bounds, where both hit: a few ulps of the pair's size (the
# measured worst on these families is ~2e-6 (float32) and ~1e-14 (float64) relative)
BOUND = {np.float32: 2e-3, np.float64: 1e-9}


def _family_batches(dtype):
    for name in families.FAMILIES:
        rays, curves = families.make_family(name, N, seed=3, dtype=dtype)
        yield name, rays, curves


def _compare(hj, hw, rays, curves, dtype, name):
    np.testing.assert_array_equal(hw.hit, hj.hit, err_msg=name)
    np.testing.assert_array_equal(hw.result, hj.result, err_msg=name)
    both = hj.hit
    assert both.any() or name == "near_miss" or not hj.hit.any()
    r = np.asarray(curves.radii).max(-1)
    dlen = np.linalg.norm(np.asarray(rays.directions), axis=-1)
    ds = np.abs(hw.s[both] - hj.s[both]) * dlen[both] / r[both]
    assert ds.max(initial=0) < BOUND[dtype], (name, ds.max(initial=0))
    assert np.abs(hw.t - hj.t)[both].max(initial=0) < BOUND[dtype], name
    cos = np.sum(hw.normal * hj.normal, -1)[both]
    assert cos.min(initial=1) > 1 - BOUND[dtype], name
    assert np.all(np.isfinite(hw.s[~both]) == False)  # noqa: E712 (misses: s = +inf)
    for f in ("point", "normal", "t"):
        assert np.all(np.isfinite(getattr(hw, f))), (name, f)
    # the same iteration: the counts agree except where rounding moved one step
    assert np.mean(hw.iterations == hj.iterations) >= 0.95, name
    np.testing.assert_array_equal(hw.endpoint[both], hj.endpoint[both], err_msg=name)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_agrees_with_phantom_on_families(dtype):
    hits = 0
    for name, rays, curves in _family_batches(dtype):
        hj = run(rays, curves, pj.Phantom())
        hw = run(rays, curves, WarpPhantom())
        _compare(hj, hw, rays, curves, dtype, name)
        hits += int(hj.hit.sum())
    assert hits > N  # the comparison saw hits, not only misses


def test_options_agree_float64():
    """splits, end caps and cull_backfaces=False change the iteration and the finish; one
    setting covers them (one compile per method)."""
    opts = dict(splits=8, endcaps=True, cull_backfaces=False)
    for name, rays, curves in _family_batches(np.float64):
        hj = run(rays, curves, pj.Phantom(**opts))
        hw = run(rays, curves, WarpPhantom(**opts))
        _compare(hj, hw, rays, curves, np.float64, name)
        np.testing.assert_array_equal(hw.piece[hj.hit], hj.piece[hj.hit])


def test_bad_input_float64():
    rays, curves = families.make_family("hits", N, seed=5, dtype=np.float64)
    o, d = np.array(rays.origins), np.array(rays.directions)
    p, r = np.array(curves.points), np.array(curves.radii)
    o[0, 0] = np.nan
    d[1] = 0
    r[2, 1] = -0.1
    p[3] = p[3, 0]
    p[4, 2, 1] = np.inf
    tmin = np.zeros(N)
    tmin[5] = 2.0
    tmax = np.full(N, np.inf)
    tmax[5] = 1.0
    bad = pj.Rays(o, d, tmin, tmax), pj.Curves(p, r)
    hw = run(*bad, WarpPhantom())
    hj = run(*bad, pj.Phantom())
    assert not hw.hit[:6].any()
    np.testing.assert_array_equal(hw.result, hj.result)
    assert (hw.result[:6] != 0).all() and (hw.result[6:] == 0).all()
    np.testing.assert_array_equal(hw.hit, hj.hit)
    for f in ("s", "t", "point", "normal"):
        assert not np.isnan(getattr(hw, f)).any(), f


def test_gradients_finite_differences_float64():
    """Implicit gradients (attached by `pj.intersect` at the root, as pj.Phantom's) against central
    differences of the Warp engine's own s, per pair (the pairs are independent, so one
    perturbed batch gives every pair's difference quotient); no second compile of pj.Phantom."""
    rays, curves = families.make_family("hits", N, seed=7, dtype=np.float64)
    m = WarpPhantom()
    p0 = np.asarray(curves.points)

    def loss(points):
        h = pj.intersect(rays, pj.Curves(points, curves.radii), m)
        return jnp.sum(jnp.where(h.hit, h.s, 0.0))

    g = np.asarray(jax.grad(loss)(jnp.asarray(p0)))
    base = run(rays, curves, m)
    # phantom's s is its converged iterate (|dt| < tol), not the exact root, so its own
    # difference quotient differs from the implicit derivative at that root by up to ~1e-4
    # (1 + |FD|) here (measured; pj.Phantom gives the same numbers): bound 1e-3
    eps = 1e-5
    checked = 0
    for k, j in ((0, 0), (1, 1), (2, 2), (3, 0)):
        e = np.zeros_like(p0)
        e[:, k, j] = eps
        hp = run(rays, pj.Curves(p0 + e, curves.radii), m)
        hm = run(rays, pj.Curves(p0 - e, curves.radii), m)
        ok = base.hit & hp.hit & hm.hit
        fd = (hp.s[ok] - hm.s[ok]) / (2 * eps)
        err = np.abs(g[ok, k, j] - fd) / (1 + np.abs(fd))
        assert err.max() <= 1e-3, (k, j, err.max())
        checked += int(ok.sum())
    assert checked > N
    assert np.abs(g).max() > 0


def test_jit_and_vmap_float64():
    rays, curves = families.make_family("general", N, seed=9, dtype=np.float64)
    m = WarpPhantom()
    ref = run(rays, curves, m)
    hj = jax.jit(lambda r, c: pj.intersect(r, c, m))(rays, curves)
    np.testing.assert_array_equal(hj.hit, ref.hit)
    np.testing.assert_array_equal(hj.s, ref.s)
    two = lambda x: jnp.stack([x, x])
    rv = pj.Rays(two(rays.origins), two(rays.directions))
    cv = pj.Curves(two(curves.points), two(curves.radii))
    hv = jax.vmap(lambda r, c: pj.intersect(r, c, m))(rv, cv)
    for k in range(2):
        np.testing.assert_array_equal(hv.hit[k], ref.hit)
        np.testing.assert_array_equal(hv.s[k], ref.s)


def test_threads_same_answer_float32():
    rays, curves = families.make_family("general", N, seed=4, dtype=np.float32)
    a, b = run(rays, curves, WarpPhantom()), run(rays, curves, WarpPhantom(threads=2))
    for f in ("hit", "s", "t", "normal", "iterations", "result"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="certified"):
        WarpPhantom(certified=True)
    for bad in (0, True, 1.5):
        with pytest.raises(ValueError, match="threads"):
            WarpPhantom(threads=bad)


def test_warp_trace_equals_brute_force_float32():
    """`_warp.trace` (Warp traversal + phantom per ray) against the minimum over every pair
    of the same engine, on a small curly-hair scene: secondary rays from inside the model's
    box, some with a negative tmin or a finite tmax, and bad rays."""
    from phantom_jax import _warp

    curves = pj.models.curly_hair(n_segments=256, seed=1).to_curves()
    flat = np.asarray(curves.points).reshape(-1, 3)
    rng = np.random.default_rng(2)
    lo, hi = flat.min(0), flat.max(0)
    n = 2 * N
    o = rng.uniform(lo, hi, (n, 3)).astype(np.float32)
    # half the rays aimed at a control point (so that they hit), half random
    target = flat[rng.integers(0, len(flat), n)]
    d = np.where(np.arange(n)[:, None] < N, target - o, rng.normal(size=(n, 3))).astype(np.float32)
    tmin = np.where(np.arange(n) % 4 == 1, -0.5, 0.0).astype(np.float32)
    tmax = np.where(np.arange(n) % 4 == 2, 0.7, np.inf).astype(np.float32)
    o[3, 1] = np.nan
    d[5] = 0
    tmin[7], tmax[7] = 1.0, 0.5
    rays = pj.Rays(o, d, tmin, tmax)
    ws = _warp.WarpScene(pj.Scene(curves))
    h = jax.device_get(jax.jit(lambda r: _warp.trace(ws, r))(rays))
    # the rays in three Warp launches (threads=3): the same answer
    h2 = jax.device_get(jax.jit(lambda r: _warp.trace(ws, r, threads=3))(rays))
    for a, b in zip(jax.tree_util.tree_leaves(h), jax.tree_util.tree_leaves(h2)):
        np.testing.assert_array_equal(a, b)
    ref = jax.device_get(pj.trace_brute_force(curves, rays, WarpPhantom()))
    hit = ref.hit
    assert hit.sum() >= N // 2
    np.testing.assert_array_equal(h.hit, hit)
    np.testing.assert_array_equal(h.curve, ref.curve)
    np.testing.assert_allclose(h.s[hit], ref.s[hit], rtol=1e-5)
    np.testing.assert_allclose(h.t[hit], ref.t[hit], atol=1e-4)
    np.testing.assert_array_equal(h.result[~hit], ref.result[~hit])  # the rays' own codes
    assert (h.result[[3, 5, 7]] == [pj.RESULTS.nonfinite_input, pj.RESULTS.zero_direction,
                                    pj.RESULTS.invalid_interval]).all()
    assert (h.result[~np.isin(np.arange(n), [3, 5, 7])] == 0).all()
    assert np.isinf(h.s[~hit]).all() and (h.curve[~hit] == -1).all()
    for f in ("t", "point", "normal"):
        assert np.isfinite(getattr(h, f)).all(), f


def test_eager_warp_trace_blocks_and_hits_only_finish_float32(monkeypatch):
    """The eager Warp trace launches the kernel on blocks of `_BLOCK` rays from the worker
    threads and runs `make_hit` on the hits only, gathered and padded with misses to a
    bucket (`_hits_finish`): the same bits as one jitted trace, with a bucket smaller than
    the rays when few of them hit."""
    from phantom_jax import _warp

    curves = pj.models.curly_hair(n_segments=256, seed=4).to_curves()
    scene = pj.Scene(curves)
    flat = np.asarray(curves.points).reshape(-1, 3)
    rng = np.random.default_rng(6)
    n = 8192
    o = rng.uniform(flat.min(0), flat.max(0), (n, 3)).astype(np.float32)
    d = rng.normal(size=(n, 3)).astype(np.float32)  # random directions: few hits
    d[::10] = flat[rng.integers(0, len(flat), len(o[::10]))] - o[::10]  # a tenth at the hair
    d[7] = 0  # a zero direction: its result code, no hit
    o[9, 0] = np.nan
    rays = pj.Rays(o, d)
    m = WarpPhantom()
    ws = _warp.scene_for(scene)
    sizes = []
    real = _warp._assemble
    monkeypatch.setattr(_warp, "_assemble", lambda part, put, code: sizes.append(len(put))
                        or real(part, put, code))
    monkeypatch.setattr(_warp, "_BLOCK", 1000)  # 9 launches, shared by the threads
    eager = jax.device_get(_warp.trace_chunked(ws, rays, m))
    direct = jax.device_get(jax.jit(lambda r: _warp.trace(ws, r, m))(rays))
    hits = int(eager.hit.sum())
    assert 0 < hits < n // 4
    assert sizes and hits < sizes[0] < n  # the bucket path: every hit and a padding miss
    for a, b in zip(jax.tree_util.tree_leaves(eager), jax.tree_util.tree_leaves(direct)):
        np.testing.assert_array_equal(a, b)
    assert eager.result[7] != 0 and eager.result[9] != 0 and not eager.hit[[7, 9]].any()
    assert (eager.curve[~eager.hit] == -1).all() and np.isinf(eager.s[~eager.hit]).all()


def test_packet_walk_same_bits_as_each_rays_walk_float32():
    """The trace kernel walks `_PACKET` consecutive rays together where they are coherent
    (camera rays: one origin, directions within a degree) and each ray alone otherwise. The
    same rays in image order (packet walks) and shuffled (each ray alone) give the same bits
    in every Hit field, and the curves of the minimum over every pair; a bad ray inside a
    packet and a last, partial packet take the per-ray walk."""
    from phantom_jax import _warp

    hair = pj.models.curly_hair(n_segments=256, seed=7).to_curves()
    curves = pj.Curves(hair.points, 8 * hair.radii)  # thick: more of the image hits
    scene = pj.Scene(curves)
    flat = np.asarray(curves.points).reshape(-1, 3)
    lo, hi = flat.min(0), flat.max(0)
    centre, size = (lo + hi) / 2, np.linalg.norm(hi - lo)
    side = 64  # a narrow camera 10 model sizes away: ~0.1 degree a pixel
    u = (np.arange(side) + 0.5) / side - 0.5
    gx, gy = np.meshgrid(u * size, u * size)
    eye = centre + np.array([0, 0, 10 * size])
    d = np.stack([gx.ravel(), gy.ravel(), np.full(side * side, -10 * size)], 1) + centre - eye
    d = np.concatenate([d, d[:3]]).astype(np.float32)  # n = 8 k + 3: a partial last packet
    n = len(d)
    o = np.broadcast_to(eye, (n, 3)).astype(np.float32).copy()
    d[100] = 0  # a zero direction: its packet walks ray by ray
    rays = pj.Rays(o, d)
    perm = np.random.default_rng(8).permutation(n)
    shuffled = pj.Rays(o[perm], d[perm])
    ws, m = _warp.scene_for(scene), WarpPhantom()
    a = jax.device_get(_warp.trace_chunked(ws, rays, m))
    b = jax.device_get(_warp.trace_chunked(ws, shuffled, m))
    assert a.hit.sum() >= 200
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x[perm], y)
    assert a.result[100] == pj.RESULTS.zero_direction and not a.hit[100]
    ref = jax.device_get(pj.trace_brute_force(curves, rays, m))
    np.testing.assert_array_equal(a.hit, ref.hit)
    np.testing.assert_array_equal(a.curve, ref.curve)

    # the walks taken: the kernel's node-visit counts (a packet's shared among its rays)
    wp = _warp._wp()

    def visits(r):
        rr, fp, ip, _ = _warp._prepare_jit(ws, r, m)
        x = wp.zeros((n, _warp._NIN), dtype=wp.float32, device="cpu")
        outs = [x, wp.zeros((n, 2), dtype=wp.float32, device="cpu"),
                wp.zeros((n, 4), dtype=wp.int32, device="cpu")]
        ins = [*ws.host_inputs(), *(wp.array(np.asarray(v), device="cpu") for v in (rr, fp, ip))]
        wp.launch(_warp._trace_kernel("float32").kernel, dim=-(-n // _warp._PACKET),
                  inputs=ins, outputs=outs, device="cpu")
        return x.numpy()[:, 0]

    P = _warp._PACKET
    packed = visits(rays)
    alone = visits(shuffled)[np.argsort(perm)]  # ray by ray (8 random pixels: incoherent)
    assert packed.sum() < 0.5 * alone.sum()  # packet walks: fewer visits than each ray's
    per_packet = packed[: n // P * P].reshape(-1, P)
    shared = (per_packet == per_packet[:, :1]).all(1)  # one share for the whole packet
    assert shared.mean() > 0.9
    bad = slice(100 // P * P, 100 // P * P + P)  # the bad ray's packet: each ray alone
    np.testing.assert_array_equal(packed[bad], alone[bad])
    assert packed[100] == 0  # no walk
    np.testing.assert_array_equal(packed[-3:], alone[-3:])  # the last, partial packet


def test_pj_trace_with_warp_method_uses_the_warp_trace_float32():
    """`pj.trace(scene, rays, method=WarpPhantom())` is the Warp trace (cached per scene);
    eagerly in chunks (each the jitted trace, or `wp.launch`: `_EAGER_LAUNCH`) it gives the
    same bits as one jitted call; its hits and curves equal
    `pj.trace` with the JAX traversal (`return_stats=True` keeps the JAX traversal)."""
    from phantom_jax import _warp

    curves = pj.models.curly_hair(n_segments=256, seed=4).to_curves()
    scene = pj.Scene(curves)
    flat = np.asarray(curves.points).reshape(-1, 3)
    rng = np.random.default_rng(5)
    n = 2 * N
    o = rng.uniform(flat.min(0), flat.max(0), (n, 3)).astype(np.float32)
    d = (flat[rng.integers(0, len(flat), n)] - o).astype(np.float32)
    rays = pj.Rays(o, d)
    m = WarpPhantom()
    h = jax.device_get(pj.trace(scene, rays, method=m))
    assert _warp.scene_for(scene) is _warp.scene_for(scene)  # built once per scene
    builds, real = [], _warp.WarpScene  # and pj.trace finds it (2026-12-24: a copied Scene
    _warp.WarpScene = lambda sc: builds.append(sc) or real(sc)  # rebuilt it on every call)
    try:
        pj.trace(scene, rays, method=m)
    finally:
        _warp.WarpScene = real
    assert not builds
    direct = jax.device_get(jax.jit(lambda r: _warp.trace(_warp.scene_for(scene), r, m))(rays))
    seen = []
    chunked = jax.device_get(pj.trace(scene, rays, method=m, chunk_size=48,
                                      progress=lambda done, total: seen.append(done)))
    assert seen == [48, 96, n]
    # again, the chunk program now compiled: every chunk starts in the thread pool at once
    again = jax.device_get(pj.trace(scene, rays, method=m, chunk_size=48))
    # the other eager chunk kind (_EAGER_LAUNCH flipped: the jitted trace or wp.launch)
    default = _warp._EAGER_LAUNCH
    _warp._EAGER_LAUNCH = not default
    try:
        ffi = jax.device_get(pj.trace(scene, rays, method=m, chunk_size=48))
    finally:
        _warp._EAGER_LAUNCH = default
    # rays that are not on the host (a GPU's) take the jitted trace, never the host launch
    launch, host = _warp._launch, _warp.on_host
    _warp._launch = lambda *a: pytest.fail("the host launch ran for rays off the host")
    _warp.on_host = lambda r: False
    try:
        off_host = jax.device_get(pj.trace(scene, rays, method=m, chunk_size=48))
    finally:
        _warp._launch, _warp.on_host = launch, host
    for a, b, c, e, f, g in zip(*(jax.tree_util.tree_leaves(x)
                                  for x in (h, direct, chunked, again, ffi, off_host))):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
        np.testing.assert_array_equal(a, e)
        np.testing.assert_array_equal(a, f)
        np.testing.assert_array_equal(a, g)
    ref, _ = jax.device_get(pj.trace(scene, rays, method=m, return_stats=True))
    assert h.hit.sum() >= N // 2
    np.testing.assert_array_equal(h.hit, ref.hit)
    np.testing.assert_array_equal(h.curve, ref.curve)
    np.testing.assert_allclose(h.s[h.hit], ref.s[h.hit], rtol=1e-5)

    # the derivative is attached at each ray's curve (_scene, "Derivatives"): under an eager
    # jax.grad the trace is the Warp trace, and its gradient that of the JAX traversal
    def grad_s(**kw):
        def loss(o):
            out = pj.trace(scene, pj.Rays(o, rays.directions), method=m, **kw)
            hh = out[0] if kw else out
            return jnp.sum(jnp.where(hh.hit, hh.s, 0))
        return np.asarray(jax.grad(loss)(rays.origins))  # row i: d s_i / d o_i

    gw, gj = grad_s(), grad_s(return_stats=True)
    norm = np.linalg.norm(gj, axis=1)
    np.testing.assert_array_equal(gw[~h.hit], 0)
    # Grazing hits amplify the two kernels' float32 differences in t (each stops within its
    # tolerance) by their conditioning: measured 2 of 124 hits with |ds/do| of 196 and 422,
    # the other 122 below 4 and equal to 8.4e-5 of their size
    calm = h.hit & (norm < 20)
    assert calm.sum() >= 0.9 * h.hit.sum()
    np.testing.assert_array_less(np.abs(gw - gj).max(1)[calm], 1e-3 * norm[calm])


def test_render_with_warp_method_uses_the_warp_trace_float32(monkeypatch):
    """`pj.render_layers(scene, camera, method=WarpPhantom())` hands its primary and AO traces
    to the Warp trace (built before the jitted stages): its hits, curves and depths are those
    of `pj.trace` on the camera's rays, and its AO a fraction in [0, 1] (1 on a miss). The
    eager AO traces the hit pixels' rays only (`_render._occluded_live`, here with buckets
    from 256 rays): the same AO as the jitted stage, which traces them all."""
    from phantom_jax import _render, _warp

    monkeypatch.setattr(_render, "_MIN_LIVE", 256)
    sizes = []
    real = _render._trace
    monkeypatch.setattr(_render, "_trace", lambda sc, r, *a: sizes.append(r.shape[0])
                        or real(sc, r, *a))

    curves = pj.models.curly_hair(n_segments=512, seed=6, radius=0.03,
                                  segments_per_strand=8).to_curves()
    scene = pj.Scene(curves)
    flat = np.asarray(curves.points).reshape(-1, 3)
    lo, hi = flat.min(0), flat.max(0)
    c = (lo + hi) / 2
    cam = pj.Camera(eye=c + [0, 0, 1.2 * np.linalg.norm(hi - lo)], target=c, up=[0, 1, 0],
                    fov_degrees=30.0, width=24, height=24)
    m = WarpPhantom()
    assert _render._warp_scene(scene, m) is _warp.scene_for(scene)
    assert _render._warp_scene(scene, WarpPhantom(splits=2)) is None  # JAX traversal then
    L = jax.device_get(pj.render_layers(scene, cam, method=m, differentiable=False))
    ref = jax.device_get(pj.trace(scene, cam.rays(jnp.float32), method=m))
    assert 0.1 < L.hit.mean() < 0.9
    np.testing.assert_array_equal(L.hit, ref.hit)
    np.testing.assert_array_equal(L.curve, ref.curve)
    np.testing.assert_allclose(L.depth[L.hit], ref.s[ref.hit], rtol=1e-6)
    assert ((L.ao >= 0) & (L.ao <= 1)).all() and (L.ao[~L.hit] == 1).all()
    assert (L.ao[L.hit] < 1).any()  # strands occlude each other somewhere
    assert sizes[1] < 4 * L.hit.size  # the AO trace: the live rays' bucket, not all rays
    # the render traced eagerly, between its jitted stages (`_warp.trace_chunked`, its
    # launches in threads); the jitted AO stage with the Warp trace inside (its FFI call) gives the same AO
    rays = cam.rays(jnp.float32, flat=True)
    wscene = _render._warp_scene(scene, m)
    assert _render._warp_eager(rays, wscene)
    h = pj.trace(scene, rays, method=m)
    ao = _render._occlusion(scene, m, rays.origins, rays.directions, h.hit, h.s, h.t, h.normal,
                            h.curve, jnp.arange(rays.shape[0], dtype=jnp.uint32),
                            jax.random.key(0), 4, jnp.float32(0.1) * _render._bbox_diagonal(curves),
                            wscene)
    np.testing.assert_array_equal(np.asarray(ao).reshape(L.ao.shape), L.ao)
    # inside jax.jit the scene is traced (no wp.Bvh can be built from it): the JAX traversal
    # with the Warp pair kernel, the same hits and curves
    Lj = jax.device_get(jax.jit(lambda sc: pj.render_layers(
        sc, cam, method=m, ao_samples=0, differentiable=False))(scene))
    np.testing.assert_array_equal(Lj.hit, L.hit)
    np.testing.assert_array_equal(Lj.curve, L.curve)


def _wide_leaves(box, child):
    """Every leaf code below each wide node of `_bvh.collapse4`'s tree, with its box."""
    from phantom_jax import _bvh

    out, stack = [], [(0, None)]
    while stack:
        k, parent = stack.pop()
        for j in range(4):
            c = int(child[k, j])
            if c == _bvh.EMPTY:
                continue
            b = box[k, :, j]
            if parent is not None:  # inside the box its parent gave this subtree
                assert (b[:3] >= parent[:3]).all() and (b[3:] <= parent[3:]).all()
            if c >= 0:
                stack.append((c, b))
            else:
                out.append((c, b))
    return out


def test_warp_trace_bvh_build():
    """`_bvh.sah_binary` + `collapse4` (the Warp trace's tree; numpy only, no compile):
    every finite box in exactly one leaf, non-finite ones dropped, each leaf's box the exact
    float32 min / max of its boxes, children inside their parent's box, the depth bound
    that the kernel's stack relies on (also where all boxes coincide, the median fallback),
    with and without the Morton-split top, and the empty and one-box scenes."""
    from phantom_jax import _bvh, _warp

    rng = np.random.default_rng(0)
    for n, big in ((0, False), (1, False), (2, False), (9, False), (1000, False), (1000, True)):
        lo = rng.normal(size=(n, 3)).astype(np.float32)
        hi = lo + rng.uniform(0, 0.3, (n, 3)).astype(np.float32)
        if n == 1000:
            lo[:300], hi[:300] = lo[0], hi[0]  # 300 identical boxes
            lo[5, 1] = np.nan
            hi[6, 2] = np.inf
        # the SAH sweep alone, and with the Morton split above 16 boxes
        bvh = _bvh.sah_binary(lo, hi, morton_above=16 if n == 1000 and big else n)
        keep = np.all(np.isfinite(lo) & np.isfinite(hi), axis=1)
        assert sorted(bvh.prim.tolist()) == np.nonzero(keep)[0].tolist()
        np.testing.assert_array_equal(bvh.prim_box, np.concatenate([lo, hi], 1)[bvh.prim])
        assert bvh.depth <= 40 + np.log2(max(n, 1)) + 1
        box, child, depth = _bvh.collapse4(bvh)
        assert 3 * depth + 1 <= _warp._STACK
        seen = []
        for c, b in _wide_leaves(box, child):
            first, count = (-1 - c) >> 3, ((-1 - c) & 7) + 1
            assert count == 1  # leaf_size 1, the Warp trace's
            pb = bvh.prim_box[first:first + count]
            np.testing.assert_array_equal(b, np.concatenate([pb[:, :3].min(0), pb[:, 3:].max(0)]))
            seen += list(range(first, first + count))
        assert sorted(seen) == list(range(len(bvh.prim)))

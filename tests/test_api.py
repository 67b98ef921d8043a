"""The public API of CONTRACT.md: shapes, broadcasting, dtypes, bad input, jit and vmap.

Every multi-pair intersection goes through 64 pairs (`_reference.run`, or a broadcast that
flattens to 64 pairs), the shape `pj.intersect` is compiled for once per method and dtype
for every test module; the single-pair tests share the one-pair program.
"""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _reference import N, down_rays, run, straight

import phantom_jax as pj

METHODS = pj.available_methods()  # the registry is the one list of methods


# --- shapes and broadcasting ------------------------------------------------------------


def test_paired_and_all_pairs_shapes():
    xs = np.linspace(-0.5, 0.5, 8)
    rays = down_rays(xs)
    curves = pj.Curves(straight().points + np.arange(8)[:, None, None] * [0, 0, 0.01],
                       np.broadcast_to(straight().radii, (8, 4)))
    # (8, 1) rays x (8,) curves: all (8, 8) pairs, 64 once flattened
    r2 = pj.Rays(rays.origins[:, None, :], rays.directions[:, None, :])
    h = pj.intersect(r2, curves)
    assert h.shape == (8, 8)
    assert h.point.shape == (8, 8, 3)
    hp = pj.intersect_pairwise(rays, curves)
    assert hp.shape == (8, 8)
    np.testing.assert_array_equal(np.asarray(h.s), np.asarray(hp.s))
    assert bool(jnp.all(h.hit))
    # curve j is 0.01 j higher: s = 5 - 0.1 - 0.01 j for every ray (the straight-tube top line)
    np.testing.assert_allclose(np.asarray(h.s), np.broadcast_to(4.9 - 0.01 * np.arange(8), (8, 8)),
                               atol=1e-6)
    # paired (64,): the same as the flattened grid
    hf = run(pj.Rays(np.repeat(rays.origins, 8, 0), np.repeat(rays.directions, 8, 0)),
             pj.Curves(np.tile(curves.points, (8, 1, 1)), np.tile(curves.radii, (8, 1))))
    np.testing.assert_array_equal(hf.s, np.asarray(h.s).ravel())


def test_single_pair_scalar_shapes():
    h = pj.intersect(pj.Rays([0.0, 0, 5], [0.0, 0, -1]), straight())
    assert h.shape == ()
    assert h.point.shape == (3,)
    assert bool(h.hit)


def test_empty_batch():
    rays = pj.Rays(np.zeros((0, 3)), np.ones((0, 3)))
    h = pj.intersect(rays, straight())
    assert h.shape == (0,)
    assert h.point.shape == (0, 3)


@pytest.mark.parametrize(
    "make, name",
    [
        (lambda: pj.Curves(np.zeros((4, 2)), np.ones(4)), "points"),
        (lambda: pj.Curves(np.zeros((3, 3)), np.ones(4)), "points"),
        (lambda: pj.Curves(np.zeros((4, 3)), np.ones(3)), "radii"),
        (lambda: pj.Curves(np.zeros((2, 4, 3)), np.ones((3, 4))), "radii"),
        (lambda: pj.Rays(np.zeros(2), np.ones(3)), "origins"),
        (lambda: pj.Rays(np.zeros(3), np.ones((2, 2))), "directions"),
        (lambda: pj.Rays(np.zeros((2, 3)), np.ones((3, 3))), "origins"),
        (lambda: pj.Curves(np.zeros((4, 3), np.float32), np.ones(4, np.float64)), "dtype"),
        (lambda: pj.Rays(np.zeros(3, np.float32), np.ones(3, np.float64)), "dtype"),
    ],
)
def test_wrong_shapes_raise_valueerror_naming_argument(make, name):
    with pytest.raises(ValueError, match=name):
        make()


def test_batch_shapes_that_do_not_broadcast():
    with pytest.raises(ValueError, match="broadcast"):
        pj.intersect(down_rays([0.0, 0.1, 0.2]), straight(n=2))


def test_mixed_dtypes_between_rays_and_curves():
    with pytest.raises(ValueError, match="dtype"):
        pj.intersect(down_rays([0.0], np.float32), straight(np.float64))


def test_not_rays_or_curves():
    with pytest.raises(ValueError, match="rays"):
        pj.intersect("rays", straight())
    with pytest.raises(ValueError, match="curves"):
        pj.intersect(down_rays([0.0]), np.zeros((4, 3)))


# --- methods and options --------------------------------------------------------------------


def test_method_names_and_objects_and_options():
    assert {"phantom", "exact"} <= set(METHODS)
    assert all(isinstance(m, str) for m in METHODS) and METHODS == sorted(METHODS)
    rays, curves = down_rays([0.2]), straight()
    a = run(rays, curves, "phantom", splits=8)
    b = run(rays, curves, pj.Phantom(splits=8))
    np.testing.assert_array_equal(a.s, b.s)
    assert a.hit.all()
    with pytest.raises(ValueError, match="unknown method"):
        pj.intersect(rays, curves, method="nope")
    with pytest.raises(ValueError, match="splits"):
        pj.intersect(rays, curves, method="phantom", splits=0)
    with pytest.raises(ValueError, match="options"):
        pj.intersect(rays, curves, method="phantom", no_such_option=1)


# --- dtypes ------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("method", METHODS)
def test_dtype_is_preserved(dtype, method):
    h = run(down_rays([0.0, 0.3], dtype), straight(dtype, n=2), method)
    assert h.s.dtype == dtype
    assert h.point.dtype == dtype and h.normal.dtype == dtype and h.t.dtype == dtype
    assert h.iterations.dtype == jnp.int32 and h.result.dtype == jnp.int32
    assert h.hit.all()


# --- bad input: result codes, hit=False, no NaN, good pairs unaffected ------------------------


def _bad_batch(dtype):
    """Nine pairs: good ones at 0 and 8, bad ones in between, one defect each."""
    n = 9
    o = np.tile(np.array([0.2, 0, 5], dtype), (n, 1))
    d = np.tile(np.array([0, 0, -1], dtype), (n, 1))
    p = np.tile(straight(dtype).points, (n, 1, 1)).astype(dtype)
    r = np.full((n, 4), 0.1, dtype)
    tmin = np.zeros(n, dtype)
    tmax = np.full(n, np.inf, dtype)
    o[1, 0] = np.nan
    d[2, 2] = np.inf
    p[3, 2, 1] = np.nan
    r[4, 1] = np.inf
    d[5] = 0
    p[6] = p[6, 0]  # all control points equal
    r[7, 2] = -0.05
    expected = [
        pj.RESULTS.successful,
        pj.RESULTS.nonfinite_input,
        pj.RESULTS.nonfinite_input,
        pj.RESULTS.nonfinite_input,
        pj.RESULTS.nonfinite_input,
        pj.RESULTS.zero_direction,
        pj.RESULTS.degenerate_curve,
        pj.RESULTS.negative_radius,
        pj.RESULTS.successful,
    ]
    return pj.Rays(o, d, tmin, tmax), pj.Curves(p, r), np.array(expected)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("method", METHODS)
def test_bad_input_gives_result_code_and_no_nan(dtype, method):
    rays, curves, expected = _bad_batch(dtype)
    h = run(rays, curves, method)
    np.testing.assert_array_equal(h.result, expected)
    hit = h.hit
    assert hit[0] and hit[-1]
    assert not hit[1:-1].any()
    for f in (h.t, h.point, h.normal):
        assert np.isfinite(np.asarray(f)).all()
    s = np.asarray(h.s)
    assert np.isinf(s[1:-1]).all() and np.isfinite(s[[0, -1]]).all()
    # bad lanes stop at once: no more work than a clean miss
    assert np.asarray(h.iterations)[1:-1].max() <= max(1, np.asarray(h.iterations)[[0, -1]].max())


@pytest.mark.parametrize("method", METHODS)
def test_inverted_interval_is_flagged(method):
    rays = pj.Rays(np.array([[0.2, 0, 5.0]] * 2), np.array([[0, 0, -1.0]] * 2), [0.0, 6.0], [np.inf, 1.0])
    h = run(rays, straight(n=2), method)
    np.testing.assert_array_equal(h.result, [0, pj.RESULTS.invalid_interval])
    np.testing.assert_array_equal(h.hit, [True, False])


def test_ray_interval_is_respected():
    # the hit of down_rays(0) is at s = 4.9: outside (0, 4), inside (4, 6)
    o, d = np.array([0.0, 0, 5]), np.array([0.0, 0, -1])
    assert not bool(pj.intersect(pj.Rays(o, d, 0.0, 4.0), straight()).hit)
    assert bool(pj.intersect(pj.Rays(o, d, 4.0, 6.0), straight()).hit)
    assert not bool(pj.intersect(pj.Rays(o, d, 4.95, 6.0), straight()).hit)


# --- jit and vmap ------------------------------------------------------------------------------


def test_jit_vmap_equals_loop():
    """The batched call equals a Python loop of single-pair calls (every 4th pair)."""
    rays, curves = pj.families.make_family("general", N, seed=3)
    batched = run(rays, curves)
    assert 0 < batched.hit.sum() < N
    for i in range(0, N, 4):
        h = pj.intersect(rays[i], curves[i])
        assert bool(h.hit) == bool(batched.hit[i])
        np.testing.assert_allclose(float(h.s), batched.s[i], rtol=1e-12)
        np.testing.assert_allclose(np.asarray(h.point), batched.point[i], atol=1e-12)


def test_user_vmap_over_intersect():
    """`jax.jit(jax.vmap(...))` of single-pair calls equals the batched call. (Under a bare
    `jax.vmap` every primitive runs and compiles on its own: ~250 compiles, 90 s.)"""
    rays, curves = pj.families.make_family("general", N, seed=4)
    f = lambda o, d, p, r: pj.intersect(pj.Rays(o, d), pj.Curves(p, r)).s
    vs = jax.jit(jax.vmap(f))(rays.origins, rays.directions, curves.points, curves.radii)
    # the same pairs, the same decisions; s to rounding (XLA may fuse the vmapped program
    # differently from the plain batch)
    np.testing.assert_allclose(np.asarray(vs), run(rays, curves).s, rtol=1e-12)


def test_eager_call_leaves_the_callers_rays_donatable():
    """An eager call hands the caller's host rays to the kernel without a copy (a view of
    their buffer, `_api._host_rows`) and keeps no reference to it afterwards: a later
    program that donates them still takes their buffer (while anything else holds a
    reference to it, JAX silently copies instead)."""
    rays, curves = pj.families.make_family("general", N, seed=5)
    o = jnp.array(rays.origins)  # an array of the caller's own
    h = pj.intersect(pj.Rays(o, rays.directions), curves, "cylinders", chunk_size=N)
    np.testing.assert_array_equal(h.hit, run(rays, curves, "cylinders").hit)
    jax.block_until_ready(jax.jit(lambda a: a + 1, donate_argnums=0)(o))
    assert o.is_deleted()


def test_chunked_equals_unchunked():
    """64 pairs in chunks of 24 (the last chunk padded) equal the unchunked call."""
    rays, curves = pj.families.make_family("general", N, seed=5)
    a = run(rays, curves)
    b = jax.device_get(pj.intersect(rays, curves, chunk_size=24))
    np.testing.assert_array_equal(a.hit, b.hit)
    np.testing.assert_array_equal(a.iterations, b.iterations)
    np.testing.assert_allclose(a.point, b.point, atol=1e-12)
    with pytest.raises(ValueError, match="chunk_size"):
        pj.intersect(rays, curves, chunk_size=0)


_TWO_DEVICES = textwrap.dedent(
    """
    import functools, sys
    import jax
    jax.config.update("jax_num_cpu_devices", 2)
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp, numpy as np, phantom_jax as pj
    assert len(jax.devices()) == 2
    ref = np.load(sys.argv[1])  # the parent's one-device answer (its 64-pair program)
    rays, curves = pj.families.make_family("general", 64, seed=6)
    # 63 pairs: the split pads one; cylinders: the cheapest kernel to compile (the split
    # does not depend on the method)
    two = pj.intersect(rays[:63], curves[:63], "cylinders")  # the default: both devices
    assert two.s.sharding.device_set == {jax.devices()[0]}  # eagerly, back on the first
    for f in ("hit", "result", "iterations", "endpoint", "piece"):
        np.testing.assert_array_equal(ref[f][:63], getattr(two, f), err_msg=f)
    for f in ("s", "t", "point", "normal"):  # the partitioned program: floats to rounding
        np.testing.assert_allclose(ref[f][:63], getattr(two, f), rtol=1e-12, atol=1e-12, err_msg=f)
    # under jit, the odd batch padded inside the split program (each argument along its own
    # batch axis): as one device
    jt = jax.jit(lambda r, c: pj.intersect(r, c, "cylinders"))(rays[:63], curves[:63])
    for f in ("hit", "result", "iterations"):
        np.testing.assert_array_equal(ref[f][:63], getattr(jt, f), err_msg=f)
    np.testing.assert_allclose(ref["point"][:63], jt.point, rtol=1e-12, atol=1e-12)
    # the chunk loop (4 chunks of 16 pairs: each device's rays a view of the caller's array,
    # its answer moved back without a copy), paired and with one curve broadcast to every
    # ray: as one device
    for c in (curves, curves[5]):
        a = pj.intersect(rays, c, "cylinders", chunk_size=16)
        b = pj.intersect(rays, c, "cylinders", chunk_size=16, devices=1)
        assert a.s.sharding.device_set == {jax.devices()[0]}
        for f in ("hit", "result", "iterations"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
        for f in ("s", "t", "point", "normal"):
            np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=1e-12, atol=1e-12, err_msg=f)
    np.testing.assert_array_equal(a.hit, pj.intersect(rays, curves[5], "cylinders", devices=1).hit)
    # eagerly with the origins split over both devices (their chunks gathered, not sliced
    # from a host view of the caller's array): the same answer
    sh = jax.sharding.NamedSharding(jax.sharding.Mesh(np.array(jax.devices()), ("r",)),
                                    jax.sharding.PartitionSpec("r"))
    split_o = pj.Rays(jax.device_put(rays.origins, sh), rays.directions)
    c = pj.intersect(split_o, curves[5], "cylinders", chunk_size=16)
    for f in ("hit", "result", "iterations", "s"):
        np.testing.assert_array_equal(getattr(a, f), getattr(c, f), err_msg=f)

    # under jit and grad, rays and curves laid out over both devices: moving the origin (or
    # the curve) by e d moves the hit by -e (+e) in s, exactly, so per pair the gradient of s
    # dotted with d is -1 (+1 summed over the control points) on a hit, 0 on a miss
    o, p = (jax.device_put(x, sh) for x in (rays.origins, curves.points))

    @jax.jit
    @functools.partial(jax.value_and_grad, argnums=(0, 1), has_aux=True)
    def depth(o, p):
        h = pj.intersect(pj.Rays(o, rays.directions), pj.Curves(p, curves.radii), "phantom")
        return jnp.sum(jnp.where(h.hit, h.s, 0.0)), h.hit

    (_, hit), (g_o, g_p) = depth(o, p)
    hit, d = np.asarray(hit), rays.directions
    assert 5 < hit.sum() < 59
    np.testing.assert_allclose(np.sum(g_o * d, -1), np.where(hit, -1.0, 0.0), atol=1e-12)
    np.testing.assert_allclose(np.einsum("nkj,nj->n", g_p, d), np.where(hit, 1.0, 0.0), atol=1e-12)
    print("OK", int(two.hit.sum()))
    """
)


def test_two_devices_equal_one_device(tmp_path):
    """On two host devices each chunk's pairs are split over both: eagerly, hit flags, result
    codes and iterations equal the one-device answer and floats agree to rounding; under jit
    and grad with the inputs laid out over both devices, the gradients of s obey the exact
    translation identities on every pair. `devices=` is checked."""
    rays, curves = pj.families.make_family("general", N, seed=6)
    one = run(rays, curves, "cylinders")  # this module's 64-pair program
    assert 5 < int(one.hit.sum()) < N - 5
    ref = tmp_path / "one.npz"
    np.savez(ref, **{f: getattr(one, f) for f in ("hit", "result", "iterations", "endpoint",
                                                  "piece", "s", "t", "point", "normal")})
    r = subprocess.run([sys.executable, "-c", _TWO_DEVICES, str(ref)], capture_output=True,
                       text=True, env=dict(os.environ), timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.startswith("OK")
    for bad in (0, len(jax.devices()) + 1, 1.5, True):
        with pytest.raises(ValueError, match="devices"):
            pj.intersect(rays[:2], curves[:2], devices=bad)


# --- compile options ---------------------------------------------------------------------------


def test_compiler_options_per_backend_and_only_at_top_level():
    """`pj.compiler_options` names the CPU option (and none elsewhere); a function wrapped by
    `_xla.jit` runs eagerly with it and, called inside another trace (where JAX refuses
    options on a nested jit), without it, with the same answer."""
    from phantom_jax import _xla

    assert pj.compiler_options("cpu") == {"xla_cpu_prefer_vector_width": 512}
    assert pj.compiler_options("gpu") == {}
    f = _xla.jit(lambda x, k: jnp.sin(x) * k, static_argnums=1)
    x = jnp.linspace(0.0, 1.0, 33)
    eager = f(x, 3)
    nested = jax.jit(lambda x: f(x, 3))(x)  # a ValueError if the options reached this jit
    np.testing.assert_array_equal(np.asarray(eager), np.asarray(nested))
    np.testing.assert_array_equal(np.asarray(jax.vmap(lambda x: f(x, 3))(x)), np.asarray(eager))


@pytest.mark.parametrize("name, dtype", [("phantom", np.float32), ("phantom", np.float64),
                                         ("linearized", np.float32), ("exact", np.float32)])
def test_tuned_kernel_is_bit_identical_to_the_plain_one(name, dtype, monkeypatch):
    """A method with `wide_vectors`: `pj.intersect`'s eager kernel, compiled with
    `pj.compiler_options()`, gives its answers bit for bit as the same kernel compiled
    without them (so the eager answer stays the one under the caller's jit). The tuned
    programs are this module's 64-pair programs; the plain ones are compiled here, so the
    slow-compiling certified (and float64 exact, linearized) are left to
    experiments/bench_compile_options.py (bit-identical on 2^18 pairs, both dtypes).
    CPA and cylinders, whose answers move by an ulp with the option, run the plain kernel."""
    from phantom_jax import _api

    wide = {m for m in METHODS + ["certified"] if _resolve(m).wide_vectors}
    assert wide == {"phantom", "certified", "exact", "linearized"}
    rays, curves = pj.families.make_family("general", N, seed=8, dtype=dtype)
    with jax.enable_x64(dtype == np.float64):
        tuned = pj.intersect(rays, curves, name, chunk_size=N)
        monkeypatch.setattr(_api, "_kernel", _api._kernel.plain)
        plain = pj.intersect(rays, curves, name, chunk_size=N)
    assert 5 < int(tuned.hit.sum()) < N - 5
    for a, b in zip(jax.tree_util.tree_leaves(tuned), jax.tree_util.tree_leaves(plain)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _resolve(name):
    from phantom_jax._base import resolve_method

    return resolve_method(name, {})


# --- curve constructors ------------------------------------------------------------------------


def test_from_linear_radius():
    p = straight().points
    c = pj.Curves.from_linear_radius(p, 0.1, 0.4)
    np.testing.assert_allclose(np.asarray(c.radii), [0.1, 0.2, 0.3, 0.4])


def test_from_bspline_segments_join_c2():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(7, 3))
    c = pj.Curves.from_bspline(pts, np.linspace(0.1, 0.2, 7))
    assert c.shape == (4,)
    p = np.asarray(c.points)
    np.testing.assert_allclose(p[:-1, 3], p[1:, 0], atol=1e-12)  # C0
    np.testing.assert_allclose(p[:-1, 3] - p[:-1, 2], p[1:, 1] - p[1:, 0], atol=1e-12)  # C1
    # uniform B-spline endpoint = (b0 + 4 b1 + b2) / 6
    np.testing.assert_allclose(p[0, 0], (pts[0] + 4 * pts[1] + pts[2]) / 6, atol=1e-12)


def test_from_catmull_rom_interpolates():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(2, 6, 3))  # a batch of two strands
    c = pj.Curves.from_catmull_rom(pts, 0.05)
    assert c.shape == (2, 3)
    p = np.asarray(c.points)
    np.testing.assert_allclose(p[:, :, 0], pts[:, 1:4], atol=1e-12)
    np.testing.assert_allclose(p[:, :, 3], pts[:, 2:5], atol=1e-12)
    np.testing.assert_allclose(np.asarray(c.radii), 0.05)
    with pytest.raises(ValueError, match="n >= 4"):
        pj.Curves.from_catmull_rom(pts[:, :3], 0.05)

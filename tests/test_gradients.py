"""Gradients of hits (CONTRACT.md "Gradients"; issue 4).

Layers (STYLE.md item 10):

- float64 central finite differences on >= 500 random hits per method, for hit.s, hit.t and
  hit.point, along a random direction in each of points / radii / origin / direction. The
  reference is the *true hit*: central differences of the exact method (h = 1e-6), for
  "phantom" too, whose derivative is the implicit one at its (polished) root. Tolerance:
  |AD - FD| <= 1e-6 (1 + |FD|) (measured: <= 2e-7 for both methods).
- analytic identities on a straight tube (head-on: ds/dr = -1/|d|; a translation along the
  ray moves s by delta/|d|; sideways or along the axis: ds = 0; exact's ds/dr = -1 on a
  tilted tube at the double root of a ray in a normal plane);
- misses have exactly zero gradient; no NaN in a batch mixing hits, misses, grazing and
  exactly tangent rays, in float32 and float64 (directional derivatives in float64);
- float32 gradients agree with float64 ones;
- the gradient of a batch loss == (phantom) vmap of per-pair grads == a Python loop of
  per-pair grads;
- the snippet in docs/gradients.md runs and prints what it says;
- the derivative `pj.intersect` attaches outside the kernel (`_api`, "Derivatives") is
  `make_hit`'s on every kind of hit, eager gradients run the forward program (no second
  compile of the kernel, primal values bit for bit the forward's), and a broadcast call's
  gradient sums its pairs'.

Compile time: the gradients run eagerly, so the kernel of each call is the forward
program (the 64-pair exact float64 one is `_reference.run`'s, shared with the finite
differences) and only the small derivative programs are new: per method and dtype one
batch linearization of `N` = 64 pairs (`_program`: forward mode, reverse mode and the
primal from one linearization), the eager single-pair gradient in float64, and for
"phantom" jit(vmap(grad)). Under `jax.jit` the same gradient programs held the kernel a
second time and compiled 2-4x as long as the forward one (exact float32: 28 s of compile in
a suite run, now 11 s for its forward program plus 2 x 3 s for the derivative programs).
"""

from __future__ import annotations

import contextlib
import functools
import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phantom_jax as pj
from _reference import N  # every batch call here is N pairs (padded): one compile per dtype

METHODS = ("exact", "phantom")
N_FD = 600  # pairs drawn; at least 500 must be usable hits
H_FD = 1e-6  # central-difference step (directions are unit per group)
FD_RTOL = 1e-6
GROUPS = ("origins", "directions", "points", "radii")
ROOT = pathlib.Path(__file__).resolve().parent.parent


def _outputs(method, o, d, p, r):
    h = pj.intersect(pj.Rays(o, d), pj.Curves(p, r), method)
    return h.hit, jnp.where(h.hit, h.s, 0.0), h.t, h.point


def _pad(x):
    """`x` (a batch `(n, ...)`, n <= N) padded with copies of pair 0 to `N` pairs."""
    x = np.asarray(x)
    return x[np.concatenate([np.arange(len(x)), np.zeros((-len(x)) % N, int)])]


@functools.cache
def _program(method, tangents: bool = True):
    """The one batch computation per (method, dtype) that the tests share (every call is `N`
    pairs), run eagerly: from ONE linearization of the batch call,

    - the primal (hit, s with misses masked to 0, t, point);
    - the gradients of two batch losses (the transposed linearization, vmapped over two
      cotangents): every differentiable field at once (misses masked), and the raw s
      (+inf on misses; for a batch of independent pairs, its gradient is each pair's ds);
    - with `tangents`, the directional derivatives of (s masked, t, point) along each of
      `vs`'s tangents (the forward-mode half: the float64 finite-difference check uses it).

    Eagerly, the kernel is the forward program of the same 64 pairs (compiled once per
    method and dtype, shared with every other 64-pair call of the worker) and the
    linearization, its transpose and the vmaps compile only the attached derivative
    (`_api._with_derivatives`, 1-3 s per program). The same function under `jax.jit`
    compiled the kernel again inside it: 2026-12-21, the suite's exact float32 program 28 s,
    exact float64 27 s, phantom float32 23 s (module alone, `-n 0`: 98.8 s -> 58.9 s of
    wall). The float32 tests run it without `tangents` (`_run`): the directional
    derivatives are the same linear map as the gradients."""

    def fields(o, d, p, r):
        h = pj.intersect(pj.Rays(o, d), pj.Curves(p, r), method)
        return (h.s, h.t, h.point, h.normal), h.hit

    def f(theta, vs):
        (s, t, x, n), lin, hit = jax.linearize(fields, *theta, has_aux=True)
        pull = jax.linear_transpose(lin, *theta)
        m = hit.astype(s.dtype)
        total = (m, jnp.ones_like(t), jnp.ones_like(x), jnp.broadcast_to(m[:, None], n.shape))
        raw = (jnp.ones_like(s), jnp.zeros_like(t), jnp.zeros_like(x), jnp.zeros_like(n))
        cts = jax.tree_util.tree_map(lambda u, v: jnp.stack([u, v]), total, raw)
        g = jax.vmap(pull)(cts)
        primal = (hit, jnp.where(hit, s, 0.0), t, x)
        if not tangents:
            return primal, tuple(a[0] for a in g), tuple(a[1] for a in g), ()
        ds, dt, dx, _ = jax.vmap(lambda v: lin(*v))(vs)
        along = (jnp.where(hit, ds, 0.0), dt, dx)
        return primal, tuple(a[0] for a in g), tuple(a[1] for a in g), along

    return f


def _run(method, theta, vs=None):
    """`_program(method)` on a batch `(n,)` (n <= N): padded to N, cut back to n. Float32
    batches run the program without directional derivatives (`vs` must be None)."""
    n = len(theta[0])
    theta = tuple(jnp.asarray(_pad(x)) for x in theta)
    forward = theta[0].dtype != np.float32
    assert forward or vs is None, "float32 runs have no directional derivatives"
    if vs is None:  # no directional derivatives wanted: zero tangents (of the one shape)
        vs = tuple(jnp.zeros((len(GROUPS),) + x.shape, x.dtype) for x in theta)
    else:
        vs = tuple(jnp.asarray(np.moveaxis(_pad(np.moveaxis(v, 1, 0)), 0, 1)) for v in vs)
    out = jax.device_get(_program(method, forward)(theta, vs))
    primal, g_total, g_raw, tang = out
    return (tuple(a[:n] for a in primal), tuple(a[:n] for a in g_total),
            tuple(a[:n] for a in g_raw), tuple(a[:, :n] for a in tang))


@functools.cache
def _fd_problem():
    """The pairs, one random unit direction per pair and parameter group, and central
    differences of the exact method's (s, t, point) along each. The shifted pairs run
    eagerly in chunks of `N`: the 64-pair exact program of `_reference.run`."""
    rays, curves = pj.families.make_family("hits", N_FD, seed=7)
    theta = tuple(np.asarray(x) for x in (rays.origins, rays.directions, curves.points, curves.radii))
    rng = np.random.default_rng(3)
    tangents = []
    for g, x in enumerate(theta):
        v = rng.normal(size=x.shape)
        v /= np.linalg.norm(v.reshape(N_FD, -1), axis=1).reshape((N_FD,) + (1,) * (x.ndim - 1))
        tangents.append(tuple(v if i == g else np.zeros_like(y) for i, y in enumerate(theta)))
    # stacked: each leaf (4 groups, N_FD, ...)
    vs = tuple(np.stack(a) for a in zip(*tangents))
    shift = lambda sign: [(x[None] + sign * H_FD * v).reshape((-1,) + x.shape[1:]) for x, v in zip(theta, vs)]
    both = [np.concatenate([a, b]) for a, b in zip(shift(1.0), shift(-1.0))]
    h = jax.device_get(pj.intersect(pj.Rays(both[0], both[1]), pj.Curves(both[2], both[3]),
                                    "exact", chunk_size=N))
    split = lambda a: np.asarray(a).reshape((2, 4, N_FD) + a.shape[1:])
    hit, s, t, x = map(split, (h.hit, np.where(h.hit, h.s, 0.0), h.t, h.point))
    fd = lambda a: (a[0] - a[1]) / (2 * H_FD)
    return theta, vs, np.all(hit, axis=(0, 1)), {"s": fd(s), "t": fd(t), "point": fd(x)}


@functools.cache
def _ad(method):
    """The primal and the directional derivatives of `_fd_problem`'s pairs, in N-pair calls."""
    theta, vs, _, _ = _fd_problem()
    parts = [_run(method, tuple(x[k:k + N] for x in theta), tuple(v[:, k:k + N] for v in vs))
             for k in range(0, N_FD, N)]
    primal = tuple(np.concatenate([p[0][i] for p in parts]) for i in range(4))
    tang = [np.concatenate([p[3][i] for p in parts], axis=1) for i in range(3)]
    return primal, dict(zip(("s", "t", "point"), tang))


@pytest.mark.parametrize("method", METHODS)
def test_central_differences(method):
    theta, vs, fd_ok, fd = _fd_problem()
    (hit, s, _, _), ad = _ad(method)
    usable = np.asarray(hit) & fd_ok
    # d(point)/d(direction) = s I + d ds/dd holds at the method's own s, which for "phantom"
    # is within its tolerance of the true one: that much slack (and only there)
    slack = np.zeros(N_FD)
    if method != "exact":
        # the same root as the exact method (not another crossing of the tube)
        (hit_x, s_x, _, _), _ = _ad("exact")
        slack = np.abs(s - s_x)
        usable &= hit_x & (slack <= 1e-4 * (1 + np.abs(s_x)))
    n = int(usable.sum())
    assert n >= 500, f"only {n} usable hits"
    for field in ("s", "t", "point"):
        a = ad[field].reshape(4, N_FD, -1)[:, usable]
        b = fd[field].reshape(4, N_FD, -1)[:, usable]
        err = np.abs(a - b)
        if field == "point":
            err[GROUPS.index("directions")] -= slack[usable, None]
        rel = np.max(np.maximum(err, 0) / (1 + np.abs(b)), axis=-1)  # (groups, pairs)
        worst = {g: float(rel[i].max()) for i, g in enumerate(GROUPS)}
        print(f"{method} d{field}: {n} hits, max |AD-FD|/(1+|FD|) per group {worst}")
        assert np.all(rel <= FD_RTOL), (method, field, worst)


@functools.cache
def _grad_fn(method, kind):
    """(s, hit) and the gradient of s w.r.t. (o, d, p, r): of one pair, eagerly ("one"), or
    jitted and vmapped over pairs ("vmap")."""

    def s_one(o, d, p, r):
        hit, s, _, _ = _outputs(method, o, d, p, r)
        return s, hit

    vg = jax.value_and_grad(s_one, argnums=(0, 1, 2, 3), has_aux=True)
    if kind == "one":
        # not jitted: the eager grad runs the forward program of one pair and compiles only
        # the attached derivative (`_api`, "Derivatives"); jax.jit(vg) would compile the
        # kernel again inside the gradient program
        return vg
    if kind == "vmap":
        return jax.jit(jax.vmap(vg))
    raise ValueError(kind)


def _batch(n, family="hits", seed=11, dtype=np.float64):
    rays, curves = pj.families.make_family(family, n, seed=seed, dtype=dtype)
    return tuple(np.asarray(x) for x in (rays.origins, rays.directions, curves.points, curves.radii))


@functools.cache
def _batched(method):
    """8 "hits" pairs: the batch program's (s, hit) and per-pair ds (the raw-s gradient)."""
    args = _batch(8)
    (hit, s, _, _), _, g_raw, _ = _run(method, args)
    return args, ((s, hit), g_raw)


@pytest.mark.parametrize("method", METHODS)
def test_vmapped_batch_equals_per_pair(method):
    """The gradient of a batch loss (one pullback of the batch call) == a Python loop of grad
    on single pairs; for "phantom" also vmap(grad) of single pairs; and the translation
    identity on random hits: moving the curve by delta along the unit ray direction moves s
    by delta / |d| (and moving the origin, by -delta / |d|).

    vmap(grad) runs for "phantom" only: it costs the exact method another ~50 s compile, and
    adds nothing method-specific (both differentiate through the same custom_jvp, `make_hit`
    in _geometry.py, and vmap of exact's forward is tested in test_exact)."""
    args, ((s, hit), gv) = _batched(method)
    one = _grad_fn(method, "one")
    if method == "phantom":
        p_args = tuple(jnp.asarray(_pad(a)) for a in args)
        (s_v, hit_v), g_v = jax.device_get(_grad_fn(method, "vmap")(*p_args))
        np.testing.assert_array_equal(hit_v[:8], hit)
        np.testing.assert_allclose(s_v[:8], s, rtol=1e-15)
        for k in range(4):
            np.testing.assert_allclose(g_v[k][:8], gv[k], rtol=1e-12, atol=1e-12)
    for i in range(8):
        (si, hi), gi = one(*(a[i] for a in args))
        assert bool(hi) == hit[i]
        np.testing.assert_allclose(s[i], si, rtol=1e-15)
        for k in range(4):
            np.testing.assert_allclose(gv[k][i], gi[k], rtol=1e-12, atol=1e-12)
    assert hit.sum() >= 6
    d = np.asarray(args[1])
    dl = np.linalg.norm(d, axis=1)
    dn = d / dl[:, None]
    along_curve = np.einsum("nkj,nj->n", gv[2], dn)
    along_origin = np.einsum("nj,nj->n", gv[0], dn)
    np.testing.assert_allclose(along_curve[hit], 1 / dl[hit], rtol=1e-9)
    np.testing.assert_allclose(along_origin[hit], -1 / dl[hit], rtol=1e-9)


def _straight_tube(dtype, dscale):
    """Tube along x (radius 0.25), ray straight down onto its top line (-z), |d| = dscale."""
    p = jnp.asarray([[-1.0, 0, 0], [-1 / 3, 0, 0], [1 / 3, 0, 0], [1.0, 0, 0]], dtype)
    r = jnp.full(4, 0.25, dtype)
    o = jnp.asarray([0.1, 0.0, 3.0], dtype)
    d = jnp.asarray([0.0, 0.0, -dscale], dtype)
    return o, d, p, r


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("method", METHODS)
def test_straight_tube_identities(method, dtype):
    tol = 1e-10 if dtype == np.float64 else 2e-4
    scales = (1.0, 2.0)
    pairs = [_straight_tube(dtype, dscale) for dscale in scales]
    args = tuple(np.stack([np.asarray(p[k]) for p in pairs]) for k in range(4))
    (hit, s, _, _), _, grads, _ = _run(method, args)  # the batch program's per-pair ds
    for i, dscale in enumerate(scales):
        go, gd, gp, gr = (g[i] for g in grads)
        assert bool(hit[i])
        np.testing.assert_allclose(s[i], (3 - 0.25) / dscale, rtol=tol)
        assert all(g.dtype == dtype for g in (go, gd, gp, gr))
        # inflating every radius coefficient by delta moves the hit by -delta along the ray
        np.testing.assert_allclose(np.sum(gr), -1 / dscale, rtol=tol)
        # translating the curve: along the ray (-z) by delta moves s by delta / |d|;
        # sideways (y) or along the axis (x) leaves s unchanged at the top line
        shift = np.sum(gp, axis=0)
        np.testing.assert_allclose(-shift[2], 1 / dscale, rtol=tol)
        np.testing.assert_allclose(shift[:2], 0, atol=tol)
        # moving the origin along the ray shortens s by the same amount
        np.testing.assert_allclose(-go[2], -1 / dscale, rtol=tol)


def test_exact_radius_inflation_tilted_tube():
    """Exact, a straight tube tilted in the xy plane, hit head-on through its axis by a unit
    ray (the ray lies in a normal plane: a double root of G, the cluster path): s = 5 - r
    and ds/dr = -1 when every radius coefficient grows together (implicit differentiation
    at the double root). Same compiled per-pair gradient as test_straight_tube_identities."""
    p = np.stack([np.array([-1, 0.2, 0]) + np.array([2, -0.3, 0]) * k / 3 for k in range(4)])
    o = np.array([0.13, 0.2 - 0.3 * 1.13 / 2, -5.0])  # through the axis
    d = np.array([0.0, 0.0, 1.0])
    (s, hit), (_, _, _, gr) = _grad_fn("exact", "one")(o, d, p, np.full(4, 0.25))
    assert bool(hit)
    np.testing.assert_allclose(s, 5 - 0.25, rtol=1e-14)
    np.testing.assert_allclose(jnp.sum(gr), -1.0, rtol=1e-12)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("method", METHODS)
def test_misses_zero_and_no_nan(method, dtype):
    """near-silhouette rays (hits, misses, grazing hits) plus a ray exactly tangent to a
    straight tube and a plain miss: every gradient and directional derivative finite,
    misses' gradients exactly zero."""
    o, d, p, r = _batch(N - 2, "near_miss", seed=5, dtype=dtype)
    ot, dt_, pt, rt = (np.asarray(x) for x in _straight_tube(dtype, 1.0))
    tangent_o, miss_o = ot.copy(), ot.copy()
    tangent_o[1] = 0.25  # grazes the tube's side line y = r
    miss_o[1] = 0.5
    o = np.concatenate([o, np.stack([tangent_o, miss_o])])
    d = np.concatenate([d, np.stack([dt_, dt_])])
    p = np.concatenate([p, np.stack([pt, pt])])
    r = np.concatenate([r, np.stack([rt, rt])])
    rng = np.random.default_rng(8)
    vs = None  # float32: gradients only (`_program`)
    if dtype == np.float64:
        vs = tuple(rng.normal(size=(len(GROUPS),) + x.shape).astype(dtype) for x in (o, d, p, r))
    (hit, *_), g1, g2, tang = _run(method, (o, d, p, r), vs)
    assert 0 < hit.sum() < len(hit) - 1 and not hit[-1]
    for g in (*g1, *g2):
        assert g.dtype == dtype
        assert np.all(np.isfinite(g))
        assert np.all(g[~hit] == 0)
    for g in tang:
        assert np.all(np.isfinite(g))
    if tang:
        assert np.all(tang[0][:, ~hit] == 0)  # ds of a miss (s masked)


@pytest.mark.parametrize("method", METHODS)
def test_float32_matches_float64(method):
    """Per-pair float32 gradients agree with the float64 ones to 2e-3 of their scale."""
    args64, ((_, hit64), g64) = _batched(method)
    (hit, *_), _, g32, _ = _run(method, tuple(a.astype(np.float32) for a in args64))
    compared = 0
    for i in range(8):
        if not (hit[i] and hit64[i]):
            continue
        compared += 1
        for a, b in zip(g32, g64):
            assert a.dtype == np.float32
            a, b = a[i], b[i]
            np.testing.assert_array_less(np.abs(a - b) / (1 + np.abs(b).max()), 2e-3)
    assert compared >= 6  # of the 8 "hits" pairs (test_vmapped_batch_equals_per_pair: >= 6 hit)


def test_docs_snippet_runs(capsys):
    """docs/gradients.md: the first python block runs as written and prints what its comments
    say: s = 3 - 0.25, ds/dr = -1, ds/dz = -1 (to the 6 printed decimals)."""
    text = (ROOT / "docs" / "gradients.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    exec(compile(code, "docs/gradients.md", "exec"), {})
    out = capsys.readouterr().out
    value = lambda key: float(re.search("^" + re.escape(key) + r"\b[^=\n]*= (-?[0-9.]+)", out, re.M).group(1))
    np.testing.assert_allclose(value("s"), 2.75, atol=1e-6)
    np.testing.assert_allclose(value("ds/dr"), -1.0, atol=1e-6)
    np.testing.assert_allclose(value("ds/dz"), -1.0, atol=1e-6)


@contextlib.contextmanager
def _backend_compiles():
    """Collects the name of every function XLA compiles inside the `with` block."""
    names = []

    def listen(event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            names.append(kwargs.get("fun_name", "?"))

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        yield names
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


def test_eager_gradient_runs_the_forward_program():
    """Eagerly, `jax.value_and_grad` of `pj.intersect` runs the kernel program the forward
    call compiled (`_api`, "Derivatives"): no program holding the kernel is compiled again,
    and the primal values are the forward call's, bit for bit."""
    o, d, p, r = (jnp.asarray(x) for x in _batch(N, seed=12))
    rays, curves = pj.Rays(o, d), pj.Curves(p, r)
    forward = jax.device_get(pj.intersect(rays, curves, "phantom"))

    def loss(radii):
        h = pj.intersect(rays, pj.Curves(p, radii), "phantom")
        return jnp.sum(jnp.where(h.hit, h.s, 0.0)) + jnp.sum(h.normal), h

    with _backend_compiles() as names:
        (_, h), g = jax.value_and_grad(loss, has_aux=True)(r)
    h, g = jax.device_get((h, g))
    # names as XLA reports them, e.g. "jit(_sharded_batch)"
    holds_kernel = ("_sharded_batch", "_run_traced", "_guarded_batch")
    kernels = [n for n in names if any(k in n for k in holds_kernel)]
    assert not kernels, names
    for field in ("hit", "s", "t", "point", "normal", "iterations", "result"):
        np.testing.assert_array_equal(getattr(h, field), getattr(forward, field), err_msg=field)
    assert np.all(np.isfinite(g)) and np.all(g[~forward.hit] == 0) and forward.hit.sum() >= 50
    assert np.all(np.abs(g[forward.hit]).sum(-1) > 0)  # the derivative is attached to each hit


def test_attached_derivative_is_make_hits():
    """`_geometry.hit_tangents` (the derivative `pj.intersect` attaches to a finished Hit)
    equals the linearization of `make_hit` (the derivative inside a kernel) on the same roots,
    for every kind: side hits, both caps, a method's own surface (FIXED: no derivative of s,
    t or of its own normal) and misses. Roots: the exact method's on "hits" pairs; float64
    (the float32 arithmetic is the same code)."""
    from phantom_jax import _geometry as geo

    o, d, p, r = (jnp.asarray(x) for x in _batch(N, seed=13))
    he = pj.intersect(pj.Rays(o, d), pj.Curves(p, r), "exact")
    kinds = jnp.asarray(np.arange(N) % 4, jnp.int32)  # SIDE, CAP0, CAP1, FIXED
    # a cap hit lies at t = 0 or 1 (its residual is t - t_c); misses: every 7th pair
    t = jnp.where(kinds == geo.CAP0, 0.0, jnp.where(kinds == geo.CAP1, 1.0, he.t))
    hit = he.hit & (jnp.arange(N) % 7 != 3)
    s = jnp.where(he.hit, he.s, 0.0)

    def inside(o, d, p, r):
        one = lambda hit, t, s, kind, o, d, p, r: geo.make_hit(
            hit=hit, t=t, s=s, kind=kind, o=o, d=d, points=p, radii=r, iterations=0, result=0)
        h = jax.vmap(one)(hit, t, s, kinds, o, d, p, r)
        return h.s, h.t, h.point, h.normal

    rng = np.random.default_rng(4)
    vs = tuple(jnp.asarray(rng.normal(size=x.shape)) for x in (o, d, p, r))
    _, want = jax.jit(lambda *a: jax.jvp(inside, (o, d, p, r), a))(*vs)
    got = jax.jit(jax.vmap(geo.hit_tangents))(hit, kinds, t, s, o, d, p, r, *vs)
    hit, fixed = np.asarray(hit), np.asarray(kinds == geo.FIXED)
    for name, a, b in zip(("s", "t", "point", "normal"), got, want):
        a, b = np.asarray(a), np.asarray(b)
        if name == "normal":  # a FIXED method passes its own normal, which has no derivative
            assert np.all(a[fixed] == 0)
            a, b = a[~fixed], b[~fixed]
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12, err_msg=name)
    assert np.all(np.asarray(got[0])[~hit] == 0) and np.all(np.asarray(got[2])[~hit] == 0)
    assert np.all(np.asarray(got[0])[fixed] == 0) and np.all(np.asarray(got[1])[fixed] == 0)
    assert int(hit.sum()) >= 40 and np.abs(np.asarray(got[0])[hit & ~fixed]).min() > 0


def test_broadcast_gradient_sums_over_pairs():
    """A broadcast call, 8 rays `(8, 1)` against 8 curves `(8,)` (the 64 pairs are never
    materialised; the derivative gathers each pair's inputs), has the gradient of the same
    64 pairs laid out flat, summed over the axis each input was broadcast along."""
    o, d, p, r = (x[:1] for x in _batch(1, seed=14))
    rng = np.random.default_rng(15)  # 8 rays near the first pair's, 8 curves near its curve
    o, d = o + 0.02 * rng.normal(size=(8, 3)), np.repeat(d, 8, axis=0)
    p, r = p + 0.02 * rng.normal(size=(8, 4, 3)), np.repeat(r, 8, axis=0)
    # pair (i, j) = ray i, curve j, flat index 8 i + j
    pairs = lambda a, axis: np.broadcast_to(np.expand_dims(a, axis), (8, 8) + a.shape[1:])
    flat = lambda a, axis: jnp.asarray(pairs(a, axis).reshape((64,) + a.shape[1:]))

    def loss(rays, curves):
        h = pj.intersect(rays, curves, "phantom")
        return jnp.sum(jnp.where(h.hit, h.s, 0.0)) + jnp.sum(h.point) + jnp.sum(h.normal), h.hit

    grad = lambda f, *x: jax.value_and_grad(f, argnums=(0, 1), has_aux=True)(*x)
    (_, hit_b), (go_b, gp_b) = grad(
        lambda o, p: loss(pj.Rays(o, jnp.asarray(d)[:, None]), pj.Curves(p, r)),
        jnp.asarray(o)[:, None], jnp.asarray(p))
    (_, hit_f), (go_f, gp_f) = grad(
        lambda o, p: loss(pj.Rays(o, flat(d, 1)), pj.Curves(p, flat(r, 0))),
        flat(o, 1), flat(p, 0))
    np.testing.assert_array_equal(np.asarray(hit_b).reshape(-1), hit_f)
    assert int(hit_f.sum()) >= 32
    close = functools.partial(np.testing.assert_allclose, rtol=1e-12, atol=1e-12)
    close(go_b[:, 0], np.asarray(go_f).reshape(8, 8, 3).sum(1))  # summed over the curves
    close(gp_b, np.asarray(gp_f).reshape(8, 8, 4, 3).sum(0))  # summed over the rays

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
  exactly tangent rays, in float32 and float64;
- float32 gradients agree with float64 ones;
- grad of a vmapped batch == vmap of per-pair grads == a Python loop of per-pair grads;
- the snippet in docs/gradients.md runs and prints what it says.

Jitted callables are built once per module (functools.cache) and batch shapes are few, so
compile time stays small.
"""

from __future__ import annotations

import functools
import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phantom_jax as pj

METHODS = ("exact", "phantom")
N_FD = 600  # pairs drawn; at least 500 must be usable hits
H_FD = 1e-6  # central-difference step (directions are unit per group)
FD_RTOL = 1e-6
GROUPS = ("origins", "directions", "points", "radii")
ROOT = pathlib.Path(__file__).resolve().parent.parent


def _outputs(method, o, d, p, r):
    h = pj.intersect(pj.Rays(o, d), pj.Curves(p, r), method)
    return h.hit, jnp.where(h.hit, h.s, 0.0), h.t, h.point


@functools.cache
def _fd_problem():
    """The pairs, one random unit direction per pair and parameter group, and central
    differences of the exact method's (s, t, point) along each (one batched call)."""
    rays, curves = pj.families.make_family("hits", N_FD, seed=7)
    theta = (rays.origins, rays.directions, curves.points, curves.radii)
    rng = np.random.default_rng(3)
    tangents = []
    for g, x in enumerate(theta):
        v = rng.normal(size=x.shape)
        v /= np.linalg.norm(v.reshape(N_FD, -1), axis=1).reshape((N_FD,) + (1,) * (x.ndim - 1))
        tangents.append(tuple(jnp.asarray(v) if i == g else jnp.zeros_like(y) for i, y in enumerate(theta)))
    # stacked: each leaf (4 groups, N, ...)
    vs = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *tangents)

    @jax.jit
    def central(theta, vs):
        shift = lambda sign: jax.tree_util.tree_map(
            lambda x, v: (x[None] + sign * H_FD * v).reshape((-1,) + x.shape[1:]), theta, vs
        )
        both = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), shift(1.0), shift(-1.0))
        hit, s, t, x = _outputs("exact", *both)
        split = lambda a: a.reshape((2, 4, N_FD) + a.shape[1:])
        hit, s, t, x = map(split, (hit, s, t, x))
        fd = lambda a: (a[0] - a[1]) / (2 * H_FD)
        return jnp.all(hit, axis=(0, 1)), fd(s), fd(t), fd(x)

    ok, s, t, x = jax.device_get(central(theta, vs))
    return theta, vs, ok, {"s": s, "t": t, "point": x}


@functools.cache
def _jvp_fn(method):
    """(hit, s, t, point) and their directional derivatives along each group's tangent."""

    @jax.jit
    def f(theta, vs):
        g = lambda *th: _outputs(method, *th)[1:]
        primal = _outputs(method, *theta)
        tang = jax.vmap(lambda v: jax.jvp(g, theta, v)[1])(vs)
        return primal, tang

    return f


@functools.cache
def _ad(method):
    theta, vs, _, _ = _fd_problem()
    primal, tang = jax.device_get(_jvp_fn(method)(theta, vs))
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
    """(s, hit) and the gradient of s w.r.t. (o, d, p, r): of one pair ("one"), vmapped over
    pairs ("vmap"), or of a batch sum of every field ("mixed")."""

    def s_one(o, d, p, r):
        hit, s, _, _ = _outputs(method, o, d, p, r)
        return s, hit

    vg = jax.value_and_grad(s_one, argnums=(0, 1, 2, 3), has_aux=True)
    if kind == "one":
        return jax.jit(vg)
    if kind == "vmap":
        return jax.jit(jax.vmap(vg))
    if kind == "mixed":
        # the gradients of two batch losses from ONE forward pass and one vmapped pullback:
        # every differentiable field at once (misses masked), and the raw s (+inf on misses)
        def fields(o, d, p, r):
            h = pj.intersect(pj.Rays(o, d), pj.Curves(p, r), method)
            return (h.s, h.t, h.point, h.normal), h.hit

        def both(*a):
            (s, t, x, n), pull, hit = jax.vjp(fields, *a, has_aux=True)
            m = hit.astype(s.dtype)
            total = (m, jnp.ones_like(t), jnp.ones_like(x), jnp.broadcast_to(m[:, None], n.shape))
            raw = (jnp.ones_like(s), jnp.zeros_like(t), jnp.zeros_like(x), jnp.zeros_like(n))
            cts = jax.tree_util.tree_map(lambda u, v: jnp.stack([u, v]), total, raw)
            g = jax.vmap(pull)(cts)
            return tuple(x[0] for x in g), tuple(x[1] for x in g), hit

        return jax.jit(both)
    raise ValueError(kind)


def _batch(n, family="hits", seed=11, dtype=np.float64):
    rays, curves = pj.families.make_family(family, n, seed=seed, dtype=dtype)
    return rays.origins, rays.directions, curves.points, curves.radii


@functools.cache
def _vmapped(method):
    args = _batch(8)
    return args, jax.device_get(_grad_fn(method, "vmap")(*args))


@pytest.mark.parametrize("method", METHODS)
def test_vmapped_batch_equals_per_pair(method):
    """vmap(grad) on a batch == a Python loop of grad on single pairs; and the translation
    identity on random hits: moving the curve by delta along the unit ray direction moves s
    by delta / |d| (and moving the origin, by -delta / |d|)."""
    args, ((s, hit), gv) = _vmapped(method)
    one = _grad_fn(method, "one")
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
    for dscale in (1.0, 2.0):
        o, d, p, r = _straight_tube(dtype, dscale)
        (s, hit), (go, gd, gp, gr) = _grad_fn(method, "one")(o, d, p, r)
        assert bool(hit)
        np.testing.assert_allclose(s, (3 - 0.25) / dscale, rtol=tol)
        assert all(g.dtype == dtype for g in (go, gd, gp, gr))
        # inflating every radius coefficient by delta moves the hit by -delta along the ray
        np.testing.assert_allclose(jnp.sum(gr), -1 / dscale, rtol=tol)
        # translating the curve: along the ray (-z) by delta moves s by delta / |d|;
        # sideways (y) or along the axis (x) leaves s unchanged at the top line
        shift = jnp.sum(gp, axis=0)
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
    straight tube and a plain miss: every gradient finite, misses exactly zero."""
    o, d, p, r = _batch(62, "near_miss", seed=5, dtype=dtype)
    ot, dt_, pt, rt = _straight_tube(dtype, 1.0)
    tangent_o = ot.at[1].set(0.25)  # grazes the tube's side line y = r
    miss_o = ot.at[1].set(0.5)
    o = jnp.concatenate([o, jnp.stack([tangent_o, miss_o])])
    d = jnp.concatenate([d, jnp.stack([dt_, dt_])])
    p = jnp.concatenate([p, jnp.stack([pt, pt])])
    r = jnp.concatenate([r, jnp.stack([rt, rt])])
    (g1, g2, hit) = _grad_fn(method, "mixed")(o, d, p, r)
    hit = np.asarray(hit)
    assert 0 < hit.sum() < len(hit) - 1 and not hit[-1]
    for g in (*g1, *g2):
        g = np.asarray(g)
        assert np.all(np.isfinite(g))
        assert np.all(g[~hit] == 0)


@pytest.mark.parametrize("method", METHODS)
def test_float32_matches_float64(method):
    """Per-pair float32 gradients agree with the float64 ones to 2e-3 of their scale."""
    args64, ((_, hit64), g64) = _vmapped(method)
    one = _grad_fn(method, "one")
    compared = 0
    for i in range(8):
        (_, hit), g32 = one(*(a[i].astype(np.float32) for a in args64))
        if not (hit and hit64[i]):
            continue
        compared += 1
        for a, b in zip(g32, g64):
            assert a.dtype == np.float32
            b = b[i]
            np.testing.assert_array_less(np.abs(np.asarray(a) - b) / (1 + np.abs(b).max()), 2e-3)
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

"""Small numerical helpers for Bezier curves and polynomials in Bernstein form.

All functions act on one curve / one polynomial; the coefficient axis is the leading axis
(`(n + 1, ...)`), so a cubic curve in 3D is `(4, 3)` and a scalar polynomial of degree n is
`(n + 1,)`. Nothing here broadcasts over batches: batching is vmap at the API.

Conventions follow Farin, "Curves and Surfaces for CAGD", ch. 4-5 (de Casteljau, blossoms,
degree elevation) and pbrt-v4 `util/splines.h` (cubic Bezier evaluation and subdivision).
"""

from __future__ import annotations

import math
from functools import lru_cache

import jax.numpy as jnp
import numpy as np

from ._lanes import rows


# --- cubic Bezier curves ------------------------------------------------------------------


def cubic_eval(p, t):
    """$c(t)$ for control points `p` of shape `(4, ...)` (de Casteljau, stable on [0, 1]).

    `p` may also be a sequence of four per-lane values (one coordinate's control values, as
    `_geometry` passes them), here and in `cubic_deriv` / `cubic_deriv2`: only `p[i]` is read."""
    u = 1 - t
    a = u * p[0] + t * p[1]
    b = u * p[1] + t * p[2]
    c = u * p[2] + t * p[3]
    a = u * a + t * b
    b = u * b + t * c
    return u * a + t * b


def cubic_deriv(p, t):
    """$c'(t) = 3 \\sum_i B_{i,2}(t) (p_{i+1} - p_i)$."""
    d = [p[1] - p[0], p[2] - p[1], p[3] - p[2]]
    u = 1 - t
    a = u * d[0] + t * d[1]
    b = u * d[1] + t * d[2]
    return 3 * (u * a + t * b)


def cubic_deriv2(p, t):
    """$c''(t) = 6 ((1 - t)(p_2 - 2p_1 + p_0) + t (p_3 - 2p_2 + p_1))$."""
    dd = [p[2] - 2 * p[1] + p[0], p[3] - 2 * p[2] + p[1]]
    return 6 * ((1 - t) * dd[0] + t * dd[1])


def cubic_blossom(p, u0, u1, u2):
    """The blossom (polar form) $b(u_0, u_1, u_2)$ of a cubic with control points `p`."""
    a = [(1 - u0) * p[i] + u0 * p[i + 1] for i in range(3)]
    b = [(1 - u1) * a[i] + u1 * a[i + 1] for i in range(2)]
    return (1 - u2) * b[0] + u2 * b[1]


def cubic_subsegment(p, t0, t1):
    """Control points of the piece of the cubic on $[t_0, t_1]$, reparametrised to [0, 1]."""
    return jnp.stack(
        [
            cubic_blossom(p, t0, t0, t0),
            cubic_blossom(p, t0, t0, t1),
            cubic_blossom(p, t0, t1, t1),
            cubic_blossom(p, t1, t1, t1),
        ]
    )


def halve_cubic(c):
    """de Casteljau at 1/2 on the 4 coefficients `c` of a cubic, given as separate scalars (or
    arrays of one shape: no stacking, so under vmap each stays its own vector): the two
    halves' coefficients, `(c0, ..., c3)` each. Shared by `_linearized`'s depth bounds and
    `_phantom`'s hull test."""
    a = [0.5 * c[i] + 0.5 * c[i + 1] for i in range(3)]
    b = [0.5 * a[i] + 0.5 * a[i + 1] for i in range(2)]
    m = 0.5 * b[0] + 0.5 * b[1]
    return (c[0], a[0], b[0], m), (m, b[1], a[2], c[3])


def halvings(fields, k: int):
    """The `k` equal pieces (k a power of two, in order) of cubics given by `fields`, a tuple
    of 4-coefficient sequences (one per coordinate, same parameter): repeated `halve_cubic`,
    each piece a tuple like `fields`. Shared by `_phantom`'s hull test and `_certified`'s
    cheap tests."""
    pieces = [tuple(fields)]
    while len(pieces) < k:
        halves = [[halve_cubic(c) for c in p] for p in pieces]
        pieces = [tuple(h[j] for h in hs) for hs in halves for j in (0, 1)]
    return pieces


def cubic_split_uniform(p, n: int):
    """Split a cubic into `n` equal pieces in $t$: `(n, 4, ...)`. `n` is a static int."""
    knots = np.linspace(0.0, 1.0, n + 1)
    return jnp.stack(
        [cubic_subsegment(p, float(knots[i]), float(knots[i + 1])) for i in range(n)]
    )


def cubic_bounds(p):
    """Axis-aligned box containing the curve: the control polygon's box (convex hull)."""
    return jnp.min(p, axis=0), jnp.max(p, axis=0)


# --- batches of cubics on the host (numpy) -------------------------------------------------
#
# The numpy reference evaluation that the families, `compare`, the experiments and the tests
# share: batch axes first, the control-point axis next to last (points) or last (radii), as
# `pj.Curves` stores them; float64 unless the input is another float type.


def _weights(t, derivative):
    t = np.asarray(t)
    t = t.astype(np.result_type(t, np.float64)) if t.dtype.kind not in "f" else t
    u = 1 - t
    if derivative:  # d/dt of the Bernstein weights
        return (-3 * u * u, 3 * u * u - 6 * u * t, 6 * u * t - 3 * t * t, 3 * t * t)
    return (u * u * u, 3 * u * u * t, 3 * u * t * t, t * t * t)


def curve_at(points, t, derivative: bool = False) -> np.ndarray:
    """$c(t)$ (or $c'(t)$) of a batch of cubics, in numpy.

    **Arguments:** `points` `(..., 4, 3)`; `t` broadcasting against the batch shape `...`.

    **Returns:** `(..., 3)`.
    """
    p = np.asarray(points)
    w = _weights(t, derivative)
    return sum(wi[..., None] * p[..., i, :] for i, wi in enumerate(w))


def radius_at(radii, t, derivative: bool = False) -> np.ndarray:
    """$r(t)$ (or $r'(t)$) of a batch of radius polynomials `(..., 4)`, in numpy; `t`
    broadcasts against the batch shape."""
    r = np.asarray(radii)
    w = _weights(t, derivative)
    return sum(wi * r[..., i] for i, wi in enumerate(w))


def surface_distance(points, radii, t, x) -> np.ndarray:
    """Distance of `x` `(..., 3)` from the circle of the swept surface at parameter `t`
    (the circle of radius r(t) about c(t) in the plane normal to c'(t)), in numpy: an upper
    bound on the distance of `x` from the surface, 0 where `x` is on that circle."""
    w = np.asarray(x) - curve_at(points, t)
    tan = curve_at(points, t, derivative=True)
    tan = tan / np.linalg.norm(tan, axis=-1, keepdims=True)
    along = np.sum(w * tan, -1)
    rho = np.sqrt(np.maximum(np.sum(w * w, -1) - along * along, 0))
    return np.hypot(along, rho - radius_at(radii, t))


# --- polynomials in Bernstein form on [0, 1] -----------------------------------------------


def bern_mul(a, b):
    """Product of two scalar polynomials in Bernstein form: degrees add.

    Coefficient k is the sum over i + j = k of C(m, i) C(n, j) / C(m + n, k) a_i b_j,
    written out as scalar products and sums (i ascending) rather than an einsum with the
    `(m + 1, n + 1, m + n + 1)` weight tensor: under vmap the einsum is a batched dot over
    mostly-zero weights, the written-out form a few elementwise fusions (the certificate's
    G ran ~2x faster, experiments/bench_certified.py). Trailing axes of `a` and `b`
    broadcast elementwise.
    """
    m, n = a.shape[0] - 1, b.shape[0] - 1
    dtype = jnp.result_type(a, b)
    a_, b_ = rows(a), rows(b)  # each coefficient indexed once; the products read each often
    out = []
    for k in range(m + n + 1):
        total = None
        for i in range(max(0, k - n), min(m, k) + 1):
            w = math.comb(m, i) * math.comb(n, k - i) / math.comb(m + n, k)
            prod = a_[i] * b_[k - i]
            prod = prod if w == 1 else prod * jnp.asarray(w, dtype)
            total = prod if total is None else total + prod
        out.append(total)
    return jnp.stack(out).astype(dtype)


@lru_cache(maxsize=None)
def _elevation_matrix(n: int, r: int) -> np.ndarray:
    """E[i, k]: degree-n coefficients i contribute to degree-(n + r) coefficient k."""
    e = np.zeros((n + 1, n + r + 1))
    for i in range(n + 1):
        for j in range(r + 1):
            e[i, i + j] = math.comb(n, i) * math.comb(r, j) / math.comb(n + r, i + j)
    return e


def bern_elevate(a, degree: int):
    """Raise a Bernstein polynomial to a higher (static) degree."""
    n = a.shape[0] - 1
    if degree == n:
        return a
    e = jnp.asarray(_elevation_matrix(n, degree - n), dtype=a.dtype)
    return jnp.einsum("i...,ik->k...", a, e)


def bern_deriv(a):
    """Derivative: $n (a_{i+1} - a_i)$, degree n - 1."""
    n = a.shape[0] - 1
    return n * (a[1:] - a[:-1])


def bern_eval(a, t):
    """Evaluate by de Casteljau (degree from the static shape)."""
    b = a
    u = 1 - t
    while b.shape[0] > 1:
        b = u * b[:-1] + t * b[1:]
    return b[0]


def bern_split(a, t=0.5):
    """de Casteljau split at `t`: coefficients of the left piece $[0, t]$ and right $[t, 1]$,
    each reparametrised to [0, 1]."""
    n = a.shape[0] - 1
    left = [a[0]]
    right = [a[n]]
    b = a
    u = 1 - t
    for _ in range(n):
        b = u * b[:-1] + t * b[1:]
        left.append(b[0])
        right.append(b[-1])
    return jnp.stack(left), jnp.stack(right[::-1])


def sign_variations(a):
    """Number of sign changes in the coefficient sequence, zeros skipped (Descartes' rule).

    The number of roots in the open interval (0, 1), with multiplicity, is this count minus
    an even number. `a` is `(n + 1,)` (trailing axes broadcast elementwise); the result is
    int32.

    Written as whole-sequence array ops (a few per call, not a few per coefficient: this
    runs in every isolation step, and XLA copies it into each fusion that consumes it):
    `last[i]`, the sign of the last nonzero coefficient up to `i`, is a prefix scan with the
    associative "the right one unless it is 0", done by doubling in ceil(log2(n + 1))
    shifts; a change is counted at `i` where `sign(a[i]) * last[i - 1] < 0`. The count is
    an integer, so it equals the coefficient-by-coefficient loop's exactly.

    `a` may also be a list (or tuple) of the n + 1 coefficients, each an array of the lanes'
    shape (the structure-of-arrays layout of `_roots.isolation_step`): then the count is
    that loop itself, one running "sign of the last nonzero" select per coefficient,
    elementwise over the lanes (no coefficient axis to stack).
    """
    if isinstance(a, (list, tuple)):
        last = jnp.sign(a[0])
        count = jnp.zeros(jnp.shape(a[0]), jnp.int32)
        for x in a[1:]:
            s = jnp.sign(x)
            count = count + ((s * last) < 0).astype(jnp.int32)
            last = jnp.where(s != 0, s, last)
        return count
    s = jnp.sign(a)
    last = s
    shift = 1
    while shift < a.shape[0]:
        prev = jnp.concatenate([jnp.zeros_like(last[:shift]), last[:-shift]], axis=0)
        last = jnp.where(last != 0, last, prev)
        shift *= 2
    return jnp.sum((s[1:] * last[:-1]) < 0, axis=0, dtype=jnp.int32)

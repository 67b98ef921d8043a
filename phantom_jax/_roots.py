"""Root-finding helpers: stable quadratic, bracketed Newton-bisection, and real-root isolation
of polynomials in Bernstein form by Descartes' rule of signs with de Casteljau bisection.

The isolation is Vincent / Budan-Fourier in Bernstein form (Lane and Riesenfeld 1981;
Mourrain, Rouillier and Roy, "The Bernstein basis and real root isolation", 2005): the
number of sign variations V of the Bernstein coefficients on an interval bounds the number
of roots there, and V = 0 or 1 is exact. Intervals with V >= 2 are halved.

Static-shape design for jit / vmap: a depth-first stack of fixed size in a bounded
`lax.while_loop`. Roots come out in increasing t. Intervals whose coefficients all lie
within a roundoff band `tol` of zero without a certified sign change (a double root, or two
roots closer than `min_width`) are subdivided down to `min_width` and then reported as
*clusters* (kind 2), contiguous clusters merged, so that a grazing double root is never
silently dropped.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from . import _bezier as bz


def stable_quadratic(a, b, c):
    """Real roots of $a x^2 + b x + c$ without cancellation.

    $q = -(b + \\mathrm{sign}(b)\\sqrt{b^2 - 4ac})/2$, roots $q / a$ and $c / q$; the linear
    case $a = 0$ gives $-c / b$ twice. Returns `(x_lo, x_hi, real)`, placeholders 0 where
    there is no real root.
    """
    disc = b * b - 4 * a * c
    linear = a == 0
    real = jnp.where(linear, b != 0, disc >= 0)
    sq = jnp.sqrt(jnp.maximum(disc, 0))
    q = -0.5 * (b + jnp.where(b >= 0, sq, -sq))
    safe_a = jnp.where(linear, 1, a)
    safe_b = jnp.where(b == 0, 1, b)
    safe_q = jnp.where(q == 0, 1, q)
    x1 = jnp.where(linear, -c / safe_b, q / safe_a)
    # q == 0 with a != 0 means b == 0 and c == 0: a double root at 0
    x2 = jnp.where(linear, x1, jnp.where(q == 0, 0, c / safe_q))
    lo = jnp.where(real, jnp.minimum(x1, x2), 0)
    hi = jnp.where(real, jnp.maximum(x1, x2), 0)
    return lo, hi, real


def newton_bisect(f, lo, hi, iters: int):
    """Bracketed Newton-bisection for a root of scalar `f` in `[lo, hi]`, fixed `iters` steps.

    `f(t) -> (value, derivative)`. The bracket must have a sign change (or a zero at an end).
    Each step tries Newton from the current best point and falls back to bisection when the
    Newton point leaves the bracket (pbrt-v4 `NewtonBisection`). Returns `(t, value)`.
    """
    flo, _ = f(lo)
    fhi, _ = f(hi)
    # orient so that f(a) <= 0 <= f(b)
    swap = flo > 0
    a = jnp.where(swap, hi, lo)
    b = jnp.where(swap, lo, hi)
    t0 = 0.5 * (lo + hi)

    def body(_, state):
        a, b, t = state
        ft, dft = f(t)
        a = jnp.where(ft <= 0, t, a)
        b = jnp.where(ft > 0, t, b)
        safe = jnp.where(dft == 0, 1, dft)
        tn = t - ft / safe
        inside = (dft != 0) & (tn > jnp.minimum(a, b)) & (tn < jnp.maximum(a, b))
        tn = jnp.where(inside, tn, 0.5 * (a + b))
        return a, b, tn

    a, b, t = lax.fori_loop(0, iters, body, (a, b, t0))
    ft, _ = f(t)
    # an exact zero at an end of the bracket wins
    t = jnp.where(flo == 0, lo, jnp.where(fhi == 0, hi, t))
    return t, ft


def newton_bisect_tol(f, lo, hi, *, max_iters: int, xtol):
    """Bracketed Newton-bisection that stops when converged, with a step count.

    Like `newton_bisect`, but a bounded `lax.while_loop` that ends once the Newton step or
    the bracket is below `xtol`, or `f` is exactly 0 (write `xtol` in the dtype of `lo`). A
    NaN value makes every comparison false, so such a lane simply runs to `max_iters`. An
    exact zero at an end of the bracket is treated as the positive side, so a sign change
    inside the bracket is still found; a bracket with no sign change at its ends converges
    towards the end where `|f|` is smaller (a root within roundoff of that end).

    **Arguments:**

    - `f`: `t -> (value, derivative)`, scalar.
    - `lo`, `hi`: the bracket.
    - `max_iters`: static cap on the number of steps.
    - `xtol`: absolute tolerance on `t`.

    **Returns:** `(t, value, steps)`, `steps` int32.
    """
    flo, _ = f(lo)
    fhi, _ = f(hi)
    same = (flo > 0) == (fhi > 0)
    # a: the side with f <= 0; without a sign change all steps move one end, so put the
    # end nearer zero where the iterates converge (a if f > 0 throughout, b otherwise)
    swap = jnp.where(
        same, jnp.where(flo > 0, fhi < flo, fhi > flo), flo > 0
    )
    a = jnp.where(swap, hi, lo)
    b = jnp.where(swap, lo, hi)
    t0 = 0.5 * (lo + hi)

    def cond(state):
        _, _, _, done, k = state
        return (~done) & (k < max_iters)

    def body(state):
        a, b, t, _, k = state
        ft, dft = f(t)
        a = jnp.where(ft <= 0, t, a)
        b = jnp.where(ft > 0, t, b)
        safe = jnp.where(dft == 0, 1, dft)
        tn = t - ft / safe
        inside = (dft != 0) & (tn > jnp.minimum(a, b)) & (tn < jnp.maximum(a, b))
        tn = jnp.where(inside, tn, 0.5 * (a + b))
        done = (ft == 0) | (jnp.abs(tn - t) <= xtol) | (jnp.abs(b - a) <= xtol)
        tn = jnp.where(ft == 0, t, tn)
        return a, b, tn, done, k + 1

    _, _, t, _, k = lax.while_loop(cond, body, (a, b, t0, jnp.asarray(False), jnp.int32(0)))
    ft, _ = f(t)
    return t, ft, k


def _pick(arr, i):
    """`arr[i]` for a traced scalar `i`, as a one-hot select: under vmap this stays
    elementwise instead of becoming a gather (much cheaper to compile and run on CPU)."""
    hot = jnp.arange(arr.shape[0]) == i
    hot = hot.reshape(hot.shape + (1,) * (arr.ndim - 1))
    return jnp.sum(jnp.where(hot, arr, jnp.zeros_like(arr)), axis=0)


def _put(arr, i, value, pred):
    """`arr.at[i].set(value)` where `pred`, as a one-hot select (see `_pick`)."""
    hot = (jnp.arange(arr.shape[0]) == i) & pred
    hot = hot.reshape(hot.shape + (1,) * (arr.ndim - 1))
    return jnp.where(hot, jnp.asarray(value, arr.dtype), arr)


def isolate_roots(coeffs, *, max_roots: int, max_depth: int, max_steps: int, rel_tol):
    """Isolate the real roots in [0, 1] of a polynomial given by Bernstein coefficients.

    **Arguments:**

    - `coeffs`: `(n + 1,)` Bernstein coefficients on [0, 1].
    - `max_roots`: static capacity of the output (n is a safe choice).
    - `max_depth`: static maximum bisection depth; intervals narrower than `2**-max_depth`
      that are still undecided are reported as clusters.
    - `max_steps`: static cap on the number of intervals examined.
    - `rel_tol`: roundoff band relative to `max |coeffs|`; coefficients within it count as
      possibly zero when deciding that an interval holds no root.

    **Returns:** `(lo, hi, kind, count, steps, complete)`: brackets `(max_roots,)` in
    increasing order, `kind` 1 = one certified simple root (sign change), 2 = a cluster
    (near-double root, no certified sign change; possibly of zero width `lo == hi` when it
    sits on a split point), 0 = unused slot; `count` roots found; `steps` intervals
    examined; and `complete` False when `max_steps` or `max_roots` cut the search short.
    """
    n1 = coeffs.shape[0]
    dtype = coeffs.dtype
    scale = jnp.max(jnp.abs(coeffs))
    tol = rel_tol * scale
    depth_cap = max_depth + 2  # DFS stack: at most one pending right child per level + 1

    stack_c = jnp.zeros((depth_cap, n1), dtype).at[0].set(coeffs)
    stack_lo = jnp.zeros((depth_cap,), dtype)
    stack_d = jnp.zeros((depth_cap,), jnp.int32)
    out_lo = jnp.zeros((max_roots,), dtype)
    out_hi = jnp.zeros((max_roots,), dtype)
    out_kind = jnp.zeros((max_roots,), jnp.int32)

    init = (stack_c, stack_lo, stack_d, jnp.int32(1), out_lo, out_hi, out_kind, jnp.int32(0),
            jnp.int32(0))

    def cond(state):
        _, _, _, sp, _, _, _, count, steps = state
        return (sp > 0) & (steps < max_steps) & (count < max_roots)

    def body(state):
        stack_c, stack_lo, stack_d, sp, out_lo, out_hi, out_kind, count, steps = state
        top = sp - 1
        c = _pick(stack_c, top)
        lo = _pick(stack_lo, top)
        d = _pick(stack_d, top)
        width = jnp.ldexp(jnp.ones((), dtype), -d)
        hi = lo + width
        v = bz.sign_variations(c)
        cmin = jnp.min(c)
        cmax = jnp.max(c)
        identically_zero = cmax - cmin == 0  # constant (incl. zero) polynomial: no crossing
        certain_sign = (cmin > tol) | (cmax < -tol)
        # V = 0 inside the roundoff band: a root is possible only near a local extremum
        # (a near-double root); a monotone piece without a sign change holds none.
        monotone = bz.sign_variations(bz.bern_deriv(c)) == 0
        no_root = certain_sign | identically_zero | (scale == 0) | ((v == 0) & monotone)
        simple = (~no_root) & (v == 1)
        undecided = (~no_root) & (~simple)
        can_split = undecided & (d < max_depth)
        cluster = undecided & (d >= max_depth)

        # A monotone in-band piece can still end at a (near-)double root: one that sits on a
        # split point (e.g. t = 1/2 exactly) is an end of both neighbouring pieces and the
        # interior extremum of neither. The end value c_0 (or c_n) is the polynomial there and
        # n (c_1 - c_0) / width its derivative, so both lying in the band marks the end as a
        # possible double root; an exact zero there is a root whatever its multiplicity
        # (Descartes counts the open interval only). Such an end becomes a point cluster,
        # merged with the neighbour's.
        dropped = (v == 0) & monotone & ~certain_sign & ~identically_zero & (scale > 0)
        end_lo = dropped & ((c[0] == 0) | ((jnp.abs(c[0]) <= tol) & (jnp.abs(c[1] - c[0]) <= tol)))
        end_hi = dropped & (
            (c[-1] == 0) | ((jnp.abs(c[-1]) <= tol) & (jnp.abs(c[-1] - c[-2]) <= tol))
        )
        point = end_lo | end_hi
        cl_lo = jnp.where(cluster | end_lo, lo, hi)
        cl_hi = jnp.where(cluster | end_hi, hi, lo)
        cluster = cluster | point

        # record a simple bracket or a cluster (merging with a contiguous previous cluster)
        prev = jnp.maximum(count - 1, 0)
        prev_lo, prev_hi = _pick(out_lo, prev), _pick(out_hi, prev)
        merge = cluster & (count > 0) & (_pick(out_kind, prev) == 2) & (prev_hi >= cl_lo)
        record = (simple | cluster) & ~merge
        slot = jnp.where(record, count, prev)
        write = record | merge
        new_lo = jnp.where(merge, prev_lo, jnp.where(simple, lo, cl_lo))
        new_hi = jnp.where(simple, hi, jnp.maximum(cl_hi, jnp.where(merge, prev_hi, cl_hi)))
        out_lo = _put(out_lo, slot, new_lo, write)
        out_hi = _put(out_hi, slot, new_hi, write)
        out_kind = _put(out_kind, slot, jnp.where(simple, 1, 2).astype(jnp.int32), write)
        count = count + record.astype(jnp.int32)

        # pop, and push the two halves (right first so the left is examined next)
        left, right = bz.bern_split(c, 0.5)
        half = 0.5 * width
        sp_pop = sp - 1
        stack_c = _put(stack_c, sp_pop, right, can_split)
        stack_lo = _put(stack_lo, sp_pop, lo + half, can_split)
        stack_d = _put(stack_d, sp_pop, d + 1, can_split)
        idx = jnp.minimum(sp, depth_cap - 1)
        stack_c = _put(stack_c, idx, left, can_split)
        stack_lo = _put(stack_lo, idx, lo, can_split)
        stack_d = _put(stack_d, idx, d + 1, can_split)
        sp = jnp.where(can_split, sp + 1, sp_pop)
        return stack_c, stack_lo, stack_d, sp, out_lo, out_hi, out_kind, count, steps + 1

    state = lax.while_loop(cond, body, init)
    _, _, _, sp, out_lo, out_hi, out_kind, count, steps = state
    complete = sp == 0  # a full output stops the search: not certified complete
    return out_lo, out_hi, out_kind, count, steps, complete

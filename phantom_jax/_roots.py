"""Root-finding helpers: stable quadratic, bracketed Newton-bisection, and real-root isolation
of polynomials in Bernstein form by Descartes' rule of signs with de Casteljau bisection.

The isolation is Vincent / Budan-Fourier in Bernstein form (Lane and Riesenfeld 1981;
Mourrain, Rouillier and Roy, "The Bernstein basis and real root isolation", 2005): the
number of sign variations V of the Bernstein coefficients on an interval bounds the number
of roots there, and V = 0 or 1 is exact. Intervals with V >= 2 are halved.

Static-shape design for jit / vmap: a stackless depth-first walk of the dyadic intervals in
a bounded `lax.while_loop` (see "the bounded depth-first traversal" below); a batch steps
`isolation_step` in the lane schedule of `_schedule.run_lanes` (`Exact.batch_kernel`). Roots
come out in increasing t. Intervals whose coefficients all lie within a roundoff band `tol` of zero without a certified sign change (a double root, or two
roots closer than `min_width`) are subdivided down to `min_width` and then reported as
*clusters* (kind 2), contiguous clusters merged, so that a grazing double root is never
silently dropped.
"""

from __future__ import annotations

import equinox as eqx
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


def _newton_bisect_body(f, xtol, stall_stop: bool = False):
    """One step of bracketed Newton-bisection on state `(a, b, t, done, k)`: `a` the side with
    f <= 0, `b` the other; Newton from `t`, bisection when the Newton point leaves the
    bracket (pbrt-v4 `NewtonBisection`). A lane that is `done` is unchanged.

    `stall_stop` (with `xtol`): a Newton step of at most `xtol` also ends the search at `t`
    when the Newton point is not strictly inside the bracket. Without it such a step (at a
    root reached from one side, `t` is an end of the bracket and the Newton point falls on
    or beyond it) turns into bisection, which then halves the far end down to `xtol`:
    measured on the "general" family, float64, 20.6 steps per root, most of them that
    bisection; with it 6.4 (`Exact`)."""

    def body(state):
        a, b, t, done, k = state
        ft, dft = f(t)
        a_n = jnp.where(ft <= 0, t, a)
        b_n = jnp.where(ft > 0, t, b)
        safe = jnp.where(dft == 0, 1, dft)
        t_newton = t - ft / safe
        inside = (dft != 0) & (t_newton > jnp.minimum(a_n, b_n)) & (t_newton < jnp.maximum(a_n, b_n))
        tn = jnp.where(inside, t_newton, 0.5 * (a_n + b_n))
        if xtol is None:
            conv = jnp.zeros((), bool)
        else:
            conv = (ft == 0) | (jnp.abs(tn - t) <= xtol) | (jnp.abs(b_n - a_n) <= xtol)
            stay = ft == 0
            if stall_stop:
                stalled = (dft != 0) & (jnp.abs(t_newton - t) <= xtol) & ~inside
                conv = conv | stalled
                stay = stay | stalled
            tn = jnp.where(stay, t, tn)
        keep = lambda new, old: jnp.where(done, old, new)
        return (keep(a_n, a), keep(b_n, b), keep(tn, t), done | conv,
                k + (~done).astype(jnp.int32))

    return body


def newton_bisect(f, lo, hi, *, max_iters: int, xtol=None):
    """Bracketed Newton-bisection for a root of scalar `f` in `[lo, hi]`: one loop for both
    uses, a fixed number of steps (`xtol=None`) or until converged.

    Each step tries Newton from the current point and falls back to bisection when the
    Newton point leaves the bracket (pbrt-v4 `NewtonBisection`). With `xtol`, a bounded
    `lax.while_loop` that ends once the Newton step or the bracket is below `xtol`, or `f`
    is exactly 0 (write `xtol` in the dtype of `lo`); a NaN value makes every comparison
    false, so such a lane simply runs to `max_iters`. Without, `max_iters` steps in a
    `lax.fori_loop`, and an exact zero at an end of the bracket wins.

    Orientation: an exact zero at an end of the bracket is treated as the positive side, so
    a sign change inside the bracket is still found; a bracket with no sign change at its
    ends converges towards the end where `|f|` is smaller (a root within roundoff of it).

    **Arguments:**

    - `f`: `t -> (value, derivative)`, scalar.
    - `lo`, `hi`: the bracket.
    - `max_iters`: static number (cap) of steps.
    - `xtol`: absolute tolerance on `t`, or None for the fixed count.

    **Returns:** `(t, value, steps)`, `steps` int32.
    """
    flo, _ = f(lo)
    fhi, _ = f(hi)
    init = newton_start(lo, hi, flo, fhi, oriented=xtol is not None)
    body = _newton_bisect_body(f, xtol)
    if xtol is None:
        _, _, t, _, k = lax.fori_loop(0, max_iters, lambda i, s: body(s), init)
        t = jnp.where(flo == 0, lo, jnp.where(fhi == 0, hi, t))
    else:
        _, _, t, _, k = lax.while_loop(lambda s: newton_running(s, max_iters), body, init)
    ft, _ = f(t)
    return t, ft, k


def newton_start(lo, hi, flo, fhi, *, oriented: bool = True, done=False):
    """The initial state `(a, b, t, done, k)` of `newton_bisect` on `[lo, hi]` from the values
    `flo`, `fhi` of `f` at its ends (for callers that step lanes themselves with
    `newton_step`); `oriented` is `newton_bisect`'s orientation rule with `xtol` (see there),
    False its fixed-count rule. `done` marks a lane that takes no step."""
    if oriented:
        same = (flo > 0) == (fhi > 0)
        # a: the side with f <= 0; without a sign change all steps move one end, so put the
        # end nearer zero where the iterates converge (a if f > 0 throughout, b otherwise)
        swap = jnp.where(same, jnp.where(flo > 0, fhi < flo, fhi > flo), flo > 0)
    else:
        swap = flo > 0
    a = jnp.where(swap, hi, lo)
    b = jnp.where(swap, lo, hi)
    t0 = 0.5 * (lo + hi)
    return (a, b, t0, jnp.asarray(done, bool), jnp.zeros(jnp.shape(done), jnp.int32))


def newton_running(state, max_iters: int):
    """Whether a `newton_start` state still steps (not converged, under `max_iters`)."""
    return (~state[3]) & (state[4] < max_iters)


def newton_step(f, state, xtol, *, stall_stop: bool = False):
    """One step of `newton_bisect` with `xtol` on a `newton_start` state (a lane that is done
    is unchanged); `stall_stop`: see `_newton_bisect_body`."""
    return _newton_bisect_body(f, xtol, stall_stop)(state)


def newton_bisect_tol(f, lo, hi, *, max_iters: int, xtol):
    """`newton_bisect` until converged (kept as the name callers use)."""
    return newton_bisect(f, lo, hi, max_iters=max_iters, xtol=xtol)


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


# --- the bounded depth-first traversal of dyadic intervals -------------------------------
#
# One discipline for every subdivision search in the package (root isolation here, the
# adaptive linearization's boxes): a depth-first walk of the binary tree of dyadic intervals
# [k 2^-d, (k + 1) 2^-d] WITHOUT a stack. The state is two integers, (k, d). Splitting goes
# to the first child, (2k, d + 1) (a near-first walk ranks its nodes in visiting order); leaving a node
# goes to its successor in depth-first order: k + 1, then up one level per trailing zero
# bit of k + 1 (a right child finished means its parent is finished). The walk ends when it
# climbs back to depth 0. The data of a node (Bernstein coefficients, control points) are
# recomputed from the root's by de Casteljau restriction to the node's interval instead of
# being kept on a stack: under vmap a stack of coefficients is (depth x n) live values per
# lane that every step reads and rewrites (a memory pass each), while the restriction is
# ~n^2 flops in registers. The walk visits the same intervals in the same order as a stack
# would, and on the "general" family gives bit-identical brackets (exact and CPA hits
# unchanged on 2048 pairs, float32 and float64); with it and the staged schedule, exact's
# batch runs 6-16x faster (`Exact.batch_kernel`).


def trailing_zeros(x):
    """Number of trailing zero bits of a positive int32 `x`."""
    return lax.population_count((x & -x) - 1)


def dfs_successor(k, depth, split):
    """The next node of the stackless depth-first walk (see above).

    **Arguments:** `k`, `depth`: int32 node, `k` its rank in visiting order at its depth;
    `split`: go to the first child. A walk that visits the nearer child first passes the
    rank (the node index XOR its order bits) and keeps the order bits itself
    (`_linearized.py`).

    **Returns:** `(k, depth, done)`: `done` when the walk has left the root.
    """
    child = 2 * k
    nxt = k + 1
    tz = trailing_zeros(nxt)
    up_k = nxt >> tz
    up_d = depth - tz
    k_new = jnp.where(split, child, up_k)
    d_new = jnp.where(split, depth + 1, up_d)
    done = ~split & (up_d <= 0)
    return k_new, d_new, done


def bern_restrict(c, lo, width):
    """Bernstein coefficients of `c` (on [0, 1]) restricted to `[lo, lo + width]`: the right
    piece of a de Casteljau split at `lo`, then the left piece of that at
    `width / (1 - lo)`. Exact (no rounding of the parameter) when `lo = 0`."""
    _, right = bz.bern_split(c, lo)
    tau = width / jnp.where(lo < 1, 1 - lo, 1)
    left, _ = bz.bern_split(right, tau)
    return left


class Isolation(eqx.Module):
    """State of `isolate_roots`' walk, per lane (batch axis last under vmap)."""

    k: jax.Array  # int32 node index at `depth`
    depth: jax.Array  # int32
    done: jax.Array  # the walk is over (every interval decided)
    count: jax.Array  # brackets recorded
    steps: jax.Array  # intervals examined
    lo: jax.Array  # (max_roots,) brackets
    hi: jax.Array
    kind: jax.Array  # (max_roots,) int32: 1 simple, 2 cluster, 0 unused


def isolation_start(coeffs, max_roots: int, skip=False) -> Isolation:
    """The walk's initial state (at the root); `skip` marks a lane decided in advance (no
    root: a culled pair), which then costs no step."""
    dtype = coeffs.dtype
    z = jnp.zeros((), jnp.int32)
    return Isolation(
        k=z, depth=z, done=jnp.asarray(skip, bool), count=z, steps=z,
        lo=jnp.zeros((max_roots,), dtype), hi=jnp.zeros((max_roots,), dtype),
        kind=jnp.zeros((max_roots,), jnp.int32),
    )


def isolation_running(st: Isolation, max_steps: int):
    max_roots = st.lo.shape[0]
    return (~st.done) & (st.steps < max_steps) & (st.count < max_roots)


def isolation_step(st: Isolation, coeffs, tol, *, max_depth: int, max_steps: int) -> Isolation:
    """One interval of `isolate_roots` (a lane that is no longer running is unchanged).

    `tol` is the absolute roundoff band (`rel_tol * max |coeffs|`).
    """
    dtype = coeffs.dtype
    running = isolation_running(st, max_steps)
    width = jnp.ldexp(jnp.ones((), dtype), -st.depth)
    lo = st.k.astype(dtype) * width
    hi = lo + width
    c = bern_restrict(coeffs, lo, width)
    scale_zero = jnp.max(jnp.abs(coeffs)) == 0
    v = bz.sign_variations(c)
    cmin = jnp.min(c)
    cmax = jnp.max(c)
    identically_zero = cmax - cmin == 0  # constant (incl. zero) polynomial: no crossing
    certain_sign = (cmin > tol) | (cmax < -tol)
    # V = 0 inside the roundoff band: a root is possible only near a local extremum
    # (a near-double root); a monotone piece without a sign change holds none.
    monotone = bz.sign_variations(bz.bern_deriv(c)) == 0
    no_root = certain_sign | identically_zero | scale_zero | ((v == 0) & monotone)
    simple = (~no_root) & (v == 1)
    undecided = (~no_root) & (~simple)
    can_split = undecided & (st.depth < max_depth)
    cluster = undecided & (st.depth >= max_depth)

    # A monotone in-band piece can still end at a (near-)double root: one that sits on a
    # split point (e.g. t = 1/2 exactly) is an end of both neighbouring pieces and the
    # interior extremum of neither. The end value c_0 (or c_n) is the polynomial there and
    # n (c_1 - c_0) / width its derivative, so both lying in the band marks the end as a
    # possible double root; an exact zero there is a root whatever its multiplicity
    # (Descartes counts the open interval only). Such an end becomes a point cluster,
    # merged with the neighbour's.
    dropped = (v == 0) & monotone & ~certain_sign & ~identically_zero & ~scale_zero
    end_lo = dropped & ((c[0] == 0) | ((jnp.abs(c[0]) <= tol) & (jnp.abs(c[1] - c[0]) <= tol)))
    end_hi = dropped & (
        (c[-1] == 0) | ((jnp.abs(c[-1]) <= tol) & (jnp.abs(c[-1] - c[-2]) <= tol))
    )
    point = end_lo | end_hi
    cl_lo = jnp.where(cluster | end_lo, lo, hi)
    cl_hi = jnp.where(cluster | end_hi, hi, lo)
    cluster = cluster | point

    # record a simple bracket or a cluster (merging with a contiguous previous cluster)
    count = st.count
    prev = jnp.maximum(count - 1, 0)
    prev_lo, prev_hi = _pick(st.lo, prev), _pick(st.hi, prev)
    merge = cluster & (count > 0) & (_pick(st.kind, prev) == 2) & (prev_hi >= cl_lo)
    record = (simple | cluster) & ~merge & running
    merge = merge & running
    slot = jnp.where(record, count, prev)
    write = record | merge
    new_lo = jnp.where(merge, prev_lo, jnp.where(simple, lo, cl_lo))
    new_hi = jnp.where(simple, hi, jnp.maximum(cl_hi, jnp.where(merge, prev_hi, cl_hi)))
    out_lo = _put(st.lo, slot, new_lo, write)
    out_hi = _put(st.hi, slot, new_hi, write)
    out_kind = _put(st.kind, slot, jnp.where(simple, 1, 2).astype(jnp.int32), write)

    k, depth, done = dfs_successor(st.k, st.depth, can_split)
    keep = lambda new, old: jnp.where(running, new, old)
    return Isolation(
        k=keep(k, st.k), depth=keep(depth, st.depth), done=st.done | (running & done),
        count=count + record.astype(jnp.int32), steps=st.steps + running.astype(jnp.int32),
        lo=out_lo, hi=out_hi, kind=out_kind,
    )


def isolate_roots(coeffs, *, max_roots: int, max_depth: int, max_steps: int, rel_tol, skip=False):
    """Isolate the real roots in [0, 1] of a polynomial given by Bernstein coefficients.

    The stackless depth-first walk above, left half first, in a bounded `lax.while_loop`
    (`isolation_start` / `isolation_step` are the same walk, one interval at a time, for
    callers that schedule lanes themselves).

    **Arguments:**

    - `coeffs`: `(n + 1,)` Bernstein coefficients on [0, 1].
    - `max_roots`: static capacity of the output (n is a safe choice).
    - `max_depth`: static maximum bisection depth (at most 30); intervals narrower than
      `2**-max_depth` that are still undecided are reported as clusters.
    - `max_steps`: static cap on the number of intervals examined.
    - `rel_tol`: roundoff band relative to `max |coeffs|`; coefficients within it count as
      possibly zero when deciding that an interval holds no root.
    - `skip`: the lane is known to hold no root (examines nothing).

    **Returns:** `(lo, hi, kind, count, steps, complete)`: brackets `(max_roots,)` in
    increasing order, `kind` 1 = one certified simple root (sign change), 2 = a cluster
    (near-double root, no certified sign change; possibly of zero width `lo == hi` when it
    sits on a split point), 0 = unused slot; `count` roots found; `steps` intervals
    examined; and `complete` False when `max_steps` or `max_roots` cut the search short.
    """
    if not 0 <= max_depth <= 30:
        raise ValueError(f"isolate_roots: max_depth must be in [0, 30], got {max_depth}")
    tol = rel_tol * jnp.max(jnp.abs(coeffs))
    st = isolation_start(coeffs, max_roots, skip)
    st = lax.while_loop(
        lambda s: isolation_running(s, max_steps),
        lambda s: isolation_step(s, coeffs, tol, max_depth=max_depth, max_steps=max_steps),
        st,
    )
    return st.lo, st.hi, st.kind, st.count, st.steps, st.done


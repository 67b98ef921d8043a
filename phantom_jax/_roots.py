"""Root-finding helpers: stable quadratic, bracketed Newton-bisection, and real-root isolation
of polynomials in Bernstein form by Descartes' rule of signs with de Casteljau bisection.

The isolation is Vincent / Budan-Fourier in Bernstein form (Lane and Riesenfeld 1981;
Mourrain, Rouillier and Roy, "The Bernstein basis and real root isolation", 2005): the
number of sign variations V of the Bernstein coefficients on an interval bounds the number
of roots there, and V = 0 or 1 is exact. Intervals with V >= 2 are halved.

Static-shape design for jit / vmap: a stackless depth-first walk of the dyadic intervals in
a bounded `lax.while_loop` (see "the bounded depth-first traversal" below); a batch steps
`isolation_step` on its batch-minor arrays in the lane schedule of `_schedule.run_lanes`
(`Exact.batch_kernel`, `CPA.batch_kernel`). Roots
come out in increasing t. Intervals whose coefficients all lie within a roundoff band `tol` of zero without a certified sign change (a double root, or two
roots closer than `min_width`) are subdivided down to `min_width` and then reported as
*clusters* (kind 2), contiguous clusters merged, so that a grazing double root is never
silently dropped.
"""

from __future__ import annotations

import functools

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
        # end nearer zero where the iterates converge: a if f > 0 throughout (every step
        # moves b), b otherwise (every step moves a). Either way hi is that end exactly when
        # fhi < flo for f > 0 and when fhi > flo for f <= 0, i.e. swap (a = hi, b = lo) when
        # fhi < flo in both cases. (Until 2026-12-21 the f <= 0 case had it the wrong way
        # round and converged to the end farther from zero: exact missed a float32 hit whose
        # root lay 3 ulps inside its bracket, where f's roundoff hid the sign change.)
        swap = jnp.where(same, fhi < flo, flo > 0)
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
    `width / (1 - lo)`. Exact (no rounding of the parameter) when `lo = 0`. The split at
    `lo` is `_right_piece`, so the first coefficient, the value at `lo`, is `bern_at(c, lo)`.

    `c` is a sequence of the n + 1 coefficients, each an array of the lanes' shape (or an
    `(n + 1, ...)` array, read row by row); the result is a list of the same length. Written
    on the coefficients one by one, so that a batch of lanes stays elementwise (a
    structure of arrays: no small coefficient axis for XLA to lay out and transpose; the
    adaptive linearization's cubic boxes and the exact method's isolation both use it)."""
    right = _right_piece(c, lo)
    n = len(right) - 1
    tau = width / jnp.where(lo < 1, 1 - lo, 1)
    u = 1 - tau
    b, left = right, [right[0]]
    for _ in range(n):  # the split at tau; its left edge is the piece
        b = [u * b[i] + tau * b[i + 1] for i in range(len(b) - 1)]
        left.append(b[0])
    return left


def _lerp(a, b, x):
    """(1 - x) a + x b as a + x (b - a): one product, so that XLA, which contracts a product
    and a sum into a fused multiply-add where its fusions allow, has one way to round it.
    With u a + x b (two products, either of which may be contracted) the value of a
    polynomial at a split point came out with different bits from `bern_at` and from the
    restriction's split, in the fusions of the isolation walk (`_decide`: 1-7 of 65536
    random polynomials with a root there lost it); with this form none did (0 of 65536
    in eight seeded settings, both XLA CPU emitters). Measured, not guaranteed by XLA."""
    return a + x * (b - a)


def _right_piece(c, x):
    """The coefficients of `c` (a sequence of n + 1 lane arrays) on [x, 1]: the right edge
    of the de Casteljau triangle at `x`, its steps `_lerp`s."""
    b = [c[i] for i in range(len(c))]
    right = [b[-1]]
    while len(b) > 1:
        b = [_lerp(b[i], b[i + 1], x) for i in range(len(b) - 1)]
        right.append(b[-1])
    return right[::-1]


def bern_at(c, x):
    """The value at `x` of the Bernstein polynomial `c` (on [0, 1]): the apex of the de
    Casteljau triangle of `bern_restrict`'s split at `lo = x`, computed by the same function
    (`_right_piece`), so that both give it the same operations. (`_bezier.bern_eval` is the
    same evaluation on a stacked array with two products a step, u a + x b: it may round
    differently from the split, so the walk does not use it.)"""
    return _right_piece(c, x)[0]


def isolation_band(coeffs, rel_tol):
    """The absolute roundoff band `rel_tol * max |coeffs|` of the walk (`isolate_roots`),
    for `coeffs` `(n + 1, *lanes)`: the maximum over the coefficients written out, so that
    a batch-minor batch stays elementwise (`CPA.batch_kernel`)."""
    size = functools.reduce(jnp.maximum, [jnp.abs(coeffs[i]) for i in range(len(coeffs))])
    return rel_tol * size


class Isolation(eqx.Module):
    """State of `isolate_roots`' walk. Lane-generic: every field has the lanes' shape (`()`
    for one lane, `(B,)` for a batch), the brackets a leading slot axis before it."""

    k: jax.Array  # int32 node index at `depth`
    depth: jax.Array  # int32
    code: jax.Array  # int32 decision bits of the node (k, depth) (`_decide`)
    done: jax.Array  # the walk is over (every interval decided)
    count: jax.Array  # brackets recorded
    steps: jax.Array  # intervals examined
    lo: jax.Array  # (max_roots, *lanes) brackets, but for the latest (`isolation_brackets`)
    hi: jax.Array
    kind: jax.Array  # (max_roots, *lanes) int32: 1 simple, 2 cluster, 0 unused
    last_lo: jax.Array  # the latest bracket (slot count - 1), written into its row a step later
    last_hi: jax.Array
    last_kind: jax.Array


# decision bits of one node of the walk (`_decide`)
_SIMPLE, _UNDECIDED, _END_LO, _END_HI = 1, 2, 4, 8


def _decide(coeffs, tol, k, depth):
    """The decision on the dyadic interval `(k, depth)` of the walk, as int32 bits:
    `_SIMPLE` (one certified sign change: a bracket), `_UNDECIDED` (split it, or a cluster
    at the depth limit), `_END_LO` / `_END_HI` (no root inside, but a possible double root
    at that end: a point cluster); 0 (no root) otherwise.

    `coeffs`: the n + 1 coefficients on [0, 1] (lane arrays); `tol` the absolute roundoff
    band. Elementwise over the lanes, the interval's coefficients written out one by one
    (`bern_restrict`)."""
    dtype = coeffs[0].dtype
    width = jnp.ldexp(jnp.ones((), dtype), -depth)
    lo = k.astype(dtype) * width
    c = bern_restrict(coeffs, lo, width)
    # The sign tests read the value at the right end as `bern_at` gives it: the same bits
    # as the c_0 of the next interval, which shares the end. The restriction's own c_n is
    # that value along another path (the split at tau), and with a simple root within
    # roundoff of the split point the two could round to opposite signs, so that neither
    # interval held the sign change (exact float32 missed "hits" pair 23433 of 32768, seed
    # 0, root at t = 0.7499998; 20 of 16384 random polynomials with such a root in
    # tests/test_helpers.py, 0 now). The shape tests (monotone, the end slopes) read the
    # restriction's coefficients, which are consistent with each other.
    ends = c[:-1] + [bern_at(coeffs, lo + width)]
    scale_zero = functools.reduce(jnp.maximum, [jnp.abs(x) for x in coeffs]) == 0
    v = bz.sign_variations(ends)
    cmin = functools.reduce(jnp.minimum, ends)
    cmax = functools.reduce(jnp.maximum, ends)
    identically_zero = cmax - cmin == 0  # constant (incl. zero) polynomial: no crossing
    certain_sign = (cmin > tol) | (cmax < -tol)
    # V = 0 inside the roundoff band: a root is possible only near a local extremum
    # (a near-double root); a monotone piece without a sign change holds none. (The
    # derivative's coefficients are n times these differences: the same signs.)
    monotone = bz.sign_variations([c[i + 1] - c[i] for i in range(len(c) - 1)]) == 0
    no_root = certain_sign | identically_zero | scale_zero | ((v == 0) & monotone)
    simple = (~no_root) & (v == 1)
    undecided = (~no_root) & (~simple)
    # A monotone in-band piece can still end at a (near-)double root: one that sits on a
    # split point (e.g. t = 1/2 exactly) is an end of both neighbouring pieces and the
    # interior extremum of neither. The end value c_0 (or c_n) is the polynomial there and
    # n (c_1 - c_0) / width its derivative, so both lying in the band marks the end as a
    # possible double root; an exact zero there is a root whatever its multiplicity
    # (Descartes counts the open interval only). Such an end becomes a point cluster,
    # merged with the neighbour's.
    dropped = (v == 0) & monotone & ~certain_sign & ~identically_zero & ~scale_zero
    end_lo = dropped & ((ends[0] == 0) | ((jnp.abs(ends[0]) <= tol) & (jnp.abs(c[1] - c[0]) <= tol)))
    end_hi = dropped & (
        (ends[-1] == 0) | ((jnp.abs(ends[-1]) <= tol) & (jnp.abs(c[-1] - c[-2]) <= tol))
    )
    bit = lambda b, v: jnp.where(b, jnp.int32(v), jnp.int32(0))
    return bit(simple, _SIMPLE) | bit(undecided, _UNDECIDED) | bit(end_lo, _END_LO) | bit(end_hi, _END_HI)


def isolation_start(coeffs, tol, max_roots: int, skip=False) -> Isolation:
    """The walk's initial state (at the root, decided) for `coeffs` `(n + 1, *lanes)` and
    the absolute roundoff band `tol` (the lanes' shape); `skip` marks a lane decided in
    advance (no root: a culled pair), which then costs no step."""
    dtype = coeffs.dtype
    shape = coeffs.shape[1:]
    z = jnp.zeros(shape, jnp.int32)
    return Isolation(
        k=z, depth=z, code=_decide([coeffs[i] for i in range(len(coeffs))], tol, z, z),
        done=jnp.broadcast_to(jnp.asarray(skip, bool), shape), count=z, steps=z,
        lo=jnp.zeros((max_roots,) + shape, dtype), hi=jnp.zeros((max_roots,) + shape, dtype),
        kind=jnp.zeros((max_roots,) + shape, jnp.int32),
        last_lo=jnp.zeros(shape, dtype), last_hi=jnp.zeros(shape, dtype), last_kind=z,
    )


def _rows_with_last(st: Isolation):
    """The bracket rows with the latest bracket written into its slot (idempotent)."""
    at = st.count - 1
    put = lambda rows, v: [jnp.where(at == j, v, r) for j, r in enumerate(rows)]
    return put(list(st.lo), st.last_lo), put(list(st.hi), st.last_hi), put(list(st.kind), st.last_kind)


def isolation_brackets(st: Isolation):
    """`(lo, hi, kind)`, each `(max_roots, *lanes)`: the walk's brackets (`isolate_roots`)."""
    return tuple(jnp.stack(rows) for rows in _rows_with_last(st))


def isolation_running(st: Isolation, max_steps: int):
    max_roots = st.lo.shape[0]
    return (~st.done) & (st.steps < max_steps) & (st.count < max_roots)


def isolation_step(
    st: Isolation, coeffs, tol, *, max_depth: int, max_steps: int, absorb: int = 0
) -> Isolation:
    """One interval of `isolate_roots` (a lane that is no longer running is unchanged): the
    decision on the current node, made when the walk reached it (`st.code`), is applied
    (a bracket recorded, the walk moved on), then the next node is decided.

    `coeffs` `(n + 1, *lanes)` (or a sequence of the n + 1 lane arrays), `tol` the absolute
    roundoff band (`isolation_band`) of the lanes' shape. Lane-generic: called on a
    batch-minor batch directly (`Exact.batch_kernel`, `CPA.batch_kernel`), every operation
    is elementwise over the lanes. A lane that is not running keeps its brackets, walk and
    decision (its latest bracket may reach its row, which `isolation_brackets` would write
    anyway).

    Why the decision is carried from one step to the next: XLA CPU emits one loop fusion per
    field of the state a step writes and copies the elementwise expression each field
    depends on into its fusion, so a decision computed and applied in the same step (the
    walk's first form) had its de Casteljau restriction evaluated once for each of the ~35
    fields (30 bracket slots) that it decides. Carried, it is one int32 field, computed in
    one fusion, and the fields that apply it read it from memory; likewise the latest
    bracket (`last_*`) reaches its slot row a step later. Measured on 65536 "general"
    float32 pairs (2-core CPU, every lane stepped 16 times, `_prepare` timed apart): the
    vmapped first form 425 ns per lane-step (62 loop fusions per step); lane-generic
    without vmap 414-452 ns (39 fusions, the restriction copied into most, ~2700
    elementwise operations per step); with the decision carried 147 ns; with the latest
    bracket carried too 26 ns (44 fusions, ~790 operations, 514 of them the decision).
    `Exact`'s isolation stage 434 -> 92 ms on those pairs; `pj.intersect(..., "exact")`
    1.09e5 -> 2.93e5 pairs/s float32, 1.48e5 -> 2.47e5 float64, CPA (then `isolate_roots`
    under vmap) 1.38x (interleaved in one process, load 0.6-1.6).
    """
    coeffs = [coeffs[i] for i in range(len(coeffs))]
    dtype = coeffs[0].dtype
    running = isolation_running(st, max_steps)
    code = st.code
    simple = (code & _SIMPLE) != 0
    undecided = (code & _UNDECIDED) != 0
    end_lo = (code & _END_LO) != 0
    end_hi = (code & _END_HI) != 0
    width = jnp.ldexp(jnp.ones((), dtype), -st.depth)
    lo = st.k.astype(dtype) * width
    hi = lo + width
    can_split = undecided & (st.depth < max_depth)
    cluster = undecided & (st.depth >= max_depth)
    point = end_lo | end_hi
    cl_lo = jnp.where(cluster | end_lo, lo, hi)
    cl_hi = jnp.where(cluster | end_hi, hi, lo)
    cluster = cluster | point

    # record a simple bracket or a cluster (merging with a contiguous previous cluster). The
    # latest bracket is kept in `last_*` and reaches its row one step later (that row's
    # write then reads only the state), so no row's fusion repeats the logic below.
    rows_lo, rows_hi, rows_kind = _rows_with_last(st)
    count = st.count
    new_lo = jnp.where(simple, lo, cl_lo)
    new_hi = jnp.where(simple, hi, cl_hi)
    touches = (count > 0) & (st.last_hi >= new_lo)
    merge = cluster & touches & (st.last_kind == 2)
    if absorb:
        # brackets that touch merge into one cluster when either is a cluster and the merged
        # bracket spans at most `absorb` intervals of the depth limit: the sign
        # changes that roundoff splits off a near-double root then cost no slots of their
        # own, while a simple bracket next to a wide cluster (one whose coarse interval has
        # both ends in the band) keeps its certified root.
        span = jnp.maximum(new_hi, st.last_hi) - st.last_lo
        narrow = span <= jnp.ldexp(jnp.asarray(absorb, dtype), -max_depth)
        merge = merge | (touches & (cluster | (st.last_kind == 2)) & narrow)
    record = (simple | cluster) & ~merge & running
    merge = merge & running
    last_lo = jnp.where(record, new_lo, st.last_lo)
    last_hi = jnp.where(record, new_hi, jnp.where(merge, jnp.maximum(new_hi, st.last_hi), st.last_hi))
    last_kind = jnp.where(
        record, jnp.where(simple, 1, 2), jnp.where(merge, 2, st.last_kind)
    ).astype(jnp.int32)

    k, depth, done = dfs_successor(st.k, st.depth, can_split)
    keep = lambda new, old: jnp.where(running, new, old)
    k, depth = keep(k, st.k), keep(depth, st.depth)
    return Isolation(
        k=k, depth=depth, code=keep(_decide(coeffs, tol, k, depth), code),
        done=st.done | (running & done),
        count=count + record.astype(jnp.int32), steps=st.steps + running.astype(jnp.int32),
        lo=jnp.stack(rows_lo), hi=jnp.stack(rows_hi), kind=jnp.stack(rows_kind),
        last_lo=last_lo, last_hi=last_hi, last_kind=last_kind,
    )


def isolate_roots(
    coeffs, *, max_roots: int, max_depth: int, max_steps: int, rel_tol, skip=False, absorb=0
):
    """Isolate the real roots in [0, 1] of a polynomial given by Bernstein coefficients.

    The stackless depth-first walk above, left half first, in a bounded `lax.while_loop`
    (`isolation_start` / `isolation_step` are the same walk, one interval at a time, for
    callers that schedule lanes themselves).

    **Arguments:**

    - `coeffs`: `(n + 1,)` Bernstein coefficients on [0, 1].
    - `max_roots`: static capacity of the output (n holds every simple root; clusters,
      which roundoff can split around a near-double root, may need more).
    - `max_depth`: static maximum bisection depth (at most 30); intervals narrower than
      `2**-max_depth` that are still undecided are reported as clusters.
    - `max_steps`: static cap on the number of intervals examined.
    - `rel_tol`: roundoff band relative to `max |coeffs|`; coefficients within it count as
      possibly zero when deciding that an interval holds no root.
    - `skip`: the lane is known to hold no root (examines nothing).
    - `absorb`: static int; touching brackets, one of them a cluster, merge into one cluster
      while the merged bracket spans at most `absorb` intervals of width `2**-max_depth`,
      so that the sign changes roundoff splits off a near-double root do not fill the
      slots. 0 (default): only touching clusters merge.

    **Returns:** `(lo, hi, kind, count, steps, complete)`: brackets `(max_roots,)` in
    increasing order, `kind` 1 = one certified simple root (sign change), 2 = a cluster
    (near-double root, no certified sign change; possibly of zero width `lo == hi` when it
    sits on a split point), 0 = unused slot; `count` roots found; `steps` intervals
    examined; and `complete` False when `max_steps` or `max_roots` cut the search short.
    """
    if not 0 <= max_depth <= 30:
        raise ValueError(f"isolate_roots: max_depth must be in [0, 30], got {max_depth}")
    tol = isolation_band(coeffs, rel_tol)
    st = isolation_start(coeffs, tol, max_roots, skip)
    st = lax.while_loop(
        lambda s: isolation_running(s, max_steps),
        lambda s: isolation_step(
            s, coeffs, tol, max_depth=max_depth, max_steps=max_steps, absorb=absorb
        ),
        st,
    )
    lo, hi, kind = isolation_brackets(st)
    return lo, hi, kind, st.count, st.steps, st.done


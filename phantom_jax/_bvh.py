"""A primitive-generic wide BVH: built in numpy, traversed inside `jax.jit`.

This is the core that `pj.Scene` / `pj.trace` use for curves and that other primitives
(triangles) reuse unchanged:

```python
bvh = Bvh.build(lo, hi)                     # lo, hi: (R, 3) boxes; prim=(R,) int, optional
best = closest_hits(bvh, o, d, tmin, tmax, pair_fn)
#   o, d (N, 3); tmin, tmax (N,)
#   pair_fn(o (3, B), d (3, B), tmin (B,), tmax (B,), prim (B,) int32)
#       -> (hit (B,) bool, s (B,) float, payload: pytree of arrays with the batch LAST)
#   best: ClosestHits with hit (N,), s (N,), prim (N,) int32 (-1 on a miss),
#         payload (the winning pair's payload, batch last; zeros on a miss),
#         pair_tests (N,) int32, node_visits (N,) int32
```

A lane of `pair_fn` whose pair is padding gets an empty interval (`tmin > tmax`); its hit
is ignored whatever it returns, so `pair_fn` may (and `pj.intersect`'s guarded kernel does)
reject it at once. The closest hit is the smallest `s` among hits; ties go to the lower
`prim`.

**Build (numpy, on the host).** The build is a handful of vectorised passes (a sort and
reductions), which numpy runs at memory speed on one core and XLA would compile anew for
every scene size; it runs once per scene, outside `jit`. Steps: Morton codes (21 bits per
axis) of the box centres, a stable argsort, leaves of `leaf_size` consecutive boxes, then a
complete `width`-wide tree by grouping consecutive nodes level by level (a linear BVH:
Lauterbach et al. 2009, widened). Boxes are rounded outward to the scene dtype and padded
by a few ulps of the scene's magnitude, so a float32 slab test never cuts a hit off.
Boxes that are not finite (NaN / Inf control points) are dropped: such a curve cannot be
hit (`pj.intersect` gives it `hit=False`), so the closest hit is unchanged.

A node stores its `width` children's boxes (`node_lo`, `node_hi`: `(nodes, width, 3)`) and
their ids (`node_child`: `>= 0` an inner node, `< 0` leaf `-(id + 1)`, `EMPTY` an unused
slot). `leaf_prim` `(leaves, leaf_size)` holds primitive ids, `-1` padding.

**Traversal (how XLA executes it).** The iterative pair kernels must not run inside a
per-ray loop over the tree (a vmapped while loop runs every lane until the slowest finishes,
and the kernel's own loops multiply that). So the work is split in rounds:

1. box-only traversal: all rays of a chunk step together; a step pops one node per ray from
   a fixed-size per-ray stack (`depth * (width - 1) + 1` entries, each with its entry
   distance), tests its `width` child boxes against `[tmin, min(tmax, best)]`, pushes the
   inner children nearest-on-top and appends the leaf children to a per-ray candidate
   buffer of `buffer` leaves. The step loop runs until every ray has an empty stack or a
   full buffer.
2. the candidates of all rays (ray, prim) are compacted into one flat batch
   (`jnp.nonzero(..., size=...)`) and `pair_fn` runs on slices of `kernel_batch` pairs;
   after each slice the per-ray best is updated by scatter-min (`s`, then the lowest prim
   with that `s`), and candidates whose leaf box starts beyond the new best are skipped.
3. traversal resumes with the shrunk bound; rounds repeat until every stack is empty.

Shapes are fixed (ray chunk, stack, buffer, kernel batch), so one compile per
(chunk size, scene shape, dtype, method).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

EMPTY = np.iinfo(np.int32).max
_PUSH = "scatter"  # how children are pushed: "scatter" or "select" (measured in docs/scenes.md)


# --- build (numpy) ---------------------------------------------------------------------------


def _spread21(x: np.ndarray) -> np.ndarray:
    """Insert two zero bits between the low 21 bits of x (uint64)."""
    x = x.astype(np.uint64) & np.uint64(0x1FFFFF)
    for shift, mask in (
        (32, 0x1F00000000FFFF),
        (16, 0x1F0000FF0000FF),
        (8, 0x100F00F00F00F00F),
        (4, 0x10C30C30C30C30C3),
        (2, 0x1249249249249249),
    ):
        x = (x | (x << np.uint64(shift))) & np.uint64(mask)
    return x


def morton_codes(centres: np.ndarray) -> np.ndarray:
    """63-bit Morton codes of points (R, 3) in their bounding box."""
    lo = centres.min(axis=0)
    ext = np.maximum(centres.max(axis=0) - lo, 1e-300)
    q = np.clip(((centres - lo) / ext) * (2**21 - 1), 0, 2**21 - 1).astype(np.uint64)
    return (_spread21(q[:, 0]) << np.uint64(2)) | (_spread21(q[:, 1]) << np.uint64(1)) | _spread21(q[:, 2])


def _round_out(lo: np.ndarray, hi: np.ndarray, dtype):
    """Boxes in `dtype`, rounded outward and padded by a few ulps of the scene magnitude."""
    dtype = np.dtype(dtype)
    finite = np.isfinite(lo) & np.isfinite(hi)
    mag = float(np.max(np.abs(np.where(finite, lo, 0.0)), initial=0.0))
    mag = max(mag, float(np.max(np.abs(np.where(finite, hi, 0.0)), initial=0.0)), 1e-30)
    pad = 16 * np.finfo(dtype).eps * mag
    lo_c = (lo - pad).astype(dtype)
    hi_c = (hi + pad).astype(dtype)
    lo_c = np.where(lo_c.astype(np.float64) > lo - pad, np.nextafter(lo_c, dtype.type(-np.inf)), lo_c)
    hi_c = np.where(hi_c.astype(np.float64) < hi + pad, np.nextafter(hi_c, dtype.type(np.inf)), hi_c)
    return lo_c, hi_c


class Bvh(eqx.Module):
    """A `width`-wide BVH over `R` boxes (see the module docstring for the layout)."""

    node_lo: jax.Array  # (nodes, W, 3) child boxes
    node_hi: jax.Array
    node_child: jax.Array  # (nodes, W) int32
    leaf_prim: jax.Array  # (leaves, L) int32, -1 padding
    depth: int = eqx.field(static=True)  # inner levels (root = 1)
    width: int = eqx.field(static=True)
    leaf_size: int = eqx.field(static=True)

    @property
    def stack_size(self) -> int:
        return self.depth * (self.width - 1) + 1

    @classmethod
    def build(cls, lo, hi, prim=None, *, width: int = 4, leaf_size: int = 4, dtype=None) -> "Bvh":
        """Build from boxes `lo`, `hi` `(R, 3)`; `prim` `(R,)` maps a box to its primitive
        id (default `arange(R)`; several boxes may name one primitive, e.g. split bounds)."""
        lo = np.asarray(lo, np.float64)
        hi = np.asarray(hi, np.float64)
        if lo.ndim != 2 or lo.shape[1] != 3 or hi.shape != lo.shape:
            raise ValueError(f"lo and hi must both have shape (R, 3); got {lo.shape}, {hi.shape}")
        if width < 2 or leaf_size < 1:
            raise ValueError(f"need width >= 2 and leaf_size >= 1; got {width}, {leaf_size}")
        dtype = np.dtype(dtype or np.float32)
        prim = np.arange(len(lo), dtype=np.int32) if prim is None else np.asarray(prim, np.int32)
        keep = np.all(np.isfinite(lo) & np.isfinite(hi) & (lo <= hi), axis=1)
        lo, hi, prim = lo[keep], hi[keep], prim[keep]
        r = len(lo)
        if r:
            order = np.argsort(morton_codes(0.5 * (lo + hi)), kind="stable")
            lo, hi, prim = lo[order], hi[order], prim[order]
        # leaves: leaf_size consecutive boxes
        n_leaf = max(1, -(-r // leaf_size))
        pad = n_leaf * leaf_size - r
        leaf_prim = np.concatenate([prim, np.full(pad, -1, np.int32)]).reshape(n_leaf, leaf_size)
        big = np.full((pad, 3), np.inf)
        box_lo = np.concatenate([lo, big]).reshape(n_leaf, leaf_size, 3).min(axis=1)
        box_hi = np.concatenate([hi, -big]).reshape(n_leaf, leaf_size, 3).max(axis=1)
        ids = -(np.arange(n_leaf, dtype=np.int64) + 1)
        if r == 0:
            ids[:] = EMPTY
        # inner levels, bottom up, grouping `width` consecutive nodes
        levels = []
        while True:
            n = len(ids)
            g = -(-n // width)
            p = g * width - n
            c_lo = np.concatenate([box_lo, np.full((p, 3), np.inf)]).reshape(g, width, 3)
            c_hi = np.concatenate([box_hi, np.full((p, 3), -np.inf)]).reshape(g, width, 3)
            c_id = np.concatenate([ids, np.full(p, EMPTY)]).reshape(g, width)
            levels.append((c_lo, c_hi, c_id))
            box_lo, box_hi = c_lo.min(axis=1), c_hi.max(axis=1)
            ids = np.arange(g, dtype=np.int64)  # renumbered below
            if g == 1:
                break
        # root level first: offsets of each level in the flat node array
        levels = levels[::-1]
        sizes = [len(lv[2]) for lv in levels]
        offs = np.cumsum([0] + sizes)
        n_lo, n_hi, n_id = [], [], []
        for k, (c_lo, c_hi, c_id) in enumerate(levels):
            c_id = c_id.copy()
            if k + 1 < len(levels):  # children are inner nodes of level k + 1
                inner = c_id != EMPTY
                c_id[inner] += offs[k + 1]
            n_lo.append(c_lo), n_hi.append(c_hi), n_id.append(c_id)
        n_lo, n_hi = _round_out(np.concatenate(n_lo), np.concatenate(n_hi), dtype)
        empty = np.concatenate(n_id) == EMPTY
        n_lo[empty], n_hi[empty] = np.inf, -np.inf
        return cls(
            node_lo=jnp.asarray(n_lo),
            node_hi=jnp.asarray(n_hi),
            node_child=jnp.asarray(np.concatenate(n_id).astype(np.int32)),
            leaf_prim=jnp.asarray(leaf_prim),
            depth=len(levels),
            width=width,
            leaf_size=leaf_size,
        )


# --- traversal (jax) ---------------------------------------------------------------------------


class ClosestHits(eqx.Module):
    hit: jax.Array
    s: jax.Array
    prim: jax.Array
    payload: object
    pair_tests: jax.Array
    node_visits: jax.Array


def _slab(lo, hi, o, inv, t0, t1, eps):
    """Entry / exit distances of rays (N, 1, 3) into boxes (N, W, 3), clipped to [t0, t1]."""
    a = (lo - o) * inv
    b = (hi - o) * inv
    tn = jnp.max(jnp.minimum(a, b), axis=-1)
    tf = jnp.min(jnp.maximum(a, b), axis=-1)
    # widen by a few ulps (robust slab test; the boxes are padded too)
    tn = tn - 4 * eps * jnp.abs(tn)
    tf = tf + 4 * eps * jnp.abs(tf)
    tn = jnp.maximum(tn, t0[:, None])
    tf = jnp.minimum(tf, t1[:, None])
    return tn, tf, tn <= tf


def closest_hits(bvh: Bvh, o, d, tmin, tmax, pair_fn, *, buffer: int = 16,
                 kernel_batch: int | None = None, shrink_tmax: bool = False,
                 push: str = _PUSH) -> ClosestHits:
    """Closest hit per ray over the primitives of `bvh` (one chunk of rays, inside jit).

    **Arguments:**

    - `o`, `d`: `(N, 3)`; `tmin`, `tmax`: `(N,)`.
    - `pair_fn`: see the module docstring.
    - `buffer`: candidate leaves per ray per round (at least `bvh.width`).
    - `kernel_batch`: pairs per `pair_fn` call (default `N * buffer * leaf_size / 4`).
    - `shrink_tmax`: pass each pair `tmax = min(tmax, best s so far)` instead of the ray's
      `tmax`. Faster for iterative kernels, but an approximate kernel may then return a hit
      on a curve that it misses with the ray's full interval, so the answer can differ from
      the brute-force minimum; off by default (the candidates are pruned by their box entry
      distance either way, which is exact).
    """
    n = o.shape[0]
    dtype = o.dtype
    W, L, K, S = bvh.width, bvh.leaf_size, max(buffer, bvh.width), bvh.stack_size
    P = n * K * L
    cap = kernel_batch or max(1, P // 4)
    cap = min(cap, P)
    eps = jnp.finfo(dtype).eps
    tiny = jnp.asarray(1e-30, dtype)
    inv = 1.0 / jnp.where(jnp.abs(d) < tiny, jnp.where(d < 0, -tiny, tiny), d)
    o3, inv3 = o[:, None, :], inv[:, None, :]
    rows = jnp.arange(n)
    ok_ray = jnp.all(jnp.isfinite(o) & jnp.isfinite(d), axis=1) & (tmin <= tmax)
    inf = jnp.asarray(jnp.inf, dtype)

    # payload structure from one abstract evaluation
    shp = jax.eval_shape(
        pair_fn,
        jax.ShapeDtypeStruct((3, cap), dtype),
        jax.ShapeDtypeStruct((3, cap), dtype),
        jax.ShapeDtypeStruct((cap,), dtype),
        jax.ShapeDtypeStruct((cap,), dtype),
        jax.ShapeDtypeStruct((cap,), jnp.int32),
    )[2]
    payload0 = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape[:-1] + (n,), x.dtype), shp)

    stack = jnp.zeros((n, S), jnp.int32)
    stack_t = jnp.full((n, S), -inf, dtype)
    sp = jnp.where(ok_ray, 1, 0).astype(jnp.int32)
    best_s = jnp.full((n,), inf, dtype)
    best_p = jnp.full((n,), -1, jnp.int32)
    tests = jnp.zeros((n,), jnp.int32)
    visits = jnp.zeros((n,), jnp.int32)
    slot = jnp.arange(S)
    kslot = jnp.arange(K)

    def bound(best_s):
        return jnp.minimum(tmax, best_s)

    def step(c):
        stack, stack_t, sp, buf, buf_t, cnt, best_s, visits = c
        active = (sp > 0) & (cnt <= K - W)
        top = jnp.maximum(sp - 1, 0)
        node = jnp.take_along_axis(stack, top[:, None], axis=1)[:, 0]
        nt = jnp.take_along_axis(stack_t, top[:, None], axis=1)[:, 0]
        t1 = bound(best_s)
        act = active & (nt <= t1)
        sp = sp - active.astype(jnp.int32)
        visits = visits + act.astype(jnp.int32)
        node = jnp.where(act, node, 0)
        child = bvh.node_child[node]
        tn, tf, h = _slab(bvh.node_lo[node], bvh.node_hi[node], o3, inv3, tmin, t1, eps)
        h = h & act[:, None] & (child != EMPTY)
        leaf = h & (child < 0)
        inner = h & (child >= 0)
        # inner children: nearest on top (pushed last); ties by slot
        j = jnp.arange(W)
        farther = (tn[:, None, :] > tn[:, :, None]) | (
            (tn[:, None, :] == tn[:, :, None]) & (j[None, None, :] < j[None, :, None])
        )
        pos = sp[:, None] + jnp.sum(farther & inner[:, None, :], axis=-1)
        lpos = cnt[:, None] + jnp.cumsum(leaf, axis=1) - 1
        if push == "scatter":
            r2 = jnp.broadcast_to(rows[:, None], (n, W))
            pos = jnp.where(inner, pos, S)
            stack = stack.at[r2, pos].set(child, mode="drop")
            stack_t = stack_t.at[r2, pos].set(tn, mode="drop")
            lpos = jnp.where(leaf, lpos, K)
            buf = buf.at[r2, lpos].set(-(child + 1), mode="drop")
            buf_t = buf_t.at[r2, lpos].set(tn, mode="drop")
        else:
            for k in range(W):
                put = inner[:, k, None] & (slot[None, :] == pos[:, k, None])
                stack = jnp.where(put, child[:, k, None], stack)
                stack_t = jnp.where(put, tn[:, k, None], stack_t)
                putl = leaf[:, k, None] & (kslot[None, :] == lpos[:, k, None])
                buf = jnp.where(putl, -(child[:, k, None] + 1), buf)
                buf_t = jnp.where(putl, tn[:, k, None], buf_t)
        sp = sp + jnp.sum(inner, axis=1).astype(jnp.int32)
        cnt = cnt + jnp.sum(leaf, axis=1).astype(jnp.int32)
        return stack, stack_t, sp, buf, buf_t, cnt, best_s, visits

    def traverse_cond(c):
        sp, cnt = c[2], c[5]
        return jnp.any((sp > 0) & (cnt <= K - W))

    def kernels(buf, buf_t, cnt, best_s, best_p, payload, tests):
        prim = bvh.leaf_prim[buf]  # (n, K, L)
        valid = (kslot[None, :] < cnt[:, None])[..., None] & (prim >= 0)
        valid = valid & (buf_t <= bound(best_s)[:, None])[..., None]
        prim = prim.reshape(-1)
        pt = jnp.broadcast_to(buf_t[..., None], (n, K, L)).reshape(-1)
        valid = valid.reshape(-1)
        count = jnp.sum(valid)
        (idx,) = jnp.nonzero(valid, size=P, fill_value=0)
        idx = jnp.concatenate([idx, jnp.zeros((cap,), idx.dtype)])  # room for the last slice

        def one(c):
            i, best_s, best_p, payload, tests = c
            sl = jax.lax.dynamic_slice(idx, (i * cap,), (cap,))
            ray = (sl // (K * L)).astype(jnp.int32)
            pr = prim[sl]
            m = (i * cap + jnp.arange(cap)) < count
            m = m & (pt[sl] <= bound(best_s)[ray])
            hi_ = bound(best_s)[ray] if shrink_tmax else tmax[ray]
            lo_ = tmin[ray]
            # padding lanes: an empty interval
            lo_ = jnp.where(m, lo_, jnp.ones((), dtype))
            hi_ = jnp.where(m, hi_, jnp.zeros((), dtype))
            hit, s, pl = pair_fn(o[ray].T, d[ray].T, lo_, hi_, jnp.where(m, pr, 0))
            hit = hit & m
            tests = tests.at[ray].add(m.astype(jnp.int32))
            sh = jnp.where(hit, s, inf)
            new_s = best_s.at[ray].min(sh)
            cand = hit & (sh == new_s[ray])
            big = jnp.iinfo(jnp.int32).max
            keep_old = best_s == new_s
            cur = jnp.where(keep_old, best_p, big)
            cur = cur.at[ray].min(jnp.where(cand, pr, big))
            old_wins = keep_old & (best_p == cur)
            win = cand & (pr == cur[ray]) & ~old_wins[ray]
            tgt = jnp.where(win, ray, n)
            payload = jax.tree_util.tree_map(
                lambda a, v: a.at[..., tgt].set(v, mode="drop"), payload, pl
            )
            best_p = jnp.where(jnp.isfinite(new_s), cur, -1).astype(jnp.int32)
            return i + 1, new_s, best_p, payload, tests

        nchunks = (count + cap - 1) // cap
        _, best_s, best_p, payload, tests = jax.lax.while_loop(
            lambda c: c[0] < nchunks, one, (0, best_s, best_p, payload, tests)
        )
        return best_s, best_p, payload, tests

    def round_(c):
        stack, stack_t, sp, best_s, best_p, payload, tests, visits = c
        buf = jnp.zeros((n, K), jnp.int32)
        buf_t = jnp.full((n, K), inf, dtype)
        cnt = jnp.zeros((n,), jnp.int32)
        stack, stack_t, sp, buf, buf_t, cnt, best_s, visits = jax.lax.while_loop(
            traverse_cond, step, (stack, stack_t, sp, buf, buf_t, cnt, best_s, visits)
        )
        best_s, best_p, payload, tests = kernels(buf, buf_t, cnt, best_s, best_p, payload, tests)
        return stack, stack_t, sp, best_s, best_p, payload, tests, visits

    c = (stack, stack_t, sp, best_s, best_p, payload0, tests, visits)
    c = jax.lax.while_loop(lambda c: jnp.any(c[2] > 0), round_, c)
    _, _, _, best_s, best_p, payload, tests, visits = c
    hit = best_p >= 0
    return ClosestHits(hit, best_s, best_p, payload, tests, visits)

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

**Build (numpy, on the host).** The build is a handful of vectorised passes (sorts and
reductions), which numpy runs at memory speed on one core and XLA would compile anew for
every scene size; it runs once per scene, outside `jit`. Two builders give the same layout:
`Bvh.build(..., builder="linear")` (the default of this generic core): Morton codes (21 bits
per axis) of the box centres, a stable argsort, leaves of `leaf_size` consecutive boxes,
then a complete `width`-wide tree by grouping consecutive nodes level by level (a linear
BVH: Lauterbach et al. 2009, widened); `builder="sah"` (`Bvh.from_sah`, the default of
`pj.Scene` and `TriangleScene`): the binary surface-area-heuristic tree of `sah_tree`, one
box per leaf, collapsed to 4-wide nodes (`collapse4`), which bounds long thin curves far
more tightly than leaves of Morton neighbours (docs/scenes.md: 8-30x fewer pair tests per
ray on curly hair). Boxes are rounded outward to the scene dtype and padded
by a few ulps of the scene's magnitude, so a float32 slab test never cuts a hit off.
Boxes that are not finite (NaN / Inf control points) are dropped: such a curve cannot be
hit (`pj.intersect` gives it `hit=False`), so the closest hit is unchanged.

A node stores its `width` children's boxes (`node_lo`, `node_hi`: `(nodes, width, 3)`) and
their ids (`node_child`: `>= 0` an inner node, `< 0` leaf `-(id + 1)`, `EMPTY` an unused
slot). `leaf_prim` `(leaves, leaf_size)` holds primitive ids, `-1` padding. The arrays are padded
with unused rows (all slots `EMPTY`; leaves of -1) to a size that depends only on the number
of boxes (`SHARED_ROWS`), so scenes of as many segments share compiled programs.

**Traversal (how XLA executes it).** The iterative pair kernels must not run inside a
per-ray loop over the tree (a vmapped while loop runs every lane until the slowest finishes,
and the kernel's own loops multiply that). So the work is split in rounds:

1. box-only traversal: the rays of a chunk step together; a step pops one node per ray from
   a fixed-size per-ray stack (`depth * (width - 1) + 1` entries, each with its entry
   distance), tests its `width` child boxes against `[tmin, min(tmax, best)]`, pushes the
   inner children nearest-on-top and appends the leaf children to a per-ray candidate
   buffer of `buffer` leaves. The step loop runs until every ray has an empty stack or a
   full buffer. In a chunk of 2048 rays or more, once at most 1/8 of the rays are still
   stepping, they are gathered into a block of 1/8 of the chunk (`blocks`) and stepped
   there (and written back when they are done): a step costs about its block's size, and a
   round's slowest ray takes 5-10x the mean ray's steps.
2. the candidates of all rays (ray, prim) are compacted into one flat batch
   (`_schedule.compact_indices`: `jnp.nonzero(..., size=...)`, 2-5x faster) and `pair_fn`
   runs on slices of `kernel_batch` pairs;
   after each slice the per-ray best is updated by scatter-min (`s`, then the lowest prim
   with that `s`), and candidates whose leaf box starts beyond the new best are skipped.
3. traversal resumes with the shrunk bound; rounds repeat until every stack is empty.

A step is written for how XLA on a CPU executes it: each child's slab test is its own
`(N,)` array (no `(N, W, 3)` reductions), the children tested by one step are pushed by the
next (so they are loop-carried arrays, computed once: fused into the ranking that places
them, XLA recomputed every child's test for every slot), and a push is one flat scatter per
array (a ray's stack and buffer are one row: ids, and entry distances). docs/scenes.md has the
measurements.

Shapes are fixed (ray chunk, stack, buffer, kernel batch), so one compile per
(chunk size, scene shape, dtype, method).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._schedule import compact_indices

EMPTY = np.iinfo(np.int32).max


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


def _box_arrays(lo, hi, dtype):
    """`lo`, `hi` as `dtype` arrays, checked to be boxes `(R, 3)` (every builder's input)."""
    lo, hi = np.asarray(lo, dtype), np.asarray(hi, dtype)
    if lo.ndim != 2 or lo.shape[1] != 3 or hi.shape != lo.shape:
        raise ValueError(f"lo and hi must both have shape (R, 3); got {lo.shape}, {hi.shape}")
    return lo, hi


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


SHARED_ROWS = 2**12
"""Node and leaf rows up to which a BVH's arrays are padded to a bound that depends only on
the number of boxes (`_row_count`), so that any two scenes of as many segments (and the same
options) have arrays of the same shapes and share the compiled traversal programs (the
stack size is static too: the SAH tree's depth is floored by `_sah_depth`, the linear
tree's depends on the count alone). The SAH tree's node count depends
on the geometry (two 24-curve scenes of tests/test_render.py have 11 and 13 nodes, which
compiled the render's traversal twice, ~7 s each), so a researcher who moves, regrows or
perturbs the curves of a scene would recompile each time. Above it, the rows are rounded up
to a multiple of 1/64 to 1/128 of the bound's power of two (at most ~1.6% more rows): the
bound (R - 1 nodes for the SAH tree) is about twice the ~R / 2 nodes that curly hair's SAH
tree uses, and the traversal reads the whole node array once per chunk (`closest_hits`),
so a large scene keeps arrays near their real size. Scenes of similar size then often,
not always, share programs."""


def _row_count(used: int, bound: int) -> int:
    """The rows to allocate for `used` rows of an array that can need up to `bound`."""
    if bound <= SHARED_ROWS:
        return max(used, bound)
    q = 1 << (bound.bit_length() - 7)
    return max(used, min(bound, -(-used // q) * q))


def _sah_depth(depth: int, boxes: int) -> int:
    """The depth a 4-wide SAH tree of `boxes` boxes declares: at least `ceil(log4 boxes) + 3`
    up to `SHARED_ROWS` boxes, so that trees of as many boxes have one stack size (static in
    the traversal) as they have one array shape. Measured 2026-12-24 (6 seeds each of curly,
    straight, fur, yarn and random curves): the depth of 100, 500, 2000 and 4000 boxes ran
    4-5, 6, 7-8 and 8-9 (300 random curves: 5 in 1 of 12, 6 in the rest), at most
    `ceil(log4 R) + 3`. A deeper tree keeps its own depth; the stack of a shallower one
    gains up to ~10 unused entries per ray (a lane's row is ~60-70 entries)."""
    if boxes > SHARED_ROWS:
        return depth
    return max(depth, -(-(max(boxes, 2) - 1).bit_length() // 2) + 3)


def _linear_nodes(leaves: int, width: int) -> int:
    """Nodes of the linear build's complete tree over `leaves` leaves (levels of
    `ceil(n / width)` nodes up to the root)."""
    total, n = 0, leaves
    while True:
        n = -(-n // width)
        total += n
        if n == 1:
            return total


def _padded_arrays(n_lo, n_hi, n_id, leaf_prim, node_bound: int, leaf_bound: int):
    """The node and leaf arrays padded with unused rows (`_row_count`): nodes whose slots are all
    `EMPTY` (boxes +inf / -inf, never reached from the root) and leaves of -1."""
    extra = _row_count(len(n_id), node_bound) - len(n_id)
    if extra:
        n_lo = np.concatenate([n_lo, np.full((extra,) + n_lo.shape[1:], np.inf, n_lo.dtype)])
        n_hi = np.concatenate([n_hi, np.full((extra,) + n_hi.shape[1:], -np.inf, n_hi.dtype)])
        n_id = np.concatenate([n_id, np.full((extra,) + n_id.shape[1:], EMPTY, n_id.dtype)])
    extra = _row_count(len(leaf_prim), leaf_bound) - len(leaf_prim)
    if extra:
        leaf_prim = np.concatenate(
            [leaf_prim, np.full((extra,) + leaf_prim.shape[1:], -1, leaf_prim.dtype)])
    return n_lo, n_hi, n_id, leaf_prim


class Bvh(eqx.Module):
    """A `width`-wide BVH over `R` boxes (see the module docstring for the layout)."""

    node_lo: jax.Array  # (nodes, W, 3) child boxes
    node_hi: jax.Array
    node_child: jax.Array  # (nodes, W) int32
    leaf_prim: jax.Array  # (leaves, L) int32, -1 padding
    depth: int = eqx.field(static=True)  # inner levels (root = 1), or a bound (`_sah_depth`)
    width: int = eqx.field(static=True)
    leaf_size: int = eqx.field(static=True)

    @property
    def stack_size(self) -> int:
        return self.depth * (self.width - 1) + 1

    @property
    def nodes_used(self) -> int:
        """Nodes of the tree; the node arrays may hold unused rows after them (`SHARED_ROWS`)."""
        return int(np.sum(np.any(np.asarray(self.node_child) != EMPTY, axis=1)))

    @classmethod
    def build(cls, lo, hi, prim=None, *, width: int = 4, leaf_size: int = 4, dtype=None,
              builder: str = "linear") -> "Bvh":
        """Build from boxes `lo`, `hi` `(R, 3)`; `prim` `(R,)` maps a box to its primitive
        id (default `arange(R)`; several boxes may name one primitive, e.g. split bounds).

        `builder`: "linear" (the default here: Morton order, leaves of `leaf_size`
        consecutive boxes, any `width`; the module docstring) or "sah" (`Bvh.from_sah`: the
        binary SAH tree of `sah_tree` collapsed to 4-wide nodes; `width` must be 4 and
        `leaf_size` at most 8). The same closest hits either way; "sah" costs a slower build
        and traces faster (docs/scenes.md)."""
        if builder == "sah":
            return cls.from_sah(lo, hi, prim, leaf_size=leaf_size, width=width, dtype=dtype)
        if builder != "linear":
            raise ValueError(f'builder must be "linear" or "sah", got {builder!r}')
        lo, hi = _box_arrays(lo, hi, np.float64)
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
        n_id = np.concatenate(n_id).astype(np.int32)
        empty = n_id == EMPTY
        n_lo[empty], n_hi[empty] = np.inf, -np.inf
        leaf_bound = max(1, -(-len(keep) // leaf_size))  # every box finite
        n_lo, n_hi, n_id, leaf_prim = _padded_arrays(
            n_lo, n_hi, n_id, leaf_prim, _linear_nodes(leaf_bound, width), leaf_bound)
        return cls(
            node_lo=jnp.asarray(n_lo),
            node_hi=jnp.asarray(n_hi),
            node_child=jnp.asarray(n_id),
            leaf_prim=jnp.asarray(leaf_prim),
            depth=len(levels),
            width=width,
            leaf_size=leaf_size,
        )

    @classmethod
    def from_sah(cls, lo, hi, prim=None, *, leaf_size: int = 1, width: int = 4,
                 dtype=None) -> "Bvh":
        """The same layout from a surface-area-heuristic build: `sah_tree` (binary, leaves
        of at most `leaf_size` boxes) collapsed to 4-wide nodes by `collapse4`.

        The SAH sweep runs on float32 boxes: each box is first rounded outward to float32
        (so a float64 scene's boxes only grow), and the node boxes are then rounded outward
        to `dtype` and padded as in `build`. A leaf holds a binary leaf's boxes (its
        `leaf_prim` row padded with -1 to `leaf_size`).

        Why: the linear build's leaves are `leaf_size` Morton-consecutive boxes, and a ray
        that enters a leaf's (union) box tests every one of them; SAH leaves of single
        boxes cut the pair tests per ray 8-30x and the node visits 1.3-2x on the curly hair
        scenes (docs/scenes.md), for a build 2-11x slower (still seconds at 10^6)."""
        if width != 4:
            raise ValueError(f'builder="sah" makes 4-wide nodes; got width={width}')
        lo, hi = _box_arrays(lo, hi, np.float64)
        dtype = np.dtype(dtype or np.float32)  # (sah_binary checks leaf_size)
        prim = np.arange(len(lo), dtype=np.int32) if prim is None else np.asarray(prim, np.int32)
        with np.errstate(invalid="ignore", over="ignore"):
            lo32 = np.nextafter(lo.astype(np.float32), np.float32(-np.inf))
            hi32 = np.nextafter(hi.astype(np.float32), np.float32(np.inf))
        bin_ = sah_tree(lo32, hi32, leaf_size=leaf_size)
        box, child, depth = collapse4(bin_)
        child = child.astype(np.int64)
        is_leaf = (child < 0) & (child != EMPTY)
        code = np.where(is_leaf, -1 - child, 0)
        start, count = code >> 3, (code & 7) + 1
        # leaves numbered in node order; row k holds the prims of the k-th leaf slot
        leaf_id = np.cumsum(is_leaf.reshape(-1)).reshape(child.shape) - 1
        node_child = np.where(is_leaf, -(leaf_id + 1), child)
        n_leaf = int(is_leaf.sum())
        leaf_prim = np.full((max(n_leaf, 1), leaf_size), -1, np.int32)
        if n_leaf:
            st, ct = start[is_leaf], count[is_leaf]
            j = np.arange(leaf_size)
            take = j[None, :] < ct[:, None]
            src = np.where(take, st[:, None] + j[None, :], 0)
            leaf_prim[:n_leaf] = np.where(take, prim[bin_.prim[src]], -1)
        n_lo = box[:, 0:3, :].transpose(0, 2, 1).astype(np.float64)
        n_hi = box[:, 3:6, :].transpose(0, 2, 1).astype(np.float64)
        n_lo, n_hi = _round_out(n_lo, n_hi, dtype)
        empty = node_child == EMPTY
        n_lo[empty], n_hi[empty] = np.inf, -np.inf
        # a wide node is a distinct inner node of the binary tree: at most R - 1 of them
        r = len(lo)
        n_lo, n_hi, node_child, leaf_prim = _padded_arrays(
            n_lo, n_hi, node_child.astype(np.int32), leaf_prim, max(1, r - 1), max(1, r))
        return cls(
            node_lo=jnp.asarray(n_lo),
            node_hi=jnp.asarray(n_hi),
            node_child=jnp.asarray(node_child),
            leaf_prim=jnp.asarray(leaf_prim),
            depth=_sah_depth(depth, r),
            width=4,
            leaf_size=leaf_size,
        )


FULL_SAH = 2**18
"""Boxes up to which `sah_tree` splits every node by the full SAH sweep; above, the nodes of
more than 64 boxes are split at Morton bits (10^6 curly-hair segments: ~4 s instead of
~12 s, measured 2026-12-20)."""


def sah_tree(lo, hi, leaf_size: int = 1) -> "BinaryBvh":
    """`sah_binary` with the package's one rule for big scenes (`FULL_SAH`); the tree of
    both `Bvh.from_sah` (the JAX traversal) and the Warp trace."""
    big = len(lo) > FULL_SAH
    return sah_binary(lo, hi, leaf_size=leaf_size, morton_above=64 if big else max(len(lo), 1))


class BinaryBvh(eqx.Module):
    """A binary SAH BVH for a per-ray (scalar) traversal such as the Warp trace's
    (`sah_binary`). Node k's two children's boxes are `node_box[k] = (lo0, hi0, lo1, hi1)`
    (12 floats: a parent holds its children's boxes, so one node read tests both);
    `node_child[k, j]`: `>= 0` an inner node, `EMPTY` no child, else a leaf
    `-1 - (start << 3 | (count - 1))` holding `prim[start:start + count]`, whose own boxes
    are `prim_box[start:start + count]` (lo, hi). Node 0 is the root."""

    node_box: np.ndarray  # (nodes, 12) float32
    node_child: np.ndarray  # (nodes, 2) int32
    prim_box: np.ndarray  # (prims kept, 6) float32, in leaf order
    prim: np.ndarray  # (prims kept,) int32, the input index of each
    depth: int = eqx.field(static=True)  # inner levels (root = 1)


def sah_binary(lo, hi, leaf_size: int = 1, sah_depth: int = 40,
               morton_above: int = 4096) -> BinaryBvh:
    """A binary BVH over float32 boxes `lo`, `hi` `(R, 3)`, built top down in numpy, one
    level of the tree per pass (vectorised over all nodes of the level): each node's boxes
    are sorted by centroid along the node's widest centroid axis, and it is split where the
    surface area heuristic `A(left) n_left + A(right) n_right` is smallest over every split
    position of that order (a full sweep, segmented prefix / suffix scans of the boxes), until
    a node holds at most `leaf_size` (<= 8) boxes. Nodes of more than `morton_above` boxes
    are split instead at the highest bit where the Morton codes of their first and last box
    centre differ (one sort of all boxes by code beforehand; such a split moves nothing, a
    few vectorised passes per level: the fast, lower-quality top of a big tree). Nodes
    deeper than `sah_depth` are split at the count median, so the depth stays below
    `sah_depth + log2(R) + 1` (the traversal's stack). The child boxes are the exact float32 min / max of their boxes (no
    rounding). Boxes with a non-finite or inverted coordinate are dropped (their curves
    cannot be hit)."""
    if not 1 <= leaf_size <= 8:
        raise ValueError(f"leaf_size must be in 1..8, got {leaf_size}")
    lo, hi = _box_arrays(lo, hi, np.float32)
    keep = np.all(np.isfinite(lo) & np.isfinite(hi) & (lo <= hi), axis=1)
    prim = np.nonzero(keep)[0].astype(np.int32)
    lo, hi = lo[keep], hi[keep]
    n = len(prim)
    lo64, hi64 = lo.T.astype(np.float64), hi.T.astype(np.float64)  # (3, n): rows contiguous
    cen = 0.5 * (lo64 + hi64)
    order = np.arange(n)
    big = 4.0 * (float(np.abs(np.concatenate([lo64, hi64], 1)).max(initial=0.0)) + 1.0)

    def leaf(start, count):
        return -1 - ((start.astype(np.int64) << 3) | (count - 1))

    def area(a, b):
        e = b - a
        return e[0] * e[1] + e[1] * e[2] + e[2] * e[0]

    boxes, childs = [], []  # per level, nodes in id order
    if n <= leaf_size:
        child = np.array([[leaf(np.int64(0), n) if n else EMPTY, EMPTY]], np.int64)
        box = np.zeros((1, 12), np.float32)
        if n:
            box[0, :3], box[0, 3:6] = lo.min(0), hi.max(0)
        boxes.append(box), childs.append(child)
        depth = 1
    else:
        def sah_split(gs, cnt):
            """Split position (boxes in the left child) and the two child boxes of each of
            the nodes (first box gs, count cnt), by the SAH sweep; sorts their boxes."""
            s = len(gs)
            local = np.cumsum(cnt) - cnt
            seg = np.repeat(np.arange(s), cnt)
            j = np.arange(len(seg)) - local[seg]  # position inside the node
            pos = gs[seg] + j
            idx = order[pos]
            c = cen[:, pos]  # the data arrays are kept in `order`'s order (local gathers)
            cmin = np.minimum.reduceat(c, local, axis=1)
            ext = np.maximum.reduceat(c, local, axis=1) - cmin
            ax = np.argmax(ext, axis=0)
            axs = ax[seg]
            key = (np.take_along_axis(c, axs[None], 0)[0] - cmin[ax, np.arange(s)][seg]) / (
                np.maximum(ext[ax, np.arange(s)][seg], 1e-300))
            perm = np.argsort(seg + 0.5 * key, kind="stable")
            order[pos] = idx[perm]
            src = pos[perm]
            blo, bhi = lo64[:, src], hi64[:, src]
            lo64[:, pos], hi64[:, pos], cen[:, pos] = blo, bhi, c[:, perm]
            off = seg * big
            a_left = area(np.minimum.accumulate(blo - off, axis=1) + off,
                          np.maximum.accumulate(bhi + off, axis=1) - off)
            roff = ((s - 1 - seg) * big)[::-1]
            a_right = area((np.minimum.accumulate(blo[:, ::-1] - roff, axis=1) + roff)[:, ::-1],
                           (np.maximum.accumulate(bhi[:, ::-1] + roff, axis=1) - roff)[:, ::-1])
            n_left = j + 1
            n_right = cnt[seg] - n_left
            cost = a_left * n_left + np.append(a_right[1:], 0.0) * n_right
            cost = np.where(n_right > 0, cost, np.inf)
            best = np.minimum.reduceat(cost, local)
            at = np.where(cost == best[seg], j, np.iinfo(np.int64).max)
            nl = np.minimum.reduceat(at, local) + 1
            nl = np.where(depth > sah_depth, cnt // 2, nl)
            return nl, child_boxes(blo, bhi, local, nl)

        def child_boxes(blo, bhi, local, nl):
            """The exact float32 boxes of the children [local, local + nl), [local + nl, ..)
            of nodes whose boxes are the columns of blo, bhi from `local` on: (s, 12)."""
            starts = np.stack([local, local + nl], 1).reshape(-1)
            box = np.concatenate([np.minimum.reduceat(blo, starts, axis=1),
                                  np.maximum.reduceat(bhi, starts, axis=1)], 0)
            return box.T.reshape(-1, 12)

        def morton_split(gs, cnt):
            """The split of big nodes at the highest Morton bit where their first and last
            box differ (their boxes stay in Morton order, nothing moves); equal codes, and
            nodes deeper than sah_depth, at the count median."""
            last = gs + cnt - 1
            x = code[gs] ^ code[last]
            h = np.frexp(np.maximum(x, 1).astype(np.float64))[1].astype(np.int64) - 1
            h = np.where((x >> np.maximum(h, 0).astype(np.uint64)) == 0, h - 1, h)  # rounding
            target = (code[last] >> h.astype(np.uint64)) << h.astype(np.uint64)
            nl = np.searchsorted(code, target) - gs
            nl = np.where((x == 0) | (depth > sah_depth), cnt // 2, nl)
            local = np.cumsum(cnt) - cnt
            seg = np.repeat(np.arange(len(gs)), cnt)
            pos = gs[seg] + np.arange(len(seg)) - local[seg]
            return nl, child_boxes(lo64[:, pos], hi64[:, pos], local, nl)

        use_morton = n > morton_above
        if use_morton:  # one sort of all boxes by Morton code of their centres
            m_order = np.argsort(morton_codes(cen.T), kind="stable")
            code = morton_codes(cen.T)[m_order]
            order, lo64, hi64, cen = m_order, lo64[:, m_order], hi64[:, m_order], cen[:, m_order]
        gs = np.zeros(1, np.int64)  # the level's inner nodes: first box (in `order`), count
        cnt = np.array([n], np.int64)
        next_id, depth = 1, 0
        while len(gs):
            depth += 1
            s = len(gs)
            big_node = (cnt > morton_above) if use_morton else np.zeros(s, bool)
            nl = np.empty(s, np.int64)
            box = np.empty((s, 12), np.float64)
            for sel, split in ((~big_node, sah_split), (big_node, morton_split)):
                if sel.any():
                    nl[sel], box[sel] = split(gs[sel], cnt[sel])
            boxes.append(box.astype(np.float32))
            c_gs = np.stack([gs, gs + nl], 1).reshape(-1)
            c_cnt = np.stack([nl, cnt - nl], 1).reshape(-1)
            inner = c_cnt > leaf_size
            child = np.where(inner, next_id + np.cumsum(inner) - 1, leaf(c_gs, c_cnt))
            childs.append(child.reshape(s, 2))
            next_id += int(inner.sum())
            gs, cnt = c_gs[inner], c_cnt[inner]
    prim_sorted = order.astype(np.int64)
    return BinaryBvh(
        node_box=np.concatenate(boxes).astype(np.float32),
        node_child=np.concatenate(childs).astype(np.int32),
        prim_box=np.concatenate([lo[prim_sorted], hi[prim_sorted]], 1),
        prim=prim[prim_sorted],
        depth=depth,
    )


def collapse4(bvh: BinaryBvh):
    """A 4-wide BVH from a binary one, for a scalar traversal that tests a node's four child
    boxes at once (fewer, dependent node loads and branches per ray than the binary walk).
    A wide node's children are its binary node's grandchildren where the child is inner,
    the child itself where it is a leaf (vectorised, one pass per two binary levels).
    Returns `(box, child, depth)`: `box (W, 6, 4)` float32, rows lo x, y, z, hi x, y, z of
    the four children; `child (W, 4)` int32 as `BinaryBvh.node_child` (inner ids are wide
    ids, `EMPTY` unused slots); `depth` the wide levels (root = 1)."""
    nb, nc = bvh.node_box, bvh.node_child.astype(np.int64)
    slot_box = nb.reshape(-1, 2, 6)  # (M, 2, lo + hi) of each binary node's two children
    boxes, childs = [], []
    level = np.zeros(1, np.int64)  # binary nodes that are this wide level's nodes
    first = 0  # wide id of level[0]
    depth = 0
    while len(level):
        depth += 1
        s = len(level)
        c = nc[level]  # (s, 2)
        inner = (c >= 0) & (c != EMPTY)
        cc = np.where(inner, c, 0)
        # the four slots: slot 2k + j is grandchild j of child k, or child k itself (j = 0)
        g = nc[cc]  # (s, 2, 2)
        gbox = slot_box[cc]  # (s, 2, 2, 6)
        own = np.broadcast_to(slot_box[level][:, :, None, :], gbox.shape)
        own_c = np.stack([c, np.full_like(c, EMPTY)], -1)
        code = np.where(inner[..., None], g, own_c).reshape(s, 4)
        box = np.where(inner[..., None, None], gbox, own).reshape(s, 4, 6)
        nxt = (code >= 0) & (code != EMPTY)
        ids = first + s + np.cumsum(nxt.reshape(-1)) - 1
        child = np.where(nxt, ids.reshape(s, 4), code)
        boxes.append(box.transpose(0, 2, 1).astype(np.float32))
        childs.append(child)
        first += s
        level = code[nxt]
    return np.concatenate(boxes), np.concatenate(childs).astype(np.int32), depth


# --- traversal (jax) ---------------------------------------------------------------------------


class ClosestHits(eqx.Module):
    hit: jax.Array
    s: jax.Array
    prim: jax.Array
    payload: object
    pair_tests: jax.Array
    node_visits: jax.Array


def _children(row, child, o, inv, t0, t1, act, eps):
    """Slab tests of one node's W child boxes per lane, written on per-lane columns.

    `row` `(N, 6 W)` (the node's `boxes` row), `child` `(N, W)`, `o`, `inv` `(N, 3)`, `t0`,
    `t1`, `act` `(N,)`. Returns per child k an `(N,)` array: the entry distance into its box
    clipped to `[t0, t1]`, NaN where the box is missed (or the lane is not `act`, or the
    slot is `EMPTY`). Each quantity is its own `(N,)` array (structure of arrays), so XLA
    fuses a child's test into one loop over the lanes instead of reducing `(N, W, 3)`
    tensors over their last axis. The boxes are padded and the test widened by 4 ulps
    (relative), so float rounding never cuts a hit off.
    """
    W = child.shape[1]
    out = []
    for k in range(W):
        tn = tf = None
        for ax in range(3):
            a = (row[:, ax * W + k] - o[:, ax]) * inv[:, ax]
            b = (row[:, (3 + ax) * W + k] - o[:, ax]) * inv[:, ax]
            lo_, hi_ = jnp.minimum(a, b), jnp.maximum(a, b)
            tn = lo_ if tn is None else jnp.maximum(tn, lo_)
            tf = hi_ if tf is None else jnp.minimum(tf, hi_)
        tn = jnp.maximum(tn - 4 * eps * jnp.abs(tn), t0)
        tf = jnp.minimum(tf + 4 * eps * jnp.abs(tf), t1)
        h = (tn <= tf) & act & (child[:, k] != EMPTY)
        out.append(jnp.where(h, tn, jnp.nan))
    return out


def _push(tr, S, K):
    """The pending children of a lane block into its rows: the hit inner nodes onto the
    stack (nearest on top), the hit leaves into the buffer (in child order), one flat
    scatter per array (`slot`: ids, `slot_t`: entry distances). A lane's row is its stack,
    `S + W` slots, then its buffer, `K + W` slots (leaf k is stored as leaf id -(id + 1)).
    Every child is written to a slot of its own: the hit inner ones `rank` above the
    stack top, the missed ones above them (above the new top, where nothing is read), the
    leaves above `cnt` in the buffer; W spare slots in each part keep every index in
    bounds."""
    tn, child = tr["pend_t"], tr["pend_c"]
    W = len(tn)
    i32 = lambda x: x.astype(jnp.int32)
    hit = [x == x for x in tn]  # not NaN
    inner = [h & (c >= 0) for h, c in zip(hit, child)]
    leaf = [h & (c < 0) for h, c in zip(hit, child)]
    miss = [~h for h in hit]
    n_inner = sum(i32(x) for x in inner)
    # inner child k: the number of hit inner children farther than k (ties: the lower index
    # is farther), a permutation of 0 .. n_inner - 1
    far = [sum(i32(inner[j] & ((tn[j] > tn[k]) | ((tn[j] == tn[k]) & (j < k))))
               for j in range(W) if j != k) for k in range(W)]
    before = lambda xs, k: sum(i32(xs[j]) for j in range(k)) if k else jnp.zeros_like(n_inner)
    row = jnp.arange(tn[0].shape[0], dtype=jnp.int32) * (S + W + K + W)
    sp, cnt = tr["sp"], tr["cnt"]
    at = [row + jnp.where(inner[k], sp + far[k],
                          jnp.where(leaf[k], S + W + cnt + before(leaf, k), sp + n_inner + before(miss, k)))
          for k in range(W)]
    at = jnp.concatenate(at)
    ids = [jnp.where(leaf[k], -(child[k] + 1), child[k]) for k in range(W)]
    put = lambda a, v: a.reshape(-1).at[at].set(
        jnp.concatenate(v), unique_indices=True, mode="promise_in_bounds").reshape(a.shape)
    return dict(tr, slot=put(tr["slot"], ids), slot_t=put(tr["slot_t"], tn), sp=sp + n_inner,
                cnt=cnt + sum(i32(x) for x in leaf))


def _pop_and_test(tr, bvh, boxes, S, K, eps):
    """Each lane of the block that may (non-empty stack, room in the buffer) pops its top
    node; a node entered beyond the lane's bound is dropped, the others' W child boxes are
    slab-tested (`_children`) and become the lane's pending children."""
    W = bvh.width
    sp = tr["sp"]
    rows = jnp.arange(sp.shape[0], dtype=jnp.int32)
    active = (sp > 0) & (tr["cnt"] <= K - W)
    top = rows * (S + W + K + W) + jnp.maximum(sp - 1, 0)
    node = tr["slot"].reshape(-1)[top]
    act = active & (tr["slot_t"].reshape(-1)[top] <= tr["ub"])
    # the rows are gathered at the popped slot as it is (clipped: a lane that pops nothing
    # reads a stale slot, and `act` masks its tests), so that the gathers' index is the
    # pop's own output and XLA does not recompute the pop for every element
    child = jnp.take(bvh.node_child, node, axis=0, mode="clip")
    row = jnp.take(boxes, node, axis=0, mode="clip")
    tn = _children(row, child, tr["o"], tr["inv"], tr["t0"], tr["ub"], act, eps)
    return dict(tr, sp=sp - active.astype(jnp.int32), visits=tr["visits"] + act.astype(jnp.int32),
                pend_t=tuple(tn), pend_c=tuple(child[:, k] for k in range(W)))


def _live(tr, K, W):
    """Lanes with children to push or a node they may pop."""
    pending = functools.reduce(jnp.logical_or, [x == x for x in tr["pend_t"]])
    return pending | ((tr["sp"] > 0) & (tr["cnt"] <= K - W))


def _traverse(tr, step, live, blocks):
    """Steps the lane block `tr` until no lane is live. Once at most `blocks[1]` lanes
    are live, they are gathered into a block of that many lanes (filler rows idle) and
    stepped there, and so on down `blocks` (a step costs about its block's size, so the
    step loop does not run every lane of the chunk until its slowest ray is done); the
    compacted lanes are written back when they are done. Every lane takes the same steps
    as without compaction, so the answers are the same."""
    if len(blocks) == 1:
        return jax.lax.while_loop(lambda t: jnp.any(live(t)), step, tr)
    b = blocks[1]
    tr = jax.lax.while_loop(lambda t: jnp.sum(live(t)) > b, step, tr)
    n = tr["sp"].shape[0]
    idx, _ = compact_indices(live(tr), b, n)
    pad = idx >= n  # filler rows: a stale copy of the last lane, made idle
    sub = jax.tree_util.tree_map(lambda a: jnp.take(a, idx, axis=0, mode="clip"), tr)
    sub = dict(sub, sp=jnp.where(pad, 0, sub["sp"]),
               pend_t=tuple(jnp.where(pad, jnp.nan, x) for x in sub["pend_t"]))
    sub = _traverse(sub, step, live, blocks[1:])
    return jax.tree_util.tree_map(lambda a, v: a.at[idx].set(v, mode="drop"), tr, sub)


# Lane blocks of the step loop: a chunk's lanes, then its live lanes compacted into a block
# of 1/8 of the chunk (when that is at least `_MIN_BLOCK` lanes: chunks of 2048 rays and
# more, such as the default 4096). Measured (docs/scenes.md): one level gets most of the
# gain of two to four (1/8 then 1/64, 1/4 ... 1/64, 1/2 ... 1/128: within the run-to-run
# spread), and a level adds 1-4 s to the compile of a trace program (exact, float64, 256
# rays: 10.0 -> 13.6 s), which small calls would not earn back.
_BLOCK_DIVISORS = (8,)
_MIN_BLOCK = 256


def closest_hits(bvh: Bvh, o, d, tmin, tmax, pair_fn, *, buffer: int = 32,
                 kernel_batch: int | None = None, shrink_tmax: bool = False,
                 blocks: tuple[int, ...] | None = None) -> ClosestHits:
    """Closest hit per ray over the primitives of `bvh` (one chunk of rays, inside jit).

    **Arguments:**

    - `o`, `d`: `(N, 3)`; `tmin`, `tmax`: `(N,)`.
    - `pair_fn`: see the module docstring.
    - `buffer`: candidate leaves per ray per round (at least `bvh.width`).
    - `kernel_batch`: pairs per `pair_fn` call (default 4096). A round costs at least
      one call, so a small batch wastes little on the last rounds, where few rays still
      have candidates; 4096 with `buffer=32` measured ~4x faster than 16384 with
      `buffer=16` on 4096 secondary rays in a 10^4-segment curly-hair scene (docs/scenes.md).
    - `shrink_tmax`: pass each pair `tmax = min(tmax, best s so far)` instead of the ray's
      `tmax`. An approximate kernel may then return a hit on a curve that it misses with the
      ray's full interval, so the answer can differ from the brute-force minimum; off by
      default (the candidates are pruned by their box entry distance either way, which is
      exact).
    - `blocks`: the lane blocks the step loop's live lanes are compacted into, decreasing,
      each below `N` (`_traverse`). Default: `(N // 8,)` when that is at least 256 lanes.
      `()` steps all `N` lanes until the slowest ray's round is done. The answer does not
      depend on it.
    """
    n = o.shape[0]
    dtype = o.dtype
    if blocks is None:
        blocks = tuple(b for b in (n // q for q in _BLOCK_DIVISORS) if b >= _MIN_BLOCK)
    blocks = tuple(int(b) for b in blocks)
    if any(b < 1 for b in blocks) or list(blocks) != sorted(set(blocks), reverse=True) or (
            blocks and blocks[0] >= n):
        raise ValueError(f"blocks must be decreasing positive lane counts below {n}, got {blocks}")
    blocks = (n,) + blocks  # the chunk's lanes first
    W, L, K, S = bvh.width, bvh.leaf_size, max(buffer, bvh.width), bvh.stack_size
    P = n * K * L
    cap = min(kernel_batch or 4096, P)
    eps = jnp.finfo(dtype).eps
    tiny = jnp.asarray(1e-30, dtype)
    inf = jnp.asarray(jnp.inf, dtype)
    big = jnp.iinfo(jnp.int32).max
    ok = jnp.all(jnp.isfinite(o) & jnp.isfinite(d), axis=1) & (tmin <= tmax)

    pair_fn = jax.jit(pair_fn)  # traced once, for its output shapes and for the loop below
    shp = jax.eval_shape(
        pair_fn,
        jax.ShapeDtypeStruct((3, cap), dtype),
        jax.ShapeDtypeStruct((3, cap), dtype),
        jax.ShapeDtypeStruct((cap,), dtype),
        jax.ShapeDtypeStruct((cap,), dtype),
        jax.ShapeDtypeStruct((cap,), jnp.int32),
    )[2]
    kslot = jnp.arange(K)
    inv = 1.0 / jnp.where(jnp.abs(d) < tiny, jnp.where(d < 0, -tiny, tiny), d)
    # the child boxes as one row per node, coordinate-major: (nodes, 6 W) = lo x of the W
    # children, lo y, lo z, hi x, hi y, hi z (one row gather per step, then per-lane columns)
    nn = bvh.node_lo.shape[0]
    boxes = jnp.concatenate([jnp.swapaxes(bvh.node_lo, 1, 2).reshape(nn, 3 * W),
                             jnp.swapaxes(bvh.node_hi, 1, 2).reshape(nn, 3 * W)], axis=1)

    # The step loop is pipelined by one half step: a step first pushes the children that
    # the previous step's pop tested (`pend_t`: per child k of the W, its entry distance,
    # NaN where the box is missed; `pend_c`: its id), then pops and tests the next node.
    # The tested children are loop-carried arrays, so XLA computes each child's slab test
    # once; written in one step, every fusion that ranks the children (and every scatter
    # index) recomputed all W slab tests for each child it placed (measured 3-5x slower).
    def step(tr):
        return _pop_and_test(_push(tr, S, K), bvh, boxes, S, K, eps)

    live = lambda tr: _live(tr, K, W)

    # ray state across rounds: the stack, the best so far
    st = dict(
        slot=jnp.zeros((n, S + W + K + W), jnp.int32),  # per ray: stack, then buffer (`_push`)
        slot_t=jnp.full((n, S + W + K + W), -inf, dtype),
        sp=ok.astype(jnp.int32),
        best_s=jnp.full((n,), inf, dtype),
        best_p=jnp.full((n,), -1, jnp.int32),
        payload=jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape[:-1] + (n,), x.dtype), shp),
        tests=jnp.zeros((n,), jnp.int32),
        visits=jnp.zeros((n,), jnp.int32),
    )

    def kernels(st, cnt):
        buf, buf_t = st["slot"][:, S + W:S + W + K], st["slot_t"][:, S + W:S + W + K]
        prim = bvh.leaf_prim[buf]  # (n, K, L)
        ub = jnp.minimum(tmax, st["best_s"])
        valid = (kslot[None, :] < cnt[:, None])[..., None] & (prim >= 0)
        valid = valid & (buf_t <= ub[:, None])[..., None]
        prim = prim.reshape(-1)
        pt = jnp.broadcast_to(buf_t[..., None], (n, K, L)).reshape(-1)
        valid = valid.reshape(-1)
        idx, count = compact_indices(valid, P, 0)
        idx = jnp.concatenate([idx, jnp.zeros((cap,), idx.dtype)])  # room for the last slice

        def one(c):
            i, best_s, best_p, payload, tests = c
            sl = jax.lax.dynamic_slice(idx, (i * cap,), (cap,))
            ray = (sl // (K * L)).astype(jnp.int32)
            pr = prim[sl]
            ubl = jnp.minimum(tmax[ray], best_s[ray])
            m = ((i * cap + jnp.arange(cap)) < count) & (pt[sl] <= ubl)
            hi_ = ubl if shrink_tmax else tmax[ray]
            lo_ = jnp.where(m, tmin[ray], jnp.ones((), dtype))  # padding lanes: empty interval
            hi_ = jnp.where(m, hi_, jnp.zeros((), dtype))
            hit, s, pl = pair_fn(o[ray].T, d[ray].T, lo_, hi_, jnp.where(m, pr, 0))
            hit = hit & m
            tests = tests.at[ray].add(m.astype(jnp.int32))
            sh = jnp.where(hit, s, inf)
            new_s = best_s.at[ray].min(sh)
            cand = hit & (sh == new_s[ray])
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
            lambda c: c[0] < nchunks, one,
            (0, st["best_s"], st["best_p"], st["payload"], st["tests"]),
        )
        return dict(st, best_s=best_s, best_p=best_p, payload=payload, tests=tests)

    def round_(st):
        """Traversal until every ray's buffer is full or its stack empty, then the kernels
        on the buffered candidates."""
        tr = dict(
            slot=st["slot"], slot_t=st["slot_t"], sp=st["sp"], visits=st["visits"],
            cnt=jnp.zeros((n,), jnp.int32),  # the buffer starts empty (stale slots unread)
            pend_t=tuple(jnp.full((n,), jnp.nan, dtype) for _ in range(W)),
            pend_c=tuple(jnp.zeros((n,), jnp.int32) for _ in range(W)),
            o=o, inv=inv, t0=tmin, ub=jnp.minimum(tmax, st["best_s"]),
        )
        tr = _traverse(tr, step, live, blocks)
        st = dict(st, slot=tr["slot"], slot_t=tr["slot_t"], sp=tr["sp"], visits=tr["visits"])
        return kernels(st, tr["cnt"])

    st = jax.lax.while_loop(lambda st: jnp.any(st["sp"] > 0), round_, st)
    return ClosestHits(st["best_p"] >= 0, st["best_s"], st["best_p"], st["payload"], st["tests"],
                       st["visits"])

"""Batch schedules for lanes of unequal cost: compaction of the live lanes into blocks.

The one scheduler of the package: the phantom iteration, the exact method's root isolation,
the linearized DFS and the certified phantom all step their lanes through `run_lanes`.

XLA runs a vmapped `lax.while_loop` until its slowest lane ends, and a select-heavy step
costs its memory passes on every lane, live or finished. The two helpers here make a batch
cost follow the work of its live lanes instead:

- `run_lanes(step, running, state, inputs)`: lanes of an iteration, in rounds. Each round
  gathers the running lanes to the front and steps them a fixed number of times, `block`
  lanes at a time (a block's state stays in cache; `block_size` keeps a block off multiples
  of 512 lanes, where its fields alias in the cache); rounds repeat while any lane runs, so
  only as many blocks run as there are live lanes, and a lane that has finished stops
  costing anything at the next round. With `tail`, the lanes beyond a round's last full
  block run in small blocks, so the last rounds, with a few hundred lanes left, no longer
  step a whole block of padding (2026-12-21, 65536 float32 "general" pairs, interleaved in
  one process: phantom 0.97-1.11x, exact 1.22x, CPA 1.20x, linearized 1.24x). The last few
  hundred running lanes (`finish`) are gathered once into one block that steps until they
  are all done, instead of a round with its compaction per `first_pass` steps.
- `map_live(f, live, args, fill)`: a function applied only to the live entries of a batch,
  gathered into blocks; the others get `fill`.
- `compact_indices(mask, size, fill)`: the gathering itself, `jnp.nonzero` with a fixed size
  written for XLA CPU (also the scene traversal's compaction of rays and candidates).

Every array is laid out batch-minor (the lane axis last), as `AbstractMethod.batch_kernel`
receives it. A lane sees exactly the computation it would see alone, so the schedule never
changes an answer.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax


def batch_minor(f):
    """`f` of one lane mapped over the last (lane) axis of batch-minor arrays. XLA on CPU
    vectorises elementwise work over the minor dimension; with the batch there, each
    per-pair scalar is one contiguous vector (about 3-9x faster than batch-major for these
    kernels, measured on 2 cores)."""
    return jax.vmap(f, in_axes=-1, out_axes=-1)


def _take(tree, idx):
    return jax.tree_util.tree_map(lambda x: jnp.take(x, idx, axis=-1, mode="clip"), tree)


def _put(tree, idx, sub):
    return jax.tree_util.tree_map(lambda x, y: x.at[..., idx].set(y, mode="drop"), tree, sub)


def block_size(block: int, n: int) -> int:
    """The lanes a block of `block` (at most `n`) really holds: a multiple of 512 lanes is
    cut by 32. A block's per-lane fields are laid out one after another, so with a multiple
    of 512 lanes every field starts at a multiple of 2 KiB (float32; 4 KiB float64) and the
    ~25 fields a step reads at one lane index fall into the same few L1 cache sets, more than
    the cache has ways. Measured on this CPU (phantom's 10-step block loop, float32, one
    core): 4096 lanes 2.0e7 lane-steps/s, 4064 4.1-4.7e7, 3968 4.4e7; 2048 2.0e7, 2000
    3.7e7; 3072 2.5e7, 3040 4.3e7; 8192 2.1e7, 8000 3.7e7."""
    blk = min(block, n)
    return blk - 32 if blk >= 512 and blk % 512 == 0 else blk


_SCAN_ROW = 32  # the row length of `_prefix_sum`


def _prefix_sum(x):
    """Inclusive prefix sum of a 1-D int32 array, written for XLA CPU: rows of `_SCAN_ROW`
    entries scanned by log2(row) shifted adds (one fusion), then the row totals the same
    way (`jnp.cumsum` once they are few). `jnp.cumsum` is a reduce-window there, ~10 ns an
    entry; `lax.associative_scan` runs fast but adds ~0.5-0.7 s to the compile of every
    program that holds one. Measured (run / compile): 65536 entries 0.42 ms / 0.22 s
    against 0.79 ms / 0.17 s (`cumsum`) and 0.34 ms / 0.72 s (`associative_scan`); 2^20
    entries 5.8 ms / 0.39 s against 11.2 ms / 0.17 s and 1.7 ms / 0.86 s."""
    n = x.shape[0]
    if n <= 4096:
        return jnp.cumsum(x, dtype=x.dtype)
    w = _SCAN_ROW
    m = -(-n // w) * w
    rows = jnp.pad(x, (0, m - n)).reshape(-1, w)
    k = 1
    while k < w:  # Hillis-Steele within each row
        rows = rows + lax.pad(rows, jnp.zeros((), x.dtype), [(0, 0, 0), (k, -k, 0)])
        k *= 2
    total = rows[:, -1]
    before = _prefix_sum(total) - total
    return (rows + before[:, None]).reshape(-1)[:n]


def compact_indices(mask, size: int, fill: int):
    """`jnp.nonzero(mask, size=size, fill_value=fill)[0]` and the count of True, both int32,
    for a 1-D `mask`: the indices of the True entries in order, then `fill`.

    Written as one int32 prefix sum (`_prefix_sum`) and one scatter. `jnp.nonzero` takes two
    prefix sums and a bincount (int64 under jax_enable_x64). Measured on this CPU (with the
    parallel scan of `lax.associative_scan`, which compiled slower): 2^20 entries 26-30 ms
    with `nonzero` against 5.7-7.2 ms; 2^17 entries 3.2-5.5 against 0.7-1.6 ms.
    """
    n = mask.shape[-1]
    flag = mask.astype(jnp.int32)
    incl = _prefix_sum(flag)
    lane = jnp.arange(n, dtype=jnp.int32)
    dest = jnp.where(mask, incl - flag, size + lane)  # out of range (dropped), and unique
    # the scattered values masked too (the masked-off ones are dropped either way): a bare
    # iota has no operands, and XLA scheduled every compaction's at the program's start, each
    # an n-long int32 buffer held until its scatter
    idx = jnp.full((size,), fill, jnp.int32).at[dest].set(jnp.where(mask, lane, 0), mode="drop",
                                                          unique_indices=True)
    return idx, incl[-1] if n else jnp.zeros((), jnp.int32)


def over_live_blocks(live, block: int, carry, body, *, tail: int | None = None):
    """`carry = body(idx, carry)` for each block `idx` of live lane indices (index n = none,
    n = `live.shape[-1]`): the live lanes in order, `block_size(block, n)` at a time.

    With `tail` (0 < `tail` < `block`) on a batch of at least two blocks (n >= 2 `block`),
    only the full blocks are `block` lanes: the remaining live lanes run in blocks of
    `block_size(tail, n)`, so a batch with few live lanes left steps a few small blocks
    instead of one big block of mostly padding (`body` is then traced for both sizes).
    Otherwise (None or 0 included) every block is `block` lanes."""
    n = live.shape[-1]
    blk = block_size(block, n)
    small = block_size(tail, n) if tail and n >= 2 * block else blk
    order, count = compact_indices(live, n + blk, n)

    def at(start, size):
        return lambda b, carry: body(lax.dynamic_slice(order, (start + b * size,), (size,)), carry)

    if small >= blk:
        return lax.fori_loop(0, (count + blk - 1) // blk, at(0, blk), carry)
    full = count // blk
    carry = lax.fori_loop(0, full, at(0, blk), carry)
    rest = count - full * blk
    return lax.fori_loop(0, (rest + small - 1) // small, at(full * blk, small), carry)


def _cut(tree, start, size: int):
    """Lanes `start .. start + size - 1` of every leaf (lane axis last)."""
    return jax.tree_util.tree_map(lambda x: lax.dynamic_slice_in_dim(x, start, size, axis=-1),
                                  tree)


def _paste(tree, sub, start):
    """`tree` with lanes from `start` on replaced by `sub`'s."""
    return jax.tree_util.tree_map(
        lambda x, y: lax.dynamic_update_slice_in_dim(x, y, start, axis=-1), tree, sub)


def _by_slices(n: int, blk: int, slices, carry, body):
    """`carry = body(start, carry)` for the first `slices` slices of `blk` of `n` lanes, in
    order; a slice that would pass lane n ends at it instead (and overlaps the one before)."""
    return lax.fori_loop(0, slices, lambda b, c: body(jnp.minimum(b * blk, n - blk), c), carry)


def _dense_round(state, inputs, inner, block: int):
    """One round over every lane in order, `block_size(block, n)` lanes at a time, by slices
    instead of gathers (the last block ends at lane n and may overlap the one before it: its
    lanes are stepped again, which changes nothing a finished lane holds and only moves a
    running one further along)."""
    n = jax.tree_util.tree_leaves(state)[0].shape[-1]
    blk = block_size(block, n)

    def body(start, state):
        return _paste(state, inner(_cut(state, start, blk), _cut(inputs, start, blk)), start)

    return _by_slices(n, blk, -(-n // blk), state, body)


FINISH = 256
"""`run_lanes`'s default `finish`: lanes of the last block, stepped until done."""


def run_lanes(step, running, state, inputs, *, first_pass: int, block: int,
              tail: int | None = None, dense_first: bool = False, finish: int | None = None):
    """Step the lanes of `state` until none is running (see the module docstring).

    **Arguments:**

    - `step(state, inputs) -> state` and `running(state) -> bool (L,)` on batch-minor pytrees;
      a lane that is not running must come out of `step` unchanged.
    - `state`, `inputs`: pytrees whose leaves have the lane axis last.
    - `first_pass`: steps per round: each round gathers the running lanes into blocks of
      `block` lanes and steps each block `first_pass` times (a lane that finishes inside a
      round wastes at most `first_pass - 1` steps); rounds repeat while any lane runs.
      0 runs one round of blocks that each step until their own lanes are done.
    - `tail`: on a batch of at least two blocks, the live lanes beyond the last full block
      of a round run in blocks of `tail` lanes (`over_live_blocks`), so the last rounds,
      with few lanes left, no longer step a whole block of padding; the step is compiled for
      both block sizes. None or 0: one block size.
    - `dense_first`: the first round steps every lane, in order, by slices of the state and
      inputs (`_dense_round`) instead of gathering the running ones: for batches where
      nearly every lane runs at the start (plain phantom with `splits` = 1 and `hull` = 0:
      only the culled pairs do not), whose first round then costs no gather and no scatter. Measured
      (2026-12-24, `pj.intersect` phantom float32, 2 host devices, interleaved, same bits):
      1.03-1.05x on 2^20 rays at the bent curve, 1.01x on 2^18 "general" pairs.
    - `finish` (default `FINISH` = 256 lanes): once no more than `finish` lanes run, they are
      gathered into one block of `finish` lanes, which steps until all of them are done
      (one gather and one scatter), instead of a round per `first_pass` steps, each with its
      compaction over the whole batch and a block of at least `tail` lanes. A batch's
      slowest lanes (a few dozen pieces that take 40-80 steps where the median takes 3-8)
      made ~10 such rounds. 0 (or a block that is no larger) keeps the rounds to the end.
      Measured (2026-12-24, 16384 float32 pairs, one device, interleaved, same bits):
      phantom 1.06-1.12x, certified 1.11-1.15x; at 2048 pairs 1.7x and 1.8x. Through
      `pj.intersect` on 2 host devices (general pairs, float32, interleaved): phantom
      1.01x (2^18 pairs), certified 1.03-1.04x (2^16), exact 1.13x, linearized 1.09x, CPA
      1.01x (2^18); a `finish` of 64 or 32 measured 0.95-0.97x of 256 for exact and
      certified.

    **Returns:** the final state.
    """

    def one_round(state, inner):
        def body(idx, state):
            return _put(state, idx, inner(_take(state, idx), _take(inputs, idx)))

        return over_live_blocks(running(state), block, state, body, tail=tail)

    until_done = lambda s, x: lax.while_loop(lambda s: jnp.any(running(s)), lambda s: step(s, x), s)
    if first_pass == 0:
        return one_round(state, until_done)
    fixed = lambda s, x: lax.fori_loop(0, first_pass, lambda i, s: step(s, x), s)
    if dense_first:
        state = _dense_round(state, inputs, fixed, block)
    finish = FINISH if finish is None else finish
    n = jax.tree_util.tree_leaves(state)[0].shape[-1]
    if not finish or block_size(finish, n) >= block_size(block, n):
        return lax.while_loop(lambda s: jnp.any(running(s)), lambda s: one_round(s, fixed), state)
    more = lambda s: jnp.sum(running(s).astype(jnp.int32)) > block_size(finish, n)
    state = lax.while_loop(more, lambda s: one_round(s, fixed), state)

    def last(idx, state):  # at most one block: no more than `finish` lanes run
        return _put(state, idx, until_done(_take(state, idx), _take(inputs, idx)))

    return over_live_blocks(running(state), finish, state, last)


def map_prefix(f, count, args, *, block: int = 1024):
    """`f(*args)` on lanes `0 .. count - 1` of `args` (lane axis last), by slices of
    `block_size(block, n)` lanes; a lane from `count` on gets either `f` of itself (it shares
    a slice with the last of those) or `f` of lane n - 1.

    For a block whose live lanes come first and whose other lanes all repeat its last lane
    (a block that `map_live` gathered: padding repeats lane n - 1): every lane then gets `f`
    of itself, at the cost of the live lanes, not of the whole block. `f` must act lane by
    lane: the last slice ends at lane n and may repeat lanes of the one before it, which get
    the same values again.
    """
    n = jax.tree_util.tree_leaves(args)[0].shape[-1]
    blk = block_size(block, n)
    # lane n - 1's values from the last slice (a slice of 1 lane would compile `f` for a
    # second size: ~4-7 s more for certified's program)
    last = f(*_cut(args, n - blk, blk))
    out = jax.tree_util.tree_map(
        lambda x: jnp.broadcast_to(x[..., -1:], x.shape[:-1] + (n,)), last)
    body = lambda start, out: _paste(out, f(*_cut(args, start, blk)), start)
    return _by_slices(n, blk, (count + blk - 1) // blk, out, body)


def map_live(f, live, args, fill, *, block: int = 4096, with_index: bool = False,
             pad_index: bool = False):
    """`f(*args)` on the live lanes only, gathered `block` at a time; `fill` elsewhere.

    **Arguments:** `f` maps batch-minor args to a batch-minor pytree; `live` `(L,)` bool;
    `fill` a pytree of scalars (one per output leaf) for the lanes that are not live;
    `with_index`: call `f(lane, *args)` with the block's lane indices (int32; the block's
    padding repeats lane L - 1, as a gather of `arange(L)` would), instead of passing an
    `arange(L)` among the args (an L-long array of fresh pages per call); `pad_index`
    (with `with_index`): the padding's index is L instead, so that `f` can tell its padding
    lanes (their args still repeat lane L - 1's) and give them no work.

    **Returns:** the outputs, `(..., L)` per leaf.
    """
    n = live.shape[-1]
    blk = block_size(block, n)
    # `f` is traced once: the shapes of its outputs (for `fill`) and the loop's body read the
    # same trace (a jitted `f` keeps it; XLA inlines the call). Traced twice, once by
    # `jax.eval_shape` and again for the body, the certified program's exact fallback and
    # piece certificate (its `f`s here) made its trace 6.0-6.2 s instead of 3.5 s.
    f = jax.jit(f)

    def g(idx):  # the arguments of `f` for the lanes `idx`
        block_args = tuple(_take(args, idx))
        lane = idx if pad_index else jnp.minimum(idx, n - 1)
        return ((lane,) + block_args) if with_index else block_args

    shapes = jax.eval_shape(f, *g(jnp.zeros((blk,), jnp.int32)))
    out = jax.tree_util.tree_map(
        lambda sd, v: jnp.full(sd.shape[:-1] + (n,), v, sd.dtype), shapes, fill
    )

    def body(idx, out):
        return _put(out, idx, f(*g(idx)))

    return over_live_blocks(live, block, out, body)  # (its blocks are `blk` lanes)

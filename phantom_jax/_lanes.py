"""Small per-lane vector arithmetic written out, for kernels that vmap into structure-of-arrays.

A kernel works on one ray and one curve; under `vmap` with the batch last (the layout of
`AbstractMethod.batch_kernel`) a `(3,)` vector of one lane becomes a `(3, B)` array. On XLA
CPU a reduction over such a small leading axis (`jnp.sum(v * v)`, `jnp.max` over the four
control points, `jnp.all(jnp.isfinite(p))`) is emitted as a reduce that ends its fusion and
runs an order of magnitude slower than the same arithmetic written as elementwise operations
on the axis' slices, and a small matrix product (`(4, 3) @ (3, 3)`) becomes a batched dot.
Measured on this 2-core CPU (load ~10, ratios within one run, `(4, 3, 2^18)` float32): `jnp.max`
over the two small axes 4.2e6 lanes/s, the same maximum written out 3.7e8; `jnp.all` of
`isfinite` 5.0e7 vs 3.4e8; the ray-frame transform as a matmul 2.6e6 vs written out 6.0e6.

These helpers write the reductions out (same order of operations as a sequential sum, so the
results are those of the reductions they replace up to the summation order XLA picked).
Every function reduces over ALL axes of its per-lane argument unless it says otherwise.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np


def _elements(x):
    return [x[i] for i in np.ndindex(*x.shape)] if x.ndim else [x]


def dot(a, b):
    """$\\sum_i a_i b_i$ over the first axis (e.g. two `(3,)` vectors of one lane, or two
    lists of per-lane coordinates)."""
    acc = a[0] * b[0]
    for i in range(1, len(a)):
        acc = acc + a[i] * b[i]
    return acc


def norm2(a):
    """$|a|^2$ over the first axis."""
    return dot(a, a)


def total(x):
    """The sum of the elements (in index order)."""
    return functools.reduce(jnp.add, _elements(x))


def argmin(x):
    """Index of the first smallest entry of a 1-D `x` (as `jnp.argmin`)."""
    best, idx = x[0], jnp.zeros((), jnp.int32)
    for i in range(1, x.shape[0]):
        better = x[i] < best
        best = jnp.where(better, x[i], best)
        idx = jnp.where(better, i, idx)
    return idx


def pick(x, idx):
    """`x[idx]` for a 1-D `x` and a traced index, as a chain of selects (no gather)."""
    out = x[0]
    for i in range(1, x.shape[0]):
        out = jnp.where(idx == i, x[i], out)
    return out


def amax(x):
    """The largest element."""
    return functools.reduce(jnp.maximum, _elements(x))


def amin(x):
    """The smallest element."""
    return functools.reduce(jnp.minimum, _elements(x))


def all_(x):
    """Whether every element is true."""
    return functools.reduce(jnp.logical_and, _elements(x))


def any_(x):
    """Whether any element is true."""
    return functools.reduce(jnp.logical_or, _elements(x))


def rows(x):
    """The entries of `x` along its first axis, as a list of `x.shape[0]` arrays (each
    indexed once: under vmap an index is an operation to trace, ~0.1 ms)."""
    return [x[i] for i in range(x.shape[0])]


def column_max(x):
    """`(k, m) -> (m,)`: the largest entry of each column (e.g. the box of control points)."""
    return functools.reduce(jnp.maximum, rows(x))


def column_min(x):
    """`(k, m) -> (m,)`: the smallest entry of each column."""
    return functools.reduce(jnp.minimum, rows(x))


def transform(points, offset, rotation):
    """`(points - offset) @ rotation.T` for `(k, 3)` points, written out: `(k, 3)`."""
    rel = points - offset
    return jnp.stack(
        [rel[:, 0] * rotation[j, 0] + rel[:, 1] * rotation[j, 1] + rel[:, 2] * rotation[j, 2]
         for j in range(3)],
        axis=-1,
    )

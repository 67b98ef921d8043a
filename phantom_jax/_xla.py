"""XLA compile options for the package's kernel programs.

On CPU, XLA's LLVM back end prefers 256-bit vectors by default (`xla_cpu_prefer_vector_width`),
also on a CPU with AVX-512. Our kernels are long chains of elementwise float arithmetic over
the lane axis (each per-lane field one vector: `_schedule.batch_minor`), so 512-bit vectors
do twice the lanes per instruction. Measured (2026-12-24 06:41, load 0.7-1.9, this 2-core
AVX-512 VM, 2 host devices; `python experiments/bench_compile_options.py --n 262144`: 2^18
"general" pairs, `pj.intersect` warm, the kernel compiled with and without the option,
alternating in one process), with / without: float32 phantom 1.15-1.17x, linearized 1.08x,
exact 1.09x, CPA 1.07x, certified 1.01-1.06x, cylinders 1.00x; float64 phantom 1.16x,
linearized 1.12x, exact 1.08x, CPA 1.06x, certified 1.04x, cylinders 1.00x. `pj.trace` of
phantom on a 10^4-segment curly-hair scene 1.11x (camera rays) and 1.14x (random rays). One
phantom block loop alone (4064 lanes, 10 steps, one core): 8.6-9.2e7 -> 1.09-1.18e8
lane-steps/s. Every output bit-identical (elementwise IEEE arithmetic at another width),
except float32 CPA (s on 377 of 2^18 pairs, |ds| <= 2e-6; normals by <= 3e-5; no hit flag)
and float64 cylinders (|ds| <= 2e-15); not traced to one op (elementwise arithmetic gives
the same bits at any width, so a reduction or a math routine vectorised differently is the
likely cause). On a CPU without AVX-512 the option should change nothing: LLVM takes the
width as a preference within the target's vector registers (not tested here: this box has
AVX-512). Other backends get no options.

`jit(f)` is `jax.jit(f)` (or `eqx.filter_jit(f)`) whose *top-level* calls compile with
`compiler_options()` on the CPU backend, for the methods whose answers do not move with them
(`AbstractMethod.wide_vectors`: phantom, certified, exact, linearized; not CPA and
cylinders, whose eager answers then stay bit-identical to their answers under the caller's
`jax.jit`). JAX refuses compiler options on a jit nested in another trace, so a call with
traced arguments (under the caller's `jax.jit`, `vmap`, `grad`) takes the same function
jitted without them: there the caller's own program decides. A caller who jits a whole
pipeline can pass `pj.compiler_options()` to their `jax.jit`.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax

_CPU_OPTIONS = {"xla_cpu_prefer_vector_width": 512}


def compiler_options(backend: str | None = None) -> dict:
    """The compile options the package's eager kernels use on `backend` (default: JAX's
    default backend): `{"xla_cpu_prefer_vector_width": 512}` on CPU, none elsewhere. Pass
    them to your own top-level jit: `jax.jit(f, compiler_options=pj.compiler_options())`."""
    backend = jax.default_backend() if backend is None else backend
    return dict(_CPU_OPTIONS) if backend == "cpu" else {}


def is_traced(*trees) -> bool:
    """Whether any leaf of `trees` is a tracer (the call runs inside a jit, vmap or grad)."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(trees))


def jit(fun=None, *, filter: bool = False, method_arg: int | None = None, **jit_kwargs):
    """`jax.jit(fun, **jit_kwargs)` (`eqx.filter_jit` with `filter`) compiled with
    `compiler_options()` where it is called at the top level (module docstring) and, with
    `method_arg`, only where that positional argument is a method whose `wide_vectors` is
    True (`AbstractMethod`). Usable as a decorator, with or without arguments."""
    if fun is None:
        return functools.partial(jit, filter=filter, method_arg=method_arg, **jit_kwargs)
    make = eqx.filter_jit if filter else jax.jit
    plain = make(fun, **jit_kwargs)

    @functools.lru_cache(maxsize=None)
    def tuned(backend: str):
        opts = compiler_options(backend)
        return make(fun, compiler_options=opts, **jit_kwargs) if opts else plain

    def pick(args, kwargs):
        wide = method_arg is None or getattr(args[method_arg], "wide_vectors", False)
        if not wide or is_traced(args, kwargs):
            return plain
        return tuned(jax.default_backend())

    @functools.wraps(fun)
    def call(*args, **kwargs):
        return pick(args, kwargs)(*args, **kwargs)

    call.plain = plain
    # the program a call with these arguments runs, lowered (its `.compile()` is the one the
    # call compiled: experiments/bench_memory.py reads its memory analysis)
    call.lower = lambda *args, **kwargs: pick(args, kwargs).lower(*args, **kwargs)
    return call

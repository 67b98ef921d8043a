"""A/B of the package's XLA compile options (`phantom_jax._xla`): `pj.intersect` with its
kernel compiled with `pj.compiler_options()` against the same kernel without them, for every
method (also CPA and cylinders, which `pj.intersect` compiles without them:
`AbstractMethod.wide_vectors`).

The two programs alternate in one process (a noisy machine moves both alike), each timing the
median of `--repeats` warm calls ended by `block_until_ready`; the outputs are compared bit
for bit (and, where they differ, by how much). Settings: `--n` pairs of a family, or the
issue's single-curve setting (`--family curve`: rays at one bent, tapered curve).

    python experiments/bench_compile_options.py [--n 262144] [--dtypes float32,float64]
        [--methods phantom,certified,cpa,linearized,cylinders,exact] [--family general]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from phantom_jax._compare import add_cpu_devices_arg, use_cpu_devices  # noqa: E402


def _pairs(family, n, dtype):
    import numpy as np

    import phantom_jax as pj
    from phantom_jax import families

    if family == "curve":
        import _embree

        cp, cr = _embree.bent_tapered_curve(np.float32)
        o, d = _embree.rays_at_curve(n, cp, cr)
        return (pj.Rays(o.astype(dtype), d.astype(dtype)),
                pj.Curves(cp.astype(dtype), cr.astype(dtype)))
    return families.make_family(family, n, seed=3, dtype=np.dtype(dtype))


def _diff(a, b):
    """Fields of two Hits that differ: {name: (pairs differing, max |difference|)}."""
    import numpy as np

    out = {}
    for f in dataclasses.fields(a):
        x, y = np.asarray(getattr(a, f.name)), np.asarray(getattr(b, f.name))
        same = np.array_equal(x, y, equal_nan=True) if x.dtype.kind == "f" else np.array_equal(x, y)
        if not same:
            ne = x != y
            if x.ndim > 1:
                ne = ne.any(axis=tuple(range(1, x.ndim)))
            big = None
            if x.dtype.kind == "f":
                both = np.isfinite(x) & np.isfinite(y)
                big = float(np.max(np.abs(x[both].astype(float) - y[both].astype(float)), initial=0))
            out[f.name] = (int(ne.sum()), big)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=1 << 18)
    p.add_argument("--dtypes", default="float32,float64")
    p.add_argument("--methods", default="phantom,certified,cpa,linearized,cylinders,exact")
    p.add_argument("--family", default="general")
    p.add_argument("--repeats", type=int, default=7)
    add_cpu_devices_arg(p)
    args = p.parse_args(argv)

    import jax
    import numpy as np

    import phantom_jax as pj
    from phantom_jax import _api

    print(f"device {jax.devices()[0].platform} x {len(jax.devices())}, jax {jax.__version__}, "
          f"options {pj.compiler_options()}; load {os.getloadavg()}")
    print("| method | dtype | without (pairs/s) | with (pairs/s) | speed-up | outputs |")
    print("|---|---|---|---|---|---|")
    from phantom_jax import _xla

    tuned = _api._kernel
    forced = _xla.jit(_api._sharded_batch, filter=True)  # the options for every method
    for dtype in args.dtypes.split(","):
        jax.config.update("jax_enable_x64", dtype == "float64")
        rays, curves = _pairs(args.family, args.n, dtype)
        for m in args.methods.split(","):
            variants = {"without": tuned.plain, "with": forced}
            times = {k: [] for k in variants}
            outs = {}
            for rep in range(args.repeats + 1):
                for k, kern in variants.items():
                    _api._kernel = kern
                    try:
                        t0 = time.perf_counter()
                        h = jax.block_until_ready(pj.intersect(rays, curves, method=m))
                        dt = time.perf_counter() - t0
                    finally:
                        _api._kernel = tuned
                    if rep == 0:
                        outs[k] = h  # the warm-up call
                    else:
                        times[k].append(dt)
            rate = {k: args.n / np.median(v) for k, v in times.items()}
            d = _diff(outs["without"], outs["with"])
            same = "bit-identical" if not d else "; ".join(
                f"{k} on {c}" + (f" (max {v:.2g})" if v is not None else "") for k, (c, v) in d.items())
            print(f"| {m} | {dtype} | {rate['without']:.3g} | {rate['with']:.3g} | "
                  f"{rate['with'] / rate['without']:.2f}x | {same} |")
    print(f"load after {os.getloadavg()}")


if __name__ == "__main__":
    use_cpu_devices(sys.argv[1:])
    main(sys.argv[1:])

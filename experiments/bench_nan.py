"""NaN rays cost nothing (Embree's NaN test): a batch in which half the rays carry NaN
origins takes no longer than the clean batch.

What it shows: `pj.intersect` checks every pair first and hands a bad pair a stand-in that
every method culls at once, so NaN lanes neither iterate nor lengthen the vmapped loops.
Prints, per method: the median wall time of 5 timed calls (after a warm-up call that
compiles), for the clean batch and the 50% NaN batch, their ratio, and the iteration
totals; the device and dtype.

Usage: python experiments/bench_nan.py [--quick] [--n 16384] [--dtype float32]
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import numpy as np

import phantom_jax as pj


def _time(f, *args, repeats=5):
    jax.block_until_ready(f(*args))  # warm-up (compile)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main(quick: bool = False, n: int | None = None, dtype: str = "float64",
         methods=("phantom", "exact", "cpa", "linearized", "cylinders")) -> dict:
    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    n = n or (2048 if quick else 16384)
    if quick:
        methods = ("phantom", "exact")
    rays, curves = pj.families.make_family("general", n, seed=0, dtype=np.dtype(dtype))
    o = np.array(rays.origins)
    o[::2, 0] = np.nan  # 50% NaN rays, interleaved
    nan_rays = pj.Rays(o, rays.directions, rays.tmin, rays.tmax)
    print(f"device: {jax.devices()[0]}  dtype: {dtype}  pairs: {n}  (median of 5 after warm-up)")
    out = {}
    for m in methods:
        f = jax.jit(lambda r, c, m=m: pj.intersect(r, c, m))
        tc = _time(f, rays, curves)
        tn = _time(f, nan_rays, curves)
        ic = int(f(rays, curves).iterations.sum())
        inn = int(f(nan_rays, curves).iterations.sum())
        out[m] = dict(clean_s=tc, nan50_s=tn, ratio=tn / tc, iters_clean=ic, iters_nan50=inn)
        print(f"{m:11s} clean {tc * 1e3:8.2f} ms   50% NaN {tn * 1e3:8.2f} ms   ratio "
              f"{tn / tc:5.2f}   iterations {ic} -> {inn}", flush=True)
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--n", type=int, default=None)
    ap.add_argument("--dtype", default="float64", choices=["float32", "float64"])
    a = ap.parse_args()
    main(quick=a.quick, n=a.n, dtype=a.dtype)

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
import pathlib
import sys

import jax
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _style as style  # noqa: E402

import phantom_jax as pj  # noqa: E402


def main(quick: bool = False, n: int | None = None, dtype: str = "float64", methods=None) -> dict:
    """**Arguments:** `methods`: names (default every registered method; quick: phantom and
    exact)."""
    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    n = n or (2048 if quick else 16384)
    methods = ("phantom", "exact") if quick else (methods or pj.available_methods())
    rays, curves = pj.families.make_family("general", n, seed=0, dtype=np.dtype(dtype))
    o = np.array(rays.origins)
    o[::2, 0] = np.nan  # 50% NaN rays, interleaved
    nan_rays = pj.Rays(o, rays.directions, rays.tmin, rays.tmax)
    print(f"device: {style.device(dtype)}  pairs: {n}  (median of 5 after warm-up)")
    out = {}
    for m in methods:
        clean = style.time_call(pj.intersect, rays, curves, m, repeats=5)
        nan = style.time_call(pj.intersect, nan_rays, curves, m, repeats=5)
        tc, tn = clean.median_s, nan.median_s
        ic = int(clean.result.iterations.sum())
        inn = int(nan.result.iterations.sum())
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

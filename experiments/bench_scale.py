"""Scale: all-pairs `pj.intersect_pairwise` and `pj.trace` without `chunk_size`, in bounded memory.

What it shows (issue 13's benchmark): the call picks its own chunk from the memory budget,
gathers each chunk's pairs from the un-broadcast rays and curves, and its peak memory is
the output plus one chunk's working set, as `_memory.estimate_bytes` predicts:

- `3m`: 2048 rays x 1500 curves (3.1 M pairs), phantom, float32 (the call the old guard
  refused with "needs about 12.86 GiB");
- `1e8`: 10^4 rays x 10^4 curves (10^8 pairs), phantom, float32 (output 5.3 GB);
- `trace1e7` / `trace1e6` / `trace-quick`: `pj.trace` of 10^7 / 10^6 / 2 x 10^4 secondary
  rays (origins uniform in the scene's box, directions uniform) on a curly-hair scene of
  10^5 / 10^5 / 10^4 segments (`pj.models.curly_hair`), phantom, float32 (issue 11: rays
  stream through in bounded memory); the model is `_memory.plan_trace`'s.

Each case runs in a fresh subprocess: a warm-up call of 66 000 pairs compiles the chunk
kernel (the same 65536-pair shape the timed call uses), then the timed calls (median of
`--repeats`; the 10^8 and the 10^6+ ray cases once). Printed: the chosen chunk, wall time, pairs per second,
the resident set before the timed call, its peak during it (VmHWM, reset through
/proc/self/clear_refs) and during the whole process, and the model's prediction beside
each (`base + estimate`; the estimate counts compiling, which a warm call does not do, so
it is conservative there). Rays are `make_family("general")` rays and curves, so most pairs
are misses, as in an all-pairs query.

Usage:
    python experiments/bench_scale.py --quick      # 2048 x 150 pairs only (~1 min idle)
    python experiments/bench_scale.py --only 3m    # the 3.1 M case (~1-2 min idle)
    python experiments/bench_scale.py              # 3m and 1e8 (the 10^8 one takes ~4+ min)
    python experiments/bench_scale.py --only trace1e6   # 10^6 rays, 10^5 segments
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _rss  # noqa: E402

CHILD = r"""
import os, statistics, sys, time
import numpy as np
n_rays, n_curves, method, dtype, repeats = (int(sys.argv[1]), int(sys.argv[2]), sys.argv[3],
                                            sys.argv[4], int(sys.argv[5]))
import jax
if dtype == "float64":
    jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import phantom_jax as pj
from phantom_jax import _memory
from phantom_jax._base import resolve_method
from _rss import emit, measure, status

dt = np.dtype(dtype)
m = resolve_method(method, {})
last = [0.0, 0.0]
def progress(done, total):
    now = time.perf_counter()
    if done == total or now - last[0] > 30:
        last[0] = now
        print(f"  ... {done}/{total}, {now - last[1]:.0f} s", file=sys.stderr, flush=True)
if n_curves > 0:  # all pairs of n_rays x n_curves
    rays, _ = pj.families.make_family("general", n_rays, seed=0, dtype=dt)
    _, curves = pj.families.make_family("general", n_curves, seed=1, dtype=dt)
    n = n_rays * n_curves
    plan = _memory.plan_chunk(m, dt, n)
    est = _memory.estimate_bytes(m, dt, n, plan.chunk)
    fixed = _memory.model_constants(m, dt)[0]
    warm_rays = -(-(plan.chunk + 1) // n_curves)  # > one chunk: the timed chunk shape compiles
    call = lambda r, p=None: pj.intersect_pairwise(r, curves, method, progress=p)
    what = f"{n_rays} rays x {n_curves} curves = {n:,} pairs"
else:  # pj.trace of n_rays secondary rays on a curly-hair scene of -n_curves segments
    curves = pj.models.curly_hair(n_segments=-n_curves, seed=0).to_curves(dtype=dt)
    t0 = time.perf_counter()
    scene = pj.Scene(curves)
    build_s = time.perf_counter() - t0
    pts = np.asarray(curves.points, np.float64).reshape(-1, 3)
    rng = np.random.default_rng(1)
    o = rng.uniform(pts.min(0), pts.max(0), (n_rays, 3))
    d = rng.normal(size=(n_rays, 3))
    rays = pj.Rays(jnp.asarray(o, dt), jnp.asarray(d / np.linalg.norm(d, axis=1, keepdims=True), dt))
    del o, d
    n = n_rays
    plan = _memory.plan_trace(m, dt, n)
    fixed, per_ray = _memory.trace_constants(m, dt)
    est = fixed + per_ray * plan.chunk + _memory.trace_out_bytes_per_ray(dt) * n
    warm_rays = plan.chunk + 1
    call = lambda r, p=None: pj.trace(scene, r, method, progress=p)
    what = f"{n_rays:,} rays on a {-n_curves:,}-segment curly-hair scene ({len(scene)} segments)"
t0 = time.perf_counter()
jax.block_until_ready(call(rays[:warm_rays]))
warm_s = time.perf_counter() - t0
walls, peaks = [], []
for _ in range(repeats):
    last[1] = time.perf_counter()
    h, meas = measure(lambda: call(rays, progress if n > 10**6 else None))
    walls.append(meas["wall_s"])
    peaks.append(meas["peak"])
    hits = int(np.asarray(h.hit).sum())
    del h
emit(dict(meas, what=what, n_rays=n_rays, n_curves=n_curves, n=n, method=method, dtype=dtype,
          chunk=plan.chunk, budget=plan.budget, budget_source=plan.source, estimate=int(est),
          fixed=int(fixed),
          peak_call=max(peaks), peak_process=status("VmHWM"), wall_s=statistics.median(walls),
          walls=walls, warmup_s=warm_s, hits=hits, device=str(jax.devices()[0]),
          load=os.getloadavg()[0]))
"""

CASES = {
    "quick": (2048, 150),
    "3m": (2048, 1500),
    "1e8": (10_000, 10_000),
    # pj.trace (n_curves < 0: a curly-hair scene of -n_curves segments)
    "trace-quick": (20_000, -10_000),
    "trace1e6": (1_000_000, -100_000),
    "trace1e7": (10_000_000, -100_000),
}


def run_case(name, method="phantom", dtype="float32", repeats=3, timeout=3600):
    n_rays, n_curves = CASES[name]
    r = _rss.run_child(CHILD, [n_rays, n_curves, method, dtype, repeats], timeout, cache=True,
                       show_stderr=True)
    r["case"] = name
    return r


def report(r):
    if "error" in r:
        print(f"{r['case']}: ERROR {r['error']}", flush=True)
        return
    mib = lambda b: f"{b / 2**20:8.1f} MiB"
    print(
        f"{r['case']}: {r['what']}, "
        f"{r['method']} {r['dtype']} on {r['device']} (load {r['load']:.1f})\n"
        f"  chunk {r['chunk']} (budget {r['budget'] / 2**30:.2f} GiB: {r['budget_source']})\n"
        f"  time   {r['wall_s']:8.2f} s median of {len(r['walls'])} "
        f"({r['n'] / r['wall_s']:,.0f} {'pairs' if r['n_curves'] > 0 else 'rays'}/s; warm-up {r['warmup_s']:.1f} s)\n"
        f"  memory before {mib(r['base'])}; peak during the call {mib(r['peak_call'])} "
        f"(+{mib(r['peak_call'] - r['base'])}); model base + estimate "
        f"{mib(r['base'] + r['estimate'])} (+{mib(r['estimate'])}, "
        f"{r['estimate'] / max(r['peak_call'] - r['base'], 1):.2f}x the measured increase)\n"
        f"  warm model (the estimate less its fixed part, mostly compiling, which the warm "
        f"timed call does not do): +{mib(r['estimate'] - r['fixed'])} "
        f"({(r['estimate'] - r['fixed']) / max(r['peak_call'] - r['base'], 1):.2f}x)\n"
        f"  process peak {mib(r['peak_process'])}; {r['hits']} hits",
        flush=True,
    )


def main(quick: bool = False, only=None, repeats: int = 3) -> dict:
    names = ["quick"] if quick else (only or ["3m", "1e8"])
    out = {}
    for name in names:
        big = name in ("1e8", "trace1e6", "trace1e7")  # minutes each: once
        r = run_case(name, repeats=1 if big else repeats)
        report(r)
        out[name] = r
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", nargs="*", choices=sorted(CASES))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", help="also save the results to this file")
    a = ap.parse_args()
    res = main(a.quick, a.only, a.repeats)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)

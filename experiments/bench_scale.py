"""Scale: all-pairs `pj.intersect_pairwise` without `chunk_size`, in bounded memory.

What it shows (issue 13's benchmark): the call picks its own chunk from the memory budget,
gathers each chunk's pairs from the un-broadcast rays and curves, and its peak memory is
the output plus one chunk's working set, as `_memory.estimate_bytes` predicts:

- `3m`: 2048 rays x 1500 curves (3.1 M pairs), phantom, float32 (the call the old guard
  refused with "needs about 12.86 GiB");
- `1e8`: 10^4 rays x 10^4 curves (10^8 pairs), phantom, float32 (output 5.3 GB).

Each case runs in a fresh subprocess: a warm-up call of 66 000 pairs compiles the chunk
kernel (the same 65536-pair shape the timed call uses), then the timed calls (median of
`--repeats`; the 10^8 case once). Printed: the chosen chunk, wall time, pairs per second,
the resident set before the timed call, its peak during it (VmHWM, reset through
/proc/self/clear_refs) and during the whole process, and the model's prediction beside
each (`base + estimate`; the estimate counts compiling, which a warm call does not do, so
it is conservative there). Rays are `make_family("general")` rays and curves, so most pairs
are misses, as in an all-pairs query.

Usage:
    python experiments/bench_scale.py --quick      # 2048 x 150 pairs only (~1 min idle)
    python experiments/bench_scale.py --only 3m    # the 3.1 M case (~1-2 min idle)
    python experiments/bench_scale.py              # both cases (the 10^8 one takes ~10+ min)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)

CHILD = r"""
import json, os, statistics, sys, time
import numpy as np
n_rays, n_curves, method, dtype, repeats = (int(sys.argv[1]), int(sys.argv[2]), sys.argv[3],
                                            sys.argv[4], int(sys.argv[5]))
import jax
if dtype == "float64":
    jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import phantom_jax as pj
from phantom_jax import _memory

def status(key):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024

def reset_peak():
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass

dt = np.dtype(dtype)
rays, _ = pj.families.make_family("general", n_rays, seed=0, dtype=dt)
_, curves = pj.families.make_family("general", n_curves, seed=1, dtype=dt)
n = n_rays * n_curves
plan = _memory.plan_chunk(pj.Phantom() if method == "phantom" else method, dt, n)
# warm-up: more than one chunk, so the kernel of the timed call's chunk shape is compiled
warm_rays = -(-(plan.chunk + 1) // n_curves)
t0 = time.perf_counter()
jax.block_until_ready(pj.intersect_pairwise(rays[:warm_rays], curves, method))
warm_s = time.perf_counter() - t0
last = [0.0]
def progress(done, total):
    now = time.perf_counter()
    if done == total or now - last[0] > 30:
        last[0] = now
        print(f"  ... {done}/{total} pairs, {now - t1:.0f} s", file=sys.stderr, flush=True)
walls, peaks = [], []
for _ in range(repeats):
    h = None
    base = status("VmRSS")
    reset_peak()
    t1 = time.perf_counter()
    h = pj.intersect_pairwise(rays, curves, method, progress=progress if n > 10**7 else None)
    jax.block_until_ready(h)
    walls.append(time.perf_counter() - t1)
    peaks.append(status("VmHWM"))
    hits = int(np.asarray(h.hit).sum())
    del h
est = _memory.estimate_bytes(pj.Phantom() if method == "phantom" else method, dt, n, plan.chunk)
print(json.dumps(dict(
    n_rays=n_rays, n_curves=n_curves, pairs=n, method=method, dtype=dtype, chunk=plan.chunk,
    budget=plan.budget, budget_source=plan.source, estimate=est, base=base,
    peak_call=max(peaks), peak_process=status("VmHWM"), wall_s=statistics.median(walls),
    walls=walls, warmup_s=warm_s, hits=hits, device=str(jax.devices()[0]),
    load=os.getloadavg()[0])))
"""

CASES = {
    "quick": (2048, 150),
    "3m": (2048, 1500),
    "1e8": (10_000, 10_000),
}


def run_case(name, method="phantom", dtype="float32", repeats=3, timeout=3600):
    n_rays, n_curves = CASES[name]
    env = dict(os.environ)
    env.setdefault("PYTHONPATH", ROOT)
    cmd = [sys.executable, "-c", CHILD, str(n_rays), str(n_curves), method, dtype, str(repeats)]
    try:
        r = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return dict(case=name, error=f"timeout after {timeout} s")
    if r.returncode != 0:
        return dict(case=name, error=f"exit {r.returncode}")
    out = json.loads(r.stdout.strip().splitlines()[-1])
    out["case"] = name
    return out


def report(r):
    if "error" in r:
        print(f"{r['case']}: ERROR {r['error']}", flush=True)
        return
    mib = lambda b: f"{b / 2**20:8.1f} MiB"
    print(
        f"{r['case']}: {r['n_rays']} rays x {r['n_curves']} curves = {r['pairs']:,} pairs, "
        f"{r['method']} {r['dtype']} on {r['device']} (load {r['load']:.1f})\n"
        f"  chunk {r['chunk']} (budget {r['budget'] / 2**30:.2f} GiB: {r['budget_source']})\n"
        f"  time   {r['wall_s']:8.2f} s median of {len(r['walls'])} "
        f"({r['pairs'] / r['wall_s']:,.0f} pairs/s; warm-up {r['warmup_s']:.1f} s)\n"
        f"  memory before {mib(r['base'])}; peak during the call {mib(r['peak_call'])} "
        f"(+{mib(r['peak_call'] - r['base'])}); model base + estimate "
        f"{mib(r['base'] + r['estimate'])} (+{mib(r['estimate'])}, "
        f"{r['estimate'] / max(r['peak_call'] - r['base'], 1):.2f}x the measured increase)\n"
        f"  process peak {mib(r['peak_process'])}; {r['hits']} hits",
        flush=True,
    )


def main(quick: bool = False, only=None, repeats: int = 3) -> dict:
    names = ["quick"] if quick else (only or ["3m", "1e8"])
    out = {}
    for name in names:
        r = run_case(name, repeats=1 if name == "1e8" else repeats)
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

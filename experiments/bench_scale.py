"""Scale: 10^7 ray/curve pairs through `pj.intersect` in bounded memory.

What it shows: with `chunk_size`, the kernel's working set is bounded by the chunk, so peak
memory grows only with the inputs and outputs (about 100 itemsizes per pair), not with the
kernel's intermediates; and the memory guard raises a clear MemoryError (before allocating)
for a batch that cannot fit.

Each measurement runs in a fresh subprocess so that its peak RSS (`ru_maxrss`) is its own.
It also prints XLA's memory analysis (temporary bytes per pair) for the unchunked kernels,
the numbers behind `_api._WORK_UNITS`.

Usage: python experiments/bench_scale.py [--quick] [--n 10000000] [--chunk 65536]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, resource, sys, time
import numpy as np, jax, jax.numpy as jnp
import phantom_jax as pj
n, chunk, method, dtype = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
dt = np.dtype(dtype)
if dt == np.float64:
    jax.config.update("jax_enable_x64", True)
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
# one curve template and one ray template broadcast to n pairs by small per-pair jitter
rng = np.random.default_rng(0)
x = jnp.linspace(-0.9, 0.9, n, dtype=dt)
o = jnp.stack([x, jnp.zeros_like(x), jnp.full_like(x, 5)], -1)
d = jnp.broadcast_to(jnp.asarray([0, 0, -1], dt), (n, 3))
p = jnp.asarray([[-1, 0, 0], [-1 / 3, 0.2, 0], [1 / 3, -0.2, 0], [1, 0, 0]], dt)
curves = pj.Curves(jnp.broadcast_to(p, (n, 4, 3)), jnp.full((n, 4), 0.05, dt))
rays = pj.Rays(o, d)
t0 = time.perf_counter()
h = pj.intersect(rays, curves, method, chunk_size=chunk if chunk > 0 else None)
jax.block_until_ready(h)
wall = time.perf_counter() - t0
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps(dict(n=n, chunk=chunk, method=method, dtype=dtype, hits=int(h.hit.sum()),
                      peak_rss_mib=peak / 1024, start_rss_mib=base / 1024, wall_s=wall,
                      device=str(jax.devices()[0]))))
"""

ANALYSIS = r"""
import json, sys
import numpy as np, jax
jax.config.update("jax_enable_x64", True)
import phantom_jax as pj
n = 4096
out = {}
for method in sys.argv[1:]:
    rays, curves = pj.families.make_family("general", n, seed=0)
    f = jax.jit(lambda r, c: pj.intersect(r, c, method))
    m = f.lower(rays, curves).compile().memory_analysis()
    out[method] = dict(temp_bytes_per_pair=m.temp_size_in_bytes / n,
                       output_bytes_per_pair=m.output_size_in_bytes / n)
print(json.dumps(out))
"""


def _child(code, *args):
    r = subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True,
                       text=True)
    if r.returncode != 0:
        return dict(error=r.stderr.strip().splitlines()[-1] if r.stderr else r.returncode)
    return json.loads(r.stdout.strip().splitlines()[-1])


def main(quick: bool = False, n: int | None = None, chunk: int = 65536) -> dict:
    n = n or (200_000 if quick else 10_000_000)
    out = {}
    if not quick:
        out["memory_analysis_float64"] = _child(ANALYSIS, "phantom", "exact")
        print("XLA temp bytes per pair:", out["memory_analysis_float64"], flush=True)
    for dtype in ("float32",):
        for c in (chunk,):
            r = _child(CHILD, n, c, "phantom", dtype)
            print(r, flush=True)
            out[f"phantom_{dtype}_n{n}_chunk{c}"] = r
        small = _child(CHILD, n // 10, chunk, "phantom", dtype)
        print(small, flush=True)
        out[f"phantom_{dtype}_n{n // 10}_chunk{chunk}"] = small
    # the guard: a batch far beyond the limit raises before allocating
    guard = (
        "import phantom_jax as pj, numpy as np\n"
        "r = pj.Rays(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32))\n"
        "c = pj.Curves(np.zeros((1, 4, 3), np.float32), np.ones((1, 4), np.float32))\n"
        "import jax.numpy as jnp\n"
        "rb = pj.Rays(jnp.broadcast_to(r.origins, (10**6, 3)), jnp.broadcast_to(r.directions, (10**6, 3)))\n"
        "cb = pj.Curves(jnp.broadcast_to(c.points, (10**6, 4, 3)), jnp.broadcast_to(c.radii, (10**6, 4)))\n"
        "try:\n  pj.intersect(rb[:, None], cb[None, :10**4])\nexcept MemoryError as e:\n"
        "  import json; print(json.dumps(dict(raised='MemoryError', message=str(e))))\n"
    )
    g = _child(guard)
    print(g, flush=True)
    out["guard"] = g
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--n", type=int, default=None)
    ap.add_argument("--chunk", type=int, default=65536)
    a = ap.parse_args()
    main(quick=a.quick, n=a.n, chunk=a.chunk)

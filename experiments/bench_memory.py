"""Measure `pj.intersect`'s memory and fit the model of `phantom_jax/_memory.py`.

What it shows: the peak memory a call adds, per method and dtype, over a range of chunk
sizes and batch sizes, beside the model `F + W c + H n` (`_memory.estimate_bytes`), and the
constants `(F, W)` re-fitted from these runs, printed as the `_MODEL` table to paste into
`_memory.py` (or written there with `--write`). Re-run it after a kernel changes.

Each configuration runs in a fresh subprocess (no compilation cache, so compiling is
counted, as in a user's first call):

- `peak`: the process's peak resident set during the call (`VmHWM` of /proc/self/status,
  reset just before it through /proc/self/clear_refs), `base`: its resident set just before
  it (JAX initialised, inputs built);
  `measured = peak - base` is what the call added;
- `W`: XLA's memory analysis of the one compiled chunk kernel (arguments + temporaries +
  output bytes, per pair; exactly linear in the chunk);
- fit: `W` = the larger of the per-pair XLA figure and the measured slope between the
  smallest and the largest one-chunk runs (RSS grows ~5-15% faster than XLA's buffers),
  `F` = 1.1 x the largest excess of `measured` over `W c + H n` (`H` = the output Hit's
  bytes per pair), rounded up; so the model is above every measured run (by 10% or more on
  the run that set `F`: repeated runs vary by ~8%), and the table prints by how much.

The pairs are every ray of `make_family("general")` against `--curves` of its curves
(`pj.intersect_pairwise`, so the gather from un-broadcast inputs is what is measured).

Usage:
    python experiments/bench_memory.py --quick          # phantom float32, 3 runs (~1 min)
    python experiments/bench_memory.py                  # 5 methods x 2 dtypes (~10 min idle)
    python experiments/bench_memory.py --write          # ... and write the table
    python experiments/bench_memory.py --trace --write  # pj.trace's model (_TRACE_MODEL)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _rss  # noqa: E402
from _rss import ROOT  # noqa: E402

CHILD = r"""
import sys
import numpy as np
method, dtype, n, chunk, m_curves = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
import jax
if dtype == "float64":
    jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import phantom_jax as pj
from phantom_jax import _api
from phantom_jax._base import resolve_method
from _rss import emit, measure, status

dt = np.dtype(dtype)
n_rays = n // m_curves
rays, _ = pj.families.make_family("general", n_rays, seed=0, dtype=dt)
_, curves = pj.families.make_family("general", m_curves, seed=1, dtype=dt)
jax.block_until_ready((rays, curves, jnp.zeros(8, dt) + 1))   # backend up, inputs on device
hwm0 = status("VmHWM")
h, meas = measure(lambda: pj.intersect_pairwise(rays, curves, method, chunk_size=chunk,
                                                memory_limit="inf"))
m = resolve_method(method, {})
src = _api._Sources.build(pj.Rays(rays.origins[:, None], rays.directions[:, None],
                                  rays.tmin[:, None], rays.tmax[:, None]), curves,
                          (n_rays, m_curves))
args = _api._gather(src, np.int32(0), chunk=min(chunk, n))
compiled = _api._kernel.lower(m, (jax.devices()[0],), *args).compile()  # cached: the call compiled it
ma = getattr(compiled, "compiled", compiled).memory_analysis()
emit(dict(meas, method=method, dtype=dtype, n=n, chunk=min(chunk, n), hwm0=hwm0,
          hits=int(np.asarray(h.hit).sum()), xla_arg=ma.argument_size_in_bytes,
          xla_out=ma.output_size_in_bytes, xla_temp=ma.temp_size_in_bytes,
          device=str(jax.devices()[0])))
"""

# pj.trace on a small curly-hair scene: n rays (secondary: random origins in the scene's
# box, random directions), `chunk` rays at a time; XLA's memory analysis of the one-chunk
# traversal program (_scene._trace_all) beside the measured peak.
TRACE_CHILD = r"""
import sys
import numpy as np
method, dtype, n, chunk, m_seg = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
import jax
if dtype == "float64":
    jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import phantom_jax as pj
from phantom_jax import _scene
from phantom_jax._base import resolve_method
from _rss import emit, measure, status

dt = np.dtype(dtype)
curves = pj.models.curly_hair(n_segments=m_seg, seed=0).to_curves(dtype=dt)
scene = pj.Scene(curves)
pts = np.asarray(curves.points, np.float64).reshape(-1, 3)
rng = np.random.default_rng(1)
o = rng.uniform(pts.min(0), pts.max(0), (n, 3))
d = rng.normal(size=(n, 3))
rays = pj.Rays(jnp.asarray(o, dt), jnp.asarray(d / np.linalg.norm(d, axis=1, keepdims=True), dt))
jax.block_until_ready((rays, scene, jnp.zeros(8, dt) + 1))
hwm0 = status("VmHWM")
h, meas = measure(lambda: pj.trace(scene, rays, method, chunk_size=chunk, memory_limit="inf"))
m = resolve_method(method, {})
c = min(chunk, n)
args = tuple(x[:c] for x in (rays.origins, rays.directions, rays.tmin, rays.tmax))
settings = (32, None, False)  # buffer, kernel_batch, shrink_tmax
compiled = _scene._trace_all.lower(m, scene, *args, c, *settings, 1).compile()  # cached
ma = getattr(compiled, "compiled", compiled).memory_analysis()
emit(dict(meas, method=method, dtype=dtype, n=n, chunk=c, hwm0=hwm0, segments=len(scene),
          hits=int(np.asarray(h.hit).sum()), xla_arg=ma.argument_size_in_bytes,
          xla_out=ma.output_size_in_bytes, xla_temp=ma.temp_size_in_bytes,
          device=str(jax.devices()[0])))
"""


def run_child(method, dtype, n, chunk, m_curves, timeout, code=None):
    r = _rss.run_child(code or CHILD, [method, dtype, n, chunk, m_curves], timeout)
    if "error" in r:
        r.update(method=method, dtype=dtype, n=n, chunk=chunk)
    return r


def configs(methods, dtypes, chunks, multi):
    """(method, dtype, n, chunk): one batch at each chunk size, plus one batch of `multi`
    chunks of the smallest size (the host loop, the gather and the in-place write)."""
    out = []
    for method in methods:
        for dtype in dtypes:
            for c in chunks:
                out.append((method, dtype, c, c))  # one chunk: n == c
            if multi > 1:
                out.append((method, dtype, multi * chunks[0], chunks[0]))
    return out


def fit(rows, hit_bytes):
    """Per (method, dtype): W = the larger of XLA's bytes per pair and the measured slope of
    the one-chunk runs (peak increase per pair of chunk, less the output), F = the largest
    excess of a run over the model without F; both rounded up."""
    table = {}
    for key in sorted({(r["method"], r["dtype"]) for r in rows}):
        rs = [r for r in rows if (r["method"], r["dtype"]) == key]
        h = hit_bytes(key[1])
        w = max((r["xla_arg"] + r["xla_out"] + r["xla_temp"]) / r["chunk"] for r in rs)
        one = sorted((r for r in rs if r["n"] == r["chunk"]), key=lambda r: r["chunk"])
        if len(one) >= 2 and one[-1]["chunk"] > one[0]["chunk"]:
            slope = (one[-1]["measured"] - one[0]["measured"]) / (
                one[-1]["chunk"] - one[0]["chunk"]) - h
            w = max(w, slope)
        w = int(math.ceil(w / 16) * 16)
        excess = max(r["measured"] - w * r["chunk"] - h * r["n"] for r in rs)
        # + 10%: runs repeat to within ~8% (phantom float32 at 4096: 253 and 274 MiB)
        f = int(math.ceil(1.1 * max(excess, 0) / 2**20 + 1)) << 20
        table[key] = (f, w)
    return table


def format_table(table, name: str = "_MODEL") -> str:
    """`table` as the source of the dict `name` in `_memory.py` (`_MODEL`, `_TRACE_MODEL`)."""
    lines = [f"{name}: dict[tuple[str, str], tuple[int, int]] = {{"]
    lines += [f'    ("{m}", "{d}"): ({f >> 20} << 20, {w}),' for (m, d), (f, w) in sorted(table.items())]
    return "\n".join(lines + ["}"])


def write_table(table, name: str = "_MODEL"):
    """Write the fitted rows into the dict `name` of `_memory.py`; rows not re-measured are kept."""
    from phantom_jax import _memory

    table = {**getattr(_memory, name), **table}
    path = os.path.join(ROOT, "phantom_jax", "_memory.py")
    src = open(path).read()
    pattern = re.escape(name) + r": dict\[tuple\[str, str\], tuple\[int, int\]\] = \{.*?\n\}"
    new, k = re.subn(pattern, format_table(table, name), src, count=1, flags=re.S)
    if k != 1:
        raise SystemExit(f"could not find the {name} table in _memory.py")
    open(path, "w").write(new)
    print(f"wrote the {name} table into {path}")


def main(quick=False, methods=None, dtypes=None, chunks=None, m_curves=256, timeout=900,
         write=False, multi=None, refit=None) -> dict:
    sys.path.insert(0, ROOT)
    from phantom_jax import _memory

    methods = methods or (["phantom"] if quick else
                          ["phantom", "exact", "cpa", "linearized", "cylinders", "certified"])
    dtypes = dtypes or (["float32"] if quick else ["float32", "float64"])
    chunks = chunks or ([4096, 16384] if quick else [4096, 16384, 65536])
    multi = multi or (4 if quick else 16)
    what = (f"refit of {refit}" if refit else
            f"{len(methods)} methods x {len(dtypes)} dtypes, chunks {chunks}")
    print(f"# bench_memory: {what}; load {os.getloadavg()[0]:.1f}", flush=True)
    rows = []
    if refit:  # the rows of an earlier run (--json), fitted again
        for path in refit:
            with open(path) as f:
                rows += json.load(f)["rows"]
        cfgs = []
    else:
        cfgs = configs(methods, dtypes, chunks, multi)
    for cfg in cfgs:
        t = time.perf_counter()
        r = run_child(*cfg, m_curves=m_curves, timeout=timeout)
        if "error" in r:
            print(f"  {cfg}: ERROR {r['error']}", flush=True)
            continue
        rows.append(r)
        print(f"  {r['method']:>10} {r['dtype']:>7} n={r['n']:>8} chunk={r['chunk']:>6}: "
              f"+{r['measured'] / 2**20:7.1f} MiB (peak {r['peak'] / 2**20:7.1f}), XLA "
              f"{(r['xla_arg'] + r['xla_out'] + r['xla_temp']) / r['chunk']:.0f} B/pair, "
              f"{r['wall_s']:.1f} s call ({time.perf_counter() - t:.0f} s child)", flush=True)
    if not rows:
        return {}
    device = rows[0]["device"]
    table = fit(rows, _memory.hit_bytes_per_pair)
    print(f"\ndevice {device}; fitted constants (F fixed, W per pair of a chunk), H = "
          f"{_memory.hit_bytes_per_pair('float32')} B/pair float32, "
          f"{_memory.hit_bytes_per_pair('float64')} float64:")
    print(format_table(table))
    hdr = (f"\n{'method':>10} {'dtype':>7} {'n':>8} {'chunk':>6} {'measured MiB':>12} "
           f"{'refit MiB':>9} {'ratio':>5} {'table MiB':>9} {'ratio':>5}")
    print(hdr)
    worst, best = 0.0, math.inf
    for r in rows:
        f, w = table[(r["method"], r["dtype"])]
        model = f + w * r["chunk"] + _memory.hit_bytes_per_pair(r["dtype"]) * r["n"]
        cur = _memory.estimate_bytes(r["method"], r["dtype"], r["n"], r["chunk"])
        ratio = model / r["measured"]
        worst, best = max(worst, ratio), min(best, ratio)
        r.update(refit=model, table=cur)
        print(f"{r['method']:>10} {r['dtype']:>7} {r['n']:>8} {r['chunk']:>6} "
              f"{r['measured'] / 2**20:12.1f} {model / 2**20:9.1f} {ratio:5.2f} "
              f"{cur / 2**20:9.1f} {cur / r['measured']:5.2f}")
    print(f"\nrefit model / measured: between {best:.2f} and {worst:.2f} over these runs "
          "('table' = the constants now in _memory.py)")
    if write:
        write_table(table)
    return dict(rows=rows, table={f"{m}/{d}": v for (m, d), v in table.items()})


def fit_trace(rows, memory):
    """Per (method, dtype): `W_t` = the larger of XLA's and the measured growth per ray of
    chunk between the smallest and largest one-chunk runs (less the output per ray), `F_t` =
    1.1 x the largest excess of a run over `W_t c + H_t n`; both rounded up."""
    table = {}
    xla = lambda r: r["xla_arg"] + r["xla_out"] + r["xla_temp"]
    for key in sorted({(r["method"], r["dtype"]) for r in rows}):
        rs = [r for r in rows if (r["method"], r["dtype"]) == key]
        h = memory.trace_out_bytes_per_ray(key[1])
        one = sorted((r for r in rs if r["n"] == r["chunk"]), key=lambda r: r["chunk"])
        w = 0.0
        if len(one) >= 2 and one[-1]["chunk"] > one[0]["chunk"]:
            dc = one[-1]["chunk"] - one[0]["chunk"]
            w = max((xla(one[-1]) - xla(one[0])) / dc,
                    (one[-1]["measured"] - one[0]["measured"]) / dc - h)
        w = int(math.ceil(w / 256) * 256)
        # + 10%: runs repeat to within ~8%
        excess = max(r["measured"] - w * r["chunk"] - h * r["n"] for r in rs)
        table[key] = (int(math.ceil(1.1 * max(excess, 0) / 2**20 + 1)) << 20, w)
    return table


def main_trace(methods=None, dtypes=None, chunks=None, segments=10**4, multi=4, timeout=900,
               write=False, refit=None) -> dict:
    """The trace model: one-chunk runs at each chunk, one run of `multi` chunks."""
    sys.path.insert(0, ROOT)
    from phantom_jax import _memory

    methods = methods or ["phantom", "exact"]
    dtypes = dtypes or ["float32"]
    chunks = chunks or [1024, 4096]
    print(f"# bench_memory --trace: {methods} x {dtypes}, chunks {chunks} (+{multi} x "
          f"{chunks[0]}), curly_hair {segments} segments; load {os.getloadavg()[0]:.1f}",
          flush=True)
    rows = []
    for path in refit or []:  # the rows of an earlier run (--json), fitted again
        with open(path) as f:
            rows += json.load(f)["rows"]
    for method, dtype, n, chunk in ([] if refit else configs(methods, dtypes, chunks, multi)):
        r = run_child(method, dtype, n, chunk, segments, timeout, code=TRACE_CHILD)
        if "error" in r:
            print(f"  {method} {dtype} n={n} chunk={chunk}: ERROR {r['error']}", flush=True)
            continue
        rows.append(r)
        xla = (r["xla_arg"] + r["xla_out"] + r["xla_temp"]) / 2**20
        print(f"  {method:>10} {dtype:>7} n={n:>7} chunk={chunk:>5}: +{r['measured'] / 2**20:7.1f}"
              f" MiB, XLA {xla:.1f} MiB, {r['wall_s']:.1f} s", flush=True)
    if not rows:
        return {}
    table = fit_trace(rows, _memory)
    print(f"\ndevice {rows[0]['device']}; fitted trace constants (F_t, W_t per ray):")
    print(format_table(table, "_TRACE_MODEL"))
    print(f"\n{'method':>10} {'dtype':>7} {'n':>7} {'chunk':>5} {'measured MiB':>12} "
          f"{'refit MiB':>9} {'ratio':>5} {'table MiB':>9} {'ratio':>5}")
    for r in rows:
        ft, wt = table[(r["method"], r["dtype"])]
        f0, w0 = _memory.trace_constants(r["method"], r["dtype"])
        h = _memory.trace_out_bytes_per_ray(r["dtype"]) * r["n"]
        model = ft + wt * r["chunk"] + h
        cur = f0 + w0 * r["chunk"] + h
        r.update(refit=model, table=cur)
        print(f"{r['method']:>10} {r['dtype']:>7} {r['n']:>7} {r['chunk']:>5} "
              f"{r['measured'] / 2**20:12.1f} {model / 2**20:9.1f} {model / r['measured']:5.2f} "
              f"{cur / 2**20:9.1f} {cur / r['measured']:5.2f}")
    if write:
        write_table(table, "_TRACE_MODEL")
    return dict(rows=rows, trace_table={f"{m}/{d}": v for (m, d), v in table.items()})


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--methods", nargs="*")
    ap.add_argument("--dtypes", nargs="*")
    ap.add_argument("--chunks", nargs="*", type=int)
    ap.add_argument("--curves", type=int, default=256, help="curves per ray (pairwise)")
    ap.add_argument("--multi", type=int, default=None,
                    help="chunks in the multi-chunk run (default 4 quick, 16 full)")
    ap.add_argument("--timeout", type=int, default=900)
    ap.add_argument("--write", action="store_true", help="write the fitted table into _memory.py")
    ap.add_argument("--json", help="also save the rows and the table to this file")
    ap.add_argument("--refit", nargs="*",
                    help="fit the rows saved by earlier --json runs (no new runs)")
    ap.add_argument("--trace", action="store_true",
                    help="measure pj.trace instead (default phantom, exact; chunks 1024 4096)")
    ap.add_argument("--segments", type=int, default=10**4, help="--trace: scene size")
    a = ap.parse_args()
    if a.trace:
        out = main_trace(a.methods, a.dtypes, a.chunks, a.segments, a.multi or 4, a.timeout,
                         a.write, a.refit)
    else:
            out = main(a.quick, a.methods, a.dtypes, a.chunks, a.curves, a.timeout, a.write, a.multi,
                   a.refit)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)

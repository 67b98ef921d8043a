"""Benchmark: pair tests per second of every method on the same pairs, and the paper's ratios.

What it measures: `pj.intersect` under `jax.jit` on N pairs of the seeded "general" family
(rays aimed at random curves, about half hit), float32 and float64. Each timing is the
median of `--repeats` calls after one warm-up (compile) call, each ended by
`block_until_ready`. Device, dtype, jax version and core count are printed with the table.

The paper's CPU claims (Reshetov & Luebke 2018, talk): phantom about 1.25x faster than the
Budan (CPA) intersector, fixed cylinders about 1.05x faster than phantom, CPA about 5x
faster than adaptive linearization (the 2017 abstract: 5-50x).

The peer (optional `bench` extra, `pip install -e ".[bench]"`; docs/embree.md): Embree 4
round Bezier curves (the same swept-circle surface, front-facing hits) through
`experiments/_embree.py`. Where it is installed (or with `--embree`) the script also times
the issue's setting, `--curve-n` float32 rays (2^20) at one bent, tapered curve: Embree
(rtcIntersect16 and rtcIntersect1, `--embree-threads` threads) against `pj.intersect(...,
method)` warm for "phantom" and `pj.Phantom(hull=0)` (without its hull early-out), with
the rays/s ratios; and puts Embree's rays/s on one curve beside the
float32 pair table (Embree has no "one curve per ray" mode: a BVH over 10^6 separate pairs
would time traversal, not the intersector). `--no-embree` skips it. The load average is
printed before and after.

Usage:
    python experiments/bench_methods.py                 # 10^6 pairs (exact: 10^5), 5 repeats
    python experiments/bench_methods.py --quick         # 2*10^4 pairs, 2 repeats
    python experiments/bench_methods.py --n 1000000 --exact-n 1000000
    python experiments/bench_methods.py --methods phantom --dtypes float32 --embree  # the peer
    python experiments/bench_methods.py --no-embree     # without the Embree peer
"""

from __future__ import annotations

import argparse
import os
import sys

import jax

# float64 needs x64; a float32-only run leaves it off (JAX's default mode), because with x64 on
# XLA CPU compiles the float32 kernels behind pj.intersect's input guard up to ~4x slower
# (measured on this 2-core CPU: phantom 1.8e6 vs 4.0e5 pairs/s; see the README's speed notes).
_X64 = not any(a.startswith("--dtypes") and "float64" not in (a.split("=", 1)[1] if "=" in a else
               (sys.argv[sys.argv.index(a) + 1] if sys.argv.index(a) + 1 < len(sys.argv) else ""))
               for a in sys.argv[1:])
jax.config.update("jax_enable_x64", _X64)

import numpy as np

import phantom_jax as pj
from phantom_jax import families
from phantom_jax._compare import add_cpu_devices_arg, use_cpu_devices
from phantom_jax._compare import time_call  # the one timing loop (experiments/_style.time_call)

PAPER = {"phantom / cpa": 1.25, "cylinders / phantom": 1.05, "cpa / linearized": 5.0}


def bench(method, rays, curves, repeats):
    tm = time_call(pj.intersect, rays, curves, method, repeats=repeats)
    h = tm.result
    n = int(np.prod(h.shape))
    return dict(pairs_per_s=n / tm.median_s, median_s=tm.median_s,
                compile_s=tm.first_s, hit_rate=float(np.mean(h.hit)),
                iter_mean=float(np.mean(h.iterations)), iter_max=int(np.max(h.iterations)))


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    p.add_argument("--n", type=int, default=1_000_000)
    p.add_argument("--exact-n", type=int, default=100_000,
                   help="pairs for the exact oracle (it is ~100x slower; its rate is per pair)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--methods", default=",".join(pj.available_methods()))
    p.add_argument("--dtypes", default="float32,float64")
    add_embree_args(p)
    add_cpu_devices_arg(p)
    a = p.parse_args(argv)
    peer = embree_peer(a.embree)
    n, exact_n, repeats = (20_000, 20_000, 2) if a.quick else (a.n, a.exact_n, a.repeats)
    from phantom_jax._compare import device_string

    print(f"device {device_string()} "
          f"(pj.intersect splits each chunk over them), jax {jax.__version__}, "
          f"{os.cpu_count()} cores; median of {repeats} after warm-up", flush=True)
    print(f"load before {tuple(round(x, 2) for x in os.getloadavg())}", flush=True)
    results = {}
    for dname in a.dtypes.split(","):
        dtype = np.dtype(dname).type
        rays, curves = families.make_family("general", n, seed=0, dtype=dtype)
        print(f"\n## {dname}: {n} pairs of the 'general' family\n")
        print("| method | pairs | pair tests / s | median s | compile s | hit rate | iter mean | iter max |")
        print("|---|---|---|---|---|---|---|---|", flush=True)
        for name in a.methods.split(","):
            rr, cc = (rays[:exact_n], curves[:exact_n]) if name == "exact" else (rays, curves)
            r = bench(name, rr, cc, repeats)
            results[(dname, name)] = r
            print(f"| {name} | {rr.shape[0]} | {r['pairs_per_s']:.3g} | {r['median_s']:.3f} | "
                  f"{r['compile_s']:.1f} | {r['hit_rate']:.3f} | {r['iter_mean']:.1f} | {r['iter_max']} |",
                  flush=True)
        if peer is not None and dname == "float32":
            embree_table_row(peer, n, repeats, a.embree_threads)
        rate = {m: results[(dname, m)]["pairs_per_s"] for m in a.methods.split(",")}
        print(f"\nspeed ratios ({dname}), ours vs paper:")
        for key, paper in PAPER.items():
            x, y = (s.strip() for s in key.split("/"))
            if x in rate and y in rate:
                print(f"  {key}: {rate[x] / rate[y]:.2f}x (paper {paper}x)")
    if peer is not None:
        curve_n = (1 << 14) if a.quick else a.curve_n
        # phantom with and without its hull early-out, alternating with Embree in one run
        results["embree_single_curve"] = embree_single_curve(
            peer, curve_n, repeats, a.embree_threads, methods=("phantom", pj.Phantom(hull=0)))
    print(f"\nload after {tuple(round(x, 2) for x in os.getloadavg())}", flush=True)
    return results


# ---- the Embree peer (docs/embree.md); kept apart from the pair benchmark above ----------

def add_embree_args(p):
    """`--embree/--no-embree` (default: on when the bench extra is installed),
    `--embree-threads`, `--curve-n`."""
    p.add_argument("--embree", action=argparse.BooleanOptionalAction, default=None,
                   help="time the Embree 4 peer (default: when embreex is installed)")
    p.add_argument("--embree-threads", type=int, default=2)
    p.add_argument("--curve-n", type=int, default=1 << 20,
                   help="float32 rays at one bent, tapered curve (quick: 2^14)")


def embree_peer(wanted):
    """The `experiments/_embree.py` module when the peer is wanted and runs here, else None
    (with --embree given, a missing peer is an error)."""
    if wanted is False:
        return None
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import _embree

    if _embree.available():
        return _embree
    if wanted:
        raise SystemExit(f"--embree: the peer is unavailable: {_embree.why_unavailable()}")
    print(f"(Embree peer skipped: {_embree.why_unavailable()})", flush=True)
    return None


def embree_table_row(peer, n, repeats, threads):
    """One row beside the float32 pair table: Embree on `n` rays at one bent, tapered curve
    (its rays/s, not pairs of the family)."""
    r = peer.bench_single_curve(n, repeats, threads, methods=(), packets=(16, 1))
    print(f"| Embree 4 (one bent curve, rtcIntersect{r['embree_best_packet']}, {threads} threads) | {n} rays | "
          f"{r['embree_best']:.3g} | {n / r['embree_best']:.3f} | - | {r['hit_rate']:.3f} | - | - |", flush=True)


def embree_single_curve(peer, n, repeats, threads, methods=("phantom",)):
    """The issue's setting: `n` float32 rays at one bent, tapered curve, `pj.intersect` of
    `methods` (warm) against Embree on the same rays; prints the table and the ratio."""
    r = peer.bench_single_curve(n, repeats, threads, methods=methods)
    peer.print_single_curve(r)
    return r


if __name__ == "__main__":
    use_cpu_devices(sys.argv[1:])
    main(sys.argv[1:])

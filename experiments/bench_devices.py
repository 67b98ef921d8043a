"""Benchmark: one device against one host device per core, alternating in one process.

What it measures: JAX starts with `--cpu-devices K` host devices (default one per core);
each round times `pj.intersect(..., devices=1)` and `pj.intersect(..., devices=K)` (and,
with the optional `bench` extra, Embree 4 round curves with `--embree-threads` threads in
both packet modes) back to back, so every rate of a row comes from the same machine state.
Medians of `--rounds` rounds after one warm-up call each (`_compare.time_alternating`). Two settings: the speed issue's
(2^`--log2n` float32 rays at one bent, tapered curve, `_embree.bent_tapered_curve`) and
2^`--log2p` float32 pairs of the seeded "general" family for `--methods`.

Usage:
    python experiments/bench_devices.py                 # 2^20 rays, 2^18 pairs, 7 rounds
    python experiments/bench_devices.py --quick         # 2^16 rays and pairs, 3 rounds
"""

from __future__ import annotations

import argparse
import os
import sys

import jax

from phantom_jax._compare import add_cpu_devices_arg, time_alternating, use_cpu_devices

if __name__ == "__main__":
    use_cpu_devices(sys.argv[1:])

import numpy as np

import phantom_jax as pj
from phantom_jax import families

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    p.add_argument("--log2n", type=int, default=20, help="rays at the bent curve")
    p.add_argument("--log2p", type=int, default=18, help="pairs of the 'general' family")
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--methods", default="phantom,linearized,cpa,cylinders")
    p.add_argument("--embree-threads", type=int, default=2)
    add_cpu_devices_arg(p)
    a = p.parse_args(argv)
    n_rays, n_pairs, rounds = (1 << 16, 1 << 16, 3) if a.quick else (1 << a.log2n, 1 << a.log2p, a.rounds)
    from phantom_jax._compare import device_string

    k = len(jax.devices())
    print(f"device {device_string()}, jax {jax.__version__}, {os.cpu_count()} "
          f"cores, float32, medians of {rounds} alternating rounds; load before "
          f"{tuple(round(x, 2) for x in os.getloadavg())}", flush=True)
    import _embree

    cp, cr = _embree.bent_tapered_curve(np.float32)
    o, d = _embree.rays_at_curve(n_rays, cp, cr, seed=0, dtype=np.float32)
    rays, curves = pj.Rays(o, d), pj.Curves(cp, cr)
    run = lambda r, c, m, dev: (lambda: pj.intersect(r, c, m, devices=dev))
    calls = {f"phantom, {dev} device{'s' if dev > 1 else ''}": run(rays, curves, "phantom", dev)
             for dev in sorted({1, k})}
    if _embree.available():
        scene = _embree.EmbreeCurves(cp[None], cr[None])
        for packet in (16, 1):
            calls[f"Embree rtcIntersect{packet}, {a.embree_threads} threads"] = (
                lambda packet=packet: scene.intersect(o, d, threads=a.embree_threads, packet=packet))
    else:
        print(f"(Embree peer skipped: {_embree.why_unavailable()})")
    sec = time_alternating(calls, rounds)
    emb = [n_rays / s for name, s in sec.items() if name.startswith("Embree")]
    print(f"\n## {n_rays} rays at one bent, tapered curve\n")
    print("| call | rays / s | / Embree (best mode) |")
    print("|---|---|---|")
    for name, s in sec.items():
        ratio = f"{n_rays / s / max(emb):.2f}" if emb else "-"
        print(f"| {name} | {n_rays / s:.3g} | {ratio} |", flush=True)

    r2, c2 = families.make_family("general", n_pairs, seed=0, dtype=np.float32)
    print(f"\n## {n_pairs} pairs of the 'general' family\n")
    print("| method | 1 device, pairs / s | " + (f"{k} devices, pairs / s | gain |" if k > 1 else ""))
    print("|---|---|" + ("---|---|" if k > 1 else ""))
    for m in a.methods.split(","):
        sec = time_alternating({dev: run(r2, c2, m, dev) for dev in sorted({1, k})}, rounds)
        row = f"| {m} | {n_pairs / sec[1]:.3g} |"
        if k > 1:
            row += f" {n_pairs / sec[k]:.3g} | {sec[1] / sec[k]:.2f}x |"
        print(row, flush=True)
    print(f"\nload after {tuple(round(x, 2) for x in os.getloadavg())}")


if __name__ == "__main__":
    main(sys.argv[1:])

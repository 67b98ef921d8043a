"""Benchmark: the cost of certified phantom against plain phantom on the same pairs, and where
certified's time goes.

What it measures (float32 unless `--dtype float64`): on N pairs of the seeded "general"
family, `pj.intersect` under jit with method "phantom" and "certified" (median of `--repeats`
calls after one warm-up call, each ended by `block_until_ready`: `_compare.time_call`), their
ratio, and certified's five stages (`CertifiedPhantom.bounds_stage`, `iterate_stage`,
`certify_stage`, `refine_stage`, `fallback_stage`, each jitted alone on the batch-minor
arrays that `pj.intersect` hands to `batch_kernel`, so without the input guard; a stage's
outputs are then written to memory, so the shares are approximate). It also counts the work
that reaches each stage: pairs culled by their bounds (cylinder, box, hull), pieces past the
cheap tests, live pieces (of 8 per pair), pieces in doubt before and after the refinement,
pieces and pairs that reach the exact fallback, and those pieces' Descartes sign counts.

x64 stays off for a float32 run (JAX's default): with x64 on, XLA CPU compiles the float32
kernels behind the input guard up to ~4x slower (experiments/bench_methods.py).

Usage:
    python experiments/bench_certified.py              # 65536 pairs, 5 repeats
    python experiments/bench_certified.py --quick      # 16384 pairs, 3 repeats
    python experiments/bench_certified.py --dtype float64
    python experiments/bench_certified.py --before c6e6653   # also the method as of that commit

`--before REV` loads `phantom_jax/_certified.py` as it was at git revision REV (run from the
repository) and times it in the same run, so a before/after ratio comes from one machine state.
That old module runs against this package's other modules, so REV must use the same
private interfaces: revisions before the rename of `_PieceResult.s` to `depth` (this
release's) fail with an AttributeError; time such a tree as a whole instead
(`git archive REV | tar -x -C DIR` and `PYTHONPATH=DIR`).
"""

from __future__ import annotations

import argparse
import functools
import os
import sys

import jax

_X64 = "float64" in " ".join(sys.argv[1:])
jax.config.update("jax_enable_x64", _X64)

import numpy as np

import phantom_jax as pj
from phantom_jax import families
from phantom_jax._certified import CertifiedPhantom
from phantom_jax._compare import (add_cpu_devices_arg, batch_minor_args, device_string,
                                  time_alternating, time_call, use_cpu_devices)


def _load():
    return tuple(round(x, 2) for x in os.getloadavg())


def method_at(rev: str):
    """`CertifiedPhantom` from `phantom_jax/_certified.py` at git revision `rev` (unregistered)."""
    import subprocess
    import types

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    src = subprocess.run(["git", "show", f"{rev}:phantom_jax/_certified.py"], cwd=root,
                         check=True, capture_output=True, text=True).stdout
    # not registered (the package's own class keeps the name), but named as registered: the
    # name picks `pj.intersect`'s chunk (`_memory.preferred_chunk`), so both run alike
    src = src.replace("from ._base import AbstractMethod, register",
                      "from ._base import AbstractMethod\n"
                      "register = lambda name, **k: (lambda c: setattr(c, 'name', name) or c)")
    name = "phantom_jax._certified_at_" + rev.replace("/", "_").replace("~", "_")
    mod = types.ModuleType(name)
    mod.__package__ = "phantom_jax"
    sys.modules[name] = mod
    exec(compile(src, f"{rev}:phantom_jax/_certified.py", "exec"), mod.__dict__)
    return mod.CertifiedPhantom()


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    p.add_argument("--n", type=int, default=65536)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--dtype", default="float32")
    p.add_argument("--family", default="general")
    p.add_argument("--no-exact", action="store_true", help="skip the exact oracle (agreement)")
    p.add_argument("--before", default=None, help="git revision of the method to compare with")
    add_cpu_devices_arg(p)
    a = p.parse_args(argv)
    n, repeats = (16384, 3) if a.quick else (a.n, a.repeats)
    dtype = np.dtype(a.dtype).type
    print(f"device {device_string(dtype)}, jax {jax.__version__}, x64 {_X64}, "
          f"{os.cpu_count()} cores; median of {repeats} after warm-up", flush=True)
    print(f"load before {_load()}", flush=True)
    rays, curves = families.make_family(a.family, n, seed=0, dtype=dtype)
    cert = CertifiedPhantom()

    rate = {}
    print(f"\n## {n} pairs of the '{a.family}' family, {a.dtype}\n")
    print("| method | pairs / s | median s | compile s | hit rate |")
    print("|---|---|---|---|---|", flush=True)
    hits = {}
    methods = (("phantom", "phantom"), ("certified", cert))
    if a.before:
        methods += ((f"certified at {a.before}", method_at(a.before)),)
    methods += () if a.no_exact else (("exact", "exact"),)
    for name, m in methods:
        tm = time_call(pj.intersect, rays, curves, m, repeats=repeats)
        h = jax.device_get(tm.result)
        hits[name] = h
        rate[name] = n / tm.median_s
        print(f"| {name} | {rate[name]:.3g} | {tm.median_s:.4f} | {tm.first_s:.1f} | "
              f"{np.mean(h.hit):.3f} |", flush=True)
    print(f"\ncertified cost / phantom cost: {rate['phantom'] / rate['certified']:.2f}x "
          f"(goal <= 3x)")
    # the same ratio with the two calls alternating round by round (a noisy machine moves
    # both alike; phantom's ~10 ms call at 65536 pairs is the noisier of the two)
    alt = time_alternating({"phantom": lambda: pj.intersect(rays, curves, "phantom"),
                            "certified": lambda: pj.intersect(rays, curves, cert)},
                           rounds=max(repeats, 9))
    print(f"alternating, {max(repeats, 9)} rounds: phantom {n / alt['phantom']:.3g}, certified "
          f"{n / alt['certified']:.3g} pairs/s, certified cost / phantom cost "
          f"{alt['certified'] / alt['phantom']:.2f}x", flush=True)
    if a.before:
        print(f"certified at {a.before} cost / phantom cost: "
              f"{rate['phantom'] / rate[f'certified at {a.before}']:.2f}x")
    if not a.no_exact:
        he, hc = hits["exact"], hits["certified"]
        print(f"hit disagreements certified vs exact: {int(np.sum(he.hit != hc.hit))} of {n}; "
              f"phantom vs exact: {int(np.sum(he.hit != hits['phantom'].hit))}")

    # --- stages -------------------------------------------------------------------------
    args = batch_minor_args(rays, curves)
    jit = functools.partial(jax.jit, compiler_options=pj.compiler_options())  # as pj.intersect
    f0 = jit(cert.bounds_stage)
    f1 = jit(cert.iterate_stage)
    fc = jit(cert.certify_stage)
    fr = jit(cert.refine_stage)
    f3 = jit(cert.fallback_stage)
    t0 = time_call(f0, *args, repeats=repeats)
    b = t0.result
    t1 = time_call(f1, b, repeats=repeats)
    s0 = t1.result
    tc = time_call(fc, b, s0, repeats=repeats)
    c, s0 = tc.result
    tr = time_call(fr, c, s0, repeats=repeats)
    s = tr.result
    t3 = time_call(f3, c, s, *args, repeats=repeats)
    stages = (("frame, bounds, pieces", t0), ("phantom on the whole curve", t1),
              ("certificate", tc), ("refinement of doubtful pieces", tr),
              ("exact fallback + finish", t3))
    total = sum(t.median_s for _, t in stages)
    print("\n| stage | median s | share |")
    print("|---|---|---|")
    for name, t in stages:
        print(f"| {name} | {t.median_s:.4f} | {t.median_s / total:.0%} |")
    print(f"| sum of stages | {total:.4f} | |", flush=True)
    tb = time_call(jit(cert.batch_kernel), *args, repeats=repeats)
    print(f"| batch_kernel, one jit (no input guard) | {tb.median_s:.4f} | |", flush=True)

    # --- work counts --------------------------------------------------------------------
    cd = jax.device_get(c)
    sd = jax.device_get(s)
    pend = np.asarray(jax.device_get(jax.jit(cert.fallback_pending)(c, s)))
    live = np.asarray(cd["live"])
    var = np.asarray(cd["variations"])
    culled = np.asarray(cd["culled"])
    todo = np.asarray(jax.device_get(s0)["todo"])
    print(f"pieces past the cheap tests: {np.asarray(cd['near']).sum()}")
    print(f"pieces left in doubt by the certificate: {todo.sum()}; after refinement: "
          f"{np.asarray(sd['todo']).sum()}")
    print(f"\npairs culled by bounds (cylinder, box, hull): {culled.sum()} of {n}")
    print(f"live pieces: {live.sum()} ({live.sum() / n:.2f} per pair; "
          f"pairs with any: {live.any(0).sum()})")
    print(f"pieces the exact fallback solves (may beat the phantom hit): {pend.sum()} on "
          f"{pend.any(0).sum()} pairs; "
          f"most on one pair {pend.sum(0).max() if pend.size else 0}")
    vs = var[pend]
    print("sign variations of pending pieces: "
          + ", ".join(f"V={k}: {int(np.sum(vs == k))}" for k in range(0, 5))
          + f", V>=5: {int(np.sum(vs >= 5))}")
    print(f"\nload after {_load()}", flush=True)


if __name__ == "__main__":
    use_cpu_devices(sys.argv[1:])
    main(sys.argv[1:])

"""The pure-JAX scene traversal (`phantom_jax._bvh.closest_hits`) alone and with a method's
kernel, per lane-compaction setting, and against an older revision's traversal, in one
process (float32, one device, curly-hair scenes, SAH tree).

    .venv/bin/python experiments/bench_traversal.py                      # 10^4 and 10^5
    .venv/bin/python experiments/bench_traversal.py --old b963779        # A/B vs that _bvh.py
    .venv/bin/python experiments/bench_traversal.py --blocks 0 8 8,64    # compaction levels

Rows: `traversal` (a pair function that never hits, so nothing is pruned: the box traversal
alone) and one row per `--methods` (the kernel of `pj.trace`, through
`phantom_jax._scene._trace_flat`, 4096 rays per chunk in a `lax.map`). Columns: rays/s per
variant; `--blocks` values are the divisors of the chunk for `closest_hits(blocks=...)` (0: no
compaction; the default of this tree is the first column when `--blocks` is not given);
`--old REV` loads git revision REV's `phantom_jax/_bvh.py` beside this tree's and times its
`closest_hits` on the same rays (its defaults). Every variant must give the same curve, s,
pair-test and node-visit counts per ray as the first (printed: `same`). Variants alternate:
`--rounds` passes over all of them, each the median of `--repeats` calls, best pass kept.
`uptime` is printed before and after.
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

import phantom_jax as pj
from phantom_jax import _bvh, _scene
from phantom_jax._base import resolve_method
from phantom_jax._compare import device_string, time_call

sys.path.insert(0, os.path.dirname(__file__))
from _revisions import module_at  # noqa: E402
from bench_scene import camera_rays, secondary_rays, uptime  # noqa: E402

CHUNK = 4096


def _old_bvh(rev):
    """Git revision `rev`'s `phantom_jax/_bvh.py` as a module of its own."""
    return module_at(rev, "phantom_jax/_bvh.py", "phantom_jax._bvh_old")


def _never(po, pd, pt0, pt1, prim):
    n = po.shape[1]
    return jnp.zeros(n, bool), jnp.full(n, jnp.inf, po.dtype), jnp.zeros(n, po.dtype)


def _program(closest_hits, method):
    """A jitted trace of chunks (k, CHUNK, 3) of rays with `closest_hits` (method None: the
    never-hitting pair function) -> (curve or -1, s, pair tests, node visits) per ray."""

    @jax.jit
    def run(scene, oo, dd):
        def chunk(x):
            o, d = x
            z, inf = jnp.zeros(o.shape[0], o.dtype), jnp.full(o.shape[0], jnp.inf, o.dtype)
            if method is None:
                r = closest_hits(scene.bvh, o, d, z, inf, _never)
                return r.prim, r.s, r.pair_tests, r.node_visits
            _scene.closest_hits = closest_hits  # read when _trace_flat is traced
            try:
                out, (tests, visits) = _scene._trace_flat(method, scene, o, d, z, inf, 32, None, False)
            finally:
                _scene.closest_hits = _bvh.closest_hits
            return out.curve, out.s, tests, visits

        return jax.lax.map(chunk, (oo, dd))

    return run


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="*", default=[10**4, 10**5])
    ap.add_argument("--methods", nargs="*", default=["phantom"])
    ap.add_argument("--rays", type=int, default=16384, help="rays per kind (a multiple of 4096)")
    ap.add_argument("--blocks", nargs="*", default=None,
                    help="compaction variants: comma-separated divisors of the chunk, 0 = none")
    ap.add_argument("--old", default=None, help="also this git revision's _bvh.closest_hits")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args(argv)
    n = -(-args.rays // CHUNK) * CHUNK
    print(f"uptime before: {uptime()}")
    print(f"jax {jax.__version__}, {device_string('float32')}, {n} rays per kind in chunks of "
          f"{CHUNK}, best of {args.rounds} alternating passes of a median of {args.repeats}")
    variants = {}
    for b in args.blocks or ["default"]:
        if b == "default":
            variants["this tree"] = _bvh.closest_hits
            continue
        qs = [int(q) for q in b.split(",") if int(q) > 0]
        blocks = tuple(CHUNK // q for q in qs)
        variants[f"blocks 1/{',1/'.join(map(str, qs))}" if qs else "no compaction"] = (
            lambda *a, _b=blocks, **k: _bvh.closest_hits(*a, blocks=_b, **k))
    if args.old:
        variants[f"old {args.old}"] = _old_bvh(args.old).closest_hits
    print("variants: " + ", ".join(variants))
    for m_seg in args.sizes:
        curves = pj.models.curly_hair(n_segments=m_seg, seed=0).to_curves()
        flat = np.asarray(curves.points).reshape(-1, 3)
        scene = pj.Scene(curves)
        side = int(round(np.sqrt(n)))
        kinds = {"primary": camera_rays(flat, side), "secondary": secondary_rays(flat, n)}
        for kind, (o, d) in kinds.items():
            m_rays = (len(o) // CHUNK) * CHUNK
            oo = jnp.asarray(o[:m_rays]).reshape(-1, CHUNK, 3)
            dd = jnp.asarray(d[:m_rays]).reshape(-1, CHUNK, 3)
            for label in ["traversal"] + list(args.methods):
                method = None if label == "traversal" else resolve_method(label, {})
                runs = {v: _program(ch, method) for v, ch in variants.items()}
                outs = {v: jax.device_get(r(scene, oo, dd)) for v, r in runs.items()}
                first = next(iter(outs.values()))
                same = all(all(np.array_equal(a, b) for a, b in zip(first, o_)) for o_ in outs.values())
                best = {v: np.inf for v in runs}
                for _ in range(args.rounds):
                    for v, r in runs.items():
                        best[v] = min(best[v], time_call(lambda: r(scene, oo, dd), repeats=args.repeats).median_s)
                cols = "  ".join(f"{v}: {m_rays / t:9.0f}" for v, t in best.items())
                visits = first[3]
                print(f"{m_seg:7d} {kind:9s} {label:10s} rays/s  {cols}   same={same}  "
                      f"node visits mean {visits.mean():.1f} (max per chunk {visits.reshape(-1, CHUNK).max(1).mean():.0f})",
                      flush=True)
    print(f"uptime after: {uptime()}")


if __name__ == "__main__":
    main()

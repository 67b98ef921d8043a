"""Scene tracing benchmark: BVH build seconds and rays/s of `pj.trace` per method (float32)
on curly-hair scenes, primary (pinhole camera) and random secondary rays, pair tests per
ray, and Embree 4 round curves on the same curves and rays in the same run (when the
optional `bench` extra is available, see experiments/_embree.py).

    .venv/bin/python experiments/bench_scene.py --quick     # 10^4 segments, phantom only
    .venv/bin/python experiments/bench_scene.py             # 10^4 and 10^5, every method
    .venv/bin/python experiments/bench_scene.py --quick --split 1 2 4   # split bounds: pair
        # tests and node visits per ray (exact counts, load-independent) per Scene(split=k)
    .venv/bin/python experiments/bench_scene.py --builder sah linear    # both BVH builders
        # (Scene(builder=...)) on the same curves and rays, in one run

Timings: one warm-up call (compile), then the median of `--repeats` calls, each
`block_until_ready`. Numbers under load mean little: `uptime` is printed before and after.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import jax
import numpy as np

import phantom_jax as pj
from phantom_jax._compare import add_cpu_devices_arg, device_string, time_call, use_cpu_devices

sys.path.insert(0, os.path.dirname(__file__))
try:
    import _embree
except ImportError:  # the optional peer: never required
    _embree = None


def uptime():
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "uptime unavailable"


def camera_rays(points, n_side):
    """A pinhole camera looking at the model's centre from 1.2 box diagonals away."""
    lo, hi = points.min(0), points.max(0)
    ctr, ext = (lo + hi) / 2, np.linalg.norm(hi - lo)
    eye = ctr + np.array([0.0, 0.0, 1.2 * ext])
    fw = (ctr - eye) / np.linalg.norm(ctr - eye)
    up = np.array([0.0, 1.0, 0.0])
    right = np.cross(fw, up)
    right /= np.linalg.norm(right)
    up = np.cross(right, fw)
    half = 0.5 * ext / np.linalg.norm(ctr - eye)  # the model fills the frame
    y, x = np.meshgrid(np.linspace(-half, half, n_side), np.linspace(-half, half, n_side), indexing="ij")
    d = fw + x[..., None] * right + y[..., None] * up
    o = np.broadcast_to(eye, d.shape)
    return o.reshape(-1, 3).astype(np.float32), d.reshape(-1, 3).astype(np.float32)


def secondary_rays(points, n, seed=1):
    """Origins uniform in the model's box, directions uniform on the sphere."""
    rng = np.random.default_rng(seed)
    lo, hi = points.min(0), points.max(0)
    o = rng.uniform(lo, hi, (n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o.astype(np.float32), d.astype(np.float32)


def timed(f, repeats):
    """Median wall seconds of `f()` after a warm-up call (the package's one timing loop)."""
    return time_call(f, repeats=repeats).median_s


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="10^4 segments, phantom, 64^2 rays")
    ap.add_argument("--sizes", type=int, nargs="*", default=None)
    ap.add_argument("--methods", nargs="*", default=None)
    ap.add_argument("--rays", type=int, default=None, help="rays per kind (a square count)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--split", type=int, nargs="*", default=[1], help="Scene(split=...) values")
    ap.add_argument("--builder", nargs="*", default=["sah"], choices=["sah", "linear"],
                    help="Scene(builder=...) values (default sah, the Scene default)")
    add_cpu_devices_arg(ap)
    args = ap.parse_args(argv)
    sizes = args.sizes or ([10**4] if args.quick else [10**4, 10**5])
    methods = args.methods or (["phantom"] if args.quick else pj.available_methods())
    n_rays = args.rays or (64**2 if args.quick else 256**2)
    side = int(round(np.sqrt(n_rays)))
    n_rays = side * side
    print(f"uptime before: {uptime()}")
    print(f"jax {jax.__version__}, device {device_string('float32')}, "
          f"{n_rays} rays per kind, median of {args.repeats}")
    emb_ok = _embree is not None and _embree.available()
    print(f"embree: {'available' if emb_ok else 'not available'}"
          + ("" if emb_ok or _embree is None else f" ({_embree.why_unavailable()})"))
    for m_seg in sizes:
        hair = pj.models.curly_hair(n_segments=m_seg, seed=0)
        curves = hair.to_curves()
        pts = np.asarray(curves.points)
        rad = np.asarray(curves.radii)
        flat = pts.reshape(-1, 3)
        kinds = {"primary": camera_rays(flat, side), "secondary": secondary_rays(flat, n_rays)}
        emb = _embree.EmbreeCurves(pts, rad) if emb_ok else None
        for split, builder in [(sp, b) for sp in args.split for b in args.builder]:
            t = time.perf_counter()
            scene = pj.Scene(curves, split=split, builder=builder)
            jax.block_until_ready(scene.bvh.node_lo)
            build = time.perf_counter() - t
            print(f"\n== curly_hair {len(pts)} segments, split={split}, builder={builder}: build {build:.3f} s "
                  f"({scene.bvh.nodes_used} nodes in {scene.bvh.node_lo.shape[0]} rows, depth {scene.bvh.depth})"
                  + (f"; embree build {emb.build_s:.3f} s" if emb is not None else ""))
            for kind, (o, d) in kinds.items():
                rays = pj.Rays(o, d)
                line = {}
                if emb is not None:
                    te = timed(lambda: emb.intersect(o, d, threads=2), args.repeats)
                    ref = emb.intersect(o, d, threads=2)
                    line["embree"] = n_rays / te
                    print(f"  {kind:9s} embree     {n_rays / te:12.0f} rays/s  hits {int(ref['hit'].sum())}")
                for m in methods:
                    tt = timed(lambda: pj.trace(scene, rays, m), args.repeats)
                    h, st = pj.trace(scene, rays, m, return_stats=True)
                    tests = float(np.mean(st["pair_tests"]))
                    visits = float(np.mean(st["node_visits"]))
                    extra = ""
                    if emb is not None:
                        agree = np.mean(np.asarray(h.hit) == ref["hit"])
                        extra = f"  hit agreement with embree {agree:.4f}  embree/ours {line['embree'] * tt / n_rays:.1f}x"
                    print(f"  {kind:9s} {m:10s} {n_rays / tt:12.0f} rays/s  hits {int(np.sum(h.hit))}  "
                          f"pair tests/ray {tests:.1f}  node visits/ray {visits:.1f}{extra}", flush=True)
        if emb is not None:
            emb.close()
    print(f"\nuptime after: {uptime()}")


if __name__ == "__main__":
    use_cpu_devices(sys.argv[1:])
    main()

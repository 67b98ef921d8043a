"""Scene-level speed: rays/s of every method on the 10^4 and 10^5 segment curly models.

Primary rays of a camera framing the model (`hair_renders.camera_for`), float32, traced by
`pj.trace` (BVH, closest hit) with "phantom", `Phantom(splits=8)`, `Phantom(certified=True)`,
"exact", "cpa", "linearized", "cylinders", and phantom on a scene built with `split=4`
(4 boxes per segment in the BVH); Embree's round Bezier curves (`experiments/_embree.py`, the
optional `bench` extra) on the same rays in the same run when it is available. Per method:
rays/s (warm-up, median of repeats, `block_until_ready`), pair tests per ray, the winning
pair's mean root-finding iterations (`Hit.iterations` of hits), and their product as the
cost per ray in "pair tests x iterations" (an estimate: a losing pair's iterations are not
reported by `pj.trace`).

`--render`: the issue's benchmark (each method warmed up on a 128 x 128 image first), render time of a 512 x 512, 1 + 4 AO image of the 10^5
curly model per method (`pj.render_layers`, differentiable=False) with rays/s, and the peer's
render of the same image (primary rays, then 4 cosine AO rays per hit spawned with
`pj.offset_origin`, traced by Embree) in the same run.

`python experiments/scene_speed.py [--quick] [--render | --render-only]` (quick: 1000 segments, 32 x 32,
phantom and cylinders).
"""

from __future__ import annotations

import sys
import time

import numpy as np

try:
    from experiments import _style as style
except ImportError:
    import _style as style

from hair_renders import camera_for, load_curves, timed

SEED = 0


def methods(quick):
    import phantom_jax as pj

    if quick:
        return {"phantom": "phantom", "cylinders": "cylinders"}
    from phantom_jax import _warp

    # the cheap ones first (a long run can be cut short and still say something); the
    # optional Warp engine where warp-lang is installed (the test extra installs it)
    warp = {"phantom, Warp engine": pj.WarpPhantom()} if _warp.available() else {}
    return {"phantom": "phantom", **warp, "cylinders": "cylinders", "linearized": "linearized",
            "cpa": "cpa", "phantom splits=8": pj.Phantom(splits=8), "exact": "exact",
            "phantom certified": pj.Phantom(certified=True)}


def embree():
    try:
        import _embree
    except ImportError:
        try:
            from experiments import _embree
        except ImportError:
            return None
    return _embree if _embree.available() else None


def trace_speed(curves, rays, meths, repeats, scene_split=True):
    import jax

    import phantom_jax as pj

    n = rays.shape[0]
    scene = pj.Scene(curves)
    out = {}
    runs = list(meths.items())
    if scene_split:
        runs.append(("phantom, Scene(split=4)", "phantom"))
    for name, m in runs:
        sc = pj.Scene(curves, split=4) if "split=4" in name else scene
        h, sec = timed(lambda: pj.trace(sc, rays, m), repeats)
        h, st = jax.device_get(pj.trace(sc, rays, m, return_stats=True))
        tests = float(np.mean(st["pair_tests"]))
        it = float(np.mean(h.iterations[h.hit])) if h.hit.any() else 0.0
        out[name] = {"rays_per_s": n / sec, "pair_tests_per_ray": tests, "iterations_per_hit": it,
                     "tests_x_iterations": tests * it, "hit_fraction": float(np.mean(h.hit))}
        print(f"  {name:26s} {n / sec:10.4g} rays/s  {tests:7.2f} pair tests/ray  "
              f"{it:6.1f} it/hit", flush=True)
    eb = embree()
    if eb is not None:
        sc = eb.EmbreeCurves(np.asarray(curves.points, np.float32), np.asarray(curves.radii, np.float32))
        o, d = np.asarray(rays.origins, np.float32), np.asarray(rays.directions, np.float32)
        r, sec = timed(lambda: sc.intersect(o, d), repeats)
        out["embree (peer)"] = {"rays_per_s": n / sec, "hit_fraction": float(np.mean(r["hit"]))}
        print(f"  {'embree (peer)':26s} {n / sec:10.4g} rays/s", flush=True)
    else:
        print("  embree peer: not available (pip install -e '.[bench]')", flush=True)
    return out


def render_bench(n_seg=10**5, size=512, meths=None):
    """The issue's benchmark: a 1 + 4 AO render of the curly model per method, and the peer."""
    import jax

    import phantom_jax as pj
    from phantom_jax._render import cosine_directions

    curves = load_curves("curly_hair", n_seg)
    scene = pj.Scene(curves)
    cam = camera_for(curves, size)
    meths = meths or methods(False)
    out = {}
    print(f"render benchmark: curly_hair {n_seg} segments, {size}x{size}, 1 + 4 AO, float32", flush=True)
    # warm-up (compiles): the same render once (a smaller image of the same framing left
    # ~20 image-shaped programs to the timed render, and none of the Warp render's
    # 2^18-pixel chunk programs); the timed render counts the compiles it still made
    from jax import monitoring

    compiles = [0, 0.0]

    def count(ev, dur, **kw):
        if ev == "/jax/core/compile/backend_compile_duration":
            compiles[0] += 1
            compiles[1] += dur

    monitoring.register_event_duration_secs_listener(count)
    for name, m in meths.items():
        pj.render_layers(scene, cam, m, ao_samples=4, differentiable=False, progress=False)
        c0, s0 = compiles
        t0 = time.perf_counter()
        L = jax.block_until_ready(pj.render_layers(scene, cam, m, ao_samples=4, differentiable=False,
                                                   progress=False))
        sec = time.perf_counter() - t0
        nr = L.hit.size + 4 * int(np.sum(L.hit))
        out[name] = {"seconds": sec, "rays_per_s": nr / sec, "rays": nr,
                     "compiles_in_timed_call": compiles[0] - c0,
                     "compile_seconds_in_timed_call": compiles[1] - s0}
        print(f"  {name:26s} {sec:8.2f} s  {nr / sec:10.4g} rays/s  ({nr} rays; the timed call "
              f"compiled {compiles[0] - c0} small programs in {compiles[1] - s0:.2f} s)", flush=True)
    eb = embree()
    if eb is not None:
        sc = eb.EmbreeCurves(np.asarray(curves.points, np.float32), np.asarray(curves.radii, np.float32))
        rays = cam.rays(np.float32, flat=True)
        o, d = np.asarray(rays.origins), np.asarray(rays.directions)
        diag = float(np.linalg.norm(np.ptp(np.asarray(curves.points).reshape(-1, 3), axis=0)))

        def peer():
            r = sc.intersect(o, d)
            hit = np.asarray(r["hit"], bool)
            p = o[hit] + np.asarray(r["s"])[hit, None] * d[hit]
            ng = np.asarray(r["ng"])[hit]
            nrm = ng / np.linalg.norm(ng, axis=1, keepdims=True)
            u = np.random.default_rng(SEED).random((hit.sum(), 4, 2)).astype(np.float32)
            dirs = np.asarray(cosine_directions(nrm, u)).reshape(-1, 3)
            org = np.asarray(pj.offset_origin(np.repeat(p, 4, 0), np.repeat(nrm, 4, 0), dirs))
            sc.intersect(org.astype(np.float32), dirs.astype(np.float32), 0.0, 0.1 * diag)
            return o.shape[0] + org.shape[0]

        peer()
        t0 = time.perf_counter()
        nr = peer()
        sec = time.perf_counter() - t0
        out["embree (peer)"] = {"seconds": sec, "rays_per_s": nr / sec, "rays": nr}
        print(f"  {'embree (peer)':26s} {sec:8.2f} s  {nr / sec:10.4g} rays/s  ({nr} rays)", flush=True)
    return out


@style.float32_only
def main(quick: bool = False, render: bool = False):
    import jax
    import matplotlib.pyplot as plt

    style.apply()
    dev = jax.devices()[0]
    sizes = (1000,) if quick else (10**4, 10**5)
    size = 32 if quick else 128
    repeats = 1 if quick else 5
    meths = methods(quick)
    print(f"scene_speed: curly_hair {sizes} segments, {size}x{size} primary rays, float32, device "
          f"{dev.platform}:{getattr(dev, 'device_kind', '')}, median of {repeats}", flush=True)
    res = {}
    for n_seg in sizes:
        curves = load_curves("curly_hair", n_seg)
        rays = camera_for(curves, size).rays(np.float32, flat=True)
        print(f" {n_seg} segments:", flush=True)
        res[str(n_seg)] = trace_speed(curves, rays, meths, repeats, scene_split=not quick)
    fig, ax = plt.subplots(figsize=(7, 3))
    names = list(next(iter(res.values())))
    w = 0.8 / len(res)
    for i, (k, r) in enumerate(res.items()):
        ax.barh(np.arange(len(names)) + i * w, [r.get(n, {}).get("rays_per_s", 0) for n in names], w,
                label=f"{k} segments")
    ax.set_yticks(np.arange(len(names)) + 0.4 - w / 2, names)
    ax.set_xscale("log")
    ax.set_xlabel("rays/s (primary rays, closest hit)")
    ax.legend()
    style.save(fig, "scene_speed")
    out = {"sizes": list(sizes), "rays": size * size, "results": res}
    if render:
        out["render"] = render_bench(meths=None if not quick else meths,
                                     n_seg=1000 if quick else 10**5, size=32 if quick else 512)
    return out


if __name__ == "__main__":
    # everything here is float32: run with x64 off (JAX's default), as a user tracing float32
    # would
    if "--render-only" in sys.argv:  # just the render benchmark (`--render` runs both)
        render_bench(meths=methods(True) if "--quick" in sys.argv else None,
                     n_seg=1000 if "--quick" in sys.argv else 10**5,
                     size=32 if "--quick" in sys.argv else 512)
    else:
        main(quick="--quick" in sys.argv, render="--render" in sys.argv)

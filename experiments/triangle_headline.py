"""The paper's headline, phantom at about two-thirds of ray-triangle speed, on the same strands.

The curly-hair model (`pj.models.curly_hair`, float32) is traced three ways with the same
primary rays, in the same BVH core (`phantom_jax._bvh`: the SAH build of `pj.Scene`'s
default, width 4, one box per leaf, the same traversal rounds and pair batching) and the same execution model (XLA on this machine):

- the curves themselves with "phantom" (`pj.trace`);
- camera-facing ribbons (`_triangles.ribbons`, 4 sub-segments per curve, two-sided), the
  renderers' stand-in for thin hair;
- closed k-sided tube meshes (`_triangles.tubes`, k = 4 and 8, 4 sub-segments per curve).

Triangles are intersected by the watertight test of Woop, Benthin and Wald (2013). Printed
and returned: rays/s of each (warm-up, median of repeats, `block_until_ready`), pair tests
per ray, memory of each representation (primitives + BVH arrays), and the ratio
phantom rays/s / triangle rays/s against the paper's ~0.67 (abstract: "about 2/3 of the
speed of ray-triangle intersection").

`python experiments/triangle_headline.py [--quick]` (quick: 1000 segments, 32 x 32 rays,
ribbons and k = 4 only).
"""

from __future__ import annotations

import sys

import numpy as np

try:
    from experiments import _style as style
except ImportError:
    import _style as style

from hair_renders import camera_for, load_curves, timed

PAPER_RATIO = 2 / 3


def _bytes(tree) -> int:
    import jax

    return int(sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(tree)
                   if hasattr(x, "dtype")))


@style.float32_only
def main(quick: bool = False):
    import jax
    import matplotlib.pyplot as plt

    import phantom_jax as pj
    from phantom_jax import _triangles as tri

    style.apply()
    n_seg = 1000 if quick else 10**4
    size = 32 if quick else 256
    sides = (4,) if quick else (4, 8)
    repeats = 1 if quick else 5
    dev = jax.devices()[0]
    curves = load_curves("curly_hair", n_seg)
    cam = camera_for(curves, size)
    rays = cam.rays(np.float32, flat=True)
    n = rays.shape[0]
    print(f"triangle_headline: curly_hair {n_seg} segments, {n} primary rays, float32, device "
          f"{dev.platform}:{getattr(dev, 'device_kind', '')}, median of {repeats}", flush=True)
    rows = {}
    scene = pj.Scene(curves)
    h, sec = timed(lambda: pj.trace(scene, rays, "phantom"), repeats)
    _, st = pj.trace(scene, rays, "phantom", return_stats=True)
    rows["phantom (curves)"] = {"rays_per_s": n / sec, "hits": int(np.sum(h.hit)),
                                "pair_tests_per_ray": float(np.mean(st["pair_tests"])),
                                "primitives": n_seg, "bytes": _bytes(scene)}
    eye = np.asarray(cam.eye)
    meshes = [("ribbons (4 sub-segments)", tri.ribbons(curves, eye, segments=4), False)]
    meshes += [(f"tubes k={k} (4 sub-segments)", tri.tubes(curves, sides=k, segments=4), True) for k in sides]
    for name, mesh, cull in meshes:
        ts = tri.TriangleScene(mesh)
        ht, sec = timed(lambda: tri.trace_triangles(ts, rays, cull_backfaces=cull), repeats)
        _, st = tri.trace_triangles(ts, rays, cull_backfaces=cull, return_stats=True)
        rows[name] = {"rays_per_s": n / sec, "hits": int(np.sum(ht.hit)),
                      "pair_tests_per_ray": float(np.mean(st["pair_tests"])),
                      "primitives": mesh.n_triangles, "bytes": ts.nbytes}
    ph = rows["phantom (curves)"]["rays_per_s"]
    for r in rows.values():
        r["phantom_over_this"] = ph / r["rays_per_s"]
    print("\nrepresentation               primitives      bytes   rays/s   pair tests/ray  hits  phantom/this (paper ~0.67)")
    for k, r in rows.items():
        print(f"{k:28s} {r['primitives']:10d} {r['bytes']:10d} {r['rays_per_s']:9.4g} {r['pair_tests_per_ray']:10.2f} "
              f"{r['hits']:7d} {r['phantom_over_this']:8.3f}")
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(8, 3))
    names = list(rows)
    a1.barh(names, [rows[k]["rays_per_s"] for k in names], color=["#d62728"] + ["#888888"] * (len(names) - 1))
    a1.set_xlabel("rays/s (primary rays, same BVH core)")
    a2.barh(names, [rows[k]["bytes"] / 2**20 for k in names], color=["#d62728"] + ["#888888"] * (len(names) - 1))
    a2.set_xlabel("MiB (primitives + BVH)")
    a2.set_yticks([])
    fig.suptitle(f"curly_hair {n_seg} segments: phantom vs triangles (paper: phantom ~2/3 of triangle speed)")
    style.save(fig, "triangle_headline")
    tri_rows = {k: v for k, v in rows.items() if k != "phantom (curves)"}
    return {"n_segments": n_seg, "rays": n, "rows": rows, "paper_ratio": PAPER_RATIO,
            "ratio_vs_ribbons": rows["ribbons (4 sub-segments)"]["phantom_over_this"],
            "ratio_vs_tubes": {k: v["phantom_over_this"] for k, v in tri_rows.items() if k.startswith("tubes")}}


if __name__ == "__main__":
    import jax

    jax.config.update("jax_enable_x64", True)
    main(quick="--quick" in sys.argv)

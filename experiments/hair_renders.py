"""Hair renders per method: straight, curly, fur-ball and yarn models, 1 + 4 AO rays per pixel.

Each procedural model (`pj.models`, float32, the same number of segments for all four so the
BVH shapes and compiled kernels are shared) is rendered with "phantom", "exact", "cpa",
"linearized" and "cylinders" (`pj.render_layers`, AO distance the default 0.1 x the scene
diagonal, seed 0). Against the exact method's image: false hits (a pixel the method hits and
exact misses), false misses, and the depth error of pixels both hit in units of the hit
curve's radius. Per method: rays/s of the whole render (primary + AO rays over the render's
wall time, warm) and pair tests per primary ray (`pj.trace(..., return_stats=True)`).

Figures: figures/hair_renders.png (rows = models, columns = methods) and
figures/hair_renders_diff.png (red = false hit, blue = false miss, grey = depth error).

CPA's images are darker by design, not by a shading bug: its reported point is the ray's
closest approach to the centre line (`pj.CPA`'s default `surface=False`), which lies inside
the tube, so its AO rays start inside the tube they hit and CPA (which has no facing) finds
that tube again on many of them (the same depth error shows in the diff figure, p99 ~2 radii).
Measured (curly_hair 2000 segments, 48 x 48, 42 hit pixels, 4 AO rays each): mean AO on the
hit pixels 0.96 with exact, 0.77 with `pj.CPA()`, 0.97 with `pj.CPA(surface=True)`, whose
point is where the ray enters the sphere of radius r(t*) about c(t*).

`python experiments/hair_renders.py [--quick]`; the quick mode renders two models at 32 x 32
with phantom and exact only (CI). Numbers printed and returned by `main`.
"""

from __future__ import annotations

import sys

import numpy as np

try:
    from experiments import _style as style
except ImportError:  # run as a script from experiments/
    import _style as style

MODELS = ("straight_hair", "curly_hair", "fur_ball", "yarn")
METHODS = ("phantom", "exact", "cpa", "linearized", "cylinders")
SEED = 0


def load_curves(name: str, n_segments: int, dtype=np.float32):
    """`pj.Curves` of model `name` (`pj.models`), seeded, in `dtype`."""
    import phantom_jax as pj

    c = getattr(pj.models, name)(n_segments=n_segments, seed=SEED).to_curves()
    return pj.Curves(np.asarray(c.points, dtype), np.asarray(c.radii, dtype))


def camera_for(curves, size: int, fov: float = 40.0):
    """A camera on +z looking at the centre of the curves' box, framing the whole model."""
    import phantom_jax as pj

    p = np.asarray(curves.points, np.float64).reshape(-1, 3)
    lo, hi = p.min(0), p.max(0)
    c = 0.5 * (lo + hi)
    half = 0.5 * max(hi[0] - lo[0], hi[1] - lo[1]) * 1.1
    dist = half / np.tan(np.radians(fov / 2)) + 0.5 * (hi[2] - lo[2])
    return pj.Camera(eye=c + np.array([0.0, 0.0, dist]), target=c, up=[0, 1, 0],
                     fov_degrees=fov, width=size, height=size)


def timed(f, repeats: int = 3):
    """`(result, median seconds)` of `f()` by `phantom_jax._compare.time_call` (one warm-up
    call, then `repeats` timed calls, each ended by `jax.block_until_ready`)."""
    from phantom_jax._compare import time_call

    tm = time_call(f, repeats=repeats)
    return tm.result, tm.median_s


def hit_radius(curves, curve, t):
    """The radius r(t) of the curve `curve` at `t` (numpy), for errors in radii."""
    from phantom_jax import _bezier as bz

    r = np.asarray(curves.radii, np.float64)[np.maximum(curve, 0)]
    return np.asarray(bz.cubic_eval(np.moveaxis(r, -1, 0), t))


def compare_to_exact(L, E, curves):
    """False hits, false misses (fractions of pixels), depth error in radii (p50, p99, max)."""
    fh = L.hit & ~E.hit
    fm = ~L.hit & E.hit
    both = L.hit & E.hit
    r = hit_radius(curves, E.curve[both], E.t[both])
    err = np.abs(L.depth[both] - E.depth[both]) / r
    q = lambda a, x: float(np.quantile(a, x)) if a.size else 0.0
    return {"false_hit": float(fh.mean()), "false_miss": float(fm.mean()),
            "depth_err_p50_r": q(err, 0.5), "depth_err_p99_r": q(err, 0.99),
            "depth_err_max_r": float(err.max()) if err.size else 0.0, "hit_pixels": int(E.hit.sum())}


def render_model(name, curves, size, methods, ao_samples=4, repeats=1):
    """Render one model with every method; returns `{method: (Layers, seconds, stats)}`."""
    import jax

    import phantom_jax as pj

    scene = pj.Scene(curves)
    cam = camera_for(curves, size)
    rays = cam.rays(curves.dtype, flat=True)
    out = {}
    for m in methods:
        L, sec = timed(lambda: pj.render_layers(scene, cam, m, ao_samples=ao_samples, seed=SEED,
                                                differentiable=False), repeats)
        L = jax.device_get(L)
        _, st = pj.trace(scene, rays, m, return_stats=True)
        n_rays = L.hit.size + ao_samples * int(L.hit.sum())
        out[m] = (L, sec, {"seconds": sec, "rays_per_s": n_rays / sec,
                           "pair_tests_per_ray": float(np.mean(np.asarray(st["pair_tests"]))),
                           "hit_fraction": float(L.hit.mean())})
        print(f"  {name:14s} {m:11s} {sec:8.3f} s  {n_rays / sec:10.4g} rays/s  "
              f"{out[m][2]['pair_tests_per_ray']:6.2f} pair tests/primary ray", flush=True)
    return out


@style.float32_only
def main(quick: bool = False):
    import matplotlib.pyplot as plt

    style.apply()
    models = MODELS[1:3] if quick else MODELS
    methods = ("phantom", "exact") if quick else METHODS
    n_seg = 1000 if quick else 10**4
    size = 32 if quick else 256
    from phantom_jax._compare import device_string

    print(f"hair_renders: {len(models)} models x {n_seg} segments, {size}x{size}, 1 + 4 AO, "
          f"device {device_string('float32')}", flush=True)
    results, images = {}, {}
    for name in models:
        curves = load_curves(name, n_seg)
        r = render_model(name, curves, size, methods, repeats=1 if quick else 2)
        E = r["exact"][0]
        results[name] = {}
        for m, (L, sec, st) in r.items():
            st = dict(st, **compare_to_exact(L, E, curves))
            results[name][m] = st
            images[name, m] = (L, E)
    # figures
    fig, axes = plt.subplots(len(models), len(methods), figsize=(2.0 * len(methods), 2.0 * len(models)),
                             squeeze=False)
    # three title lines per panel: taller rows and room between them, so that a row's
    # titles do not run into the panels above
    fig2, axes2 = plt.subplots(len(models), len(methods), figsize=(2.0 * len(methods), 2.5 * len(models)),
                               squeeze=False, gridspec_kw=dict(hspace=0.6))
    for i, name in enumerate(models):
        for j, m in enumerate(methods):
            L, E = images[name, m]
            ax = axes[i, j]
            ax.imshow(np.clip(L.image, 0, 1), interpolation="nearest")
            ax.set_xticks([]), ax.set_yticks([]), ax.grid(False)
            if i == 0:
                ax.set_title(m, color=style.color(m))
            if j == 0:
                ax.set_ylabel(name)
            st = results[name][m]
            diff = np.ones(L.hit.shape + (3,))
            both = L.hit & E.hit
            e = np.where(both, np.abs(np.where(both, L.depth, 0) - np.where(both, E.depth, 0)), 0)
            err = np.clip(e / max(1e-12, float(np.max(e)) if e.any() else 1.0), 0, 1)
            diff[both] = (1 - 0.8 * err[both])[:, None] * np.ones(3)
            diff[L.hit & ~E.hit] = (0.85, 0.1, 0.1)
            diff[~L.hit & E.hit] = (0.1, 0.2, 0.85)
            ax2 = axes2[i, j]
            ax2.imshow(diff, interpolation="nearest")
            ax2.set_xticks([]), ax2.set_yticks([]), ax2.grid(False)
            ax2.set_title(f"{m}\nFH {100 * st['false_hit']:.2f}% FM {100 * st['false_miss']:.2f}%\n"
                          f"p99 {st['depth_err_p99_r']:.2g} r", fontsize=7)
            if j == 0:
                ax2.set_ylabel(name)
    fig.suptitle(f"1 + 4 AO renders, {n_seg} segments per model, {size}x{size}")
    fig2.suptitle("against exact: red false hit, blue false miss, grey |depth error| (darker = larger)")
    style.save(fig, "hair_renders")
    style.save(fig2, "hair_renders_diff")
    print("\nmodel          method      false hit  false miss  |ds|/r p50    p99      rays/s  pair tests/ray")
    for name in models:
        for m in methods:
            s = results[name][m]
            print(f"{name:14s} {m:11s} {100 * s['false_hit']:8.3f}% {100 * s['false_miss']:9.3f}%  "
                  f"{s['depth_err_p50_r']:9.2e} {s['depth_err_p99_r']:9.2e} {s['rays_per_s']:10.4g} "
                  f"{s['pair_tests_per_ray']:8.2f}")
    return {"n_segments": n_seg, "size": size, "results": results,
            "phantom_rays_per_s": float(np.mean([results[n]["phantom"]["rays_per_s"] for n in models]))}


if __name__ == "__main__":
    import jax

    jax.config.update("jax_enable_x64", True)
    main(quick="--quick" in sys.argv)

"""Sensitivity maps: the derivative of the hit depth with respect to each control point and
each radius coefficient, over a small image of one curve.

What it shows (figure `figures/sensitivity_maps.png`): an orthographic grid of rays looks
down (-z) on an S-shaped tube. Row 1: the depth map, and d s / d P_k,z for k = 0..3 (moving
control point k towards the camera; the four sum to -1 in every hit pixel, checked and
printed). Row 2: |d s / d P_k,xy| (sideways motion of control point k: large at the
silhouettes, zero on the top line) and, last panel, d s / d r summed over the radius
coefficients (-1 on the top line, steeper towards the silhouettes). Row 3: d s / d r_k.
All from `jax.jacfwd` of `pj.intersect(..., "phantom")` (implicit derivatives; misses 0).

Run: `python experiments/sensitivity_maps.py [--quick]`. Fixed geometry, no randomness.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _style as style  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402

import phantom_jax as pj  # noqa: E402

POINTS = np.array([[-0.9, -0.3, 0.0], [-0.3, 0.6, 0.2], [0.3, -0.6, -0.2], [0.9, 0.3, 0.1]])
RADII = np.array([0.08, 0.14, 0.1, 0.06])


def main(quick: bool):
    t_start = time.time()
    nx, ny = (64, 40) if quick else (200, 120)
    x = np.linspace(-1.05, 1.05, nx)
    y = np.linspace(-0.6, 0.6, ny)
    X, Y = np.meshgrid(x, y)
    o = jnp.asarray(np.stack([X.ravel(), Y.ravel(), np.full(X.size, 3.0)], axis=1))
    d = jnp.asarray(np.tile([0.0, 0.0, -1.0], (X.size, 1)))
    rays = pj.Rays(o, d)

    def depth(p, r):
        h = pj.intersect(rays, pj.Curves(p, r), "phantom")
        return jnp.where(h.hit, h.s, 0.0), h.hit

    f = jax.jit(lambda p, r: (depth(p, r), jax.jacfwd(lambda p, r: depth(p, r)[0], argnums=(0, 1))(p, r)))
    (s, hit), (dp, dr) = jax.device_get(f(jnp.asarray(POINTS), jnp.asarray(RADII)))
    img = lambda a: np.where(hit, a, np.nan).reshape(ny, nx)
    ext = (x[0], x[-1], y[0], y[-1])

    style.apply()
    fig, axs = plt.subplots(3, 5, figsize=(14, 5.6))

    def show(ax, a, title, sym=True):
        a = img(a)
        # colour range: the 98th percentile (silhouette pixels, where ds/dtheta grows like
        # 1/sqrt(r - offset), would wash out the rest)
        v = np.nanpercentile(np.abs(a), 98) if np.any(np.isfinite(a)) else 1
        kw = dict(cmap="RdBu_r", vmin=-v, vmax=v) if sym else dict(vmin=0, vmax=v)
        im = ax.imshow(a, origin="lower", extent=ext, **kw)
        fig.colorbar(im, ax=ax, shrink=0.75)
        ax.set_title(title, fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])

    show(axs[0, 0], s, "depth s", sym=False)
    for k in range(4):
        show(axs[0, k + 1], dp[:, k, 2], f"ds/dP{k}.z")
        show(axs[1, k], np.linalg.norm(dp[:, k, :2], axis=1), f"|ds/dP{k}.xy|", sym=False)
        show(axs[2, k], dr[:, k], f"ds/dr{k}")
    show(axs[1, 4], dr.sum(axis=1), "ds/dr (all radii)")
    show(axs[2, 4], dp[:, :, 2].sum(axis=1), "sum_k ds/dP_k.z  (= -1)")
    style.save(fig, "sensitivity_maps")

    h = np.asarray(hit)
    z_sum = dp[h, :, 2].sum(axis=1)
    print(f"phantom, float64, {nx}x{ny} rays, {int(h.sum())} hit pixels")
    print(f"sum_k ds/dP_k.z over hit pixels: max |value + 1| = {np.max(np.abs(z_sum + 1)):.2e} (translation identity)")
    print(f"misses: max |ds/dP|, |ds/dr| = {np.abs(dp[~h]).max():.1e}, {np.abs(dr[~h]).max():.1e}; "
          f"all finite: {bool(np.all(np.isfinite(dp)) and np.all(np.isfinite(dr)))}")
    print(f"ds/dr (all radii): min {dr[h].sum(1).min():.3f}, median {np.median(dr[h].sum(1)):.3f}, max {dr[h].sum(1).max():.3f}")
    print(f"[{time.time() - t_start:.1f} s]")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (CI)")
    main(ap.parse_args().quick)

"""Images of single curves, per method, with difference images against the exact method.

What it shows: two thick cubic curves (a gentle S of radius ratio 2, and a strongly bent hook)
seen through an orthographic grid of rays (96x96 quick, 256x256 full), drawn by every method.
Column 1: depth of the exact hit. Then per method: where the method's hit flag differs from
exact (red: false miss, blue: false hit), and where both hit, the depth error |ds| / r
(log colour scale). The counts are returned and written to figures/numbers.json.

Run: `python experiments/curve_images.py [--quick]` -> figures/curve_images.png.
"""

from __future__ import annotations

import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib.colors as mcolors  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _style as style  # noqa: E402

import phantom_jax as pj  # noqa: E402
from phantom_jax._compare import _radius_at  # noqa: E402

METHODS = ("phantom", "cpa", "linearized", "cylinders")

CURVES = {
    "S curve, r 0.06 -> 0.03": (
        np.array([[-0.5, -0.3, 0.0], [-0.3, 0.6, 0.3], [0.3, -0.6, -0.3], [0.5, 0.3, 0.1]]),
        np.array([0.06, 0.05, 0.04, 0.03]),
    ),
    "hook (bent), r 0.04": (
        np.array([[-0.4, -0.4, 0.0], [0.6, -0.3, 0.4], [0.5, 0.5, -0.4], [-0.3, 0.3, 0.2]]),
        np.array([0.04, 0.045, 0.04, 0.035]),
    ),
}


def camera_rays(points, radii, n, view=(0.3, -0.2, 1.0), dtype=np.float64):
    """An orthographic n x n grid of rays looking along -`view` at the curve's box."""
    d = -np.asarray(view, float)
    d /= np.linalg.norm(d)
    up = np.array([0.0, 1.0, 0.0])
    e1 = np.cross(up, d)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    c = points.mean(axis=0)
    half = np.max(np.abs((points - c) @ np.stack([e1, e2]).T)) + 2 * radii.max()
    u = np.linspace(-half, half, n)
    uu, vv = np.meshgrid(u, u[::-1])
    o = c[None] - 3 * d[None] + uu.ravel()[:, None] * e1 + vv.ravel()[:, None] * e2
    rays = pj.Rays(o.astype(dtype), np.broadcast_to(d, o.shape).astype(dtype))
    curves = pj.Curves(np.broadcast_to(points, (n * n, 4, 3)).astype(dtype),
                       np.broadcast_to(radii, (n * n, 4)).astype(dtype))
    return rays, curves


def main(quick: bool = False) -> dict:
    style.apply()
    n = 96 if quick else 256
    numbers = {"resolution": n}
    fig, axes = plt.subplots(2 * len(CURVES), 1 + len(METHODS), figsize=(2.3 * (1 + len(METHODS)), 4.4 * len(CURVES)))
    for ci, (name, (p, r)) in enumerate(CURVES.items()):
        rays, curves = camera_rays(p, r, n)
        ex = style.run(rays, curves, "exact")
        depth = np.where(ex.hit, ex.s, np.nan).reshape(n, n)
        ax = axes[2 * ci, 0]
        im = ax.imshow(depth, cmap="magma_r")
        ax.set_title(f"{name}\nexact depth", fontsize=8)
        fig.colorbar(im, ax=ax, fraction=0.046)
        axes[2 * ci + 1, 0].axis("off")
        axes[2 * ci + 1, 0].text(0, 0.5, "row 1: hit flag vs exact\n(red false miss, blue false hit)\n"
                                 "row 2: |ds| / r where both hit", fontsize=7)
        rr = _radius_at(curves, ex.t)
        numbers[name] = {"exact_hits": int(ex.hit.sum())}
        for mi, m in enumerate(METHODS):
            h = style.run(rays, curves, m)
            fm = (ex.hit & ~h.hit).reshape(n, n)
            fh = (~ex.hit & h.hit).reshape(n, n)
            img = np.ones((n, n, 3))
            img[ex.hit.reshape(n, n)] = 0.85
            img[fm] = (0.85, 0.1, 0.1)
            img[fh] = (0.1, 0.3, 0.9)
            ax = axes[2 * ci, 1 + mi]
            ax.imshow(img)
            ax.set_title(f"{m}: {int(fm.sum())} false miss, {int(fh.sum())} false hit", fontsize=7)
            both = ex.hit & h.hit
            dlen = np.linalg.norm(np.asarray(rays.directions), axis=-1)
            err = np.full(n * n, np.nan)
            err[both] = np.abs(h.s[both] - ex.s[both]) * dlen[both] / rr[both]
            ax = axes[2 * ci + 1, 1 + mi]
            im = ax.imshow(np.maximum(err, 1e-12).reshape(n, n), norm=mcolors.LogNorm(1e-8, 1), cmap="viridis")
            e = err[both]
            p99 = float(np.percentile(e, 99)) if e.size else 0.0
            ax.set_title(f"{m}: |ds|/r p99 {p99:.1e}", fontsize=7)
            if mi == len(METHODS) - 1:
                fig.colorbar(im, ax=ax, fraction=0.046)
            numbers[name][m] = dict(false_miss=int(fm.sum()), false_hit=int(fh.sum()),
                                    ds_over_r_p99=p99, ds_over_r_max=float(e.max()) if e.size else 0.0)
            print(f"  {name} / {m}: {int(fm.sum())} false miss, {int(fh.sum())} false hit, |ds|/r p99 {p99:.2e}", flush=True)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
        ax.grid(False)
        for sp in ax.spines.values():
            sp.set_visible(False)
    fig.suptitle(f"Single curves, {n}x{n} orthographic rays, float64: each method against exact")
    fig.tight_layout()
    style.save(fig, "curve_images")
    return numbers


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)

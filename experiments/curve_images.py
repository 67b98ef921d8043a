"""Images of single curves, per method, with difference images against the exact method.

What it shows: three thick cubic curves (a gentle S of radius ratio 2, a strongly bent hook,
and a loop that wraps around too much, the hidden-root case)
seen through an orthographic grid of rays (96x96 quick, 256x256 full), drawn by every method.
Column 1: depth of the exact hit. Then per method (phantom twice: the default Phantom(), one
piece, and Phantom(splits=8), the paper's pre-splitting): where the method's hit flag
differs from exact (red: false miss, blue: false hit), and where both hit, the depth error
|ds| / r (log colour scale). The default phantom's false misses come in bands where the
curve bends back on itself: the hidden root of failure_cases (a); a few of those pixels are
traced (`dt_curves.trace`) to say why each start gave up, and the caption gives the counts.
The counts are returned and written to figures/numbers.json.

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
from phantom_jax import _bezier as bz  # noqa: E402

# label -> method; "phantom" is the default Phantom() (splits=1), next to the paper's 8 pieces
METHODS = {"phantom": "phantom", "phantom splits=8": pj.Phantom(splits=8),
           **{m: m for m in pj.available_methods() if m not in ("exact", "phantom")}}

CURVES = {
    "S curve, r 0.06 -> 0.03": (
        np.array([[-0.5, -0.3, 0.0], [-0.3, 0.6, 0.3], [0.3, -0.6, -0.3], [0.5, 0.3, 0.1]]),
        np.array([0.06, 0.05, 0.04, 0.03]),
    ),
    "hook (bent), r 0.04": (
        np.array([[-0.4, -0.4, 0.0], [0.6, -0.3, 0.4], [0.5, 0.5, -0.4], [-0.3, 0.3, 0.2]]),
        np.array([0.04, 0.045, 0.04, 0.035]),
    ),
    # wraps around too much: ends close together, the middle far out (the hidden-root loop
    # that failure_cases.find_hidden_root found, rounded, radius doubled), seen along that
    # search's ray
    "loop (wraps around), r 0.09": (
        np.array([[0.0, 0.0, 0.0], [1.14, 2.48, 0.19], [0.9, -2.74, -0.21], [-0.3, -0.17, 0.16]]),
        np.array([0.094, 0.085, 0.107, 0.071]),
    ),
}
VIEWS = {"loop (wraps around), r 0.09": (0.24, -0.15, 0.96)}  # others: camera_rays' default


def camera_rays(points, radii, n, view=(0.3, -0.2, 1.0), dtype=np.float64):
    """An orthographic n x n grid of rays looking along -`view` at the curve (framed by
    the centre line's extent on the image plane, plus two radii)."""
    d = -np.asarray(view, float)
    d /= np.linalg.norm(d)
    up = np.array([0.0, 1.0, 0.0])
    e1 = np.cross(up, d)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    t = np.linspace(0, 1, 129)[:, None]
    line = (1 - t) ** 3 * points[0] + 3 * (1 - t) ** 2 * t * points[1] + 3 * (1 - t) * t * t * points[2] + t**3 * points[3]
    uv = line @ np.stack([e1, e2]).T
    mid = 0.5 * (uv.max(0) + uv.min(0))
    c = line.mean(axis=0)
    c = c + (mid - c @ np.stack([e1, e2]).T) @ np.stack([e1, e2])
    half = 0.5 * np.max(uv.max(0) - uv.min(0)) + 2 * radii.max()
    u = np.linspace(-half, half, n)
    uu, vv = np.meshgrid(u, u[::-1])
    o = c[None] - 3 * d[None] + uu.ravel()[:, None] * e1 + vv.ravel()[:, None] * e2
    rays = pj.Rays(o.astype(dtype), np.broadcast_to(d, o.shape).astype(dtype))
    curves = pj.Curves(np.broadcast_to(points, (n * n, 4, 3)).astype(dtype),
                       np.broadcast_to(radii, (n * n, 4)).astype(dtype))
    return rays, curves


def _why_missed(rays, curves, idx, k=8):
    """Trace (dt_curves.trace) up to k of the pixels `idx` that Phantom() misses: why each
    start gave up (counts)."""
    import dt_curves

    out = {}
    for i in idx[np.linspace(0, len(idx) - 1, min(k, len(idx))).astype(int)] if len(idx) else []:
        tr = dt_curves.trace(np.asarray(rays.origins[i]), np.asarray(rays.directions[i]),
                             np.asarray(curves.points[i]), np.asarray(curves.radii[i]))
        steps = tr["pieces"][0]["steps"]
        ends = [[s for s in steps if s[4] == ph][-1] for ph in (0, 1) if any(s[4] == ph for s in steps)]
        if tr["iterations"] == 0:
            key = "culled"
        elif len(ends) == 2 and not ends[0][2] and not ends[1][2]:
            key = "both starts end on phantom steps"
        else:
            key = "other"
        out[key] = out.get(key, 0) + 1
    return out


def main(quick: bool = False) -> dict:
    style.apply()
    n = 96 if quick else 256
    numbers = {"resolution": n}
    fig, axes = plt.subplots(2 * len(CURVES), 1 + len(METHODS), figsize=(2.3 * (1 + len(METHODS)), 4.4 * len(CURVES)))
    for ci, (name, (p, r)) in enumerate(CURVES.items()):
        rays, curves = camera_rays(p, r, n, **({"view": VIEWS[name]} if name in VIEWS else {}))
        ex = style.run(rays, curves, "exact")
        depth = np.where(ex.hit, ex.s, np.nan).reshape(n, n)
        ax = axes[2 * ci, 0]
        im = ax.imshow(depth, cmap="magma_r")
        ax.set_title(f"{name}\nexact depth", fontsize=8)
        fig.colorbar(im, ax=ax, fraction=0.046)
        axes[2 * ci + 1, 0].axis("off")
        axes[2 * ci + 1, 0].text(0, 0.5, "row 1: hit flag vs exact\n(red false miss, blue false hit)\n"
                                 "row 2: |ds| / r where both hit", fontsize=7)
        rr = bz.radius_at(np.asarray(curves.radii, float), ex.t)
        numbers[name] = {"exact_hits": int(ex.hit.sum())}
        for mi, (m, method) in enumerate(METHODS.items()):
            h = style.run(rays, curves, method)
            fm = (ex.hit & ~h.hit).reshape(n, n)
            fh = (~ex.hit & h.hit).reshape(n, n)
            img = np.ones((n, n, 3))
            img[ex.hit.reshape(n, n)] = 0.85
            img[fm] = (0.85, 0.1, 0.1)
            img[fh] = (0.1, 0.3, 0.9)
            ax = axes[2 * ci, 1 + mi]
            ax.imshow(img)
            ax.set_title(f"{m}: {int(fm.sum())} false miss,\n{int(fh.sum())} false hit", fontsize=7)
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
            if m == "phantom":
                numbers[name]["phantom_false_miss_why"] = why = _why_missed(rays, curves, np.nonzero(fm.ravel())[0])
                print(f"    why phantom (splits=1) misses, traced: {why}", flush=True)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
        ax.grid(False)
        for sp in ax.spines.values():
            sp.set_visible(False)
    fm1 = sum(numbers[k]["phantom"]["false_miss"] for k in CURVES)
    fm8 = sum(numbers[k]["phantom splits=8"]["false_miss"] for k in CURVES)
    why = {}
    for k in CURVES:
        for kk, v in numbers[k]["phantom_false_miss_why"].items():
            why[kk] = why.get(kk, 0) + v
    traced = sum(why.values())
    dead = why.get("both starts end on phantom steps", 0)
    if fm1 == 0 or 2 * dead < traced:  # say only what was measured
        caption = (f"Phantom() (splits=1): {fm1} false-miss pixels, Phantom(splits=8): {fm8}; "
                   f"traced false misses: {why or 'none'}")
    else:
        caption = (f"The red false-miss band in the phantom column (Phantom(), splits=1: {fm1} false-miss pixels in all) is the hidden root of "
                   f"failure_cases (a): where the curve bends back, dt(t) is phantom (det <= 0) at both ends,\n"
                   f"so both starts give up before the real root ({dead} of {traced} traced false-miss pixels end both starts on "
                   f"phantom steps). Pre-splitting into the paper's 8 pieces removes it (splits=8: {fm8} false-miss pixels).")
    numbers["caption"] = caption
    numbers["phantom_false_miss_pixels"] = {"splits=1": fm1, "splits=8": fm8}
    fig.suptitle(f"Single curves, {n}x{n} orthographic rays, float64: each method against exact\n{caption}", fontsize=8.5)
    fig.tight_layout()
    style.save(fig, "curve_images")
    return numbers


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)

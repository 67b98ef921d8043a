"""Precision envelope: float32 hit-distance error against float64 exact, as a function of the
distance of the ray origin (1 to 10^4 curve lengths) and of the thinness r / L (down to
1e-5); and the cost of `Phantom(certified=True)` against plain phantom.

What it shows: how far float32 "phantom" and "exact" can be trusted. The reference is
float64 "exact" on the same (float32-rounded) input, so the error is the algorithm's own,
not the rounding of the input. Errors are reported in units of the tube radius r
(|s32 - s64| |d| / r), as the median, 99th percentile and maximum over the pairs that both
report as hits, with the fraction of pairs whose hit flag differs. Also the distance of
phantom's hit points from the true surface (float64 and float32, units of r), which sizes
the spawn offset of `pj.spawn_rays`.

Curves: "hits"-like random cubic segments of length L = 1 (interior control points bent
by up to 0.6 L) near the origin; rays aimed at a random point of the curve within 0.8 r of
its axis, from a distance D along a random direction. Fixed seed.

Usage: python experiments/precision_envelope.py [--quick]  (writes
figures/precision_envelope.png; `main(quick)` returns the key numbers)
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _style as style  # noqa: E402

import phantom_jax as pj  # noqa: E402
from phantom_jax import _bezier as bz  # noqa: E402

DISTANCES = (1.0, 10.0, 100.0, 1e3, 1e4)
THINNESS = (1e-1, 1e-2, 1e-3, 1e-4, 1e-5)


def _pairs(rng, n, r_over_l, distance):
    p, r = pj.families.random_curves(rng, n, r_range=(r_over_l, r_over_l))
    o, d, _ = pj.families.aimed_rays(rng, p, r, offset_range=(0.0, 0.8),
                                     distance=(distance, distance))
    return o, d, p, r


def _stats(err, mismatch):
    err = err[np.isfinite(err)]
    if err.size == 0:
        return dict(median=np.nan, p99=np.nan, max=np.nan, flag_mismatch=float(mismatch))
    return dict(median=float(np.median(err)), p99=float(np.quantile(err, 0.99)),
                max=float(err.max()), flag_mismatch=float(mismatch))


def _surface_error(p, r, h):
    """Distance of each hit point from the circle of its reported t, over r(t)."""
    p, r = np.asarray(p, np.float64), np.asarray(r, np.float64)
    t, x = np.asarray(h.t, np.float64), np.asarray(h.point, np.float64)
    return (bz.surface_distance(p, r, t, x) / bz.radius_at(r, t))[h.hit]


def envelope(methods, n, seed=0):
    rng = np.random.default_rng(seed)
    settings = [("distance", D, 1e-2, D) for D in DISTANCES]
    settings += [("thinness", th, th, 3.0) for th in THINNESS]
    batches = [_pairs(rng, n, th, D) for _, _, th, D in settings]
    cat = lambda k: np.concatenate([b[k] for b in batches]).astype(np.float32)
    o32, d32, p32, r32 = (cat(k) for k in range(4))
    f64 = lambda a: a.astype(np.float64)
    ref = style.run(pj.Rays(f64(o32), f64(d32)), pj.Curves(f64(p32), f64(r32)), "exact")
    rays32, curves32 = pj.Rays(o32, d32), pj.Curves(p32, r32)
    out = {}
    for m in methods:
        h = style.run(rays32, curves32, m)
        res = {"distance": {}, "thinness": {}}
        dn = np.linalg.norm(f64(d32), axis=-1)
        for k, (axis, x, th, D) in enumerate(settings):
            sl = slice(k * n, (k + 1) * n)
            both = h.hit[sl] & ref.hit[sl]
            err = np.abs(h.s[sl][both].astype(np.float64) - ref.s[sl][both]) * dn[sl][both] / th
            res[axis][x] = _stats(err, np.mean(h.hit[sl] != ref.hit[sl]))
        out[m] = res
    return out


def surface_errors(n, seed=1):
    out = {}
    for dtype in (np.float64, np.float32):
        rays, curves = pj.families.make_family("hits", n, seed=seed, dtype=dtype)
        for m in ("phantom", "exact"):
            h = style.run(rays, curves, m)
            e = _surface_error(np.asarray(curves.points), np.asarray(curves.radii), h)
            out[f"{m}_{np.dtype(dtype).name}"] = dict(median=float(np.median(e)),
                                                     max=float(e.max()))
    return out


def certified_cost(n, repeats=3):
    """Plain phantom (splits 1 and 8) against certified: iterations and pairs/s."""
    out = {}
    for fam in ("general", "bent"):
        rays, curves = pj.families.make_family(fam, n, seed=3)
        he = jax.device_get(pj.intersect(rays, curves, "exact"))
        row = {}
        for name, m in (("phantom", pj.Phantom()), ("phantom8", pj.Phantom(splits=8)),
                        ("certified", pj.Phantom(certified=True)), ("exact", pj.Exact())):
            tm = style.time_call(pj.intersect, rays, curves, m, repeats=repeats)
            h = jax.device_get(tm.result)
            row[name] = dict(pairs_per_s=n / tm.median_s,
                             mean_iterations=float(np.mean(h.iterations)),
                             missed_exact_hits=int(np.sum(he.hit & ~h.hit)),
                             extra_hits=int(np.sum(h.hit & ~he.hit)))
        out[fam] = row
    return out


def plot(env):
    import matplotlib.pyplot as plt

    style.apply()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, axis, xlabel in ((axes[0], "distance", "ray origin distance / curve length"),
                             (axes[1], "thinness", "r / L")):
        for m, res in env.items():
            xs = sorted(res[axis])
            for q, ls in (("median", "-"), ("max", ":")):
                ys = [max(res[axis][x][q], 1e-12) for x in xs]
                ax.loglog(xs, ys, ls, color=style.color(m), marker="o", ms=3,
                          label=f"{m} float32, {q}")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("|s32 - s64| / r")
        if axis == "thinness":
            ax.invert_xaxis()
    axes[0].set_title("distance (r / L = 1e-2)")
    axes[1].set_title("thinness (distance 3 L)")
    axes[0].legend()
    return style.save(fig, "precision_envelope")


def main(quick: bool = False) -> dict:
    n = 64 if quick else 1000
    methods = ("phantom",) if quick else ("phantom", "exact")
    env = envelope(methods, n)
    plot(env)
    out = dict(envelope=env)
    if not quick:
        out["surface_error_over_r"] = surface_errors(1000)
        out["certified_cost_float64"] = certified_cost(2048)
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    t0 = time.time()
    res = main(quick=a.quick)
    print(json.dumps(res, indent=1, default=float))
    from phantom_jax._compare import device_string

    print(f"device: {device_string()}, {time.time() - t0:.1f} s")

"""Method study: how the phantom intersector's `tol`, `splits` and `max_iterations` trade
accuracy against iterations, measured against the exact method.

What it shows (figure `figures/method_study.png`): one panel per parameter (the others at
their defaults, tol=5e-5, splits=1, max_iterations=40), on the seeded "general" family
(float64). Left axis: the relative depth error |s - s_exact| / s_exact on the pairs both
hit (median and 99th percentile) and the fraction of exact hits missed; right axis: the
mean number of ray-cone evaluations per pair. A table of the same numbers is printed.

Run: `python experiments/method_study.py [--quick]`. Fixed seed.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _style as style  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402

import phantom_jax as pj  # noqa: E402

SEED = 0


def measure(m, rays, curves, ref):
    h = jax.device_get(pj.intersect(rays, curves, m))
    both = h.hit & ref.hit
    rel = np.abs(h.s[both] - ref.s[both]) / np.abs(ref.s[both])
    return dict(
        med=float(np.median(rel)),
        p99=float(np.percentile(rel, 99)),
        missed=float(np.mean(~h.hit[ref.hit])),
        extra=float(np.mean(h.hit[~ref.hit])) if np.any(~ref.hit) else 0.0,
        iters=float(np.mean(h.iterations)),
    )


def main(quick: bool):
    t_start = time.time()
    n = 400 if quick else 4000
    rays, curves = pj.families.make_family("general", n, seed=SEED)
    ref = jax.device_get(pj.intersect(rays, curves, "exact"))
    if quick:
        sweeps = {"tol": [1e-2, 1e-4, 1e-6], "splits": [1, 4], "max_iterations": [6, 40]}
    else:
        sweeps = {
            "tol": [1e-1, 1e-2, 1e-3, 1e-4, 5e-5, 1e-5, 1e-6, 1e-8, 1e-10],
            "splits": [1, 2, 4, 8],
            "max_iterations": [3, 4, 6, 8, 12, 20, 40],
        }
    rows = []
    for name, values in sweeps.items():
        for v in values:
            rows.append((name, v, measure(pj.Phantom(**{name: v}), rays, curves, ref)))

    style.apply()
    fig, axs = plt.subplots(1, 3, figsize=(12, 3.3))
    for ax, name in zip(axs, sweeps):
        sel = [(v, r) for nm, v, r in rows if nm == name]
        xs = [v for v, _ in sel]
        c = style.color("phantom")
        ax.loglog(xs, [max(r["med"], 1e-17) for _, r in sel], "o-", color=c, label="|ds|/s median")
        ax.loglog(xs, [max(r["p99"], 1e-17) for _, r in sel], "s--", color=c, label="|ds|/s 99th pct")
        ax.loglog(xs, [max(r["missed"], 1e-5) for _, r in sel], "^:", color="0.3", label="missed exact hits (frac)")
        ax.set_xlabel(name)
        ax2 = ax.twinx()
        ax2.semilogx(xs, [r["iters"] for _, r in sel], "d-", color="0.6", label="mean iterations")
        ax2.set_ylabel("mean ray-cone evaluations")
        ax2.grid(False)
        ax.set_title(f"phantom vs exact: {name}")
        if name == "tol":
            ax.legend(fontsize=6.5, loc="lower right")
            ax2.legend(fontsize=6.5, loc="upper left")
    style.save(fig, "method_study")

    print(f"phantom vs exact, 'general' family, {n} pairs, float64 ({int(ref.hit.sum())} exact hits)")
    print(f"{'parameter':>15} {'value':>8} {'median |ds|/s':>14} {'99th |ds|/s':>12} {'missed':>8} {'extra':>7} {'iters':>6}")
    for name, v, r in rows:
        print(f"{name:>15} {v:>8g} {r['med']:>14.2e} {r['p99']:>12.2e} {r['missed']:>8.4f} {r['extra']:>7.4f} {r['iters']:>6.2f}")
    print(f"[{time.time() - t_start:.1f} s]")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (CI)")
    main(ap.parse_args().quick)

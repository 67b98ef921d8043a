"""Accuracy against the exact method as a function of thickness and of curvature.

What it shows: for seeded random cubic segments of length ~1 (`phantom_jax.families.
random_curves` and `aimed_rays`), per method, the hit-distance error |ds| / r (p99 over the
pairs where both the method and exact hit; r the radius at the exact hit), the normal error
(degrees, p99) and the rate of hit flags that disagree with exact,
(top) vs the thickness r / L from 1e-4 to 1e-1 at the default bend 0.6, and
(bottom) vs the curvature (the `bend` of the interior control points, 0 = straight) at
r / L in [0.02, 0.05]. float64 everywhere, so the errors are the methods', not roundoff.

Run: `python experiments/accuracy_vs_thickness.py [--quick]` -> figures/accuracy_vs_thickness.png.
"""

from __future__ import annotations

import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _style as style  # noqa: E402

import phantom_jax as pj  # noqa: E402
from phantom_jax import families as fam  # noqa: E402
from phantom_jax._compare import stats_against  # noqa: E402

METHODS = tuple(m for m in pj.available_methods() if m != "exact")  # every method against exact


def _sweep(values, make, n):
    rows = {m: [] for m in METHODS}
    for k, v in enumerate(values):
        rng = np.random.default_rng([12, k])
        p, r = make(rng, n, v)
        o, d, _ = fam.aimed_rays(rng, p, r)
        rays, curves = pj.Rays(o, d), pj.Curves(p, r)
        ex = style.run(rays, curves, "exact")
        for m in METHODS:
            h = style.run(rays, curves, m)
            st = stats_against(h, ex, rays, curves, name=m, seconds=0.0)
            rows[m].append(dict(ds_p50=st.ds_p50, ds_p99=st.ds_p99, normal_p99=st.normal_deg_p99,
                                disagree=1 - st.agreement))
    return rows


def _plot(axes, x, rows, xlabel, logx):
    keys = (("ds_p99", "|ds| / r, p99"), ("normal_p99", "normal error, deg, p99"), ("disagree", "% hit flags != exact"))
    for ax, (k, lab) in zip(axes, keys):
        for m, rr in rows.items():
            y = np.asarray([r[k] for r in rr]) * (100 if k == "disagree" else 1)
            ax.plot(x, np.maximum(y, 1e-16), "o-", ms=3, color=style.color(m), label=m)
        if logx:
            ax.set_xscale("log")
        ax.set_yscale("log" if k != "disagree" else "linear")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(lab)
        ax.legend(fontsize=6)


def main(quick: bool = False) -> dict:
    style.apply()
    n = 2048 if quick else 8192
    thick = [1e-4, 1e-3, 1e-2, 1e-1] if quick else [1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 1e-1]
    bends = [0.0, 0.6, 1.5] if quick else [0.0, 0.2, 0.4, 0.6, 1.0, 1.5, 2.0]
    rows_t = _sweep(thick, lambda rng, n, v: fam.random_curves(rng, n, r_range=(0.8 * v, 1.2 * v)), n)
    rows_b = _sweep(bends, lambda rng, n, v: fam.random_curves(rng, n, r_range=(0.02, 0.05), bend=v), n)
    fig, axes = plt.subplots(2, 3, figsize=(13, 7.5))
    _plot(axes[0], thick, rows_t, "thickness r / L", True)
    _plot(axes[1], bends, rows_b, "bend (0 = straight)", False)
    axes[0, 0].set_title(f"vs thickness ({n} pairs per point, float64)")
    axes[1, 0].set_title("vs curvature, r / L in [0.02, 0.05]")
    fig.suptitle("Accuracy of each method against the exact swept-circle intersector")
    fig.tight_layout()
    style.save(fig, "accuracy_vs_thickness")
    for m in METHODS:
        vals = ", ".join("%g: %.1e" % (t, r["ds_p99"]) for t, r in zip(thick, rows_t[m]))
        print(f"  {m}: |ds|/r p99 vs r/L {{{vals}}}", flush=True)
    return dict(pairs=n, thickness=thick, bend=bends, vs_thickness=rows_t, vs_bend=rows_b)


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)

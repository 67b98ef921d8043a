"""Convergence counts: iterations per hit and per miss, ablations, a heat map, the worst case.

What it shows:
(a, b) histograms of the iteration counts each method reports (`Hit.iterations`: cone
evaluations for phantom, including the two endpoint evaluations of every piece and both
starts; root-finder steps for the others), over hits and over misses of a seeded "general"
batch, float64; (c) phantom float32 vs float64; (d) ablations of the phantom iteration on
the "bent" family: bisection every 4th bracketed step vs none (bisect_every=0), step clamp
0.5 vs 10 (the ablations in the full run only): mean and max iterations and the rate of exact hits it misses; (e) per-pixel
phantom iteration count over an image of one curve (`curve_images.py`'s S curve); (f) the
worst case over every family and both dtypes against the paper's 36 (the paper counts
iterations of one start on its worst model; our count adds the endpoint evaluations and
both starts, and the cap is 40 per start). Phantom runs as `pj.Phantom(hull=0)` throughout: the
paper's iteration, without the default hull early-out, which answers most near misses before
the iteration starts.

Run: `python experiments/convergence_counts.py [--quick]` -> figures/convergence_counts.png.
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
import curve_images  # noqa: E402

import phantom_jax as pj  # noqa: E402

PAPER_WORST = 36
# the paper's iteration: without the hull early-out of `pj.Phantom` (`hull`, default 8), which
# answers most near misses before any iteration (their count would read 0)
PHANTOM = pj.Phantom(hull=0)


def _hist(ax, data, label, color, bins, ls="-"):
    if len(data):
        ax.hist(data, bins=bins, histtype="step", color=color, ls=ls, lw=1.3, density=True,
                label=f"{label} (mean {np.mean(data):.1f}, max {int(np.max(data))})")


def main(quick: bool = False) -> dict:
    style.apply()
    n = 4096 if quick else 32768
    methods = ("phantom", "cpa", "linearized") if quick else ("phantom", "cpa", "linearized", "exact")
    numbers = {"pairs": n}
    fig, axes = plt.subplots(2, 3, figsize=(13, 7.5))
    bins = np.arange(0, 82, 2)

    rays, curves = pj.families.make_family("general", n, seed=3)
    ex = style.run(rays, curves, "exact")
    per = {}
    for m in methods:
        h = ex if m == "exact" else style.run(rays, curves, PHANTOM if m == "phantom" else m)
        per[m] = h
        it = h.iterations
        numbers[m] = dict(hit_mean=float(it[h.hit].mean()), hit_max=int(it[h.hit].max()),
                          miss_mean=float(it[~h.hit].mean()), miss_max=int(it[~h.hit].max()))
        _hist(axes[0, 0], it[h.hit], m, style.color(m), bins)
        _hist(axes[0, 1], it[~h.hit], m, style.color(m), bins)
        print(f"  {m} float64: hits {numbers[m]['hit_mean']:.1f} mean / {numbers[m]['hit_max']} max, "
              f"misses {numbers[m]['miss_mean']:.1f} / {numbers[m]['miss_max']}", flush=True)
    axes[0, 0].set_title(f"iterations per hit ('general', {n} pairs, float64)")
    axes[0, 1].set_title("iterations per miss")

    r32, c32 = pj.families.make_family("general", n, seed=3, dtype=np.float32)
    ph32 = style.run(r32, c32, PHANTOM)
    for h, lab, ls in ((per["phantom"], "float64", "-"), (ph32, "float32", "--")):
        _hist(axes[0, 2], h.iterations[h.hit], f"hits {lab}", style.color("phantom"), bins, ls)
        _hist(axes[0, 2], h.iterations[~h.hit], f"misses {lab}", "0.4", bins, ls)
    numbers["phantom_float32"] = dict(hit_mean=float(ph32.iterations[ph32.hit].mean()), hit_max=int(ph32.iterations[ph32.hit].max()),
                                      miss_mean=float(ph32.iterations[~ph32.hit].mean()), miss_max=int(ph32.iterations[~ph32.hit].max()),
                                      agree_with_float64=float(np.mean(ph32.hit == per["phantom"].hit)))
    axes[0, 2].set_title("phantom: float32 vs float64")
    for ax in axes[0]:
        ax.set_xlabel("iterations")
        ax.set_ylabel("density")
        ax.legend(fontsize=6)

    # (d) ablations on the bent family
    rb, cb = pj.families.make_family("bent", n, seed=4)
    exb = style.run(rb, cb, "exact")
    variants = {"default\n(bisect 4, clamp 0.5)": PHANTOM}
    if not quick:  # each variant is one more compile (about 12 s of CPU)
        variants["bisect_every=0"] = pj.Phantom(bisect_every=0, hull=0)
        variants["clamp=10"] = pj.Phantom(clamp=10.0, hull=0)
    ab = {}
    for lab, m in variants.items():
        h = style.run(rb, cb, m)
        ab[lab] = dict(mean=float(h.iterations.mean()), hit_mean=float(h.iterations[h.hit].mean()),
                       max=int(h.iterations.max()), capped=int(np.sum(h.result != 0)),
                       missed_exact_hits=float(np.mean(~h.hit[exb.hit])))
        print(f"  ablation {lab}: mean {ab[lab]['mean']:.2f}, max {ab[lab]['max']}, "
              f"capped {ab[lab]['capped']}, misses {100 * ab[lab]['missed_exact_hits']:.2f}% of exact hits", flush=True)
    numbers["ablations_bent"] = ab
    ax = axes[1, 0]
    x = np.arange(len(ab))
    ax.bar(x - 0.2, [v["hit_mean"] for v in ab.values()], 0.4, label="mean per hit", color=style.color("phantom"))
    ax.bar(x - 0.2, [v["mean"] for v in ab.values()], 0.4, label="mean per pair", color="none", edgecolor="k")
    ax.bar(x + 0.2, [v["max"] for v in ab.values()], 0.4, label="max", color="0.6")
    for i, v in enumerate(ab.values()):
        ax.text(i, 0.5 * v["max"], f"misses {100 * v['missed_exact_hits']:.2f}%\nof exact hits\n{v['capped']} pairs\nhit the cap", ha="center", fontsize=6)
    ax.set_xticks(x, list(ab), fontsize=7)
    ax.set_ylabel("iterations")
    ax.set_title(f"phantom ablations ('bent', {n} pairs)")
    ax.legend(fontsize=6, loc="upper left")

    # (e) heat map
    res = 96 if quick else 256
    p, r = curve_images.CURVES["S curve, r 0.06 -> 0.03"]
    ir, ic = curve_images.camera_rays(p, r, res)
    hi = style.run(ir, ic, PHANTOM)
    im = axes[1, 1].imshow(hi.iterations.reshape(res, res), cmap="inferno")
    fig.colorbar(im, ax=axes[1, 1], fraction=0.046, label="cone evaluations")
    axes[1, 1].contour(hi.hit.reshape(res, res), levels=[0.5], colors="c", linewidths=0.6)
    axes[1, 1].set_title(f"phantom iterations per pixel ({res}x{res}); cyan: hit outline")
    axes[1, 1].set_xticks([])
    axes[1, 1].set_yticks([])
    axes[1, 1].grid(False)
    numbers["heatmap"] = dict(mean=float(hi.iterations.mean()), max=int(hi.iterations.max()),
                              hit_mean=float(hi.iterations[hi.hit].mean()))

    # (f) worst case over the families
    worst = {}
    nw = 2048 if quick else 16384
    for fam in pj.families.FAMILIES:
        for dt in (np.float64, np.float32) if not quick else (np.float64,):
            rf, cf = pj.families.make_family(fam, nw, seed=5, dtype=dt)
            h = style.run(rf, cf, PHANTOM)
            worst[f"{fam} {np.dtype(dt).name}"] = dict(max=int(h.iterations.max()), hit_max=int(h.iterations[h.hit].max()) if h.hit.any() else 0)
    numbers["worst_by_family"] = worst
    wk = max(worst, key=lambda k: worst[k]["hit_max"])
    numbers["worst_hit_iterations"] = worst[wk]["hit_max"]
    numbers["worst_hit_where"] = wk
    numbers["worst_any_iterations"] = max(v["max"] for v in worst.values())
    numbers["paper_worst"] = PAPER_WORST
    ax = axes[1, 2]
    ks = list(worst)
    ax.barh(np.arange(len(ks)), [worst[k]["hit_max"] for k in ks], color=style.color("phantom"), label="max per hit")
    ax.barh(np.arange(len(ks)), [worst[k]["max"] for k in ks], color="none", edgecolor="k", label="max per pair (misses too)")
    ax.axvline(PAPER_WORST, color="k", ls="--", label=f"paper's worst model: {PAPER_WORST}")
    ax.set_yticks(np.arange(len(ks)), ks, fontsize=6)
    ax.set_xlabel("iterations")
    ax.set_title(f"worst case found ({nw} pairs per family)")
    ax.legend(fontsize=6)
    print(f"  worst phantom hit: {numbers['worst_hit_iterations']} iterations ({wk}); paper {PAPER_WORST}", flush=True)

    fig.suptitle("Convergence of the phantom iteration and iteration counts of the baselines")
    fig.tight_layout()
    style.save(fig, "convergence_counts")
    return numbers


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)

"""Speed ratios of the methods against the paper's (phantom/CPA 1.25x, cylinders/phantom 1.05x,
CPA/linearized 5x; the talk's CPU numbers).

What it shows: pair tests per second of each method (`pj.compare`'s `pairs_per_s`: the jitted
batched call, one warm-up call, median of repeated timed calls each ended by
`block_until_ready`) on the same seeded "general" pairs, and the three ratios next to the
paper's. Also written as a markdown table, figures/speed_table.md, with the device and dtype.
Caveat: the paper times scalar C++ per ray inside a BVH; here every method is a vmapped JAX
kernel on a batch, where a while loop runs until its slowest lane ends, so the ratios
measure batched JAX code on this machine, not the paper's setting.

Quick mode times float64 only, on the chunk shape every other script has already compiled
(`_style.timed`, 2048 pairs: no compile of its own); the full mode times float32 and
float64 with `pj.compare` on 32768 pairs, with the accuracy against exact.

The peer, when the optional `bench` extra is installed (docs/embree.md; `--no-embree` skips
it): Embree 4 round Bezier curves against phantom on the same float32 rays at one bent,
tapered curve (`experiments/_embree.py`, 2 threads; quick: the 2048-ray chunk shape), a
table in the markdown and a bar in the throughput panel.

Run: `python experiments/speed_table.py [--quick] [--no-embree]` -> figures/speed_table.png,
figures/speed_table.md.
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

PAPER = {"phantom / cpa": 1.25, "cylinders / phantom": 1.05, "cpa / linearized": 5.0}
# the methods the paper's ratios compare
METHODS = tuple(sorted({m.strip() for k in PAPER for m in k.split("/")}))


def ratios(pps):
    return {
        "phantom / cpa": pps["phantom"] / pps["cpa"],
        "cylinders / phantom": pps["cylinders"] / pps["phantom"],
        "cpa / linearized": pps["cpa"] / pps["linearized"],
    }


def main(quick: bool = False, embree: bool | None = None) -> dict:
    style.apply()
    n = style.CHUNK if quick else 32768
    repeats = 5 if quick else 7
    dtypes = (np.float64,) if quick else (np.float32, np.float64)
    numbers = {"pairs": n, "repeats": repeats, "paper": PAPER}
    md = []
    dev = jax.devices()[0]
    device = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
    for dt in dtypes:
        # float32 is timed with x64 off (JAX's default; x64 on was ~3x slower for float32
        # until the input guard's result codes became int32, commit 2468094)
        with jax.enable_x64(np.dtype(dt) == np.float64):
            rays, curves = pj.families.make_family("general", n, seed=13, dtype=dt)
            if quick:
                pps = {m: style.timed(rays, curves, m, repeats) for m in METHODS}
            else:
                cmp = pj.compare(rays, curves, ("exact",) + METHODS, reference="exact",
                                 repeats=repeats)
                pps = {r.method: r.pairs_per_s for r in cmp.rows}
        name = np.dtype(dt).name
        numbers[name] = dict(pairs_per_s=pps, ratios=ratios(pps), device=device)
        md.append(f"### {name}, {n} 'general' pairs, device {device}, median of {repeats}\n")
        md.append("| ratio | paper | ours |\n|---|---|---|\n")
        for k, v in ratios(pps).items():
            md.append(f"| {k} | {PAPER[k]:.2f}x | {v:.2f}x |\n")
        md.append("\n| method | pairs/s |\n|---|---|\n")
        for m, v in pps.items():
            md.append(f"| {m} | {v:.3g} |\n")
        md.append("\n")
        if not quick:
            md.append("Accuracy on the same pairs (reference exact):\n\n" + cmp.to_markdown() + "\n")
        print(f"  {name} on {device}: pairs/s {{{', '.join(f'{m}: {v:.3g}' for m, v in pps.items())}}}", flush=True)
        print(f"  {name} ratios: {{{', '.join(f'{k}: {v:.2f}' for k, v in ratios(pps).items())}}} (paper {PAPER})", flush=True)
    peer = embree_section(n, repeats, quick, embree)
    if peer is not None:
        numbers["embree"], lines = peer
        md.extend(lines)
    style.FIGURES.mkdir(parents=True, exist_ok=True)
    (style.FIGURES / "speed_table.md").write_text("".join(md))
    numbers["markdown"] = "".join(md)

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 3.8))
    ks = list(PAPER)
    x = np.arange(len(ks))
    w = 0.8 / (1 + len(dtypes))
    a1.bar(x - 0.4 + w / 2, [PAPER[k] for k in ks], w, color="0.6", label="paper (CPU, C++)")
    for j, dt in enumerate(dtypes):
        name = np.dtype(dt).name
        v = [numbers[name]["ratios"][k] for k in ks]
        a1.bar(x - 0.4 + w * (j + 1.5), v, w, label=f"ours, {name}", color=("tab:red", "tab:purple")[j])
        for i, y in enumerate(v):
            a1.text(x[i] - 0.4 + w * (j + 1.5), y, f"{y:.2f}", ha="center", va="bottom", fontsize=7)
    a1.axhline(1, color="k", lw=0.6)
    a1.set_xticks(x, ks)
    a1.set_ylabel("speed ratio")
    a1.set_title("speed ratios, ours vs the paper")
    a1.legend(fontsize=7)
    for j, dt in enumerate(dtypes):
        name = np.dtype(dt).name
        pps = numbers[name]["pairs_per_s"]
        ms = [m for m in pps if m in METHODS or m == "exact"]
        a2.bar(np.arange(len(ms)) + 0.4 * j - 0.2 * (len(dtypes) - 1), [pps[m] for m in ms], 0.4,
               color=[style.color(m) for m in ms], alpha=1.0 if j == 0 else 0.5, label=name)
        a2.set_xticks(np.arange(len(ms)), ms)
    if "embree" in numbers:
        embree_bar(a2, numbers["embree"], len(ms))
    a2.set_yscale("log")
    a2.set_ylabel("pair tests / s")
    a2.set_title(f"throughput, {n} pairs, {numbers[np.dtype(dtypes[0]).name]['device']}")
    a2.legend(fontsize=7)
    fig.tight_layout()
    style.save(fig, "speed_table")
    return numbers


# ---- the Embree peer (docs/embree.md), kept apart from the ratio table above -------------

def embree_section(n, repeats, quick, wanted):
    """Embree 4 vs phantom on `n` float32 rays at one bent, tapered curve, when the peer runs
    here (None otherwise). **Returns:** `(numbers, markdown lines)`."""
    if wanted is False:
        return None
    import _embree

    if not _embree.available():
        print(f"  (Embree peer skipped: {_embree.why_unavailable()})", flush=True)
        return None
    r = _embree.bench_single_curve(n, repeats, threads=2, methods=("phantom",))
    _embree.print_single_curve(r)
    load = f"load {r['load'][0][0]:.2f} -> {r['load'][1][0]:.2f}"
    lines = [f"### Embree 4 peer: {n} float32 rays at one bent, tapered curve, "
             f"{r['threads']} threads, median of {repeats}, {load}\n\n",
             "| intersector | rays/s | / Embree |\n|---|---|---|\n"]
    for packet, v in r["embree"].items():
        lines.append(f"| Embree rtcIntersect{packet} | {v:.3g} | {v / r['embree_best']:.2f} |\n")
    for m, v in r["jax"].items():
        lines.append(f"| {m} | {v:.3g} | {r['ratio'][m]:.2f} |\n")
    lines.append("\n")
    return dict(rays=n, rays_per_s=r["embree_best"], packet=r["embree_best_packet"],
                phantom_rays_per_s=r["jax"]["phantom"], ratio=r["ratio"]["phantom"],
                load=r["load"]), lines


def embree_bar(ax, e, x):
    """Embree's rays/s (one curve) as one more bar in the throughput panel."""
    ax.bar([x], [e["rays_per_s"]], 0.4, color="0.3", label="Embree 4 (1 curve, f32)")
    ticks = list(ax.get_xticks()) + [x]
    labels = [t.get_text() for t in ax.get_xticklabels()] + ["embree"]
    ax.set_xticks(ticks, labels)
    ax.legend(fontsize=7)


if __name__ == "__main__":
    main(quick="--quick" in sys.argv, embree=False if "--no-embree" in sys.argv else None)

"""Failure cases of the phantom method and of CPA, and how often each happens on random curves.

What it shows (the paper's "impossible curves" and the talk's CPA slide), each as an example
and as a rate measured against the exact swept-circle method:
(a) the hidden root (the talk's picture): a loop that wraps around too much, with a ray
    through c(1/2). dt(t) is phantom (det <= 0) near t = 0 and t = 1, so both starts of
    Phantom() step out of [0, 1] and the real root at t ~ 0.5 is never reached; pre-split
    pieces (Phantom(splits=2), splits=8, the paper's) and Phantom(certified=True) find it,
    as exact does. The case comes from a seeded search over wrapped loops
    (`find_hidden_root`: exact hit at t in [0.4, 0.6], Phantom() misses, splits=8 hits,
    phantom steps at both ends). Rate: exact hits missed by Phantom(splits=1, 8; full run
    also splits=2 and certified) on "general" and "bent".
(b) very different end radii: disagreement with exact vs the ratio r0 / r1 (1 to 100).
(c) the CPA failure: a curve whose closest approach to the ray is at t ~ 0.2 with distance
    ~ 1.4 r while the ray enters the swept volume near t ~ 0.92 (found by a seeded search
    over curves thickening towards t = 1): CPA misses, exact and phantom hit.
(d) grazing rays ("near_miss" family): disagreement with exact per method vs the ray's
    closest distance to the centre line in radii.
(e) float32 far from the origin: ray origins moved back 1 to 1e4 curve lengths along the
    ray; float32 phantom (and, full run, CPA) against float64 exact.

Quick mode uses fewer sizes and variants (each variant is one more compile).

Run: `python experiments/failure_cases.py [--quick]` -> figures/failure_cases.png.
"""

from __future__ import annotations

import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _style as style  # noqa: E402
import dt_curves  # noqa: E402

import phantom_jax as pj  # noqa: E402
from phantom_jax import families as fam  # noqa: E402
from phantom_jax import _bezier as bz  # noqa: E402


def _ray_frame_np(o, d, p):
    """Control points in a ray-centric frame (numpy; any frame with the ray along +z)."""
    dn = d / np.linalg.norm(d, axis=-1, keepdims=True)
    a = np.where(np.abs(dn[..., :1]) < 0.9, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
    e1 = np.cross(dn, a)
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    e2 = np.cross(dn, e1)
    rel = p - o[..., None, :]
    return np.stack([np.sum(rel * e1[..., None, :], -1), np.sum(rel * e2[..., None, :], -1), np.sum(rel * dn[..., None, :], -1)], -1)


def distance_ratio(rays, curves, m=513, absolute=False):
    """Distance of the ray line to c(t) in units of r(t), on a grid: (value, t) at the
    minimum of the ratio, or (`absolute=True`) at the closest approach, CPA's choice."""
    q = _ray_frame_np(np.asarray(rays.origins, float), np.asarray(rays.directions, float), np.asarray(curves.points, float))
    t = np.linspace(0, 1, m)
    c = bz.curve_at(q[:, None], t)  # (n, m, 3)
    r = bz.radius_at(np.asarray(curves.radii, float)[:, None], t)  # (n, m)
    dist = np.hypot(c[..., 0], c[..., 1])
    ratio = dist / r
    i = np.argmin(dist if absolute else ratio, axis=1)
    return ratio[np.arange(len(i)), i], t[i], ratio, t


def _disagree(h, ref):
    return float(np.mean(h.hit != ref.hit))


def wrapped_candidates(rng, n):
    """Seeded loops that wrap around too much (ends close together, the middle far out, in
    the x-y plane) and rays coming down (-z, tilted up to ~25 degrees) onto c(1/2), offset
    sideways by up to 0.6 r."""
    p = np.zeros((n, 4, 3))
    p[:, 1] = np.stack([1 + rng.uniform(-0.4, 0.4, n), 2 + rng.uniform(-0.8, 0.8, n), rng.uniform(-0.3, 0.3, n)], 1)
    p[:, 2] = np.stack([1 + rng.uniform(-0.4, 0.4, n), -2 + rng.uniform(-0.8, 0.8, n), rng.uniform(-0.3, 0.3, n)], 1)
    p[:, 3] = np.stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-0.2, 0.6, n), rng.uniform(-0.2, 0.2, n)], 1)
    r0 = rng.uniform(0.02, 0.2, n)
    radii = r0[:, None] * (1 + rng.uniform(-0.3, 0.3, (n, 4)))
    mid = (p[:, 0] + 3 * p[:, 1] + 3 * p[:, 2] + p[:, 3]) / 8
    d = np.concatenate([rng.uniform(-0.45, 0.45, (n, 2)), -np.ones((n, 1))], 1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    side = fam._perp(d, rng) * (rng.uniform(0, 0.6, n) * radii.mean(1))[:, None]
    o = mid + side - 5 * d
    return pj.Rays(o, d), pj.Curves(p, radii)


def find_hidden_root(quick):
    """Seeded search for the talk's hidden-root picture: exact hits at t in [0.4, 0.6],
    Phantom() misses, Phantom(splits=8) hits, and dt(0), dt(1) are both phantom steps
    (det <= 0). Returns the pair closest to t = 0.5 and the search's counts."""
    rng = np.random.default_rng(14)
    n = style.CHUNK
    tried = 0
    found = []
    for _ in range(2 if quick else 4):
        rays, curves = wrapped_candidates(rng, n)
        ex = style.run(rays, curves, "exact")
        h1 = style.run(rays, curves, "phantom")
        h8 = style.run(rays, curves, pj.Phantom(splits=8))
        tried += n
        cand = np.nonzero(ex.hit & (ex.t > 0.4) & (ex.t < 0.6) & ~h1.hit & h8.hit)[0]
        for i in cand[np.argsort(np.abs(ex.t[cand] - 0.5))][:20]:
            o, d = np.asarray(rays.origins[i]), np.asarray(rays.directions[i])
            p, r = np.asarray(curves.points[i]), np.asarray(curves.radii[i])
            q, rr, _, tiny = dt_curves.ray_space(o, d, p, r)
            e0, e1 = (dt_curves._step(q, rr, jnp.asarray(t, q.dtype), tiny) for t in (0.0, 1.0))
            if not bool(e0.real) and not bool(e1.real):
                found.append((abs(float(ex.t[i]) - 0.5), (o, d, p, r)))
        if found:
            break
    stats = dict(candidates=tried, cases=len(found))
    return (min(found, key=lambda x: x[0])[1] if found else None), stats


def hidden_root(ax, ax_rate, quick, numbers):
    n = 4096 if quick else 32768
    variants = {"splits=1": pj.Phantom(), "splits=8": pj.Phantom(splits=8)}
    if not quick:  # each is one more compile; certified alone costs ~35 s of CPU
        variants = {"splits=1": pj.Phantom(), "splits=2": pj.Phantom(splits=2),
                    "splits=8": pj.Phantom(splits=8), "certified": pj.Phantom(certified=True)}
    rates = {}
    for family in ("general", "bent"):
        rays, curves = pj.families.make_family(family, n, seed=6)
        ex = style.run(rays, curves, "exact")
        rates[family] = {}
        for k, m in variants.items():
            rates[family][k] = float(np.mean(~style.run(rays, curves, m).hit[ex.hit]))
        print(f"  hidden root, {family}: exact hits missed {rates[family]}", flush=True)
    numbers["hidden_root_missed_exact_hits"] = rates

    example, search = find_hidden_root(quick)
    numbers["hidden_root_search"] = search
    print(f"  hidden-root search: {search}", flush=True)
    if example is not None:
        o, d, p, r = example
        q, rr, _, tiny = dt_curves.ray_space(o, d, p, r)
        t, dt, real, roots = dt_curves.dense_dt(q, rr, tiny)
        tr = dt_curves.trace(o, d, p, r)
        ex = style.run_one(o, d, p, r, "exact")
        res = {"pj.Phantom()": style.run_one(o, d, p, r, "phantom")}
        checks = [("pj.Phantom(splits=8)", pj.Phantom(splits=8))]
        if not quick:
            checks = [("pj.Phantom(splits=2)", pj.Phantom(splits=2))] + checks
            checks.append(("pj.Phantom(certified=True)", pj.Phantom(certified=True)))
        for lab, m in checks:
            res[lab] = style.run_one(o, d, p, r, m)
        ax.fill_between(t, 0, 1, where=~real, color=style.PHANTOM_SHADE, alpha=0.5, lw=0,
                        transform=ax.get_xaxis_transform(), label="phantom (det <= 0)")
        ax.plot(t, np.where(np.abs(dt) < 5, dt, np.nan), "k", label="dt(t)")
        ax.axhline(0, color="k", lw=0.6)
        t_ex = float(ex.t)
        ax.axvline(t_ex, color=style.color("exact"), ls="--", lw=0.9)
        ax.plot(roots, np.zeros_like(roots), "o", ms=8, mfc="none", mec="tab:green", mew=1.6,
                label="real root (dt = 0, det > 0)")
        for ph_, mk in ((0, "-"), (1, ":")):
            pts = [(s_[0], s_[1]) for s_ in tr["pieces"][0]["steps"] if s_[4] == ph_]
            if pts:
                xs, ys = zip(*pts)
                ax.plot(xs, np.clip(ys, -1.4, 1.4), mk + "o", color=style.color("phantom"), ms=3.5, lw=0.8)
        ax.plot([], [], "o-", color=style.color("phantom"), ms=3.5,
                label=f"Phantom() iterates, both starts ({tr['iterations']} evals)")
        ylim = float(np.clip(1.3 * np.nanmax(np.abs(np.where(np.abs(dt) < 5, dt, np.nan))), 0.2, 1.5))
        for ph_, txt in ((0, "1st start"), (1, "2nd start")):
            st = [s_ for s_ in tr["pieces"][0]["steps"] if s_[4] == ph_]
            if st:
                end = st[-1]
                why = ("converges on a phantom\nzero (det <= 0), gives up" if abs(end[1]) < 5e-5 and not end[2]
                       else "steps out of [0, 1]" if not 0 <= end[0] + end[1] <= 1 else "stops")
                ax.annotate(f"{txt} (t = {st[0][0]:.0f}):\n{why}",
                            (end[0], float(np.clip(end[1], -ylim, ylim))), fontsize=6, ha="center",
                            xytext=(-10, -45) if ph_ == 0 else (0, 22), textcoords="offset points",
                            arrowprops=dict(arrowstyle="->", lw=0.6, color=style.color("phantom")))
        for k in range(1, 8):
            ax.axvline(k / 8, color="tab:blue", lw=0.5, alpha=0.4)
        lines = [f"exact: hit, t = {t_ex:.3f}"]
        for lab, h in res.items():
            lines.append(f"{lab}: " + (f"hit, t = {float(h.t):.3f}" if bool(h.hit) else "MISS"))
        if quick:
            lines.append("(splits=2, certified: full run only)")
        ax.text(0.5, 0.97, "\n".join(lines), transform=ax.transAxes, ha="center", va="top", fontsize=6.5,
                bbox=dict(boxstyle="round", fc="white", ec="0.7", alpha=0.9))
        ax.set_ylim(-ylim, ylim)
        ax.set_xlim(0, 1)
        ax.set_title("(a) hidden root: a loop that wraps around too much;\n"
                     "phantom ends hide the root at t ~ 0.5 (blue: the 8 pieces)", fontsize=8.5)
        ax.set_xlabel("t")
        ax.set_ylabel("dt(t)")
        ax.legend(fontsize=6, loc="lower left")
        # inset: the loop seen along the ray (ray-centric x-y), the ray a dot at the origin
        ins = ax.inset_axes([0.77, 0.66, 0.22, 0.3])
        c = bz.curve_at(np.asarray(q), np.linspace(0, 1, 200))
        ins.plot(c[:, 0], c[:, 1], color="0.4", lw=0.8)
        ins.plot(*c[0, :2], "o", color="0.4", ms=2)
        ins.annotate("t=0", c[0, :2], fontsize=5)
        ins.annotate("t=1", c[-1, :2], fontsize=5)
        ins.plot([0], [0], "*", color=style.color("exact"), ms=6)
        ins.set_aspect("equal")
        ins.set_xticks([])
        ins.set_yticks([])
        ins.set_title("along the ray", fontsize=5.5, pad=1)
        numbers["hidden_root_example"] = dict(
            exact_t=t_ex, real_roots=[float(x) for x in roots],
            phantom_end_dt=[float(dt[0]), float(dt[-1])], phantom_ends=[bool(~real[0]), bool(~real[-1])],
            tracer_iterations=int(tr["iterations"]), tracer_matches=bool(dt_curves._matches(
                tr, jax.tree_util.tree_map(lambda x: np.asarray(x)[None], res["pj.Phantom()"]), 0)),
            results={lab: dict(hit=bool(h.hit), t=float(h.t)) for lab, h in res.items()},
            points=np.asarray(p).tolist(), radii=np.asarray(r).tolist(), origin=np.asarray(o).tolist(),
            direction=np.asarray(d).tolist())
        print(f"  hidden-root example: exact t={t_ex:.3f}, "
              + ", ".join(f"{k}: {v}" for k, v in numbers["hidden_root_example"]["results"].items()), flush=True)
    else:
        ax.text(0.5, 0.5, "no hidden-root case found by the search", transform=ax.transAxes, ha="center")
    x = np.arange(len(variants))
    for j, (family, rr) in enumerate(rates.items()):
        ax_rate.bar(x[: len(rr)] + 0.4 * j - 0.2, [100 * v for v in rr.values()], 0.4, label=family)
        for k, v in enumerate(rr.values()):
            ax_rate.text(x[k] + 0.4 * j - 0.2, 100 * v, f"{100 * v:.2f}", ha="center", va="bottom", fontsize=6)
    ax_rate.set_xticks(x[: len(rates["general"])], list(rates["general"]))
    ax_rate.set_ylabel("% of exact hits missed")
    ax_rate.set_title(f"(a) phantom misses vs pre-splitting ({n} pairs)")
    ax_rate.legend(fontsize=7)


def end_radii(ax, quick, numbers):
    n = 2048 if quick else 16384
    ratios = [1, 10, 100] if quick else [1, 3, 10, 30, 100]
    out = {m: [] for m in ("phantom", "cpa")}
    fm = []
    for k, ratio in enumerate(ratios):
        rng = np.random.default_rng([7, k])
        p, _ = fam.random_curves(rng, n)
        r0 = rng.uniform(0.05, 0.1, n)
        r1 = r0 / ratio
        radii = np.stack([r0, (2 * r0 + r1) / 3, (r0 + 2 * r1) / 3, r1], 1)
        flip = rng.uniform(size=n) < 0.5
        radii[flip] = radii[flip, ::-1]
        o, d, _ = fam.aimed_rays(rng, p, radii)
        rays, curves = pj.Rays(o, d), pj.Curves(p, radii)
        ex = style.run(rays, curves, "exact")
        for m in out:
            out[m].append(_disagree(style.run(rays, curves, m), ex))
        fm.append(float(np.mean(~style.run(rays, curves, "phantom").hit[ex.hit])))
    for m, v in out.items():
        ax.plot(ratios, 100 * np.asarray(v), "o-", color=style.color(m), label=f"{m}: disagreement")
    ax.plot(ratios, 100 * np.asarray(fm), "s--", color=style.color("phantom"), label="phantom: exact hits missed")
    ax.set_xscale("log")
    ax.set_xlabel("end radius ratio r_max / r_min")
    ax.set_ylabel("% of pairs")
    ax.set_title(f"(b) very different end radii ({n} pairs each)")
    ax.legend(fontsize=6)
    numbers["end_radii"] = dict(ratios=ratios, disagreement=out, phantom_missed_exact_hits=fm)
    print(f"  end radii {ratios}: phantom disagreement {[round(100 * x, 2) for x in out['phantom']]} %", flush=True)


def cpa_failure(ax, quick, numbers):
    """Seeded search for the talk's picture: CPA root near t = 0.2 at ~1.4 r, entry near 0.92."""
    n = 4096
    rng = np.random.default_rng(8)
    t = np.linspace(0, 1, 4)[:, None]
    # curves near the z axis (the ray), thickening towards t = 1
    base = rng.uniform(-0.15, 0.15, size=(n, 4, 3))
    base[..., 2] = 2.0 + rng.uniform(-0.6, 0.6, size=(n, 4))
    r0 = rng.uniform(0.01, 0.03, size=(n, 1))
    r1 = rng.uniform(0.08, 0.2, size=(n, 1))
    radii = r0 + (r1 - r0) * t.T
    rays = pj.Rays(np.zeros((n, 3)), np.broadcast_to([0.0, 0.0, 1.0], (n, 3)))
    curves = pj.Curves(base, radii)
    ex = style.run(rays, curves, "exact")
    cpa = style.run(rays, curves, "cpa")
    phm = style.run(rays, curves, "phantom")
    dmin, tmin, ratio, tg = distance_ratio(rays, curves, absolute=True)
    ok = ex.hit & ~cpa.hit & (dmin > 1)
    score = np.abs(tmin - 0.2) + 0.5 * np.abs(dmin - 1.4) + np.abs(ex.t - 0.92)
    score = np.where(ok, score, np.inf)
    i = int(np.argmin(score))
    ax.plot(tg, ratio[i], "k", label="|c(t) - ray| / r(t)")
    ax.axhline(1, color="k", lw=0.6)
    ax.plot(tmin[i], dmin[i], "o", color=style.color("cpa"), label=f"closest approach: t = {tmin[i]:.2f}, {dmin[i]:.2f} r -> CPA misses")
    ax.axvline(ex.t[i], color=style.color("exact"), ls="--", label=f"exact hit (ray enters) t = {ex.t[i]:.2f}")
    if phm.hit[i]:
        ax.axvline(phm.t[i], color=style.color("phantom"), ls=":", label=f"phantom hit t = {phm.t[i]:.2f}")
    ax.set_ylim(0, max(4, 1.2 * dmin[i]))
    ax.set_xlabel("t")
    ax.set_title("(c) CPA failure of the talk (seeded search)")
    ax.legend(fontsize=6)
    numbers["cpa_failure_example"] = dict(cpa_t=float(tmin[i]), cpa_distance_over_r=float(dmin[i]),
                                          exact_t=float(ex.t[i]), cpa_hit=bool(cpa.hit[i]), phantom_hit=bool(phm.hit[i]),
                                          phantom_t=float(phm.t[i]), paper=dict(cpa_t=0.2, distance_over_r=1.4, entry_t=0.92))
    # rate on random curves
    rg, cg = pj.families.make_family("general", 4096 if quick else 32768, seed=9)
    exg = style.run(rg, cg, "exact")
    cg_ = style.run(rg, cg, "cpa")
    numbers["cpa_rates_general"] = dict(false_miss=float(np.mean(exg.hit & ~cg_.hit)), false_hit=float(np.mean(~exg.hit & cg_.hit)))
    print(f"  CPA failure: t*={tmin[i]:.3f} at {dmin[i]:.2f} r, exact t={ex.t[i]:.3f}; rates {numbers['cpa_rates_general']}", flush=True)


def grazing(ax, quick, numbers):
    n = 4096 if quick else 32768
    rays, curves = pj.families.make_family("near_miss", n, seed=10)
    ex = style.run(rays, curves, "exact")
    dmin, _, _, _ = distance_ratio(rays, curves)
    edges = np.linspace(0.85, 1.15, 13)
    mid = 0.5 * (edges[1:] + edges[:-1])
    b = np.digitize(dmin, edges) - 1
    out = {}
    for m in (m for m in pj.available_methods() if m != "exact"):
        h = style.run(rays, curves, m)
        bad = h.hit != ex.hit
        rate = [float(np.mean(bad[b == k])) if np.any(b == k) else np.nan for k in range(len(mid))]
        ax.plot(mid, 100 * np.asarray(rate), "o-", ms=3, color=style.color(m), label=f"{m} ({100 * bad.mean():.2f}% overall)")
        out[m] = float(bad.mean())
    ax.set_xlabel("closest distance of the ray to c(t), in radii")
    ax.set_ylabel("% disagreeing with exact")
    ax.set_title(f"(d) grazing rays ('near_miss', {n} pairs)")
    ax.legend(fontsize=6)
    numbers["grazing_disagreement"] = out
    print(f"  grazing: {out}", flush=True)


def far_float32(ax, quick, numbers):
    n = 2048 if quick else 16384
    dists = [1, 100, 10000] if quick else [1, 10, 100, 1000, 10000]
    rays, curves = pj.families.make_family("general", n, seed=11)
    o, d = np.asarray(rays.origins), np.asarray(rays.directions)
    dn = d / np.linalg.norm(d, axis=-1, keepdims=True)
    f32 = ("phantom",) if quick else ("phantom", "cpa")  # cpa float32: one more compile
    out = {**{f"{m} float32": [] for m in f32}, "phantom float64": []}
    err = []
    for D in dists:
        r64 = pj.Rays(o - D * dn, d)
        ex = style.run(r64, curves, "exact")
        r32 = pj.Rays((o - D * dn).astype(np.float32), d.astype(np.float32))
        c32 = pj.Curves(np.asarray(curves.points, np.float32), np.asarray(curves.radii, np.float32))
        for m in f32:
            h = style.run(r32, c32, m)
            out[f"{m} float32"].append(_disagree(h, ex))
            if m == "phantom":
                both = h.hit & ex.hit
                rr = bz.radius_at(np.asarray(curves.radii, float), ex.t)
                e = np.abs(h.s[both].astype(float) - ex.s[both]) * np.linalg.norm(d, axis=-1)[both] / rr[both]
                err.append(float(np.percentile(e, 99)) if e.size else np.nan)
        out["phantom float64"].append(_disagree(style.run(r64, curves, "phantom"), ex))
    for k, v in out.items():
        m = k.split()[0]
        ax.plot(dists, 100 * np.asarray(v), "o-" if "32" in k else "s:", color=style.color(m), label=f"{k}: disagreement")
    ax.set_xscale("log")
    ax.set_xlabel("ray origin distance (curve lengths)")
    ax.set_ylabel("% disagreeing with float64 exact")
    ax2 = ax.twinx()
    ax2.plot(dists, err, "^--", color="tab:purple", label="phantom float32 |ds|/r p99")
    ax2.set_yscale("log")
    ax2.set_ylabel("|ds| / r p99", color="tab:purple")
    ax2.grid(False)
    ax.legend(fontsize=6, loc="upper left")
    ax2.legend(fontsize=6, loc="center left")
    ax.set_title(f"(e) float32 far from the origin ({n} pairs)")
    numbers["far_float32"] = dict(distances=dists, disagreement=out, phantom32_ds_over_r_p99=err)
    print(f"  far float32: {out}, |ds|/r p99 {err}", flush=True)


def main(quick: bool = False) -> dict:
    style.apply()
    numbers = {}
    fig, axes = plt.subplots(2, 3, figsize=(14, 8))
    hidden_root(axes[0, 0], axes[0, 1], quick, numbers)
    end_radii(axes[0, 2], quick, numbers)
    cpa_failure(axes[1, 0], quick, numbers)
    grazing(axes[1, 1], quick, numbers)
    far_float32(axes[1, 2], quick, numbers)
    fig.suptitle("Failure cases, each as an example and as a rate against the exact method (float64 unless named)")
    fig.tight_layout()
    style.save(fig, "failure_cases")
    return numbers


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)

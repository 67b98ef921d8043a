"""dt(t) for the talk's configurations, with the phantom iterates drawn on the curve.

What it shows (the talk's "this is dt(t) function" slides): for one ray and one curve, the
signed distance dt(t) from the base plane of the tangential cone at t to the ray-cone hit,
evaluated densely with `phantom_jax._phantom.cone_eval` in the ray-centric frame. Regions
where the ray misses the cone (det <= 0, phantom values) are shaded; the zero crossings of
dt(t) with det > 0 (real roots) are marked, with the hit of the exact swept-circle method;
the iterates of the phantom method are drawn on the curve. Four configurations: ray nearly
parallel to the curve, ray perpendicular, a reduced interval (one of the pre-split pieces),
and a case that needs bisections (the slowest converging hit of a seeded "bent" batch).

The iterates come from `trace`, which reads them from the kernel itself (`Phantom.iterates`,
the same start and step functions `pj.intersect` runs: nearer endpoint first, t +=
clamp(dt), regula falsi once dt changes sign, bisection every 4th bracketed step, restart
from the other end); the script checks that its answer (hit, t, s, number of
cone evaluations) equals `pj.intersect`'s on these cases and on a seeded batch.

Run: `python experiments/dt_curves.py [--quick]` -> figures/dt_curves.png.
"""

from __future__ import annotations

import functools
import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _style as style  # noqa: E402

import phantom_jax as pj  # noqa: E402
from phantom_jax import _bezier as bz  # noqa: E402
from phantom_jax import _geometry as geo  # noqa: E402
from phantom_jax import _phantom as ph  # noqa: E402

_step = jax.jit(ph.cone_eval)
_steps = jax.jit(jax.vmap(ph.cone_eval, in_axes=(None, None, 0, None)))


def ray_space(o, d, points, radii):
    """Control points in the ray-centric frame, |d|, and the kernel's `tiny`."""
    o, d, points, radii = (jnp.asarray(x) for x in (o, d, points, radii))
    frame, dlen = geo.ray_frame(o, d)
    q = geo.to_ray_frame(frame, o, points)
    scale = jnp.max(jnp.abs(q)) + jnp.max(radii)
    tiny = jnp.square(jnp.finfo(q.dtype).eps * scale) + jnp.finfo(q.dtype).tiny
    return q, radii, float(dlen), tiny


def dense_dt(q, rr, tiny, n=1501):
    """dt(t), real(t) on a uniform grid, and the zero crossings of dt with det > 0."""
    t = jnp.linspace(0.0, 1.0, n, dtype=q.dtype)
    h = _steps(q, rr, t, tiny)
    t, dt, real = np.asarray(t), np.asarray(h.dt), np.asarray(h.real)
    sc = (dt[:-1] * dt[1:] < 0) & real[:-1] & real[1:]
    sc &= np.abs(dt[:-1]) + np.abs(dt[1:]) < 20.0 / n  # a crossing, not a pole
    i = np.nonzero(sc)[0]
    roots = t[i] - dt[i] * (t[i + 1] - t[i]) / (dt[i + 1] - dt[i])
    return t, dt, real, roots


_KINDS = {0: "start", 1: "step", 2: "regula falsi", 3: "bisection"}


@functools.lru_cache(maxsize=None)
def _iterates_fn(m: pj.Phantom):
    steps = 2 * m.max_iterations + 2  # enough rows for both starts to end
    return jax.jit(lambda o, d, tmin, tmax, p, r, piece: m.iterates(o, d, tmin, tmax, p, r, steps=steps, piece=piece))


@functools.lru_cache(maxsize=None)
def _culled_fn(m: pj.Phantom):
    return jax.jit(lambda *a: m.pair_pieces(*a)[1])


def trace_piece(o, d, tmin, tmax, points, radii, m: pj.Phantom, piece: int):
    """The phantom iteration on one piece of one pair, step by step, as the library runs it
    (`Phantom.iterates`, the kernel's own start and step functions).

    **Returns:** a dict with `found`, `t_hit`, `depth_hit` (ray-frame depth), `evals`, `phase`
    (the start that found the hit) and `steps`, a list of `(t, dt, real, kind, phase)` for
    every cone evaluated, `kind` one of "start", "step", "regula falsi", "bisection".
    """
    r = jax.device_get(_iterates_fn(m)(o, d, tmin, tmax, points, radii, piece))
    out = dict(found=False, t_hit=np.nan, depth_hit=np.inf, evals=int(r["evaluations"]), phase=-1, steps=[])
    if bool(r["skipped"]):
        return out
    prev_phase = 0
    for i in range(len(r["t"])):
        kind = int(r["kind"][i])
        if kind >= 0:
            phase = 1 if (kind == 0 and i > 0) else prev_phase
            out["steps"].append((float(r["t"][i]), float(r["dt"][i]), bool(r["det"][i] > 0), _KINDS[kind], phase))
            if bool(r["found"][i]) and out["phase"] < 0:
                out["phase"] = phase
        prev_phase = min(int(r["phase"][i]), 1) if int(r["phase"][i]) < 2 else prev_phase
    if bool(r["found"][-1]):
        out.update(found=True, t_hit=float(r["t_hit"]), depth_hit=float(r["depth_hit"]))
    return out


def trace(o, d, points, radii, m: pj.Phantom = pj.Phantom(), tmin=0.0, tmax=np.inf):
    """The traced phantom answer for one pair: hit, t, s (world units of |d|), iterations,
    and the trace of the piece that gave the answer (or of every piece on a miss)."""
    o, d, points, radii = (jnp.asarray(x) for x in (o, d, points, radii))
    tmin, tmax = jnp.asarray(tmin, o.dtype), jnp.asarray(tmax, o.dtype)
    dlen = float(jnp.sqrt(jnp.sum(d * d)))
    culled = bool(_culled_fn(m)(o, d, tmin, tmax, points, radii))
    n = m.splits
    pieces = [trace_piece(o, d, tmin, tmax, points, radii, m, i) for i in range(n)]
    s = [p["depth_hit"] if p["found"] else np.inf for p in pieces]
    best = int(np.argmin(s))
    found = pieces[best]["found"]
    return dict(
        hit=found,
        t=(best + pieces[best]["t_hit"]) / n if found else np.nan,
        s=s[best] / dlen,
        iterations=0 if culled else sum(p["evals"] for p in pieces),
        piece=best,
        pieces=pieces,
    )


def _matches(tr, h, i=None):
    g = (lambda x: np.asarray(x)[i]) if i is not None else np.asarray
    if bool(g(h.hit)) != tr["hit"] or int(g(h.iterations)) != tr["iterations"]:
        return False
    return (not tr["hit"]) or (abs(float(g(h.t)) - tr["t"]) < 1e-9 and abs(float(g(h.s)) - tr["s"]) < 1e-9)


# --- the configurations (ray-centric already: origin 0, direction +z) ------------------

O = np.zeros(3)
D = np.array([0.0, 0.0, 1.0])


def configurations(bent_rays, bent_curves, bent_hit):
    cases = {
        "ray nearly parallel to the curve": (
            np.array([[0.12, 0.004, 1.0], [0.05, 0.02, 1.35], [-0.03, -0.01, 1.7], [-0.12, 0.006, 2.0]]),
            np.full(4, 0.02), 1,
        ),
        "ray perpendicular to the curve": (
            np.array([[-0.5, 0.01, 2.0], [-0.17, 0.08, 2.15], [0.17, -0.05, 1.9], [0.5, 0.02, 2.0]]),
            np.full(4, 0.05), 1,
        ),
        "reduced interval: one of 8 pre-split pieces (the paper's 8)": (
            np.array([[-0.68, 0.02, 2.3], [-0.38, 0.5, 1.6], [0.22, -0.45, 2.4], [0.52, 0.03, 1.8]]),
            np.array([0.03, 0.04, 0.04, 0.03]), 8,
        ),
    }
    # a hit that needs bisections: the slowest phantom hits of the batch, first one traced
    # with a bisection step
    order = np.argsort(-np.where(bent_hit.hit, bent_hit.iterations, -1))
    for i in order[:40]:
        o, d = np.asarray(bent_rays.origins[i]), np.asarray(bent_rays.directions[i])
        p, r = np.asarray(bent_curves.points[i]), np.asarray(bent_curves.radii[i])
        tr = trace(o, d, p, r)
        kinds = [s[3] for s in tr["pieces"][tr["piece"]]["steps"]]
        if "bisection" in kinds:
            frame, _ = geo.ray_frame(jnp.asarray(o), jnp.asarray(d))
            q = np.asarray(geo.to_ray_frame(frame, jnp.asarray(o), jnp.asarray(p)))
            cases[f"needs bisections ('bent' pair {int(i)})"] = (q, r, 1)
            break
    return cases


def main(quick: bool = False) -> dict:
    style.apply()
    m = pj.Phantom()
    nb = 2048 if quick else 8192
    bent_rays, bent_curves = pj.families.make_family("bent", nb, seed=1)
    bent_hit = style.run(bent_rays, bent_curves, m)
    cases = configurations(bent_rays, bent_curves, bent_hit)

    fig, axes = plt.subplots(2, 2, figsize=(10, 7.2))
    numbers = {"cases": {}}
    all_match = True
    # all cases in one batch (one chunk per method: no compile beyond the shared ones)
    k = len(cases)
    rays = pj.Rays(np.tile(O, (k, 1)), np.tile(D, (k, 1)))
    curves = pj.Curves(np.stack([c[0] for c in cases.values()]), np.stack([c[1] for c in cases.values()]))
    libs = {n: style.run(rays, curves, pj.Phantom(splits=n)) for n in sorted({c[2] for c in cases.values()})}
    exs = style.run(rays, curves, "exact")
    for j, (ax, (title, (p, r, n))) in enumerate(zip(axes.ravel(), cases.items())):
        mm = pj.Phantom(splits=n)
        lib = jax.tree_util.tree_map(lambda x: x[j : j + 1], libs[n])
        ex = jax.tree_util.tree_map(lambda x: x[j : j + 1], exs)
        tr = trace(O, D, p, r, mm)
        ok = _matches(tr, lib, 0)
        all_match &= ok
        q, rr, _, tiny = ray_space(O, D, p, r)
        piece = tr["piece"] if tr["hit"] else 0
        if n > 1:
            q = bz.cubic_split_uniform(q, n)[piece]
            rr = bz.cubic_split_uniform(rr, n)[piece]
        t, dt, real, roots = dense_dt(q, rr, tiny)
        ax.fill_between(t, 0, 1, where=~real, color=style.PHANTOM_SHADE, alpha=0.5, lw=0,
                        transform=ax.get_xaxis_transform(), label="phantom (det <= 0)")
        ax.plot(t, np.where(np.abs(dt) < 5, dt, np.nan), color="k", lw=1.2, label="dt(t)")
        ax.axhline(0, color="k", lw=0.6)
        ax.plot(roots, np.zeros_like(roots), "o", ms=7, mfc="none", mec="tab:green", mew=1.5,
                label="real roots (dt = 0, det > 0)")
        if bool(ex.hit[0]):
            t_ex = float(ex.t[0]) * n - piece
            ax.axvline(t_ex, color=style.color("exact"), ls="--", lw=0.9, label=f"exact hit t = {t_ex:.4f}")
        steps = tr["pieces"][piece]["steps"]
        for ph_, mk in ((0, "-"), (1, ":")):
            pts = [(s[0], s[1]) for s in steps if s[4] == ph_]
            if pts:
                xs, ys = zip(*pts)
                ax.plot(xs, np.clip(ys, -1.4, 1.4), mk, color=style.color("phantom"), lw=0.7, alpha=0.7)
        colors = {"start": "k", "step": style.color("phantom"), "regula falsi": "tab:purple", "bisection": "tab:orange"}
        for kind, c in colors.items():
            pts = [(s[0], s[1]) for s in steps if s[3] == kind]
            if pts:
                xs, ys = zip(*pts)
                ax.scatter(xs, np.clip(ys, -1.4, 1.4), s=22, color=c, zorder=5, label=f"iterate: {kind}")
        for j, s in enumerate(steps[:12]):
            ax.annotate(str(j), (s[0], float(np.clip(s[1], -1.4, 1.4))), fontsize=6,
                        xytext=(3, 3), textcoords="offset points")
        ax.set_ylim(-1.5, 1.5)
        ax.set_xlim(0, 1)
        ax.set_xlabel("t" if n == 1 else f"t on piece {piece} of {n}")
        ax.set_ylabel("dt(t)")
        verdict = f"phantom: {'hit' if tr['hit'] else 'miss'} in {tr['iterations']} cone evals"
        ax.set_title(f"{title}\n{verdict}; tracer == pj.intersect: {ok}", fontsize=8.5)
        ax.legend(loc="best", fontsize=6)
        numbers["cases"][title] = dict(
            phantom_hit=bool(tr["hit"]), phantom_iterations=int(tr["iterations"]),
            phantom_t=float(tr["t"]), exact_hit=bool(ex.hit[0]), exact_t=float(ex.t[0]),
            real_roots=[float(x) for x in roots], tracer_matches=bool(ok),
            kinds={k: sum(s[3] == k for s in steps) for k in colors},
        )
        print(f"  {title}: {verdict}, exact t={float(ex.t[0]):.5f}, tracer matches={ok}", flush=True)
    fig.suptitle("dt(t) of the phantom intersector (Reshetov & Luebke 2018), ray-centric frame")
    fig.tight_layout()
    style.save(fig, "dt_curves")

    # the tracer against the library on a seeded batch
    nt = 64 if quick else 256
    rays, curves = pj.families.make_family("general", 2048, seed=2)
    lib = style.run(rays, curves, m)
    agree = sum(
        _matches(trace(np.asarray(rays.origins[i]), np.asarray(rays.directions[i]),
                       np.asarray(curves.points[i]), np.asarray(curves.radii[i]), m), lib, i)
        for i in range(nt)
    )
    numbers.update(tracer_pairs=nt, tracer_agree=int(agree), tracer_cases_match=bool(all_match))
    print(f"  tracer == pj.intersect on {agree}/{nt} 'general' pairs", flush=True)
    return numbers


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)

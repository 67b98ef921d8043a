"""The phantom iteration illustrated: tangential cones at t0, t1, t2 closing in on the hit.

What it shows (the talk's cone slides): in the ray-centric frame (the ray is the z axis,
drawn horizontally; the vertical axis is x, and both curves lie close to the x-z plane, so
the projection is faithful) the tube's outline, and for the first iterates t0, t1, t2 of the
phantom method the tangential cone (base centre c(t), axis c'(t), radius r(t), slant r'(t)),
its base plane, and the ray-cone hit s(t_k). The next parameter is t_{k+1} = t_k + dt(t_k),
dt being the distance of the ray-cone hit from the base plane in units of t. The iterates
come from the Python tracer of `dt_curves.py` (checked against `pj.intersect` there).

Run: `python experiments/iterations_illustrated.py [--quick]` -> figures/iterations_illustrated.png.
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

from phantom_jax import _bezier as bz  # noqa: E402

CASES = {
    "ray nearly parallel to the curve": (
        np.array([[0.12, 0.004, 1.0], [0.05, 0.02, 1.35], [-0.03, -0.01, 1.7], [-0.12, 0.006, 2.0]]),
        np.full(4, 0.02),
    ),
    "ray perpendicular to a bent curve": (
        np.array([[-0.5, 0.01, 2.0], [-0.2, 0.0, 2.6], [0.2, 0.01, 1.6], [0.5, 0.0, 2.1]]),
        np.array([0.05, 0.07, 0.06, 0.04]),
    ),
}


def _perp(v):
    n = np.array([-v[1], v[0]])
    return n / np.linalg.norm(n)


def draw(ax, p, r, title):
    q, rr, _, tiny = dt_curves.ray_space(dt_curves.O, dt_curves.D, p, r)
    tr = dt_curves.trace(dt_curves.O, dt_curves.D, p, r)
    steps = tr["pieces"][0]["steps"]
    # outline of the tube in the (z, x) plane
    t = np.linspace(0, 1, 400)
    q_np, rr_np = np.asarray(q, np.float64), np.asarray(rr, np.float64)
    c, cd, rad = bz.curve_at(q_np, t), bz.curve_at(q_np, t, derivative=True), bz.radius_at(rr_np, t)
    zx, dzx = c[:, [2, 0]], cd[:, [2, 0]]
    nrm = np.stack([_perp(v) for v in dzx])
    for sgn in (1, -1):
        e = zx + sgn * rad[:, None] * nrm
        ax.plot(e[:, 0], e[:, 1], color="0.5", lw=0.8)
    ax.plot(zx[:, 0], zx[:, 1], color="0.5", lw=0.6, ls=":", label="centre line c(t)")
    ax.annotate("t=0", zx[0], fontsize=7, color="0.4")
    ax.annotate("t=1", zx[-1], fontsize=7, color="0.4")
    ax.axhline(0, color="k", lw=1.0, label="ray (z axis)")
    colors = ["tab:blue", "tab:purple", "tab:red"]
    out = []
    for k, (tk, dtk, real, kind, phase) in enumerate(steps[:3]):
        col = colors[k]
        tj = jnp.asarray(tk)
        c0 = bz.curve_at(q_np, tk)[[2, 0]]
        a = bz.curve_at(q_np, tk, derivative=True)[[2, 0]]
        r0 = float(bz.radius_at(rr_np, tk))
        dr = float(bz.radius_at(rr_np, tk, derivative=True))
        h = dt_curves._step(q, rr, tj, tiny)
        u = np.linspace(-0.6, 0.6, 2)
        n = _perp(a)
        for sgn in (1, -1):
            g = c0[None] + u[:, None] * a[None] + sgn * (r0 + dr * u)[:, None] * n[None]
            ax.plot(g[:, 0], g[:, 1], color=col, lw=1.0, alpha=0.9,
                    label=f"cone at t{k} = {tk:.3f}" if sgn == 1 else None)
        base = c0[None] + np.array([-1, 1])[:, None] * r0 * 1.6 * n[None]
        ax.plot(base[:, 0], base[:, 1], color=col, lw=0.8, ls="--")
        ax.plot(*c0, "o", color=col, ms=4)
        s = float(h.depth)  # ray-frame depth of the cone hit
        ax.plot([s], [0], "x" if real else "+", color=col, ms=8, mew=2)
        ax.annotate(f"s(t{k})" + ("" if real else " phantom"), (s, 0), xytext=(2, -12 - 9 * k),
                    textcoords="offset points", fontsize=7, color=col)
        out.append(dict(t=float(tk), dt=float(dtk), s=s, real=bool(real)))
    if tr["hit"]:
        ax.plot([tr["s"]], [0], "*", color=style.color("exact"), ms=11, label=f"hit, t = {tr['t']:.4f}")
    ax.set_aspect("equal")
    ax.set_xlabel("z (distance along the ray)")
    ax.set_ylabel("x (ray-centric)")
    ax.set_title(f"{title}: {tr['iterations']} cone evaluations", fontsize=9)
    ax.legend(fontsize=6, loc="upper right")
    return dict(iterates=out, hit=bool(tr["hit"]), t_hit=float(tr["t"]), iterations=int(tr["iterations"]))


def main(quick: bool = False) -> dict:
    style.apply()
    fig, axes = plt.subplots(2, 1, figsize=(8, 7.5))
    numbers = {}
    for ax, (title, (p, r)) in zip(axes, CASES.items()):
        numbers[title] = draw(ax, p, r, title)
        print(f"  {title}: t_k = {[round(x['t'], 4) for x in numbers[title]['iterates']]}", flush=True)
    axes[0].set_xlim(0.6, 2.3)
    axes[1].set_xlim(1.3, 2.9)
    fig.suptitle("Tangential cones at the first phantom iterates (ray-centric frame, x-z projection)")
    fig.tight_layout()
    style.save(fig, "iterations_illustrated")
    return numbers


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)

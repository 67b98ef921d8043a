"""Inverse problem: recover a curve's control points and radii from a depth map.

What it shows (figure `figures/inverse_depth_map.png`): a grid of orthographic rays looks
down (-z) on a U-shaped tube; the hit distances of the pixels that hit are the data. From a
perturbed start, `optimistix.least_squares` with `LevenbergMarquardt` fits the 12 control
point coordinates and the 4 radius coefficients to the depth map, with the residual Jacobian
from the implicit gradients of `pj.intersect`. Panels: the target depth map, the start's
depth error, and the relative parameter error and residual norm per solver step.

Why flat end caps (`endcaps=True`) and a U shape: without caps, extending or trimming the
curve at an end (re-parametrising the same cubic on [-e, 1]) leaves the depth of every pixel
that still hits unchanged, so the ends are only determined to a pixel's width (a two-
dimensional null space of the Jacobian). Caps whose normals face the camera put the ends in
the data.

Residuals are taken over the pixels hit by both the target and the start (a fixed mask), so
the least-squares problem is smooth; the target is 1e-6 relative parameter error in float64.

Run: `python experiments/inverse_depth_map.py [--quick] [--method exact|phantom]`. Fixed seed.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _style as style  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402

import phantom_jax as pj  # noqa: E402

SEED = 2
POINTS = np.array([[-0.8, -0.1, 0.5], [-0.3, 0.35, -0.45], [0.3, -0.3, -0.4], [0.8, 0.1, 0.55]])
RADII = np.array([0.12, 0.09, 0.1, 0.13])


def camera(nx, ny):
    x = np.linspace(-1.05, 1.05, nx)
    y = np.linspace(-0.55, 0.55, ny)
    X, Y = np.meshgrid(x, y)
    o = np.stack([X.ravel(), Y.ravel(), np.full(X.size, 3.0)], axis=1)
    d = np.tile([0.0, 0.0, -1.0], (X.size, 1))
    return pj.Rays(jnp.asarray(o), jnp.asarray(d))


def rel_error(y, y_true):
    (p, r), (pt, rt) = y, y_true
    num = jnp.sqrt(jnp.sum((p - pt) ** 2) + jnp.sum((r - rt) ** 2))
    return num / jnp.sqrt(jnp.sum(pt**2) + jnp.sum(rt**2))


def main(quick: bool = False, method: str = "exact"):
    t_start = time.time()
    nx, ny = (40, 22) if quick else (96, 52)
    steps = 20 if quick else 40
    rays = camera(nx, ny)
    model = pj.Exact(endcaps=True) if method == "exact" else pj.Phantom(endcaps=True, tol=1e-12)

    def depth(y):
        p, r = y
        h = pj.intersect(rays, pj.Curves(p, r), model)
        return h.hit, jnp.where(h.hit, h.s, 0.0)

    depth_j = jax.jit(depth)
    y_true = (jnp.asarray(POINTS), jnp.asarray(RADII))
    rng = np.random.default_rng(SEED)
    y0 = (y_true[0] + 0.03 * rng.normal(size=(4, 3)), y_true[1] * (1 + 0.08 * rng.normal(size=4)))
    hit_t, s_t = depth_j(y_true)
    hit_0, s_0 = depth_j(y0)
    mask = hit_t & hit_0
    args = (s_t, mask)

    def residuals(y, args):
        s_target, mask = args
        hit, s = depth(y)
        return jnp.where(mask & hit, s - s_target, 0.0)

    solver = optx.LevenbergMarquardt(rtol=1e-14, atol=1e-14)

    # the per-step history: the same solver stepped by hand (init / step / terminate)
    f_struct = jax.ShapeDtypeStruct(s_t.shape, s_t.dtype)
    tags = frozenset()
    fn = lambda y, args: (residuals(y, args), None)  # the solver-level signature: (out, aux)
    state = solver.init(fn, y0, args, {}, f_struct, None, tags)
    step = eqx.filter_jit(lambda y, st: solver.step(fn, y, args, {}, st, tags)[:2])
    res_j = jax.jit(residuals)
    y = y0
    hist_err, hist_res = [float(rel_error(y0, y_true))], [float(jnp.linalg.norm(res_j(y0, args)))]
    for _ in range(steps):
        y, state = step(y, state)
        hist_err.append(float(rel_error(y, y_true)))
        hist_res.append(float(jnp.linalg.norm(res_j(y, args))))

    # the one-call API
    sol = optx.least_squares(residuals, solver, y0, args=args, max_steps=256, throw=False)
    err = float(rel_error(sol.value, y_true))
    n_steps = int(sol.stats["num_steps"])
    hit_f, s_f = depth_j(sol.value)

    style.apply()
    fig, axs = plt.subplots(1, 3, figsize=(11, 3.0), gridspec_kw={"width_ratios": [1.2, 1.2, 1]})
    img = lambda a: np.asarray(a).reshape(ny, nx)
    ext = (-1.05, 1.05, -0.55, 0.55)
    im = axs[0].imshow(np.where(img(hit_t), img(s_t), np.nan), origin="lower", extent=ext)
    fig.colorbar(im, ax=axs[0], shrink=0.8, label="depth s")
    axs[0].set_title(f"target depth map ({int(hit_t.sum())} hit pixels)")
    diff = np.where(img(mask), img(s_0) - img(s_t), np.nan)
    v = np.nanmax(np.abs(diff))
    im = axs[1].imshow(diff, origin="lower", extent=ext, cmap="RdBu_r", vmin=-v, vmax=v)
    fig.colorbar(im, ax=axs[1], shrink=0.8, label="s(start) - s(target)")
    axs[1].set_title("start: depth error on the fitted pixels")
    k = np.arange(len(hist_err))
    axs[2].semilogy(k, hist_err, "o-", ms=3, color=style.color(method), label="relative parameter error")
    axs[2].semilogy(k, np.maximum(hist_res, 1e-18), "s--", ms=3, color="0.5", label="|residual|")
    axs[2].axhline(1e-6, color="0.7", lw=0.8, ls=":")
    axs[2].set_xlabel("Levenberg-Marquardt step")
    axs[2].set_title(f"recovery ({method}, float64)")
    axs[2].legend()
    style.save(fig, "inverse_depth_map")

    print(f"method {method} (endcaps), float64, {nx}x{ny} rays, {int(mask.sum())} fitted pixels, 16 parameters")
    print(f"start relative parameter error {hist_err[0]:.3e}")
    for i in sorted({1, 2, 3, 5, 8, steps}):
        print(f"  step {i:2d}: relative parameter error {hist_err[i]:.3e}  |residual| {hist_res[i]:.3e}")
    print(f"optx.least_squares(LevenbergMarquardt): {n_steps} steps, result {sol.result == optx.RESULTS.successful}, "
          f"recovered relative parameter error {err:.3e}, hit pixels changed {int(jnp.sum(hit_f != hit_t))}")
    print(f"[{time.time() - t_start:.1f} s]")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (CI)")
    ap.add_argument("--method", default="exact", choices=("exact", "phantom"))
    a = ap.parse_args()
    main(a.quick, a.method)

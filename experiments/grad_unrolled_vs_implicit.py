"""Autodiff through the unrolled phantom iterations vs the implicit gradient vs finite
differences: why phantom_jax re-attaches the derivative at the root.

What it shows (figure `figures/grad_unrolled_vs_implicit.png`):

- left: the error of the gradient of the hit depth s with respect to all 22 inputs
  (control points, radii, ray origin, ray direction) against float64 central differences of
  the exact method, as a function of the number K of unrolled ray-cone steps, for autodiff
  through a fixed-trip phantom iteration (t <- t + clamp(dt(t)), from the endpoint nearer the
  ray, the paper's Sec. 4 step without the bracket), next to the implicit gradient of
  `pj.intersect(..., "phantom")` and of `"exact"` (horizontal lines, independent of K);
- right: the error of the unrolled depth s_K itself, so that one sees the gradient of the
  unrolled iteration converge only as fast as (and behind) the primal. The dotted line counts
  non-finite unrolled gradients (possible where an iterate lands on det = 0, sqrt'(0) = inf;
  none seen with --quick, 48 pairs).

The unrolled derivative of every iterate comes from one forward-mode pass (jacfwd of a scan
that emits s_k for k = 0..K-1), so the whole curve costs one compile.

Run: `python experiments/grad_unrolled_vs_implicit.py [--quick]`. Fixed seed.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _style as style  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402

import phantom_jax as pj  # noqa: E402
from phantom_jax import _geometry as geo  # noqa: E402
from phantom_jax._phantom import cone_eval  # noqa: E402

SEED = 4


def _flat(o, d, p, r):
    return jnp.concatenate([p.reshape(-1), r, o, d])


def _unflat(x):
    return x[16:19], x[19:22], x[:12].reshape(4, 3), x[12:16]


def unrolled_depths(x, k_max: int, clamp=0.5):
    """s_k (in units of |d|) of the first k_max unrolled phantom steps, for one pair given as
    the flat parameter vector `x` (points, radii, origin, direction)."""
    o, d, p, r = _unflat(x)
    frame, dlen = geo.ray_frame(o, d)
    q = geo.to_ray_frame(frame, o, p)
    scale = jax.lax.stop_gradient(jnp.max(jnp.abs(q)) + jnp.max(r))
    tiny = jnp.square(jnp.finfo(x.dtype).eps * scale) + jnp.finfo(x.dtype).tiny
    t0 = jnp.where(q[0, 2] <= q[3, 2], 0.0, 1.0).astype(x.dtype)

    def body(t, _):
        h = cone_eval(q, r, t, tiny)
        t_next = jnp.clip(t + jnp.clip(h.dt, -clamp, clamp), 0, 1)
        return t_next, h.depth / dlen

    _, s = jax.lax.scan(body, t0, None, length=k_max)
    return s


def main(quick: bool):
    n = 48 if quick else 400
    k_max = 16 if quick else 30
    h_fd = 1e-6
    t_start = time.time()
    rays, curves = pj.families.make_family("hits", n, seed=SEED)
    o, d, p, r = rays.origins, rays.directions, curves.points, curves.radii
    x = jax.vmap(_flat)(o, d, p, r)  # (n, 22)

    def s_of(method):
        def f(x):
            o, d, p, r = _unflat(x)
            h = pj.intersect(pj.Rays(o, d), pj.Curves(p, r), method)
            return jnp.where(h.hit, h.s, 0.0)

        return f

    # implicit gradients (reverse mode, vmapped) and the exact depth
    grad_ph = jax.jit(jax.vmap(jax.grad(s_of("phantom"))))(x)
    grad_ex = jax.jit(jax.vmap(jax.grad(s_of("exact"))))(x)
    s_exact = jax.jit(jax.vmap(s_of("exact")))(x)
    hit_ex = np.asarray(pj.intersect(rays, curves, "exact").hit)

    # central differences of the exact depth: all 22 inputs of all pairs in one call
    eye = jnp.eye(22, dtype=x.dtype) * h_fd
    xs = jnp.concatenate([x[:, None] + eye, x[:, None] - eye], axis=1).reshape(-1, 22)
    sx = jax.jit(jax.vmap(s_of("exact")))(xs).reshape(n, 2, 22)
    g_fd = (sx[:, 0] - sx[:, 1]) / (2 * h_fd)
    fd_ok = np.all(np.asarray(sx) != 0, axis=(1, 2))

    # unrolled: every iterate's depth and its full derivative, one forward pass
    s_k, g_k = jax.jit(jax.vmap(lambda xi: (unrolled_depths(xi, k_max), jax.jacfwd(unrolled_depths)(xi, k_max))))(x)
    s_k, g_k = np.asarray(s_k), np.asarray(g_k)  # (n, K), (n, K, 22)

    # pairs where the unrolled iteration ends on the exact method's hit
    same = hit_ex & fd_ok & (np.abs(s_k[:, -1] - np.asarray(s_exact)) < 1e-9 * (1 + np.abs(s_exact)))
    g_fd = np.asarray(g_fd)[same]
    norm = np.linalg.norm(g_fd, axis=1)
    err = lambda g: np.linalg.norm(g - g_fd, axis=-1) / norm
    e_unrolled = np.linalg.norm(g_k[same] - g_fd[:, None], axis=-1) / norm[:, None]  # (m, K)
    nan_frac = np.mean(~np.isfinite(e_unrolled), axis=0)
    e_unrolled = np.where(np.isfinite(e_unrolled), e_unrolled, np.nan)
    e_ph, e_ex = err(np.asarray(grad_ph)[same]), err(np.asarray(grad_ex)[same])
    s_err = np.abs(s_k[same] - np.asarray(s_exact)[same, None]) / np.abs(np.asarray(s_exact)[same, None])
    m = int(same.sum())

    style.apply()
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(9, 3.4))
    ks = np.arange(1, k_max + 1)
    for q, ls in ((50, "-"), (90, "--")):
        a0.semilogy(ks, np.nanpercentile(e_unrolled, q, axis=0), ls, color=style.color("phantom"),
                    label=f"unrolled autodiff, {q}th pct")
        a0.axhline(np.percentile(e_ph, q), ls=ls, color=style.color("phantom"), alpha=0.45,
                   label=f"implicit (phantom), {q}th pct")
        a0.axhline(np.percentile(e_ex, q), ls=ls, color=style.color("exact"), alpha=0.6,
                   label=f"implicit (exact), {q}th pct")
        a1.semilogy(ks, np.percentile(s_err, q, axis=0) + 1e-17, ls, color=style.color("phantom"),
                    label=f"|s_K - s*| / s*, {q}th pct")
    a0.set_xlabel("unrolled ray-cone steps K")
    a0.set_ylabel("|grad - FD| / |FD|   (22 inputs)")
    a0.set_title(f"gradient of the depth, {m} hits (float64)")
    a0.legend(fontsize=6.5)
    a1.set_xlabel("unrolled ray-cone steps K")
    a1.set_ylabel("relative depth error")
    a1.set_title("the unrolled iterate itself")
    ax2 = a1.twinx()
    ax2.plot(ks, 100 * nan_frac, ":", color="0.4", label="NaN gradients (%)")
    ax2.set_ylabel("NaN gradients (%)")
    ax2.grid(False)
    a1.legend(fontsize=6.5, loc="upper right")
    ax2.legend(fontsize=6.5, loc="center right")
    style.save(fig, "grad_unrolled_vs_implicit")

    print(f"pairs: {n} drawn, {m} where the unrolled iteration reaches the exact hit (float64, h_fd={h_fd})")
    print("gradient error vs central differences of exact, |g - fd| / |fd| over 22 inputs:")
    print(f"  implicit phantom: median {np.median(e_ph):.2e}  max {np.max(e_ph):.2e}")
    print(f"  implicit exact:   median {np.median(e_ex):.2e}  max {np.max(e_ex):.2e}")
    for k in sorted({1, 2, 4, 8, k_max // 2, k_max}):
        print(f"  unrolled K={k:2d}: median {np.nanmedian(e_unrolled[:, k - 1]):.2e}  "
              f"90th {np.nanpercentile(e_unrolled[:, k - 1], 90):.2e}  NaN {100 * nan_frac[k - 1]:.1f}%  "
              f"(depth error median {np.median(s_err[:, k - 1]):.1e})")
    print(f"[{time.time() - t_start:.1f} s]")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (CI)")
    main(ap.parse_args().quick)

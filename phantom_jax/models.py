"""Seeded procedural hair, fur and yarn models with a size knob (10^3 .. 10^6 segments).

No hair model can be downloaded where this project is tested, so these generators (and the
small `.hair` files the tests write) are the test and benchmark data. Each returns a
`pj.io.HairModel` (Catmull-Rom strands, `thickness` set, no transparency or colours), whose
`.to_curves()` gives the `pj.Curves` to build a scene from:

    curves = pj.models.curly_hair(n_segments=10**4, seed=0).to_curves()

**Size.** `n_segments` is met exactly: the model has `ceil(n_segments / segments_per_strand)`
strands, all with `segments_per_strand` segments except the last, which keeps only the
`n_segments - (H - 1) * segments_per_strand` segments nearest its root (it is a shorter
strand). `to_curves()` then gives exactly `n_segments` curves.

**Units and scale** (chosen so that a 512 x 512 image of the whole model, about 3 units
across, i.e. ~6e-3 units per pixel, shows thin but visible tubes):

- hair: a head (not part of the model) is the sphere of radius `head_radius = 1` at the
  origin, `+y` up; roots lie on a cap of the sphere around `+y`; strands are about 1 long;
  hair radius 3e-3 at the root tapering to `tip_ratio` of it at the tip.
- fur ball: roots on the whole unit sphere, strands 0.25 long, radius 4e-3 tapering.
- yarn: along the x axis from `-length/2` to `length/2` (length 2), yarn radius 0.12;
  fibre radius from a packing fraction (see `yarn`).

All randomness comes from `numpy.random.default_rng(seed)`: the same arguments give the same
arrays bit for bit (on one numpy version), and different seeds differ. Generation is
vectorised numpy (a Python loop over the points of a strand, each step over all strands),
about a second for 10^6 segments.
"""

from __future__ import annotations

import math

import numpy as np

from .families import _unit  # the one numpy unit-vector helper
from .io import HairModel

__all__ = ["straight_hair", "curly_hair", "fur_ball", "yarn"]


def _strand_counts(n_segments: int, per: int) -> np.ndarray:
    n_segments = int(n_segments)
    per = int(per)
    if n_segments < 1:
        raise ValueError(f"n_segments must be >= 1, got {n_segments}")
    if not 1 <= per <= 0xFFFF:
        raise ValueError(f"segments_per_strand must be in 1..65535, got {per}")
    H = -(-n_segments // per)
    seg = np.full(H, per, np.int32)
    seg[-1] = n_segments - (H - 1) * per
    return seg


def _pack(strands: np.ndarray, thick: np.ndarray, seg: np.ndarray, info: str) -> HairModel:
    """(H, s+1, 3) strands and (H, s+1) thickness -> HairModel keeping seg[h] + 1 points."""
    H, n, _ = strands.shape
    last = int(seg[-1]) + 1
    pts = np.concatenate([strands[:-1].reshape(-1, 3), strands[-1, :last]], axis=0)
    th = np.concatenate([thick[:-1].reshape(-1), thick[-1, :last]], axis=0)
    return HairModel(
        points=pts.astype(np.float32),
        segments=seg,
        thickness=th.astype(np.float32),
        default_segments=int(seg[0]),
        default_thickness=float(thick[0, 0]),
        info=info[:88],
        basis="catmull_rom",
    )


def _cap_roots(rng, H: int, radius: float, cap_degrees: float):
    """Uniform points on the spherical cap of polar angle <= cap_degrees around +y."""
    cmin = math.cos(math.radians(cap_degrees))
    cos_t = 1.0 - rng.random(H) * (1.0 - cmin)
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t**2))
    phi = rng.random(H) * 2.0 * math.pi
    n = np.stack([sin_t * np.cos(phi), cos_t, sin_t * np.sin(phi)], axis=-1)
    return radius * n, n


def _sphere_roots(rng, H: int, radius: float):
    n = _unit(rng.standard_normal((H, 3)))
    return radius * n, n


def _taper(H: int, s: int, radius: float, tip_ratio: float) -> np.ndarray:
    u = np.arange(s + 1) / s
    return np.broadcast_to(2.0 * radius * (1.0 - (1.0 - tip_ratio) * u), (H, s + 1)).copy()


def _push_out(x: np.ndarray, r_min: float) -> np.ndarray:
    """Project points closer than r_min to the origin onto the sphere of radius r_min."""
    r = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.where(r < r_min, x * (r_min / np.maximum(r, 1e-30)), x)


_COMB = np.array([0.0, -1.0, -0.6])  # hair is combed down and to the back (-z)


def _grow(roots, normals, lengths, s, gravity, r_min, rng, noise, comb):
    """Strands grown from the roots: the direction starts between the normal and the comb
    direction (down and back, projected on the scalp's tangent plane), tilted by `comb` in
    [0, 1], plus noise, and bends towards -y by `gravity` radians per unit length
    (approximately); points inside the sphere of radius r_min are pushed back onto it.
    Returns (H, s+1, 3)."""
    H = roots.shape[0]
    out = np.empty((H, s + 1, 3))
    out[:, 0] = roots
    f = _COMB - np.sum(_COMB * normals, axis=-1, keepdims=True) * normals
    fn = np.linalg.norm(f, axis=-1, keepdims=True)
    f = np.where(fn > 1e-6, f / np.maximum(fn, 1e-30), 0.0)
    d = _unit((1.0 - comb) * normals + comb * f + noise * rng.standard_normal((H, 3)))
    step = (lengths / s)[:, None]
    down = np.array([0.0, -1.0, 0.0])
    x = roots
    for k in range(s):
        nx = _push_out(x + step * d, r_min)
        d = _unit(_unit(nx - x) + gravity * step * down)
        out[:, k + 1] = nx
        x = nx
    return out


def _frames(c: np.ndarray):
    """Parallel-transport frames (T, N, B) along (H, n, 3) polylines."""
    t = np.empty_like(c)
    t[:, 1:-1] = c[:, 2:] - c[:, :-2]
    t[:, 0] = c[:, 1] - c[:, 0]
    t[:, -1] = c[:, -1] - c[:, -2]
    t = _unit(t)
    # a first normal perpendicular to T0: cross with the axis least aligned with T0
    a = np.zeros_like(t[:, 0])
    a[np.arange(a.shape[0]), np.argmin(np.abs(t[:, 0]), axis=-1)] = 1.0
    nrm = np.empty_like(c)
    nrm[:, 0] = _unit(np.cross(t[:, 0], a))
    for k in range(1, c.shape[1]):
        v = nrm[:, k - 1]
        v = v - np.sum(v * t[:, k], axis=-1, keepdims=True) * t[:, k]
        nrm[:, k] = _unit(v)
    return t, nrm, np.cross(t, nrm)


def _check_pos(name, v):
    if not (isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {v!r}")


def _start(n_segments, segments_per_strand, seed, **positive):
    """Every generator's preamble: check the `positive` arguments; returns `(seg, H, s, rng)`,
    the strand sizes (`_strand_counts`), H strands of s segments (full), the seeded rng."""
    for name, v in positive.items():
        _check_pos(name, v)
    seg = _strand_counts(n_segments, segments_per_strand)
    return seg, seg.size, int(segments_per_strand), np.random.default_rng(seed)


def _scalp_strands(rng, H, s, head_radius, cap_degrees, length, length_jitter, gravity, r_min,
                   noise, comb):
    """Roots on the scalp cap and the strands `_grow`n from them (the draws in this order:
    roots, lengths, root directions). Returns `(roots, strands)`."""
    roots, normals = _cap_roots(rng, H, head_radius, cap_degrees)
    lengths = length * (1.0 + length_jitter * rng.uniform(-1.0, 1.0, H))
    return roots, _grow(roots, normals, lengths, s, gravity, r_min, rng, noise, comb)


def straight_hair(
    n_segments: int = 10**4,
    seed: int = 0,
    segments_per_strand: int = 16,
    length: float = 1.0,
    length_jitter: float = 0.2,
    radius: float = 3e-3,
    tip_ratio: float = 0.5,
    head_radius: float = 1.0,
    cap_degrees: float = 80.0,
    gravity: float = 2.0,
    noise: float = 0.15,
    comb: float = 0.7,
) -> HairModel:
    """Straight hair: strands from roots on a scalp, growing outward and falling with gravity.

    **Arguments:**

    - `n_segments`: total number of segments (met exactly, see the module docstring).
    - `seed`: random seed.
    - `segments_per_strand`: segments of a full strand (points per strand minus one).
    - `length`, `length_jitter`: strand length `length * (1 + length_jitter * U(-1, 1))`.
    - `radius`: hair radius at the root; `tip_ratio`: tip radius / root radius (linear taper).
    - `head_radius`: radius of the head sphere at the origin; roots lie on it.
    - `cap_degrees`: roots are uniform on the cap of polar angle <= `cap_degrees` around `+y`.
    - `comb`: the root direction is `(1 - comb) * normal + comb * f` (plus noise), `f` the
      unit "combed" direction, down and to the back (`(0, -1, -0.6)` projected on the
      scalp's tangent plane); 0 grows the hair straight out, 1 flat along the scalp.
    - `gravity`: bending towards `-y`, roughly radians per unit length.
    - `noise`: standard deviation of the random tilt of the root direction.

    **Returns:** a `HairModel`. Bounds: every root is on the head sphere; every other point
    `p` has `head_radius + radius <= |p| <= head_radius + radius + length * (1 + length_jitter)`
    (points are kept outside the head by one root radius).
    """
    seg, H, s, rng = _start(n_segments, segments_per_strand, seed, length=length,
                            radius=radius, head_radius=head_radius)
    _, strands = _scalp_strands(rng, H, s, head_radius, cap_degrees, length, length_jitter,
                                gravity, head_radius + radius, noise, comb)
    thick = _taper(H, s, radius, tip_ratio)
    return _pack(strands, thick, seg, f"phantom_jax straight_hair n={int(n_segments)} seed={seed}")


def curly_hair(
    n_segments: int = 10**4,
    seed: int = 0,
    segments_per_strand: int = 32,
    length: float = 1.0,
    length_jitter: float = 0.2,
    radius: float = 3e-3,
    tip_ratio: float = 0.5,
    head_radius: float = 1.0,
    cap_degrees: float = 80.0,
    gravity: float = 2.0,
    noise: float = 0.15,
    comb: float = 0.7,
    curls: float = 4.0,
    curl_radius: float = 0.04,
    curl_jitter: float = 0.3,
) -> HairModel:
    """Curly hair: the strands of `straight_hair` wound into helices around their direction.

    Each strand's centre line is grown as in `straight_hair`; the strand then winds
    `curls * (1 + curl_jitter * U(-1, 1))` turns around it at distance
    `curl_radius * (1 + curl_jitter * U(-1, 1))` (in a parallel-transport frame, random phase
    and handedness), the distance ramping up from 0 over the first eighth of the strand so
    that the root stays on the scalp. With the defaults a turn has 8 points.

    **Arguments:** as `straight_hair`, plus `curls` (turns per strand), `curl_radius`,
    `curl_jitter`.

    **Returns:** a `HairModel`. Bounds: roots on the head sphere; every other point `p` has
    `head_radius + radius <= |p| <= head_radius + radius + length * (1 + length_jitter) +
    curl_radius * (1 + curl_jitter)`.
    """
    seg, H, s, rng = _start(n_segments, segments_per_strand, seed, length=length,
                            radius=radius, head_radius=head_radius, curl_radius=curl_radius)
    r_min = head_radius + radius
    roots, centre = _scalp_strands(rng, H, s, head_radius, cap_degrees, length, length_jitter,
                                   gravity, r_min, noise, comb)
    _, nrm, bin_ = _frames(centre)
    turns = curls * (1.0 + curl_jitter * rng.uniform(-1.0, 1.0, H))
    turns *= np.where(rng.random(H) < 0.5, -1.0, 1.0)
    amp = curl_radius * (1.0 + curl_jitter * rng.uniform(-1.0, 1.0, H))
    phase = rng.random(H) * 2.0 * math.pi
    u = np.arange(s + 1) / s
    ramp = np.minimum(1.0, u * 8.0)
    ang = phase[:, None] + 2.0 * math.pi * turns[:, None] * u[None, :]
    a = (amp[:, None] * ramp[None, :])[..., None]
    strands = centre + a * (np.cos(ang)[..., None] * nrm + np.sin(ang)[..., None] * bin_)
    strands[:, 1:] = _push_out(strands[:, 1:], r_min)
    strands[:, 0] = roots
    thick = _taper(H, s, radius, tip_ratio)
    return _pack(strands, thick, seg, f"phantom_jax curly_hair n={int(n_segments)} seed={seed}")


def fur_ball(
    n_segments: int = 10**4,
    seed: int = 0,
    segments_per_strand: int = 4,
    ball_radius: float = 1.0,
    length: float = 0.25,
    length_jitter: float = 0.3,
    radius: float = 4e-3,
    tip_ratio: float = 0.3,
    noise: float = 0.3,
    bend: float = 0.3,
) -> HairModel:
    """A fur ball: short strands on a whole sphere, along the normal with noise, gently bent.

    Strand $h$ is $p(u) = root + L (u\\,d + bend\\,u^2 b)$, $u \\in [0, 1]$, with
    $d$ the unit of `normal + noise * N(0, I)`, $b$ a random unit vector orthogonal to $d$
    and $L$ = `length * (1 + length_jitter * U(-1, 1))`; roots uniform on the sphere.

    **Returns:** a `HairModel`. Bounds: every root is on the sphere of radius `ball_radius`;
    every point has `|p| <= ball_radius + length * (1 + length_jitter) * sqrt(1 + bend^2)`.
    Strands with a large `noise` may dip below the ball's surface (the ball is not part of the
    model).
    """
    seg, H, s, rng = _start(n_segments, segments_per_strand, seed, length=length,
                            radius=radius, ball_radius=ball_radius)
    roots, normals = _sphere_roots(rng, H, ball_radius)
    d = _unit(normals + noise * rng.standard_normal((H, 3)))
    b = rng.standard_normal((H, 3))
    b = _unit(b - np.sum(b * d, axis=-1, keepdims=True) * d)
    L = length * (1.0 + length_jitter * rng.uniform(-1.0, 1.0, H))
    u = (np.arange(s + 1) / s)[None, :, None]
    shape = u * d[:, None, :] + bend * u**2 * b[:, None, :]
    strands = roots[:, None, :] + L[:, None, None] * shape
    thick = _taper(H, s, radius, tip_ratio)
    return _pack(strands, thick, seg, f"phantom_jax fur_ball n={int(n_segments)} seed={seed}")


def yarn(
    n_segments: int = 10**4,
    seed: int = 0,
    segments_per_strand: int = 64,
    plies: int = 3,
    length: float = 2.0,
    yarn_radius: float = 0.12,
    ply_pitch: float = 0.5,
    fiber_pitch: float = 0.25,
    migration_period: float = 0.5,
    migration_range: tuple = (0.6, 1.0),
    fiber_radius: float | None = None,
    packing: float = 0.6,
) -> HairModel:
    """A plied yarn: fibres twisted around plies, plies twisted around the yarn's centre line.

    The procedural model of Zhao et al. 2016 ("Fitting procedural yarn models for realistic
    cloth rendering", SIGGRAPH) in a simplified form (no ply compression ellipse, no flyaway
    fibres). The centre line is the x axis, $x \\in [-L/2, L/2]$.

    - Ply $i$ of `plies` has its centre at distance $R_c$ from the axis, at angle
      $2\\pi i / P + 2\\pi x / $ `ply_pitch`; plies of radius $R_p$ touch their neighbours and
      fill the yarn: $R_c + R_p = $ `yarn_radius`, $R_p = R_c \\sin(\\pi / P)$ ($R_c = 0$ for
      one ply).
    - Fibre $j$ of a ply sits at a base distance $\\rho_j = R_p \\sqrt{U}$ (uniform over the
      ply's disc) from the ply centre, at an angle that turns the other way,
      $\\alpha_j - 2\\pi x /$ `fiber_pitch` (measured in the ply's rotating frame), and migrates
      radially: its distance is $\\rho_j (r_{min} + (r_{max} - r_{min})(1 + \\cos(2\\pi x /
      $ `migration_period` $+ \\theta_j))/2)$ with `migration_range` $= (r_{min}, r_{max})$.
    - Fibres are distributed round-robin over the plies; every fibre runs the yarn's whole
      length with `segments_per_strand` segments.
    - `fiber_radius` defaults to $R_p \\sqrt{\\text{packing} / F_p}$ for $F_p$ fibres per ply
      (the fibres' cross-sections cover `packing` of the ply's disc), constant along a fibre.

    **Returns:** a `HairModel` (root = the `-x` end). Bounds: $|x| \\le L/2$ and
    $\\sqrt{y^2 + z^2} \\le$ `yarn_radius` for every point.

    With 3 plies and the defaults a fibre turn around its ply spans 8 points and a ply turn
    32.
    """
    seg, F, s, rng = _start(
        n_segments, segments_per_strand, seed, length=length, yarn_radius=yarn_radius,
        ply_pitch=ply_pitch, fiber_pitch=fiber_pitch, migration_period=migration_period,
        packing=packing,
    )
    plies = int(plies)
    if plies < 1:
        raise ValueError(f"plies must be >= 1, got {plies}")
    rmin, rmax = (float(v) for v in migration_range)
    if not 0.0 <= rmin <= rmax <= 1.0:
        raise ValueError(
            f"migration_range must satisfy 0 <= r_min <= r_max <= 1, got {migration_range}"
        )
    if plies == 1:
        Rc, Rp = 0.0, yarn_radius
    else:
        sn = math.sin(math.pi / plies)
        Rc = yarn_radius / (1.0 + sn)
        Rp = Rc * sn
    ply = np.arange(F) % plies
    per_ply = -(-F // plies)
    if fiber_radius is None:
        fiber_radius = Rp * math.sqrt(packing / per_ply)
    _check_pos("fiber_radius", fiber_radius)
    rho = Rp * np.sqrt(rng.random(F))
    alpha0 = rng.random(F) * 2.0 * math.pi
    theta_m = rng.random(F) * 2.0 * math.pi
    x = np.linspace(-0.5 * length, 0.5 * length, s + 1)
    ply_ang = 2.0 * math.pi * ply[:, None] / plies + 2.0 * math.pi * x[None, :] / ply_pitch
    wave = np.cos(2.0 * math.pi * x[None, :] / migration_period + theta_m[:, None])
    mig = rmin + (rmax - rmin) * 0.5 * (1.0 + wave)
    dist = rho[:, None] * mig
    fib_ang = ply_ang + alpha0[:, None] - 2.0 * math.pi * x[None, :] / fiber_pitch
    y = Rc * np.cos(ply_ang) + dist * np.cos(fib_ang)
    z = Rc * np.sin(ply_ang) + dist * np.sin(fib_ang)
    strands = np.stack([np.broadcast_to(x, y.shape), y, z], axis=-1)
    thick = np.full((F, s + 1), 2.0 * fiber_radius)
    info = f"phantom_jax yarn n={int(n_segments)} plies={plies} seed={seed}"
    return _pack(strands, thick, seg, info)


def benchmark(quick: bool = False, repeats: int = 3) -> None:
    """Print generation and `to_curves` seconds per generator and size (median of `repeats`
    after one warm-up run; numpy only, so no `block_until_ready` is needed except for the
    `Curves` arrays, which are blocked on). `python -m phantom_jax.models [--quick]`."""
    import platform
    import time

    import jax

    sizes = (10**3, 10**4) if quick else (10**4, 10**5, 10**6)
    cpu = platform.processor() or platform.machine()
    print(
        f"phantom_jax.models benchmark: numpy {np.__version__}, {cpu}, jax device "
        f"{jax.devices()[0].device_kind}, float32 curves, median of {repeats}"
    )
    cols = ("generator", "segments", "strands", "generate s", "to_curves s")
    print(f"{cols[0]:<14} {cols[1]:>9} {cols[2]:>8} {cols[3]:>11} {cols[4]:>12}")
    for name in __all__:
        gen = globals()[name]
        for n in sizes:
            gen(n, seed=0).to_curves().points.block_until_ready()  # warm-up
            tg, tc = [], []
            for _ in range(repeats):
                t0 = time.perf_counter()
                hair = gen(n, seed=0)
                t1 = time.perf_counter()
                hair.to_curves().points.block_until_ready()
                t2 = time.perf_counter()
                tg.append(t1 - t0)
                tc.append(t2 - t1)
            print(
                f"{name:<14} {n:>9} {hair.n_strands:>8} {np.median(tg):>11.3f} "
                f"{np.median(tc):>12.3f}"
            )


if __name__ == "__main__":
    import sys

    benchmark(quick="--quick" in sys.argv[1:])

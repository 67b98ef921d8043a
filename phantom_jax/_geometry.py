"""Geometry shared by every method, on one ray and one curve.

- (the ray-centric frame itself lives in `_frame`; `ray_frame` here is a thin alias);
- per-pair input checks that give a result code, and the benign stand-in a bad lane gets;
- the swept-circle normal ("bona fide" normal, cone normal, radial normal);
- the implicit-function derivative of a hit, re-attached at the converged root;
- `make_hit`, which turns a method's root `(t, s)` into a `Hit` with the same conventions
  for every method (placeholders on a miss, no NaN anywhere).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import _bezier as bz
from . import _lanes as lanes
from . import _frame
from ._types import RESULTS, Hit, _where_vector, mask_misses

# kinds of root, for the residual used by implicit differentiation
SIDE = 0  # on the swept circle
CAP0 = 1  # on the flat cap at t = 0
CAP1 = 2  # on the flat cap at t = 1
FIXED = 3  # a method whose surface is not the swept circle: no derivative is attached


# --- ray-centric frame (kept for callers not yet on `_frame.ray_frame`) ---------------------

orthonormal_basis = _frame.orthonormal_basis


def ray_frame(o, d):
    """Rotation to the ray-centric frame: rows `(e1, e2, d / |d|)`, and `|d|` (no gradient
    policy: prefer `_frame.ray_frame`, the one preamble of every method)."""
    return _frame.rotation(d)


def to_ray_frame(frame, o, points):
    """Control points `(4, 3)` in the ray-centric frame (the origin moved to 0)."""
    return (points - o) @ frame.T


# --- input checks -----------------------------------------------------------------------


def check_pair(o, d, tmin, tmax, points, radii):
    """Result code for one pair: 0 when the pair can be intersected."""
    finite = (
        lanes.all_(jnp.isfinite(o))
        & lanes.all_(jnp.isfinite(d))
        & lanes.all_(jnp.isfinite(points))
        & lanes.all_(jnp.isfinite(radii))
    )
    zero_dir = ~(lanes.norm2(d) > 0)
    negative = lanes.any_(radii < 0)
    # element by element (not `points - points[0]`): under vmap with the batch last that
    # broadcast moves the batch to the front (a transposed copy of the control points)
    extent = lanes.amax(jnp.stack([jnp.abs(points[i] - points[0]) for i in range(1, 4)]))
    coord = lanes.amax(jnp.abs(points))
    eps = jnp.finfo(points.dtype).eps
    degenerate = (~(extent > 4 * eps * coord)) | ~(lanes.amax(radii) > 0)
    bad_interval = jnp.isnan(tmin) | jnp.isnan(tmax) | (tmin > tmax)
    # int32 codes, not Python ints: under jax_enable_x64 a Python int makes this select chain
    # int64, and XLA CPU then fused the whole check into each of the ~20 fusions that read
    # the sanitised inputs instead of computing it once (127 is-finite ops in the optimised
    # phantom kernel instead of 4; float32 phantom 5.8x slower with x64 on than with this)
    i32 = np.int32
    code = jnp.where(
        ~finite,
        i32(RESULTS.nonfinite_input),
        jnp.where(
            zero_dir,
            i32(RESULTS.zero_direction),
            jnp.where(
                negative,
                i32(RESULTS.negative_radius),
                jnp.where(
                    degenerate,
                    i32(RESULTS.degenerate_curve),
                    jnp.where(
                        bad_interval, i32(RESULTS.invalid_interval), i32(RESULTS.successful)
                    ),
                ),
            ),
        ),
    )
    return code.astype(jnp.int32)


def sanitize_pair(bad, o, d, tmin, tmax, points, radii):
    """Replace a bad pair by a stand-in that every method rejects at once (its ray misses the
    curve's bounds), so NaN lanes cost nothing and produce nothing.

    One pair, or a batch laid out batch-minor (`bad` `(B,)`, `o` `(3, B)`, `points`
    `(4, 3, B)`, ...): the stand-in's constants broadcast over the trailing batch axes, so a
    batch needs no vmap (whose broadcasts would move the batch to the front)."""
    dt = points.dtype
    c = lambda v: jnp.asarray(v, dt).reshape(np.shape(v) + (1,) * bad.ndim)
    o = jnp.where(bad, c([0.0, 0.0, 0.0]), o)
    d = jnp.where(bad, c([0.0, 0.0, 1.0]), d)
    tmin = jnp.where(bad, jnp.zeros((), dt), tmin)
    tmax = jnp.where(bad, jnp.ones((), dt), tmax)
    # Tilted towards the ray (not perpendicular to it): perpendicular, the ray would lie in
    # the curve's normal planes, where G(t) of "exact" is a perfect square with a double
    # root at t = 0, and its isolation would bisect to full depth (53 steps) on every bad
    # lane. Tilted, G > 0 throughout and one sign test rejects it.
    stand_in = c([[4.0, 0.0, 0.0], [4.0, 1.0, 1.0], [4.0, 2.0, 2.0], [4.0, 3.0, 3.0]])
    points = jnp.where(bad, stand_in, points)
    radii = jnp.where(bad, c([0.5, 0.5, 0.5, 0.5]), radii)
    return o, d, tmin, tmax, points, radii


# --- normals ------------------------------------------------------------------------------

# The normal, the hit point and the implicit derivative's residual are written on per-lane
# coordinate lists `[x, y, z]` (each control coordinate taken by one `points[i, k]`): under
# the batch-last vmap of `batch_kernel`, a per-lane scalar times a `(3,)` vector, or
# `points[i]` then `[k]`, makes JAX move the batch axis first, and XLA transposed the
# `(B, 3)` intermediates back. Measured on 4096 lanes, make_hit: 17 transposes before, 0
# now; its linearization on 64 pairs 22174 optimized-HLO lines before (with jacfwd), 3420
# now. The arithmetic is that of `_frame.unit` (and `_bezier`, which reads the lists); XLA may round the normal
# differently in the last bits (float32 "thin" family: |dn| <= 1.2e-4, the same error
# against float64 as before).


def _coords(v):
    """A `(3,)` vector as its list of three per-lane scalars."""
    return [v[k] for k in range(3)]


def _columns(points):
    """The `(4, 3)` control points as three coordinate lists of four per-lane scalars (each
    taken by one `points[i, k]`: under vmap, `points[i][k]` transposes the row first)."""
    return [[points[i, k] for i in range(4)] for k in range(3)]


def _swept_normal3(points, radii, t, x, mode: str):
    if mode not in ("exact", "cone", "radial"):
        raise ValueError(f"normal must be 'exact', 'cone' or 'radial', got {mode!r}")
    cols = _columns(points)
    rad = [radii[i] for i in range(4)]
    c = [bz.cubic_eval(p, t) for p in cols]
    cp = [bz.cubic_deriv(p, t) for p in cols]
    r = bz.cubic_eval(rad, t)
    rp = bz.cubic_deriv(rad, t)
    cp2 = lanes.dot(cp, cp)
    w = [xk - ck for xk, ck in zip(x, c)]
    along = lanes.dot(w, cp) / jnp.where(cp2 > 0, cp2, 1)
    w = [wk - cpk * along for wk, cpk in zip(w, cp)]
    o1 = [u * r for u in _frame.unit(w)]
    if mode == "radial":
        n = o1
    elif mode == "cone":
        n = [cp2 * a - r * rp * b for a, b in zip(o1, cp)]
    else:
        cpp = [bz.cubic_deriv2(p, t) for p in cols]
        g = cp2 - lanes.dot(cpp, o1)
        n = [g * a - r * rp * b for a, b in zip(o1, cp)]
    return _frame.unit(n)


def swept_normal(points, radii, t, x, mode: str = "exact"):
    """Unit outward normal of the swept circle at curve parameter `t` and surface point `x`.

    With $o_1$ = `x - c(t)` made orthogonal to $c'$ and rescaled to length $r$,
    "exact": $n \\propto (|c'|^2 - c'' \\cdot o_1)\\, o_1 - r r' c'$ (the normal of the
    envelope, as in the OptiX SDK's `curve.h`); "cone" drops $c''$; "radial" is $o_1$.
    """
    return jnp.stack(_swept_normal3(points, radii, t, _coords(x), mode))


def _cap_normal3(points, at_end: bool):
    t = jnp.ones((), points.dtype) if at_end else jnp.zeros((), points.dtype)
    cp = [bz.cubic_deriv(p, t) for p in _columns(points)]
    return _frame.unit(cp if at_end else [-v for v in cp])


def cap_normal(points, at_end: bool):
    """Outward normal of the flat cap at t = 0 (`-c'(0)`) or t = 1 (`+c'(1)`)."""
    return jnp.stack(_cap_normal3(points, at_end))


# --- implicit differentiation at the root ----------------------------------------------------
#
# A side hit (t*, s*) solves F(t, s; theta) = 0 with theta = (o, d, points, radii) and
#
#     x  = o + s d,   w = x - c(t),
#     F1 = w . c'(t)              (x lies in the normal plane of c at t)
#     F2 = w . w - r(t)^2         (x lies on the circle of radius r(t) there).
#
# A cap hit at t_c in {0, 1} solves F = (t - t_c, w . c'(t)).
# By the implicit function theorem, where J = dF/d(t, s) is invertible,
#
#     d(t*, s*) = -J^{-1} (dF/dtheta) dtheta,
#
# which is exact at the root whatever iteration found it: the iterations never enter the
# derivative. The JVP below forms dF/dtheta . dtheta with one forward-mode pass of F and
# solves the 2 x 2 system by Cramer's rule; reverse mode transposes that linear map.
#
# A method may stop within its tolerance of the root (the phantom intersector accepts
# |dt| < 5e-5), and J, dF/dtheta evaluated there carry that error into the derivative
# (measured: ~1e-4 relative). So the derivative is taken at the root polished by two
# Newton steps on F, y <- y - J^{-1} F(y) (quadratic convergence from within the method's
# tolerance: float64 reaches roundoff). The primal (t*, s*) the method reported is left
# as it is. A polished point is used only when it is finite and lowers the row-scaled
# residual max_i |F_i| / (|J_i0| + |J_i1|); otherwise the reported root is used.
# Where the pair is a miss, or J is singular to working precision (a ray exactly tangent
# to the surface, where the true derivative is infinite), the tangent is 0: the determinant
# is replaced before dividing (the double-`where`), so no NaN can enter a batch.


def _residual_parts(t, s, kind, o, d, points, radii):
    """F(t, s) and dF/d(t, s) as per-lane scalars `(f0, f1), (j00, j01, j10, j11)`, the
    Jacobian written out by hand:

        side row  F0 = w.w - r^2:  dF0/dt = -2 (w.c' + r r'),  dF0/ds = 2 w.d
        cap row   F0 = t - t_c:    dF0/dt = 1,                 dF0/ds = 0
        F1 = w.c':                 dF1/dt = w.c'' - c'.c',     dF1/ds = d.c'

    (`jax.jacfwd` of the residual gives the same numbers to rounding with ~4x the compiled
    code: 8167 optimized-HLO lines for the guarded Newton steps of 64 pairs, most of
    `implicit_root`'s share of every gradient program's compile.)"""
    cols = _columns(points)
    rad = [radii[i] for i in range(4)]
    x = [ok + s * dk for ok, dk in zip(_coords(o), _coords(d))]
    c = [bz.cubic_eval(p, t) for p in cols]
    cp = [bz.cubic_deriv(p, t) for p in cols]
    w = [xk - ck for xk, ck in zip(x, c)]
    f1 = lanes.dot(w, cp)
    r = bz.cubic_eval(rad, t)
    rp = bz.cubic_deriv(rad, t)
    cpp = [bz.cubic_deriv2(p, t) for p in cols]
    side = kind == SIDE
    tc = jnp.where(kind == CAP1, 1, 0).astype(t.dtype)
    f0 = jnp.where(side, lanes.dot(w, w) - r * r, t - tc)
    j00 = jnp.where(side, -2 * (f1 + r * rp), jnp.ones_like(t))
    j01 = jnp.where(side, 2 * lanes.dot(w, _coords(d)), jnp.zeros_like(t))
    j10 = lanes.dot(w, cpp) - lanes.dot(cp, cp)
    j11 = lanes.dot(_coords(d), cp)
    return (f0, f1), (j00, j01, j10, j11)


def _residual(ts, kind, o, d, points, radii):
    """F at `ts = (t, s)`, a `(2,)` array (differentiated by `jax.jvp` for dF/dtheta)."""
    t, s = ts[0], ts[1]
    cols = _columns(points)
    x = [ok + s * dk for ok, dk in zip(_coords(o), _coords(d))]
    w = [xk - bz.cubic_eval(p, t) for xk, p in zip(x, cols)]
    r = bz.cubic_eval([radii[i] for i in range(4)], t)
    tc = jnp.where(kind == CAP1, 1, 0).astype(t.dtype)
    f0 = jnp.where(kind == SIDE, lanes.dot(w, w) - r * r, t - tc)
    return jnp.stack([f0, lanes.dot(w, [bz.cubic_deriv(p, t) for p in cols])])


@jax.custom_jvp
def implicit_root(ts, kind, active, o, d, points, radii):
    """Identity on `ts = (t*, s*)` whose derivative is the implicit-function derivative."""
    return ts


def _solve2(jac, rhs, ok):
    """Cramer's rule for the 2 x 2 system jac @ x = rhs, `jac = (j00, j01, j10, j11)`,
    `rhs = (b0, b1)`: the tuple `(x0, x1)`, zero where not `ok`."""
    j00, j01, j10, j11 = jac
    det = j00 * j11 - j01 * j10
    sdet = jnp.where(ok, det, 1)
    x0 = (rhs[0] * j11 - rhs[1] * j01) / sdet
    x1 = (rhs[1] * j00 - rhs[0] * j10) / sdet
    return jnp.where(ok, x0, 0), jnp.where(ok, x1, 0)


def _regular(jac, eps):
    j00, j01, j10, j11 = jac
    det = j00 * j11 - j01 * j10
    size = jnp.abs(j00 * j11) + jnp.abs(j01 * j10)
    finite = jnp.isfinite(j00) & jnp.isfinite(j01) & jnp.isfinite(j10) & jnp.isfinite(j11)
    return (jnp.abs(det) > 64 * eps * size) & finite


def _polish(t, s, kind, theta, eps, steps: int = 2):
    """The root `(t, s)` refined by `steps` guarded Newton steps on the residual: `(t, s)`
    and the Jacobian at the point returned."""
    f_in, jac_in = _residual_parts(t, s, kind, *theta)
    j00, j01, j10, j11 = jac_in
    row0 = jnp.abs(j00) + jnp.abs(j01)
    row1 = jnp.abs(j10) + jnp.abs(j11)
    row0, row1 = jnp.where(row0 > 0, row0, 1), jnp.where(row1 > 0, row1, 1)
    size = lambda f: jnp.maximum(jnp.abs(f[0]) / row0, jnp.abs(f[1]) / row1)
    def newton(_, y):
        y0, y1, f, jac = y
        dx0, dx1 = _solve2(jac, f, _regular(jac, eps))
        y0, y1 = y0 - dx0, y1 - dx1
        return (y0, y1, *_residual_parts(y0, y1, kind, *theta))

    # a loop, not unrolled: XLA copies an unrolled polish into every fusion that reads the
    # polished root (each output of the derivative, and each of its transposes): 34712
    # optimized-HLO lines for the linearized make_hit of 64 pairs unrolled, 18536 as a loop
    y0, y1, f, jac = jax.lax.fori_loop(0, steps, newton, (t, s, f_in, jac_in))
    better = jnp.isfinite(y0) & jnp.isfinite(y1) & (size(f) <= size(f_in))
    pick = lambda a, b: jnp.where(better, a, b)
    return pick(y0, t), pick(y1, s), tuple(map(pick, jac, jac_in))


def _root_tangents(ts, kind, active, theta, dtheta):
    """The implicit-function tangent `(dt, ds)` of one pair's root `ts = (t*, s*)` along
    `dtheta = (do, dd, dp, dr)` (zero where not `active`, for FIXED, or at a singular J)."""
    eps = jnp.finfo(ts.dtype).eps
    # lanes that miss (or have no derivative) are replaced before any arithmetic
    live = active & (kind != FIXED)
    t, s, jac = _polish(ts[0], ts[1], kind, theta, eps)
    t, s = jnp.where(live, t, ts[0]), jnp.where(live, s, ts[1])
    _, df = jax.jvp(lambda *th: _residual(jnp.stack([t, s]), kind, *th), theta, tuple(dtheta))
    ok = live & _regular(jac, eps)
    dt, ds = _solve2(jac, df, ok)
    return -dt, -ds


@implicit_root.defjvp
def _implicit_root_jvp(primals, tangents):
    ts, kind, active, o, d, points, radii = primals
    dt, ds = _root_tangents(ts, kind, active, (o, d, points, radii), tangents[3:])
    return ts, jnp.stack([dt, ds])


# --- assembling a Hit -----------------------------------------------------------------------


def _hit_normal(points, radii, t, x, kind, normal_mode: str):
    """The outward normal `(3,)` at a root: the cap normal on a cap, else the swept-circle
    normal of `normal_mode` at curve parameter `t` and point `x` (a coordinate list)."""
    n_side = _swept_normal3(points, radii, t, x, normal_mode)
    cap0, cap1 = _cap_normal3(points, False), _cap_normal3(points, True)
    return jnp.stack([jnp.where(kind == CAP0, a, jnp.where(kind == CAP1, b, c))
                      for a, b, c in zip(cap0, cap1, n_side)])


def make_hit(
    *,
    hit,
    t,
    s,
    kind,
    o,
    d,
    points,
    radii,
    iterations,
    result,
    normal_mode: str = "exact",
    phantom_steps=None,
    endpoint=None,
    piece=None,
    normal=None,
):
    """Build a `Hit` for one pair from a method's root.

    **Arguments:**

    - `hit`: bool, the method found a valid front-facing hit.
    - `t`, `s`: the root (curve parameter on the whole segment, ray parameter in units of
      `|d|`); any finite values on a miss.
    - `kind`: SIDE, CAP0, CAP1 (implicit derivative attached), or FIXED (none).
    - `normal`: optional precomputed normal (methods with their own surface, kind FIXED: it
      carries no derivative); otherwise the swept-circle normal of `normal_mode` (the
      method's `normal` field, "exact" for a method without one: `AbstractMethod.normal_mode`),
      or the cap normal.

    The derivatives of `s`, `t`, `point` and `normal` are those of the implicit function at
    the root (`implicit_root`); `hit_tangents` gives the same from the finished Hit.
    """
    dtype = points.dtype
    zero = jnp.zeros((), dtype)
    kind = jnp.asarray(kind, jnp.int32)
    ts = jnp.stack([jnp.where(hit, t, zero), jnp.where(hit, s, zero)])
    ts = jax.lax.stop_gradient(ts)
    ts = implicit_root(ts, kind, hit, o, d, points, radii)
    t_h, s_h = ts[0], ts[1]
    x = [ok + s_h * dk for ok, dk in zip(_coords(o), _coords(d))]
    n = _hit_normal(points, radii, t_h, x, kind, normal_mode) if normal is None else normal
    x = jnp.stack(x)
    i32 = lambda v, default: jnp.asarray(default if v is None else v, jnp.int32)
    h = Hit(
        hit=hit, s=s_h, t=jnp.clip(t_h, 0, 1), point=x, normal=n,
        iterations=i32(iterations, 0), result=i32(result, 0),
        phantom_steps=i32(phantom_steps, 0), endpoint=i32(endpoint, -1), piece=i32(piece, -1),
        kind=kind,
    )
    return mask_misses(hit, h)


def hit_tangents(hit, kind, t, s, o, d, points, radii, do, dd, dp, dr,
                 normal_mode: str = "exact"):
    """The tangents `(ds, dt, dpoint, dnormal)` of one pair's Hit along `(do, dd, dp, dr)`:
    the derivative `make_hit` attaches, computed from the finished Hit's `hit`, `kind`, `t`
    and `s` (`pj.intersect` runs the kernel on inputs without tangents and attaches this
    outside it: `_api`, "Derivatives").

    The same arithmetic as `make_hit`'s linearization: the implicit derivative of the
    polished root (`_root_tangents`), `point = o + s d`, the normal of `_hit_normal` (a
    method's own normal, kind FIXED, has none); zero on a miss, whose inputs (a bad pair's
    may be NaN) are replaced by `sanitize_pair`'s stand-in before any arithmetic.
    """
    dtype = points.dtype
    zero = jnp.zeros((), dtype)
    o, d, _, _, points, radii = sanitize_pair(~hit, o, d, zero, zero, points, radii)
    kind = jnp.where(hit, kind, FIXED)
    ts = jnp.stack([jnp.where(hit, t, zero), jnp.where(hit, s, zero)])
    dt, ds = _root_tangents(ts, kind, hit, (o, d, points, radii), (do, dd, dp, dr))
    t_h, s_h = ts[0], ts[1]
    x = [ok + s_h * dk for ok, dk in zip(_coords(o), _coords(d))]
    dx = [a + ds * b + s_h * c for a, b, c in zip(_coords(do), _coords(d), _coords(dd))]
    # the normal's derivative where it has one; elsewhere (a miss, a method's own normal,
    # which make_hit never evaluates as a swept normal) at the stand-in's point t = 0,
    # x = its origin, so its coefficients are finite and a reverse pass through the
    # masked lane gives 0, never NaN
    normal_live = hit & (kind != FIXED)
    _, _, _, _, pn, rn = sanitize_pair(~normal_live, o, d, zero, zero, points, radii)
    xn = [jnp.where(normal_live, xk, zero) for xk in x]
    _, dn = jax.jvp(lambda p, r, tt, xx: _hit_normal(p, r, tt, xx, kind, normal_mode),
                    (pn, rn, jnp.where(normal_live, t_h, zero), xn), (dp, dr, dt, dx))
    _, dt = jax.jvp(lambda tt: jnp.clip(tt, 0, 1), (t_h,), (dt,))
    return (jnp.where(hit, ds, zero), jnp.where(hit, dt, zero),
            _where_vector(hit, jnp.stack(dx), zero), _where_vector(normal_live, dn, zero))

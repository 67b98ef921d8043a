"""Public data types: `Curves`, `Rays`, `Hit`, and the result codes `RESULTS`.

Shapes follow CONTRACT.md: control points `(..., 4, 3)`, radius coefficients `(..., 4)`,
ray origins and directions `(..., 3)`. The leading `...` is the batch shape; `intersect`
broadcasts the batch shapes of rays and curves like numpy.

dtype policy: floating arrays keep their dtype (float32 stays float32, float64 stays float64).
Integer or Python-number input is converted to JAX's default float dtype, the one
`jnp.asarray(1.0)` gives. Rays and curves passed to one `intersect` call must share a dtype;
mixing float32 and float64 raises `ValueError` rather than upcasting silently.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int


def _as_float(x, name: str):
    # Under jit/vmap the arguments are tracers; jnp.asarray keeps them as they are.
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        if jnp.issubdtype(x.dtype, jnp.complexfloating):
            raise ValueError(f"{name} must be real, got dtype {x.dtype}")
        x = x.astype(jnp.asarray(1.0).dtype)
    return x


def _check_tail(x, tail: tuple[int, ...], name: str, what: str):
    n = len(tail)
    if x.ndim < n or tuple(x.shape[x.ndim - n :]) != tail:
        raise ValueError(
            f"{name} must have shape (..., {', '.join(map(str, tail))}) ({what}); "
            f"got shape {tuple(x.shape)}"
        )


def _same_dtype(a, b, name_a: str, name_b: str):
    if a.dtype != b.dtype:
        raise ValueError(
            f"{name_a} has dtype {a.dtype} but {name_b} has dtype {b.dtype}; phantom_jax does "
            "not upcast silently: convert one of them explicitly"
        )


class RESULTS:
    """Result codes stored in `Hit.result` (int32), modelled on `optimistix.RESULTS`.

    A miss is not a failure: an ordinary miss has `result == RESULTS.successful`. The other
    codes name why a pair could not be intersected; such a pair always has `hit == False`.
    """

    successful = 0
    nonfinite_input = 1  # NaN or Inf in an origin, direction, control point, radius or tmin/tmax
    zero_direction = 2  # |direction| == 0
    degenerate_curve = 3  # all control points equal, or all radii zero
    negative_radius = 4  # a radius coefficient < 0
    invalid_interval = 5  # tmin > tmax or NaN bounds
    max_iterations = 6  # the iterative method reached its iteration cap without deciding

    _names = {
        0: "successful",
        1: "nonfinite_input",
        2: "zero_direction",
        3: "degenerate_curve",
        4: "negative_radius",
        5: "invalid_interval",
        6: "max_iterations",
    }

    @classmethod
    def describe(cls, code: int) -> str:
        """The name of a result code, e.g. `RESULTS.describe(1) == "nonfinite_input"`."""
        return cls._names.get(int(code), f"unknown({int(code)})")


class Curves(eqx.Module):
    """A batch of cubic Bezier tube segments.

    **Arguments:**

    - `points`: `(..., 4, 3)` Bezier control points $w_0..w_3$ of the centre line $c(t)$.
    - `radii`: `(..., 4)` Bezier coefficients of the radius $r(t)$ (same Bernstein basis).
      The batch shapes of `points` and `radii` must broadcast; both are stored broadcast.

    The surface is the swept circle: the union over $t \\in [0, 1]$ of the circles of radius
    $r(t)$ centred at $c(t)$ in the plane orthogonal to $c'(t)$.
    """

    points: Float[Array, "*batch 4 3"]
    radii: Float[Array, "*batch 4"]

    def __init__(self, points, radii):
        points = _as_float(points, "points")
        radii = _as_float(radii, "radii")
        _check_tail(points, (4, 3), "points", "cubic Bezier control points")
        _check_tail(radii, (4,), "radii", "Bezier radius coefficients")
        _same_dtype(points, radii, "points", "radii")
        try:
            batch = np.broadcast_shapes(points.shape[:-2], radii.shape[:-1])
        except ValueError:
            raise ValueError(
                f"points batch shape {points.shape[:-2]} and radii batch shape "
                f"{radii.shape[:-1]} do not broadcast"
            ) from None
        self.points = jnp.broadcast_to(points, batch + (4, 3))
        self.radii = jnp.broadcast_to(radii, batch + (4,))

    @property
    def shape(self) -> tuple[int, ...]:
        """The batch shape."""
        return tuple(self.points.shape[:-2])

    @property
    def dtype(self):
        return self.points.dtype

    def __getitem__(self, index) -> "Curves":
        return Curves(self.points[index], self.radii[index])

    def __len__(self) -> int:
        if not self.shape:
            raise TypeError("len() of a single (unbatched) curve")
        return self.shape[0]

    # -- constructors for other bases ----------------------------------------------------

    @classmethod
    def from_linear_radius(cls, points, r0, r1) -> "Curves":
        """Cubic Bezier centre line with a radius varying linearly in $t$ from `r0` to `r1`.

        The linear radius in Bernstein form has coefficients
        $(r_0, (2r_0 + r_1)/3, (r_0 + 2r_1)/3, r_1)$.
        """
        points = _as_float(points, "points")
        r0 = jnp.asarray(r0, points.dtype)
        r1 = jnp.asarray(r1, points.dtype)
        radii = jnp.stack([r0, (2 * r0 + r1) / 3, (r0 + 2 * r1) / 3, r1], axis=-1)
        return cls(points, radii)

    @classmethod
    def from_bspline(cls, points, radii) -> "Curves":
        """Uniform cubic B-spline strands, converted to Bezier segments.

        **Arguments:**

        - `points`: `(..., n, 3)` B-spline control points of a strand, `n >= 4`.
        - `radii`: `(..., n)` B-spline radius coefficients (or a scalar / `(...)` constant).

        **Returns:** `Curves` of batch shape `(..., n - 3)`: segment `i` is spanned by control
        points `i..i+3` (the Mitsuba / Embree convention), so a strand of `n` points gives
        `n - 3` segments that join with $C^2$ continuity.
        """
        return cls._from_strand(points, radii, _BSPLINE_TO_BEZIER, "from_bspline")

    @classmethod
    def from_catmull_rom(cls, points, radii) -> "Curves":
        """Uniform Catmull-Rom strands, converted to Bezier segments.

        **Arguments:**

        - `points`: `(..., n, 3)` points the strand passes through, `n >= 4`.
        - `radii`: `(..., n)` radii at those points (or a scalar / `(...)` constant).

        **Returns:** `Curves` of batch shape `(..., n - 3)`: segment `i` runs from point
        `i + 1` to point `i + 2` with tangents $(p_{i+2} - p_i)/2$ and $(p_{i+3} - p_{i+1})/2$
        ($C^1$ joins). Radii use the same basis.
        """
        return cls._from_strand(points, radii, _CATMULL_ROM_TO_BEZIER, "from_catmull_rom")

    @classmethod
    def _from_strand(cls, points, radii, basis: np.ndarray, who: str) -> "Curves":
        points = _as_float(points, "points")
        if points.ndim < 2 or points.shape[-1] != 3 or points.shape[-2] < 4:
            raise ValueError(
                f"{who}: points must have shape (..., n, 3) with n >= 4; got {points.shape}"
            )
        n = points.shape[-2]
        radii = _as_float(radii, "radii")
        if radii.ndim == 0 or radii.shape[-1] != n:
            # a constant radius per strand (or overall)
            radii = jnp.broadcast_to(radii[..., None], radii.shape + (n,))
        _same_dtype(points, radii, "points", "radii")
        # windows of 4 consecutive control points: (..., n-3, 4, 3)
        idx = np.arange(n - 3)[:, None] + np.arange(4)[None, :]
        m = jnp.asarray(basis, points.dtype)
        seg_p = jnp.einsum("ij,...sjk->...sik", m, points[..., idx, :])
        seg_r = jnp.einsum("ij,...sj->...si", m, radii[..., idx])
        return cls(seg_p, seg_r)


# Rows: Bezier control points as combinations of the 4 basis control points of one segment.
_BSPLINE_TO_BEZIER = np.array(
    [[1, 4, 1, 0], [0, 4, 2, 0], [0, 2, 4, 0], [0, 1, 4, 1]], dtype=np.float64
) / 6.0
_CATMULL_ROM_TO_BEZIER = np.array(
    [[0, 6, 0, 0], [-1, 6, 1, 0], [0, 1, 6, -1], [0, 0, 6, 0]], dtype=np.float64
) / 6.0


class Rays(eqx.Module):
    """A batch of rays $o + s\\,d$ with $t_{min} < s < t_{max}$.

    **Arguments:**

    - `origins`: `(..., 3)`.
    - `directions`: `(..., 3)`, need not be unit length; `s` is measured in units of
      `|direction|`.
    - `tmin`, `tmax`: scalars or arrays broadcasting to the batch shape.
    """

    origins: Float[Array, "*batch 3"]
    directions: Float[Array, "*batch 3"]
    tmin: Float[Array, "*batch"]
    tmax: Float[Array, "*batch"]

    def __init__(self, origins, directions, tmin=0.0, tmax=math.inf):
        origins = _as_float(origins, "origins")
        directions = _as_float(directions, "directions")
        _check_tail(origins, (3,), "origins", "ray origins")
        _check_tail(directions, (3,), "directions", "ray directions")
        _same_dtype(origins, directions, "origins", "directions")
        dtype = origins.dtype
        tmin = jnp.asarray(tmin)
        tmax = jnp.asarray(tmax)
        for name, v in (("tmin", tmin), ("tmax", tmax)):
            if jnp.issubdtype(v.dtype, jnp.floating) and v.dtype != dtype and v.ndim > 0:
                raise ValueError(f"{name} has dtype {v.dtype} but origins have dtype {dtype}")
        tmin = tmin.astype(dtype)
        tmax = tmax.astype(dtype)
        try:
            batch = np.broadcast_shapes(
                origins.shape[:-1], directions.shape[:-1], tmin.shape, tmax.shape
            )
        except ValueError:
            raise ValueError(
                f"origins {origins.shape}, directions {directions.shape}, tmin {tmin.shape} "
                f"and tmax {tmax.shape} do not broadcast to one batch shape"
            ) from None
        self.origins = jnp.broadcast_to(origins, batch + (3,))
        self.directions = jnp.broadcast_to(directions, batch + (3,))
        self.tmin = jnp.broadcast_to(tmin, batch)
        self.tmax = jnp.broadcast_to(tmax, batch)

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.origins.shape[:-1])

    @property
    def dtype(self):
        return self.origins.dtype

    def __getitem__(self, index) -> "Rays":
        return Rays(self.origins[index], self.directions[index], self.tmin[index], self.tmax[index])

    def __len__(self) -> int:
        if not self.shape:
            raise TypeError("len() of a single (unbatched) ray")
        return self.shape[0]


class Hit(eqx.Module):
    """The answer for each ray/curve pair (fields as in CONTRACT.md, plus statistics).

    - `hit`: bool, a front-facing hit with `tmin < s < tmax`.
    - `s`: ray parameter, `point = origin + s * direction`; `+inf` on a miss.
    - `t`: curve parameter in `[0, 1]` (0 on a miss).
    - `point`, `normal`: `(..., 3)`; the unit outward normal. Zeros on a miss.
    - `iterations`: int32, root-finding iterations spent on the pair (for "phantom": ray-cone
      evaluations; for "exact": isolation steps plus polishing steps).
    - `result`: int32, `RESULTS.successful` or a failure code (then `hit` is False).
    - `phantom_steps`: int32, how many of the iterations were phantom (det <= 0) steps.
      0 for methods that have none.
    - `endpoint`: int32, for "phantom" which start succeeded: 0 = the start at the nearer end
      of the piece, 1 = the restart from the other end, -1 = no hit. -1 for other methods.
    - `piece`: int32, index of the pre-split piece (or linear segment) that gave the hit,
      -1 on a miss.
    - `kind`: int32, inside the library only (`make_hit` sets it, `pj.intersect` and
      `pj.trace` return `None`): the surface of the hit, 0 the swept circle's side, 1 the
      flat cap at t = 0, 2 the cap at t = 1, 3 a method's own surface (cylinders,
      linearized: no implicit derivative), -1 on a miss. `pj.intersect` attaches the
      derivative of a hit from it (`_geometry.hit_tangents`, `_api` "Derivatives").
    - `curve`: int32, set by `pj.trace` only: the index of the curve hit in the scene's
      curves, -1 on a miss. `None` (not a pytree leaf) everywhere else.
    """

    hit: Bool[Array, "*batch"]
    s: Float[Array, "*batch"]
    t: Float[Array, "*batch"]
    point: Float[Array, "*batch 3"]
    normal: Float[Array, "*batch 3"]
    iterations: Int[Array, "*batch"]
    result: Int[Array, "*batch"]
    phantom_steps: Int[Array, "*batch"]
    endpoint: Int[Array, "*batch"]
    piece: Int[Array, "*batch"]
    kind: Int[Array, "*batch"] | None = None
    # `pj.trace` only: int32 index of the curve hit in the scene's curves, -1 on a miss.
    # None (no pytree leaf) for `pj.intersect`, so existing constructions keep working.
    curve: Int[Array, "*batch"] | None = None

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.hit.shape)


def without_kind(h: Hit) -> Hit:
    """`h` without its `kind` (the Hits `pj.intersect` and `pj.trace` return have none)."""
    return dataclasses.replace(h, kind=None)


# --- miss placeholders (the one definition: `intersect`, `make_hit` and `trace` use them) ---


def miss_hit(shape, dtype) -> Hit:
    """A `Hit` of batch shape `shape` in which every pair is a miss: `hit=False`, `s=+inf`,
    `t`, `point`, `normal` zero, `endpoint = piece = kind = -1`, statistics zero."""
    shape = tuple(shape)
    z = lambda *tail: jnp.zeros(shape + tail, dtype)
    i = lambda v: jnp.full(shape, v, jnp.int32)
    return Hit(
        hit=jnp.zeros(shape, bool), s=jnp.full(shape, jnp.inf, dtype), t=z(), point=z(3),
        normal=z(3), iterations=i(0), result=i(0), phantom_steps=i(0), endpoint=i(-1),
        piece=i(-1), kind=i(-1),
    )


def _where_vector(keep, v, zero):
    """`jnp.where(keep, v, zero)` for one pair's `(3,)` vector, per coordinate (a scalar
    `keep` against a vector made XLA transpose the batch-last lanes under vmap)."""
    if v.ndim != 1:
        return jnp.where(keep, v, zero)
    return jnp.stack([jnp.where(keep, v[k], zero) for k in range(v.shape[0])])


def mask_misses(keep, h: Hit) -> Hit:
    """`h` where `keep`, the miss placeholders of `miss_hit` elsewhere, for ONE pair (`keep` a
    scalar; vmap it for a batch). The answer fields (`hit`, `s`, `t`, `point`, `normal`,
    `endpoint`, `piece`, and `kind` and `curve` when present) are replaced; the statistics
    (`iterations`, `result`, `phantom_steps`) are kept."""
    dtype = h.s.dtype
    zero = jnp.zeros((), dtype)
    i32 = lambda x, v: jnp.where(keep, x, v).astype(jnp.int32)
    fields = dict(
        hit=h.hit & keep,
        s=jnp.where(keep, h.s, jnp.asarray(jnp.inf, dtype)),
        t=jnp.where(keep, h.t, zero).astype(dtype),
        point=_where_vector(keep, h.point, zero).astype(dtype),
        normal=_where_vector(keep, h.normal, zero).astype(dtype),
        endpoint=i32(h.endpoint, -1),
        piece=i32(h.piece, -1),
    )
    for name in ("kind", "curve"):
        if getattr(h, name, None) is not None:
            fields[name] = i32(getattr(h, name), -1)
    return dataclasses.replace(h, **fields)

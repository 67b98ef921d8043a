"""The ray-centric frame: the one preamble every method runs, plus two small helpers that
every method shares (a unit vector with a fallback, the flat end-cap crossing).

Reference: A. Reshetov and D. Luebke, "Phantom Ray-Hair Intersector", HPG 2018, Sec. 4 (the
ray-centric coordinates); A. Reshetov, HPG 2017 (the same frame for the Budan / CPA
intersector); T. Duff et al., "Building an Orthonormal Basis, Revisited", JCGT 6(1), 2017.

The frame
---------
Translate the ray origin to 0 and rotate the unit direction $\\hat d = d / |d|$ to $+z$:
the ray becomes the $z$ axis and a point's $z$ is its distance along the unit ray ("depth").
The rotation's rows are $(e_1, e_2, \\hat d)$ with $(e_1, e_2)$ from Duff et al.'s branch-free
basis. A ray parameter $s$ (in units of $|d|$, as `Hit.s`) is the depth $s |d|$, so the ray
interval $(t_{min}, t_{max})$ becomes the depth interval `(zmin, zmax) = (tmin |d|, tmax |d|)`.

`ray_frame(o, d, tmin, tmax, points, radii) -> RayFrame` computes, once per pair:

- `rotation` `(3, 3)`: rows $e_1, e_2, \\hat d$; `RayFrame.to_world(v)` turns a ray-frame
  vector (a normal) back into world coordinates.
- `dlen`: $|d|$; `points` `(4, 3)`: the control points in the frame, `(p - o) R^T`;
  `radii` `(4,)`: the radius coefficients (unchanged by a rigid motion);
- `zmin`, `zmax`: the ray interval as depths; `rmax`: the largest radius coefficient (a
  bound on $r(t)$ by the convex-hull property);
- `size`: $\\max |q_{ij}| + r_{max}$, the length scale of the pair in the frame: tolerances
  that compare lengths use it (roundoff of a coordinate is ~ eps * size);
- `tiny`: $(\\epsilon\\,\\mathrm{size})^2 + \\mathrm{finfo.tiny}$, the squared length below
  which a vector (a tangent, an axis) counts as zero. The `finfo.tiny` term keeps it
  positive for a curve at the origin.

The arithmetic is the one every method used before this module existed (same operations, same
order), so moving a method onto it leaves its answers bit-identical.

The stop_gradient policy (one, for every method)
------------------------------------------------
`ray_frame` applies `jax.lax.stop_gradient` to all six inputs before anything else, so the
frame, and every iteration that runs on it, carries no tangents: under `jax.jvp` /
`jax.jacfwd` nothing is propagated through the search, and reverse mode never has to
transpose a while loop. Derivatives are re-attached at the converged root by the implicit
function theorem (`_geometry.make_hit` -> `_geometry.implicit_root`), which takes the
caller's original, differentiable `o, d, points, radii`. A method whose surface is not the
swept circle (kind FIXED) gets no derivative of `s` and `t` at all, as before; only
`point = o + s d` moves with `o` and `d` there.

Shared helpers
--------------
- `unit(v, fallback)`: $v / |v|$, or `fallback` (default zeros) where $|v| = 0$, with the
  double-`where` so that no NaN (value or gradient) can come out.
- `flat_cap(center, axis, radius, outward, cull)`: the crossing of the ray with a flat disk
  (an end cap). It is returned as the offset $u = \\sigma - c_z$ of the crossing's depth from
  the disk centre's depth, $u = (c_x a_x + c_y a_y) / a_z$, and the disk test
  $c_x^2 + c_y^2 + u^2 \\le r^2$ uses $u$, not $\\sigma$: $c_z$ drops out, so a cap far along
  the ray costs no precision (the same reason $z$ drops out of exact's $G$). The caller adds
  its own $c_z$ (in its own units). The axis need not be unit length.
- `box_misses(frame)`: the ray-space bounding box of the control points, padded by `rmax`,
  does not contain the ray within `(zmin, zmax)` (the test a BVH leaf would make; most
  random pairs fail it, and a culled lane costs nothing more).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp

from . import _lanes as lanes


def orthonormal_basis(n):
    """Two unit vectors completing unit `n` to a right-handed orthonormal frame.

    Duff et al., "Building an Orthonormal Basis, Revisited", JCGT 6(1), 2017 (branch-free,
    continuous except on the plane n.z = 0 crossing, and exact at n = +-z).
    """
    sign = jnp.where(n[2] >= 0, 1.0, -1.0).astype(n.dtype)
    a = -1.0 / (sign + n[2])
    b = n[0] * n[1] * a
    e1 = jnp.stack([1.0 + sign * n[0] * n[0] * a, sign * b, -sign * n[0]])
    e2 = jnp.stack([b, sign + n[1] * n[1] * a, -n[1]])
    return e1, e2


def frame_scalars(o, d, points):
    """The frame as nested tuples of scalars: `(rows, dlen, q)` with `rows` the rotation's
    rows `(e1, e2, d / |d|)` (3 tuples of 3), `q` the control points in the frame (4 tuples
    of 3). The same arithmetic as `rotation` / `ray_frame`, which stack these; kernels that
    vmap into structure-of-arrays use the scalars directly (a stacked per-lane `(4, 3)` array
    costs layout copies on XLA CPU). Not stopped: `ray_frame` applies the gradient policy.
    """
    dlen = jnp.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    inv = jnp.where(dlen > 0, dlen, 1)
    n = (d[0] / inv, d[1] / inv, d[2] / inv)
    sign = jnp.where(n[2] >= 0, 1.0, -1.0).astype(d.dtype)
    a = -1.0 / (sign + n[2])
    b = n[0] * n[1] * a
    e1 = (1.0 + sign * n[0] * n[0] * a, sign * b, -sign * n[0])
    e2 = (b, sign + n[1] * n[1] * a, -n[1])
    rows = (e1, e2, n)
    q = tuple(
        tuple(
            (points[i, 0] - o[0]) * r[0] + (points[i, 1] - o[1]) * r[1] + (points[i, 2] - o[2]) * r[2]
            for r in rows
        )
        for i in range(4)
    )
    return rows, dlen, q


def rotation(d):
    """The rotation to the ray-centric frame, rows `(e1, e2, d / |d|)`, and `|d|`.

    (Not stopped: `ray_frame` is the entry point that applies the gradient policy.)
    """
    rows, dlen, _ = frame_scalars(jnp.zeros_like(d), d, jnp.zeros((4, 3), d.dtype))
    return jnp.stack([jnp.stack(r) for r in rows]), dlen


class RayFrame(eqx.Module):
    """One pair in the ray-centric frame (see the module docstring for every field)."""

    rotation: jax.Array  # (3, 3): rows e1, e2, d / |d|
    dlen: jax.Array  # |d|
    points: jax.Array  # (4, 3) control points in the frame
    radii: jax.Array  # (4,) radius coefficients
    zmin: jax.Array  # tmin * |d|
    zmax: jax.Array  # tmax * |d|
    rmax: jax.Array  # max radius coefficient
    size: jax.Array  # max |points| + rmax
    tiny: jax.Array  # (eps * size)^2 + finfo.tiny

    def to_world(self, v):
        """A ray-frame vector `(3,)` in world coordinates (`v @ rotation`)."""
        return v @ self.rotation


def ray_frame(o, d, tmin, tmax, points, radii) -> RayFrame:
    """The ray-centric frame of one pair, with the gradient policy of the module docstring.

    **Arguments:** `o`, `d` `(3,)`; `tmin`, `tmax` `()` in units of `|d|`; `points`
    `(4, 3)`; `radii` `(4,)`.

    **Returns:** a `RayFrame` (all fields constant under differentiation).
    """
    o, d, tmin, tmax, points, radii = jax.lax.stop_gradient((o, d, tmin, tmax, points, radii))
    dtype = points.dtype
    rows, dlen, q = frame_scalars(o, d, points)
    rot = jnp.stack([jnp.stack(r) for r in rows])
    q = jnp.stack([jnp.stack(p) for p in q])
    rmax = lanes.amax(radii)
    size = lanes.amax(jnp.abs(q)) + rmax
    tiny = jnp.square(jnp.finfo(dtype).eps * size) + jnp.finfo(dtype).tiny
    return RayFrame(
        rotation=rot,
        dlen=dlen,
        points=q,
        radii=radii,
        zmin=tmin * dlen,
        zmax=tmax * dlen,
        rmax=rmax,
        size=size,
        tiny=tiny,
    )


def box_misses(frame: RayFrame):
    """True where the ray (the z axis within `(zmin, zmax)`) misses the ray-space box of the
    control points padded by `rmax`. Written so that NaN counts as a miss."""
    return box_misses_scalars(frame.points, frame.rmax, frame.zmin, frame.zmax)


def box_misses_scalars(q, rmax, zmin, zmax):
    """`box_misses` on the fields themselves: `q` the 4 ray-frame control points as a `(4, 3)`
    array or the nested tuples of `frame_scalars` (`q[i][j]`, point i, coordinate j)."""
    lo = [functools.reduce(jnp.minimum, [q[i][j] for i in range(4)]) - rmax for j in range(3)]
    hi = [functools.reduce(jnp.maximum, [q[i][j] for i in range(4)]) + rmax for j in range(3)]
    inside = (
        (lo[0] <= 0) & (hi[0] >= 0) & (lo[1] <= 0) & (hi[1] >= 0) & (hi[2] > zmin) & (lo[2] < zmax)
    )
    return ~inside


def unit(v, fallback=None):
    """`v / |v|` along the last axis, or `fallback` (zeros by default) where `|v| = 0`.

    `v` may also be a list of per-lane coordinates (`_geometry`'s layout); the result is then
    a list too. No NaN in the value or the gradient (the denominator is replaced before
    dividing).
    """
    if isinstance(v, (list, tuple)):
        n2 = lanes.dot(v, v)
        ok = n2 > 0
        root = jnp.sqrt(jnp.where(ok, n2, 1))
        fallback = [jnp.zeros_like(x) for x in v] if fallback is None else fallback
        return [jnp.where(ok, x / root, f) for x, f in zip(v, fallback)]
    n2 = functools.reduce(jnp.add, [v[..., i] * v[..., i] for i in range(v.shape[-1])])
    if v.ndim > 1:  # a single vector (one lane) keeps n2 a scalar: under vmap a (1,) axis
        n2 = n2[..., None]  # made XLA transpose (B, 1, 3) intermediates
    ok = n2 > 0
    if fallback is None:
        fallback = jnp.zeros_like(v)
    return jnp.where(ok, v / jnp.sqrt(jnp.where(ok, n2, 1)), fallback)


def flat_cap(center, axis, radius, *, outward: int, cull: bool):
    """The crossing of the ray (the +z axis) with a flat disk, in the ray-centric frame.

    **Arguments:**

    - `center`: `(3,)` the disk's centre (ray frame); `axis`: `(3,)` its normal direction
      (any nonzero length); `radius`: the disk's radius.
    - `outward`: static `+1` when the outward normal is `+axis`, `-1` when it is `-axis`
      (the cap at $t = 0$ of a curve has outward normal $-c'(0)$, at $t = 1$ $+c'(1)$).
    - `cull`: static; also require the outward normal to face the ray (its z < 0).

    **Returns:** `(ok, u)`: whether the ray crosses the disk (a ray in the disk's plane
    never does), and the crossing's depth relative to the centre, $u = \\sigma - c_z$ (a
    finite placeholder where not `ok`). The crossing's depth is `center[2] + u`.
    """
    cx, cy = center[0], center[1]
    az = axis[2]
    ok_den = az != 0
    u = (cx * axis[0] + cy * axis[1]) / jnp.where(ok_den, az, 1)
    inside = cx * cx + cy * cy + u * u <= radius * radius
    ok = ok_den & inside
    if cull:
        ok = ok & ((az > 0) if outward < 0 else (az < 0))
    return ok, u

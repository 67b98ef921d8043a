"""Strands as triangles: tessellation and a watertight ray-triangle intersector.

The paper's headline (Reshetov and Luebke 2018, abstract) is that the phantom intersector
runs at about two-thirds of the speed of ray-triangle intersection. To measure that claim
on the same strands, rays and execution model, this module turns `pj.Curves` into triangle
meshes the way renderers do and intersects rays with them in the same primitive-generic BVH
that `pj.trace` uses for curves (`phantom_jax._scene`).

Tessellations
-------------
- `ribbons(curves, eye, segments=4)`: camera-facing ribbons, the usual renderer stand-in for
  thin hair (pbrt's and Cycles' "flat" curves): each curve is sampled at `segments + 1`
  uniform parameters $t_j$; at each sample the ribbon spans $c(t_j) \\pm r(t_j)\\, w_j$ with
  $w_j = \\widehat{c'(t_j) \\times (e - c(t_j))}$ ($e$ the eye), so it faces the camera; two
  triangles per sub-segment, `2 (segments + 1)` vertices and `2 segments` triangles per curve.
  Ribbons are two-sided (trace them with `cull_backfaces=False`, as renderers do).
- `tubes(curves, sides=6, segments=4)`: closed tube meshes of `sides` sides: rings of
  `sides` vertices ON the circle of radius $r(t_j)$ (an inscribed polygon, so the flat faces
  lie up to $r (1 - \\cos(\\pi/k))$ inside the swept surface) in a rotation-minimising frame
  (double reflection, Wang et al. 2008) carried along each curve; `sides (segments + 1)`
  vertices and `2 sides segments` triangles per curve, oriented with outward normals so back
  faces can be culled like the tubes. Rings are not shared between consecutive curves of a
  strand (each curve starts its own frame), so a strand's mesh may have hairline cracks at
  curve joints; within one curve the mesh is closed around its axis and shares every vertex.
  No end caps (the curve surface has none either).

Every triangle remembers the curve it came from (`Triangles.source`).

The intersector: the watertight test of Woop, Benthin and Wald (JCGT 2013)
---------------------------------------------------------------------------
Per ray: permute the axes so the largest |d| component is z (swapping x and y when
$d_z < 0$ to keep the winding), shear so the ray is the +z axis through the origin. Per
triangle: translate the vertices by the origin and shear them; the 2D edge functions
$U, V, W$ (signed areas seen from the ray) decide the hit: all $\\ge 0$ or all $\\le 0$;
$\\det = U + V + W \\ne 0$; depth $s = (U A_z + V B_z + W C_z) / \\det$ in `(tmin, tmax)`.
Watertightness comes from evaluating the edge function of a shared edge from the SAME
transformed vertex values in both triangles, so the two signs are exact negations.

Departure (deliberate): the paper relies on $a b - c d$ being antisymmetric in floating
point. XLA on CPU contracts products into fused multiply-adds (measured: `a*b - c*d` and
`c*d - a*b` differ in 1/3 of float32 lanes), which breaks that. Here each edge function is
evaluated with its two vertices in a canonical order (lexicographic on their sheared
$(x, y)$), and negated when the triangle lists them the other way: the same inputs through
the same instructions give the same bits, with or without FMA. The paper's float64
fall-back for edge functions that are exactly 0 is not done (as in Embree): an edge hit
exactly counts for both triangles, which keeps the mesh watertight and may report the same
depth twice. Back faces: a triangle's front is where its geometric normal
$(v_1 - v_0) \\times (v_2 - v_0)$ points; with `cull_backfaces=True` only rays with
$d \\cdot n < 0$ hit.

Memory (`Triangles.nbytes`, `curve_nbytes`): an indexed mesh stores 3 floats per vertex and
3 int32 per triangle (+ 1 int32 source curve); the curves store 16 floats per segment (12
control-point coordinates, 4 radius coefficients). The BVH over either adds its nodes
(counted by the scene code).

References: S. Woop, C. Benthin, I. Wald, "Watertight Ray/Triangle Intersection", JCGT 2(1),
2013; W. Wang, B. Juettler, D. Zheng, Y. Liu, "Computation of rotation minimizing frames",
ACM TOG 27(1), 2008.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from . import _bezier as bz
from ._frame import unit
from ._types import Curves, Rays


class Triangles(eqx.Module):
    """An indexed triangle mesh.

    **Arguments:**

    - `vertices`: `(V, 3)` float.
    - `faces`: `(F, 3)` int32 vertex indices, counter-clockwise seen from the front.
    - `source`: `(F,)` int32, the curve each triangle was made from (-1 if none).
    """

    vertices: Float[Array, "V 3"]
    faces: Int[Array, "F 3"]
    source: Int[Array, " F"]

    def __init__(self, vertices, faces, source=None):
        vertices = jnp.asarray(vertices)
        faces = jnp.asarray(faces, jnp.int32)
        if vertices.ndim != 2 or vertices.shape[-1] != 3:
            raise ValueError(f"vertices must have shape (V, 3); got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[-1] != 3:
            raise ValueError(f"faces must have shape (F, 3); got {faces.shape}")
        if source is None:
            source = jnp.full(faces.shape[:1], -1, jnp.int32)
        self.vertices = vertices
        self.faces = faces
        self.source = jnp.asarray(source, jnp.int32)

    @property
    def n_triangles(self) -> int:
        return int(self.faces.shape[0])

    def corners(self):
        """`(F, 3, 3)`: the three vertices of every triangle."""
        return self.vertices[self.faces]

    def bounds(self):
        """`(lo, hi)`, each `(F, 3)`: the axis-aligned box of every triangle."""
        c = self.corners()
        return c.min(axis=1), c.max(axis=1)

    @property
    def nbytes(self) -> int:
        """Bytes of the indexed mesh: vertices, faces and source indices."""
        return int(self.vertices.size * self.vertices.dtype.itemsize + self.faces.size * 4
                   + self.source.size * 4)


def curve_nbytes(curves: Curves) -> int:
    """Bytes of the curves themselves: 12 control-point coordinates and 4 radii per segment."""
    return int(curves.points.size * curves.points.dtype.itemsize
               + curves.radii.size * curves.radii.dtype.itemsize)


# --- tessellation --------------------------------------------------------------------------


def _samples(curves: Curves, segments: int):
    """Centre, unit tangent and radius at `segments + 1` uniform t per curve: `(M, n+1, 3)`,
    `(M, n+1, 3)`, `(M, n+1)`."""
    if not isinstance(curves, Curves) or len(curves.shape) != 1:
        raise ValueError("curves must be a pj.Curves of shape (M,)")
    if int(segments) < 1:
        raise ValueError(f"segments must be >= 1, got {segments}")
    dtype = curves.dtype
    t = jnp.linspace(0.0, 1.0, int(segments) + 1, dtype=dtype)
    w = jnp.moveaxis(curves.points, (-2, -1), (0, 1))  # (4, 3, M)
    rw = jnp.moveaxis(curves.radii, -1, 0)  # (4, M)
    c = jax.vmap(lambda tt: bz.cubic_eval(w, tt))(t)  # (n+1, 3, M)
    dw = 3.0 * (w[1:] - w[:-1])  # quadratic derivative control points
    dc = jax.vmap(lambda tt: _quad_eval(dw, tt))(t)
    r = jax.vmap(lambda tt: bz.cubic_eval(rw, tt))(t)  # (n+1, M)
    # a zero end tangent (repeated control points): use the chord
    chord = (w[3] - w[0])[None]
    dc = jnp.where(jnp.sum(dc * dc, axis=1, keepdims=True) > 0, dc, chord)
    tan = dc / jnp.maximum(jnp.linalg.norm(dc, axis=1, keepdims=True), jnp.finfo(dtype).tiny)
    return (jnp.moveaxis(c, (0, 1), (1, 2)), jnp.moveaxis(tan, (0, 1), (1, 2)),
            jnp.moveaxis(r, 0, 1))


def _quad_eval(w, t):
    s = 1 - t
    return s * s * w[0] + 2 * s * t * w[1] + t * t * w[2]


def ribbons(curves: Curves, eye, segments: int = 4) -> Triangles:
    """Camera-facing ribbons of width $2 r(t)$ (see the module docstring).

    **Arguments:**

    - `curves`: `pj.Curves` of shape `(M,)`.
    - `eye`: `(3,)` the camera position the ribbons face.
    - `segments`: sub-segments per curve (static int).

    **Returns:** `Triangles` with `2 M (segments + 1)` vertices and `2 M segments` faces,
    front faces towards `eye`.
    """
    if not isinstance(curves, Curves) or len(curves.shape) != 1:
        raise ValueError("curves must be a pj.Curves of shape (M,)")
    if int(segments) < 1:
        raise ValueError(f"segments must be >= 1, got {segments}")
    m, n1 = curves.shape[0], int(segments) + 1
    verts = _ribbon_vertices(curves, jnp.asarray(eye, curves.dtype), int(segments))
    j = np.arange(segments)
    base = (np.arange(m)[:, None] * n1 + j[None, :]) * 2  # index of L_j of curve i
    L0, R0, L1, R1 = base, base + 1, base + 2, base + 3
    # (L_j, L_{j+1}, R_j) has its normal along +view (towards the eye)
    f = np.stack([np.stack([L0, L1, R0], -1), np.stack([R0, L1, R1], -1)], axis=2)
    source = np.repeat(np.arange(m), 2 * segments)
    return Triangles(verts, f.reshape(-1, 3), source)


@eqx.filter_jit
def _ribbon_vertices(curves, eye, segments):
    """Ribbon vertices, `(2 M (segments + 1), 3)`."""
    c, tan, r = _samples(curves, segments)
    m, n1 = r.shape
    view = eye - c
    w = jnp.cross(tan, view)
    # a sample seen exactly along its tangent: any direction orthogonal to the tangent
    fallback = jnp.cross(tan, jnp.where(jnp.abs(tan[..., :1]) < 0.9, jnp.array([1.0, 0, 0], c.dtype),
                                        jnp.array([0, 1.0, 0], c.dtype)))
    w = unit(jnp.where(jnp.linalg.norm(w, axis=-1, keepdims=True) > 0, w, fallback))
    left = c + r[..., None] * w
    right = c - r[..., None] * w
    return jnp.stack([left, right], axis=2).reshape(m * n1 * 2, 3)  # (M, n+1, 2) -> flat


def tubes(curves: Curves, sides: int = 6, segments: int = 4) -> Triangles:
    """Closed `sides`-gon tube meshes around each curve (see the module docstring).

    **Arguments:**

    - `curves`: `pj.Curves` of shape `(M,)`.
    - `sides`: vertices per ring, `k >= 3` (static int).
    - `segments`: sub-segments per curve (static int).

    **Returns:** `Triangles` with `M sides (segments + 1)` vertices and `2 M sides segments`
    faces, outward normals.
    """
    k = int(sides)
    if k < 3:
        raise ValueError(f"sides must be >= 3, got {sides}")
    if not isinstance(curves, Curves) or len(curves.shape) != 1:
        raise ValueError("curves must be a pj.Curves of shape (M,)")
    if int(segments) < 1:
        raise ValueError(f"segments must be >= 1, got {segments}")
    m, n1 = curves.shape[0], int(segments) + 1
    verts = _tube_vertices(curves, k, int(segments))
    jj = np.arange(segments)[:, None]
    ii = np.arange(k)[None, :]
    a = jj * k + ii
    b = jj * k + (ii + 1) % k
    cc = (jj + 1) * k + ii
    d = (jj + 1) * k + (ii + 1) % k
    f = np.stack([np.stack([a, b, cc], -1), np.stack([b, d, cc], -1)], axis=2)  # (n, k, 2, 3)
    f = f.reshape(1, -1, 3) + (np.arange(m) * n1 * k)[:, None, None]
    source = np.repeat(np.arange(m), 2 * k * segments)
    return Triangles(verts, f.reshape(-1, 3), source)


@eqx.filter_jit
def _tube_vertices(curves, k, segments):
    """Ring vertices, `(M sides (segments + 1), 3)`."""
    c, tan, r = _samples(curves, segments)
    m, n1 = r.shape
    dtype = c.dtype
    # first frame vector: orthogonal to the first tangent, away from its largest axis
    t0 = tan[:, 0]
    ax = jnp.where(jnp.abs(t0[:, :1]) < 0.9, jnp.array([1.0, 0, 0], dtype), jnp.array([0, 1.0, 0], dtype))
    u = unit(jnp.cross(t0, ax))
    us = [u]
    for j in range(1, n1):  # double reflection (Wang et al. 2008), n+1 is small
        v1 = c[:, j] - c[:, j - 1]
        c1 = jnp.sum(v1 * v1, -1, keepdims=True)
        c1 = jnp.where(c1 > 0, c1, 1)
        uL = u - (2 / c1) * jnp.sum(v1 * u, -1, keepdims=True) * v1
        tL = tan[:, j - 1] - (2 / c1) * jnp.sum(v1 * tan[:, j - 1], -1, keepdims=True) * v1
        v2 = tan[:, j] - tL
        c2 = jnp.sum(v2 * v2, -1, keepdims=True)
        c2 = jnp.where(c2 > 0, c2, 1)
        u = uL - (2 / c2) * jnp.sum(v2 * uL, -1, keepdims=True) * v2
        u = unit(u - jnp.sum(u * tan[:, j], -1, keepdims=True) * tan[:, j])
        us.append(u)
    u = jnp.stack(us, axis=1)  # (M, n+1, 3)
    v = jnp.cross(tan, u)
    th = jnp.asarray(2 * np.pi * np.arange(k) / k, dtype)
    ring = (jnp.cos(th)[:, None] * u[:, :, None, :] + jnp.sin(th)[:, None] * v[:, :, None, :])
    return (c[:, :, None, :] + r[:, :, None, None] * ring).reshape(m * n1 * k, 3)


# --- the watertight intersector ------------------------------------------------------------


def _pick(v, k):
    """`v[k]` per lane for `v` `(3, B)` and `k` `(B,)` in {0, 1, 2}."""
    return jnp.where(k == 0, v[0], jnp.where(k == 1, v[1], v[2]))


def _edge(px, py, qx, qy):
    """The 2D cross product $p_x q_y - p_y q_x$, antisymmetric in (p, q) bit for bit: the
    pair is evaluated in a canonical order (see the module docstring)."""
    swap = (px > qx) | ((px == qx) & (py > qy))
    ax, ay = jnp.where(swap, qx, px), jnp.where(swap, qy, py)
    bx, by = jnp.where(swap, px, qx), jnp.where(swap, py, qy)
    e = ax * by - ay * bx
    return jnp.where(swap, -e, e)


@eqx.filter_jit
def ray_triangle(o, d, tmin, tmax, v0, v1, v2, cull_backfaces: bool = True):
    """Watertight ray-triangle test (Woop, Benthin, Wald 2013) on a batch-minor batch.

    **Arguments:**

    - `o`, `d`: `(3, B)` ray origins and directions (any length).
    - `tmin`, `tmax`: `(B,)`.
    - `v0`, `v1`, `v2`: `(3, B)` triangle vertices.
    - `cull_backfaces`: only rays hitting the front ($d \\cdot n < 0$) count.

    **Returns:** `(hit, s, b1, b2)`, each `(B,)`: a hit with `tmin < s < tmax`; `s` the ray
    parameter (`+inf` on a miss); `b1`, `b2` the barycentric weights of `v1`, `v2` (the hit
    point is $(1 - b_1 - b_2) v_0 + b_1 v_1 + b_2 v_2$; 0 on a miss). Non-finite input misses.
    """
    dtype = o.dtype
    ad = jnp.abs(d)
    kz = jnp.where((ad[0] >= ad[1]) & (ad[0] >= ad[2]), 0, jnp.where(ad[1] >= ad[2], 1, 2))
    kx = (kz + 1) % 3
    ky = (kx + 1) % 3
    dz = _pick(d, kz)
    flip = dz < 0
    kx, ky = jnp.where(flip, ky, kx), jnp.where(flip, kx, ky)
    dz_safe = jnp.where(dz == 0, 1, dz)
    sx = _pick(d, kx) / dz_safe
    sy = _pick(d, ky) / dz_safe
    sz = 1 / dz_safe

    def shear(v):
        a = v - o
        az = _pick(a, kz)
        return _pick(a, kx) - sx * az, _pick(a, ky) - sy * az, sz * az

    ax, ay, az = shear(v0)
    bx, by, bz_ = shear(v1)
    cx, cy, cz = shear(v2)
    u = _edge(cx, cy, bx, by)
    v = _edge(ax, ay, cx, cy)
    w = _edge(bx, by, ax, ay)
    det = u + v + w
    same = ((u >= 0) & (v >= 0) & (w >= 0)) | ((u <= 0) & (v <= 0) & (w <= 0))
    tt = u * az + v * bz_ + w * cz
    # the front face (d . n < 0) has det > 0 in this convention (checked by the golden tests)
    facing = det > 0 if cull_backfaces else det != 0
    s = tt / jnp.where(det == 0, 1, det)
    # written so that NaN anywhere makes the hit False
    hit = same & facing & (s > tmin) & (s < tmax) & (dz != 0)
    inv = 1 / jnp.where(hit, det, 1)
    return (hit, jnp.where(hit, s, jnp.asarray(jnp.inf, dtype)),
            jnp.where(hit, v * inv, 0).astype(dtype), jnp.where(hit, w * inv, 0).astype(dtype))


def pair_fn(tris: Triangles, cull_backfaces: bool = True):
    """A closest-hit `pair_fn` for the scene BVH core: `f(o (3,B), d (3,B), tmin (B,),
    tmax (B,), prim (B,) int32) -> (hit (B,), s (B,), payload)` with payload
    `(b1 (B,), b2 (B,))`."""
    corners = jnp.moveaxis(tris.corners(), 0, -1)  # (3 vertices, 3 coords, F)

    def f(o, d, tmin, tmax, prim):
        c = corners[:, :, prim]
        hit, s, b1, b2 = ray_triangle(o, d, tmin, tmax, c[0], c[1], c[2], cull_backfaces)
        return hit, s, (b1, b2)

    return f


class TriangleHit(eqx.Module):
    """Closest triangle hit per ray: `hit`, `s` (+inf on a miss), `triangle` (-1 on a miss),
    `curve` (the source curve, -1 on a miss), barycentrics `b1`, `b2`, the hit `point` and
    the unit geometric `normal` (front side)."""

    hit: jax.Array
    s: jax.Array
    triangle: jax.Array
    curve: jax.Array
    b1: jax.Array
    b2: jax.Array
    point: jax.Array
    normal: jax.Array


def _finish(tris: Triangles, rays_o, rays_d, hit, s, tri, b1, b2) -> TriangleHit:
    tri = jnp.where(hit, tri, -1).astype(jnp.int32)
    safe = jnp.maximum(tri, 0)
    c = tris.vertices[tris.faces[safe]]  # (..., 3, 3)
    n = jnp.cross(c[..., 1, :] - c[..., 0, :], c[..., 2, :] - c[..., 0, :])
    n = unit(n)
    n = jnp.where(jnp.sum(n * rays_d, -1, keepdims=True) > 0, -n, n)  # the side the ray sees
    point = jnp.where(hit[..., None], rays_o + jnp.where(hit, s, 0)[..., None] * rays_d, 0)
    return TriangleHit(hit=hit, s=s, triangle=tri, curve=jnp.where(hit, tris.source[safe], -1),
                       b1=b1, b2=b2, point=point, normal=jnp.where(hit[..., None], n, 0))


def intersect_triangles(rays: Rays, tris: Triangles, cull_backfaces: bool = True) -> TriangleHit:
    """Closest hit of each ray over ALL triangles (brute force, no BVH: for tests and small
    meshes). `rays` of shape `(N,)`."""
    if not isinstance(rays, Rays) or len(rays.shape) != 1:
        raise ValueError("rays must be a pj.Rays of shape (N,)")
    corners = tris.corners()
    n, f = rays.shape[0], corners.shape[0]
    rep = lambda x: jnp.repeat(x.T, f, axis=-1)  # (3, N*F) rays-major
    til = lambda x: jnp.tile(x.T, (1, n))
    hit, s, b1, b2 = ray_triangle(rep(rays.origins), rep(rays.directions),
                                  jnp.repeat(rays.tmin, f), jnp.repeat(rays.tmax, f),
                                  til(corners[:, 0]), til(corners[:, 1]), til(corners[:, 2]),
                                  cull_backfaces)
    s = s.reshape(n, f)
    k = jnp.argmin(s, axis=1)
    pick = lambda x: jnp.take_along_axis(x.reshape(n, f), k[:, None], 1)[:, 0]
    hit_k = pick(hit)
    return _finish(tris, rays.origins, rays.directions, hit_k, pick(s), k, pick(b1), pick(b2))


# --- triangles in the scene BVH ------------------------------------------------------------


class TriangleScene(eqx.Module):
    """Triangles plus a BVH over their boxes: the same `phantom_jax._bvh` core (build,
    width, leaf size, traversal rounds) that `pj.Scene` uses for curves.

    **Arguments:**

    - `tris`: `Triangles`.
    - `builder`, `width`, `leaf_size`: the BVH builder, node width and leaf size, with the
      `pj.Scene` defaults ("sah", 4, and 1 for "sah" / 4 for "linear"), so that curves and
      triangles are traced through the same kind of tree.
    """

    tris: Triangles
    bvh: object

    def __init__(self, tris: Triangles, *, builder: str = "sah", width: int = 4,
                 leaf_size: int | None = None):
        from ._bvh import Bvh

        lo, hi = (np.asarray(x) for x in tris.bounds())
        self.tris = tris
        if leaf_size is None:
            leaf_size = 1 if builder == "sah" else 4
        self.bvh = Bvh.build(lo, hi, width=width, leaf_size=leaf_size,
                             dtype=tris.vertices.dtype, builder=builder)

    @property
    def nbytes(self) -> int:
        """Bytes of the mesh plus the BVH arrays."""
        return self.tris.nbytes + _tree_nbytes(self.bvh)


def _tree_nbytes(tree) -> int:
    return int(sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(tree)
                   if hasattr(x, "dtype")))


@eqx.filter_jit
def _trace_tris(tscene, o, d, tmin, tmax, chunk, cull_backfaces, buffer):
    from ._bvh import closest_hits

    n = o.shape[0]
    k = -(-n // chunk)
    pad = k * chunk - n
    f = pair_fn(tscene.tris, cull_backfaces)

    def one(xs):
        kw = {} if buffer is None else {"buffer": buffer}  # default: pj.trace's
        r = closest_hits(tscene.bvh, *xs, f, **kw)
        return r.hit, r.s, r.prim, r.payload[0], r.payload[1], r.pair_tests, r.node_visits

    def sp(a):
        a = jnp.concatenate([a, jnp.broadcast_to(a[:1], (pad,) + a.shape[1:])]) if pad else a
        return a.reshape((k, chunk) + a.shape[1:])

    out = jax.lax.map(one, tuple(sp(a) for a in (o, d, tmin, tmax)))
    hit, s, prim, b1, b2, tests, visits = (x.reshape((k * chunk,) + x.shape[2:])[:n] for x in out)
    return _finish(tscene.tris, o, d, hit, s, prim, b1, b2), tests, visits


def trace_triangles(tscene: TriangleScene, rays: Rays, *, cull_backfaces: bool = True,
                    chunk_size: int = 4096, buffer: int | None = None,
                    return_stats: bool = False):
    """Closest triangle hit of each ray through the BVH (`pj.trace`'s execution model:
    rays in chunks of `chunk_size` (4096, as `pj.trace`), box traversal rounds, compacted
    pair batches; `buffer` and the other traversal settings default to `pj.trace`'s).

    **Returns:** `TriangleHit` of `rays.shape` (and, with `return_stats`, a dict of
    `pair_tests` and `node_visits` per ray).
    """
    if not isinstance(rays, Rays):
        raise ValueError(f"rays must be a pj.Rays, got {type(rays).__name__}")
    if rays.dtype != tscene.tris.vertices.dtype:
        raise ValueError(f"rays have dtype {rays.dtype} but the triangles have dtype "
                         f"{tscene.tris.vertices.dtype}")
    shape = rays.shape
    n = max(1, int(np.prod(shape)))
    fl = lambda x, tail: x.reshape((-1,) + tail)
    h, tests, visits = _trace_tris(tscene, fl(rays.origins, (3,)), fl(rays.directions, (3,)),
                                   fl(rays.tmin, ()), fl(rays.tmax, ()), min(int(chunk_size), n),
                                   bool(cull_backfaces), None if buffer is None else int(buffer))
    back = lambda x: x.reshape(shape + x.shape[1:])
    h = jax.tree_util.tree_map(back, h)
    if return_stats:
        return h, {"pair_tests": back(tests), "node_visits": back(visits)}
    return h

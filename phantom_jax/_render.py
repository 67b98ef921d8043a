"""Rendering a curve scene: a pinhole camera, primary rays, ambient occlusion, shading.

The paper's images (Reshetov and Luebke 2018, Sec. 6) are primary rays plus 4 ambient
occlusion (AO) rays per pixel ("1 + 4"). `render` does exactly that with any method:

1. one primary ray per pixel centre (`Camera.rays`), traced against the scene
   (`pj.trace`, the closest front-facing hit over all curves);
2. at every hit, `ao_samples` cosine-weighted directions about the outward normal; each AO
   ray starts at the hit point moved off the surface by the documented spawn rule
   (`pj.offset_origin`, with the radius of the curve that was hit), so a tube never
   occludes itself by roundoff ("speckle"), and ends at `ao_distance`;
3. shading (a "headlight" diffuse term times AO):

   $$\\mathrm{rgb} = \\mathrm{albedo} \\cdot A \\cdot (k_a + (1 - k_a) \\max(0, -\\hat n \\cdot \\hat d)),
     \\qquad A = 1 - \\frac{\\#\\,\\text{occluded AO rays}}{\\text{ao\\_samples}},$$

   with `ambient` $k_a = 0.3$, `albedo` = (0.80, 0.62, 0.42) (a light brown), and the
   `background` colour (white) where the primary ray misses. Values lie in [0, 1].

Choices where the issue is silent
---------------------------------
- `ao_distance=None` uses 0.1 x the diagonal of the scene's bounding box (the control
  points' box grown by the largest radius): occlusion by the neighbouring strands, not by
  the far side of a model; scale-free.
- Randomness: the AO directions of pixel $i$ come from `jax.random.fold_in(key(seed), i)`,
  so an image does not depend on the chunk size and is the same run to run.
- Chunks: `chunk_size` pixels at a time (default 16384; with 4 AO rays a chunk traces
  81920 rays), one jitted call per chunk, so a 1024 x 1024 render needs the memory of one
  chunk, not of the image (with the eager Warp trace the default is 2^18 pixels). A bar
  (`progress=True`, or a callable) reports chunks; by default it turns on by itself for
  images of more than 2^18 pixels.
- The camera: vertical field of view `fov_degrees`, square pixels, rays through pixel
  centres, row 0 at the top of the image; directions are unit length, so `s` is a distance.

Differentiable: `render` and `render_layers` are plain JAX (the host loop over chunks calls
jitted functions), so `jax.grad` of an image loss with respect to the scene's control
points and radii works for "phantom" and "exact" (implicit gradients at each hit; AO
visibility is piecewise constant and contributes no gradient). `render_layers(...).depth`
is the depth image for a depth loss (misses `+inf`: use `jnp.where(hit, depth, 0)`).

With `method=pj.WarpPhantom()` (optional `warp-lang`) and a scene the Warp trace supports
(float32, splits=1, no caps: `_scene._warp_traces`), the primary and AO traces run in the Warp
trace (its BVH built once per scene before the jitted stages): eagerly, between the jitted
stages, where the rays are concrete (`_warp.trace_chunked`, its launches from several
threads; inside `jax.jit` XLA runs the Warp FFI calls one at a time), else `_warp.trace`;
eagerly only the hit pixels' AO rays are traced (`_occluded_live`: a missed pixel's AO is 1
whatever its rays hit; the same image bits); the derivative at each pixel's hit is attached
as for every method (below).

How: the closest-hit search runs on `stop_gradient` of the scene (a BVH traversal is a
while loop, which reverse mode cannot transpose), so under `jax.grad` of an eager render its
jitted stages are the forward programs; the implicit derivative of each pixel's hit at its
curve is then attached to `s`, `t` and the normal (`_api.attach_derivatives`, as `pj.trace`
and `pj.intersect` attach theirs; the identity on values, so a forward render pays nothing
for it). Until 2026-12-24 each pixel's winning curve was intersected once more by
`pj.intersect` for its derivative: one more kernel program to compile and a pair test per
pixel. A Scene's BVH is built on the host, so differentiate with respect to the curves of a
fixed scene (the boxes stay those of the build; fine for small steps):

```python
def loss(points, radii):
    s = eqx.tree_at(lambda s: s.curves, scene, pj.Curves(points, radii))
    L = pj.render_depth(s, camera, "phantom")
    return jnp.sum(jnp.where(L.hit, L.depth, 0))
```

A scene is a `pj.Scene` (BVH, `pj.trace`) or, for tiny scenes, a `pj.Curves` of shape
`(M,)`, traced by brute force over all curves (same meaning of a hit).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _xla
from ._base import resolve_method
from ._progress import reporter
from ._scene import _trace_hits, at_winning_curves, brute_force_hits, side_kind
from ._spawn import offset_origin
from ._types import Curves, Rays
from . import _bezier as bz


class Camera(eqx.Module):
    """A pinhole camera.

    **Arguments:**

    - `eye`, `target`, `up`: `(3,)` position, a point it looks at, and the up direction.
    - `fov_degrees`: vertical field of view.
    - `width`, `height`: image size in pixels (static ints).
    """

    eye: jax.Array
    target: jax.Array
    up: jax.Array
    fov_degrees: float = eqx.field(static=True)
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)

    def __init__(self, eye, target, up=(0.0, 1.0, 0.0), fov_degrees=40.0, width=256, height=256):
        self.eye = np.asarray(eye, np.float64)
        self.target = np.asarray(target, np.float64)
        self.up = np.asarray(up, np.float64)
        for name, v in (("eye", self.eye), ("target", self.target), ("up", self.up)):
            if v.shape != (3,):
                raise ValueError(f"{name} must have shape (3,), got {v.shape}")
        if not 0 < float(fov_degrees) < 180:
            raise ValueError(f"fov_degrees must be in (0, 180), got {fov_degrees}")
        if int(width) < 1 or int(height) < 1:
            raise ValueError(f"width and height must be >= 1, got {width} x {height}")
        f = self.target - self.eye
        if not np.linalg.norm(f) > 0 or not np.linalg.norm(np.cross(f, self.up)) > 0:
            raise ValueError("eye, target and up must span a frame (target != eye, up not "
                             "along the view direction)")
        self.fov_degrees = float(fov_degrees)
        self.width = int(width)
        self.height = int(height)

    def basis(self):
        """`(forward, right, up)` unit vectors (numpy float64)."""
        f = self.target - self.eye
        f = f / np.linalg.norm(f)
        r = np.cross(f, self.up)
        r = r / np.linalg.norm(r)
        return f, r, np.cross(r, f)

    def directions(self):
        """`(height, width, 3)` unit directions through the pixel centres (numpy float64)."""
        f, r, u = self.basis()
        h = math.tan(math.radians(self.fov_degrees) / 2)
        a = self.width / self.height
        x = (2 * (np.arange(self.width) + 0.5) / self.width - 1) * h * a
        y = (1 - 2 * (np.arange(self.height) + 0.5) / self.height) * h
        d = f + x[None, :, None] * r + y[:, None, None] * u
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def rays(self, dtype=None, flat: bool = False) -> Rays:
        """Primary rays, `pj.Rays` of shape `(height, width)` (or `(height * width,)` with
        `flat=True`), in `dtype` (default JAX's default float)."""
        dtype = jnp.asarray(1.0).dtype if dtype is None else dtype
        d = self.directions()
        o = np.broadcast_to(self.eye, d.shape)
        if flat:
            d, o = d.reshape(-1, 3), o.reshape(-1, 3)
        return Rays(jnp.asarray(o, dtype), jnp.asarray(d, dtype))


class Layers(eqx.Module):
    """What `render_layers` returns, each `(height, width, ...)`: `image` (3), `ao` (AO
    factor, 1 on misses), `depth` (distance along the unit primary ray, `+inf` on a miss),
    `hit` (bool), `normal` (3, zeros on a miss), `curve` (int32, -1 on a miss), `t`
    (curve parameter), `iterations` (the root-finding iterations of the pair the primary ray
    hit, 0 on a miss, as `pj.trace` reports them; with a `pj.Curves` scene they were summed
    over every curve until 2026-12-22)."""

    image: jax.Array
    ao: jax.Array
    depth: jax.Array
    hit: jax.Array
    normal: jax.Array
    curve: jax.Array
    t: jax.Array
    iterations: jax.Array


# --- tracing -------------------------------------------------------------------------------


def _scene_curves(scene) -> Curves:
    return scene if isinstance(scene, Curves) else scene.curves


def _trace(scene, rays: Rays, method, wscene=None):
    """The closest hit of flat `rays` (no tangents): `(hit, s, t, normal, curve, iterations,
    kind)`, `kind` for the derivative `_chunk` attaches."""
    if isinstance(scene, Curves):
        h = brute_force_hits(scene, rays, method)
    elif wscene is not None:  # the Warp trace (`_warp_scene`); the scene may be traced here
        from . import _warp

        if _warp_eager(rays, wscene):  # concrete rays, between the jitted stages
            h = _warp.trace_chunked(wscene, rays, method)
        else:
            h = _warp.trace(wscene, rays, method, threads=method.threads, curves=scene.curves)
        h = side_kind(h)
    else:
        h = _trace_hits(method, scene, rays)[0]
    return h.hit, h.s, h.t, h.normal, h.curve, h.iterations, h.kind


def _warp_scene(scene, method):
    """The `_warp.WarpScene` of `scene` when `method` is a `pj.WarpPhantom` that the Warp
    trace supports (`_scene._warp_traces`), else None. Built here, outside the jitted
    stages, because inside them the scene is traced (`pj.trace` itself then falls back to the
    JAX traversal); it enters them as a static argument."""
    from . import _scene, _warp

    if isinstance(scene, Curves) or not _scene._warp_traces(method, scene):
        return None
    return _warp.scene_for(scene)


def _bbox_diagonal(curves: Curves):
    """Diagonal of the control points' box grown by the largest radius (no gradient)."""
    p = jax.lax.stop_gradient(curves.points).reshape(-1, 3)
    r = jnp.max(jax.lax.stop_gradient(curves.radii))
    return jnp.linalg.norm(p.max(0) - p.min(0)) + 2 * r


def _onb(n):
    """Duff et al. (JCGT 2017) branch-free orthonormal basis around unit `n` (..., 3)."""
    x, y, z = n[..., 0], n[..., 1], n[..., 2]
    sign = jnp.where(z >= 0, 1.0, -1.0).astype(n.dtype)
    a = -1 / (sign + z)
    b = x * y * a
    t = jnp.stack([1 + sign * x * x * a, sign * b, -sign * x], -1)
    bt = jnp.stack([b, sign + y * y * a, -y], -1)
    return t, bt


def cosine_directions(normal, u):
    """Cosine-weighted unit directions about `normal` `(..., 3)` from uniform `u` `(..., S, 2)`:
    `(..., S, 3)` (Malley's method: a uniform disk point lifted to the hemisphere)."""
    t, b = _onb(normal)
    r = jnp.sqrt(u[..., 0])
    phi = 2 * jnp.pi * u[..., 1]
    z = jnp.sqrt(jnp.maximum(0, 1 - u[..., 0]))
    return (r * jnp.cos(phi))[..., None] * t[..., None, :] + (r * jnp.sin(phi))[..., None] * \
        b[..., None, :] + z[..., None] * normal[..., None, :]


@_xla.jit(filter=True, method_arg=1)  # the render's stages: at the top level with the CPU options (_xla)
def _primary(scene, method, o, d, wscene):
    """The closest hit of the primary rays (no derivative: the scene is stop_gradient-ed)."""
    return _trace(scene, Rays(o, d), method, wscene)


def _ao_rays(scene, o, d, hit, s, t, n, curve, pix, key, ao_samples, ao_distance) -> Rays:
    """The `ao_samples` AO rays of every pixel (pixel-major; tmax 0 on a miss)."""
    dtype = o.dtype
    curves = _scene_curves(scene)
    safe = jnp.maximum(curve, 0)
    radius = bz.cubic_eval(jnp.moveaxis(curves.radii[safe], -1, 0), t)
    u = jax.vmap(lambda i: jax.random.uniform(jax.random.fold_in(key, i), (ao_samples, 2),
                                               dtype))(pix)
    p = o + jnp.where(hit, s, 0)[:, None] * d
    dirs = cosine_directions(n, u)  # (C, S, 3)
    org = offset_origin(p[:, None, :], n[:, None, :], dirs, radius[:, None])
    tmax = jnp.where(hit, ao_distance, 0)
    c = o.shape[0]
    return Rays(org.reshape(c * ao_samples, 3), dirs.reshape(c * ao_samples, 3), 0.0,
                jnp.repeat(tmax, ao_samples))


@_xla.jit(filter=True, method_arg=1)
def _occlusion(scene, method, o, d, hit, s, t, n, curve, pix, key, ao_samples, ao_distance,
               wscene):
    """The AO factor per pixel: `1 - (occluded AO rays) / ao_samples` (1 on a miss)."""
    ao_rays = _ao_rays(scene, o, d, hit, s, t, n, curve, pix, key, ao_samples, ao_distance)
    occ = _trace(scene, ao_rays, method, wscene)[0]
    return _ao_of(hit, occ, ao_samples, o.dtype)


def _ao_of(hit, occluded, ao_samples, dtype):
    occ = occluded.reshape(hit.shape[0], ao_samples)
    return jnp.where(hit, 1 - jnp.mean(occ.astype(dtype), axis=1), 1).astype(dtype)


_ao_rays_jit = eqx.filter_jit(_ao_rays)
_ao_of_jit = jax.jit(_ao_of, static_argnums=(2, 3))


# the eager trace of a chunk's AO rays traces those of the hit pixels only (a missed
# pixel's AO is 1 whatever its rays hit), gathered and padded to a power of two of at least
# this many rays (zero directions: a ray's result code, never a hit), so that a render
# compiles the trace for a few sizes
_MIN_LIVE = 4096


def _occluded_live(scene, rays: Rays, live, method, wscene):
    """The hit flags of flat concrete `rays`, traced where `live` (host bools), False
    elsewhere: the same flags as tracing all of them where `live`."""
    idx = np.flatnonzero(live)
    n = live.shape[0]
    if not len(idx):
        return jnp.zeros(n, bool)
    size = max(_MIN_LIVE, 1 << (len(idx) - 1).bit_length())
    if size >= n:
        return _trace(scene, rays, method, wscene)[0]
    take = np.concatenate([idx, np.zeros(size - len(idx), idx.dtype)])
    o = np.asarray(rays.origins)[take]
    d = np.asarray(rays.directions)[take]
    d[len(idx):] = 0  # padding: a zero direction never hits
    dt = o.dtype
    tmax = np.broadcast_to(np.asarray(rays.tmax, dt), (n,))[take]
    tmin = np.broadcast_to(np.asarray(rays.tmin, dt), (n,))[take]
    occ = np.asarray(_trace(scene, Rays(o, d, tmin, tmax), method, wscene)[0])
    out = np.zeros(n, bool)
    out[idx] = occ[:len(idx)]
    return jnp.asarray(out)


def _warp_eager(rays: Rays, wscene) -> bool:
    """The Warp trace runs eagerly, outside the jitted stages (`_trace` then calls
    `_warp.trace_chunked`: its kernel launched on blocks of rays from one Python thread per
    core; inside `jax.jit` XLA runs the Warp FFI calls one at a time; the same bits either
    way, tested there), wherever the rays are concrete arrays."""
    return wscene is not None and not isinstance(rays.origins, jax.core.Tracer)


@jax.jit
def _shade(d, hit, s, n, ao, albedo, ambient, background):
    lam = jnp.maximum(0, -jnp.sum(n * d, axis=-1))
    shade = ao * (ambient + (1 - ambient) * lam)
    rgb = jnp.where(hit[:, None], albedo[None, :] * shade[:, None], background[None, :])
    return rgb, jnp.where(hit, s, jnp.inf)


def _chunk(scene, method, o, d, pix, key, ao_samples, ao_distance, albedo, ambient, background,
           differentiable, wscene):
    # The closest-hit search (BVH traversal, while loops) runs on the scene without tangents;
    # the derivative of each pixel's hit at its curve is then attached to it (the implicit
    # derivative, `_api.attach_derivatives`, as pj.trace and pj.intersect attach theirs).
    # Separate jitted stages: under jax.grad of an eager render they are the forward programs.
    fixed = jax.lax.stop_gradient(scene)
    eager = _warp_eager(Rays(o, d), wscene)
    if eager:
        hit, s, t, n, curve, iters, kind = _trace(fixed, Rays(o, d), method, wscene)
    else:
        hit, s, t, n, curve, iters, kind = _primary(fixed, method, o, d, wscene)
    if differentiable:
        curves = _scene_curves(scene)
        s, t, _, n = at_winning_curves(method.normal_mode, (s, t, None, n), hit, kind, curve,
                                       o, d, curves.points, curves.radii)
    if ao_samples > 0:
        sg = jax.lax.stop_gradient  # AO visibility is piecewise constant: no gradient
        if eager:
            ao_rays = _ao_rays_jit(fixed, o, d, hit, sg(s), sg(t), sg(n), curve, pix, key,
                                   ao_samples, ao_distance)
            live = np.repeat(np.asarray(hit), ao_samples)
            occ = _occluded_live(fixed, ao_rays, live, method, wscene)
            ao = _ao_of_jit(hit, occ, ao_samples, o.dtype)
        else:
            ao = _occlusion(fixed, method, o, d, hit, sg(s), sg(t), sg(n), curve, pix, key,
                            ao_samples, ao_distance, wscene)
    else:
        ao = jnp.ones(hit.shape, o.dtype)
    rgb, depth = _shade(d, hit, s, n, ao, albedo, ambient, background)
    return rgb, ao, depth, hit, n, curve, t, iters


# Pixels per call of the jitted stages (with 4 AO rays a chunk traces up to 5x as many rays).
# The eager Warp trace's chunks are larger. Measured (512 x 512, 1 + 4 AO, 10^5-segment curly
# model, warm, medians of 5 alternating renders in one process, 2026-12-20 23:13, 2-core
# CPU): the Warp trace inside the jitted stages (its FFI call; the render before) 2.06 s,
# eager with 16384-pixel chunks and each trace split over two threads 1.57 s, eager with
# 2^16-pixel chunks 1.50 s, with 2^18-pixel chunks 1.33 s (a chunk's fixed costs: the
# stages' dispatch, the trace's row preparation and output); the same image bits in all.
_CHUNK = 16384
_WARP_CHUNK = 2**18


def render_layers(scene, camera: Camera, method="phantom", ao_samples: int = 4, seed: int = 0,
                  ao_distance=None, background=(1.0, 1.0, 1.0), albedo=(0.80, 0.62, 0.42),
                  ambient: float = 0.3, chunk_size: int | None = None, progress=None,
                  differentiable: bool = True, **options) -> Layers:
    """Render and return every buffer (`Layers`): image, AO, depth, hit mask, normals, ...

    **Arguments:** as `render`, plus `albedo`, `ambient` (see the module docstring),
    `chunk_size` (pixels per call of the jitted stages; default 16384, 2^18 with the eager
    Warp trace) and `differentiable` (default True: the derivative of each pixel's hit is
    attached to `depth`, `normal`, `t` and the image; `False` leaves them without one, the
    same values: the derivative costs nothing in a forward render either way).

    **Returns:** `Layers`, each field `(camera.height, camera.width, ...)`.
    """
    m = resolve_method(method, options)
    curves = _scene_curves(scene)
    if not isinstance(camera, Camera):
        raise ValueError(f"camera must be a pj.Camera, got {type(camera).__name__}")
    ao_samples = int(ao_samples)
    if ao_samples < 0:
        raise ValueError(f"ao_samples must be >= 0, got {ao_samples}")
    if chunk_size is not None and int(chunk_size) < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    dtype = curves.dtype
    if ao_distance is None:
        ao_distance = 0.1 * _bbox_diagonal(curves) if ao_samples else 0.0
    rays = camera.rays(dtype, flat=True)
    n = rays.shape[0]
    wscene = _warp_scene(scene, m)
    if chunk_size is None:
        chunk_size = _WARP_CHUNK if _warp_eager(rays, wscene) else _CHUNK
    chunk = min(int(chunk_size), n)
    k = -(-n // chunk)
    pad = k * chunk - n
    pix = jnp.arange(n + pad, dtype=jnp.uint32) % n
    o = rays.origins[pix]
    d = rays.directions[pix]
    key = jax.random.key(seed)
    col = lambda c: jnp.asarray(np.broadcast_to(np.asarray(c, np.float64), (3,)), dtype)
    args = (ao_samples, jnp.asarray(ao_distance, dtype), col(albedo), jnp.asarray(ambient, dtype),
            col(background), bool(differentiable), wscene)
    if progress is None and n > 2**18:
        progress = True
    outs = []
    with reporter(progress, total=n, desc="pj.render") as report:
        for i in range(k):
            sl = slice(i * chunk, (i + 1) * chunk)
            outs.append(_chunk(scene, m, o[sl], d[sl], pix[sl], key, *args))
            if progress:
                jax.block_until_ready(outs[-1][0])
            report(min((i + 1) * chunk, n))
    cat = [jnp.concatenate(x, axis=0)[:n] if len(outs) > 1 else x[0][:n] for x in zip(*outs)]
    hw = (camera.height, camera.width)
    rgb, ao, depth, hit, nrm, curve, t, iters = (x.reshape(hw + x.shape[1:]) for x in cat)
    return Layers(image=jnp.clip(rgb, 0, 1), ao=ao, depth=depth, hit=hit, normal=nrm,
                  curve=curve, t=t, iterations=iters)


def render(scene, camera: Camera, method="phantom", ao_samples: int = 4, seed: int = 0,
           ao_distance=None, background=(1.0, 1.0, 1.0), progress=None, **options):
    """Render `scene` as seen by `camera`: primary rays plus `ao_samples` AO rays per hit.

    **Arguments:**

    - `scene`: a `pj.Scene` (or a small `pj.Curves` of shape `(M,)`, traced by brute force).
    - `camera`: a `pj.Camera`.
    - `method`: a method name or object, as in `pj.intersect`; `**options` are its fields
      (and `albedo`, `ambient`, `chunk_size` of `render_layers`).
    - `ao_samples`: AO rays per hit pixel (the paper's 4); 0 turns AO off.
    - `seed`: the AO directions' seed (`jax.random`); the same seed gives the same image.
    - `ao_distance`: the AO rays' tmax; default 0.1 x the scene's bounding-box diagonal.
    - `background`: RGB of pixels whose primary ray misses.
    - `progress`: `None` (on for images above 2^18 pixels), `True`/`False`, or a callable
      `progress(done, total)` (pixels).

    **Returns:** `(height, width, 3)` float image in [0, 1] (see the module docstring for
    the shading formula).
    """
    extra = {k: options.pop(k) for k in ("albedo", "ambient", "chunk_size", "differentiable")
             if k in options}
    return render_layers(scene, camera, method, ao_samples, seed, ao_distance, background,
                         progress=progress, **extra, **options).image


def render_depth(scene, camera: Camera, method="phantom", **options) -> Layers:
    """Primary rays only (no AO): `Layers` with `depth`, `hit`, `normal`, `curve`, `t` for
    a depth-image loss, e.g. `jnp.sum(jnp.where(L.hit, L.depth, 0))`."""
    return render_layers(scene, camera, method, ao_samples=0, **options)


def save_png(path, image) -> None:
    """Write a `(H, W, 3)` (or `(H, W)`) float image in [0, 1] to `path` as PNG (matplotlib)."""
    import matplotlib.image as mpimg

    a = np.clip(np.asarray(image, np.float64), 0, 1)
    if a.ndim not in (2, 3):
        raise ValueError(f"image must have shape (H, W) or (H, W, 3); got {a.shape}")
    mpimg.imsave(str(path), a, cmap="gray" if a.ndim == 2 else None, vmin=0, vmax=1)

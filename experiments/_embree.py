"""Embree 4 round Bezier curves as a peer for the benchmarks (optional, never a dependency).

Embree's `RTC_GEOMETRY_TYPE_ROUND_BEZIER_CURVE` is the same swept-circle surface as the
"phantom" and "exact" methods (circles of radius r(t) about c(t), in the planes orthogonal
to c'(t), radius interpolated with the Bernstein basis of the control points, open ends).
The `embreex` wheel (the `bench` extra: `pip install -e ".[bench]"`) bundles `libembree4`;
its Python API has triangles only, so this module drives the curve geometry through a small
C shim (`_embree_shim.c`), compiled on first use with the machine's C compiler into
`~/.cache/phantom_jax/` (or `$PHANTOM_JAX_CACHE`), linked against the wheel's library.

Hit semantics: ours, not Embree's default. Embree reports the first crossing of any facing,
so a ray that enters a tube through its open end hits the inner wall. The shim installs an
intersection filter that rejects every crossing with `dot(Ng, d) >= 0` (Embree's round-curve
`Ng` is the outward normal, checked against `pj.intersect(..., method="exact")` normals by
the self-check), and traversal goes on to the next candidate: the answer is the first
front-facing crossing, as in `pj.intersect`.

Usage:

    from experiments import _embree          # or `import _embree` from experiments/
    if _embree.available():
        scene = _embree.EmbreeCurves(points, radii)           # (M, 4, 3), (M, 4) float32
        out = scene.intersect(o, d, tmin, tmax, threads=2)    # (N, 3), (N, 3), (N,), (N,)
        out["hit"], out["s"], out["curve"], out["t"], out["ng"]

Self-check (agreement with "exact" on the seeded "general" family and on one bent, tapered
curve, then rays/s; exits 1 when agreement is below the bounds printed):

    python experiments/_embree.py [--quick]

Choices made here: the ray interval is closed in Embree (tnear <= t <= tfar) where ours is
open, a difference only for hits exactly at tmin or tmax; a negative tmin (Embree needs
tnear >= 0) moves the origin to o + tmin d and adds tmin back to s; a ray with a non-finite
number, a zero direction or tmin > tmax is not traced and misses; Embree computes in float32
only, so float64 input is rounded to float32; build quality is Embree's default (medium).
"""

from __future__ import annotations

import ctypes
import functools
import glob
import hashlib
import os
import pathlib
import shutil
import subprocess
import sys
import sysconfig
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
SHIM_SOURCE = HERE / "_embree_shim.c"

_LIB = None  # the loaded shim (ctypes.CDLL) once built
_WHY = None  # why the peer is unavailable, once known


def _find_libembree() -> str | None:
    """Path of the libembree4 shared library bundled with the `embreex` wheel (or None)."""
    roots = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    try:
        import importlib.util

        spec = importlib.util.find_spec("embreex")
        if spec is not None and spec.origin:
            roots.add(str(pathlib.Path(spec.origin).resolve().parent.parent))
    except (ImportError, ValueError):
        pass
    for root in sorted(roots):
        for pattern in ("embreex.libs/libembree4*.so*", "embreex/libembree4*.so*",
                        "embreex.libs/libembree4*.dylib", "embreex/.dylibs/libembree4*.dylib"):
            hits = sorted(glob.glob(os.path.join(root, pattern)))
            if hits:
                return hits[0]
    return None


def _cache_dir() -> pathlib.Path:
    base = os.environ.get("PHANTOM_JAX_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "phantom_jax")
    return pathlib.Path(base)


def _build_shim(libembree: str) -> pathlib.Path:
    """Compile the shim (once per source / library / compiler) and return its path."""
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        raise RuntimeError("no C compiler (gcc/cc) found to build the Embree shim")
    src = SHIM_SOURCE.read_bytes()
    key = hashlib.sha256(src + os.path.realpath(libembree).encode() + cc.encode()).hexdigest()[:16]
    out = _cache_dir() / f"embree_shim_{key}.so"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(f".{os.getpid()}.tmp")
    libdir = os.path.dirname(os.path.realpath(libembree))
    cmd = [cc, "-O2", "-shared", "-fPIC", "-o", str(tmp), str(SHIM_SOURCE),
           os.path.realpath(libembree), f"-Wl,-rpath,{libdir}", "-lpthread", "-lm"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"building the Embree shim failed ({' '.join(cmd)}):\n{r.stderr}")
    os.replace(tmp, out)  # atomic: concurrent builders agree on one file
    return out


def _load():
    global _LIB, _WHY
    if _LIB is not None:
        return _LIB
    lib = _find_libembree()
    if lib is None:
        _WHY = 'libembree4 not found: install the bench extra (pip install -e ".[bench]")'
        raise RuntimeError(_WHY)
    try:
        so = ctypes.CDLL(str(_build_shim(lib)))
    except (RuntimeError, OSError) as e:
        _WHY = str(e)
        raise
    vp, cp, fp, ip, bp = (ctypes.c_void_p, ctypes.c_char_p, ctypes.POINTER(ctypes.c_float),
                          ctypes.POINTER(ctypes.c_int32), ctypes.POINTER(ctypes.c_uint8))
    so.pj_scene_new.restype = vp
    so.pj_scene_new.argtypes = [cp, fp, ctypes.c_long, ctypes.c_int, ctypes.c_int, cp, ctypes.c_int]
    so.pj_scene_free.restype = None
    so.pj_scene_free.argtypes = [vp]
    so.pj_device_property.restype = ctypes.c_long
    so.pj_device_property.argtypes = [vp, ctypes.c_int]
    so.pj_intersect.restype = ctypes.c_int
    so.pj_intersect.argtypes = [vp, ctypes.c_long, fp, fp, fp, fp, ip, bp, fp, ip, fp, fp,
                                ctypes.c_int, ctypes.c_int]
    _LIB = so
    return so


def available() -> bool:
    """True when the Embree peer can run here (libembree4 from `embreex` and a C compiler)."""
    try:
        _load()
        return True
    except (RuntimeError, OSError):
        return False


def why_unavailable() -> str | None:
    """The reason `available()` is False (None when it is True or was not asked yet)."""
    return _WHY


def library_path() -> str | None:
    """The libembree4 in use (None when not found)."""
    return _find_libembree()


def _f32(x, shape_tail, name):
    a = np.ascontiguousarray(np.asarray(x, dtype=np.float32))
    if a.shape[a.ndim - len(shape_tail):] != shape_tail or a.ndim != len(shape_tail) + 1:
        raise ValueError(f"{name} must have shape (N, {', '.join(map(str, shape_tail))}); got {a.shape}")
    return a


def _ptr(a, ctype):
    return a.ctypes.data_as(ctypes.POINTER(ctype))


class EmbreeCurves:
    """An Embree scene of independent round Bezier segments.

    **Arguments:**

    - `points`: `(M, 4, 3)` Bezier control points (converted to float32).
    - `radii`: `(M, 4)` Bezier radius coefficients (the same basis as the points).
    - `front_facing`: keep only front-facing crossings (the phantom_jax rule; default). With
      False, Embree's own answer (first crossing of either facing).
    - `robust`: Embree's `RTC_SCENE_FLAG_ROBUST` (off by default, as in Embree).
    - `build_threads`: threads of Embree's BVH build (its TBB pool; 0 = all cores).

    Each segment is 4 vertices of float4 (x, y, z, r) in the vertex buffer and one uint32
    index (its first vertex) in the index buffer; the scene is committed on construction
    (`build_s` is the wall time of that).
    """

    def __init__(self, points, radii, *, front_facing: bool = True, robust: bool = False,
                 build_threads: int = 0):
        lib = _load()
        p = _f32(points, (4, 3), "points")
        r = _f32(radii, (4,), "radii")
        if p.shape[0] != r.shape[0]:
            raise ValueError(f"points and radii disagree on M: {p.shape[0]} vs {r.shape[0]}")
        if p.shape[0] == 0:
            raise ValueError("points must hold at least one segment")
        self.m = p.shape[0]
        vert = np.ascontiguousarray(np.concatenate([p, r[..., None]], axis=-1).reshape(-1, 4))
        err = ctypes.create_string_buffer(512)
        config = f"threads={int(build_threads)}" if build_threads else ""
        t0 = time.perf_counter()
        h = lib.pj_scene_new(config.encode(), _ptr(vert, ctypes.c_float), self.m,
                             int(front_facing), int(robust), err, len(err))
        self.build_s = time.perf_counter() - t0
        if not h:
            raise RuntimeError(f"Embree scene build failed: {err.value.decode()}")
        self._h = h
        self._lib = lib
        self.front_facing = front_facing
        self.version = lib.pj_device_property(h, 0)  # RTC_DEVICE_PROPERTY_VERSION, e.g. 40400

    def close(self):
        """Release the Embree scene and device (also done when the object is collected)."""
        if getattr(self, "_h", None):
            self._lib.pj_scene_free(self._h)
            self._h = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown: ctypes may already be torn down
            pass

    def intersect(self, origins, directions, tmin=None, tmax=None, threads: int = 2, *,
                  target=None, packet: int = 16) -> dict:
        """Closest front-facing hit of each ray.

        **Arguments:**

        - `origins`, `directions`: `(N, 3)` (float32; directions need not be unit length).
        - `tmin`, `tmax`: `(N,)` or scalars (default 0 and +inf).
        - `threads`: pthreads tracing contiguous blocks of rays (the caller's thread is one).
        - `target`: optional `(N,)` int curve index per ray: the ray may hit only that curve
          (pair mode, for comparing with `pj.intersect` on pairs; it still traverses the
          whole BVH, so it is for checking, not for timing).
        - `packet`: 16 (rtcIntersect16, default) or 1 (rtcIntersect1 per ray).

        **Returns:** a dict of numpy arrays: `hit` bool `(N,)`, `s` float32 `(N,)` (in units
        of |direction|, +inf on a miss), `curve` int32 `(N,)` (primID, -1 on a miss), `t`
        float32 `(N,)` (Embree's u, the curve parameter), `ng` float32 `(N, 3)` (Embree's
        non-normalised outward geometric normal, zeros on a miss).
        """
        if getattr(self, "_h", None) is None:
            raise RuntimeError("scene is closed")
        o = _f32(origins, (3,), "origins")
        d = _f32(directions, (3,), "directions")
        n = o.shape[0]
        if d.shape[0] != n:
            raise ValueError(f"origins and directions disagree on N: {n} vs {d.shape[0]}")
        t0 = np.ascontiguousarray(np.broadcast_to(np.float32(0) if tmin is None else np.asarray(tmin, np.float32), (n,)))
        t1 = np.ascontiguousarray(np.broadcast_to(np.float32(np.inf) if tmax is None else np.asarray(tmax, np.float32), (n,)))
        if packet not in (1, 16):
            raise ValueError(f"packet must be 1 or 16; got {packet}")
        tgt = None
        if target is not None:
            tgt = np.ascontiguousarray(np.broadcast_to(np.asarray(target, np.int32), (n,)))
        hit = np.zeros(n, np.uint8)
        s = np.empty(n, np.float32)
        prim = np.empty(n, np.int32)
        u = np.empty(n, np.float32)
        ng = np.empty((n, 3), np.float32)
        code = self._lib.pj_intersect(
            self._h, n, _ptr(o, ctypes.c_float), _ptr(d, ctypes.c_float), _ptr(t0, ctypes.c_float),
            _ptr(t1, ctypes.c_float), None if tgt is None else _ptr(tgt, ctypes.c_int32),
            _ptr(hit, ctypes.c_uint8), _ptr(s, ctypes.c_float), _ptr(prim, ctypes.c_int32),
            _ptr(u, ctypes.c_float), _ptr(ng, ctypes.c_float), int(threads), int(packet))
        if code != 0:
            raise RuntimeError(f"Embree reported error code {code} while tracing")
        return dict(hit=hit.astype(bool), s=s, curve=prim, t=u, ng=ng)


# ---- the benchmark setting and the self-check ----------------------------------------------

def bent_tapered_curve(dtype=np.float32):
    """The issue's "one bent, tapered curve": a hook-shaped cubic (control polygon turning by
    ~200 degrees, chord 1.1, arc length ~2.6) whose radius tapers from 0.08 to 0.02, well
    below its smallest radius of curvature (~0.3, Embree's and phantom's premise).

    **Returns:** `(points (4, 3), radii (4,))`.
    """
    points = np.array([[-0.6, -0.4, 0.0], [0.9, -0.9, 0.3], [1.1, 1.0, -0.3], [-0.4, 0.6, 0.2]])
    radii = np.array([0.08, 0.06, 0.04, 0.02])
    return points.astype(dtype), radii.astype(dtype)


def rays_at_curve(n: int, points, radii, seed: int = 0, dtype=np.float32):
    """`n` rays aimed at random points of one curve from random directions, offset across
    the silhouette by 0-2 local radii (about half hit), 2-5 units away, direction lengths
    0.5-2 (the "general" family's ray recipe, `families.aimed_rays`, on one curve).

    **Returns:** `(origins (n, 3), directions (n, 3))`.
    """
    from phantom_jax import families

    rng = np.random.default_rng([seed, 4242])
    p = np.broadcast_to(np.asarray(points, np.float64), (n, 4, 3))
    r = np.broadcast_to(np.asarray(radii, np.float64), (n, 4))
    o, d, _ = families.aimed_rays(rng, p, r)
    return o.astype(dtype), d.astype(dtype)


def cone_normal(points, radii, t, x):
    """The cone normal of the swept circle at curve parameter t and surface point x:
    o1 = x - c(t) without its component along c'(t), rescaled to length r(t), then
    n ~ |c'|^2 o1 - r r' c' (algorithms.md's bona fide normal without the c'' term).
    Embree's round-curve `Ng` is this normal (measured: cosine 1 - 1e-7 at the same hits).

    **Arguments:** `points (N, 4, 3)`, `radii (N, 4)`, `t (N,)`, `x (N, 3)`.

    **Returns:** unit normals `(N, 3)`, float64.
    """
    P = np.asarray(points, np.float64)
    R = np.asarray(radii, np.float64)
    t = np.asarray(t, np.float64)[:, None]
    u = 1 - t
    c = u**3 * P[:, 0] + 3 * u * u * t * P[:, 1] + 3 * u * t * t * P[:, 2] + t**3 * P[:, 3]
    dP = P[:, 1:] - P[:, :-1]
    cd = 3 * (u * u * dP[:, 0] + 2 * u * t * dP[:, 1] + t * t * dP[:, 2])
    r = _radius_at(R, t[:, 0])[:, None]
    dR = R[:, 1:] - R[:, :-1]
    dr = 3 * (u[:, 0] ** 2 * dR[:, 0] + 2 * u[:, 0] * t[:, 0] * dR[:, 1] + t[:, 0] ** 2 * dR[:, 2])[:, None]
    cc = np.sum(cd * cd, -1, keepdims=True)
    o1 = np.asarray(x, np.float64) - c
    o1 = o1 - cd * np.sum(o1 * cd, -1, keepdims=True) / cc
    o1 = o1 / np.maximum(np.linalg.norm(o1, axis=-1, keepdims=True), 1e-300) * r
    n = cc * o1 - r * dr * cd
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300)


def _cos(a, b):
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    return np.sum(a * b, -1) / np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-300)


def agreement(emb: dict, ref: dict, o, d, points, radii) -> dict:
    """Embree against a reference (pj.intersect "exact", float64) on the same rays.

    **Arguments:** `emb` from `EmbreeCurves.intersect`; `ref` a dict of the reference's
    `hit`, `s`, `t`, `normal` arrays; the rays `o`, `d` `(N, 3)` and each ray's curve
    `points (N, 4, 3)`, `radii (N, 4)`.

    **Returns:** dict with `n`; `agree` (hit-flag agreement rate), `false_hits`,
    `false_misses` (rates over all rays); `ds_p50`, `ds_p99`, `ds_max` (|s_embree - s_ref|
    |d| / r(t_ref) over the rays both hit); `far` (rate, over all rays, of both-hit rays with
    |ds| / r > 0.1 or |dt| > 0.02: a different crossing); over the rays both hit at the same
    crossing:
    `cos_cone_min` (smallest cosine between Embree's Ng and the cone normal at the reference
    hit), `cos_exact_min` / `cos_exact_p1` (the same against the reference's normal).
    """
    ref_hit = np.asarray(ref["hit"], bool)
    eh = emb["hit"]
    both = eh & ref_hit
    d64 = np.asarray(d, np.float64)
    dn = np.linalg.norm(d64, axis=-1)[both]
    tr = np.asarray(ref["t"], np.float64)[both]
    rad = np.asarray(radii, np.float64)[both]
    ds = np.abs(emb["s"][both].astype(np.float64) - np.asarray(ref["s"], np.float64)[both])
    ds = ds * dn / _radius_at(rad, tr)
    dt = np.abs(emb["t"][both].astype(np.float64) - tr)
    same = (ds <= 0.1) & (dt <= 0.02)  # the same crossing (a different one is counted in `far`)
    ng = emb["ng"][both][same]
    x = (np.asarray(o, np.float64)[both] + np.asarray(ref["s"], np.float64)[both, None] * d64[both])[same]
    cone = cone_normal(np.asarray(points, np.float64)[both][same], rad[same], tr[same], x)
    c_cone = _cos(ng, cone)
    c_exact = _cos(ng, np.asarray(ref["normal"], np.float64)[both][same])
    nan = float("nan")
    q = (lambda v, p: float(np.percentile(v, p)) if v.size else nan)
    return dict(n=int(eh.size), agree=float(np.mean(eh == ref_hit)),
                false_hits=float(np.mean(eh & ~ref_hit)), false_misses=float(np.mean(~eh & ref_hit)),
                ds_p50=q(ds, 50), ds_p99=q(ds, 99), ds_max=float(ds.max()) if ds.size else nan,
                far=float(np.sum(~same)) / eh.size,
                cos_cone_min=float(c_cone.min()) if c_cone.size else nan,
                cos_exact_min=float(c_exact.min()) if c_exact.size else nan,
                cos_exact_p1=q(c_exact, 1))


def _radius_at(radii, t):
    """r(t) for radii (..., 4) Bezier coefficients."""
    t = np.asarray(t, np.float64)
    u = 1 - t
    b = np.stack([u**3, 3 * u * u * t, 3 * u * t * t, t**3], -1)
    return np.sum(np.asarray(radii, np.float64) * b, -1)


def _exact(o, d, points, radii, chunk=8192):
    """pj.intersect(method="exact") in float64 on pairs (o, d, points, radii), in fixed-size
    chunks (one compiled shape)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import phantom_jax as pj

    n = o.shape[0]
    f = jax.jit(lambda r, c: pj.intersect(r, c, "exact"))
    out = {k: [] for k in ("hit", "s", "t", "normal")}
    for a in range(0, n, chunk):
        b = min(a + chunk, n)
        pad = chunk - (b - a)

        def cut(x):
            x = np.asarray(x[a:b], np.float64)
            return np.concatenate([x, np.repeat(x[:1], pad, 0)]) if pad else x

        h = f(pj.Rays(cut(o), cut(d)), pj.Curves(cut(points), cut(radii)))
        for k in out:
            out[k].append(np.asarray(getattr(h, k))[: b - a])
    return {k: np.concatenate(v) for k, v in out.items()}


def _median_s(f, repeats):
    """`phantom_jax._compare.time_call`'s median seconds of `f()` (the package's one timing
    loop: a warm-up call, then the median of `repeats`, each ended by block_until_ready)."""
    from phantom_jax._compare import time_call

    return time_call(f, repeats=repeats).median_s


def bench_single_curve(n: int = 1 << 20, repeats: int = 5, threads: int = 2,
                       methods=("phantom",), packets=(16, 1), seed: int = 0) -> dict:
    """The issue's speed setting: `n` float32 rays at one bent, tapered curve
    (`bent_tapered_curve`, rays from `rays_at_curve`), Embree against `pj.intersect`.

    Embree: one scene of one segment, `threads` pthreads, each `packets` mode
    (rtcIntersect16 / rtcIntersect1), front-facing filter on. `pj.intersect(rays, curves,
    method)` with the curve of batch shape `()` broadcast against the `(n,)` rays (the call a
    user writes), jitted inside `pj.intersect`, warm. Every intersector runs once per round,
    in turn, for `repeats` rounds after one warm-up call each (`_compare.time_alternating`),
    and each timing is its median over the rounds, JAX results ended by
    `block_until_ready`: on this box the speed of the machine swings by 1.5-2x within
    seconds, so a ratio of medians taken one intersector after the other measured
    0.88-1.04x in three runs a minute apart (2026-12-24, session 28).

    **Returns:** dict with `n`, `threads`, `embree` ({packet: rays/s}), `embree_best`
    (rays/s of the faster packet mode) and `embree_best_packet`, `jax` ({method: rays/s}),
    `ratio` ({method: rays/s / embree_best}), `agree` ({method: hit-flag agreement with
    Embree on these rays}), `build_s`, `load` (os.getloadavg() before and after).
    """
    import jax

    import phantom_jax as pj
    from phantom_jax._compare import time_alternating

    load0 = os.getloadavg()
    cp, cr = bent_tapered_curve(np.float32)
    o, d = rays_at_curve(n, cp, cr, seed=seed, dtype=np.float32)
    scene = EmbreeCurves(cp[None], cr[None])
    rays, curves = pj.Rays(o, d), pj.Curves(cp, cr)
    calls, out = {}, {}
    for packet in packets:
        calls[("embree", packet)] = functools.partial(
            scene.intersect, o, d, threads=threads, packet=packet)

    def jax_call(m):
        # float32 rays: timed with x64 off (JAX's default) whatever the caller enabled (x64 on
        # was ~3x slower until the input guard's result codes became int32, commit 2468094)
        with jax.enable_x64(False):
            out[str(m)] = jax.block_until_ready(pj.intersect(rays, curves, m))
        return out[str(m)]

    for m in methods:
        calls[("jax", str(m))] = functools.partial(jax_call, m)
    sec = time_alternating(calls, repeats)
    emb_rate = {packet: n / sec[("embree", packet)] for packet in packets}
    best = max(emb_rate, key=emb_rate.get)
    emb = scene.intersect(o, d, threads=threads, packet=best)
    jax_rate = {str(m): n / sec[("jax", str(m))] for m in methods}
    agree = {str(m): float(np.mean(np.asarray(out[str(m)].hit) == emb["hit"])) for m in methods}
    return dict(n=n, threads=threads, embree=emb_rate, embree_best=emb_rate[best],
                embree_best_packet=best, jax=jax_rate,
                ratio={m: v / emb_rate[best] for m, v in jax_rate.items()}, agree=agree,
                build_s=scene.build_s, load=(load0, os.getloadavg()),
                hit_rate=float(np.mean(emb["hit"])), version=scene.version)


def print_single_curve(res: dict) -> None:
    """Print `bench_single_curve`'s result as a small markdown table and the ratios."""

    from phantom_jax._compare import device_string

    print(f"\n## {res['n']} float32 rays at one bent, tapered curve: pj.intersect vs Embree "
          f"{res['version'] // 10000}.{res['version'] // 100 % 100}.{res['version'] % 100} round Bezier curves\n")
    print(f"device {device_string('float32')}, Embree threads "
          f"{res['threads']}, {os.cpu_count()} cores, load before {tuple(round(x, 2) for x in res['load'][0])}, "
          f"after {tuple(round(x, 2) for x in res['load'][1])}; Embree hit rate {res['hit_rate']:.3f}, "
          f"scene build {res['build_s'] * 1e3:.1f} ms\n")
    print("| intersector | rays / s | / Embree | hit-flag agreement with Embree |")
    print("|---|---|---|---|")
    for packet, v in res["embree"].items():
        tag = " (best)" if packet == res["embree_best_packet"] else ""
        print(f"| Embree rtcIntersect{packet}, {res['threads']} threads{tag} | {v:.3g} | "
              f"{v / res['embree_best']:.2f} | - |")
    for m, v in res["jax"].items():
        print(f"| pj.intersect {m} | {v:.3g} | {res['ratio'][m]:.2f} | {res['agree'][m]:.5f} |")
    for m, r in res["ratio"].items():
        print(f"ratio {m} / Embree (best packet mode): {r:.3f}")


# bounds of the self-check. Embree is a float32 numerical intersector (cylinder subdivision,
# then 5 Jacobian steps) and decides the facing with its cone normal, so a few rays at the
# silhouette, grazing ones and ones near an open end flip; measured rates are in
# docs/embree.md (about 4e-4 of the "general" rays, 6e-5 on the bent curve).
MIN_AGREE = 0.995      # hit-flag agreement rate
MAX_DS_P99 = 1e-4      # |ds| / r, p99 over rays both hit (measured ~8e-6)
MAX_FAR = 2e-3         # rate of both-hit rays at a different crossing
MIN_COS_CONE = 0.999   # Embree's Ng against the cone normal at the same hit
MIN_COS_EXACT = 0.0    # ... against exact's normal: the same side (outward) at every hit


def self_check(quick: bool = False, threads: int = 2) -> bool:
    n_general = 8192 if quick else 32768
    n_curve = 1 << (14 if quick else 16)
    print(f"Embree peer: {library_path()}", flush=True)
    print(f"load before {os.getloadavg()}, {os.cpu_count()} cores, threads={threads}", flush=True)
    from phantom_jax import families

    rows = []

    # 1. the seeded "general" family, pairs: one scene of all curves, each ray restricted to
    #    its own curve (pair mode)
    rays, curves = families.make_family("general", n_general, seed=0, dtype=np.float32)
    o, d = np.asarray(rays.origins), np.asarray(rays.directions)
    p, r = np.asarray(curves.points), np.asarray(curves.radii)
    scene = EmbreeCurves(p, r)
    print(f"Embree version {scene.version}", flush=True)
    emb = scene.intersect(o, d, threads=threads, target=np.arange(n_general))
    ref = _exact(o, d, p, r)
    a = agreement(emb, ref, o, d, p, r)
    rows.append(("general (pairs)", a, float(np.mean(ref["hit"]))))
    raw = EmbreeCurves(p, r, front_facing=False).intersect(o, d, threads=threads, target=np.arange(n_general))
    inner = float(np.mean(raw["hit"] & ~emb["hit"] & ~ref["hit"]))
    back = float(np.mean(raw["hit"] & (np.sum(raw["ng"] * d, -1) >= 0)))

    # 1b. the facing rule on a straight tube (x axis, radius 0.1): rays from its axis miss
    #     (no inner wall), Embree's unfiltered answer is the inner wall at s = 0.1 / sin;
    #     a ray from outside hits the near wall at distance 2.9
    tube_p = np.array([[[-1, 0, 0], [-1 / 3, 0, 0], [1 / 3, 0, 0], [1, 0, 0]]], np.float32)
    tube_r = np.full((1, 4), 0.1, np.float32)
    ang = np.linspace(0.3, np.pi - 0.3, 16)
    od = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], -1).astype(np.float32)
    oz = np.zeros_like(od)
    inside = EmbreeCurves(tube_p, tube_r).intersect(oz, od, threads=threads)
    wall = EmbreeCurves(tube_p, tube_r, front_facing=False).intersect(oz, od, threads=threads)
    outside = EmbreeCurves(tube_p, tube_r).intersect(np.array([[0.2, 0, 3]], np.float32),
                                                     np.array([[0, 0, -1]], np.float32))
    facing_ok = (not inside["hit"].any() and wall["hit"].all()
                 and np.allclose(wall["s"], 0.1 / np.sin(ang), rtol=1e-4)
                 and outside["hit"][0] and abs(outside["s"][0] - 2.9) < 1e-5 and outside["ng"][0, 2] > 0)
    print(f"facing rule on a straight tube (rays from the axis miss, unfiltered Embree hits the "
          f"inner wall, outside ray hits at 2.9 with Ng up): {'ok' if facing_ok else 'WRONG'}", flush=True)
    failures = [] if facing_ok else ["facing rule on a straight tube"]

    # 2. one bent, tapered curve, many rays
    cp, cr = bent_tapered_curve()
    o2, d2 = rays_at_curve(n_curve, cp, cr, seed=1)
    one = EmbreeCurves(cp[None], cr[None])
    emb2 = one.intersect(o2, d2, threads=threads)
    p2, r2 = np.broadcast_to(cp, (n_curve, 4, 3)), np.broadcast_to(cr, (n_curve, 4))
    ref2 = _exact(o2, d2, p2, r2)
    a2 = agreement(emb2, ref2, o2, d2, p2, r2)
    rows.append(("bent tapered curve", a2, float(np.mean(ref2["hit"]))))

    print("\nEmbree front-facing hits vs pj.intersect(method='exact') in float64 (same float32 inputs)\n")
    print("| setting | rays | exact hit rate | flag agreement | false hits | false misses | "
          "|ds|/r p50 | |ds|/r p99 | |ds|/r max | other crossing | min cos(Ng, cone n) | cos(Ng, exact n) min / p1 |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, x, hr in rows:
        print(f"| {name} | {x['n']} | {hr:.3f} | {x['agree']:.5f} | {x['false_hits']:.5f} | {x['false_misses']:.5f} | "
              f"{x['ds_p50']:.2e} | {x['ds_p99']:.2e} | {x['ds_max']:.2e} | {x['far']:.5f} | "
              f"{x['cos_cone_min']:.6f} | {x['cos_exact_min']:.3f} / {x['cos_exact_p1']:.4f} |")
        failed = [k for k, bad in (("flag agreement", not x["agree"] >= MIN_AGREE),
                                    ("|ds|/r p99", not x["ds_p99"] <= MAX_DS_P99),
                                    ("other crossing", not x["far"] <= MAX_FAR),
                                    ("cos(Ng, cone n)", not x["cos_cone_min"] >= MIN_COS_CONE),
                                    ("cos(Ng, exact n)", not x["cos_exact_min"] > MIN_COS_EXACT)) if bad]
        failures += [f"{name}: {k}" for k in failed]
    print(f"\nwithout the filter (Embree's own rule), general: {back:.4f} of rays report a back-facing "
          f"crossing first; {inner:.4f} are hits where both the filtered Embree and exact miss "
          f"(inner wall through an open end)")

    # 3. rays/s on the single-curve setting (warm: one call first)
    for packet in (16, 1):
        reps = 3 if quick else 5
        sec = _median_s(lambda: one.intersect(o2, d2, threads=threads, packet=packet), reps)
        print(f"rays/s, one bent tapered curve, {n_curve} rays, rtcIntersect{packet}, {threads} threads: "
              f"{n_curve / sec:.3g} (median of {reps})", flush=True)
    print(f"load after {os.getloadavg()}")
    ok = not failures
    if failures:
        print("outside the bounds: " + "; ".join(failures))
    print(f"\nbounds: flag agreement >= {MIN_AGREE}, |ds|/r p99 <= {MAX_DS_P99}, other crossing <= {MAX_FAR}, "
          f"cos(Ng, cone n) >= {MIN_COS_CONE}, cos(Ng, exact n) > {MIN_COS_EXACT}: {'PASS' if ok else 'FAIL'}")
    return ok


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    if not available():
        print(f"Embree peer unavailable: {why_unavailable()}", file=sys.stderr)
        return 2
    return 0 if self_check(a.quick, a.threads) else 1


if __name__ == "__main__":
    sys.path.insert(0, str(HERE.parent))
    sys.exit(main(sys.argv[1:]))

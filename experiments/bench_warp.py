"""The optional Warp engine (`phantom_jax._warp.WarpPhantom`) against pure-JAX phantom and
Embree, in one run (float32, x64 off).

Setting: `experiments/_embree.bench_single_curve`'s (2^20 rays at one bent, tapered curve,
Embree 4 round Bezier curves on `--threads` threads, rtcIntersect16 and rtcIntersect1).
Rows, each a warm-up call then the median of `--repeats` calls ended by block_until_ready:

- `pj.intersect(rays, curve, method)` for pj.Phantom() and WarpPhantom() (the call a user
  writes: guard, chunking, frame, make_hit included);
- the Warp iteration alone on the lanes (`_warp.iterate_lanes` under jit, frame done
  beforehand): the kernel's own pairs/s;
- two halves of the batch at once, to see whether the Warp kernel can use both cores: (a)
  one jit with two independent Warp calls (does XLA run them concurrently?), (b) two Python
  threads each running the jitted iteration on one half.

Also the hit-flag agreement of WarpPhantom with pj.Phantom and with Embree on these rays.

`--scene M`: instead, scenes on `experiments/bench_scene.py`'s setting (curly hair of M
segments, `--side`^2 primary camera rays and as many random secondary rays): `pj.trace` with
pj.Phantom and with WarpPhantom as the pair kernel (the traversal is the JAX one of `_bvh`),
`_warp.trace` (traversal and phantom in one Warp kernel per ray, jitted) in one launch and
in two (XLA runs them one after another), Embree on the same curves and rays. The row
"pj.trace WarpPhantom" is the eager call a user writes (`_warp.trace_chunked`: the kernel
launched by `wp.launch` on blocks of `_warp._BLOCK` rays taken by `_warp.workers()` Python
threads, the default `_warp._EAGER_LAUNCH = True`); the row "eager, chunks as the jitted trace" the same
with each chunk the jitted trace, its kernel an XLA custom call; "trace kernel only" one
`wp.launch` of the kernel on inputs prepared beforehand (with its wide-node visits and
segment tests per ray). `--old REV`: also git revision REV's `_warp.py` (loaded beside the
working tree's, its Warp modules renamed): its jitted `trace`, its `trace_chunked` (what its
pj.trace ran) and its kernel alone, for an A/B in the same process; in pair mode its
WarpPhantom through pj.intersect (threads 1 and 2).

Every row also prints cpu/wall (process CPU seconds over wall seconds of the timed call):
about 1 for one busy core, about 2 for both (on a quiet machine), and rays per CPU second
(rays / s divided by cpu/wall). On a loaded machine the process gets a share of the cores
whatever its thread count (cpu/wall ~0.4-0.5 at load 10 on 2 cores, numpy's GIL-free QR in
two threads the same), so there the per-CPU-second column is the steadier one; on a quiet
machine rays / s is the answer.

    python experiments/bench_warp.py [--log2n 20] [--repeats 5] [--threads 2] [--old REV]
    python experiments/bench_warp.py --scene 10000 [--side 128] [--old REV] [--no-jax]
    python experiments/bench_warp.py --scene 10000 --side 512 --alternate [--old REV] [--repeats 7]
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _embree  # noqa: E402
from _style import float32_only  # noqa: E402


CPU = {}  # row -> cpu/wall of its median call


def _median_s(f, repeats, row=None):
    """Median wall seconds of `f()` (`phantom_jax._compare.time_call`: a warm-up call, then
    `repeats`); records the cpu/wall ratio of that median call under `row`."""
    from phantom_jax._compare import time_call

    tm = time_call(f, repeats=repeats)
    if row is not None:
        CPU[row] = tm.cpu_per_wall
    return tm.median_s


@float32_only
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--log2n", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--splits", type=int, default=1)
    ap.add_argument("--no-embree", action="store_true")
    ap.add_argument("--scene", type=int, default=0, help="segments of a curly-hair scene")
    ap.add_argument("--side", type=int, default=128, help="scene mode: side^2 rays per kind")
    ap.add_argument("--old", default=None,
                    help="also this git revision's _warp (scene mode: its trace; pair mode: its WarpPhantom)")
    ap.add_argument("--no-jax", action="store_true",
                    help="scene mode: skip the pure-JAX traversal (pj.trace Phantom, pair tests)")
    ap.add_argument("--alternate", action="store_true",
                    help="scene mode: only the eager pj.trace WarpPhantom, --old's and Embree, "
                         "round by round in one process (the ratios a drifting box allows)")
    args = ap.parse_args(argv)
    if args.scene and args.alternate:
        return alternate_main(args)
    if args.scene:
        return scene_main(args)

    import jax
    import jax.numpy as jnp

    import phantom_jax as pj
    from phantom_jax import _warp

    n = 1 << args.log2n
    load0 = os.getloadavg()
    from phantom_jax._compare import device_string

    print(f"device {device_string('float32')}, x64 {jax.config.jax_enable_x64}, n = {n}, "
          f"splits = {args.splits}, {os.cpu_count()} cores, load before {load0}", flush=True)
    cp, cr = _embree.bent_tapered_curve(np.float32)
    o, d = _embree.rays_at_curve(n, cp, cr, seed=0, dtype=np.float32)
    rays, curves = pj.Rays(o, d), pj.Curves(cp, cr)
    rows = {}

    emb = None
    if not args.no_embree and _embree.available():
        scene = _embree.EmbreeCurves(cp[None], cr[None])
        for packet in (16, 1):
            row = f"Embree rtcIntersect{packet}, {args.threads} threads"
            sec = _median_s(lambda: scene.intersect(o, d, threads=args.threads, packet=packet),
                            args.repeats, row)
            rows[row] = n / sec
        emb = scene.intersect(o, d, threads=args.threads, packet=16)

    hits = {}
    methods = {"pj.Phantom (pure JAX)": pj.Phantom(splits=args.splits),
               "WarpPhantom (pj.intersect)": _warp.WarpPhantom(splits=args.splits),
               "WarpPhantom(threads=2) (pj.intersect)": _warp.WarpPhantom(splits=args.splits, threads=2)}
    if args.old:  # the old tree's WarpPhantom, loaded beside this one (same process, A/B)
        old = _old_warp(args.old)
        methods[f"WarpPhantom at {args.old} (pj.intersect)"] = old.WarpPhantom(splits=args.splits)
        methods[f"WarpPhantom(threads=2) at {args.old} (pj.intersect)"] = old.WarpPhantom(
            splits=args.splits, threads=2)
    for name, m in methods.items():
        out = {}

        def call():
            out["h"] = jax.block_until_ready(pj.intersect(rays, curves, m))

        rows[name] = n / _median_s(call, args.repeats, name)
        hits[name] = out["h"]

    # the Warp iteration alone, on lanes prepared beforehand
    m = methods["WarpPhantom (pj.intersect)"]
    bo = jnp.broadcast_to(jnp.asarray(cp), (n, 4, 3))
    br = jnp.broadcast_to(jnp.asarray(cr), (n, 4))
    args6 = (jnp.asarray(o).T, jnp.asarray(d).T, jnp.zeros(n, jnp.float32),
             jnp.full(n, jnp.inf, jnp.float32), jnp.moveaxis(bo, 0, -1), jnp.moveaxis(br, 0, -1))

    @jax.jit
    def prep(*a):
        pieces, culled, _ = m.batch_pieces(*a)
        lanes = jax.tree_util.tree_map(_warp._to_lanes, pieces)
        return lanes, jnp.broadcast_to(culled, (m.splits, n)).reshape(-1)

    lanes, skip = jax.block_until_ready(prep(*args6))
    it = jax.jit(lambda lanes, skip: _warp.iterate_lanes(m, lanes, skip))
    row = "Warp iteration only (lanes ready)"
    rows[row] = n / _median_s(lambda: jax.block_until_ready(it(lanes, skip)), args.repeats, row)
    half = n * m.splits // 2
    cut = lambda tree, a, b: jax.tree_util.tree_map(lambda x: x[..., a:b], tree)
    la, sa = jax.block_until_ready(cut((lanes, skip), 0, half))
    lb, sb = jax.block_until_ready(cut((lanes, skip), half, 2 * half))
    row = "Warp iteration, one half"
    rows[row] = n / 2 / _median_s(lambda: jax.block_until_ready(it(la, sa)), args.repeats, row)

    @jax.jit
    def two(la, sa, lb, sb):
        return _warp.iterate_lanes(m, la, sa), _warp.iterate_lanes(m, lb, sb)

    row = "Warp iteration, two halves in one jit"
    rows[row] = n / _median_s(lambda: jax.block_until_ready(two(la, sa, lb, sb)), args.repeats, row)

    def threaded():
        ts = [threading.Thread(target=lambda a, b: jax.block_until_ready(it(a, b)), args=ab)
              for ab in ((la, sa), (lb, sb))]
        for t in ts:
            t.start()
        for t in ts:
            t.join()

    row = "Warp iteration, two halves in two Python threads"
    rows[row] = n / _median_s(threaded, args.repeats, row)

    load1 = os.getloadavg()
    print(f"\n| {n} float32 rays at one bent, tapered curve | rays / s | / pure-JAX phantom | cpu/wall | rays / CPU s | / pure-JAX phantom |")
    print("|---|---|---|---|---|---|")
    base = rows["pj.Phantom (pure JAX)"]
    base_c = base / CPU["pj.Phantom (pure JAX)"]
    for k, v in rows.items():
        c = CPU.get(k, float("nan"))
        print(f"| {k} | {v:.3g} | {v / base:.2f} | {c:.2f} | {v / c:.3g} | {v / c / base_c:.2f} |")
    hj, hw = hits["pj.Phantom (pure JAX)"], hits["WarpPhantom (pj.intersect)"]
    both = np.asarray(hj.hit & hw.hit)
    ds = np.abs(np.asarray(hj.s)[both] - np.asarray(hw.s)[both])
    print(f"\nWarp vs JAX phantom: hit flags equal {np.mean(np.asarray(hj.hit) == np.asarray(hw.hit)):.6f}, "
          f"max |ds| {ds.max() if ds.size else 0:.3g} over {both.sum()} common hits, iterations equal "
          f"{np.mean(np.asarray(hj.iterations) == np.asarray(hw.iterations)):.6f}")
    if emb is not None:
        print(f"Warp vs Embree: hit flags equal {np.mean(np.asarray(hw.hit) == emb['hit']):.6f}; "
              f"JAX vs Embree {np.mean(np.asarray(hj.hit) == emb['hit']):.6f}")
        best = max(v for k, v in rows.items() if k.startswith("Embree"))
        for k in [k for k in rows if not k.startswith("Embree") and "half" not in k]:
            print(f"ratio {k} / Embree best: {rows[k] / best:.3f}")
    print(f"load before {load0}, after {load1}")


def _old_warp(rev):
    """`phantom_jax/_warp.py` at git revision `rev` as module `phantom_jax._warp_old` (its
    Warp modules renamed, so that both trees' kernels coexist in this process)."""
    from _revisions import module_at

    def rename(src):
        src = src.replace('f"pj_phantom_{dtype_name}"', 'f"pjold_phantom_{dtype_name}"')
        return src.replace('f"pj_trace_{dtype_name}"', 'f"pjold_trace_{dtype_name}"')

    return module_at(rev, "phantom_jax/_warp.py", "phantom_jax._warp_old", rename)


def _kernel_launch(mod, ws, rays):
    """A function that runs `mod`'s trace kernel once on `rays` (inputs prepared here), and
    one that returns the curve column of its last output. `mod`: this tree's `_warp` or an
    old one (`_old_warp`, whose kernel takes the wp.Bvh id first)."""
    import jax

    wp = mod._wp()
    m = mod.Phantom()
    if hasattr(mod, "_prepare"):
        rr, fp, ip, _ = jax.jit(lambda r: mod._prepare(ws, r, m))(rays)
        head = ws.host_inputs()
        kern = mod._trace_kernel("float32").kernel
    else:  # before the own BVH: the wp.Bvh id and the segment rows
        fp, ip = mod._params(m, np.float32)
        rr = _old_rows(mod, ws, rays, m)
        fp = np.concatenate([np.asarray(fp), [ws.margin]]).astype(np.float32)
        head = [wp.array(np.asarray(a), device="cpu") for a in (ws.id_halves, ws.pr)]
        kern = mod._trace_kernel("float32").jax.kernel
    k = rr.shape[0]
    ins = head + [wp.array(np.asarray(a), device="cpu") for a in (rr, fp, ip)]
    outs = [wp.empty((k, mod._NIN), dtype=wp.float32, device="cpu"),
            wp.empty((k, 2), dtype=wp.float32, device="cpu"),
            wp.empty((k, 4), dtype=wp.int32, device="cpu")]
    threads = -(-k // getattr(mod, "_PACKET", 1))  # a thread per packet (session 30)
    launch = lambda: wp.launch(kern, dim=threads, inputs=ins, outputs=outs, device="cpu")
    if hasattr(mod, "_prepare"):
        launch()
        x = outs[0].numpy()
        print(f"  wide nodes visited / ray {x[:, 0].mean():.2f}, segments tested / ray "
              f"{x[:, 1].mean():.2f}", flush=True)
    return launch, lambda: outs[2].numpy()[:, 0]


def _old_rows(mod, ws, rays, m):
    """The ray rows of an old `_warp.trace` (its code inline, before `_prepare` existed)."""
    import jax.numpy as jnp

    from phantom_jax._scene import _ray_code

    o, d = jnp.asarray(rays.origins), jnp.asarray(rays.directions)
    tmin = jnp.broadcast_to(rays.tmin, rays.shape).reshape(-1)
    tmax = jnp.broadcast_to(rays.tmax, rays.shape).reshape(-1)
    bad = _ray_code(o, d, tmin, tmax) != 0
    dlen = jnp.linalg.norm(d, axis=-1)
    reach = jnp.linalg.norm(o - ws.centre, axis=-1) + ws.radius
    z0 = jnp.where(bad, 0, jnp.where(tmin < 0, jnp.maximum(tmin * dlen, -reach), 0))
    cols = [o, d, tmin[:, None], tmax[:, None], z0[:, None]]
    rr = jnp.where(bad[:, None], 0, jnp.concatenate(cols, axis=1))
    return np.asarray(jnp.concatenate([rr, bad[:, None].astype(o.dtype)], axis=1))


def _scene_and_rays(args):
    """`--scene`'s curly-hair curves (seed 0), their points and radii as numpy, and the rays
    of each kind: `args.side`^2 camera rays and as many random secondary rays
    (`bench_scene`'s)."""
    import bench_scene
    import phantom_jax as pj

    curves = pj.models.curly_hair(n_segments=args.scene, seed=0).to_curves()
    pts, rad = np.asarray(curves.points), np.asarray(curves.radii)
    flat = pts.reshape(-1, 3)
    kinds = {"primary": bench_scene.camera_rays(flat, args.side),
             "secondary": bench_scene.secondary_rays(flat, args.side * args.side)}
    return curves, pts, rad, kinds


def alternate_main(args):
    """`--scene M --alternate [--old REV]`: the eager `pj.trace(..., WarpPhantom())` of this
    tree, of REV's `_warp` (its `trace_chunked`) and Embree on the same rays, one call each
    per round (`_compare.time_alternating`), for 10^4-style scenes whose speed drifts between
    rows timed one after another; also whether REV gives the same bits in every Hit field."""
    import jax

    import phantom_jax as pj
    from phantom_jax import _warp
    from phantom_jax._compare import device_string, time_alternating

    curves, pts, rad, kinds = _scene_and_rays(args)
    n = args.side * args.side
    print(f"device {device_string('float32')}, curly hair {len(pts)} segments, {n} rays per "
          f"kind, {os.cpu_count()} cores, load before {os.getloadavg()}", flush=True)
    scene = pj.Scene(curves)
    ws, m = _warp.scene_for(scene), _warp.WarpPhantom()
    old = oscene = None
    if args.old:
        old = _old_warp(args.old)
        oscene = old.WarpScene(scene)
    emb = None if args.no_embree or not _embree.available() else _embree.EmbreeCurves(pts, rad)
    for kind, (o, d) in kinds.items():
        o, d = np.ascontiguousarray(o.reshape(-1, 3)), np.ascontiguousarray(d.reshape(-1, 3))
        rays = pj.Rays(o, d)
        calls = {"now": lambda: _warp.trace_chunked(ws, rays, m)}
        if old is not None:
            calls[args.old] = lambda: old.trace_chunked(oscene, rays, old.WarpPhantom())
        if emb is not None:
            calls["Embree"] = lambda: emb.intersect(o, d, threads=args.threads)
        rate = {k: n / t for k, t in time_alternating(calls, args.repeats).items()}
        line = ", ".join(f"{k} {v:.3g}" for k, v in rate.items())
        if old is not None:
            same = all(np.array_equal(a, b) for a, b in zip(
                jax.tree_util.tree_leaves(jax.device_get(calls["now"]())),
                jax.tree_util.tree_leaves(jax.device_get(calls[args.old]()))))
            line += f"; now / {args.old} {rate['now'] / rate[args.old]:.3f}, same bits {same}"
        if emb is not None:
            line += "; / Embree: " + ", ".join(
                f"{k} {v / rate['Embree']:.3f}" for k, v in rate.items() if k != "Embree")
        print(f"{kind} rays/s: {line}", flush=True)
    print(f"load after {os.getloadavg()}")


def scene_main(args):
    import jax

    import phantom_jax as pj
    from phantom_jax import _warp

    from phantom_jax._compare import device_string

    load0 = os.getloadavg()
    curves, pts, rad, kinds = _scene_and_rays(args)
    n = args.side * args.side
    print(f"device {device_string('float32')}, x64 {jax.config.jax_enable_x64}, curly hair "
          f"{len(pts)} segments, {n} rays per kind, {os.cpu_count()} cores, load before {load0}",
          flush=True)
    scene = pj.Scene(curves)
    t0 = time.perf_counter()
    wscene = _warp.WarpScene(scene)
    print(f"WarpScene build (BVH) {time.perf_counter() - t0:.3f} s", flush=True)
    traces = {f"_warp.trace (Warp traversal + phantom), threads={k}":
              jax.jit(lambda r, k=k: _warp.trace(wscene, r, threads=k)) for k in (1, 2)}
    if args.old:
        old = _old_warp(args.old)
        oscene = old.WarpScene(scene)
        traces[f"_warp.trace at {args.old}, threads=1"] = jax.jit(
            lambda r: old.trace(oscene, r, threads=1))
        traces[f"_warp.trace_chunked at {args.old} (its pj.trace)"] = (
            lambda r: old.trace_chunked(oscene, r, old.WarpPhantom()))
    emb = None
    if not args.no_embree and _embree.available():
        emb = _embree.EmbreeCurves(pts, rad)
    ref = "the eager pj.trace WarpPhantom" if args.no_jax else "pj.trace Phantom"
    print(f"\n| rays | intersector | rays / s | / {ref} | / Embree | cpu/wall | rays / CPU s | / Embree per CPU s | pair tests / ray | hit flags, curves = {ref}'s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for kind, (o, d) in kinds.items():
        rays = pj.Rays(o, d)
        rows, hits = {}, {}
        if emb is not None:
            row = "Embree, %d threads" % args.threads
            rows[row] = n / _median_s(
                lambda: emb.intersect(o, d, threads=args.threads), args.repeats, row)
        eager = (f"pj.trace WarpPhantom (eager; {_warp._BLOCK}-ray launches from "
                 f"{_warp.workers()} threads)")
        jax_rows = () if args.no_jax else (("pj.trace Phantom", pj.Phantom()),)
        for name, m in jax_rows + ((eager, _warp.WarpPhantom()),):
            rows[name] = n / _median_s(lambda: jax.block_until_ready(pj.trace(scene, rays, m)),
                                       args.repeats, name)
            # return_stats: the JAX traversal (pair tests per ray), skipped with --no-jax
            hits[name] = ((pj.trace(scene, rays, m), None) if args.no_jax
                          else pj.trace(scene, rays, m, return_stats=True))
        # the same eager call with the other chunk kind (_warp._EAGER_LAUNCH flipped): each
        # chunk the kernel by wp.launch (_warp._launch), or the jitted trace (custom call)
        default = _warp._EAGER_LAUNCH
        row = ("pj.trace WarpPhantom (eager, chunks as the jitted trace: custom call)" if default
               else "pj.trace WarpPhantom (eager, chunks by wp.launch)")
        _warp._EAGER_LAUNCH = not default
        try:
            m = _warp.WarpPhantom()
            rows[row] = n / _median_s(lambda: jax.block_until_ready(pj.trace(scene, rays, m)),
                                      args.repeats, row)
            hits[row] = (pj.trace(scene, rays, m), None)
        finally:
            _warp._EAGER_LAUNCH = default
        base = eager if args.no_jax else "pj.trace Phantom"
        for row, f in traces.items():
            rows[row] = n / _median_s(lambda: jax.block_until_ready(f(rays)), args.repeats, row)
            hits[row] = (f(rays), None)
        # the trace kernel alone (one wp.launch on host arrays, inputs made beforehand)
        kernels = {"trace kernel only (wp.launch, one thread)": _kernel_launch(_warp, wscene, rays)}
        if args.old:
            kernels[f"trace kernel only at {args.old}"] = _kernel_launch(old, oscene, rays)
        for row, (launch, curve) in kernels.items():
            rows[row] = n / _median_s(launch, args.repeats, row)
            same = np.mean(curve() == np.asarray(hits[base][0].curve))
            print(f"{kind}: {row}: curves = {base}'s {same:.5f}")
        best = max((v for k, v in rows.items() if k.startswith("Embree")), default=float("nan"))
        best_c = max((v / CPU[k] for k, v in rows.items() if k.startswith("Embree")),
                     default=float("nan"))
        for k, v in rows.items():
            tests = agree = "-"
            if k in hits:
                h, st = hits[k]
                ref = hits[base][0]
                tests = "-" if st is None else f"{float(np.mean(st['pair_tests'])):.1f}"
                agree = (f"{np.mean(np.asarray(h.hit) == np.asarray(ref.hit)):.5f}, "
                         f"{np.mean(np.asarray(h.curve) == np.asarray(ref.curve)):.5f}")
            c = CPU.get(k, float("nan"))
            print(f"| {kind} | {k} | {v:.3g} | {v / rows[base]:.2f} | {v / best:.3f} | "
                  f"{c:.2f} | {v / c:.3g} | {v / c / best_c:.3f} | {tests} | {agree} |")
    print(f"load before {load0}, after {os.getloadavg()}")


if __name__ == "__main__":
    main()

"""Stage profile of the pure-JAX phantom pair path (`pj.intersect(..., method="phantom")`).

What it shows: where the time of one `pj.intersect` call goes, as fractions of one run (the
machine is shared: only ratios within a run mean anything; `uptime`'s load is printed before
and after). Settings, float32 with x64 off (JAX's default):

- `curve`: `--log2n` (20) rays at one bent, tapered curve (`experiments/_embree.py`'s
  setting, the issue's single-curve benchmark);
- `general`: `--log2p` (18) pairs of the seeded "general" family.

Each at `--splits` (1 and 8). `pj.intersect` runs its kernel on chunks of `chunk` pairs
(65536 here, `_memory.PREFERRED_CHUNK`); the stages are timed on one chunk of that shape,
each stage its own `jax.jit` (a warm-up call, then the median of `--repeats`, ended by
`block_until_ready`), and scaled by the number of chunks:

- (a) guard: `_api._guarded_batch` (check_pair, sanitize, override) minus `batch_kernel`,
  and the chunk loop (gather + write): `pj.intersect` total minus chunks x guarded kernel;
- (b) `pair_pieces` + lanes + `piece_start`;
- (c) `run_lanes` (the lane loop);
- (d) `piece_result` + `pair_finish` (+ `make_hit`).

Stage jits cut fusions at their borders, so (b)+(c)+(d) need not sum to `batch_kernel`
exactly; the sum is printed beside it. Also printed: lane-steps (evaluations summed over
lanes, from `Hit.iterations`) per second of the lane loop, and counts in the optimised HLO
(`jax.jit(f).lower(...).compile().as_text()`): fusions and transposes of the whole
`batch_kernel`, of the epilogue (d), and of one `piece_step` on a `block` of lanes (the loop
fusions per step).

    python experiments/profile_phantom.py [--log2n 20] [--log2p 18] [--splits 1,8] [--repeats 3]
    python experiments/profile_phantom.py --quick     # 2^16 rays / pairs, 1 repeat
    python experiments/profile_phantom.py --rates [--embree]   # pj.intersect rays/s only

`--rates` skips the stages: it times `pj.intersect` alone per setting and splits (and, with
`--embree`, Embree 4 on the curve's rays, `_embree.EmbreeCurves`, rtcIntersect16, 2 threads),
so an old tree can be timed back to back: `PYTHONPATH=/tmp/old python
experiments/profile_phantom.py --rates` then the same without PYTHONPATH.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def _uptime():
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return str(os.getloadavg())


def _median(f, repeats):
    """Median wall seconds of `f()` after a warm-up call (the package's one timing loop)."""
    from phantom_jax._compare import time_call

    return time_call(f, repeats=repeats).median_s


def hlo_counts(f, *args):
    """(fusions, transposes, while loops) in the optimised HLO of `jax.jit(f)(*args)`."""
    import jax

    text = jax.jit(f).lower(*args).compile().as_text()
    fusions = len(re.findall(r"= [^=]*\bfusion\(", text))
    transposes = len(re.findall(r"\btranspose\(", text))
    whiles = len(re.findall(r"\bwhile\(", text))
    return fusions, transposes, whiles


def profile(name, rays, curves, method, chunk, repeats):
    import jax
    import jax.numpy as jnp

    import phantom_jax as pj
    from phantom_jax import _api, _schedule

    m = method
    n_total = int(np.prod(np.broadcast_shapes(rays.shape, curves.shape)))
    total = _median(lambda: pj.intersect(rays, curves, m), repeats)
    src = _api._Sources.build(rays, curves, (n_total,) if curves.shape == () else
                              tuple(np.broadcast_shapes(rays.shape, curves.shape)))
    c = min(chunk, n_total)
    n_chunks = -(-n_total // c)
    args = jax.block_until_ready(_api._minor_args(_api._gather(src, np.int32(0), chunk=c)))

    guarded = jax.jit(lambda *a: _api._guarded_batch(m, *a))
    kernel = jax.jit(lambda *a: m.batch_kernel(*a))
    vm = lambda f: jax.vmap(f, in_axes=-1, out_axes=-1)
    n = m.splits
    from phantom_jax._phantom import _to_lanes

    @jax.jit
    def pre(*a):
        pieces, culled, frame = m.batch_pieces(*a)
        lanes = jax.tree_util.tree_map(_to_lanes, pieces)
        culled_l = jnp.concatenate([culled] * n)  # as Phantom.batch_kernel
        it = vm(m.piece_start)(lanes, culled_l)
        return lanes, it, culled, frame

    @jax.jit
    def loop(it, lanes):
        return _schedule.run_lanes(vm(m.piece_step), vm(m.piece_running), it, lanes,
                                   first_pass=m.first_pass, block=m.block)

    def post_f(it, lanes, culled, frame, *a):
        res = vm(m.piece_result)(it, lanes)
        res = jax.tree_util.tree_map(lambda x: x.reshape((n, c)), res)
        o, d, _, _, points, radii = a
        return vm(m.pair_finish)(res, culled, frame, o, d, points, radii)

    post = jax.jit(post_f)
    t_guard = _median(lambda: guarded(*args), repeats)
    t_kernel = _median(lambda: kernel(*args), repeats)
    lanes, it0, culled, frame = jax.block_until_ready(pre(*args))
    t_pre = _median(lambda: pre(*args), repeats)
    it1 = jax.block_until_ready(loop(it0, lanes))
    t_loop = _median(lambda: loop(it0, lanes), repeats)
    t_post = _median(lambda: post(it1, lanes, culled, frame, *args), repeats)
    h = kernel(*args)
    # lane-steps of the loop: evaluations after the two endpoint cones of each started lane
    steps = int(np.sum(np.asarray(it1.counts & 0xFFFF)) - np.sum(np.asarray(it0.counts & 0xFFFF)))
    evals = float(np.mean(np.asarray(h.iterations)))

    k = n_chunks
    rows = [
        ("pj.intersect total", total),
        ("(a) chunk loop: gather + write (total - chunks x guarded)", total - k * t_guard),
        ("(a) guard: check / sanitize / override (guarded - kernel)", k * (t_guard - t_kernel)),
        ("    batch_kernel (one jit)", k * t_kernel),
        ("(b) pair_pieces + piece_start", k * t_pre),
        ("(c) run_lanes", k * t_loop),
        ("(d) piece_result + pair_finish + make_hit", k * t_post),
        ("    (b)+(c)+(d)", k * (t_pre + t_loop + t_post)),
    ]
    print(f"\n### {name}: {n_total} pairs, splits={n}, chunk {c} x {k}, "
          f"{n_total / total:.3g} pairs/s, {evals:.2f} evaluations/pair, "
          f"lane loop {steps / t_loop:.3g} lane-steps/s\n")
    print("| stage | s (all chunks) | fraction of total |")
    print("|---|---|---|")
    for label, s in rows:
        print(f"| {label} | {s:.3f} | {s / total:.2f} |")
    blk = min(m.block, n * c)
    sub = jax.tree_util.tree_map(lambda x: x[..., :blk], (it0, lanes))
    fk = hlo_counts(lambda *a: m.batch_kernel(*a), *args)
    fp = hlo_counts(post_f, it1, lanes, culled, frame, *args)
    fs = hlo_counts(vm(m.piece_step), *sub)
    print(f"\nHLO (fusions, transposes, whiles): batch_kernel {fk}, epilogue (d) {fp}, "
          f"one piece_step on {blk} lanes {fs}", flush=True)
    return dict(total=total, rate=n_total / total, pre=k * t_pre, loop=k * t_loop, post=k * t_post,
                guard=k * (t_guard - t_kernel), chunking=total - k * t_guard, step_fusions=fs[0])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--log2n", type=int, default=20)
    ap.add_argument("--log2p", type=int, default=18)
    ap.add_argument("--splits", default="1,8")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--settings", default="curve,general")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--rates", action="store_true", help="pj.intersect rates only")
    ap.add_argument("--embree", action="store_true", help="with --rates: Embree on the curve")
    a = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", False)
    import phantom_jax as pj
    from phantom_jax import _memory, families
    from phantom_jax._compare import device_string
    import _embree

    if a.quick:
        a.log2n, a.log2p, a.repeats = 16, 16, 1
    print(f"device {device_string('float32')}, x64 {jax.config.jax_enable_x64}, jax {jax.__version__}, "
          f"{os.cpu_count()} cores, phantom_jax from {os.path.dirname(pj.__file__)}")
    print(f"uptime before: {_uptime()}", flush=True)
    out = {}
    for setting in a.settings.split(","):
        if setting == "curve":
            cp, cr = _embree.bent_tapered_curve(np.float32)
            o, d = _embree.rays_at_curve(1 << a.log2n, cp, cr, seed=0, dtype=np.float32)
            rays, curves = pj.Rays(o, d), pj.Curves(cp, cr)
        else:
            rays, curves = families.make_family("general", 1 << a.log2p, seed=0, dtype=np.float32)
        if a.rates and a.embree and setting == "curve" and _embree.available():
            scene = _embree.EmbreeCurves(cp[None], cr[None])
            sec = _median(lambda: scene.intersect(o, d, threads=2, packet=16), a.repeats)
            out[("embree", 0)] = o.shape[0] / sec
            print(f"{setting}: Embree rtcIntersect16, 2 threads: {o.shape[0] / sec:.3g} rays/s", flush=True)
        for s in (int(x) for x in a.splits.split(",")):
            if a.rates:
                n_pairs = int(np.prod(np.broadcast_shapes(rays.shape, curves.shape)))
                m = pj.Phantom(splits=s)
                sec = _median(lambda: pj.intersect(rays, curves, m), a.repeats)
                out[(setting, s)] = n_pairs / sec
                print(f"{setting}: pj.intersect phantom splits={s}, {n_pairs} pairs: "
                      f"{n_pairs / sec:.3g} /s ({sec:.3f} s)", flush=True)
                continue
            out[(setting, s)] = profile(setting, rays, curves, pj.Phantom(splits=s),
                                        _memory.PREFERRED_CHUNK, a.repeats)
    print(f"\nuptime after: {_uptime()}", flush=True)
    return out


if __name__ == "__main__":
    main(sys.argv[1:])

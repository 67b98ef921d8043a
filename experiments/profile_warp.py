"""Where the Warp trace kernel spends its time: `perf` samples of the kernel's machine code.

Warp compiles the kernel with its own LLVM and loads it into anonymous memory, so `perf
report` names no symbol there. This script (1) runs the kernel alone (one `wp.launch` on
prepared inputs, as `bench_warp.py`'s "trace kernel only" row) on
`experiments/bench_scene.py`'s curly-hair scene and rays for `--seconds` under `perf record
-e cpu-clock` (software sampling: this VM has no hardware counters), (2) takes the kernel's
entry address from Warp (`wp_lookup` of its `_cpu_forward` symbol; the kernel body is
inlined into it), (3) maps every sample into the object file Warp loaded
(`ModuleExec.binary_path`) and prints the share of samples per 256-byte block of code and
the hottest instructions with the two before each, from `objdump -d` of that object. A sample lands on the instruction after a stall, so read a hot
line as "waiting on what came just before".

Needs `perf` and `objdump` (binutils) on the PATH and the `bench` extra (warp-lang).

    python experiments/profile_warp.py [--scene 10000] [--kind primary] [--seconds 8] [--top 25]

What it showed (2026-12-24, docs/speed.md "The Warp trace under perf"): a third of the
samples on AVX-512 gathers that clang had made of the node rows' strided loads, Warp's
NaN-aware min/max in the slab test, and at 10^5 segments the loads of a node row and of a
segment row (L2 misses).
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def _run_kernel(args, base_file):
    """The child run under perf: the kernel alone, repeatedly, for `args.seconds`."""
    import jax.numpy as jnp

    import bench_scene
    import bench_warp
    import phantom_jax as pj
    from phantom_jax import _warp

    curves = pj.models.curly_hair(n_segments=args.scene, seed=0).to_curves()
    flat = np.asarray(curves.points).reshape(-1, 3)
    ws = _warp.scene_for(pj.Scene(curves))
    n = args.side * args.side
    od = (bench_scene.camera_rays(flat, args.side) if args.kind == "primary"
          else bench_scene.secondary_rays(flat, n))
    rays = pj.Rays(jnp.asarray(od[0]).reshape(-1, 3), jnp.asarray(od[1]).reshape(-1, 3))
    launch, _ = bench_warp._kernel_launch(_warp, ws, rays)
    launch()  # compiled and loaded
    from warp._src.context import runtime

    kern = _warp._trace_kernel("float32").kernel
    exe = next(iter(kern.module.execs.values()))
    name = next(iter(exe.kernel_hooks))
    addr = runtime.llvm.wp_lookup(exe.handle.encode(), (name + "_cpu_forward").encode())
    with open(base_file, "w") as f:
        f.write(f"{addr} {exe.binary_path}\n")
    t0, calls = time.perf_counter(), 0
    while time.perf_counter() - t0 < args.seconds:
        launch()
        calls += 1
    dt = (time.perf_counter() - t0) / calls
    print(f"{args.scene} segments, {args.kind} rays: {n / dt:.3g} rays/s on one thread "
          f"({dt / n * 1e9:.0f} ns a ray), {calls} launches", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", type=int, default=10000, help="curly-hair segments")
    ap.add_argument("--kind", choices=("primary", "secondary"), default="primary")
    ap.add_argument("--side", type=int, default=512, help="side^2 rays")
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--top", type=int, default=25, help="hottest instructions printed")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return _run_kernel(args, args.child)
    work = tempfile.mkdtemp()
    base_file, data = os.path.join(work, "base.txt"), os.path.join(work, "perf.data")
    cmd = [sys.executable, os.path.abspath(__file__), "--scene", str(args.scene), "--kind",
           args.kind, "--side", str(args.side), "--seconds", str(args.seconds),
           "--child", base_file]
    subprocess.run(["perf", "record", "-q", "-e", "cpu-clock", "-F", "5000", "-o", data, "--",
                    *cmd], check=True)
    addr, obj = open(base_file).read().split(maxsplit=1)
    addr, obj = int(addr), obj.strip()
    ips = subprocess.run(["perf", "script", "-i", data, "-F", "ip"], capture_output=True,
                         text=True, check=True).stdout.split()
    dis = subprocess.run(["objdump", "-d", "--no-show-raw-insn", obj], capture_output=True,
                         text=True, check=True).stdout
    code = [(int(m.group(1), 16), m.group(2).strip())
            for m in re.finditer(r"^\s+([0-9a-f]+):\s+(.*)$", dis, re.M)]
    size = code[-1][0] + 16 if code else 0
    hits = collections.Counter(ip - addr for ip in (int(x, 16) for x in ips)
                               if 0 <= ip - addr < size)
    total = sum(hits.values())
    print(f"{len(ips)} samples, {total} in the kernel ({obj})")
    if not total:
        return
    blocks = collections.Counter()
    for off, k in hits.items():
        blocks[off // 256 * 256] += k
    print("\nshare of the kernel's samples per 256 bytes of code (>= 1%):")
    for off, k in sorted(blocks.items()):
        if k >= 0.01 * total:
            print(f"  {off:6x}  {100 * k / total:5.1f}%")
    index = {off: i for i, (off, _) in enumerate(code)}
    print(f"\nthe {args.top} hottest instructions, each with the two before it:")
    for off, k in sorted(hits.most_common(args.top)):
        i = index.get(off)
        if i is None:
            continue
        before = "; ".join(ins for _, ins in code[max(i - 2, 0):i])
        print(f"  {off:6x}  {100 * k / total:5.1f}%  {code[i][1]:<44s} after: {before}")


if __name__ == "__main__":
    main()

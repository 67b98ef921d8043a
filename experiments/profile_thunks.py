"""Profile: where a method's batch kernel spends its time, per XLA thunk (fusion, copy, loop).

What it does: jits `method.batch_kernel` on N pairs of a seeded family (the batch-minor
arrays `pj.intersect` hands it, one device), warms it up, then runs it `--calls` times inside
`jax.profiler.trace(..., create_perfetto_trace=True)`. XLA's CPU runtime records one event per
thunk; the script sums their durations per thunk name and, through each fusion's `op_name` in
the compiled HLO text, per function (the innermost named `jit(...)` the fusion came from:
map_live's and run_lanes' blocks carry the name of the function they run, e.g. `cert`,
`iterate`, `refine`, `solve` in certified phantom). Durations are per call and summed over
XLA's threads (a fusion split over both cores counts twice), so the shares, not the sums,
compare with wall time; loop thunks (`while...`) include the thunks inside them and are left
out of the per-function table.

Usage:
    python experiments/profile_thunks.py                       # certified, 65536 general pairs
    python experiments/profile_thunks.py --method phantom --n 262144
    python experiments/profile_thunks.py --family hits --top 40

Needs nothing beyond jax (the trace is written to a temporary directory and read back as
JSON); docs/speed.md ("2026-12-24, later") used it to find certified's stacked pieces.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import tempfile

import jax
import numpy as np

from phantom_jax import families
from phantom_jax._base import resolve_method
from phantom_jax._compare import batch_minor_args


def op_names(hlo_text: str) -> dict:
    """Instruction name -> `op_name` metadata, from compiled HLO text."""
    pat = re.compile(r"^\s*%?([\w.\-]+) = [^\n]*?metadata=\{op_name=\"([^\"]*)\"", re.M)
    return {m.group(1): m.group(2) for m in pat.finditer(hlo_text)}


def where_from(op_name: str) -> str:
    """The innermost named jit of an `op_name`, or `top:<primitive>` for the outer program."""
    jits = re.findall(r"jit\(([^)]*)\)", op_name)
    if len(jits) > 1:
        return jits[-1]
    parts = op_name.split("/")
    return "top:" + (parts[-1] if len(parts) > 1 else (op_name or "?"))


def profile(fn, args, calls: int):
    """`{thunk name: (total us, count)}` over `calls` calls of `fn(*args)`, from XLA's trace."""
    jax.block_until_ready(fn(*args))
    jax.block_until_ready(fn(*args))
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            for _ in range(calls):
                jax.block_until_ready(fn(*args))
        path = glob.glob(os.path.join(tmp, "**", "perfetto_trace.json.gz"), recursive=True)[0]
        doc = json.load(gzip.open(path))
    events = doc["traceEvents"] if isinstance(doc, dict) else doc
    out = collections.defaultdict(lambda: [0.0, 0])
    for e in events:
        if e.get("ph") == "X" and not e["name"].startswith(("$", "Thunk")):
            out[e["name"]][0] += e.get("dur", 0)
            out[e["name"]][1] += 1
    return out


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--method", default="certified")
    p.add_argument("--family", default="general")
    p.add_argument("--n", type=int, default=65536)
    p.add_argument("--dtype", default="float32")
    p.add_argument("--calls", type=int, default=3)
    p.add_argument("--top", type=int, default=25)
    a = p.parse_args(argv)
    if a.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    dtype = np.dtype(a.dtype).type
    rays, curves = families.make_family(a.family, a.n, seed=0, dtype=dtype)
    method = resolve_method(a.method, {})
    args = batch_minor_args(rays, curves)
    fn = jax.jit(method.batch_kernel)
    names = op_names(fn.lower(*args).compile().as_text())
    thunks = profile(fn, args, a.calls)
    per = lambda us: us / a.calls / 1000
    print(f"{a.method} on {a.n} {a.family} {a.dtype} pairs, one device "
          f"({jax.devices()[0].platform}), {a.calls} calls; ms per call, summed over threads\n")
    print("| thunk | ms | count per call | from |")
    print("|---|---|---|---|")
    ranked = sorted(thunks.items(), key=lambda kv: -kv[1][0])
    for name, (us, k) in ranked[: a.top]:
        print(f"| {name} | {per(us):.2f} | {k / a.calls:.0f} | {where_from(names.get(name, '?'))} |")
    by = collections.Counter()
    for name, (us, _) in thunks.items():
        if not name.startswith(("while", "conditional", "call")):
            by[where_from(names.get(name, "?"))] += us
    total = sum(by.values())
    print("\n| from | ms | share |")
    print("|---|---|---|")
    for where, us in by.most_common(a.top):
        print(f"| {where} | {per(us):.2f} | {us / total:.0%} |")


if __name__ == "__main__":
    main()

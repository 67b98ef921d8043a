"""Peak resident memory of one call, measured in a fresh subprocess (the memory benchmarks).

`bench_memory.py` and `bench_scale.py` share this: each configuration is a small Python
program (`code`) run by `run_child` in a fresh interpreter (no compilation cache, so a
user's first call is what is measured), which imports this module and brackets the call
with `measure`:

```python
from _rss import measure, emit
out, m = measure(lambda: pj.intersect_pairwise(rays, curves))
emit(dict(m, hits=int(out.hit.sum())))     # one JSON line on stdout, read by run_child
```

- `base`: the resident set just before the call (`VmRSS`; JAX initialised, inputs built);
- `peak`: the process's peak resident set during the call (`VmHWM` of /proc/self/status,
  reset to the current resident set just before it through /proc/self/clear_refs, Linux
  >= 4.0; elsewhere the process peak);
- `measured = peak - base`: what the call added; `wall_s`: its seconds (blocked until ready).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def status(key: str) -> int:
    """A `/proc/self/status` field in bytes (`VmRSS`, `VmHWM`), or -1 when unknown."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return -1


def reset_peak():
    """Reset `VmHWM` to the current resident set (a no-op where the kernel does not allow)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def measure(call):
    """`(result, dict(base, peak, measured, wall_s))` of `call()`, blocked until ready."""
    import jax

    base = status("VmRSS")
    reset_peak()
    t0 = time.perf_counter()
    out = jax.block_until_ready(call())
    wall = time.perf_counter() - t0
    peak = status("VmHWM")
    return out, dict(base=base, peak=peak, measured=peak - base, wall_s=wall)


def emit(row: dict):
    """Print the child's result as the last line of stdout (what `run_child` reads)."""
    print(json.dumps(row), flush=True)


def run_child(code: str, args, timeout: float, *, cache: bool = False,
              show_stderr: bool = False) -> dict:
    """Run `code` in a fresh interpreter with `args` as `sys.argv[1:]` (this folder and the
    repository on its path; no persistent compilation cache unless `cache`); its last stdout
    line parsed as JSON, or `{"error": ...}`. `show_stderr`: the child's stderr goes to ours
    (progress lines) instead of being kept for the error message."""
    env = dict(os.environ)
    if not cache:
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env["PYTHONPATH"] = os.pathsep.join([HERE, ROOT] + [p for p in [env.get("PYTHONPATH")] if p])
    cmd = [sys.executable, "-c", code, *map(str, args)]
    try:
        r = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=None if show_stderr else subprocess.PIPE,
                           text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return dict(error=f"timeout after {timeout} s")
    if r.returncode != 0:
        err = (r.stderr or "").strip().splitlines()
        return dict(error=err[-1] if err else f"exit {r.returncode}")
    return json.loads(r.stdout.strip().splitlines()[-1])

"""`compare`: every method against the exact oracle on the same pairs.

Accuracy is measured on the pairs where both the method and the reference hit:
`|ds| / r` is the hit-distance error in world units divided by the tube radius at the
reference hit, `|dt|` the curve-parameter error, and the normal error the angle between the
two normals. Agreement counts the pairs whose hit flag matches the reference; false hits
(method hits, reference misses) and false misses are listed apart. Speed is pair tests per
second of the jitted batched call, after a warm-up call, median of `repeats` timed calls,
each ended by `block_until_ready`.
"""

from __future__ import annotations

import dataclasses
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from ._api import intersect
from ._base import available_methods, resolve_method
from ._bezier import radius_at
from ._types import Curves, Hit, Rays


@dataclasses.dataclass
class MethodStats:
    """One row of a comparison table."""

    method: str
    pairs: int
    hits: int
    agreement: float
    false_hits: int
    false_misses: int
    ds_p50: float
    ds_p99: float
    ds_max: float
    dt_p99: float
    normal_deg_p99: float
    normal_deg_max: float
    iter_mean: float
    iter_max: int
    pairs_per_s: float
    failures: int  # pairs with a non-zero result code


@dataclasses.dataclass
class Comparison:
    """The result of `compare`: rows per method, plus the setting they were measured in."""

    rows: list[MethodStats]
    dtype: str
    device: str
    reference: str

    def as_dict(self) -> dict[str, np.ndarray]:
        """Column name -> array over methods (easy to plot)."""
        cols = [f.name for f in dataclasses.fields(MethodStats)]
        return {c: np.asarray([getattr(r, c) for r in self.rows]) for c in cols}

    def to_markdown(self) -> str:
        head = (
            "| method | hits | agree | false hit | false miss | \\|ds\\|/r p50 | p99 | max "
            "| \\|dt\\| p99 | normal deg p99 | iter mean | iter max | pairs/s |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
        )
        lines = []
        for r in self.rows:
            lines.append(
                f"| {r.method} | {r.hits} | {100 * r.agreement:.2f}% | {r.false_hits} | "
                f"{r.false_misses} | {r.ds_p50:.2e} | {r.ds_p99:.2e} | {r.ds_max:.2e} | "
                f"{r.dt_p99:.1e} | {r.normal_deg_p99:.2e} | {r.iter_mean:.1f} | {r.iter_max} | "
                f"{r.pairs_per_s:.3g} |"
            )
        foot = (
            f"\n{self.rows[0].pairs if self.rows else 0} pairs, dtype {self.dtype}, device "
            f"{self.device}, reference '{self.reference}'.\n"
        )
        return head + "\n".join(lines) + "\n" + foot

    def __str__(self) -> str:
        return self.to_markdown()


def _label(method) -> str:
    return method if isinstance(method, str) else repr(method)


@dataclasses.dataclass
class Timing:
    """What `time_call` measured."""

    result: object  # the warm-up call's return value
    median_s: float  # median wall seconds of the timed calls
    first_s: float  # wall seconds of the warm-up call (compile included)
    cpu_per_wall: float = float("nan")  # process CPU seconds / wall seconds of the median call


def time_call(f, *args, repeats: int = 3) -> Timing:
    """Time `f(*args)` the one way every benchmark here does: one warm-up call (compiling),
    then the median wall time of `repeats` calls, each ended by `jax.block_until_ready`
    (and the process's CPU time over the wall time of that median call: how many threads
    it kept busy)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(*args))
    first = time.perf_counter() - t0
    times, cpus = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    mid = int(np.argsort(times)[len(times) // 2])
    return Timing(out, float(np.median(times)), first, cpus[mid] / max(times[mid], 1e-12))


def time_alternating(calls: dict, rounds: int) -> dict:
    """`time_call` for calls that must share one machine state: one warm-up call each, then
    `rounds` rounds in which every call runs once, in turn (each ended by
    `jax.block_until_ready`). **Returns:** `{name: median seconds}`."""
    for f in calls.values():
        jax.block_until_ready(f())
    times = {k: [] for k in calls}
    for _ in range(rounds):
        for k, f in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f())
            times[k].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in times.items()}


def use_cpu_devices(argv) -> int:
    """For a benchmark's `__main__`: start JAX with `K` host devices from `--cpu-devices K` in
    `argv` (default: one per core, `os.cpu_count()`), so that `pj.intersect` and `pj.trace`
    split their pairs and rays over the cores (`_api` module docstring). Must run before JAX
    computes anything; when JAX has started already (a benchmark's `main` called from another
    script), nothing changes. **Returns:** the number of devices JAX will use."""
    k = os.cpu_count() or 1
    for i, a in enumerate(argv):
        if a.startswith("--cpu-devices="):
            k = int(a.split("=", 1)[1])
        elif a == "--cpu-devices" and i + 1 < len(argv):
            k = int(argv[i + 1])
    try:
        jax.config.update("jax_num_cpu_devices", k)
    except RuntimeError:  # the backend is up already: keep its devices
        return len(jax.devices())
    return k


def add_cpu_devices_arg(parser) -> None:
    """`--cpu-devices K` for a benchmark's argument parser (read by `use_cpu_devices`)."""
    parser.add_argument(
        "--cpu-devices", type=int, default=None,
        help="host devices JAX starts with on a CPU (default: one per core; 1: JAX's default "
             "single device, its intra-op threads then share the cores)")


def device_string(dtype=None) -> str:
    """`platform:device_kind` of the default device, and the dtype when given."""
    devs = jax.devices()
    dev = devs[0]
    s = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
    if len(devs) > 1:
        s = f"{s} x {len(devs)} devices"
    return s if dtype is None else f"{s}, {np.dtype(dtype).name}"


def batch_minor_args(rays: Rays, curves: Curves) -> tuple:
    """`(o, d, tmin, tmax, points, radii)` of `n` paired rays and curves (1-D batch `(n,)`),
    batch-minor as `pj.intersect` hands them to a method's `batch_kernel`: for benchmarks and
    profiles that time or compile a kernel without the input guard."""
    mv = lambda x: jnp.moveaxis(jnp.asarray(x), 0, -1)
    n = rays.origins.shape[0]
    bc = lambda x: jnp.broadcast_to(jnp.asarray(x), (n,))
    return (mv(rays.origins), mv(rays.directions), bc(rays.tmin), bc(rays.tmax),
            mv(curves.points), mv(curves.radii))


def timed_intersect(rays: Rays, curves: Curves, method, repeats: int = 3) -> tuple[Hit, float]:
    """`intersect` (jitted inside) timed by `time_call`. **Returns:** `(hit, seconds)`."""
    tm = time_call(intersect, rays, curves, resolve_method(method, {}), repeats=repeats)
    return tm.result, tm.median_s


def _angle_deg(a, b):
    # atan2(|a x b|, a . b): accurate for nearly equal vectors, where arccos is not
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def _radius_at(curves: Curves, t):
    """r(t) in float64 on the broadcast batch of `curves` and `t` (numpy)."""
    return radius_at(np.asarray(curves.radii, np.float64), np.asarray(t, np.float64))


def stats_against(hit: Hit, ref: Hit, rays: Rays, curves: Curves, *, name: str, seconds: float) -> MethodStats:
    """The comparison row of one method's `hit` against the reference `ref`."""
    h = np.asarray(hit.hit).ravel()
    hr = np.asarray(ref.hit).ravel()
    both = h & hr
    n = h.size
    dlen = np.linalg.norm(np.asarray(rays.directions, np.float64), axis=-1)
    dlen = np.broadcast_to(dlen, hit.s.shape).ravel()
    r_ref = _radius_at(curves, np.asarray(ref.t)).ravel()
    s = np.asarray(hit.s, np.float64).ravel()
    sr = np.asarray(ref.s, np.float64).ravel()
    ds = np.abs(s[both] - sr[both]) * dlen[both] / r_ref[both]
    dtt = np.abs(np.asarray(hit.t, np.float64) - np.asarray(ref.t, np.float64)).ravel()[both]
    nrm = np.asarray(hit.normal, np.float64).reshape(-1, 3)[both]
    nrm_ref = np.asarray(ref.normal, np.float64).reshape(-1, 3)[both]
    ang = _angle_deg(nrm, nrm_ref)
    pct = lambda x, q: float(np.percentile(x, q)) if x.size else 0.0
    it = np.asarray(hit.iterations).ravel()
    return MethodStats(
        method=name,
        pairs=n,
        hits=int(h.sum()),
        agreement=float(np.mean(h == hr)),
        false_hits=int(np.sum(h & ~hr)),
        false_misses=int(np.sum(~h & hr)),
        ds_p50=pct(ds, 50),
        ds_p99=pct(ds, 99),
        ds_max=float(ds.max()) if ds.size else 0.0,
        dt_p99=pct(dtt, 99),
        normal_deg_p99=pct(ang, 99),
        normal_deg_max=float(ang.max()) if ang.size else 0.0,
        iter_mean=float(it.mean()),
        iter_max=int(it.max()),
        pairs_per_s=n / seconds if seconds > 0 else float("nan"),
        failures=int(np.sum(np.asarray(hit.result) != 0)),
    )


def compare(
    rays: Rays,
    curves: Curves,
    methods=None,
    *,
    reference="exact",
    repeats: int = 3,
) -> Comparison:
    """Intersect the same pairs by every method and measure each against the reference.

    **Arguments:**

    - `rays`, `curves`: broadcastable batches, as for `intersect`.
    - `methods`: names or method objects; default every registered method
      (`pj.available_methods()`).
    - `reference`: the oracle (default the exact swept-circle intersector).
    - `repeats`: timed calls per method (after one warm-up call); the median is reported.

    **Returns:** a `Comparison` (`.rows`, `.to_markdown()`, `.as_dict()`).
    """
    methods = available_methods() if methods is None else methods
    ref, ref_time = timed_intersect(rays, curves, reference, repeats)
    rows = []
    for m in methods:
        if _label(m) == _label(reference):
            hit, secs = ref, ref_time
        else:
            hit, secs = timed_intersect(rays, curves, m, repeats)
        rows.append(stats_against(hit, ref, rays, curves, name=_label(m), seconds=secs))
    return Comparison(
        rows=rows,
        dtype=str(rays.dtype),
        device=device_string(),
        reference=_label(reference),
    )

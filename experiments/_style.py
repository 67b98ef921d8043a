"""One plotting style for every experiment script (STYLE.md item 11).

Usage, at the top of an experiment::

    from experiments import _style as style   # or: import _style as style (run as a script)
    style.apply()
    fig, ax = plt.subplots()
    ...
    style.save(fig, "dt_curves")      # -> figures/dt_curves.png, printed and returned

`color(method)` gives each intersector one colour in every figure; `FIGURES` is the output
folder (the repository's figures/, whatever the working directory).

`run(rays, curves, method)` is the batched intersection every experiment shares: it feeds
`pj.intersect` fixed-size chunks of `CHUNK` pairs, so each (method, dtype) is compiled once
per process even when `python -m paper_repro` runs all the scripts in one go (compilation,
not running, is most of a quick run on a CPU: 3-35 s of CPU per method and dtype, against
well under a second to run a chunk). A batch smaller than `CHUNK` costs a whole chunk, so
batch sizes are best multiples of it. `run_one` sends one pair the same way, and `timed`
measures pairs/s on the same compiled chunk shape.
"""

from __future__ import annotations

import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent
FIGURES = ROOT / "figures"

# Colours follow the method registry (`pj.available_methods()`, the one list of methods):
# the reference (exact) is black and the paper's method (phantom) red in every figure; the
# other registered methods take PALETTE's colours in the registry's (sorted) order.
PINNED = {"exact": "#222222", "phantom": "#d62728"}
PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22")
PHANTOM_SHADE = "#bbbbbb"  # regions where det <= 0 (phantom cone hits)
DPI = 120


def float32_only(main):
    """Decorator for a float32-only script's `main`: it runs with x64 off whatever the caller
    enabled (`python -m paper_repro` turns it on for the float64 scripts), as a float32 user
    runs (JAX's default). Until commit 2468094 x64 on also made the float32 kernels 3-4x
    slower (int64 result codes in the input guard); now both settings give the same float32
    answers bit for bit and about the same speed."""
    import functools

    @functools.wraps(main)
    def wrapped(*args, **kwargs):
        import jax

        with jax.enable_x64(False):
            return main(*args, **kwargs)

    return wrapped


def method_colors() -> dict:
    """Method name -> colour, for every registered method."""
    import phantom_jax as pj

    others = [m for m in pj.available_methods() if m not in PINNED]
    return {**PINNED, **{m: PALETTE[i % len(PALETTE)] for i, m in enumerate(others)}}


def color(method) -> str | None:
    """The colour of a method, by name or object (`Phantom(splits=8)` is phantom's);
    None (matplotlib's default cycle) for anything unregistered."""
    return method_colors().get(str(method).split("(")[0].lower())


def apply() -> None:
    """Set the shared rcParams (call once per script, before making figures)."""
    plt.rcParams.update(
        {
            "figure.dpi": DPI,
            "savefig.dpi": DPI,
            "savefig.bbox": "tight",
            "font.size": 9,
            "axes.titlesize": 10,
            "axes.labelsize": 9,
            "legend.fontsize": 8,
            "xtick.labelsize": 8,
            "ytick.labelsize": 8,
            "axes.grid": True,
            "grid.alpha": 0.3,
            "axes.spines.top": False,
            "axes.spines.right": False,
            "lines.linewidth": 1.4,
            "image.cmap": "viridis",
        }
    )


CHUNK = 2048

# Equal method objects share one jit cache entry (pj.Phantom(splits=8) built in two scripts is
# one compile). What the quick run compiles: exact, phantom, cpa, linearized, cylinders and
# Phantom(splits=8) in float64, phantom in float32, one ablation (bisect_every=0); the full
# run adds Phantom(splits=2), clamp=10, certified=True and the float32 baselines. A new
# variant in quick mode costs 3-35 s of CPU: add one only where a figure needs it.


def run(rays, curves, method="phantom", chunk: int = CHUNK):
    """`pj.intersect` of paired batches `(n,)`, in chunks of `chunk` pairs; numpy `Hit`."""
    import jax
    import numpy as np

    import phantom_jax as pj

    n = rays.shape[0]
    pad = (-n) % chunk
    idx = np.concatenate([np.arange(n), np.zeros(pad, int)])
    outs = []
    for i in range(0, n + pad, chunk):
        sl = idx[i : i + chunk]
        outs.append(jax.device_get(pj.intersect(rays[sl], curves[sl], method)))
    return jax.tree_util.tree_map(lambda *x: np.concatenate(x)[:n], *outs)


def run_one(o, d, points, radii, method="phantom"):
    """One pair through `run` (padded to a chunk, so no new compile): a numpy `Hit` of
    scalars."""
    import jax
    import numpy as np

    import phantom_jax as pj

    rays = pj.Rays(np.asarray(o)[None], np.asarray(d)[None])
    curves = pj.Curves(np.asarray(points)[None], np.asarray(radii)[None])
    return jax.tree_util.tree_map(lambda x: x[0], run(rays, curves, method))


def timed(rays, curves, method, repeats: int = 3, chunk: int = CHUNK):
    """Pairs/s of `pj.intersect` on the first `chunk` pairs (the compiled chunk shape of
    `run`), timed by `time_call`."""
    import numpy as np

    import phantom_jax as pj

    idx = np.arange(chunk) % rays.shape[0]
    return chunk / time_call(pj.intersect, rays[idx], curves[idx], method, repeats=repeats).median_s


def time_call(f, *args, repeats: int = 3):
    """The one timing loop of the experiments and benchmarks (`phantom_jax._compare.time_call`):
    a warm-up call, then the median of `repeats` calls, each ended by `block_until_ready`.
    **Returns:** a `Timing` (`.result`, `.median_s`, `.first_s`)."""
    from phantom_jax._compare import time_call as tc

    return tc(f, *args, repeats=repeats)


def device(dtype=None) -> str:
    """`platform:device_kind[, dtype]`: what every benchmark prints with its numbers."""
    from phantom_jax._compare import device_string

    return device_string(dtype)


SAVED: list = []  # every path `save` wrote in this process (paper_repro attributes figures)


def save(fig, name: str) -> pathlib.Path:
    """Write `fig` to figures/<name>.png, close it, print the path and return it."""
    FIGURES.mkdir(parents=True, exist_ok=True)
    path = FIGURES / f"{name}.png"
    fig.savefig(path)
    SAVED.append(str(path))
    plt.close(fig)
    print(f"wrote {path}", flush=True)
    return path

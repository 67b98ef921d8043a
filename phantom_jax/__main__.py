"""Command line: `python -m phantom_jax compare [--quick] [--n N] [--dtype ...] [--out FILE]`.

`compare` intersects seeded families of random rays and curves by every method, measures
each against the exact method, and prints (and optionally writes) markdown tables.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def _compare(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    import phantom_jax as pj
    from phantom_jax import families

    n = 400 if args.quick else args.n
    dtypes = {"float32": [np.float32], "float64": [np.float64], "both": [np.float32, np.float64]}[
        args.dtype
    ]
    fams = args.families.split(",") if args.families else list(families.FAMILIES)
    methods = args.methods.split(",") if args.methods else pj.available_methods()
    dev = jax.devices()[0]
    out = [
        "# phantom_jax method comparison\n",
        f"{n} pairs per family, seed {args.seed}, device {dev.platform} "
        f"({getattr(dev, 'device_kind', '')}), jax {jax.__version__}.\n",
        "Errors on pairs where both the method and `exact` hit; |ds|/r is the hit-distance "
        "error over the tube radius. Speed: jitted batched call, warm-up first, median of "
        f"{args.repeats} calls.\n",
    ]
    for dtype in dtypes:
        for fam in fams:
            t0 = time.perf_counter()
            rays, curves = families.make_family(fam, n, seed=args.seed, dtype=dtype)
            table = pj.compare(rays, curves, methods=methods, repeats=args.repeats)
            block = f"\n## {fam}, {np.dtype(dtype).name}\n\n" + table.to_markdown()
            print(block, flush=True)
            print(f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr, flush=True)
            out.append(block)
    if args.out:
        with open(args.out, "w") as f:
            f.write("\n".join(out))
        print(f"wrote {args.out}")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m phantom_jax")
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("compare", help="compare every method against the exact one")
    c.add_argument("--quick", action="store_true", help="400 pairs per family")
    c.add_argument("--n", type=int, default=20000, help="pairs per family")
    c.add_argument("--dtype", choices=["float32", "float64", "both"], default="both")
    c.add_argument("--families", default="", help="comma-separated; default all")
    c.add_argument("--methods", default="", help="comma-separated; default all")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--repeats", type=int, default=3)
    c.add_argument("--out", default="figures/compare.md", help="markdown output ('' = none)")
    args = p.parse_args(argv)
    if args.cmd == "compare":
        return _compare(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())

"""Reproduce the figures and claims of Reshetov and Luebke, "Phantom Ray-Hair Intersector"
(HPG 2018), and of its talk, with phantom_jax.

`python -m paper_repro [--quick] [--only a,b]` runs every experiment script in experiments/
(each a file not starting with "_" that defines `main(quick: bool) -> dict`), writes their
figures to figures/, their returned numbers to figures/numbers.json, and regenerates the
generated part of paper_repro/README.md from those numbers. See paper_repro/README.md.
"""

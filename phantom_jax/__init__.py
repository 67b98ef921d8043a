"""phantom_jax: ray / thick-curve intersection in JAX.

The phantom intersector of Reshetov and Luebke (HPG 2018), an exact swept-circle oracle, and
the baselines the paper compares against, on the same inputs, vectorised and differentiable.
"""

from ._types import RESULTS, Curves, Hit, Rays
from ._base import AbstractMethod, available_methods
from ._phantom import Phantom
from ._certified import CertifiedPhantom
from ._exact import Exact
from ._cpa import CPA
from ._linearized import Linearized
from ._cylinders import Cylinders
from ._warp import WarpPhantom  # the optional Warp engine: warp-lang is imported on first use
from ._api import intersect, intersect_pairwise
from ._xla import compiler_options
from ._compare import Comparison, MethodStats, compare
from ._spawn import offset_origin, spawn_rays
from ._scene import Scene, trace, trace_brute_force
from ._render import Camera, Layers, render, render_depth, render_layers, save_png
from . import families
from . import io
from . import models

__all__ = [
    "Camera",
    "Layers",
    "render",
    "render_depth",
    "render_layers",
    "save_png",
    "RESULTS",
    "Curves",
    "Hit",
    "Rays",
    "AbstractMethod",
    "available_methods",
    "Phantom",
    "CertifiedPhantom",
    "Exact",
    "CPA",
    "Linearized",
    "Cylinders",
    "WarpPhantom",
    "intersect",
    "intersect_pairwise",
    "compiler_options",
    "compare",
    "Comparison",
    "MethodStats",
    "families",
    "io",
    "models",
    "offset_origin",
    "spawn_rays",
    "Scene",
    "trace",
    "trace_brute_force",
]

__version__ = "0.1.0"

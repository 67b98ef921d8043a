import os

import jax

# float64 must be available for the float64 half of every test; float32 tests pass float32
# arrays explicitly, so enabling x64 changes nothing for them.
jax.config.update("jax_enable_x64", True)

# Compile time dominates this suite on a 2-core CPU. A persistent compilation cache lets
# modules that jit the same computation share one compile, and makes re-runs fast.
_cache = os.environ.get(
    "PHANTOM_JAX_TEST_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache")
)
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_cache))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

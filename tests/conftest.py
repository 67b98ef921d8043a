import jax

# float64 must be available for the float64 half of every test; float32 tests pass float32
# arrays explicitly, so enabling x64 changes nothing for them.
jax.config.update("jax_enable_x64", True)

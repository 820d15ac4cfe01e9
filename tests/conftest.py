import jax

# Tests run in float64 with strict dtype promotion, so that a silent float32 or an
# accidental mixed-dtype operation in the library shows up here.
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

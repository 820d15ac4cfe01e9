import os

import jax

# The CLI keeps JAX's compilation cache in the user's cache folder; tests must not write
# there (a test that wants the cache names its own folder).
os.environ["FATJAX_CACHE_DIR"] = "off"

# Tests run in float64 with strict dtype promotion, so that a silent float32 or an
# accidental mixed-dtype operation in the library shows up here.
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

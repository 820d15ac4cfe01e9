import gc
import os

import jax
import pytest

# The CLI keeps JAX's compilation cache in the user's cache folder; tests must not write
# there (a test that wants the cache names its own folder).
os.environ["FATJAX_CACHE_DIR"] = "off"

# Tests run in float64 with strict dtype promotion, so that a silent float32 or an
# accidental mixed-dtype operation in the library shows up here.
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture(autouse=True, scope="module")
def _fresh_compilation_caches():
    """Each test module starts with empty in-memory compilation caches. The whole suite
    compiles hundreds of programs in one process; in full runs XLA's CPU compiler crashed
    twice late in the run (in tests/test_tune.py, which passes alone), so no module
    inherits the programs of the ones before it."""
    yield
    from fatjax import _engine

    _engine._COMPILED.clear()
    jax.clear_caches()
    gc.collect()

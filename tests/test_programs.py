"""Chunk programs kept across processes (`fatjax._programs`): a command run again reads its
traced program back instead of tracing it, and gets the same members; the key changes with
what shapes the program and is refused to what cannot be named stably."""

import json
import os
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import pytest

import fatjax
from fatjax import _montecarlo, _programs

TIMING = ("seconds", "compile_seconds", "throughput_traj_per_s")


def _study(cache: str, *args) -> dict:
    env = dict(os.environ, FATJAX_CACHE_DIR=cache, JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.pathsep.join([os.getcwd(), env.get("PYTHONPATH", "")])
    command = [sys.executable, "-m", "fatjax", "montecarlo", *args, "--json"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    return {k: v for k, v in json.loads(done.stdout).items() if k not in TIMING}


@pytest.mark.parametrize("args", [("unicycle", "--n", "24"), ("rolling-ball", "--n", "16", "--no-lockstep")])
def test_a_stored_program_gives_the_members_a_traced_one_gives(tmp_path, args):
    cache = str(tmp_path / "cache")
    traced = _study("off", *args)  # no cache, no stored program: traced and compiled here
    first = _study(cache, *args)  # traced, stored and compiled
    stored = os.listdir(os.path.join(cache, _programs.FOLDER))
    assert len(stored) == 1 and stored[0].endswith(".jax")
    again = _study(cache, *args)  # read back: not traced
    assert traced == first == again


@pytest.fixture
def cache_on(tmp_path):
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))
    yield tmp_path
    jax.config.update("jax_compilation_cache_dir", before)


def _key(problem, chunk=16):
    return _programs.key(_montecarlo._members, problem, jax.random.key(0), chunk, jax.devices(), True)


class _Yours(eqx.Module):  # a class of the user's module
    gain: float = 1.0


def test_the_key_follows_what_shapes_the_program(cache_on):
    options = fatjax.SolveOptions(max_steps=100)
    assert _key(options) == _key(fatjax.SolveOptions(max_steps=100)) is not None
    assert _key(options) != _key(fatjax.SolveOptions(max_steps=200))  # a static value
    assert _key(options) != _key(fatjax.SolveOptions(max_steps=100), chunk=32)
    assert _key((options, jnp.zeros(3))) != _key((options, jnp.zeros(4)))  # an array's shape
    assert _key((options, jnp.zeros(3))) == _key((options, jnp.ones(3)))  # not its values: an input
    assert _key((options, 2)) != _key((options, 3)) and _key((options, 2)) != _key((options, 2.0))
    # What cannot be named stably across processes: no key, the study is traced as always.
    assert _key((options, lambda x: x)) is None
    assert _key((options, _Yours())) is None
    assert _key((options, object())) is None


def test_no_key_without_the_compilation_cache():
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        assert _key(fatjax.SolveOptions()) is None
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_a_program_with_host_callbacks_is_marked_and_a_damaged_one_traced_again(cache_on):
    def noisy(x):
        jax.debug.callback(lambda v: None, x)
        return x + 1

    x = jnp.zeros(3)
    assert _programs.save("callback", jax.jit(noisy), x) is False
    assert _programs.load("callback") is False  # the marker: not exported again
    assert _programs.load("never-stored") is None
    exported = _programs.save("plain", jax.jit(lambda x: 2 * x), x)
    assert float(_programs.load("plain").call(x + 1)[0]) == float(exported.call(x + 1)[0]) == 2.0
    (cache_on / _programs.FOLDER / "plain.jax").write_bytes(b"half a file")
    assert _programs.load("plain") is None

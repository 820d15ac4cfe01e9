"""The `fatjax` command: the main job, JSON output, and one-line errors with exit code 2."""

import json
import os
import subprocess
import sys

import pytest

from fatjax.cli import main


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (["simulate", "unicycle", "--x0", "1", "2"], "--x0"),
        (["simulate", "unicycle", "--x0", "1", "nan", "0"], "--x0"),
        (["simulate", "unicycle", "--x0", "1", "inf", "0"], "--x0"),
        (["simulate", "unicycle", "--x0", "1", "a", "0"], "--x0"),
        (["simulate", "unicycle", "--order", "-1"], "--order"),
        (["simulate", "unicycle", "--order", "two"], "--order"),
        (["simulate", "unicycle", "--t1", "0"], "--t1"),
        (["simulate", "unicycle", "--t1", "-3"], "--t1"),
        (["simulate", "rolling-ball", "--radius", "0"], "--radius"),
        (["simulate", "rolling-ball", "--radius", "-1"], "--radius"),
        (["simulate", "unicycle", "--radius", "1"], "--radius"),
        (["simulate", "unicycle", "--delta", "-0.1"], "--delta"),
        (["simulate", "unicycle", "--rtol", "0"], "--rtol"),
        (["simulate", "bicycle-built-for-two"], "system"),
        (["simulate", "unicycle", "--basis", "wavelets"], "--basis"),
        (["paper", "--t1", "nan"], "--t1"),
        (["montecarlo", "unicycle", "--n", "4", "--noise", "-0.1"], "--noise"),
        (["montecarlo", "unicycle", "--n", "4", "--noise", "0.1", "--noise-dt", "0"], "--noise-dt"),
        (["frobnicate"], "COMMAND"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(capsys, args, names):
    assert main(args) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert names in lines[0] and "Traceback" not in captured.err
    assert captured.out == ""


def test_simulate_json_keys(capsys):
    assert main(["simulate", "rolling-ball", "--order", "1", "--t1", "2", "--basis", "chebyshev", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("system", "t1", "final_state", "num_steps", "result"):
        assert key in out
    assert out["system"] == "rolling-ball" and out["result"] == "successful" and len(out["final_state"]) == 5


def test_simulate_table_and_plot(capsys, tmp_path):
    path = tmp_path / "overview.png"
    assert main(["simulate", "unicycle", "--t1", "2", "--x0", "1", "1", "0", "--plot", str(path)]) == 0
    assert "theta" in capsys.readouterr().out
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_paper_writes_figures_and_claims(tmp_path):
    """The README's main job, run as a user would run it."""
    out = tmp_path / "paper"
    result = subprocess.run(
        [sys.executable, "-m", "fatjax", "paper", "--out", str(out), "--json"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert set(report) == {"unicycle", "rolling-ball"}
    for name, info in report.items():
        assert info["result"] == "successful"
        assert set(info["converged"]) == set(info["state_names"])
        for path in info["figures"]:
            assert os.path.getsize(path) > 10_000
    assert len(list(out.glob("*.png"))) == 6


def _python(code: str) -> str:
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_import_and_help_do_not_load_jax():
    """`import fatjax` and `fatjax --help` (and a light command's --help) stay fast."""
    code = (
        "import sys, contextlib, io\n"
        "import fatjax\n"
        "from fatjax.cli import main\n"
        "for argv in (['--help'], ['simulate', '--help'], ['montecarlo', '--help'], ['compare', '--help'],"
        " ['paper', '--help'], ['check', '--help']):\n"
        "    with contextlib.redirect_stdout(io.StringIO()):\n"
        "        try: main(argv)\n"
        "        except SystemExit: pass\n"
        "print(sorted(m for m in ('jax', 'numpy', 'matplotlib', 'optax', 'tqdm', 'diffrax') if m in sys.modules))"
    )
    assert _python(code) == "[]"


def test_lazy_package_names():
    import fatjax

    for name in fatjax.__all__:
        assert getattr(fatjax, name) is not None, name
    import fatjax._compare
    import fatjax._montecarlo
    import fatjax._simulate  # noqa: F401

    # The functions: their implementation modules are private, so nothing shadows them.
    assert callable(fatjax.simulate) and callable(fatjax.montecarlo) and callable(fatjax.compare)
    assert fatjax.simulate.__module__ == "fatjax._simulate"
    assert {"Unicycle", "montecarlo", "paper", "use_cpu_cores"} <= set(dir(fatjax))
    with pytest.raises(AttributeError, match="no attribute 'frobnicate'"):
        fatjax.frobnicate  # noqa: B018


def test_the_shared_names_are_the_registries():
    """The CLI and the library read one table of names (`fatjax._defaults`, which imports
    nothing); each registry holds exactly its names."""
    import inspect

    from fatjax import _defaults, basis, paper, robust, zoo

    assert tuple(sorted(zoo.SETUPS)) == _defaults.SYSTEM_NAMES
    assert tuple(robust._BY_NAME) == _defaults.ROBUST_NAMES
    for name in _defaults.BASIS_NAMES:
        assert isinstance(basis.make_basis(name, 2, 10.0, zoo.SETUPS["unicycle"]().system), basis.AbstractBasis)
    setup = zoo.SETUPS["unicycle"]()
    assert all(_applies_to_unicycle(zoo, name, setup) for name in _defaults.CONTROLLER_NAMES)
    defaults = inspect.signature(paper.rolling_ball).parameters
    assert (defaults["order"].default, defaults["t1"].default, defaults["radius"].default) == (
        _defaults.ORDER,
        _defaults.T1,
        _defaults.RADIUS,
    )
    for name in _defaults.SYSTEM_NAMES:
        assert _common_setup(name) is zoo.SETUPS[name]


@pytest.mark.parametrize(
    ("command", "flag", "function", "parameter"),
    [
        ("montecarlo", "tol", "montecarlo", "tol"),
        ("montecarlo", "n_points", "montecarlo", "n_points"),
        ("montecarlo", "chunk", "Execution", "chunk_size"),
        ("montecarlo", "max_steps", None, "STUDY_MAX_STEPS"),
        ("compare", "tol", "compare", "tol"),
        ("worst-case", "budget", "worst_case", "budget"),
        ("worst-case", "tol", "worst_case", "tol"),
        ("tune", "steps", "tune", "steps"),
        ("tune", "lr", "tune", "learning_rate"),
        ("tune", "clip", "tune", "clip"),
        ("tune", "spread", "tune", "spread"),
        ("tune", "max_steps", None, "TUNING_MAX_STEPS"),
    ],
)
def test_a_default_the_cli_and_the_library_share_is_one_value(command, flag, function, parameter):
    """The parser's default is the library's (its signature's, or the options it builds from
    `fatjax._defaults`), so that the two cannot drift."""
    import dataclasses
    import inspect

    import fatjax
    from fatjax import _defaults
    from fatjax.cli import _parser

    parser, _ = _parser(command)
    subparser = parser._subparsers._group_actions[0].choices[command]
    cli_default = subparser.get_default(flag)
    if function is None:
        library_default = getattr(_defaults, parameter)
    elif function == "Execution":
        library_default = {f.name: f.default for f in dataclasses.fields(fatjax.Execution)}[parameter]
    else:
        where = fatjax.tune if function == "tune" else fatjax  # fatjax.tune is the module
        library_default = inspect.signature(getattr(where, function)).parameters[parameter].default
    assert cli_default == library_default


def _applies_to_unicycle(zoo, name, setup) -> bool:
    try:
        zoo.controller(name, setup)
    except ValueError:
        return False
    return True


def _common_setup(name):
    from fatjax.cli import _common

    return _common.system_setup(name)


def test_use_cpu_cores_before_and_after_jax_starts():
    import jax

    import fatjax

    assert _python("import fatjax, jax; print(fatjax.use_cpu_cores(3), len(jax.devices('cpu')))") == "3 3"
    assert _python("import os, fatjax; print(fatjax.use_cpu_cores() == len(os.sched_getaffinity(0)))") == "True"
    have = len(jax.devices("cpu"))  # JAX has started in this process
    assert fatjax.use_cpu_cores(have) == have
    with pytest.raises(RuntimeError, match="before any JAX computation"):
        fatjax.use_cpu_cores(have + 1)
    with pytest.raises(ValueError, match="positive integer"):
        fatjax.use_cpu_cores(0)


def test_use_cpu_cores_runs_each_device_on_one_thread():
    # What the one thread is for: XLA no longer splits a kernel that reads one entry per
    # member of a large array (as the tuning gradient reads its step store) over a pool
    # of threads; its compiled program says so, kernel by kernel.
    program = (
        "import os; os.environ.pop('NPROC', None); import jax, jax.numpy as jnp; {} "
        "f = jax.jit(jax.vmap(lambda row, i: row[i] * 2.0)); "
        "text = f.lower(jnp.ones((32, 4096)), jnp.arange(32)).compile().as_text(); "
        "print(os.environ.get('NPROC'), 'outer_dimension_partitions' in text)"
    )
    assert _python(program.format("import fatjax; fatjax.use_cpu_cores(1);")) == "1 False"
    assert (
        _python(
            "import os; os.environ['NPROC'] = '2'; import fatjax; fatjax.use_cpu_cores(1); print(os.environ['NPROC'])"
        )
        == "2"
    )
    if len(os.sched_getaffinity(0)) > 1:  # the check above can fail: without it, the kernel is split
        assert _python(program.format("")) == "None True"


def test_cache_folder_follows_the_environment(monkeypatch, tmp_path):
    from fatjax.cli._common import _cache_folder

    monkeypatch.delenv("FATJAX_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert _cache_folder() == (str(tmp_path / "fatjax" / "jax"), False)
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path))
    assert _cache_folder() == (str(tmp_path / ".cache" / "fatjax" / "jax"), False)
    for off in ("off", "", "OFF"):
        monkeypatch.setenv("FATJAX_CACHE_DIR", off)
        assert _cache_folder() == (None, True)
    monkeypatch.setenv("FATJAX_CACHE_DIR", str(tmp_path / "here"))
    assert _cache_folder() == (str(tmp_path / "here"), True)

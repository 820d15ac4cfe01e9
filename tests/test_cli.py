"""The `fatjax` command: the main job, JSON output, one-line errors with exit code 2 for the
user's arguments, exit code 1 for the machine's (a full disk resumes) and for fatjax's
own bugs (with the traceback), and the defaults it shares with the library."""

import errno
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


def _cli_defaults(command: str, *flags: str) -> list:
    from fatjax.cli import _parser

    parser, _ = _parser(command)
    subparser = parser._subparsers._group_actions[0].choices[command]
    return [subparser.get_default(flag) for flag in flags]


def _library_defaults(function, *names: str) -> list:
    import inspect

    parameters = inspect.signature(function).parameters
    return [parameters[name].default for name in names]


def test_the_cost_tuning_keeps_and_the_setups_options_are_the_librarys():
    """`fatjax tune`'s report tolerance is `evaluate`'s, its horizon `Objective`'s, the cost
    weights it does not change `Cost`'s; the setup options' defaults build the library's
    own setup."""
    import fatjax

    flags = ("tol", "t1", "state_weight", "peak_weight", "scale", "objective", "bias")
    assert _cli_defaults("tune", *flags) == [
        *_library_defaults(fatjax.tune.evaluate, "tol"),
        *_library_defaults(fatjax.Objective, "t1"),
        *_library_defaults(fatjax.Cost, "state_weight", "peak_weight", "scale", "kind"),
        *_library_defaults(fatjax.box_batches, "bias"),
    ]
    assert _cli_defaults("check", "depth") == _library_defaults(fatjax.accessibility, "depth")
    assert _cli_defaults("montecarlo", "grid_states") == _library_defaults(fatjax.Grid.default, "states")
    delta, width, robust, basis, controller = _cli_defaults(
        "simulate", "delta", "width", "robust", "basis", "controller"
    )
    assert [delta, width] == [
        *_library_defaults(fatjax.FATController, "delta"),
        *_library_defaults(fatjax.Sign, "width"),
    ]
    setup = fatjax.paper.unicycle()
    assert type(setup.controller.robust) is type(fatjax.make_robust(robust)) is type(fatjax.FATController().robust)
    assert type(setup.controller.basis) is type(fatjax.make_basis(basis, 2))
    assert fatjax.zoo.controller(controller, setup) is setup.controller


def _applies_to_unicycle(zoo, name, setup) -> bool:
    try:
        zoo.controller(name, setup)
    except ValueError:
        return False
    return True


def _common_setup(name):
    from fatjax.cli import _setup

    return _setup.system_setup(name)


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
    from fatjax.cli._startup import _cache_folder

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


@pytest.mark.parametrize(
    ("command", "flag", "library", "why"),
    [
        # (the library's value, and what the option's help must name: what it differs from)
        ("tune", "tol", 1e-2, "the studies'"),
        ("tune", "input_weight", 0.0, "fatjax.loss.Cost has none"),
        ("tune", "terminal_weight", 0.0, "fatjax.loss.Cost has none"),
        ("tune", "t1", 10.0, "shorter than the studies'"),
        ("tune", "pcoeff", 0.4, "tuning keeps diffrax's integral controller"),
        ("tune", "restarts", 1, "where fatjax.tune.tune runs one"),
    ],
)
def test_a_default_the_cli_means_to_differ_on_says_why(command, flag, library, why):
    """Where the command's default is not the library's, the value is a named constant of
    `fatjax._defaults` and the option's help says so, with the reason."""
    import inspect

    import fatjax
    from fatjax import _defaults
    from fatjax.cli import _parser

    parser, _ = _parser(command)
    subparser = parser._subparsers._group_actions[0].choices[command]
    action = next(a for a in subparser._actions if a.dest == flag)
    assert action.default != library
    assert action.default in vars(_defaults).values()
    assert why in action.help, action.help
    # The library's side, from its own signatures and defaults.
    cost = inspect.signature(fatjax.Cost).parameters
    assert (cost["input_weight"].default, cost["terminal_weight"].default, cost["tol"].default) == (0.0, 0.0, 1e-2)
    assert inspect.signature(fatjax.tune.tune).parameters["restarts"].default == 1
    assert (_defaults.T1, _defaults.PCOEFF) == (10.0, 0.4)


def _stderr_lines(capsys) -> list[str]:
    captured = capsys.readouterr()
    assert captured.out == ""
    return captured.err.strip().splitlines()


def test_an_argument_error_the_library_finds_while_running_is_one_line_and_exit_2(capsys, tmp_path):
    """A check of the user's values that only the library can make (here, when tuning
    starts: the checkpoint to resume holds another number of restarts) is the user's
    error: one line, exit code 2, though it is raised inside the run."""
    import fatjax

    checkpoint = tmp_path / "best.json"
    entry = {"params": {"a": [5.0, 5.0, 0.0], "b": [0.0, 0.0, 0.02], "gamma": [1.0, 1.0, 1.0]}}
    fatjax.tune.save_params(checkpoint, entry["params"], controller="FATController", restarts=[entry, entry])
    argv = ["tune", "unicycle", "--checkpoint", str(checkpoint), "--resume", "--restarts", "3", "--steps", "1"]
    assert main([*argv, "--batch", "2"]) == 2
    lines = _stderr_lines(capsys)
    assert len(lines) == 1 and lines[0].startswith("fatjax tune: error: ")
    assert "holds 2 restarts, not the 3 asked for" in lines[0]


def test_a_file_that_is_not_a_parameter_file_is_one_line_and_exit_2(capsys, tmp_path):
    path = tmp_path / "params.json"
    for content in (b"\xff\xfe\x00 not text", b"[1, 2]", b'{"format": "fatjax-params", "params": {"a": "x"}}'):
        path.write_bytes(content)
        assert main(["simulate", "unicycle", "--params", str(path)]) == 2
        lines = _stderr_lines(capsys)
        assert len(lines) == 1 and str(path) in lines[0], lines


def test_a_bug_is_an_internal_error_with_its_traceback_and_exit_1(capsys, monkeypatch):
    """An error that no check of fatjax's raised (here Python's own TypeError, from fatjax
    code calling what is not callable) is a bug, not a usage error: the traceback, a line
    asking for a report, exit code 1."""
    from fatjax import _results

    monkeypatch.setattr(_results, "result_name", None)  # what `fatjax simulate` names the result with
    assert main(["simulate", "unicycle", "--t1", "0.5", "--json"]) == 1
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "Traceback (most recent call last)" in captured.err and "'NoneType' object is not callable" in captured.err
    last = captured.err.strip().splitlines()[-1]
    assert last.startswith("fatjax simulate: internal error: TypeError") and "bug in fatjax" in last


def test_argument_errors_are_told_from_bugs_by_where_they_are_raised(tmp_path):
    """`raised_by_a_check`: fatjax's own `raise` statements (eager, or while tracing under
    `jit`) against errors that NumPy, JAX, the standard library or Python raise in fatjax."""
    import jax.numpy as jnp

    import fatjax
    from fatjax.cli._errors import raised_by_a_check

    def error_of(call):
        with pytest.raises((ValueError, TypeError)) as caught:
            call()
        return caught.value

    setup = fatjax.paper.unicycle(t1=0.5)
    objective = fatjax.Objective(setup.system, t1=0.5, n_points=3)
    checks = [
        lambda: fatjax.Cost(tol=-1.0),  # fatjax._checks
        lambda: fatjax.Cost(tol="abc"),  # fatjax._checks, a TypeError
        lambda: fatjax.tune.tune(objective, setup.controller, "bogus", jnp.zeros((2, 3))),  # at the call
        # inside a jit-compiled function, while it is traced
        lambda: fatjax.tune.evaluate(objective, setup.controller, jnp.zeros((2, 5))),
    ]
    bugs = [
        lambda: fatjax.tune.save_params(tmp_path / "p.json", {"a": {1, 2}}),  # the json module's TypeError
        lambda: fatjax.statistics.wilson_interval("one", 3),  # Python's TypeError, at a comparison in fatjax
        lambda: fatjax.with_values(setup.controller, {"a": "abc"}),  # JAX's TypeError
        # JAX's ValueError, at fatjax's arithmetic: shapes that no check of the gain's looked at
        lambda: fatjax.ExponentialGain(a=jnp.ones(3), b=jnp.ones(2), rate=1.0, t0=0.0)(0.0),
    ]
    assert all(raised_by_a_check(error_of(call)) for call in checks)
    for call in bugs:
        error = error_of(call)
        assert not raised_by_a_check(error), error
    assert not raised_by_a_check(ValueError("never raised: no traceback"))


def test_a_full_disk_while_writing_a_study_says_that_the_same_command_resumes(capsys, monkeypatch, tmp_path):
    """An OSError while a study writes its folder (the disk full after the first chunk) is
    the machine's: one line naming the folder and saying how to go on, exit code 1; the same
    command then resumes, to the statistics of a run that was never stopped."""
    from fatjax import _engine

    out = tmp_path / "study"
    argv = ["montecarlo", "unicycle", "--n", "32", "--chunk", "8", "--t1", "0.5", "--json"]
    save, saved = _engine.Store.save, []

    def fill_up(store, stage, first, arrays):
        if saved:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        save(store, stage, first, arrays)
        saved.append(first)

    monkeypatch.setattr(_engine.Store, "save", fill_up)
    assert main([*argv, "--out", str(out)]) == 1
    lines = _stderr_lines(capsys)
    assert len(lines) == 1, lines
    assert lines[0] == (
        f"fatjax montecarlo: error: No space left on device; finished chunks are in {out}: "
        "run the same command again to resume"
    )
    monkeypatch.setattr(_engine.Store, "save", save)
    assert main([*argv, "--out", str(out)]) == 0
    resumed = json.loads(capsys.readouterr().out)
    assert main(argv) == 0
    whole = json.loads(capsys.readouterr().out)
    assert 0 < resumed["computed"] < whole["computed"] == 32  # the first chunk was loaded, not computed
    timing = {"seconds", "compile_seconds", "throughput_traj_per_s", "computed"}
    assert {k: v for k, v in resumed.items() if k not in timing} == {k: v for k, v in whole.items() if k not in timing}

"""Fault injection for the `fatjax` command: bad output paths and option combinations fail
at once with one line and exit code 2; SIGTERM and Ctrl-C keep what is finished and say how
to resume; a study runs over two processes (jax.distributed on 127.0.0.1) and resumes with
another number of them. The slow tests run real subprocesses; `-m "not slow"` skips them."""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from fatjax.cli import main

TIMING = {"seconds", "compile_seconds", "throughput_traj_per_s", "computed", "devices", "chunk_size"}


@pytest.fixture
def paths(tmp_path):
    a_file = tmp_path / "a-file"
    a_file.write_text("not a folder")
    return {"file": str(a_file), "tmp": str(tmp_path)}


BAD_PATHS = [
    # (command line, with {file} a regular file and {tmp} a folder; the option named)
    ("montecarlo unicycle --n 8 --out {file}", "--out"),
    ("montecarlo unicycle --n 8 --out {file}/study", "--out"),
    ("montecarlo unicycle --n 8 --out /proc/self/fatjax-study", "--out"),
    ("montecarlo unicycle --n 8 --plot {tmp}/map.nosuchformat", "--plot"),
    ("montecarlo unicycle --n 8 --plot {tmp}/map", "--plot"),
    ("montecarlo unicycle --n 8 --plot {tmp}", "--plot"),
    ("montecarlo unicycle --n 8 --plot {tmp}/missing/map.png", "--plot"),
    ("montecarlo unicycle --n 8 --plot {file}/map.png", "--plot"),
    ("compare unicycle --out {file}", "--out"),
    ("compare unicycle --out {file}/x/y", "--out"),
    ("paper --out {file}", "--out"),
    ("paper --out {file}/figures", "--out"),
    ("simulate unicycle --plot {tmp}/x.doc", "--plot"),
    ("simulate unicycle --plot {tmp}", "--plot"),
    ("simulate unicycle --plot {tmp}/missing/x.png", "--plot"),
    ("tune unicycle --out {tmp}", "--out"),
    ("tune unicycle --out {file}/params.json", "--out"),
    ("tune unicycle --out {tmp}/missing/params.json", "--out"),
    ("tune unicycle --checkpoint {tmp}", "--checkpoint"),
    ("tune unicycle --checkpoint /proc/self/fatjax.json", "--checkpoint"),
    ("tune unicycle --plot {tmp}/loss.xyz", "--plot"),
]

BAD_MACHINES = [
    ("montecarlo unicycle --n 8 --coordinator 127.0.0.1:1234", "--num-processes"),
    ("montecarlo unicycle --n 8 --num-processes 2 --process-id 0", "--coordinator"),
    ("montecarlo unicycle --n 8 --coordinator h:1 --num-processes 2 --process-id 2 --out {tmp}", "--process-id"),
    ("montecarlo unicycle --n 8 --coordinator 127.0.0.1:1234 --num-processes 2 --process-id 0", "--out"),
    ("montecarlo unicycle --n 8 --coordinator no-port --num-processes 1 --process-id 0", "--coordinator"),
    ("compare unicycle --coordinator 127.0.0.1:1234 --num-processes 3 --process-id 1", "--out"),
    ("montecarlo unicycle --n 8 --cpu-devices 0", "--cpu-devices"),
]


@pytest.mark.parametrize(("line", "option"), BAD_PATHS + BAD_MACHINES)
def test_bad_output_or_machine_is_one_line_and_exit_2(capsys, paths, line, option):
    before = sorted(os.listdir(paths["tmp"]))
    assert main(line.format(**paths).split()) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and option in lines[0] and "Traceback" not in captured.err, captured.err
    assert captured.out == ""
    assert sorted(os.listdir(paths["tmp"])) == before  # nothing made, not even a folder


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_folder_is_refused(capsys, tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    assert main(["montecarlo", "unicycle", "--n", "8", "--out", str(locked / "study")]) == 2
    assert main(["simulate", "unicycle", "--plot", str(locked / "x.png")]) == 2
    assert "--out" in capsys.readouterr().err


def test_bad_input_fails_before_jax_starts(paths):
    """Output paths and option combinations are checked while parsing: JAX is not even imported."""
    lines = [line.format(**paths).split() for line, _ in BAD_MACHINES[:4] + BAD_PATHS[:1]]
    script = f"import sys; from fatjax.cli import main; print([main(a) for a in {lines!r}], 'jax' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert done.stdout.split() == ["[2,", "2,", "2,", "2,", "2]", "False"], done.stderr


# -- Subprocesses: SIGTERM, Ctrl-C, several processes. They share one compilation cache, so
# that only the first pays for compiling.


@pytest.fixture(scope="session")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("jax-cache"))


def _env(cache):
    env = dict(os.environ, FATJAX_CACHE_DIR=cache, JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.pathsep.join([os.getcwd(), env.get("PYTHONPATH", "")])
    return env


def _fatjax(*args):
    return [sys.executable, "-m", "fatjax", *map(str, args)]


def _statistics(stdout: str) -> dict:
    return {k: v for k, v in json.loads(stdout).items() if k not in TIMING}


def _chunk_files(folder) -> list[str]:
    """The finished chunk files (not the temporary ones being written)."""
    return sorted(name for name in os.listdir(folder) if name.startswith("chunk-") and name.endswith(".npz"))


def _wait_for_chunks(folder, count, processes, timeout=240):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if os.path.isdir(folder) and len(_chunk_files(folder)) >= count:
            return
        if all(p.poll() is not None for p in processes):
            pytest.fail("the study ended before it wrote a chunk: " + processes[0].stderr.read())
        time.sleep(0.05)
    for p in processes:
        p.kill()
    pytest.fail(f"no chunk file in {folder} after {timeout} s")


def _with_default_sigint(command: list[str]) -> list[str]:
    """`command`, started with SIGINT at its default. A shell starts its background jobs
    with SIGINT ignored and a child inherits that, so under `pytest &` the study would
    never see the Ctrl-C a test sends. A small interpreter resets it and execs the command
    (a `preexec_fn` would fork this multithreaded JAX process)."""
    reset = "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); os.execv(sys.argv[1], sys.argv[1:])"
    return [sys.executable, "-c", reset, *command]


STUDY = ("montecarlo", "unicycle", "--n", "4096", "--chunk", "256", "--json")


@pytest.fixture(scope="module")
def uninterrupted(cache):
    done = subprocess.run(_fatjax(*STUDY), capture_output=True, text=True, timeout=300, env=_env(cache))
    assert done.returncode == 0, done.stderr
    return done.stdout


@pytest.mark.slow
@pytest.mark.parametrize(
    ("signum", "code", "word"), [(signal.SIGTERM, 143, "terminated"), (signal.SIGINT, 130, "interrupted")]
)
def test_signal_keeps_finished_chunks_and_resume_equals_uninterrupted(
    tmp_path, cache, uninterrupted, signum, code, word
):
    out = tmp_path / "study"
    child = subprocess.Popen(
        _with_default_sigint(_fatjax(*STUDY, "--out", out)),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(cache),
    )
    try:
        _wait_for_chunks(out, 1, [child])
        child.send_signal(signum)
        _, err = child.communicate(timeout=120)
    finally:
        child.kill()
    assert child.returncode == code, err
    last = err.strip().splitlines()[-1]
    assert last == f"fatjax: {word}; finished chunks are in {out}: run the same command again to resume", err
    kept = _chunk_files(out)
    chunk = json.loads(uninterrupted)["chunk_size"]  # members per chunk file: --chunk per device
    assert 0 < len(kept) < 4096 // chunk

    again = subprocess.run(_fatjax(*STUDY, "--out", out), capture_output=True, text=True, timeout=300, env=_env(cache))
    assert again.returncode == 0, again.stderr
    resumed = json.loads(again.stdout)
    assert resumed["computed"] == 4096 - chunk * len(kept)
    assert resumed["devices"] == len(os.sched_getaffinity(0))  # one CPU device per core by default
    assert _statistics(again.stdout) == _statistics(uninterrupted)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_processes(cache, out, n, chunk, processes=2):
    port = _free_port()
    return [
        subprocess.Popen(
            _fatjax(
                *("montecarlo", "unicycle", "--n", n, "--chunk", chunk, "--out", out, "--json"),
                *("--coordinator", f"127.0.0.1:{port}", "--num-processes", processes, "--process-id", i),
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=_env(cache),
        )
        for i in range(processes)
    ]


@pytest.mark.slow
def test_two_processes_give_the_single_process_statistics(tmp_path, cache):
    single = subprocess.run(
        _fatjax("montecarlo", "unicycle", "--n", 64, "--chunk", 16, "--json"),
        capture_output=True,
        text=True,
        timeout=120,
        env=_env(cache),
    )
    assert single.returncode == 0, single.stderr
    processes = _start_processes(cache, tmp_path / "shared", 64, 16)
    try:
        results = [p.communicate(timeout=120) for p in processes]
    finally:
        for p in processes:
            p.kill()
    for p, (out, err) in zip(processes, results):
        assert p.returncode == 0, err
        assert _statistics(out) == _statistics(single.stdout)  # every process prints the whole study


@pytest.mark.slow
def test_two_processes_killed_resume_with_one(tmp_path, cache):
    """Both processes die (SIGKILL: no goodbye) after the first chunks; one process finishes."""
    line = ("montecarlo", "unicycle", "--n", 1024, "--chunk", 16, "--json")
    out = tmp_path / "shared"
    processes = _start_processes(cache, out, 1024, 16)
    try:
        _wait_for_chunks(out, 2, processes, timeout=120)
    finally:
        for p in processes:
            p.kill()
            p.communicate(timeout=60)
    assert 0 < len(_chunk_files(out)) < 64
    resumed = subprocess.run(_fatjax(*line, "--out", out), capture_output=True, text=True, timeout=120, env=_env(cache))
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads(resumed.stdout)["computed"] < 1024
    single = subprocess.run(_fatjax(*line), capture_output=True, text=True, timeout=120, env=_env(cache))
    assert single.returncode == 0, single.stderr
    assert _statistics(resumed.stdout) == _statistics(single.stdout)


@pytest.mark.slow
def test_compilation_cache_folder_that_cannot_be_made_is_skipped(paths):
    env = dict(os.environ, FATJAX_CACHE_DIR=os.path.join(paths["file"], "cache"))
    env["PYTHONPATH"] = os.pathsep.join([os.getcwd(), env.get("PYTHONPATH", "")])
    done = subprocess.run(
        _fatjax("simulate", "unicycle", "--t1", 1, "--json"), capture_output=True, text=True, timeout=300, env=env
    )
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    assert "compilation cache off" in done.stderr and json.loads(done.stdout)["result"] == "successful"


@pytest.mark.slow
def test_compilation_cache_is_written_and_read(tmp_path):
    env = dict(os.environ, FATJAX_CACHE_DIR=str(tmp_path / "cache"))
    env["PYTHONPATH"] = os.pathsep.join([os.getcwd(), env.get("PYTHONPATH", "")])
    runs = [
        subprocess.run(
            _fatjax("simulate", "unicycle", "--t1", 1, "--json"), capture_output=True, text=True, timeout=300, env=env
        )
        for _ in range(2)
    ]
    assert all(run.returncode == 0 for run in runs), runs[0].stderr
    assert runs[0].stdout == runs[1].stdout
    assert any(name.startswith("jit__simulate") for name in os.listdir(tmp_path / "cache"))


@pytest.mark.slow
def test_damaged_chunk_file_is_one_line_or_recomputed(tmp_path, cache):
    line = ("montecarlo", "unicycle", "--n", 32, "--chunk", 16, "--json")
    out = tmp_path / "study"
    first = subprocess.run(_fatjax(*line, "--out", out), capture_output=True, text=True, timeout=300, env=_env(cache))
    assert first.returncode == 0, first.stderr
    chunk = out / "chunk-0000000000.npz"
    chunk.write_bytes(chunk.read_bytes()[:100])  # a torn write, a disk that filled up, a bad copy
    again = subprocess.run(_fatjax(*line, "--out", out), capture_output=True, text=True, timeout=300, env=_env(cache))
    # One warning line naming the file; the chunk computed again; the same statistics.
    assert again.returncode == 0 and "Traceback" not in again.stderr, again.stderr
    warning = [line for line in again.stderr.splitlines() if str(chunk) in line]
    assert len(warning) == 1 and warning[0].startswith("fatjax: warning:") and "computing it again" in warning[0]
    assert _statistics(again.stdout) == _statistics(first.stdout)


@pytest.mark.parametrize("content", ['{"format": "fatjax-params", "params": {"a": [1.0, ', "\x00garbage", "[]"])
def test_damaged_tuning_checkpoint_says_what_to_do(capsys, tmp_path, content):
    checkpoint = tmp_path / "best.json"
    checkpoint.write_text(content)
    code = main(["tune", "unicycle", "--checkpoint", str(checkpoint), "--resume", "--steps", "1", "--batch", "2"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and "Traceback" not in err, err
    assert str(checkpoint) in err and "delete it" in err

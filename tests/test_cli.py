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

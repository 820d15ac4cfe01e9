"""The claims check (`benchmarks/claims`): the README's result tables are what the
published numbers render, the comparisons fail when a number moves, and a result broken
on purpose (a gain changed in a copy of the paper's setup) fails `--check`, named."""

import dataclasses
import importlib
import os
import sys
import threading
import time

import equinox as eqx
import numpy as np
import pytest

import fatjax

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import _common  # noqa: E402


@pytest.fixture(scope="module")
def claims():
    """The package (the claims, their tables) with its command line's functions beside it."""
    package, command = importlib.import_module("claims"), importlib.import_module("claims.__main__")
    for name in ("main", "check", "measured"):
        setattr(package, name, getattr(command, name))
    return package


def test_the_readme_tables_are_the_published_numbers(claims):
    published = claims.load_published()
    assert claims.stale_documents(published) == []
    # Every claim is published, and every table has its block in the README or the site.
    documents = "".join(open(path).read() for path in _common.DOCUMENTS)
    for claim in claims.CLAIMS:
        assert claim.name in published, claim.name
        if claim.render is not None:
            assert f"<!-- claim: {claim.name} -->" in documents, claim.name
    for name in claims.RENDERINGS:
        assert f"<!-- claim: {name} -->" in documents, name


def test_a_hand_edited_table_is_stale(claims, tmp_path):
    published = claims.load_published()
    readme = tmp_path / "README.md"
    with open(os.path.join(ROOT, "README.md")) as file:
        text = file.read()
    assert "| unicycle | y | 5 |" in text
    readme.write_text(text.replace("| unicycle | y | 5 |", "| unicycle | y | 6 |"))
    problems = claims.stale_documents(published, documents=(str(readme),))
    assert [p.rsplit(": ", 1)[1] for p in problems] == ["paper"]
    # --update's rewrite puts the rendering back.
    readme.write_text(_common.rewrite(readme.read_text(), "claim", claims.renderings(published)))
    assert claims.stale_documents(published, documents=(str(readme),)) == []


def test_comparisons(claims):
    assert claims.close({"a": [1.0, 2.0]}, {"a": [1.0005, 2.0]}) == []
    assert claims.close({"a": [1.0, 2.0]}, {"a": [1.01, 2.0]}) == [
        ".a[0]: published 1, measured 1.01 (rel 0.001, abs 1e-09)"
    ]
    assert claims.close({"a": 1}, {"b": 1})  # a key lost is a failure
    assert claims.close("successful", "max_steps_reached")
    assert claims.within([0.95, 1.0], 0.97, "x") == []
    assert claims.within([0.985, 1.0], 0.766, "held-out") == [
        "held-out: measured 0.7660, outside the published 95 % interval [0.9850, 1.0000]"
    ]


def _paper_in_process(claims, scale_gain: float = 1.0) -> dict:
    """What the `paper` claim measures (`fatjax paper`), in this process, optionally with the
    unicycle's position gains scaled in a copy of its setup."""
    values = {}
    for name, make in (("unicycle", fatjax.paper.unicycle), ("rolling-ball", fatjax.paper.rolling_ball)):
        system, controller, x0, t1 = make()
        if name == "unicycle" and scale_gain != 1.0:
            controller = eqx.tree_at(lambda c: c.gain.a, controller, controller.gain.a * scale_gain)
        rollout = fatjax.simulate(system, controller, x0, t1)
        final = np.asarray(rollout.final_state).tolist()
        values[name] = {
            "state_names": list(system.state_names),
            "x0": np.asarray(x0).tolist(),
            "final_state": final,
            "within_tol": [abs(v) < claims._core.TOLERANCE for v in final],
            "num_steps": int(rollout.num_steps),
        }
    return values


def test_a_result_broken_on_purpose_fails_the_check_by_name(claims, monkeypatch, capsys):
    published = claims.load_published()
    (paper,) = [c for c in claims.CLAIMS if c.name == "paper"]
    # Measured as published, the claim holds ...
    holding = dataclasses.replace(paper, measure=lambda: _paper_in_process(claims))
    assert claims.check([holding], published) == {}
    # ... and with the unicycle's position gain changed by 10 % in a copy of the setup, it fails,
    # named, with the numbers that moved.
    broken = dataclasses.replace(paper, measure=lambda: _paper_in_process(claims, scale_gain=1.1))
    failures = claims.check([broken], published)
    assert list(failures) == ["paper"]
    assert any("unicycle.final_state" in problem for problem in failures["paper"])
    # The command line says so and exits 1.
    monkeypatch.setattr(claims, "CLAIMS", (broken,))
    assert claims.main(["--check", "--only", "paper"]) == 1
    out = capsys.readouterr().out
    assert out.startswith("FAILS paper:") and "holds paper" not in out


def test_only_names_known_claims(claims, capsys):
    with pytest.raises(SystemExit) as exit:
        claims.main(["--list", "--only", "no-such-claim"])
    assert exit.value.code == 2 and "--only names claims of paper" in capsys.readouterr().err


def test_jobs_measure_claims_at_once_and_report_them_in_order(claims):
    def pair(barrier):
        # Each measurement returns only once both are under way (or breaks the barrier).
        def claim(name, value):
            def measure():
                barrier.wait()
                return {"x": value}

            return claims.Claim(name, "", measure, lambda published, measured: claims.close(published, measured))

        return [claim("b", 2.0), claim("a", 1.0)]

    published = {"a": {"values": {"x": 1.0}}, "b": {"values": {"x": 1.0}}}
    failures = claims.check(pair(threading.Barrier(2, timeout=60)), published, jobs=2)
    assert list(failures) == ["b"] and "measured 2" in " ".join(failures["b"])
    # One at a time, the first waits for a second that never starts: both fail, named.
    failures = claims.check(pair(threading.Barrier(2, timeout=0.5)), published, jobs=1)
    assert list(failures) == ["b", "a"] and all("could not be measured" in f[0] for f in failures.values())


def test_claims_that_study_tuned_parameters_wait_for_the_tuning(claims):
    # A claim that reads a tuning claim's parameter files (`--params F`) must be measured
    # after it: started beside it, it studied the files the tuning was still rewriting.
    names = {c.name for c in claims.CLAIMS}
    readers = [c for c in claims.CLAIMS if "--params" in c.command]
    assert {"noise", "beyond-the-stall"} <= {c.name for c in readers}
    for c in readers:
        assert c.after and set(c.after) <= names, c.name


def test_a_claim_waits_for_the_claims_it_reads(claims):
    order = []

    def claim(name, *, after=(), fails=False):
        def measure():
            time.sleep(0.2 if name == "tuned" else 0)
            order.append(name)
            if fails:
                raise RuntimeError("broken")
            return {"x": 1.0}

        return claims.Claim(name, "", measure, lambda published, measured: [], after=after)

    # Two at once: the study starts only after the tuning it reads, however slow.
    results = {
        c.name: v
        for c, v in claims.measured([claim("tuned"), claim("study", after=("tuned",)), claim("other")], jobs=2)
    }
    assert order.index("study") > order.index("tuned") and sorted(results) == sorted(order) == [
        "other",
        "study",
        "tuned",
    ]
    # A claim it reads that cannot be measured: it is not measured, and says why.
    order.clear()
    results = {c.name: v for c, v in claims.measured([claim("tuned", fails=True), claim("study", after=("tuned",))])}
    assert order == ["tuned"] and "reads tuned, which could not be measured" in str(results["study"])
    # Another claim it reads that is not in this run (published already): no wait.
    assert [c.name for c, _ in claims.measured([claim("study", after=("tuned",))])] == ["study"]

"""The study engine and the statistics on top of it: damaged study folders repaired,
sequential studies equal to fixed-size ones, lockstep numbers independent of the chunk
size, intervals against their closed form, per-member tables."""

import json
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fatjax
from fatjax import statistics
from fatjax._engine import Engine, Study, StudyFolderWarning
from fatjax._montecarlo import MEMBER_FIELDS

from .test_montecarlo import T1, N, assert_same_study, study


@pytest.fixture(scope="module")
def setup():
    return fatjax.paper.unicycle(t1=T1)


@pytest.fixture(scope="module")
def reference(setup):
    return study(setup)


@pytest.mark.parametrize(
    ("damage", "says"),
    [
        (lambda path: path.write_bytes(path.read_bytes()[: path.stat().st_size // 2]), "unreadable"),
        (lambda path: path.write_bytes(b"\x00garbage" * 100), "unreadable"),
        # A well-formed file of object (pickled) arrays: refused without unpickling.
        (lambda path: np.savez(path, config_hash=np.array([{"a": 1}], dtype=object)), "unreadable"),
    ],
)
def test_a_damaged_chunk_is_reported_and_computed_again(setup, reference, tmp_path, damage, says):
    study(setup, out=tmp_path)
    chunk = sorted(tmp_path.glob("chunk-*.npz"))[1]
    damage(chunk)
    with pytest.warns(StudyFolderWarning, match=f"{chunk.name}.*{says}"):
        repaired = study(setup, out=tmp_path)
    assert repaired.computed == 16  # that chunk alone
    assert_same_study(repaired, reference)
    # ... and the repaired file is whole again: a third run loads everything.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert study(setup, out=tmp_path).computed == 0


def test_a_chunk_of_the_wrong_shape_is_computed_again(setup, reference, tmp_path):
    study(setup, out=tmp_path)
    chunk = sorted(tmp_path.glob("chunk-*.npz"))[0]
    with np.load(chunk, allow_pickle=False) as data:
        arrays = {name: data[name] for name in data.files}
    arrays["final_state"] = arrays["final_state"][:, :2]
    np.savez(chunk, **arrays)
    with pytest.warns(StudyFolderWarning, match="final_state"):
        assert_same_study(study(setup, out=tmp_path), reference)


def test_a_foreign_chunk_is_refused_by_name(setup, tmp_path):
    study(setup, out=tmp_path / "a", n=16)
    study(setup, out=tmp_path / "b", n=16, tol=1e-3)
    (tmp_path / "b" / "chunk-0000000000.npz").replace(tmp_path / "a" / "chunk-0000000000.npz")
    with pytest.raises(ValueError, match="chunk-0000000000.npz belongs to a different study"):
        study(setup, out=tmp_path / "a", n=16)


def test_a_damaged_config_says_what_to_do(setup, tmp_path):
    study(setup, out=tmp_path, n=16)
    (tmp_path / "config.json").write_text('{"config_hash": ')
    with pytest.raises(ValueError, match="config.json is damaged.*delete config.json"):
        study(setup, out=tmp_path, n=16)
    (tmp_path / "config.json").unlink()
    assert study(setup, out=tmp_path, n=16).computed == 0  # the chunks were kept and are used


def test_out_that_is_a_file_is_refused(setup, tmp_path):
    (tmp_path / "file").write_text("")
    for out in (tmp_path / "file", tmp_path / "file" / "below"):
        with pytest.raises(ValueError, match="out="):
            study(setup, out=out, n=8)


def test_sequential_study_is_the_fixed_study_of_its_size(setup, tmp_path):
    # tol = 0.5 at t1 = 2: a fraction well inside (0, 1), so the interval needs a few looks.
    full = study(setup, n=400, chunk_size=32, tol=0.5)
    assert 0.05 < full.converged_fraction < 0.95
    looks = [m for m in range(32, 401, 32) if _half_width(full, m) <= 0.05]
    sequential = study(setup, n=400, chunk_size=32, tol=0.5, until_ci=0.05, out=tmp_path)
    assert sequential.n == looks[0] > 32
    fixed = study(setup, n=sequential.n, chunk_size=32, tol=0.5)
    for name in MEMBER_FIELDS:
        np.testing.assert_array_equal(getattr(sequential, name), getattr(fixed, name), err_msg=name)
    assert sequential.converged_fraction_ci95 == fixed.converged_fraction_ci95
    assert fatjax.statistics.summary(sequential)["n"] == sequential.n
    # Resumed from its folder, it stops at the same size without computing anything.
    again = study(setup, n=400, chunk_size=32, tol=0.5, until_ci=0.05, out=tmp_path)
    assert again.n == sequential.n and again.computed == 0


def _half_width(result, m):
    """The converged fraction's interval half-width over the first `m` members."""
    ok = result.successful[:m]
    low, high = statistics.wilson_interval(int(np.sum(result.converged[:m])), int(np.sum(ok)))
    return (high - low) / 2


def test_lockstep_groups_agree_with_one_by_one_within_tolerance(setup):
    """In lockstep the group size (`chunk_size`) is part of the study: a member's
    numbers move, within the tolerance, with its group (the device count is tested
    apart, in test_montecarlo)."""
    alone = study(setup, n=150, chunk_size=256)
    small, large = (study(setup, n=150, chunk_size=size, lockstep=True) for size in (16, 256))
    assert small.config_hash != large.config_hash
    for result in (small, large):
        np.testing.assert_array_equal(result.x0, alone.x0)
        np.testing.assert_allclose(result.final_state, alone.final_state, atol=1e-4)
        # A group steps as its hardest member needs: never fewer steps than alone.
        assert np.all(result.num_steps >= alone.num_steps)


@pytest.mark.parametrize(("successes", "trials"), [(0, 10), (10, 10), (3, 10), (126, 1000), (1, 2)])
def test_wilson_interval_against_its_closed_form(successes, trials):
    z = 1.959963984540054
    p, n = successes / trials, trials
    centre = (p + z**2 / (2 * n)) / (1 + z**2 / n)
    half = z / (1 + z**2 / n) * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2))
    low, high = statistics.wilson_interval(successes, trials)
    assert low == pytest.approx(max(0.0, centre - half), abs=1e-15)
    assert high == pytest.approx(min(1.0, centre + half), abs=1e-15)
    assert 0.0 <= low <= p <= high <= 1.0
    # The 95 % interval's ends are where the score test just rejects: |p - q| = z se(q).
    for q in (low, high):
        if 0 < q < 1:
            assert abs(p - q) == pytest.approx(z * math.sqrt(q * (1 - q) / n), rel=1e-9)


def test_wilson_interval_edges():
    assert statistics.wilson_interval(0, 10)[0] == 0.0 and statistics.wilson_interval(10, 10)[1] == 1.0
    assert all(math.isnan(v) for v in statistics.wilson_interval(0, 0))
    with pytest.raises(ValueError, match="successes"):
        statistics.wilson_interval(11, 10)


def test_quantiles_have_one_spelling():
    values = np.array([3.0, 1.0, np.inf, 2.0])
    assert statistics.quantiles(values, (0.5, 1.0)) == {"p50": 2.0, "p100": np.inf}
    assert all(math.isnan(v) for v in statistics.quantiles(np.array([]), (0.5,)).values())


def test_summary_carries_the_intervals(reference):
    summary = json.loads(json.dumps(fatjax.statistics.summary(reference)))
    k, n = summary["n_converged"], summary["n"] - summary["n_failed"]
    assert summary["converged_fraction_ci95"] == list(statistics.wilson_interval(k, n))
    assert summary["failed_fraction_ci95"] == list(statistics.wilson_interval(summary["n_failed"], summary["n"]))
    bands = reference.convergence_fraction_ci95
    assert bands.shape == (reference.ts.size, 2)
    assert np.all(bands[:, 0] <= reference.convergence_fraction) and np.all(
        reference.convergence_fraction <= bands[:, 1]
    )


def test_table_has_one_row_per_member_and_the_summary_fraction(reference):
    pandas = pytest.importorskip("pandas")
    frame = fatjax.export.to_pandas(reference)
    assert isinstance(frame, pandas.DataFrame) and len(frame) == reference.n
    np.testing.assert_array_equal(frame["index"], np.arange(reference.n))
    np.testing.assert_array_equal(frame["x0_theta"], reference.x0[:, 2])
    assert frame["converged"].mean() == pytest.approx(reference.converged_fraction)
    assert set(frame["result"]) == {"successful"}


def test_bad_stopping_rules_are_refused():
    for value in (0.0, 0.5, -1.0, "0.1"):
        with pytest.raises(ValueError, match="half_width"):
            fatjax.UntilInterval(value)


def test_key_draws_differ_from_index_zero(reference):
    # A guard against a padding bug: every member is its own draw.
    assert np.unique(reference.x0, axis=0).shape[0] == N


def test_a_study_traces_its_chunk_program_once():
    """The records' shapes and the compile come from one trace (tracing a diffrax solve
    takes about a second); the program runs every chunk, the padded last one included."""
    traces = []

    def members(problem, key, indices):
        traces.append(indices.shape)
        return {"value": problem * indices.astype(problem.dtype)}

    study = Study(members, jnp.asarray(2.0), jax.random.key(0))
    execution = fatjax.Execution(devices=jax.local_devices()[:1], progress=False)
    engine = Engine(40, config={"test": "one trace"}, execution=execution, per_device=16)
    records = engine.records(study)
    assert records.members["value"].shape == (40,) and engine.compile_seconds == 0.0  # traced, not compiled
    computed, stopped = engine.run("chunk", study, records)
    assert (computed, stopped) == (40, None) and engine.compile_seconds > 0.0
    assert traces == [(16,)]
    np.testing.assert_array_equal(records.members["value"], 2.0 * np.arange(40))

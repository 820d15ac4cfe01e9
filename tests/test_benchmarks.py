"""The benchmark suite: every script runs (`benchmarks/run.py --smoke`) and writes a record
every timing table renders from; the published records are each one benchmark's, from a clean
commit; every timing table in the documents is its rendering; the numba peer is written from
diffrax's tableaus and takes fatjax's step control. How fast is not tested here (the
benchmarks measure it); that the benchmarks run, and say what their records say, is."""

import json
import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import _common  # noqa: E402
import _tableaus  # noqa: E402
import _timings  # noqa: E402
import run as suite  # noqa: E402

RECORDS = sorted(f for f in os.listdir(_common.RESULTS) if f.endswith(".json") and f != "claims.json")


@pytest.mark.slow
def test_every_script_runs_and_every_table_renders_from_its_records(tmp_path):
    done = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmarks", "run.py"), "--smoke", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=dict(os.environ, JAX_PLATFORMS="cpu"),
        timeout=3600,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    records = _timings.load(str(tmp_path))
    assert set(records) == set(suite.SCRIPTS)
    for name, record in records.items():
        assert _common.load(str(tmp_path / f"{name}.json")) == record
        assert "skipped" not in record["results"], (name, record["results"])  # the test extra has the bench packages
    assert set(_timings.renderings(records)) == set(_timings.TABLES)
    assert "| time against | unicycle | rolling ball |" in done.stdout  # the README's table, printed
    for plot in ("throughput_vs_members.png", "work_precision.png", "noise.png"):
        assert (tmp_path / plot).stat().st_size > 0, plot


def test_a_record_is_published_only_from_a_clean_commit(monkeypatch, tmp_path):
    monkeypatch.setattr(_common, "commit", lambda: "0123abc+")
    with pytest.raises(SystemExit, match="clean commits"):
        _common.save(_common.RESULTS, "anything", {"x": 1})
    _common.save(str(tmp_path), "anything", {"x": 1})  # elsewhere, a dirty tree is fine
    assert _common.load(str(tmp_path / "anything.json"))["commit"] == "0123abc+"


def test_a_file_of_another_shape_is_refused(tmp_path):
    loose = tmp_path / "loose.json"
    loose.write_text(json.dumps({"machine": {}, "rows": []}))
    with pytest.raises(ValueError, match="not a benchmark record"):
        _common.load(str(loose))


def test_the_numba_steps_are_what_diffraxs_tableaus_give():
    """The numba peer's stages are written from diffrax's tableaus, kept as data so that its
    process imports no JAX: the data is current, and the generated steps carry its
    coefficients as literals."""
    assert _tableaus.load() == {name: _tableaus.from_diffrax(name) for name in _tableaus.METHODS}
    source = _tableaus.source(_tableaus.load())
    assert "0.161 * k[0, i]" in source  # Tsit5's a_10
    compile(source, "generated", "exec")


def test_the_numba_step_control_is_fatjaxs_default():
    """Read from its source: numba_baseline.py imports no fatjax."""
    from fatjax import _defaults

    with open(os.path.join(ROOT, "benchmarks", "numba_baseline.py")) as file:
        source = file.read()
    assert re.search(r"^PCOEFF, ICOEFF = (.+)$", source, re.M).group(1) == f"{_defaults.PCOEFF}, {_defaults.ICOEFF}"
    constants = re.search(r"^T1, RTOL, ATOL, TOL, MAX_STEPS = (.+)$", source, re.M).group(1).split(", ")
    assert [float(c) for c in constants[1:3]] == [_defaults.RTOL, _defaults.ATOL]


def test_the_work_precision_choice_serves_both_plants():
    """benchmarks/work_precision.py's choice for one default: among the configurations
    paired on both plants, the one whose slower plant is cheapest. One that halves one
    plant's time and slows the other loses to one a little faster on both, although its mean
    ratio is lower; with nothing faster on both the bar stays. Candidates for both plants
    are only those at least as accurate as the bar on each, by both measures."""
    import work_precision

    bar = work_precision.DEFAULT

    def paired(*rows):
        return {
            plant: [
                {"method": m, "control": "PI", "rtol": 1e-5, "time_vs_bar": by[plant]} for m, by in rows if plant in by
            ]
            for plant in ("a", "b")
        }

    halves_a = ("halves-a", {"a": 0.5, "b": 1.2})
    little = ("little", {"a": 0.95, "b": 0.9})
    one_plant = ("one-plant", {"a": 0.1})
    choice = work_precision.choose(paired(halves_a, little, one_plant))
    assert choice == {"both": {"method": "little", "control": "PI", "rtol": 1e-5}, "slower_plant_ratio": 0.95}
    choice = work_precision.choose(paired(halves_a, ("slower", {"a": 0.9, "b": 1.05})))
    assert choice["both"] == dict(zip(("method", "control", "rtol"), bar)) and choice["slower_plant_ratio"] == 1.0

    def row(plant, method, error, misclassified=0):
        us = 100.0 if method == bar[0] else 10.0
        fields = {"method": method, "control": "PI" if method != bar[0] else bar[1], "rtol": bar[2]}
        return {
            "system": plant,
            **fields,
            "us_per_member": us,
            "max_final_error_difference": error,
            "misclassified": misclassified,
            "failed": 0,
        }

    rows = [
        row("a", bar[0], 1e-6),
        row("b", bar[0], 1e-5),
        row("a", "good", 1e-6),
        row("b", "good", 1e-5),
        row("a", "inaccurate", 2e-6),
        row("b", "inaccurate", 1e-5),
        row("a", "misclassifies", 1e-6),
        row("b", "misclassifies", 1e-5, misclassified=1),
    ]
    slower = work_precision._slower_plant(work_precision._key_ratios(rows))
    assert slower == {bar: 1.0, ("good", "PI", bar[2]): 0.1}


def test_the_benchmarks_and_their_pages_stay_short():
    """A suite and a record, not a diary: at most 3,500 lines of Python in benchmarks/, 100 in
    its README, 150 in the project's README."""
    folder = os.path.join(ROOT, "benchmarks")
    sources = [os.path.join(dirpath, name) for dirpath, _, names in os.walk(folder) for name in names]
    python = [path for path in sources if path.endswith(".py") and "__pycache__" not in path]
    lines = {path: sum(1 for _ in open(path)) for path in [*python, os.path.join(folder, "README.md")]}
    assert sum(n for path, n in lines.items() if path.endswith(".py")) <= 3500
    assert lines[os.path.join(folder, "README.md")] <= 100
    assert sum(1 for _ in open(os.path.join(ROOT, "README.md"))) <= 150


def test_the_published_records_are_one_per_benchmark_each_from_a_clean_commit():
    assert [name.removesuffix(".json") for name in RECORDS] == sorted(suite.SCRIPTS)
    for name in RECORDS:
        record = _common.load(os.path.join(_common.RESULTS, name))
        assert record["benchmark"] == name.removesuffix(".json")
        assert re.fullmatch(r"[0-9a-f]{7,40}", record["commit"]), (name, record["commit"])  # no "+": clean
        assert re.fullmatch(r"\d{4}-\d\d-\d\dT.*", record["date"]), (name, record["date"])


def test_every_timing_table_is_shown_and_is_its_rendering():
    tables = _timings.renderings(_timings.load())
    assert set(tables) == set(_timings.TABLES)
    assert _common.stale("timing", tables) == []
    shown = set()
    for path in _common.DOCUMENTS:
        with open(path) as file:
            shown |= set(re.findall(r"<!-- timing: ([\w-]+) -->", file.read()))
    assert shown == set(_timings.TABLES)


def test_a_hand_edited_timing_table_is_stale(tmp_path):
    tables = _timings.renderings(_timings.load())
    page = tmp_path / "page.md"
    page.write_text(_common.rewrite("# A page\n\n<!-- timing: speed -->\n<!-- /timing -->\n", "timing", tables))
    assert tables["speed"] in page.read_text() and _common.stale("timing", tables, [str(page)]) == []
    edited = re.sub(r"\d\.\d\d", "0.50", page.read_text(), count=1)
    assert edited != page.read_text()
    page.write_text(edited)
    assert _common.stale("timing", tables, [str(page)]) == [f"{os.path.relpath(page, ROOT)}: speed"]


def test_every_timing_table_names_the_date_commit_and_machine_of_its_records():
    records = _timings.load()
    for name, (needs, render) in _timings.TABLES.items():
        footer = render(records).rsplit("\n\n", 1)[-1]
        for need in needs:
            record = records[need]
            assert f"`python benchmarks/{need}.py` on {record['date'][:10]} at commit {record['commit']}" in footer
            assert record["machine"]["cpu_model"] in footer, name

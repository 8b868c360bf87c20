"""Bad input to ``report``, ``benchmark`` and ``evaluate``: a typed error naming the file
or value, exit code 2 with a one-line message, and nothing written."""

from __future__ import annotations

import json
import warnings
from dataclasses import fields

import pytest
import torch
from typer.testing import CliRunner

from assemblerl.cli import app
from assemblerl.evaluation import EvaluationError, evaluate_policy, summarize
from assemblerl.report import (
    CSV_FIELDS,
    REPORT_FILES,
    ReportError,
    RunRecord,
    _write_all,
    collect,
    read_results_csv,
    write_report,
)
from assemblerl.training import (
    CONFIG_FILE,
    FINAL_MODEL,
    METRIC_FIELDS,
    METRICS_FILE,
    SUMMARY_FILE,
    RunDirectoryError,
    TrainConfig,
    make_env_fn,
    make_model,
    save_model,
)

runner = CliRunner()
FURNITURE = "proc_stool_s1"


def _run(grid, name="run1", reward="assemblerl", seed=0, finished=True):
    """A run directory as training leaves it, but with an empty final model (the report
    reads only config, summary and metrics, and whether the final model is there: a
    run writes it last)."""
    run = grid / name
    run.mkdir(parents=True)
    TrainConfig(furniture=FURNITURE, reward=reward, seed=seed, steps=64).save(run / CONFIG_FILE)
    last = dict.fromkeys(METRIC_FIELDS, 0.0) | {"timesteps": 64, "sr_con": 0.5}
    summary = {
        "run": name,
        "furniture": FURNITURE,
        "n_parts": 4,
        "timesteps": 64,
        "wall_time": 3.5,
        "first_solved_step": None,
        "first_solved_seconds": None,
        "last_evaluation": last,
    }
    (run / SUMMARY_FILE).write_text(json.dumps(summary))
    rows = [",".join(METRIC_FIELDS)]
    rows += [
        ",".join(str(step if k == "timesteps" else 0.5) for k in METRIC_FIELDS) for step in (32, 64)
    ]
    (run / METRICS_FILE).write_text("\n".join(rows) + "\n")
    if finished:
        (run / FINAL_MODEL).write_bytes(b"")
    return run


@pytest.fixture
def grid(tmp_path):
    grid = tmp_path / "grid"
    _run(grid, "run1")
    _run(grid, "run2", reward="assemblerl-plus")
    return grid


def _report(grid, *extra):
    result = runner.invoke(app, ["report", str(grid), *extra])
    assert "Traceback" not in result.output
    return result


def _failed(result, *fragments):
    """Exit code 2 and nothing but an ``error:`` message naming every fragment (no
    traceback, and ``benchmark`` prints its cell count only for a valid grid)."""
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    text = " ".join(result.output.split())
    assert text.startswith("error:"), text
    message = text[text.index("error:") :]
    for fragment in fragments:
        assert fragment in message, (fragment, message)


def _nothing_written(folder):
    assert not [p for p in folder.iterdir() if p.name in REPORT_FILES or p.name.startswith(".")]


# --------------------------------------------------------------------------- report


def test_report_of_a_grid_writes_every_file_and_no_temporary_one(grid):
    result = _report(grid)
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in grid.iterdir() if p.is_file()) == sorted(REPORT_FILES)
    assert not [p for p in grid.iterdir() if p.name.startswith(".")]


@pytest.mark.parametrize(
    ("summary", "fragment"),
    [
        ({}, "'n_parts'"),
        ({"n_parts": "five"}, "'n_parts' must be a whole number >= 2, got 'five'"),
        ({"n_parts": 4, "timesteps": 64, "wall_time": "soon"}, "'wall_time'"),
        (
            {"n_parts": 4, "timesteps": 64, "wall_time": 1.0, "last_evaluation": [1]},
            "last_evaluation",
        ),
        (
            {"n_parts": 4, "timesteps": 64, "wall_time": 1.0, "last_evaluation": {"sr_con": "x"}},
            "'last_evaluation.sr_con'",
        ),
        ([1, 2], "not a JSON object"),
    ],
)
def test_report_names_a_summary_with_missing_keys_or_wrong_types(grid, summary, fragment):
    (grid / "run2" / SUMMARY_FILE).write_text(json.dumps(summary))
    result = _report(grid)
    _failed(result, str(grid / "run2" / SUMMARY_FILE), fragment)
    _nothing_written(grid)


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        ({"reward": None}, "'reward'"),
        ({"seed": "abc"}, "'seed'"),
        ({"furniture": 3}, "'furniture'"),
    ],
)
def test_report_names_a_config_with_wrong_types(grid, change, fragment):
    path = grid / "run1" / CONFIG_FILE
    path.write_text(json.dumps(json.loads(path.read_text()) | change))
    with pytest.raises(RunDirectoryError, match=fragment) as info:
        write_report(grid)
    assert str(path) in str(info.value)
    _nothing_written(grid)


@pytest.mark.parametrize("name", [CONFIG_FILE, SUMMARY_FILE])
@pytest.mark.parametrize("content", [b"{{{", b'{"furniture": "\xff\xfe"}', b""])
def test_report_names_a_corrupt_json_file(grid, name, content):
    (grid / "run1" / name).write_bytes(content)
    result = _report(grid)
    _failed(result, str(grid / "run1" / name))
    _nothing_written(grid)


def test_report_names_a_missing_config(grid):
    (grid / "run1" / CONFIG_FILE).unlink()
    _failed(_report(grid), str(grid / "run1" / CONFIG_FILE))
    _nothing_written(grid)


@pytest.mark.parametrize(
    "metrics",
    [
        "timesteps,wall_time\nabc,1\n",
        ",".join(METRIC_FIELDS) + "\n" + ",".join(["abc"] * len(METRIC_FIELDS)) + "\n",
        ",".join(METRIC_FIELDS) + "\n1,2\n",
    ],
)
def test_report_with_corrupt_metrics_writes_nothing_and_keeps_the_old_report(grid, metrics):
    assert _report(grid).exit_code == 0
    before = {name: (grid / name).read_bytes() for name in REPORT_FILES}
    summary = grid / "run1" / SUMMARY_FILE  # a new results.csv and report.md would differ
    summary.write_text(json.dumps(json.loads(summary.read_text()) | {"wall_time": 99.0}))
    (grid / "run2" / METRICS_FILE).write_text(metrics)
    result = _report(grid)
    _failed(result, str(grid / "run2" / METRICS_FILE))
    assert {name: (grid / name).read_bytes() for name in REPORT_FILES} == before
    assert not [p for p in grid.iterdir() if p.name.startswith(".")]


def test_report_with_corrupt_metrics_writes_no_results_csv(grid, tmp_path):
    (grid / "run1" / METRICS_FILE).write_text("timesteps,wall_time\nabc,1\n")
    out = tmp_path / "report"
    _failed(_report(grid, "--out", str(out)), str(grid / "run1" / METRICS_FILE))
    assert not out.exists()
    _nothing_written(grid)


def test_report_folders_in_the_way(grid, tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("keep")
    _failed(_report(grid, "--out", str(a_file)), str(a_file), "not a folder")
    _failed(_report(grid, "--out", str(a_file / "sub")), str(a_file), "not a folder")
    assert a_file.read_text() == "keep"
    _failed(_report(a_file), str(a_file), "not a folder")
    _failed(_report(tmp_path / "nope"), str(tmp_path / "nope"), "does not exist")
    (grid / "curves.png").mkdir()
    _failed(_report(grid), str(grid / "curves.png"), "not a file")
    assert sorted(p.name for p in grid.iterdir()) == ["curves.png", "run1", "run2"]
    with pytest.raises(ReportError):
        write_report(grid)


def test_a_failing_write_leaves_no_file_and_no_folder(tmp_path, monkeypatch):
    import tempfile

    real, calls = tempfile.mkstemp, []

    def mkstemp(*args, **kwargs):
        calls.append(args)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        return real(*args, **kwargs)

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    target = tmp_path / "new" / "report"
    with pytest.raises(
        ReportError, match=r"no space left on the device to write .*a\.csv, .*b\.md"
    ):
        _write_all(target, {"a.csv": b"1", "b.md": b"2"})
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- benchmark


BENCH_CASES = [
    (["--seeds", "0"], ["seeds must be >= 1", "got 0"]),
    (["--seeds", "-2"], ["seeds must be >= 1", "got -2"]),
    (["--workers", "-1"], ["workers must be", "got -1"]),
    (["--workers", "0"], ["workers must be", "got 0"]),
    (["--steps", "0"], ["steps"]),
    (["--steps", "-5"], ["steps"]),
    (["--table", "4"], ["unknown table '4'"]),
    (["--furniture", "nosuch"], ["unknown furniture 'nosuch'"]),
    (["--furniture", "lack"], ["'lack'", "--library"]),
    (["--registration", "bogus"], ["unknown registration 'bogus'"]),
    (["--reward", "bogus"], ["unknown reward 'bogus'"]),
    (
        ["--reward", "assemblerl", "--reward", "no_such_rewards:x"],
        ["no_such_rewards", "PYTHONPATH"],
    ),
    (["--encoder", "bogus"], ["bogus"]),
    (["--backend", "slurm"], ["unknown backend 'slurm'"]),
    (["--address", "1.2.3.4:6379"], ["ray backend"]),
]


@pytest.mark.parametrize(("args", "fragments"), BENCH_CASES)
def test_benchmark_bad_input_writes_nothing(tmp_path, monkeypatch, args, fragments):
    monkeypatch.delenv("ASSEMBLERL_LIBRARY", raising=False)
    out = tmp_path / "grid"
    furniture = [] if "--furniture" in args else ["--furniture", "proc_table_s0"]
    result = runner.invoke(
        app, ["benchmark", "--steps", "64", *furniture, *args, "--out", str(out)]
    )
    _failed(result, *fragments)
    assert not out.exists()


def test_benchmark_missing_library_and_out_in_the_way(tmp_path, monkeypatch):
    monkeypatch.delenv("ASSEMBLERL_LIBRARY", raising=False)
    out = tmp_path / "grid"
    missing = tmp_path / "no_library"
    result = runner.invoke(
        app, ["benchmark", "--furniture", "lack", "--library", str(missing), "--out", str(out)]
    )
    _failed(result, str(missing))
    assert not out.exists()
    a_file = tmp_path / "a_file"
    a_file.write_text("keep")
    for target in (a_file, a_file / "grid"):
        result = runner.invoke(
            app,
            ["benchmark", "--furniture", "proc_table_s0", "--steps", "64", "--out", str(target)],
        )
        _failed(result, str(a_file), "not a folder")
    assert a_file.read_text() == "keep"


def test_benchmark_refuses_a_folder_that_is_not_a_grid(tmp_path, monkeypatch):
    monkeypatch.delenv("ASSEMBLERL_LIBRARY", raising=False)
    folder = tmp_path / "papers"
    folder.mkdir()
    (folder / "notes.txt").write_text("keep")
    result = runner.invoke(
        app, ["benchmark", "--furniture", "proc_table_s0", "--steps", "64", "--out", str(folder)]
    )
    _failed(result, str(folder), "holds no grid.json")
    assert sorted(p.name for p in folder.iterdir()) == ["notes.txt"]


# --------------------------------------------------------------------------- evaluate


@pytest.mark.parametrize("episodes", [0, -3, True, 1.5])
def test_evaluate_policy_needs_one_episode_or_more(episodes):
    # checked before any episode: neither policy nor env is touched
    with pytest.raises(EvaluationError, match="episodes must be a whole number >= 1"):
        evaluate_policy(None, None, episodes=episodes)  # type: ignore[arg-type]
    with pytest.raises(EvaluationError, match="no episodes"):
        summarize("sampled", [])


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A run directory with an untrained policy as best_model.zip (no training)."""
    run = tmp_path_factory.mktemp("run")
    config = TrainConfig(furniture=FURNITURE, encoder="descriptor", n_points=2000)
    config.save(run / CONFIG_FILE)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the policy's orthogonal init is slow on busy threads
    try:
        save_model(make_model(config, make_env_fn(config)(), run), run / "best_model.zip")
    finally:
        torch.set_num_threads(threads)
    return run


def test_cli_evaluate_rejects_fewer_than_one_episode(run_dir):
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # the old 'Mean of empty slice'
        result = runner.invoke(app, ["evaluate", str(run_dir), "--episodes", "0"])
    _failed(result, "episodes", "got 0")
    assert "nan" not in result.output
    # checked before the run is read: a folder that is no run still fails on --episodes
    missing = runner.invoke(app, ["evaluate", str(run_dir / "nope"), "--episodes", "-3"])
    _failed(missing, "--episodes must be >= 1", "got -3")


def test_report_lists_where_the_runs_ran_and_names_a_corrupt_record(grid):
    from assemblerl.provenance import environment_record

    record = environment_record()
    (grid / "run1" / "environment.json").write_text(json.dumps([record, record]))
    assert _report(grid).exit_code == 0
    text = (grid / "report.md").read_text()
    section = text[text.index("## Where the runs ran") :]
    row = next(line for line in section.splitlines() if line.startswith("| 1 |"))
    assert record["torch_cpu_capability"] in row and record["packages"]["torch"] in row
    assert f"| {record['float_fingerprint']} |" in row
    assert not record["cpu_id"] or f"[{record['cpu_id']}]" in row  # None off Linux
    assert "| 1 | not recorded" in section  # run2 has no record
    older = {k: v for k, v in record.items() if k != "float_fingerprint"}  # before it was kept
    (grid / "run2" / "environment.json").write_text(json.dumps([older]))
    for name in REPORT_FILES:
        (grid / name).unlink()
    assert _report(grid).exit_code == 0
    assert f"| {record['torch_cpu_capability']} | - |" in (grid / "report.md").read_text()
    (grid / "run2" / "environment.json").write_text('{"cpu": "x"}')
    for name in REPORT_FILES:
        (grid / name).unlink()
    _failed(_report(grid), str(grid / "run2" / "environment.json"), "environment records")
    _nothing_written(grid)


# --------------------------------------------------------------------------- compare


def _compare(*paths):
    result = runner.invoke(app, ["compare", *map(str, paths)])
    assert "Traceback" not in result.output
    return result


def test_compare_a_grid_with_its_own_results_csv(grid):
    assert _report(grid).exit_code == 0
    result = _compare(grid, grid / "results.csv")
    assert result.exit_code == 0, result.output
    assert "2 cells in both: 2 ended the same, 0 differently" in " ".join(result.output.split())


def test_compare_refuses_a_side_without_runs(grid, tmp_path):
    # a mistyped or empty folder would compare as "0 cells in both" and exit 0
    empty = tmp_path / "empty"
    empty.mkdir()
    for args in ((empty, grid), (grid, empty)):
        result = _compare(*args)
        assert result.exit_code == 2 and f"{empty}: no runs" in " ".join(result.output.split())


def test_results_csv_has_a_column_per_record_field_and_reads_back_the_records(grid):
    """The CSV's columns are RunRecord's fields in order, and reading the CSV gives the
    records it was written from (compare reads references this way)."""
    assert _report(grid).exit_code == 0
    assert CSV_FIELDS == tuple(f.name for f in fields(RunRecord))
    assert read_results_csv(grid / "results.csv") == collect(grid)


def _copy_with(grid, folder, run, last=None, **summary_changes):
    """A copy of ``grid`` in ``folder`` whose ``run`` has its summary (and the
    ``last_evaluation`` in it) changed."""
    import shutil

    shutil.copytree(grid, folder)
    path = folder / run / SUMMARY_FILE
    summary = json.loads(path.read_text()) | summary_changes
    summary["last_evaluation"] |= last or {}
    path.write_text(json.dumps(summary))
    return folder


def _differing(output):
    """The (run, value, results, reference) rows of compare's table, each row's run
    filled in from the row above where the table leaves it blank."""
    rows, run = [], None
    for line in output.splitlines():
        cells = [c.strip() for c in line.split("│")[1:-1]]
        if len(cells) == 4:
            run = cells[0] or run
            rows.append((run, *cells[1:]))
    return rows


def test_compare_names_the_cells_that_ended_differently(grid, tmp_path):
    other = _copy_with(
        grid,
        tmp_path / "other",
        "run2",
        last={"sr_con": 1.0},
        first_solved_step=64,
        wall_time=99.0,  # seconds are not compared
    )
    path = other / "run1" / SUMMARY_FILE
    path.write_text(path.read_text().replace("3.5", "7.0"))
    _run(other, "run3", seed=1)
    result = _compare(grid, other)
    assert result.exit_code == 1, result.output
    assert _differing(result.output) == [
        ("run2", "first_solved_step", "-", "64"),
        ("run2", "sr_con", "0.500", "1.000"),
    ]
    text = " ".join(result.output.split())
    assert "2 cells in both: 1 ended the same, 1 differently" in text
    assert f"0 only in {grid}, 1 only in {other}" in text


def test_compare_shows_values_apart_beyond_the_digits_shown(grid, tmp_path):
    other = _copy_with(grid, tmp_path / "other", "run1", last={"sr_con": 0.5000001})
    result = _compare(grid, other)
    assert result.exit_code == 1
    assert _differing(result.output) == [("run1", "sr_con", "0.5", "0.5000001")]


def test_compare_shows_a_long_run_name_whole(grid, tmp_path):
    # A grid cell's name (furniture, reward, algorithm, seed) is the only way to find
    # the cell: the table must not cut it to fit (rich's default ellipsis did).
    long = "chair_bernhard_0146__assemblerl-plus__maskable_ppo__s2"
    _run(grid, long)
    other = _copy_with(grid, tmp_path / "other", long, last={"sr_con": 1.0})
    result = _compare(grid, other)
    assert result.exit_code == 1
    assert _differing(result.output) == [(long, "sr_con", "0.500", "1.000")]
    assert max(len(line) for line in result.output.splitlines()[:-1]) <= 110


def test_compare_sets_aside_cells_not_finished_on_either_side(grid, tmp_path):
    # A grid still running has cells at their last evaluation so far: they have not
    # ended, so they are neither "the same" nor "differently" (and no exit code 1).
    assert _report(grid).exit_code == 0
    reference = grid / "results.csv"
    running = _copy_with(grid, tmp_path / "running", "run2", last={"sr_con": 0.0}, timesteps=32)
    (running / "run2" / FINAL_MODEL).unlink()
    result = _compare(running, reference)
    assert result.exit_code == 0, result.output
    assert _differing(result.output) == []
    text = " ".join(result.output.split())
    assert "not finished: run2" in text
    assert (
        f"2 cells in both: 1 ended the same, 0 differently (n_parts, timesteps, "
        f"first_solved_step, sr_con, sr_a); 1 not finished in {running}, not compared; "
        f"0 only in {running}, 0 only in {reference}"
    ) in text
    # the other way round, through the unfinished grid's own results.csv
    assert _report(running).exit_code == 0
    result = _compare(grid, running / "results.csv")
    assert result.exit_code == 0, result.output
    assert f"1 not finished in {running / 'results.csv'}, not compared" in " ".join(
        result.output.split()
    )
    # a finished cell that differs still does, beside an unfinished one
    path = running / "run1" / SUMMARY_FILE
    path.write_text(path.read_text().replace('"sr_con": 0.5', '"sr_con": 1.0'))
    result = _compare(running, grid)
    assert result.exit_code == 1, result.output
    assert _differing(result.output) == [("run1", "sr_con", "1.000", "0.500")]
    assert "2 cells in both: 0 ended the same, 1 differently" in " ".join(result.output.split())


def test_results_csv_keeps_whether_a_run_finished_and_reads_older_files(grid, tmp_path):
    _run(grid, "run3", seed=1, finished=False)
    assert _report(grid).exit_code == 0
    text = (grid / "results.csv").read_text()
    assert [r.finished for r in read_results_csv(grid / "results.csv")] == [True, True, False]
    # results.csv files kept before the column existed (docs/) were of finished grids
    # (the algorithm column came after it)
    older = tmp_path / "older.csv"
    lines = [line.rsplit(",", 2)[0] for line in text.splitlines()]
    assert lines[0].endswith(",run_dir")
    older.write_text("\n".join(lines) + "\n")
    assert [r.finished for r in read_results_csv(older)] == [True, True, True]
    bad = tmp_path / "bad.csv"
    assert text.count(",no,") == 1
    bad.write_text(text.replace(",no,", ",maybe,"))
    with pytest.raises(ReportError, match=r"line 4: 'finished' must be yes or no, got 'maybe'"):
        read_results_csv(bad)


def test_report_names_the_runs_not_finished(grid):
    assert _report(grid).exit_code == 0
    assert "not finished" not in (grid / "report.md").read_text()
    _run(grid, "run3", seed=1, finished=False)
    assert _report(grid).exit_code == 0
    assert (
        "1 of the runs had not finished (no `final_model.zip`: still training, or stopped) "
        "and count at their last evaluation: `run3`."
    ) in (grid / "report.md").read_text()


@pytest.mark.parametrize(
    ("mutate", "fragments"),
    [
        (lambda h, a, b: "a,b\n1,2\n", ["not a results.csv of `assemblerl report`", "'run_dir'"]),
        (
            lambda h, a, b: "\n".join([h, a.replace(",4,", ",x,", 1), b]),
            ["line 2", "'n_parts' must be a whole number >= 2, got 'x'"],
        ),
        (
            lambda h, a, b: "\n".join([h, a, b.replace(",4,0.5,", ",4,1.5,", 1)]),
            ["line 3", "'sr_con' must be a number in [0, 1], got '1.5'"],
        ),
        (lambda h, a, b: "\n".join([h, a, a]), ["two runs named 'run1'"]),
    ],
)
def test_compare_names_a_bad_results_csv(grid, tmp_path, mutate, fragments):
    assert _report(grid).exit_code == 0
    header, first, second = (grid / "results.csv").read_text().splitlines()
    bad = tmp_path / "bad.csv"
    bad.write_text(mutate(header, first, second) + "\n")
    _failed(_compare(bad, grid), str(bad), *fragments)


def test_compare_names_a_missing_input(grid, tmp_path):
    _failed(_compare(tmp_path / "nope", grid), str(tmp_path / "nope"), "no such grid folder")


@pytest.mark.parametrize("folder", ["results_tables", "results_8192"])
def test_the_results_kept_in_the_docs_read_back(folder):
    from pathlib import Path

    from assemblerl.report import compare_results, read_results

    path = Path(__file__).resolve().parents[1] / "docs" / folder / "results.csv"
    records = read_results(path)
    assert len(records) == {"results_tables": 297, "results_8192": 297}[folder]
    assert {r.reward for r in records} == {
        "assemblerl",
        "assemblerl-plus",
        "bl1",
        "bl2",
        "cd",
        "delta-cd",
        "cor",
        "cmp",
        "sparse",
    }
    found = compare_results(records, records)
    assert len(found.same) == len(records) and not found.differ
    assert all(type(r.seed) is int and type(r.sr_con) is float for r in records)

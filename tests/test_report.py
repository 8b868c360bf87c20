"""The grid report's sums: algorithms kept apart, seeds missing a furniture left out
(not counted as failures), a furniture named by its XML path, rewards of one's own in
the bar chart, and results.csv files from before the algorithm column."""

from __future__ import annotations

import json
from pathlib import Path

from assemblerl.report import (
    PAPER_TABLE1,
    PAPER_TABLE2,
    RunRecord,
    _bars_figure,
    _reward_table,
    _table1,
    collect,
    read_results_csv,
    reward_rows,
    write_csv,
)


def _record(tmp_path, furniture, reward, seed=0, algorithm="maskable_ppo", sr=1.0):
    n = PAPER_TABLE1[furniture][0] if furniture in PAPER_TABLE1 else 4
    run = tmp_path / f"{furniture}__{reward}__{algorithm}__s{seed}"
    return RunRecord(
        furniture, reward, seed, n, sr, sr, 64, 1.0, None, None, run, algorithm=algorithm
    )


def _row(table: str, start: str) -> str:
    return next(line for line in table.splitlines() if line.startswith(start))


def test_runs_of_two_algorithms_are_two_rows(tmp_path):
    # one solved furniture per algorithm: each row 1 of 1, not 2 of 1
    records = [
        _record(tmp_path, "agne", "assemblerl", algorithm="ppo", sr=0.0),
        _record(tmp_path, "agne", "assemblerl", algorithm="maskable_ppo"),
    ]
    table = _reward_table(records, ["assemblerl"], {})
    assert "| 1.0 ± 0.0 / 1 | - | 2.0 ± 0.0 / 2 |" in _row(table, "| assemblerl (maskable_ppo) |")
    assert "| 0.0 ± 0.0 / 1 | - | 0.0 ± 0.0 / 2 |" in _row(table, "| assemblerl (ppo) |")
    t1 = _table1(records)
    assert "| 2.0 ± 0.0 / 2 |" in _row(t1, "| agne (maskable_ppo) |")
    assert "| 0.0 ± 0.0 / 2 |" in _row(t1, "| agne (ppo) |")
    # with one algorithm the rows carry the plain names
    assert _row(_reward_table(records[1:], ["assemblerl"], {}), "| assemblerl |")


def test_a_seed_missing_a_furniture_is_left_out_not_counted_as_failed(tmp_path):
    records = [
        _record(tmp_path, "agne", "cd", 0),
        _record(tmp_path, "lack", "cd", 0),
        _record(tmp_path, "agne", "cd", 1),  # seed 1 has no lack yet
    ]
    (row,) = reward_rows(records, ["cd"])
    assert row["sr_a"] == [2.0] and row["sr_con"] == [6.0] and row["missing"] == {1: ["lack"]}
    table = _reward_table(records, ["cd"], PAPER_TABLE2)
    assert "| 2.0 ± 0.0 / 2 | - | 6.0 ± 0.0 / 6 | - | 1 of 2 |" in _row(table, "| cd |")
    assert "cd: seed 1 has no run of lack" in table
    # no seed with every furniture: no figure, said so
    alone = [_record(tmp_path, "agne", "cor", 0), _record(tmp_path, "lack", "cor", 1)]
    table = _reward_table(alone, ["cor"], {})
    assert "| cor | - / 2 | - | - / 6 | - | 0 of 2 |" in table


def test_the_bars_show_rewards_of_ones_own(tmp_path):
    records = [_record(tmp_path, "agne", "cd"), _record(tmp_path, "agne", "part-median")]
    fig = _bars_figure(records)
    labels = [t.get_text() for t in fig.axes[0].get_xticklabels()]
    assert labels == ["cd", "part-median"]


def _run_dir(root: Path, furniture: str, masked: bool) -> Path:
    run = root / f"{Path(furniture).stem}__cd__{'maskable_ppo' if masked else 'ppo'}__s0"
    run.mkdir(parents=True)
    config = {"furniture": furniture, "reward": "cd", "seed": 0, "masked": masked}
    summary = {
        "n_parts": 3,
        "timesteps": 64,
        "wall_time": 1.0,
        "last_evaluation": {"sr_con": 0.5, "sr_a": 0.0},
        "first_solved_step": None,
        "first_solved_seconds": None,
    }
    (run / "config.json").write_text(json.dumps(config))
    (run / "summary.json").write_text(json.dumps(summary))
    return run


def test_a_furniture_given_by_its_xml_path_is_the_papers(tmp_path):
    _run_dir(tmp_path, "/lib/chair_agne_0007.xml", masked=False)
    _run_dir(tmp_path, "table_lack_0825", masked=True)
    records = collect(tmp_path)
    assert [(r.furniture, r.algorithm) for r in records] == [
        ("agne", "ppo"),
        ("lack", "maskable_ppo"),
    ]


def test_results_csv_keeps_the_algorithm_and_old_files_read_it_from_the_run_name(tmp_path):
    records = [
        _record(tmp_path, "agne", "cd", algorithm="ppo"),
        _record(tmp_path, "lack", "cd"),
    ]
    path = tmp_path / "results.csv"
    write_csv(records, path)
    assert read_results_csv(path) == records
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    assert header[-1] == "algorithm"
    old = "\n".join(",".join(line.split(",")[:-1]) for line in lines) + "\n"
    path.write_text(old)  # as written before the column
    assert [r.algorithm for r in read_results_csv(path)] == ["ppo", "maskable_ppo"]
    kept = read_results_csv(Path(__file__).parents[1] / "docs" / "results_8192" / "results.csv")
    assert {r.algorithm for r in kept} == {"maskable_ppo"}

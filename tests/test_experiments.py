"""Experiment grids: local and Ray backends give the same cells, reruns skip, report."""

from __future__ import annotations

import json
import os
import signal
import socket
import warnings
from dataclasses import asdict, replace

import pytest

from assemblerl.errors import NoUpdateWarning, UnknownFurnitureError
from assemblerl.experiments import (
    Cell,
    GridCellFailed,
    GridError,
    GridInterrupted,
    _ray_session,
    cell_pool,
    make_grid,
    parse_tables,
    ray_address_problem,
    ray_task,
    run_grid,
)
from assemblerl.files import NoSpaceError
from assemblerl.report import write_report
from assemblerl.training import (
    SUMMARY_KEYS,
    EvaluationCallback,
    TrainConfig,
    TrainingInterrupted,
    defer_sigint,
    one_thread_per_worker,
    read_metrics,
    run_finished,
)

BASE = TrainConfig(
    furniture="proc_stool_s1",
    encoder="descriptor",
    n_points=2000,
    steps=64,
    n_steps=32,
    batch_size=32,
    n_epochs=1,
    eval_every=32,
    checkpoint_every=64,
)
CELLS = [Cell("proc_stool_s1", "assemblerl", 0), Cell("proc_stool_s1", "assemblerl-plus", 0)]


def test_grid_cells_of_the_tables():
    assert parse_tables("all") == [1, 2, 3]
    with pytest.raises(ValueError, match="valid"):
        parse_tables("4")
    t1 = make_grid([1], seeds=3)
    assert len(t1) == 11 * 2 * 3
    everything = make_grid([1, 2, 3], seeds=1)
    # assemblerl is shared: 11 x (2 + 6 + 3 - 2 duplicates) rewards
    assert len(everything) == 11 * 9 and len(set(everything)) == len(everything)


def _metrics(results):
    return {
        r.cell: [
            {k: v for k, v in row.items() if k != "wall_time"} for row in read_metrics(r.run_dir)
        ]
        for r in results
    }


@pytest.mark.slow
def test_local_and_ray_backends_agree_and_reruns_skip(tmp_path):
    local = run_grid(CELLS, tmp_path / "local", BASE, backend="local", workers=2)
    assert [r.cell for r in local] == CELLS and not any(r.skipped for r in local)
    again = run_grid(CELLS, tmp_path / "local", BASE, backend="local", workers=1)
    assert all(r.skipped for r in again)
    ray = run_grid(CELLS, tmp_path / "ray", BASE, backend="ray", workers=2)
    assert [r.cell for r in ray] == CELLS
    assert _metrics(local) == _metrics(ray)  # same seeds, same runs, whatever the backend
    report = write_report(tmp_path / "local").read_text()
    # one furniture is not the paper's 11: its figures follow the table, not beside ours
    assert "| 9/11 |" not in report and "assemblerl 9/11, 34/44" in report
    assert "proc_stool_s1" in report and "assemblerl-plus" in report
    for name in ("results.csv", "curves.png", "rewards.png"):
        assert (tmp_path / "local" / name).stat().st_size > 0


def test_local_pool_runs_each_cell_in_a_fresh_process():
    with cell_pool(2) as pool:
        pids = [f.result() for f in [pool.submit(os.getpid) for _ in range(4)]]
    assert len(set(pids)) == 4 and os.getpid() not in pids


@pytest.mark.slow
def test_ray_workers_get_the_pinned_vector_path(monkeypatch):
    """Set after the Ray instance started (as on a cluster started elsewhere), the
    variable still reaches the workers: the task carries it."""
    monkeypatch.delenv("ATEN_CPU_CAPABILITY", raising=False)
    with _ray_session(None, 1) as ray:
        task = ray_task(ray, lambda: os.environ.get("ATEN_CPU_CAPABILITY"))
        assert ray.get(task.remote()) is None
        monkeypatch.setenv("ATEN_CPU_CAPABILITY", "avx2")
        task = ray_task(ray, lambda: os.environ.get("ATEN_CPU_CAPABILITY"))
        assert ray.get(task.remote()) == "avx2"


@pytest.mark.slow
def test_ray_runs_each_cell_in_a_fresh_process():
    with _ray_session(None, 2) as ray:
        task = ray_task(ray, lambda: os.getpid())  # (a builtin is no Ray task)
        pids = ray.get([task.remote() for _ in range(4)])
    assert len(set(pids)) == 4 and os.getpid() not in pids


def test_unknown_backend(tmp_path):
    with pytest.raises(ValueError, match="backend"):
        run_grid(CELLS, tmp_path, BASE, backend="slurm")


def test_workers_get_one_kdtree_thread_unless_set(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    with one_thread_per_worker():
        assert os.environ["OMP_NUM_THREADS"] == "1"
    assert "OMP_NUM_THREADS" not in os.environ
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    with one_thread_per_worker():
        assert os.environ["OMP_NUM_THREADS"] == "2"
    assert os.environ["OMP_NUM_THREADS"] == "2"


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"seeds": 0}, "seeds must be >= 1"),
        ({"seeds": -2}, "seeds must be >= 1"),
        ({"seeds": True}, "seeds must be a count"),
        ({"seeds": []}, "list of seeds is empty"),
        ({"seeds": [0, -1]}, "got -1"),
        ({"furniture": []}, "furniture: the list is empty"),
        ({"furniture": "lack"}, "furniture must be a list of names"),
        ({"furniture": ["lack", ""]}, "non-empty string"),
        ({"rewards": []}, "rewards: the list is empty"),
        ({"rewards": ["bogus"]}, "unknown reward 'bogus'"),
        ({"tables": [4]}, "unknown table 4"),
        ({"tables": []}, "no tables"),
    ],
)
def test_make_grid_rejects_bad_inputs(kwargs, message):
    arguments = {"tables": [1], "seeds": 1, "furniture": ["proc_stool_s1"]} | kwargs
    with pytest.raises(GridError, match=message):
        make_grid(**arguments)


@pytest.mark.parametrize(
    ("cells", "base", "kwargs", "error", "message"),
    [
        (CELLS, BASE, {"workers": 0}, GridError, "workers must be .* got 0"),
        (CELLS, BASE, {"workers": -1}, GridError, "workers must be .* got -1"),
        (CELLS, BASE, {"address": "auto"}, GridError, "ray backend"),
        (
            CELLS,
            BASE,
            {"backend": "ray", "address": "127.0.0.1:1"},
            GridError,
            "cannot reach the Ray cluster at '127.0.0.1:1'",
        ),
        ([], BASE, {}, GridError, "no cells"),
        ([Cell("nosuch", "assemblerl", 0)], BASE, {}, UnknownFurnitureError, "'nosuch'"),
        ([Cell("lack", "assemblerl", 0)], BASE, {}, GridError, "'lack' is one of the paper's"),
        (
            [Cell("lack", "assemblerl", 0)],
            BASE.with_overrides(["library=/no/such/folder"]),
            {},
            GridError,
            "library folder '/no/such/folder' does not exist",
        ),
        (CELLS, BASE.with_overrides(["registration=bogus"]), {}, GridError, "registration"),
        ([Cell("proc_stool_s1", "bogus", 0)], BASE, {}, GridError, "unknown reward 'bogus'"),
        (CELLS + CELLS[:1], BASE, {}, GridError, "share the run directory"),
        (  # a setting the first cell's reward takes and the second's does not
            [Cell("proc_stool_s1", "assemblerl", 0), Cell("proc_stool_s1", "cd", 0)],
            replace(BASE, env_kwargs={"reward_kwargs": {"n_th": 20}}),
            {},
            GridError,
            r"reward 'cd' has no settings \['n_th'\]",
        ),
        (
            CELLS,
            replace(BASE, env_kwargs={"reward_kwargs": {"n_th": 2.5}}),
            {},
            GridError,
            "setting 'n_th'",
        ),
    ],
)
def test_run_grid_checks_its_inputs_before_writing(
    tmp_path, monkeypatch, cells, base, kwargs, error, message
):
    monkeypatch.delenv("ASSEMBLERL_LIBRARY", raising=False)
    grid = tmp_path / "grid"
    with pytest.raises(error, match=message):
        run_grid(cells, grid, base, **kwargs)
    assert not grid.exists()


def test_ray_address_problem_names_unreachable_addresses():
    with socket.create_server(("127.0.0.1", 0)) as server:
        port = server.getsockname()[1]
        assert ray_address_problem(f"127.0.0.1:{port}") is None
        assert ray_address_problem(f"ray://127.0.0.1:{port}") is None
    problem = ray_address_problem(f"ray://127.0.0.1:{port}")  # closed now
    assert problem is not None and f"'ray://127.0.0.1:{port}'" in problem
    assert ray_address_problem("nohost.invalid:6379", timeout=1) is not None
    for left_to_ray in ("auto", "local", "127.0.0.1", "host:port"):
        assert ray_address_problem(left_to_ray) is None


def test_run_grid_refuses_folders_in_the_way(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("keep")
    for grid in (a_file, a_file / "grid"):
        with pytest.raises(GridError, match="not a folder"):
            run_grid(CELLS, grid, BASE)
    grid = tmp_path / "grid"
    grid.mkdir()
    cell = grid / CELLS[0].config(BASE).run_name()
    cell.write_text("not a run")
    with pytest.raises(GridError, match="run directory exists and is not a folder"):
        run_grid(CELLS, grid, BASE)
    assert sorted(p.name for p in grid.iterdir()) == [cell.name]


@pytest.mark.parametrize("summary", [b"{{{", b"\xff\xfe", b"[1]", b'{"timesteps": "many"}'])
def test_a_corrupt_summary_is_not_finished(tmp_path, summary):
    (tmp_path / "final_model.zip").write_bytes(b"zip")
    (tmp_path / "summary.json").write_bytes(summary)
    assert not run_finished(tmp_path, 64)
    (tmp_path / "summary.json").write_text(json.dumps({"timesteps": 64}))
    assert not run_finished(tmp_path, 64)  # not what a run writes: keys missing
    whole = dict.fromkeys(SUMMARY_KEYS) | {"timesteps": 64}
    (tmp_path / "summary.json").write_text(json.dumps(whole))
    assert run_finished(tmp_path, 64)


def test_a_cell_trained_with_other_settings_is_refused_before_any_work(tmp_path):
    """A finished cell of other settings used to be skipped as done, while grid.json
    recorded the new settings."""
    grid = tmp_path / "grid"
    cell = grid / CELLS[0].config(BASE).run_name()
    cell.mkdir(parents=True)
    other = TrainConfig(**{**asdict(CELLS[0].config(BASE)), "registration": "official"})
    other.save(cell / "config.json")
    with pytest.raises(
        GridError, match=r"trained with other settings \(differs in \['registration'\]\)"
    ):
        run_grid(CELLS, grid, BASE)
    assert sorted(p.name for p in grid.iterdir()) == [cell.name]
    assert sorted(p.name for p in cell.iterdir()) == ["config.json"]


def test_mean_curve_keeps_runs_that_stopped_early():
    from assemblerl.report import mean_curve

    solved_early = [{"timesteps": 64, "sr_con": 0.0}, {"timesteps": 128, "sr_con": 1.0}]
    longer = [
        {"timesteps": t, "sr_con": v} for t, v in ((64, 0.0), (128, 0.0), (192, 0.5), (256, 1.0))
    ]
    steps, values = mean_curve([solved_early, longer])
    assert steps == [64, 128, 192, 256] and values == [0.0, 0.5, 0.75, 1.0]
    assert mean_curve([longer[2:], solved_early]) == ([64, 128, 192, 256], [0.0, 1.0, 0.75, 1.0])


def test_grid_record_keeps_earlier_invocations_once(tmp_path):
    from assemblerl.experiments import GRID_FILE, grid_record

    path = tmp_path / GRID_FILE
    table1 = [Cell("proc_stool_s1", "assemblerl", 0)]
    table3 = [Cell("proc_stool_s1", "bl1", 0), Cell("proc_stool_s1", "assemblerl", 0)]
    first = grid_record(path, BASE, table1)
    assert first["earlier"] == [] and first["cells"] == [
        {"furniture": "proc_stool_s1", "reward": "assemblerl", "seed": 0}
    ]
    path.write_text(json.dumps(first))
    assert grid_record(path, BASE, table1) == first  # a rerun adds nothing
    second = grid_record(path, BASE, table3)
    assert len(second["cells"]) == 2 and second["earlier"] == [
        {"base": first["base"], "cells": first["cells"]}
    ]
    path.write_text(json.dumps(second))
    third = grid_record(path, BASE, table1)  # back to the first: listed once, not as earlier
    assert third["cells"] == first["cells"]
    assert third["earlier"] == [{"base": second["base"], "cells": second["cells"]}]


def test_an_unreadable_grid_record_is_refused_before_any_work(tmp_path):
    grid = tmp_path / "grid"
    grid.mkdir()
    (grid / "grid.json").write_text("{not json")
    with pytest.raises(GridError, match=r"grid\.json: not a grid record"):
        run_grid(CELLS, grid, BASE)
    assert sorted(p.name for p in grid.iterdir()) == ["grid.json"]


@pytest.mark.usefixtures("python_sigint")
def test_ctrl_c_stops_a_grid_and_the_same_call_continues_it(tmp_path, monkeypatch):
    evaluate = EvaluationCallback.evaluate

    def ctrl_c_in_the_second_cell(self):
        if self.config.reward == "assemblerl-plus":
            signal.raise_signal(signal.SIGINT)
        return evaluate(self)

    monkeypatch.setattr(EvaluationCallback, "evaluate", ctrl_c_in_the_second_cell)
    with pytest.raises(GridInterrupted, match="1 of 2 cells") as info:
        run_grid(CELLS, tmp_path, BASE, workers=1)
    assert (info.value.done, info.value.total) == (1, 2)
    monkeypatch.undo()
    results = run_grid(CELLS, tmp_path, BASE, workers=2)  # the finished one read here
    assert [r.skipped for r in results] == [True, False]
    assert all(run_finished(r.run_dir, BASE.steps) for r in results)
    # a finished grid is read without starting a worker process per cell
    monkeypatch.setattr("assemblerl.experiments.cell_pool", lambda n: pytest.fail("a pool"))
    again = run_grid(CELLS, tmp_path, BASE, workers=2)
    assert [r.skipped for r in again] == [True, True]
    assert [r.summary for r in again] == [r.summary for r in results]


def test_a_failing_cell_stops_the_grid_naming_it_and_the_same_call_continues(tmp_path, monkeypatch):
    """One process (workers=1): the failing cell's error, the cell and what finished;
    the cells after it are not started."""
    import assemblerl.experiments as experiments

    cells = [*CELLS, Cell("proc_stool_s1", "assemblerl", 1)]
    train = experiments.train

    def disk_full_in_the_second_cell(config, **kwargs):
        if config.reward == "assemblerl-plus":
            raise NoSpaceError([tmp_path / "x" / "best_model.zip"])
        return train(config, **kwargs)

    monkeypatch.setattr(experiments, "train", disk_full_in_the_second_cell)
    with pytest.raises(
        GridCellFailed,
        match=r"cell proc_stool_s1 / assemblerl-plus / seed 0 failed: NoSpaceError: no space"
        r".*best_model\.zip.*; 1 of 3 cells of .* finished, and no cell was started after",
    ) as info:
        run_grid(cells, tmp_path, BASE, workers=1)
    assert (info.value.cell, info.value.done, info.value.total) == (cells[1], 1, 3)
    assert isinstance(info.value.__cause__, NoSpaceError)
    assert len(list(tmp_path.glob("*__s1"))) == 0  # the third cell never started
    monkeypatch.undo()
    results = run_grid(cells, tmp_path, BASE, workers=1)
    assert [r.skipped for r in results] == [True, False, False]


FAILING_REWARD = """
from assemblerl.reward import register_reward
from assemblerl.reward.paper import AssembleRLReward


@register_reward
class Failing(AssembleRLReward):
    name = "failing"

    def attach(self, ctx):
        raise RuntimeError("this reward fails")
"""


@pytest.fixture
def failing_reward(tmp_path, importable):
    """``failing_rewards:failing``, importable here and in spawned workers (checking the
    cells imports and registers it here: the registry is put back after)."""
    (tmp_path / "failing_rewards.py").write_text(FAILING_REWARD)
    importable(tmp_path, modules=("failing_rewards",))
    return "failing_rewards:failing"


@pytest.mark.slow
def test_a_failing_cell_in_a_worker_stops_the_grid_and_the_cell_beside_it_finishes(
    tmp_path, failing_reward
):
    """Spawned workers: the worker's error reaches the main process as a GridCellFailed
    naming its cell; the cell running beside it finishes."""
    cells = [CELLS[0], Cell("proc_stool_s1", failing_reward, 0)]
    grid = tmp_path / "grid"
    with pytest.raises(
        GridCellFailed,
        match=r"cell proc_stool_s1 / failing_rewards:failing / seed 0 failed: "
        r"RuntimeError: this reward fails; 1 of 2 cells",
    ) as info:
        run_grid(cells, grid, BASE, workers=2)
    assert info.value.cell == cells[1] and (info.value.done, info.value.total) == (1, 2)
    assert run_finished(next(grid.glob("*__assemblerl__*__s0")), BASE.steps)


@pytest.mark.slow
def test_a_failing_grid_of_workers_starts_no_further_cell(tmp_path, failing_reward):
    """Both workers fail: the third cell is never started (the pool alone would have
    queued it past the reach of cancel and run it), the first in order is named."""
    cells = [Cell("proc_stool_s1", failing_reward, s) for s in (0, 1)] + [CELLS[0]]
    grid = tmp_path / "grid"
    with pytest.raises(GridCellFailed, match=r"failing / seed 0 failed: .*; 0 of 3 cells"):
        run_grid(cells, grid, BASE, workers=2)
    assert not list(grid.glob("*__assemblerl__*"))


def test_a_grid_within_one_rollout_warns_once_not_per_cell(tmp_path):
    cells = [Cell("proc_stool_s1", "assemblerl", s) for s in (0, 1)]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run_grid(cells, tmp_path / "grid", replace(BASE, steps=32), workers=1)
    (warning,) = [w for w in caught if issubclass(w.category, NoUpdateWarning)]
    assert "so every cell makes no update" in str(warning.message)


@pytest.mark.slow
def test_a_failing_ray_cell_stops_the_grid_as_a_local_one_does(tmp_path, failing_reward):
    """Ray's tasks: GridCellFailed naming the cell with the reward's own error (was Ray's
    RayTaskError, and Ray's shutdown killed the cells beside it); the cell beside it
    finishes, and no cell starts after the failure."""
    cells = [CELLS[0], Cell("proc_stool_s1", failing_reward, 0), Cell("proc_stool_s1", "cd", 0)]
    grid = tmp_path / "grid"
    with pytest.raises(
        GridCellFailed,
        match=r"cell proc_stool_s1 / failing_rewards:failing / seed 0 failed: "
        r"RuntimeError: this reward fails; 1 of 3 cells",
    ) as info:
        run_grid(cells, grid, BASE, backend="ray", workers=2)
    assert info.value.cell == cells[1] and isinstance(info.value.__cause__, RuntimeError)
    assert run_finished(next(grid.glob("*__assemblerl__*__s0")), BASE.steps)
    assert not list(grid.glob("*__cd__*"))


INTERRUPTING_REWARD = """
import os
import signal

from assemblerl.reward import register_reward
from assemblerl.reward.paper import AssembleRLReward


@register_reward
class Interrupting(AssembleRLReward):
    name = "interrupting"

    def attach(self, ctx):
        # the grid's own process gets a Ctrl-C (as from the terminal), at the first step
        if not os.environ.get("INTERRUPTED_ONCE"):
            os.environ["INTERRUPTED_ONCE"] = "1"
            os.kill(int(os.environ["GRID_PROCESS"]), signal.SIGINT)
        return super().attach(ctx)
"""


@pytest.mark.slow
@pytest.mark.usefixtures("python_sigint")
def test_ctrl_c_stops_a_ray_grid_after_the_running_cells_step(tmp_path, importable, monkeypatch):
    """Ray's workers do not get the terminal's Ctrl-C: the grid cancels its running
    tasks, whose runs stop after their step (Ray calls their SIGINT handler), and
    GridInterrupted says so; the same command then finishes the grid (was a bare
    KeyboardInterrupt, and Ray's shutdown killed the running cells)."""
    (tmp_path / "interrupting_rewards.py").write_text(INTERRUPTING_REWARD)
    importable(tmp_path, modules=("interrupting_rewards",))
    monkeypatch.setenv("GRID_PROCESS", str(os.getpid()))
    cells = [Cell("proc_stool_s1", "interrupting_rewards:interrupting", 0)]
    grid = tmp_path / "grid"
    with pytest.raises(GridInterrupted, match="interrupted: 0 of 1 cells"):
        run_grid(cells, grid, BASE, backend="ray", workers=1)
    (run,) = grid.glob("*__s0")
    assert not run_finished(run, BASE.steps)
    monkeypatch.setenv("INTERRUPTED_ONCE", "1")
    (result,) = run_grid(cells, grid, BASE, backend="ray", workers=1)
    assert not result.skipped and run_finished(run, BASE.steps)


@pytest.mark.usefixtures("python_sigint")
def test_a_grid_worker_notes_ctrl_c_and_its_training_stops_at_once(tmp_path):
    """What cell_pool's workers do (defer_sigint): Ctrl-C before a cell's training
    starts stops it after its first step instead of killing the worker."""
    from assemblerl import training

    try:  # python_sigint puts the handler back
        defer_sigint()
        signal.raise_signal(signal.SIGINT)  # no KeyboardInterrupt
        assert training._SIGINT_SEEN.is_set()
        with pytest.raises(TrainingInterrupted, match=r"at step 1 .*no checkpoint yet"):
            training.train(CELLS[0].config(BASE), out=tmp_path, progress_bar=False)
    finally:
        training._SIGINT_SEEN.clear()


@pytest.mark.usefixtures("ignored_sigint")
def test_a_grid_worker_of_a_grid_started_with_ctrl_c_ignored_keeps_ignoring_it():
    from assemblerl import training

    defer_sigint()
    assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    signal.raise_signal(signal.SIGINT)
    assert not training._SIGINT_SEEN.is_set()


def test_a_library_that_is_a_file_or_comes_from_the_variable_says_so(tmp_path, monkeypatch):
    from assemblerl.experiments import check_furniture

    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(GridError, match=r"'.*afile' is a file, not a folder \(furniture"):
        check_furniture("proc_table_s0", afile)
    monkeypatch.setenv("ASSEMBLERL_LIBRARY", str(tmp_path / "nowhere"))
    with pytest.raises(GridError, match=r"does not exist \(set by the ASSEMBLERL_LIBRARY var"):
        check_furniture("proc_table_s0", str(tmp_path / "nowhere"))


def test_paper_figures_stand_beside_ours_only_on_the_papers_11_furniture(tmp_path):
    from assemblerl.report import PAPER_TABLE1, PAPER_TABLE2, RunRecord, _reward_table

    def record(furniture, reward):
        n = PAPER_TABLE1[furniture][0] if furniture in PAPER_TABLE1 else 4
        return RunRecord(furniture, reward, 0, n, 1.0, 1.0, 64, 1.0, None, None, tmp_path)

    eleven = [record(f, "cd") for f in PAPER_TABLE1] + [record("lack", "cor")]
    table = _reward_table(eleven, ["cd", "cor"], PAPER_TABLE2)
    cd_row = next(line for line in table.splitlines() if line.startswith("| cd |"))
    assert "| 11.0 ± 0.0 / 11 | 2/11 | 44.0 ± 0.0 / 44 | 15/44 |" in cd_row
    cor_row = next(line for line in table.splitlines() if line.startswith("| cor |"))
    assert "| 1.0 ± 0.0 / 1 | - | 4.0 ± 0.0 / 4 | - |" in cor_row
    assert table.rstrip().endswith("beside ours: cor 4/11, 20/44.")

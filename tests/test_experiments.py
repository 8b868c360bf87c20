"""Experiment grids: local and Ray backends give the same cells, reruns skip, report."""

from __future__ import annotations

import os

import pytest

from assemblerl.experiments import Cell, _one_thread_per_worker, make_grid, parse_tables, run_grid
from assemblerl.report import write_report
from assemblerl.training import TrainConfig, read_metrics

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
    assert "9/11" in report and "34/44" in report  # the paper's numbers beside ours
    assert "proc_stool_s1" in report and "assemblerl-plus" in report
    for name in ("results.csv", "curves.png", "rewards.png"):
        assert (tmp_path / "local" / name).stat().st_size > 0


def test_unknown_backend(tmp_path):
    with pytest.raises(ValueError, match="backend"):
        run_grid(CELLS, tmp_path, BASE, backend="slurm")


def test_workers_get_one_kdtree_thread_unless_set(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    with _one_thread_per_worker():
        assert os.environ["OMP_NUM_THREADS"] == "1"
    assert "OMP_NUM_THREADS" not in os.environ
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    with _one_thread_per_worker():
        assert os.environ["OMP_NUM_THREADS"] == "2"
    assert os.environ["OMP_NUM_THREADS"] == "2"

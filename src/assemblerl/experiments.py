"""The paper's experiment grids (Sect. IV, Tables I-III) as ordinary training runs.

A grid is a list of :class:`Cell` (table, furniture, reward, seed). Every cell is one
:func:`assemblerl.training.train` run directory inside the grid directory, named by
its config, so a rerun of the grid skips the cells that finished and resumes the ones
that were killed (from their checkpoints).

Backends: ``local`` runs cells in a process pool (one worker per core, by default);
``ray`` submits the same function as Ray tasks to an existing cluster (``address``) or to
a local Ray instance. Ray is the distributed engine; no scheduler is written here.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from assemblerl.presets import SHORT_NAMES
from assemblerl.training import (
    FINAL_MODEL,
    SUMMARY_FILE,
    TrainConfig,
    atomic_write_text,
    train,
)

TABLE_REWARDS: dict[int, tuple[str, ...]] = {
    1: ("assemblerl", "assemblerl-plus"),
    2: ("cd", "delta-cd", "cor", "cmp", "assemblerl", "sparse"),
    3: ("bl1", "bl2", "assemblerl"),
}
"""Rewards of each table (Table I has ``assemblerl-plus`` as an extra column)."""

PAPER_FURNITURE = tuple(SHORT_NAMES)
"""The 11 paper furniture (short names) in Table I's order of this package."""

BACKENDS = ("local", "ray")


@dataclass(frozen=True, order=True)
class Cell:
    """One (furniture, reward, seed) training run of a grid."""

    furniture: str
    reward: str
    seed: int

    def config(self, base: TrainConfig) -> TrainConfig:
        return replace(base, furniture=self.furniture, reward=self.reward, seed=self.seed)


@dataclass(frozen=True)
class CellResult:
    cell: Cell
    run_dir: str
    skipped: bool
    """Finished before this grid run started."""
    summary: dict[str, Any]


def parse_tables(table: str) -> list[int]:
    """``"1"``, ``"2"``, ``"3"`` or ``"all"`` -> table numbers."""
    if table == "all":
        return sorted(TABLE_REWARDS)
    try:
        number = int(table)
    except ValueError:
        number = -1
    if number not in TABLE_REWARDS:
        raise ValueError(f"unknown table {table!r}; valid: 1, 2, 3, all")
    return [number]


def make_grid(
    tables: Iterable[int],
    seeds: int | Sequence[int] = 3,
    furniture: Sequence[str] = PAPER_FURNITURE,
    rewards: Sequence[str] | None = None,
) -> list[Cell]:
    """Every (furniture, reward, seed) cell of ``tables``, without duplicates (the
    ``assemblerl`` cells are shared by all three tables)."""
    seed_list = list(range(seeds)) if isinstance(seeds, int) else list(seeds)
    chosen = rewards or [r for t in tables for r in TABLE_REWARDS[t]]
    names = list(dict.fromkeys(chosen))
    return sorted({Cell(f, r, s) for f in furniture for r in names for s in seed_list})


def cell_dir(grid_dir: Path, cell: Cell, base: TrainConfig) -> Path:
    return Path(grid_dir) / cell.config(base).run_name()


def is_finished(run_dir: Path, steps: int) -> bool:
    """The run wrote its final model and its summary counts at least ``steps`` steps
    (or stopped early because it solved the furniture)."""
    summary = Path(run_dir) / SUMMARY_FILE
    if not (Path(run_dir) / FINAL_MODEL).is_file() or not summary.is_file():
        return False
    try:
        data = json.loads(summary.read_text())
    except json.JSONDecodeError:
        return False
    return data.get("timesteps", 0) >= steps or data.get("first_solved_step") is not None


def run_cell(cell: Cell, grid_dir: str, base: dict[str, Any]) -> CellResult:
    """Train one cell unless it already finished (top-level: picklable for workers)."""
    config = cell.config(TrainConfig(**base))
    run_dir = cell_dir(Path(grid_dir), cell, TrainConfig(**base))
    skipped = is_finished(run_dir, config.steps)
    if not skipped:
        train(config, run_dir=run_dir, progress_bar=False)
    summary = json.loads((run_dir / SUMMARY_FILE).read_text())
    return CellResult(cell, str(run_dir), skipped, summary)


def run_grid(
    cells: Sequence[Cell],
    grid_dir: str | os.PathLike[str],
    base: TrainConfig,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
) -> list[CellResult]:
    """Run ``cells`` (each a training run of ``base`` with the cell's furniture, reward
    and seed) on ``backend``; returns their results in the order of ``cells``."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid: {list(BACKENDS)}")
    grid_dir = Path(grid_dir)
    grid_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(
        grid_dir / "grid.json",
        json.dumps({"base": asdict(base), "cells": [asdict(c) for c in cells]}, indent=2),
    )
    base_dict = asdict(base)
    if backend == "ray":
        return _run_ray(cells, str(grid_dir), base_dict, address, workers)
    n = workers or os.cpu_count() or 1
    if n == 1:
        return [run_cell(c, str(grid_dir), base_dict) for c in cells]
    # spawn: torch and forked worker processes do not mix
    with (
        _one_thread_per_worker(),
        ProcessPoolExecutor(max_workers=n, mp_context=get_context("spawn")) as pool,
    ):
        futures = [pool.submit(run_cell, c, str(grid_dir), base_dict) for c in cells]
        return [f.result() for f in futures]


@contextmanager
def _one_thread_per_worker() -> Iterator[None]:
    """Spawned workers inherit ``OMP_NUM_THREADS=1`` unless the user set it: the KD-tree
    queries (pykdtree, OpenMP) of n workers on n cores would otherwise run n x cores
    spinning threads. Results do not depend on it; Ray does the same for its tasks."""
    if "OMP_NUM_THREADS" in os.environ:
        yield
        return
    os.environ["OMP_NUM_THREADS"] = "1"
    try:
        yield
    finally:
        del os.environ["OMP_NUM_THREADS"]


def _run_ray(
    cells: Sequence[Cell],
    grid_dir: str,
    base: dict[str, Any],
    address: str | None,
    workers: int | None,
) -> list[CellResult]:
    import ray

    started = not ray.is_initialized()
    if started:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(
                num_cpus=workers or os.cpu_count(), include_dashboard=False, log_to_driver=False
            )
    try:
        task = ray.remote(num_cpus=1)(run_cell)
        return ray.get([task.remote(c, grid_dir, base) for c in cells])
    finally:
        if started:
            ray.shutdown()

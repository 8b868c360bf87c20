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
import numbers
import os
import socket
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from assemblerl.env.assembly_env import LIBRARY_ENV, check_names, resolve_library
from assemblerl.errors import (
    ArgumentError,
    AssemblerlError,
    NoUpdateWarning,
    UnknownFurnitureError,
)
from assemblerl.files import folder_problem
from assemblerl.furniture.library import furniture_path
from assemblerl.furniture.procedural import default_library_names, is_procedural_name
from assemblerl.presets import SHORT_NAMES, resolve_name
from assemblerl.reward.base import reward_class
from assemblerl.training import (
    CONFIG_FILE,
    SUMMARY_FILE,
    RunDirectoryError,
    TrainConfig,
    TrainingInterrupted,
    atomic_write_text,
    config_difference,
    defer_sigint,
    one_thread_per_worker,
    read_json,
    run_finished,
    train,
    warn_if_no_update,
    with_library,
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
GRID_FILE = "grid.json"


class GridInterrupted(AssemblerlError):
    """A grid stopped by Ctrl-C: ``done`` of ``total`` cells finished. The same command
    continues it (finished cells are skipped, interrupted ones resume from their
    checkpoints)."""

    def __init__(self, grid_dir: Path, done: int, total: int) -> None:
        self.grid_dir, self.done, self.total = grid_dir, done, total
        super().__init__(
            f"interrupted: {done} of {total} cells of {grid_dir} finished; the same command "
            "continues the grid (finished cells are skipped, the others resume from their "
            "checkpoints)"
        )


class GridCellFailed(AssemblerlError):
    """A cell whose training raised an error (a full disk, a reward of one's own that
    fails): the grid stopped there. Cells running beside it were let finish, cells not
    started were dropped; once the cause is fixed, the same command continues the grid.

    :param grid_dir: the grid's folder.
    :param cell: the cell that failed (the first in the grid's order if several did).
    :param error: what it raised (also the ``__cause__``).
    :param done: cells of the grid finished, of ``total``.
    """

    def __init__(
        self, grid_dir: Path, cell: Cell, error: BaseException, done: int, total: int
    ) -> None:
        self.grid_dir, self.cell, self.error = grid_dir, cell, error
        self.done, self.total = done, total
        super().__init__(
            f"cell {cell.furniture} / {cell.reward} / seed {cell.seed} failed: "
            f"{type(error).__name__}: {error}; {done} of {total} cells of {grid_dir} "
            "finished, and no cell was started after the failure; once its cause is fixed, "
            "the same command continues the grid (finished cells are skipped, the others "
            "resume from their checkpoints)"
        )


class GridError(AssemblerlError, ValueError):
    """An experiment grid that cannot be built or run: names the input at fault. Raised
    before anything is written."""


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
    except (TypeError, ValueError):
        number = -1
    if number not in TABLE_REWARDS:
        raise GridError(f"unknown table {table!r}; valid: 1, 2, 3, all")
    return [number]


def _is_int(value: object) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _seed_list(seeds: int | Sequence[int]) -> list[int]:
    if _is_int(seeds):
        if seeds < 1:
            raise GridError(f"seeds must be >= 1 (the seeds 0..seeds-1 of every cell), got {seeds}")
        return list(range(int(seeds)))
    if isinstance(seeds, (str, bytes)) or not isinstance(seeds, Iterable):
        raise GridError(f"seeds must be a count >= 1 or a list of seeds, got {seeds!r}")
    seed_list = list(seeds)
    if not seed_list:
        raise GridError("seeds: the list of seeds is empty")
    for seed in seed_list:
        if not _is_int(seed) or seed < 0:
            raise GridError(f"seeds: every seed must be a whole number >= 0, got {seed!r}")
    return [int(s) for s in seed_list]


def _names(values: object, what: str) -> list[str]:
    if isinstance(values, (str, bytes)) or not isinstance(values, Iterable):
        raise GridError(f"{what} must be a list of names, got {values!r}")
    names = list(values)
    if not names:
        raise GridError(f"{what}: the list is empty; give at least one name")
    for name in names:
        if not isinstance(name, str) or not name.strip():
            raise GridError(f"{what}: every name must be a non-empty string, got {name!r}")
    return names


def make_grid(
    tables: Iterable[int],
    seeds: int | Sequence[int] = 3,
    furniture: Sequence[str] = PAPER_FURNITURE,
    rewards: Sequence[str] | None = None,
) -> list[Cell]:
    """Every (furniture, reward, seed) cell of ``tables``, without duplicates (the
    ``assemblerl`` cells are shared by all three tables). ``rewards`` replaces the
    tables' rewards. :class:`GridError` names an unknown table or reward, a seed count
    below 1 or an empty list (the furniture names are checked by :func:`run_grid`, which
    knows the library)."""
    table_list = list(tables)
    for table in table_list:
        if not _is_int(table) or table not in TABLE_REWARDS:
            raise GridError(f"unknown table {table!r}; valid: {sorted(TABLE_REWARDS)}")
    seed_list = _seed_list(seeds)
    furniture_list = _names(furniture, "furniture")
    if rewards is None:
        if not table_list:
            raise GridError(f"no tables: give at least one of {sorted(TABLE_REWARDS)}")
        chosen = [r for t in table_list for r in TABLE_REWARDS[t]]
    else:
        chosen = _names(rewards, "rewards")
    for reward in chosen:
        try:
            reward_class(reward)
        except ArgumentError as exc:
            raise GridError(str(exc)) from exc
    names = list(dict.fromkeys(chosen))
    return sorted({Cell(f, r, s) for f in furniture_list for r in names for s in seed_list})


def cell_dir(grid_dir: Path, cell: Cell, base: TrainConfig) -> Path:
    return Path(grid_dir) / cell.config(base).run_name()


def _cell_result(cell: Cell, run_dir: Path, skipped: bool) -> CellResult:
    return CellResult(cell, str(run_dir), skipped, json.loads((run_dir / SUMMARY_FILE).read_text()))


def _finished_cell(cell: Cell, grid_dir: Path, base: TrainConfig) -> CellResult | None:
    """The result of a cell that already finished, read in this process (a worker
    process per cell costs an interpreter start and the imports), else None."""
    run_dir = cell_dir(grid_dir, cell, base)
    if not run_finished(run_dir, cell.config(base).steps):
        return None
    return _cell_result(cell, run_dir, skipped=True)


def run_cell(cell: Cell, grid_dir: str, base: dict[str, Any]) -> CellResult:
    """Train one cell unless it already finished (top-level: picklable for workers)."""
    config = TrainConfig(**base)
    finished = _finished_cell(cell, Path(grid_dir), config)
    if finished is not None:
        return finished
    run_dir = cell_dir(Path(grid_dir), cell, config)
    with warnings.catch_warnings():  # run_grid warned once for the grid
        warnings.simplefilter("ignore", NoUpdateWarning)
        train(cell.config(config), run_dir=run_dir, progress_bar=False)
    return _cell_result(cell, run_dir, skipped=False)


def check_run_options(
    backend: str = "local", workers: int | None = None, address: str | None = None
) -> None:
    """:class:`GridError` for an unknown backend, ``workers`` below 1 (None: one per
    core) or an ``address`` without the Ray backend."""
    if backend not in BACKENDS:
        raise GridError(f"unknown backend {backend!r}; valid: {list(BACKENDS)}")
    if workers is not None and (not _is_int(workers) or workers < 1):
        raise GridError(
            f"workers must be a whole number >= 1 (leave it out for one per core), got {workers!r}"
        )
    if address is not None and backend != "ray":
        raise GridError(f"address {address!r} needs the ray backend, not {backend!r}")


def check_furniture(name: str, library: str | os.PathLike[str] | None) -> None:
    """The names the env resolves (short paper names, library, procedural names), without
    loading anything."""
    if not isinstance(name, str) or not name.strip():
        raise GridError(f"furniture names must be non-empty strings, got {name!r}")
    if library is not None and not Path(library).is_dir():
        what = "is a file, not a folder" if Path(library).exists() else "does not exist"
        if os.environ.get(LIBRARY_ENV) == str(library):
            what += f" (set by the {LIBRARY_ENV} variable)"
        raise GridError(f"library folder {str(library)!r} {what} (furniture {name!r})")
    xml = resolve_name(name, library)
    try:
        if furniture_path(xml, library) is None and not is_procedural_name(xml):
            raise UnknownFurnitureError(xml, default_library_names())
    except UnknownFurnitureError as exc:
        if library is None and xml in SHORT_NAMES.values():
            raise GridError(
                f"furniture {name!r} is one of the paper's ({xml}): give the folder of its "
                f"XMLs (--library, or the {LIBRARY_ENV} variable)"
            ) from exc
        raise


def check_cells(cells: Sequence[Cell], grid_dir: str | os.PathLike[str], base: TrainConfig) -> None:
    """:class:`GridError` (or :class:`UnknownFurnitureError`) for a grid that cannot run:
    no cells, an unknown furniture (or one that needs a library), reward (or a setting in
    ``reward_kwargs`` it does not take or a bad value), registration, encoder or scatter,
    two cells sharing a run directory, or a grid directory (or run
    directory) that is in the way."""
    if not cells:
        raise GridError("the grid has no cells")
    grid_dir = Path(grid_dir)
    checked: set[tuple[Any, ...]] = set()
    owners: dict[Path, Cell] = {}
    for cell in cells:
        if not isinstance(cell, Cell):
            raise GridError(f"not a grid cell: {cell!r}")
        config = cell.config(base)
        args = config.env_arguments()
        try:
            check_names(
                args["reward"],
                args["registration"],
                args["encoder"],
                args["scatter"],
                args.get("reward_kwargs"),
            )
        except ArgumentError as exc:
            raise GridError(str(exc)) from exc
        library = resolve_library(args["library"])
        key = (args["furniture"], None if library is None else str(library))
        if key not in checked:
            check_furniture(args["furniture"], library)
            checked.add(key)
        run_dir = grid_dir / config.run_name()
        if run_dir in owners:
            raise GridError(f"cells {owners[run_dir]} and {cell} share the run directory {run_dir}")
        owners[run_dir] = cell
    problem = folder_problem(grid_dir, (GRID_FILE,))
    if problem:
        raise GridError(f"{problem} (the grid directory)")
    for run_dir, cell in owners.items():
        if run_dir.exists() and not run_dir.is_dir():
            raise GridError(f"{run_dir}: a cell's run directory exists and is not a folder")
        saved_file = run_dir / CONFIG_FILE
        if saved_file.is_file():
            # a finished cell trained with other settings would otherwise be skipped as
            # done, and the grid's record would describe settings it was not run with
            try:
                saved = TrainConfig.load(saved_file)
            except RunDirectoryError as exc:
                raise GridError(str(exc)) from exc
            differ = config_difference(saved, cell.config(base))
            if differ:
                raise GridError(
                    f"{run_dir}: cell {cell} was trained with other settings (differs in "
                    f"{differ}); give the grid another folder"
                )
    if grid_dir.is_dir() and not (grid_dir / GRID_FILE).exists() and any(grid_dir.iterdir()):
        # every grid writes its grid.json before its first cell: a folder with files and
        # none is not a grid to resume, and the runs would be scattered among its files
        raise GridError(
            f"{grid_dir}: not empty and holds no {GRID_FILE}, so it is not a grid directory "
            "of `assemblerl benchmark`; give a new or empty folder (--out)"
        )


def grid_record(path: Path, base: TrainConfig, cells: Sequence[Cell]) -> dict[str, Any]:
    """What ``grid.json`` holds after running ``cells`` with ``base``: this invocation's
    ``base`` and ``cells``, and under ``earlier`` those of every earlier invocation in
    the same folder that ran something else (a Table III grid run into a Table I one),
    so the file describes every cell there. :class:`GridError` for an unreadable file."""
    record = {"base": asdict(base), "cells": [asdict(c) for c in cells]}
    record = json.loads(json.dumps(record))  # as read back: lists, not tuples
    if not path.exists():
        return {**record, "earlier": []}
    try:
        old = read_json(path, "the grid's record")
        earlier = list(old.get("earlier", []))
        previous = {"base": old["base"], "cells": old["cells"]}
    except (RunDirectoryError, AttributeError, KeyError, TypeError) as exc:
        raise GridError(f"{path}: not a grid record ({exc}); move it away to start anew") from exc
    if previous != record and previous not in earlier:
        earlier.append(previous)
    return {**record, "earlier": [e for e in earlier if e != record]}


def run_grid(
    cells: Sequence[Cell],
    grid_dir: str | os.PathLike[str],
    base: TrainConfig,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
) -> list[CellResult]:
    """Run ``cells`` (each a training run of ``base`` with the cell's furniture, reward
    and seed) on ``backend`` with ``workers`` parallel runs (None: one per core); returns
    their results in the order of ``cells``. The inputs are checked
    (:func:`check_run_options`, :func:`check_cells`) before anything is written."""
    check_run_options(backend, workers, address)
    cells = list(cells)
    grid_dir = Path(grid_dir)
    base = with_library(base)  # grid.json and every cell name the folder of the variable
    check_cells(cells, grid_dir, base)
    warn_if_no_update(base, "every cell makes", stacklevel=2)  # once, not once per cell
    record = grid_record(grid_dir / GRID_FILE, base, cells)
    base_dict = asdict(base)
    finished = {i: _finished_cell(c, grid_dir, base) for i, c in enumerate(cells)}
    if backend == "ray":
        # connected before anything is written: a cluster that cannot be reached leaves
        # the grid directory as it was
        with _ray_session(address, workers) as ray:
            _write_record(grid_dir, record)
            task = ray_task(ray, run_cell)
            refs: dict[Future, Any] = {}

            def submit_ray(i: int) -> Future:
                ref = task.remote(cells[i], str(grid_dir), base_dict)
                future = _unwrapped(ray, ref.future())
                refs[future] = ref
                return future

            def cancel(running: set[Future]) -> None:
                # Ray's workers are not in the terminal's process group, so they do not
                # get the Ctrl-C; Ray's cancel calls the task's SIGINT handler (checked
                # with ray 2.61), so the run stops after its step, as a local one does
                for future in running:
                    ray.cancel(refs[future])

            n = (
                workers
                if workers is not None
                else max(1, int(ray.cluster_resources().get("CPU", 1)))
            )
            return _run_cells(cells, grid_dir, finished, n, submit_ray, cancel)
    _write_record(grid_dir, record)
    n = workers if workers is not None else (os.cpu_count() or 1)
    if n == 1:
        results: list[CellResult] = []
        for c in cells:
            try:
                results.append(run_cell(c, str(grid_dir), base_dict))
            except TrainingInterrupted:
                raise GridInterrupted(grid_dir, len(results), len(cells)) from None
            except Exception as exc:
                raise GridCellFailed(grid_dir, c, exc, len(results), len(cells)) from exc
        return results
    if all(result is not None for result in finished.values()):
        return list(finished.values())  # type: ignore[arg-type]  # a rerun: no pool to start
    with one_thread_per_worker(), cell_pool(n) as pool:

        def submit_local(i: int) -> Future:
            return pool.submit(run_cell, cells[i], str(grid_dir), base_dict)

        # the workers got the Ctrl-C too (deferred, cell_pool): their runs stop after
        # the current step
        return _run_cells(cells, grid_dir, finished, n, submit_local, lambda running: None)


def _run_cells(
    cells: Sequence[Cell],
    grid_dir: Path,
    finished: dict[int, CellResult | None],
    n: int,
    submit: Callable[[int], Future],
    interrupt: Callable[[set[Future]], None],
) -> list[CellResult]:
    """Run the unfinished ``cells``, at most ``n`` at a time (``submit(i)`` starts cell
    ``i``). A failure starts no further cell and lets the running ones finish (their
    work is kept), then :class:`GridCellFailed` names the first failed cell in the
    grid's order; a Ctrl-C calls ``interrupt`` with the running cells, waits for them
    and raises :class:`GridInterrupted`. ``finished``: the results of the cells that
    finished before (read in this process, not run), None for the others."""
    todo = [i for i, result in finished.items() if result is None]
    if not todo:
        return [finished[i] for i in range(len(cells))]  # type: ignore[misc]
    futures: list[Future | None] = [None] * len(cells)
    queue = iter(todo)

    def start(i: int) -> Future:
        futures[i] = submit(i)
        return futures[i]

    running: set[Future] = set()
    failed = False
    try:
        # at most n cells handed over at a time (a pool would queue one more than it has
        # workers, past the reach of cancel; Ray would start every cell it has CPUs for):
        # a Ctrl-C or a failure lets the running cells end and starts no other
        running = {start(i) for i in _take(queue, n)}
        while running:
            done, running = wait(running, return_when=FIRST_COMPLETED)
            first = _first_failure(futures)
            if first is not None:
                if isinstance(first[1], TrainingInterrupted):
                    raise first[1]
                failed = True
                break
            running |= {start(i) for i in _take(queue, len(done))}
    except (KeyboardInterrupt, TrainingInterrupted):
        interrupt(running)
        wait(running)
        raise GridInterrupted(grid_dir, _finished(futures, finished), len(cells)) from None
    wait(running)  # a failure: the running cells finish (their work is kept)
    if not failed:
        return [f.result() if f is not None else finished[i] for i, f in enumerate(futures)]
    # the first failure in cell order, among the cells that ran beside it too
    i, exc = _first_failure(futures)  # type: ignore[misc]
    raise GridCellFailed(grid_dir, cells[i], exc, _finished(futures, finished), len(cells)) from exc


def _unwrapped(ray: Any, future: Future) -> Future:
    """``future`` of a Ray task with the task's own error in place of Ray's wrapper
    (``RayTaskError``, whose text is the worker's whole traceback), as the local
    backend's futures have it."""
    out: Future = Future()

    def copy(f: Future) -> None:
        if f.cancelled():
            out.cancel()
            return
        exc = f.exception()
        if exc is None:
            out.set_result(f.result())
        elif isinstance(exc, ray.exceptions.RayTaskError) and exc.cause is not None:
            out.set_exception(exc.cause)
        else:
            out.set_exception(exc)

    future.add_done_callback(copy)
    return out


def _take(queue: Iterator[int], k: int) -> list[int]:
    """The next ``k`` items of ``queue`` (fewer at its end)."""
    return [i for _, i in zip(range(k), queue, strict=False)]


def _ended(f: Future | None) -> bool:
    """Whether the cell's future ran to its end (with a result or an error)."""
    return f is not None and f.done() and not f.cancelled()


def _first_failure(futures: Sequence[Future | None]) -> tuple[int, BaseException] | None:
    """The index and error of the first of ``futures`` (in cell order) that raised one."""
    for i, f in enumerate(futures):
        if _ended(f) and f.exception() is not None:
            return i, f.exception()
    return None


def _finished(futures: Sequence[Future | None], skipped: dict[int, Any]) -> int:
    """Cells finished: ``skipped`` (finished before, not None) or done without an error."""
    return sum(
        skipped[i] is not None or (_ended(f) and f.exception() is None)
        for i, f in enumerate(futures)
    )


def cell_pool(workers: int) -> ProcessPoolExecutor:
    """The local backend's pool: ``workers`` spawned processes, a fresh one per task.

    Spawned, since torch and forked worker processes do not mix. One process per cell
    (``max_tasks_per_child=1``): a worker that ran cell after cell kept what the C heap
    would not give back (6.2 GB each after 27 cells of 8192 steps, session 22), and a
    fresh process starts every cell from the same state whatever ran before it; the
    price is one interpreter start and import per cell."""
    return ProcessPoolExecutor(
        max_workers=workers,
        mp_context=get_context("spawn"),
        max_tasks_per_child=1,
        initializer=defer_sigint,  # Ctrl-C: the main process decides (run_grid)
    )


def ray_task(ray: Any, fn: Callable[..., Any]) -> Any:
    """``fn`` as the Ray backend's task: one CPU, and a fresh worker process per call
    (``max_calls=1``), for the reasons of :func:`cell_pool`. Its workers get this
    process's ``ATEN_CPU_CAPABILITY`` (which the ``assemblerl`` command pins, see
    :func:`~assemblerl.provenance.pin_vector_path`): a cluster's other machines, and a
    Ray instance started before it was set, would run PyTorch's own pick."""
    path = os.environ.get("ATEN_CPU_CAPABILITY")
    options = {} if path is None else {"runtime_env": {"env_vars": {"ATEN_CPU_CAPABILITY": path}}}
    return ray.remote(num_cpus=1, max_calls=1, **options)(fn)


def _write_record(grid_dir: Path, record: dict[str, Any]) -> None:
    grid_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(grid_dir / GRID_FILE, json.dumps(record, indent=2))


def ray_address_problem(address: str, timeout: float = 5.0) -> str | None:
    """Why ``address`` (``host:port`` or ``ray://host:port``) is not a Ray cluster to
    connect to: no TCP connection within ``timeout`` s. Ray itself retries such an
    address for minutes, or reports a missing authentication token, before it fails.
    None for a reachable address and for the forms Ray resolves itself (``auto``)."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        return None  # "auto", "local" or a form only Ray knows: Ray's own message
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            return None
    except OSError as exc:
        return f"cannot reach the Ray cluster at {address!r}: {exc}"


@contextmanager
def _ray_session(address: str | None, workers: int | None) -> Iterator[Any]:
    """The ``ray`` module, connected to the cluster at ``address`` (None: a local Ray
    instance with ``workers`` CPUs) unless Ray is already initialised, and shut down
    after if it was connected here. :class:`GridError` naming an address that cannot be
    reached."""
    import ray

    started = not ray.is_initialized()
    if started:
        if address:
            problem = ray_address_problem(address)
            if problem:
                raise GridError(problem)
            try:
                ray.init(address=address, log_to_driver=False)
            except ConnectionError as exc:
                raise GridError(f"Ray cluster at {address!r}: {exc}") from exc
        else:
            ray.init(
                num_cpus=workers or os.cpu_count(), include_dashboard=False, log_to_driver=False
            )
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()

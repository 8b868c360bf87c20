"""Markdown + CSV report of an experiment grid, next to the paper's numbers."""

from __future__ import annotations

import csv
import io
import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from assemblerl.complexity import n_sequences
from assemblerl.errors import AssemblerlError
from assemblerl.experiments import TABLE_REWARDS
from assemblerl.files import atomic_paths, folder_problem, folders_to_make, remove_folders
from assemblerl.presets import SHORT_NAMES
from assemblerl.provenance import cpu_label, short_commit
from assemblerl.training import (
    CONFIG_FILE,
    ENVIRONMENT_FILE,
    FINAL_MODEL,
    SUMMARY_FILE,
    RunDirectoryError,
    TrainConfig,
    atomic_write_text,
    read_json,
    read_metrics,
)

# Paper, Table I: (parts, correct sequences, all sequences, SR_con as (k, N-1))
PAPER_TABLE1: dict[str, tuple[int, str, str, tuple[int, int]]] = {
    "agne": (3, "2", "518", (2, 2)),
    "bernhard": (3, "2", "5184", (2, 2)),
    "swivel": (3, "1", "5184", (2, 2)),
    "bertil": (5, "12", "0.9e9", (4, 4)),
    "ivar_chair": (5, "136", "0.9e9", (4, 4)),
    "mikael": (4, "8", "1.7e6", (2, 3)),
    "klubbo": (5, "8", "0.9e9", (4, 4)),
    "lack": (5, "9216", "0.9e9", (4, 4)),
    "tvunit": (5, "104", "0.9e9", (4, 4)),
    "ivar_shelf": (6, "14400", "0.8e12", (5, 5)),
    "liden": (11, "2e7", "4.8e28", (1, 10)),
}
# Paper, Tables II and III: reward -> (SR_a of 11, SR_con of 44)
PAPER_TABLE2 = {
    "cd": (2, 15),
    "delta-cd": (3, 15),
    "cor": (4, 20),
    "cmp": (1, 9),
    "assemblerl": (9, 34),
    "sparse": (0, 0),
}
PAPER_TABLE3 = {"bl1": (10, 35), "bl2": (2, 8), "assemblerl": (9, 34)}
_XML_TO_SHORT = {xml: short for short, xml in SHORT_NAMES.items()}
REPORT_FILES = ("results.csv", "curves.png", "rewards.png", "report.md")
"""What :func:`write_report` writes (all of them or, on an error, none)."""


class ReportError(AssemblerlError, ValueError):
    """A grid directory or report folder that cannot be used (names it). A bad file in
    one of the grid's runs is a :class:`~assemblerl.training.RunDirectoryError`."""


@dataclass(frozen=True)
class RunRecord:
    furniture: str
    reward: str
    seed: int
    n_parts: int
    sr_con: float
    sr_a: float
    timesteps: int
    wall_time: float
    first_solved_step: int | None
    first_solved_seconds: float | None
    run_dir: Path
    finished: bool = True
    """The run wrote its ``final_model.zip`` (training writes it last); an unfinished
    run (still training, or stopped) counts at its last evaluation."""
    algorithm: str = "maskable_ppo"
    """``maskable_ppo`` or ``ppo`` (:attr:`~assemblerl.training.TrainConfig.algorithm`):
    a grid folder can hold both (their run names differ), and the report keeps them
    apart."""

    @property
    def connections(self) -> float:
        """Correct connections of the final deterministic evaluation."""
        return self.sr_con * (self.n_parts - 1)


def _read_object(path: Path, what: str) -> dict[str, Any]:
    if not path.exists():
        raise RunDirectoryError(f"{path}: no such file (the run's {what})")
    data = read_json(path, f"the run's {what}")
    if not isinstance(data, dict):
        raise RunDirectoryError(
            f"{path}: the run's {what} is not a JSON object (got {type(data).__name__})"
        )
    return data


_DEFAULT_MASKED = TrainConfig.__dataclass_fields__["masked"].default
_ALGORITHMS = ("maskable_ppo", "ppo")


def algorithm_of_run_name(name: str) -> str:
    """The algorithm in a run name (``{furniture}__{reward}__{algorithm}__s{seed}``,
    :meth:`~assemblerl.training.TrainConfig.run_name`), for results.csv files written
    before they had the column; ``"unknown"`` for another name."""
    parts = name.split("__")
    return parts[-2] if len(parts) >= 4 and parts[-2] in _ALGORITHMS else "unknown"


_KINDS = {
    "name": "a non-empty string",
    "int": "a whole number",
    "count": "a whole number >= 0",
    "parts": "a whole number >= 2",
    "seconds": "a finite number >= 0",
    "rate": "a number in [0, 1]",
    "flag": "yes or no",
}


def _valid(value: Any, kind: str) -> bool:
    if kind == "flag":
        return isinstance(value, bool)
    if kind == "name":
        return isinstance(value, str) and bool(value.strip())
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    if kind in ("int", "count", "parts"):
        whole = isinstance(value, int) or (math.isfinite(value) and float(value).is_integer())
        return whole and value >= {"int": -math.inf, "count": 0, "parts": 2}[kind]
    if kind == "seconds":
        return math.isfinite(value) and value >= 0
    return 0.0 <= value <= 1.0  # rate


def _value(
    data: dict[str, Any], key: str, kind: str, path: Path, optional: bool = False, within: str = ""
) -> Any:
    """``data[key]`` if it is of ``kind`` (None for a missing or null optional one);
    ``within``: the key of ``data`` in the file, for the message."""
    shown_key = f"{within}.{key}" if within else key
    if key not in data or (optional and data[key] is None):
        if optional:
            return None
        raise RunDirectoryError(f"{path}: no {shown_key!r} (needs {_KINDS[kind]})")
    value = data[key]
    if not _valid(value, kind):
        shown = repr(value)
        shown = shown if len(shown) <= 60 else shown[:57] + "..."
        raise RunDirectoryError(f"{path}: {shown_key!r} must be {_KINDS[kind]}, got {shown}")
    return value


def run_record(run: Path) -> RunRecord:
    """The record of one run directory; :class:`RunDirectoryError` names a missing,
    unreadable or malformed ``config.json`` or ``summary.json`` and the key at fault."""
    config_path, summary_path = run / CONFIG_FILE, run / SUMMARY_FILE
    config = _read_object(config_path, "config")
    summary = _read_object(summary_path, "summary")
    furniture = _value(config, "furniture", "name", config_path)
    last = summary.get("last_evaluation")
    if last is None:
        last = {}
    elif not isinstance(last, dict):
        raise RunDirectoryError(
            f"{summary_path}: 'last_evaluation' must be a JSON object or null, "
            f"got {type(last).__name__}"
        )
    sr_con, sr_a = (
        _value(last, key, "rate", summary_path, optional=True, within="last_evaluation")
        for key in ("sr_con", "sr_a")
    )
    masked = config.get("masked", _DEFAULT_MASKED)
    if not isinstance(masked, bool):
        raise RunDirectoryError(f"{config_path}: 'masked' must be true or false, got {masked!r}")
    first_step = _value(summary, "first_solved_step", "count", summary_path, optional=True)
    first_seconds = _value(summary, "first_solved_seconds", "seconds", summary_path, optional=True)
    if furniture.endswith(".xml"):  # a path to a file: named by its stem, as its run
        furniture = Path(furniture).stem
    return RunRecord(
        furniture=_XML_TO_SHORT.get(furniture, furniture),
        reward=_value(config, "reward", "name", config_path),
        seed=int(_value(config, "seed", "int", config_path)),
        n_parts=int(_value(summary, "n_parts", "parts", summary_path)),
        sr_con=float(sr_con or 0.0),
        sr_a=float(sr_a or 0.0),
        timesteps=int(_value(summary, "timesteps", "count", summary_path)),
        wall_time=float(_value(summary, "wall_time", "seconds", summary_path)),
        first_solved_step=None if first_step is None else int(first_step),
        first_solved_seconds=None if first_seconds is None else float(first_seconds),
        run_dir=run,
        finished=(run / FINAL_MODEL).is_file(),
        algorithm="maskable_ppo" if masked else "ppo",
    )


def collect(grid_dir: str | Path) -> list[RunRecord]:
    """Every finished-or-not run directory under ``grid_dir`` that has a summary.

    :raises RunDirectoryError: naming a run's missing or corrupt ``config.json`` or
        ``summary.json``, or the key in it that is missing or of the wrong type."""
    return [run_record(path.parent) for path in sorted(Path(grid_dir).glob(f"*/{SUMMARY_FILE}"))]


def _by(records, *keys):
    groups = defaultdict(list)
    for r in records:
        groups[tuple(getattr(r, k) for k in keys)].append(r)
    return groups


def _mean_std(values) -> str:
    """``mean ± std``; ``-`` for no values (no seed to count)."""
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return "-"
    return f"{values.mean():.1f} ± {values.std():.1f}"


def _several_algorithms(records: list[RunRecord]) -> bool:
    return len({r.algorithm for r in records}) > 1


def _label(name: str, algorithm: str, several: bool) -> str:
    """A reward's (or furniture's) name, with its algorithm when the runs have several."""
    return f"{name} ({algorithm})" if several else name


def reward_rows(records: list[RunRecord], rewards) -> list[dict]:
    """Per reward (and algorithm, when the runs have several): SR_a (assembled
    furniture) and SR_con (correct connections) per seed, summed over furniture, then
    mean ± std over seeds.

    Only seeds with a run of every furniture of the row count: a seed missing one (not
    run yet, or not evaluated) would sum fewer furniture against the same totals. The
    row's ``missing`` names the furniture each left-out seed lacks."""
    several = _several_algorithms(records)
    rows = []
    for reward in rewards:
        mine = [r for r in records if r.reward == reward]
        for (algorithm,), runs in sorted(_by(mine, "algorithm").items()):
            furniture = sorted({r.furniture for r in runs})
            complete, missing = [], {}
            for (seed,), seed_runs in sorted(_by(runs, "seed").items()):
                lacking = sorted(set(furniture) - {r.furniture for r in seed_runs})
                if lacking:
                    missing[seed] = lacking
                else:
                    complete.append(seed_runs)
            parts = {r.furniture: r.n_parts for r in runs}
            rows.append(
                {
                    "reward": reward,
                    "algorithm": algorithm,
                    "label": _label(reward, algorithm, several),
                    "seeds": len(complete),
                    "furniture": len(furniture),
                    "furniture_names": furniture,
                    "connections": sum(parts[f] - 1 for f in furniture),
                    "sr_a": [sum(r.sr_a for r in seed_runs) for seed_runs in complete],
                    "sr_con": [sum(r.connections for r in seed_runs) for seed_runs in complete],
                    "missing": missing,
                }
            )
    return rows


def _reward_table(records, rewards, paper) -> str:
    """One row per reward (and algorithm); the paper's SR_a / SR_con beside ours only
    where the reward ran on the paper's 11 furniture (sums over other furniture are not
    comparable), else they follow the table as a reference. Seeds left out for a
    missing run are named below the table."""
    out = io.StringIO()
    out.write("| reward | SR_a (ours) | SR_a (paper) | SR_con (ours) | SR_con (paper) | seeds |\n")
    out.write("|---|---|---|---|---|---|\n")
    apart, left_out = [], []
    for row in reward_rows(records, rewards):
        p = paper.get(row["reward"])
        paper_a = paper_c = "-"
        if p and set(row["furniture_names"]) == set(PAPER_TABLE1):
            paper_a, paper_c = f"{p[0]}/11", f"{p[1]}/44"
        elif p:
            apart.append(f"{row['reward']} {p[0]}/11, {p[1]}/44")
        seeds = str(row["seeds"])
        if row["missing"]:
            seeds += f" of {row['seeds'] + len(row['missing'])}"
            lacks = "; ".join(
                f"seed {seed} has no run of {', '.join(names)}"
                for seed, names in row["missing"].items()
            )
            left_out.append(f"{row['label']}: {lacks}")
        out.write(
            f"| {row['label']} | {_mean_std(row['sr_a'])} / {row['furniture']} | {paper_a} | "
            f"{_mean_std(row['sr_con'])} / {row['connections']} | {paper_c} | {seeds} |\n"
        )
    if left_out:
        out.write(
            "\nSeeds without a run (with a summary) of every furniture of their row are "
            f"left out of it: {'. '.join(left_out)}.\n"
        )
    if apart:
        out.write(
            "\nNot the paper's 11 furniture, so the paper's figures (SR_a, SR_con) are not "
            f"beside ours: {'; '.join(dict.fromkeys(apart))}.\n"
        )
    return out.getvalue()


def _table1(records) -> str:
    """One row per furniture (and algorithm, when the runs have several): SR_con of the
    paper's reward and of ours, mean ± std over seeds, and the step each seed of ours
    first solved it."""
    out = io.StringIO()
    out.write(
        "| furniture | parts | complexity (paper: correct / all) | all sequences (Eq. 3) | "
        "SR_con paper | SR_con assemblerl | SR_con assemblerl-plus | "
        "first solved by assemblerl-plus (steps, per seed) |\n"
    )
    out.write("|---|---|---|---|---|---|---|---|\n")
    several = _several_algorithms(records)
    groups = _by(records, "furniture", "algorithm", "reward")
    for name, algorithm in sorted({(r.furniture, r.algorithm) for r in records}):
        any_run = next(r for r in records if r.furniture == name)
        n = any_run.n_parts
        paper = PAPER_TABLE1.get(name)
        cells = []
        for reward in ("assemblerl", "assemblerl-plus"):
            runs = groups.get((name, algorithm, reward), [])
            cells.append(
                "-" if not runs else f"{_mean_std([r.connections for r in runs])} / {n - 1}"
            )
        solved = sorted(groups.get((name, algorithm, "assemblerl-plus"), []), key=lambda r: r.seed)
        solved_txt = (
            ", ".join(
                f"s{r.seed} " + ("-" if r.first_solved_step is None else str(r.first_solved_step))
                for r in solved
            )
            or "-"
        )
        out.write(
            f"| {_label(name, algorithm, several)} | {n} | "
            f"{paper[1] + ' / ' + paper[2] if paper else '-'} | "
            f"{n_sequences(n):.3g} | {f'{paper[3][0]}/{paper[3][1]}' if paper else '-'} | "
            f"{cells[0]} | {cells[1]} | {solved_txt} |\n"
        )
    return out.getvalue()


# A results.csv column per RunRecord field, each with the kind of value it must hold when
# read back; CSV_FIELDS is this dict's keys, so the two cannot drift apart.
_CSV_KINDS = {
    "furniture": "name",
    "reward": "name",
    "seed": "int",
    "n_parts": "parts",
    "sr_con": "rate",
    "sr_a": "rate",
    "timesteps": "count",
    "wall_time": "seconds",
    "first_solved_step": "count",
    "first_solved_seconds": "seconds",
    "run_dir": "name",
    "finished": "flag",
    "algorithm": "name",
}
CSV_FIELDS = tuple(_CSV_KINDS)
_FLAG_TEXT = {True: "yes", False: "no"}
"""How a ``flag`` column is written (and read back, :data:`_CSV_FLAGS`)."""
_CSV_FLAGS = {text: flag for flag, text in _FLAG_TEXT.items()}
_CSV_ADDED: dict[str, Any] = {
    "finished": lambda values: True,
    "algorithm": lambda values: algorithm_of_run_name(Path(values["run_dir"]).name),
}
"""Columns added after results.csv files were first kept (in ``docs/``), and what a
file without the column means (from the row's other values): those grids had finished,
and their run names name the algorithm."""


def _csv_text(records: list[RunRecord]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_FIELDS)
    writer.writeheader()
    for r in records:
        row = {f: getattr(r, f) for f in CSV_FIELDS}
        writer.writerow(
            {f: _FLAG_TEXT[v] if _CSV_KINDS[f] == "flag" else v for f, v in row.items()}
        )
    return buffer.getvalue()


def write_csv(records: list[RunRecord], path: Path) -> None:
    atomic_write_text(path, _csv_text(records))


_CSV_OPTIONAL = ("first_solved_step", "first_solved_seconds")


def _number(text: str) -> int | float | str:
    try:
        return int(text)
    except ValueError:
        try:
            return float(text)
        except ValueError:
            return text


def read_results_csv(path: str | Path) -> list[RunRecord]:
    """The records of a ``results.csv`` that :func:`write_report` wrote (a grid's, or one
    kept in the docs); :class:`ReportError` names the file, the row and the column at
    fault."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ReportError(f"{path}: cannot read the results ({exc})") from exc
    reader = csv.DictReader(io.StringIO(text))
    columns = reader.fieldnames or []
    missing = [f for f in CSV_FIELDS if f not in columns and f not in _CSV_ADDED]
    if missing:
        raise ReportError(f"{path}: not a results.csv of `assemblerl report` (no {missing})")
    records = []
    for line, row in enumerate(reader, start=2):
        values: dict[str, Any] = {}
        for field_name, kind in _CSV_KINDS.items():
            if field_name not in columns:
                continue  # an added column, filled in below
            raw = (row.get(field_name) or "").strip()
            if raw == "" and field_name in _CSV_OPTIONAL:
                values[field_name] = None
                continue
            if kind == "name":
                value: Any = raw
            elif kind == "flag":
                value = _CSV_FLAGS.get(raw, raw)
            else:
                value = _number(raw)
            if not _valid(value, kind):
                raise ReportError(
                    f"{path}, line {line}: {field_name!r} must be {_KINDS[kind]}, got {raw!r}"
                )
            if kind in ("int", "count", "parts"):
                value = int(value)  # "4.0" is read as 4, as in a record
            elif kind in ("seconds", "rate"):
                value = float(value)
            values[field_name] = value
        for field_name, default in _CSV_ADDED.items():
            if field_name not in columns:
                values[field_name] = default(values)
        values["run_dir"] = Path(values["run_dir"])
        records.append(RunRecord(**values))
    return records


def read_results(source: str | Path) -> list[RunRecord]:
    """The runs of a grid folder (as :func:`collect`) or of a ``results.csv``."""
    source = Path(source)
    if source.is_dir():
        return collect(source)
    if not source.exists():
        raise ReportError(f"{source}: no such grid folder or results.csv")
    return read_results_csv(source)


COMPARED = ("n_parts", "timesteps", "first_solved_step", "sr_con", "sr_a")
"""What two grids' cells are compared on: how each ended (the seconds differ by machine
and load, so they are not)."""


@dataclass(frozen=True)
class Comparison:
    """Cells of two grids matched by run name (furniture, reward, algorithm, seed).
    A cell in both that is unfinished in either has not ended: it is neither the same nor
    different, but in ``unfinished_first`` and/or ``unfinished_second``."""

    same: list[str]
    differ: list[tuple[str, RunRecord, RunRecord]]
    only_first: list[str]
    only_second: list[str]
    unfinished_first: list[str]
    unfinished_second: list[str]

    @property
    def unfinished(self) -> list[str]:
        """The cells in both that are unfinished in either."""
        return sorted(set(self.unfinished_first) | set(self.unfinished_second))


def _by_run(records: list[RunRecord], source: object) -> dict[str, RunRecord]:
    cells: dict[str, RunRecord] = {}
    for r in records:
        name = r.run_dir.name
        if name in cells:
            raise ReportError(f"{source}: two runs named {name!r}")
        cells[name] = r
    return cells


def differing_values(first: RunRecord, second: RunRecord) -> list[str]:
    """The :data:`COMPARED` values in which two runs ended differently (exactly)."""
    return [f for f in COMPARED if getattr(first, f) != getattr(second, f)]


def compare_results(
    first: list[RunRecord], second: list[RunRecord], names: tuple[str, str] = ("first", "second")
) -> Comparison:
    """Match the cells of two grids by run name and compare how the finished ones ended
    (:data:`COMPARED`, exactly: the same run on the same floats gives the same numbers);
    a cell unfinished in either (a grid still running) is set aside as unfinished."""
    a, b = _by_run(first, names[0]), _by_run(second, names[1])
    shared = sorted(a.keys() & b.keys())
    ended = [n for n in shared if a[n].finished and b[n].finished]
    differ = [(n, a[n], b[n]) for n in ended if differing_values(a[n], b[n])]
    differing = {n for n, _, _ in differ}
    return Comparison(
        same=[n for n in ended if n not in differing],
        differ=differ,
        only_first=sorted(a.keys() - b.keys()),
        only_second=sorted(b.keys() - a.keys()),
        unfinished_first=[n for n in shared if not a[n].finished],
        unfinished_second=[n for n in shared if not b[n].finished],
    )


def mean_curve(
    curves: list[list[dict[str, float]]], key: str = "sr_con"
) -> tuple[list[float], list[float]]:
    """The mean of ``key`` over runs at every step any of them was evaluated at.

    Each run counts with its latest evaluation at or before the step, also after its
    last one: a run stopped early (``--stop-when-solved``) keeps the value it stopped
    at, rather than cutting every seed's curve at the shortest run. A run not yet
    evaluated at a step is left out of that step's mean."""
    steps = sorted({row["timesteps"] for curve in curves for row in curve})
    means = []
    for step in steps:
        seen = [[row[key] for row in curve if row["timesteps"] <= step] for curve in curves]
        means.append(float(np.mean([values[-1] for values in seen if values])))
    return steps, means


def _curves_figure(records: list[RunRecord], curves: dict[Path, list[dict[str, float]]]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted({r.furniture for r in records})
    several = _several_algorithms(records)
    cols = min(4, len(names))
    rows = (len(names) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3 * rows), squeeze=False, dpi=90)
    for ax, name in zip(axes.flat, names, strict=False):
        for (reward, algorithm), runs in sorted(
            _by([r for r in records if r.furniture == name], "reward", "algorithm").items()
        ):
            found = [curves[r.run_dir] for r in runs]
            found = [c for c in found if c]
            if not found:
                continue
            steps, values = mean_curve(found)
            label = _label(reward, algorithm, several)
            ax.plot(steps, values, marker="o", markersize=3, label=label)
        ax.set_title(name)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("SR_con (deterministic)")
        ax.set_ylim(-0.05, 1.05)
    for ax in list(axes.flat)[len(names) :]:
        ax.axis("off")
    if axes.flat[0].get_legend_handles_labels()[0]:
        axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def _read_curves(records: list[RunRecord]) -> dict[Path, list[dict[str, float]]]:
    """Every run's ``metrics.csv`` rows (:func:`~assemblerl.training.read_metrics` names a
    corrupt file and checks every column the curves use)."""
    return {r.run_dir: read_metrics(r.run_dir) for r in records}


def plot_curves(
    records: list[RunRecord],
    out: Path,
    curves: dict[Path, list[dict[str, float]]] | None = None,
) -> Path:
    """Per furniture: deterministic SR_con vs steps, one line per reward (mean of seeds).
    ``curves``: the runs' metrics by run directory (default: read with
    :func:`~assemblerl.training.read_metrics`)."""
    curves = _read_curves(records) if curves is None else curves
    return _save(_png(_curves_figure(records, curves)), out)


def _bars_figure(records: list[RunRecord]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # the tables' rewards in their order, then any other (one's own) in the runs'
    tables = [r for t in TABLE_REWARDS.values() for r in t]
    rewards = list(dict.fromkeys([*tables, *(r.reward for r in records)]))
    rows = [row for row in reward_rows(records, rewards) if row["seeds"]]
    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=90)
    x = np.arange(len(rows))
    a = [np.mean(r["sr_a"]) / r["furniture"] for r in rows]
    c = [np.mean(r["sr_con"]) / r["connections"] for r in rows]
    ax.bar(x - 0.2, a, 0.4, label="SR_a")
    ax.bar(x + 0.2, c, 0.4, label="SR_con")
    # anchored at their right end: centred, a long name ran into its neighbour's
    ax.set_xticks(x, [r["label"] for r in rows], rotation=25, ha="right", rotation_mode="anchor")
    ax.set_ylim(0, 1)
    ax.set_ylabel("success rate (mean over seeds)")
    ax.legend()
    fig.tight_layout()
    return fig


def plot_bars(records: list[RunRecord], out: Path) -> Path:
    """SR_a and SR_con (share of the grid's furniture / connections) per reward."""
    return _save(_png(_bars_figure(records)), out)


def _png(fig) -> bytes:
    import matplotlib.pyplot as plt

    try:
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png")
        return buffer.getvalue()
    finally:
        plt.close(fig)


def _save(data: bytes, out: Path) -> Path:
    out = Path(out)
    _write_all(out.parent, {out.name: data})
    return out


def _check_out_dir(out_dir: Path, names: tuple[str, ...] = REPORT_FILES) -> None:
    """:class:`ReportError` unless ``out_dir`` is (or can be made) a folder in which
    ``names`` are files or absent."""
    problem = folder_problem(out_dir, names)
    if problem:
        raise ReportError(f"{problem} (the report folder)")


def _write_all(folder: Path, files: dict[str, bytes]) -> None:
    """Write every file into ``folder``, or (on an error) none: each goes to a temporary
    file in ``folder`` first, and they replace their targets only once all are written.
    Folders made here are removed again on an error."""
    _check_out_dir(folder, tuple(files))
    made = folders_to_make(folder)
    try:
        with atomic_paths(*(folder / name for name in files)) as temps:
            for tmp, data in zip(temps, files.values(), strict=True):
                tmp.write_bytes(data)
    except BaseException as exc:
        remove_folders(made)
        if isinstance(exc, OSError):
            raise ReportError(f"{folder}: cannot write the report: {exc}") from exc
        raise


def _environment_of(run_dir: Path) -> dict[str, Any] | None:
    """The record of a run's first start (``environment.json``), None for a run trained
    before run directories kept one; :class:`RunDirectoryError` names a corrupt file."""
    path = run_dir / ENVIRONMENT_FILE
    if not path.exists():
        return None
    data = read_json(path, "environment record")
    if not (isinstance(data, list) and data and all(isinstance(r, dict) for r in data)):
        raise RunDirectoryError(f"{path}: not a list of environment records")
    return data[0]


def _environments(records: list[RunRecord]) -> str:
    """Where the runs ran, one row per distinct machine and software stack: policies
    trained on other vector paths or package versions need not agree (see
    :mod:`assemblerl.provenance`), so a grid spread over machines says so. The float
    fingerprint (:func:`~assemblerl.provenance.float_fingerprint`) tells apart stacks
    that the other columns do not, e.g. MKL's code paths."""
    groups: dict[tuple, int] = defaultdict(int)
    for r in records:
        env = _environment_of(r.run_dir)
        if env is None:
            groups[("not recorded (trained before runs kept environment.json)",) + ("",) * 5] += 1
            continue
        flags = env.get("cpu_vector_flags") or []
        packages = env.get("packages") or {}
        versions = ", ".join(f"{k} {v}" for k, v in packages.items() if k != "assemblerl" and v)
        key = (
            short_commit(env.get("source_commit")),
            f"{cpu_label(env.get('cpu', '?'), env.get('cpu_id'))} ({' '.join(flags)})",
            str(env.get("torch_cpu_capability", "?")),
            str(env.get("float_fingerprint") or "-"),  # "-": recorded before it was kept
            ", ".join(f"{k}={v}" for k, v in sorted((env.get("variables") or {}).items())) or "-",
            versions,
        )
        groups[key] += 1
    lines = [
        "| runs | source commit | CPU (vector flags) | PyTorch kernels | float fingerprint "
        "| variables | packages |",
        "|---|---|---|---|---|---|---|",
    ]
    for key, count in sorted(groups.items(), key=lambda kv: -kv[1]):
        lines.append(f"| {count} | " + " | ".join(key) + " |")
    return "\n".join(lines) + "\n"


def _unfinished_note(records: list[RunRecord]) -> list[str]:
    """A paragraph naming the unfinished runs, as a list of none or one."""
    names = [r.run_dir.name for r in records if not r.finished]
    if not names:
        return []
    listed = ", ".join(f"`{n}`" for n in names)
    return [
        f"{len(names)} of the runs had not finished (no `{FINAL_MODEL}`: still training, "
        f"or stopped) and count at their last evaluation: {listed}.\n"
    ]


def _markdown(grid_dir: Path, records: list[RunRecord]) -> str:
    total_time = sum(r.wall_time for r in records)
    text = [
        f"# Results of `{grid_dir.name}`\n",
        f"{len(records)} runs, {total_time / 60:.1f} min of training wall-clock in total "
        f"(summed over runs), steps per run: {sorted({r.timesteps for r in records})}.\n",
        *_unfinished_note(records),
        "SR_a counts correctly assembled furniture, SR_con correct connections, both from "
        "the final deterministic evaluation with the geometric ground truth, summed over "
        "the furniture of the grid; mean ± std over seeds. The paper's numbers are for its "
        "11 furniture (x/11, y/44).\n",
        "## Table I: the paper's reward per furniture\n",
        _table1(records),
        "\n## Table II: reward ablations\n",
        _reward_table(records, TABLE_REWARDS[2], PAPER_TABLE2),
        "\n## Table III: strong-supervision baselines\n",
        _reward_table(records, TABLE_REWARDS[3], PAPER_TABLE3),
        "\n## All rewards\n",
        _reward_table(records, list(dict.fromkeys(r.reward for r in records)), {}),
        "\n## Where the runs ran\n",
        "Each run's first start, from its `environment.json`; learning results are "
        "reproducible on one machine and software stack, not necessarily across them.\n",
        _environments(records),
        "\n![learning curves](curves.png)\n\n![success per reward](rewards.png)\n",
    ]
    return "\n".join(text)


def write_report(grid_dir: str | Path, out_dir: str | Path | None = None) -> Path:
    """Write ``report.md``, ``results.csv``, ``curves.png`` and ``rewards.png``: all of
    them, or on an error none. Every run is read and checked first.

    :raises ReportError: ``grid_dir`` or ``out_dir`` is not a folder (or cannot be made one).
    :raises FileNotFoundError: ``grid_dir`` holds no run with a summary.
    :raises RunDirectoryError: naming a run's missing or corrupt file, or a bad key in it.
    """
    grid_dir = Path(grid_dir)
    out_dir = Path(out_dir) if out_dir is not None else grid_dir
    if not grid_dir.is_dir():
        what = "is not a folder" if grid_dir.exists() else "does not exist"
        raise ReportError(f"{grid_dir}: the grid directory {what}")
    _check_out_dir(out_dir)
    records = collect(grid_dir)
    if not records:
        raise FileNotFoundError(f"{grid_dir}: no run directories with a {SUMMARY_FILE}")
    curves = _read_curves(records)
    files = {
        "results.csv": _csv_text(records).encode("utf-8"),
        "curves.png": _png(_curves_figure(records, curves)),
        "rewards.png": _png(_bars_figure(records)),
        "report.md": _markdown(grid_dir, records).encode("utf-8"),
    }
    _write_all(out_dir, files)
    return out_dir / "report.md"

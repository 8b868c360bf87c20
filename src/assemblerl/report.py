"""Markdown + CSV report of an experiment grid, next to the paper's numbers."""

from __future__ import annotations

import csv
import io
import json
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from assemblerl.complexity import n_sequences
from assemblerl.experiments import TABLE_REWARDS
from assemblerl.presets import SHORT_NAMES
from assemblerl.training import CONFIG_FILE, SUMMARY_FILE, atomic_write_text, read_metrics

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

    @property
    def connections(self) -> float:
        """Correct connections of the final deterministic evaluation."""
        return self.sr_con * (self.n_parts - 1)


def collect(grid_dir: str | Path) -> list[RunRecord]:
    """Every finished-or-not run directory under ``grid_dir`` that has a summary."""
    records = []
    for summary_path in sorted(Path(grid_dir).glob(f"*/{SUMMARY_FILE}")):
        run = summary_path.parent
        config = json.loads((run / CONFIG_FILE).read_text())
        summary = json.loads(summary_path.read_text())
        last = summary.get("last_evaluation") or {}
        name = _XML_TO_SHORT.get(config["furniture"], config["furniture"])
        records.append(
            RunRecord(
                furniture=name,
                reward=config["reward"],
                seed=config["seed"],
                n_parts=summary["n_parts"],
                sr_con=float(last.get("sr_con", 0.0)),
                sr_a=float(last.get("sr_a", 0.0)),
                timesteps=int(summary["timesteps"]),
                wall_time=float(summary["wall_time"]),
                first_solved_step=summary.get("first_solved_step"),
                first_solved_seconds=summary.get("first_solved_seconds"),
                run_dir=run,
            )
        )
    return records


def _by(records, *keys):
    groups = defaultdict(list)
    for r in records:
        groups[tuple(getattr(r, k) for k in keys)].append(r)
    return groups


def _mean_std(values) -> str:
    values = np.asarray(values, dtype=float)
    return f"{values.mean():.1f} ± {values.std():.1f}"


def reward_rows(records: list[RunRecord], rewards) -> list[dict]:
    """Per reward: SR_a (assembled furniture) and SR_con (correct connections) per seed,
    summed over furniture, then mean ± std over seeds."""
    rows = []
    for reward in rewards:
        mine = [r for r in records if r.reward == reward]
        if not mine:
            continue
        per_seed = _by(mine, "seed")
        furniture = sorted({r.furniture for r in mine})
        n_conn = sum(_by(mine, "furniture")[(f,)][0].n_parts - 1 for f in furniture)
        rows.append(
            {
                "reward": reward,
                "seeds": len(per_seed),
                "furniture": len(furniture),
                "connections": n_conn,
                "sr_a": [sum(r.sr_a for r in runs) for runs in per_seed.values()],
                "sr_con": [sum(r.connections for r in runs) for runs in per_seed.values()],
            }
        )
    return rows


def _reward_table(records, rewards, paper) -> str:
    out = io.StringIO()
    out.write("| reward | SR_a (ours) | SR_a (paper) | SR_con (ours) | SR_con (paper) | seeds |\n")
    out.write("|---|---|---|---|---|---|\n")
    for row in reward_rows(records, rewards):
        p = paper.get(row["reward"])
        paper_a = f"{p[0]}/11" if p else "-"
        paper_c = f"{p[1]}/44" if p else "-"
        out.write(
            f"| {row['reward']} | {_mean_std(row['sr_a'])} / {row['furniture']} | {paper_a} | "
            f"{_mean_std(row['sr_con'])} / {row['connections']} | {paper_c} | {row['seeds']} |\n"
        )
    return out.getvalue()


def _table1(records) -> str:
    out = io.StringIO()
    out.write(
        "| furniture | parts | complexity (paper: correct / all) | all sequences (Eq. 3) | "
        "SR_con paper | SR_con assemblerl | SR_con assemblerl-plus | "
        "first solved by assemblerl-plus (steps, per seed) |\n"
    )
    out.write("|---|---|---|---|---|---|---|---|\n")
    groups = _by(records, "furniture", "reward")
    for name in sorted({r.furniture for r in records}):
        any_run = next(r for r in records if r.furniture == name)
        n = any_run.n_parts
        paper = PAPER_TABLE1.get(name)
        cells = []
        for reward in ("assemblerl", "assemblerl-plus"):
            runs = groups.get((name, reward), [])
            cells.append(
                "-" if not runs else f"{_mean_std([r.connections for r in runs])} / {n - 1}"
            )
        solved = [r.first_solved_step for r in groups.get((name, "assemblerl-plus"), [])]
        solved_txt = ", ".join("-" if s is None else str(s) for s in solved) or "-"
        out.write(
            f"| {name} | {n} | {paper[1] + ' / ' + paper[2] if paper else '-'} | "
            f"{n_sequences(n):.3g} | {f'{paper[3][0]}/{paper[3][1]}' if paper else '-'} | "
            f"{cells[0]} | {cells[1]} | {solved_txt} |\n"
        )
    return out.getvalue()


def write_csv(records: list[RunRecord], path: Path) -> None:
    buffer = io.StringIO()
    fields = [
        "furniture",
        "reward",
        "seed",
        "n_parts",
        "sr_con",
        "sr_a",
        "timesteps",
        "wall_time",
        "first_solved_step",
        "first_solved_seconds",
        "run_dir",
    ]
    writer = csv.DictWriter(buffer, fieldnames=fields)
    writer.writeheader()
    for r in records:
        writer.writerow({f: getattr(r, f) for f in fields})
    atomic_write_text(path, buffer.getvalue())


def plot_curves(records: list[RunRecord], out: Path) -> Path:
    """Per furniture: deterministic SR_con vs steps, one line per reward (mean of seeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted({r.furniture for r in records})
    cols = min(4, len(names))
    rows = (len(names) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3 * rows), squeeze=False, dpi=90)
    for ax, name in zip(axes.flat, names, strict=False):
        for (reward,), runs in sorted(
            _by([r for r in records if r.furniture == name], "reward").items()
        ):
            curves = [read_metrics(r.run_dir) for r in runs]
            curves = [c for c in curves if c]
            if not curves:
                continue
            length = min(len(c) for c in curves)
            steps = [c[i]["timesteps"] for i in range(length) for c in curves[:1]]
            values = np.mean([[c[i]["sr_con"] for i in range(length)] for c in curves], axis=0)
            ax.plot(steps, values, marker="o", markersize=3, label=reward)
        ax.set_title(name)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("SR_con (deterministic)")
        ax.set_ylim(-0.05, 1.05)
    for ax in list(axes.flat)[len(names) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, out)


def plot_bars(records: list[RunRecord], out: Path) -> Path:
    """SR_a and SR_con (share of the grid's furniture / connections) per reward."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rewards = list(dict.fromkeys(r for t in TABLE_REWARDS.values() for r in t))
    rows = reward_rows(records, rewards)
    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=90)
    x = np.arange(len(rows))
    a = [np.mean(r["sr_a"]) / r["furniture"] for r in rows]
    c = [np.mean(r["sr_con"]) / r["connections"] for r in rows]
    ax.bar(x - 0.2, a, 0.4, label="SR_a")
    ax.bar(x + 0.2, c, 0.4, label="SR_con")
    ax.set_xticks(x, [r["reward"] for r in rows], rotation=20)
    ax.set_ylim(0, 1)
    ax.set_ylabel("success rate (mean over seeds)")
    ax.legend()
    fig.tight_layout()
    return _save(fig, out)


def _save(fig, out: Path) -> Path:
    import matplotlib.pyplot as plt

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(out)
    return out


def write_report(grid_dir: str | Path, out_dir: str | Path | None = None) -> Path:
    """Write ``report.md``, ``results.csv``, ``curves.png`` and ``rewards.png``."""
    grid_dir = Path(grid_dir)
    out_dir = Path(out_dir) if out_dir is not None else grid_dir
    records = collect(grid_dir)
    if not records:
        raise FileNotFoundError(f"{grid_dir}: no run directories with a {SUMMARY_FILE}")
    write_csv(records, out_dir / "results.csv")
    plot_curves(records, out_dir / "curves.png")
    plot_bars(records, out_dir / "rewards.png")
    total_time = sum(r.wall_time for r in records)
    text = [
        f"# Results of `{grid_dir.name}`\n",
        f"{len(records)} runs, {total_time / 60:.1f} min of training wall-clock in total "
        f"(summed over runs), steps per run: {sorted({r.timesteps for r in records})}.\n",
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
        "\n![learning curves](curves.png)\n\n![success per reward](rewards.png)\n",
    ]
    path = out_dir / "report.md"
    atomic_write_text(path, "\n".join(text))
    return path

"""``assemblerl train | evaluate | assemble``: training runs from the command line."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from assemblerl.cli_console import (
    OptionalInt,
    OptionalNames,
    OptionalPath,
    OptionalStr,
    console,
)
from assemblerl.cli_console import fail as _fail
from assemblerl.cli_console import interrupted as _interrupted
from assemblerl.errors import AssemblerlError, seed_problem
from assemblerl.furniture.procedural import DEFAULT_FURNITURE

_NOT_SETTINGS = ("out", "resume", "config_file", "overrides")
"""``train`` parameters that are not run settings: every other one is replaced by
``--config`` (giving both is an error)."""


def train_command(
    ctx: typer.Context,
    furniture: Annotated[
        str, typer.Argument(help="Furniture name (short paper names need --library).")
    ] = DEFAULT_FURNITURE,
    reward: Annotated[
        str, typer.Option(help="Reward name, or MODULE:NAME for one of your own.")
    ] = "assemblerl",
    steps: Annotated[int, typer.Option(help="Environment steps.")] = 4000,
    seed: Annotated[int, typer.Option(help="Seed of poses, policy and sampling.")] = 0,
    masked: Annotated[bool, typer.Option(help="MaskablePPO with action masks.")] = False,
    n_envs: Annotated[int, typer.Option(help="Vectorised environments.")] = 1,
    library: Annotated[OptionalPath, typer.Option(help="Folder of IKEA XMLs.")] = None,
    out: Annotated[Path, typer.Option(help="Parent folder of run directories.")] = Path("runs"),
    registration: Annotated[str, typer.Option(help="robust, official or global.")] = "robust",
    encoder: Annotated[
        str, typer.Option(help="pointnet2, descriptor or MODULE:NAME.")
    ] = "pointnet2",
    encoder_weights: Annotated[
        OptionalPath, typer.Option(help="PointNet++ state dict (PyG layout).")
    ] = None,
    n_points: Annotated[OptionalInt, typer.Option(help="Points per cloud (preset).")] = None,
    eval_every: Annotated[int, typer.Option(help="Steps between evaluations.")] = 256,
    stop_when_solved: Annotated[
        bool, typer.Option(help="Stop at the first correct assembly.")
    ] = False,
    resume: Annotated[
        OptionalPath, typer.Option(help="Continue this run directory where it stopped.")
    ] = None,
    config_file: Annotated[
        OptionalPath,
        typer.Option(
            "--config",
            help="Train with this config.json (e.g. an earlier run's, to repeat it exactly).",
        ),
    ] = None,
    overrides: Annotated[
        OptionalNames,
        typer.Option(
            "--set",
            help="KEY=VALUE: set any TrainConfig field (learning_rate=1e-3, ent_coef=0, ...).",
        ),
    ] = None,
) -> None:
    """Train a policy with PPO; writes a run directory (config, metrics, models, logs)."""
    from assemblerl.env.assembly_env import resolve_library
    from assemblerl.experiments import check_furniture
    from assemblerl.training import TrainConfig, TrainingInterrupted, train
    from assemblerl.training import resume as resume_run

    try:
        given = [
            name
            for name in ctx.params
            # by name: typer may bring its own copy of click's ParameterSource enum
            if name not in _NOT_SETTINGS
            and getattr(ctx.get_parameter_source(name), "name", None) == "COMMANDLINE"
        ]
        if resume is not None:
            out_given = getattr(ctx.get_parameter_source("out"), "name", None) == "COMMANDLINE"
            if given or config_file is not None or overrides or out_given:
                raise ValueError(
                    "--resume continues a run as configured, in its own folder: give no "
                    "other options"
                )
            run_dir = resume_run(resume)
        elif config_file is not None:
            if given:
                raise ValueError(
                    f"--config gives every setting; change them with --set, not {given}"
                )
            config = TrainConfig.load(config_file).with_overrides(overrides or [])
        else:
            config = TrainConfig(
                furniture=furniture,
                reward=reward,
                library=None if library is None else str(library),
                steps=steps,
                seed=seed,
                masked=masked,
                n_envs=n_envs,
                registration=registration,
                encoder=encoder,
                encoder_weights=None if encoder_weights is None else str(encoder_weights),
                n_points=n_points,
                eval_every=eval_every,
                stop_when_solved=stop_when_solved,
            ).with_overrides(overrides or [])
        if resume is None:
            # a paper name without its folder says which option gives it, as audit does
            check_furniture(config.furniture, resolve_library(config.library))
            run_dir = train(config, out)
    except TrainingInterrupted as exc:  # Ctrl-C
        _interrupted(exc)
    except (AssemblerlError, ValueError, OSError) as exc:  # OSError: e.g. a read-only folder
        _fail(exc)
    _print_summary(run_dir)


def _print_summary(run_dir: Path) -> None:
    from assemblerl.report import run_record
    from assemblerl.training import read_json

    try:  # a resumed finished run's summary was only checked for its keys
        record = run_record(run_dir)
    except (AssemblerlError, OSError) as exc:
        _fail(exc)
    last = read_json(run_dir / "summary.json", "the run's summary").get("last_evaluation") or {}
    reward = last.get("episode_reward")
    shown = (
        f", reward {reward:.1f}"
        if isinstance(reward, (int, float)) and not isinstance(reward, bool)
        else ""
    )
    console.print(f"run directory: {run_dir}")
    console.print(
        f"{record.timesteps} steps in {record.wall_time:.0f} s; last evaluation: "
        f"SR_con {record.sr_con:.2f}, SR_a {_share(record.sr_a)}{shown}"
    )
    if record.first_solved_step is None:
        console.print("not yet assembled correctly by the deterministic policy")
    else:
        seconds = record.first_solved_seconds
        when = "" if seconds is None else f" ({seconds:.0f} s)"
        console.print(f"first correct assembly at step {record.first_solved_step}{when}")


def _share(value: float) -> str:
    """SR_a as a whole number when it is one (one evaluation episode), else 2 decimals
    (a mean over several episodes)."""
    return str(int(value)) if float(value).is_integer() else f"{value:.2f}"


def evaluate_command(
    run_dir: Annotated[Path, typer.Argument(help="A run directory of `assemblerl train`.")],
    episodes: Annotated[int, typer.Option(help="Sampled episodes.")] = 20,
    model: Annotated[str, typer.Option(help="best_model.zip or final_model.zip.")] = (
        "best_model.zip"
    ),
    seed: Annotated[int, typer.Option(help="Seed of the action sampling.")] = 0,
) -> None:
    """SR_con and SR_a (geometric and label ground truth) of a trained policy."""
    from assemblerl.evaluation import EvaluationError, evaluate_policy
    from assemblerl.training import (
        CONFIG_FILE,
        TrainConfig,
        check_policy_fits,
        load_model,
        make_env_fn,
    )

    try:
        if episodes < 1:  # before the model is loaded (evaluate_policy checks it too)
            raise EvaluationError(f"--episodes must be >= 1, got {episodes}")
        problem = seed_problem("--seed", seed)
        if problem:
            raise EvaluationError(problem)
        config = TrainConfig.load(run_dir / CONFIG_FILE)
        policy = load_model(run_dir / model, masked=config.masked)
        env = make_env_fn(config)()
        check_policy_fits(policy, env, run_dir / model)
        env.reset(seed=config.seed)
        rows = evaluate_policy(policy, env, episodes=episodes, seed=seed)
    except (AssemblerlError, ValueError, OSError) as exc:  # OSError: e.g. a read-only folder
        _fail(exc)
    table = Table(title=f"{config.furniture} / {config.reward} / {config.algorithm}")
    for col in (
        "rollouts",
        "episodes",
        "SR_con",
        "SR_a",
        "SR_con (labels)",
        "SR_a (labels)",
        "reward",
        "length",
    ):
        table.add_column(col)
    for r in rows:
        table.add_row(
            r.mode,
            str(r.episodes),
            f"{r.sr_con:.3f}",
            f"{r.sr_a:.3f}",
            f"{r.label_sr_con:.3f}",
            f"{r.label_sr_a:.3f}",
            f"{r.reward:.2f} ± {r.reward_std:.2f}",
            f"{r.length:.1f}",
        )
    console.print(table)


def benchmark_command(
    table: Annotated[str, typer.Option(help="1, 2, 3 or all.")] = "1",
    seeds: Annotated[int, typer.Option(help="Seeds per cell (0..seeds-1).")] = 3,
    steps: Annotated[int, typer.Option(help="Environment steps per run.")] = 4000,
    library: Annotated[OptionalPath, typer.Option(help="Folder of the paper's XMLs.")] = None,
    furniture: Annotated[
        OptionalNames,
        typer.Option(help="Furniture (repeat the option); default the paper's 11."),
    ] = None,
    reward: Annotated[
        OptionalNames,
        typer.Option(
            help="Rewards in place of the table's (repeat the option; MODULE:NAME for "
            "one of your own)."
        ),
    ] = None,
    out: Annotated[Path, typer.Option(help="Grid directory.")] = Path("grid"),
    backend: Annotated[str, typer.Option(help="local or ray.")] = "local",
    address: Annotated[OptionalStr, typer.Option(help="Ray cluster address.")] = None,
    workers: Annotated[OptionalInt, typer.Option(help="Parallel runs (default: cores).")] = None,
    masked: Annotated[bool, typer.Option(help="MaskablePPO.")] = False,
    registration: Annotated[str, typer.Option(help="robust, official or global.")] = "robust",
    encoder: Annotated[
        str, typer.Option(help="pointnet2, descriptor or MODULE:NAME.")
    ] = "pointnet2",
    stop_when_solved: Annotated[
        bool, typer.Option(help="Stop a run at its first correct assembly.")
    ] = False,
) -> None:
    """Run the paper's experiment grid (finished cells are skipped, killed ones resumed)."""
    import time

    from assemblerl.experiments import (
        PAPER_FURNITURE,
        GridInterrupted,
        check_cells,
        check_run_options,
        make_grid,
        parse_tables,
        run_grid,
    )
    from assemblerl.training import TrainConfig

    try:
        chosen = furniture or list(PAPER_FURNITURE)
        cells = make_grid(parse_tables(table), seeds, chosen, rewards=reward or None)
        base = TrainConfig(
            library=None if library is None else str(library),
            steps=steps,
            masked=masked,
            registration=registration,
            encoder=encoder,
            stop_when_solved=stop_when_solved,
        )
        check_run_options(backend, workers, address)  # (run_grid checks again) so that
        check_cells(cells, out, base)  # a bad grid prints its error line alone
        console.print(f"{len(cells)} cells -> {out} ({backend} backend)")
        start = time.perf_counter()
        results = run_grid(cells, out, base, backend=backend, workers=workers, address=address)
    except GridInterrupted as exc:  # Ctrl-C
        _interrupted(exc)
    except (AssemblerlError, ValueError, OSError) as exc:  # OSError: e.g. a read-only folder
        _fail(exc)
    skipped = sum(r.skipped for r in results)
    console.print(
        f"{len(results)} cells ({skipped} already finished) in "
        f"{time.perf_counter() - start:.0f} s; `assemblerl report {out}` writes the tables"
    )


def compare_command(
    results: Annotated[Path, typer.Argument(help="A grid folder or a results.csv.")],
    reference: Annotated[
        Path, typer.Argument(help="The grid folder or results.csv to compare it with.")
    ],
) -> None:
    """Which cells of two grids ended differently (steps run, first correct assembly,
    SR_con, SR_a), matched by run name; exit code 1 when any did. A cell unfinished in
    either (no final model yet: a grid still running) has not ended and is not compared;
    the summary counts and names such cells."""
    from assemblerl.report import (
        COMPARED,
        ReportError,
        compare_results,
        differing_values,
        read_results,
    )

    try:
        sides = [read_results(results), read_results(reference)]
        for source, records in zip((results, reference), sides, strict=True):
            if not records:  # a mistyped or empty folder compares as "0 cells in both"
                raise ReportError(f"{source}: no runs (no run directory with a summary.json)")
        found = compare_results(*sides, (str(results), str(reference)))
    except (AssemblerlError, ValueError) as exc:
        _fail(exc)
    if found.differ:
        # One row per value that differs, so that a long run name (the cell's identity)
        # is never cut short to fit a column per value; the run column folds, no other.
        table = Table(title=escape(f"cells that differ ({results} / {reference})"))
        table.add_column("run", overflow="fold")
        for header in ("value", "results", "reference"):
            table.add_column(header, no_wrap=True)

        def shown(value: object) -> str:
            return (
                "-" if value is None else f"{value:.3f}" if isinstance(value, float) else str(value)
            )

        for name, mine, theirs in found.differ:
            for i, f in enumerate(differing_values(mine, theirs)):
                u, v = getattr(mine, f), getattr(theirs, f)
                x, y = shown(u), shown(v)
                if x == y:  # apart beyond the digits shown
                    x, y = repr(u), repr(v)
                table.add_row(escape(name) if i == 0 else "", f, x, y)
        console.print(table)
    shared = len(found.same) + len(found.differ) + len(found.unfinished)
    not_ended = "".join(
        f"; {len(names)} not finished in {source}, not compared"
        for source, names in (
            (results, found.unfinished_first),
            (reference, found.unfinished_second),
        )
        if names
    )
    if found.unfinished:
        console.print(escape(f"not finished: {', '.join(found.unfinished)}"), soft_wrap=True)
    console.print(
        escape(
            f"{shared} cells in both: {len(found.same)} ended the same, {len(found.differ)} "
            f"differently ({', '.join(COMPARED)}){not_ended}; {len(found.only_first)} only in "
            f"{results}, {len(found.only_second)} only in {reference}"
        ),
        soft_wrap=True,
    )
    if found.differ:
        raise typer.Exit(1)


def report_command(
    grid_dir: Annotated[Path, typer.Argument(help="Grid directory of `assemblerl benchmark`.")],
    out: Annotated[
        OptionalPath, typer.Option(help="Folder for the report (default: grid).")
    ] = None,
) -> None:
    """Markdown report, CSV and plots of a grid, next to the paper's numbers."""
    from assemblerl.report import write_report

    try:
        path = write_report(grid_dir, out)
    except (AssemblerlError, ValueError, OSError) as exc:  # OSError: e.g. a read-only folder
        _fail(exc)
    console.print(f"wrote {path}")

"""``assemblerl assemble``: the assembly plan of a trained policy, with pictures."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer
from rich import box
from rich.table import Table

from assemblerl.cli_console import LibraryOpt, OptionalInt, console
from assemblerl.cli_console import fail as _fail
from assemblerl.errors import ArgumentError, AssemblerlError, seed_problem
from assemblerl.files import folder_problem, folders_to_make, remove_folders, shared_mode
from assemblerl.furniture.procedural import DEFAULT_FURNITURE

PLAN_FILE = "plan.json"
STEPS_DIR = "steps"
MEASURES_FILE = "measures.png"
TRAINING_FILE = "training.png"
SHEET_FILE = "steps.png"
OUTPUT_FILES = (PLAN_FILE, SHEET_FILE, MEASURES_FILE, TRAINING_FILE)


class OutputFolderError(AssemblerlError, ValueError):
    """An ``--out`` folder that cannot take the outputs, or a write into it that failed
    (names the path)."""


def check_out(out: Path) -> None:
    """:class:`OutputFolderError` unless ``out`` is a folder (or can be made one: its
    nearest existing ancestor is a folder) in which the outputs are files or absent."""
    steps = out / STEPS_DIR
    pictures = [p.name for p in steps.glob("step_*.png")] if steps.is_dir() else []
    problem = folder_problem(out, OUTPUT_FILES) or folder_problem(steps, pictures)
    if problem:
        raise OutputFolderError(f"{problem} (--out)")


def publish(out: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(folder)`` on a fresh hidden folder beside the outputs, then move what
    it wrote into ``out`` (a new ``out``: the whole folder at once). On an error nothing
    is left: no staged files, no half-filled ``out``, no folders made for it. Step pictures
    of an earlier, longer plan in ``out/steps`` are removed."""
    check_out(out)
    made = folders_to_make(out)
    staging: Path | None = None
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        home = out if out.is_dir() else out.parent
        staging = Path(tempfile.mkdtemp(dir=home, prefix=f".{out.name}.tmp-"))
        write(staging)
        if not out.exists():
            os.chmod(staging, shared_mode(0o777))
            os.replace(staging, out)
            staging = None
        else:
            _merge(staging, out)
    except BaseException as exc:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
            staging = None
        remove_folders(made)
        if isinstance(exc, OSError):
            raise OutputFolderError(f"{out}: cannot write the outputs: {exc}") from exc
        raise
    finally:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)


def publish_plan(
    out: Path, furniture, plan, training: tuple[list[dict], str] | None = None
) -> list[Path]:
    """Write ``plan`` into ``out`` (see :func:`publish`): plan.json, the step pictures
    (returned), the contact sheet, the measures and, given ``training`` (metrics rows and
    a title), the training curves."""
    from assemblerl.plan import write_plan
    from assemblerl.plots import (
        plot_assembly_steps,
        plot_contact_sheet,
        plot_measures,
        plot_training,
    )

    steps: list[Path] = []

    def write(folder: Path) -> None:
        write_plan(plan, folder / PLAN_FILE)
        steps.extend(plot_assembly_steps(furniture, plan, folder / STEPS_DIR))
        plot_contact_sheet(furniture, plan, folder / SHEET_FILE)
        plot_measures(plan, folder / MEASURES_FILE)
        if training is not None:
            plot_training(training[0], folder / TRAINING_FILE, title=training[1])

    publish(out, write)
    return steps


def _merge(staging: Path, out: Path) -> None:
    """Move the staged outputs into the existing folder ``out`` (the plan last)."""
    steps = out / STEPS_DIR
    steps.mkdir(exist_ok=True)
    new = sorted((staging / STEPS_DIR).glob("step_*.png"))
    for path in new:
        os.replace(path, steps / path.name)
    keep = {path.name for path in new}
    for old in steps.glob("step_*.png"):
        if old.name not in keep:
            old.unlink()
    for name in (SHEET_FILE, MEASURES_FILE, TRAINING_FILE, PLAN_FILE):
        if (staging / name).exists():
            os.replace(staging / name, out / name)
        else:  # an earlier plan's (a training curve beside a plan of no run) goes
            (out / name).unlink(missing_ok=True)


def assemble_command(
    run_dir: Annotated[Path, typer.Argument(help="A run directory of `assemblerl train`.")],
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Folder for plan.json and the pictures.")
    ] = Path("assembly"),
    model: Annotated[str, typer.Option(help="best_model.zip or final_model.zip.")] = (
        "best_model.zip"
    ),
    deterministic: Annotated[
        bool, typer.Option(help="Most likely actions (else sampled ones).")
    ] = True,
) -> None:
    """Play one episode of a trained policy; write its assembly plan and pictures.

    Writes the plan (plan.json), one picture per step (steps/), all steps in one image
    (steps.png), the reward and the two measures per step (measures.png) and the
    training curves (training.png)."""
    import torch

    from assemblerl.plan import make_plan
    from assemblerl.training import (
        CONFIG_FILE,
        TrainConfig,
        check_policy_fits,
        load_model,
        make_env_fn,
        read_metrics,
    )

    threads = torch.get_num_threads()
    try:
        if not run_dir.is_dir():
            raise FileNotFoundError(f"{run_dir}: no such run directory")
        check_out(out)  # before the episode is played
        config = TrainConfig.load(run_dir / CONFIG_FILE)
        # the run's torch threads, as in training: with 2 busy cores the policy's
        # orthogonal initialisation alone takes seconds on more threads than 1
        torch.set_num_threads(config.torch_threads)
        policy = load_model(run_dir / model, masked=config.masked)
        env = make_env_fn(config)()
        check_policy_fits(policy, env, run_dir / model)
        env.reset(seed=config.seed)
        plan = make_plan(policy, env, deterministic=deterministic)
        title = f"{config.furniture} / {config.reward} / {config.algorithm}"
        steps = publish_plan(out, env.furniture, plan, (read_metrics(run_dir), title))
    except (AssemblerlError, ValueError, OSError, KeyError) as exc:
        _fail(exc)
    finally:
        torch.set_num_threads(threads)
    _print_plan(plan, title)
    console.print(
        f"wrote {out / PLAN_FILE}, {len(steps)} step pictures in {out / STEPS_DIR}, "
        f"{SHEET_FILE}, {MEASURES_FILE}, {TRAINING_FILE}"
    )


class NoCorrectSequenceError(AssemblerlError, ValueError):
    """A furniture whose ground truth accepts no complete assembly from its seed."""


def plan_command(
    name: Annotated[
        str, typer.Argument(help="Furniture name (short paper names too).")
    ] = DEFAULT_FURNITURE,
    library: LibraryOpt = None,
    reward: Annotated[str, typer.Option(help="Reward that scores the steps.")] = "assemblerl",
    registration: Annotated[str, typer.Option(help="robust, official or global.")] = "robust",
    n_points: Annotated[
        OptionalInt, typer.Option(help="Points of P^t and P^T (default: the preset's).")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the poses and of the order.")] = 0,
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Folder for plan.json and the pictures.")
    ] = Path("assembly"),
) -> None:
    """A correct assembly plan of one furniture, with pictures; no policy needed.

    The ground truth picks a correct order (random among them, by --seed), the env plays
    it and the reward scores every step; writes what `assemblerl assemble` writes,
    training.png aside. Shows how a furniture goes together and how a reward judges its
    correct steps (a correct step the reward ends the episode on ends the plan, as in
    training)."""
    import numpy as np

    from assemblerl.env.assembly_env import AssemblyEnv
    from assemblerl.oracle import correct_sequences
    from assemblerl.plan import make_plan

    try:
        problem = seed_problem("--seed", seed)
        if problem:
            raise ArgumentError(problem)
        check_out(out)  # before the episode is played
        env = AssemblyEnv(
            furniture=name,
            library=library,
            reward=reward,
            registration=registration,
            encoder="descriptor",  # the plan needs no part features; no PointNet++ pass
            n_points=n_points,
        )
        env.reset(seed=seed)
        order = next(
            correct_sequences(env.ground_truth, env.state, np.random.default_rng(seed)), None
        )
        if order is None:
            raise NoCorrectSequenceError(
                f"{env.furniture.name}: the ground truth accepts no complete assembly from "
                f"the seed {env.furniture.parts[env.furniture.seed].name!r} "
                "(`assemblerl library show` says why)"
            )
        actions = iter(order)
        plan = make_plan(lambda _env, _obs: next(actions), env, seed=seed)
        steps = publish_plan(out, env.furniture, plan)
    except (AssemblerlError, ValueError, OSError, KeyError) as exc:
        _fail(exc)
    _print_plan(
        plan,
        f"{plan.furniture} / {reward} / the ground truth's order",
        caption="* distractor site; the ground truth chose every action",
    )
    console.print(
        f"wrote {out / PLAN_FILE}, {len(steps)} step pictures in {out / STEPS_DIR}, "
        f"{SHEET_FILE}, {MEASURES_FILE}"
    )


def _print_plan(
    plan, title: str, caption: str = "* distractor site; ground truth: never seen by the policy"
) -> None:
    table = Table(
        title=f"{title}: {len(plan.steps)} steps",
        caption=caption,
        box=box.SIMPLE_HEAVY,
    )
    for col in (
        "step",
        "action",
        "part -> onto",
        "sites",
        "reward",
        "incompl.\n(cm)",
        "incorr.\n(points)",
        "ground truth",
    ):
        table.add_column(col, no_wrap=True)
    for s in plan.steps:
        sites = f"{_site(s.site_name, s.site_real)} -> {_site(s.onto_site_name, s.onto_site_real)}"
        if s.attached:
            result = "[green]correct[/green]" if s.correct else "[red]wrong[/red]"
        else:
            result = f"[yellow]invalid ({s.outcome.replace('_', ' ')})[/yellow]"
        table.add_row(
            str(s.step),
            str(s.action),
            f"{s.part_name} -> {s.onto_name}",
            sites,
            f"{s.reward:+.1f}",
            f"{100 * s.incompleteness:.1f}",
            str(s.incorrectness),
            result,
        )
    console.print(table)
    verdict = (
        "[green]assembled correctly[/green]" if plan.sr_a else "[red]not assembled correctly[/red]"
    )
    console.print(
        f"{verdict}: SR_con {plan.sr_con:.2f} (labels {plan.label_sr_con:.2f}), "
        f"total reward {plan.total_reward:+.1f}, ended: {plan.ended_by}"
    )


def _site(name: str, real: bool) -> str:
    """``"seat-leg,0,90,conn_site4_fake1"`` -> ``"site4_fake1*"`` (* distractor)."""
    short = name.split(",")[-1].strip().removeprefix("conn_")
    return short if real else f"{short}*"

"""``assemblerl audit``: how often rewards accept correct steps and reject wrong ones.

The command-line face of :mod:`assemblerl.audit` (which ``benchmarks/reward_audit.py``
also runs, with the README's defaults: every paper furniture, both registration modes),
for any furniture and any reward, one's own ``MODULE:NAME`` ones included.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from assemblerl.cli_console import OptionalInt, OptionalNames, OptionalPath, console
from assemblerl.cli_console import fail as _fail
from assemblerl.errors import ArgumentError, AssemblerlError, seed_problem
from assemblerl.furniture.procedural import DEFAULT_FURNITURE

STEP_COLUMNS = (
    "furniture",
    "registration",
    "reward_name",
    "order",
    "depth",
    "correct",
    "reward",
    "incompleteness",
    "incorrectness",
    "attached",
    "area_share",
)
"""Columns of ``--out``: one row per audited step (see :class:`~assemblerl.audit.AuditStep`)."""


def audit_command(
    furniture: Annotated[
        OptionalNames,
        typer.Argument(
            help=f"Furniture names (short paper names need --library; default {DEFAULT_FURNITURE})."
        ),
    ] = None,
    reward: Annotated[
        OptionalNames,
        typer.Option(
            help="Rewards (repeat; MODULE:NAME for one of your own; default assemblerl and "
            "assemblerl-plus)."
        ),
    ] = None,
    registration: Annotated[
        OptionalNames,
        typer.Option(help="robust, official or global (repeat; default robust)."),
    ] = None,
    library: Annotated[
        OptionalPath,
        typer.Option(help="Folder of IKEA XMLs (procedural names are found without it)."),
    ] = None,
    orders: Annotated[int, typer.Option(help="Correct orders to play.")] = 3,
    wrong: Annotated[int, typer.Option(help="Wrong actions tried at each state.")] = 8,
    n_points: Annotated[
        OptionalInt,
        typer.Option(help="Points of P^t and P^T (default: the presets')."),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of poses, orders and wrong actions.")] = 0,
    out: Annotated[
        OptionalPath,
        typer.Option(help="CSV file of every audited step."),
    ] = None,
) -> None:
    """Reward audit: correct steps rewarded and wrong steps rejected, per furniture."""
    from assemblerl.audit import GOAL_SHARE, audit_furniture, summarize
    from assemblerl.env.assembly_env import check_names
    from assemblerl.files import check_output_file

    names = furniture or [DEFAULT_FURNITURE]
    rewards = reward or ["assemblerl", "assemblerl-plus"]
    modes = registration or ["robust"]

    try:  # everything is checked before any work
        counts = [
            (orders, "--orders", 1),
            (wrong, "--wrong", 0),  # 0: correct steps only, as audit_furniture takes
            (1 if n_points is None else n_points, "--n-points", 1),
        ]
        for number, label, least in counts:
            if number < least:
                raise ArgumentError(f"{label} must be >= {least}, got {number}")
        problem = seed_problem("--seed", seed)
        if problem:
            raise ArgumentError(problem)
        for r in rewards:
            for mode in modes:
                check_names(r, mode, "descriptor", "fixed")
        _check_furniture(names, library)
        if out is not None:
            check_output_file(out)
    except (AssemblerlError, ValueError, FileNotFoundError) as exc:
        _fail(exc)

    table = Table(title=f"reward audit (goal: {GOAL_SHARE:.0%} / {GOAL_SHARE:.0%})")
    for column in ("furniture", "registration", "reward", "correct accepted", "wrong rejected"):
        table.add_column(column)
    table.add_column("goal")
    table.add_column("s", justify="right")
    rows: list[dict] = []
    met = total = 0
    for name in names:
        for mode in modes:
            start = time.perf_counter()
            try:
                steps = audit_furniture(
                    name,
                    rewards,
                    mode,
                    library,
                    n_orders=orders,
                    n_wrong=wrong,
                    seed=seed,
                    n_points=n_points,
                )
            except (AssemblerlError, ValueError, FileNotFoundError) as exc:
                _fail(exc)
            seconds = time.perf_counter() - start
            for s in summarize(name, mode, steps):
                met, total = met + s.meets_goal, total + 1
                table.add_row(
                    escape(name),
                    mode,
                    escape(s.reward_name),
                    f"{s.accepted}/{s.n_correct} ({s.accepted_share:.0%})",
                    f"{s.rejected}/{s.n_wrong} ({s.rejected_share:.0%})" if s.n_wrong else "-",
                    "met" if s.meets_goal else "missed",
                    f"{seconds:.0f}",
                )
            rows += [
                {"furniture": name, "registration": mode}
                | {c: getattr(s, c) for c in STEP_COLUMNS[2:]}
                for s in steps
            ]
    console.print(table)
    console.print(f"{met} of {total} (furniture, registration, reward) meet the goal")
    if out is not None:
        _write_steps(out, rows)
        console.print(f"wrote {escape(str(out))} ({len(rows)} steps)")


def _write_steps(out: Path, rows: list[dict]) -> None:
    from assemblerl.files import atomic_path

    try:
        with atomic_path(out) as tmp, tmp.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=STEP_COLUMNS)
            writer.writeheader()
            writer.writerows(rows)
    except OSError as exc:
        _fail(f"cannot write {str(out)!r}: {exc}")


def _check_furniture(names: list[str], library: Path | None) -> None:
    from assemblerl.env.assembly_env import resolve_library
    from assemblerl.experiments import check_furniture

    folder = resolve_library(library)
    for name in names:
        try:
            check_furniture(name, folder)
        except AssemblerlError as exc:
            raise _misplaced(name, exc) or exc from None


def _misplaced(name: str, exc: Exception) -> ArgumentError | None:
    """An unknown furniture that is a reward or registration name: the option before it
    took one value and the next landed among the furniture (``--reward a b``); say so."""
    from assemblerl.reward import reward_names
    from assemblerl.reward.scoring import REGISTRATION_MODES

    for option, known in (("--reward", reward_names()), ("--registration", REGISTRATION_MODES)):
        if name in known:
            other = next(k for k in known if k != name)
            return ArgumentError(
                f"{exc}\n{name!r} is a {option[2:]}, not a furniture: give each with its own "
                f"{option} (e.g. {option} {other} {option} {name})"
            )
    return None

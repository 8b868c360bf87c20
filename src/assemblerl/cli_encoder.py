"""``assemblerl encoder ...``: pretrain the PointNet++ part encoder, inspect weights.

Mounted on the main app with ``app.add_typer(encoder_app, name="encoder")``; also usable
on its own (``typer.testing.CliRunner().invoke(encoder_app, ["pretrain", ...])``).
"""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Annotated

import typer

from assemblerl.cli_console import OptionalPath, console
from assemblerl.cli_console import fail as _fail
from assemblerl.errors import AssemblerlError
from assemblerl.features.encoders import default_weights_path
from assemblerl.features.pointnet2 import load_encoder_weights
from assemblerl.features.pretrain import (
    PretrainConfig,
    check_output_path,
    pretrain,
    read_record,
)
from assemblerl.features.shapes import Augmentation

__all__ = ["encoder_app"]

encoder_app = typer.Typer(
    help="PointNet++ part encoder: pretraining on generated shapes, weights files.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)


@encoder_app.callback()
def _encoder() -> None:
    """PointNet++ part encoder: pretraining on generated shapes, weights files."""


def _say(text: str) -> None:
    """Print plain text: paths and record values may hold ``[...]`` (no rich markup)."""
    console.print(text, markup=False, highlight=False, soft_wrap=True)


def command_line(out: Path, config: PretrainConfig, progress: bool = True) -> str:
    """The ``assemblerl encoder pretrain`` command line that reproduces ``config``."""
    aug = config.augment
    args = [
        "assemblerl encoder pretrain",
        f"--out {shlex.quote(str(out))}",
        f"--epochs {config.epochs}",
        f"--seed {config.seed}",
        f"--n-points {config.n_points}",
        f"--max-points {config.max_points or 0}",
        f"--n-train {config.n_train}",
        f"--n-val {config.n_val}",
        f"--batch-size {config.batch_size}",
        f"--lr {config.lr!r}",
        f"--dropout {config.dropout!r}",
        f"--bn-points {config.bn_points or 0}",
        f"--eval-points {config.eval_points or 0}",
        f"--furniture-fraction {aug.furniture_fraction!r}",
    ]
    if not progress:
        args.append("--no-progress")
    return " ".join(args)


_DEFAULT = PretrainConfig()


def _config(**kwargs: object) -> PretrainConfig:
    """PretrainConfig from CLI values (0 means None for the optional point counts)."""
    for key in ("max_points", "bn_points", "eval_points"):
        kwargs[key] = kwargs[key] or None
    fraction = kwargs.pop("furniture_fraction")
    return PretrainConfig(**kwargs, augment=Augmentation(furniture_fraction=fraction))


@encoder_app.command("pretrain")
def pretrain_command(
    out: Annotated[Path, typer.Option("--out", "-o", help="Weights file to write (.pt).")],
    epochs: Annotated[int, typer.Option(help="Training epochs.")] = _DEFAULT.epochs,
    seed: Annotated[int, typer.Option(help="Seed of network, batches, data.")] = _DEFAULT.seed,
    n_points: Annotated[
        int, typer.Option(help="Points per training and validation cloud.")
    ] = _DEFAULT.n_points,
    max_points: Annotated[
        int, typer.Option(help="Train on random sizes n_points..max_points (0: off).")
    ] = _DEFAULT.max_points or 0,
    n_train: Annotated[int, typer.Option(help="Training clouds per epoch.")] = _DEFAULT.n_train,
    n_val: Annotated[int, typer.Option(help="Validation clouds.")] = _DEFAULT.n_val,
    batch_size: Annotated[int, typer.Option(help="Clouds per step.")] = _DEFAULT.batch_size,
    lr: Annotated[float, typer.Option(help="Adam learning rate (cosine).")] = _DEFAULT.lr,
    dropout: Annotated[float, typer.Option(help="Head dropout in training.")] = _DEFAULT.dropout,
    bn_points: Annotated[
        int, typer.Option(help="Recalibrate BatchNorm at this many points (0: off).")
    ] = _DEFAULT.bn_points or 0,
    eval_points: Annotated[
        int, typer.Option(help="Also report val accuracy at this many points (0: skip).")
    ] = _DEFAULT.eval_points or 0,
    furniture_fraction: Annotated[
        float, typer.Option(help="Share of furniture parts in the classes that have them.")
    ] = _DEFAULT.augment.furniture_fraction,
    progress: Annotated[bool, typer.Option(help="Show a progress bar per epoch.")] = True,
) -> None:
    """Pretrain PointNet++ on generated shapes; write the weights and a JSON record."""
    try:
        config = _config(
            n_points=n_points, max_points=max_points, n_train=n_train, n_val=n_val,
            epochs=epochs, batch_size=batch_size, lr=lr, dropout=dropout, seed=seed,
            bn_points=bn_points, eval_points=eval_points, furniture_fraction=furniture_fraction,
        )  # fmt: skip
    except ValueError as exc:
        _fail(exc)
    try:
        check_output_path(out)  # before the training (pretrain checks again, too)
        cmd = command_line(out, config, progress)
        result = pretrain(config, out, command=cmd, progress=progress)
    except AssemblerlError as exc:
        _fail(exc)
    except OSError as exc:  # e.g. a full disk while writing the outputs
        _fail(f"{out}: cannot write the weights or their record ({exc})")
    extra = ""
    if result.eval_points_accuracy is not None:
        extra = f", val@{config.eval_points} {result.eval_points_accuracy:.3f}"
    _say(
        f"wrote {result.weights} ({result.weights.stat().st_size / 1e6:.1f} MB) and "
        f"{result.record}: train {result.train_accuracy:.3f}, "
        f"val@{config.n_points} {result.val_accuracy:.3f}{extra}, "
        f"{result.seconds:.0f} s ({result.cpu_seconds:.0f} s CPU)"
    )


WeightsOpt = Annotated[
    OptionalPath,
    typer.Option("--weights", "-w", help="Weights file (default: the shipped one)."),
]


@encoder_app.command("info")
def info_command(weights: WeightsOpt = None) -> None:
    """Load a weights file and show its classes and recorded accuracies."""
    path = weights or default_weights_path()
    try:
        model = load_encoder_weights(path)
    except AssemblerlError as exc:
        _fail(exc)
    n_params = sum(p.numel() for p in model.parameters())
    _say(
        f"{path}: PointNet2 layout {model.layout!r}, {model.num_classes} classes, "
        f"{n_params} parameters"
    )
    try:  # the weights are fine (shown above); a bad record next to them is still an error
        data = read_record(path)
    except AssemblerlError as exc:
        _fail(exc)
    if data is not None:
        _say(f"classes: {', '.join(data.get('classes', []))}")
        keys = ("command", "train_accuracy", "val_accuracy", "val_accuracy_at_eval_points")
        for key in keys:
            _say(f"{key}: {data.get(key)}")


if __name__ == "__main__":  # python -m assemblerl.cli_encoder ...
    encoder_app()

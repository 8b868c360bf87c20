"""The ``assemblerl`` command line (typer)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from assemblerl.cli_assemble import assemble_command, plan_command
from assemblerl.cli_audit import audit_command
from assemblerl.cli_console import LibraryOpt, console, show_warnings_as_lines
from assemblerl.cli_console import fail as _fail
from assemblerl.cli_encoder import encoder_app
from assemblerl.cli_run import (
    benchmark_command,
    compare_command,
    evaluate_command,
    report_command,
    train_command,
)
from assemblerl.errors import AssemblerlError, UnknownFurnitureError
from assemblerl.furniture.library import DEFAULT_FURNITURE, list_furniture, load_furniture
from assemblerl.furniture.mjcf import DEFAULT_SITES_PER_PART

app = typer.Typer(
    help="Learn to assemble furniture from their point clouds (AssembleRL).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
library_app = typer.Typer(
    help="Furniture libraries: the procedural default or a folder of IKEA XMLs.",
    no_args_is_help=True,
)
app.add_typer(library_app, name="library")


@app.callback()
def _main() -> None:
    """Learn to assemble furniture from their point clouds (AssembleRL)."""
    show_warnings_as_lines()


SitesOpt = Annotated[
    int, typer.Option("--sites-per-part", help="Sites per part (distractors pad).")
]


def _load(name: str, library: Path | None, sites_per_part: int):
    """The furniture ``name`` (a short paper name such as ``lack`` too, as the env and
    ``train`` accept), or exit 2 with a one-line error."""
    from assemblerl.env.assembly_env import resolve_library
    from assemblerl.presets import resolve_name

    library = resolve_library(library)  # ASSEMBLERL_LIBRARY too, as train and the env read it
    resolved = resolve_name(name, library)
    try:
        return load_furniture(resolved, library, sites_per_part)
    except UnknownFurnitureError as exc:
        if resolved != name:
            _fail(f"{exc} ({name!r} is short for {resolved!r})")
        _fail(exc)
    except (AssemblerlError, FileNotFoundError) as exc:
        _fail(exc)


def _seed_value(seed: str) -> int | str:
    """A ``--seed`` value: an index if it is a number, else a part name."""
    text = seed.strip()
    # ASCII digits only: str.isdigit also takes "²", which int() refuses
    return int(text) if re.fullmatch(r"-?[0-9]+", text) else seed


@library_app.command("list")
def library_list(library: LibraryOpt = None) -> None:
    """List the furniture of a library."""
    from assemblerl.env.assembly_env import resolve_library

    library = resolve_library(library)  # ASSEMBLERL_LIBRARY too, as the other commands
    try:
        names = list_furniture(library)
    except (AssemblerlError, FileNotFoundError) as exc:
        _fail(exc)
    where = str(library) if library else "procedural library (embedded default)"
    if not names:
        console.print(f"0 furniture in {escape(where)} (no *.xml files in the folder)")
        return
    console.print(f"{len(names)} furniture in {escape(where)}:")
    for name in names:
        console.print(f"  {escape(name)}")


@library_app.command("show")
def library_show(
    name: Annotated[
        str, typer.Argument(help="Furniture name (or path to an XML file).")
    ] = DEFAULT_FURNITURE,
    library: LibraryOpt = None,
    sites_per_part: SitesOpt = DEFAULT_SITES_PER_PART,
    count: Annotated[bool, typer.Option(help="Count correct sequences exhaustively.")] = True,
    count_limit: Annotated[
        float, typer.Option(help="Seconds the exhaustive count may take (0: no limit).")
    ] = 120.0,
    seed: Annotated[
        str | None,
        typer.Option(
            help="Seed part (name or index); default: the paper preset's, else the part "
            "with the largest surface area."
        ),
    ] = None,
) -> None:
    """Parts, sites per part, seed and combinatorial complexity of one furniture."""
    import time

    from assemblerl.complexity import CountTimeLimitError, count_correct_sequences, n_sequences
    from assemblerl.groundtruth import GroundTruth, GroundTruthConfig
    from assemblerl.presets import with_preset_seed
    from assemblerl.sitecheck import check_label_assembly

    if not count_limit >= 0:  # also NaN
        _fail(f"--count-limit must be a number of seconds >= 0 (0: no limit), got {count_limit}")
    furniture = _load(name, library, sites_per_part)
    if seed is None:
        furniture = with_preset_seed(furniture)
    else:
        try:
            furniture = furniture.with_seed(_seed_value(seed))
        except AssemblerlError as exc:
            _fail(exc)
    truth = GroundTruth(furniture)
    table = Table(title=f"{furniture.name} ({furniture.n_parts} parts)")
    for col in ("#", "part", "real sites", "fake sites", "area m2", "size m", "shape class"):
        table.add_column(col)
    for i, part in enumerate(furniture.parts):
        label = part.name + (" (seed)" if i == furniture.seed else "")
        size = "x".join(f"{v:.2f}" for v in part.extents)
        fake = len(part.sites) - part.n_real_sites
        table.add_row(
            str(i),
            label,
            str(part.n_real_sites),
            str(fake),
            f"{part.area:.4f}",
            size,
            furniture.parts[truth.classes[i]].name,
        )
    console.print(table)
    console.print(
        f"seed part: {furniture.seed_part.name} (symmetries found: {len(truth.seed_symmetries)})"
    )
    console.print(check_label_assembly(furniture, truth).summary(), soft_wrap=True)
    total = n_sequences(furniture.n_parts, furniture.sites_per_part)
    if count:
        # exhaustive: seconds on the paper's furniture, much longer on some others (a
        # part without real sites, placed by its distractors only): say so while it runs
        limit = count_limit or None
        status = "counting correct sequences exhaustively (--no-count skips it"
        status += f", --count-limit {count_limit:g} s)" if limit else ")"
        start = time.perf_counter()
        try:
            with console.status(status):
                result = count_correct_sequences(furniture, truth, time_limit=limit)
                left = None if limit is None else max(limit - (time.perf_counter() - start), 1e-9)
                loose = count_correct_sequences(
                    furniture,
                    GroundTruth(furniture, GroundTruthConfig(symmetry="part")),
                    time_limit=left,
                )
        except CountTimeLimitError as exc:
            console.print(
                f"combinatorial complexity: not counted, the search stopped at {count_limit:g} "
                f"s ({exc.nodes:,} placement nodes built, {exc.placements:,} placements "
                f"tried); --count-limit 0 lets it run to the end\nall action sequences: "
                f"{total:,}",
                soft_wrap=True,
            )
            return
        console.print(
            f"combinatorial complexity: {result.correct:,} / {total:,} correct sequences "
            f"(ratio {result.ratio:.3g})\n  {loose.correct:,} if each part may use its own "
            "seed symmetry (the paper's counting convention)"
        )
        if result.correct == 0:
            # e.g. the IKEA original table_dockstra_0279: each real join is within a few mm
            # at the target poses, but the errors add up along the chain (its base lands
            # 14 mm off, beyond its 10 mm tolerance)
            console.print(
                "  no sequence places every part within the ground truth's tolerance: the "
                "file's site frames do not rebuild its assembled poses closely enough "
                "(errors add up along a chain of joins), so SR_a stays 0 on it",
                soft_wrap=True,
            )
    else:
        console.print(f"all action sequences: {total:,}")


@app.command()
def render(
    name: Annotated[
        str, typer.Argument(help="Furniture name (or path to an XML file).")
    ] = DEFAULT_FURNITURE,
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            "-o",
            help="Picture to write; its suffix picks the format (.png, .jpg, .pdf, .svg ...).",
        ),
    ] = Path("furniture.png"),
    library: LibraryOpt = None,
    sites_per_part: SitesOpt = DEFAULT_SITES_PER_PART,
    sites: Annotated[bool, typer.Option(help="Mark connection sites.")] = True,
) -> None:
    """Picture of the assembled furniture, parts coloured and sites marked."""
    from assemblerl.render import picture_format, render_furniture

    try:
        picture_format(out)  # a bad output path fails before any work
    except AssemblerlError as exc:
        _fail(exc)
    furniture = _load(name, library, sites_per_part)
    try:
        path = render_furniture(furniture, out, show_sites=sites)
    except AssemblerlError as exc:
        _fail(exc)
    except OSError as exc:
        _fail(f"cannot write {str(out)!r}: {exc}")
    console.print(f"wrote {escape(str(path))}")


@app.command("export")
def export(
    name: Annotated[str, typer.Argument(help="Furniture name.")] = DEFAULT_FURNITURE,
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Folder to write the XML + STLs into.")
    ] = Path("."),
    library: LibraryOpt = None,
    sites_per_part: SitesOpt = DEFAULT_SITES_PER_PART,
) -> None:
    """Export a furniture (e.g. a procedural one) to the IKEA XML + STL format."""
    from assemblerl.files import check_output_folder
    from assemblerl.furniture.export import export_mjcf

    try:
        check_output_folder(out)  # a bad output path fails before any work
    except AssemblerlError as exc:
        _fail(exc)
    furniture = _load(name, library, sites_per_part)
    try:
        path = export_mjcf(furniture, out)
    except AssemblerlError as exc:
        _fail(exc)
    except OSError as exc:
        _fail(f"cannot export to {str(out)!r}: {exc}")
    console.print(f"wrote {escape(str(path))}")


@app.command("environment")
def environment(
    threads: Annotated[
        int | None,
        typer.Option(
            "--threads",
            min=1,
            help="PyTorch threads for the float fingerprint \\[default: train's torch_threads].",
        ),
    ] = None,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print the whole record as JSON.")
    ] = False,
) -> None:
    """What a run's environment.json would record here (CPU, PyTorch's kernels, the float
    fingerprint, packages): compare two machines before training on them."""
    import json

    import torch

    from assemblerl.provenance import cpu_label, environment_record
    from assemblerl.training import TrainConfig

    torch.set_num_threads(threads or TrainConfig().torch_threads)  # as a training sets them
    record = environment_record()
    if as_json:
        print(json.dumps(record, indent=2))
        return
    table = Table(show_header=False, box=None)
    packages = ", ".join(f"{k} {v}" for k, v in record["packages"].items() if v)
    variables = ", ".join(f"{k}={v}" for k, v in record["variables"].items()) or "-"
    rows = [
        ("CPU", f"{cpu_label(record['cpu'], record['cpu_id'])}, {record['cpu_count']} cores"),
        ("vector flags", " ".join(record["cpu_vector_flags"] or []) or "-"),
        ("PyTorch kernels", str(record["torch_cpu_capability"])),
        ("threads", f"torch {record['torch_threads']}, numba {record['numba_threads']}"),
        ("float fingerprint", record["float_fingerprint"]),
        ("variables", variables),
        ("source commit", str(record["source_commit"] or "not a git checkout")),
        ("packages", packages),
    ]
    for name, value in rows:
        table.add_row(name, escape(value))
    console.print(table)


app.command("train")(train_command)
app.command("evaluate")(evaluate_command)
app.command("benchmark")(benchmark_command)
app.command("report")(report_command)
app.command("compare")(compare_command)
app.command("assemble")(assemble_command)
library_app.command("plan")(plan_command)
app.command("audit")(audit_command)
app.add_typer(encoder_app, name="encoder")


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    main()

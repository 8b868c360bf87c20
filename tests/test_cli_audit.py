"""``assemblerl audit``: the same counts as :func:`assemblerl.audit.audit_furniture`, a
CSV of every step, and bad input refused before any work."""

from __future__ import annotations

import csv

import pytest
from typer.testing import CliRunner

from assemblerl.audit import audit_furniture, summarize
from assemblerl.cli import app
from assemblerl.cli_audit import STEP_COLUMNS

runner = CliRunner()
ARGS = ["audit", "proc_stool_s1", "--reward", "assemblerl", "--reward", "cor"]
ARGS += ["--orders", "1", "--wrong", "2"]


def test_audit_prints_the_library_counts_and_writes_every_step(tmp_path):
    out = tmp_path / "deep" / "audit.csv"
    result = runner.invoke(app, [*ARGS, "--out", str(out)])
    assert result.exit_code == 0, result.output
    steps = audit_furniture("proc_stool_s1", ["assemblerl", "cor"], "robust", n_orders=1, n_wrong=2)
    for s in summarize("proc_stool_s1", "robust", steps):
        shown = f"{s.accepted}/{s.n_correct} ({s.accepted_share:.0%})"
        rejected = f"{s.rejected}/{s.n_wrong} ({s.rejected_share:.0%})"
        row = next(line for line in result.output.splitlines() if f" {s.reward_name} " in line)
        assert shown in row and rejected in row and ("met" if s.meets_goal else "missed") in row
    with out.open() as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == STEP_COLUMNS and len(rows) == len(steps)
    for row, step in zip(rows, steps, strict=True):
        assert row["reward_name"] == step.reward_name and float(row["reward"]) == step.reward
        assert (
            row["correct"] == str(step.correct) and int(row["incorrectness"]) == step.incorrectness
        )
    assert {r["furniture"] for r in rows} == {"proc_stool_s1"}
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no temp file


def test_audit_of_correct_steps_only():
    # --wrong 0, as audit_furniture takes: no wrong step, its column says so
    args = ["audit", "proc_stool_s1", "--reward", "assemblerl", "--orders", "1", "--wrong", "0"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    row = next(line for line in result.output.splitlines() if " assemblerl " in line)
    assert " - " in row and "nan" not in row


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--reward", "nope"], "unknown reward 'nope'"),
        (["--registration", "bogus"], "unknown registration 'bogus'"),
        (["--orders", "0"], "--orders must be >= 1"),
        (["--wrong", "-1"], "--wrong must be >= 0, got -1"),
        (["--n-points", "0"], "--n-points must be >= 1, got 0"),
        (["lack"], "give the folder of its XMLs"),
        (["proc_nosuch_s0"], "unknown furniture 'proc_nosuch_s0'"),
        # one option, two names: the second was taken for a furniture without a word why
        (
            ["--reward", "assemblerl", "assemblerl-plus"],
            "'assemblerl-plus' is a reward, not a furniture: give each with its own --reward "
            "(e.g. --reward assemblerl --reward assemblerl-plus)",
        ),
        (
            ["--registration", "robust", "official"],
            "'official' is a registration, not a furniture: give each with its own "
            "--registration (e.g. --registration robust --registration official)",
        ),
    ],
)
def test_bad_input_exits_2_before_any_work(tmp_path, monkeypatch, args, fragment):
    monkeypatch.delenv("ASSEMBLERL_LIBRARY", raising=False)
    out = tmp_path / "audit.csv"
    result = runner.invoke(app, ["audit", "proc_stool_s1", *args, "--out", str(out)])
    assert result.exit_code == 2 and fragment in " ".join(result.output.split()), result.output
    assert "Traceback" not in result.output and "reward audit" not in result.output
    assert not out.exists()


def test_an_output_folder_is_refused(tmp_path):
    result = runner.invoke(app, [*ARGS, "--out", str(tmp_path)])
    assert result.exit_code == 2 and "is a folder" in result.output


@pytest.mark.parametrize(
    ("kwargs", "fragment"), [({"n_orders": 0}, "n_orders"), ({"n_wrong": -1}, "n_wrong")]
)
def test_audit_furniture_refuses_counts_it_cannot_audit(kwargs, fragment):
    """n_orders=0 used to end in an IndexError after building the environments."""
    from assemblerl.audit import audit_furniture
    from assemblerl.errors import ArgumentError

    with pytest.raises(ArgumentError, match=fragment):
        audit_furniture("proc_table_s0", ["assemblerl"], **kwargs)

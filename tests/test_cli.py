"""The command line, through typer's test runner."""

from __future__ import annotations

from typer.testing import CliRunner

from assemblerl.cli import app
from conftest import PAPER, needs_shared

runner = CliRunner()


def test_library_list_default():
    result = runner.invoke(app, ["library", "list"])
    assert result.exit_code == 0
    assert "proc_table_s0" in result.output


def test_library_show_default():
    result = runner.invoke(app, ["library", "show"])
    assert result.exit_code == 0, result.output
    assert "576 / 967,458,816" in result.output


@needs_shared
def test_library_show_lack_gives_both_counts_from_the_paper_seed():
    result = runner.invoke(app, ["library", "show", "table_lack_0825", "--library", str(PAPER)])
    assert result.exit_code == 0, result.output
    assert "seed part: 4_part4" in result.output
    assert "1,152 / 967,458,816" in result.output
    assert "9,216 if each part may use its own seed symmetry" in result.output


def test_unknown_name_exits_2():
    result = runner.invoke(app, ["library", "show", "nope"])
    assert result.exit_code == 2
    assert "unknown furniture 'nope'" in result.output


def test_render_and_export(tmp_path):
    out = tmp_path / "t.png"
    result = runner.invoke(app, ["render", "proc_chair_s0", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.stat().st_size > 10_000 and out.read_bytes()[:4] == b"\x89PNG"
    result = runner.invoke(app, ["export", "proc_chair_s0", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["library", "list", "--library", str(tmp_path)])
    assert "proc_chair_s0" in result.output

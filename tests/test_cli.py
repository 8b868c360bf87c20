"""The command line, through typer's test runner."""

from __future__ import annotations

import pytest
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
    assert "label check: the labelled sites place every part within tolerance (worst: " in (
        result.output
    )


@needs_shared
def test_library_show_lack_gives_both_counts_from_the_paper_seed():
    result = runner.invoke(app, ["library", "show", "table_lack_0825", "--library", str(PAPER)])
    assert result.exit_code == 0, result.output
    assert "seed part: 4_part4" in result.output
    assert "1,152 / 967,458,816" in result.output
    assert "9,216 if each part may use its own seed symmetry" in result.output


def test_library_show_stops_counting_at_its_limit():
    result = runner.invoke(app, ["library", "show", "--count-limit", "0.000001"])
    assert result.exit_code == 0, result.output
    assert "combinatorial complexity: not counted, the search stopped at 1e-06 s (" in (
        result.output
    )
    assert "--count-limit 0 lets it run to the end" in result.output
    assert result.output.rstrip().endswith("all action sequences: 967,458,816")
    result = runner.invoke(app, ["library", "show", "--count-limit", "0"])  # no limit
    assert "576 / 967,458,816" in result.output
    for bad in ("-1", "nan"):
        result = runner.invoke(app, ["library", "show", "--count-limit", bad])
        assert result.exit_code == 2 and "--count-limit must be a number of seconds >= 0" in (
            result.output
        )


def test_library_show_says_why_no_sequence_is_correct(tmp_path):
    # a leg whose real site sits 5 cm off its axis: joined by it, the leg stands 5 cm
    # beside every corner, so no sequence places every part (the IKEA original table_dockstra_0279
    # gives the same line: its joins' errors add up to 14 mm at the base)
    assert runner.invoke(app, ["export", "proc_table_s0", "--out", str(tmp_path)]).exit_code == 0
    xml = tmp_path / "proc_table_s0.xml"
    text = xml.read_text()
    site = '<site name="leg-table,0,90,180,270,conn_site1" pos="0.0 0.0 0.217"'
    assert site in text
    xml.write_text(text.replace(site, site.replace("0.0 0.0 0.217", "0.05 0.0 0.217"), 1))
    result = runner.invoke(app, ["library", "show", "proc_table_s0", "--library", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert "combinatorial complexity: 0 / 967,458,816 correct sequences" in result.output
    assert "no sequence places every part within the ground truth's tolerance" in result.output
    assert "label check: joining the labelled sites from the seed places leg1 where" in (
        result.output
    )
    result = runner.invoke(app, ["library", "show"])  # a furniture that can be assembled
    assert "no sequence places" not in result.output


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


def _exits_2(args: list[str], needle: str) -> None:
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit), result.exception  # no traceback
    assert result.output.startswith("error: ") and needle in result.output, result.output


def test_seeds_out_of_range_are_refused_before_any_work(tmp_path):
    bad = "must be a whole number in 0..4294967295"
    out = tmp_path / "runs"
    _exits_2(["train", "--seed", str(2**40), "--steps", "1", "--out", str(out)], bad)
    _exits_2(["train", "--seed", "-1", "--steps", "1", "--out", str(out)], bad)
    assert not out.exists()  # no run directory left behind
    _exits_2(["evaluate", str(tmp_path), "--seed", "-1"], f"--seed {bad}")
    _exits_2(["audit", "proc_table_s0", "--seed", "-1", "--orders", "1"], f"--seed {bad}")
    pretrain = ["encoder", "pretrain", "--out", str(tmp_path / "e" / "w.pt"), "--seed", "-1"]
    _exits_2(pretrain, bad)
    assert not (tmp_path / "e").exists()


def test_train_into_a_file_is_refused(tmp_path):
    afile = tmp_path / "f"
    afile.write_text("keep")
    _exits_2(["train", "--steps", "1", "--out", str(afile)], "is a file, not a folder")
    assert afile.read_text() == "keep"


def test_train_a_paper_name_without_its_folder_says_which_option(tmp_path, monkeypatch):
    monkeypatch.delenv("ASSEMBLERL_LIBRARY", raising=False)
    _exits_2(["train", "lack", "--steps", "1", "--out", str(tmp_path / "r")], "--library")
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("n", ["0", "-10"])
def test_train_n_points_below_one_names_the_setting(tmp_path, n):
    _exits_2(
        ["train", "--n-points", n, "--steps", "1", "--out", str(tmp_path)], "n_points must be >= 1"
    )


@needs_shared
def test_library_commands_read_the_library_variable_as_train_does(monkeypatch):
    monkeypatch.setenv("ASSEMBLERL_LIBRARY", str(PAPER))
    listed = CliRunner().invoke(app, ["library", "list"])
    assert listed.exit_code == 0 and "table_lack_0825" in listed.output
    shown = CliRunner().invoke(app, ["library", "show", "lack", "--no-count"])
    assert shown.exit_code == 0 and "seed part: 4_part4" in shown.output


def test_errors_go_to_stderr_so_that_output_can_be_redirected():
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-m", "assemblerl", "library", "show", "proc_nosuch_s0", "--no-count"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.startswith("error: unknown furniture 'proc_nosuch_s0'")

"""assemblerl.files: atomic writes of one or several files."""

from __future__ import annotations

import os
import stat

import pytest

from assemblerl.files import (
    OutputPathError,
    atomic_path,
    atomic_paths,
    check_output_file,
    shared_mode,
)


def _listing(folder):
    return sorted(p.name for p in folder.iterdir())


def test_atomic_path_replaces_keeps_the_suffix_and_shares_the_file(tmp_path):
    out = tmp_path / "new" / "table.csv"
    with atomic_path(out) as tmp:
        assert tmp.parent == out.parent and tmp.suffix == ".csv" and tmp.name.startswith(".")
        assert not out.exists()  # nothing at the target while the block writes
        tmp.write_text("a,b\n")
    assert out.read_text() == "a,b\n"
    assert out.stat().st_mode & 0o777 == shared_mode()  # not mkstemp's 0600
    assert _listing(out.parent) == ["table.csv"]


def test_several_files_are_all_written_before_any_replaces(tmp_path):
    a, b = tmp_path / "w.pt", tmp_path / "w.json"
    a.write_text("old a")
    b.write_text("old b")
    with atomic_paths(a, b) as (ta, tb):
        ta.write_text("new a")
        assert a.read_text() == "old a"  # the first is not moved before the block ends
        tb.write_text("new b")
    assert (a.read_text(), b.read_text()) == ("new a", "new b")
    assert _listing(tmp_path) == ["w.json", "w.pt"]


def test_an_error_leaves_every_target_and_no_temporary_file(tmp_path):
    a, b = tmp_path / "w.pt", tmp_path / "w.json"
    a.write_text("old a")
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_paths(a, b) as (ta, tb):
            ta.write_text("new a")
            tb.write_text("half")
            raise RuntimeError("disk full")
    assert a.read_text() == "old a" and not b.exists()
    assert _listing(tmp_path) == ["w.pt"]


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs")
def test_a_fifo_or_device_in_the_way_is_refused_not_replaced(tmp_path):
    # os.replace would put a plain file where the FIFO (or /dev/null) was
    fifo = tmp_path / "picture.png"
    os.mkfifo(fifo)
    with pytest.raises(OutputPathError, match="not a regular file"):
        check_output_file(fifo)
    with pytest.raises(OutputPathError, match="not a regular file"):
        with atomic_paths(tmp_path / "other.txt", fifo) as temps:
            for tmp in temps:
                tmp.write_text("x")
    assert stat.S_ISFIFO(fifo.lstat().st_mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["picture.png"]
    with pytest.raises(OutputPathError, match="is a folder"):
        check_output_file(tmp_path)

"""assemblerl.files: atomic writes of one or several files."""

from __future__ import annotations

import errno
import os
import pickle
import stat
from pathlib import Path

import pytest

from assemblerl.files import (
    NoSpaceError,
    OutputPathError,
    atomic_path,
    atomic_paths,
    check_output_file,
    hard_link,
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


def test_shared_mode_follows_the_umask_without_setting_it(tmp_path, monkeypatch):
    import assemblerl.files as files

    old = os.umask(0o027)
    try:
        assert shared_mode() == 0o640 and shared_mode(0o777) == 0o750
        calls = []
        real = os.umask
        monkeypatch.setattr(os, "umask", lambda m: calls.append(m) or real(m))
        assert files._umask() == 0o027
        if Path("/proc/self/status").exists():
            assert calls == []  # read, not set for a moment
    finally:
        os.umask(old)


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


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs Linux's /dev/full")
def test_a_full_disk_is_a_no_space_error_naming_the_file_and_leaves_the_old_one(tmp_path):
    out = tmp_path / "model.zip"
    out.write_text("old")
    with pytest.raises(
        NoSpaceError, match=r"no space left .* to write .*model\.zip \([\d,]+ MB free"
    ):
        with atomic_path(out) as tmp:
            tmp.write_text("new, half")
            with open("/dev/full", "wb") as full:  # a real ENOSPC from the kernel
                full.write(b"x" * 100_000)
                full.flush()
    assert out.read_text() == "old"
    assert _listing(tmp_path) == ["model.zip"]  # no temporary file left


def _torch_on_a_full_disk():
    """What torch.save raised when the grid's disk filled up (session 28): a RuntimeError
    from its zip writer while handling the file object's OSError."""
    try:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    except OSError:  # raised while handling it, as torch does (no "from")
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos")  # noqa: B904


def test_a_full_disk_buried_in_another_error_is_found_and_other_errors_pass(tmp_path):
    a, b = tmp_path / "w.pt", tmp_path / "w.json"
    with pytest.raises(NoSpaceError) as info:
        with atomic_paths(a, b):
            _torch_on_a_full_disk()
    assert info.value.errno == errno.ENOSPC and isinstance(info.value, OSError)
    assert info.value.paths == [str(a), str(b)] and str(a) in str(info.value)
    assert isinstance(info.value.__cause__, RuntimeError)
    assert _listing(tmp_path) == []
    # sent from a grid worker: the same error, message and files
    sent = pickle.loads(pickle.dumps(info.value))
    assert type(sent) is NoSpaceError and str(sent) == str(info.value)
    assert sent.paths == info.value.paths
    with pytest.raises(PermissionError):  # not a full disk: as it was raised
        with atomic_path(a):
            raise PermissionError(errno.EACCES, "denied")


def test_a_hard_link_is_one_file_under_two_names_and_a_rewrite_parts_them(tmp_path):
    best, final = tmp_path / "best.zip", tmp_path / "final.zip"
    best.write_text("policy")
    final.write_text("older policy")
    assert hard_link(best, final)
    assert os.path.samefile(best, final) and final.read_text() == "policy"
    assert _listing(tmp_path) == ["best.zip", "final.zip"]  # no temporary name left
    with atomic_path(best) as tmp:  # a later save of either gets a file of its own
        tmp.write_text("better policy")
    assert (best.read_text(), final.read_text()) == ("better policy", "policy")


def test_where_no_hard_link_can_be_made_the_target_is_left_for_a_copy(tmp_path, monkeypatch):
    best, final = tmp_path / "best.zip", tmp_path / "final.zip"
    best.write_text("policy")
    final.write_text("older policy")

    def no_links(src, dst):  # e.g. a FAT or some network file systems
        raise PermissionError(errno.EPERM, "Operation not permitted", str(dst))

    monkeypatch.setattr(os, "link", no_links)
    assert not hard_link(best, final)
    assert final.read_text() == "older policy" and not os.path.samefile(best, final)
    assert _listing(tmp_path) == ["best.zip", "final.zip"]
    with pytest.raises(OutputPathError, match="is a folder"):
        hard_link(best, tmp_path)

"""Writing results safely: atomic files, output folders checked before any work.

Every file the package writes goes through :func:`atomic_path` or, for files that belong
together, :func:`atomic_paths` (a temporary file in the target's folder, then
``os.replace``), so a reader never sees half a file and a failure leaves the old one;
:func:`hard_link` gives a file a second name the same way.
:func:`folder_problem` says, before any work is done, why a folder cannot take outputs;
:func:`folders_to_make` and :func:`remove_folders` undo the folders a failed write made.
(The standard library has the pieces but not this combination; they are small enough
not to warrant another dependency.)
"""

from __future__ import annotations

import errno
import os
import secrets
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from assemblerl.errors import AssemblerlError


def _umask() -> int:
    """The process's umask. Linux (4.7 and later) shows it in ``/proc/self/status``;
    elsewhere ``os.umask`` can read it only by setting it for a moment, in which a file
    another thread creates gets the wrong mode."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    umask = os.umask(0)
    os.umask(umask)
    return umask


def shared_mode(mode: int = 0o666) -> int:
    """``mode`` under the process's umask (``mkstemp`` makes 0600 files, ``mkdtemp``
    0700 folders; results are for sharing)."""
    return mode & ~_umask()


@contextmanager
def atomic_paths(*paths: str | os.PathLike[str]) -> Iterator[list[Path]]:
    """Temporary paths, one next to each of ``paths`` (same suffix, so writers that pick
    the format from it still do). Once the block has written them all, each is flushed
    to disk, given the permissions the umask gives new files (``mkstemp`` makes 0600) and
    moved onto its target with ``os.replace``, in order: a set of files that belong
    together (weights and their record, a report's tables) is written before any of
    them replaces the old ones. On an error every temporary file is removed; an error
    before the moves (in the block, or a full disk) leaves every target as it was. A
    full disk is a :class:`NoSpaceError` naming the targets, whatever the writer in the
    block raised for it."""
    targets = [Path(p) for p in paths]
    for path in targets:
        _check_replaceable(path)
    temps: list[Path] = []
    try:
        for path in targets:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, name = tempfile.mkstemp(
                dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix
            )
            os.close(fd)
            temps.append(Path(name))
        yield temps
        for tmp in temps:
            with tmp.open("rb") as fh:
                os.fsync(fh.fileno())
            os.chmod(tmp, shared_mode())
        for tmp, path in zip(temps, targets, strict=True):
            os.replace(tmp, path)
        for folder in dict.fromkeys(path.parent for path in targets):
            _fsync_folder(folder)  # the renames themselves survive a crash
    except Exception as exc:
        if disk_full(exc) is None:
            raise
        for tmp in temps:  # before measuring what is free
            tmp.unlink(missing_ok=True)
        raise NoSpaceError(targets) from exc
    finally:
        for tmp in temps:
            tmp.unlink(missing_ok=True)


def _fsync_folder(folder: Path) -> None:
    """Flush a folder's entries to disk (POSIX; a no-op where folders cannot be opened,
    as on Windows)."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems refuse fsync on a folder; the rename stands
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """:func:`atomic_paths` of one file: a temporary path next to ``path`` that replaces
    it once the block has written it; on an error ``path`` is left as it was."""
    with atomic_paths(path) as (tmp,):
        yield tmp


def hard_link(source: str | os.PathLike[str], path: str | os.PathLike[str]) -> bool:
    """Make ``path`` another name of the file ``source`` (a hard link: one copy on disk),
    replacing ``path`` atomically (the link is made under a temporary name first). False,
    with ``path`` as it was, where no link can be made (a file system without hard
    links, another device): the caller then writes its own copy. Files written by
    :func:`atomic_paths` get a new inode each time, so rewriting either name later leaves
    the other as it was."""
    source, path = Path(source), Path(path)
    _check_replaceable(path)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.link")
    try:
        os.link(source, tmp)
    except OSError:
        return False
    try:
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return True


def _check_replaceable(path: Path) -> None:
    """:class:`OutputPathError` unless ``path`` is absent or a regular file: ``os.replace``
    would put a plain file in place of a device or FIFO."""
    if path.exists() and not path.is_file():
        raise OutputPathError(path, _not_a_file(path))


_FULL = (errno.ENOSPC, errno.EDQUOT)


def disk_full(exc: BaseException) -> OSError | None:
    """The "no space left" (or "quota exceeded") :class:`OSError` that ``exc`` is or that
    caused it, else None. Some writers bury it: torch's ``save`` raises a RuntimeError
    ("unexpected pos ...") while handling the OSError of its file object."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and exc.errno in _FULL:
            return exc
        exc = exc.__cause__ or exc.__context__
    return None


class NoSpaceError(AssemblerlError, OSError):
    """Files that could not be written because their device (or the user's quota) is
    full. Names them and what is free; nothing of them was written (the old files, if
    any, are as they were).

    :param paths: the files being written.
    """

    def __init__(self, paths: Iterable[str | os.PathLike[str]], message: str = "") -> None:
        self.paths = [str(p) for p in paths]
        if not message:
            try:
                free = shutil.disk_usage(Path(self.paths[0]).parent).free
                there = f"{free / 1e6:,.0f} MB free there"
            except OSError:
                there = "free space unknown"
            message = (
                f"no space left on the device to write {', '.join(self.paths)} ({there}); "
                "nothing of it was written"
            )
        super().__init__(errno.ENOSPC, message)

    def __str__(self) -> str:  # OSError's would put "[Errno 28]" first
        return str(self.strerror)

    def __reduce__(self):  # picklable as it is (grid workers send it to the main process)
        return (type(self), (self.paths, self.strerror))


class OutputPathError(AssemblerlError, ValueError):
    """An output path that cannot be written as asked: a folder where a file is wanted,
    a file where a folder is wanted, a parent that is a file, an unsupported suffix.

    :param path: the output path at fault.
    :param message: what is wrong with it.
    """

    def __init__(self, path: object, message: str) -> None:
        self.path = str(path)
        self.message = message
        super().__init__(f"output {self.path!r}: {message}")


def blocking_parent(path: Path) -> Path | None:
    """The nearest existing ancestor of ``path`` (a broken link counts) if it is not a
    folder, so that nothing can be made below it; else None."""
    for parent in path.parents:
        if parent.exists() or parent.is_symlink():
            return None if parent.is_dir() else parent
    return None


def check_output_file(path: str | os.PathLike[str]) -> Path:
    """``path`` as a :class:`Path`, if a file can be written there: it is a regular file
    or absent (not a folder, device or FIFO) and none of its existing parents is a file
    (missing ones are created later).

    :raises OutputPathError: naming the path and what is in the way.
    """
    path = Path(path)
    if path.exists() and not path.is_file():
        raise OutputPathError(path, _not_a_file(path))
    _check_parents(path)
    return path


def _not_a_file(path: Path) -> str:
    """What is in the way of writing a file at ``path`` (which exists, not as a regular
    file): a folder, or a device, FIFO or socket, which writing through a temporary
    file would replace rather than write into."""
    if path.is_dir():
        return "is a folder; give a file name"
    return "is not a regular file (a device, FIFO or socket); give a file name"


def check_output_folder(path: str | os.PathLike[str]) -> Path:
    """``path`` as a :class:`Path`, if it is a folder or can be made one.

    :raises OutputPathError: if it is a file or one of its existing parents is.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputPathError(path, "is a file; give a folder to write into")
    _check_parents(path)
    return path


def _check_parents(path: Path) -> None:
    parent = blocking_parent(path)
    if parent is not None:
        raise OutputPathError(path, f"{str(parent)!r} is a file, not a folder")


def folder_problem(folder: Path, files: Iterable[str] = ()) -> str | None:
    """Why ``folder`` cannot take outputs named ``files``, or None: it must be a folder
    in which those names are files or absent, or not exist yet with its nearest existing
    ancestor a folder."""
    if folder.exists():
        if not folder.is_dir():
            return f"{folder}: exists and is not a folder"
        for name in files:
            if (folder / name).exists() and not (folder / name).is_file():
                return f"{folder / name}: exists and is not a file"
        return None
    parent = blocking_parent(folder)
    return None if parent is None else f"{parent}: not a folder, cannot hold {folder}"


def folders_to_make(folder: Path) -> list[Path]:
    """``folder`` and its ancestors that do not exist yet, innermost first (what a
    failed write should remove again, see :func:`remove_folders`)."""
    return [p for p in (folder, *folder.parents) if not p.exists()]


def remove_folders(made: Iterable[Path]) -> None:
    """Remove the folders of :func:`folders_to_make` again, innermost first, stopping at
    the first that is not empty."""
    for path in made:
        if path.is_dir():
            try:
                path.rmdir()
            except OSError:
                break

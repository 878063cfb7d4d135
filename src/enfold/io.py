"""Atomic writes, in one place: a directory or a file is either complete at its final name or absent there.

    with atomic_directory(final) as partial:   # partial is `<final>.incomplete/`, created afresh
        ...write files into partial...
    # on leaving: every file and directory under partial fsynced, partial renamed to final, the parent fsynced

An exception inside the block removes the partial directory (or, with ``keep_on_error=True``, leaves it, with the
reason written into its ``marker`` file when one is named), and nothing ever appears at ``final``. A kill at any
moment leaves at most a `<final>.incomplete` that readers never take for the real thing; the next write removes it
first. Writers whose begin and end lie in different methods (the dataset writer) use the object's ``begin()``,
``commit()`` and ``abort()`` directly.

`atomic_file(path)` is the same for one file (a hidden sibling, fsynced, then `os.replace`), and `write_text_atomic`
the common case of it.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

INCOMPLETE_SUFFIX = ".incomplete"


def fsync_path(path: str | Path) -> None:
    """fsync one file or directory (a directory's fsync makes the names in it durable)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(root: str | Path) -> None:
    """fsync every file and directory under `root`, deepest first, then `root` itself."""
    root = Path(root)
    for path in sorted(root.rglob("*"), key=lambda p: len(p.parts), reverse=True):
        if not path.is_symlink():
            fsync_path(path)
    fsync_path(root)


def partial_path(final: str | Path) -> Path:
    """Where `atomic_directory(final)` writes: `<final>.incomplete`."""
    final = Path(final)
    return final.with_name(final.name + INCOMPLETE_SUFFIX)


class AtomicDirectory:
    """A directory written under `<final>.incomplete` and renamed to `final` only when complete (see the module)."""

    def __init__(
        self, final: str | Path, *, replace: bool = False, keep_on_error: bool = False, marker: str | None = None
    ):
        self.final = Path(final)
        self.partial = partial_path(self.final)
        self.replace, self.keep_on_error, self.marker = replace, keep_on_error, marker

    def begin(self) -> Path:
        """Create the partial directory afresh (a leftover of an interrupted write is removed, never mixed in)."""
        if self.final.exists() and not self.replace:
            raise FileExistsError(f"{self.final} already exists; remove it or choose another output")
        if self.partial.exists():
            shutil.rmtree(self.partial)
        self.partial.mkdir(parents=True)
        if self.marker is not None:
            (self.partial / self.marker).write_text("being written; only a completed write removes this file\n")
        return self.partial

    def commit(self) -> Path:
        """fsync everything, then move the partial directory to `final` in one rename (an existing `final` is
        replaced when `replace`; it is moved aside first, so a kill in between leaves it at `<final>.old`)."""
        if self.marker is not None:
            (self.partial / self.marker).unlink(missing_ok=True)
        fsync_tree(self.partial)
        old = self.final.with_name(self.final.name + ".old")
        if self.final.exists():
            if not self.replace:
                raise FileExistsError(
                    f"{self.final} appeared while it was being written; the result is left in {self.partial}"
                )
            shutil.rmtree(old, ignore_errors=True)
            os.rename(self.final, old)
        os.rename(self.partial, self.final)
        fsync_path(self.final.parent)
        shutil.rmtree(old, ignore_errors=True)
        return self.final

    def abort(self, reason: str) -> None:
        """The write failed: remove the partial directory, or keep it and say why in its marker."""
        if not self.keep_on_error:
            shutil.rmtree(self.partial, ignore_errors=True)
        elif self.marker is not None and self.partial.is_dir():
            (self.partial / self.marker).write_text(f"incomplete: {reason}\n")

    def __enter__(self) -> Path:
        return self.begin()

    def __exit__(self, kind, err, tb) -> None:
        if kind is None:
            self.commit()
        else:
            self.abort(f"{kind.__name__}: {err}")


def atomic_directory(
    final: str | Path, *, replace: bool = False, keep_on_error: bool = False, marker: str | None = None
) -> AtomicDirectory:
    """`with atomic_directory(final) as partial:` writes a directory atomically (see the module)."""
    return AtomicDirectory(final, replace=replace, keep_on_error=keep_on_error, marker=marker)


@contextlib.contextmanager
def atomic_file(path: str | Path) -> Iterator[Path]:
    """Yield a hidden sibling of `path` (same suffix) to write; on success it is fsynced and replaces `path`, on an
    exception it is removed and `path` is untouched."""
    path = Path(path)
    partial = path.with_name(f".{path.stem}.{os.getpid()}.partial{path.suffix}")
    try:
        yield partial
        fsync_path(partial)
        os.replace(partial, path)
        fsync_path(path.parent)
    finally:
        if partial.exists():
            partial.unlink()


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_file(path) as partial:
        partial.write_text(text)


# --- one writer per directory -------------------------------------------------------------------------------------

LOCK_NAME = ".lock"


class DirectoryLocked(RuntimeError):
    """Another live process writes the directory; the message names it (pid, host, command, since when)."""


class DirectoryLock:
    """An advisory, exclusive lock on a lock file, held by an open file descriptor (`fcntl.flock`).

    The kernel drops the lock when the holder's process ends, however it ends (SIGKILL included), so a dead holder
    never keeps it; the file's contents (pid, host, start time, command) are only there to name a live holder. A
    clean release removes the file; one left by a killed holder is simply locked again by the next writer.
    """

    def __init__(self, path: str | Path, what: str | None = None):
        self.path = Path(path)
        self.what = what or str(self.path.parent)
        self._fd: int | None = None

    def acquire(self) -> DirectoryLock:
        import fcntl
        import json
        import socket
        import sys
        import time

        self.path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise DirectoryLocked(
                    f"{self.what} is in use by {self._holder()}; wait for it to end or choose another output"
                ) from None
            # the file may have been removed (a release) between our open and our lock: lock the one at the path
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        record = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "command": " ".join(sys.argv),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
        self._fd = fd
        return self

    def _holder(self) -> str:
        import json

        try:
            record = json.loads(self.path.read_text())
            return f"pid {record['pid']} on host {record['host']} (`{record['command']}`, since {record['started']})"
        except (OSError, ValueError, KeyError):
            return f"another process (its lock file {self.path} does not say which)"

    def release(self) -> None:
        if self._fd is None:
            return
        self.path.unlink(missing_ok=True)  # while still locked: nobody can be holding the file we remove
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> DirectoryLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def lock_directory(directory: str | Path) -> DirectoryLock:
    """`with lock_directory(run_dir):` - the one writer of `run_dir` (lock file `run_dir/.lock`)."""
    directory = Path(directory)
    return DirectoryLock(directory / LOCK_NAME, str(directory))


def lock_output(output: str | Path) -> DirectoryLock:
    """The lock of an output that is written elsewhere and renamed into place (a dataset: `<output>.incomplete`
    until complete): a sibling lock file `<output>.lock`, since the directory itself does not exist yet."""
    output = Path(output)
    return DirectoryLock(output.with_name(output.name + LOCK_NAME), str(output))

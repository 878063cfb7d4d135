"""A spawned trainer ends with its parent (a SIGTERM'd demo or study leaves no orphan training on)."""

from __future__ import annotations

import multiprocessing
import os
import signal
import time
from pathlib import Path

import pytest

from enfold.child import exit_with_parent


def _sleeping_child(pid_file: str, watch: bool) -> None:
    if watch:
        exit_with_parent()
    Path(pid_file).write_text(str(os.getpid()))  # set up (its imports can take seconds on a loaded machine)
    time.sleep(120)  # a long training run that never hears from its parent


def _parent(pid_file: str, watch: bool) -> None:
    child = multiprocessing.get_context("spawn").Process(target=_sleeping_child, args=(pid_file, watch))
    child.start()
    child.join()


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"  # a zombie has ended: only its exit status is left to collect


def _orphan_after_parent_killed(tmp_path: Path, watch: bool) -> tuple[int, bool]:
    pid_file = tmp_path / "child.pid"
    parent = multiprocessing.get_context("spawn").Process(target=_parent, args=(str(pid_file), watch))
    parent.start()
    deadline = time.monotonic() + 120
    while not pid_file.is_file() or not pid_file.read_text():
        assert time.monotonic() < deadline, "the child never started"
        time.sleep(0.1)
    child = int(pid_file.read_text())
    os.kill(parent.pid, signal.SIGKILL)
    parent.join()
    deadline = time.monotonic() + 10
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.1)
    return child, _alive(child)


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads process states from /proc")
def test_spawned_child_ends_when_its_parent_is_killed(tmp_path):
    child, alive = _orphan_after_parent_killed(tmp_path, watch=True)
    assert not alive, f"child {child} still runs 10 s after its parent was killed"


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads process states from /proc")
def test_without_the_watch_the_orphan_runs_on(tmp_path):
    """What the watch prevents (and that the test above can fail)."""
    child, alive = _orphan_after_parent_killed(tmp_path, watch=False)
    try:
        assert alive, "the unwatched child ended by itself: the test above proves nothing here"
    finally:
        if alive:
            os.kill(child, signal.SIGKILL)


def test_not_a_child_watches_nothing():
    assert exit_with_parent() is None

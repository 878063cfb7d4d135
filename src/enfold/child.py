"""Set-up of the spawned processes that train beside others (the demo's action-only lane, `enfold study --parallel`).

A child that trains for half an hour hears nothing from its parent until it ends. Killed with SIGTERM (`kill`, a
job scheduler), the parent dies alone and the child would train on, an orphan: using a core, and writing the run
directory that a resumed demo or study trains again. `start_child` makes the child end with its parent.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import os
import threading

PARENT_GONE_EXIT_CODE = 3


def start_child(threads: int = 1) -> None:
    """In a spawned child: `threads` torch threads, and end this process as soon as its parent ends."""
    import torch

    torch.set_num_threads(threads)
    exit_with_parent()


def exit_with_parent() -> threading.Thread | None:
    """A daemon thread that ends this process (its last checkpoint stays for a resume) once the parent is gone.

    Returns the thread, or None where this process is not a multiprocessing child (nothing to watch)."""
    parent = multiprocessing.parent_process()
    if parent is None:
        return None

    def watch() -> None:
        multiprocessing.connection.wait([parent.sentinel])  # ready when the parent process has ended
        os._exit(PARENT_GONE_EXIT_CODE)  # no clean-up: what is on disk is what a resume reads

    thread = threading.Thread(target=watch, name="enfold-exit-with-parent", daemon=True)
    thread.start()
    return thread

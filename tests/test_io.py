"""enfold.io: the one atomic-write helper (directories and files)."""

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import pytest

from enfold import io
from enfold.io import DirectoryLocked, atomic_directory, atomic_file, lock_directory, write_text_atomic

# enfold.io on its own, without the package's imports (torch, diffusers: seconds), for the helper processes
_IMPORT_IO = (
    "import importlib.util; "
    f"spec = importlib.util.spec_from_file_location('enfold_io', {io.__file__!r}); "
    "io = importlib.util.module_from_spec(spec); spec.loader.exec_module(io)"
)


def test_a_completed_directory_appears_whole_and_fsynced(tmp_path, monkeypatch):
    synced = []
    original = io.fsync_path
    monkeypatch.setattr(io, "fsync_path", lambda p: (synced.append(os.fspath(p)), original(p)))
    final = tmp_path / "out"
    with atomic_directory(final) as partial:
        assert partial == tmp_path / "out.incomplete" and partial.is_dir() and not final.exists()
        (partial / "sub").mkdir()
        (partial / "sub" / "a.txt").write_text("a")
    assert (final / "sub" / "a.txt").read_text() == "a" and not partial.exists()
    # every file and directory of the tree, the tree itself and its parent (the rename) were fsynced
    names = {os.path.basename(p) for p in synced}
    assert {"a.txt", "sub", "out.incomplete"} <= names and os.fspath(tmp_path) == synced[-1]


def test_a_failed_write_leaves_nothing_or_a_marked_partial(tmp_path):
    with pytest.raises(ZeroDivisionError), atomic_directory(tmp_path / "gone") as partial:
        (partial / "x").write_text("x")
        1 / 0  # noqa: B018
    assert not (tmp_path / "gone").exists() and not (tmp_path / "gone.incomplete").exists()

    with pytest.raises(ValueError), atomic_directory(tmp_path / "kept", keep_on_error=True, marker="WHY") as partial:
        assert (partial / "WHY").read_text().startswith("being written")
        raise ValueError("bad frame 3")
    assert not (tmp_path / "kept").exists()
    assert (tmp_path / "kept.incomplete" / "WHY").read_text() == "incomplete: ValueError: bad frame 3\n"


def test_existing_final_is_refused_or_replaced_whole(tmp_path):
    final = tmp_path / "out"
    final.mkdir()
    (final / "old.txt").write_text("old")
    with pytest.raises(FileExistsError, match="already exists"), atomic_directory(final):
        pass
    assert (final / "old.txt").exists()
    with atomic_directory(final, replace=True) as partial:
        (partial / "new.txt").write_text("new")
    assert sorted(p.name for p in final.iterdir()) == ["new.txt"]
    assert not (tmp_path / "out.old").exists()


def test_a_leftover_partial_is_never_mixed_into_the_next_write(tmp_path):
    leftover = tmp_path / "out.incomplete"
    leftover.mkdir()
    (leftover / "stale.bin").write_bytes(b"torn")
    with atomic_directory(tmp_path / "out") as partial:
        (partial / "fresh.bin").write_bytes(b"ok")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["fresh.bin"]


def test_atomic_file_replaces_or_leaves_the_old_file(tmp_path):
    path = tmp_path / "results.json"
    write_text_atomic(path, "one")
    with pytest.raises(RuntimeError), atomic_file(path) as partial:
        assert partial.suffix == ".json" and partial.name.startswith(".results.")
        partial.write_text("half")
        raise RuntimeError("killed")
    assert path.read_text() == "one" and sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]
    write_text_atomic(path, "two")
    assert path.read_text() == "two"


def test_sigkill_midway_leaves_only_the_partial(tmp_path):
    script = textwrap.dedent(f"""
        import time
        from pathlib import Path
        {_IMPORT_IO}
        atomic_directory = io.atomic_directory
        with atomic_directory(Path({str(tmp_path / "out")!r})) as partial:
            (partial / "a").write_text("a")
            print("writing", flush=True)
            time.sleep(30)
    """)
    process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert process.stdout.readline().strip() == "writing"
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert not (tmp_path / "out").exists() and (tmp_path / "out.incomplete" / "a").exists()


# --- one writer per directory ---------------------------------------------------------------------------------------


def _holder(tmp_path, lock_call: str):
    """A process holding a lock (as `enfold train` would) until it is killed."""
    script = textwrap.dedent(f"""
        import time
        {_IMPORT_IO}
        lock_directory, lock_output = io.lock_directory, io.lock_output
        with {lock_call}:
            print("holding", flush=True)
            time.sleep(60)
    """)
    process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, cwd=tmp_path)
    assert process.stdout.readline().strip() == "holding"
    return process


@pytest.mark.parametrize(
    "command, lock_call",
    [
        (["train", "--dataset", "no-such-dataset", "--output", "run"], "lock_directory('run')"),
        (["collect", "--output", "data", "--demos-per-task", "1"], "lock_output('data')"),
        (["eval", "--checkpoint", "no-such-run", "--output", "results"], "lock_directory('results')"),
    ],
)
def test_a_second_writer_is_refused_at_once_naming_the_holder(tmp_path, monkeypatch, capsys, command, lock_call):
    from enfold.cli import main

    holder = _holder(tmp_path, lock_call)
    monkeypatch.chdir(tmp_path)
    try:
        started = time.perf_counter()
        code = main(command)  # this process is the second writer
        took = time.perf_counter() - started
    finally:
        holder.kill()
        holder.wait()
    message = capsys.readouterr().err.strip()
    assert code == 2 and len(message.splitlines()) == 1, message
    output = command[command.index("--output") + 1]
    assert message.startswith(f"enfold {command[0]}: error: {output} is in use by pid {holder.pid} on host ")
    assert f"on host {socket.gethostname()} (`" in message
    assert took < 5  # at once: nothing was loaded or written
    assert not (tmp_path / "run" / "checkpoints").exists() and not (tmp_path / "data.incomplete").exists()


def test_a_killed_holder_does_not_keep_the_lock(tmp_path):
    holder = _holder(tmp_path, "lock_directory('run')")
    with pytest.raises(DirectoryLocked, match=f"pid {holder.pid}"):
        lock_directory(tmp_path / "run").acquire()
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    assert (tmp_path / "run" / ".lock").exists()  # left behind by the killed holder, naming a dead pid
    with lock_directory(tmp_path / "run") as lock:
        assert json.loads(lock.path.read_text())["pid"] == os.getpid()
        with pytest.raises(DirectoryLocked, match=f"pid {os.getpid()}"):  # a second holder in this process too
            lock_directory(tmp_path / "run").acquire()
    assert not (tmp_path / "run" / ".lock").exists()  # a clean release removes it

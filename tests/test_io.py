"""enfold.io: the one atomic-write helper (directories and files)."""

import os
import signal
import subprocess
import sys
import textwrap

import pytest

from enfold import io
from enfold.io import atomic_directory, atomic_file, write_text_atomic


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
        from enfold.io import atomic_directory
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

"""The episode log of an evaluation: each finished episode made durable as it comes in, so a rerun resumes.

    OUTPUT/episodes.jsonl    line 1: {"identity": {...}}, then one EpisodeRecord per line, appended and fsynced

The identity is what fixes every episode's outcome: a digest of the control export's files, the benchmark and its
environment settings, the replanning, the step limit, the device, the videos asked for and every task's episode
seeds. A rerun of `enfold eval` into the same output with the same identity keeps the episodes already finished
(same seeds, so the same outcomes) and runs only the rest; a different identity is refused, naming what differs.
A kill can tear only the last line; it is dropped (that episode runs again).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ..io import write_text_atomic
from .rollout import EpisodeRecord, EvalError

EPISODE_LOG = "episodes.jsonl"


def checkpoint_digest(checkpoint: str | Path) -> str:
    """sha256 over the names and contents of every file of the control export."""
    root = Path(checkpoint)
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(root)).encode() + b"\0")
        with open(path, "rb") as f:
            while block := f.read(1 << 20):
                digest.update(block)
    return digest.hexdigest()


class EpisodeLog:
    """The finished episodes of one evaluation identity in one output directory (see the module)."""

    def __init__(self, output: str | Path, identity: Mapping[str, Any]) -> None:
        self.path = Path(output) / EPISODE_LOG
        self.identity = json.loads(json.dumps(identity))  # as JSON gives it back
        self.records: dict[tuple[str, int], EpisodeRecord] = {}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists():
            self._read()
        else:
            write_text_atomic(self.path, json.dumps({"identity": self.identity}) + "\n")
        self._file = open(self.path, "a")  # noqa: SIM115 (held open for the evaluation; closed by close())

    def _read(self) -> None:
        data = self.path.read_bytes()
        lines = data.split(b"\n")
        try:
            header = json.loads(lines[0])["identity"]
        except (ValueError, KeyError, TypeError) as err:
            raise EvalError(f"{self.path} is not an episode log ({err}); remove it or choose another --output") from err
        if header != self.identity:
            differ = sorted(k for k in {*header, *self.identity} if header.get(k) != self.identity.get(k))
            raise EvalError(
                f"{self.path.parent} holds episodes of a different evaluation ({', '.join(differ)} differ); "
                f"choose another --output, or remove {self.path} to start over"
            )
        good = len(lines[0]) + 1
        for line in lines[1:-1]:  # the last piece is "" or an unterminated (torn) line
            try:
                record = EpisodeRecord.from_dict(json.loads(line))
            except (ValueError, TypeError):
                break  # a torn last line (a kill while appending): that episode runs again
            if record.video is not None and not Path(record.video).is_file():
                break  # cannot happen (the video is written first), but never keep a record without its video
            self.records[(record.task, record.index)] = record
            good += len(line) + 1
        if good < len(data):
            with open(self.path, "r+b") as f:
                f.truncate(good)
                os.fsync(f.fileno())

    def append(self, record: EpisodeRecord) -> None:
        """Make one finished episode durable (one line, flushed and fsynced) before anything else goes on."""
        self._file.write(json.dumps(record.to_dict()) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())
        self.records[(record.task, record.index)] = record

    def close(self) -> None:
        self._file.close()

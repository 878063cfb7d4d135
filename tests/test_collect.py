"""`enfold collect` on the embedded MetaWorld benchmark: a small real run, and a run killed halfway."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from enfold.cli import main
from enfold.data.lerobot import DatasetError, LeRobotDataset
from enfold.envs.collect import (
    MAX_ATTEMPTS_FACTOR,
    SEEDS_PER_TASK,
    CollectionReport,
    _collect_task,
    _first_round,
)
from enfold.envs.metaworld import MetaWorldConfig, MetaWorldEnv


def test_collect_writes_a_lerobot_dataset_of_expert_demos(tmp_path, capsys):
    out = tmp_path / "mt"
    assert (
        main(
            [
                "collect",
                "--output",
                str(out),
                "--tasks",
                "reach-v3",
                "button-press-topdown-v3",
                "--demos-per-task",
                "2",
                "--workers",
                "2",
                "--resolution",
                "48",
                "64",
            ]
        )
        == 0
    )
    assert "4 demos kept" in capsys.readouterr().out
    ds = LeRobotDataset(out)
    assert ds.num_episodes == 4 and ds.tasks == ["reach the red goal position", "press the button from the top"]
    assert ds.features["observation.images.scene"]["shape"] == [48, 64, 3] and ds.fps == 80
    assert ds.features["observation.state"]["shape"] == [4] and ds.features["action"]["shape"] == [4]
    frames = ds.camera_frames("observation.images.gripper", 3, [0, 5])
    assert frames.shape == (2, 48, 64, 3) and frames.std() > 5  # rendered, not blank
    actions = ds.columns["action"]
    assert np.abs(actions).max() <= 1.0 and actions.std() > 0.05
    sidecar = json.loads((out / "meta/enfold_collection.json").read_text())
    seeds = [e["seed"] for e in sidecar["episodes"]]
    button = 6  # button-press-topdown-v3 is MT10 task 6: its seeds come from its own range
    assert seeds[:2] == [0, 1] and seeds[2:] == [button * SEEDS_PER_TASK, button * SEEDS_PER_TASK + 1]
    assert all(e["first_success"] is not None for e in sidecar["episodes"])
    assert sidecar["demos_kept"] == 4
    # the benchmark's camera and lossless video by default, recorded for evaluation and in LeRobot's info.json
    assert sidecar["env_config"]["scene_fovy"] == 40.0 and sidecar["env_config"]["render_scale"] == 1
    assert sidecar["env_config"]["scene_lookat"] is None  # corner4 as MetaWorld aims it
    assert sidecar["video"] == {"vcodec": "h264", "crf": 0, "pix_fmt": "yuv444p"}
    assert sidecar["action_noise"] == {"std": 0.0, "hold_steps": 4}  # the expert's own actions executed
    assert ds.features["observation.images.scene"]["info"]["video.pix_fmt"] == "yuv444p"
    with MetaWorldEnv("reach-v3", MetaWorldConfig(image_size=(48, 64))) as env:  # what evaluation renders
        rendered = env.reset(seed=0)["views"]
    for view in ("scene", "gripper"):
        decoded = ds.camera_frames(f"observation.images.{view}", 0, [0])[0].astype(int)
        assert np.abs(decoded - rendered[view]).max() <= 2  # only RGB<->YUV rounding (crf 30 4:2:0: up to ~180)
    held = tmp_path / "held"  # each action held for 2 simulator steps: a 40 Hz dataset, the repeat recorded
    assert main(["collect", "--output", str(held), "--tasks", "reach-v3", "--demos-per-task", "1", "--workers", "1",
                 "--resolution", "48", "64", "--action-repeat", "2"]) == 0  # fmt: skip
    assert LeRobotDataset(held).fps == 40
    assert json.loads((held / "meta/enfold_collection.json").read_text())["env_config"]["action_repeat"] == 2
    assert sidecar["env_config"]["action_repeat"] == 1
    assert main(["collect", "--output", str(tmp_path / "other"), "--tasks", "not-a-task"]) == 2
    assert "unknown MetaWorld tasks ['not-a-task']" in capsys.readouterr().err
    assert main(["collect", "--output", str(out), "--tasks", "reach-v3"]) == 2  # refuses to overwrite
    assert "already exists" in capsys.readouterr().err


def test_task_demos_give_named_tasks_their_own_number(tmp_path, capsys):
    out = tmp_path / "mt"
    assert main(["collect", "--output", str(out), "--tasks", "reach-v3", "button-press-topdown-v3",
                 "--demos-per-task", "1", "--task-demos", "button-press-topdown-v3=2", "--workers", "1",
                 "--resolution", "48", "64"]) == 0  # fmt: skip
    sidecar = json.loads((out / "meta/enfold_collection.json").read_text())
    button = 6 * SEEDS_PER_TASK  # the task's seeds start where they would with one number for all
    assert [e["seed"] for e in sidecar["episodes"]] == [0, button, button + 1]
    assert {task: n["kept"] for task, n in sidecar["per_task"].items()} == {"reach-v3": 1, "button-press-topdown-v3": 2}
    assert LeRobotDataset(out).num_episodes == 3
    for words, message in (
        (["--task-demos", "push-v3=2"], "names tasks ['push-v3'] that are not collected"),
        (["--task-demos", "reach-v3=0"], "at least 1 demonstration"),
        (["--task-demos", "reach-v3"], "--task-demos takes TASK=N words (e.g. push-v3=80), got 'reach-v3'"),
    ):
        assert main(["collect", "--output", str(tmp_path / "bad"), "--tasks", "reach-v3", *words]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_killed_collect_leaves_a_marked_incomplete_directory(tmp_path):
    out = tmp_path / "mt"
    command = [
        sys.executable,
        "-m",
        "enfold.cli",
        "collect",
        "--output",
        str(out),
        "--tasks",
        "reach-v3",
        "push-v3",
        "--demos-per-task",
        "3",
        "--workers",
        "1",
    ]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    marker = tmp_path / "mt.incomplete" / "INCOMPLETE"
    deadline = time.monotonic() + 120
    while not marker.exists() and time.monotonic() < deadline:  # the first task is written; the second is running
        time.sleep(0.2)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    assert marker.exists(), "the collection never reached its first write"
    assert not out.exists()
    with pytest.raises(DatasetError, match="incomplete"):
        LeRobotDataset(out)


@dataclasses.dataclass
class _Rollout:  # what `_collect_task` reads of an expert episode
    seed: int
    success: bool

    def __len__(self) -> int:
        return 60


class _PoolFailingOn:
    """A stand-in for the worker pool whose rollouts fail on the given seeds; it records the seeds in queue order."""

    def __init__(self, failing: set[int]) -> None:
        self.failing, self.queued = failing, []

    def imap(self, function, jobs):
        self.queued += [seed for _, seed, *_ in jobs]
        return iter([(_Rollout(seed, seed not in self.failing), 80) for _, seed, *_ in jobs])


class _Bar:
    def update(self, n: int) -> None:
        self.n = n

    def set_postfix(self, **values) -> None:
        self.values = values


def test_failed_demos_are_replaced_by_later_seeds_after_the_queued_rounds():
    push = SEEDS_PER_TASK  # push-v3 is MT10 task 1
    pool = _PoolFailingOn({1, 2, push, *range(push + 3, push + 100)})
    report, rollout = CollectionReport(output="unused"), (MetaWorldConfig(), 0.0)
    rounds = [(task, _first_round(pool, task, 3, 0, rollout)) for task in ("reach-v3", "push-v3")]  # collect, 2 tasks
    assert pool.queued == [0, 1, 2, push, push + 1, push + 2]  # the next task's first round queued before any is read
    kept, attempts = _collect_task(pool, _Bar(), "reach-v3", 3, 0, rollout, report, rounds[0][1])
    assert [episode.seed for episode, _ in kept] == [0, 3, 4] and attempts == 5  # 1 and 2 failed; 3 and 4 replace them
    kept, attempts = _collect_task(pool, _Bar(), "push-v3", 3, 0, rollout, report, rounds[1][1])
    # push fails from its fourth seed on: the replacements stop at MAX_ATTEMPTS_FACTOR x the demos asked for
    assert [episode.seed - push for episode, _ in kept] == [1, 2] and attempts == MAX_ATTEMPTS_FACTOR * 3
    assert pool.queued[-1] == push + MAX_ATTEMPTS_FACTOR * 3 - 1 and report.demos_dropped == 2 + 7
    assert report.dropped[0] == {"task": "reach-v3", "seed": 1, "length": 60}


def test_collection_workers_import_no_model_libraries():
    # each spawned rollout worker imports this module: torch, transformers and diffusers would cost ~10 s of 2 cores
    code = "import sys, enfold.envs.collect; print(sorted({'torch', 'transformers', 'diffusers'} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
    import enfold  # the package's names still resolve, on first use

    assert enfold.Enfold.__name__ == "Enfold" and "tiny" in enfold.PRESETS
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        enfold.nothing  # noqa: B018

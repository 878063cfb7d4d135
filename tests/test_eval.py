"""Closed-loop evaluation: the replanning loop, worker pool (determinism, crash retry), statistics, videos, errors.

One pool run (2 spawned workers, 2 MT10 tasks x 2 episodes of 20 steps, with one worker raising and one dying) is
shared by several tests; the other runs happen in this process (workers=0), where worker start-up costs nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import math
import shutil
from typing import ClassVar

import av
import numpy as np
import pytest
import torch

from conftest import sampled_preset, write_synthetic_dataset
from enfold import Enfold, get_preset
from enfold.data.stats import Normalizer
from enfold.envs.metaworld import MetaWorldConfig
from enfold.eval import closed_loop
from enfold.eval.closed_loop import evaluate
from enfold.eval.pool import FAULT_EXIT_CODE, Fault
from enfold.eval.report import EvalResult, wilson_interval
from enfold.eval.resume import EPISODE_LOG
from enfold.eval.rollout import EpisodeRunner, EvalError, EvalSetupError, check_views, run_episode
from enfold.models.config import ViewLayout

TASKS = ["reach-v3", "push-v3"]
TINY = get_preset("tiny").temporal
STEPS = 20  # per episode: three chunks at tiny's replanning of 8
SHORT = MetaWorldConfig(max_episode_steps=STEPS)


def _export(directory, config, seed: int = 0) -> str:
    """A random control-only export of ``config`` (encoder + action head + normalization stats)."""
    torch.manual_seed(seed)
    Enfold(config, components=("encoder", "action_head")).save_pretrained(directory)
    state, action = config.action_head.state_dim, config.action_head.action_dim

    def stats(dim: int) -> dict:
        return {"mean": np.zeros(dim), "std": np.full(dim, 0.5), "min": -np.ones(dim), "max": np.ones(dim)}

    Normalizer("mean_std", {"observation.state": stats(state), "action": stats(action)}).save(
        directory / "norm_stats.json"
    )
    return str(directory)


@pytest.fixture(scope="module")
def control(tmp_path_factory) -> str:
    return _export(tmp_path_factory.mktemp("run") / "control", sampled_preset())  # seeds change the noise too


@pytest.fixture(scope="module")
def pool_run(control, tmp_path_factory):
    """2 workers; reach-v3 episode 1 raises at step 3 (once), push-v3 episode 1 kills its worker at step 5 (once)."""
    faults = tmp_path_factory.mktemp("faults")
    injected = [
        Fault(("reach-v3", 1), "raise", str(faults / "fault-0"), step=3),
        Fault(("push-v3", 1), "exit", str(faults / "fault-1"), step=5),
    ]
    output = tmp_path_factory.mktemp("eval")
    result = evaluate(
        control,
        tasks=TASKS,
        episodes_per_task=2,
        workers=2,
        env_config=SHORT,
        output=output,
        videos=1,
        progress=False,
        episode_timeout_s=120,
        faults=injected,
    )
    return result, output, faults


def test_tiny_preset_matches_metaworld_defaults():
    config, env = get_preset("tiny"), MetaWorldConfig()
    assert {v.name: (v.height, v.width) for v in config.views} == {name: env.image_size for name in env.views}
    assert (config.action_head.state_dim, config.action_head.action_dim) == (4, 4)


def test_wilson_interval_hand_examples():
    # 8/10 at z = 1.96: centre (0.8 + 0.19207) / 1.38415 = 0.71673, half-width 1.95996 * 0.16001 / 1.38415 = 0.22658
    assert wilson_interval(8, 10) == pytest.approx((0.49016, 0.94331), abs=1e-5)
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.27753), abs=1e-5)  # upper = (z²/n) / (1 + z²/n)
    assert wilson_interval(10, 10) == pytest.approx((0.72247, 1.0), abs=1e-5)
    low, high = wilson_interval(2, 10)
    assert (1 - high, 1 - low) == pytest.approx(wilson_interval(8, 10))
    assert wilson_interval(1, 2, confidence=0.5)[1] - wilson_interval(1, 2, confidence=0.5)[0] < 0.5
    for bad in ((1, 0), (3, 2), (-1, 5)):
        with pytest.raises(ValueError):
            wilson_interval(*bad)


class _ScriptedEnv:
    """Succeeds at step ``succeed_at``; records every action it is given."""

    task, instruction, fps = "fake-v0", "do the thing", 10

    def __init__(self, succeed_at: int | None) -> None:
        self.succeed_at, self.actions, self.steps = succeed_at, [], 0

    def _obs(self) -> dict:
        return {"views": {"cam": np.full((4, 4, 3), self.steps, np.uint8)}, "state": np.zeros(2, np.float32)}

    def reset(self, seed: int) -> dict:
        self.steps, self.actions, self.rendered = 0, [], []
        return self._obs()

    def step(self, action, render=True):
        self.steps += 1
        self.actions.append(np.array(action))
        self.rendered.append(render)
        obs = self._obs() if render else {"views": {}, "state": np.zeros(2, np.float32)}
        return obs, 0.0, False, False, {"success": self.steps == self.succeed_at}

    def close(self) -> None:
        pass


class _CountingPolicy:
    """Chunk c holds actions [c, position]; records the step at which each chunk was predicted."""

    view_shapes: ClassVar[dict] = {"cam": (4, 4)}
    horizon = 32

    def __init__(self) -> None:
        self.observed_steps, self.seeds, self.resets = [], [], 0
        self.last_timing = type("T", (), {"model_ms": 1.0, "total_ms": 2.0})()

    def reseed(self, seed: int) -> None:
        self.seeds.append(seed)

    def reset(self) -> None:
        self.resets += 1

    def infer(self, observation: dict) -> np.ndarray:
        self.observed_steps.append(int(observation["views"]["cam"][0, 0, 0]))
        chunk = len(self.observed_steps) - 1
        return np.stack([np.full(self.horizon, chunk), np.arange(self.horizon)], 1).astype(np.float32)


def test_loop_executes_the_first_k_actions_of_each_chunk_and_stops_at_success():
    env, policy, frames = _ScriptedEnv(succeed_at=23), _CountingPolicy(), []
    record = run_episode(policy, env, seed=1_000_007, replan=10, max_steps=100, frames=frames)
    assert record.success and record.length == 23 and record.chunks == 3 and policy.seeds == [1_000_007]
    assert policy.resets == 1  # the state history starts over with the episode
    assert policy.observed_steps == [0, 10, 20]  # each chunk from the latest observation
    assert [tuple(a) for a in env.actions] == [(c, p) for c in range(3) for p in range(10)][:23]
    assert len(frames) == 24 and [int(f["cam"][0, 0, 0]) for f in frames] == list(range(24))
    assert all(env.rendered)  # a recorded video needs every frame
    assert record.model_ms == [1.0] * 3 and record.wall_ms == [2.0] * 3

    env, policy = _ScriptedEnv(succeed_at=None), _CountingPolicy()
    record = run_episode(policy, env, seed=0, replan=4, max_steps=10)
    assert not record.success and record.length == 10 and policy.observed_steps == [0, 4, 8]
    assert [tuple(a) for a in env.actions][-2:] == [(2, 0), (2, 1)]  # the step limit cuts the last chunk short
    # without a video only the observation after each chunk's last action is rendered (the one the policy reads)
    assert [i + 1 for i, rendered in enumerate(env.rendered) if rendered] == [4, 8]


def test_view_mismatch_names_both_sides():
    with pytest.raises(EvalSetupError, match=r"renders views \{scene: 32x32x3\}.*expects \{scene: 64x64x3"):
        check_views({"views": {"scene": np.zeros((32, 32, 3))}}, {"scene": (64, 64)}, "task 'x'")


def test_pool_results_are_well_formed(pool_run, control):
    result, output, _ = pool_run
    assert result.complete and [(r.task, r.index) for r in result.episodes] == [(t, i) for t in TASKS for i in (0, 1)]
    for record in result.episodes:
        assert record.seed == 1_000_000 + record.index
        assert 1 <= record.length <= STEPS and (record.success or record.length == STEPS)
        assert (
            record.chunks == math.ceil(record.length / TINY.replan_steps) == len(record.model_ms) == len(record.wall_ms)
        )
        assert all(0 < m <= w for m, w in zip(record.model_ms, record.wall_ms, strict=True))
        assert record.worker in (0, 1, 2)
    for task in TASKS:
        summary = result.per_task[task]
        assert summary.episodes == 2 and summary.ci_low <= summary.success_rate <= summary.ci_high
    assert result.overall.episodes == 4 and result.model_ms.chunks == sum(r.chunks for r in result.episodes)
    assert result.steps == sum(r.length for r in result.episodes) and result.steps_per_s > 0
    assert result.episode_steps_per_s == pytest.approx(result.steps / sum(r.episode_s for r in result.episodes))
    assert result.settings["replan"] == TINY.replan_steps and result.settings["max_episode_steps"] == STEPS
    assert result.settings["seeds"] == {t: [1_000_000, 1_000_001] for t in TASKS}
    assert EvalResult.load(output).to_dict() == json.loads(json.dumps(result.to_dict()))
    markdown = (output / "results.md").read_text()
    assert "95% CI (Wilson)" in markdown and all(f"| {t} | " in markdown for t in TASKS) and "**overall**" in markdown


def test_crashed_workers_are_reported_and_retried_once(pool_run):
    result, _, faults = pool_run
    retried = {(f.task, f.index): f.reason for f in result.retries}
    assert set(retried) == {("reach-v3", 1), ("push-v3", 1)}
    assert "injected fault" in retried[("reach-v3", 1)]
    assert f"died (exit code {FAULT_EXIT_CODE})" in retried[("push-v3", 1)]
    attempts = {(r.task, r.index): r.attempts for r in result.episodes}
    assert attempts == {("reach-v3", 0): 1, ("reach-v3", 1): 2, ("push-v3", 0): 1, ("push-v3", 1): 2}
    assert [len((faults / f"fault-{i}").read_text().splitlines()) for i in (0, 1)] == [1, 1]  # each fired once


def test_videos_of_the_first_episode_of_each_task(pool_run):
    result, output, _ = pool_run
    for record in result.episodes:
        if record.index > 0:
            assert record.video is None
            continue
        path = output / "videos" / record.task / f"episode-000-seed-{record.seed}.mp4"
        assert record.video == str(path)
        with av.open(str(path)) as container:
            frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
        assert len(frames) == record.length + 1  # the initial observation, then one per step
        height, width, _ = frames[0].shape
        assert width == 2 * 64 * 4 and height > 64 * 4  # both views side by side, x4, under the banner
        assert (frames[0][: height - 256] > 200).any()  # the instruction is written above the views
    assert not list(output.glob("videos/**/*.partial.mp4"))


def test_same_seeds_give_the_same_episodes_in_process_and_in_workers(pool_run, control):
    pooled = pool_run[0]
    again = evaluate(control, seeds=pooled.seeds(), workers=0, env_config=SHORT, progress=False)
    assert again.outcomes() == pooled.outcomes()  # including the two episodes rerun after a crash
    assert len({digest for *_, digest in pooled.outcomes().values()}) == 4  # different seeds, different rollouts


def test_an_episode_failing_twice_is_an_error_not_a_failure(control, tmp_path):
    result = evaluate(
        control,
        tasks=["reach-v3"],
        episodes_per_task=2,
        workers=0,
        max_episode_steps=10,
        output=tmp_path / "out",
        progress=False,
        faults=[Fault(("reach-v3", 0), "raise", str(tmp_path / "fault-0"), times=2)],
    )
    assert not result.complete and [(f.task, f.index, f.attempt) for f in result.errors] == [("reach-v3", 0, 2)]
    assert [(f.index, f.attempt) for f in result.retries] == [(0, 1)]
    assert [r.index for r in result.episodes] == [1] and result.per_task["reach-v3"].episodes == 1
    assert result.seeds() == {"reach-v3": [1_000_000, 1_000_001]}  # the errored episode keeps its seed
    assert "Incomplete: 1 episodes" in (tmp_path / "out" / "results.md").read_text()


def test_an_interrupted_evaluation_resumes_its_finished_episodes(control, tmp_path, monkeypatch):
    options = dict(tasks=["reach-v3"], episodes_per_task=3, workers=0, max_episode_steps=10, progress=False)
    reference = evaluate(control, **options)
    ran, original = [], EpisodeRunner.run

    def run(self, job, on_step=None):
        if kill_at is not None and len(ran) == kill_at:
            raise KeyboardInterrupt  # the evaluation is interrupted while episode 2 runs
        ran.append(job.index)
        return original(self, job, on_step)

    monkeypatch.setattr(EpisodeRunner, "run", run)
    output, kill_at = tmp_path / "out", 2
    with pytest.raises(KeyboardInterrupt):
        evaluate(control, output=output, videos=1, **options)
    assert not (output / "results.json").exists() and ran == [0, 1]
    log = output / EPISODE_LOG
    with open(log, "a") as f:
        f.write('{"task": "reach-v3", "index": 2, "se')  # a kill while the third line was being appended
    ran, kill_at = [], None
    resumed = evaluate(control, output=output, videos=1, **options)
    assert ran == [2]  # only the unfinished episode ran again, on its own seed
    assert resumed.outcomes() == reference.outcomes() and resumed.settings["resumed_episodes"] == 2
    assert [r.index for r in resumed.episodes] == [0, 1, 2] and EvalResult.load(output).outcomes() == resumed.outcomes()
    assert len(log.read_text().splitlines()) == 4  # the header and three episodes, the torn line gone
    ran = []
    assert evaluate(control, output=output, videos=1, **options).outcomes() == reference.outcomes() and ran == []

    with pytest.raises(EvalError, match=r"holds episodes of a different evaluation \(replan differ\)"):
        evaluate(control, output=output, videos=1, replan=4, **options)
    other = _export(tmp_path / "other", sampled_preset(), seed=1)
    with pytest.raises(EvalError, match=r"\(checkpoint_sha256 differ\)"):
        evaluate(other, output=output, videos=1, **options)


def test_command_line(control, tmp_path, capsys):
    parser = argparse.ArgumentParser()
    closed_loop.add_command(parser.add_subparsers(dest="command"))
    argv = ["eval", "--checkpoint", str(control).removesuffix("/control"), "--tasks", "drawer-close-v3"]
    argv += ["--episodes-per-task", "1", "--max-steps", "10", "--replan", "5", "--workers", "0", "--no-progress"]
    args = parser.parse_args([*argv, "--output", str(tmp_path), "--videos", "1"])
    assert args.func(args) == 0
    saved = EvalResult.load(tmp_path)
    assert saved.settings["checkpoint"] == control and saved.settings["replan"] == 5
    assert [r.chunks for r in saved.episodes] == [math.ceil(saved.episodes[0].length / 5)]
    assert (tmp_path / "videos" / "drawer-close-v3" / "episode-000-seed-1000000.mp4").is_file()
    assert "drawer-close-v3" in capsys.readouterr().out
    rerun = parser.parse_args([*argv, "--output", str(tmp_path / "b"), "--seeds-from", str(tmp_path), "--videos", "0"])
    assert rerun.func(rerun) == 0 and EvalResult.load(tmp_path / "b").outcomes() == saved.outcomes()
    assert saved.settings["sampling_steps"] == get_preset("tiny").action_head.sampling_steps  # the export's own
    coarse = parser.parse_args([*argv, "--output", str(tmp_path / "d"), "--sampling-steps", "2"])
    assert coarse.func(coarse) == 0 and EvalResult.load(tmp_path / "d").settings["sampling_steps"] == 2
    with pytest.raises(ValueError, match="sampling_steps must be an integer >= 1, got 0"):
        evaluate(control, tasks=["reach-v3"], episodes_per_task=1, workers=0, progress=False, sampling_steps=0)

    # --demonstration-seeds: the initial states a collected dataset's episodes started from, below the eval range
    dataset = tmp_path / "demos"
    write_synthetic_dataset(dataset, lengths=(5, 5))
    fit = [*argv, "--output", str(tmp_path / "c"), "--videos", "0", "--demonstration-seeds", str(dataset)]
    with pytest.raises(ValueError, match=r"demos: no meta/enfold_collection\.json"):
        args = parser.parse_args(fit)
        args.func(args)
    record = {"episodes": [{"task": "drawer-close-v3", "seed": 30004}, {"task": "reach-v3", "seed": 7}]}
    (dataset / "meta" / "enfold_collection.json").write_text(json.dumps(record))
    assert closed_loop.demonstration_seeds(dataset) == {"drawer-close-v3": [30004], "reach-v3": [7]}
    args = parser.parse_args(fit)
    assert args.func(args) == 0
    assert [(r.task, r.seed) for r in EvalResult.load(tmp_path / "c").episodes] == [("drawer-close-v3", 30004)]
    both = parser.parse_args([*fit, "--seeds-from", str(tmp_path)])
    with pytest.raises(ValueError, match="pass one"):
        both.func(both)


def test_bad_inputs_are_named(control, tmp_path):
    def run(checkpoint=control, **kwargs):
        kwargs = {"tasks": ["reach-v3"], "episodes_per_task": 1, "workers": 0, "progress": False, **kwargs}
        return evaluate(checkpoint, **kwargs)

    with pytest.raises(ValueError, match=r"unknown metaworld-mt10 tasks \['reach-v2'\]; valid tasks: \['reach-v3'"):
        run(tasks=["reach-v2"])
    with pytest.raises(ValueError, match=f"replan must be within \\[1, {TINY.action_horizon}\\]"):
        run(replan=TINY.action_horizon + 1)
    with pytest.raises(ValueError, match="seeds must be >= 1000000"):
        run(seed=5)
    with pytest.raises(ValueError, match="videos need an output directory"):
        run(videos=1)
    with pytest.raises(EvalSetupError, match=r"renders views .*scene.*32, 32.*expects .*64, 64"):
        run(env_config=MetaWorldConfig(image_size=(32, 32)))
    with pytest.raises(EvalSetupError, match="no such checkpoint directory"):
        run(tmp_path / "nowhere")

    no_stats = tmp_path / "no-stats"
    shutil.copytree(control, no_stats)
    (no_stats / "norm_stats.json").unlink()
    with pytest.raises(EvalSetupError, match=r"cannot load the control export .*no-stats.*norm_stats\.json"):
        run(no_stats)

    tiny = get_preset("tiny")
    other = tiny.replace(
        name="tiny-other",
        views=(ViewLayout("front", 64, 64, 0, 0), ViewLayout("wrist", 64, 64, 0, 64)),
        action_head=dataclasses.replace(tiny.action_head, state_dim=8, action_dim=7),
    )
    other_dir = _export(tmp_path / "other", other)
    with pytest.raises(EvalSetupError, match=r"preset 'tiny-other'\) does not fit metaworld-mt10") as info:
        run(other_dir)
    message = str(info.value)
    assert "['front', 'wrist']" in message and "['scene', 'gripper', 'side']" in message
    assert "state_dim 8 vs metaworld-mt10's 4" in message and "action_dim 7 vs metaworld-mt10's 4" in message

    mixed = tmp_path / "mixed"  # tiny's config.json over the other preset's weights
    shutil.copytree(other_dir, mixed)
    shutil.copy(f"{control}/config.json", mixed / "config.json")
    with pytest.raises(EvalSetupError, match=r"cannot load the control export .*mixed.*does not fit its config\.json"):
        run(mixed)


def test_simulator_that_fails_to_start_names_the_backend(control, monkeypatch):
    from enfold.envs import metaworld
    from enfold.envs.rendering import HeadlessGLError

    monkeypatch.setattr(metaworld, "_GL_ERROR", HeadlessGLError("no headless OpenGL backend for MuJoCo (egl: gone)"))
    with pytest.raises(EvalSetupError, match=r"simulator failed to start for task 'reach-v3' with MuJoCo rendering"):
        evaluate(control, tasks=["reach-v3"], episodes_per_task=1, workers=0, progress=False)


def test_simulator_failure_in_a_worker_stops_the_evaluation(control, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "no-such-backend")  # the spawned worker's `import mujoco` refuses it
    with pytest.raises(EvalSetupError, match=r"MUJOCO_GL='no-such-backend'.*invalid value") as info:
        evaluate(control, tasks=["reach-v3"], episodes_per_task=1, workers=1, env_config=SHORT, progress=False)
    assert "scripts/install_system_deps.sh" in str(info.value)


def test_libero_checks_the_checkpoint_against_its_environment(control):
    if importlib.util.find_spec("enfold.envs.libero") is None:
        with pytest.raises(EvalError, match="--env libero is not available yet"):
            evaluate(control, env="libero", workers=0, progress=False)
        return
    from enfold.envs.libero import libero_missing

    if libero_missing():
        with pytest.raises(EvalSetupError, match="LIBERO simulator is not installed"):
            evaluate(control, env="libero", workers=0, progress=False)
        return
    with pytest.raises(EvalSetupError, match=r"does not fit libero: its views \['scene', 'gripper'\].*'front'") as info:
        evaluate(control, env="libero", tasks=["libero_goal"], workers=0, progress=False)
    assert "state_dim 4 vs libero's 8" in str(info.value) and "action_dim 4 vs libero's 7" in str(info.value)


def test_evaluation_renders_what_the_training_data_showed(control, tmp_path):
    """The export's env_config.json (copied from the dataset's collection record by training) sets the camera."""
    config = get_preset("tiny")
    bench = closed_loop._benchmark("metaworld-mt10", config, control, None, None)
    assert bench.factory.settings["scene_fovy"] == MetaWorldConfig().scene_fovy  # no record: the benchmark's
    recorded = tmp_path / "control"
    shutil.copytree(control, recorded)
    (recorded / "env_config.json").write_text(
        json.dumps(
            {
                "benchmark": "metaworld-mt10",
                "config": {
                    "scene_fovy": None,
                    "scene_lookat": [0, 0.7, 0.1],
                    "render_scale": 2,
                    "views": ["x"],
                    "action_repeat": 2,
                },
            }
        )
    )
    settings = closed_loop._benchmark("metaworld-mt10", config, recorded, 50, None).factory.settings
    assert settings["scene_fovy"] is None and settings["render_scale"] == 2  # as collected
    assert settings["action_repeat"] == 2 and bench.factory.settings["action_repeat"] == 1  # each action held as then
    assert tuple(settings["scene_lookat"]) == (0, 0.7, 0.1)
    assert settings["views"] == ["scene", "gripper"] and settings["max_episode_steps"] == 50  # this run's own
    (recorded / "env_config.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"env_config\.json: not valid JSON"):
        closed_loop._benchmark("metaworld-mt10", config, recorded, None, None)

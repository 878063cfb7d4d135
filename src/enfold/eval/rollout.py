"""Closed-loop rollouts of a control-only policy, in parallel worker processes.

One episode runs the paper's loop: at each replanning step the latest observation and the instruction go through the
encoder and the action head (`ControlPolicy.infer`), which predict a full action chunk; the first ``replan`` actions
are executed, then the policy replans, until the task succeeds, the environment ends the episode, or the step limit.

The loop is written against `ClosedLoopEnv`, the small reset/step interface every embedded benchmark implements
(MetaWorld MT10 here; LIBERO plugs in the same way), so that the pool, the seeding and the retry rules are shared.

Determinism: an episode's initial state is a function of its seed (``env.reset(seed)``) and the action head's noise
is restarted from the same seed (``policy.reseed(seed)``); workers compute with one torch thread. So an episode's
outcome depends on (checkpoint, task, seed) only, not on which worker ran it or on what it ran before.

Crashes (`enfold.eval.pool`, the generic crash-tolerant worker pool): an episode whose worker raises, or whose worker
process dies, is reported and run once more (by a live or a replacement worker). A second failure is recorded as an
error of that episode, never counted as a task failure and never dropped. Set-up failures (the checkpoint does not
load, the simulator does not start, the views do not fit) are not episode failures: they stop the evaluation at once
with the worker's message.
"""

from __future__ import annotations

import hashlib
import logging
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .pool import Fault, JobFailure, SetupError, run_pool

logger = logging.getLogger(__name__)


class EvalError(RuntimeError):
    """An evaluation that cannot run or finish; the message says what to change."""


class EvalSetupError(EvalError, SetupError):
    """A failure that no retry can fix (checkpoint, simulator start, views): stops the evaluation at once."""


@runtime_checkable
class ClosedLoopEnv(Protocol):
    """What the rollout loop needs of an environment (`enfold.envs.metaworld.MetaWorldEnv` is one).

    ``reset(seed)`` returns an observation ``{"views": {name: uint8 (H, W, 3)}, "state": (S,), ...}`` whose initial
    state depends on ``seed`` only; ``step(action, render)`` returns ``(observation, reward, terminated, truncated,
    info)`` with ``info["success"]`` saying whether the task is achieved; with ``render=False`` the observation's
    views may be left out (the loop asks for them only where the policy or a video looks).
    """

    task: str
    instruction: str

    @property
    def fps(self) -> int: ...

    def reset(self, seed: int) -> Mapping[str, Any]: ...

    def step(
        self, action: np.ndarray, render: bool = True
    ) -> tuple[Mapping[str, Any], float, bool, bool, dict[str, Any]]: ...

    def close(self) -> None: ...


EnvFactory = Callable[[str], ClosedLoopEnv]  # task -> env; must pickle (a module-level class instance) for spawn


@dataclass(frozen=True)
class EpisodeJob:
    """One episode to run: ``seed`` fixes the initial state and the policy's noise."""

    task: str
    index: int  # within the task
    seed: int
    record_video: bool = False

    @property
    def key(self) -> tuple[str, int]:
        return self.task, self.index

    @property
    def label(self) -> str:
        return f"{self.task} episode {self.index} (seed {self.seed})"


@dataclass
class EpisodeRecord:
    """The outcome of one episode, as results.json stores it."""

    task: str
    index: int
    seed: int
    success: bool
    length: int  # environment steps executed (the success step included)
    chunks: int  # action chunks predicted
    model_ms: list[float]  # per chunk: encoder + action head
    wall_ms: list[float]  # per chunk: the whole `infer` call (parsing, normalization, clamping included)
    episode_s: float  # wall time of the episode (rendering, stepping and inference)
    action_digest: str  # sha256 of the executed float32 actions: equal digests mean identical rollouts
    attempts: int = 1
    worker: int | None = None
    video: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EpisodeRecord:
        return cls(**data)


@dataclass
class EpisodeFailure:
    """A run of an episode that raised or lost its worker."""

    task: str
    index: int
    seed: int
    attempt: int
    worker: int | None
    reason: str


@dataclass
class RolloutOutcome:
    """Finished episodes, the failures that were retried, and the episodes that failed every attempt."""

    records: list[EpisodeRecord]
    retries: list[EpisodeFailure] = field(default_factory=list)
    errors: list[EpisodeFailure] = field(default_factory=list)
    wall_s: float = 0.0


# --- one episode ------------------------------------------------------------------------------------------------------


def check_views(observation: Mapping[str, Any], view_shapes: Mapping[str, tuple[int, int]], where: str) -> None:
    """The environment renders every view the policy reads, at its resolution; otherwise name both sides."""
    views = observation.get("views", {})
    rendered = {name: tuple(np.shape(image)) for name, image in views.items()}
    wanted = {name: (h, w, 3) for name, (h, w) in view_shapes.items()}
    if any(rendered.get(name) != shape for name, shape in wanted.items()):
        raise EvalSetupError(
            f"{where} renders views {_shapes(rendered)} but the policy expects {_shapes(wanted)} "
            "(names and HxWx3 must match)"
        )


def _shapes(shapes: Mapping[str, tuple[int, ...]]) -> str:
    return "{" + ", ".join(f"{n}: {'x'.join(map(str, s))}" for n, s in shapes.items()) + "}"


def run_episode(
    policy: Any,
    env: ClosedLoopEnv,
    seed: int,
    replan: int,
    max_steps: int,
    frames: list[dict[str, np.ndarray]] | None = None,
    on_step: Callable[[int], None] | None = None,
    index: int = 0,
) -> EpisodeRecord:
    """Roll ``policy`` (a `ControlPolicy`) out in ``env`` from ``seed``; append the views seen to ``frames`` if given.

    ``frames`` gets the initial observation and one observation per executed step (length + 1 in all).
    """
    started = time.perf_counter()
    policy.reseed(seed)
    policy.reset()  # a new episode: no states of the last one in the action head's history
    observation = env.reset(seed)
    view_shapes = policy.view_shapes
    check_views(observation, view_shapes, f"task {env.task!r}")
    if frames is not None:
        frames.append({name: observation["views"][name] for name in view_shapes})
    digest = hashlib.sha256()
    model_ms, wall_ms = [], []
    steps, success, ended = 0, False, False
    while not (success or ended) and steps < max_steps:
        chunk = policy.infer(
            {
                "views": {name: observation["views"][name] for name in view_shapes},
                "state": observation["state"],
                "instruction": env.instruction,
            }
        )
        model_ms.append(policy.last_timing.model_ms)
        wall_ms.append(policy.last_timing.total_ms)
        executed = chunk[:replan]
        for position, action in enumerate(executed):
            action = np.ascontiguousarray(action, dtype=np.float32)
            # the policy sees only the observation after a chunk's last action: render that one (and video frames)
            render = frames is not None or position == len(executed) - 1
            observation, _, terminated, truncated, info = env.step(action, render=render)
            steps += 1
            digest.update(action.tobytes())
            if frames is not None:
                frames.append({name: observation["views"][name] for name in view_shapes})
            if on_step is not None:
                on_step(steps)
            success = bool(info.get("success", False))
            ended = bool(terminated or truncated)
            if success or ended or steps >= max_steps:
                break
    return EpisodeRecord(
        task=env.task,
        index=index,
        seed=seed,
        success=success,
        length=steps,
        chunks=len(model_ms),
        model_ms=model_ms,
        wall_ms=wall_ms,
        episode_s=time.perf_counter() - started,
        action_digest=digest.hexdigest()[:16],
    )


# --- a worker's state: the policy, one environment, the video writer -------------------------------------------------


@dataclass(frozen=True)
class RolloutSettings:
    """Everything a worker needs besides its jobs (pickled once per worker)."""

    checkpoint: str
    env_factory: EnvFactory
    replan: int
    max_steps: int | None  # None: the environment's own limit (its ``max_episode_steps``)
    device: str = "cpu"
    video_dir: str | None = None
    noise_scale: float | None = None  # the action flow's initial noise times this (None: the export's own)
    sampling_steps: int | None = None  # Euler steps of the action flow per chunk (None: the export's own)


def load_policy(
    checkpoint: str | Path, device: str = "cpu", noise_scale: float | None = None, sampling_steps: int | None = None
) -> Any:
    """`ControlPolicy.load`, with the failure named as the checkpoint's."""
    from ..policy import ControlPolicy

    try:
        return ControlPolicy.load(checkpoint, device=device, noise_scale=noise_scale, sampling_steps=sampling_steps)
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise EvalSetupError(f"cannot load the control export {checkpoint}: {err}") from err


def warm_up(policy: Any, instruction: str = "warm up") -> None:
    """One throw-away chunk, so the lazy text encoder load and first-call costs stay out of the latency figures."""
    observation = {
        "views": {name: np.zeros((h, w, 3), np.uint8) for name, (h, w) in policy.view_shapes.items()},
        "state": np.zeros(policy.state_dim, np.float32),
        "instruction": instruction,
    }
    policy.infer(observation)
    policy.reset()


class EpisodeRunner:
    """Runs jobs with one policy, keeping the environment of the last task for the next job."""

    def __init__(self, policy: Any, settings: RolloutSettings, worker: int | None = None) -> None:
        self.policy, self.settings, self.worker = policy, settings, worker
        self.env: ClosedLoopEnv | None = None

    def environment(self, task: str) -> ClosedLoopEnv:
        if self.env is not None and self.env.task == task:
            return self.env
        self.close()
        self.env = self.settings.env_factory(task)  # raises EvalSetupError if the simulator does not start
        return self.env

    def run(self, job: EpisodeJob, on_step: Callable[[int], None] | None = None) -> EpisodeRecord:
        env = self.environment(job.task)
        max_steps = self.settings.max_steps or getattr(env, "max_episode_steps", None)
        if not isinstance(max_steps, int) or max_steps < 1:
            raise EvalSetupError(f"no step limit for {job.task}: give max_episode_steps (the env has none)")
        frames: list[dict[str, np.ndarray]] | None = [] if job.record_video and self.settings.video_dir else None
        try:
            record = run_episode(
                self.policy, env, job.seed, self.settings.replan, max_steps, frames, on_step, job.index
            )
        except BaseException:
            self.close()  # an episode that raised may leave the simulator in any state: build a fresh one
            raise
        record.worker = self.worker
        if frames is not None:
            from .videos import episode_video_path, write_episode_video

            path = episode_video_path(self.settings.video_dir, job.task, job.index, job.seed)
            write_episode_video(path, frames, env.instruction, f"{job.task}  seed {job.seed}", record.success, env.fps)
            record.video = str(path)
        return record

    def close(self) -> None:
        if self.env is not None:
            env, self.env = self.env, None
            try:
                env.close()
            except Exception as err:  # closing a broken simulator must not hide the error that broke it
                logger.warning("closing the %s environment failed: %s", env.task, err)


@contextmanager
def torch_threads(count: int) -> Iterator[None]:
    """Run with ``count`` torch threads (one per worker keeps rollouts bit-reproducible and workers from fighting)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def episode_runner(settings: RolloutSettings, worker: int | None) -> EpisodeRunner:
    """A worker's runner (`enfold.eval.pool`): one torch thread, the policy loaded once and warmed up."""
    import torch

    torch.set_num_threads(1)
    policy = load_policy(settings.checkpoint, settings.device, settings.noise_scale, settings.sampling_steps)
    warm_up(policy)
    return EpisodeRunner(policy, settings, worker)


def _failure(failure: JobFailure) -> EpisodeFailure:
    job = failure.job
    return EpisodeFailure(job.task, job.index, job.seed, failure.attempt, failure.worker, failure.reason)


def run_jobs(
    jobs: Sequence[EpisodeJob],
    settings: RolloutSettings,
    workers: int = 2,
    progress: bool = True,
    description: str = "eval",
    policy: Any | None = None,
    episode_timeout_s: float | None = None,
    faults: Sequence[Fault] = (),
    on_record: Callable[[EpisodeRecord], None] | None = None,
) -> RolloutOutcome:
    """Run every job once (twice if the first attempt fails) in ``workers`` spawned processes, or here if 0.

    With ``workers=0`` the episodes run in this process on ``policy`` (loaded from the checkpoint if None).
    ``episode_timeout_s`` (workers only): a worker whose episode runs longer is killed and the episode retried.
    ``on_record`` is called (in this process) with each finished episode as it comes in; ``faults`` are the tests'
    injected failures (`enfold.eval.pool.Fault`, keyed by (task, index)). Records come back sorted by (task order in
    ``jobs``, index).
    """
    successes = [0]

    def done(job: EpisodeJob, record: EpisodeRecord, attempts: int) -> dict[str, str]:
        record.attempts = attempts
        successes[0] += record.success
        if on_record is not None:
            on_record(record)
        return {"success": f"{successes[0]}"}

    keys = [job.key for job in jobs]
    with torch_threads(1) if workers == 0 else nullcontext():
        local = None
        if workers == 0 and policy is not None:
            local = EpisodeRunner(policy, settings, None)
        try:
            outcome = run_pool(
                jobs,
                episode_runner,
                settings,
                workers,
                local_runner=local,
                progress=progress,
                description=description,
                timeout_s=episode_timeout_s,
                faults=faults,
                on_done=done,
                setup_error=EvalSetupError,
                process_name="enfold-eval",
            )
        finally:
            if local is not None:
                local.close()
    records = [outcome.results[key] for key in keys if key in outcome.results]
    return RolloutOutcome(
        records, [_failure(f) for f in outcome.retries], [_failure(f) for f in outcome.errors], outcome.wall_s
    )

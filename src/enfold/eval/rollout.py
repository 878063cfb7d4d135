"""Closed-loop rollouts of a control-only policy, in parallel worker processes.

One episode runs the paper's loop: at each replanning step the latest observation and the instruction go through the
encoder and the action head (`ControlPolicy.infer`), which predict a full action chunk; the first ``replan`` actions
are executed, then the policy replans, until the task succeeds, the environment ends the episode, or the step limit.

The loop is written against `ClosedLoopEnv`, the small reset/step interface every embedded benchmark implements
(MetaWorld MT10 here; LIBERO plugs in the same way), so that the pool, the seeding and the retry rules are shared.

Determinism: an episode's initial state is a function of its seed (``env.reset(seed)``) and the action head's noise
is restarted from the same seed (``policy.reseed(seed)``); workers compute with one torch thread. So an episode's
outcome depends on (checkpoint, task, seed) only, not on which worker ran it or on what it ran before.

Crashes: an episode whose worker raises, or whose worker process dies, is reported and run once more (by a live or a
replacement worker). A second failure is recorded as an error of that episode, never counted as a task failure and
never dropped. Set-up failures (the checkpoint does not load, the simulator does not start, the views do not fit) are
not episode failures: they stop the evaluation at once with the worker's message.
"""

from __future__ import annotations

import collections
import hashlib
import json
import logging
import multiprocessing
import multiprocessing.connection
import os
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

logger = logging.getLogger(__name__)

# Test hook: a JSON object {"dir": DIR, "faults": [{"task", "index", "mode": "exit"|"raise", "times", "step"}]}.
# In worker processes only, the episode (task, index) raises (mode "raise") or kills its process with os._exit
# ("exit") when it reaches step ``step`` (default 1), for its first ``times`` runs (default 1), counted in DIR.
FAULTS_ENV = "ENFOLD_EVAL_FAULTS"
MAX_ATTEMPTS = 2  # a failed episode is retried once
FAULT_EXIT_CODE = 77
STOP_GRACE_S = 1.0  # how long finished workers get to exit on their own


class EvalError(RuntimeError):
    """An evaluation that cannot run or finish; the message says what to change."""


class EvalSetupError(EvalError):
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
class PoolOutcome:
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


def load_policy(checkpoint: str | Path, device: str = "cpu") -> Any:
    """`ControlPolicy.load`, with the failure named as the checkpoint's."""
    from ..policy import ControlPolicy

    try:
        return ControlPolicy.load(checkpoint, device=device)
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


# --- fault injection (tests) ------------------------------------------------------------------------------------------


def _fault_hook(job: EpisodeJob, in_worker: bool = True) -> Callable[[int], None] | None:
    """The injected fault of ``job``, if FAULTS_ENV names one (in this process only "raise" faults fire)."""
    spec = os.environ.get(FAULTS_ENV)
    if not spec:
        return None
    config = json.loads(spec)
    for number, fault in enumerate(config["faults"]):
        if fault["mode"] not in ("exit", "raise"):
            raise ValueError(f"{FAULTS_ENV}: fault mode must be 'exit' or 'raise', got {fault['mode']!r}")
        if not in_worker and fault["mode"] == "exit":
            continue  # os._exit here would end the caller's process, not a worker
        if fault["task"] == job.task and int(fault["index"]) == job.index:
            return _make_fault(Path(config["dir"]) / f"fault-{number}", fault)
    return None


def _make_fault(counter: Path, fault: Mapping[str, Any]) -> Callable[[int], None]:
    def hook(step: int) -> None:
        if step != int(fault.get("step", 1)):
            return
        fired = len(counter.read_text().splitlines()) if counter.exists() else 0
        if fired >= int(fault.get("times", 1)):
            return
        with open(counter, "a") as f:
            f.write(f"{os.getpid()}\n")
        if fault["mode"] == "exit":
            os._exit(FAULT_EXIT_CODE)
        raise RuntimeError(f"injected fault in {fault['task']} episode {fault['index']} at step {step}")

    return hook


# --- worker processes -------------------------------------------------------------------------------------------------


def _worker_main(worker: int, conn: multiprocessing.connection.Connection, settings: RolloutSettings) -> None:
    """A worker: load the policy once, report ready, then run the jobs it is sent until it gets None."""
    try:
        import torch

        torch.set_num_threads(1)
        policy = load_policy(settings.checkpoint, settings.device)
        warm_up(policy)
    except BaseException as err:
        conn.send(("fatal", _describe(err)))
        return
    runner = EpisodeRunner(policy, settings, worker)
    conn.send(("ready", None))
    try:
        while (job := conn.recv()) is not None:
            try:
                record = runner.run(job, _fault_hook(job))
            except EvalSetupError as err:
                conn.send(("fatal", _describe(err)))
                return
            except Exception as err:
                conn.send(("failed", f"{_describe(err)}\n{traceback.format_exc(limit=-4)}"))
            else:
                conn.send(("done", record))
    except (EOFError, KeyboardInterrupt):  # the parent went away or was interrupted: just stop
        pass
    finally:
        runner.close()


def _describe(err: BaseException) -> str:
    return f"{type(err).__name__}: {err}"


@dataclass
class _Worker:
    id: int
    process: multiprocessing.process.BaseProcess
    conn: multiprocessing.connection.Connection
    ready: bool = False
    job: EpisodeJob | None = None
    job_started: float = 0.0


def run_jobs(
    jobs: Sequence[EpisodeJob],
    settings: RolloutSettings,
    workers: int = 2,
    progress: bool = True,
    description: str = "eval",
    policy: Any | None = None,
    episode_timeout_s: float | None = None,
) -> PoolOutcome:
    """Run every job once (twice if the first attempt fails) in ``workers`` spawned processes, or here if 0.

    With ``workers=0`` the episodes run in this process on ``policy`` (loaded from the checkpoint if None).
    ``episode_timeout_s`` (workers only): a worker whose episode runs longer is killed and the episode retried.
    Records come back sorted by (task order in ``jobs``, index).
    """
    from tqdm.auto import tqdm

    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    keys = [job.key for job in jobs]
    if len(set(keys)) != len(keys):
        raise ValueError("two jobs share a (task, index)")
    started = time.perf_counter()
    bar = tqdm(total=len(jobs), desc=description, unit="episode", disable=not progress, dynamic_ncols=True)
    state = _Schedule(jobs, bar, progress)
    try:
        if workers == 0:
            _run_here(state, settings, policy)
        else:
            _run_pool(state, settings, min(workers, len(jobs)), episode_timeout_s)
    finally:
        bar.close()
    order = {key: position for position, key in enumerate(keys)}
    records = sorted(state.records.values(), key=lambda r: order[(r.task, r.index)])
    return PoolOutcome(records, state.retries, state.errors, time.perf_counter() - started)


class _Schedule:
    """Pending jobs, attempts, and what happened to each; shared by the pool and the in-process runner."""

    def __init__(self, jobs: Sequence[EpisodeJob], bar: Any, progress: bool) -> None:
        self.pending = collections.deque(jobs)
        self.attempts: dict[tuple[str, int], int] = collections.Counter()
        self.records: dict[tuple[str, int], EpisodeRecord] = {}
        self.retries: list[EpisodeFailure] = []
        self.errors: list[EpisodeFailure] = []
        self.bar, self.progress = bar, progress
        self.successes = 0

    def start(self, job: EpisodeJob) -> None:
        self.attempts[job.key] += 1

    def done(self, record: EpisodeRecord) -> None:
        record.attempts = self.attempts[(record.task, record.index)]
        self.records[(record.task, record.index)] = record
        self.successes += record.success
        self.bar.update(1)
        self.bar.set_postfix(success=f"{self.successes}/{len(self.records)}", retried=len(self.retries))

    def failed(self, job: EpisodeJob, worker: int | None, reason: str) -> None:
        attempt = self.attempts[job.key]
        failure = EpisodeFailure(job.task, job.index, job.seed, attempt, worker, reason)
        where = f"worker {worker}" if worker is not None else "the evaluation"
        head = reason.splitlines()[0] if reason else "no reason given"
        if attempt < MAX_ATTEMPTS:
            self.retries.append(failure)
            self.pending.appendleft(job)
            self._say(f"{where} failed on {job.task} episode {job.index} (seed {job.seed}): {head}; retrying it once")
        else:
            self.errors.append(failure)
            self.bar.update(1)
            self._say(
                f"{where} failed again on {job.task} episode {job.index} (seed {job.seed}): {head}; "
                "recorded as an error, not as a task failure"
            )

    def _say(self, message: str) -> None:
        if self.progress:
            self.bar.write(message)
        logger.warning(message)


def _run_here(state: _Schedule, settings: RolloutSettings, policy: Any | None) -> None:
    with torch_threads(1):
        if policy is None:
            policy = load_policy(settings.checkpoint, settings.device)
            warm_up(policy)
        runner = EpisodeRunner(policy, settings, None)
        try:
            while state.pending:
                job = state.pending.popleft()
                state.start(job)
                try:
                    record = runner.run(job, _fault_hook(job, in_worker=False))
                except EvalSetupError:
                    raise
                except Exception as err:
                    state.failed(job, None, f"{_describe(err)}\n{traceback.format_exc(limit=-4)}")
                else:
                    state.done(record)
        finally:
            runner.close()


def _time_left(workers: Mapping[int, _Worker], timeout_s: float | None) -> float | None:
    """Seconds until the first running episode would exceed ``timeout_s`` (None: wait without a limit)."""
    started = [w.job_started for w in workers.values() if w.job is not None]
    if timeout_s is None or not started:
        return None
    return max(0.0, min(started) + timeout_s - time.monotonic())


def _run_pool(state: _Schedule, settings: RolloutSettings, count: int, episode_timeout_s: float | None) -> None:
    context = multiprocessing.get_context("spawn")  # a fresh interpreter and GL context per worker, nothing forked
    workers: dict[int, _Worker] = {}
    next_id = 0

    def spawn() -> None:
        nonlocal next_id
        parent, child = context.Pipe()
        process = context.Process(
            target=_worker_main, args=(next_id, child, settings), name=f"enfold-eval-{next_id}", daemon=True
        )
        process.start()
        child.close()  # so the parent sees EOF when the worker dies
        workers[next_id] = _Worker(next_id, process, parent)
        next_id += 1

    def assign(worker: _Worker) -> None:
        worker.job = None
        if not state.pending:
            return
        job = state.pending.popleft()
        try:
            worker.conn.send(job)
        except OSError:  # the worker is gone; its sentinel reports it, and the job waits for another worker
            state.pending.appendleft(job)
            return
        worker.job, worker.job_started = job, time.monotonic()
        state.start(job)

    def lost(worker: _Worker, reason: str | None = None) -> None:
        """A worker process ended: retry its episode, and replace it while enough work is left for one more."""
        worker.process.join(timeout=5)
        code = worker.process.exitcode
        del workers[worker.id]
        worker.conn.close()
        if not worker.ready:
            raise EvalSetupError(
                f"evaluation worker {worker.id} died while starting (exit code {code}; its stderr is above). Workers "
                "are spawned, so a script that evaluates with workers must call it under `if __name__ == '__main__':`"
            )
        if worker.job is not None:
            state.failed(worker.job, worker.id, reason or f"worker process {worker.id} died (exit code {code})")
        if state.pending and (not workers or len(state.pending) > len(workers)):
            spawn()

    finished = False
    try:
        for _ in range(count):
            spawn()
        while state.pending or any(w.job is not None for w in workers.values()):
            for idle in [w for w in workers.values() if w.ready and w.job is None]:
                assign(idle)  # a retried job may be waiting while a worker sits idle
            waitables = {w.conn: w for w in workers.values()} | {w.process.sentinel: w for w in workers.values()}
            for ready in multiprocessing.connection.wait(list(waitables), _time_left(workers, episode_timeout_s)):
                worker = waitables[ready]
                if worker.id not in workers:
                    continue  # already handled through its other handle
                try:
                    message = worker.conn.recv() if worker.conn.poll() else None
                except (EOFError, OSError):  # the worker's end closed: it exited
                    message = None
                if message is None:
                    lost(worker)
                    continue
                kind, payload = message
                if kind == "fatal":
                    raise EvalSetupError(payload)
                if kind == "ready":
                    worker.ready = True
                elif kind == "done":
                    state.done(payload)
                elif kind == "failed":
                    state.failed(worker.job, worker.id, payload)
                assign(worker)
            if episode_timeout_s is not None:
                for worker in list(workers.values()):
                    if worker.job is not None and time.monotonic() - worker.job_started > episode_timeout_s:
                        worker.process.kill()  # hung (a simulator or GL deadlock): its episode is retried
                        lost(worker, f"worker process {worker.id} killed: episode ran over {episode_timeout_s:g} s")
        finished = True
    finally:
        _stop_workers(list(workers.values()), graceful=finished)


def _stop_workers(workers: Sequence[_Worker], graceful: bool) -> None:
    """Tell the workers to stop and reap them; after an error or an interrupt (or a slow exit), terminate them.

    Every result is in by then, so a worker still tearing its interpreter down has nothing left to lose.
    """
    for worker in workers:
        if graceful:
            with suppress(OSError):
                worker.conn.send(None)
    deadline = time.monotonic() + (STOP_GRACE_S if graceful else 0.0)
    for worker in workers:
        worker.process.join(timeout=max(0.0, deadline - time.monotonic()))
        if worker.process.is_alive():
            worker.process.terminate()
            worker.process.join(timeout=5)
        if worker.process.is_alive():
            worker.process.kill()
            worker.process.join(timeout=5)
        worker.conn.close()

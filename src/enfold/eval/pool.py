"""A crash-tolerant pool of spawned worker processes, generic over what a job is.

Each worker builds its runner once (``make_runner(settings, worker_id)``, a module-level function so that it pickles
for spawn), reports ready, and runs the jobs it is sent one at a time. A job whose run raises, or whose worker process
dies (or runs past ``timeout_s`` and is killed), is reported and run once more, by a live or a replacement worker; a
second failure is recorded as an error of that job, never dropped. A `SetupError` (raised while the runner is built,
or by a run) is no job's fault: it stops the pool at once with the worker's message. ``workers=0`` runs the jobs in
this process on a runner the caller gives.

A job has a ``key`` (unique, hashable) and a ``label`` (how messages name it). A runner has ``run(job, on_step)``
(``on_step(step)`` called as the job advances, which is where tests inject faults) and ``close()``.

Fault injection, for tests only: `Fault` values passed to `run_pool` make a job raise, or kill its worker process
with ``os._exit(FAULT_EXIT_CODE)``, when it reaches a step, for its first ``times`` runs (counted in a file, so across
processes). Nothing here reads the environment.
"""

from __future__ import annotations

import collections
import logging
import multiprocessing
import multiprocessing.connection
import os
import time
import traceback
from collections.abc import Callable, Hashable, Mapping, Sequence
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

logger = logging.getLogger(__name__)

MAX_ATTEMPTS = 2  # a failed job is retried once
FAULT_EXIT_CODE = 77
STOP_GRACE_S = 1.0  # how long finished workers get to exit on their own


class SetupError(RuntimeError):
    """A failure that no retry can fix (the runner cannot be built): stops the pool at once."""


class Job(Protocol):
    @property
    def key(self) -> Hashable: ...

    @property
    def label(self) -> str: ...


class Runner(Protocol):
    def run(self, job: Any, on_step: Callable[[int], None] | None = None) -> Any: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class Fault:
    """Test hook: job ``key`` raises (``mode="raise"``) or kills its worker (``"exit"``) at step ``step``, for its
    first ``times`` runs, counted in the file ``counter``. In the caller's process ``exit`` faults never fire."""

    key: Hashable
    mode: str
    counter: str
    step: int = 1
    times: int = 1

    def __post_init__(self) -> None:
        if self.mode not in ("exit", "raise"):
            raise ValueError(f"fault mode must be 'exit' or 'raise', got {self.mode!r}")

    def hook(self, label: str) -> Callable[[int], None]:
        counter = Path(self.counter)

        def on_step(step: int) -> None:
            if step != self.step:
                return
            fired = len(counter.read_text().splitlines()) if counter.exists() else 0
            if fired >= self.times:
                return
            with open(counter, "a") as f:
                f.write(f"{os.getpid()}\n")
            if self.mode == "exit":
                os._exit(FAULT_EXIT_CODE)
            raise RuntimeError(f"injected fault in {label} at step {step}")

        return on_step


def _fault_hook(faults: Sequence[Fault], job: Job, in_worker: bool) -> Callable[[int], None] | None:
    for fault in faults:
        if fault.key == job.key and (in_worker or fault.mode != "exit"):  # os._exit here would end the caller
            return fault.hook(job.label)
    return None


@dataclass
class JobFailure:
    """A run of a job that raised or lost its worker."""

    job: Any
    attempt: int
    worker: int | None
    reason: str


@dataclass
class PoolOutcome:
    """Each finished job's result (by key, with its attempts), the failures that were retried, and the jobs that
    failed every attempt."""

    results: dict[Hashable, Any]
    attempts: dict[Hashable, int]
    retries: list[JobFailure] = field(default_factory=list)
    errors: list[JobFailure] = field(default_factory=list)
    wall_s: float = 0.0


class _Schedule:
    """Pending jobs, attempts, and what happened to each; shared by the pool and the in-process runner."""

    def __init__(self, jobs: Sequence[Job], bar: Any, progress: bool, on_done: Callable | None) -> None:
        self.pending = collections.deque(jobs)
        self.attempts: dict[Hashable, int] = collections.Counter()
        self.results: dict[Hashable, Any] = {}
        self.retries: list[JobFailure] = []
        self.errors: list[JobFailure] = []
        self.bar, self.progress, self.on_done = bar, progress, on_done

    def start(self, job: Job) -> None:
        self.attempts[job.key] += 1

    def done(self, job: Job, result: Any) -> None:
        self.results[job.key] = result
        postfix = self.on_done(job, result, self.attempts[job.key]) if self.on_done is not None else None
        self.bar.update(1)
        self.bar.set_postfix(**(postfix or {}), retried=len(self.retries))

    def failed(self, job: Job, worker: int | None, reason: str) -> None:
        attempt = self.attempts[job.key]
        failure = JobFailure(job, attempt, worker, reason)
        where = f"worker {worker}" if worker is not None else "the evaluation"
        head = reason.splitlines()[0] if reason else "no reason given"
        if attempt < MAX_ATTEMPTS:
            self.retries.append(failure)
            self.pending.appendleft(job)
            self._say(f"{where} failed on {job.label}: {head}; retrying it once")
        else:
            self.errors.append(failure)
            self.bar.update(1)
            self._say(f"{where} failed again on {job.label}: {head}; recorded as an error, not as a task failure")

    def _say(self, message: str) -> None:
        if self.progress:
            self.bar.write(message)
        logger.warning(message)


def run_pool(
    jobs: Sequence[Job],
    make_runner: Callable[[Any, int | None], Runner],
    settings: Any,
    workers: int = 2,
    *,
    local_runner: Runner | None = None,
    progress: bool = True,
    description: str = "jobs",
    timeout_s: float | None = None,
    faults: Sequence[Fault] = (),
    on_done: Callable[[Job, Any, int], Mapping[str, Any] | None] | None = None,
    setup_error: type[SetupError] = SetupError,
    process_name: str = "enfold-worker",
) -> PoolOutcome:
    """Run every job once (twice if the first attempt fails) in ``workers`` spawned processes, or on
    ``local_runner`` here if 0 (built with ``make_runner(settings, None)`` when not given).

    ``on_done(job, result, attempts)`` is called in this process as each job finishes (it may return the progress
    bar's postfix); ``timeout_s`` (workers only) kills a worker whose job runs longer, and retries the job. A setup
    failure is raised as ``setup_error`` with the worker's message.
    """
    from tqdm.auto import tqdm

    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    keys = [job.key for job in jobs]
    if len(set(keys)) != len(keys):
        raise ValueError("two jobs share a key")
    started = time.perf_counter()
    bar = tqdm(total=len(jobs), desc=description, unit="job", disable=not progress, dynamic_ncols=True)
    state = _Schedule(jobs, bar, progress, on_done)
    try:
        if workers == 0:
            _run_here(state, make_runner, settings, local_runner, tuple(faults))
        elif jobs:
            pool = _Pool(state, make_runner, settings, tuple(faults), setup_error, process_name)
            pool.run(min(workers, len(jobs)), timeout_s)
    finally:
        bar.close()
    return PoolOutcome(state.results, dict(state.attempts), state.retries, state.errors, time.perf_counter() - started)


def _run_here(state: _Schedule, make_runner, settings, runner: Runner | None, faults: tuple[Fault, ...]) -> None:
    owned = runner is None
    if owned:
        runner = make_runner(settings, None)
    try:
        while state.pending:
            job = state.pending.popleft()
            state.start(job)
            try:
                result = runner.run(job, _fault_hook(faults, job, in_worker=False))
            except SetupError:
                raise
            except Exception as err:
                state.failed(job, None, f"{_describe(err)}\n{traceback.format_exc(limit=-4)}")
            else:
                state.done(job, result)
    finally:
        if owned:
            runner.close()


# --- worker processes -------------------------------------------------------------------------------------------------


def _worker_main(
    worker: int, conn: multiprocessing.connection.Connection, make_runner, settings, faults: tuple[Fault, ...]
) -> None:
    """A worker: build the runner once, report ready, then run the jobs it is sent until it gets None."""
    try:
        runner = make_runner(settings, worker)
    except BaseException as err:
        conn.send(("fatal", _describe(err)))
        return
    conn.send(("ready", None))
    try:
        while (job := conn.recv()) is not None:
            try:
                result = runner.run(job, _fault_hook(faults, job, in_worker=True))
            except SetupError as err:
                conn.send(("fatal", _describe(err)))
                return
            except Exception as err:
                conn.send(("failed", f"{_describe(err)}\n{traceback.format_exc(limit=-4)}"))
            else:
                conn.send(("done", result))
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
    job: Any = None
    job_started: float = 0.0


class _Pool:
    def __init__(self, state: _Schedule, make_runner, settings, faults, setup_error, process_name) -> None:
        self.state, self.make_runner, self.settings, self.faults = state, make_runner, settings, faults
        self.setup_error, self.process_name = setup_error, process_name
        self.context = multiprocessing.get_context("spawn")  # a fresh interpreter (and GL context) per worker
        self.workers: dict[int, _Worker] = {}
        self.next_id = 0

    def spawn(self) -> None:
        parent, child = self.context.Pipe()
        process = self.context.Process(
            target=_worker_main,
            args=(self.next_id, child, self.make_runner, self.settings, self.faults),
            name=f"{self.process_name}-{self.next_id}",
            daemon=True,
        )
        process.start()
        child.close()  # so the parent sees EOF when the worker dies
        self.workers[self.next_id] = _Worker(self.next_id, process, parent)
        self.next_id += 1

    def assign(self, worker: _Worker) -> None:
        worker.job = None
        if not self.state.pending:
            return
        job = self.state.pending.popleft()
        try:
            worker.conn.send(job)
        except OSError:  # the worker is gone; its sentinel reports it, and the job waits for another worker
            self.state.pending.appendleft(job)
            return
        worker.job, worker.job_started = job, time.monotonic()
        self.state.start(job)

    def lost(self, worker: _Worker, reason: str | None = None) -> None:
        """A worker process ended: retry its job, and replace it while enough work is left for one more."""
        worker.process.join(timeout=5)
        code = worker.process.exitcode
        del self.workers[worker.id]
        worker.conn.close()
        if not worker.ready:
            raise self.setup_error(
                f"worker {worker.id} died while starting (exit code {code}; its stderr is above). Workers are "
                "spawned, so a script that runs them must call it under `if __name__ == '__main__':`"
            )
        if worker.job is not None:
            self.state.failed(worker.job, worker.id, reason or f"worker process {worker.id} died (exit code {code})")
        if self.state.pending and (not self.workers or len(self.state.pending) > len(self.workers)):
            self.spawn()

    def time_left(self, timeout_s: float | None) -> float | None:
        """Seconds until the first running job would exceed ``timeout_s`` (None: wait without a limit)."""
        started = [w.job_started for w in self.workers.values() if w.job is not None]
        if timeout_s is None or not started:
            return None
        return max(0.0, min(started) + timeout_s - time.monotonic())

    def run(self, count: int, timeout_s: float | None) -> None:
        state, workers = self.state, self.workers
        finished = False
        try:
            for _ in range(count):
                self.spawn()
            while state.pending or any(w.job is not None for w in workers.values()):
                for idle in [w for w in workers.values() if w.ready and w.job is None]:
                    self.assign(idle)  # a retried job may be waiting while a worker sits idle
                waitables = {w.conn: w for w in workers.values()} | {w.process.sentinel: w for w in workers.values()}
                for ready in multiprocessing.connection.wait(list(waitables), self.time_left(timeout_s)):
                    worker = waitables[ready]
                    if worker.id not in workers:
                        continue  # already handled through its other handle
                    try:
                        message = worker.conn.recv() if worker.conn.poll() else None
                    except (EOFError, OSError):  # the worker's end closed: it exited
                        message = None
                    if message is None:
                        self.lost(worker)
                        continue
                    kind, payload = message
                    if kind == "fatal":
                        raise self.setup_error(payload)
                    if kind == "ready":
                        worker.ready = True
                    elif kind == "done":
                        state.done(worker.job, payload)
                    elif kind == "failed":
                        state.failed(worker.job, worker.id, payload)
                    self.assign(worker)
                if timeout_s is not None:
                    for worker in list(workers.values()):
                        if worker.job is not None and time.monotonic() - worker.job_started > timeout_s:
                            worker.process.kill()  # hung (a simulator or GL deadlock): its job is retried
                            self.lost(worker, f"worker process {worker.id} killed: its job ran over {timeout_s:g} s")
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

"""Evaluation statistics and reports: success rates with Wilson intervals, episode lengths, inference latency.

Success is a binomial proportion over few trials (10-50 per task), often near 0 or 1, where the normal-approximation
interval collapses or leaves [0, 1]; the Wilson score interval stays inside [0, 1] and keeps close to its nominal
coverage there, so it is the one reported. `EvalResult` is what `evaluate` returns and what results.json holds.
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..io import write_text_atomic
from .rollout import EpisodeFailure, EpisodeRecord

RESULTS_JSON = "results.json"
RESULTS_MD = "results.md"


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion: ``successes`` out of ``trials``."""
    if trials <= 0:
        raise ValueError(f"a confidence interval needs at least one trial, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must be within [0, {trials}], got {successes}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    z = statistics.NormalDist().inv_cdf(0.5 + confidence / 2)
    p = successes / trials
    denominator = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denominator
    # at p = 0 (or 1) the lower (upper) bound is exactly 0 (1); elsewhere clip the rounding error
    low = max(0.0, centre - half) if successes > 0 else 0.0
    high = min(1.0, centre + half) if successes < trials else 1.0
    return low, high


@dataclass(frozen=True)
class SuccessSummary:
    """Success over a set of episodes; None fields when no episode finished."""

    episodes: int
    successes: int
    success_rate: float | None
    ci_low: float | None
    ci_high: float | None
    mean_length: float | None  # environment steps, over all finished episodes
    mean_length_success: float | None  # over the successful ones: how fast the task gets done

    @classmethod
    def of(cls, records: Sequence[EpisodeRecord]) -> SuccessSummary:
        n, k = len(records), sum(r.success for r in records)
        if n == 0:
            return cls(0, 0, None, None, None, None, None)
        low, high = wilson_interval(k, n)
        won = [r.length for r in records if r.success]
        return cls(
            n,
            k,
            k / n,
            low,
            high,
            float(np.mean([r.length for r in records])),
            float(np.mean(won)) if won else None,
        )


@dataclass(frozen=True)
class LatencySummary:
    """Milliseconds per predicted chunk over every chunk of every episode."""

    chunks: int
    mean: float | None
    median: float | None
    p95: float | None

    @classmethod
    def of(cls, values: Iterable[float]) -> LatencySummary:
        values = np.asarray(list(values), dtype=np.float64)
        if values.size == 0:
            return cls(0, None, None, None)
        return cls(int(values.size), float(values.mean()), float(np.median(values)), float(np.quantile(values, 0.95)))


@dataclass
class EvalResult:
    """A whole evaluation: its settings, every episode, the summaries, and what failed to run."""

    settings: dict[str, Any]
    episodes: list[EpisodeRecord]
    per_task: dict[str, SuccessSummary]
    overall: SuccessSummary
    model_ms: LatencySummary
    wall_ms: LatencySummary
    wall_s: float  # the whole evaluation, worker start-up included
    steps: int
    steps_per_s: float  # environment steps per second of evaluation wall time (all workers together)
    episode_steps_per_s: float  # steps per second of episode time: one worker's rate once started (videos included)
    retries: list[EpisodeFailure] = field(default_factory=list)
    errors: list[EpisodeFailure] = field(default_factory=list)  # episodes that failed every attempt
    output: str | None = None

    @classmethod
    def build(
        cls,
        settings: Mapping[str, Any],
        tasks: Sequence[str],
        episodes: Sequence[EpisodeRecord],
        retries: Sequence[EpisodeFailure],
        errors: Sequence[EpisodeFailure],
        wall_s: float,
        output: str | None = None,
    ) -> EvalResult:
        steps = sum(r.length for r in episodes)
        return cls(
            settings=dict(settings),
            episodes=list(episodes),
            per_task={task: SuccessSummary.of([r for r in episodes if r.task == task]) for task in tasks},
            overall=SuccessSummary.of(episodes),
            model_ms=LatencySummary.of(ms for r in episodes for ms in r.model_ms),
            wall_ms=LatencySummary.of(ms for r in episodes for ms in r.wall_ms),
            wall_s=wall_s,
            steps=steps,
            steps_per_s=steps / wall_s if wall_s > 0 else 0.0,
            episode_steps_per_s=steps / busy if (busy := sum(r.episode_s for r in episodes)) > 0 else 0.0,
            retries=list(retries),
            errors=list(errors),
            output=output,
        )

    @property
    def complete(self) -> bool:
        """Every requested episode finished (none is missing from the success rates)."""
        return not self.errors

    @property
    def success_rate(self) -> float | None:
        return self.overall.success_rate

    def outcomes(self) -> dict[tuple[str, int], tuple[int, bool, int, str]]:
        """(task, index) -> (seed, success, length, action digest): what two runs of the same seeds must share."""
        return {(r.task, r.index): (r.seed, r.success, r.length, r.action_digest) for r in self.episodes}

    def seeds(self) -> dict[str, list[int]]:
        """Task -> episode seeds in index order, to evaluate another policy on the same initial states."""
        by_index: dict[str, dict[int, int]] = {task: {} for task in self.per_task}
        for item in [*self.episodes, *self.errors]:
            by_index.setdefault(item.task, {})[item.index] = item.seed
        return {task: [seeds[i] for i in sorted(seeds)] for task, seeds in by_index.items()}

    def to_dict(self) -> dict[str, Any]:
        return {
            "settings": self.settings,
            "complete": self.complete,
            "overall": asdict(self.overall),
            "per_task": {task: asdict(s) for task, s in self.per_task.items()},
            "latency_ms": {"model": asdict(self.model_ms), "wall": asdict(self.wall_ms)},
            "throughput": {
                "wall_s": self.wall_s,
                "steps": self.steps,
                "steps_per_s": self.steps_per_s,
                "episode_steps_per_s": self.episode_steps_per_s,
            },
            "retries": [asdict(f) for f in self.retries],
            "errors": [asdict(f) for f in self.errors],
            "episodes": [r.to_dict() for r in self.episodes],
            "output": self.output,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EvalResult:
        try:
            return cls(
                settings=dict(data["settings"]),
                episodes=[EpisodeRecord.from_dict(r) for r in data["episodes"]],
                per_task={task: SuccessSummary(**s) for task, s in data["per_task"].items()},
                overall=SuccessSummary(**data["overall"]),
                model_ms=LatencySummary(**data["latency_ms"]["model"]),
                wall_ms=LatencySummary(**data["latency_ms"]["wall"]),
                wall_s=float(data["throughput"]["wall_s"]),
                steps=int(data["throughput"]["steps"]),
                steps_per_s=float(data["throughput"]["steps_per_s"]),
                episode_steps_per_s=float(data["throughput"]["episode_steps_per_s"]),
                retries=[EpisodeFailure(**f) for f in data.get("retries", [])],
                errors=[EpisodeFailure(**f) for f in data.get("errors", [])],
                output=data.get("output"),
            )
        except (KeyError, TypeError) as err:
            raise ValueError(f"not an enfold evaluation result ({type(err).__name__}: {err})") from err

    @classmethod
    def load(cls, path: str | Path) -> EvalResult:
        """Read results.json (or the directory holding it)."""
        path = Path(path)
        if path.is_dir():
            path = path / RESULTS_JSON
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: no evaluation results there") from None
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not valid JSON ({err})") from err
        try:
            return cls.from_dict(data)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from err

    def save(self, directory: str | Path) -> tuple[Path, Path]:
        """Write results.json and results.md into ``directory`` (each atomically)."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        paths = directory / RESULTS_JSON, directory / RESULTS_MD
        write_text_atomic(paths[0], json.dumps(self.to_dict(), indent=2) + "\n")
        write_text_atomic(paths[1], markdown(self))
        return paths


def _percent(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:.1f}%"


def _number(value: float | None, digits: int = 1) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def _row(name: str, s: SuccessSummary) -> str:
    interval = "n/a" if s.ci_low is None else f"[{_percent(s.ci_low)}, {_percent(s.ci_high)}]"
    return (
        f"| {name} | {s.successes}/{s.episodes} | {_percent(s.success_rate)} | {interval} | "
        f"{_number(s.mean_length)} | {_number(s.mean_length_success)} |"
    )


def markdown(result: EvalResult) -> str:
    """results.md: the success table, latency, throughput, and every retry or error."""
    s = result.settings
    lines = [
        f"# Evaluation of `{s.get('checkpoint')}` on {s.get('env')}",
        "",
        f"Preset `{s.get('preset')}`; {s.get('episodes_per_task')} episodes per task, seeds from {s.get('seed')} "
        f"(episode seed = base + index within its task); replanning every {s.get('replan')} of "
        f"{s.get('horizon')} predicted actions; at most {s.get('max_episode_steps')} steps per episode; "
        f"{s.get('workers')} workers; rendering backend {s.get('gl_backend')}.",
        "",
        "| task | successes | success rate | 95% CI (Wilson) | mean length | mean length (successes) |",
        "|---|---|---|---|---|---|",
        *(_row(task, summary) for task, summary in result.per_task.items()),
        _row("**overall**", result.overall),
        "",
        "| inference per chunk | chunks | mean ms | median ms | p95 ms |",
        "|---|---|---|---|---|",
    ]
    for name, latency in (
        ("model (encoder + action head)", result.model_ms),
        ("wall (whole infer call)", result.wall_ms),
    ):
        lines.append(
            f"| {name} | {latency.chunks} | {_number(latency.mean)} | {_number(latency.median)} | "
            f"{_number(latency.p95)} |"
        )
    lines += [
        "",
        f"{result.steps} environment steps in {result.wall_s:.1f} s: {result.steps_per_s:.1f} steps/s "
        f"over all workers, start-up included; {result.episode_steps_per_s:.1f} steps/s per worker while it rolls "
        "out (rendering, stepping, inference, videos).",
    ]
    if result.retries:
        lines += ["", "Retried after a failure (each episode's result is from its successful retry):", ""]
        lines += [f"- {f.task} episode {f.index} (seed {f.seed}): {f.reason.splitlines()[0]}" for f in result.retries]
    if result.errors:
        lines += [
            "",
            f"**Incomplete: {len(result.errors)} episodes failed on every attempt and are not in the rates above:**",
            "",
        ]
        lines += [f"- {f.task} episode {f.index} (seed {f.seed}): {f.reason.splitlines()[0]}" for f in result.errors]
    return "\n".join(lines) + "\n"

"""`enfold compare`: two policies evaluated on the same episodes, compared paired.

    enfold compare --a runs/E-s0/eval runs/E-s1/eval --b runs/AO-s0/eval runs/AO-s1/eval \
        --names Enfold action-only --output runs/compare

Each evaluation is one training seed's `enfold eval` output (its directory or results.json); the i-th of --a is
paired with the i-th of --b. Every evaluation must hold the same episodes (task, episode seed), so both policies
started from the same initial states: the difference A - B then has a 95% interval from a bootstrap that resamples
training seeds and episodes together (the same draws for A and B), far narrower than two separate intervals when the
policies succeed on many of the same episodes. Also given: episodes won and lost (A succeeded and B did not, and the
reverse), the ratio of the mean success rates, and success per task.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from ..io import write_text_atomic
from .report import EvalResult

BOOTSTRAP_RESAMPLES = 2000
Episode = tuple[str, int]  # (task, episode seed)


def paired_bootstrap(
    a: np.ndarray, b: np.ndarray | None = None, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = 0
) -> tuple[float, float, float]:
    """Mean of a - b (or of a) over (training seeds, items) with a 95% interval: training seeds and items are
    resampled with replacement, the same draws for a and b (paired: the same training seed index and episode)."""
    diff = a if b is None else a - b
    if diff.ndim != 2 or diff.size == 0:
        raise ValueError(f"expected a (seeds, items) array, got shape {diff.shape}")
    rng = np.random.default_rng(seed)
    seeds, items = diff.shape
    draws = np.empty(resamples)
    for i in range(resamples):
        s = rng.integers(0, seeds, seeds)
        e = rng.integers(0, items, items)
        draws[i] = diff[np.ix_(s, e)].mean()
    low, high = np.percentile(draws, [2.5, 97.5])
    return float(diff.mean()), float(low), float(high)


def success_rows(results: Sequence[EvalResult], names: Sequence[str]) -> tuple[np.ndarray, list[Episode]]:
    """(evaluations, episodes) 0/1 success, episodes in (task, episode seed) order; every evaluation must hold the
    same episodes, all finished (`names` name the evaluations in the errors)."""
    rows, keys = [], None
    for result, name in zip(results, names, strict=True):
        if result.errors:
            raise ValueError(
                f"{name}: {len(result.errors)} episodes failed every attempt, so its success rate leaves them out; "
                "run its `enfold eval` command again (the same --output resumes) to finish them"
            )
        outcome = {(r.task, int(r.seed)): float(r.success) for r in result.episodes}
        if keys is None:
            keys, first = sorted(outcome), name
        elif sorted(outcome) != keys:
            missing, extra = sorted(set(keys) - set(outcome)), sorted(set(outcome) - set(keys))
            raise ValueError(
                f"{name} was evaluated on other episodes than {first}: {len(missing)} of its episodes missing "
                f"(e.g. {missing[:2]}), {len(extra)} not in {first} (e.g. {extra[:2]}); evaluate both with the same "
                "--episodes-per-task and seeds"
            )
        rows.append([outcome[k] for k in keys])
    return np.asarray(rows), keys or []


@dataclass(frozen=True)
class Comparison:
    """A against B on the same episodes: `a`, `b` are (training seeds, episodes) 0/1 success."""

    names: tuple[str, str]
    sources: tuple[tuple[str, ...], tuple[str, ...]]
    a: np.ndarray
    b: np.ndarray
    episodes: list[Episode]

    @cached_property
    def difference(self) -> tuple[float, float, float]:
        """Mean A - B and its 95% paired interval (fractions, not points); the bootstrap runs once."""
        return paired_bootstrap(self.a, self.b)

    @property
    def won(self) -> int:
        return int(((self.a == 1) & (self.b == 0)).sum())

    @property
    def lost(self) -> int:
        return int(((self.a == 0) & (self.b == 1)).sum())

    @property
    def ratio(self) -> float:
        return float(self.a.mean() / self.b.mean()) if self.b.mean() > 0 else float("inf")

    def tasks(self) -> list[str]:
        return list(dict.fromkeys(task for task, _ in self.episodes))

    def per_task(self) -> dict[str, tuple[float, float]]:
        """Task -> (A's, B's) success, the mean over training seeds and the task's episodes."""
        columns = {task: [i for i, (t, _) in enumerate(self.episodes) if t == task] for task in self.tasks()}
        return {task: (float(self.a[:, c].mean()), float(self.b[:, c].mean())) for task, c in columns.items()}

    def to_dict(self) -> dict:
        mean, low, high = self.difference
        return {
            "names": list(self.names),
            "sources": [list(s) for s in self.sources],
            "episodes": len(self.episodes),
            "success": {n: [float(r.mean()) for r in m] for n, m in zip(self.names, (self.a, self.b), strict=True)},
            "difference": {"mean": mean, "low": low, "high": high},
            "won": self.won,
            "lost": self.lost,
            "ratio": self.ratio,
            "per_task": {task: dict(zip(self.names, rates, strict=True)) for task, rates in self.per_task().items()},
        }


def compare(a: Sequence[str | Path], b: Sequence[str | Path], names: Sequence[str] = ("A", "B")) -> Comparison:
    """Load the evaluations of A and B (one per training seed, paired in order) and line up their episodes."""
    if len(names) != 2 or names[0] == names[1]:
        raise ValueError(f"give two different names, got {list(names)}")
    if not a or not b:
        raise ValueError("compare needs at least one evaluation of each policy (--a and --b)")
    if len(a) != len(b):
        raise ValueError(
            f"paired by training seed: {names[0]} has {len(a)} evaluations, {names[1]} {len(b)}; give as many of "
            "each (the i-th of --a is paired with the i-th of --b)"
        )
    paths = [str(p) for p in (*a, *b)]
    matrix, episodes = success_rows([EvalResult.load(p) for p in paths], paths)
    sources = (tuple(paths[: len(a)]), tuple(paths[len(a) :]))
    return Comparison((names[0], names[1]), sources, matrix[: len(a)], matrix[len(a) :], episodes)


def markdown(c: Comparison) -> str:
    (na, nb), (mean, low, high) = c.names, c.difference
    seeds = c.a.shape[0]
    lines = [f"# {na} vs {nb}", ""]
    lines.append(
        f"{seeds} training seed{'s' if seeds > 1 else ''} each, paired in order; {len(c.episodes)} episodes, the same "
        "for every evaluation. Intervals: 95%, bootstrap over training seeds and episodes."
    )
    lines += ["", "| policy | " + " | ".join(f"seed {i}" for i in range(seeds)) + " | success |"]
    lines.append("|---|" + "---|" * (seeds + 1))
    for name, m in zip(c.names, (c.a, c.b), strict=True):
        overall = paired_bootstrap(m)
        cells = " | ".join(f"{100 * r.mean():.0f}%" for r in m)
        lines.append(f"| {name} | {cells} | {100 * overall[0]:.1f}% [{100 * overall[1]:.1f}, {100 * overall[2]:.1f}] |")
    lines += [
        "",
        f"**{na} - {nb}: {100 * mean:+.1f} points [{100 * low:+.1f}, {100 * high:+.1f}]**, {_ahead(c, low, high)}; "
        f"{na} won {c.won} episodes and lost {c.lost}; ratio {c.ratio:.2f}x.",
        "",
        f"| task | {na} | {nb} |",
        "|---|---|---|",
    ]
    lines += [f"| {task} | {100 * ra:.0f}% | {100 * rb:.0f}% |" for task, (ra, rb) in c.per_task().items()]
    return "\n".join(lines) + "\n"


def _ahead(c: Comparison, low: float, high: float) -> str:
    if low > 0:
        return f"{c.names[0]} ahead"
    if high < 0:
        return f"{c.names[1]} ahead"
    return "not resolved (the interval spans 0)"


def plot(c: Comparison, path: Path) -> Path:
    """Success per task of both policies, bars side by side, and the overall difference in the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rates = c.per_task()
    x = np.arange(len(rates))
    fig, ax = plt.subplots(figsize=(10, 3.6))
    for i, name in enumerate(c.names):
        ax.bar(x + (i - 0.5) * 0.4, [100 * r[i] for r in rates.values()], 0.4, label=name, color=f"C{i}")
    ax.set_xticks(x, [t.removesuffix("-v3") for t in rates], rotation=30, ha="right")
    ax.set_ylabel("success (%)")
    mean, low, high = c.difference
    ax.set_title(f"{c.names[0]} - {c.names[1]}: {100 * mean:+.1f} points [{100 * low:+.1f}, {100 * high:+.1f}]")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _handler(args: argparse.Namespace) -> int:
    comparison = compare(args.a, args.b, args.names)
    text = markdown(comparison)
    print(text, end="")
    if args.output:
        output = Path(args.output)
        output.mkdir(parents=True, exist_ok=True)
        write_text_atomic(output / "compare.md", text + "\n![per task](compare.png)\n")
        write_text_atomic(output / "compare.json", json.dumps(comparison.to_dict(), indent=2) + "\n")
        plot(comparison, output / "compare.png")
        print(f"wrote {output / 'compare.md'}, compare.json, compare.png")
    return 0


def add_command(sub: argparse._SubParsersAction) -> None:
    """`enfold compare --a EVAL [EVAL ...] --b EVAL [EVAL ...]`."""
    parser = sub.add_parser(
        "compare",
        help="two policies on the same evaluation episodes: paired difference with a 95% interval, per task",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--a", nargs="+", required=True, help="policy A's evaluations, one per training seed")
    parser.add_argument("--b", nargs="+", required=True, help="policy B's, as many, in the same seed order")
    parser.add_argument("--names", nargs=2, default=("A", "B"), metavar=("A", "B"), help="the two policies' names")
    parser.add_argument("--output", help="a directory for compare.md, compare.json and compare.png (per task)")
    parser.set_defaults(func=_handler)

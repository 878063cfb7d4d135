"""`enfold compare`: two policies' evaluations paired on the same episodes."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from enfold.cli import main
from enfold.eval.compare import compare
from enfold.eval.report import EvalResult
from enfold.eval.rollout import EpisodeFailure, EpisodeRecord


def _evaluation(directory: Path, successes: dict[str, list[int]], first_seed: int = 100) -> Path:
    """results.json of an evaluation whose episode i of each task (seed first_seed + i) succeeded as given."""
    episodes = [
        EpisodeRecord(task, i, first_seed + i, bool(ok), 10, 1, [1.0], [1.0], 0.1, f"{task}{i}")
        for task, outcomes in successes.items()
        for i, ok in enumerate(outcomes)
    ]
    EvalResult.build({}, list(successes), episodes, [], [], wall_s=1.0).save(directory)
    return directory


def test_the_difference_is_paired_by_seed_and_episode_and_counts_wins_and_losses(tmp_path):
    a0 = _evaluation(tmp_path / "a0", {"reach-v3": [1, 1, 0, 0], "push-v3": [1, 0, 0, 0]})
    a1 = _evaluation(tmp_path / "a1", {"reach-v3": [1, 1, 1, 0], "push-v3": [0, 0, 0, 0]})
    b0 = _evaluation(tmp_path / "b0", {"reach-v3": [1, 0, 0, 0], "push-v3": [0, 0, 0, 1]})
    b1 = _evaluation(tmp_path / "b1", {"reach-v3": [1, 0, 0, 0], "push-v3": [0, 0, 0, 0]})
    c = compare([a0, a1], [b0, b1], ("E", "AO"))
    mean, low, high = c.difference
    assert mean == pytest.approx((6 - 3) / 16)  # 6 successes of A, 3 of B over 2 x 8 episodes
    assert low <= mean <= high
    assert (c.won, c.lost) == (4, 1)  # seed 0: reach 1, push 0 won, push 3 lost; seed 1: reach 1 and 2 won
    assert c.ratio == pytest.approx(2.0)
    assert c.per_task() == {"push-v3": (1 / 8, 1 / 8), "reach-v3": (5 / 8, 2 / 8)}
    # the pairing is by (task, episode seed), not by position in the file: a shuffled copy compares the same
    shuffled = json.loads((b0 / "results.json").read_text())
    shuffled["episodes"].reverse()
    (b0 / "results.json").write_text(json.dumps(shuffled))
    again = compare([a0, a1], [b0, b1], ("E", "AO"))
    assert np.array_equal(again.b, c.b) and again.difference == c.difference


def test_the_command_prints_and_writes_the_comparison(tmp_path, capsys):
    a = _evaluation(tmp_path / "a", {"reach-v3": [1, 1, 1, 1], "push-v3": [1, 1, 0, 0]})
    b = _evaluation(tmp_path / "b", {"reach-v3": [0, 0, 0, 0], "push-v3": [1, 0, 0, 0]})
    out = tmp_path / "cmp"
    argv = ["compare", "--a", str(a), "--b", str(b / "results.json"), "--names", "E", "AO", "--output", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "**E - AO: +62.5 points [" in printed and "**, E ahead; E won 5 episodes and lost 0; ratio 6.00x" in printed
    assert "| reach-v3 | 100% | 0% |" in printed
    saved = json.loads((out / "compare.json").read_text())
    assert saved["won"] == 5 and saved["success"] == {"E": [0.75], "AO": [0.125]}
    assert (out / "compare.png").stat().st_size > 0 and "compare.png" in (out / "compare.md").read_text()


def test_evaluations_that_cannot_be_paired_are_refused_by_name(tmp_path, capsys):
    a = _evaluation(tmp_path / "a", {"reach-v3": [1, 0]})
    b = _evaluation(tmp_path / "b", {"reach-v3": [0, 0]})
    other_seeds = _evaluation(tmp_path / "other", {"reach-v3": [1, 1]}, first_seed=200)
    with pytest.raises(ValueError, match="paired by training seed: A has 2 evaluations, B 1"):
        compare([a, a], [b])
    with pytest.raises(ValueError, match=re.escape(f"{other_seeds} was evaluated on other episodes than {a}")):
        compare([a], [other_seeds])
    unfinished = tmp_path / "unfinished"
    record = EpisodeRecord("reach-v3", 0, 100, True, 10, 1, [1.0], [1.0], 0.1, "x")
    failure = EpisodeFailure("reach-v3", 1, 101, 2, None, "worker lost")
    EvalResult.build({}, ["reach-v3"], [record], [], [failure], wall_s=1.0).save(unfinished)
    with pytest.raises(ValueError, match=re.escape(f"{unfinished}: 1 episodes failed every attempt")):
        compare([a], [unfinished])
    assert main(["compare", "--a", str(a), "--b", str(tmp_path / "nowhere")]) == 2
    assert "no evaluation results there" in capsys.readouterr().err

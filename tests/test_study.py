"""enfold study: the paired bootstrap, and both studies end to end at the smoke budget (reused on a second call)."""

from __future__ import annotations

import dataclasses
import json
import os
import time

import numpy as np
import pytest

from enfold.cli import main
from enfold.io import DirectoryLocked, lock_directory
from enfold.study import StudyRun, _ratio, _train, longest_first, paired_bootstrap, run_study, study_plan, verdict


def test_paired_bootstrap_intervals():
    ones, zeros = np.ones((3, 50)), np.zeros((3, 50))
    assert paired_bootstrap(ones, zeros) == (1.0, 1.0, 1.0)
    assert paired_bootstrap(ones, ones) == (0.0, 0.0, 0.0)
    rng = np.random.default_rng(0)
    a = (rng.random((3, 200)) < 0.6).astype(float)
    b = (rng.random((3, 200)) < 0.4).astype(float)
    mean, low, high = paired_bootstrap(a, b)
    assert low < mean < high and 0.1 < mean < 0.3 and low > 0
    assert verdict(low, high) == "holds" and verdict(-high, -low) == "reversed" and "not resolved" in verdict(-0.1, 0.1)
    # a training seed that disagrees with the others widens the interval: seeds are resampled too
    spread = np.stack([a[0], a[1], 1 - a[2]])
    assert np.diff(paired_bootstrap(spread, b)[1:]) > np.diff(paired_bootstrap(a, b)[1:])
    with pytest.raises(ValueError, match="seeds, items"):
        paired_bootstrap(np.ones(4))


def test_study_plans():
    assert set(study_plan("recipe").runs()) == {"enfold", "action-only"}
    assert study_plan("ablation").evaluated() == ("multi-level", "single-level", "future-pixels", "action-only")
    scarce = study_plan("scarce-labels", "long")
    assert (scarce.labelled_per_task, scarce.video_per_task, scarce.seeds) == (1, 30, 3)
    assert scarce.runs()["enfold+video"] == StudyRun("multi-level", with_video=True)
    assert scarce.runs()["frozen-encoder"] == StudyRun("multi-level", overrides=("loss.lambda_g2r=0",))
    assert scarce.runs()["action-only+shift"] == StudyRun("action-only", overrides=("training.random_shift=4",))
    assert scarce.evaluated() == ("enfold+video", "enfold", "frozen-encoder", "action-only+shift", "action-only")
    one = study_plan("scarce-labels", seeds=2, labelled_per_task=3, video_per_task=40, video_ratio=0.75)
    assert (one.labelled_per_task, one.video_per_task, one.video_ratio, one.seeds) == (3, 40, 0.75, 2)
    headed = study_plan("scarce-labels", head_steps=1500)  # a fresh action head over each run's frozen encoder
    assert (headed.budget.head_steps, headed.budget.name, headed.labelled_per_task) == (1500, "default+head1500", 1)
    assert study_plan("recipe", head_steps=0).budget == study_plan("recipe").budget  # the default has none
    unheaded = study_plan("recipe", "smoke", head_steps=0)  # smoke's own stage turned off, still a smoke study
    assert (unheaded.budget.head_steps, len(unheaded.budget.tasks), unheaded.seeds) == (0, 1, 2)
    with pytest.raises(ValueError, match="head_steps must be at least 0, got -1"):
        study_plan("recipe", head_steps=-1)
    with pytest.raises(ValueError, match="study must be one of"):
        study_plan("nope")
    scarce_ablation = study_plan("ablation", labelled_per_task=1)  # the ablation where the representation decides
    assert (scarce_ablation.labelled_per_task, scarce_ablation.budget.demos_per_task) == (1, 10)
    assert study_plan("recipe").labelled_per_task is None  # the budget's demonstrations
    with pytest.raises(ValueError, match="video_per_task, video_ratio belong to the scarce-labels study"):
        study_plan("ablation", video_per_task=5, video_ratio=0.5)
    with pytest.raises(ValueError, match="labelled_per_task must be at least 1, got 0"):
        study_plan("ablation", labelled_per_task=0)
    with pytest.raises(ValueError, match="video_per_task must be at least 1, got 0"):
        study_plan("scarce-labels", video_per_task=0)
    with pytest.raises(ValueError, match=r"video_ratio must be in \(0, 1\), got 1.0"):
        study_plan("scarce-labels", video_ratio=1.0)
    # side by side, the pool takes the longest runs first: every seed's video run, then the rest, action-only last
    stages = [(f"{name} seed {seed}", None, run, seed) for seed in range(2) for name, run in scarce.runs().items()]
    assert [stage for stage, *_ in longest_first(stages)] == [
        "enfold+video seed 0",
        "enfold+video seed 1",
        "enfold seed 0",
        "frozen-encoder seed 0",
        "enfold seed 1",
        "frozen-encoder seed 1",
        "action-only+shift seed 0",
        "action-only seed 0",
        "action-only+shift seed 1",
        "action-only seed 1",
    ]


def test_ablation_study_smoke_end_to_end(tmp_path):
    out = tmp_path / "study"
    plan = study_plan("ablation", "smoke")
    assert plan.seeds == 2
    report = run_study(out, plan, progress=False, say=lambda _: None).read_text()
    for name in ("multi-level", "single-level", "future-pixels", "action-only"):
        assert f"| {name} |" in report
    assert "multi-level > single-level" in report and "future-pixels > action-only" in report
    assert "R2G with z - video-only" in report and "| video-only |" in report
    assert (out / "plots" / "success.png").stat().st_size > 1000
    stages = json.loads((out / "stages.json").read_text())
    assert {"train video-only seed 1", "eval action-only seed 1", "psnr multi-level seed 0", "heldout"} <= set(stages)
    # every run was evaluated on the same episodes; the second call reuses every stage
    episodes = {
        tuple((e["task"], e["seed"]) for e in json.loads((out / "eval" / d / "results.json").read_text())["episodes"])
        for d in ("multi-level-seed0", "action-only-seed1")
    }
    assert len(episodes) == 1
    said = []
    run_study(out, plan, progress=False, say=said.append)
    assert sum("reused" in line for line in said) == len(stages) - 1  # all but the report
    # the seeds may change on a finished study: seed N's runs are the same, so fewer (or as many again) train nothing
    fewer = []
    report = run_study(out, study_plan("ablation", "smoke", seeds=1), progress=False, say=fewer.append).read_text()
    assert "1 training seeds (was 2: its runs are reused)" in fewer[0] and "1 training seeds" in report
    assert [line for line in fewer if line.endswith("...")] == ["[report] ..."]  # nothing ran but the report
    assert json.loads((out / "study.json").read_text())["seeds"] == 1
    run_study(out, plan, progress=False, say=lambda _: None)
    assert json.loads((out / "study.json").read_text())["seeds"] == 2
    with pytest.raises(ValueError, match="other settings"):
        run_study(out, dataclasses.replace(plan, psnr_clips_per_task=2), progress=False, say=lambda _: None)


def test_scarce_label_study_smoke_mixes_the_videos(tmp_path, capsys):
    out = tmp_path / "scarce"
    args = ["study", "--study", "scarce-labels", "--budget", "smoke", "--seeds", "1", "--videos-per-task", "3"]
    assert main([*args, "--output", str(out)]) == 0
    report = (out / "report.md").read_text()
    assert (
        "| enfold+video |" in report
        and "Enfold with the videos / action-only" in report
        and "Enfold on the labels alone / action-only" in report
    )
    config = json.loads((out / "runs" / "enfold+video-seed0" / "run_config.json").read_text())["train"]
    assert config["video_datasets"] == [str(out / "pool")] and config["video_ratio"] == 0.5
    pool_info = json.loads((out / "pool" / "meta" / "info.json").read_text())
    assert "action" not in pool_info["features"] and pool_info["total_episodes"] == 3  # one task, --videos-per-task 3
    alone = json.loads((out / "runs" / "enfold-seed0" / "run_config.json").read_text())["train"]
    assert alone["video_datasets"] == []
    assert config["batch_size"] == 2 * alone["batch_size"]  # the videos come on top of the labelled windows
    frozen = json.loads((out / "runs" / "frozen-encoder-seed0" / "run_config.json").read_text())["train"]
    tail = "training.head_tail=0.25"  # the smoke budget's head tail, before each run's own changes
    assert frozen["overrides"] == [tail, "loss.lambda_g2r=0"] and alone["overrides"] == [tail]
    assert "the last 1 of them the action head's alone" in report
    assert "| frozen-encoder |" in report and "- enfold - frozen-encoder:" in report
    shifted = json.loads((out / "runs" / "action-only+shift-seed0" / "run_config.json").read_text())["train"]
    assert shifted["variant"] == "action-only" and shifted["overrides"] == [tail, "training.random_shift=4"]
    assert "Against action-only with random shift:" in report and "- enfold+video - action-only+shift:" in report


def test_study_trains_runs_side_by_side(tmp_path):
    out = tmp_path / "recipe"
    plan = study_plan("recipe", "smoke", seeds=1)
    with pytest.raises(ValueError, match="parallel must be at least 1, got 0"):
        run_study(out, plan, progress=False, say=lambda _: None, parallel=0)
    said = []
    report = run_study(out, plan, progress=False, say=said.append, parallel=2).read_text()
    assert "[training] 2 runs, 2 side by side (one torch thread each; no progress bars)" in said
    stages = json.loads((out / "stages.json").read_text())
    for name in ("enfold", "action-only"):
        entry = stages[f"train {name} seed 0"]
        assert entry["alongside"] == "2 runs side by side" and entry["seconds"] > 0 and not entry["reused"]
        assert (out / "runs" / f"{name}-seed0" / "control" / "norm_stats.json").is_file()
        head = out / "runs" / f"{name}-seed0" / "head" / "control"  # the budget's action-head stage, evaluated
        evaluated = json.loads((out / "eval" / f"{name}-seed0" / "results.json").read_text())["settings"]
        assert evaluated["checkpoint"] == str(head) and (head / "norm_stats.json").is_file()
        assert not any(f"[train {name} seed 0] reused" in line for line in said)
        assert f"| {name} |" in report
    # the two runs overlap: the report's total counts the pool's wall time once, not each run's
    pool = stages["training side by side"]
    assert pool["seconds"] >= max(stages[f"train {name} seed 0"]["seconds"] for name in ("enfold", "action-only"))
    counted = sum(e["seconds"] for n, e in stages.items() if n != "report" and not e.get("alongside"))
    assert f"| **total** | **{counted:.0f}** |" in report and "(side by side, not in the total)" in report
    again = []
    run_study(out, plan, progress=False, say=again.append, parallel=2)
    assert not any(line.startswith("[training]") for line in again)  # nothing left to train
    assert "[train enfold seed 0] reused (finished earlier in" in " ".join(again)
    # one writer each: a second study on this output, and a second trainer of a run (an orphan, say), are refused
    with lock_directory(out), pytest.raises(DirectoryLocked, match=f"{out} is in use by pid {os.getpid()}"):
        run_study(out, plan, progress=False, say=lambda _: None)
    run_dir = out / "runs" / "enfold-seed0"
    with lock_directory(run_dir), pytest.raises(DirectoryLocked, match="enfold-seed0 is in use by pid"):
        _train(out, run_dir, StudyRun("multi-level"), plan, 0, progress=False)


def test_side_by_side_wall_time_adds_up_over_invocations():
    from enfold.bench.machine import Interval
    from enfold.study import _add_wall

    clock = Interval()
    time.sleep(0.1)  # clock ticks pass (10 ms each), so the share since the start is known
    first = _add_wall(None, 10.0, clock.steal())
    assert first["seconds"] == 10.0 and not first["reused"]
    resumed = _add_wall({"seconds": 10.0, "cpu_steal": 0.5}, 30.0, clock.steal())  # a resumed study trains again
    assert resumed["seconds"] == 40.0
    if clock.cpu is not None:  # Linux: weighted by time, 10 s at 50% and 30 s at this machine's share (0-100%)
        assert 0 <= first["cpu_steal"] <= 1 and 0.125 <= resumed["cpu_steal"] <= 0.875
    assert _add_wall({"seconds": 10.0, "cpu_steal": 0.5}, 30.0, None)["cpu_steal"] is None  # unknown stays unknown


def test_report_ratio_names_a_zero_baseline_instead_of_dividing():
    assert _ratio(0.312, 0.3) == "1.04x"
    assert _ratio(0.0, 0.0) == "undefined (both 0%)"
    assert _ratio(0.1, 0.0) == "unbounded (the baseline 0%)"

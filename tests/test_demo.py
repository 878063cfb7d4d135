"""`enfold demo` at the smoke budget: every stage runs, the report holds what they produced, a rerun reuses them."""

from __future__ import annotations

import dataclasses
import json
import os

import pytest
import torch
from safetensors.torch import load_file

from enfold.bench.machine import CpuTimes
from enfold.demo import BUDGETS, RUNS, STAGE_LOG, _threads_back_after, _train, resolve_budget, run_demo
from enfold.io import DirectoryLocked, lock_directory


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    output = tmp_path_factory.mktemp("demo") / "run"
    messages: list[str] = []
    report = run_demo(output, budget="smoke", progress=False, say=messages.append)
    return output, report, messages


def test_every_stage_ran_and_report_is_complete(demo):
    output, report, messages = demo
    stages = json.loads((output / STAGE_LOG).read_text())
    expected = {"collect", "pool", "vae", "cache", "pool cache", "warmup", *RUNS, *(f"eval {r}" for r in RUNS)}
    expected |= {f"{r} head" for r in RUNS}  # a fresh head over each policy's frozen encoder, the one evaluated
    assert expected | {"imagine"} <= set(stages)
    # Enfold's generator started from the warmed-up teacher (the warm-up's weights, then joint training's)
    run_config = json.loads((output / "enfold" / "run_config.json").read_text())
    assert run_config["train"]["init_from"].endswith("warmup/checkpoints/step-000002")
    assert json.loads((output / "warmup" / "run_config.json").read_text())["train"]["dataset"].endswith("pool")
    assert "action" not in json.loads((output / "pool/meta/info.json").read_text())["features"]  # video alone
    noise = {
        d: json.loads((output / d / "meta/enfold_collection.json").read_text())["action_noise"]["std"]
        for d in ("data", "pool")
    }
    assert noise == {"data": BUDGETS["smoke"].action_noise, "pool": 0.0} and noise["data"] > 0  # labels only where read
    assert all(not e["reused"] and e["seconds"] > 0 for e in stages.values())
    # action-only trained and was evaluated in its own process beside the VAE, caches and Enfold; not counted twice
    lane = [name for name, e in stages.items() if e.get("alongside")]
    assert lane == ["action-only", "action-only head", "eval action-only"], stages
    assert "[action-only] done in" in (output / "lane.log").read_text()
    in_total = sum(e["seconds"] for n, e in stages.items() if n not in lane and n != "report")
    assert f"| **total** | **{in_total:.0f}** |" in report.read_text()
    text = report.read_text()
    # each stage's wall time comes with the host's share of the CPU meanwhile (Linux: /proc/stat's steal)
    if CpuTimes.now() is not None:
        assert all("cpu_steal" in e for e in stages.values()), stages  # None where no clock tick passed
        assert all(0.0 <= stages[name]["cpu_steal"] <= 1.0 for name in ("collect", "vae", *RUNS)), stages
        assert "% of the CPU time during the" in text and "| CPU taken by the host |" in text
    for run in RUNS:
        results = json.loads((output / "eval" / run / "results.json").read_text())
        assert results["overall"]["episodes"] == len(BUDGETS["smoke"].tasks) * BUDGETS["smoke"].episodes_per_task
        assert (output / "plots" / f"{run}-losses.png").stat().st_size > 1000
        assert (output / "plots" / f"{run}-head-losses.png").stat().st_size > 1000
        joint = load_file(output / run / "control" / "model.safetensors")
        head = load_file(output / run / "head" / "control" / "model.safetensors")
        assert all(torch.equal(head[k], v) for k, v in joint.items() if k.startswith("encoder."))
        assert not all(torch.equal(head[k], v) for k, v in joint.items() if k.startswith("action_head."))
        assert results["settings"]["checkpoint"] == str(output / run / "head" / "control")
    for task in BUDGETS["smoke"].tasks:
        assert f"| {task} |" in text
    assert "the flow sampled from 0 (one chunk per observation) in 3 Euler steps" in text  # the tiny preset's
    # the budget's head tail reaches both joint runs (not the heads' own stage): their last step trained the head alone
    for run in RUNS:
        train = json.loads((output / run / "run_config.json").read_text())["train"]
        assert train["overrides"] == ["training.head_tail=0.25"], train["overrides"]
        last = json.loads((output / run / "metrics.jsonl").read_text().splitlines()[-1])
        assert last["step"] == 4 and last["loss/g2r"] == 0.0 and last["loss/action"] > 0, last
        head = json.loads((output / run / "head" / "run_config.json").read_text())["train"]
        assert head["overrides"] == []
    assert "the last 1 training step of each policy train its action head alone" in text
    assert "4 flow draws (t, noise) per window in the action loss" in text  # the tiny preset's, from the export
    assert "imagination.png" in text and (output / "imagination" / "imagination.png").is_file()
    assert (output / "imagination" / "imagination.gif").is_file()
    assert any(m.startswith("[collect] done in") for m in messages)


def test_rerun_reuses_finished_stages(demo):
    output, _, _ = demo
    messages: list[str] = []
    run_demo(output, budget="smoke", progress=False, say=messages.append)
    stages = json.loads((output / STAGE_LOG).read_text())
    assert all(stages[name]["reused"] for name in stages if name != "report"), stages
    assert sum("reused" in m for m in messages) == len(stages) - 2  # all but the report and the wait for the lane


def test_a_run_written_before_a_budget_field_existed_is_reused(demo):
    output, _, _ = demo
    settings = output / "demo.json"
    written = settings.read_text()
    older = json.loads(written)
    del older["budget"]["ema_decay"]  # added after the first demos were run; they trained without an EMA
    settings.write_text(json.dumps(older))
    try:
        messages: list[str] = []
        run_demo(output, budget="smoke", progress=False, say=messages.append)
        assert sum("reused" in m for m in messages) >= len(RUNS)
    finally:
        settings.write_text(written)


def test_other_settings_in_the_same_output_are_refused(demo):
    output, _, _ = demo
    with pytest.raises(ValueError, match="other settings"):
        run_demo(output, budget="default", progress=False, say=lambda _: None)


def test_one_writer_per_output_and_per_run(demo):
    output, _, _ = demo
    with lock_directory(output), pytest.raises(DirectoryLocked, match=f"{output} is in use by pid {os.getpid()}"):
        run_demo(output, budget="smoke", progress=False, say=lambda _: None)
    with lock_directory(output / "enfold"), pytest.raises(DirectoryLocked, match="enfold is in use by pid"):
        _train(output / "enfold", "enfold", resolve_budget("smoke"), 0, progress=False)


def test_budgets():
    assert resolve_budget("long").train_steps > resolve_budget("default").train_steps
    half = resolve_budget("0.5")
    assert half.train_steps == BUDGETS["default"].train_steps // 2
    with pytest.raises(ValueError, match="budget"):
        resolve_budget("forever")
    with pytest.raises(ValueError, match="positive"):
        resolve_budget("-1")


def test_train_steps_replace_the_budgets_and_name_the_plan():
    from enfold.demo import with_train_steps

    long = resolve_budget("long")
    assert with_train_steps(long, None) is long and with_train_steps(long, long.train_steps) is long
    more = with_train_steps(long, 12000)
    assert (more.train_steps, more.name, more.head_tail) == (12000, "long+steps12000", long.head_tail)
    assert dataclasses.replace(more, name=long.name, train_steps=long.train_steps) == long  # nothing else moved
    with pytest.raises(ValueError, match="train_steps must be at least 1, got 0"):
        with_train_steps(long, 0)


def test_task_demos_give_tasks_their_own_number_and_name_the_plan():
    from enfold.demo import _demonstrations, with_task_demos

    plan = resolve_budget("default")
    assert with_task_demos(plan, None) is plan and with_task_demos(plan, {}) is plan
    more = with_task_demos(plan, {"push-v3": 80, "reach-v3": 60})
    assert more.task_demos == (("push-v3", 80), ("reach-v3", 60)) and more.name == "default+demos-push80+reach60"
    assert dataclasses.replace(more, name=plan.name, task_demos=()) == plan  # nothing else moved
    assert with_task_demos(more, {"push-v3": 80}) is more  # already so
    settings = json.loads(json.dumps(dataclasses.asdict(more)))  # as demo.json holds it
    assert _demonstrations(settings) == "10 demonstrations per task (push-v3: 80, reach-v3: 60)"
    assert _demonstrations(json.loads(json.dumps(dataclasses.asdict(plan)))) == "10 demonstrations per task"
    long = resolve_budget("long")  # the four hard tasks at 80 (README, "The demo's numbers")
    assert dict(long.task_demos) == {t: 80 for t in ("reach-v3", "push-v3", "pick-place-v3", "peg-insert-side-v3")}
    assert with_task_demos(long, {"push-v3": 80}) is long
    fewer = with_task_demos(long, {"reach-v3": 30})  # the others keep the budget's own numbers
    assert dict(fewer.task_demos)["reach-v3"] == 30 and dict(fewer.task_demos)["push-v3"] == 80
    with pytest.raises(ValueError, match=r"names tasks \['door-lock-v3'\] that are not collected"):
        with_task_demos(long, {"door-lock-v3": 5})  # not one of MT10's
    with pytest.raises(ValueError, match="at least 1 demonstration"):
        with_task_demos(resolve_budget("smoke"), {"reach-v3": 0})


def test_stage_log_says_how_a_reused_stage_finished(tmp_path):
    from enfold.demo import _StageLog, stage_seconds

    (tmp_path / "copied").mkdir()  # a stage whose output another process wrote: no record of its time
    log = _StageLog(tmp_path / "stages.json")
    said: list[str] = []
    log.run("timed", lambda: False, lambda: None, said.append)
    log.run("timed", lambda: True, lambda: None, said.append)
    log.run("copied", (tmp_path / "copied").is_dir, lambda: None, said.append)
    assert said[-2].startswith("[timed] reused (finished earlier in ") and said[-2].endswith(" s)")
    assert said[-1] == "[copied] reused (finished earlier by another process)"
    stages = json.loads((tmp_path / "stages.json").read_text())
    assert stages["copied"] == {"reused": True}
    assert stage_seconds(stages["copied"]) == "not timed (another process)"  # the reports' cell, not "nan"
    assert stage_seconds(stages["timed"]).isdigit()


class _FakeLane:
    def __init__(self) -> None:
        self.alive = True

    def is_alive(self) -> bool:
        return self.alive


def test_enfold_takes_the_demo_threads_back_once_the_lane_has_ended():
    import torch

    assert _threads_back_after(None, threads=2) is None  # no lane: the thread count is never touched
    before = torch.get_num_threads()
    lane = _FakeLane()
    hook = _threads_back_after(lane, threads=before + 1)
    torch.set_num_threads(1)
    try:
        hook(0)
        assert torch.get_num_threads() == 1  # the lane still trains on the other core
        lane.alive = False
        hook(1)
        assert torch.get_num_threads() == before + 1
        torch.set_num_threads(1)
        hook(2)  # once only: a later change of the count is left alone
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_a_reproducible_demo_keeps_enfold_on_one_thread_after_the_lane():
    lane = _FakeLane()
    lane.alive = False  # the lane has ended, yet the count must not depend on when it did
    assert _threads_back_after(lane, threads=2, reproducible=True) is None
    assert _threads_back_after(lane, threads=2) is not None

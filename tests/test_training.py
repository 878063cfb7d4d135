"""enfold train: exact resume, checkpoints that survive SIGKILL and a full disk, non-finite losses, 2-process DDP
and FSDP (FSDP2 on CPU over gloo)."""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import warnings

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from conftest import write_synthetic_dataset
from enfold import CONTROL, Enfold
from enfold.cli import main
from enfold.data.lerobot import DatasetError
from enfold.train import checkpoint as checkpoint_module
from enfold.train.checkpoint import CheckpointError, list_checkpoints
from enfold.train.metrics import plot_run, read_metrics
from enfold.train.trainer import NonFiniteLossError, TrainConfig, model_config, train


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("train") / "ds"
    write_synthetic_dataset(root)
    return str(root)


def _config(dataset, output, **over):
    base = dict(
        dataset=dataset,
        output=str(output),
        steps=6,
        batch_size=4,
        save_every=3,
        log_every=1,
        warmup_steps=2,
        learning_rate=1e-3,
        progress=False,
    )
    return TrainConfig(**{**base, **over})


def _weights(run, step):
    return load_file(run / "checkpoints" / f"step-{step:06d}" / "model.safetensors")


def _stopped_and_resumed_matches(dataset, output, reference, stop_after, **over):
    """A run stopped after `stop_after` steps and resumed to its end has `reference`'s last weights (to 1e-6)."""
    assert train(_config(dataset, output, **over, stop_after=stop_after)).steps == stop_after
    assert train(_config(dataset, output, **over, resume=True)).steps == over["steps"]
    resumed = _weights(output, over["steps"])
    assert max(float((reference[k] - v).abs().max()) for k, v in resumed.items()) <= 1e-6


def test_resume_equals_an_uninterrupted_run(dataset, tmp_path):
    full = train(_config(dataset, tmp_path / "full"))
    assert full.steps == 6 and full.control == tmp_path / "full" / "control"
    first = train(_config(dataset, tmp_path / "split", stop_after=3))
    assert first.steps == 3
    before: list[int] = []
    resumed = train(_config(dataset, tmp_path / "split", resume=True), before_step=before.append)
    assert resumed.steps == 6 and before == [3, 4, 5]  # the hook runs before each step this invocation takes
    assert full.windows > 4 and full.passes == pytest.approx(6 / (full.windows // 4))  # 6 batches of 4, drop_last
    assert resumed.passes == pytest.approx(full.passes)  # the data position survives the resume
    again = train(_config(dataset, tmp_path / "split", resume=True))  # a finished run resumes to nothing to do
    assert again.steps == 6 and again.last == {}
    a, b = _weights(tmp_path / "full", 6), _weights(tmp_path / "split", 6)
    assert a.keys() == b.keys()
    worst = max(float((a[k].float() - b[k].float()).abs().max()) for k in a)
    assert worst <= 1e-6, f"resumed weights differ by {worst}"
    state = json.loads((tmp_path / "split/checkpoints/step-000006/training_state/state.json").read_text())
    assert state["step"] == 6 and state["samples_seen"] == 24 and state["batches_in_epoch"] == 6
    # metrics of the resumed run continue the curve, and the curve plots
    steps = [r["step"] for r in read_metrics(tmp_path / "split")]
    assert steps == [1, 2, 3, 4, 5, 6]
    assert plot_run(tmp_path / "split").stat().st_size > 10_000
    # the control export is what act loads: no generator, and the normalization stats next to it
    policy = Enfold.from_pretrained(tmp_path / "full" / "control", components=CONTROL)
    assert not hasattr(policy, "generator") and (tmp_path / "full/control/norm_stats.json").is_file()


def test_ema_is_what_the_control_export_holds_and_survives_resume(dataset, tmp_path):
    decay = 0.5  # large steps of the average, so a wrong recurrence shows
    run = tmp_path / "ema"
    train(_config(dataset, run, variant="action-only", save_every=1, keep_last=6, ema_decay=decay, stop_after=4))
    train(_config(dataset, run, variant="action-only", save_every=1, keep_last=6, ema_decay=decay, resume=True))
    ema = {s: load_file(run / f"checkpoints/step-{s:06d}/training_state/ema.safetensors") for s in range(1, 7)}
    control = load_file(run / "control" / "model.safetensors")
    assert ema[6].keys() and all(k.split(".")[0] in CONTROL for k in ema[6])
    for step in range(2, 7):  # ema_s = decay * ema_(s-1) + (1 - decay) * weights_s, across the resume at step 4
        weights = _weights(run, step)
        for key, value in ema[step].items():
            expected = decay * ema[step - 1][key] + (1 - decay) * weights[key].float()
            assert torch.allclose(value, expected, atol=1e-6), (step, key)
    assert all(torch.equal(control[k].float(), ema[6][k]) for k in ema[6])
    final = _weights(run, 6)
    assert max(float((control[k].float() - final[k].float()).abs().max()) for k in ema[6]) > 1e-4
    with warnings.catch_warnings():  # the untrained G2R/R2G losses (logged as 0) get no log-scaled panel
        warnings.simplefilter("error")
        plot_run(run)


def test_generator_warmup_trains_only_the_teacher_and_joint_training_starts_from_it(dataset, tmp_path):
    from enfold.train.trainer import _init_generator_from, model_config

    warm = train(_config(dataset, tmp_path / "warm", stage="generator-warmup", steps=3, save_every=3))
    assert warm.first["g2r"] == warm.first["action"] == 0.0 < warm.first["r2g"]  # nothing but the generator ran
    assert warm.control is None and not (tmp_path / "warm" / "control").exists()  # no policy: nothing of it trained
    assert not (tmp_path / "warm/checkpoints/step-000003/norm_stats.json").exists()  # no state or action was read
    saved = _weights(tmp_path / "warm", 3)
    assert not any(k.startswith("generator.z_proj") for k in saved)  # the video-only generator has no z projection
    optimizer = torch.load(tmp_path / "warm/checkpoints/step-000003/training_state/optimizer.pt", weights_only=True)
    torch.manual_seed(0)
    joint_config = model_config(_config(dataset, tmp_path / "joint"))
    fresh = Enfold(joint_config)
    generator_tensors = [p for n, p in fresh.named_parameters() if n.startswith("generator.transformer.")]
    assert len(optimizer["state"]) == len(generator_tensors)  # the optimizer held the generator's weights only
    _init_generator_from(fresh, tmp_path / "warm/checkpoints/step-000003")
    loaded = fresh.state_dict()
    assert all(torch.equal(loaded[k], v) for k, v in saved.items() if k.startswith(("generator.", "vae.")))
    assert fresh.generator.z_proj is not None  # joint training's R2G projection starts from its initialisation
    joint = train(_config(dataset, tmp_path / "joint", init_from=str(tmp_path / "warm/checkpoints/step-000003")))
    assert joint.steps == 6 and joint.first["g2r"] > 0 and joint.first["action"] > 0
    with pytest.raises(CheckpointError, match=r"no model\.safetensors"):
        train(_config(dataset, tmp_path / "bad", init_from=str(tmp_path)))


def test_generator_warmup_reads_an_action_free_pool_and_resumes(tmp_path):
    from conftest import TINY_FEATURES

    pool = tmp_path / "pool"
    write_synthetic_dataset(pool, lengths=(30, 35), features={k: v for k, v in TINY_FEATURES.items() if k != "action"})
    warm = train(_config(str(pool), tmp_path / "warm", stage="generator-warmup", steps=4, save_every=2))
    assert warm.steps == 4 and warm.first["r2g"] > 0
    split = dict(stage="generator-warmup", steps=4, save_every=2)
    assert train(_config(str(pool), tmp_path / "split", **split, stop_after=2)).steps == 2
    assert train(_config(str(pool), tmp_path / "split", **split, resume=True)).steps == 4
    a, b = _weights(tmp_path / "warm", 4), _weights(tmp_path / "split", 4)
    assert max(float((a[k] - b[k]).abs().max()) for k in a) <= 1e-6  # the resumed warm-up continues exactly
    with pytest.raises(DatasetError, match=r"needs features \['action'\]"):  # joint training needs the labels
        train(_config(str(pool), tmp_path / "joint", init_from=str(warm.checkpoint)))


def test_action_head_stage_trains_a_fresh_head_alone_over_the_joint_runs_frozen_encoder(dataset, tmp_path):
    joint = train(_config(dataset, tmp_path / "joint", steps=3, save_every=3))
    encoder = {k: v for k, v in load_file(joint.control / "model.safetensors").items() if k.startswith("encoder.")}
    head = train(_config(dataset, tmp_path / "head", stage="action-head", init_from=str(joint.control), seed=1))
    assert head.steps == 6 and head.first["action"] > 0 and head.first["g2r"] == head.first["r2g"] == 0.0
    exported = load_file(head.control / "model.safetensors")
    assert {k.split(".")[0] for k in exported} == set(CONTROL)
    assert all(torch.equal(exported[k], v) for k, v in encoder.items())  # exactly frozen: no step, no weight decay
    joint_head = load_file(joint.control / "model.safetensors")
    assert all(not torch.equal(exported[k], joint_head[k]) for k in exported if k.startswith("action_head.blocks"))
    optimizer = torch.load(tmp_path / "head/checkpoints/step-000006/training_state/optimizer.pt", weights_only=True)
    fresh = Enfold(model_config(_config(dataset, tmp_path / "x")), components=CONTROL)
    held = [i for group in optimizer["param_groups"] for i in group["params"]]
    assert len(held) == len(optimizer["state"]) == len(list(fresh.action_head.parameters()))  # the head's alone
    split = dict(stage="action-head", init_from=str(joint.control), seed=1)
    assert train(_config(dataset, tmp_path / "split", **split, stop_after=4)).steps == 4
    assert train(_config(dataset, tmp_path / "split", **split, resume=True)).steps == 6
    resumed = load_file(tmp_path / "split/control/model.safetensors")
    assert max(float((resumed[k] - exported[k]).abs().max()) for k in exported) <= 1e-6
    with pytest.raises(ValueError, match="--init-from a joint run"):
        train(_config(dataset, tmp_path / "none", stage="action-head"))
    with pytest.raises(ValueError, match="runs no generator"):
        train(_config(dataset, tmp_path / "cache", stage="action-head", init_from=str(joint.control),
                      latent_cache=str(tmp_path)))  # fmt: skip
    with pytest.raises(CheckpointError, match="trained variant 'multi-level', this one is 'action-only'"):
        train(_config(dataset, tmp_path / "ao", stage="action-head", init_from=str(joint.control),
                      variant="action-only"))  # fmt: skip
    with pytest.raises(CheckpointError, match="does not match this config"):  # an encoder of another width
        train(_config(dataset, tmp_path / "other", stage="action-head", init_from=str(joint.control),
                      overrides=("encoder.hidden_size=48",)))  # fmt: skip


def test_action_head_stage_can_continue_the_joint_runs_own_head(dataset, tmp_path):
    joint = train(_config(dataset, tmp_path / "joint", steps=3, save_every=3))
    saved = load_file(joint.control / "model.safetensors")
    still = dict(stage="action-head", init_from=str(joint.control), learning_rate=0.0, seed=1)  # nothing moves
    continued = load_file(train(_config(dataset, tmp_path / "on", **still, continue_head=True)).control
                          / "model.safetensors")  # fmt: skip
    fresh = load_file(train(_config(dataset, tmp_path / "fresh", **still)).control / "model.safetensors")
    head = [k for k in saved if k.startswith("action_head.")]
    assert all(torch.equal(continued[k], saved[k]) for k in head)  # it started from the run's head
    assert all(not torch.equal(fresh[k], saved[k]) for k in head if k.startswith("action_head.blocks"))
    with pytest.raises(ValueError, match="--continue-head belongs to --stage action-head"):
        train(_config(dataset, tmp_path / "joint2", continue_head=True))


def test_head_tail_trains_the_action_head_alone_over_a_still_encoder_and_resumes_exactly(dataset, tmp_path):
    tail = dict(steps=6, save_every=3, overrides=("training.head_tail=0.5",))  # steps 4-6: the head alone
    run = train(_config(dataset, tmp_path / "tail", **tail))
    assert run.first["g2r"] > 0 and run.first["r2g"] > 0
    assert run.last["g2r"] == run.last["r2g"] == 0.0 and run.last["action"] > 0  # no generator ran in the tail
    assert run.tail_from == 3 and train(_config(dataset, tmp_path / "none", steps=2)).tail_from is None
    before, after = _weights(tmp_path / "tail", 3), _weights(tmp_path / "tail", 6)
    still = [k for k in before if not k.startswith("action_head.")]
    assert any(k.startswith("encoder.") for k in still) and any(k.startswith("generator.") for k in still)
    assert all(torch.equal(before[k], after[k]) for k in still)  # exactly: no step, no weight decay
    assert all(not torch.equal(before[k], after[k]) for k in after if k.startswith("action_head.blocks"))
    _stopped_and_resumed_matches(dataset, tmp_path / "split", after, stop_after=4, **tail)  # inside the tail
    with pytest.raises(ValueError, match=r"training.head_tail is a share of the steps, in \[0, 1\), got 1.0"):
        train(_config(dataset, tmp_path / "all", overrides=("training.head_tail=1.0",)))


def test_tail_restart_starts_the_head_tail_at_the_peak_rate_and_resumes_exactly(dataset, tmp_path):
    restart = dict(steps=8, save_every=4, overrides=("training.head_tail=0.5", "training.tail_restart=true"))
    run = train(_config(dataset, tmp_path / "restart", **restart))
    assert run.tail_from == 4
    rates = [r["lr"] / 1e-3 for r in read_metrics(tmp_path / "restart")]  # the rate of the step after each logged
    # 4 joint steps (warm-up of 1, then cosine to 0), then the same over the 4 tail steps
    assert rates == pytest.approx([1.0, 0.75, 0.25, 0.0, 1.0, 0.75, 0.25, 0.0])
    before, after = _weights(tmp_path / "restart", 4), _weights(tmp_path / "restart", 8)
    assert all(torch.equal(before[k], after[k]) for k in before if not k.startswith("action_head."))
    _stopped_and_resumed_matches(dataset, tmp_path / "split", after, stop_after=6, **restart)  # inside the tail
    with pytest.raises(ValueError, match=r"training\.tail_restart restarts the rate for the head tail"):
        train(_config(dataset, tmp_path / "none", overrides=("training.tail_restart=true",)))


def test_existing_run_needs_resume_and_resume_needs_a_checkpoint(dataset, tmp_path):
    train(_config(dataset, tmp_path / "run", steps=3))
    with pytest.raises(FileExistsError, match="pass --resume"):
        train(_config(dataset, tmp_path / "run", steps=3))
    with pytest.raises(CheckpointError, match="no checkpoint"):
        train(_config(dataset, tmp_path / "empty", resume=True))


def test_sigkill_while_writing_a_checkpoint(dataset, tmp_path):
    run = tmp_path / "run"
    script = textwrap.dedent(f"""
        import time
        from enfold import io
        from enfold.train.trainer import TrainConfig, train
        slow = io.fsync_tree
        def slow_fsync(root):  # a slow disk: the kill lands while step-000004.incomplete is being written
            if root.name.startswith("step-000004"):
                print("writing", flush=True)
                time.sleep(30)
            slow(root)
        io.fsync_tree = slow_fsync
        train(TrainConfig(dataset={dataset!r}, output={str(run)!r}, steps=6, batch_size=4, save_every=2,
                          warmup_steps=2, progress=False))
    """)
    process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert process.stdout.readline().strip() == "writing"
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert [p.name for p in list_checkpoints(run)] == ["step-000002"]
    assert (run / "checkpoints" / "step-000004.incomplete").exists()  # the torn write, never read
    Enfold.from_pretrained(list_checkpoints(run)[-1])  # the previous checkpoint loads
    result = train(_config(dataset, run, save_every=2, resume=True))
    assert result.steps == 6 and [p.name for p in list_checkpoints(run)][-1] == "step-000006"


def test_full_disk_keeps_the_previous_checkpoint(dataset, tmp_path, monkeypatch):
    original, calls = checkpoint_module.torch.save, []

    def save(obj, path, *args, **kwargs):
        calls.append(path)
        if "step-000004" in str(path):
            raise OSError(errno.ENOSPC, "No space left on device")
        return original(obj, path, *args, **kwargs)

    monkeypatch.setattr(checkpoint_module.torch, "save", save)
    with pytest.raises(CheckpointError, match=r"No space left on device; the previous checkpoint .*step-000002"):
        train(_config(dataset, tmp_path / "run", save_every=2))
    assert [p.name for p in list_checkpoints(tmp_path / "run")] == ["step-000002"]
    assert not (tmp_path / "run/checkpoints/step-000004.incomplete").exists()
    Enfold.from_pretrained(tmp_path / "run/checkpoints/step-000002")


def test_nonfinite_loss_stops_with_its_name_and_step(dataset, tmp_path, monkeypatch):
    import enfold.models.enfold as enfold_module

    original, calls = enfold_module.action_loss, []

    def poisoned(*args):
        calls.append(1)
        value = original(*args)
        return value * float("nan") if len(calls) == 4 else value

    monkeypatch.setattr(enfold_module, "action_loss", poisoned)
    with pytest.raises(NonFiniteLossError, match=r"action loss is nan at step 3; .*step-000002"):
        train(_config(dataset, tmp_path / "run", save_every=2))
    assert [p.name for p in list_checkpoints(tmp_path / "run")] == ["step-000002"]


def test_dataset_errors_before_any_model_is_built(dataset, tmp_path, capsys):
    assert main(["train", "--preset", "paper-libero", "--dataset", dataset, "--output", str(tmp_path / "r")]) == 2
    assert "needs features ['observation.images.front', 'observation.images.wrist']" in capsys.readouterr().err
    small = tmp_path / "small"
    write_synthetic_dataset(small, lengths=(3,))
    with pytest.raises(DatasetError, match="cannot fill one batch of 4"):
        train(_config(str(small), tmp_path / "r2"))
    assert main(["train", "--dataset", str(tmp_path / "missing"), "--output", str(tmp_path / "r3")]) == 2
    for bad, message in (({"steps": 0}, "--steps must be positive, got 0"), ({"batch_size": -4}, "--batch-size"),
                         ({"learning_rate": -1e-3}, "--learning-rate must be >= 0")):  # fmt: skip
        with pytest.raises(ValueError, match=message):  # not the preset's value in silence
            train(_config(dataset, tmp_path / "r4", **bad))


def test_two_process_ddp_on_cpu(dataset, tmp_path):
    run = tmp_path / "ddp"
    start = time.monotonic()
    _torchrun("-m", "enfold.cli", "train", "--dataset", dataset, "--output", str(run), "--steps", "3", "--batch-size",
              "4", "--save-every", "3", "--warmup-steps", "1", timeout=300)  # fmt: skip
    assert time.monotonic() - start < 300
    state = json.loads((run / "checkpoints/step-000003/training_state/state.json").read_text())
    assert state["world_size"] == 2 and state["samples_seen"] == 12
    model = Enfold.from_pretrained(run / "checkpoints/step-000003")
    assert all(torch.isfinite(v).all() for v in model.state_dict().values())
    assert (run / "control/model.safetensors").is_file()


def test_metrics_survive_a_torn_line_and_a_fresh_run_starts_them_afresh(tmp_path):
    from enfold.train.metrics import MetricsLogger

    logger = MetricsLogger(tmp_path)
    for step in (1, 2, 3):
        logger.log(step, {"loss/action": 0.5})
    logger.close()
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"step": 4, "loss/ac')  # a kill while step 4's line was being appended
    assert [r["step"] for r in read_metrics(tmp_path)] == [1, 2, 3]
    MetricsLogger(tmp_path, resume_step=2).close()  # resuming from step 2's checkpoint
    assert [r["step"] for r in read_metrics(tmp_path)] == [1, 2]
    MetricsLogger(tmp_path).close()  # a fresh run (no checkpoint to resume): a killed attempt's records go
    assert read_metrics(tmp_path) == []


def test_fsdp_in_one_process_is_refused(dataset, tmp_path):
    with pytest.raises(ValueError, match=r"--distributed fsdp shards across processes: launch several"):
        train(_config(dataset, tmp_path / "fsdp", distributed="fsdp"))
    assert not (tmp_path / "fsdp" / "checkpoints").exists()


FSDP_ARGS = dict(steps=4, save_every=2, keep_last=4, ema_decay=0.5)  # EMA: large steps, so a sharding error shows


def _torchrun_train(dataset, run, *extra):
    """`enfold train` of the tiny preset in 2 processes on CPU (gloo), FSDP2, global batch 4 (2 per process)."""
    command = ["-m", "enfold.cli", "train", "--dataset", dataset,
               "--output", str(run), "--batch-size", "4", "--warmup-steps", "2", "--learning-rate", "1e-3",
               "--log-every", "1", "--distributed", "fsdp", "--steps", str(FSDP_ARGS["steps"]),
               "--save-every", str(FSDP_ARGS["save_every"]), "--keep-last", str(FSDP_ARGS["keep_last"]),
               "--ema-decay", str(FSDP_ARGS["ema_decay"]), *extra]  # fmt: skip
    return _torchrun(*command)


def _torchrun(*args: str, timeout: int = 240) -> subprocess.CompletedProcess:
    """`torchrun` of 2 processes on CPU (gloo), one thread each; asserts that both exit 0."""
    torchrun = shutil.which("torchrun", path=os.path.dirname(sys.executable))
    done = subprocess.run(
        [torchrun, "--standalone", "--nproc_per_node", "2", *args], capture_output=True, text=True, timeout=timeout,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    return done


@pytest.fixture(scope="module")
def fsdp_run(dataset, tmp_path_factory):
    run = tmp_path_factory.mktemp("fsdp") / "full"
    _torchrun_train(dataset, run)
    return run


def _max_difference(a, b):
    assert a.keys() == b.keys()
    return max(float((a[k].float() - b[k].float()).abs().max()) for k in a)


def test_fsdp_in_two_processes_trains_as_one_process_on_the_same_batches(dataset, fsdp_run, tmp_path, monkeypatch):
    """2-process FSDP against 1 process with 2 accumulation steps, micro-batch m drawing rank m's windows and noise.

    A plain 1-process run of the same global batch cannot match: the data order gives rank r windows r, r + 2, ...
    of each epoch's permutation and each rank draws its own noise (seeded by rank), so the samples differ. Emulated,
    the gradient is the same mean over the same 4 samples, only summed in another order (allreduce/reduce-scatter
    against accumulation), hence a tolerance rather than equality."""
    from enfold.models.enfold import Enfold as EnfoldModel
    from enfold.policy import ControlPolicy
    from enfold.train import trainer

    order = trainer.EpochOrder

    class Interleaved(order):  # rank 0's batch, rank 1's batch, rank 0's next one, ...
        def __iter__(self):
            ranks = [list(order(self.size, self.seed, self.epoch, r, 2, self.batch)) for r in (0, 1)]
            b = self.batch
            merged = [i for k in range(0, min(map(len, ranks)), b) for r in ranks for i in r[k : k + b]]
            return iter(merged[self.skip * b :])

        def __len__(self):
            return len(list(iter(self)))

    step_generator, compute_losses, micro_losses = trainer._step_generator, EnfoldModel.compute_losses, []

    def recorded(self, *args, **kwargs):
        losses = compute_losses(self, *args, **kwargs)
        micro_losses.append({k: float(getattr(losses, k).detach()) for k in ("total", "g2r", "r2g", "action")})
        return losses

    monkeypatch.setattr(trainer, "EpochOrder", Interleaved)
    monkeypatch.setattr(
        trainer, "_step_generator", lambda seed, step, micro, rank: step_generator(seed, step, 0, micro)
    )
    monkeypatch.setattr(EnfoldModel, "compute_losses", recorded)
    single = tmp_path / "single"
    train(_config(dataset, single, grad_accum=2, **FSDP_ARGS))
    monkeypatch.undo()

    # the logged losses of the FSDP run are rank 0's: those of the emulation's first micro-batch of each step
    # (measured: 9e-8 relative at most)
    logged = read_metrics(fsdp_run)
    assert [r["step"] for r in logged] == [1, 2, 3, 4]
    for record, mine in zip(logged, micro_losses[::2], strict=True):
        for key, value in mine.items():
            assert record[f"loss/{key}"] == pytest.approx(value, rel=1e-5, abs=1e-7), (record["step"], key)
    assert _max_difference(_weights(fsdp_run, 4), _weights(single, 4)) <= 1e-6  # measured: 7e-8
    state = json.loads((fsdp_run / "checkpoints/step-000004/training_state/state.json").read_text())
    assert state["world_size"] == 2 and state["samples_seen"] == 16
    # the FSDP checkpoint is the single-process format: full weights, the optimizer by parameter index, full EMA
    optimizer = torch.load(fsdp_run / "checkpoints/step-000004/training_state/optimizer.pt", weights_only=True)
    reference = torch.load(single / "checkpoints/step-000004/training_state/optimizer.pt", weights_only=True)
    assert (
        optimizer["param_groups"] == reference["param_groups"]
        and optimizer["state"].keys() == reference["state"].keys()
    )
    ema = load_file(fsdp_run / "checkpoints/step-000004/training_state/ema.safetensors")
    assert _max_difference(ema, load_file(single / "checkpoints/step-000004/training_state/ema.safetensors")) <= 1e-6
    # the control export (EMA weights) loads in this one process and acts as the emulation's does
    control = load_file(fsdp_run / "control/model.safetensors")
    assert control.keys() == ema.keys() and all(torch.equal(control[k].float(), ema[k]) for k in ema)
    policy, same = ControlPolicy.load(fsdp_run / "control"), ControlPolicy.load(single / "control")
    rng = np.random.default_rng(0)
    observation = {
        "views": {n: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for n, (h, w) in policy.view_shapes.items()},
        "state": rng.normal(size=policy.state_dim).astype(np.float32),
        "instruction": "push the puck to the goal",
    }
    actions = policy.infer(observation)
    assert actions.shape == (policy.horizon, policy.action_dim) and np.isfinite(actions).all()
    assert np.allclose(actions, same.infer(observation), atol=1e-5)  # measured: 2e-7


def test_fsdp_resumes_its_checkpoint_to_the_uninterrupted_run(dataset, fsdp_run, tmp_path):
    split = tmp_path / "split"
    _torchrun_train(dataset, split, "--stop-after", "2")
    assert [p.name for p in list_checkpoints(split)] == ["step-000002"]
    _torchrun_train(dataset, split, "--resume")
    assert [r["step"] for r in read_metrics(split)] == [1, 2, 3, 4]
    assert _max_difference(_weights(fsdp_run, 4), _weights(split, 4)) <= 1e-6
    for name in ("ema.safetensors",):
        a, b = (load_file(r / "checkpoints/step-000004/training_state" / name) for r in (fsdp_run, split))
        assert _max_difference(a, b) <= 1e-6
    a, b = (torch.load(r / "checkpoints/step-000004/training_state/optimizer.pt", weights_only=True)
            for r in (fsdp_run, split))  # fmt: skip
    assert (
        _max_difference(
            {f"{i}.{k}": v for i, s in a["state"].items() for k, v in s.items()},
            {f"{i}.{k}": v for i, s in b["state"].items() for k, v in s.items()},
        )
        <= 1e-6
    )
    assert (
        _max_difference(
            load_file(fsdp_run / "control/model.safetensors"), load_file(split / "control/model.safetensors")
        )
        <= 1e-6
    )


def test_action_head_stage_in_two_fsdp_processes_keeps_the_encoder_exactly(dataset, fsdp_run, tmp_path):
    head_run = tmp_path / "head"
    _torchrun_train(dataset, head_run, "--stage", "action-head", "--init-from", str(fsdp_run / "control"))
    joint, head = (load_file(r / "control/model.safetensors") for r in (fsdp_run, head_run))
    assert {k.split(".")[0] for k in head} == set(CONTROL)
    encoder = [k for k in head if k.startswith("encoder.")]
    assert encoder and all(torch.equal(head[k], joint[k]) for k in encoder)  # sharded, EMA'd, and still not moved
    assert all(not torch.equal(head[k], joint[k]) for k in head if k.startswith("action_head.blocks"))


def test_head_tail_in_two_fsdp_processes_moves_the_action_head_alone(dataset, tmp_path):
    run = tmp_path / "tail"
    _torchrun_train(dataset, run, "--set", "training.head_tail=0.5")  # steps 3 and 4: the head alone
    before, after = _weights(run, 2), _weights(run, 4)
    still = [k for k in before if not k.startswith("action_head.")]
    assert still and all(torch.equal(before[k], after[k]) for k in still)  # sharded and still exactly unmoved
    assert all(not torch.equal(before[k], after[k]) for k in after if k.startswith("action_head.blocks"))


def test_fsdp_train_frees_its_shards_before_the_process_group_ends(dataset, tmp_path):
    """Sharded weights left in garbage cycles past `destroy_process_group` are torn down at interpreter exit, where
    gloo can abort a finished rank: `train` collects them while the group is alive (measured before: 421 DTensors)."""
    probe = tmp_path / "probe.py"
    probe.write_text(
        textwrap.dedent(f"""
        import gc
        import torch
        from torch.distributed.tensor import DTensor
        from enfold.train.trainer import TrainConfig, train
        train(TrainConfig(dataset={dataset!r}, output={str(tmp_path / "run")!r}, batch_size=4, warmup_steps=2,
                          learning_rate=1e-3, steps=1, save_every=1, distributed="fsdp", progress=False))
        left = sum(isinstance(o, DTensor) for o in gc.get_objects())
        print(f"rank {{torch.distributed.is_initialized()}} {{left}} DTensors", flush=True)
    """)
    )
    done = _torchrun(str(probe))
    assert done.stdout.split("\n").count("rank False 0 DTensors") == 2, done.stdout

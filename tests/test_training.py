"""enfold train: exact resume, checkpoints that survive SIGKILL and a full disk, non-finite losses, 2-process DDP."""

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
from enfold.train.trainer import NonFiniteLossError, TrainConfig, train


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


def test_resume_equals_an_uninterrupted_run(dataset, tmp_path):
    full = train(_config(dataset, tmp_path / "full"))
    assert full.steps == 6 and full.control == tmp_path / "full" / "control"
    first = train(_config(dataset, tmp_path / "split", stop_after=3))
    assert first.steps == 3
    resumed = train(_config(dataset, tmp_path / "split", resume=True))
    assert resumed.steps == 6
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


def test_two_process_ddp_on_cpu(dataset, tmp_path):
    run = tmp_path / "ddp"
    torchrun = shutil.which("torchrun", path=os.path.dirname(sys.executable))
    command = [
        torchrun,
        "--standalone",
        "--nproc_per_node",
        "2",
        "-m",
        "enfold.cli",
        "train",
        "--dataset",
        dataset,
        "--output",
        str(run),
        "--steps",
        "3",
        "--batch-size",
        "4",
        "--save-every",
        "3",
        "--warmup-steps",
        "1",
    ]
    start = time.monotonic()
    done = subprocess.run(
        command, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"}
    )
    assert done.returncode == 0, done.stderr[-3000:]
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


def test_fsdp_is_refused_where_accelerate_would_silently_run_ddp(dataset, tmp_path):
    # accelerate 1.16 turns FSDP on only across GPUs/accelerators: on CPU (one process here; MULTI_CPU under
    # torchrun, checked by hand) it would drop the plugin without a word and train DDP
    with pytest.raises(ValueError, match=r"--distributed fsdp: accelerate runs this as NO, not FSDP"):
        train(_config(dataset, tmp_path / "fsdp", distributed="fsdp"))
    assert not (tmp_path / "fsdp" / "checkpoints").exists()

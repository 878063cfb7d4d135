"""Training checkpoints, written atomically, and the control-only export.

    RUN_DIR/checkpoints/step-000500/   config.json, model.safetensors, norm_stats.json, training_state/
                                       (optimizer.pt, scheduler.pt, rng.pt + rng.json, state.json[, ema.safetensors])
    RUN_DIR/control/                   config.json, model.safetensors (encoder + action head), norm_stats.json
                                       [, env_config.json: how the simulator rendered the training data]

The generator warm-up (`--stage generator-warmup`) reads video alone: its checkpoints have no norm_stats.json and it
writes no control/ (its encoder and action head never train).

A checkpoint is written into `step-XXXXXX.incomplete` (enfold.io.atomic_directory), every file fsynced, then renamed:
a crash at any moment leaves the previous checkpoints as they were, and an `.incomplete` directory that is never read.
"""

from __future__ import annotations

import json
import random
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from ..data.lerobot import LeRobotDataset
from ..data.stats import Normalizer
from ..io import atomic_directory
from ..models.enfold import CONTROL, WEIGHTS_NAME, Enfold, check_checkpoint_format
from ..policy import ENV_CONFIG_NAME

CHECKPOINTS = "checkpoints"
CONTROL_DIR = "control"
STATE_DIR = "training_state"
_STEP_DIR = re.compile(r"^step-(\d{6,})$")


class CheckpointError(RuntimeError):
    """A checkpoint that could not be written or read; the message says what is intact."""


@dataclass
class TrainingState:
    step: int
    epoch: int
    batches_in_epoch: int  # data-order position: batches of `epoch` already consumed
    samples_seen: int
    seed: int
    world_size: int


def step_dir(run_dir: Path, step: int) -> Path:
    return run_dir / CHECKPOINTS / f"step-{step:06d}"


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Complete checkpoints, oldest first (temporary directories of interrupted writes are ignored)."""
    root = Path(run_dir) / CHECKPOINTS
    if not root.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in root.iterdir() if (m := _STEP_DIR.match(p.name)) and p.is_dir()]
    return [p for _, p in sorted(found)]


def rng_state() -> dict[str, Any]:
    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def _save_rng(path: Path) -> None:
    state = rng_state()
    numpy_state = state["numpy"]
    torch.save({"torch": state["torch"], "cuda": state["cuda"]}, path / "rng.pt")
    (path / "rng.json").write_text(
        json.dumps(
            {
                "numpy": [numpy_state[0], numpy_state[1].tolist(), *numpy_state[2:]],
                "python": [state["python"][0], list(state["python"][1]), state["python"][2]],
            }
        )
    )


def _load_rng(path: Path) -> None:
    tensors = torch.load(path / "rng.pt", weights_only=True)
    torch.set_rng_state(tensors["torch"])
    if tensors["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(tensors["cuda"])
    data = json.loads((path / "rng.json").read_text())
    kind, keys, *rest = data["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), *rest))
    version, internal, gauss = data["python"]
    random.setstate((version, tuple(internal), gauss))


def save_checkpoint(
    run_dir: str | Path,
    model: Enfold,
    normalizer: Normalizer | None,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    state: TrainingState,
    ema: dict[str, torch.Tensor] | None = None,
    keep_last: int = 3,
    model_state: dict[str, torch.Tensor] | None = None,
    optimizer_state: dict[str, Any] | None = None,
) -> Path:
    """`model_state`/`optimizer_state`: the full states where `model`/`optimizer` hold shards (FSDP gathers them)."""
    run_dir = Path(run_dir)
    final = step_dir(run_dir, state.step)
    try:
        # the same step saved again (a resumed run) replaces it whole
        with atomic_directory(final, replace=True) as tmp:
            model.save_pretrained(tmp, state_dict=model_state)
            if normalizer is not None:  # the generator warm-up reads no states or actions
                normalizer.save(tmp / "norm_stats.json")
            training = tmp / STATE_DIR
            training.mkdir()
            torch.save(
                optimizer.state_dict() if optimizer_state is None else optimizer_state, training / "optimizer.pt"
            )
            torch.save(scheduler.state_dict(), training / "scheduler.pt")
            _save_rng(training)
            if ema is not None:
                save_file({k: v.contiguous() for k, v in ema.items()}, training / "ema.safetensors")
            (training / "state.json").write_text(json.dumps(state.__dict__, indent=2) + "\n")
    except OSError as err:
        previous = list_checkpoints(run_dir)
        intact = f"the previous checkpoint {previous[-1]} is intact" if previous else "no earlier checkpoint exists"
        raise CheckpointError(f"could not write checkpoint {final}: {err.strerror or err}; {intact}") from err
    for old in list_checkpoints(run_dir)[:-keep_last] if keep_last > 0 else []:
        shutil.rmtree(old, ignore_errors=True)
    return final


def load_training_state(
    checkpoint: Path,
    model: Enfold,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    load_model: Callable[[dict[str, torch.Tensor]], None] | None = None,
    load_optimizer: Callable[[dict[str, Any]], None] | None = None,
) -> tuple[TrainingState, dict[str, torch.Tensor] | None]:
    """Restore weights, optimizer, scheduler and RNG in place from `checkpoint`; returns its state and EMA.

    `load_model`/`load_optimizer` take the saved full states where the model is sharded (FSDP)."""
    training = checkpoint / STATE_DIR
    try:
        check_checkpoint_format(checkpoint / WEIGHTS_NAME)
        weights = load_file(checkpoint / WEIGHTS_NAME)
        weights = {k: v for k, v in weights.items() if k.split(".")[0] in model.components}
        (load_model or model.load_state_dict)(weights)
        (load_optimizer or optimizer.load_state_dict)(torch.load(training / "optimizer.pt", weights_only=True))
        scheduler.load_state_dict(torch.load(training / "scheduler.pt", weights_only=True))
        _load_rng(training)
        state = TrainingState(**json.loads((training / "state.json").read_text()))
        ema = load_file(training / "ema.safetensors") if (training / "ema.safetensors").exists() else None
    except (OSError, ValueError, KeyError, RuntimeError) as err:
        raise CheckpointError(f"cannot resume from {checkpoint}: {err}") from err
    return state, ema


def recorded_env_config(dataset: LeRobotDataset) -> dict[str, Any] | None:
    """A simulated dataset's rendering settings from its collection record (meta/enfold_collection.json), as
    `export_control` stores them; a record older than the field means MetaWorld's own scene camera."""
    record = dataset.extra_meta("enfold_collection.json")
    if record is None:
        return None
    return {"benchmark": record.get("benchmark"), "config": record.get("env_config", {"scene_fovy": None})}


def export_control(
    run_dir: str | Path,
    model: Enfold,
    normalizer: Normalizer,
    ema: dict[str, torch.Tensor] | None = None,
    env_config: dict[str, Any] | None = None,
    state_dict: dict[str, torch.Tensor] | None = None,
) -> Path:
    """RUN_DIR/control: encoder + action head (EMA weights where kept) + stats, replaced atomically.

    ``env_config`` ({"benchmark": ..., "config": ...}, from a simulated dataset's collection record) tells
    evaluation how the training images were rendered (camera, field of view), so it renders the same ones.
    ``state_dict``: the model's full weights where ``model`` holds shards (FSDP gathers them); EMA replaces them."""
    run_dir = Path(run_dir)
    with atomic_directory(run_dir / CONTROL_DIR, replace=True) as tmp:
        if state_dict is not None:
            averaged = {k: ema[k].to(v.dtype) for k, v in state_dict.items() if k in ema} if ema is not None else {}
            model.save_pretrained(tmp, components=CONTROL, state_dict={**state_dict, **averaged})
        elif ema is not None:
            backup = {k: v.detach().clone() for k, v in model.state_dict().items() if k in ema}
            model.load_state_dict(ema, strict=False)
            try:
                model.save_pretrained(tmp, components=CONTROL)
            finally:
                model.load_state_dict(backup, strict=False)
        else:
            model.save_pretrained(tmp, components=CONTROL)
        normalizer.save(tmp / "norm_stats.json")
        if env_config is not None:
            (tmp / ENV_CONFIG_NAME).write_text(json.dumps(env_config, indent=2) + "\n")
    return run_dir / CONTROL_DIR

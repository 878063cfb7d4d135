"""`--distributed fsdp`: FSDP2 (`torch.distributed.fsdp.fully_shard`) over the model's transformer blocks and root.

accelerate 1.16 turns its FSDP plugin on only across GPUs (on CPU it stays MULTI_CPU and would train DDP) and
torch's `FullyShardedDataParallel` (FSDP1) refuses CPU, so the trainer shards the model itself with FSDP2, which
runs on CPU over gloo as on GPU over NCCL; accelerate still forms the process group and does autocast and backward.

Each DINOv3 layer, Cosmos transformer block and head block is its own FSDP unit; the root unit holds the rest
(embeddings, projections, norms, the frozen VAE). Parameters become DTensors sharded on dim 0 across the processes.
Checkpoints stay the single-process format: the full weights and optimizer state are gathered (to the CPU of rank 0)
on save, and a resume loads the full files on every rank, each keeping its own shard.
"""

from __future__ import annotations

import itertools
import warnings
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.distributed.checkpoint.state_dict import (
    StateDictOptions,
    get_model_state_dict,
    get_optimizer_state_dict,
    set_model_state_dict,
    set_optimizer_state_dict,
)
from torch.distributed.device_mesh import init_device_mesh
from torch.distributed.fsdp import fully_shard
from torch.distributed.tensor import DTensor, distribute_tensor

_FULL = StateDictOptions(full_state_dict=True, cpu_offload=True)  # gathered, on the CPU of rank 0 only
_LOAD = StateDictOptions(full_state_dict=True)  # every rank passes the whole state and keeps its shard


def block_classes() -> tuple[type[nn.Module], ...]:
    """The FSDP units below the root: the encoder's, the generator's and the heads' transformer blocks."""
    from diffusers.models.transformers.transformer_cosmos import CosmosTransformerBlock
    from transformers.models.dinov3_vit.modeling_dinov3_vit import DINOv3ViTLayer

    from ..models.layers import HeadBlock

    return (DINOv3ViTLayer, CosmosTransformerBlock, HeadBlock)


def shard(model: nn.Module, device: torch.device) -> nn.Module:
    """Rank 0's weights on every rank (as DDP starts), then `fully_shard` each block and the root, in place.

    Call before building the optimizer: sharding replaces the parameters with DTensor ones."""
    # HeadBlock returns its keys/values (views of the qkv projection) for the action head's cached context; they are
    # only ever concatenated, never changed in place, so FSDP2's warning about in-place ops on views does not apply
    warnings.filterwarnings("ignore", r"FSDP2-wrapped module \(FSDPHeadBlock\) returned a view tensor", UserWarning)
    world = dist.get_world_size()
    with torch.no_grad():
        for tensor in itertools.chain(model.parameters(), model.buffers()):
            dist.broadcast(tensor.data, src=0)
    mesh = init_device_mesh(device.type, (world,))
    blocks = block_classes()
    units = [m for m in model.modules() if isinstance(m, blocks)]
    for module in units:
        fully_shard(module, mesh=mesh)
    fully_shard(model, mesh=mesh)
    return model


def trainable_names(model: nn.Module) -> list[str]:
    """Names of the trainable parameters, in the order `[p for p in model.parameters() if p.requires_grad]` has."""
    return [name for name, p in model.named_parameters() if p.requires_grad]


def full_model_state(model: nn.Module) -> dict[str, torch.Tensor]:
    """The whole `state_dict` on rank 0's CPU ({} elsewhere); every rank must call it."""
    return get_model_state_dict(model, options=_FULL)


def full_optimizer_state(model: nn.Module, optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    """The optimizer's state as `optimizer.state_dict()` of one process writes it (parameters by index), on rank 0
    ({} elsewhere); every rank must call it."""
    state = get_optimizer_state_dict(model, optimizer, options=_FULL)
    if not state:
        return {}
    index = {name: i for i, name in enumerate(trainable_names(model))}
    return {
        "state": {index[name]: value for name, value in state["state"].items()},
        "param_groups": [{**g, "params": [index[n] for n in g["params"]]} for g in state["param_groups"]],
    }


def full_tensors(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """DTensor shards gathered whole, on the CPU (every rank must call it; every rank gets them)."""
    return {k: (v.full_tensor() if isinstance(v, DTensor) else v).detach().cpu() for k, v in tensors.items()}


def load_model_state(model: nn.Module, weights: dict[str, torch.Tensor]) -> None:
    set_model_state_dict(model, weights, options=_LOAD)


def load_optimizer_state(model: nn.Module, optimizer: torch.optim.Optimizer, saved: dict[str, Any]) -> None:
    """Load a single-process-format optimizer state (parameters by index) into the sharded optimizer."""
    names = trainable_names(model)
    state = {
        "state": {names[i]: value for i, value in saved["state"].items()},
        "param_groups": [{**g, "params": [names[i] for i in g["params"]]} for g in saved["param_groups"]],
    }
    set_optimizer_state_dict(model, optimizer, state, options=_LOAD)


def like(shards: dict[str, torch.Tensor], full: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Whole tensors (e.g. a saved EMA) cut into the shards that `shards`' DTensors hold on this rank."""
    out = {}
    for key, value in full.items():
        ref = shards[key]
        value = value.to(device=ref.device, dtype=ref.dtype)
        out[key] = (
            distribute_tensor(value, ref.device_mesh, ref.placements, src_data_rank=None)
            if isinstance(ref, DTensor)
            else value
        )
    return out

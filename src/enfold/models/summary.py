"""Parameter counts per component, built on the meta device (no weights allocated, nothing loaded)."""

from __future__ import annotations

import torch

from .config import EnfoldConfig
from .enfold import FULL, Enfold, _without_pretrained_paths
from .text_encoder import resolve_text_source


def _count(module: torch.nn.Module | None) -> int:
    return 0 if module is None else sum(p.numel() for p in module.parameters())


def meta_model(config: EnfoldConfig) -> Enfold:
    """The full model with every tensor on the meta device: shapes only, no memory, no checkpoint read."""
    with torch.device("meta"):
        return Enfold(_without_pretrained_paths(config), FULL)


def parameter_counts(config: EnfoldConfig) -> dict[str, int]:
    model = meta_model(config)
    counts = {
        "encoder U (DINOv3 ViT)": _count(model.encoder.vit),
        "encoder U projections (text, multi-level norm)": _count(model.encoder) - _count(model.encoder.vit),
        "prediction head F": _count(model.prediction_head),
        "generator G (Cosmos transformer)": _count(model.generator.transformer),
        "generator G z projection (R2G)": _count(model.generator.z_proj),
        "action head D": _count(model.action_head),
        "video VAE (Wan, frozen)": _count(model.vae),
    }
    text = text_encoder_count(config)
    if text is not None:
        counts["text encoder (frozen)"] = text
    return counts


def text_encoder_count(config: EnfoldConfig) -> int | None:
    """Size of the frozen text encoder when its directory is on this machine (built on meta from its config)."""
    from transformers import AutoConfig, AutoModel

    try:
        path = resolve_text_source(config.text.source)
    except FileNotFoundError:
        return None
    with torch.device("meta"):
        model = AutoModel.from_config(AutoConfig.from_pretrained(path))
    return _count(model)


def format_counts(config: EnfoldConfig, counts: dict[str, int]) -> str:
    width = max(len(k) for k in counts)
    lines = [
        f"preset {config.name}: views {list(config.view_names)} on a {config.canvas_size[0]}x"
        f"{config.canvas_size[1]} canvas, encoder grid {config.encoder_grid}, generator target grid "
        f"{config.generator_grid} x {config.g2r_target_dim}"
    ]
    for name, n in counts.items():
        lines.append(f"  {name:<{width}}  {n:>15,}  ({_human(n)})")
    trainable = sum(n for k, n in counts.items() if "frozen" not in k)
    lines.append(f"  {'trainable total':<{width}}  {trainable:>15,}  ({_human(trainable)})")
    if "text encoder (frozen)" not in counts:
        lines.append(f"  text encoder {config.text.source!r}: not on this machine (set text.source to its directory)")
    lines.append(
        "  control path (act): encoder U + action head D = "
        f"{_human(sum(n for k, n in counts.items() if k.startswith(('encoder', 'action'))))}"
    )
    return "\n".join(lines)


def _human(n: int) -> str:
    for unit, size in (("B", 1e9), ("M", 1e6), ("K", 1e3)):
        if n >= size:
            return f"{n / size:.2f}{unit}"
    return str(n)

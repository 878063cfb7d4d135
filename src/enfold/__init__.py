"""Enfold: robot policies whose current-only encoder is trained to predict a video generator's states."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .models.config import PRESETS, EnfoldConfig, get_preset
    from .models.enfold import CONTROL, FULL, Enfold, EnfoldBatch, Losses

__all__ = ["CONTROL", "FULL", "PRESETS", "Enfold", "EnfoldBatch", "EnfoldConfig", "Losses", "get_preset"]
__version__ = "0.1.0"

# Imported on first use: the model pulls in torch, transformers and diffusers (~10 s on 2 cores), which the processes
# that only simulate (collection workers) never need.
_HOMES = {"PRESETS": "config", "EnfoldConfig": "config", "get_preset": "config"}


def __getattr__(name: str) -> Any:
    if name not in __all__:
        raise AttributeError(f"module 'enfold' has no attribute {name!r}")
    module = importlib.import_module(f".models.{_HOMES.get(name, 'enfold')}", __name__)
    return getattr(module, name)

"""Enfold: robot policies whose current-only encoder is trained to predict a video generator's states."""

from .models.config import PRESETS, EnfoldConfig, get_preset
from .models.enfold import CONTROL, FULL, Enfold, EnfoldBatch, Losses

__all__ = ["CONTROL", "FULL", "PRESETS", "Enfold", "EnfoldBatch", "EnfoldConfig", "Losses", "get_preset"]
__version__ = "0.1.0"

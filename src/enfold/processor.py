"""The one preprocessing path between a robot's (or a dataset's) raw arrays and the model, and back.

- camera frames -> views: `fit_frames` brings frames of any size to a view's size by the config's `data.image_fit`
  ("resize": scale whatever the aspect; "crop": cut the centre to the view's aspect ratio, then scale; both
  antialiased bilinear, uint8 in and out);
- views -> canvas: `compose_canvas` tiles them where the config's layout puts them; `canvas_tensor` makes the
  encoder's float input in [0, 1] (B, 3, H, W) from uint8 or float views, channels first or last;
- state: normalized with the checkpoint's statistics (`Processor.normalize_state`);
- actions: the model's chunk mapped back to the dataset's units and clamped to its bounds (`Processor.actions`).

Training windows, the latent and frame caches, `Enfold.canvas`, `ControlPolicy`, the ONNX export's manifest, the
latency bench and the RoboTwin adapter all go through these functions, so a view is made the same way everywhere.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from .data.stats import Normalizer
from .models.config import IMAGE_FITS, EnfoldConfig, ViewLayout


def crop_box(height: int, width: int, view_height: int, view_width: int) -> tuple[int, int, int, int]:
    """(top, left, height, width) of the largest centred region of a height x width frame with the view's aspect."""
    if width * view_height > height * view_width:  # wider than the view: cut the sides
        w = max(1, round(height * view_width / view_height))
        return 0, (width - w) // 2, height, w
    h = max(1, round(width * view_height / view_width))
    return (height - h) // 2, 0, h, width


def fit_frames(frames: np.ndarray, height: int, width: int, fit: str = "resize") -> np.ndarray:
    """(K, h, w, 3) uint8 -> (K, height, width, 3) uint8 by `fit` ("resize" or "crop"); a no-op at the right size."""
    if fit not in IMAGE_FITS:
        raise ValueError(f"image fit must be one of {IMAGE_FITS}, got {fit!r}")
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"camera frames must be (K, H, W, 3), got shape {frames.shape}")
    if frames.shape[1:3] == (height, width):
        return frames
    if fit == "crop":
        top, left, h, w = crop_box(frames.shape[1], frames.shape[2], height, width)
        frames = frames[:, top : top + h, left : left + w]
        if frames.shape[1:3] == (height, width):
            return np.ascontiguousarray(frames)
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float()
    x = F.interpolate(x, size=(height, width), mode="bilinear", antialias=True, align_corners=False)
    return x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()


def fit_image(image: np.ndarray, height: int, width: int, fit: str = "resize") -> np.ndarray:
    """One (h, w, 3) uint8 image, or a batch (B, h, w, 3), fitted as `fit_frames` fits frames."""
    image = np.asarray(image)
    if image.ndim == 3:
        return fit_frames(image[None], height, width, fit)[0]
    return fit_frames(image, height, width, fit)


def compose_canvas(views: Mapping[str, torch.Tensor], layout: tuple[ViewLayout, ...]) -> torch.Tensor:
    """Tile the views (..., 3, h, w) on one canvas (..., 3, H, W), each at its place in the layout."""
    first = views[layout[0].name]
    height = max(v.top + v.height for v in layout)
    width = max(v.left + v.width for v in layout)
    canvas = first.new_zeros(*first.shape[:-2], height, width)
    for view in layout:
        canvas[..., view.top : view.top + view.height, view.left : view.left + view.width] = views[view.name]
    return canvas


def to_float_image(image: torch.Tensor) -> torch.Tensor:
    """uint8 in [0, 255] -> float in [0, 1]; float images pass as they are."""
    return image.float() / 255.0 if image.dtype == torch.uint8 else image.float()


def batched_image(image: Any) -> torch.Tensor:
    """(H, W, 3) / (3, H, W) / (B, ...) arrays or tensors, uint8 or float -> (B, 3, H, W), dtype kept."""
    tensor = torch.from_numpy(np.ascontiguousarray(image)) if isinstance(image, np.ndarray) else torch.as_tensor(image)
    if tensor.ndim == 3:
        tensor = tensor.unsqueeze(0)
    if tensor.ndim == 4 and tensor.shape[-1] == 3 and tensor.shape[1] != 3:
        tensor = tensor.permute(0, 3, 1, 2)
    return tensor


def canvas_tensor(
    views: Mapping[str, torch.Tensor], layout: tuple[ViewLayout, ...], device: torch.device | str | None = None
) -> torch.Tensor:
    """The encoder's input: views (..., 3, h, w) at their layout's sizes, tiled, float in [0, 1], on `device`."""
    return compose_canvas({k: to_float_image(v.to(device) if device else v) for k, v in views.items()}, layout)


class Processor:
    """The config's preprocessing (and the checkpoint's normalization) as one object: what `ControlPolicy` runs
    around the model, and what the training windows run on the dataset's arrays."""

    def __init__(self, config: EnfoldConfig, normalizer: Normalizer | None = None, clamp_actions: bool = True):
        self.config, self.normalizer, self.clamp_actions = config, normalizer, clamp_actions
        self.action_bounds: tuple[np.ndarray, np.ndarray] | None = None
        if normalizer is not None:
            for key in (config.data.state_key, config.data.action_key):
                if key not in normalizer.stats:
                    raise ValueError(f"normalization stats lack {key!r} (the config's data.state_key/action_key)")
            stats = normalizer.stats[config.data.action_key]
            if "min" in stats and "max" in stats:
                self.action_bounds = (np.asarray(stats["min"], np.float32), np.asarray(stats["max"], np.float32))

    @property
    def view_shapes(self) -> dict[str, tuple[int, int]]:
        """View name -> (height, width) the model takes."""
        return {v.name: (v.height, v.width) for v in self.config.views}

    def fit_views(self, views: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Camera images (h, w, 3) or (B, h, w, 3) uint8 of any size -> the views at the model's sizes, (B, H, W, 3)."""
        fitted = {}
        for name, (height, width) in self.view_shapes.items():
            image = np.asarray(views[name])
            batch = image if image.ndim == 4 else image[None]
            fitted[name] = np.ascontiguousarray(fit_frames(batch, height, width, self.config.data.image_fit))
        return fitted

    def canvas(self, views: Mapping[str, Any], device: torch.device | str | None = None) -> torch.Tensor:
        """Views at the model's sizes (any of `batched_image`'s layouts) -> the float canvas (B, 3, H, W)."""
        return canvas_tensor({k: batched_image(v) for k, v in views.items()}, self.config.views, device)

    def _normalizer(self) -> Normalizer:
        if self.normalizer is None:
            raise ValueError("this processor has no normalization statistics")
        return self.normalizer

    def normalize_state(self, state: np.ndarray) -> np.ndarray:
        return self._normalizer().normalize(self.config.data.state_key, state)

    def normalize_actions(self, actions: np.ndarray) -> np.ndarray:
        return self._normalizer().normalize(self.config.data.action_key, actions)

    def actions(self, chunk: np.ndarray) -> np.ndarray:
        """The model's normalized chunk -> the dataset's action units, clamped to its bounds (when clamping)."""
        actions = self._normalizer().unnormalize(self.config.data.action_key, chunk)
        if self.clamp_actions and self.action_bounds is not None:
            actions = np.clip(actions, *self.action_bounds)
        return actions

    def describe(self) -> dict[str, Any]:
        """The preprocessing in words and numbers, for manifests (export.json) and servers' metadata."""
        data = self.config.data
        return {
            "views": {v.name: {"key": data.image_key(v.name), **_geometry(v)} for v in self.config.views},
            "image_fit": data.image_fit,
            "canvas": list(self.config.canvas_size),
            "image_range": "[0, 1], channels first",
            "state_key": data.state_key,
            "action_key": data.action_key,
            "normalization": data.normalization,
            "clamp_actions": bool(self.clamp_actions and self.action_bounds is not None),
        }


def _geometry(view: ViewLayout) -> dict[str, int]:
    return {"height": view.height, "width": view.width, "top": view.top, "left": view.left}

"""The one preprocessing path between a robot's (or a dataset's) raw arrays and the model, and back.

Camera frames: `fit_frames` brings frames of any size to a view's size by the config's `data.image_fit` rule
("resize": scale whatever the aspect; "crop": cut the centre to the view's aspect ratio, then scale; both
antialiased bilinear, uint8 in and out). Training windows, the caches, `ControlPolicy`, the ONNX export's check, the
latency bench and the RoboTwin adapter all call these functions, so a view is made the same way everywhere.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .models.config import IMAGE_FITS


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

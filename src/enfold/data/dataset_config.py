"""`enfold config init`: a full model config for a LeRobot dataset, derived from a preset and the dataset's features.

What comes from the dataset: one view per camera feature, the state and action features and their sizes, the frame
rate, and the instruction of a one-task dataset. Everything else (sizes, depths, horizons, the optimiser) is the
preset's. The view rule: every view is as tall as the preset's first view and as wide as its camera's aspect ratio
gives at that height, rounded to the canvas's alignment (the encoder patch x the action head's token merge, and the
VAE's compression x the generator patch, whichever is larger); frames are centre-cropped to that aspect and scaled
(`data.image_fit = "crop"`), and the views sit side by side, left to right, in the order of the dataset's cameras.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

from ..models.config import EnfoldConfig, ViewLayout
from .lerobot import DatasetError, LeRobotDataset

STATE_KEYS = ("observation.state", "state", "observation.proprio", "proprio", "observation.joint_positions")
ACTION_KEYS = ("action", "actions")


def canvas_unit(config: EnfoldConfig) -> int:
    """The pixel multiple every view's size and offset must be (encoder patches, merged tokens, VAE x generator)."""
    encoder = config.encoder.patch_size * config.action_head.z_merge
    _, ph, pw = config.generator.patch_size
    generator = config.vae.spatial_compression * max(ph, pw)
    return encoder * generator // math.gcd(encoder, generator)


def camera_size(key: str, feature: Mapping[str, Any]) -> tuple[int, int]:
    """(height, width) of a camera feature: from its named shape, its video info, or an (H, W, C) shape."""
    shape, names = list(feature.get("shape") or ()), feature.get("names")
    if len(shape) == 3 and isinstance(names, list) and {"height", "width"} <= set(names):
        return int(shape[names.index("height")]), int(shape[names.index("width")])
    info = feature.get("info") or {}
    if "video.height" in info and "video.width" in info:
        return int(info["video.height"]), int(info["video.width"])
    if len(shape) == 3:
        return (int(shape[1]), int(shape[2])) if shape[0] == 3 and shape[2] != 3 else (int(shape[0]), int(shape[1]))
    raise DatasetError(f"camera feature {key!r} has shape {shape}: expected (height, width, channels)")


def _vector_features(dataset: LeRobotDataset) -> dict[str, int]:
    skip = {"timestamp", "frame_index", "episode_index", "index", "task_index"}
    out = {}
    for key, feature in dataset.features.items():
        shape = feature.get("shape")
        numeric = str(feature.get("dtype", "")).startswith(("float", "int"))
        if key not in skip and numeric and isinstance(shape, list) and len(shape) == 1:
            out[key] = int(shape[0])
    return out


def _pick(kind: str, given: str | None, candidates: Sequence[str], vectors: Mapping[str, int], flag: str) -> str:
    if given is not None:
        if given not in vectors:
            raise DatasetError(f"{flag} {given!r}: not a numeric vector feature of the dataset ({sorted(vectors)})")
        return given
    for key in candidates:
        if key in vectors:
            return key
    near = [k for k in vectors if kind in k.lower()]
    if len(near) == 1:
        return near[0]
    raise DatasetError(
        f"cannot tell which feature is the {kind} (none of {list(candidates)}"
        f"{'; several match: ' + str(near) if near else ''}): name it with {flag} (vector features: {sorted(vectors)})"
    )


def view_names(keys: Sequence[str]) -> tuple[str, dict[str, str]]:
    """(prefix, key -> view name): the cameras' common dotted prefix, and what is left of each key after it."""
    heads = [k.split(".")[:-1] for k in keys]  # every key keeps at least its last dotted part
    common: list[str] = []
    for parts in zip(*heads, strict=False):
        if len(set(parts)) != 1:
            break
        common.append(parts[0])
    prefix = "".join(p + "." for p in common)
    names = {k: k[len(prefix) :] for k in keys}
    return prefix, names


def config_for_dataset(
    dataset: LeRobotDataset,
    preset: EnfoldConfig,
    cameras: Sequence[str] | None = None,
    state_key: str | None = None,
    action_key: str | None = None,
    name: str | None = None,
) -> EnfoldConfig:
    """`preset` with the dataset's views, state/action keys and sizes, fps and (one-task) instruction."""
    available = dataset.camera_keys
    if not available:
        raise DatasetError(f"{dataset.root}: the dataset has no camera feature (video or image)")
    cameras = list(cameras) if cameras else available
    unknown = [c for c in cameras if c not in available]
    if unknown:
        raise DatasetError(f"{dataset.root}: --cameras {unknown} are not camera features of the dataset ({available})")
    vectors = _vector_features(dataset)
    state_key = _pick("state", state_key, STATE_KEYS, vectors, "--state-key")
    action_key = _pick("action", action_key, ACTION_KEYS, vectors, "--action-key")
    if state_key == action_key:
        raise DatasetError(f"{dataset.root}: the state and the action cannot both be {state_key!r}")

    unit = canvas_unit(preset)
    height = preset.views[0].height
    if height % unit:
        raise ValueError(f"preset {preset.name!r}: its first view's height {height} is not a multiple of {unit}")
    prefix, names = view_names(cameras)
    views, left = [], 0
    for key in cameras:
        h, w = camera_size(key, dataset.features[key])
        width = max(unit, round(height * w / h / unit) * unit)
        views.append(ViewLayout(names[key], height, width, 0, left))
        left += width
    data = dataclasses.replace(
        preset.data,
        state_key=state_key,
        action_key=action_key,
        image_key_prefix=prefix,
        image_fit="crop",
        fps=int(dataset.fps),
        instruction=dataset.tasks[0] if len(dataset.tasks) == 1 else None,
    )
    action_head = dataclasses.replace(preset.action_head, state_dim=vectors[state_key], action_dim=vectors[action_key])
    return preset.replace(
        name=name or f"{preset.name}-{dataset.root.name}", views=tuple(views), data=data, action_head=action_head
    )

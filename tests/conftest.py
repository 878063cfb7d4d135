"""Shared fixtures: the tiny preset, one real (offline) text encoder per session, random batches."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from enfold import Enfold, EnfoldBatch, get_preset
from enfold.models.text_encoder import build_text_encoder

INSTRUCTIONS = ["push the puck to the goal", "open the drawer"]

# tests/interop run against the real `lerobot` in its own environment (`make interop`), never in the default run
try:
    import lerobot  # noqa: F401
except ImportError:
    collect_ignore = ["interop"]


# The slowest files first (measured with --durations): `make test` hands each xdist worker a whole file
# (--dist loadfile, so a module's fixture is built once) when it runs low, so the long files start at once and the
# short ones fill in at the end instead of one worker finishing a long file alone. Order only, for CI time.
SLOWEST_FILES = ("test_study.py", "test_training.py", "test_demo.py", "test_collect.py")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(SLOWEST_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order


def sampled_preset(name: str = "tiny"):
    """The preset with its action flow sampled from N(0, I) (the tiny preset's chunks start from 0, one per
    observation): for tests of noise streams, seeds and reseeding."""
    config = get_preset(name)
    return config.replace(action_head=dataclasses.replace(config.action_head, noise_scale=1.0))


@pytest.fixture(scope="session")
def tiny_config():
    return get_preset("tiny")


@pytest.fixture(scope="session")
def text_encoder(tiny_config):
    return build_text_encoder(tiny_config.text)


@pytest.fixture
def tiny_model(tiny_config, text_encoder):
    torch.manual_seed(0)
    return Enfold(tiny_config, text_encoder=text_encoder)


def make_batch(config, batch_size: int = 2, seed: int = 0, with_video: bool = True) -> EnfoldBatch:
    g = torch.Generator().manual_seed(seed)
    views = {v.name: torch.rand(batch_size, 3, v.height, v.width, generator=g) for v in config.views}
    frames = 1 + config.temporal.vae_future_frames
    video = {v.name: torch.rand(batch_size, frames, 3, v.height, v.width, generator=g) for v in config.views}
    horizon, action_dim = config.temporal.action_horizon, config.action_head.action_dim
    is_pad = torch.zeros(batch_size, horizon, dtype=torch.bool)
    is_pad[0, horizon - 5 :] = True
    return EnfoldBatch(
        views=views,
        state=torch.randn(batch_size, config.action_head.state_dim, generator=g),
        actions=torch.randn(batch_size, horizon, action_dim, generator=g),
        instruction=[INSTRUCTIONS[i % 2] for i in range(batch_size)],
        action_is_pad=is_pad,
        video=video if with_video else None,
    )


@pytest.fixture
def tiny_batch(tiny_config):
    return make_batch(tiny_config)


def with_latents(model: Enfold, batch: EnfoldBatch) -> EnfoldBatch:
    """The same batch with the frozen VAE's latents and the text features precomputed (as the caches will)."""
    with torch.no_grad():
        latents = model._future_latents(batch)
    text = model.encode_text(batch.instruction, batch.state.shape[0])
    return dataclasses.replace(batch, video=None, video_latents=latents, text=text)


class CallCounter:
    """Counts the forward calls of a module (hooks run again when a checkpointed region is recomputed)."""

    def __init__(self, module: torch.nn.Module) -> None:
        self.count = 0
        module.register_forward_hook(self._hook)

    def _hook(self, *_args) -> None:
        self.count += 1


def synthetic_episode(length: int, seed: int, image_size: tuple[int, int] = (64, 64)) -> dict:
    """Frames whose brightness encodes the frame index (so a wrong decoded frame is visible), random state/action."""
    import numpy as np

    rng = np.random.default_rng(seed)
    ramp = np.linspace(16, 239, length).astype(np.uint8)
    scene = np.broadcast_to(ramp[:, None, None, None], (length, *image_size, 3)).copy()
    scene[..., 1] = (seed * 37) % 200  # a per-episode colour
    gripper = scene.copy()
    gripper[:, : image_size[0] // 2] = 255 - gripper[:, : image_size[0] // 2]
    return {
        "observation.images.scene": scene,
        "observation.images.gripper": gripper,
        "observation.state": rng.normal(size=(length, 4)).astype(np.float32),
        "action": rng.normal(size=(length, 4)).astype(np.float32),
    }


TINY_FEATURES = {
    "observation.images.scene": {"dtype": "video", "shape": [64, 64, 3]},
    "observation.images.gripper": {"dtype": "video", "shape": [64, 64, 3]},
    "observation.state": {"dtype": "float32", "shape": [4], "names": ["x", "y", "z", "gripper"]},
    "action": {"dtype": "float32", "shape": [4], "names": ["dx", "dy", "dz", "grip"]},
}


def write_synthetic_dataset(root, lengths=(40, 45, 50), features=None, vcodec="h264"):
    from enfold.data.lerobot import LeRobotWriter

    features = features or TINY_FEATURES
    episodes = []
    with LeRobotWriter(root, fps=20, features=features, robot_type="sawyer", vcodec=vcodec) as writer:
        for i, length in enumerate(lengths):
            episode = synthetic_episode(length, seed=i)
            episode = {k: v for k, v in episode.items() if k in features}
            episodes.append(episode)
            writer.add_episode(episode, INSTRUCTIONS[i % 2])
        writer.finalize()
    return episodes

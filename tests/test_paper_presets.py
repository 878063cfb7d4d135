"""A whole training step at the paper's geometry, on the meta device (shapes only, no memory)."""

from __future__ import annotations

import pytest
import torch

import enfold.models.enfold as enfold_module
from enfold import EnfoldBatch, get_preset
from enfold.models.summary import meta_model
from enfold.models.text_encoder import TextFeatures


@pytest.mark.parametrize("name", ["paper-libero", "paper-robotwin", "paper-real"])
def test_training_step_shapes_at_paper_size(name, monkeypatch):
    config = get_preset(name)
    model = meta_model(config)
    seen = {}
    original = enfold_module.g2r_loss
    monkeypatch.setattr(enfold_module, "g2r_loss", lambda p, t, b: seen.update(p=p, t=t) or original(p, t, b))
    batch_size, frames = 2, 1 + config.temporal.vae_future_frames
    with torch.device("meta"):
        batch = EnfoldBatch(
            views={v.name: torch.rand(batch_size, 3, v.height, v.width) for v in config.views},
            video={v.name: torch.rand(batch_size, frames, 3, v.height, v.width) for v in config.views},
            text=TextFeatures(
                torch.rand(batch_size, config.text.pooled_dim),
                torch.rand(batch_size, 12, config.text.token_dim),
                torch.ones(batch_size, 12, dtype=torch.bool),
            ),
            state=torch.rand(batch_size, config.action_head.state_dim),
            actions=torch.rand(batch_size, 32, config.action_head.action_dim),
        )
        losses = model.compute_losses(batch)
    t, h, w = config.generator_grid
    assert t == 2  # 1 + 8 frames at stride 4 -> 1 + 2 latent frames, the clean one excluded from the target
    assert seen["t"].shape == seen["p"].shape == (batch_size, t * h * w, 8192)
    assert losses.total.shape == ()

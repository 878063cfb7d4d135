"""The three losses fall when the tiny model trains on one fixed batch (real thresholds, ~100 CPU steps)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from conftest import make_batch, with_latents
from enfold import Enfold


def test_losses_decrease_on_a_fixed_batch(tiny_model):
    torch.manual_seed(0)
    batch = with_latents(tiny_model, make_batch(tiny_model.config, batch_size=4))
    optimizer = torch.optim.AdamW(tiny_model.trainable_parameters(), lr=1e-3, weight_decay=0.01)
    history = []
    for _ in range(100):
        # the same noise and timesteps every step: a fixed problem the model can fit
        losses = tiny_model.compute_losses(batch, generator=torch.Generator().manual_seed(0))
        optimizer.zero_grad()
        losses.total.backward()
        torch.nn.utils.clip_grad_norm_(tiny_model.trainable_parameters(), 1.0)
        optimizer.step()
        history.append(losses.as_floats())

    def mean(name, window):
        return sum(h[name] for h in window) / len(window)

    first, last = history[:5], history[-5:]
    assert all(torch.isfinite(torch.tensor(list(h.values()))).all() for h in history)
    assert mean("r2g", last) < 0.1 * mean("r2g", first), history[-1]
    assert mean("action", last) < 0.1 * mean("action", first), history[-1]
    assert mean("g2r", last) < 0.75 * mean("g2r", first), history[-1]
    assert mean("total", last) < 0.4 * mean("total", first)


def test_action_samples_draw_k_noisy_chunks_per_window_each_read_from_its_own_window(tiny_config, text_encoder):
    config = tiny_config.replace(loss=dataclasses.replace(tiny_config.loss, variant="action-only", action_samples=3))
    torch.manual_seed(0)
    model = Enfold(config, text_encoder=text_encoder)
    batch = make_batch(config, batch_size=2)
    head, seen = model.action_head, {}
    context, velocity = head.context, head.velocity

    def recording_context(z, state):
        seen["z"], seen["state"] = z, state
        return context(z, state)

    def recording_velocity(noisy, sigmas, ctx):
        seen["noisy"], seen["sigmas"] = noisy, sigmas
        seen["out"] = velocity(noisy, sigmas, ctx)
        return seen["out"]

    head.context, head.velocity = recording_context, recording_velocity
    losses = model.compute_losses(batch, generator=torch.Generator().manual_seed(0))
    assert seen["noisy"].shape[0] == 6 and len(set(seen["sigmas"].tolist())) == 6  # 3 distinct draws per window
    with torch.no_grad():  # row r is draw r % 3 of window r // 3: the reference path, window by window
        for row in range(6):
            window = row // 3
            reference = head.velocity_uncached(
                seen["noisy"][row : row + 1],
                seen["sigmas"][row : row + 1],
                seen["z"][window : window + 1],
                seen["state"][window : window + 1],
            )
            torch.testing.assert_close(seen["out"][row : row + 1], reference, atol=1e-5, rtol=1e-4)
    losses.action.backward()  # the k draws still train the encoder in action-only (its route)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.encoder.parameters())
    with pytest.raises(ValueError, match="action_samples"):
        config.replace(loss=dataclasses.replace(config.loss, action_samples=0))

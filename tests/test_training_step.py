"""The three losses fall when the tiny model trains on one fixed batch (real thresholds, ~100 CPU steps)."""

from __future__ import annotations

import torch

from conftest import make_batch, with_latents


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

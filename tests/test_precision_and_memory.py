"""bf16 (autocast and bf16 weights) and gradient checkpointing give the same computation."""

from __future__ import annotations

import torch

from conftest import CallCounter
from enfold import Enfold


def test_bf16_autocast_training_and_bf16_control(tiny_model, tiny_batch):
    with torch.autocast("cpu", dtype=torch.bfloat16):
        losses = tiny_model.compute_losses(tiny_batch, generator=torch.Generator().manual_seed(0))
    reference = tiny_model.compute_losses(tiny_batch, generator=torch.Generator().manual_seed(0))
    for name, value in losses.as_floats().items():
        assert abs(value - reference.as_floats()[name]) < 0.05 * abs(reference.as_floats()[name]) + 0.02, name
    losses.total.backward()
    policy = tiny_model.to(torch.bfloat16).eval()
    obs = {"views": {k: v[0] for k, v in tiny_batch.views.items()}, "state": tiny_batch.state[0]}
    chunk = policy.act(obs, "open the drawer")
    assert chunk.dtype == torch.float32 and torch.isfinite(chunk).all()
    video = policy.imagine(obs, "open the drawer", num_steps=2)
    assert video.dtype == torch.float32 and torch.isfinite(video).all()


def test_gradient_checkpointing_gives_the_same_gradients(tiny_config, tiny_batch, text_encoder):
    grads = []
    for checkpointing in (False, True):
        torch.manual_seed(0)
        model = Enfold(tiny_config, text_encoder=text_encoder).train()
        if checkpointing:
            model.enable_gradient_checkpointing()
        encoder_calls = CallCounter(model.encoder.vit.model.layer[-1].mlp)
        generator_calls = CallCounter(model.generator.transformer.transformer_blocks[-1].ff)
        model.compute_losses(tiny_batch, generator=torch.Generator().manual_seed(1)).total.backward()
        runs = 2 if checkpointing else 1  # inside a checkpointed block, modules run again in backward
        assert (encoder_calls.count, generator_calls.count) == (runs, runs)
        grads.append({n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys()
    for name in grads[0]:
        assert torch.allclose(grads[0][name], grads[1][name], atol=1e-5), name

"""Eq. (gradient_flow): each loss reaches exactly the parameters the paper routes it to."""

from __future__ import annotations

import dataclasses

import pytest
import torch

import enfold.models.enfold as enfold_module
from conftest import CallCounter, make_batch
from enfold import Enfold
from enfold.models.config import VARIANTS

LOSSES = ("g2r", "r2g", "action")

# variant -> component -> the losses whose gradient must reach every trainable parameter of it, and no other
ROUTES = {
    "multi-level": {"encoder": {"g2r"}, "prediction_head": {"g2r"}, "generator": {"r2g"}, "action_head": {"action"}},
    "single-level": {"encoder": {"g2r"}, "prediction_head": {"g2r"}, "generator": {"r2g"}, "action_head": {"action"}},
    "video-only": {"encoder": {"g2r"}, "prediction_head": {"g2r"}, "generator": {"r2g"}, "action_head": {"action"}},
    "future-pixels": {"encoder": {"g2r"}, "prediction_head": {"g2r"}, "action_head": {"action"}},
    "action-only": {"encoder": {"action"}, "action_head": {"action"}},
}
# the only parameters that may be frozen: the VAE, DINOv3's mask token (masked-image pretraining only) and its final
# norm where z is read only detached (no loss reaches it: pretrained as loaded, or a fresh LayerNorm's identity)
FROZEN = {
    variant: (
        "vae.",
        "encoder.vit.embeddings.mask_token",
        *(("encoder.vit.norm.",) if variant != "action-only" else ()),
    )
    for variant in VARIANTS
}


def _grad_norms(module: torch.nn.Module) -> float:
    total = 0.0
    for p in module.parameters():
        if p.grad is not None:
            total += float(p.grad.abs().sum())
    return total


def _components(model):
    return {
        "encoder": model.encoder,
        "prediction_head": model.prediction_head,
        "generator": model.generator,
        "action_head": model.action_head,
        "vae": model.vae,
    }


HEAD_INPUTS = {"as-preset": {}, "keypoints, no state": {"keypoints": 4, "reads_state": False}}


@pytest.mark.parametrize("head_inputs", HEAD_INPUTS)
@pytest.mark.parametrize("variant", VARIANTS)
def test_every_parameter_is_trained_by_exactly_its_route(tiny_config, tiny_batch, text_encoder, variant, head_inputs):
    assert set(ROUTES) == set(VARIANTS)
    config = tiny_config.replace(
        loss=dataclasses.replace(tiny_config.loss, variant=variant),
        action_head=dataclasses.replace(tiny_config.action_head, **HEAD_INPUTS[head_inputs]),
    )
    torch.manual_seed(0)
    model = Enfold(config, text_encoder=text_encoder)
    reached: dict[str, set[str]] = {name: set() for name, p in model.named_parameters() if p.requires_grad}
    for loss_name in LOSSES:
        model.zero_grad(set_to_none=True)
        loss = getattr(model.compute_losses(tiny_batch, generator=torch.Generator().manual_seed(0)), loss_name)
        if loss.requires_grad:
            loss.backward()
        for name, p in model.named_parameters():
            if p.grad is not None and p.grad.abs().sum() > 0:
                assert p.requires_grad, f"{variant}: frozen {name} received {loss_name} gradient"
                reached[name].add(loss_name)
    wrong = {name: sorted(losses) for name, losses in reached.items() if losses != ROUTES[variant][name.split(".")[0]]}
    assert not wrong, f"{variant}: parameters reached by other losses than their route's: {wrong}"
    frozen = [name for name, p in model.named_parameters() if not p.requires_grad]
    unexpected = [name for name in frozen if not name.startswith(FROZEN[variant])]
    assert not unexpected, f"{variant}: frozen parameters outside the listed ones: {unexpected}"
    assert any(name.startswith("vae.") for name in frozen) == model.config.uses_generator
    assert all(not p.requires_grad for p in text_encoder.parameters())


@pytest.mark.parametrize(
    ("loss_name", "reached"),
    [
        ("r2g", {"generator"}),
        ("g2r", {"encoder", "prediction_head"}),
        ("action", {"action_head"}),
    ],
)
def test_each_loss_reaches_only_its_route(tiny_model, tiny_batch, loss_name, reached):
    losses = tiny_model.compute_losses(tiny_batch, generator=torch.Generator().manual_seed(0))
    getattr(losses, loss_name).backward()
    for name, module in _components(tiny_model).items():
        norm = _grad_norms(module)
        if name in reached:
            assert norm > 0, f"{loss_name} must train {name}"
        else:
            assert norm == 0, f"{loss_name} leaked gradient into {name} (|grad| = {norm})"


def test_total_loss_never_reaches_frozen_parts(tiny_model, tiny_batch, text_encoder):
    tiny_model.compute_losses(tiny_batch).total.backward()
    assert all(p.grad is None for p in tiny_model.vae.parameters())
    assert all(not p.requires_grad for p in tiny_model.vae.parameters())
    assert all(p.grad is None for p in text_encoder.parameters())
    # every trainable component did receive gradient from the total
    for name in ("encoder", "prediction_head", "generator", "action_head"):
        assert _grad_norms(getattr(tiny_model, name)) > 0, name


def test_one_generator_forward_per_step_and_detached_target(tiny_model, tiny_batch, monkeypatch):
    generator_calls = CallCounter(tiny_model.generator)
    block_calls = CallCounter(tiny_model.generator.transformer.transformer_blocks[0])
    seen = {}
    original = enfold_module.g2r_loss

    def spy(prediction, target, beta):
        seen["prediction"], seen["target"] = prediction, target
        return original(prediction, target, beta)

    monkeypatch.setattr(enfold_module, "g2r_loss", spy)
    losses = tiny_model.compute_losses(tiny_batch)
    assert (generator_calls.count, block_calls.count) == (1, 1)
    assert seen["target"].grad_fn is None and not seen["target"].requires_grad
    assert seen["prediction"].grad_fn is not None
    config = tiny_model.config
    t, h, w = config.generator_grid
    assert seen["target"].shape == (2, t * h * w, config.g2r_target_dim)
    # target is LayerNormed without affine: zero mean, unit variance per token
    assert seen["target"].mean(-1).abs().max() < 1e-4
    assert (seen["target"].var(-1, unbiased=False) - 1).abs().max() < 1e-2
    losses.total.backward()
    assert generator_calls.count == 1  # backward does not re-run the generator


def test_task_shift_feeds_the_task_head_alone_and_keeps_the_routes(tiny_model, tiny_batch):
    from enfold.data.augment import task_shift

    def losses(batch):
        tiny_model.zero_grad(set_to_none=True)
        return tiny_model.compute_losses(batch, generator=torch.Generator().manual_seed(0))

    base = losses(tiny_batch).as_floats()
    assert losses(dataclasses.replace(tiny_batch, task_views=tiny_batch.views)).as_floats() == pytest.approx(base)
    shifted = task_shift(tiny_batch, 4, torch.Generator().manual_seed(1))
    assert shifted.views is tiny_batch.views and shifted.video is tiny_batch.video
    moved = losses(shifted)
    assert moved.g2r.item() == pytest.approx(base["g2r"]) and moved.r2g.item() == pytest.approx(base["r2g"])
    assert moved.action.item() != pytest.approx(base["action"])  # the head reads the shifted views' z
    moved.action.backward()
    assert _grad_norms(tiny_model.encoder) == 0 and _grad_norms(tiny_model.action_head) > 0
    losses(shifted).g2r.backward()
    assert _grad_norms(tiny_model.encoder) > 0 and _grad_norms(tiny_model.action_head) == 0


def test_action_only_reads_the_task_views_with_its_encoder(tiny_config, tiny_batch, text_encoder):
    config = tiny_config.replace(loss=dataclasses.replace(tiny_config.loss, variant="action-only"))
    torch.manual_seed(0)
    model = Enfold(config, text_encoder=text_encoder)
    other = make_batch(tiny_config, seed=3).views
    with_task = model.compute_losses(
        dataclasses.replace(tiny_batch, task_views=other), torch.Generator().manual_seed(0)
    )
    as_views = model.compute_losses(dataclasses.replace(tiny_batch, views=other), torch.Generator().manual_seed(0))
    assert with_task.action.item() == pytest.approx(as_views.action.item())  # its encoder is the task's: same input
    assert with_task.action.item() != pytest.approx(
        model.compute_losses(tiny_batch, torch.Generator().manual_seed(0)).action.item()
    )
    with_task.action.backward()
    assert _grad_norms(model.encoder) > 0
    with pytest.raises(ValueError, match="random_shift shifts all"):
        tiny_config.replace(training=dataclasses.replace(tiny_config.training, task_shift=4, random_shift=4))
    bad = {k: v[..., :-1] for k, v in tiny_batch.views.items()}
    with pytest.raises(ValueError, match=r"task_views\["):
        model.compute_losses(dataclasses.replace(tiny_batch, task_views=bad))


def test_action_head_stage_reaches_the_head_alone_with_joint_trainings_task_loss(tiny_config, tiny_batch, text_encoder):
    from enfold import CONTROL

    torch.manual_seed(0)
    joint = Enfold(tiny_config, text_encoder=text_encoder)
    torch.manual_seed(0)
    head_only = Enfold(tiny_config, components=CONTROL, text_encoder=text_encoder)
    head_only.load_state_dict(joint.state_dict(), strict=False)
    losses = head_only(tiny_batch, generator=torch.Generator().manual_seed(0), stage="action-head")
    assert losses.g2r.item() == losses.r2g.item() == 0.0 and losses.total.item() == losses.action.item() > 0
    losses.total.backward()
    assert all(p.grad is None for p in head_only.encoder.parameters())  # no graph through U: nothing to decay
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head_only.action_head.parameters())
    # it is joint training's task loss on the loaded U's z (the same head, the same draws of (t, noise))
    batch_size = tiny_batch.state.shape[0]
    with torch.no_grad():
        text = joint.encode_text(tiny_batch.instruction, batch_size).pooled
        z = joint.encoder(joint.canvas(tiny_batch.views), text).z
    state, actions = tiny_batch.state.float(), tiny_batch.actions.float()
    expected = joint._task_loss(z, state, actions, tiny_batch, torch.Generator().manual_seed(0))
    assert losses.action.item() == pytest.approx(expected.item(), rel=1e-5)
    with pytest.raises(ValueError, match="stage must be"):
        head_only(tiny_batch, stage="head")

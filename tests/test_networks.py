"""Each network against a reference: the generator's written-out forward against diffusers' own, the action head's
cached context against one masked pass, the encoder's text insertion and taps."""

from __future__ import annotations

import dataclasses
import types

import pytest
import torch
import torch.nn.functional as F
from diffusers.models.transformers import transformer_cosmos

from conftest import CallCounter
from enfold.models.action_head import ActionHead, grid_sincos
from enfold.models.config import ActionHeadConfig, get_preset
from enfold.models.encoder import ConvStem
from enfold.models.enfold import Enfold
from enfold.models.layers import apply_rope


def test_generator_forward_matches_diffusers(tiny_model, monkeypatch):
    # diffusers resizes the padding mask with torchvision; give its module a nearest-neighbour stand-in
    fake = types.SimpleNamespace(
        functional=types.SimpleNamespace(resize=lambda x, size, interpolation: F.interpolate(x, size, mode="nearest")),
        InterpolationMode=types.SimpleNamespace(NEAREST="nearest"),
    )
    monkeypatch.setattr(transformer_cosmos, "transforms", fake, raising=False)
    gen = tiny_model.generator.eval()
    torch.manual_seed(0)
    b, c, t, h, w = 2, tiny_model.config.vae.z_dim, 3, 8, 16
    latents = torch.randn(b, c, t, h, w)
    frame_sigmas = torch.tensor([[1e-4, 0.7, 0.7], [1e-4, 0.2, 0.2]])
    condition = torch.zeros(b, 1, t, h, w)
    condition[:, :, 0] = 1
    text = torch.randn(b, 5, tiny_model.config.text.token_dim)
    text_mask = torch.tensor([[True] * 5, [True] * 3 + [False] * 2])
    taps = tiny_model.config.generator.tap_layers
    ours = gen(latents, frame_sigmas, condition, text, text_mask, z=None, taps=taps)
    theirs = gen.transformer(
        hidden_states=latents,
        timestep=frame_sigmas.view(b, 1, t, 1, 1),
        encoder_hidden_states=text,
        attention_mask=text_mask,
        condition_mask=condition,
        padding_mask=torch.zeros(1, 1, 64, 128),
        return_dict=False,
    )[0]
    assert torch.allclose(ours.velocity, theirs, atol=1e-5)
    assert len(ours.taps) == len(tiny_model.config.generator.tap_layers)
    # z tokens do change the generator's output (R2G conditioning is live)
    z = torch.randn(b, 4, tiny_model.config.encoder.hidden_size)
    assert not torch.allclose(gen(latents, frame_sigmas, condition, text, text_mask, z).velocity, ours.velocity)


def test_action_head_cached_context_equals_one_masked_pass():
    torch.manual_seed(0)
    head = ActionHead(
        ActionHeadConfig(num_layers=2, hidden_size=32, num_heads=4, time_embed_dim=16, action_dim=3, state_dim=2),
        z_dim=8,
        horizon=6,
    ).eval()
    z, state = torch.randn(2, 5, 8), torch.randn(2, 2)
    noisy, sigmas = torch.randn(2, 6, 3), torch.tensor([0.9, 0.3])
    cached = head.velocity(noisy, sigmas, head.context(z, state))

    # reference: the whole sequence at once, prefix tokens blind to the suffix
    x = torch.cat(
        [
            head.z_proj(z),
            head.state_proj(state).unsqueeze(1),
            head.time_embed(sigmas).unsqueeze(1),
            head.action_in(noisy),
        ],
        dim=1,
    )
    n_prefix, n = 6, x.shape[1]
    allowed = torch.ones(n, n, dtype=torch.bool)
    allowed[:n_prefix, n_prefix:] = False
    cos, sin = head._rope(0, n, x.device)
    for block in head.blocks:
        bsz, length, d = x.shape
        q, k, v = block.qkv(block.norm1(x)).view(bsz, length, 3, block.num_heads, -1).permute(2, 0, 3, 1, 4)
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        attn = F.scaled_dot_product_attention(q, k, v, attn_mask=allowed)
        x = x + block.proj(attn.transpose(1, 2).reshape(bsz, length, d))
        x = x + block.mlp(block.norm2(x))
    reference = head.action_out(head.norm_out(x[:, n_prefix + 1 :]))
    assert torch.allclose(cached, reference, atol=1e-5)


def test_merged_z_tokens_are_each_block_concatenated():
    torch.manual_seed(0)
    config = ActionHeadConfig(num_layers=1, hidden_size=16, num_heads=2, time_embed_dim=8, action_dim=2, state_dim=3)
    head = ActionHead(dataclasses.replace(config, z_merge=2), z_dim=4, horizon=5, z_grid=(2, 4))
    z, state = torch.randn(3, 8, 4), torch.randn(3, 3)
    grid = z.view(3, 2, 4, 4)  # rows x columns of patch tokens
    blocks = [torch.cat([grid[:, r, c], grid[:, r, c + 1], grid[:, r + 1, c], grid[:, r + 1, c + 1]], -1) for r, c in
              ((0, 0), (0, 2))]  # fmt: skip
    expected = head.z_proj(torch.stack(blocks, 1))
    prefix = head._prefix(z, state)
    assert prefix.shape == (3, 3, 16)  # two merged tokens and the state token
    assert torch.allclose(prefix[:, :2], expected, atol=1e-6)
    changed = z.clone()
    changed[:, 6] += 1.0  # row 1, column 2: the second block only
    moved = (head._prefix(changed, state) - prefix).abs().amax(-1)
    assert moved[:, 0].max() == 0 and moved[:, 1].min() > 0
    with pytest.raises(ValueError, match="does not tile"):
        ActionHead(dataclasses.replace(config, z_merge=3), z_dim=4, horizon=5, z_grid=(2, 4))
    with pytest.raises(ValueError, match="z_merge 3 must tile every view"):
        tiny = get_preset("tiny")
        tiny.replace(action_head=dataclasses.replace(tiny.action_head, z_merge=3))


def test_z_position_codes_each_merged_token_by_its_row_and_column():
    torch.manual_seed(0)
    config = ActionHeadConfig(num_layers=1, hidden_size=16, num_heads=2, time_embed_dim=8, action_dim=2, state_dim=3)
    plain = ActionHead(dataclasses.replace(config, z_merge=2), z_dim=4, horizon=5, z_grid=(4, 6))
    coded = ActionHead(dataclasses.replace(config, z_merge=2, z_position="sincos"), z_dim=4, horizon=5, z_grid=(4, 6))
    coded.load_state_dict(plain.state_dict())  # the code is a fixed buffer outside the checkpoint: same keys
    z, state = torch.randn(3, 24, 4), torch.randn(3, 3)
    code = grid_sincos((2, 3), 16)  # the merged grid: 2 rows x 3 columns
    assert torch.allclose(coded._prefix(z, state)[:, :6], plain._prefix(z, state)[:, :6] + code, atol=1e-6)
    assert torch.equal(coded._prefix(z, state)[:, 6], plain._prefix(z, state)[:, 6])  # the state token: no code
    rows, cols = code[:, :8].view(2, 3, 8), code[:, 8:].view(2, 3, 8)
    assert torch.equal(rows[:, 0], rows[:, 2]) and not torch.equal(rows[0, 0], rows[1, 0])  # row half: the row
    assert torch.equal(cols[0], cols[1]) and not torch.equal(cols[0, 0], cols[0, 1])  # column half: the column
    assert len({tuple(c.tolist()) for c in code}) == 6  # no two tokens share a code
    with pytest.raises(ValueError, match="divisible by 4"):
        grid_sincos((2, 3), 18)
    with pytest.raises(ValueError, match="needs z's patch grid"):
        ActionHead(dataclasses.replace(config, z_position="sincos"), z_dim=4, horizon=5)
    with pytest.raises(ValueError, match="z_position must be one of"):
        tiny = get_preset("tiny")
        tiny.replace(action_head=dataclasses.replace(tiny.action_head, z_position="learned"))


def test_keypoint_readout_finds_where_a_feature_is_and_trains_from_the_action_loss():
    torch.manual_seed(0)
    config = ActionHeadConfig(num_layers=1, hidden_size=16, num_heads=2, time_embed_dim=8, action_dim=2, state_dim=3)
    head = ActionHead(dataclasses.replace(config, keypoints=2), z_dim=4, horizon=5, z_grid=(3, 5))
    readout = head.keypoints
    with torch.no_grad():  # keypoint 0 scores feature 0, keypoint 1 feature 1, sharply
        readout.score.weight.copy_(torch.tensor([[50.0, 0, 0, 0], [0, 50.0, 0, 0]]))
        readout.score.bias.zero_()
    z = torch.zeros(2, 15, 4)
    z[0, 1 * 5 + 4, 0] = 1.0  # sample 0: feature 0 at row 1, column 4
    z[1, 2 * 5 + 0, 0] = 1.0  # sample 1: at row 2, column 0
    z[:, 0, 1] = 1.0  # feature 1 at row 0, column 0 in both
    positions = readout.positions(z)  # (B, K, 2) in [-1, 1]: (row, column)
    assert torch.allclose(positions[:, 0], torch.tensor([[0.0, 1.0], [1.0, -1.0]]), atol=1e-3)
    assert torch.allclose(positions[:, 1], torch.tensor([[-1.0, -1.0], [-1.0, -1.0]]), atol=1e-3)
    state = torch.randn(2, 3)
    prefix = head._prefix(z, state)
    assert prefix.shape == (2, 15 + 1 + 1, 16)  # z tokens, the keypoint token, the state token
    assert torch.allclose(prefix[:, 15], readout.proj(positions.flatten(1)), atol=1e-6)
    # the token moves when the feature moves, and the action loss reaches the score maps
    moved = z.clone()
    moved[0, 1 * 5 + 4, 0], moved[0, 3, 0] = 0.0, 1.0
    assert not torch.allclose(head._prefix(moved, state)[0, 15], prefix[0, 15])
    noisy, sigmas = torch.randn(2, 5, 2), torch.tensor([0.5, 0.2])
    head.velocity(noisy, sigmas, head.context(torch.randn(2, 15, 4), state)).square().mean().backward()
    assert readout.score.weight.grad.abs().sum() > 0 and readout.proj.weight.grad.abs().sum() > 0
    assert torch.allclose(
        head.velocity(noisy, sigmas, head.context(z, state)), head.velocity_uncached(noisy, sigmas, z, state), atol=1e-5
    )
    with pytest.raises(ValueError, match="z has 14 tokens, the patch grid 15"):
        readout.positions(torch.zeros(2, 14, 4))
    with pytest.raises(ValueError, match="needs z's patch grid"):
        ActionHead(dataclasses.replace(config, keypoints=2), z_dim=4, horizon=5)
    with pytest.raises(ValueError, match="keypoints must be >= 0"):
        tiny = get_preset("tiny")
        tiny.replace(action_head=dataclasses.replace(tiny.action_head, keypoints=-1))


def test_a_head_that_reads_no_state_has_no_state_token():
    torch.manual_seed(0)
    config = ActionHeadConfig(num_layers=1, hidden_size=16, num_heads=2, time_embed_dim=8, action_dim=2, state_dim=3)
    head = ActionHead(dataclasses.replace(config, reads_state=False), z_dim=4, horizon=5)
    assert head.state_proj is None
    z, state = torch.randn(2, 6, 4), torch.randn(2, 3)
    assert head._prefix(z, state).shape == (2, 6, 16)  # the z tokens alone
    noise = torch.randn(2, 5, 2)
    chunk = head.sample(z, state, noise=noise)
    assert torch.equal(head.sample(z, state + 5.0, noise=noise), chunk)  # the state does not matter
    assert not torch.equal(head.sample(z + 1.0, state, noise=noise), chunk)
    reading = ActionHead(config, z_dim=4, horizon=5)
    assert reading._prefix(z, state).shape == (2, 7, 16)


def test_sampling_computes_the_context_once_per_chunk():
    head = ActionHead(
        ActionHeadConfig(
            num_layers=1, hidden_size=16, num_heads=2, time_embed_dim=8, action_dim=2, state_dim=2, sampling_steps=10
        ),
        z_dim=4,
        horizon=5,
    )
    context_calls, step_calls = CallCounter(head.z_proj), CallCounter(head.action_in)
    chunk = head.sample(torch.randn(1, 3, 4), torch.randn(1, 2))
    assert chunk.shape == (1, 5, 2)
    assert (context_calls.count, step_calls.count) == (1, 10)


def test_encoder_inserts_text_and_taps_every_level(tiny_model, text_encoder):
    config = tiny_model.config
    encoder = tiny_model.encoder.eval()
    n = config.encoder_grid[0] * config.encoder_grid[1]
    outputs: list[torch.Tensor] = []
    for layer in encoder.vit.model.layer:
        layer.register_forward_hook(lambda _m, _i, out: outputs.append(out[:, -n:]))
    canvas = torch.rand(1, 3, *config.canvas_size)
    feats = text_encoder.encode(["open the drawer", "close the window"])
    a = encoder(canvas, feats.pooled[:1])
    per_block_a, outputs[:] = list(outputs), []
    b = encoder(canvas, feats.pooled[1:])
    assert a.z.shape == (1, n, config.encoder.hidden_size)
    assert a.multi_level.shape == (1, n, config.multi_level_dim)
    # blocks before the insertion layer are blind to the instruction, blocks from it on are not
    for index, (out_a, out_b) in enumerate(zip(per_block_a, outputs, strict=True)):
        assert torch.equal(out_a, out_b) == (index < config.encoder.text_insert_layer), f"block {index}"
    # the multi-level tokens are the LayerNormed concatenation of the tapped blocks' patch tokens
    taps = torch.cat([per_block_a[i] for i in config.encoder.tap_layers], dim=-1)
    assert torch.allclose(a.multi_level, encoder.multi_level_norm(taps))
    # z is the final block's patch tokens after DINOv3's own final norm: no layer in between
    assert torch.allclose(a.z, encoder.vit.norm(per_block_a[-1]), atol=1e-6)
    assert not torch.allclose(a.z, b.z)


def test_conv_stem_replaces_the_patch_embedding_and_keeps_the_token_grid(text_encoder):
    base = get_preset("tiny")
    config = base.replace(encoder=dataclasses.replace(base.encoder, stem="conv", stem_channels=(8, 16, 32)))
    encoder = Enfold(config, components=("encoder", "action_head")).encoder
    stem = encoder.vit.embeddings.patch_embeddings
    assert isinstance(stem, ConvStem) and [m.stride for m in stem if isinstance(m, torch.nn.Conv2d)] == [
        (2, 2),
        (2, 2),
        (2, 2),
        (1, 1),
    ]
    canvas = torch.rand(2, 3, *config.canvas_size)
    out = encoder(canvas, text_encoder.encode(["open the drawer"] * 2).pooled)
    n = config.encoder_grid[0] * config.encoder_grid[1]
    assert out.z.shape == (2, n, config.encoder.hidden_size)
    out.multi_level.sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in stem.parameters())
    with pytest.raises(ValueError, match=r"log2\(8\) channels, got encoder.stem_channels \[8, 16\]"):
        base.replace(encoder=dataclasses.replace(base.encoder, stem="conv", stem_channels=(8, 16)))

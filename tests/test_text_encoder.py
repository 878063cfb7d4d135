"""The packaged all-MiniLM-L6-v2 (real weights, offline) and the on-disk embedding cache."""

from __future__ import annotations

import pytest
import torch

from enfold.models.text_encoder import CachedTextEncoder, TextFeatures


def test_minilm_gives_meaningful_features(text_encoder):
    feats = text_encoder.encode(["open the drawer", "pull the drawer open", "close the window"])
    assert feats.pooled.shape == (3, 384) and feats.tokens.shape[0] == 3 and feats.tokens.shape[-1] == 384
    pooled = torch.nn.functional.normalize(feats.pooled, dim=-1)
    similar, unrelated = float(pooled[0] @ pooled[1]), float(pooled[0] @ pooled[2])
    assert similar > unrelated + 0.1


def test_cache_reuses_stored_features(text_encoder, tmp_path, monkeypatch):
    cached = CachedTextEncoder(text_encoder, tmp_path)
    texts = ["open the drawer", "press the button from the top", "open the drawer"]
    first = cached.encode(texts)
    assert len(list(tmp_path.glob("*.safetensors"))) == 2  # one file per distinct instruction

    def refuse(_texts):
        raise AssertionError("the cache re-ran the text model")

    monkeypatch.setattr(text_encoder, "encode", refuse)
    second = CachedTextEncoder(text_encoder, tmp_path).encode(texts)
    for a, b in ((first.pooled, second.pooled), (first.tokens, second.tokens), (first.mask, second.mask)):
        assert torch.equal(a, b)
    direct = TextFeatures.stack([second])  # stacking one batch is the identity
    assert torch.equal(direct.tokens, second.tokens)
    # unpadded storage: the padded batch matches the encoder's own padded output where the mask is set
    monkeypatch.undo()
    reference = text_encoder.encode(texts)
    assert torch.allclose(reference.pooled, second.pooled, atol=1e-6)
    mask = reference.mask
    assert torch.allclose(reference.tokens[mask], second.tokens[second.mask], atol=1e-5)


def test_empty_instruction_is_refused(text_encoder):
    with pytest.raises(ValueError, match="instruction 1 is missing or empty"):
        text_encoder.encode(["open the drawer", ""])


def test_text_source_must_be_local(tmp_path):
    from enfold.models.config import TextConfig
    from enfold.models.text_encoder import HFTextEncoder

    with pytest.raises(FileNotFoundError, match="is not a local directory"):
        HFTextEncoder(TextConfig(source=str(tmp_path / "Cosmos-Reason1-7B")))

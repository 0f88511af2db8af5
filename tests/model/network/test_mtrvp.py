"""The assembly: its config, the variants end to end, and where the decoder looks (`context_attention`)."""

from __future__ import annotations

import math

import pytest
import torch

from common.errors import UsageError
from model.network.mtrvp import MTRVP, SIZES, VARIANTS, ModelConfig
from model.train import TrainConfig
from tests.support.networks import (
    DIMS,
    GRID_LAYOUTS,
    TINY,
    grid_model,
    grid_tokens,
    inputs,
    normalization,
)


def test_paper_sizes_are_the_defaults():
    config = ModelConfig()
    assert (config.d_model, config.n_heads, config.n_layers, config.d_intent, config.d_decoder,
            config.modes) == (768, 8, 4, 128, 512, 20)
    assert SIZES["paper"] == {}
    assert ModelConfig(variant="clip_dino").encoders == ("vit", "clip", "dino")
    assert ModelConfig(variant="fusion", image_encoder="thumbnail").encoders == ("thumbnail",)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("modes", [1, 20])
def test_output_shapes(variant, modes):
    model = MTRVP(ModelConfig(variant=variant, modes=modes, embedding_dims=DIMS, **TINY), normalization())
    trajectories, logits = model(*inputs())
    assert trajectories.shape == (3, modes, 20, 2) and logits.shape == (3, modes)
    assert torch.isfinite(trajectories).all() and torch.isfinite(logits).all()


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_variant_reads_the_image_and_the_intent(variant):
    model = MTRVP(ModelConfig(variant=variant, embedding_dims=DIMS, **TINY), normalization()).eval()
    past, intent, embeddings = inputs()
    reference, _ = model(past, intent, embeddings)
    other_image = {**embeddings, "vit": -embeddings["vit"]}
    assert not torch.allclose(model(past, intent, other_image)[0], reference)
    assert not torch.allclose(model(past, (intent + 1) % 4, embeddings)[0], reference)
    if variant == "clip_dino":
        other_query = {**embeddings, "dino": -embeddings["dino"]}
        assert not torch.allclose(model(past, intent, other_query)[0], reference)


def test_clip_dino_needs_the_query_embeddings():
    with pytest.raises(ValueError, match=r"lacks \['clip', 'dino'\]"):
        MTRVP(ModelConfig(variant="clip_dino", embedding_dims={"vit": 12}, **TINY), normalization())


@pytest.mark.parametrize("options, message", [
    (dict(intent="onehot"), r"--intent must be one of \['embedding', 'linear'\], got 'onehot'"),
    (dict(decoder="detr"), r"--decoder must be one of \['intent', 'modes'\], got 'detr'"),
    (dict(variant="vision"), r"--variant must be one of \['mtrvp', 'fusion', 'clip_dino'\], got 'vision'"),
    (dict(image_tokens="patches"), r"--image-tokens must be one of \['embedding', 'grid', 'cells'\], got 'patches'"),
    # the cells make one image token, among which fusion could not choose
    (dict(variant="fusion", image_tokens="cells"), "use --image-tokens grid with --variant fusion"),
    # the embedding is the front panorama's: the side cameras' tokens join tokens only
    (dict(side_tokens=True), "--side-tokens reads the side cameras' image tokens beside the front ones: give "
                             "--image-tokens grid or cells"),
])
def test_a_config_no_network_is_built_from_is_refused_by_the_config_once_with_its_message(options, message):
    config = ModelConfig(embedding_dims=DIMS, token_layouts=GRID_LAYOUTS, **TINY, **options)
    with pytest.raises(ValueError, match=message) as refused:
        config.check()
    with pytest.raises(ValueError) as built:
        MTRVP(config, normalization())
    assert str(built.value) == str(refused.value)
    # `train` refuses it before anything loads with the same line, as a usage error (exit 2)
    with pytest.raises(UsageError) as trained:
        TrainConfig(cache="cache", out="run", **options).validate()
    assert str(trained.value) == str(refused.value)


def _attention_by_hand(module: torch.nn.MultiheadAttention, query: torch.Tensor, keys: torch.Tensor) -> torch.Tensor:
    """softmax(q k^T / sqrt(head width)) of the module's own projections, the mean over its heads:
    [B, Q, e], [B, L, e] -> [B, Q, L]."""
    e, heads = module.embed_dim, module.num_heads
    weight, bias = module.in_proj_weight, module.in_proj_bias
    q = (query @ weight[:e].T + bias[:e]).unflatten(-1, (heads, e // heads)).transpose(1, 2)  # [B, H, Q, e/H]
    k = (keys @ weight[e:2 * e].T + bias[e:2 * e]).unflatten(-1, (heads, e // heads)).transpose(1, 2)  # [B, H, L, e/H]
    return (q @ k.transpose(-1, -2) / math.sqrt(e // heads)).softmax(-1).mean(1)


def _attention_inputs(module: torch.nn.Module, run) -> list[dict]:
    """What each call of `module` got during run(): its query and keys, and whether weights were asked for."""
    calls = []
    hook = module.register_forward_pre_hook(
        lambda _, args, kwargs: calls.append({"query": args[0], "keys": args[1],
                                              "need_weights": kwargs.get("need_weights")}), with_kwargs=True)
    try:
        run()
    finally:
        hook.remove()
    return calls


@pytest.mark.parametrize("decoder", ["intent", "modes"])
@pytest.mark.parametrize("image_tokens", ["embedding", "grid"])
@pytest.mark.parametrize("variant", VARIANTS)
def test_the_attention_is_the_softmax_of_the_decoders_own_projections_and_sums_to_one(variant, image_tokens,
                                                                                       decoder):
    options = {"decoder": decoder, "modes": 4}
    model = (grid_model(variant, **options) if image_tokens == "grid" else
             MTRVP(ModelConfig(variant=variant, embedding_dims=DIMS, **TINY, **options), normalization())).eval()
    past, intent, embeddings = inputs()
    tokens = grid_tokens() if image_tokens == "grid" else None
    with torch.no_grad():
        found = []
        calls = _attention_inputs(model.decoder.cross_attention,
                                  lambda: found.append(model.context_attention(past, intent, embeddings, tokens)))
        (attention,) = found
        by_hand = _attention_by_hand(model.decoder.cross_attention, calls[0]["query"], calls[0]["keys"])  # [B, Q, L]
        top1 = attention.logits.argmax(1) if decoder == "modes" else torch.zeros(3, dtype=torch.long)
        torch.testing.assert_close(attention.context, by_hand[torch.arange(3), top1])
        context_length = 16 + (0 if variant == "fusion" else 12 if image_tokens == "grid" else 1)
        assert attention.context.shape == (3, context_length)
        torch.testing.assert_close(attention.context.sum(-1), torch.ones(3))
        image = attention.image
        assert image.shape == (3, 12 if image_tokens == "grid" else 1)
        if variant == "fusion":
            assert attention.image_share is None and attention.image_tokens == 0
            (fusion,) = _attention_inputs(model.context.attention, lambda: model.context_attention(past, intent, embeddings, tokens))
            torch.testing.assert_close(attention.fusion, _attention_by_hand(model.context.attention, fusion["query"], fusion["keys"]))
            torch.testing.assert_close(image.sum(-1), torch.ones(3))  # through the fused states: all of it
        else:
            assert attention.fusion is None
            torch.testing.assert_close(attention.image_share, by_hand[torch.arange(3), top1, :image.shape[1]].sum(-1))
            assert ((attention.image_share > 0) & (attention.image_share < 1)).all()
        # the prediction is forward's
        trajectories, logits = model(past, intent, embeddings, tokens)
        torch.testing.assert_close(attention.trajectories, trajectories)
        torch.testing.assert_close(attention.logits, logits)


def test_the_attention_of_a_given_mode_is_that_modes_query():
    model = grid_model("mtrvp", decoder="modes", modes=4).eval()
    past, intent, embeddings = inputs()
    tokens = grid_tokens()
    chosen = torch.tensor([3, 0, 2])
    with torch.no_grad():
        calls = _attention_inputs(model.decoder.cross_attention, lambda: model(past, intent, embeddings, tokens))
        by_hand = _attention_by_hand(model.decoder.cross_attention, calls[0]["query"], calls[0]["keys"])  # [B, K, L]
        attention = model.context_attention(past, intent, embeddings, tokens, modes=chosen)
    torch.testing.assert_close(attention.context, by_hand[torch.arange(3), chosen])
    assert not torch.allclose(by_hand[:, 0], by_hand[:, 3])  # the modes look at different places


@pytest.mark.parametrize("variant", ["mtrvp", "fusion"])
def test_the_default_forward_asks_for_no_weights_and_the_attention_only_in_eval_mode(variant):
    model = grid_model(variant).eval()
    past, intent, embeddings = inputs()
    tokens = grid_tokens()
    for module in (model.decoder.cross_attention, getattr(model.context, "attention", model.decoder.cross_attention)):
        calls = _attention_inputs(module, lambda: model(past, intent, embeddings, tokens))
        assert [call["need_weights"] for call in calls] == [False]
    model.train()
    with pytest.raises(RuntimeError, match="eval mode"):
        model.context_attention(past, intent, embeddings, tokens)

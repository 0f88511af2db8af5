"""The trajectory decoder: its float32 heads, the one-mode ablation and the mode-query decoder (`decoder="modes"`)."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from model.network.loss import winner_takes_all_loss
from model.network.mtrvp import MTRVP, VARIANTS, ModelConfig
from tests.support.networks import (
    DIMS,
    TINY,
    grid_tokens,
    inputs,
    mode_model,
    normalization,
)


def test_heads_and_the_way_back_to_metres_are_float32_under_autocast():
    future_mean = torch.full((20, 2), 50.0)  # waypoints near 50 m, where bf16 steps by 0.25 m
    model = MTRVP(ModelConfig(modes=2, embedding_dims=DIMS, **TINY), normalization(future_mean)).eval()
    heads_input = []
    model.decoder.head_norm.register_forward_hook(lambda module, args, output: heads_input.append(output))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        trajectories, logits = model(*inputs())
    assert trajectories.dtype == logits.dtype == torch.float32
    x = heads_input[0].float()  # [B, e]: what the heads were given
    expected = model.normalization.future(model.decoder.trajectory_head(x).view(3, 2, 20, 2))
    torch.testing.assert_close(trajectories, expected)  # a bf16 head is ~0.1 m off here
    torch.testing.assert_close(logits, model.decoder.logit_head(x))


def test_one_mode_has_no_logit_head_and_certain_probabilities():
    model = MTRVP(ModelConfig(modes=1, embedding_dims=DIMS, **TINY), normalization())
    assert model.decoder.logit_head is None and not any("logit" in name for name, _ in model.named_parameters())
    trajectories, logits = model(*inputs())
    loss, _ = winner_takes_all_loss(trajectories, logits, torch.zeros(3, 20, 2))
    loss.backward()
    assert all(p.grad is not None for p in model.parameters())  # what DDP requires of every parameter
    assert torch.equal(logits.softmax(-1), torch.ones(3, 1))


def test_the_intent_decoder_is_the_default_and_the_mode_queries_add_only_their_own_parameter():
    # The same seed, the same weights: the option leaves the default (the paper's decoder) as it was, and the
    # mode decoder shares every parameter but its queries and the heads, which give one mode per query.
    torch.manual_seed(0)
    default = MTRVP(ModelConfig(embedding_dims=DIMS, **TINY), normalization()).eval()
    torch.manual_seed(0)
    intent = MTRVP(ModelConfig(decoder="intent", embedding_dims=DIMS, **TINY), normalization()).eval()
    torch.manual_seed(0)
    modes = MTRVP(ModelConfig(decoder="modes", embedding_dims=DIMS, **TINY), normalization()).eval()
    assert ModelConfig().decoder == "intent"
    assert list(default.state_dict()) == list(intent.state_dict())
    assert sorted(modes.state_dict()) == sorted([*default.state_dict(), "decoder.mode_queries"])
    heads = {f"decoder.{head}.{name}" for head in ("trajectory_head", "logit_head") for name in ("weight", "bias")}
    for name, value in default.state_dict().items():
        if name not in heads:
            assert torch.equal(modes.state_dict()[name], value), name
    assert modes.decoder.trajectory_head.out_features == 40 and modes.decoder.logit_head.out_features == 1
    assert default.decoder.trajectory_head.out_features == 20 * 40 and default.decoder.logit_head.out_features == 20
    for output, same in zip(default(*inputs()), intent(*inputs())):
        assert torch.equal(output, same)


def test_a_checkpoint_from_before_the_option_loads_as_the_intent_decoder():
    model = MTRVP(ModelConfig(embedding_dims=DIMS, **TINY), normalization())
    saved = dataclasses.asdict(model.config)
    del saved["decoder"]  # what load_run finds in a run trained before --decoder existed
    loaded = MTRVP(ModelConfig(**saved), normalization())
    loaded.load_state_dict(model.state_dict())  # strict: the same parameters
    assert loaded.config.decoder == "intent"


@pytest.mark.parametrize("image_tokens", ["embedding", "grid"])
@pytest.mark.parametrize("variant", VARIANTS)
def test_each_mode_is_its_own_query_attending_to_the_scene(variant, image_tokens):
    model = mode_model(variant, image_tokens=image_tokens)
    past, intent, embeddings = inputs()
    tokens = grid_tokens() if image_tokens == "grid" else None
    queries = model.decoder.mode_queries  # [K, e]
    assert queries.shape == (4, 16)
    assert torch.cdist(queries, queries)[~torch.eye(4, dtype=torch.bool)].min() > 0.1  # they differ per mode
    trajectories, logits = model(past, intent, embeddings, tokens)
    assert trajectories.shape == (3, 4, 20, 2) and logits.shape == (3, 4)
    assert (trajectories[:, :, None] - trajectories[:, None]).abs().amax((-1, -2))[:, ~torch.eye(4, dtype=torch.bool)].min() > 0
    # Mode k's trajectory and logit depend on mode query k alone: the queries attend to the context,
    # not to each other, and the heads read one query's output at a time.
    for k in range(4):
        for output in (trajectories[:, k].sum(), logits[:, k].sum()):
            (grad,) = torch.autograd.grad(output, queries, retain_graph=True)
            assert grad[k].abs().sum() > 0, k
            others = torch.cat([grad[:k], grad[k + 1:]])
            assert torch.equal(others, torch.zeros_like(others)), k
    # ... and each still reads the past, the intent and the image.
    if image_tokens == "grid":
        other_image = (embeddings, {k: -v for k, v in tokens.items()})
    else:
        other_image = ({k: -v for k, v in embeddings.items()}, tokens)
    for changed in ((-past, intent, embeddings, tokens), (past, (intent + 1) % 4, embeddings, tokens),
                    (past, intent, *other_image)):
        moved = model(*changed)[0]
        assert ((moved - trajectories).abs().amax((-1, -2)) > 0).all()  # [B, K]: every frame, every mode


def test_mode_queries_train_under_winner_takes_all():
    # The loss is the one the intent decoder has; only the winner's query is regressed, every
    # query gets the classification's gradient, and every parameter gets a gradient (as DDP needs).
    model = mode_model()
    trajectories, logits = model(*inputs())
    future = trajectories[:, 2].detach() + 0.01  # mode 2 wins in every frame
    loss, parts = winner_takes_all_loss(trajectories, logits, future)
    assert parts["regression"].item() == pytest.approx(0.01 * math.sqrt(2), rel=1e-4)
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())
    regression_only = mode_model()
    regression_only.load_state_dict(model.state_dict())
    trajectories, _ = regression_only(*inputs())
    torch.linalg.vector_norm(trajectories[:, 2] - future, dim=-1).mean().backward()
    grad = regression_only.decoder.mode_queries.grad
    assert grad[2].abs().sum() > 0 and torch.equal(grad[[0, 1, 3]], torch.zeros(3, 16))


@pytest.mark.parametrize("variant", VARIANTS)
def test_one_mode_query(variant):
    model = mode_model(variant, modes=1)
    assert model.decoder.logit_head is None and model.decoder.mode_queries.shape == (1, 16)
    trajectories, logits = model(*inputs())
    assert trajectories.shape == (3, 1, 20, 2) and torch.equal(logits, torch.zeros(3, 1))
    winner_takes_all_loss(trajectories, logits, torch.zeros(3, 20, 2))[0].backward()
    assert all(p.grad is not None for p in model.parameters())

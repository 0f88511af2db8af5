"""The scene context: Vision Fusion's attention over the image tokens."""

from __future__ import annotations

import torch

from model.network.loss import winner_takes_all_loss
from model.network.mtrvp import MTRVP, ModelConfig
from tests.support.networks import (
    DIMS,
    TINY,
    grid_model,
    grid_tokens,
    inputs,
    normalization,
)


def test_fusion_over_grid_tokens_is_an_attention_that_chooses_and_learns_where():
    model = grid_model("fusion")
    past, intent, embeddings = inputs()
    tokens = grid_tokens()
    states = model.state(model.state.embed(model.normalization.past(past)))  # [B, P, d] encoded
    image = model.image(model.normalization.image("vit", tokens["vit"]))  # [B, T, d]
    _, weights = model.context.attend(states, image, need_weights=True)
    assert weights.shape == (3, 16, 12)
    torch.testing.assert_close(weights.sum(-1), torch.ones(3, 16))
    assert (weights.std(dim=-1) > 1e-3).all()  # not uniform over the 12 keys for any state token
    trajectories, logits = model(past, intent, embeddings, tokens)
    winner_takes_all_loss(trajectories, logits, torch.randn(3, 20, 2) * 5)[0].backward()
    d = model.config.d_model
    grad = model.context.attention.in_proj_weight.grad  # rows: query, key, value projections
    query, key, value = grad[:d].norm(), grad[d:2 * d].norm(), grad[2 * d:].norm()
    assert query > 1e-3 * value and key > 1e-3 * value, (query, key, value)


def test_fusion_over_one_embedding_is_the_constant_the_paper_has():
    # with a single key the softmax is 1: the query and key weights get no gradient to speak of
    model = MTRVP(ModelConfig(variant="fusion", embedding_dims=DIMS, **TINY), normalization())
    trajectories, logits = model(*inputs())
    winner_takes_all_loss(trajectories, logits, torch.randn(3, 20, 2) * 5)[0].backward()
    d = model.config.d_model
    grad = model.context.attention.in_proj_weight.grad
    assert grad[:2 * d].norm() < 1e-4 * grad[2 * d:].norm()

"""The decoder's query: how the intent is encoded."""

from __future__ import annotations

import pytest
import torch

from model.network.mtrvp import MTRVP, ModelConfig
from tests.support.networks import (
    DIMS,
    TINY,
    inputs,
    normalization,
)


@pytest.mark.parametrize("encoding, ordinal", [("linear", True), ("embedding", False)])
def test_the_papers_linear_intent_is_an_ordinal_code_and_the_embedding_is_not(encoding, ordinal):
    model = MTRVP(ModelConfig(intent=encoding, embedding_dims=DIMS, **TINY), normalization()).eval()
    queries = []
    model.query.intent.register_forward_hook(lambda module, args, output: queries.append(output))
    past, _, embeddings = inputs()
    model(past, torch.tensor([1, 2, 3]), embeddings)
    straight, left, right = queries[0]  # GO_STRAIGHT = 1, GO_LEFT = 2, GO_RIGHT = 3
    # A linear layer on the integer puts GO_LEFT halfway between GO_STRAIGHT and GO_RIGHT.
    assert torch.allclose(left - straight, right - left, atol=1e-6) == ordinal
    assert not torch.allclose(left, straight)

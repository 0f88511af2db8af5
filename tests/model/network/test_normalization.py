"""The training part's statistics, applied inside the network: its inputs normalised, its output in metres."""

from __future__ import annotations

import pytest
import torch

from model.network.mtrvp import MTRVP, VARIANTS, ModelConfig
from tests.support.networks import (
    DIMS,
    TINY,
    inputs,
    normalization,
)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("shifted", ["past", "embeddings"])
def test_inputs_are_normalised_inside_the_model(variant, shifted):
    # Inputs shifted by 5 and scaled by 2, with statistics that say so, must give the same output:
    # only true if the model applies (x - mean) / std to that input.
    past, intent, embeddings = inputs()
    embeddings = {k: (v.float() * 4).round().half() / 4 for k, v in embeddings.items()}  # exact in float16
    plain = MTRVP(ModelConfig(variant=variant, embedding_dims=DIMS, **TINY), normalization()).eval()
    moved_statistics = normalization()
    if shifted == "past":
        moved_statistics.past_mean, moved_statistics.past_std = torch.full((6,), 5.0), torch.full((6,), 2.0)
        past_seen, embeddings_seen = 2 * past + 5, embeddings
    else:
        moved_statistics.embedding_mean = {k: torch.full((d,), 5.0) for k, d in DIMS.items()}
        moved_statistics.embedding_std = {k: torch.full((d,), 2.0) for k, d in DIMS.items()}
        past_seen, embeddings_seen = past, {k: 2 * v + 5 for k, v in embeddings.items()}
    moved = MTRVP(ModelConfig(variant=variant, embedding_dims=DIMS, **TINY), moved_statistics).eval()
    moved.load_state_dict(plain.state_dict())  # the same weights; the statistics are not in the state dict
    expected, expected_logits = plain(past, intent, embeddings)
    actual, actual_logits = moved(past_seen, intent, embeddings_seen)
    torch.testing.assert_close(actual, expected, rtol=0, atol=1e-5)
    torch.testing.assert_close(actual_logits, expected_logits, rtol=0, atol=1e-5)


def test_outputs_are_denormalised_to_metres():
    future_mean = torch.arange(40, dtype=torch.float32).reshape(20, 2)
    model = MTRVP(ModelConfig(modes=2, embedding_dims=DIMS, **TINY), normalization(future_mean))
    torch.nn.init.zeros_(model.decoder.trajectory_head.weight)
    torch.nn.init.zeros_(model.decoder.trajectory_head.bias)
    model.decoder.trajectory_head.bias.data[:40] = 1.0  # mode 0 predicts one std above the mean
    trajectories, _ = model(*inputs())
    torch.testing.assert_close(trajectories[:, 0], (future_mean + 2.0).expand(3, 20, 2))
    torch.testing.assert_close(trajectories[:, 1], future_mean.expand(3, 20, 2))

"""Checkpoints from before the package (model/mtrvp.py's flat names) load, for scoring and resuming."""

from __future__ import annotations

import pytest
import torch

from model.network.legacy import LEGACY_NAMES, legacy_key
from model.network.mtrvp import MTRVP
from tests.support.networks import grid_model

# model/mtrvp.py's attributes in the order its parameters were listed (its four own vectors first,
# then the layers as created), the order a checkpoint's optimiser state is indexed by
OLD_ORDER = {
    "fusion": ["state_position", "mode_queries", "history_time", "history_missing", "state_in", "state_encoder",
               "image_in", "fusion_norm", "fusion_key_norm", "fusion", "intent", "query_in", "context_in",
               "query_norm", "context_norm", "cross_attention", "mlp_norm", "mlp", "head_norm", "trajectory_head",
               "logit_head"],
    "clip_dino": ["state_position", "mode_queries", "history_time", "history_missing", "state_in", "state_encoder",
                  "image_in", "intent", "pool_query", "pool_tokens", "pool", "query_mlp", "query_in", "context_in",
                  "query_norm", "context_norm", "cross_attention", "mlp_norm", "mlp", "head_norm", "trajectory_head",
                  "logit_head"],
}


def full_model(variant: str) -> MTRVP:
    """Every part the variant has: grid tokens, mode queries, past frames."""
    return grid_model(variant, decoder="modes", modes=4, image_history=(1.0, 2.0))


@pytest.mark.parametrize("variant", sorted(OLD_ORDER))
def test_the_parameters_keep_the_old_files_names_and_order(variant):
    model = full_model(variant)
    old_names = [legacy_key(name) for name, _ in model.named_parameters()]
    assert list(dict.fromkeys(name.split(".")[0] for name in old_names)) == OLD_ORDER[variant]
    assert [p for _, p in model.named_parameters()] == list(model.parameters())
    assert sorted(old_names) == sorted(legacy_key(name) for name in model.state_dict())  # no buffers in either
    assert set(LEGACY_NAMES) == set(OLD_ORDER["fusion"]) | set(OLD_ORDER["clip_dino"])  # the table names them all


@pytest.mark.parametrize("variant", sorted(OLD_ORDER))
def test_an_old_keyed_state_dict_loads_to_the_same_weights(variant):
    torch.manual_seed(0)
    trained = full_model(variant)
    old = {legacy_key(name): tensor for name, tensor in trained.state_dict().items()}
    assert "state_in.weight" in old and "decoder.query_in.weight" not in old
    torch.manual_seed(1)
    loaded = full_model(variant)
    loaded.load_state_dict(old)  # strict: every key renamed, none left over
    for name, tensor in trained.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], tensor), name
    loaded.load_state_dict(trained.state_dict())  # and the new keys load as they are

"""The mode scorer: beside the planner, which it leaves as it was, and reading it detached."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from model.network.loss import mode_scorer_loss
from model.network.mtrvp import MTRVP, ModelConfig
from tests.support.networks import (
    DIMS,
    SCORER,
    TINY,
    grid_tokens,
    inputs,
    normalization,
    past_frames,
    side_model,
    side_tokens,
)


def _pair(**options) -> tuple[MTRVP, MTRVP]:
    """The same network without and with the mode scorer, each built from seed 0."""
    models = []
    for mode_scorer in (False, True):
        torch.manual_seed(0)
        config = ModelConfig(embedding_dims=DIMS, modes=4, mode_scorer=mode_scorer, **TINY, **options)
        models.append(MTRVP(config, normalization()))
    return models[0], models[1]


def _inputs(model: MTRVP) -> tuple:
    """Three frames' inputs, with two past frames each where the model reads them."""
    if not model.config.image_history:
        return inputs()
    return *inputs(), None, past_frames("embedding"), torch.ones(3, 2, dtype=torch.bool)


@pytest.mark.parametrize("options", [{}, dict(decoder="modes"), dict(variant="fusion", image_history=(1.0, 2.0))])
def test_the_planner_starts_and_predicts_as_without_the_scorer_which_comes_last(options):
    planner, scored = _pair(**options)
    names = [name for name, _ in scored.named_parameters()]
    assert [name for name in names if not name.startswith(SCORER)] == [name for name, _ in planner.named_parameters()]
    assert names[len(list(planner.parameters())):] == [name for name in names if name.startswith(SCORER)]
    for name, tensor in planner.state_dict().items():
        assert torch.equal(scored.state_dict()[name], tensor), name
    planner.eval()
    scored.eval()
    trajectories, logits = planner(*_inputs(planner))
    again, again_logits, scores = scored(*_inputs(scored), mode_scores=True)
    assert torch.equal(again, trajectories) and torch.equal(again_logits, logits)
    assert scores.shape == (3, 4) and torch.isfinite(scores).all()
    assert scores.std(dim=1).min() > 0  # each mode a score of its own, with one intent query too
    assert all(torch.equal(a, b) for a, b in zip(scored(*_inputs(scored)), (trajectories, logits), strict=True))


@pytest.mark.parametrize("image_tokens", ["grid", "cells"])
def test_with_the_side_cameras_too_the_scorer_comes_last_and_changes_no_prediction(image_tokens):
    torch.manual_seed(0)
    planner = side_model("mtrvp", image_tokens).eval()
    torch.manual_seed(0)
    scored = side_model("mtrvp", image_tokens, mode_scorer=True).eval()
    for name, tensor in planner.state_dict().items():
        assert torch.equal(scored.state_dict()[name], tensor), name
    frame = (*inputs(), grid_tokens(), None, None, side_tokens())
    trajectories, logits = planner(*frame)
    again, again_logits, scores = scored(*frame, mode_scores=True)
    assert torch.equal(again, trajectories) and torch.equal(again_logits, logits) and scores.shape == logits.shape


def test_the_scorers_loss_reaches_its_own_weights_only():
    _, model = _pair()
    past, intent, embeddings = inputs()
    trajectories, logits, scores = model(past, intent, embeddings, mode_scores=True)
    mode_scorer_loss(scores, trajectories, torch.randn(3, 20, 2), past).backward()
    for name, parameter in model.named_parameters():
        if name.startswith(SCORER):
            assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name
        else:
            assert parameter.grad is None, name


def test_each_part_is_clipped_on_its_own_and_a_network_without_a_scorer_is_one_part():
    planner, scored = _pair()
    assert [len(group) for group in planner.clipping_groups()] == [len(list(planner.parameters()))]
    assert all(a is b for a, b in zip(planner.clipping_groups()[0], planner.parameters()))
    own, scorer = scored.clipping_groups()
    assert [name for name, p in scored.named_parameters() if any(p is q for q in own)] == \
           [name for name, _ in planner.named_parameters()]
    assert all(a is b for a, b in zip(scorer, scored.mode_scorer.parameters()))


def test_a_network_without_a_scorer_has_no_scores_and_older_configs_have_no_scorer():
    planner, _ = _pair()
    with pytest.raises(ValueError, match="no mode scorer"):
        planner(*inputs(), mode_scores=True)
    saved = {k: v for k, v in dataclasses.asdict(planner.config).items() if k != "mode_scorer"}  # before the option
    rebuilt = MTRVP(ModelConfig(**saved), normalization())
    rebuilt.load_state_dict(planner.state_dict())  # strict: nothing missing, nothing left over
    assert rebuilt.mode_scorer is None

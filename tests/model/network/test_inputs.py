"""The image inputs (grid tokens, cells), the side cameras' tokens (`side_tokens`) and the past frames'
images (`image_history`)."""

from __future__ import annotations

import pytest
import torch

from model.network.mtrvp import MTRVP, VARIANTS, ModelConfig
from tests.support.networks import (
    DIMS,
    TINY,
    grid_model,
    grid_tokens,
    history_model,
    inputs,
    normalization,
    past_frames,
    side_model,
    side_tokens,
)


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_variant_reads_each_grid_token_and_not_the_embedding(variant):
    model = grid_model(variant).eval()
    past, intent, embeddings = inputs()
    tokens = grid_tokens()
    assert model.config.token_encoders == model.config.encoders
    reference, _ = model(past, intent, embeddings, tokens)
    assert reference.shape == (3, 20, 20, 2)
    torch.testing.assert_close(model(past, intent, {k: -v for k, v in embeddings.items()}, tokens)[0], reference)
    readers = ("vit", "clip", "dino") if variant == "clip_dino" else ("vit",)
    for name in readers:
        for token in (0, 11):  # the first and the last cell both count
            changed = {**tokens, name: tokens[name].clone()}
            changed[name][:, token] = -changed[name][:, token]
            assert not torch.allclose(model(past, intent, embeddings, changed)[0], reference), (name, token)


def test_the_same_tokens_in_other_cells_give_another_output():
    # the camera, row and column embeddings tell the cells apart
    model = grid_model("mtrvp").eval()
    past, intent, embeddings = inputs()
    tokens = grid_tokens()
    swapped = {**tokens, "vit": tokens["vit"].flip(1)}
    assert not torch.allclose(model(past, intent, embeddings, swapped)[0], model(past, intent, embeddings, tokens)[0])


@pytest.mark.parametrize("variant", ["mtrvp", "clip_dino"])
def test_cells_make_one_image_token_in_which_every_cell_has_its_own_weights(variant):
    model = grid_model(variant, image_tokens="cells").eval()
    past, intent, embeddings = inputs()
    tokens = grid_tokens()
    reference, _ = model(past, intent, embeddings, tokens)
    assert model.image(model.normalization.image("vit", tokens["vit"])).shape == (3, 1, model.config.d_model)
    torch.testing.assert_close(model(past, intent, {k: -v for k, v in embeddings.items()}, tokens)[0], reference)
    for token in (0, 11):
        changed = {**tokens, "vit": tokens["vit"].clone()}
        changed["vit"][:, token] = -changed["vit"][:, token]
        assert not torch.allclose(model(past, intent, embeddings, changed)[0], reference), token
    # the same values in other cells are another image: each cell has its own weights
    swapped = {**tokens, "vit": tokens["vit"].flip(1)}
    assert not torch.allclose(model(past, intent, embeddings, swapped)[0], reference)
    looks = model.context_attention(past, intent, embeddings, tokens)
    assert looks.context.shape == (3, 17) and looks.image_tokens == 1


@pytest.mark.parametrize("variant, image_tokens", [(variant, image_tokens) for variant in VARIANTS
                                                  for image_tokens in ("embedding", "grid", "cells")
                                                  if (variant, image_tokens) != ("fusion", "cells")])
def test_a_missing_past_frame_changes_nothing_and_a_present_one_does(variant, image_tokens):
    model = history_model(variant, image_tokens).eval()
    past, intent, embeddings = inputs()
    tokens = grid_tokens() if image_tokens != "embedding" else None
    history = past_frames(image_tokens)
    present = torch.tensor([[True, False], [False, False], [True, True]])
    reference = model(past, intent, embeddings, tokens, history, present)
    perturbed = history.clone()
    perturbed[~present] = torch.randn_like(perturbed[~present]) * 100  # the row a missing frame would point at
    for output, same in zip(model(past, intent, embeddings, tokens, perturbed, present), reference):
        assert torch.equal(output, same)
    for frame, offset in ((0, 0), (2, 0), (2, 1)):  # each present past frame is read
        changed = history.clone()
        changed[frame, offset] = -changed[frame, offset]
        moved = model(past, intent, embeddings, tokens, changed, present)[0]
        assert not torch.allclose(moved[frame], reference[0][frame]), (frame, offset)
        others = [b for b in range(3) if b != frame]
        torch.testing.assert_close(moved[others], reference[0][others])  # and only by its own frame


def test_the_offsets_are_told_apart_by_their_time_embeddings():
    model = history_model().eval()
    past, intent, embeddings = inputs()
    history = past_frames("embedding")
    present = torch.ones(3, 2, dtype=torch.bool)
    swapped = model(past, intent, embeddings, None, history.flip(1), present)[0]
    assert not torch.allclose(swapped, model(past, intent, embeddings, None, history, present)[0])


@pytest.mark.parametrize("image_tokens", ["embedding", "grid"])
def test_without_history_the_model_is_as_before_and_history_adds_only_its_own_parameters(image_tokens):
    build = (lambda **o: grid_model("mtrvp", **o)) if image_tokens == "grid" else (
        lambda **o: MTRVP(ModelConfig(embedding_dims=DIMS, **TINY, **o), normalization()))
    torch.manual_seed(0)
    default = build().eval()
    torch.manual_seed(0)
    empty = build(image_history=()).eval()
    torch.manual_seed(0)
    history = build(image_history=(1.0, 2.0)).eval()
    assert ModelConfig().image_history == () and default.config.history_encoder is None
    assert list(default.state_dict()) == list(empty.state_dict())
    assert sorted(history.state_dict()) == sorted([*default.state_dict(), "past_frames.time", "past_frames.missing"])
    for name, value in default.state_dict().items():
        assert torch.equal(history.state_dict()[name], value), name  # created last: the rest initialises alike
    past, intent, embeddings = inputs()
    tokens = grid_tokens() if image_tokens == "grid" else None
    for output, same in zip(default(past, intent, embeddings, tokens), empty(past, intent, embeddings, tokens)):
        assert torch.equal(output, same)
    attention = history.context_attention(past, intent, embeddings, tokens, None, past_frames(image_tokens),
                                          torch.ones(3, 2, dtype=torch.bool))
    current = 12 if image_tokens == "grid" else 1
    assert attention.image_tokens == 3 * current and attention.frames == 3
    assert attention.image.shape == (3, current)  # the report draws the current frame's


@pytest.mark.parametrize("variant, image_tokens", [("mtrvp", "grid"), ("fusion", "grid"), ("clip_dino", "grid"),
                                                   ("mtrvp", "cells"), ("clip_dino", "cells")])
def test_the_side_cameras_tokens_are_read_with_the_option_and_ignored_without_it(variant, image_tokens):
    model = side_model(variant, image_tokens).eval()
    past, intent, embeddings = inputs()
    tokens, sides = grid_tokens(), side_tokens()
    assert model.config.side_token_encoders == ("vit",)
    reference, _ = model(past, intent, embeddings, tokens, side_tokens=sides)
    for token in (0, 7):  # the first and the last side cell both count
        changed = {**sides, "vit": sides["vit"].clone()}
        changed["vit"][:, token] = -changed["vit"][:, token]
        assert not torch.allclose(model(past, intent, embeddings, tokens, side_tokens=changed)[0], reference), token
    # the same values in the other cells are another view: their own camera, row and column (or cell) weights
    swapped = {**sides, "vit": sides["vit"].flip(1)}
    assert not torch.allclose(model(past, intent, embeddings, tokens, side_tokens=swapped)[0], reference)
    # only the image encoder's side tokens are read
    others = {**sides, "clip": -sides["clip"], "dino": -sides["dino"]}
    torch.testing.assert_close(model(past, intent, embeddings, tokens, side_tokens=others)[0], reference)
    # without the option, whatever side tokens are given change nothing
    plain = grid_model(variant, image_tokens).eval()
    front_only, _ = plain(past, intent, embeddings, tokens)
    assert torch.equal(plain(past, intent, embeddings, tokens, side_tokens=swapped)[0], front_only)


@pytest.mark.parametrize("image_tokens", ["grid", "cells"])
def test_side_tokens_add_only_their_own_parameters_and_the_rest_initialises_as_without_them(image_tokens):
    torch.manual_seed(0)
    default = grid_model("mtrvp", image_tokens).eval()
    torch.manual_seed(0)
    with_sides = side_model("mtrvp", image_tokens, image_history=(1.0, 2.0)).eval()
    torch.manual_seed(0)
    with_history = grid_model("mtrvp", image_tokens, image_history=(1.0, 2.0)).eval()
    assert ModelConfig().side_tokens is False and default.config.side_token_encoders == ()
    own = {"grid": ["side.tokens.camera_position.weight", "side.tokens.column_position.weight",
                    "side.tokens.project.bias", "side.tokens.project.weight", "side.tokens.row_position.weight"],
           "cells": ["side.project.weight"]}[image_tokens]  # the cells': no bias, CellsInput has one
    assert sorted(set(with_sides.state_dict()) - set(with_history.state_dict())) == own
    for name, value in with_history.state_dict().items():
        assert torch.equal(with_sides.state_dict()[name], value), name  # created last: the rest initialises alike
    # grid: 8 more image tokens after the frame's own 12, before its past frames'; cells: the one token
    past, intent, embeddings = inputs()
    attention = with_sides.context_attention(past, intent, embeddings, grid_tokens(), None, past_frames(image_tokens),
                                             torch.ones(3, 2, dtype=torch.bool), side_tokens())
    current = 12 if image_tokens == "grid" else 1
    assert attention.side_tokens == (8 if image_tokens == "grid" else 0)
    assert attention.image_tokens == 3 * current + attention.side_tokens
    assert attention.image.shape == (3, current)  # the report draws the current frame's front tokens

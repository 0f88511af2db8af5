from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from model.mtrvp import MTRVP, SIZES, VARIANTS, ModelConfig, Normalization, winner_takes_all_loss

DIMS = {"vit": 12, "clip": 8, "dino": 10}
TINY = dict(d_model=16, n_heads=2, n_layers=1, d_feedforward=32, d_intent=8, d_decoder=16,
            decoder_heads=2, dropout=0.0)


def normalization(future_mean: torch.Tensor | None = None) -> Normalization:
    return Normalization(
        past_mean=torch.zeros(6), past_std=torch.ones(6),
        future_mean=torch.zeros(20, 2) if future_mean is None else future_mean,
        future_std=torch.full((20, 2), 2.0),
        embedding_mean={k: torch.zeros(d) for k, d in DIMS.items()},
        embedding_std={k: torch.ones(d) for k, d in DIMS.items()})


def inputs(batch: int = 3):
    torch.manual_seed(0)
    return (torch.randn(batch, 16, 6), torch.tensor([1, 2, 3, 0][:batch]),
            {k: torch.randn(batch, d).half() for k, d in DIMS.items()})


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


def test_outputs_are_denormalised_to_metres():
    future_mean = torch.arange(40, dtype=torch.float32).reshape(20, 2)
    model = MTRVP(ModelConfig(modes=2, embedding_dims=DIMS, **TINY), normalization(future_mean))
    torch.nn.init.zeros_(model.trajectory_head.weight)
    torch.nn.init.zeros_(model.trajectory_head.bias)
    model.trajectory_head.bias.data[:40] = 1.0  # mode 0 predicts one std above the mean
    trajectories, _ = model(*inputs())
    torch.testing.assert_close(trajectories[:, 0], (future_mean + 2.0).expand(3, 20, 2))
    torch.testing.assert_close(trajectories[:, 1], future_mean.expand(3, 20, 2))


def test_heads_and_the_way_back_to_metres_are_float32_under_autocast():
    future_mean = torch.full((20, 2), 50.0)  # waypoints near 50 m, where bf16 steps by 0.25 m
    model = MTRVP(ModelConfig(modes=2, embedding_dims=DIMS, **TINY), normalization(future_mean)).eval()
    heads_input = []
    model.head_norm.register_forward_hook(lambda module, args, output: heads_input.append(output))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        trajectories, logits = model(*inputs())
    assert trajectories.dtype == logits.dtype == torch.float32
    x = heads_input[0].float()  # [B, e]: what the heads were given
    expected = model.normalization.future(model.trajectory_head(x).view(3, 2, 20, 2))
    torch.testing.assert_close(trajectories, expected)  # a bf16 head is ~0.1 m off here
    torch.testing.assert_close(logits, model.logit_head(x))


def test_one_mode_has_no_logit_head_and_certain_probabilities():
    model = MTRVP(ModelConfig(modes=1, embedding_dims=DIMS, **TINY), normalization())
    assert model.logit_head is None and not any("logit" in name for name, _ in model.named_parameters())
    trajectories, logits = model(*inputs())
    loss, _ = winner_takes_all_loss(trajectories, logits, torch.zeros(3, 20, 2))
    loss.backward()
    assert all(p.grad is not None for p in model.parameters())  # what DDP requires of every parameter
    assert torch.equal(logits.softmax(-1), torch.ones(3, 1))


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


def test_clip_dino_needs_the_query_embeddings():
    with pytest.raises(ValueError, match=r"lacks \['clip', 'dino'\]"):
        MTRVP(ModelConfig(variant="clip_dino", embedding_dims={"vit": 12}, **TINY), normalization())


def test_winner_takes_all_picks_the_closest_mode_by_ade():
    steps = torch.arange(1, 21, dtype=torch.float32)
    future = torch.stack([steps, torch.zeros(20)], dim=-1)[None].repeat(2, 1, 1)  # [2, 20, 2]
    offsets = torch.tensor([[0.0, 3.0], [0.6, 0.8], [2.0, 0.0]])  # per mode: ADE 3, 1, 2
    trajectories = future[:, None] + offsets[None, :, None, :]  # [2, 3, 20, 2]
    trajectories[1, 2] = future[1]  # frame 1: mode 2 is exact (ADE 0) and wins
    logits = torch.tensor([[0.0, math.log(2.0), 0.0], [0.0, 0.0, 0.0]])
    loss, parts = winner_takes_all_loss(trajectories, logits, future)
    # Frame 0: winner mode 1, ADE 1, p = 2/4; frame 1: winner mode 2, ADE 0, p = 1/3.
    assert parts["regression"].item() == pytest.approx((1.0 + 0.0) / 2)
    assert parts["classification"].item() == pytest.approx((math.log(2.0) + math.log(3.0)) / 2)
    assert loss.item() == pytest.approx(0.5 + (math.log(2.0) + math.log(3.0)) / 2)


def test_single_mode_loss_is_regression_only():
    future = torch.zeros(2, 20, 2)
    trajectories = torch.zeros(2, 1, 20, 2)
    trajectories[:, 0, :, 1] = 1.5  # 1.5 m off at every waypoint
    loss, parts = winner_takes_all_loss(trajectories, torch.randn(2, 1), future)
    assert loss.item() == pytest.approx(1.5) and parts["classification"].item() == 0.0


def test_only_the_winner_is_regressed():
    future = torch.zeros(1, 20, 2)
    trajectories = torch.stack([torch.full((20, 2), 1.0), torch.full((20, 2), 5.0)])[None].requires_grad_()
    loss, _ = winner_takes_all_loss(trajectories, torch.zeros(1, 2), future)
    loss.backward()
    assert trajectories.grad[0, 0].abs().sum() > 0
    assert trajectories.grad[0, 1].abs().sum() == 0


@pytest.mark.parametrize("encoding, ordinal", [("linear", True), ("embedding", False)])
def test_the_papers_linear_intent_is_an_ordinal_code_and_the_embedding_is_not(encoding, ordinal):
    model = MTRVP(ModelConfig(intent=encoding, embedding_dims=DIMS, **TINY), normalization()).eval()
    queries = []
    model.intent.register_forward_hook(lambda module, args, output: queries.append(output))
    past, _, embeddings = inputs()
    model(past, torch.tensor([1, 2, 3]), embeddings)
    straight, left, right = queries[0]  # GO_STRAIGHT = 1, GO_LEFT = 2, GO_RIGHT = 3
    # A linear layer on the integer puts GO_LEFT halfway between GO_STRAIGHT and GO_RIGHT.
    assert torch.allclose(left - straight, right - left, atol=1e-6) == ordinal
    assert not torch.allclose(left, straight)


def test_an_unknown_intent_encoding_is_refused():
    with pytest.raises(ValueError, match="unknown intent encoding 'onehot'"):
        MTRVP(ModelConfig(intent="onehot", embedding_dims=DIMS, **TINY), normalization())


# Grid tokens: 6 columns x 2 rows, each camera two columns.
GRID_LAYOUTS = {name: {"grid": "6x2", "dimension": d + 2, "camera": [0, 0, 1, 1, 2, 2] * 2,
                       "row": [0] * 6 + [1] * 6, "column": list(range(6)) * 2} for name, d in DIMS.items()}


def grid_model(variant: str, image_tokens: str = "grid", **options) -> MTRVP:
    stats = normalization()
    stats.token_mean = {k: torch.zeros(12, layout["dimension"]) for k, layout in GRID_LAYOUTS.items()}
    stats.token_std = {k: torch.ones(12, layout["dimension"]) for k, layout in GRID_LAYOUTS.items()}
    config = ModelConfig(variant=variant, embedding_dims=DIMS, image_tokens=image_tokens, token_layouts=GRID_LAYOUTS,
                         **TINY, **options)
    return MTRVP(config, stats)


def grid_tokens(batch: int = 3) -> dict[str, torch.Tensor]:
    torch.manual_seed(1)
    return {k: torch.randn(batch, 12, layout["dimension"]).half() for k, layout in GRID_LAYOUTS.items()}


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
    assert model.image(embeddings, tokens).shape == (3, 1, model.config.d_model)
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


def test_fusion_refuses_cells_whose_one_token_it_could_not_choose_among():
    with pytest.raises(ValueError, match="use 'grid' with fusion"):
        grid_model("fusion", image_tokens="cells")


def test_fusion_over_grid_tokens_is_an_attention_that_chooses_and_learns_where():
    model = grid_model("fusion")
    past, intent, embeddings = inputs()
    tokens = grid_tokens()
    states = model.state_encoder(model.state_in(model.normalization.past(past)) + model.state_position)
    _, weights = model.fusion_attention(states, model.image(embeddings, tokens), need_weights=True)
    assert weights.shape == (3, 16, 12)
    torch.testing.assert_close(weights.sum(-1), torch.ones(3, 16))
    assert (weights.std(dim=-1) > 1e-3).all()  # not uniform over the 12 keys for any state token
    trajectories, logits = model(past, intent, embeddings, tokens)
    winner_takes_all_loss(trajectories, logits, torch.randn(3, 20, 2) * 5)[0].backward()
    d = model.config.d_model
    grad = model.fusion.in_proj_weight.grad  # rows: query, key, value projections
    query, key, value = grad[:d].norm(), grad[d:2 * d].norm(), grad[2 * d:].norm()
    assert query > 1e-3 * value and key > 1e-3 * value, (query, key, value)


def test_fusion_over_one_embedding_is_the_constant_the_paper_has():
    # with a single key the softmax is 1: the query and key weights get no gradient to speak of
    model = MTRVP(ModelConfig(variant="fusion", embedding_dims=DIMS, **TINY), normalization())
    trajectories, logits = model(*inputs())
    winner_takes_all_loss(trajectories, logits, torch.randn(3, 20, 2) * 5)[0].backward()
    d = model.config.d_model
    grad = model.fusion.in_proj_weight.grad
    assert grad[:2 * d].norm() < 1e-4 * grad[2 * d:].norm()


# The mode-query decoder (`decoder="modes"`).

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
    assert sorted(modes.state_dict()) == sorted([*default.state_dict(), "mode_queries"])
    heads = {"trajectory_head.weight", "trajectory_head.bias", "logit_head.weight", "logit_head.bias"}
    for name, value in default.state_dict().items():
        if name not in heads:
            assert torch.equal(modes.state_dict()[name], value), name
    assert modes.trajectory_head.out_features == 40 and modes.logit_head.out_features == 1
    assert default.trajectory_head.out_features == 20 * 40 and default.logit_head.out_features == 20
    for output, same in zip(default(*inputs()), intent(*inputs())):
        assert torch.equal(output, same)


def test_a_checkpoint_from_before_the_option_loads_as_the_intent_decoder():
    model = MTRVP(ModelConfig(embedding_dims=DIMS, **TINY), normalization())
    saved = dataclasses.asdict(model.config)
    del saved["decoder"]  # what load_run finds in a run trained before --decoder existed
    loaded = MTRVP(ModelConfig(**saved), normalization())
    loaded.load_state_dict(model.state_dict())  # strict: the same parameters
    assert loaded.config.decoder == "intent"


def test_an_unknown_decoder_is_refused():
    with pytest.raises(ValueError, match="unknown decoder 'detr'"):
        MTRVP(ModelConfig(decoder="detr", embedding_dims=DIMS, **TINY), normalization())


def mode_model(variant: str = "mtrvp", modes: int = 4, image_tokens: str = "embedding") -> MTRVP:
    if image_tokens == "grid":
        model = grid_model(variant, decoder="modes", modes=modes)
    else:
        model = MTRVP(ModelConfig(variant=variant, decoder="modes", modes=modes, embedding_dims=DIMS, **TINY),
                      normalization())
    return model.eval()


@pytest.mark.parametrize("image_tokens", ["embedding", "grid"])
@pytest.mark.parametrize("variant", VARIANTS)
def test_each_mode_is_its_own_query_attending_to_the_scene(variant, image_tokens):
    model = mode_model(variant, image_tokens=image_tokens)
    past, intent, embeddings = inputs()
    tokens = grid_tokens() if image_tokens == "grid" else None
    queries = model.mode_queries  # [K, e]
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
    grad = regression_only.mode_queries.grad
    assert grad[2].abs().sum() > 0 and torch.equal(grad[[0, 1, 3]], torch.zeros(3, 16))


@pytest.mark.parametrize("variant", VARIANTS)
def test_one_mode_query(variant):
    model = mode_model(variant, modes=1)
    assert model.logit_head is None and model.mode_queries.shape == (1, 16)
    trajectories, logits = model(*inputs())
    assert trajectories.shape == (3, 1, 20, 2) and torch.equal(logits, torch.zeros(3, 1))
    winner_takes_all_loss(trajectories, logits, torch.zeros(3, 20, 2))[0].backward()
    assert all(p.grad is not None for p in model.parameters())


# Where the decoder looks (`context_attention`).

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
        calls = _attention_inputs(model.cross_attention,
                                  lambda: found.append(model.context_attention(past, intent, embeddings, tokens)))
        (attention,) = found
        by_hand = _attention_by_hand(model.cross_attention, calls[0]["query"], calls[0]["keys"])  # [B, Q, L]
        top1 = attention.logits.argmax(1) if decoder == "modes" else torch.zeros(3, dtype=torch.long)
        torch.testing.assert_close(attention.context, by_hand[torch.arange(3), top1])
        context_length = 16 + (0 if variant == "fusion" else 12 if image_tokens == "grid" else 1)
        assert attention.context.shape == (3, context_length)
        torch.testing.assert_close(attention.context.sum(-1), torch.ones(3))
        image = attention.image
        assert image.shape == (3, 12 if image_tokens == "grid" else 1)
        if variant == "fusion":
            assert attention.image_share is None and attention.image_tokens == 0
            (fusion,) = _attention_inputs(model.fusion, lambda: model.context_attention(past, intent, embeddings, tokens))
            torch.testing.assert_close(attention.fusion, _attention_by_hand(model.fusion, fusion["query"], fusion["keys"]))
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
        calls = _attention_inputs(model.cross_attention, lambda: model(past, intent, embeddings, tokens))
        by_hand = _attention_by_hand(model.cross_attention, calls[0]["query"], calls[0]["keys"])  # [B, K, L]
        attention = model.context_attention(past, intent, embeddings, tokens, modes=chosen)
    torch.testing.assert_close(attention.context, by_hand[torch.arange(3), chosen])
    assert not torch.allclose(by_hand[:, 0], by_hand[:, 3])  # the modes look at different places


@pytest.mark.parametrize("variant", ["mtrvp", "fusion"])
def test_the_default_forward_asks_for_no_weights_and_the_attention_only_in_eval_mode(variant):
    model = grid_model(variant).eval()
    past, intent, embeddings = inputs()
    tokens = grid_tokens()
    for module in (model.cross_attention, getattr(model, "fusion", model.cross_attention)):
        calls = _attention_inputs(module, lambda: model(past, intent, embeddings, tokens))
        assert [call["need_weights"] for call in calls] == [False]
    model.train()
    with pytest.raises(RuntimeError, match="eval mode"):
        model.context_attention(past, intent, embeddings, tokens)


# Past-frame images (`image_history`).

def history_model(variant: str = "mtrvp", image_tokens: str = "embedding", **options) -> MTRVP:
    if image_tokens != "embedding":
        return grid_model(variant, image_tokens, image_history=(1.0, 2.0), **options)
    return MTRVP(ModelConfig(variant=variant, embedding_dims=DIMS, image_history=(1.0, 2.0), **TINY, **options),
                 normalization())


def past_frames(image_tokens: str, batch: int = 3) -> torch.Tensor:
    torch.manual_seed(2)
    shape = ((batch, 2, 12, GRID_LAYOUTS["vit"]["dimension"]) if image_tokens != "embedding"
             else (batch, 2, DIMS["vit"]))
    return torch.randn(shape).half()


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
    assert sorted(history.state_dict()) == sorted([*default.state_dict(), "history_time", "history_missing"])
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

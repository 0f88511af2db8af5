"""Tiny networks and their inputs, for the network's tests (tests/model/network/)."""

from __future__ import annotations

import torch

from model.network.mtrvp import MTRVP, ModelConfig
from model.network.normalization import Normalization

DIMS = {"vit": 12, "clip": 8, "dino": 10}  # encoder -> its embedding's D
TINY = dict(d_model=16, n_heads=2, n_layers=1, d_feedforward=32, d_intent=8, d_decoder=16,
            decoder_heads=2, dropout=0.0)
SCORER = "mode_scorer."  # the mode scorer's parameters' names begin so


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


# Grid tokens: 6 columns x 2 rows, each camera two columns.
GRID_LAYOUTS = {name: {"grid": "6x2", "dimension": d + 2, "camera": [0, 0, 1, 1, 2, 2] * 2,
                       "row": [0] * 6 + [1] * 6, "column": list(range(6)) * 2} for name, d in DIMS.items()}
# The side cameras' tokens beside them: 4 columns x 2 rows over SIDE_LEFT | SIDE_RIGHT.
SIDE_LAYOUTS = {name: {"grid": "4x2", "dimension": layout["dimension"], "camera": [0, 0, 1, 1] * 2,
                       "row": [0] * 4 + [1] * 4, "column": list(range(4)) * 2} for name, layout in GRID_LAYOUTS.items()}


def grid_model(variant: str, image_tokens: str = "grid", **options) -> MTRVP:
    stats = normalization()
    stats.token_mean = {k: torch.zeros(12, layout["dimension"]) for k, layout in GRID_LAYOUTS.items()}
    stats.token_std = {k: torch.ones(12, layout["dimension"]) for k, layout in GRID_LAYOUTS.items()}
    stats.side_token_mean = {k: torch.zeros(8, layout["dimension"]) for k, layout in SIDE_LAYOUTS.items()}
    stats.side_token_std = {k: torch.ones(8, layout["dimension"]) for k, layout in SIDE_LAYOUTS.items()}
    config = ModelConfig(variant=variant, embedding_dims=DIMS, image_tokens=image_tokens, token_layouts=GRID_LAYOUTS,
                         **TINY, **options)
    return MTRVP(config, stats)


def grid_tokens(batch: int = 3) -> dict[str, torch.Tensor]:
    torch.manual_seed(1)
    return {k: torch.randn(batch, 12, layout["dimension"]).half() for k, layout in GRID_LAYOUTS.items()}


def side_model(variant: str, image_tokens: str = "grid", **options) -> MTRVP:
    """A grid or cells model that reads the image encoder's side-camera tokens too."""
    return grid_model(variant, image_tokens, side_tokens=True, side_token_layouts=SIDE_LAYOUTS, **options)


def side_tokens(batch: int = 3) -> dict[str, torch.Tensor]:
    torch.manual_seed(3)
    return {k: torch.randn(batch, 8, layout["dimension"]).half() for k, layout in SIDE_LAYOUTS.items()}


def mode_model(variant: str = "mtrvp", modes: int = 4, image_tokens: str = "embedding") -> MTRVP:
    if image_tokens == "grid":
        model = grid_model(variant, decoder="modes", modes=modes)
    else:
        model = MTRVP(ModelConfig(variant=variant, decoder="modes", modes=modes, embedding_dims=DIMS, **TINY),
                      normalization())
    return model.eval()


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

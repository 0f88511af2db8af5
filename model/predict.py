"""Predictions from a trained run: K trajectories with probabilities (and, from a run trained with
`train --mode-scorer`, the mode scorer's score of each).

    run = load_run("runs/mtrvp", checkpoint="best", device="cuda")  # model/checkpoint.py
    data = load_split(cache, "val", run.encoders, run.token_encoders, run.side_token_encoders)
    trajectories, probabilities = run.predict(data)  # [N, K, 20, 2] metres, [N, K]
    trajectories, probabilities, scores = run.predict(data, mode_scores=True)  # scores [N, K], or None
    attention = run.attention(data, rows)  # where the decoder looks in a few frames (report)

Several runs predict as one with model/ensemble.py (`load_ensemble`): their modes pooled.

A run trained with `--blank-images` always predicts from the blank-panorama embeddings, whatever
the caller asks: its model has never seen anything else.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from common.errors import UsageError
from features.dataset import ImageTokens, SplitData
from model.network.mtrvp import MTRVP, ContextAttention, ModelConfig
from model.network.normalization import Normalization

PREDICT_BATCH_SIZE = 1024


@torch.no_grad()
def _predict(model: MTRVP, data: SplitData, rows: torch.Tensor | None, batch_size: int,
             mode_scores: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(trajectories [M, K, 20, 2] float32 metres, logits [M, K] float32, and with `mode_scores` the
    mode scorer's scores [M, K], None for a model without one or when not asked) for
    the frames at `rows` [M] (all frames if None), in eval mode whatever the model was in."""
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    rows = torch.arange(len(data)) if rows is None else rows
    scored = mode_scores and model.mode_scorer is not None
    trajectories, chunk_logits, scores = [], [], []
    for chunk in rows.split(batch_size):
        batch = data.batch(chunk.to(data.past.device), model.config.encoders, model.config.token_encoders,
                           model.config.history_encoder, side_tokens=model.config.side_token_encoders).to(device)
        predicted, logits, *scorer = model(batch.past, batch.intent, batch.embeddings, batch.tokens, batch.history,
                                           batch.history_present, batch.side_tokens,
                                           mode_scores=scored)  # [b, K, T, 2], [b, K]
        trajectories.append(predicted.float().cpu())
        chunk_logits.append(logits.float().cpu())
        scores.extend(score.float().cpu() for score in scorer)  # [b, K], where asked of a model with a scorer
    model.train(was_training)
    return (torch.cat(trajectories).numpy(), torch.cat(chunk_logits).numpy(),
            torch.cat(scores).numpy() if scored else None)


def predict_rows(model: MTRVP, data: SplitData, rows: torch.Tensor | None = None,
                 batch_size: int = PREDICT_BATCH_SIZE, temperature: float = 1.0,
                 mode_scores: bool = False) -> tuple[np.ndarray, ...]:
    """(trajectories [M, K, 20, 2] float32 metres, probabilities [M, K] float32) for the frames at
    `rows` [M] (all frames if None), in float32 and eval mode whatever the model was in; the
    probabilities softmax(logits / temperature), the model's own at 1; with `mode_scores` a third,
    the mode scorer's scores [M, K] float32 (None for a model without one)."""
    trajectories, logits, scores = _predict(model, data, rows, batch_size, mode_scores)
    probabilities = (torch.from_numpy(logits) / temperature).softmax(dim=-1).numpy()  # [M, K]
    return (trajectories, probabilities, scores) if mode_scores else (trajectories, probabilities)


def predict_logits(model: MTRVP, data: SplitData, rows: torch.Tensor | None = None,
                   batch_size: int = PREDICT_BATCH_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """(trajectories [M, K, 20, 2], logits [M, K]) float32, as `predict_rows` but before the softmax."""
    return _predict(model, data, rows, batch_size)[:2]


@torch.no_grad()
def attention_rows(model: MTRVP, data: SplitData, rows: torch.Tensor,
                   modes: torch.Tensor | None = None) -> ContextAttention:
    """`MTRVP.context_attention` of the frames at `rows` [M] in one batch (the report's few frames),
    on the CPU, in eval mode whatever the model was in; `modes` [M] the top-1 mode of each."""
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    batch = data.batch(rows.to(data.past.device), model.config.encoders, model.config.token_encoders,
                       model.config.history_encoder, side_tokens=model.config.side_token_encoders).to(device)
    attention = model.context_attention(batch.past, batch.intent, batch.embeddings, batch.tokens, modes, batch.history,
                                        batch.history_present, batch.side_tokens)
    model.train(was_training)
    return dataclasses.replace(attention, **{name: value.float().cpu() for name, value in vars(attention).items()
                                             if isinstance(value, torch.Tensor)})


@dataclasses.dataclass
class TrainedRun:
    """A checkpoint loaded for prediction (model/checkpoint.py's `load_run`), with what scoring and
    submission need to know."""

    model: MTRVP
    model_config: ModelConfig
    train_config: dict  # model.train.TrainConfig as saved
    normalization: Normalization
    encoder_metadata: dict[str, dict]  # encoder -> the feature store's metadata at training time
    checkpoint: Path
    step: int

    @property
    def encoders(self) -> tuple[str, ...]:
        """The cached embeddings `predict` needs in its SplitData."""
        return self.model_config.encoders

    @property
    def token_encoders(self) -> tuple[str, ...]:
        """The encoders whose image tokens `predict` needs in its SplitData."""
        return self.model_config.token_encoders

    @property
    def side_token_encoders(self) -> tuple[str, ...]:
        """The encoders whose side-camera tokens `predict` needs in its SplitData (`train --side-tokens`)."""
        return self.model_config.side_token_encoders

    @property
    def blank_images(self) -> bool:
        return bool(self.train_config["blank_images"])

    @property
    def num_parameters(self) -> int:
        """Trainable planner parameters (the frozen encoders' are in their metadata)."""
        return self.model.num_parameters()

    @property
    def has_mode_scorer(self) -> bool:
        """Trained with `train --mode-scorer`: `predict(..., mode_scores=True)` gives each mode's score."""
        return self.model_config.mode_scorer

    @property
    def uses_public_model_pretraining(self) -> bool:
        return any(bool(meta.get("pretrained")) for meta in self.encoder_metadata.values())

    def predict(self, data: SplitData, blank_images: bool = False, batch_size: int = PREDICT_BATCH_SIZE,
                rows: np.ndarray | None = None, temperature: float = 1.0,
                mode_scores: bool = False) -> tuple[np.ndarray, ...]:
        """(trajectories [M, K, 20, 2] float32 metres in the t=0 ego frame, probabilities [M, K]) of the
        frames at `rows` [M] (all N without), their past frames joined over the whole split; the
        probabilities softmax(logits / temperature), the model's own at 1 (model/ensemble.py fits one);
        with `mode_scores` a third, the mode scorer's [M, K] (None where the run has none,
        `has_mode_scorer`)."""
        rows = None if rows is None else torch.as_tensor(rows)
        return predict_rows(self.model, self.model_input(data, blank_images), rows, batch_size=batch_size,
                            temperature=temperature, mode_scores=mode_scores)

    def predict_logits(self, data: SplitData, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(trajectories [M, K, 20, 2], logits [M, K]) float32 of the frames at `rows` [M], as `predict`
        but before the softmax."""
        return predict_logits(self.model, self.model_input(data, blank_images=False), torch.as_tensor(rows))

    def attention(self, data: SplitData, rows, modes=None, blank_images: bool = False) -> ContextAttention:
        """Where the decoder looks in the frames at `rows` (`attention_rows`), whose top-1 modes are
        `modes` [M] (model.evaluation.select) where given, else the most probable."""
        return attention_rows(self.model, self.model_input(data, blank_images), torch.as_tensor(rows),
                              None if modes is None else torch.as_tensor(modes))

    def _check_tokens(self, layouts: dict[str, dict], loaded: dict[str, ImageTokens], what: str, short: str,
                      argument: str) -> None:
        """Refuse `loaded` tokens (SplitData.tokens or .side_tokens) that are not the run's `layouts`:
        absent (load_split's `argument` names them), or of another grid."""
        for name, layout in layouts.items():
            if name not in loaded:
                raise UsageError(f"{self.checkpoint} reads '{name}' {what}: load the split with {argument} "
                                 f"{list(layouts)}")
            if loaded[name].layout != layout:
                raise UsageError(f"the cache's '{name}' {short} (grid {loaded[name].layout.get('grid')}) are not "
                                 f"the ones {self.checkpoint} was trained on (grid {layout.get('grid')})")

    def model_input(self, data: SplitData, blank_images: bool) -> SplitData:
        """`data` as the model is fed it (here and by model/tune.py): checked against what the model was
        trained on; blank where asked or trained so."""
        for name in self.encoders:
            if name not in data.embeddings:
                raise UsageError(f"{self.checkpoint} needs '{name}' embeddings: load the split with "
                                 f"encoders {list(self.encoders)}")
            trained, given = (self.encoder_metadata[name].get("identity"),
                              data.encoder_metadata[name].get("identity"))
            if trained != given:
                raise UsageError(f"the cache's '{name}' embeddings ({given}) are not the ones "
                                 f"{self.checkpoint} was trained on ({trained})")
        self._check_tokens(self.model_config.token_layouts, data.tokens, "image tokens", "tokens", "tokens")
        self._check_tokens(self.model_config.side_token_layouts, data.side_tokens, "side-camera tokens",
                           "side-camera tokens", "side_tokens")
        data = data.with_image_history(self.model_config.image_history)  # the frames' own past frames, joined here
        return data.with_blank_images() if blank_images or self.blank_images else data

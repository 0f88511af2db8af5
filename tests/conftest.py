"""Shared fixtures: one small synthetic WOD-E2E and its preprocessed cache, built once per session
through the real generator and the real preprocess path (the same code a user runs)."""

from __future__ import annotations

import pytest

from features.encoder_names import ENCODERS, TINY_CHECKPOINTS
from pipeline.preprocess import PreprocessConfig, preprocess
from pipeline.synth.release import generate
from tests.support.synthetic import SMALL_SYNTH


@pytest.fixture(scope="session")
def synthetic_data(tmp_path_factory):
    """A small synthetic WOD-E2E directory (all three splits and the side files)."""
    out = tmp_path_factory.mktemp("wod_e2e")
    generate(out, SMALL_SYNTH, progress=False)
    return out


@pytest.fixture(scope="session")
def synthetic_cache(synthetic_data, tmp_path_factory):
    """The cache of `synthetic_data`: kinematics plus thumbnail and tiny vit, clip, dino embeddings."""
    cache = tmp_path_factory.mktemp("cache")
    preprocess(PreprocessConfig(data=synthetic_data, cache=cache, encoders=ENCODERS, **TINY_CHECKPOINTS, workers=0),
               progress=False)
    return cache

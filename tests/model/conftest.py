"""The toy training cache the training, checkpoint and mode-scorer tests share, one per module."""

from __future__ import annotations

import pytest

from tests.support.training import toy_training_cache


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return toy_training_cache(tmp_path_factory.mktemp("toy"))

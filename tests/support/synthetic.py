"""The small synthetic WOD-E2E that the session's fixtures (tests/conftest.py) build once."""

from pipeline.synth.release import SynthConfig

SMALL_SYNTH = SynthConfig(seed=11, training_sequences=10, val_sequences=6, test_sequences=4,
                          frames_per_sequence=6, training_shards=2, val_shards=2, test_shards=1,
                          image_scale=0.15)

import numpy as np

from bench.vision_probe import EncoderProbeData, transfer_ade


def _data(rng, frames, world):
    """`world`: the maps from states and a hidden latent to the future, and from the latent to the image."""
    from_states, from_latent, to_image = world
    states = np.c_[rng.normal(size=(frames, 96)), np.eye(4)[rng.integers(0, 4, frames)]]
    latent = rng.normal(size=(frames, 3))
    future = states[:, :4] @ from_states + latent @ from_latent
    features = {"informative": latent @ to_image, "noise": rng.normal(size=(frames, 24))}
    return EncoderProbeData(states, future, np.repeat(np.arange(frames // 4), 4), features)


def test_the_probe_credits_a_feature_that_tells_the_future_and_not_noise():
    rng = np.random.default_rng(0)
    world = (rng.normal(size=(4, 40)) * 0.1, rng.normal(size=(3, 40)), rng.normal(size=(3, 24)))
    train, val = _data(rng, 800, world), _data(rng, 200, world)
    states, _ = transfer_ade(train, val, None)
    told, _ = transfer_ade(train, val, "informative")
    noise, penalty = transfer_ade(train, val, "noise")
    assert told < 0.3 * states  # the latent is a linear function of the feature
    assert abs(noise / states - 1) < 0.05 and penalty >= 100  # noise is shrunk away, not fitted

from __future__ import annotations

import numpy as np
import pytest

from model.evaluation.baselines import BASELINES

PAST_TIMES = np.arange(-15, 1) / 4  # (16,) -3.75 .. 0 s
FUTURE_TIMES = np.arange(1, 21) / 4  # (20,) 0.25 .. 5 s
TOLERANCE_M = 1e-9


def motion(speed, acceleration, turn_rate, times):
    """Positions, velocities and accelerations (complex, ego frame at t=0) of a vehicle at the
    origin heading +x at t=0 with constant turn rate and tangential acceleration, by the
    antiderivative of (s0 + a t) e^{i w t}; no stop at zero speed."""
    heading = np.exp(1j * turn_rate * times)
    speeds = speed + acceleration * times
    if turn_rate == 0:
        positions = speed * times + acceleration * times**2 / 2
    else:
        w = turn_rate
        positions = (speed * (heading - 1) / (1j * w)
                     + acceleration * (heading * (times / (1j * w) + 1 / w**2) - 1 / w**2))
    return positions, speeds * heading, acceleration * heading + 1j * turn_rate * speeds * heading


def past_states(speed, acceleration, turn_rate):
    """[1, 16, 6] with the dataset's quirk: the last velocity and acceleration repeat the ones
    before them."""
    positions, velocities, accelerations = motion(speed, acceleration, turn_rate, PAST_TIMES)
    velocities[-1], accelerations[-1] = velocities[-2], accelerations[-2]
    columns = [positions.real, positions.imag, velocities.real, velocities.imag,
               accelerations.real, accelerations.imag]
    return np.stack(columns, axis=-1)[None]


def future(speed, acceleration, turn_rate):
    positions = motion(speed, acceleration, turn_rate, FUTURE_TIMES)[0]
    return np.stack([positions.real, positions.imag], axis=-1)[None]


# name -> (speed at t=0, tangential acceleration, turn rate) of a motion the baseline models exactly
EXACT_MOTIONS = {
    "constant_velocity": (12.0, 0.0, 0.0),  # straight at constant speed
    "constant_acceleration": (8.0, 1.5, 0.0),  # straight, speeding up
    "ctrv": (9.0, 0.0, 0.3),  # a circle at constant speed
    "ctra": (6.0, 0.8, -0.25),  # constant yaw rate while speeding up
}


@pytest.mark.parametrize("name", list(EXACT_MOTIONS))
def test_each_baseline_reproduces_the_motion_it_models(name):
    motion_parameters = EXACT_MOTIONS[name]
    prediction = BASELINES[name](past_states(*motion_parameters))
    assert prediction.shape == (1, 20, 2)
    np.testing.assert_allclose(prediction, future(*motion_parameters), rtol=0, atol=TOLERANCE_M)


@pytest.mark.parametrize("name", list(EXACT_MOTIONS))
def test_the_models_that_generalise_a_baseline_reproduce_its_motion(name):
    # CTRA models all four motions, CTRV and constant acceleration the constant-velocity one.
    generalisations = {"constant_velocity": list(EXACT_MOTIONS), "constant_acceleration": ["ctra"],
                       "ctrv": ["ctra"], "ctra": []}[name]
    motion_parameters = EXACT_MOTIONS[name]
    for other in generalisations:
        np.testing.assert_allclose(BASELINES[other](past_states(*motion_parameters)),
                                   future(*motion_parameters), rtol=0, atol=TOLERANCE_M)
    for other in set(EXACT_MOTIONS) - set(generalisations) - {name}:
        assert np.abs(BASELINES[other](past_states(*motion_parameters))
                      - future(*motion_parameters)).max() > 0.5


@pytest.mark.parametrize("turn_rate", [1e-7, 2e-5, 1e-4, 3e-3])
def test_ctra_is_exact_at_tiny_turn_rates(turn_rate):
    np.testing.assert_allclose(BASELINES["ctra"](past_states(7.0, -0.5, turn_rate)),
                               future(7.0, -0.5, turn_rate), rtol=0, atol=1e-7)


@pytest.mark.parametrize("name, turn_rate", [("constant_acceleration", 0.0), ("ctra", 0.2)])
def test_a_decelerating_vehicle_stops_instead_of_reversing(name, turn_rate):
    speed, deceleration = 5.0, -2.0  # stops at t = 2.5 s
    stop_time = speed / -deceleration
    expected = future(speed, deceleration, turn_rate)
    stopped_at = motion(speed, deceleration, turn_rate, np.array([stop_time]))[0][0]
    expected[0, FUTURE_TIMES > stop_time] = [stopped_at.real, stopped_at.imag]
    prediction = BASELINES[name](past_states(speed, deceleration, turn_rate))
    np.testing.assert_allclose(prediction, expected, rtol=0, atol=TOLERANCE_M)


@pytest.mark.parametrize("name", ["constant_acceleration", "ctra"])
def test_a_vehicle_that_stopped_after_its_last_measurement_stays_put(name):
    # 0.6 m/s at -0.25 s, braking at 4 m/s^2: it stood still from -0.1 s on.
    past = past_states(-0.4, -4.0, 0.0)
    assert np.array_equal(BASELINES[name](past), np.zeros((1, 20, 2)))


@pytest.mark.parametrize("name", list(EXACT_MOTIONS))
def test_a_standing_vehicle_stays_put(name):
    assert np.array_equal(BASELINES[name](np.zeros((1, 16, 6))), np.zeros((1, 20, 2)))
    # A velocity jittering far below walking pace has no direction: it creeps straight ahead.
    past = np.zeros((1, 16, 6))
    past[0, :, 2:4] = np.random.default_rng(0).normal(0, 0.05, (16, 2))
    prediction = BASELINES[name](past)
    assert np.array_equal(prediction[..., 1], np.zeros((1, 20)))
    assert 0 < prediction[0, -1, 0] <= 0.5 * 5


def test_frames_are_predicted_independently():
    batch = np.concatenate([past_states(*parameters) for parameters in EXACT_MOTIONS.values()])
    expected = np.concatenate([future(*parameters) for parameters in EXACT_MOTIONS.values()])
    np.testing.assert_allclose(BASELINES["ctra"](batch), expected, rtol=0, atol=TOLERANCE_M)


def test_the_past_must_have_the_dataset_shape():
    with pytest.raises(ValueError, match=r"\[B, 16, 6\]"):
        BASELINES["ctrv"](np.zeros((2, 15, 6)))

"""Kinematic baselines: the future extrapolated from the past states alone.

All four are one model with parts switched off: the vehicle moves at speed s(t) along heading
theta(t) = theta0 + omega t, with s(t) = max(s0 + a t, 0) (a decelerating vehicle stops and stays
stopped instead of reversing). Constant velocity has omega = a = 0, constant acceleration omega = 0,
CTRV a = 0, CTRA neither. The acceleration is tangential, so "constant acceleration" moves along a
straight line at the heading of the velocity, and CTRA's path is a circle only when a = 0.

State estimation. In WOD-E2E the last velocity and acceleration entries (t = 0) repeat the ones
before them, so the newest measured state is at t = -0.25 s; each model estimates its state there and
propagates it 0.25 s under its own assumptions to t = 0, where the ego sits at the origin:
- speed and heading: norm and direction of the velocity at -0.25 s; below `MIN_HEADING_SPEED_MPS`
  the direction is noise, so the heading is the vehicle's forward axis (+x);
- turn rate: the mean change of the velocity's heading per second over the last
  `TURN_RATE_INTERVALS` intervals (wrapped to (-pi, pi] per step), zero where the vehicle was too
  slow for a heading during that window;
- acceleration: the acceleration at -0.25 s projected on the heading (its tangential part; the
  normal part is what turning costs and is already in omega).

Positions come from the closed-form integral of s(t) e^{i theta(t)}, in a form that stays exact as
omega goes to zero, so no branch between turning and straight motion is needed.

Shapes: B frames, past [B, 16, 6] columns x, y, vx, vy, ax, ay (oldest first, t=0 ego frame),
predictions [B, 20, 2] at t = 0.25 .. 5 s.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from wod_e2e.schema import FUTURE_STEPS, PAST_COLUMNS, PAST_STEPS, STATE_HZ

STEP_S = 1.0 / STATE_HZ
FUTURE_TIMES_S = np.arange(1, FUTURE_STEPS + 1) * STEP_S  # (20,) 0.25 .. 5 s
NEWEST_MEASURED = -2  # the t = 0 velocity/acceleration entry is a copy of the one at -0.25 s
TURN_RATE_INTERVALS = 2  # heading change over the last 0.5 s: less noise than 1 step, little lag
MIN_HEADING_SPEED_MPS = 0.5  # below this a velocity's direction says nothing about the heading
SMALL_ANGLE_RAD = 1e-4  # below this the derivative of sinc is evaluated by its Taylor series

_VX, _VY = PAST_COLUMNS.index("vx"), PAST_COLUMNS.index("vy")
_AX, _AY = PAST_COLUMNS.index("ax"), PAST_COLUMNS.index("ay")


def _sinc(x: np.ndarray) -> np.ndarray:
    """sin(x) / x, 1 at 0."""
    return np.sinc(x / np.pi)


def _sinc_derivative(x: np.ndarray) -> np.ndarray:
    """d/dx sin(x)/x = (cos x - sinc x) / x, which cancels catastrophically near 0: -x/3 there."""
    safe = np.where(np.abs(x) < SMALL_ANGLE_RAD, 1.0, x)
    return np.where(np.abs(x) < SMALL_ANGLE_RAD, -x / 3.0, (np.cos(safe) - _sinc(safe)) / safe)


def _measured_state(past: np.ndarray) -> tuple[np.ndarray, ...]:
    """(speed, heading, turn rate, tangential acceleration), each [B], at t = -0.25 s."""
    velocity = past[:, :, _VX] + 1j * past[:, :, _VY]  # [B, 16] as complex numbers
    speeds = np.abs(velocity)  # [B, 16]
    window = slice(NEWEST_MEASURED - TURN_RATE_INTERVALS, NEWEST_MEASURED + 1)
    steps = velocity[:, window][:, 1:] * np.conj(velocity[:, window][:, :-1])  # [B, intervals]
    turn_rate = np.angle(steps).mean(axis=1) / STEP_S  # [B]; angle() wraps each step's change
    turn_rate = np.where(speeds[:, window].min(axis=1) >= MIN_HEADING_SPEED_MPS, turn_rate, 0.0)

    speed = speeds[:, NEWEST_MEASURED]  # [B]
    heading = np.where(speed >= MIN_HEADING_SPEED_MPS, np.angle(velocity[:, NEWEST_MEASURED]), 0.0)
    acceleration = past[:, NEWEST_MEASURED, _AX] + 1j * past[:, NEWEST_MEASURED, _AY]  # [B]
    tangential = (acceleration * np.exp(-1j * heading)).real  # [B]
    return speed, heading, turn_rate, tangential


def _travel(speed: np.ndarray, heading: np.ndarray, turn_rate: np.ndarray,
            acceleration: np.ndarray, times: np.ndarray) -> np.ndarray:
    """[B, N] complex positions after `times` [N] s, from the origin, with s clamped at zero.

    z(t) = e^{i theta0} (s0 t F0(omega t) + a t^2 F1(omega t)), with F0(y) = int_0^1 e^{iyu} du
    = e^{iy/2} sinc(y/2) and F1(y) = int_0^1 u e^{iyu} du = -i F0'(y). After the speed reaches zero
    the vehicle stands, so time is capped at the stopping time.
    """
    decelerating = acceleration < 0
    stop_time = np.divide(speed, -acceleration, out=np.full_like(speed, np.inf), where=decelerating)
    t = np.minimum(times[None, :], stop_time[:, None])  # [B, N]
    half = turn_rate[:, None] * t / 2  # [B, N]
    rotation = np.exp(1j * half)
    f0 = rotation * _sinc(half)
    f1 = rotation * (_sinc(half) - 1j * _sinc_derivative(half)) / 2
    return np.exp(1j * heading)[:, None] * (speed[:, None] * t * f0 + acceleration[:, None] * t**2 * f1)


def _extrapolate(past: np.ndarray, *, turning: bool, accelerating: bool) -> np.ndarray:
    """[B, 20, 2] the future under the kinematic model with the given parts switched on."""
    past = np.asarray(past, dtype=np.float64)
    if past.ndim != 3 or past.shape[1:] != (PAST_STEPS, len(PAST_COLUMNS)):
        raise ValueError(f"past states must be [B, {PAST_STEPS}, {len(PAST_COLUMNS)}], got {past.shape}")
    speed, heading, turn_rate, acceleration = _measured_state(past)
    turn_rate = turn_rate if turning else np.zeros_like(turn_rate)
    acceleration = acceleration if accelerating else np.zeros_like(acceleration)
    # From the newest measurement (-0.25 s) to t = 0 under the same model.
    heading = heading + turn_rate * STEP_S
    speed = np.maximum(speed + acceleration * STEP_S, 0.0)
    positions = _travel(speed, heading, turn_rate, acceleration, FUTURE_TIMES_S)  # [B, 20]
    return np.stack([positions.real, positions.imag], axis=-1)


def constant_velocity(past: np.ndarray) -> np.ndarray:
    """[B, 20, 2] straight on at the last measured velocity."""
    return _extrapolate(past, turning=False, accelerating=False)


def constant_acceleration(past: np.ndarray) -> np.ndarray:
    """[B, 20, 2] straight on along the velocity, speeding up or slowing (to a stop) at the last
    measured tangential acceleration."""
    return _extrapolate(past, turning=False, accelerating=True)


def ctrv(past: np.ndarray) -> np.ndarray:
    """[B, 20, 2] constant turn rate and velocity: a circular arc at constant speed."""
    return _extrapolate(past, turning=True, accelerating=False)


def ctra(past: np.ndarray) -> np.ndarray:
    """[B, 20, 2] constant turn rate and (tangential) acceleration, stopping at zero speed."""
    return _extrapolate(past, turning=True, accelerating=True)


BASELINES: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "constant_velocity": constant_velocity,
    "constant_acceleration": constant_acceleration,
    "ctrv": ctrv,
    "ctra": ctra,
}

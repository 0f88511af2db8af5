"""An independent scalar reference of the official Rater Feedback Score, straight from its rules
(plain loops over modes, raters and horizons), and random frames to hold the vectorised code to it."""

from __future__ import annotations

import math

import numpy as np

from model.evaluation.metrics import pad_raters

TIMES = np.arange(1, 21) / 4  # (20,) the future waypoints' times, s


def reference_rfs(prediction_modes, probabilities, raters, scores, speed):
    """One frame: plain loops over modes, raters and horizons."""
    raters = [np.asarray(r, dtype=float) for r in raters][:3]
    scores = list(scores)[:3]
    while len(raters) < 3:
        raters.append(raters[-1])
        scores.append(scores[-1])
    padded = []
    for rater in raters:
        points = [tuple(p) for p in rater[:20]]
        while len(points) < 20:
            points.append(points[-1])
        padded.append(points)

    scale = min(max(0.5 + 0.5 * (speed - 1.4) / (11 - 1.4), 0.5), 1.0)
    lat_thresholds = [1.0 * scale, 1.8 * scale]
    lng_thresholds = [4.0 * scale, 7.2 * scale]
    total = 0.0
    for prediction, probability in zip(prediction_modes, probabilities):
        best = [0.0, 0.0]
        inside_one_rater = False
        for points, score in zip(padded, scores):
            direction = (1.0, 0.0)
            previous = (0.0, 0.0)
            directions = []
            for x, y in points:
                if (x - previous[0], y - previous[1]) != (0.0, 0.0):
                    direction = (x - previous[0], y - previous[1])
                directions.append(direction)
                previous = (x, y)
            inside_both = True
            for h, step in enumerate((11, 19)):
                dx, dy = directions[step]
                norm = math.sqrt(dx * dx + dy * dy)
                lng = (dx / norm, dy / norm)
                lat = (-dy / norm, dx / norm)
                ox = prediction[step][0] - points[step][0]
                oy = prediction[step][1] - points[step][1]
                lng_distance = abs(ox * lng[0] + oy * lng[1])
                lat_distance = abs(ox * lat[0] + oy * lat[1])
                normalised = max(lng_distance / lng_thresholds[h], lat_distance / lat_thresholds[h])
                inside_both = inside_both and normalised <= 1.0
                best[h] = max(best[h], score * 0.1 ** max(normalised - 1.0, 0.0))
            inside_one_rater = inside_one_rater or inside_both
        mode_score = (best[0] + best[1]) / 2
        if not inside_one_rater:
            mode_score = max(4.0, mode_score)
        total += mode_score * probability
    return total


def random_rater(rng, length):
    """A rater of `length` points: moving, standing still, stopping midway or starting still."""
    steps = rng.normal([1.5, 0.0], [1.2, 0.8], size=(length, 2))
    kind = rng.integers(4)
    if kind == 1:
        steps[:] = 0.0
    elif kind == 2:
        steps[rng.integers(length):] = 0.0
    elif kind == 3:
        steps[: rng.integers(1, length)] = 0.0
    return np.cumsum(steps, axis=0)


def random_frames(rng, num_frames, num_modes):
    raters, scores = [], []
    for _ in range(num_frames):
        count = int(rng.integers(1, 5))
        raters.append([random_rater(rng, int(rng.integers(7, 26))) for _ in range(count)])
        scores.append(rng.uniform(0, 10, count))
    padded, _ = pad_raters(raters, scores)
    # Predictions near some rater, at a spread from well inside its region to far outside.
    nearest = padded[np.arange(num_frames)[:, None], rng.integers(0, 3, (num_frames, num_modes))]
    spread = rng.choice([0.1, 0.5, 1.0, 3.0], size=(num_frames, num_modes, 1, 1))
    predictions = nearest + rng.normal(0, 1, (num_frames, num_modes, 20, 2)) * spread
    probabilities = rng.dirichlet(np.ones(num_modes), num_frames)
    speeds = rng.uniform(0, 16, num_frames)
    speeds[:4] = [0.0, 1.4, 11.0, 25.0]
    return predictions, probabilities, raters, scores, speeds

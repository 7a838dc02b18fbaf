"""What a short trajectory says: average speed, acceleration status, direction, next position.

The paper names these quantities but publishes no rule; ours, each with its threshold a param:
- average speed: path length over elapsed time (the mean of the speed, for any motion);
- acceleration status: the least-squares slope of the per-segment speeds against time,
  accelerating above +threshold, decelerating below -threshold, else steady;
- direction w.r.t. the ego: the heading of the object's mean velocity in the current ego frame;
  within ``straight_deg`` of the ego's axis (either way) is straight, else left / right (+y is
  left); slower than ``moving_speed`` is stationary;
- predicted position: a constant-acceleration (quadratic least squares) or constant-velocity
  extrapolation of (x, y) to ``horizon_s`` after the last observed point. Exact for constant
  acceleration on a straight line; see ``prediction_error_bound`` for turns.
"""

from __future__ import annotations

import numpy as np

from tracklmm.config import Annotation  # its accel_threshold, moving_speed, straight_deg, prediction, horizon_s


def average_speed(t: np.ndarray, xy: np.ndarray) -> float:
    path = np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()
    return float(path / (t[-1] - t[0]))


def segment_speeds(t: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Speeds of consecutive segments and the times they belong to (segment midpoints)."""
    dt = np.diff(t)
    return (t[1:] + t[:-1]) / 2, np.linalg.norm(np.diff(xy, axis=0), axis=1) / dt


def mean_acceleration(t: np.ndarray, xy: np.ndarray) -> float:
    mid, speed = segment_speeds(t, xy)
    if len(mid) < 2:
        return 0.0
    return float(np.polyfit(mid, speed, 1)[0])


def acceleration_status(t: np.ndarray, xy: np.ndarray, rules: Annotation) -> str:
    accel = mean_acceleration(t, xy)
    if accel > rules.accel_threshold:
        return "accelerating"
    if accel < -rules.accel_threshold:
        return "decelerating"
    return "steady"


def relative_direction(t: np.ndarray, xy_ego: np.ndarray, rules: Annotation) -> str:
    """left / right / straight / stationary, from the mean velocity in the current ego frame."""
    velocity = (xy_ego[-1] - xy_ego[0]) / (t[-1] - t[0])
    if np.linalg.norm(velocity) < rules.moving_speed:
        return "stationary"
    angle = np.degrees(np.arctan2(velocity[1], velocity[0]))
    if abs(angle) <= rules.straight_deg or abs(angle) >= 180.0 - rules.straight_deg:
        return "straight"
    return "left" if angle > 0 else "right"


def predict_position(t: np.ndarray, xy: np.ndarray, rules: Annotation) -> np.ndarray:
    target = t[-1] + rules.horizon_s
    if rules.prediction == "constant_velocity" or len(t) < 3:
        velocity = (xy[-1] - xy[-2]) / (t[-1] - t[-2])
        return xy[-1] + velocity * rules.horizon_s
    coeffs = [np.polyfit(t - t[-1], xy[:, axis], 2) for axis in (0, 1)]
    return np.array([np.polyval(c, target - t[-1]) for c in coeffs])


def prediction_error_bound(
    speed: float, yaw_rate: float, accel_change: float, yaw_rate_change: float, window_s: float, horizon_s: float
) -> float:
    """The error we state for the constant-acceleration predictor, in metres.

    A quadratic through a circular arc of radius v/w misses it by about v w^2 T^3 / 6 over the
    window plus horizon T. A control that changes inside the window or horizon (braking starts,
    a turn begins) breaks the quadratic model: the acceleration changes by da, or the lateral
    acceleration by v dw, and the extrapolation misses by up to that times (h + W/2)^2 / 2.
    Plus 0.05 m for the rounding of the annotations.
    """
    span = window_s + horizon_s
    lever = (horizon_s + window_s / 2.0) ** 2 / 2.0
    return speed * yaw_rate**2 * span**3 / 6.0 + (abs(accel_change) + speed * abs(yaw_rate_change)) * lever + 0.05

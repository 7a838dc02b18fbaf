"""Agent motion: speed and yaw-rate profiles integrated on a fine time grid.

Every agent (the ego and each object) is a unicycle: speed v(t) >= 0 driven by piecewise-constant
acceleration phases, heading driven by piecewise-constant yaw-rate phases (applied only while
moving: vehicles do not turn on the spot). Positions are in the scene's local frame (x along the
ego's initial heading); the world places that frame in global coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

GRID_DT = 0.01  # seconds; fine enough that key-frame finite differences see the true motion
MOVING_SPEED = 0.3  # m/s; below this an agent counts as not moving (nuScenes' own attribute cut-off is fuzzy)


@dataclass(frozen=True)
class Phase:
    start: float
    end: float
    value: float


@dataclass(frozen=True)
class MotionSpec:
    """Initial state plus control phases; everything needed to reproduce a trajectory."""

    x0: float
    y0: float
    yaw0: float
    v0: float
    accel: tuple[Phase, ...] = ()
    yaw_rate: tuple[Phase, ...] = ()
    v_max: float = 20.0


@dataclass
class Trajectory:
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    accel: np.ndarray = field(repr=False)
    yaw_rate: np.ndarray = field(repr=False)

    def state(self, times) -> dict[str, np.ndarray]:
        """Interpolated state at arbitrary times (seconds from scene start)."""
        times = np.asarray(times, dtype=float)
        keys = ("x", "y", "yaw", "speed", "accel", "yaw_rate")
        out = {key: np.interp(times, self.t, getattr(self, key)) for key in keys}
        out["vx"] = out["speed"] * np.cos(out["yaw"])
        out["vy"] = out["speed"] * np.sin(out["yaw"])
        return out


def _profile(phases: tuple[Phase, ...], t: np.ndarray) -> np.ndarray:
    out = np.zeros_like(t)
    for phase in phases:
        out += np.where((t >= phase.start) & (t < phase.end), phase.value, 0.0)
    return out


def simulate(spec: MotionSpec, duration: float) -> Trajectory:
    """Integrate the unicycle with a midpoint rule; the speed is clipped to [0, v_max]."""
    t = np.arange(0.0, duration + GRID_DT / 2, GRID_DT)
    commanded = _profile(spec.accel, t)
    # Speed clipped at 0 without a Python loop: the Skorokhod reflection of the running sum
    # equals step-by-step clipping exactly. Scenarios keep below v_max, the cap is a safety net.
    running = spec.v0 + np.concatenate([[0.0], np.cumsum(commanded[:-1] * GRID_DT)])
    speed = np.minimum(running - np.minimum(0.0, np.minimum.accumulate(running)), spec.v_max)
    accel = np.gradient(speed, GRID_DT)
    rate = _profile(spec.yaw_rate, t) * (speed > 0.05)
    yaw = spec.yaw0 + np.concatenate([[0.0], np.cumsum((rate[1:] + rate[:-1]) / 2 * GRID_DT)])
    v_mid = (speed[1:] + speed[:-1]) / 2
    yaw_mid = (yaw[1:] + yaw[:-1]) / 2
    x = spec.x0 + np.concatenate([[0.0], np.cumsum(v_mid * np.cos(yaw_mid) * GRID_DT)])
    y = spec.y0 + np.concatenate([[0.0], np.cumsum(v_mid * np.sin(yaw_mid) * GRID_DT)])
    return Trajectory(t=t, x=x, y=y, yaw=yaw, speed=speed, accel=accel, yaw_rate=rate)

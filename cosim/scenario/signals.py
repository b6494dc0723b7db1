"""The scenario's signals over time: each regulated output's reference (per channel, or a
[trajectory] moving several at once) with its time derivatives, and the external disturbances
the plant receives."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.trajectory import ORDERS

CHANNELS = ("x", "y", "z", "psi")
UNITS = {"x": "m", "y": "m", "z": "m", "psi": "rad"}
FORCE_AXES = ("x", "y", "z")
TORQUE_AXES = ("phi", "theta", "psi")


@dataclass(frozen=True)
class Reference:
    """One regulated output's reference: steps, ramps or waypoints (all piecewise linear in t)."""

    kind: str
    initial: float
    points: tuple  # steps: ((t, value), ...); ramps: ((t0, t1, value), ...); waypoints: ((t, value), ...)

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        y = np.full(t.shape, self.initial)
        if self.kind == "steps":
            for ts, v in self.points:
                y = np.where(t >= ts - 1e-9, v, y)
        elif self.kind == "ramps":
            current = self.initial
            for t0, t1, v in self.points:
                frac = np.clip((t - t0) / (t1 - t0), 0.0, 1.0)
                y = np.where(t >= t0, current + frac * (v - current), y)
                current = v
        else:  # waypoints
            ts = np.array([p[0] for p in self.points])
            vs = np.array([p[1] for p in self.points])
            y = np.where(t < ts[0], self.initial, np.interp(t, ts, vs))
        return y

    def derivatives(self, t: np.ndarray) -> np.ndarray:
        """(len(t), 5): the value and its time derivatives of orders 1..4, right-continuous: steps
        have none (their jumps are not differentiated), ramps and waypoints a piecewise-constant
        velocity and nothing above it."""
        t = np.asarray(t, dtype=float).ravel()
        out = np.zeros((len(t), ORDERS))
        out[:, 0] = self(t)
        if self.kind == "ramps":
            current = self.initial
            for t0, t1, v in self.points:
                out[:, 1] = np.where((t >= t0) & (t < t1), (v - current) / (t1 - t0), out[:, 1])
                current = v
        elif self.kind == "waypoints" and len(self.points) > 1:
            ts = np.array([p[0] for p in self.points])
            vs = np.array([p[1] for p in self.points])
            dt = np.diff(ts)
            slope = np.divide(np.diff(vs), dt, out=np.zeros_like(dt), where=dt > 0)  # equal times: a jump
            seg = np.searchsorted(ts, t, side="right") - 1
            inside = (seg >= 0) & (seg < len(dt))
            out[inside, 1] = slope[seg[inside]]
        return out

    def step_events(self) -> list[tuple[float, float, float]]:
        """(time, from, to) of each step, for rise and settling times."""
        if self.kind != "steps":
            return []
        out, prev = [], self.initial
        for ts, v in self.points:
            if v != prev:
                out.append((ts, prev, v))
            prev = v
        return out


@dataclass(frozen=True)
class TrajectoryReference:
    """The [trajectory]: a controller.trajectory shape and the channels (x, y, z[, psi]) it drives."""

    kind: str
    shape: object  # controller.trajectory.PeriodicCurve | Spline
    channels: tuple

    def derivatives(self, t: np.ndarray) -> np.ndarray:
        """(len(t), len(channels), 5): values and time derivatives of orders 1..4 (SI)."""
        return self.shape.derivatives(t)

    @property
    def end(self) -> float:
        """When it comes to rest for good (inf when it runs to the end of the scenario)."""
        return self.shape.end


@dataclass(frozen=True)
class TrajectoryChannel:
    """One channel of a trajectory, where a per-channel Reference would stand (no steps)."""

    trajectory: TrajectoryReference
    channel: str
    kind: str = "trajectory"

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return self.derivatives(t.ravel())[:, 0].reshape(t.shape)

    def derivatives(self, t: np.ndarray) -> np.ndarray:
        return self.trajectory.derivatives(t)[:, self.trajectory.channels.index(self.channel)]

    def step_events(self) -> list[tuple[float, float, float]]:
        return []


@dataclass(frozen=True)
class Disturbance:
    kind: str  # force | torque
    axis: str
    shape: str  # step | gust (1 - cos)
    start: float
    duration: float
    amplitude: float

    @property
    def index(self) -> int:
        """Position in the FMU's disturbance vector (F_ext_x..z, tau_ext_phi..psi)."""
        return FORCE_AXES.index(self.axis) if self.kind == "force" else 3 + TORQUE_AXES.index(self.axis)

    def __call__(self, t: np.ndarray) -> np.ndarray:
        s = (t - self.start) / self.duration if math.isfinite(self.duration) else np.zeros_like(t)
        inside = (t >= self.start - 1e-9) & (s < 1.0)
        if self.shape == "step":
            return np.where(inside, self.amplitude, 0.0)
        return np.where(inside, 0.5 * self.amplitude * (1 - np.cos(2 * np.pi * s)), 0.0)

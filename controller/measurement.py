"""Which measured states are plausible: bounds no quadrotor's state reaches, so that a corrupt
measurement (a 1e9 glitch, 1e50) is refused by name instead of entering the estimate and making
every later QP infeasible. One table: the controller FMU's input check (ctrl_src/ctrl_block.c)
is generated from it."""

from __future__ import annotations

import math

import numpy as np

from controller.model import STATE_NAMES

# |state| bound per measured state, in the order and units of STATE_NAMES: orders of magnitude
# beyond any flight (positions 1000 km, speeds 100 km/s, angles 1e4 rad, rates 1e4 rad/s) yet far
# below what breaks the QP's arithmetic (a 1e9 glitch, 1e50): wide enough for the linear model's
# open-loop test trajectories, which reach 100 rad and 6.5 km/s
STATE_BOUNDS = (1e6, 1e5, 1e6, 1e5, 1e6, 1e5, 1e4, 1e4, 1e4, 1e4, 1e4, 1e4)
STATE_UNITS = ("m", "m/s", "m", "m/s", "m", "m/s", "rad", "rad/s", "rad", "rad/s", "rad", "rad/s")
_INV_SQ = 1.0 / np.square(np.asarray(STATE_BOUNDS))


class ImplausibleMeasurement(ValueError):
    """A measured state is not finite or beyond its STATE_BOUNDS entry (the message names it)."""


def check_measurement(y: np.ndarray, what: str = "measurement") -> None:
    """Raise ImplausibleMeasurement unless every entry of y (the 12 measured states) is finite
    and within its bound; the common case costs one squared-weighted sum."""
    y = np.asarray(y, dtype=float)[: len(STATE_BOUNDS)]
    s = float(np.dot(np.square(y), _INV_SQ[: len(y)]))
    if s <= 1.0:  # sum (y_i / b_i)^2 <= 1: every |y_i| <= b_i
        return
    for i, (v, b) in enumerate(zip(y.tolist(), STATE_BOUNDS)):
        if not math.isfinite(v):
            raise ImplausibleMeasurement(f"{what}: {STATE_NAMES[i]} = {v} is not finite")
        if abs(v) > b:
            raise ImplausibleMeasurement(
                f"{what}: {STATE_NAMES[i]} = {v:g} {STATE_UNITS[i]} is implausible: a "
                f"measured state must lie within +-{b:g} {STATE_UNITS[i]}"
            )

"""The [trajectory] table checked key by key (type, range, unit, which keys go with which type)
and built by controller.trajectory."""

from __future__ import annotations

import warnings

import numpy as np

from controller import trajectory as tr
from cosim.scenario.schema import ANGLE_RANGE, MAX_WAYPOINTS, MIN_PERIOD_STEPS, POSITION_LIMIT, SCHEMA
from cosim.scenario.signals import TrajectoryReference

_PERIODIC = {"type", "centre", "period", "start", "loops", "ramp", "direction"}
KEYS_OF_TYPE = {
    "circle": _PERIODIC | {"radius", "plane", "phase_deg"},
    "lemniscate": _PERIODIC | {"amplitude", "harmonics"},
    "minimum_jerk": {"type", "waypoints"},
    "minimum_snap": {"type", "waypoints"},
}


def parse_trajectory(c, tab, duration: float, tau_s: float) -> TrajectoryReference:
    """[trajectory] as a TrajectoryReference; `c` is the parser's checker (ScenarioError naming the key)."""
    tab = c.table(tab, "trajectory")
    kind = c.get(tab, "trajectory.type")
    for k in tab:
        if k not in KEYS_OF_TYPE[kind]:
            known = "not a key of" if f"trajectory.{k}" in SCHEMA else "unknown key for"
            c.fail(f"trajectory.{k}", f"{known} type = {kind!r} (allowed: {', '.join(sorted(KEYS_OF_TYPE[kind]))})")
    if kind in ("minimum_jerk", "minimum_snap"):
        return _spline(c, tab, kind, duration)

    def vector(name: str, default=None) -> tuple:
        key = SCHEMA[f"trajectory.{name}"]
        value = c.get(tab, key.path) if default is None or name in tab else default
        return c.numbers(value, key, key.path, 3, "numbers (x, y, z)")

    centre = vector("centre")
    period = c.get(tab, "trajectory.period")
    if period < MIN_PERIOD_STEPS * tau_s:
        c.fail("trajectory.period", f"= {period:g} s is shorter than {MIN_PERIOD_STEPS} samples of tau_s = {tau_s:g} s")
    start = c.get(tab, "trajectory.start")
    if start >= duration:
        c.fail("trajectory.start", f"= {start:g} s is not before scenario.duration = {duration:g} s")
    loops = c.get(tab, "trajectory.loops", default=None)
    longest = period if loops is None else min(period, loops * period)
    ramp = c.get(tab, "trajectory.ramp", default=longest)
    if loops is not None and ramp > loops * period:
        c.fail(
            "trajectory.ramp",
            f"= {ramp:g} s is longer than loops x period = {loops * period:g} s (the ramps "
            "in and out each take half a ramp's turning)",
        )
    direction = c.get(tab, "trajectory.direction")
    if kind == "circle":
        shape = tr.circle(
            centre,
            c.get(tab, "trajectory.radius"),
            period,
            c.get(tab, "trajectory.plane"),
            start,
            loops,
            direction,
            ramp,
            c.get(tab, "trajectory.phase_deg"),
        )
    else:
        amplitude = vector("amplitude")
        if not any(amplitude):
            c.fail("trajectory.amplitude", "is all 0: the figure-eight would not move")
        harmonics = vector("harmonics", SCHEMA["trajectory.harmonics"].default)
        if not all(float(k).is_integer() for k in harmonics):
            c.fail("trajectory.harmonics", f"= {list(harmonics)}: integers only (a closed figure)")
        shape = tr.lemniscate(centre, amplitude, period, harmonics, start, loops, direction, ramp)
    return TrajectoryReference(kind, shape, tr.AXES)


def _spline(c, tab: dict, kind: str, duration: float) -> TrajectoryReference:
    key = "trajectory.waypoints"
    raw = c.get(tab, key)
    if len(raw) < 2 or len(raw) > MAX_WAYPOINTS:
        c.fail(key, f"has {len(raw)} rows: 2 to {MAX_WAYPOINTS} [t, x, y, z] or [t, x, y, z, psi] needed")
    width = len(raw[0]) if isinstance(raw[0], list) else 0
    if width not in (4, 5):
        c.fail(f"{key}[0]", f"must be [t, x, y, z] or [t, x, y, z, psi], got {raw[0]!r}"[:160])
    names = ("x", "y", "z", "psi")[: width - 1]
    times, values = [], []
    for i, p in enumerate(raw):
        k = f"{key}[{i}]"
        if not isinstance(p, list) or len(p) != width:
            c.fail(k, f"must be [t, {', '.join(names)}] like the first row")
        t = c.number(p[0], f"{k} time", 0.0, duration)
        if times and t <= times[-1]:
            c.fail(k, f"times must increase (previous {times[-1]:g} s)")
        times.append(t)
        values.append(
            [
                c.number(q, f"{k} {n}", -lim, lim)
                for q, n, lim in zip(p[1:], names, (POSITION_LIMIT,) * 3 + (ANGLE_RANGE,))
            ]
        )
    try:
        with warnings.catch_warnings(), np.errstate(all="ignore"):  # a failure raises; its warnings add nothing
            warnings.simplefilter("ignore")
            spline = tr.Spline.through(times, values, kind, names)
    except ValueError as exc:  # e.g. a singular system: rows closer in time than it can resolve
        gap = min(b - a for a, b in zip(times, times[1:]))
        c.fail(key, f"{exc} (the closest rows are {gap:.3g} s apart)")
    return TrajectoryReference(kind, spline, names)

"""Reference trajectories with analytic time derivatives up to order 4 (position, velocity,
acceleration, jerk, snap): circles, figure-eights (Gerono's lemniscate) and minimum-jerk or
minimum-snap splines through timed waypoints.

A flatness feed-forward needs the snap of the position (rotor speeds follow from it) and the
second derivative of yaw, so every shape here is at least C3 in position where it is flown and
starts from rest. Pure math: no scenario files, no simulation (cosim parses and validates).

Derivative arrays have shape (len(t), channels, 5): order 0..4 along the last axis."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

ORDERS = 5  # position and its derivatives up to snap
AXES = ("x", "y", "z")
PLANES = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}  # the in-plane axes e1, e2 of a circle
DIRECTIONS = {"ccw": 1.0, "cw": -1.0}  # the sign of the phase: ccw turns e1 towards e2

# The rate ramp of the phase: theta' = Omega * sigma(s), s = (t - t0) / ramp, with the C3 smoothstep
# sigma(s) = 35 s^4 - 84 s^5 + 70 s^6 - 20 s^7 (sigma(0) = 0, sigma(1) = 1, sigma', sigma'', sigma'''
# zero at both ends): theta is C4, so the position is C4 (snap continuous) and starts from rest.
# RAMP_PHASE is theta's integral P(s) = 7 s^5 - 14 s^6 + 10 s^7 - 5/2 s^8 (P(1) = 1/2), low order first.
RAMP_PHASE = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 7.0, -14.0, 10.0, -2.5])


def _poly_derivatives(coef: np.ndarray, s: np.ndarray, orders: int = ORDERS) -> np.ndarray:
    """(orders, len(s)) values of the polynomial sum_k coef[k] s^k and its s-derivatives."""
    out = np.empty((orders, len(s)))
    c = np.asarray(coef, float)
    for d in range(orders):
        out[d] = np.polynomial.polynomial.polyval(s, c) if len(c) else 0.0
        c = np.polynomial.polynomial.polyder(c) if len(c) > 1 else np.zeros(0)
    return out


@dataclass(frozen=True)
class PhaseProfile:
    """The angular phase theta(t) of a periodic curve: 0 before `start`, a smooth rate ramp of
    `ramp` seconds up to Omega = 2 pi / period, constant rate, then (with `loops`) a mirror ramp
    down to rest at theta = 2 pi loops; None loops runs on for ever."""

    start: float
    period: float
    ramp: float
    loops: float | None = None

    def __post_init__(self):
        if not (self.period > 0 and self.ramp > 0 and self.start >= 0):
            raise ValueError(f"period = {self.period}, ramp = {self.ramp} must be > 0 and start = {self.start} >= 0 s")
        if self.loops is not None and not self.loops * self.period >= self.ramp:
            raise ValueError(
                f"loops = {self.loops} of period {self.period} s are shorter than the ramp {self.ramp} s "
                "(the ramps in and out each take half a ramp's phase)"
            )

    @property
    def rate(self) -> float:
        """Omega [rad/s]."""
        return 2.0 * math.pi / self.period

    @property
    def end(self) -> float:
        """When the curve comes to rest (inf without loops): the ramps cost half a ramp each."""
        return math.inf if self.loops is None else self.start + self.loops * self.period + self.ramp

    def derivatives(self, t: np.ndarray) -> np.ndarray:
        """(len(t), 5): theta [rad] and its time derivatives [rad/s^k], k = 1..4."""
        t = np.asarray(t, float).ravel()
        W, R, t0 = self.rate, self.ramp, self.start
        out = np.zeros((len(t), ORDERS))
        scale = W * R / R ** np.arange(ORDERS)  # d^k/dt^k of W R P(s) is W R P^(k)(s) / R^k
        up = (t >= t0) & (t < t0 + R)
        if up.any():
            out[up] = (_poly_derivatives(RAMP_PHASE, (t[up] - t0) / R) * scale[:, None]).T
        cruise = (t >= t0 + R) & (t < self.end - R)
        out[cruise, 0] = W * (0.5 * R + (t[cruise] - t0 - R))
        out[cruise, 1] = W
        if self.loops is not None:
            total = 2.0 * math.pi * self.loops
            down = (t >= max(self.end - R, t0 + R)) & (t < self.end)
            if down.any():  # theta = total - W R P(u), u = (end - t) / R: odd orders keep their sign
                d = _poly_derivatives(RAMP_PHASE, (self.end - t[down]) / R) * scale[:, None]
                d *= -((-1.0) ** np.arange(ORDERS))[:, None]
                d[0] += total
                out[down] = d.T
            out[t >= self.end, 0] = total
        return out


def _sine_chain(theta: np.ndarray, amplitude: float, harmonic: float, phase: float) -> np.ndarray:
    """(n, 5) time derivatives of a sin(k theta(t) + phase) by Faa di Bruno's formula."""
    th0, th1, th2, th3, th4 = theta.T
    u = harmonic * th0 + phase
    g = [amplitude * harmonic**n * np.sin(u + n * math.pi / 2) for n in range(ORDERS)]  # d^n/dtheta^n
    return np.stack(
        [
            g[0],
            g[1] * th1,
            g[2] * th1**2 + g[1] * th2,
            g[3] * th1**3 + 3 * g[2] * th1 * th2 + g[1] * th3,
            g[4] * th1**4 + 6 * g[3] * th1**2 * th2 + g[2] * (3 * th2**2 + 4 * th1 * th3) + g[1] * th4,
        ],
        axis=1,
    )


@dataclass(frozen=True)
class PeriodicCurve:
    """p_i(t) = centre_i + sum of a sin(k * sign * theta(t) + phase) over the terms of axis i (x, y, z):
    circles and figure-eights share it; `terms` holds (axis, a [m], k, phase [rad])."""

    centre: tuple
    terms: tuple
    phase: PhaseProfile
    sign: float = 1.0
    channels: tuple = AXES

    def derivatives(self, t: np.ndarray) -> np.ndarray:
        """(len(t), 3, 5): x, y, z [m] and their derivatives [m/s^k]."""
        t = np.asarray(t, float).ravel()
        theta = self.phase.derivatives(t) * self.sign
        out = np.zeros((len(t), 3, ORDERS))
        out[:, :, 0] = np.asarray(self.centre, float)
        for axis, a, k, ph in self.terms:
            out[:, axis] += _sine_chain(theta, a, k, ph)
        return out

    @property
    def end(self) -> float:
        return self.phase.end


def circle(
    centre,
    radius: float,
    period: float,
    plane: str = "xy",
    start: float = 0.0,
    loops: float | None = None,
    direction: str = "ccw",
    ramp: float | None = None,
    phase_deg: float = 0.0,
) -> PeriodicCurve:
    """A circle of `radius` about `centre` in `plane`, one turn per `period` at full speed, from
    rest at angle phase_deg (from the plane's first axis) at `start`; ramp defaults to one period."""
    if plane not in PLANES or direction not in DIRECTIONS or not radius > 0:
        raise ValueError(
            f"plane {plane!r} (allowed {', '.join(PLANES)}), direction {direction!r} "
            f"(allowed {', '.join(DIRECTIONS)}), radius {radius} (> 0 m)"
        )
    e1, e2 = PLANES[plane]
    ph = math.radians(phase_deg)
    terms = ((e1, radius, 1.0, ph + math.pi / 2), (e2, radius, 1.0, ph))  # R cos(theta + ph), R sin(theta + ph)
    return PeriodicCurve(
        tuple(map(float, centre)),
        terms,
        PhaseProfile(start, period, period if ramp is None else ramp, loops),
        DIRECTIONS[direction],
    )


def lemniscate(
    centre,
    amplitude,
    period: float,
    harmonics=(1, 2, 1),
    start: float = 0.0,
    loops: float | None = None,
    direction: str = "ccw",
    ramp: float | None = None,
) -> PeriodicCurve:
    """A figure-eight through `centre`: axis i moves amplitude[i] sin(harmonics[i] theta), one
    figure per `period`; harmonics (1, 2, 1) is Gerono's lemniscate in x-y (x = a sin theta,
    y = b sin 2 theta = 2 b sin theta cos theta) tilted by z = c sin theta. It starts from rest at
    its centre crossing; ramp defaults to one period."""
    if direction not in DIRECTIONS or len(amplitude) != 3 or len(harmonics) != 3:
        raise ValueError(f"direction {direction!r} (allowed {', '.join(DIRECTIONS)}), 3 amplitudes and 3 harmonics")
    terms = tuple((i, float(a), float(k), 0.0) for i, (a, k) in enumerate(zip(amplitude, harmonics)) if a != 0)
    return PeriodicCurve(
        tuple(map(float, centre)),
        terms,
        PhaseProfile(start, period, period if ramp is None else ramp, loops),
        DIRECTIONS[direction],
    )


# ------------------------------------------------------------------ minimum-jerk / minimum-snap splines

SPLINE_ORDER = {"minimum_jerk": 3, "minimum_snap": 4}  # r: the derivative whose integral square is least


@dataclass(frozen=True)
class Spline:
    """Piecewise polynomials of degree 2r - 1 through timed waypoints, one column per channel:
    the curve that minimises the integral of the r-th derivative squared (r = 3 jerk, 4 snap) with
    the waypoint times given, from rest to rest (derivatives 1..r-1 zero at both ends), hence
    C^(2r-2) at the interior waypoints. Before the first waypoint and after the last it holds."""

    times: np.ndarray  # (M + 1,)
    coef: np.ndarray  # (M, 2r, channels): in the local time s = (t - t_i) / h_i, low order first
    channels: tuple = AXES

    @classmethod
    def through(cls, times, values, kind: str = "minimum_snap", channels: tuple = AXES) -> Spline:
        """The spline of `kind` through values (M + 1, channels) at strictly increasing times."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.linalg import spsolve

        r = SPLINE_ORDER[kind]
        t = np.asarray(times, float)
        w = np.asarray(values, float).reshape(len(t), -1)
        if len(t) < 2 or not np.all(np.diff(t) > 0):
            raise ValueError("a spline needs at least 2 waypoints at strictly increasing times")
        M, nc = len(t) - 1, 2 * r
        h = np.diff(t)
        k = np.arange(nc)
        # d-th s-derivative of s^k at s = 1 is k!/(k-d)! and at s = 0 it is d! for k = d
        fall = np.array([[math.perm(int(kk), d) for kk in k] for d in range(nc)], float)
        rows, cols, vals, rhs = [], [], [], []

        def row(entries, b):
            i = len(rhs)
            for c, v in entries:
                rows.append(i), cols.append(c), vals.append(v)
            rhs.append(b)

        for i in range(M):  # each segment interpolates its two waypoints
            row([(i * nc, 1.0)], w[i])
            row([(i * nc + kk, 1.0) for kk in k], w[i + 1])
        zero = np.zeros(w.shape[1])
        for d in range(1, r):  # from rest and to rest (scaled by h^d: s-derivatives)
            row([(d, fall[d, d])], zero)
            row([((M - 1) * nc + kk, fall[d, kk]) for kk in k[d:]], zero)
        for i in range(M - 1):  # interior joins: t-derivatives 1..2r-2 continuous
            for d in range(1, 2 * r - 1):
                a, b = (h[i + 1] / h[i]) ** d, 1.0  # row times h_{i+1}^d: h^-d on each side
                row([(i * nc + kk, a * fall[d, kk]) for kk in k[d:]] + [((i + 1) * nc + d, -b * fall[d, d])], zero)
        A = coo_matrix((vals, (rows, cols)), shape=(M * nc, M * nc)).tocsc()
        c = spsolve(A, np.asarray(rhs))
        c = np.asarray(c).reshape(M, nc, -1) if w.shape[1] > 1 else np.asarray(c).reshape(M, nc, 1)
        if not np.all(np.isfinite(c)):
            raise ValueError("the spline's linear system is singular: waypoint times too close together?")
        return cls(t, c, tuple(channels))

    @property
    def order(self) -> int:
        return self.coef.shape[1] // 2

    @property
    def end(self) -> float:
        return float(self.times[-1])

    def derivatives(self, t: np.ndarray) -> np.ndarray:
        """(len(t), channels, 5): values and t-derivatives, right-continuous at the waypoints."""
        t = np.asarray(t, float).ravel()
        nch = self.coef.shape[2]
        out = np.zeros((len(t), nch, ORDERS))
        out[:, :, 0] = np.where((t < self.times[0])[:, None], self.coef[0, 0], self.coef[-1].sum(axis=0))
        inside = (t >= self.times[0]) & (t < self.times[-1])
        if not inside.any():
            return out
        ti = t[inside]
        seg = np.clip(np.searchsorted(self.times, ti, side="right") - 1, 0, len(self.times) - 2)
        h = self.times[seg + 1] - self.times[seg]
        s = (ti - self.times[seg]) / h
        c = self.coef[seg]  # (n, 2r, channels)
        nc = c.shape[1]
        vals = np.zeros((len(ti), nch, ORDERS))
        for d in range(ORDERS):  # Horner on the d-th derivative's coefficients
            if d < nc:
                kk = np.arange(d, nc)
                fac = np.array([math.perm(int(q), d) for q in kk], float)
                cd = c[:, d:, :] * fac[None, :, None]
                acc = np.zeros((len(ti), nch))
                for j in range(cd.shape[1] - 1, -1, -1):
                    acc = acc * s[:, None] + cd[:, j, :]
                vals[:, :, d] = acc / h[:, None] ** d
        out[inside] = vals
        return out

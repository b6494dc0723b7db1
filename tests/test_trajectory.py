"""controller.trajectory: analytic derivatives against finite differences, continuity at the joins,
the geometry of each shape and the optimality of the minimum-jerk and minimum-snap splines."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.trajectory import PhaseProfile, Spline, circle, lemniscate

WAYPOINT_TIMES = [0.5, 2.0, 5.0, 5.8, 9.0]  # uneven intervals on purpose
WAYPOINTS = [[0.0, 0.0, 10.0], [3.0, 1.0, 10.0], [1.0, 4.0, 12.0], [-2.0, 3.0, 11.0], [0.0, 0.0, 10.0]]

SHAPES = {
    "circle_xy": circle([1.0, -2.0, 10.0], 5.5, 7.0, loops=3, start=1.0),
    "circle_yz_cw": circle([0.0, 0.0, 10.0], 2.0, 3.0, plane="yz", direction="cw", ramp=1.5, phase_deg=40.0),
    "eight": lemniscate([0.0, 0.0, 10.0], [5.0, 2.5, 2.0], 10.0, loops=2, ramp=4.0),
    "minimum_jerk": Spline.through(WAYPOINT_TIMES, WAYPOINTS, "minimum_jerk"),
    "minimum_snap": Spline.through(WAYPOINT_TIMES, WAYPOINTS, "minimum_snap"),
}


def joins(shape) -> np.ndarray:
    """Where a shape is made of pieces (its derivatives beyond the guaranteed ones may jump)."""
    if isinstance(shape, Spline):
        return shape.times
    p = shape.phase
    return np.array([p.start, p.start + p.ramp, p.end - p.ramp, p.end])


@pytest.mark.parametrize("name", SHAPES)
def test_derivatives_match_finite_differences(name):
    """Order k+1 is the central difference of order k (h = 1e-4 s) at points away from the joins."""
    shape = SHAPES[name]
    end = shape.end if math.isfinite(shape.end) else 25.0
    t = np.random.default_rng(3).uniform(0.0, end + 1.0, 400)
    t = t[np.min(np.abs(t[:, None] - joins(shape)[None, :]), axis=1) > 1e-3]
    h = 1e-4
    D, Dp, Dm = (shape.derivatives(t + dt) for dt in (0.0, h, -h))
    fd = (Dp[..., :4] - Dm[..., :4]) / (2 * h)
    scale = np.abs(D).max(axis=(0, 1))  # per order
    err = np.abs(fd - D[..., 1:]).max(axis=(0, 1))
    assert np.all(err <= 1e-6 * (1.0 + scale[1:])), (err, scale)
    assert np.all(scale[1:] > 0)  # a test that could not fail if a shape did not move


@pytest.mark.parametrize("name", SHAPES)
def test_continuity_at_joins(name):
    """Circles and eights are C4 everywhere (the C3 rate ramp); minimum-jerk is C4 and minimum-snap
    C6 at interior waypoints, and both start and stop at rest: C2 (jerk) or C3 (snap) at the ends."""
    shape = SHAPES[name]
    j = joins(shape)
    j = j[np.isfinite(j)]
    before, at = shape.derivatives(j - 1e-9), shape.derivatives(j)
    scale = np.abs(shape.derivatives(np.linspace(0, j[-1] + 1, 2001))).max(axis=(0, 1))
    jump = np.abs(at - before).max(axis=1) / (1.0 + scale)  # (joins, orders)
    if isinstance(shape, Spline):
        interior, ends = jump[1:-1], jump[[0, -1]]
        assert np.all(interior <= 1e-6), interior  # orders 0..4 all continuous inside
        kept = {3: 3, 4: 4}[shape.order]  # orders continuous at the ends
        assert np.all(ends[:, :kept] <= 1e-6), ends
        assert np.all(np.abs(at[[0, -1], :, 1 : shape.order]) <= 1e-9)  # from rest, to rest
        assert np.any(ends[:, kept:] > 1e-3)  # the next order does jump: the ends are checked
    else:
        assert np.all(jump <= 1e-6), jump


def test_spline_interpolates_and_holds():
    for kind in ("minimum_jerk", "minimum_snap"):
        s = SHAPES[kind]
        assert np.allclose(s.derivatives(np.array(WAYPOINT_TIMES))[:, :, 0], WAYPOINTS, atol=1e-12)
        outside = s.derivatives(np.array([0.0, 0.4, 9.0, 20.0]))
        assert np.allclose(outside[:2, :, 0], WAYPOINTS[0]) and np.allclose(outside[2:, :, 0], WAYPOINTS[-1])
        assert np.all(outside[:, :, 1:] == 0)


def _gauss(a: float, b: float, n: int = 24):
    x, w = np.polynomial.legendre.leggauss(n)
    return 0.5 * (b - a) * x + 0.5 * (a + b), 0.5 * (b - a) * w


@pytest.mark.parametrize("kind, r", [("minimum_jerk", 3), ("minimum_snap", 4)])
def test_spline_is_the_minimiser(kind, r):
    """First-order optimality of the integral of the r-th derivative squared: it is orthogonal to
    the r-th derivative of every admissible perturbation (zero at the waypoints, zero derivatives
    1..r-1 at the ends). A bump across interior waypoint i moves its velocity: only the right
    continuity at the joins passes this."""
    s = SHAPES[kind]
    T = s.times
    P = np.polynomial.Polynomial
    for i in range(1, len(T) - 1):
        a, ti, c = T[i - 1], T[i], T[i + 1]
        delta = P([-ti, 1.0]) * (P([-a, 1.0]) * P([c, -1.0])) ** r  # (t - ti) ((t - a)(c - t))^r
        dr = delta.deriv(r)
        inner, nd, nx = np.zeros(3), 0.0, np.zeros(3)
        for lo, hi in ((a, ti), (ti, c)):
            tq, wq = _gauss(lo, hi)
            xr = s.derivatives(tq)[:, :, r]  # (n, 3)
            inner += wq @ (xr * dr(tq)[:, None])
            nd, nx = nd + wq @ dr(tq) ** 2, nx + wq @ xr**2
        assert np.all(np.abs(inner) <= 1e-9 * np.sqrt(nd * nx)), (i, inner, np.sqrt(nd * nx))
    # a perturbation that breaks rest at the start raises the cost of a rest-to-rest curve: not admissible,
    # so the minimiser is not orthogonal to it (the test above can tell a wrong spline)
    other = Spline.through(T, np.asarray(WAYPOINTS), "minimum_jerk" if r == 4 else "minimum_snap")
    tq, wq = _gauss(T[0], T[1])
    diff = other.derivatives(tq)[:, :, r] - s.derivatives(tq)[:, :, r]
    assert np.abs(diff).max() > 1e-3


def test_circle_geometry_and_start():
    c = SHAPES["circle_xy"]
    t = np.linspace(0.0, 35.0, 3501)
    D = c.derivatives(t)
    rad = np.hypot(D[:, 0, 0] - 1.0, D[:, 1, 0] + 2.0)
    assert np.allclose(rad, 5.5) and np.allclose(D[:, 2, 0], 10.0) and np.all(D[:, 2, 1:] == 0)
    W = 2 * math.pi / 7.0
    cruise = (t > 1.0 + 7.0 + 0.1) & (t < c.end - 7.0 - 0.1)
    assert np.allclose(np.linalg.norm(D[cruise, :, 2], axis=1), 5.5 * W**2)  # centripetal R Omega^2
    assert np.allclose(np.linalg.norm(D[cruise, :, 1], axis=1), 5.5 * W)
    rest = (t <= 1.0) | (t >= c.end)
    assert np.allclose(D[rest, :, 0], [6.5, -2.0, 10.0]) and np.all(np.abs(D[rest, :, 1:]) < 1e-12)
    assert c.end == pytest.approx(1.0 + 3 * 7.0 + 7.0)
    # the ramp keeps the acceleration demand within the cruise's centripetal one (bounded start)
    assert np.linalg.norm(D[:, :, 2], axis=1).max() <= 5.5 * W**2 * (1 + 1e-9)
    cw = SHAPES["circle_yz_cw"].derivatives(np.linspace(0.5, 9.0, 50))  # cw in y-z: turns from z to y
    spin = cw[:, 1, 0] * cw[:, 2, 1] - (cw[:, 2, 0] - 10.0) * cw[:, 1, 1]
    assert np.all(cw[:, 0] == 0) and np.all(spin < 0)
    start = SHAPES["circle_yz_cw"].derivatives(np.zeros(1))[0, :, 0]
    assert np.allclose(start, [0.0, 2 * math.cos(math.radians(40)), 10 + 2 * math.sin(math.radians(40))])


def test_eight_amplitudes():
    e = lemniscate([0.0, 0.0, 10.0], [5.0, 2.5, 2.0], 10.0, ramp=4.0)
    D = e.derivatives(np.linspace(0.0, 60.0, 60001))
    assert np.allclose(np.abs(D[:, :, 0] - [0.0, 0.0, 10.0]).max(axis=0), [5.0, 2.5, 2.0], atol=1e-4)
    assert np.allclose(D[0, :, 0], [0.0, 0.0, 10.0])  # starts from rest at its centre crossing
    tilt = np.degrees(np.arctan2(np.hypot(D[:, 0, 2], D[:, 1, 2]), 9.81 + D[:, 2, 2]))
    assert 24.0 < tilt.max() < 25.0  # the demand the 30 deg scenarios fly


def test_phase_profile_rejects():
    with pytest.raises(ValueError, match="ramp"):
        PhaseProfile(0.0, 2.0, 5.0, loops=1)
    with pytest.raises(ValueError):
        PhaseProfile(0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="increasing"):
        Spline.through([0.0, 1.0, 1.0], [[0, 0, 0]] * 3)

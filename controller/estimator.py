"""State and disturbance estimator: a steady-state Kalman filter on the hover model augmented
with six constant accelerations (controller.offset_free.augment).

A plain linear filter, so it can be exported as is: with s = xi_a - x_eq_a in the frame turned
by the measured psi (controller.offset_free.yaw_frame on the x-y pairs),

    s(k) = A_L s(k-1) + B_L (u(k-1) - u_eq) + L (y(k) - x_eq)        (predict, then correct)
    A_L = (I - L C) A,  B_L = (I - L C) B,  C = [I_12 0]

with L the steady-state gain from the discrete Riccati equation. The estimate is stored in
the inertial frame and turned into the current yaw frame and back at each update; the state
order is AUGMENTED_NAMES (12 plant states, then d_x_dd, d_y_dd, d_z_dd, d_phi_dd, d_theta_dd,
d_psi_dd)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy.linalg import solve_discrete_are

from controller.measurement import check_measurement
from controller.model import LinearModel
from controller.offset_free import AUGMENTED_NAMES, YAW_PAIRS, augment, to_virtual

# per-signal standard deviations, in the order of STATE_NAMES
DEFAULT_MEASUREMENT_STD = (0.01, 0.01, 0.01, 0.01, 0.01, 0.01,
                           math.radians(0.1), math.radians(0.1), math.radians(0.1), math.radians(0.1),
                           math.radians(0.1), math.radians(0.1))


@dataclass(frozen=True)
class EstimatorConfig:
    """Noise covariances of the Kalman filter (diagonal, as standard deviations).

    measurement_std: per measured state (12) in SI units (what the sensors deliver);
    process_std: per plant state and step (12) for unmodelled effects;
    disturbance_std: per step random walk of the six disturbances (6) [m/s^2, rad/s^2],
    which sets how fast a new disturbance is picked up."""
    measurement_std: Sequence[float] = DEFAULT_MEASUREMENT_STD
    process_std: Sequence[float] = (1e-4, 1e-3, 1e-4, 1e-3, 1e-4, 1e-3, 1e-4, 1e-3, 1e-4, 1e-3, 1e-4, 1e-3)
    disturbance_std: Sequence[float] = (0.02, 0.02, 0.02, 0.02, 0.02, 0.02)

    def validated(self) -> "EstimatorConfig":
        for name, size in (("measurement_std", 12), ("process_std", 12), ("disturbance_std", 6)):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (size,) or not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise ValueError(f"EstimatorConfig.{name} = {getattr(self, name)!r}: "
                                 f"expected {size} finite standard deviations > 0")
        return self


class KalmanDisturbanceEstimator:
    """Steady-state Kalman filter of [xi; d]; `update(y, u_prev)` returns the estimate (18,)."""

    names = AUGMENTED_NAMES

    def __init__(self, lin: LinearModel, config: EstimatorConfig | None = None, virtual_input: bool = False):
        """virtual_input: predict with nu = to_virtual(u_prev) (the loop's MPC works on nu too),
        so that the estimator's and the MPC's models agree and d holds only what both miss."""
        self.config = cfg = (config or EstimatorConfig()).validated()
        self.omega_h = float(lin.u_eq[0]) if virtual_input else None
        self.model = lin_a = augment(lin)
        n_a, m = lin_a.B.shape
        n = lin.A.shape[0]
        self.A, self.B = lin_a.A, lin_a.B
        self.C = np.hstack([np.eye(n), np.zeros((n, n_a - n))])
        self.Q = np.diag(np.concatenate([cfg.process_std, cfg.disturbance_std]) ** 2)
        self.R = np.diag(np.asarray(cfg.measurement_std, float) ** 2)
        # steady-state prediction covariance P = A P A' - A P C'(C P C' + R)^-1 C P A' + Q
        P = solve_discrete_are(self.A.T, self.C.T, self.Q, self.R)
        self.P = P
        self.L = P @ self.C.T @ np.linalg.inv(self.C @ P @ self.C.T + self.R)   # filter gain
        ILC = np.eye(n_a) - self.L @ self.C
        self.A_L, self.B_L = ILC @ self.A, ILC @ self.B
        if np.max(np.abs(np.linalg.eigvals(self.A_L))) >= 1.0:
            raise ValueError("KalmanDisturbanceEstimator: the filter is not stable (check the covariances)")
        # one matvec per update: s = W @ [s; du; y - x_eq]
        self._W = np.ascontiguousarray(np.hstack([self.A_L, self.B_L, self.L]))
        self.x_eq, self.u_eq = lin_a.x_eq, lin_a.u_eq
        self.n, self.n_a, self.m = n, n_a, m
        self._v = np.zeros(n_a + m + n)
        self._x_eq_list = lin_a.x_eq[:n].tolist()
        self._u_eq_list = lin_a.u_eq.tolist()
        from controller.loop_native import KalmanStep   # `update` in C (ctrl_src/loop.c)
        from controller.native import NativeUnavailable

        try:
            self._native = KalmanStep(self._W, self.x_eq, self.u_eq, n, [q for pr in YAW_PAIRS for q in pr], 10,
                                      self.omega_h)
            self._s = self._native.s                 # the filter's state, shared with the C step
        except NativeUnavailable as exc:             # no compiler or cache: the same filter in Python
            from controller.native import fall_back

            fall_back("the Kalman filter runs its Python update (slower, same results)", exc)
            self._native = None
            self._s = np.zeros(n_a)
        self.reset()

    def reset(self, y0: np.ndarray | None = None) -> None:
        """Start from the measurement y0 (or hover) with no disturbance."""
        self._s[:] = 0.0
        if y0 is not None:
            check_measurement(y0, "KalmanDisturbanceEstimator.reset")
            self._s[:self.n] = np.asarray(y0, float) - self.x_eq[:self.n]

    @property
    def estimate(self) -> np.ndarray:
        """[xi_hat; d_hat] (18,) absolute, inertial frame (copy)."""
        return self._s + self.x_eq

    def update(self, y: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """One filter step with the measurement y (12,) and the command applied since the last
        update u_prev (4,) [rad/s]; returns the estimate (18,) absolute, inertial frame.
        The step runs in C (kf_update); `update_python` is the same in Python (and runs where the C
        library cannot be built). A measurement that is not finite or beyond its plausible bound
        (controller.measurement) raises ImplausibleMeasurement, the estimate unchanged."""
        check_measurement(y, "KalmanDisturbanceEstimator.update")
        k = self._native
        if k is None:
            return self.update_python(y, u_prev)
        k.y[:] = y
        k.u[:] = u_prev
        k()
        return k.x.copy()

    def update_python(self, y: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """`update` in Python, the reference the C step is tested against.
        (Plain floats for the few rotations and the input map: cheaper than numpy on 2-vectors.)"""
        n, n_a, m = self.n, self.n_a, self.m
        yl = y.tolist()
        psi = yl[10]
        c, s = math.cos(psi), math.sin(psi)
        sl = self._s.tolist()
        for k, e in enumerate(self._x_eq_list):
            yl[k] -= e
        for i, j in YAW_PAIRS:                 # into the frame turned by the measured psi
            a, b = sl[i], sl[j]
            sl[i], sl[j] = c * a + s * b, -s * a + c * b
            if j < n:
                a, b = yl[i], yl[j]
                yl[i], yl[j] = c * a + s * b, -s * a + c * b
        ul = u_prev.tolist() if isinstance(u_prev, np.ndarray) else [float(q) for q in u_prev]
        if self.omega_h is None:
            dul = [q - e for q, e in zip(ul, self._u_eq_list)]
        else:                                  # to_virtual, minus u_eq
            h = self.omega_h
            dul = [(q * q + h * h) / (2.0 * h) - e for q, e in zip(ul, self._u_eq_list)]
        v = self._v
        v[:n_a] = sl
        v[n_a:n_a + m] = dul
        v[n_a + m:] = yl
        st = self._s
        np.dot(self._W, v, out=st)
        a0, b0, a1, b1, a2, b2 = st[0], st[2], st[1], st[3], st[12], st[13]
        st[0], st[2] = c * a0 - s * b0, s * a0 + c * b0      # back to the inertial frame (YAW_PAIRS)
        st[1], st[3] = c * a1 - s * b1, s * a1 + c * b1
        st[12], st[13] = c * a2 - s * b2, s * a2 + c * b2
        return st + self.x_eq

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
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from controller.measurement import check_measurement
from controller.model import LinearModel
from controller.offset_free import AUGMENTED_NAMES, YAW_PAIRS, augment

# per-signal standard deviations, in the order of STATE_NAMES
DEFAULT_MEASUREMENT_STD = (
    0.01,
    0.01,
    0.01,
    0.01,
    0.01,
    0.01,
    math.radians(0.1),
    math.radians(0.1),
    math.radians(0.1),
    math.radians(0.1),
    math.radians(0.1),
    math.radians(0.1),
)


# The allowed standard deviations, found by measurement (scratch/est_box.py: the corners of this
# box and 2,160 log-uniform points inside it, per entry, at tau_s = 1e-4 ... 1 s on three
# vehicles): the Riccati equation solves and the filter is stable at every one. Outside,
# process_std = 1e6 leaves no finite solution, disturbance_std below 1e-13 an unstable filter
# (its variance underflows), and ratios like process 100 : disturbance 1e-6 fail at small tau_s.
STD_RANGES = {"measurement_std": (1e-5, 100.0), "process_std": (1e-8, 10.0), "disturbance_std": (1e-5, 100.0)}
STD_SIZES = {"measurement_std": 12, "process_std": 12, "disturbance_std": 6}


def _residual(A, C, Q, R, P) -> float:
    """Relative residual of the filter's Riccati equation at P."""
    S = C @ P @ C.T + R
    res = A @ P @ A.T - A @ P @ C.T @ np.linalg.solve(S, C @ P @ A.T) + Q - P
    return float(np.linalg.norm(res) / max(np.linalg.norm(P), 1e-300))


def _doubling(A, C, Q, R, max_iter: int = 100) -> np.ndarray | None:
    """The same equation by the structure-preserving doubling iteration (on the dual control
    form A', C'): A_k+1 = A_k W^-1 A_k, G_k+1 = G_k + A_k W^-1 G_k A_k', H_k+1 = H_k + A_k' H_k W^-1 A_k,
    W = I + G_k H_k, from A', C' R^-1 C, Q; H_k converges quadratically to P. None if it does not."""
    n = A.shape[0]
    Ak, Gk, Hk = A.T.copy(), C.T @ np.linalg.solve(R, C), Q.copy()
    eye = np.eye(n)
    with np.errstate(all="ignore"):
        for _ in range(max_iter):
            try:
                W = eye + Gk @ Hk
                WiA, WiG = np.linalg.solve(W, Ak), np.linalg.solve(W, Gk)
            except np.linalg.LinAlgError:
                return None
            H_next = Hk + Ak.T @ Hk @ WiA
            Gk = Gk + Ak @ WiG @ Ak.T
            Ak = Ak @ WiA
            H_next = 0.5 * (H_next + H_next.T)
            if not np.all(np.isfinite(H_next)):
                return None
            if np.linalg.norm(H_next - Hk, 1) <= 1e-14 * np.linalg.norm(H_next, 1):
                return H_next
            Hk = H_next
    return None


def filter_riccati(A: np.ndarray, C: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The steady-state prediction covariance P = A P A' - A P C'(C P C' + R)^-1 C P A' + Q.
    SciPy's solver with balancing, else without, else the doubling iteration: SciPy's Schur
    reordering fails on some well-posed cases (3 of 6,048 filters of the measured box, where
    one of the other two always worked). ValueError when none gives an accurate finite solution."""
    from scipy.linalg import solve_discrete_are  # SciPy only where a filter is built (not to parse a scenario)

    for balanced in (True, False):
        try:
            with np.errstate(invalid="ignore", over="ignore"):  # failures raise; their warnings say nothing more
                P = solve_discrete_are(A.T, C.T, Q, R, balanced=balanced)
        except (np.linalg.LinAlgError, ValueError):
            continue
        if np.all(np.isfinite(P)):
            return P
    P = _doubling(A, C, Q, R)
    if P is not None and _residual(A, C, Q, R, P) < 1e-8:
        return P
    raise ValueError(
        "KalmanDisturbanceEstimator: the filter's Riccati equation has no finite solution with "
        "these covariances (EstimatorConfig.measurement_std, process_std, disturbance_std)"
    )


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

    def validated(self) -> EstimatorConfig:
        for name, size in STD_SIZES.items():
            lo, hi = STD_RANGES[name]
            try:
                v = np.asarray(getattr(self, name), dtype=float)
            except (TypeError, ValueError):
                v = None
            if v is None or v.shape != (size,) or not np.all(np.isfinite(v)):
                raise ValueError(
                    f"EstimatorConfig.{name} = {getattr(self, name)!r}: "
                    f"expected {size} finite standard deviations in [{lo:g}, {hi:g}]"
                )
            out = np.flatnonzero((v < lo) | (v > hi))
            if out.size:
                raise ValueError(
                    f"EstimatorConfig.{name}[{out[0]}] = {v[out[0]]:g} is out of range [{lo:g}, {hi:g}] "
                    "(outside it the filter's Riccati equation fails or the filter is not stable)"
                )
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
        P = filter_riccati(self.A, self.C, self.Q, self.R)
        self.P = P
        self.L = P @ self.C.T @ np.linalg.inv(self.C @ P @ self.C.T + self.R)  # filter gain
        ILC = np.eye(n_a) - self.L @ self.C
        self.A_L, self.B_L = ILC @ self.A, ILC @ self.B
        if np.max(np.abs(np.linalg.eigvals(self.A_L))) >= 1.0:
            raise ValueError(
                "KalmanDisturbanceEstimator: the filter is not stable with these covariances "
                "(EstimatorConfig.measurement_std, process_std, disturbance_std)"
            )
        # one matvec per update: s = W @ [s; du; y - x_eq]
        self._W = np.ascontiguousarray(np.hstack([self.A_L, self.B_L, self.L]))
        self.x_eq, self.u_eq = lin_a.x_eq, lin_a.u_eq
        self.n, self.n_a, self.m = n, n_a, m
        self._v = np.zeros(n_a + m + n)
        self._x_eq_list = lin_a.x_eq[:n].tolist()
        self._u_eq_list = lin_a.u_eq.tolist()
        from controller.loop_native import KalmanStep  # `update` in C (ctrl_src/loop.c)
        from controller.native import NativeUnavailable

        try:
            self._native = KalmanStep(
                self._W, self.x_eq, self.u_eq, n, [q for pr in YAW_PAIRS for q in pr], 10, self.omega_h
            )
            self._s = self._native.s  # the filter's state, shared with the C step
        except NativeUnavailable as exc:  # no compiler or cache: the same filter in Python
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
            self._s[: self.n] = np.asarray(y0, float) - self.x_eq[: self.n]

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
        for i, j in YAW_PAIRS:  # into the frame turned by the measured psi
            a, b = sl[i], sl[j]
            sl[i], sl[j] = c * a + s * b, -s * a + c * b
            if j < n:
                a, b = yl[i], yl[j]
                yl[i], yl[j] = c * a + s * b, -s * a + c * b
        ul = u_prev.tolist() if isinstance(u_prev, np.ndarray) else [float(q) for q in u_prev]
        if self.omega_h is None:
            dul = [q - e for q, e in zip(ul, self._u_eq_list)]
        else:  # to_virtual, minus u_eq
            h = self.omega_h
            dul = [(q * q + h * h) / (2.0 * h) - e for q, e in zip(ul, self._u_eq_list)]
        v = self._v
        v[:n_a] = sl
        v[n_a : n_a + m] = dul
        v[n_a + m :] = yl
        st = self._s
        np.dot(self._W, v, out=st)
        a0, b0, a1, b1, a2, b2 = st[0], st[2], st[1], st[3], st[12], st[13]
        st[0], st[2] = c * a0 - s * b0, s * a0 + c * b0  # back to the inertial frame (YAW_PAIRS)
        st[1], st[3] = c * a1 - s * b1, s * a1 + c * b1
        st[12], st[13] = c * a2 - s * b2, s * a2 + c * b2
        return st + self.x_eq

"""The prediction model of `prediction = "ltv"`: one sample of the nonlinear model of eq. (1) with the
offset-free disturbance accelerations, integrated by RK4 with the inputs held (zero-order hold),
and its exact Jacobians with respect to state and input (the discrete linearisation along a
trajectory, the time-varying counterpart of eq. 2).

CasADi builds both from QuadrotorModel.f, the same equations as the plant; the IPOPT check in the
tests and the real-time iteration use the same discrete map, so they solve the same problem."""
from __future__ import annotations

import numpy as np

from controller.model import N_DISTURBANCES, N_INPUTS, N_STATES, QuadrotorModel
from controller.offset_free import DISTURBANCE_STATES

N_DIST = len(DISTURBANCE_STATES)
# RK4 sub-steps per sample: one sample of 50 ms with 2 sub-steps is within 2e-7 m, 3e-7 rad of
# the plant's 1 ms RK4 along a 30 deg circle (scratch measurement, README "Predictions")
DEFAULT_SUBSTEPS = 2


def rk4_functions(model: QuadrotorModel, tau_s: float, substeps: int = DEFAULT_SUBSTEPS):
    """CasADi functions F(x, u, d) -> x_next and FJ(x, u, d) -> (x_next, A, B), A = dF/dx (12 x 12),
    B = dF/du (12 x 4): RK4 over tau_s in `substeps` equal steps, u held, d the six constant
    accelerations on x_dd, y_dd, z_dd, phi_dd, theta_dd, psi_dd (controller.offset_free)."""
    import casadi as ca

    if not (isinstance(substeps, int) and substeps >= 1):
        raise ValueError(f"substeps = {substeps!r} must be an integer >= 1")
    x = ca.SX.sym("x", N_STATES)
    u = ca.SX.sym("u", N_INPUTS)
    d = ca.SX.sym("d", N_DIST)
    Bd = np.zeros((N_STATES, N_DIST))
    Bd[list(DISTURBANCE_STATES), np.arange(N_DIST)] = 1.0
    zero = ca.DM.zeros(N_DISTURBANCES)

    def f(xx):
        return model.f(xx, u, zero) + ca.DM(Bd) @ d

    h = tau_s / substeps
    xn = x
    for _ in range(substeps):
        k1 = f(xn)
        k2 = f(xn + 0.5 * h * k1)
        k3 = f(xn + 0.5 * h * k2)
        k4 = f(xn + h * k3)
        xn = xn + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    F = ca.Function("F", [x, u, d], [xn], ["x", "u", "d"], ["x_next"])
    FJ = ca.Function("FJ", [x, u, d], [xn, ca.jacobian(xn, x), ca.jacobian(xn, u)],
                     ["x", "u", "d"], ["x_next", "A", "B"])
    return F, FJ


class DiscreteModel:
    """F and its Jacobians, vectorised over a horizon: `rollout` simulates N samples from x0
    with the inputs U (N, 4); `jacobians` gives A (N, 12, 12), B (N, 12, 4) along states X."""

    def __init__(self, model: QuadrotorModel, tau_s: float, substeps: int = DEFAULT_SUBSTEPS):
        self.model, self.tau_s, self.substeps = model, float(tau_s), substeps
        self.F, self.FJ = rk4_functions(model, tau_s, substeps)
        self._acc: dict = {}
        self._map: dict = {}

    def rollout(self, x0: np.ndarray, U: np.ndarray, d: np.ndarray) -> np.ndarray:
        """States x(1..N) (N, 12) from x0 under the inputs U (N, 4) and the disturbance d (6)."""
        N = U.shape[0]
        if N not in self._acc:
            self._acc[N] = self.F.mapaccum(N)
        X = self._acc[N](x0, U.T, np.tile(np.asarray(d, float)[:, None], (1, N)))
        return np.asarray(X).T

    def jacobians(self, X: np.ndarray, U: np.ndarray, d: np.ndarray):
        """x_next (N, 12), A (N, 12, 12) and B (N, 12, 4) at the points (X[i], U[i])."""
        N = U.shape[0]
        if N not in self._map:
            self._map[N] = self.FJ.map(N)
        xn, A, B = self._map[N](X.T, U.T, np.tile(np.asarray(d, float)[:, None], (1, N)))
        A = np.asarray(A).reshape(N_STATES, N, N_STATES).transpose(1, 0, 2)
        B = np.asarray(B).reshape(N_STATES, N, N_INPUTS).transpose(1, 0, 2)
        return np.asarray(xn).T, A, B

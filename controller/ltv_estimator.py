"""The offset-free estimator of prediction = "ltv": the steady-state Kalman filter's gain
(controller.estimator, designed on the hover model with six constant disturbances) with its
prediction made by the LTV MPC's own nonlinear discrete model instead of the hover model:

    x_pred = F(x_hat, u_prev, d_hat)  (controller.ltv_model: RK4 of eq. 1 with d),  d_pred = d_hat
    [x_hat; d_hat] = [x_pred; d_pred] + L (y - x_pred)   (L applied in the frame turned by psi)

The hover filter reads the tilt-dependent part of eq. (1) (thrust along a tilted axis, the Euler
rates' coupling) as disturbances: on the packaged step30 d_hat reached 3 m/s^2 and 8 rad/s^2, and
the parametrized LTV MPC, which predicts with d_hat on top of the nonlinear model, tracked the
eight at 0.85 m RMS instead of 0.030 m. With the same model in both, d_hat holds only what the
model misses (0 on both there)."""

from __future__ import annotations

import math

import numpy as np

from controller.estimator import EstimatorConfig, KalmanDisturbanceEstimator
from controller.ltv_model import DEFAULT_SUBSTEPS, DiscreteModel
from controller.model import LinearModel, QuadrotorModel
from controller.offset_free import YAW_PAIRS


class NonlinearDisturbanceEstimator:
    """`update(y, u_prev)` -> [xi_hat; d_hat] (18,), absolute, inertial frame (KalmanDisturbanceEstimator's
    interface)."""

    def __init__(
        self,
        model: QuadrotorModel,
        lin: LinearModel,
        config: EstimatorConfig | None = None,
        substeps: int = DEFAULT_SUBSTEPS,
    ):
        self.kf = KalmanDisturbanceEstimator(lin, config, virtual_input=False)  # the gain and the names
        self.names, self.config = self.kf.names, self.kf.config
        self.L = self.kf.L
        self.dm = DiscreteModel(model, lin.tau_s, substeps)
        self._step = None
        try:
            from controller.ltv_native import CompiledLinearisation

            self._c = CompiledLinearisation(1, self.dm.p, lin.tau_s, substeps, 1)
        except Exception:  # no compiler: CasADi's virtual machine (same model)
            self._c = None
        self.reset()

    def reset(self, y0: np.ndarray | None = None) -> None:
        self._x = np.zeros(18)
        if y0 is None:
            self._x[4] = 10.0
        else:
            self._x[:12] = y0

    @property
    def estimate(self) -> np.ndarray:
        return self._x.copy()

    def _predict(self, x: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        if self._c is not None:
            self._c.linearise(x[None, :], u[None, :], d, jacobians=False)
            return self._c.Fx[0].copy()
        return self.dm.step(x, u, d)

    def update(self, y: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """One filter step with the measurement y (12,) and the command applied since u_prev (4,)."""
        x, d = self._x[:12], self._x[12:]
        xp = self._predict(x, np.asarray(u_prev, float), d)
        e = np.zeros(12)
        e[:] = np.asarray(y, float) - xp
        psi = float(y[10])
        c, s = math.cos(psi), math.sin(psi)
        for i, j in YAW_PAIRS[:2]:  # the innovation into the frame turned by psi
            e[i], e[j] = c * e[i] + s * e[j], -s * e[i] + c * e[j]
        k = self.L @ e
        for i, j in YAW_PAIRS:  # the correction back into the inertial frame
            k[i], k[j] = c * k[i] - s * k[j], s * k[i] + c * k[j]
        self._x[:12] = xp + k[:12]
        self._x[12:] = d + k[12:]
        return self._x.copy()

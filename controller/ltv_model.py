"""The prediction model of `prediction = "ltv"`: one sample of the nonlinear model of eq. (1) with the
offset-free disturbance accelerations, integrated by RK4 with the inputs held (zero-order hold),
and its exact Jacobians with respect to state and input (the discrete linearisation along a
trajectory, the time-varying counterpart of eq. 2).

The equations are eq. (1) in the Newton-Euler form the plant integrates (fmu_src/model.c: body
rates nu = W eta_dot, I nu_dot = tau - nu x I nu - gyroscopic term, eta_dd = W^-1 (nu_dot -
W_dot eta_dot)), written in CasADi with the parameters as an input; tests check it against
QuadrotorModel.f (the Euler-Lagrange form) to rounding. This CasADi map is the reference: the
controller runs its C twin (ctrl_src/ltv_model.c, hand-written, the Jacobians carried through the
RK4 stages in forward mode), held to it to rounding by the tests (4e-15 on A, B at random points).
The IPOPT check in the tests and the real-time iteration use the same discrete map, so they solve
the same problem."""

from __future__ import annotations

from dataclasses import fields

import numpy as np

from controller.model import N_INPUTS, N_STATES, QuadrotorModel, QuadrotorParameters
from controller.offset_free import DISTURBANCE_STATES

N_DIST = len(DISTURBANCE_STATES)
# the functions' parameter vector: QuadrotorParameters' physical fields, in their order (ltv_model.h's too)
PARAMETERS = tuple(f.name for f in fields(QuadrotorParameters) if f.name != "omega_max")
# RK4 sub-steps per sample. Measured one sample (50 ms) from perturbed states along the figure-eight
# against 50 RK4 steps of 1 ms (the plant's): 1 sub-step is within 4e-7 m, 3e-5 m/s, 5e-6 rad,
# 1.1e-4 rad/s; 2 within 3.5e-8 m, 7e-6 rad/s at 2.5x the cost; the explicit midpoint rule (half
# RK4's cost) is 1.7e-2 rad/s off. One sub-step in ctrl_src/ltv_model.c: F ~0.25 us, with its
# Jacobians (13 directions) ~1.4 us; the parametrized MPC's 9 directions ~0.9 us per point.
DEFAULT_SUBSTEPS = 1


def parameter_vector(p: QuadrotorParameters) -> np.ndarray:
    """The parameters in the order of PARAMETERS (the generated functions' input p)."""
    return np.array([getattr(p, k) for k in PARAMETERS], dtype=float)


def dynamics(x, w, d, p):
    """x_dot = f(x, w) + B_d d of eq. (1) on CasADi symbols; p indexable in the order of PARAMETERS."""
    import casadi as ca

    q = {k: p[i] for i, k in enumerate(PARAMETERS)}
    m, l, b, dr, g, Jr = q["m"], q["l"], q["b"], q["d"], q["g"], q["Jr"]
    Ixx, Iyy, Izz = q["Ixx"], q["Iyy"], q["Izz"]
    Ax, Ay, Az = q["A_x"], q["A_y"], q["A_z"]
    w2 = w * w
    T = b * (w2[0] + w2[1] + w2[2] + w2[3])
    tau0 = l * b * (w2[3] - w2[1])
    tau1 = l * b * (w2[2] - w2[0])
    tau2 = dr * (-w2[0] + w2[1] - w2[2] + w2[3])
    Om = w[0] - w[1] + w[2] - w[3]
    phi, th, psi = x[6], x[8], x[10]
    dphi, dth, dpsi = x[7], x[9], x[11]
    sph, cph, sth, cth, sps, cps = ca.sin(phi), ca.cos(phi), ca.sin(th), ca.cos(th), ca.sin(psi), ca.cos(psi)
    ax = (T * (cph * sth * cps + sph * sps) - Ax * x[1]) / m + d[0]
    ay = (T * (cph * sth * sps - sph * cps) - Ay * x[3]) / m + d[1]
    az = (T * cph * cth - Az * x[5]) / m - g + d[2]
    nu0 = dphi - sth * dpsi  # body rates nu = W eta_dot
    nu1 = cph * dth + sph * cth * dpsi
    nu2 = -sph * dth + cph * cth * dpsi
    wd0 = -cth * dth * dpsi  # W_dot eta_dot
    wd1 = -sph * dphi * dth + (cph * cth * dphi - sph * sth * dth) * dpsi
    wd2 = -cph * dphi * dth + (-sph * cth * dphi - cph * sth * dth) * dpsi
    r0 = tau0 - (Izz - Iyy) * nu1 * nu2 - Jr * Om * nu1  # I nu_dot = tau - nu x I nu - gyro
    r1 = tau1 - (Ixx - Izz) * nu2 * nu0 + Jr * Om * nu0
    r2 = tau2 - (Iyy - Ixx) * nu0 * nu1
    n0, n1, n2 = r0 / Ixx - wd0, r1 / Iyy - wd1, r2 / Izz - wd2
    ddpsi = (sph * n1 + cph * n2) / cth  # eta_dd = W^-1 (nu_dot - W_dot eta_dot)
    ddth = cph * n1 - sph * n2
    ddphi = n0 + sth * ddpsi
    return ca.vertcat(x[1], ax, x[3], ay, x[5], az, dphi, ddphi + d[3], dth, ddth + d[4], dpsi, ddpsi + d[5])


def rk4_functions(substeps: int = DEFAULT_SUBSTEPS):
    """CasADi functions F(x, u, d, p, tau) -> x_next and FJ(...) -> (x_next, A, B), A = dF/dx
    (12 x 12), B = dF/du (12 x 4): RK4 over tau in `substeps` equal steps with u held, d the six
    constant accelerations on x_dd .. psi_dd (controller.offset_free), p as PARAMETERS."""
    import casadi as ca

    if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
        raise ValueError(f"substeps = {substeps!r} must be an integer >= 1")
    x = ca.SX.sym("x", N_STATES)
    u = ca.SX.sym("u", N_INPUTS)
    d = ca.SX.sym("d", N_DIST)
    p = ca.SX.sym("p", len(PARAMETERS))
    tau = ca.SX.sym("tau")
    h = tau / int(substeps)
    xn = x
    for _ in range(int(substeps)):
        k1 = dynamics(xn, u, d, p)
        k2 = dynamics(xn + 0.5 * h * k1, u, d, p)
        k3 = dynamics(xn + 0.5 * h * k2, u, d, p)
        k4 = dynamics(xn + h * k3, u, d, p)
        xn = xn + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    args, names = [x, u, d, p, tau], ["x", "u", "d", "p", "tau"]
    F = ca.Function("ltv_F", args, [xn], names, ["x_next"], {"cse": True})
    FJ = ca.Function(
        "ltv_FJ",
        args,
        [xn, ca.densify(ca.jacobian(xn, x)), ca.densify(ca.jacobian(xn, u))],
        names,
        ["x_next", "A", "B"],
        {"cse": True},
    )
    return F, FJ


class DiscreteModel:
    """F and its Jacobians for one parameter set and tau_s, vectorised over a horizon in Python
    (CasADi's virtual machine: the reference the C path, controller.ltv_native, is tested against,
    and the fallback without a compiler): `rollout` simulates N samples, `jacobians` gives A (N, 12,
    12), B (N, 12, 4)."""

    def __init__(self, model: QuadrotorModel, tau_s: float, substeps: int = DEFAULT_SUBSTEPS):
        self.model, self.tau_s, self.substeps = model, float(tau_s), int(substeps)
        self.p = parameter_vector(model.params)
        self.F, self.FJ = rk4_functions(substeps)
        self._acc: dict = {}
        self._map: dict = {}

    def step(self, x: np.ndarray, u: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """One sample x_next (12,) from x under u held."""
        d = np.zeros(N_DIST) if d is None else d
        return np.asarray(self.F(x, u, d, self.p, self.tau_s)).ravel()

    def rollout(self, x0: np.ndarray, U: np.ndarray, d: np.ndarray) -> np.ndarray:
        """States x(1..N) (N, 12) from x0 under the inputs U (N, 4) and the disturbance d (6)."""
        N = U.shape[0]
        if N not in self._acc:
            import casadi as ca

            x, u = ca.SX.sym("x", N_STATES), ca.SX.sym("u", N_INPUTS)
            dd, p, tau = ca.SX.sym("d", N_DIST), ca.SX.sym("p", len(PARAMETERS)), ca.SX.sym("tau")
            one = ca.Function("one", [x, u, dd, p, tau], [self.F(x, u, dd, p, tau)])
            self._acc[N] = one.mapaccum("roll", N, [0], [0])
        X = self._acc[N](
            x0,
            U.T,
            np.tile(np.asarray(d, float)[:, None], (1, N)),
            np.tile(self.p[:, None], (1, N)),
            np.full((1, N), self.tau_s),
        )
        return np.asarray(X).T

    def jacobians(self, X: np.ndarray, U: np.ndarray, d: np.ndarray):
        """x_next (N, 12), A (N, 12, 12) and B (N, 12, 4) at the points (X[i], U[i])."""
        N = U.shape[0]
        if N not in self._map:
            self._map[N] = self.FJ.map(N)
        xn, A, B = self._map[N](
            X.T,
            U.T,
            np.tile(np.asarray(d, float)[:, None], (1, N)),
            np.tile(self.p[:, None], (1, N)),
            np.full((1, N), self.tau_s),
        )
        A = np.asarray(A).reshape(N_STATES, N, N_STATES).transpose(1, 0, 2)
        B = np.asarray(B).reshape(N_STATES, N, N_INPUTS).transpose(1, 0, 2)
        return np.asarray(xn).T, A, B

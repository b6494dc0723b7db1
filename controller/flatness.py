"""Differential flatness of the quadrotor of eq. (1): from a reference's position and yaw with their
time derivatives (up to snap), the 12 states and the 4 rotor speeds that fly it exactly on the
nonlinear model, optionally under the offset-free model's constant disturbance accelerations.

The chain (all in CasADi, so that the same expressions are evaluated for a whole run at once
and differentiated with respect to the disturbances):
- thrust vector  T z_B = m (a - d_xyz + g e_z) + diag(A_x, A_y, A_z) v   (translation of eq. 1);
- attitude from its direction and psi in the model's Z-Y-X Euler angles: in the frame turned by
  psi, T (c_phi s_theta, -s_phi, c_phi c_theta) is that vector;
- Euler rates and accelerations as exact time derivatives of those angles (the jerk and the snap
  enter through them);
- body torques tau = I nu_dot + nu x I nu + gyroscopic term, nu = W(eta) eta_dot, with the
  model's Euler accelerations reduced by d_phi, d_theta, d_psi;
- rotor speeds through the inverse of the "+" mixer; the gyroscopic term depends on the rotor
  speeds' alternating sum, found by Newton's method on that one scalar.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.model import N_INPUTS, N_STATES, QuadrotorParameters

N_JET = 5  # derivative orders 0..4: value, velocity, acceleration, jerk, snap
N_CHANNELS = 4  # x, y, z, psi
N_DIST = 6  # the offset-free disturbances (controller.offset_free.DISTURBANCE_NAMES)
NEWTON_STEPS = 4  # on the rotors' alternating sum (quadratic: 1e-16 after 3 from the Jr = 0 guess)


@dataclass(frozen=True)
class Feedforward:
    """States x (n, 12), rotor speeds u (n, 4) [rad/s] and squared speeds w2 (n, 4) that fly the
    reference exactly, and the states' time derivative along it xdot (n, 12) (= f(x, u));
    `dx_dd`, `du_dd` (n, 12, 6), (n, 4, 6): their derivatives with respect to the offset-free
    disturbances (None when not asked for)."""

    x: np.ndarray
    u: np.ndarray
    w2: np.ndarray
    xdot: np.ndarray
    dx_dd: np.ndarray | None = None
    du_dd: np.ndarray | None = None

    def check(self, params: QuadrotorParameters, t: np.ndarray | None = None) -> None:
        """ValueError when the reference needs a rotor speed outside [0, omega_max] (a thrust or
        torque the vehicle cannot give), naming the first time."""
        bad = np.flatnonzero(~(np.all(self.w2 >= 0, axis=1) & np.all(self.u <= params.omega_max, axis=1)))
        if bad.size:
            k = int(bad[0])
            when = f"t = {t[k]:g} s" if t is not None else f"point {k}"
            raise ValueError(
                f"the reference cannot be flown at {when}: it needs rotor speeds^2 "
                f"{np.round(self.w2[k], 1).tolist()} (allowed 0 .. omega_max^2 = "
                f"{params.omega_max**2:g})"
            )


def _function(p: QuadrotorParameters):
    """CasADi function (jet (4 x 5), d (6)) -> (x (12), u (4), w2 (4))."""
    import casadi as ca

    jet = ca.SX.sym("jet", N_CHANNELS, N_JET)
    d = ca.SX.sym("d", N_DIST)
    # X: every derivative that appears in the angles and their first derivative; Xd: its time derivative
    X = ca.vec(jet[:, : N_JET - 1])
    Xd = ca.vec(jet[:, 1:])

    def dt(e):
        """Exact time derivative of an expression of X along the reference."""
        return ca.jtimes(e, X, Xd)

    pos, vel, acc = jet[:3, 0], jet[:3, 1], jet[:3, 2]
    psi = jet[3, 0]
    drag = ca.vertcat(p.A_x, p.A_y, p.A_z)
    t = p.m * (acc - d[:3] + ca.vertcat(0, 0, p.g)) + drag * vel  # T z_B, translation of eq. (1)
    c, s = ca.cos(psi), ca.sin(psi)
    a_ = c * t[0] + s * t[1]  # T c_phi s_theta
    b_ = -s * t[0] + c * t[1]  # -T s_phi
    c_ = t[2]  # T c_phi c_theta
    phi = ca.atan2(-b_, ca.sqrt(a_ * a_ + c_ * c_))
    theta = ca.atan2(a_, c_)
    T = ca.sqrt(ca.sumsqr(t))
    eta = ca.vertcat(phi, theta, psi)
    eta_d = dt(eta)
    eta_dd = dt(eta_d)
    sph, cph, sth, cth = ca.sin(phi), ca.cos(phi), ca.sin(theta), ca.cos(theta)
    W = ca.vertcat(ca.horzcat(1, 0, -sth), ca.horzcat(0, cph, sph * cth), ca.horzcat(0, -sph, cph * cth))
    nu = W @ eta_d  # body rates
    # the model's Euler accelerations are the reference's less the disturbance: nu_dot less W d
    nu_d = dt(nu) - W @ d[3:]
    Iv = ca.vertcat(p.Ixx, p.Iyy, p.Izz)
    tau0 = Iv * nu_d + ca.cross(nu, Iv * nu)
    gyro = p.Jr * ca.vertcat(nu[1], -nu[0], 0)  # tau = tau0 + Om gyro (the model's -Jr Om (nu x e_z))
    lb = p.l * p.b
    # [T, tau_phi, tau_theta, tau_psi] = M w2, "+" configuration (model._dynamics)
    Mmix = ca.DM([[p.b, p.b, p.b, p.b], [0, -lb, 0, lb], [-lb, 0, lb, 0], [-p.d, p.d, -p.d, p.d]])
    Minv = ca.inv(Mmix)
    sgn = ca.DM([1, -1, 1, -1])

    def w2_of(Om):
        return Minv @ ca.vertcat(T, tau0 + Om * gyro)

    Om = ca.dot(sgn, ca.sqrt(ca.fmax(w2_of(0), 0)))
    for _ in range(NEWTON_STEPS):  # Om = sum s_i sqrt(w2_i(Om)): Newton on the scalar
        w2 = ca.fmax(w2_of(Om), 1e-300)
        r = Om - ca.dot(sgn, ca.sqrt(w2))
        dr = 1 - ca.dot(sgn, (Minv @ ca.vertcat(0, gyro)) / (2 * ca.sqrt(w2)))
        Om = Om - r / dr
    w2 = w2_of(Om)
    u = ca.sqrt(ca.fmax(w2, 0))
    x = ca.vertcat(pos[0], vel[0], pos[1], vel[1], pos[2], vel[2], phi, eta_d[0], theta, eta_d[1], psi, eta_d[2])
    xdot = ca.vertcat(
        vel[0], acc[0], vel[1], acc[1], vel[2], acc[2], eta_d[0], eta_dd[0], eta_d[1], eta_dd[1], eta_d[2], eta_dd[2]
    )
    return ca.Function("flatness", [jet, d], [x, u, w2, xdot], ["jet", "d"], ["x", "u", "w2", "xdot"])


class Flatness:
    """The flatness map of one parameter set, vectorised over the points of a reference."""

    def __init__(self, params: QuadrotorParameters):
        import casadi as ca

        self.params = params
        self.f = _function(params)
        jet, d = ca.SX.sym("jet", N_CHANNELS, N_JET), ca.SX.sym("d", N_DIST)
        x, u, _, _ = self.f(jet, d)
        self._jac = ca.Function("flatness_dd", [jet, d], [ca.jacobian(x, d), ca.jacobian(u, d)])
        self._maps: dict = {}

    def _mapped(self, fn, n: int):
        key = (id(fn), n)
        if key not in self._maps:
            self._maps[key] = fn.map(n)
        return self._maps[key]

    def __call__(self, jets: np.ndarray, d: np.ndarray | None = None, sensitivities: bool = False) -> Feedforward:
        """jets (n, 4, 5): x, y, z, psi and their derivatives 0..4 per point; d (6,) constant
        disturbance accelerations (default 0). With `sensitivities`, also d(x, u)/dd per point."""
        jets = np.asarray(jets, float)
        if jets.ndim != 3 or jets.shape[1:] != (N_CHANNELS, N_JET):
            raise ValueError(
                f"jets has shape {jets.shape}: expected (n, {N_CHANNELS}, {N_JET}) "
                "(x, y, z, psi; derivative orders 0..4)"
            )
        n = jets.shape[0]
        dd = np.zeros(N_DIST) if d is None else np.asarray(d, float).reshape(N_DIST)
        J = jets.transpose(1, 0, 2).reshape(N_CHANNELS, n * N_JET)  # points side by side
        D = np.tile(dd[:, None], (1, n))
        # row-major copies (CasADi's results are column-major): a horizon's window is then one block
        x, u, w2, xdot = (np.ascontiguousarray(np.asarray(v).T) for v in self._mapped(self.f, n)(J, D))
        dx = du = None
        if sensitivities:
            jx, ju = self._mapped(self._jac, n)(J, D)
            dx = np.ascontiguousarray(np.asarray(jx).reshape(N_STATES, n, N_DIST).transpose(1, 0, 2))
            du = np.ascontiguousarray(np.asarray(ju).reshape(N_INPUTS, n, N_DIST).transpose(1, 0, 2))
        return Feedforward(x=x, u=u, w2=w2, xdot=xdot, dx_dd=dx, du_dd=du)


def hover_jets(y_ref: np.ndarray) -> np.ndarray:
    """(n, 4, 5) jets of references held still at y_ref (n, 4): no derivatives (steps, holds)."""
    y = np.atleast_2d(np.asarray(y_ref, float))
    jets = np.zeros((y.shape[0], N_CHANNELS, N_JET))
    jets[:, :, 0] = y
    return jets

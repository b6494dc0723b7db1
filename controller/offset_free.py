"""Offset-free pieces around the paper's MPC: the constant-disturbance model, the exact
steady-state input target, the yaw-frame transform, and a thin `step`-compatible wrapper.

The augmented state is xi_a = [xi (12, the order of STATE_NAMES); d (6)], d = constant
accelerations on x_dd, y_dd, z_dd [m/s^2] (inertial frame) and phi_dd, theta_dd, psi_dd
[rad/s^2] (body axes). A mass or inertia error, a steady wind or a torque bias all appear as
such constants; the QP predicts with them and
pays for the input away from the steady-state target u_s(d), not from hover, so a constant
disturbance leaves no steady-state error in x, y, z, psi."""

from __future__ import annotations

import math

import numpy as np

from controller.model import STATE_NAMES, LinearModel

# Six, not the four translational + yaw of the prototype: on six random flights
# (cosim.bench.robustness), a roll or pitch torque bias of 0.01 N m left the four-disturbance loop
# with a standing tilt it read as a horizontal force; the parametrized MPC peaked at up to
# 7.18 deg with four, 5.04 deg with six (docs/explanation/estimator.md, "The estimator").
DISTURBANCE_NAMES = ("d_x_dd", "d_y_dd", "d_z_dd", "d_phi_dd", "d_theta_dd", "d_psi_dd")
DISTURBANCE_UNITS = ("m/s^2", "m/s^2", "m/s^2", "rad/s^2", "rad/s^2", "rad/s^2")
DISTURBANCE_STATES = (1, 3, 5, 7, 9, 11)  # the state derivatives they add to: x_dot ... psi_dot
AUGMENTED_NAMES = STATE_NAMES + DISTURBANCE_NAMES
REGULATED = (0, 2, 4, 10)
# pairs of (x-component, y-component) that turn with the yaw frame, in the augmented order
YAW_PAIRS = ((0, 2), (1, 3), (12, 13))


def augment(lin: LinearModel) -> LinearModel:
    """xi_a(k+1) = [[A, B_d], [0, I]] xi_a(k) + [B; 0] u(k): the hover model with six constant
    disturbances, zero-order hold of the continuous model (eq. 2) with d as held inputs."""
    from scipy.linalg import expm  # on use: the paper's run never needs scipy

    n, m = lin.B.shape
    nd = len(DISTURBANCE_STATES)
    Bdc = np.zeros((n, nd))
    Bdc[list(DISTURBANCE_STATES), np.arange(nd)] = 1.0
    M = np.zeros((n + m + nd, n + m + nd))
    M[:n, :n], M[:n, n : n + m], M[:n, n + m :] = lin.Ac, lin.Bc, Bdc
    E = expm(M * lin.tau_s)
    A = np.eye(n + nd)
    A[:n, :n], A[:n, n:] = E[:n, :n], E[:n, n + m :]
    B = np.zeros((n + nd, m))
    B[:n] = E[:n, n : n + m]
    Ac = np.zeros((n + nd, n + nd))
    Ac[:n, :n], Ac[:n, n:] = lin.Ac, Bdc
    Bc = np.zeros((n + nd, m))
    Bc[:n] = lin.Bc
    return LinearModel(
        A=A,
        B=B,
        x_eq=np.concatenate([lin.x_eq, np.zeros(nd)]),
        u_eq=lin.u_eq.copy(),
        tau_s=lin.tau_s,
        Ac=Ac,
        Bc=Bc,
        params=lin.params,
    )


def input_target(lin_a: LinearModel) -> np.ndarray:
    """M (m x n_a) with u_s - u_eq = M @ (xi_a - x_eq_a): the exact steady state of the augmented
    model holding y = C_r xi at its reference under the disturbance d,
    (A - I) xi_s + B u_s + B_d d = 0, C_r xi_s = r  (only d enters u_s; r moves xi_s alone)."""
    n_a, m = lin_a.B.shape
    n = n_a - len(DISTURBANCE_NAMES)
    A, B = lin_a.A[:n, :n], lin_a.B[:n]
    Bd = lin_a.A[:n, n:]
    C_r = np.zeros((len(REGULATED), n))
    C_r[np.arange(len(REGULATED)), list(REGULATED)] = 1.0
    K = np.block([[A - np.eye(n), B], [C_r, np.zeros((len(REGULATED), m))]])
    rhs = np.vstack([-Bd, np.zeros((len(REGULATED), Bd.shape[1]))])
    sol = np.linalg.solve(K, rhs)  # K is square and regular at hover
    if not np.allclose(K @ sol, rhs, atol=1e-9):
        raise ValueError("input_target: no exact steady state for the disturbance model")
    M = np.zeros((m, n_a))
    M[:, n:] = sol[n:]
    return M


def wrap_angle(a):
    """a wrapped into [-pi, pi): the short way round (a psi error of 6.2 rad is -0.08 rad)."""
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def yaw_frame(x: np.ndarray, y_ref: np.ndarray, psi: float) -> tuple[np.ndarray, np.ndarray]:
    """Pure function: the state x (12 or 18, absolute) and reference y_ref ((4,) or (N, 4)) seen
    from the frame turned by psi about z, with the psi reference moved the short way from psi.

    The hover dynamics are invariant under a yaw rotation of x-y: in the frame turned by the
    current psi, x_dd = g theta and y_dd = -g phi hold as in the psi = 0 linearisation. Rotating
    the state and the reference by the same angle leaves the error vector's length unchanged."""
    c, s = math.cos(psi), math.sin(psi)
    xr = np.array(x, dtype=float)
    for i, j in YAW_PAIRS[: 3 if xr.shape[0] > 12 else 2]:
        xr[i], xr[j] = c * x[i] + s * x[j], -s * x[i] + c * x[j]
    yr = np.array(y_ref, dtype=float)
    rx, ry = yr[..., 0].copy(), yr[..., 1]
    yr[..., 0] = c * rx + s * ry
    yr[..., 1] = -s * rx + c * ry
    yr[..., 3] = xr[10] + wrap_angle(yr[..., 3] - xr[10])
    return xr, yr


def to_virtual(omega, omega_h: float):
    """Pure function: the virtual rotor command nu = (omega^2 + omega_h^2) / (2 omega_h) [rad/s].

    Thrust and torques are b omega^2, l b omega^2, d omega^2 per rotor: affine in nu with the
    slope 2 b omega_h of the hover linearisation, so the hover model's B is exact in nu at any
    rotor speed (in omega it overstates the torque per rad/s once the rotors slow down).
    nu = omega at hover."""
    return (np.square(omega) + omega_h * omega_h) / (2.0 * omega_h)


def from_virtual(nu, omega_h: float):
    """Pure function: the rotor speed omega = sqrt(2 omega_h nu - omega_h^2) of a virtual command."""
    return np.sqrt(np.maximum(2.0 * omega_h * np.asarray(nu, float) - omega_h * omega_h, 0.0))


# The virtual input's rate limits are the rotor's scaled by this: |d omega| = |d nu| omega_h /
# omega_mean stays inside the rotor's limits down to 0.8 omega_h and is tighter above hover.
# Measured on the paper scenario (full MPC): 0.8 keeps d omega within [-22.6, 10.9] rad/s per
# step (limits -22.7, 12.8) with |psi| <= 0.89 deg; 1.0 lets d omega reach -30.4 rad/s; 0.7
# starves the yaw (|psi| 1.21 deg).
VIRTUAL_RATE_SCALE = 0.8


def virtual_limits(
    u_min: float, u_max: float, delta_min: float, delta_max: float, omega_h: float
) -> tuple[float, float, float, float]:
    """(nu_min, nu_max, delta_nu_min, delta_nu_max) of the rotor limits for the virtual input."""
    return (
        float(to_virtual(u_min, omega_h)),
        float(to_virtual(u_max, omega_h)),
        VIRTUAL_RATE_SCALE * delta_min,
        VIRTUAL_RATE_SCALE * delta_max,
    )


TARGET_MARGIN = 5.0  # rad/s kept between the input target and the rotor limits


class LoopController:
    """`MPC.step`-compatible wrapper for the offset-free loop, in this order:
    - yaw: turn the state and reference into the frame of the state's psi (what `yaw_frame`
      computes, done here in place on preallocated buffers);
    - input_offset: for a parametrized offset-free MPC built with `u_target` (its exponentials
      shape the deviation from the input target), add the target u_s - u_eq = input_offset @
      (x - x_eq) to the first move, the target pulled back inside the rotor range if needed;
    - omega_h: the MPC works on the virtual input nu (`to_virtual`); return omega (`from_virtual`).
    The state passed in is [xi; d_hat] (18) for an augmented MPC, xi (12) otherwise."""

    def __init__(self, mpc, yaw: bool = True, input_offset: np.ndarray | None = None, omega_h: float | None = None):
        self.mpc, self.yaw, self.omega_h = mpc, yaw, omega_h
        n = mpc.lin.x_eq.shape[0]
        self._pairs = YAW_PAIRS[: 3 if n > 12 else 2]
        self.input_offset = None if input_offset is None else np.asarray(input_offset, float)
        if self.input_offset is not None:  # only the disturbance columns are non-zero
            self._Md = np.ascontiguousarray(self.input_offset[:, 12:])
            if np.any(self.input_offset[:, :12]):
                raise ValueError("input_offset: the input target depends on the disturbances only")
        self._x = np.empty(n)
        self._r = np.empty(4)
        self._t_hi = (mpc.u_max - TARGET_MARGIN - mpc.lin.u_eq).tolist()
        self._t_lo = (mpc.u_min + TARGET_MARGIN - mpc.lin.u_eq).tolist()
        from controller.loop_native import LoopStep  # the same steps in C (ctrl_src/loop.c)
        from controller.native import NativeUnavailable

        try:
            self._native = LoopStep(
                n,
                mpc.m,
                yaw,
                self._pairs,
                None if self.input_offset is None else self._Md,
                self._t_lo,
                self._t_hi,
                14,
                omega_h,
                mpc.u_min,
                mpc.u_max,
            )
        except NativeUnavailable as exc:  # no compiler or cache: `step` runs `step_python`
            from controller.native import fall_back

            fall_back("the offset-free loop runs its Python step (slower, same results)", exc)
            self._native = None
        self.reset_command()

    def __getattr__(self, name):  # config, N, n, n_variables, last, limits ...
        return getattr(self.mpc, name)

    def reset_command(self) -> None:
        self._v_prev = self.mpc.lin.u_eq.copy()  # the MPC's own input (nu or omega)
        self._u_prev = self.mpc.lin.u_eq.copy()  # the rotor speeds returned last

    def reset(self) -> None:
        self.mpc.reset()
        self.reset_command()

    @property
    def previous_command(self) -> np.ndarray:
        return self._u_prev.copy()

    def _turn(self, xi, y_ref):
        """`yaw_frame` into the preallocated buffers (plain floats: cheaper than numpy scalars)."""
        xl = xi.tolist() if isinstance(xi, np.ndarray) else [float(q) for q in xi]
        psi = xl[10]
        c, s = math.cos(psi), math.sin(psi)
        for i, j in self._pairs:
            a, b = xl[i], xl[j]
            xl[i], xl[j] = c * a + s * b, -s * a + c * b
        xr = self._x
        xr[:] = xl
        y = y_ref if isinstance(y_ref, np.ndarray) else np.asarray(y_ref, dtype=float)
        if y.shape == (4,):
            rx, ry, rz, rpsi = y.tolist()
            self._r[:] = (c * rx + s * ry, -s * rx + c * ry, rz, psi + (rpsi - psi + math.pi) % (2 * math.pi) - math.pi)
            return xr, self._r
        return xr, yaw_frame(xi, y, psi)[1]

    def _target_scale(self, du_s: np.ndarray) -> float:
        """1, or the factor that brings the input target u_s back inside [u_min, u_max] with a
        TARGET_MARGIN: a disturbance the rotors cannot hold (too heavy a plant) would otherwise
        leave the parametrized QP infeasible, since its modes decay to u_s."""
        k = 1.0
        for v, lo, hi in zip(du_s.tolist(), self._t_lo, self._t_hi):
            if v > hi:
                k = min(k, hi / v)
            elif v < lo:
                k = min(k, lo / v)
        return max(k, 0.0)

    def step(self, xi, y_ref, u_prev=None) -> np.ndarray:
        """Absolute rotor speeds [rad/s] for the (estimated) state xi and reference y_ref;
        u_prev, if given, is the rotor command applied since the last step [rad/s]."""
        nat = self._native
        if nat is None or u_prev is not None or getattr(y_ref, "shape", None) != nat.r.shape:
            return self.step_python(xi, y_ref, u_prev)
        nat.x[:] = xi  # loop_pre: yaw frame and input target (as step_python)
        nat.r[:] = y_ref
        nat.pre()
        nat.v_mpc[:] = self.mpc.step(nat.xr, nat.rr, self._v_prev)
        nat.post(self.mpc.last.fallback)  # loop_post: v = move + target, omega = from_virtual(v)
        self._v_prev = nat.v.copy()
        self._u_prev = u = nat.w.copy()
        return u

    def step_python(self, xi, y_ref, u_prev=None) -> np.ndarray:
        """`step` in Python: for a given u_prev or a reference over the horizon, where the C loop
        cannot be built, and the reference the C loop (`step`) is tested against."""
        if self.yaw:
            xi, y_ref = self._turn(xi, y_ref)
        if u_prev is None:
            vp = self._v_prev
        else:
            vp = to_virtual(np.asarray(u_prev, float), self.omega_h) if self.omega_h else u_prev
        if self.input_offset is None:
            v = self.mpc.step(xi, y_ref, vp)
        else:
            du_s = self._Md @ xi[12:]
            k = self._target_scale(du_s)
            if k < 1.0:  # the target lies outside the rotor range: aim at its edge
                if xi is not self._x:
                    self._x[:] = xi
                    xi = self._x
                xi[14:] *= k  # d_z, d_phi, d_theta, d_psi: the ones that move the rotors
                du_s = self._Md @ xi[12:]
            v = self.mpc.step(xi, y_ref, vp)
            v = v + du_s  # a new array: never write into what MPC.step returned
            if self.mpc.last.fallback:  # the QP's bounds hold the shifted move; a fallback may not
                np.clip(v, self.mpc.u_min, self.mpc.u_max, out=v)
        self._v_prev = v
        if self.omega_h:  # from_virtual on 4 floats
            h = self.omega_h
            hh = h * h
            u = np.array([math.sqrt(max(2.0 * h * q - hh, 0.0)) for q in v.tolist()])
        else:
            u = v
        self._u_prev = u
        return u

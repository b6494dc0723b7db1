"""QuadrotorModel: the nonlinear quadrotor of the paper's section 2 in CasADi, its hover
linearisation and exact zero-order-hold discretisation (eq. 2).

Written from the Euler-Lagrange equations (J(eta) eta_dd + C(eta, eta_d) eta_d = W^T tau with
C from the Lagrangian by symbolic differentiation), independently of the C plant, so that the
tests comparing the two check both. Parameters come from the FMU's modelDescription."""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace

import numpy as np

from fmu_src.variables import DISTURBANCE_NAMES, INPUT_NAMES, POSITIVE_PARAMETERS, STATE_NAMES

N_STATES = len(STATE_NAMES)  # the paper's state order, from the plant's variable table
N_INPUTS = len(INPUT_NAMES)
N_DISTURBANCES = len(DISTURBANCE_NAMES)
DERIVATIVE_RTOL = 1e-5  # LinearModel.from_fmu: FMU Jacobian against central differences, per column's scale


@dataclass(frozen=True)
class QuadrotorParameters:
    """Physical parameters (SI). Defaults are never used silently: build from the FMU."""

    m: float
    l: float
    b: float
    d: float
    Ixx: float
    Iyy: float
    Izz: float
    Jr: float
    g: float
    A_x: float = 0.0
    A_y: float = 0.0
    A_z: float = 0.0
    omega_max: float = 250.0

    @classmethod
    def from_fmu(cls, path: str | os.PathLike, overrides: Mapping[str, float] | None = None) -> QuadrotorParameters:
        """Start values of the FMU's parameters: the one source of truth for the plant."""
        from fmpy import read_model_description

        md = read_model_description(str(path))
        start = {
            v.name: float(v.start) for v in md.modelVariables if v.causality == "parameter" and v.start is not None
        }
        names = [f.name for f in fields(cls)]
        missing = [n for n in names if n not in start]
        if missing:
            raise ValueError(f"{path}: modelDescription has no parameter {missing[0]!r}")
        p = cls(**{n: start[n] for n in names})
        return p.with_overrides(overrides or {})

    def with_overrides(self, overrides: Mapping[str, float]) -> QuadrotorParameters:
        names = {f.name for f in fields(self)}
        for k in overrides:
            if k not in names:
                raise ValueError(f"unknown plant parameter {k!r} (known: {', '.join(sorted(names))})")
        p = replace(self, **{k: float(v) for k, v in overrides.items()})
        for k in (n for n in POSITIVE_PARAMETERS if n in names):
            if not getattr(p, k) > 0:
                raise ValueError(f"parameter {k} = {getattr(p, k)} must be > 0")
        return p

    @property
    def omega_hover(self) -> float:
        """Rotor speed at which the four thrusts b w^2 carry the weight m g."""
        return float(np.sqrt(self.m * self.g / (4.0 * self.b)))


def zero_order_hold(Ac: np.ndarray, Bc: np.ndarray, tau_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation of (Ac, Bc) at tau_s (eq. 2): one matrix exponential."""
    if not (np.isfinite(tau_s) and tau_s > 0):
        raise ValueError(f"tau_s = {tau_s} must be > 0 s")
    from scipy.linalg import expm  # here, not at import: a run whose linearisation is cached never loads scipy

    n, m = Bc.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = Ac, Bc
    E = expm(M * tau_s)
    return E[:n, :n], E[:n, n:]


@dataclass(frozen=True)
class LinearModel:
    """Discrete model xi(k+1) = A xi(k) + B u(k) in deviations from (x_eq, u_eq), eq. (2)."""

    A: np.ndarray
    B: np.ndarray
    x_eq: np.ndarray
    u_eq: np.ndarray
    tau_s: float
    Ac: np.ndarray
    Bc: np.ndarray
    params: QuadrotorParameters | None

    @classmethod
    def from_fmu(
        cls,
        fmu: str | os.PathLike,
        tau_s: float,
        trim: tuple | None = None,
        parameters: Mapping[str, float] | None = None,
        inputs: tuple[str, ...] | None = None,
        tol: float = 1e-9,
        check_derivatives: bool = True,
        derivative_rtol: float = DERIVATIVE_RTOL,
    ) -> LinearModel:
        """Linearise any FMU with model exchange and directional derivatives at a trim point and
        discretise it with zero-order hold (eq. 2), without knowing its equations.

        `inputs` are the manipulated inputs; None: the quadrotor's rotor inputs when the FMU has
        them all (its other inputs are disturbances), else every input of the FMU. trim =
        (x_eq, u_eq) is checked to be an equilibrium; None finds one from the FMU's start values:
        u_eq by Gauss-Newton on f(x_eq, u) = 0 with x_eq the start state (for the quadrotor:
        hover), or, for an FMU without inputs, x_eq by Newton on f(x) = 0. The FMU's directional
        derivatives are compared with central finite differences at the trim point
        (`check_derivatives`): a RuntimeWarning names the largest relative difference above
        `derivative_rtol`. `params` holds the quadrotor parameters when the FMU declares them."""
        from fmpy import read_model_description

        from controller.fmu_model import FMUModel, FMUModelError

        md = read_model_description(str(fmu))
        start = {v.name: v.start for v in md.modelVariables}
        if inputs is None:
            declared = [v.name for v in md.modelVariables if v.causality == "input"]
            inputs = INPUT_NAMES if all(n in declared for n in INPUT_NAMES) else tuple(declared)
        with FMUModel(fmu, parameters=parameters, inputs=list(inputs)) as f:
            if trim is None:
                x_eq, u_eq = _find_trim(f, start, fmu)
            else:
                x_eq, u_eq = (np.asarray(v, float) for v in trim)
                if x_eq.shape != (f.nx,) or u_eq.shape != (f.nu,):
                    raise FMUModelError(
                        f"{fmu}: trim = (x_eq, u_eq) must have {f.nx} states "
                        f"({', '.join(f.state_names)}) and {f.nu} inputs, got {x_eq.shape} and "
                        f"{u_eq.shape}"
                    )
            res = float(np.max(np.abs(f.derivatives(x_eq, u_eq)), initial=0.0))
            if not res <= tol:
                raise ValueError(
                    f"{fmu}: (x_eq, u_eq) is not an equilibrium: |f| = {res:.3g} > {tol:g}; "
                    "give trim = (x_eq, u_eq) with f = 0"
                )
            Ac, Bc = f.jacobians(x_eq, u_eq)
            if check_derivatives:
                _check_jacobians(f, x_eq, u_eq, Ac, Bc, derivative_rtol, fmu)
        A, B = zero_order_hold(Ac, Bc, tau_s)
        try:
            params = QuadrotorParameters.from_fmu(
                fmu, {k: v for k, v in (parameters or {}).items() if k in QuadrotorParameters.__dataclass_fields__}
            )
        except ValueError:
            params = None  # not a quadrotor FMU
        return cls(A=A, B=B, x_eq=x_eq, u_eq=u_eq, tau_s=float(tau_s), Ac=Ac, Bc=Bc, params=params)


def _find_trim(f, start: Mapping, fmu) -> tuple[np.ndarray, np.ndarray]:
    """An equilibrium from the FMU's start values: Gauss-Newton on the inputs, or on the states
    of an FMU without inputs (quadratic near the solution; a clear error where it finds none)."""
    x = np.array([float(start.get(n) or 0.0) for n in f.state_names])
    u = np.array([float(start.get(n) or 0.0) for n in f.input_names])
    on_inputs = f.nu > 0
    for _ in range(50):
        r = f.derivatives(x, u)
        if np.max(np.abs(r), initial=0.0) <= 1e-13:
            return x, u
        Ac, Bc = f.jacobians(x, u)
        step = np.linalg.lstsq(Bc if on_inputs else Ac, r, rcond=None)[0]
        if on_inputs:
            u = u - step
        else:
            x = x - step
        if not np.all(np.isfinite(np.r_[x, u])):
            break
    r = f.derivatives(x, u)
    if np.max(np.abs(r), initial=0.0) <= 1e-9:
        return x, u
    what = "inputs " + ", ".join(f.input_names) if on_inputs else "states (the FMU has no inputs)"
    raise ValueError(
        f"{fmu}: no equilibrium found from the FMU's start values by solving for its {what}: "
        f"|f| = {np.max(np.abs(r)):.3g}; give trim = (x_eq, u_eq) with f(x_eq, u_eq) = 0"
    )


def _check_jacobians(f, x: np.ndarray, u: np.ndarray, Ac: np.ndarray, Bc: np.ndarray, rtol: float, fmu) -> None:
    """Warn when the FMU's directional derivatives differ from central differences of its own f."""
    import warnings

    z = np.r_[x, u]
    J = np.hstack([Ac, Bc])
    worst, where = 0.0, None
    for j in range(z.size):
        h = 1e-6 * max(1.0, abs(z[j]))
        zp, zm = z.copy(), z.copy()
        zp[j] += h
        zm[j] -= h
        col = (f.derivatives(zp[: f.nx], zp[f.nx :]) - f.derivatives(zm[: f.nx], zm[f.nx :])) / (2 * h)
        scale = max(float(np.max(np.abs(col), initial=0.0)), float(np.max(np.abs(J[:, j]), initial=0.0)), 1e-12)
        err = np.abs(J[:, j] - col) / scale
        i = int(np.argmax(err)) if err.size else 0
        if err.size and err[i] > worst:
            worst, where = float(err[i]), (i, j)
    if worst > rtol and where is not None:
        names = [*f.state_names, *f.input_names]
        i, j = where
        warnings.warn(
            f"{fmu}: the FMU's directional derivatives differ from central finite differences at the "
            f"trim point by up to {worst:.3g} (relative; d der({f.state_names[i]}) / d {names[j]}), above "
            f"derivative_rtol = {rtol:g}: its Jacobian may be wrong (check_derivatives=False skips this)",
            RuntimeWarning,
            stacklevel=3,
        )


def _dynamics(p: QuadrotorParameters):
    """The CasADi function f(xi, omega, dist) -> xi_dot of eq. (1)."""
    import casadi as ca

    x = ca.SX.sym("xi", N_STATES)
    w = ca.SX.sym("omega", N_INPUTS)
    dist = ca.SX.sym("dist", N_DISTURBANCES)
    phi, theta, psi = x[6], x[8], x[10]
    eta = ca.vertcat(phi, theta, psi)
    eta_d = ca.vertcat(x[7], x[9], x[11])
    w2 = w**2
    T = p.b * ca.sum1(w2)
    tau = (
        ca.vertcat(p.l * p.b * (w2[3] - w2[1]), p.l * p.b * (w2[2] - w2[0]), p.d * (-w2[0] + w2[1] - w2[2] + w2[3]))
        + dist[3:6]
    )
    sph, cph, sth, cth = ca.sin(phi), ca.cos(phi), ca.sin(theta), ca.cos(theta)
    sps, cps = ca.sin(psi), ca.cos(psi)
    # translation, inertial frame
    acc = (
        ca.vertcat(
            T * (cph * sth * cps + sph * sps) - p.A_x * x[1],
            T * (cph * sth * sps - sph * cps) - p.A_y * x[3],
            T * cph * cth - p.A_z * x[5],
        )
        / p.m
        + dist[0:3] / p.m
        - ca.vertcat(0, 0, p.g)
    )
    # rotation: Lagrangian of T_rot = 1/2 eta_d^T J eta_d, J = W^T I W
    W = ca.vertcat(ca.horzcat(1, 0, -sth), ca.horzcat(0, cph, sph * cth), ca.horzcat(0, -sph, cph * cth))
    I = ca.diag(ca.vertcat(p.Ixx, p.Iyy, p.Izz))
    J = W.T @ I @ W
    # C(eta, eta_d) eta_d = J_dot eta_d - 1/2 d(eta_d^T J eta_d)/d eta
    C_eta_d = ca.jacobian(J @ eta_d, eta) @ eta_d - 0.5 * ca.gradient(eta_d.T @ J @ eta_d, eta)
    nu = W @ eta_d
    Om = w[0] - w[1] + w[2] - w[3]
    tau_gyro = ca.vertcat(-p.Jr * Om * nu[1], p.Jr * Om * nu[0], 0)
    eta_dd = ca.solve(J, W.T @ (tau + tau_gyro) - C_eta_d)
    xdot = ca.vertcat(x[1], acc[0], x[3], acc[1], x[5], acc[2], x[7], eta_dd[0], x[9], eta_dd[1], x[11], eta_dd[2])
    return ca.Function("f", [x, w, dist], [xdot], ["xi", "omega", "dist"], ["xi_dot"])


class QuadrotorModel:
    """The nonlinear model xi_dot = f(xi, u) of eq. (1), with linearisation and discretisation."""

    def __init__(self, params: QuadrotorParameters):
        self.params = params
        self._f = self._jacobians = None  # CasADi functions, made (and CasADi loaded) on first use

    @property
    def f(self):
        """The CasADi function f(xi, omega, dist) -> xi_dot of eq. (1)."""
        if self._f is None:
            self._f = _dynamics(self.params)
        return self._f

    @property
    def _jac(self):
        if self._jacobians is None:
            import casadi as ca

            f = self.f  # made first, as before the laziness: the same expressions
            x, u = ca.SX.sym("x", N_STATES), ca.SX.sym("u", N_INPUTS)
            fx = f(x, u, ca.DM.zeros(N_DISTURBANCES))
            self._jacobians = ca.Function("f_jacobians", [x, u], [ca.jacobian(fx, x), ca.jacobian(fx, u)])
        return self._jacobians

    @classmethod
    def from_fmu(cls, path: str | os.PathLike, overrides: Mapping[str, float] | None = None) -> QuadrotorModel:
        """Build the model from the plant FMU's parameters (optionally overridden)."""
        return cls(QuadrotorParameters.from_fmu(path, overrides))

    def derivatives(self, xi: np.ndarray, u: np.ndarray, dist: np.ndarray | None = None) -> np.ndarray:
        """f(xi, u, dist) as numpy; xi (12,) or (n, 12) with u (4,) or (n, 4)."""
        xi, u = np.asarray(xi, float), np.asarray(u, float)
        d = np.zeros(N_DISTURBANCES) if dist is None else np.asarray(dist, float)
        if xi.ndim == 1:
            return np.asarray(self.f(xi, u, d)).ravel()
        n = xi.shape[0]
        fm = self.f.map(n)
        return np.asarray(fm(xi.T, u.T, np.tile(d.reshape(-1, 1), (1, n)))).T

    def equilibrium(self, z: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
        """Hover at altitude z (the paper's operating point): all other states 0, rotors at omega_hover."""
        x_eq = np.zeros(N_STATES)
        x_eq[4] = z
        return x_eq, np.full(N_INPUTS, self.params.omega_hover)

    def linearize(
        self, x_eq: np.ndarray | None = None, u_eq: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Continuous Jacobians (df/dxi, df/du) at (x_eq, u_eq), hover by default."""
        if x_eq is None or u_eq is None:
            xe, ue = self.equilibrium()
            x_eq = xe if x_eq is None else x_eq
            u_eq = ue if u_eq is None else u_eq
        A, B = self._jac(np.asarray(x_eq, float), np.asarray(u_eq, float))
        return np.asarray(A), np.asarray(B)

    def discretize(self, tau_s: float, x_eq: np.ndarray | None = None, u_eq: np.ndarray | None = None) -> LinearModel:
        """Exact zero-order hold of the linearisation at (x_eq, u_eq) with sampling time tau_s (eq. 2)."""
        if not (np.isfinite(tau_s) and tau_s > 0):
            raise ValueError(f"tau_s = {tau_s} must be > 0 s")
        xe, ue = self.equilibrium()
        x_eq = xe if x_eq is None else np.asarray(x_eq, float)
        u_eq = ue if u_eq is None else np.asarray(u_eq, float)
        f0 = self.derivatives(x_eq, u_eq)
        if np.max(np.abs(f0)) > 1e-9:
            raise ValueError(
                f"(x_eq, u_eq) is not an equilibrium: |f(x_eq, u_eq)| = {np.max(np.abs(f0)):.3g}; "
                "the prediction model of eq. (2) needs f = 0 there"
            )
        Ac, Bc = self.linearize(x_eq, u_eq)
        A, B = zero_order_hold(Ac, Bc, tau_s)
        return LinearModel(A=A, B=B, x_eq=x_eq, u_eq=u_eq, tau_s=float(tau_s), Ac=Ac, Bc=Bc, params=self.params)

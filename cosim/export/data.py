"""The configured MPC, its estimator and its loop as C data: the QP the controller FMU solves
(first-move rows, limits, the least-distance form), the fused Kalman update, the offset-free and
yaw-frame wrapper. Everything is generated from the QPData's shapes, never fixed sizes."""

import dataclasses
from dataclasses import dataclass

import numpy as np

from controller import MPC
from controller.solvers.native_solver import (
    LeastDistanceForm,
)


class ExportError(ValueError):
    """The scenario or controller cannot be exported (the message names the field)."""


@dataclass
class ControllerData:
    """The constant arrays the C controller needs; rows are [finite simple bounds; A], unit-scaled
    in w = R z (H = R'R), so that row j reads lo_j <= M_j w <= hi_j."""

    nz: int
    nx: int
    nu: int
    nref: int
    N: int
    n_slack: int
    n_dyn: int
    x_eq: np.ndarray
    u_eq: np.ndarray
    Rinv: np.ndarray
    M: np.ndarray
    c_lo: np.ndarray
    c_hi: np.ndarray
    dc_lo: np.ndarray  # d c / d angle limit [per rad]
    dc_hi: np.ndarray
    has_lo: np.ndarray
    has_hi: np.ndarray
    G: np.ndarray  # the distinct rows of G over the first n_dyn rows, n_gu x (nx + nu)
    G_row: np.ndarray  # which of them each of the n_dyn rows uses
    F_x: np.ndarray  # f's map of [dxi; u(k-1) - u_eq] (the input-rate weight's part, or zeros)
    F_r: np.ndarray  # the reference columns of Fd summed over the horizon (held reference)
    f_c: np.ndarray
    to_moves: np.ndarray
    row_src: np.ndarray  # index into [z bounds; A rows] of each row (tests map QPs through it)
    row_scale: np.ndarray


def _angle_derivative(mpc: MPC) -> tuple[np.ndarray, np.ndarray]:
    """How c_lo, c_hi move with the angle limit: only the angle rows' finite sides do, by -1 and
    +1 per rad (eqs. 14-15: -lim - C_c x_eq <= C_c dxi <= lim - C_c x_eq)."""
    qp = mpc.qp_every_target
    d_lo, d_hi = np.zeros(qp.A.shape[0]), np.zeros(qp.A.shape[0])
    rows = np.zeros(qp.A.shape[0], dtype=bool)
    rows[qp.angle_rows] = True
    rate = np.zeros(qp.A.shape[0])  # per rad of angle limit: the speed rows g T or 0
    if qp.output_of_row is None:
        rate[qp.angle_rows] = 1.0
    else:
        rate[: qp.output_of_row.size] = mpc.output_limit_rate[qp.output_of_row]
    d_lo[rows & np.isfinite(qp.c_lo)] = -rate[rows & np.isfinite(qp.c_lo)]
    d_hi[rows & np.isfinite(qp.c_hi)] = rate[rows & np.isfinite(qp.c_hi)]
    return d_lo, d_hi


def controller_data(mpc: MPC) -> ControllerData:
    """The exported form of the QP MPC.step solves (exact at every state: the C side has no
    second QP to fall back on when an input target leaves the range a row reduction assumed)."""
    qp = mpc.qp_every_target
    nz, m, N = qp.H.shape[0], mpc.m, mpc.N
    nx = qp.G.shape[1] - m
    nref = (qp.Fd.shape[1] - nx) // N
    if nx + N * nref != qp.Fd.shape[1]:
        raise ExportError(f"Fd has {qp.Fd.shape[1]} columns: expected {nx} states + horizon {N} x references")
    form = LeastDistanceForm.of(qp)  # the rows qp.c solves: unit rows in w = R z
    bound_rows = np.flatnonzero(np.isfinite(qp.z_lb) | np.isfinite(qp.z_ub))
    G_full = np.vstack([np.zeros((len(bound_rows), qp.G.shape[1])), qp.G])
    dlo, dhi = _angle_derivative(mpc)
    dlo_full = np.concatenate([np.zeros(len(bound_rows)), dlo])
    dhi_full = np.concatenate([np.zeros(len(bound_rows)), dhi])
    keep, scale = form.keep, form.scale
    if np.any(~keep & np.any(G_full != 0, axis=1)):
        raise ExportError("a constraint row without variables depends on the state")
    G = G_full[keep] * scale[:, None]
    nzrow = np.flatnonzero(np.any(G != 0, axis=1))
    n_dyn = int(nzrow[-1]) + 1 if len(nzrow) else 0
    F_x = np.hstack([qp.Fd[:, :nx], np.zeros((nz, m)) if qp.Fu is None else qp.Fu])  # f's map of [dxi; du_prev]
    F_r = qp.Fd[:, nx:].reshape(nz, N, nref).sum(axis=1)
    G_u, G_row = np.unique(G[:n_dyn], axis=0, return_inverse=True)
    return ControllerData(
        nz=nz,
        nx=nx,
        nu=m,
        nref=nref,
        N=N,
        n_slack=qp.n_slack - qp.kept_slacks,
        n_dyn=n_dyn,
        x_eq=np.concatenate([np.asarray(mpc.lin.x_eq, float), np.zeros(nx - len(mpc.lin.x_eq))]),
        u_eq=np.asarray(mpc.lin.u_eq, float),
        Rinv=form.Rinv,
        M=form.M,
        c_lo=form.c_lo,
        c_hi=form.c_hi,
        dc_lo=dlo_full[keep] * scale,
        dc_hi=dhi_full[keep] * scale,
        has_lo=form.has_lo.astype(np.uint8),
        has_hi=form.has_hi.astype(np.uint8),
        G=G_u,
        G_row=np.ravel(G_row),
        F_x=F_x,
        F_r=F_r,
        f_c=qp.f_c,
        to_moves=qp.to_moves,
        row_src=form.src,
        row_scale=scale,
    )


def _c_array(ctype: str, name: str, values, fmt: str = ".17g") -> str:
    v = np.asarray(values).ravel()
    if v.size == 0:
        v = np.zeros(1)
    items = [format(float(x), fmt) if fmt else str(int(x)) for x in v]
    lines = [", ".join(items[i : i + 6]) for i in range(0, len(items), 6)]
    return f"static const {ctype} {name}[{v.size}] = {{\n    " + ",\n    ".join(lines) + "\n};\n"


@dataclass
class EstimatorData:
    """A linear estimator as the controller FMU runs it, in deviations s = x - x_eq, in the frame
    turned by the measured psi = y[yaw_index] (R: the `yaw_pairs` of s, and of y where both
    indices are measured, turned by -psi), the estimate kept in the inertial frame:

        x-(k) = A R s(k-1) + B (v(k-1) - u_eq),   s(k) = R'(x-(k) + L (R (y(k) - y_eq) - C x-(k)))

    with v = u, or the virtual command (u^2 + omega_h^2) / (2 omega_h) when omega_h is given; the
    first sample starts from the measurement (s = [y - y_eq; 0]), as the master's estimator.reset(y).
    A steady-state Kalman filter on an augmented model (disturbances appended) has this form."""

    A: np.ndarray  # nx x nx (nx: the MPC's state, the plant's 12 first)
    B: np.ndarray  # nx x nu
    C: np.ndarray  # ny x nx
    L: np.ndarray  # nx x ny
    y_eq: np.ndarray  # ny
    yaw_pairs: tuple = ()  # ((i, j), ...) indices of s turned into the yaw frame
    yaw_index: int = 10
    omega_h: float | None = None
    kind: str = "kalman"
    settings: dict | None = None  # what it was designed from (noise covariances), for the record


def _as_dict(config) -> dict | None:
    return dataclasses.asdict(config) if dataclasses.is_dataclass(config) else None


def estimator_data(estimator) -> EstimatorData:
    """The matrices of an estimator: an EstimatorData, an object with `linear_form()`, or one
    with the attributes A, B, C, L, x_eq (and optionally yaw_pairs, omega_h) of a steady-state
    filter in predict-then-correct form."""
    if isinstance(estimator, EstimatorData):
        return estimator
    form = getattr(estimator, "linear_form", None)
    if form is not None:
        return form()
    if all(hasattr(estimator, k) for k in ("A", "B", "C", "L", "x_eq")):
        ny = np.shape(estimator.C)[0]
        pairs = getattr(estimator, "yaw_pairs", None)
        if pairs is None:
            try:
                from controller.offset_free import (
                    YAW_PAIRS as pairs,  # the estimator's own convention
                )
            except ImportError:
                pairs = ()
        nx = np.shape(estimator.A)[0]
        return EstimatorData(
            A=np.asarray(estimator.A),
            B=np.asarray(estimator.B),
            C=np.asarray(estimator.C),
            L=np.asarray(estimator.L),
            y_eq=np.asarray(estimator.x_eq)[:ny],
            yaw_pairs=tuple((int(i), int(j)) for i, j in pairs if max(i, j) < nx),
            omega_h=getattr(estimator, "omega_h", None),
            settings=_as_dict(getattr(estimator, "config", None)),
        )
    raise ExportError(
        f"estimator {type(estimator).__name__} is not linear in a form the controller FMU "
        "runs (cosim.export.EstimatorData)"
    )


@dataclass
class LoopData:
    """What controller.offset_free.LoopController does around MPC.step: the yaw frame (the
    state's `yaw_pairs` and the reference turned by the state's psi), the input target
    u_s - u_eq = Md d (pulled inside [t_lo, t_hi]) added to the command, the virtual input."""

    yaw: bool
    yaw_pairs: tuple
    Md: np.ndarray | None
    t_lo: np.ndarray | None
    t_hi: np.ndarray | None
    omega_h: float | None


def loop_data(controller, mpc: MPC) -> LoopData | None:
    """The LoopController around `mpc` as data (None when the loop calls the MPC directly)."""
    if controller is mpc:
        return None
    from controller.offset_free import TARGET_MARGIN, YAW_PAIRS, LoopController

    if not isinstance(controller, LoopController) or controller.mpc is not mpc:
        raise ExportError(
            f"the controller is a {type(controller).__name__} around another object: "
            "only MPC and LoopController(MPC) are exported"
        )
    n = len(mpc.lin.x_eq)
    off = controller.input_offset
    if off is not None and np.any(off[:, :12]):
        raise ExportError("the input target depends on the plant states: not exported")
    return LoopData(
        yaw=bool(controller.yaw),
        yaw_pairs=tuple(YAW_PAIRS[: 3 if n > 12 else 2]),
        Md=None if off is None else np.asarray(off, float)[:, 12:],
        t_lo=None if off is None else mpc.u_min + TARGET_MARGIN - mpc.lin.u_eq,
        t_hi=None if off is None else mpc.u_max - TARGET_MARGIN - mpc.lin.u_eq,
        omega_h=controller.omega_h,
    )

"""The parametrized LTV MPC's real-time iteration in one C call (ctrl_src/ltv_step.c): LTVMPC with
solver = "native". The C side forms the same QP as LTVMPC.build and solves it with qp.c's dual
active-set solver warm-started; this side packs the settings once, and per step copies the inputs
into fixed buffers and makes one foreign call (the Python reference, LTVMPC.build + DAQP, costs
~0.5 ms a step; this ~0.05 ms)."""

from __future__ import annotations

import ctypes
import weakref

import numpy as np

from controller.ltv_native import library

FEEDFORWARD, SENSITIVITIES, ITERATE, UPREV = 1, 2, 4, 8  # ltv_step.h's flags (controller.ltv too)
SOLVED, FALLBACK = 0, 1
BAD = {-1: "xi", -2: "reference", -3: "trajectory", -4: "u_prev"}
INFO = 8
DEFAULT_MAX_ITER = 1000  # active-set changes per QP (as solver = "native")
DEFAULT_TOL_PRIMAL = 1e-11  # allowed violation of a unit-scaled row
QP_STATUS = {-1: "infeasible", -4: "iteration_limit", -7: "not_finite"}  # qp.h


class _Config(ctypes.Structure):
    """ltv_step.h's LTVStepConfig."""

    _fields_ = [
        ("N", ctypes.c_int),
        ("np", ctypes.c_int),
        ("soft", ctypes.c_int),
        ("offset_free", ctypes.c_int),
        ("terminal", ctypes.c_int),
        ("max_iter", ctypes.c_int),
        ("limit", ctypes.c_double),
        ("u_min", ctypes.c_double),
        ("u_max", ctypes.c_double),
        ("delta_min", ctypes.c_double),
        ("delta_max", ctypes.c_double),
        ("target_margin", ctypes.c_double),
        ("omega_hover", ctypes.c_double),
        ("slack_weight", ctypes.c_double),
        ("slack_quadratic", ctypes.c_double),
        ("tol_primal", ctypes.c_double),
        ("qy", ctypes.c_double * 4),
    ]


def _c(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=float)


class NativeLTVStep:
    """The C controller of one LTVMPC (its settings read once) and its input and output buffers."""

    def __init__(self, mpc, max_iter: int = DEFAULT_MAX_ITER, tol_primal: float = DEFAULT_TOL_PRIMAL):
        from controller.ltv import SLACK_QUADRATIC, TARGET_MARGIN

        lib = self._lib = library()
        N, np_ = mpc.N, mpc.E.shape[2]
        cfg = _Config(
            N=N,
            np=np_,
            soft=int(mpc.n_slack > 0),
            offset_free=int(mpc.offset_free),
            terminal=int(mpc.P_N is not None),
            max_iter=int(max_iter),
            limit=mpc.limit,
            u_min=mpc.u_min,
            u_max=mpc.u_max,
            delta_min=mpc.delta_min,
            delta_max=mpc.delta_max,
            target_margin=TARGET_MARGIN,
            omega_hover=mpc.model.params.omega_hover,
            slack_weight=mpc.config.slack_weight,
            slack_quadratic=SLACK_QUADRATIC,
            tol_primal=float(tol_primal),
        )
        cfg.qy[:] = np.diag(mpc.Q_y).tolist()
        keep = [_c(mpc.dm.p), _c(mpc.E), _c(mpc._Hu), _c(mpc.P_N if mpc.P_N is not None else np.zeros((12, 12)))]
        hover = [_c(h) for h in mpc._hover_dd] if mpc._hover_dd is not None else [None, None]
        addr = [None if a is None else a.ctypes.data for a in (*keep, *hover)]
        q = lib.ltv_step_new(ctypes.byref(cfg), addr[0], mpc.tau_s, mpc.dm.substeps, *addr[1:])
        if not q:
            raise MemoryError(f'prediction = "ltv": no memory for the C step of N = {N}, {np_} parameters')
        self._q = q
        weakref.finalize(self, lib.ltv_step_free, q)
        self.xi, self.r = np.zeros(mpc.n), np.zeros((N, 4))
        self.ffx, self.ffu = np.zeros((N + 1, 12)), np.zeros((N, 4))
        self.dxdd, self.dudd, self.uprev = np.zeros((12, 6)), np.zeros((N, 4, 6)), np.zeros(4)
        self.u, self.info = np.zeros(4), np.zeros(INFO)
        self.plan, self.planx = np.zeros((N, 4)), np.zeros((N + 1, 12))
        lib.ltv_step_bind(
            q,
            *(
                a.ctypes.data
                for a in (
                    self.xi,
                    self.r,
                    self.ffx,
                    self.ffu,
                    self.dxdd,
                    self.dudd,
                    self.uprev,
                    self.u,
                    self.info,
                    self.plan,
                    self.planx,
                )
            ),
        )
        self.call, self.handle = lib.ltv_step_run, q  # the step's foreign call: call(handle, flags)
        self.has_plan = False

    def reset(self) -> None:
        self._lib.ltv_step_reset(self._q)
        self.has_plan = False

    def run(self, flags: int) -> int:
        """One iteration on the buffers' inputs (flags as ltv_step.h); SOLVED or FALLBACK."""
        st = self.call(self.handle, flags)
        if st < 0:
            self.raise_for(st)
        if st == SOLVED:
            self.has_plan = True
        return st

    def raise_for(self, st: int) -> None:
        """ValueError naming the non-finite input of status st, FloatingPointError for a trajectory the
        model cannot follow."""
        what = BAD[st]
        if what == "xi":
            raise ValueError(f"xi[{int(self.info[1])}] is not finite")
        if what == "trajectory":
            raise FloatingPointError("the linearisation trajectory is not finite")
        raise ValueError(
            f"{'y_ref or the feed-forward' if what == 'reference' else 'u_prev'} contains a non-finite value"
        )

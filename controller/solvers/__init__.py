"""QP back-ends, selected by name (MPCConfig.solver = "auto", the default, picks native or daqp):
daqp, native (the project's own C dual active-set solver, ctrl_src/qp.c, compiled on first use),
osqp, qpoases and qpoases_cold (CasADi).

Tried and left out, measured on 120 closed-loop QPs of the paper's steps: CasADi's hpipm
(its conic interface wants the OCP block structure of a sparse formulation and rejects this
dense one), highs (2 failures, u0 up to 0.64 rad/s off DAQP) and proxqp (88 reported
infeasible, u0 up to 10 rad/s off)."""
from __future__ import annotations

from controller.solvers.base import QPResult, QPSolver

SOLVERS = ("daqp", "native", "osqp", "qpoases", "qpoases_cold")


def make_solver(name: str, **options) -> QPSolver:
    """A fresh back-end by name; ValueError names the known ones."""
    if name == "daqp":
        from controller.solvers.daqp_solver import DaqpSolver

        return DaqpSolver(**options)
    if name == "native":
        from controller.solvers.native_solver import NativeSolver

        return NativeSolver(**options)
    if name == "osqp":
        from controller.solvers.osqp_solver import OsqpSolver

        return OsqpSolver(**options)
    if name in ("qpoases", "qpoases_cold"):
        from controller.solvers.casadi_solver import CasadiConicSolver

        return CasadiConicSolver("qpoases", cold=name.endswith("_cold"), **options)
    raise ValueError(f"solver = {name!r} is not known (choose one of: {', '.join(SOLVERS)})")


__all__ = ["QPResult", "QPSolver", "SOLVERS", "make_solver"]

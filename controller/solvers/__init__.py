"""QP back-ends, selected by name: daqp (default), osqp, qpoases (CasADi), qpoases_cold,
hpipm, proxqp, highs (all three through CasADi's conic interface)."""
from __future__ import annotations

from controller.solvers.base import QPResult, QPSolver

SOLVERS = ("daqp", "osqp", "qpoases", "qpoases_cold", "hpipm", "proxqp", "highs")


def make_solver(name: str, **options) -> QPSolver:
    """A fresh back-end by name; ValueError names the known ones."""
    if name == "daqp":
        from controller.solvers.daqp_solver import DaqpSolver

        return DaqpSolver(**options)
    if name == "osqp":
        from controller.solvers.osqp_solver import OsqpSolver

        return OsqpSolver(**options)
    if name in ("qpoases", "qpoases_cold", "hpipm", "proxqp", "highs"):
        from controller.solvers.casadi_solver import CasadiConicSolver

        plugin = name.replace("_cold", "")
        return CasadiConicSolver(plugin, cold=name.endswith("_cold"), **options)
    raise ValueError(f"solver = {name!r} is not known (choose one of: {', '.join(SOLVERS)})")


__all__ = ["QPResult", "QPSolver", "SOLVERS", "make_solver"]

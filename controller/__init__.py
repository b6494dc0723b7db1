"""MPC library: linearisation, condensed prediction, full and exponentially parametrized QP."""
from controller.model import LinearModel, QuadrotorModel, QuadrotorParameters

__all__ = ["LinearModel", "QuadrotorModel", "QuadrotorParameters"]

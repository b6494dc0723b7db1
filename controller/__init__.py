"""MPC library: linearisation, condensed prediction, full and exponentially parametrized QP."""

from controller.basis import ExponentialBasis
from controller.model import LinearModel, QuadrotorModel, QuadrotorParameters
from controller.mpc import MPC, MPCConfig, SolveInfo, rotor_rate_limits
from controller.prediction import prediction_matrices

__all__ = [
    "ExponentialBasis",
    "LinearModel",
    "MPC",
    "MPCConfig",
    "QuadrotorModel",
    "QuadrotorParameters",
    "SolveInfo",
    "prediction_matrices",
    "rotor_rate_limits",
]

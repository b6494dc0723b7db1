"""The Scenario: one validated scenario file as the objects the build and the master use."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from controller import ExponentialBasis, MPCConfig
from controller.basis import BasisError
from cosim.scenario.signals import CHANNELS, TrajectoryReference


class ScenarioError(ValueError):
    """A scenario file is unusable; the message names the file and the key."""


@dataclass(frozen=True)
class LossOfControl:
    """When a run stops as lost: attitude outside +-attitude_deg or beyond tilt_multiple times the
    controller's angle limit, a yaw rate beyond yaw_rate [rad/s], or a position error beyond
    position_error_m (a diverging flight is a result, not a success)."""

    attitude_deg: float = 60.0
    position_error_m: float = 50.0
    tilt_multiple: float = 3.0
    yaw_rate: float = 2 * math.pi

    def attitude_limit_deg(self, angle_limit_deg: float) -> float:
        """The tilt [deg] beyond which a controller with this angle limit has lost control."""
        return min(self.attitude_deg, self.tilt_multiple * angle_limit_deg)


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    duration: float
    tau_s: float
    references: dict
    initial_state: np.ndarray
    plant: dict
    model: dict
    disturbances: tuple
    controller: dict  # MPCConfig fields common to both controllers
    parametrization: dict  # ExponentialBasis fields
    full_overrides: dict
    parametrized_overrides: dict
    preview: bool = False
    source: str = ""
    model_source: str = "casadi"  # [model] source: the controller's model from "casadi" or the "fmu" itself
    raw: dict = field(default_factory=dict, repr=False)
    estimator_kind: str = "none"  # "kalman" | "none"
    estimator: dict = field(default_factory=dict)  # EstimatorConfig fields
    offset_free: bool = False
    yaw_frame: bool = False
    virtual_input: dict = field(default_factory=lambda: {"full": False, "parametrized": False})
    measurement_std: tuple | None = None  # 12 standard deviations (SI), None: exact measurement
    measurement_seed: int = 0
    loss_of_control: LossOfControl = field(default_factory=LossOfControl)
    trajectory: TrajectoryReference | None = None  # [trajectory]; its channels' references are its TrajectoryChannels

    def measurement_noise(self, n: int) -> np.ndarray | None:
        """(n, 12) seeded Gaussian noise added to what the plant reports, or None."""
        if self.measurement_std is None or not any(self.measurement_std):
            return None
        rng = np.random.default_rng(self.measurement_seed)
        return rng.standard_normal((n, 12)) * np.asarray(self.measurement_std)

    def estimator_config(self):
        """The EstimatorConfig of [estimator] (its measurement noise defaults to the [measurement]
        noise where that is larger than the filter's default)."""
        from controller.estimator import DEFAULT_MEASUREMENT_STD, EstimatorConfig

        fields_ = dict(self.estimator)
        if "measurement_std" not in fields_ and self.measurement_std is not None:
            fields_["measurement_std"] = tuple(max(a, b) for a, b in zip(DEFAULT_MEASUREMENT_STD, self.measurement_std))
        try:
            return EstimatorConfig(**fields_).validated()
        except ValueError as exc:
            raise ScenarioError(f"{self.source}: [estimator] {exc}") from None

    @property
    def prediction(self) -> str:
        """[controller] prediction shared by both controllers ("hover" or "ltv"; an override in
        [controller.full] / [controller.parametrized] is in that controller's mpc_config)."""
        return self.controller.get("prediction", "hover")

    @property
    def n_steps(self) -> int:
        return int(round(self.duration / self.tau_s))

    def times(self) -> np.ndarray:
        return np.arange(self.n_steps) * self.tau_s

    def reference_array(self, t: np.ndarray) -> np.ndarray:
        """(len(t), 4) references of x, y, z, psi."""
        if self.trajectory is None:
            return np.stack([self.references[c](t) for c in CHANNELS], axis=1)
        return self.reference_derivatives(t)[:, :, 0]

    def reference_derivatives(self, t: np.ndarray) -> np.ndarray:
        """(len(t), 4, 5): the references of x, y, z [m] and psi [rad] (axis 1) with their time
        derivatives of orders 0..4 (axis 2: value, velocity, acceleration, jerk, snap; SI), analytic
        for every kind: a trajectory's own, zero for steps, piecewise-constant velocity for ramps
        and waypoints. What a flatness feed-forward takes."""
        t = np.asarray(t, dtype=float).ravel()
        out = np.empty((len(t), len(CHANNELS), 5))
        traj = self.trajectory
        own = () if traj is None else traj.channels
        for j, c in enumerate(CHANNELS):
            if c not in own:
                out[:, j] = self.references[c].derivatives(t)
        if traj is not None:
            out[:, [CHANNELS.index(c) for c in own]] = traj.derivatives(t)
        return out

    def disturbance_array(self, t: np.ndarray) -> np.ndarray:
        """(len(t), 6): F_ext_x, F_ext_y, F_ext_z [N], tau_ext_phi, tau_ext_theta, tau_ext_psi [N m]."""
        d = np.zeros((len(t), 6))
        for dist in self.disturbances:
            d[:, dist.index] += dist(t)
        return d

    def mpc_config(self, kind: str, solver: str | None = None) -> MPCConfig:
        """The MPCConfig of the 'full' or 'parametrized' controller."""
        fields_ = dict(self.controller)
        fields_.update(self.full_overrides if kind == "full" else self.parametrized_overrides)
        if solver:
            fields_["solver"] = solver
        try:
            par = ExponentialBasis(**self.parametrization) if kind == "parametrized" else None
            cfg = MPCConfig(parametrization=par, **fields_).validated()
        except ValueError as exc:
            raise ScenarioError(f"{self.source}: [controller] {exc}") from None
        if par is not None:
            try:
                par.check(cfg.horizon, self.tau_s)
            except BasisError as exc:  # collinear or vanishing modes at this horizon and tau_s
                raise ScenarioError(f"{self.source}: controller.parametrization.{exc.field} {exc.detail}") from None
        return cfg

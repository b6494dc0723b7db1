"""The one place that turns a scenario into the loop's collaborators: the controller (and,
once there is one, its estimator), and the composition of plant + controller + master that the
CLI, the benchmarks, sweeps and tests all call."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

from controller import MPC, LinearModel, QuadrotorModel, rotor_rate_limits
from controller.offset_free import LoopController, augment, input_target, virtual_limits
from cosim.lincache import hover_linearisation
from cosim.scenario import Scenario

if TYPE_CHECKING:
    from controller.estimator import KalmanDisturbanceEstimator

CONTROLLERS = ("full", "parametrized")


@dataclass
class ControllerSetup:
    """What `build_controller` made: the controller's model of the plant, its (12-state)
    linearisation, the MPC (on the disturbance-augmented model when offset-free), the estimator
    (or None) and `controller`, what the loop calls: the MPC or its yaw-frame wrapper."""

    kind: str
    model: QuadrotorModel
    lin: LinearModel
    mpc: MPC
    estimator: KalmanDisturbanceEstimator | None = None
    controller: object | None = None

    def __post_init__(self):
        if self.controller is None:
            self.controller = self.mpc


def build_controller(scenario: Scenario, kind: str, fmu_path: str | Path, solver: str | None = None) -> ControllerSetup:
    """The 'full' or 'parametrized' MPC of `scenario`: the FMU's parameters with the scenario's
    [model] overrides (a mismatch against [plant] is one line of the scenario), linearised at
    hover (by CasADi, or with [model] source = "fmu" by the FMU's directional derivatives) and
    discretised at tau_s; offset-free, it predicts with the six estimated constant
    disturbances and pays for the input away from their steady-state target. With [controller]
    prediction = "ltv" the MPC is controller.ltv.LTVMPC (relinearised along its plan every sample,
    the reference's flatness feed-forward as its input target); it handles psi itself."""
    if kind not in CONTROLLERS:
        raise ValueError(f"controller = {kind!r}: allowed {', '.join(CONTROLLERS)}")
    config = scenario.mpc_config(kind, solver)
    model = QuadrotorModel.from_fmu(fmu_path, scenario.model)
    if scenario.model_source == "fmu":  # linearised by the FMU's own directional derivatives
        lin = LinearModel.from_fmu(fmu_path, scenario.tau_s, parameters=scenario.model)
    else:  # computed once per parameter set and tau_s, then read from the cache (cosim.lincache)
        lin = hover_linearisation(model, scenario.tau_s)
    virtual = scenario.virtual_input[kind]
    omega_h = float(lin.u_eq[0]) if virtual else None
    if virtual:  # the same rotor limits, expressed on nu (controller.offset_free.to_virtual)
        d_lo, d_hi = rotor_rate_limits(lin.params, lin.tau_s)
        lims = virtual_limits(
            config.u_min,
            lin.params.omega_max if config.u_max is None else config.u_max,
            d_lo if config.delta_min is None else config.delta_min,
            d_hi if config.delta_max is None else config.delta_max,
            omega_h,
        )
        config = replace(config, u_min=lims[0], u_max=lims[1], delta_min=lims[2], delta_max=lims[3])
    if config.prediction == "ltv":  # relinearised along its plan: no hover-frame wrapper around it
        from controller.ltv import LTVMPC

        mpc = LTVMPC(model, lin, config, offset_free=scenario.offset_free)
        est = None
        if scenario.estimator_kind == "kalman":  # the Kalman gain, predicting with the LTV MPC's own model
            from controller.ltv_estimator import NonlinearDisturbanceEstimator

            est = NonlinearDisturbanceEstimator(model, lin, scenario.estimator_config())
        return ControllerSetup(kind=kind, model=model, lin=lin, mpc=mpc, estimator=est, controller=mpc)
    offset = None
    if scenario.offset_free:
        lin_a = augment(lin)
        M = input_target(lin_a)
        mpc = MPC(lin_a, config, u_target=M)
        offset = M if config.parametrization is not None else None  # see build_qp's u_target
    else:
        mpc = MPC(lin, config)
    est = None
    if scenario.estimator_kind == "kalman":
        from controller.estimator import KalmanDisturbanceEstimator  # scipy (DARE) only when used

        est = KalmanDisturbanceEstimator(lin, scenario.estimator_config(), virtual_input=virtual)
    wrap = scenario.yaw_frame or offset is not None or virtual
    return ControllerSetup(
        kind=kind,
        model=model,
        lin=lin,
        mpc=mpc,
        estimator=est,
        controller=LoopController(mpc, scenario.yaw_frame, offset, omega_h) if wrap else mpc,
    )


def run_scenario(
    fmu_path: str | Path,
    scenario: Scenario,
    kind: str,
    solver: str | None = None,
    progress: Callable[[int, int], None] | None = None,
):
    """Fly `scenario` with one controller on a fresh plant instance; returns the RunResult."""
    from cosim.fmu import Plant
    from cosim.master import MasterAlgorithm

    setup = build_controller(scenario, kind, fmu_path, solver)
    with Plant(fmu_path, parameters=scenario.plant, initial_state=scenario.initial_state) as plant:
        return MasterAlgorithm(
            plant, setup.controller, scenario, name=kind, estimator=setup.estimator, progress=progress
        ).run()

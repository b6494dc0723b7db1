"""The scenario's physics against the plant FMU: [plant] and [model] inside the FMU's parameter
ranges, and the hover they imply inside every controller's limits."""

from __future__ import annotations

import math
from pathlib import Path

from controller import MPCConfig
from cosim.scenario.parse import STRICTLY_POSITIVE, _Checker
from cosim.scenario.spec import Scenario

MAX_SUBSTEPS = 100_000  # plant RK4 sub-steps (tau_s / max_step) per communication step


def parameter_ranges(fmu_path: str | Path) -> dict[str, tuple[float, float, float]]:
    """(start, min, max) of each real FMU parameter, read from its modelDescription."""
    from fmpy import read_model_description

    out = {}
    for v in read_model_description(str(fmu_path)).modelVariables:
        if v.causality == "parameter" and v.type in ("Real", "Float64") and v.start is not None:  # FMI 2.0, 3.0
            out[v.name] = (
                float(v.start),
                -math.inf if v.min is None else float(v.min),
                math.inf if v.max is None else float(v.max),
            )
    return out


def check_physics(sc: Scenario, fmu_path: str | Path) -> None:
    """[plant] and [model] against the FMU's parameter ranges and the hover they imply (the
    scenario starts in hover): raises ScenarioError naming the key before anything runs."""
    c = _Checker(sc.source)
    ranges = parameter_ranges(fmu_path)
    for section, over in (("plant", sc.plant), ("model", sc.model)):
        for k, v in over.items():
            if k not in ranges:
                c.fail(f"{section}.{k}", f"the FMU {Path(fmu_path).name} has no parameter {k!r}")
            c.number(v, f"{section}.{k}", *ranges[k][1:], lo_open=k in STRICTLY_POSITIVE)
        p = {k: r[0] for k, r in ranges.items()} | over

        def key(*names: str, over: dict = over, section: str = section) -> str:
            """The keys the scenario set, else the FMU's defaults (bound to this section's values)."""
            given = [n for n in names if n in over]
            return ", ".join(f"{section}.{n}" for n in given) if given else f"{section} (FMU defaults)"

        if not p["g"] > 0:
            c.fail(key("g"), f"g = {p['g']:g} m/s^2: the scenario starts in hover, which needs g > 0")
        w_h = math.sqrt(p["m"] * p["g"] / (4.0 * p["b"]))  # hover: 4 b w^2 = m g (thrust, section 2)
        if not w_h < p["omega_max"]:
            c.fail(
                key("m", "g", "b", "omega_max"),
                f"the hover speed sqrt(m g / (4 b)) = {w_h:.6g} rad/s is not "
                f"below omega_max = {p['omega_max']:.6g} rad/s",
            )
        if section == "plant" and sc.tau_s / p["max_step"] > MAX_SUBSTEPS:
            c.fail(
                key("max_step"),
                f"max_step = {p['max_step']:g} s needs {sc.tau_s / p['max_step']:.3g} RK4 "
                f"sub-steps per tau_s = {sc.tau_s:g} s (at most {MAX_SUBSTEPS}: "
                f"max_step >= {sc.tau_s / MAX_SUBSTEPS:g} s)",
            )
        if section == "model":
            for k in ("Jr", "d"):
                if not p[k] > 0:
                    c.fail(
                        key(k),
                        f"{k} = {p[k]:g}: the controller's rotor-rate limits come from "
                        f"Jr w' = tau - d w^2 and need Jr > 0 and d > 0",
                    )
            for kind in ("full", "parametrized"):
                cfg = sc.mpc_config(kind)
                u_max = p["omega_max"] if cfg.u_max is None else cfg.u_max
                if u_max > p["omega_max"]:
                    c.fail(
                        "controller.u_max",
                        f"= {u_max:g} rad/s is above the model's omega_max = {p['omega_max']:g} rad/s",
                    )
                if not cfg.u_min < w_h < u_max:
                    own = sc.full_overrides if kind == "full" else sc.parametrized_overrides
                    bounds = [
                        f"controller.{kind}.{b}" if b in own else f"controller.{b}"
                        for b in ("u_min", "u_max")
                        if b in own or b in sc.controller
                    ]
                    c.fail(
                        ", ".join(bounds) or key("m", "g", "b"),
                        f"the hover speed sqrt(m g / (4 b)) = {w_h:.6g} rad/s is outside the "
                        f"{kind} controller's [u_min, u_max] = [{cfg.u_min:g}, {u_max:g}] rad/s",
                    )
                if cfg.torque_uncertainty > 0:
                    _check_angle_margin(c, sc, kind, cfg, fmu_path, u_max)


def _check_angle_margin(c: _Checker, sc: Scenario, kind: str, cfg: MPCConfig, fmu_path, u_max: float) -> None:
    """torque_uncertainty's angle margin (controller.mpc.angle_margin on the controller's own model
    and rate limits, on nu when virtual) must leave room inside the angle limit."""
    from controller import QuadrotorModel, rotor_rate_limits
    from controller.mpc import CONSTRAINED, angle_margin
    from controller.offset_free import virtual_limits
    from controller.qp import selection
    from cosim.lincache import hover_linearisation

    lin = hover_linearisation(QuadrotorModel.from_fmu(fmu_path, sc.model), sc.tau_s)  # cached, as build's
    d_lo, d_hi = rotor_rate_limits(lin.params, lin.tau_s)
    d_lo = d_lo if cfg.delta_min is None else cfg.delta_min
    d_hi = d_hi if cfg.delta_max is None else cfg.delta_max
    if sc.virtual_input[kind]:
        _, _, d_lo, d_hi = virtual_limits(cfg.u_min, u_max, d_lo, d_hi, float(lin.u_eq[0]))
    margin = math.degrees(angle_margin(lin.B, selection(CONSTRAINED, 12), d_lo, d_hi, cfg.torque_uncertainty))
    room = cfg.angle_limit_deg - cfg.angle_backoff_deg
    if margin >= room:
        own = sc.full_overrides if kind == "full" else sc.parametrized_overrides
        name = (
            f"controller.{kind}.torque_uncertainty" if "torque_uncertainty" in own else "controller.torque_uncertainty"
        )
        c.fail(
            name,
            f"= {cfg.torque_uncertainty:g} gives the {kind} controller an angle margin of {margin:.3g} deg, "
            f"which leaves no room inside angle_limit_deg - angle_backoff_deg = {room:g} deg "
            f"(allowed: below {cfg.torque_uncertainty * room / margin:.3g})",
        )

"""Random closed-loop flights (issue 8): reference steps within +-20 m, constant forces up to 1 N
and torques up to 0.01 N m, plant mass and inertia +-30 % against the controller's model, both
controllers, the default offset-free loop. Counts exceptions, NaN, reported and unreported
losses of control, constraint violations and the worst steady-state error."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from controller.model import QuadrotorParameters
from controller.offset_free import TARGET_MARGIN
from cosim.scenario import parse_scenario

ANGLE_TOL_DEG = 5.05     # the 5 deg box plus the project's tolerance on the nonlinear plant
ENVELOPE_DEG = 60.0      # the default loss-of-control envelope
FINAL_WINDOW_S = 2.0


@dataclass
class FlightOutcome:
    index: int
    controller: str
    completed: bool
    stop_reason: str
    max_angle_deg: float
    final_error_m: float       # largest |x|, |y|, |z| error in the last FINAL_WINDOW_S
    horizontal_force_n: float
    beyond_angle_box: bool     # |F_xy| > m g tan(angle limit): cannot be rejected inside the box
    beyond_rotor_range: bool   # the hover balance needs a rotor speed outside the controller's range
    exception: str = ""
    nan: bool = False


@dataclass
class RobustnessReport:
    flights: list[FlightOutcome] = field(default_factory=list)

    def counts(self) -> dict:
        f = self.flights
        inside = [o for o in f if not (o.beyond_angle_box or o.beyond_rotor_range)]
        beyond = [o for o in f if o.beyond_angle_box and not o.beyond_rotor_range]
        rotor = [o for o in f if o.beyond_rotor_range]
        unreported = [o for o in f if o.completed and (o.max_angle_deg > ENVELOPE_DEG or o.nan)]
        errs = [o.final_error_m for o in inside if o.completed and math.isfinite(o.final_error_m)]
        return {
            "flights": len(f),
            "exceptions": sum(bool(o.exception) for o in f),
            "nan": sum(o.nan for o in f),
            "losses_of_control_reported": sum((not o.completed) and not o.exception for o in f),
            "losses_of_control_unreported": len(unreported),
            "beyond_angle_box": len(beyond),
            "beyond_angle_box_lost": sum(not o.completed for o in beyond),
            "beyond_rotor_range": len(rotor),
            "beyond_rotor_range_lost": sum(not o.completed for o in rotor),
            "inside": len(inside),
            "inside_lost": sum(not o.completed for o in inside),
            "constraint_violations": sum(o.max_angle_deg > ANGLE_TOL_DEG for o in inside),
            "constraint_violations_beyond_box": sum(o.max_angle_deg > ANGLE_TOL_DEG for o in beyond),
            "worst_steady_state_error_m": max(errs) if errs else None,
            "median_steady_state_error_m": float(np.median(errs)) if errs else None,
        }


def random_scenario(rng: np.random.Generator, index: int, nominal: QuadrotorParameters, duration: float,
                    angle_limit_deg: float = 5.0) -> tuple[dict, float, float]:
    """A scenario document (the TOML schema as a dict) of one random flight, with its horizontal
    force magnitude [N] and the plant mass [kg]."""
    t_step = float(rng.uniform(0.5, min(5.0, duration / 3)))
    ref = {ch: {"initial": 10.0 if ch == "z" else 0.0,
                "steps": [[t_step, float((10.0 if ch == "z" else 0.0) + rng.uniform(-20, 20))]]}
           for ch in ("x", "y", "z")}
    ref["psi"] = {"initial": 0.0, "steps": [[t_step, float(rng.uniform(-math.pi, math.pi))]]}
    direction = rng.normal(size=3)
    fx, fy, fz = float(rng.uniform(0.0, 1.0)) * direction / np.linalg.norm(direction)   # |F| <= 1 N
    tq = rng.uniform(-0.01, 0.01, 3)
    t_dist = float(rng.uniform(0.0, duration / 2))
    dist = [{"kind": "force", "axis": a, "shape": "step", "start": t_dist, "amplitude": float(v)}
            for a, v in zip("xyz", (fx, fy, fz))]
    dist += [{"kind": "torque", "axis": a, "shape": "step", "start": t_dist, "amplitude": float(v)}
             for a, v in zip(("phi", "theta", "psi"), tq)]
    scale = rng.uniform(0.7, 1.3, 4)
    m = nominal.m * float(scale[0])
    plant = {"m": m, "Ixx": nominal.Ixx * float(scale[1]), "Iyy": nominal.Iyy * float(scale[2]),
             "Izz": nominal.Izz * float(scale[3])}
    doc = {"scenario": {"name": f"random_{index:03d}", "duration": duration, "tau_s": 0.05},
           "plant": plant, "reference": ref, "disturbance": dist,
           "controller": {"angle_limit_deg": angle_limit_deg}}
    return doc, float(math.hypot(fx, fy)), m


def hover_balance_feasible(p: QuadrotorParameters, m: float, force_z: float, torques) -> bool:
    """Whether four rotor speeds in [margin, omega_max - margin] hold the weight minus F_z and
    cancel the three torques at zero tilt (thrust and torques are linear in the squared speeds
    w_i = omega_i^2); the margin is the controller's TARGET_MARGIN, left for attitude control."""
    lb = p.l * p.b
    K = np.array([[p.b, p.b, p.b, p.b], [0, -lb, 0, lb], [-lb, 0, lb, 0], [-p.d, p.d, -p.d, p.d]])
    w = np.linalg.solve(K, [m * p.g - force_z, -torques[0], -torques[1], -torques[2]])
    return bool(np.all(w >= TARGET_MARGIN ** 2) and np.all(w <= (p.omega_max - TARGET_MARGIN) ** 2))


def run_flights(fmu_path: str | Path, n: int = 200, duration: float = 20.0, seed: int = 1,
                progress: Callable[[int, int], None] | None = None,
                controller: dict | None = None) -> RobustnessReport:
    """Fly n random flights, alternating the parametrized and the full MPC; `controller` adds
    [controller] keys to every flight (to compare loop options on the same flights)."""
    from cosim.build import run_scenario

    nominal = QuadrotorParameters.from_fmu(fmu_path)
    rng = np.random.default_rng(seed)
    report = RobustnessReport()
    for i in range(n):
        kind = "parametrized" if i % 2 == 0 else "full"
        doc, f_xy, m = random_scenario(rng, i, nominal, duration)
        doc["controller"].update(controller or {})
        box = m * nominal.g * math.tan(math.radians(5.0))
        beyond = f_xy > box
        fz = next(d["amplitude"] for d in doc["disturbance"] if d["kind"] == "force" and d["axis"] == "z")
        tq = [d["amplitude"] for d in doc["disturbance"] if d["kind"] == "torque"]
        rotor = not hover_balance_feasible(nominal, m, fz, tq)
        try:
            sc = parse_scenario(doc, f"random flight {i}")
            res = run_scenario(fmu_path, sc, kind)
            x = res.x
            nan = bool(len(x) and not np.all(np.isfinite(x)))
            ang = float(np.degrees(np.nanmax(np.abs(x[:, [6, 8]])))) if len(x) else 0.0
            win = res.t >= res.t[-1] - FINAL_WINDOW_S + 1e-9 if len(x) else np.zeros(0, bool)
            err = float(np.nanmax(np.abs(x[win][:, [0, 2, 4]] - res.ref[win][:, :3]))) if win.any() else math.nan
            out = FlightOutcome(i, kind, res.completed, res.stop_reason, ang, err, f_xy, beyond, rotor, nan=nan)
        except Exception as exc:  # counted, never hidden
            out = FlightOutcome(i, kind, False, "exception", math.nan, math.nan, f_xy, beyond, rotor,
                                exception=f"{type(exc).__name__}: {exc}")
        report.flights.append(out)
        if progress:
            progress(i + 1, n)
    return report


def format_counts(c: dict) -> str:
    w, med = c["worst_steady_state_error_m"], c["median_steady_state_error_m"]
    return "\n".join([
        f"flights: {c['flights']}  exceptions: {c['exceptions']}  NaN: {c['nan']}",
        f"losses of control: {c['losses_of_control_reported']} reported, {c['losses_of_control_unreported']} unreported",
        f"rotor speeds outside [{TARGET_MARGIN:g}, omega_max - {TARGET_MARGIN:g}] rad/s needed to balance weight and torques: {c['beyond_rotor_range']} flights "
        f"({c['beyond_rotor_range_lost']} stopped as lost)",
        f"horizontal force beyond m g tan(5 deg): {c['beyond_angle_box']} flights "
        f"({c['beyond_angle_box_lost']} stopped as lost, {c['constraint_violations_beyond_box']} above 5.05 deg)",
        f"within both: {c['inside']} flights, {c['inside_lost']} stopped as lost, {c['constraint_violations']} above "
        f"5.05 deg; worst steady-state error "
        f"(largest |x|, |y|, |z| error over the last {FINAL_WINDOW_S:g} s of the flight; a 20 s flight with 20 m steps may still be moving) {'n/a' if w is None else f'{w:.4f} m'}, median "
        f"{'n/a' if med is None else f'{med:.4f} m'}",
    ])

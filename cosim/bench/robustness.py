"""Random closed-loop flights (issue 8): reference steps within +-20 m, constant forces up to 1 N
and torques up to 0.01 N m, plant mass and inertia +-30 % against the controller's model, both
controllers, the default offset-free loop; and a fixed set of airframes off the model (issue 17:
lighter and heavier, inertia below the model with mass above it and the other way round), each
flown by both controllers. Counts exceptions, NaN, each run's verdict (cosim.results.verdict:
completed, completed with violations, lost, stopped) per controller and group, and the worst
steady-state error and step time."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from controller.model import QuadrotorParameters
from controller.offset_free import TARGET_MARGIN
from fmu_src.variables import PARAMETERS
from cosim.results import ANGLE_TOLERANCE_DEG, VERDICTS, verdict
from cosim.scenario import parse_scenario

ANGLE_LIMIT_DEG = 5.0
ANGLE_TOL_DEG = ANGLE_LIMIT_DEG + ANGLE_TOLERANCE_DEG   # the 5 deg box plus the project's tolerance
FINAL_WINDOW_S = 2.0
AIRFRAME_DURATION_S = 20.0
KINDS = ("parametrized", "full")
# the parameters the campaign moves off the model: the mass and the three inertias, in the FMU's order
MOVED = tuple(p.name for p in PARAMETERS if p.name == "m" or p.name.startswith("I"))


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
    verdict: str = "stopped"   # cosim.results.VERDICTS
    peak_time_s: float = math.nan
    max_yaw_rate: float = math.nan   # |psi_dot| [rad/s]
    worst_step_s: float = math.nan   # the controller's slowest step (wall time)
    name: str = ""             # random_NNN or the airframe's name
    plant_ratio: dict = field(default_factory=dict)   # plant m, Ixx, Iyy, Izz over the model's

    @property
    def group(self) -> str:
        """inside (the box and the rotors can hold the disturbance), beyond_angle_box or beyond_rotor_range."""
        if self.beyond_rotor_range:
            return "beyond_rotor_range"
        return "beyond_angle_box" if self.beyond_angle_box else "inside"


@dataclass
class RobustnessReport:
    flights: list[FlightOutcome] = field(default_factory=list)

    def counts(self) -> dict:
        f = self.flights
        inside = [o for o in f if o.group == "inside"]
        beyond = [o for o in f if o.group == "beyond_angle_box"]
        rotor = [o for o in f if o.group == "beyond_rotor_range"]
        unreported = [o for o in f if o.completed and o.nan]
        errs = [o.final_error_m for o in inside if o.completed and math.isfinite(o.final_error_m)]

        def verdicts(group):
            return {v: sum(o.verdict == v for o in group) for v in VERDICTS}

        by_controller = {}
        for kind in KINDS:
            mine = [o for o in f if o.controller == kind]
            ins = [o for o in mine if o.group == "inside"]
            steps = [o.worst_step_s for o in ins if math.isfinite(o.worst_step_s)]
            by_controller[kind] = {
                "flights": len(mine), "inside": len(ins), "inside_verdicts": verdicts(ins),
                "inside_above_tolerance": sum(not o.max_angle_deg <= ANGLE_TOL_DEG for o in ins),
                "inside_lost": sum(o.verdict == "lost" for o in ins),
                "inside_max_angle_deg": max((o.max_angle_deg for o in ins), default=None),
                "inside_worst_step_s": max(steps) if steps else None,
                "beyond_angle_box_verdicts": verdicts([o for o in mine if o.group == "beyond_angle_box"]),
                "beyond_rotor_range_verdicts": verdicts([o for o in mine if o.group == "beyond_rotor_range"]),
            }
        return {
            "flights": len(f),
            "exceptions": sum(bool(o.exception) for o in f),
            "nan": sum(o.nan for o in f),
            "losses_of_control_reported": sum(o.verdict == "lost" for o in f),
            "losses_of_control_unreported": len(unreported),
            "verdicts": verdicts(f),
            "beyond_angle_box": len(beyond),
            "beyond_angle_box_lost": sum(o.verdict == "lost" for o in beyond),
            "beyond_rotor_range": len(rotor),
            "beyond_rotor_range_lost": sum(o.verdict == "lost" for o in rotor),
            "inside": len(inside),
            "inside_lost": sum(o.verdict == "lost" for o in inside),
            "constraint_violations": sum(not o.max_angle_deg <= ANGLE_TOL_DEG for o in inside),
            "constraint_violations_beyond_box": sum(not o.max_angle_deg <= ANGLE_TOL_DEG for o in beyond),
            "worst_steady_state_error_m": max(errs) if errs else None,
            "median_steady_state_error_m": float(np.median(errs)) if errs else None,
            "by_controller": by_controller,
            "airframes": [{"name": o.name, "controller": o.controller, "verdict": o.verdict,
                           "max_angle_deg": o.max_angle_deg, "worst_step_s": o.worst_step_s}
                          for o in f if not o.name.startswith("random_")],
        }


def random_scenario(rng: np.random.Generator, index: int, nominal: QuadrotorParameters, duration: float,
                    angle_limit_deg: float = ANGLE_LIMIT_DEG) -> tuple[dict, float, float]:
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


# (name, plant m, Ixx, Iyy, Izz as multiples of the model's, or a dict of the plant's own values,
# references): the airframes of issue 17
_MOVE = {"x": {"steps": [[1.0, 15.0]]}, "y": {"steps": [[1.0, -10.0]]}, "psi": {"steps": [[3.0, 2.5]]}}
AIRFRAMES = (
    # the random flight (mass +24 %, roll / pitch inertia -26 / -14 %, yaw +24 %)
    ("issue_lighter_frame", {"m": 0.6024, "Ixx": 2.83e-3, "Iyy": 3.30e-3, "Izz": 9.48e-3},
     {"x": {"steps": [[3.9, -9.7]]}, "y": {"steps": [[3.35, -17.1]]}, "psi": {"steps": [[6.65, 0.456]]}}),
    ("y10_roll_pitch_inertia_0.75", (1.0, 0.75, 0.75, 1.0), {"y": {"steps": [[1.0, 10.0]]}}),
    ("mass_1.3_inertia_0.7", (1.3, 0.7, 0.7, 0.7), _MOVE),
    ("mass_0.7_inertia_0.7", (0.7, 0.7, 0.7, 0.7), _MOVE),
    ("mass_1.3_inertia_1.3", (1.3, 1.3, 1.3, 1.3), _MOVE),
    ("mass_0.7_inertia_1.3", (0.7, 1.3, 1.3, 1.3), _MOVE),
)


def airframe_scenarios(nominal: QuadrotorParameters) -> list[tuple[str, dict, tuple]]:
    """(name, scenario document, plant ratios) of each AIRFRAMES case: no disturbance, the
    defaults of new scenarios, AIRFRAME_DURATION_S long."""
    out = []
    names = MOVED
    for name, r, ref in AIRFRAMES:
        if isinstance(r, dict):
            plant, r = dict(r), tuple(r[k] / getattr(nominal, k) for k in names)
        else:
            plant = {k: getattr(nominal, k) * q for k, q in zip(names, r)}
        out.append((name, {"scenario": {"name": name, "duration": AIRFRAME_DURATION_S, "tau_s": 0.05},
                           "plant": plant, "reference": ref,
                           "controller": {"angle_limit_deg": ANGLE_LIMIT_DEG}}, r))
    return out


def hover_balance_feasible(p: QuadrotorParameters, m: float, force_z: float, torques) -> bool:
    """Whether four rotor speeds in [margin, omega_max - margin] hold the weight minus F_z and
    cancel the three torques at zero tilt (thrust and torques are linear in the squared speeds
    w_i = omega_i^2); the margin is the controller's TARGET_MARGIN, left for attitude control."""
    lb = p.l * p.b
    K = np.array([[p.b, p.b, p.b, p.b], [0, -lb, 0, lb], [-lb, 0, lb, 0], [-p.d, p.d, -p.d, p.d]])
    w = np.linalg.solve(K, [m * p.g - force_z, -torques[0], -torques[1], -torques[2]])
    return bool(np.all(w >= TARGET_MARGIN ** 2) and np.all(w <= (p.omega_max - TARGET_MARGIN) ** 2))


def _fly(fmu_path, doc: dict, kind: str, index: int, name: str, f_xy: float, beyond: bool, rotor: bool,
         ratio: dict) -> FlightOutcome:
    """One flight's outcome; an exception is counted, never hidden."""
    from cosim.build import run_scenario

    try:
        sc = parse_scenario(doc, f"robustness flight {name}")
        res = run_scenario(fmu_path, sc, kind)
        x = res.x
        nan = bool(len(x) and not np.all(np.isfinite(x)))
        ang_k = np.degrees(np.nanmax(np.abs(x[:, [6, 8]]), axis=1)) if len(x) else np.zeros(0)
        ang = float(ang_k.max()) if len(x) else 0.0
        win = res.t >= res.t[-1] - FINAL_WINDOW_S + 1e-9 if len(x) else np.zeros(0, bool)
        err = float(np.nanmax(np.abs(x[win][:, [0, 2, 4]] - res.ref[win][:, :3]))) if win.any() else math.nan
        v, _ = verdict(res)
        return FlightOutcome(index, kind, res.completed, res.stop_reason, ang, err, f_xy, beyond, rotor, nan=nan,
                             verdict=v, peak_time_s=float(res.t[int(np.argmax(ang_k))]) if len(x) else math.nan,
                             max_yaw_rate=float(np.nanmax(np.abs(x[:, 11]))) if len(x) else math.nan,
                             worst_step_s=float(res.step_time.max()) if len(x) else math.nan, name=name,
                             plant_ratio=ratio)
    except Exception as exc:  # counted, never hidden
        return FlightOutcome(index, kind, False, "exception", math.nan, math.nan, f_xy, beyond, rotor,
                             exception=f"{type(exc).__name__}: {exc}", name=name, plant_ratio=ratio)


def run_flights(fmu_path: str | Path, n: int = 200, duration: float = 20.0, seed: int = 1,
                progress: Callable[[int, int], None] | None = None,
                controller: dict | None = None, airframes: bool = True) -> RobustnessReport:
    """Fly n random flights, alternating the parametrized and the full MPC, then (airframes) each
    AIRFRAMES case with both; `controller` adds [controller] keys to every flight (to compare loop
    options on the same flights)."""
    nominal = QuadrotorParameters.from_fmu(fmu_path)
    rng = np.random.default_rng(seed)
    report = RobustnessReport()
    fixed = airframe_scenarios(nominal) if airframes else []
    total = n + len(KINDS) * len(fixed)
    for i in range(n):
        kind = KINDS[i % 2]
        doc, f_xy, m = random_scenario(rng, i, nominal, duration)
        doc["controller"].update(controller or {})
        box = m * nominal.g * math.tan(math.radians(ANGLE_LIMIT_DEG))
        fz = next(d["amplitude"] for d in doc["disturbance"] if d["kind"] == "force" and d["axis"] == "z")
        tq = [d["amplitude"] for d in doc["disturbance"] if d["kind"] == "torque"]
        p = doc["plant"]
        ratio = {"m": p["m"] / nominal.m, "Ixx": p["Ixx"] / nominal.Ixx, "Iyy": p["Iyy"] / nominal.Iyy,
                 "Izz": p["Izz"] / nominal.Izz}
        report.flights.append(_fly(fmu_path, doc, kind, i, doc["scenario"]["name"], f_xy, f_xy > box,
                                   not hover_balance_feasible(nominal, m, fz, tq), ratio))
        if progress:
            progress(i + 1, total)
    for j, (name, doc, r) in enumerate(fixed):
        doc["controller"].update(controller or {})
        rotor = not hover_balance_feasible(nominal, doc["plant"]["m"], 0.0, (0.0, 0.0, 0.0))
        for kind in KINDS:
            report.flights.append(_fly(fmu_path, doc, kind, n + len(KINDS) * j + KINDS.index(kind), name, 0.0,
                                       False, rotor, dict(zip(MOVED, r))))
            if progress:
                progress(len(report.flights), total)
    return report


def _verdicts_text(v: dict) -> str:
    return ", ".join(f"{n} {k}" for k, n in v.items() if n) or "none"


def format_counts(c: dict) -> str:
    w, med = c["worst_steady_state_error_m"], c["median_steady_state_error_m"]
    lines = [
        f"flights: {c['flights']}  exceptions: {c['exceptions']}  NaN: {c['nan']}",
        f"verdicts: {_verdicts_text(c['verdicts'])} ({c['losses_of_control_unreported']} losses of control unreported)",
        f"rotor speeds outside [{TARGET_MARGIN:g}, omega_max - {TARGET_MARGIN:g}] rad/s needed to balance weight and "
        f"torques: {c['beyond_rotor_range']} flights ({c['beyond_rotor_range_lost']} lost)",
        f"horizontal force beyond m g tan(5 deg): {c['beyond_angle_box']} flights "
        f"({c['beyond_angle_box_lost']} lost, {c['constraint_violations_beyond_box']} above {ANGLE_TOL_DEG:g} deg)",
        f"within both: {c['inside']} flights, {c['inside_lost']} lost, {c['constraint_violations']} above "
        f"{ANGLE_TOL_DEG:g} deg; worst steady-state error "
        f"(largest |x|, |y|, |z| error over the last {FINAL_WINDOW_S:g} s of the flight; a 20 s flight with 20 m steps may "
        f"still be moving) {'n/a' if w is None else f'{w:.4f} m'}, median {'n/a' if med is None else f'{med:.4f} m'}",
    ]
    for kind, b in c["by_controller"].items():
        if not b["flights"]:
            continue
        top, step = b["inside_max_angle_deg"], b["inside_worst_step_s"]
        lines.append(f"  {kind} within both: {b['inside']} flights: {_verdicts_text(b['inside_verdicts'])}; "
                     f"{b['inside_above_tolerance']} above {ANGLE_TOL_DEG:g} deg (peak "
                     f"{'n/a' if top is None else f'{top:.3f} deg'}), worst step "
                     f"{'n/a' if step is None else f'{step * 1e3:.2f} ms'}")
    for a in c["airframes"]:
        lines.append(f"  airframe {a['name']}, {a['controller']}: {a['verdict']}, peak {a['max_angle_deg']:.3f} deg, "
                     f"worst step {a['worst_step_s'] * 1e3:.2f} ms")
    return "\n".join(lines)

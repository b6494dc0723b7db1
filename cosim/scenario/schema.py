"""The scenario file's schema: every key with its type, default, allowed range and unit.

The parser (cosim.scenario.parse) takes each key's type, default and range from here, and the
documentation's scenario reference is generated from the same table, so the two cannot drift.
Ranges that the MPC library enforces itself (controller.mpc) are its constants, imported."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

from controller.estimator import STD_RANGES  # where the filter exists (measured)
from controller.model import QuadrotorParameters
from controller.mpc import MAX_HORIZON, MAX_SLACK_WEIGHT, MAX_WEIGHT
from fmu_src.variables import PARAMETERS, STATE_NAMES, STATE_UNITS

TAU_S_MIN = 1e-4  # s: the shortest sampling time a scenario may ask for
REQUIRED = object()  # a key that has no default
COMPUTED = object()  # a default that depends on other keys (see Key.default_doc)

TYPES = (
    "number",
    "integer",
    "boolean",
    "string",
    "array",
    "table",
    "array of tables",
    "number or array",
    "number or string",
    "integer or array",
)


@dataclass(frozen=True)
class Key:
    """One key of a scenario file. `low`/`high` bound a number (`low_open`: strictly above low);
    `choices` the allowed strings; `default_doc` says how a COMPUTED default is found."""

    path: str
    type: str
    default: Any = None
    doc: str = ""
    unit: str = ""
    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False
    high_open: bool = False
    choices: tuple[str, ...] = ()
    default_doc: str = ""

    @property
    def section(self) -> str:
        return self.path.rsplit(".", 1)[0] if "." in self.path else ""

    @property
    def name(self) -> str:
        return self.path.rsplit(".", 1)[-1]

    @property
    def bounds(self) -> tuple[float, float, bool]:
        """(low, high, low_open): what the parser's number check takes."""
        return self.low, self.high, self.low_open

    def range_text(self) -> str:
        """The allowed values as the reference shows them."""
        if self.choices:
            return ", ".join(self.choices)
        if math.isinf(self.low) and math.isinf(self.high):
            return ""
        lo = "(" if self.low_open or math.isinf(self.low) else "["
        hi = ")" if self.high_open or math.isinf(self.high) else "]"
        return f"{lo}{self.low:g}, {self.high:g}{hi}"

    def default_text(self) -> str:
        if self.default is REQUIRED:
            return "required"
        if self.default is COMPUTED:
            return self.default_doc
        if isinstance(self.default, bool):
            return "true" if self.default else "false"
        if isinstance(self.default, str):
            return f'"{self.default}"'
        return "" if self.default is None else f"{self.default!r}"


SECTIONS = {  # top-level tables, in the order the reference shows them
    "scenario": "what is flown: duration, sampling time, preview",
    "initial_state": "the plant's state at t = 0 (default: hover at z = 10 m)",
    "plant": "the plant FMU's parameters (default: the FMU's start values)",
    "model": "the controller's model of the plant: its parameters where they differ from the plant's",
    "reference": "the regulated outputs' references, one table per channel x, y, z, psi",
    "trajectory": "a reference that moves x, y, z together (circle, figure-eight, smooth spline through waypoints)",
    "disturbance": "external forces and torques on the plant, one [[disturbance]] table each",
    "controller": "both MPCs' settings; [controller.full] and [controller.parametrized] override them",
    "estimator": "the state and disturbance estimator",
    "measurement": "noise added to what the plant reports",
    "loss_of_control": "when a run stops as lost",
}

CHANNELS = ("x", "y", "z", "psi")
POSITION_LIMIT = 1e4  # m: references and initial positions
ANGLE_RANGE = 2 * math.pi  # rad: yaw references
TILT_LIMIT = 80.0 * math.pi / 180  # rad: initial roll and pitch
PARAMETER_LIMIT = 1e6  # [plant] and [model] values (then checked against the FMU's own ranges)

_FMU_PARAMETERS = {p.name: p for p in PARAMETERS}
MODEL_PARAMETERS = tuple(QuadrotorParameters.__dataclass_fields__)


def _scenario() -> list[Key]:
    return [
        Key(
            "scenario.name",
            "string",
            COMPUTED,
            "names the default result folder out/<name>: 1-100 characters without / or \\",
            default_doc="the file's name without .toml",
        ),
        Key("scenario.description", "string", "", "free text, kept in summary.json"),
        Key(
            "scenario.duration",
            "number",
            REQUIRED,
            "length of the run, a whole number of tau_s",
            "s",
            0.0,
            86400.0,
            low_open=True,
        ),
        Key(
            "scenario.tau_s", "number", 0.05, "the controller's sampling time (the paper's 50 ms)", "s", TAU_S_MIN, 1.0
        ),
        Key(
            "scenario.preview",
            "boolean",
            COMPUTED,
            "give the controller the reference over its whole horizon instead of its value now",
            default_doc="true with a [trajectory], else false",
        ),
    ]


def _initial_state() -> list[Key]:
    out = []
    for name, unit in zip(STATE_NAMES, STATE_UNITS):
        lim = TILT_LIMIT if name in ("phi", "theta") else POSITION_LIMIT
        out.append(
            Key(f"initial_state.{name}", "number", 10.0 if name == "z" else 0.0, f"{name} at t = 0", unit, -lim, lim)
        )
    return out


def _parameters(section: str, names) -> list[Key]:
    out = []
    for n in names:
        p = _FMU_PARAMETERS[n]
        out.append(
            Key(
                f"{section}.{n}",
                "number",
                COMPUTED,
                p.description,
                p.unit,
                0.0,
                PARAMETER_LIMIT,
                low_open=p.strict,
                default_doc="the plant FMU's start value"
                if section == "plant"
                else "the plant's value ([plant], else the FMU's)",
            )
        )
    return out


def _reference() -> list[Key]:
    out = []
    for ch in CHANNELS:
        unit, lim = ("rad", ANGLE_RANGE) if ch == "psi" else ("m", POSITION_LIMIT)
        out += [
            Key(
                f"reference.{ch}.type",
                "string",
                "steps",
                "the shape of the reference",
                choices=("steps", "ramps", "waypoints"),
            ),
            Key(
                f"reference.{ch}.initial",
                "number",
                10.0 if ch == "z" else 0.0,
                "the value before the first step, ramp or waypoint",
                unit,
                -lim,
                lim,
            ),
            Key(
                f"reference.{ch}.steps",
                "array",
                [],
                "[[t, value], ...]: the reference jumps to value at t (times in [0, duration], not decreasing)",
                unit,
                -lim,
                lim,
            ),
            Key(
                f"reference.{ch}.ramps",
                "array",
                [],
                "[[t_start, t_end, value], ...]: linear from the previous value to value over [t_start, t_end]",
                unit,
                -lim,
                lim,
            ),
            Key(
                f"reference.{ch}.waypoints",
                "array",
                [],
                "[[t, value], ...]: linear between the points, held after the last (at least one)",
                unit,
                -lim,
                lim,
            ),
        ]
    return out


TRAJECTORY_TYPES = ("circle", "lemniscate", "minimum_jerk", "minimum_snap")
PERIODIC = "circle, lemniscate"
SPLINES = "minimum_jerk, minimum_snap"
MIN_PERIOD_STEPS = 4  # a trajectory's period is at least this many tau_s (fewer samples alias)
MAX_WAYPOINTS = 10_000


def _trajectory() -> list[Key]:
    """[trajectory]: each key's doc starts with the types it belongs to (parse checks them per type)."""
    return [
        Key(
            "trajectory.type",
            "string",
            REQUIRED,
            "the shape: x, y, z follow it together, "
            "starting from rest (psi follows [reference.psi] unless the waypoints carry it); with it "
            "[reference.x], [reference.y], [reference.z] are not allowed",
            choices=TRAJECTORY_TYPES,
        ),
        Key(
            "trajectory.centre",
            "array",
            REQUIRED,
            f"({PERIODIC}) [x, y, z]: the circle's centre, the eight's centre crossing",
            "m",
            -POSITION_LIMIT,
            POSITION_LIMIT,
        ),
        Key("trajectory.radius", "number", REQUIRED, "(circle) its radius", "m", 0.0, POSITION_LIMIT, low_open=True),
        Key(
            "trajectory.plane",
            "string",
            "xy",
            "(circle) the plane it lies in; phase_deg is measured from its first axis towards its second",
            choices=("xy", "xz", "yz"),
        ),
        Key("trajectory.phase_deg", "number", 0.0, "(circle) where on the circle it starts", "deg", -360.0, 360.0),
        Key(
            "trajectory.amplitude",
            "array",
            REQUIRED,
            "(lemniscate) [a_x, a_y, a_z], not all 0: axis i moves a_i sin(harmonics_i theta)",
            "m",
            0.0,
            POSITION_LIMIT,
        ),
        Key(
            "trajectory.harmonics",
            "array",
            [1, 2, 1],
            "(lemniscate) [k_x, k_y, k_z], integers: [1, 2, 1] is Gerono's figure-eight in x-y, tilted by z",
            "",
            1,
            8,
        ),
        Key(
            "trajectory.period",
            "number",
            REQUIRED,
            f"({PERIODIC}) one turn at full speed (at least {MIN_PERIOD_STEPS} tau_s)",
            "s",
            0.0,
            1e5,
            low_open=True,
        ),
        Key(
            "trajectory.start",
            "number",
            0.0,
            f"({PERIODIC}) it rests at its start point until then (before scenario.duration)",
            "s",
            0.0,
            86400.0,
        ),
        Key(
            "trajectory.loops",
            "number",
            COMPUTED,
            f"({PERIODIC}) turns (fractional allowed), then to rest",
            "",
            0.0,
            1e6,
            low_open=True,
            default_doc="none: on to the end of the run",
        ),
        Key(
            "trajectory.ramp",
            "number",
            COMPUTED,
            f"({PERIODIC}) the phase rate's smooth ramp from rest (and "
            "back to rest after the loops), at most loops x period",
            "s",
            0.0,
            1e5,
            low_open=True,
            default_doc="one period (or loops x period if shorter)",
        ),
        Key(
            "trajectory.direction",
            "string",
            "ccw",
            f"({PERIODIC}) ccw: the phase increases (a circle turns "
            "from the plane's first axis towards its second); cw: the other way",
            choices=("ccw", "cw"),
        ),
        Key(
            "trajectory.waypoints",
            "array",
            REQUIRED,
            f"({SPLINES}) [[t, x, y, z], ...] or [[t, x, y, z, psi], "
            f"...] (psi then follows it too): 2 to {MAX_WAYPOINTS} rows, t increasing in [0, duration]; at rest at "
            "the first and the last, held before and after",
            "s, m, rad",
            -POSITION_LIMIT,
            POSITION_LIMIT,
        ),
    ]


def _disturbance() -> list[Key]:
    return [
        Key(
            "disturbance.kind",
            "string",
            REQUIRED,
            "force: inertial frame, N; torque: body frame, N m",
            choices=("force", "torque"),
        ),
        Key(
            "disturbance.axis",
            "string",
            REQUIRED,
            "x, y, z for a force; phi, theta, psi for a torque",
            choices=("x", "y", "z", "phi", "theta", "psi"),
        ),
        Key(
            "disturbance.shape",
            "string",
            "step",
            "step: constant over its duration; gust: 1 - cos over its duration",
            choices=("step", "gust"),
        ),
        Key("disturbance.start", "number", 0.0, "when it begins, in [0, duration]", "s", 0.0, math.inf),
        Key(
            "disturbance.duration",
            "number",
            COMPUTED,
            "how long it lasts (required for a gust)",
            "s",
            0.0,
            math.inf,
            low_open=True,
            default_doc="to the end of the run (a step)",
        ),
        Key(
            "disturbance.amplitude",
            "number",
            0.0,
            "the force [N] within +-20 or the torque [N m] within +-1",
            "N or N m",
            -20.0,
            20.0,
        ),
    ]


KALMAN_DEFAULT = 'true with the Kalman filter ([estimator] kind = "kalman"), else false'
CONTROLLER_KEYS = [  # the MPCConfig fields a scenario sets, for both controllers or one ([controller.full] ...)
    Key("controller.horizon", "integer", 50, "prediction horizon N", "steps", 1, MAX_HORIZON),
    Key("controller.Q_y", "array", [50.0, 50.0, 100.0, 100.0], "4 output weights on x, y, z, psi", "", 0.0, MAX_WEIGHT),
    Key(
        "controller.Q_u", "array", [1.0, 1.0, 1.0, 1.0], "4 input weights (rotors 1-4), not all 0", "", 0.0, MAX_WEIGHT
    ),
    Key(
        "controller.angle_limit_deg",
        "number",
        5.0,
        "the box on phi and theta at every predicted step",
        "deg",
        0.0,
        85.0,
        low_open=True,
        high_open=True,
    ),
    Key(
        "controller.angle_backoff_deg",
        "number",
        0.0,
        "tightening of the predicted angle bound (below angle_limit_deg)",
        "deg",
        0.0,
        85.0,
        high_open=True,
    ),
    Key("controller.u_min", "number", 0.0, "lowest rotor speed command", "rad/s", 0.0, math.inf),
    Key(
        "controller.u_max",
        "number",
        COMPUTED,
        "highest rotor speed command (above u_min)",
        "rad/s",
        0.0,
        math.inf,
        low_open=True,
        default_doc="the model's omega_max",
    ),
    Key(
        "controller.delta_min",
        "number",
        COMPUTED,
        "most negative change of a rotor command per step",
        "rad/s",
        -math.inf,
        0.0,
        high_open=True,
        default_doc="the rotor's drag-only deceleration over tau_s",
    ),
    Key(
        "controller.delta_max",
        "number",
        COMPUTED,
        "largest change of a rotor command per step",
        "rad/s",
        0.0,
        math.inf,
        low_open=True,
        default_doc="the motor's acceleration at omega_max over tau_s",
    ),
    Key(
        "controller.solver",
        "string",
        "auto",
        "QP back-end: auto (native for the parametrized MPC, daqp for the "
        "full), daqp, native, osqp, qpoases, qpoases_cold",
    ),
    Key("controller.soft_constraints", "boolean", True, "angle rows with an exactly penalised slack"),
    Key(
        "controller.slack_weight",
        "number",
        COMPUTED,
        "weight of the slack's penalty",
        "",
        0.0,
        MAX_SLACK_WEIGHT,
        low_open=True,
        default_doc="1e9 with the Kalman filter, else 1e7",
    ),
    Key(
        "controller.terminal_cost",
        "boolean",
        COMPUTED,
        "LQR cost-to-go on the last predicted state",
        default_doc=KALMAN_DEFAULT,
    ),
    Key(
        "controller.torque_uncertainty",
        "number",
        COMPUTED,
        "fraction of torque per unit input the plant may lack or exceed: tightens the angle bound",
        "",
        0.0,
        1.0,
        high_open=True,
        default_doc="0.15 with the Kalman filter, else 0",
    ),
    Key(
        "controller.Q_du",
        "array",
        COMPUTED,
        "4 input-rate weights on u(k+i) - u(k+i-1) (rotors 1-4), the first move against the applied u(k-1)",
        "",
        0.0,
        MAX_WEIGHT,
        default_doc="full MPC with the Kalman filter 30 each, else 0",
    ),
    Key(
        "controller.rate_reserve",
        "number",
        COMPUTED,
        "share of the rotor rate limits (delta_min, delta_max) that "
        "the planned moves after the first leave unused, for the next steps' corrections",
        "",
        0.0,
        1.0,
        high_open=True,
        default_doc="full MPC with the Kalman filter 0.5, else 0",
    ),
    Key(
        "controller.max_speed",
        "number or string",
        COMPUTED,
        "bound on the predicted horizontal speeds: a speed, "
        '"auto" (what the angle box can brake to rest within the horizon against the estimated disturbance) or '
        '"none"',
        "m/s",
        0.0,
        1000.0,
        low_open=True,
        default_doc='"auto" with the Kalman filter, else "none"',
    ),
    Key(
        "controller.slack_quadratic",
        "number",
        COMPUTED,
        "quadratic weight of the slack (its linear weight is slack_weight)",
        "",
        0.0,
        MAX_SLACK_WEIGHT,
        low_open=True,
        default_doc="slack_weight with the Kalman filter, else 100",
    ),
    Key(
        "controller.prediction",
        "string",
        COMPUTED,
        "the MPC's prediction model: hover (the paper's, linearised "
        "at hover) or ltv (relinearised along its plan every sample, with the reference's flatness feed-forward; "
        'exact at any psi, so yaw_frame is not used; no virtual_input, no [model] source = "fmu")',
        choices=("hover", "ltv"),
        default_doc="hover",
    ),
]
LOOP_KEYS = [  # the loop around the MPC, [controller] only (virtual_input also per controller)
    Key(
        "controller.offset_free",
        "boolean",
        COMPUTED,
        "predict with the estimated disturbances and pay for the "
        "input away from their steady-state target (needs the Kalman filter)",
        default_doc=KALMAN_DEFAULT,
    ),
    Key(
        "controller.yaw_frame",
        "boolean",
        COMPUTED,
        "solve in a frame turned by the measured yaw",
        default_doc=KALMAN_DEFAULT,
    ),
    Key(
        "controller.virtual_input",
        "boolean",
        COMPUTED,
        "work on nu = (omega^2 + omega_h^2) / (2 omega_h), on "
        'which thrust and torques are affine (not with prediction = "ltv")',
        default_doc=KALMAN_DEFAULT + ', false with prediction = "ltv"',
    ),
]
BASIS_KEYS = [
    Key(
        "controller.parametrization.n_e",
        "integer or array",
        2,
        "exponentials per rotor (one, or one per rotor); "
        "with alpha and beta they must stay apart over the horizon (at most horizon modes, basis condition number "
        "<= 1e6: the error names the range allowed at that horizon and tau_s)",
        "",
        1,
        20,
    ),
    Key(
        "controller.parametrization.alpha",
        "number or array",
        0.1,
        "settling time of the first mode (one, or one per rotor), eq. 23",
        "s",
        0.0,
        100.0,
        low_open=True,
    ),
    Key(
        "controller.parametrization.beta",
        "number",
        2.0,
        "spread of the modes: mode l is ((l-1) beta + 1) times slower than the first, eq. 23",
        "",
        1.0,
        1e3,
        low_open=True,
    ),
]


def _estimator() -> list[Key]:
    return [
        Key(
            "estimator.kind",
            "string",
            "kalman",
            "kalman: steady-state Kalman filter of the state and six constant "
            "disturbances; none: the controller gets the measured state",
            choices=("kalman", "none"),
        ),
        Key(
            "estimator.measurement_std",
            "array",
            COMPUTED,
            "12 standard deviations of the measured state",
            "SI",
            *STD_RANGES["measurement_std"],
            default_doc="1 cm, 1 cm/s, 0.1 deg, 0.1 deg/s, or [measurement]'s if larger",
        ),
        Key(
            "estimator.process_std",
            "array",
            COMPUTED,
            "12 standard deviations of the state's process noise per step",
            "SI",
            *STD_RANGES["process_std"],
            default_doc="1e-4 on positions and angles, 1e-3 on their rates (EstimatorConfig)",
        ),
        Key(
            "estimator.disturbance_std",
            "array",
            COMPUTED,
            "6 standard deviations of the disturbances' random walk per step",
            "m/s^2, rad/s^2",
            *STD_RANGES["disturbance_std"],
            default_doc="0.02 each (EstimatorConfig)",
        ),
    ]


def _measurement() -> list[Key]:
    out = [
        Key(f"measurement.{n}_std", "number", 0.0, f"standard deviation of the noise on {n}", u, 0.0, 100.0)
        for n, u in zip(STATE_NAMES, STATE_UNITS)
    ]
    return out + [Key("measurement.seed", "integer", 0, "seed of the noise", "", 0, 2**63 - 1)]


def _loss_of_control() -> list[Key]:
    return [
        Key(
            "loss_of_control.attitude_deg",
            "number",
            60.0,
            "the run stops as lost when |phi| or |theta| leaves this",
            "deg",
            0.0,
            89.0,
            low_open=True,
        ),
        Key(
            "loss_of_control.position_error_m",
            "number",
            50.0,
            "... or the distance to the reference exceeds this",
            "m",
            0.0,
            1e6,
            low_open=True,
        ),
        Key(
            "loss_of_control.tilt_multiple",
            "number",
            3.0,
            "... or |phi| or |theta| exceeds this multiple of the "
            "controller's angle_limit_deg (the tighter of this and attitude_deg counts)",
            "",
            1.0,
            100.0,
            low_open=True,
        ),
        Key(
            "loss_of_control.yaw_rate",
            "number",
            2 * math.pi,
            "... or |psi_dot| exceeds this (a spinning vehicle)",
            "rad/s",
            0.0,
            1e3,
            low_open=True,
        ),
    ]


KEYS: tuple[Key, ...] = (
    *_scenario(),
    *_initial_state(),
    *_parameters("plant", [p.name for p in PARAMETERS]),
    Key(
        "model.source",
        "string",
        "casadi",
        "where the controller's linear model comes from: the CasADi model, or the FMU's own directional derivatives",
        choices=("casadi", "fmu"),
    ),
    *_parameters("model", MODEL_PARAMETERS),
    *_reference(),
    *_trajectory(),
    *_disturbance(),
    *CONTROLLER_KEYS,
    *LOOP_KEYS,
    *BASIS_KEYS,
    Key("controller.full", "table", {}, "the full MPC's own values of any key of CONTROLLER_KEYS, and virtual_input"),
    Key("controller.parametrized", "table", {}, "the parametrized MPC's own values, likewise"),
    *_estimator(),
    *_measurement(),
    *_loss_of_control(),
)
SCHEMA: dict[str, Key] = {k.path: k for k in KEYS}


@functools.cache
def names_in(section: str) -> tuple[str, ...]:
    """The keys allowed directly inside `section` ('' for the top level); computed once per section
    (a sweep validates thousands of scenarios)."""
    if not section:
        return tuple(SECTIONS)
    return tuple(
        dict.fromkeys(k.path[len(section) + 1 :].split(".")[0] for k in KEYS if k.path.startswith(section + "."))
    )

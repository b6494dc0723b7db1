"""The plant's variables: the ONE table of names, value references, causality, units, start
values, ranges and descriptions. `fmu_src.generate` writes from it the C value references,
names, defaults and parameter ranges (variables.h/.c) and both modelDescription.xml files;
Python reads the state names and units from here. Generated files are never edited by hand."""

from __future__ import annotations

import math
from dataclasses import dataclass

MODEL_IDENTIFIER = "Quadrotor"
INSTANTIATION_TOKEN = "{8f10679a-cefb-541f-9a5d-0a0d0c0f0001}"
MODEL_DESCRIPTION = (
    "Nonlinear quadrotor (Euler-Lagrange, + configuration) driven by four rotor speeds; "
    'states in the order of the paper "Parametrized Model Predictive Control to Quadrotor"'
)
VERSION = "0.2.0"
DEFAULT_EXPERIMENT = {"startTime": "0", "stopTime": "10", "tolerance": "1e-06", "stepSize": "0.05"}

# name -> (SI base units, display unit and factor or None)
UNITS = {
    "s": ({"s": 1}, None),
    "m": ({"m": 1}, None),
    "m/s": ({"m": 1, "s": -1}, None),
    "m/s2": ({"m": 1, "s": -2}, None),
    "rad": ({"rad": 1}, ("deg", 180 / math.pi)),
    "rad/s": ({"rad": 1, "s": -1}, ("deg/s", 180 / math.pi)),
    "rad/s2": ({"rad": 1, "s": -2}, None),
    "kg": ({"kg": 1}, None),
    "kg.m2": ({"kg": 1, "m": 2}, None),
    "N": ({"kg": 1, "m": 1, "s": -2}, None),
    "N.m": ({"kg": 1, "m": 2, "s": -2}, None),
    "N.s2": ({"kg": 1, "m": 1}, None),
    "N.m.s2": ({"kg": 1, "m": 2}, None),
    "N.s/m": ({"kg": 1, "s": -1}, None),
}

LOG_CATEGORIES = {
    "logStatusWarning": "Warnings: rotor speed commands outside [0, omega_max]",
    "logStatusError": "Errors: refused calls, invalid inputs or parameters, diverged state",
    "logCalls": "Function calls",
}


@dataclass(frozen=True)
class Variable:
    """One scalar Real variable. `group` is its role in the C core (a contiguous block of value
    references); `low`/`strict` the parameter range (value >= low, or > low when strict)."""

    name: str
    group: str  # time, state, acceleration, rotor, force, torque, rotor_actual, parameter, hover
    unit: str
    description: str
    start: float | None = None
    low: float | None = None
    strict: bool = False
    derivative_of: str | None = None  # for an acceleration or a velocity: the state it differentiates
    depends_on: tuple[str, ...] = ()  # derivatives: states and inputs it depends on (ModelStructure)


_ROTORS = ("omega1", "omega2", "omega3", "omega4")
_ROT_STATES = ("phi", "phi_dot", "theta", "theta_dot", "psi_dot")


def _parameters():
    """Madani & Benallegue (2006) vehicle, see reference.md "Physical parameters"."""
    P = lambda n, u, v, d, strict=True, low=0.0: Variable(n, "parameter", u, d, start=v, low=low, strict=strict)  # noqa: E731
    return (
        P("m", "kg", 0.486, "Mass (> 0)"),
        P("l", "m", 0.25, "Arm length, centre to rotor (> 0)"),
        P("b", "N.s2", 2.9842e-5, "Thrust coefficient, f_i = b omega_i^2 (> 0)"),
        P("d", "N.m.s2", 3.2320e-7, "Drag-torque coefficient, tauM_i = d omega_i^2 (>= 0)", strict=False),
        P("Ixx", "kg.m2", 3.8278e-3, "Body inertia about x (> 0)"),
        P("Iyy", "kg.m2", 3.8278e-3, "Body inertia about y (> 0)"),
        P("Izz", "kg.m2", 7.6566e-3, "Body inertia about z (> 0)"),
        P("Jr", "kg.m2", 2.8385e-5, "Rotor inertia, gyroscopic term (>= 0)", strict=False),
        P("g", "m/s2", 9.81, "Gravity, along -z (> 0)"),
        P(
            "A_x",
            "N.s/m",
            0.0,
            "Linear translational drag along x (>= 0; Madani and Benallegue: 5.567e-4)",
            strict=False,
        ),
        P(
            "A_y",
            "N.s/m",
            0.0,
            "Linear translational drag along y (>= 0; Madani and Benallegue: 5.567e-4)",
            strict=False,
        ),
        P(
            "A_z",
            "N.s/m",
            0.0,
            "Linear translational drag along z (>= 0; Madani and Benallegue: 6.354e-4)",
            strict=False,
        ),
        P("omega_max", "rad/s", 250.0, "Largest rotor speed (> 0); commands are saturated to [0, omega_max]"),
        P(
            "tau_rotor",
            "s",
            0.0,
            "First-order rotor lag time constant (0 = ideal rotor; > 0 co-simulation only)",
            strict=False,
        ),
        P("max_step", "s", 1.0e-3, "Longest RK4 sub-step inside a doStep (> 0)"),
    )


PARAMETERS = _parameters()
_START = {p.name: p.start for p in PARAMETERS}


def omega_hover(m: float, g: float, b: float) -> float:
    """Hover rotor speed: b sum(omega^2) = m g with four equal rotors."""
    return math.sqrt(m * g / (4.0 * b))


HOVER = omega_hover(_START["m"], _START["g"], _START["b"])


def _states():
    S = lambda n, u, d, start=0.0: Variable(n, "state", u, d, start=start)  # noqa: E731
    V = lambda n, u, d, of: Variable(n, "state", u, d, start=0.0, derivative_of=of, depends_on=(n,))  # noqa: E731
    return (
        S("x", "m", "Position x, inertial frame"),
        V("x_dot", "m/s", "Velocity along x", "x"),
        S("y", "m", "Position y, inertial frame"),
        V("y_dot", "m/s", "Velocity along y", "y"),
        S("z", "m", "Altitude z, inertial frame, up positive", start=10.0),
        V("z_dot", "m/s", "Vertical velocity", "z"),
        S("phi", "rad", "Roll angle (Z-Y-X Euler)"),
        V("phi_dot", "rad/s", "Roll rate (Euler angle derivative)", "phi"),
        S("theta", "rad", "Pitch angle; |theta| must stay below 85 deg"),
        V("theta_dot", "rad/s", "Pitch rate (Euler angle derivative)", "theta"),
        S("psi", "rad", "Yaw angle"),
        V("psi_dot", "rad/s", "Yaw rate (Euler angle derivative)", "psi"),
    )


def _accelerations():
    """Derivatives of the velocity states, with what eq. (1) makes each depend on."""
    A = lambda n, u, d, of, deps: Variable(n, "acceleration", u, d, derivative_of=of, depends_on=deps)  # noqa: E731
    att = ("phi", "theta", "psi")
    return (
        A("x_ddot", "m/s2", "Acceleration along x", "x_dot", (*att, "x_dot", *_ROTORS, "F_ext_x")),
        A("y_ddot", "m/s2", "Acceleration along y", "y_dot", (*att, "y_dot", *_ROTORS, "F_ext_y")),
        A("z_ddot", "m/s2", "Vertical acceleration", "z_dot", ("phi", "theta", "z_dot", *_ROTORS, "F_ext_z")),
        A(
            "phi_ddot",
            "rad/s2",
            "Roll acceleration",
            "phi_dot",
            (*_ROT_STATES, *_ROTORS, "tau_ext_phi", "tau_ext_theta", "tau_ext_psi"),
        ),
        A(
            "theta_ddot",
            "rad/s2",
            "Pitch acceleration",
            "theta_dot",
            (*_ROT_STATES, *_ROTORS, "tau_ext_theta", "tau_ext_psi"),
        ),
        A(
            "psi_ddot",
            "rad/s2",
            "Yaw acceleration",
            "psi_dot",
            (*_ROT_STATES, *_ROTORS, "tau_ext_theta", "tau_ext_psi"),
        ),
    )


def _inputs():
    rotor_desc = (
        "Rotor 1 speed command (front, -x side); saturated to [0, omega_max] in the plant",
        "Rotor 2 speed command; saturated to [0, omega_max] in the plant",
        "Rotor 3 speed command; saturated to [0, omega_max] in the plant",
        "Rotor 4 speed command; saturated to [0, omega_max] in the plant",
    )
    rotors = tuple(Variable(n, "rotor", "rad/s", d, start=HOVER) for n, d in zip(_ROTORS, rotor_desc))
    F = lambda n, g, u, d: Variable(n, g, u, d, start=0.0)  # noqa: E731
    return rotors + (
        F("F_ext_x", "force", "N", "External force along x, inertial frame (wind)"),
        F("F_ext_y", "force", "N", "External force along y, inertial frame (wind)"),
        F("F_ext_z", "force", "N", "External force along z, inertial frame"),
        F("tau_ext_phi", "torque", "N.m", "External torque about the body x axis"),
        F("tau_ext_theta", "torque", "N.m", "External torque about the body y axis"),
        F("tau_ext_psi", "torque", "N.m", "External torque about the body z axis"),
    )


def _actual():
    return tuple(
        Variable(
            f"{n}_actual",
            "rotor_actual",
            "rad/s",
            f"Rotor {i} speed acting on the body (saturated, lagged)",
            depends_on=(n,),
        )
        for i, n in enumerate(_ROTORS, 1)
    )


# In value-reference order: vr = position in this tuple. `time` (vr 0) is declared in FMI 3.0
# only (FMI 2.0 importers built on the FMI Library complain about an explicit one).
VARIABLES: tuple[Variable, ...] = (
    Variable("time", "time", "s", "Simulation time"),
    *_states(),
    *_accelerations(),
    *_inputs(),
    *_actual(),
    *PARAMETERS,
    Variable("omega_hover", "hover", "rad/s", "Hover rotor speed sqrt(m g / (4 b))"),
)
VR = {v.name: i for i, v in enumerate(VARIABLES)}
BY_NAME = {v.name: v for v in VARIABLES}

STATE_NAMES = tuple(v.name for v in VARIABLES if v.group == "state")
STATE_UNITS = tuple(v.unit for v in VARIABLES if v.group == "state")
INPUT_NAMES = tuple(v.name for v in VARIABLES if v.group == "rotor")
DISTURBANCE_NAMES = tuple(v.name for v in VARIABLES if v.group in ("force", "torque"))
PARAMETER_NAMES = tuple(p.name for p in PARAMETERS)
POSITIVE_PARAMETERS = tuple(p.name for p in PARAMETERS if p.strict)  # must be > 0

"""Scenario files (TOML) to Scenario: every key checked before anything runs; a problem raises
ScenarioError naming the file, the key and the allowed range."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from controller.estimator import STD_SIZES
from controller.model import STATE_NAMES, QuadrotorParameters
from controller.mpc import MPCConfig
from cosim.scenario.schema import (
    COMPUTED,
    CONTROLLER_KEYS,
    LOOP_KEYS,
    REQUIRED,
    SCHEMA,
    Key,
    names_in,
)
from cosim.scenario.signals import (
    CHANNELS,
    FORCE_AXES,
    TORQUE_AXES,
    Disturbance,
    Reference,
    TrajectoryChannel,
)
from cosim.scenario.spec import LossOfControl, Scenario, ScenarioError
from cosim.scenario.trajectory import parse_trajectory
from fmu_src.variables import PARAMETER_NAMES as FMU_PARAMETERS
from fmu_src.variables import POSITIVE_PARAMETERS

PARAMETER_NAMES = tuple(QuadrotorParameters.__dataclass_fields__)
MODEL_SOURCES = ("casadi", "fmu")  # where the controller's linear model comes from
PLANT_ONLY = tuple(n for n in FMU_PARAMETERS if n not in PARAMETER_NAMES)  # the controller's model has not these
STRICTLY_POSITIVE = POSITIVE_PARAMETERS  # from the FMU's variable table (g included: the FMU refuses g <= 0)
MEMORY_LIMIT = 2 << 30  # bytes: the most one run's recorded arrays may need


DEFAULT_TORQUE_UNCERTAINTY = 0.15  # [controller] torque_uncertainty of new scenarios (see parse_scenario)
KALMAN_SLACK_WEIGHT = 1e9  # [controller] slack_weight of new scenarios (with the terminal cost)
# the full MPC's defaults in new scenarios for a plant off its model by up to +-30 % (docs/explanation/
# robustness.md, "A full MPC that survives model error"); the parametrized MPC's exponentials are smooth without them
FULL_KALMAN_DEFAULTS = {"Q_du": (30.0, 30.0, 30.0, 30.0), "rate_reserve": 0.5, "torque_uncertainty": 0.3}
DEFAULT_PREDICTION = "hover"  # [controller] prediction of new scenarios (docs/explanation/prediction.md)
_CONTROLLER = {k.name: k for k in CONTROLLER_KEYS}  # MPCConfig fields, in [controller] and its overrides
_CONTROLLER_LOOP = {k.name: k for k in LOOP_KEYS}  # the loop around the MPC
_OVERRIDES = ("full", "parametrized")


class _Checker:
    """The checks of one file: each raises ScenarioError naming the file, the key and what is allowed.
    `get` takes the key's type, default and range from the schema (cosim.scenario.schema)."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str, msg: str):
        raise ScenarioError(f"{self.source}: {key}: {msg}")

    def table(self, value, key: str) -> dict:
        if not isinstance(value, dict):
            self.fail(key, f"must be a table, got {type(value).__name__}")
        return value

    def section(self, data: dict, section: str, shown: str | None = None) -> dict:
        """data[last part of section] as a table whose keys are all in the schema."""
        tab = self.table(data.get(section.rsplit(".", 1)[-1], {}), shown or section)
        self.keys(tab, names_in(section), shown or section)
        return tab

    def keys(self, table: dict, allowed, key: str):
        for k in table:
            if k not in allowed:
                self.fail(f"{key}.{k}" if key else k, f"unknown key (allowed: {', '.join(sorted(allowed))})")

    def number(self, value, key: str, lo=-math.inf, hi=math.inf, lo_open=False, integer=False, hi_open=False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and not isinstance(value, int)):
            self.fail(key, f"must be {'an integer' if integer else 'a number'}, got {value!r}")
        try:
            v = float(value)
        except OverflowError:  # a TOML integer such as 10**400 has no float
            v = math.inf if value > 0 else -math.inf
        if not math.isfinite(v) or v < lo or v > hi or (lo_open and v <= lo) or (hi_open and v >= hi):
            rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
            shown = repr(value) if len(repr(value)) <= 40 else f"{repr(value)[:12]}... ({len(repr(value))} digits)"
            self.fail(key, f"= {shown} is out of range {rng}")
        return int(value) if integer else v

    def typed(self, value, typ, key: str):
        if typ is float:
            return self.number(value, key)
        if typ is int:
            return self.number(value, key, integer=True)
        if typ is bool and not isinstance(value, bool):
            self.fail(key, f"must be true or false, got {value!r}")
        if typ is str and not isinstance(value, str):
            self.fail(key, f"must be a string, got {value!r}")
        if typ is list and not isinstance(value, list):
            self.fail(key, f"must be an array, got {value!r}")
        return value

    def check(self, value, key: Key, shown: str):
        """`value` of schema key `key` (shown to the user as `shown`), checked by the key's type and range."""
        if key.type in ("number", "integer"):
            return self.number(value, shown, key.low, key.high, key.low_open, key.type == "integer", key.high_open)
        if key.type == "boolean":
            return self.typed(value, bool, shown)
        if key.type == "string":
            self.typed(value, str, shown)
            if key.choices and value not in key.choices:
                self.fail(shown, f"= {value!r}: allowed {', '.join(key.choices)}")
            return value
        if key.type == "array":
            return self.typed(value, list, shown)
        return value  # "number or array" and the like: checked element by element by the caller

    def get(self, tab: dict, path: str, shown: str | None = None, default=None):
        """tab's value of the schema key `path` (or its default; `default` for a COMPUTED one), checked."""
        key = SCHEMA[path]
        shown = shown or path
        if key.name not in tab:
            if key.default is REQUIRED:
                self.fail(shown, "is required")
            value = default if key.default is COMPUTED else key.default
            return value if key.default is COMPUTED else self.check(value, key, shown)
        return self.check(tab[key.name], key, shown)

    def numbers(self, values, key: Key, shown: str, size: int | None = None, what: str = "values") -> tuple:
        """An array of numbers in key's range (of `size` entries when given), as a tuple."""
        if not isinstance(values, list) or (size is not None and len(values) != size):
            self.fail(shown, f"must be an array of {size} {what}")
        return tuple(
            self.number(
                q, f"{shown}[{j}]", key.low, key.high, key.low_open, key.type.startswith("integer"), key.high_open
            )
            for j, q in enumerate(values)
        )


def _reference(c: _Checker, refs: dict, ch: str, duration: float) -> Reference:
    key = f"reference.{ch}"
    tab = c.section(refs, key)
    kind = c.get(tab, f"{key}.type")
    initial = c.get(tab, f"{key}.initial")
    for other in ("steps", "ramps", "waypoints"):
        if other != kind and other in tab:
            c.fail(f"{key}.{other}", f"does not go with type = {kind!r}")
    vkey = SCHEMA[f"{key}.{kind}"]
    lim = (vkey.low, vkey.high)
    raw = tab.get(kind, [])
    if not isinstance(raw, list):
        c.fail(f"{key}.{kind}", "must be an array of arrays")
    width = 3 if kind == "ramps" else 2
    points, last_t = [], -math.inf
    for i, p in enumerate(raw):
        k = f"{key}.{kind}[{i}]"
        if not isinstance(p, list) or len(p) != width:
            c.fail(k, f"must be [{'t_start, t_end, value' if width == 3 else 't, value'}]")
        t0 = c.number(p[0], f"{k} time", 0.0, duration)
        if t0 < last_t:
            c.fail(k, f"times must not decrease (previous {last_t:g} s)")
        if width == 3:
            t1 = c.number(p[1], f"{k} end time", t0, duration)
            if t1 <= t0:
                c.fail(k, "end time must be after the start time")
            points.append((t0, t1, c.number(p[2], f"{k} value", *lim)))
            last_t = t1
        else:
            points.append((t0, c.number(p[1], f"{k} value", *lim)))
            last_t = t0
    if kind == "waypoints" and not points:
        c.fail(f"{key}.waypoints", "needs at least one [t, value]")
    return Reference(kind, initial, tuple(points))


def _disturbance(c: _Checker, d: Any, i: int, duration: float) -> Disturbance:
    key = f"disturbance[{i}]"
    d = c.table(d, key)
    c.keys(d, names_in("disturbance"), key)
    if "kind" not in d:
        c.fail(f"{key}.kind", "is required: allowed force (inertial frame, N), torque (body frame, N m)")
    kind = c.get(d, "disturbance.kind", f"{key}.kind")
    axes = FORCE_AXES if kind == "force" else TORQUE_AXES
    axis = d.get("axis")
    if axis not in axes:
        c.fail(f"{key}.axis", f"= {axis!r}: allowed {', '.join(axes)} for a {kind}")
    shape = c.get(d, "disturbance.shape", f"{key}.shape")
    start = c.number(d.get("start", 0.0), f"{key}.start", 0.0, duration)
    if shape == "gust" and "duration" not in d:
        c.fail(f"{key}.duration", "is required for a gust")
    dur = c.get(d, "disturbance.duration", f"{key}.duration", default=math.inf)
    amp_lim = 20.0 if kind == "force" else 1.0
    amp = c.number(d.get("amplitude", 0.0), f"{key}.amplitude", -amp_lim, amp_lim)
    return Disturbance(kind, axis, shape, start, dur, amp)


def _controller_fields(c: _Checker, tab: dict, shown: str) -> dict:
    """The MPCConfig fields set in [controller] or one of its overrides, each checked."""
    out = {}
    for k, v in tab.items():
        if k == "virtual_input":
            continue
        if k not in _CONTROLLER:
            c.fail(f"{shown}.{k}", f"unknown key (allowed: {', '.join(sorted(_CONTROLLER))})")
        key = _CONTROLLER[k]
        if k in ("Q_y", "Q_u", "Q_du"):
            c.check(v, key, f"{shown}.{k}")
            if len(v) != 4:
                c.fail(f"{shown}.{k}", f"needs 4 weights, got {len(v)}")
            v = c.numbers(v, key, f"{shown}.{k}")
        elif k == "max_speed":
            if isinstance(v, str):
                if v not in ("auto", "none"):
                    c.fail(f"{shown}.{k}", f'= {v!r}: allowed a speed in (0, 1000] m/s, "auto" or "none"')
                v = None if v == "none" else v
            else:
                v = c.number(v, f"{shown}.{k}", key.low, key.high, key.low_open)
        else:
            v = c.check(v, key, f"{shown}.{k}")
        out[k] = v
    return out


def _basis(c: _Checker, ctl: dict) -> dict:
    basis = c.section(ctl, "controller.parametrization")
    for k, v in basis.items():
        key, shown = SCHEMA[f"controller.parametrization.{k}"], f"controller.parametrization.{k}"
        if isinstance(v, list):
            if len(v) not in (1, 4):
                c.fail(shown, f"needs 1 value or 4 (one per rotor), got {len(v)}")
            c.numbers(v, key, shown)
        elif key.type == "number":
            c.check(v, key, shown)
        else:
            c.numbers([v], key, shown)
    return {k: (tuple(v) if isinstance(v, list) else v) for k, v in basis.items()}


def parse_scenario(data: dict, source: str = "<scenario>") -> Scenario:
    """Validate a parsed TOML document and build the Scenario."""
    c = _Checker(source)
    c.keys(data, names_in(""), "")
    sc = c.section(data, "scenario")
    duration = c.get(sc, "scenario.duration")
    tau_s = c.get(sc, "scenario.tau_s")
    if tau_s > duration:
        c.fail("scenario.tau_s", f"= {tau_s} is longer than scenario.duration = {duration}")
    if abs(duration / tau_s - round(duration / tau_s)) > 1e-9 * duration / tau_s:
        c.fail("scenario.duration", f"= {duration} is not a whole number of tau_s = {tau_s} steps")
    name = c.get(sc, "scenario.name", default=Path(source).stem)
    if not name or name in (".", "..") or len(name) > 100 or any(ch in name for ch in "/\\\0"):
        c.fail(
            "scenario.name",
            f"= {name[:40]!r}: it names the default result folder out/<name>, so 1-100 characters without / or \\",
        )
    desc = c.get(sc, "scenario.description")
    # a trajectory is flown with preview unless the file says otherwise: a moving reference held
    # constant over the horizon is always behind
    preview = c.get(sc, "scenario.preview", default="trajectory" in data)

    init = c.section(data, "initial_state")
    x0 = np.array([c.get(init, f"initial_state.{k}") for k in STATE_NAMES])

    def params(section: str, tab: dict) -> dict:
        return {k: c.get(tab, f"{section}.{k}") for k in tab}

    plant = params("plant", c.section(data, "plant"))
    model_tab = dict(c.section(data, "model"))
    model_source = c.get(model_tab, "model.source")
    model_tab.pop("source", None)
    model = params("model", model_tab)

    refs_tab = c.section(data, "reference")
    refs = {ch: _reference(c, refs_tab, ch, duration) for ch in CHANNELS}
    traj = parse_trajectory(c, data["trajectory"], duration, tau_s) if "trajectory" in data else None
    if traj is not None:
        for ch in traj.channels:
            if ch in refs_tab:
                c.fail(
                    f"reference.{ch}",
                    f"{ch} follows [trajectory] (type = {traj.kind!r}): leave it out or drop the trajectory",
                )
            refs[ch] = TrajectoryChannel(traj, ch)

    raw_d = data.get("disturbance", [])
    if not isinstance(raw_d, list):
        c.fail("disturbance", "must be an array of tables ([[disturbance]])")
    dists = [_disturbance(c, d, i, duration) for i, d in enumerate(raw_d)]

    ctl = c.section(data, "controller")
    est = c.section(data, "estimator")
    est_kind = c.get(est, "estimator.kind")
    kalman = est_kind == "kalman"
    est_fields = {}
    for k, size in STD_SIZES.items():
        if k in est:
            est_fields[k] = c.numbers(est[k], SCHEMA[f"estimator.{k}"], f"estimator.{k}", size, "standard deviations")
    offset_free = c.get(ctl, "controller.offset_free", default=kalman)
    if offset_free and not kalman:
        c.fail("controller.offset_free", '= true needs the disturbance estimate: [estimator] kind = "kalman"')
    yaw = c.get(ctl, "controller.yaw_frame", default=kalman)

    meas = c.section(data, "measurement")
    m_std = None
    if any(k != "seed" for k in meas):
        m_std = tuple(c.get(meas, f"measurement.{nm}_std") for nm in STATE_NAMES)
    seed = c.get(meas, "measurement.seed")

    loc = c.section(data, "loss_of_control")
    lc = LossOfControl(
        *(c.get(loc, f"loss_of_control.{k}") for k in ("attitude_deg", "position_error_m", "tilt_multiple", "yaw_rate"))
    )

    common = _controller_fields(
        c, {k: v for k, v in ctl.items() if k not in ("parametrization", *_OVERRIDES, *_CONTROLLER_LOOP)}, "controller"
    )
    # beyond the paper: new scenarios (those with the Kalman filter) get the terminal cost that
    # keeps short horizons stable (MPCConfig.terminal_cost); the paper's MPC has none
    common.setdefault("terminal_cost", kalman)
    # the prediction of new scenarios (docs/explanation/prediction.md, "When to use which");
    # the paper's is the hover model
    common.setdefault("prediction", DEFAULT_PREDICTION if kalman else "hover")
    # and the angle margin for a plant with up to 15 % less torque per input than the model
    # (MPCConfig.torque_uncertainty; measured: heavy_windy's full MPC on nu 5.145 -> 4.898 deg;
    # 0.1 gave 4.980 deg but 21 instead of 8 of 109 random flights above 5.05 deg)
    common.setdefault("torque_uncertainty", DEFAULT_TORQUE_UNCERTAINTY if kalman else 0.0)
    if kalman:
        # the terminal cost's multipliers are larger: the exact angle penalty needs a larger weight
        # (measured on 200 random flights: with 1e7 one full-MPC flight traded its angle bound for
        # the cost-to-go of a 13 m error and tilted to 20.9 deg; with 1e9 the worst is 6.27 deg at
        # torque_uncertainty 0.1, 8.27 deg at 0.15)
        common.setdefault("slack_weight", KALMAN_SLACK_WEIGHT)
        # the slack's quadratic weight on the scale of its linear one: DAQP's dual iterates then stay on
        # one scale (with 1e2 against 1e9 a soft QP cycled for 2700 iterations)
        common.setdefault("slack_quadratic", common["slack_weight"])
        # a speed the angle box can brake within the horizon (a 20 m step in a 0.3 N tailwind ran away)
        common.setdefault("max_speed", "auto")
    overrides = {
        kind: _controller_fields(c, c.table(ctl.get(kind, {}), f"controller.{kind}"), f"controller.{kind}")
        for kind in _OVERRIDES
    }
    hover = {kind: overrides[kind].get("prediction", common["prediction"]) == "hover" for kind in _OVERRIDES}
    if kalman:
        for k, v in FULL_KALMAN_DEFAULTS.items():
            if k not in ctl and hover["full"]:  # [controller] k set by the file counts for both
                overrides["full"].setdefault(k, v)
        for kind in _OVERRIDES:  # measured with the hover prediction only (issue 17)
            for k, v in (("slack_quadratic", MPCConfig.slack_quadratic), ("max_speed", MPCConfig.max_speed)):
                if not hover[kind] and k not in ctl:
                    overrides[kind].setdefault(k, v)
    virtual = {}
    for kind in _OVERRIDES:  # the virtual input serves the hover prediction only
        ltv = overrides[kind].get("prediction", common["prediction"]) == "ltv"
        if ltv and model_source == "fmu":
            c.fail(
                "model.source",
                f'= "fmu" does not go with the {kind} controller\'s prediction = "ltv": it '
                "relinearises the model's own equations every sample (compiled from CasADi), "
                "not the FMU's",
            )
        vi_common = c.get(ctl, "controller.virtual_input", default=kalman and not ltv)
        own = ctl.get(kind, {})
        virtual[kind] = c.get(own, "controller.virtual_input", f"controller.{kind}.virtual_input", default=vi_common)
        if ltv and virtual[kind]:
            shown = f"controller.{kind}.virtual_input" if "virtual_input" in own else "controller.virtual_input"
            c.fail(
                shown,
                f'= true does not go with the {kind} controller\'s prediction = "ltv": the virtual input '
                "makes the hover model exact in thrust; the ltv prediction is exact in the rotor speeds",
            )
    basis = _basis(c, ctl)
    s = Scenario(
        name=name,
        description=desc,
        duration=duration,
        tau_s=tau_s,
        references=refs,
        initial_state=x0,
        plant=plant,
        model=model,
        disturbances=tuple(dists),
        controller=common,
        parametrization=basis,
        full_overrides=overrides["full"],
        parametrized_overrides=overrides["parametrized"],
        preview=preview,
        source=source,
        model_source=model_source,
        raw=data,
        estimator_kind=est_kind,
        estimator=est_fields,
        offset_free=offset_free,
        yaw_frame=yaw,
        virtual_input=virtual,
        measurement_std=m_std,
        measurement_seed=seed,
        loss_of_control=lc,
        trajectory=traj,
    )
    horizon = max(s.mpc_config(kind).horizon for kind in _OVERRIDES)  # all fields checked
    if kalman:
        s.estimator_config()
    need = run_memory_bytes(s.n_steps, horizon, preview)
    if need > MEMORY_LIMIT:
        c.fail(
            "scenario.duration",
            f"= {duration:g} s at tau_s = {tau_s:g} s is {s.n_steps} steps, which would "
            f"need about {need / 2**30:.3g} GiB of arrays (limit {MEMORY_LIMIT / 2**30:g} GiB"
            f"{'; scenario.preview multiplies it by the horizon' if preview else ''}): "
            f"shorten the duration or lengthen tau_s",
        )
    return s


def run_memory_bytes(n_steps: int, horizon: int, preview: bool) -> int:
    """Rough peak size of one run's arrays: ~60 doubles recorded per step (states, commands, timing,
    estimates), and with preview the
    reference over the horizon (N x 4 doubles a step, about 3 copies while it is built)."""
    return int(n_steps) * 8 * (60 + (12 * horizon if preview else 0))

"""Scenario files (TOML) to Scenario: every key checked before anything runs; a problem raises
ScenarioError naming the file, the key and the allowed range."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from controller.model import STATE_NAMES, QuadrotorParameters
from controller.mpc import PREDICTIONS
from cosim.scenario.signals import CHANNELS, FORCE_AXES, TORQUE_AXES, Disturbance, Reference
from cosim.scenario.spec import LossOfControl, Scenario, ScenarioError
from fmu_src.variables import PARAMETER_NAMES as FMU_PARAMETERS
from fmu_src.variables import POSITIVE_PARAMETERS

PARAMETER_NAMES = tuple(QuadrotorParameters.__dataclass_fields__)
MODEL_SOURCES = ("casadi", "fmu")  # where the controller's linear model comes from
PLANT_ONLY = tuple(n for n in FMU_PARAMETERS if n not in PARAMETER_NAMES)  # the controller's model has not these
STRICTLY_POSITIVE = POSITIVE_PARAMETERS  # from the FMU's variable table (g included: the FMU refuses g <= 0)
TAU_S_MIN = 1e-4            # s: the shortest sampling time a scenario may ask for
MEMORY_LIMIT = 2 << 30      # bytes: the most one run's recorded arrays may need


_TOP = {"scenario", "initial_state", "plant", "model", "reference", "disturbance", "controller", "estimator",
        "measurement", "loss_of_control"}
DEFAULT_TORQUE_UNCERTAINTY = 0.15  # [controller] torque_uncertainty of new scenarios (see parse_scenario)
KALMAN_SLACK_WEIGHT = 1e9          # [controller] slack_weight of new scenarios (with the terminal cost)
DEFAULT_PREDICTION = "hover"       # [controller] prediction of new scenarios (README, "Predictions")
_CONTROLLER_LOOP = {"offset_free": bool, "yaw_frame": bool, "virtual_input": bool}   # the loop around the MPC
_SCENARIO = {"name": str, "description": str, "duration": float, "tau_s": float, "preview": bool}
_CONTROLLER = {"horizon": int, "Q_y": list, "Q_u": list, "angle_limit_deg": float, "angle_backoff_deg": float,
               "u_min": float, "u_max": float, "delta_min": float, "delta_max": float, "solver": str,
               "soft_constraints": bool, "slack_weight": float, "terminal_cost": bool,
               "torque_uncertainty": float, "prediction": str}
_BASIS = {"n_e": (int, list), "alpha": (float, list), "beta": float}


class _Checker:
    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str, msg: str):
        raise ScenarioError(f"{self.source}: {key}: {msg}")

    def table(self, value, key: str) -> dict:
        if not isinstance(value, dict):
            self.fail(key, f"must be a table, got {type(value).__name__}")
        return value

    def keys(self, table: dict, allowed, key: str):
        for k in table:
            if k not in allowed:
                self.fail(f"{key}.{k}" if key else k, f"unknown key (allowed: {', '.join(sorted(allowed))})")

    def number(self, value, key: str, lo=-math.inf, hi=math.inf, lo_open=False, integer=False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and not isinstance(value, int)):
            self.fail(key, f"must be {'an integer' if integer else 'a number'}, got {value!r}")
        try:
            v = float(value)
        except OverflowError:  # a TOML integer such as 10**400 has no float
            v = math.inf if value > 0 else -math.inf
        if not math.isfinite(v) or v < lo or v > hi or (lo_open and v <= lo):
            rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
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


def _reference(c: _Checker, tab: Any, ch: str, duration: float) -> Reference:
    key = f"reference.{ch}"
    tab = c.table(tab, key)
    c.keys(tab, {"type", "initial", "steps", "ramps", "waypoints"}, key)
    kind = tab.get("type", "steps")
    if kind not in ("steps", "ramps", "waypoints"):
        c.fail(f"{key}.type", f"= {kind!r}: allowed steps, ramps, waypoints")
    lim = (-1e4, 1e4) if ch != "psi" else (-2 * math.pi, 2 * math.pi)
    initial = c.number(tab.get("initial", 10.0 if ch == "z" else 0.0), f"{key}.initial", *lim)
    for other in ("steps", "ramps", "waypoints"):
        if other != kind and other in tab:
            c.fail(f"{key}.{other}", f"does not go with type = {kind!r}")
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


def parse_scenario(data: dict, source: str = "<scenario>") -> Scenario:
    """Validate a parsed TOML document and build the Scenario."""
    c = _Checker(source)
    c.keys(data, _TOP, "")
    sc = c.table(data.get("scenario", {}), "scenario")
    c.keys(sc, _SCENARIO, "scenario")
    for k in ("duration",):
        if k not in sc:
            c.fail(f"scenario.{k}", "is required")
    duration = c.number(sc["duration"], "scenario.duration", 0.0, 86400.0, lo_open=True)
    tau_s = c.number(sc.get("tau_s", 0.05), "scenario.tau_s", 0.0, 1.0, lo_open=True)
    if tau_s > duration:
        c.fail("scenario.tau_s", f"= {tau_s} is longer than scenario.duration = {duration}")
    if tau_s < TAU_S_MIN:
        c.fail("scenario.tau_s", f"= {tau_s:g} s is out of range [{TAU_S_MIN:g}, 1] s")
    if abs(duration / tau_s - round(duration / tau_s)) > 1e-9 * duration / tau_s:
        c.fail("scenario.duration", f"= {duration} is not a whole number of tau_s = {tau_s} steps")
    name = c.typed(sc.get("name", Path(source).stem), str, "scenario.name")
    if not name or name in (".", "..") or len(name) > 100 or any(ch in name for ch in '/\\\0'):
        c.fail("scenario.name", f"= {name[:40]!r}: it names the default result folder out/<name>, so 1-100 "
                                "characters without / or \\")
    desc = c.typed(sc.get("description", ""), str, "scenario.description")
    preview = c.typed(sc.get("preview", False), bool, "scenario.preview")

    x0 = np.zeros(12)
    x0[4] = 10.0
    init = c.table(data.get("initial_state", {}), "initial_state")
    c.keys(init, STATE_NAMES, "initial_state")
    for k, v in init.items():
        lim = 80.0 * math.pi / 180 if k in ("phi", "theta") else 1e4
        x0[STATE_NAMES.index(k)] = c.number(v, f"initial_state.{k}", -lim, lim)

    def params(section: str, allowed, tab: dict | None = None) -> dict:
        tab = c.table(data.get(section, {}) if tab is None else tab, section)
        c.keys(tab, allowed, section)
        out = {}
        for k, v in tab.items():
            lo_open = k in STRICTLY_POSITIVE
            out[k] = c.number(v, f"{section}.{k}", 0.0, 1e6, lo_open=lo_open)
        return out

    plant = params("plant", (*PARAMETER_NAMES, *PLANT_ONLY))
    model_tab = dict(c.table(data.get("model", {}), "model"))
    model_source = model_tab.pop("source", "casadi")
    if model_source not in MODEL_SOURCES:
        c.fail("model.source", f"= {model_source!r}: allowed {', '.join(MODEL_SOURCES)}")
    model = params("model", PARAMETER_NAMES, model_tab)

    refs_tab = c.table(data.get("reference", {}), "reference")
    c.keys(refs_tab, CHANNELS, "reference")
    refs = {ch: _reference(c, refs_tab.get(ch, {}), ch, duration) for ch in CHANNELS}

    dists = []
    raw_d = data.get("disturbance", [])
    if not isinstance(raw_d, list):
        c.fail("disturbance", "must be an array of tables ([[disturbance]])")
    for i, d in enumerate(raw_d):
        key = f"disturbance[{i}]"
        d = c.table(d, key)
        c.keys(d, {"kind", "axis", "shape", "start", "duration", "amplitude"}, key)
        kind = d.get("kind")
        if kind not in ("force", "torque"):
            c.fail(f"{key}.kind", f"= {kind!r}: allowed force (inertial frame, N), torque (body frame, N m)")
        axes = FORCE_AXES if kind == "force" else TORQUE_AXES
        axis = d.get("axis")
        if axis not in axes:
            c.fail(f"{key}.axis", f"= {axis!r}: allowed {', '.join(axes)} for a {kind}")
        shape = d.get("shape", "step")
        if shape not in ("step", "gust"):
            c.fail(f"{key}.shape", f"= {shape!r}: allowed step, gust")
        start = c.number(d.get("start", 0.0), f"{key}.start", 0.0, duration)
        if shape == "gust" and "duration" not in d:
            c.fail(f"{key}.duration", "is required for a gust")
        dur = c.number(d.get("duration", math.inf), f"{key}.duration", 0.0, math.inf, lo_open=True) \
            if "duration" in d else math.inf
        amp_lim = 20.0 if kind == "force" else 1.0
        amp = c.number(d.get("amplitude", 0.0), f"{key}.amplitude", -amp_lim, amp_lim)
        dists.append(Disturbance(kind, axis, shape, start, dur, amp))

    ctl = c.table(data.get("controller", {}), "controller")
    c.keys(ctl, {*_CONTROLLER, *_CONTROLLER_LOOP, "parametrization", "full", "parametrized"}, "controller")

    est = c.table(data.get("estimator", {}), "estimator")
    c.keys(est, {"kind", "measurement_std", "process_std", "disturbance_std"}, "estimator")
    est_kind = est.get("kind", "kalman")
    if est_kind not in ("kalman", "none"):
        c.fail("estimator.kind", f"= {est_kind!r}: allowed kalman, none")
    est_fields = {}
    for k, size in (("measurement_std", 12), ("process_std", 12), ("disturbance_std", 6)):
        if k in est:
            v = est[k]
            if not isinstance(v, list) or len(v) != size:
                c.fail(f"estimator.{k}", f"must be an array of {size} standard deviations")
            est_fields[k] = tuple(c.number(q, f"estimator.{k}[{j}]", 0.0, 1e6, lo_open=True) for j, q in enumerate(v))
    offset_free = c.typed(ctl.get("offset_free", est_kind == "kalman"), bool, "controller.offset_free")
    if offset_free and est_kind != "kalman":
        c.fail("controller.offset_free", "= true needs the disturbance estimate: [estimator] kind = \"kalman\"")
    yaw = c.typed(ctl.get("yaw_frame", est_kind == "kalman"), bool, "controller.yaw_frame")

    meas = c.table(data.get("measurement", {}), "measurement")
    c.keys(meas, {*(f"{n}_std" for n in STATE_NAMES), "seed"}, "measurement")
    m_std = None
    if any(k != "seed" for k in meas):
        m_std = tuple(c.number(meas.get(f"{nm}_std", 0.0), f"measurement.{nm}_std", 0.0, 100.0)
                      for nm in STATE_NAMES)
    seed = c.number(meas.get("seed", 0), "measurement.seed", 0, 2 ** 63 - 1, integer=True)

    loc = c.table(data.get("loss_of_control", {}), "loss_of_control")
    c.keys(loc, {"attitude_deg", "position_error_m"}, "loss_of_control")
    lc = LossOfControl(c.number(loc.get("attitude_deg", 60.0), "loss_of_control.attitude_deg", 0.0, 89.0, lo_open=True),
                       c.number(loc.get("position_error_m", 50.0), "loss_of_control.position_error_m", 0.0, 1e6,
                                lo_open=True))

    def ctl_fields(tab: dict, key: str) -> dict:
        out = {}
        for k, v in tab.items():
            if k == "virtual_input":
                continue
            if k not in _CONTROLLER:
                c.fail(f"{key}.{k}", f"unknown key (allowed: {', '.join(sorted(_CONTROLLER))})")
            v = c.typed(v, _CONTROLLER[k], f"{key}.{k}")
            if k in ("Q_y", "Q_u"):
                if len(v) != 4:
                    c.fail(f"{key}.{k}", f"needs 4 weights, got {len(v)}")
                v = tuple(c.number(q, f"{key}.{k}[{j}]", 0.0, 1e9) for j, q in enumerate(v))
            if k == "horizon":
                c.number(v, f"{key}.horizon", 1, 1000, integer=True)
            if k == "prediction" and v not in PREDICTIONS:
                c.fail(f"{key}.prediction", f"= {v!r}: allowed {', '.join(PREDICTIONS)} (hover: the paper's model "
                                            "linearised at hover; ltv: relinearised along the plan every sample)")
            out[k] = v
        return out

    common = ctl_fields({k: v for k, v in ctl.items()
                         if k not in ("parametrization", "full", "parametrized", *_CONTROLLER_LOOP)}, "controller")
    # beyond the paper: new scenarios (those with the Kalman filter) get the terminal cost that
    # keeps short horizons stable (MPCConfig.terminal_cost); the paper's MPC has none
    common.setdefault("terminal_cost", est_kind == "kalman")
    # the prediction of new scenarios (README, "Predictions"); the paper's is the hover model
    common.setdefault("prediction", DEFAULT_PREDICTION if est_kind == "kalman" else "hover")
    # and the angle margin for a plant with up to 15 % less torque per input than the model
    # (MPCConfig.torque_uncertainty; measured: heavy_windy's full MPC on nu 5.145 -> 4.898 deg;
    # 0.1 gave 4.980 deg but 21 instead of 8 of 109 random flights above 5.05 deg)
    common.setdefault("torque_uncertainty", DEFAULT_TORQUE_UNCERTAINTY if est_kind == "kalman" else 0.0)
    if est_kind == "kalman":
        # the terminal cost's multipliers are larger: the exact angle penalty needs a larger weight
        # (measured on 200 random flights: with 1e7 one full-MPC flight traded its angle bound for
        # the cost-to-go of a 13 m error and tilted to 20.9 deg; with 1e9 the worst is 6.27 deg at torque_uncertainty 0.1, 8.27 deg at 0.15)
        common.setdefault("slack_weight", KALMAN_SLACK_WEIGHT)
    full_o = ctl_fields(c.table(ctl.get("full", {}), "controller.full"), "controller.full")
    par_o = ctl_fields(c.table(ctl.get("parametrized", {}), "controller.parametrized"), "controller.parametrized")
    vi_given = ctl.get("virtual_input")
    virtual = {}
    for kind, own in (("full", full_o), ("parametrized", par_o)):
        ltv = own.get("prediction", common["prediction"]) == "ltv"
        given = ctl.get(kind, {}).get("virtual_input", vi_given)
        key = f"controller.{kind}.virtual_input" if "virtual_input" in ctl.get(kind, {}) else "controller.virtual_input"
        virtual[kind] = c.typed(given if given is not None else (est_kind == "kalman" and not ltv), bool, key)
        if ltv and virtual[kind]:
            c.fail(key, f'= true does not go with the {kind} controller\'s prediction = "ltv": the virtual input makes '
                        "the hover model exact in thrust; the ltv prediction is exact in the rotor speeds already")
    basis = c.table(ctl.get("parametrization", {}), "controller.parametrization")
    c.keys(basis, _BASIS, "controller.parametrization")
    for k, v in basis.items():
        if isinstance(v, list) and len(v) not in (1, 4):
            c.fail(f"controller.parametrization.{k}", f"needs 1 value or 4 (one per rotor), got {len(v)}")
        if k == "beta":
            c.number(v, "controller.parametrization.beta", 1.0, 1e3, lo_open=True)
        elif k == "alpha":
            for j, a in enumerate(v if isinstance(v, list) else [v]):
                c.number(a, f"controller.parametrization.alpha[{j}]", 0.0, 100.0, lo_open=True)
        elif k == "n_e":
            for j, n in enumerate(v if isinstance(v, list) else [v]):
                c.number(n, f"controller.parametrization.n_e[{j}]", 1, 20, integer=True)
    basis = {k: (tuple(v) if isinstance(v, list) else v) for k, v in basis.items()}
    s = Scenario(name=name, description=desc, duration=duration, tau_s=tau_s, references=refs,
                 initial_state=x0, plant=plant, model=model, disturbances=tuple(dists), controller=common,
                 parametrization=basis, full_overrides=full_o, parametrized_overrides=par_o,
                 preview=preview, source=source, model_source=model_source, raw=data, estimator_kind=est_kind,
                 estimator=est_fields, offset_free=offset_free, yaw_frame=yaw, virtual_input=virtual,
                 measurement_std=m_std, measurement_seed=seed, loss_of_control=lc)
    horizon = max(s.mpc_config(kind).horizon for kind in ("full", "parametrized"))  # all fields checked
    if est_kind == "kalman":
        s.estimator_config()
    need = run_memory_bytes(s.n_steps, horizon, preview)
    if need > MEMORY_LIMIT:
        c.fail("scenario.duration", f"= {duration:g} s at tau_s = {tau_s:g} s is {s.n_steps} steps, which would "
                                    f"need about {need / 2**30:.3g} GiB of arrays (limit {MEMORY_LIMIT / 2**30:g} GiB"
                                    f"{'; scenario.preview multiplies it by the horizon' if preview else ''}): "
                                    f"shorten the duration or lengthen tau_s")
    return s


def run_memory_bytes(n_steps: int, horizon: int, preview: bool) -> int:
    """Rough peak size of one run's arrays: ~60 doubles recorded per step (states, commands, timing, estimates), and with preview the
    reference over the horizon (N x 4 doubles a step, about 3 copies while it is built)."""
    return int(n_steps) * 8 * (60 + (12 * horizon if preview else 0))

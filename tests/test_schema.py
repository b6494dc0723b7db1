"""The scenario schema is what the parser enforces: documented defaults are the applied ones,
documented ranges are the accepted ones, and the MPC library agrees with them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cosim.scenario import ScenarioError, parse_scenario
from cosim.scenario.schema import COMPUTED, KEYS, REQUIRED, SCHEMA, SECTIONS, names_in

BASE = {"scenario": {"duration": 2.0}}
OMIT = object()
TRAJECTORIES = {  # the smallest trajectory of each type that a [trajectory] key belongs to
    "circle": {"type": "circle", "centre": [0.0, 0.0, 10.0], "radius": 1.0, "period": 1.0},
    "lemniscate": {"type": "lemniscate", "centre": [0.0, 0.0, 10.0], "amplitude": [1.0, 1.0, 0.0], "period": 1.0},
    "minimum_snap": {"type": "minimum_snap", "waypoints": [[0.0, 0.0, 0.0, 10.0], [1.0, 1.0, 0.0, 10.0]]},
}


def _trajectory_of(name: str) -> dict:
    from cosim.scenario.trajectory import KEYS_OF_TYPE

    kind = next(k for k in TRAJECTORIES if name in KEYS_OF_TYPE[k])
    return dict(TRAJECTORIES[kind])


def _with(path: str, value=OMIT) -> dict:
    """BASE with `path` set to value, or left out with OMIT (disturbance keys go into one force
    disturbance, trajectory keys into the smallest trajectory of a type they belong to)."""
    data = {"scenario": dict(BASE["scenario"])}
    parts = path.split(".")
    if parts[0] == "disturbance":
        data["disturbance"] = [{"kind": "force", "axis": "x", "shape": "gust", "duration": 1.0, parts[1]: value}]
        return data
    if parts[0] == "trajectory":
        data["trajectory"] = _trajectory_of(parts[1])
    tab = data
    for p in parts[:-1]:
        tab = tab.setdefault(p, {})
    if value is OMIT:
        tab.pop(parts[-1], None)
    else:
        tab[parts[-1]] = value
    return data


def _fingerprint(sc) -> tuple:
    t = np.linspace(0.0, sc.duration, 41)
    return (
        sc.name,
        sc.duration,
        sc.tau_s,
        sc.preview,
        tuple(sc.initial_state),
        sc.reference_array(t).tobytes(),
        sc.disturbance_array(t).tobytes(),
        repr(sc.mpc_config("full")),
        repr(sc.mpc_config("parametrized")),
        sc.estimator_kind,
        sc.offset_free,
        sc.yaw_frame,
        repr(sc.virtual_input),
        sc.measurement_std,
        sc.measurement_seed,
        sc.loss_of_control,
        sc.model_source,
    )


# [measurement] noise keys are left out: any of them switches the noise on (the others then default to 0)
SIMPLE_DEFAULTS = [
    k
    for k in KEYS
    if k.default not in (REQUIRED, COMPUTED)
    and k.type != "table"
    and not k.path.startswith(("disturbance.", "reference."))
    and not k.path.endswith("_std")
]


@pytest.mark.parametrize("key", SIMPLE_DEFAULTS, ids=[k.path for k in SIMPLE_DEFAULTS])
def test_documented_default_is_the_applied_default(key):
    """Writing a key's documented default gives the same scenario as leaving the key out."""
    given = parse_scenario(_with(key.path, key.default), "s.toml")
    assert _fingerprint(given) == _fingerprint(parse_scenario(_with(key.path), "s.toml"))


NUMERIC = [
    k
    for k in KEYS
    if k.type in ("number", "integer")
    and math.isfinite(k.high)
    and not k.path.startswith("disturbance.")
    and k.path != "scenario.duration"
]


@pytest.mark.parametrize("key", NUMERIC, ids=[k.path for k in NUMERIC])
def test_documented_bounds_are_the_enforced_ones(key):
    """Just beyond each documented bound the value is refused, naming the key."""
    above = int(key.high) + 1 if key.type == "integer" else key.high * (1 + 1e-9) + 1e-12
    with pytest.raises(ScenarioError, match=key.path.replace(".", r"\.")):
        parse_scenario(_with(key.path, above), "s.toml")
    if math.isfinite(key.low):
        below = key.low if key.low_open else (int(key.low) - 1 if key.type == "integer" else key.low - 1e-9)
        with pytest.raises(ScenarioError, match=key.path.replace(".", r"\.")):
            parse_scenario(_with(key.path, below), "s.toml")


def test_mpc_library_accepts_the_whole_documented_controller_ranges():
    """Values at the edges of the schema's controller ranges pass MPCConfig's own validation."""
    inside = {
        "controller.angle_limit_deg": [1e-3, 84.999],
        "controller.torque_uncertainty": [0.0, 0.999],
        "controller.slack_weight": [1e-6, SCHEMA["controller.slack_weight"].high],
        "controller.horizon": [1, 60],
    }
    for path, values in inside.items():
        for v in values:
            doc = _with(path, v)
            if path == "controller.horizon" and v < 2:  # the default basis has 2 modes: n_e <= horizon
                doc["controller"]["parametrization"] = {"n_e": 1}
            parse_scenario(doc, "s.toml").mpc_config("full" if path != "controller.horizon" else "parametrized")


def test_every_section_and_key_is_in_the_schema():
    assert set(names_in("")) == set(SECTIONS)
    for section in SECTIONS:
        assert names_in(section) or section in ("disturbance",), section
    # the parser refuses what the schema does not list, naming what it allows
    with pytest.raises(ScenarioError, match="unknown key"):
        parse_scenario(_with("controller.not_a_key", 1.0), "s.toml")
    with pytest.raises(ScenarioError, match=r"controller\.full\.not_a_key: unknown key"):
        parse_scenario(_with("controller.full.not_a_key", 1.0), "s.toml")


def test_every_key_has_a_description_and_the_numbers_a_unit_or_are_pure():
    for k in KEYS:
        assert k.doc, k.path
        assert k.default is not COMPUTED or k.default_doc, k.path
        if k.type in ("number", "integer") and k.path.endswith(("_s", "_deg", "_m", "tau_s", "duration")):
            assert k.unit, k.path

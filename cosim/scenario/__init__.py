"""Scenarios: a TOML file (or a packaged name such as 'paper') checked key by key and turned into
the Scenario the build and the master use.

spec.py the Scenario object, signals.py its references and disturbances over time, parse.py the
file's schema and checks, physics.py the checks against the plant FMU, files.py reading files and
the packaged scenarios (packaged/*.toml)."""

from cosim.scenario.files import MAX_FILE_BYTES, _read_text, load_scenario, packaged_scenarios
from cosim.scenario.parse import (
    DEFAULT_TORQUE_UNCERTAINTY,
    KALMAN_SLACK_WEIGHT,
    MEMORY_LIMIT,
    MODEL_SOURCES,
    PARAMETER_NAMES,
    PLANT_ONLY,
    STRICTLY_POSITIVE,
    parse_scenario,
    run_memory_bytes,
)
from cosim.scenario.physics import MAX_SUBSTEPS, check_physics, parameter_ranges
from cosim.scenario.schema import SCHEMA, TAU_S_MIN, Key
from cosim.scenario.signals import (
    CHANNELS,
    FORCE_AXES,
    TORQUE_AXES,
    UNITS,
    Disturbance,
    Reference,
    TrajectoryChannel,
    TrajectoryReference,
)
from cosim.scenario.spec import LossOfControl, Scenario, ScenarioError

__all__ = [
    "CHANNELS",
    "DEFAULT_TORQUE_UNCERTAINTY",
    "FORCE_AXES",
    "KALMAN_SLACK_WEIGHT",
    "MAX_FILE_BYTES",
    "MAX_SUBSTEPS",
    "MEMORY_LIMIT",
    "MODEL_SOURCES",
    "PARAMETER_NAMES",
    "PLANT_ONLY",
    "SCHEMA",
    "STRICTLY_POSITIVE",
    "TAU_S_MIN",
    "TORQUE_AXES",
    "UNITS",
    "Disturbance",
    "Key",
    "LossOfControl",
    "Reference",
    "Scenario",
    "ScenarioError",
    "TrajectoryChannel",
    "TrajectoryReference",
    "_read_text",
    "check_physics",
    "load_scenario",
    "packaged_scenarios",
    "parameter_ranges",
    "parse_scenario",
    "run_memory_bytes",
]

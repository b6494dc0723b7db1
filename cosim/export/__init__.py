"""Export: the configured MPC as a controller FMU of its own, and plant + controller as an SSP
closed loop that other engines run.

data.py the QP, estimator and loop as C data; package.py the FMUs built from ctrl_src/ (variable
table, modelDescription FMI 2.0/3.0, build); controller_fmu.py the controller FMU around the data
(record, check, cache); signals_fmu.py the scenario's signal source; ssp.py the SSP 1.0 system;
host.py a C host that loads the FMU without Python; runtime.py the FMU behind the MPC's step
interface, in the Python loop, and the replay of the system's coupling."""

from cosim.export.controller_fmu import (
    COMMAND_NAMES,
    MODEL_IDENTIFIER,
    REFERENCE_NAMES,
    ExportSettings,
    Variable,
    build_controller_fmu,
    build_controller_library,
    cached_controller_fmu,
    check_exported_for,
    export_controller,
    generate_sources,
    variables,
)
from cosim.export.data import (
    ControllerData,
    EstimatorData,
    ExportError,
    LoopData,
    controller_data,
    estimator_data,
    loop_data,
)
from cosim.export.host import build_controller_host
from cosim.export.ssp import export_system

__all__ = [
    "COMMAND_NAMES",
    "MODEL_IDENTIFIER",
    "REFERENCE_NAMES",
    "ControllerData",
    "EstimatorData",
    "ExportError",
    "ExportSettings",
    "LoopData",
    "Variable",
    "build_controller_fmu",
    "build_controller_host",
    "build_controller_library",
    "cached_controller_fmu",
    "check_exported_for",
    "controller_data",
    "estimator_data",
    "export_controller",
    "export_system",
    "generate_sources",
    "loop_data",
    "variables",
]

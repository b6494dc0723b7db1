"""The controller FMU: an FMI 2.0 or 3.0 co-simulation FMU built from ctrl_src/ around the
controller's C data (cosim.export.data): its variable table, generated headers and
modelDescription, the record of what it was exported from (with the hash of its control law,
checked when a run uses it), and a verified, locked cache of exports per scenario."""

import dataclasses
import hashlib
import json
import os
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controller import MPC
from controller.measurement import STATE_BOUNDS
from controller.model import STATE_NAMES
from controller.solvers.native_solver import (
    DEFAULT_MAX_ITER,
    DEFAULT_TOL_PRIMAL,
)
from cosim.export.data import (
    ControllerData,
    EstimatorData,
    ExportError,
    LoopData,
    _c_array,
    controller_data,
    estimator_data,
    loop_data,
)
from cosim.export.package import (
    COMMON_HEADERS,
    COMMON_SOURCES,
    LAYER,
    Variable,
    block_config,
    build_fmu,
    check_fmi_version,
    compile_library,
    model_description,
    read_record,
    source_dir,
)
from cosim.fmu import cache_dir, locked_build
from cosim.scenario import Scenario
from fmu_src.variables import INPUT_NAMES, STATE_UNITS

MODEL_IDENTIFIER = "QuadMPC"
CORE_SOURCES = ("qp.c", "loop.c", "controller.c", "ctrl_block.c", *COMMON_SOURCES)
HEADER_FILES = ("qp.h", "loop.h", "controller.h", *COMMON_HEADERS)
SOURCE_FILES = (*CORE_SOURCES, LAYER[2])  # the FMI 2.0 build (FMI 3.0: LAYER[3])
REFERENCE_NAMES = ("x_ref", "y_ref", "z_ref", "psi_ref")
NOISE_NAMES = tuple(f"{n}_noise" for n in STATE_NAMES)
COMMAND_NAMES = INPUT_NAMES  # the controller's outputs carry the plant's input names
MAX_ITER = DEFAULT_MAX_ITER  # the FMU's QP: the in-process native back-end's defaults
TOL_PRIMAL = DEFAULT_TOL_PRIMAL  # allowed violation of a unit-scaled row
SAMPLING = (
    "Samples at t0 + k tau_s exactly, whatever the communication step: doStep(t, h) computes every "
    "sample t_k in [t, t + h) on the inputs set for t (zero-order hold; a step over several samples, or "
    "one whose sample falls between communication points, computes each at its own t_k, never shifted), "
    "and the outputs at t + h are the last sample's command, held until the next sample."
)


@dataclass
class ExportSettings:
    """What is fixed at export, recorded in the modelDescription."""

    scenario: Scenario
    kind: str
    plant_fmu: str
    use_reference_table: bool = False
    predict_one_sample: bool = False
    estimator: EstimatorData | None = None
    loop: LoopData | None = None
    noise_inputs: bool = False  # 12 inputs added to the measured states (the SSP's noise source)
    fmi_version: int = 2


def variables(mpc: MPC, data: ControllerData, settings: ExportSettings) -> list[Variable]:
    """One table: value references (unique across types), causality, start values and the
    outputs' dependencies; the C enum and the modelDescription are both generated from it."""
    sc = settings.scenario
    ny = len(STATE_NAMES)
    est = settings.estimator
    if est is None and data.nx != ny:
        raise ExportError(
            f"the MPC's state has {data.nx} entries but no estimator is exported: "
            f"the controller FMU's inputs are the plant's {ny} states"
        )
    if est is not None:
        shapes = {
            "A": (data.nx, data.nx),
            "B": (data.nx, data.nu),
            "C": (ny, data.nx),
            "L": (data.nx, ny),
            "y_eq": (ny,),
        }
        for name, shape in shapes.items():
            if np.shape(getattr(est, name)) != shape:
                raise ExportError(f"estimator.{name} has shape {np.shape(getattr(est, name))}: expected {shape}")
    ref0 = sc.reference_array(np.zeros(1))[0]
    v: list[Variable] = []
    for i, (name, unit) in enumerate(zip(STATE_NAMES, STATE_UNITS)):
        v.append(
            Variable(
                name,
                i,
                "Real",
                "input",
                "continuous",
                f"measured plant state {name} (refused beyond +-{STATE_BOUNDS[i]:g} {unit})",
                float(data.x_eq[i]),
                unit=unit,
            )
        )
    for i, name in enumerate(REFERENCE_NAMES):
        v.append(
            Variable(
                name,
                ny + i,
                "Real",
                "input",
                "continuous",
                f"reference of {name[:-4]} (held over the horizon)",
                float(ref0[i]),
                unit="rad" if name == "psi_ref" else "m",
            )
        )
    k = ny + data.nref
    if settings.noise_inputs:
        for i, (name, unit) in enumerate(zip(NOISE_NAMES, STATE_UNITS)):
            v.append(
                Variable(
                    name,
                    k + i,
                    "Real",
                    "input",
                    "continuous",
                    f"measurement noise added to {STATE_NAMES[i]} (the scenario's, from the signal source)",
                    0.0,
                    unit=unit,
                )
            )
        k += ny
    for i, name in enumerate(COMMAND_NAMES):
        v.append(
            Variable(
                name,
                k + i,
                "Real",
                "output",
                "discrete",
                f"rotor {i + 1} speed command u(k)",
                float(data.u_eq[i]),
                initial="exact",
                unit="rad/s",
            )
        )
    k += data.nu
    v.append(
        Variable(
            "slack",
            k,
            "Real",
            "output",
            "discrete",
            "largest angle-constraint slack of the last QP",
            0.0,
            initial="exact",
            unit="rad",
        )
    )
    v.append(
        Variable(
            "angle_limit_deg",
            k + 1,
            "Real",
            "parameter",
            "tunable",
            "bound on |phi|, |theta| (enters the angle rows' bounds only; in (backoff, 85))",
            float(mpc.config.angle_limit_deg),
            initial="exact",
            unit="deg",
        )
    )
    k += 2
    consts = [
        ("tau_s", sc.tau_s, "s", "controller sample time"),
        ("u_min", mpc.u_min, "rad/s", "lowest rotor command"),
        ("u_max", mpc.u_max, "rad/s", "highest rotor command"),
        ("delta_min", mpc.delta_min, "rad/s", "largest decrease of a command per sample"),
        ("delta_max", mpc.delta_max, "rad/s", "largest increase of a command per sample"),
        ("angle_backoff_deg", mpc.config.angle_backoff_deg, "deg", "internal tightening of the angle limit"),
        ("slack_weight", mpc.config.slack_weight, None, "linear penalty of the angle slack"),
    ]
    for j, (name, val, unit, desc) in enumerate(consts):
        v.append(
            Variable(
                name,
                k + j,
                "Real",
                "local",
                "constant",
                f"{desc} (fixed at export)",
                float(val),
                initial="exact",
                unit=unit,
            )
        )
    k += len(consts)
    v.append(
        Variable(
            "status",
            k,
            "Integer",
            "output",
            "discrete",
            "last QP: 1 solved, -1 infeasible, -4 iteration limit, -7 not finite (then the shifted "
            "previous plan is applied and doStep returns a warning; after horizon such samples in a row "
            "an error), 0 before the first sample",
            0,
            initial="exact",
        )
    )
    v.append(
        Variable(
            "iterations",
            k + 1,
            "Integer",
            "output",
            "discrete",
            "active-set changes of the last QP",
            0,
            initial="exact",
        )
    )
    v.append(
        Variable(
            "horizon",
            k + 2,
            "Integer",
            "local",
            "constant",
            "prediction horizon N (fixed at export)",
            int(data.N),
            initial="exact",
        )
    )
    v.append(
        Variable(
            "use_reference_table",
            k + 3,
            "Boolean",
            "parameter",
            "fixed",
            "true: follow the scenario's references sampled at tau_s (embedded at export) instead "
            "of the reference inputs",
            bool(settings.use_reference_table),
            initial="exact",
        )
    )
    v.append(
        Variable(
            "predict_one_sample",
            k + 4,
            "Boolean",
            "parameter",
            "fixed",
            "true: plan from the state predicted one sample ahead (eq. 2), for engines that apply "
            "each output one sample later (Jacobi masters such as libcosim)",
            bool(settings.predict_one_sample),
            initial="exact",
        )
    )
    return v


def _config(mpc: MPC, data: ControllerData, settings: ExportSettings) -> dict[str, object]:
    """The CTRL_* constants of ctrl_config.h (sizes and settings of this export)."""
    est, loop = settings.estimator, settings.loop
    pred_pairs = est.yaw_pairs if est is not None else (loop.yaw_pairs if loop is not None and loop.yaw else ())
    pred_h = est.omega_h if est is not None else (loop.omega_h if loop is not None else None)
    cfg = mpc.config
    return {
        "NZ": data.nz,
        "NROWS": len(data.c_lo),
        "NDYN": data.n_dyn,
        "NGU": max(1, len(data.G)),
        "NX": data.nx,
        "NY": len(STATE_NAMES),
        "NNOISE": len(STATE_NAMES) if settings.noise_inputs else 0,
        "EST": int(est is not None),
        "EST_NYAW": 0 if est is None else len(est.yaw_pairs),
        "EST_YAW_INDEX": 0 if est is None else int(est.yaw_index),
        "EST_OMEGA_H": float((est.omega_h if est is not None else None) or 0.0),
        "LOOP": int(loop is not None),
        "LOOP_YAW": int(loop is not None and loop.yaw),
        "LOOP_NYAW": len(loop.yaw_pairs) if loop is not None and loop.yaw else 0,
        "LOOP_OFFSET": int(loop is not None and loop.Md is not None),
        "LOOP_VIRTUAL": int(bool(loop is not None and loop.omega_h)),
        "LOOP_OMEGA_H": float((loop.omega_h if loop is not None else None) or 0.0),
        "PRED_NYAW": len(pred_pairs),
        "PRED_OMEGA_H": float(pred_h or 0.0),
        "PREVIEW": int(bool(settings.scenario.preview)),
        "NU": data.nu,
        "NREF": data.nref,
        "N": data.N,
        "NSLACK": data.n_slack,
        "TAU_S": float(settings.scenario.tau_s),
        "U_MIN": float(mpc.u_min),
        "U_MAX": float(mpc.u_max),
        "ANGLE_LIMIT_DEG": float(cfg.angle_limit_deg),
        "ANGLE_BACKOFF_DEG": float(cfg.angle_backoff_deg),
        "MAX_ITER": MAX_ITER,
        "TOL_PRIMAL": float(TOL_PRIMAL),
        "NREFTAB": settings.scenario.n_steps,
        "USE_REFERENCE_TABLE": int(settings.use_reference_table),
        "PREDICT_ONE_SAMPLE": int(settings.predict_one_sample),
    }


# what a run may differ in without flying another control law (checked apart: the table, the flags)
_NOT_THE_LAW = ("NREFTAB", "USE_REFERENCE_TABLE", "PREDICT_ONE_SAMPLE")


def _config_header(config: dict[str, object], vars_: list[Variable]) -> str:
    reals = [x for x in vars_ if x.type == "Real"]
    consts = [x for x in reals if x.variability == "constant"]
    inputs = [x for x in reals if x.causality == "input"]
    bounds = [STATE_BOUNDS[x.vr] if x.vr < len(STATE_NAMES) else 0.0 for x in inputs]
    defs = "\n".join(f"#define CTRL_{k} {v!r}" for k, v in config.items())
    fmt = lambda xs: ", ".join(format(float(x), ".17g") for x in xs)  # noqa: E731
    return f"""/* Generated by quadmpc export-controller: sizes and settings of this export. Do not edit. */
#ifndef QUADMPC_CTRL_CONFIG_H
#define QUADMPC_CTRL_CONFIG_H

#include "block_config.h"

{defs}
#define CTRL_FIRST_CONSTANT {consts[0].vr}
#define CTRL_N_CONSTANTS {len(consts)}

/* the Real inputs (value references 0 ..): measured states, references, noise */
static const char *const ctrl_input_names[{len(inputs)}] = {{ {", ".join(f'"{x.name}"' for x in inputs)} }};
static const char *const ctrl_input_units[{len(inputs)}] = {{ {", ".join(f'"{x.unit or ""}"' for x in inputs)} }};
static const double ctrl_input_start[{len(inputs)}] = {{ {fmt(x.start for x in inputs)} }};
static const double ctrl_input_bound[{len(inputs)}] = {{ {fmt(bounds)} }};   /* 0: none */
static const double ctrl_constants[{len(consts)}] = {{ {fmt(x.start for x in consts)} }};

#endif
"""


def _data_parts(
    data: ControllerData, ref_table: np.ndarray, A: np.ndarray, B: np.ndarray, mpc: MPC, settings: ExportSettings
) -> dict[str, str]:
    """The C arrays of ctrl_data.h by name."""
    d, est, loop = data, settings.estimator, settings.loop
    parts = {}
    for name, arr in (
        ("ctrl_x_eq", d.x_eq),
        ("ctrl_u_eq", d.u_eq),
        ("ctrl_Rinv", d.Rinv),
        ("ctrl_M", d.M),
        ("ctrl_c_lo", d.c_lo),
        ("ctrl_c_hi", d.c_hi),
        ("ctrl_dc_lo", d.dc_lo),
        ("ctrl_dc_hi", d.dc_hi),
        ("ctrl_G", d.G),
        ("ctrl_F_x", d.F_x),
        ("ctrl_F_r", d.F_r),
        ("ctrl_f_c", d.f_c),
        ("ctrl_to_moves", d.to_moves),
        ("ctrl_row_scale", d.row_scale),
        ("ctrl_ref_table", ref_table),
        ("ctrl_A", A),
        ("ctrl_B", B),
    ):
        parts[name] = _c_array("double", name, arr)
    for name, arr in (("ctrl_has_lo", d.has_lo), ("ctrl_has_hi", d.has_hi)):
        parts[name] = _c_array("unsigned char", name, arr, fmt="")
    parts["ctrl_row_src"] = _c_array("int", "ctrl_row_src", d.row_src, fmt="")
    parts["ctrl_G_row"] = _c_array("int", "ctrl_G_row", d.G_row, fmt="")
    if settings.scenario.preview:  # F2 of eq. 9 with the reference over the horizon (nz x N nref)
        qp = mpc.qp_every_target
        parts["ctrl_F_y"] = _c_array("double", "ctrl_F_y", qp.Fd[:, d.nx :])
    if est is not None:
        ILC = np.eye(est.A.shape[0]) - est.L @ est.C  # predict-then-correct as one map (loop.h)
        parts["ctrl_est_W"] = _c_array("double", "ctrl_est_W", np.hstack([ILC @ est.A, ILC @ est.B, est.L]))
        parts["ctrl_est_y_eq"] = _c_array("double", "ctrl_est_y_eq", est.y_eq)
        if est.yaw_pairs:
            parts["ctrl_est_yaw_pairs"] = _c_array(
                "int", "ctrl_est_yaw_pairs", np.asarray(est.yaw_pairs).ravel(), fmt=""
            )
    if loop is not None and loop.yaw:
        parts["ctrl_loop_yaw_pairs"] = _c_array(
            "int", "ctrl_loop_yaw_pairs", np.asarray(loop.yaw_pairs).ravel(), fmt=""
        )
    if loop is not None and loop.Md is not None:
        for name, arr in (("ctrl_loop_Md", loop.Md), ("ctrl_loop_t_lo", loop.t_lo), ("ctrl_loop_t_hi", loop.t_hi)):
            parts[name] = _c_array("double", name, arr)
    pairs = est.yaw_pairs if est is not None else (loop.yaw_pairs if loop is not None and loop.yaw else ())
    if pairs:
        parts["ctrl_pred_yaw_pairs"] = _c_array("int", "ctrl_pred_yaw_pairs", np.asarray(pairs).ravel(), fmt="")
    return parts


def _digest(*texts: str) -> str:
    h = hashlib.sha256()
    for t in texts:
        h.update(t.encode())
        h.update(b"\0")
    return h.hexdigest()


def control_law_hash(parts: dict[str, str], config: dict[str, object]) -> str:
    """What the controller computes from its inputs: every array but the reference table, every
    setting but the table's and the coupling flags (16 hex digits)."""
    law = {k: v for k, v in config.items() if k not in _NOT_THE_LAW}
    return _digest(json.dumps(law, sort_keys=True), *(parts[k] for k in sorted(parts) if k != "ctrl_ref_table"))[:16]


def _record(mpc: MPC, data: ControllerData, settings: ExportSettings, law: str, refs: str) -> dict:
    sc = settings.scenario
    return {
        "scenario": sc.name,
        "scenario_source": str(sc.source),
        "controller": settings.kind,
        "controller_hash": law,
        "reference_hash": refs,
        "fmi_version": settings.fmi_version,
        "estimator": "none" if settings.estimator is None else settings.estimator.kind,
        "estimator_settings": None if settings.estimator is None else settings.estimator.settings,
        "plant_fmu": settings.plant_fmu,
        "plant_parameters": dict(sc.plant),
        "tau_s": sc.tau_s,
        "qp_variables": data.nz,
        "qp_rows": int(len(data.c_lo)),
        "mpc_config": json.loads(json.dumps(dataclasses.asdict(mpc.config), default=str)),
        "delta_min": mpc.delta_min,
        "delta_max": mpc.delta_max,
        "u_max": mpc.u_max,
        "model_overrides": sc.model,
        "preview": bool(sc.preview),
        "use_reference_table": bool(settings.use_reference_table),
        "predict_one_sample": bool(settings.predict_one_sample),
        "noise_inputs": bool(settings.noise_inputs),
        "loop": None
        if settings.loop is None
        else {
            "yaw_frame": settings.loop.yaw,
            "input_target": settings.loop.Md is not None,
            "virtual_input_omega_h": settings.loop.omega_h,
        },
        "solver": "dual active set (Goldfarb-Idnani), ctrl_src/qp.c",
        "sampling": SAMPLING,
    }


def reference_hash(scenario: Scenario) -> str:
    """The embedded reference table (what use_reference_table follows), 16 hex digits."""
    return _digest(_c_array("double", "ctrl_ref_table", scenario.reference_array(scenario.times())))[:16]


def generate_sources(mpc: MPC, settings: ExportSettings) -> dict[str, str]:
    """The generated files of one export: block_config.h, ctrl_config.h, ctrl_data.h and
    modelDescription.xml (of settings.fmi_version)."""
    if not isinstance(mpc, MPC):  # a wrapper transforms states or commands the C step would not
        raise ExportError(
            f"the controller is a {type(mpc).__name__}, not an MPC: only the MPC itself "
            "(with a linear estimator) is exported"
        )
    fmi = check_fmi_version(settings.fmi_version)
    sc = settings.scenario
    if sc.preview and not settings.use_reference_table:
        raise ExportError(
            "scenario.preview = true: the controller FMU previews the reference from its embedded "
            "table only (export-controller --reference-table, or export-system)"
        )
    data = controller_data(mpc)
    est = settings.estimator
    A, B = (mpc.lin.A, mpc.lin.B) if est is None else (est.A, est.B)
    parts = _data_parts(data, sc.reference_array(sc.times()), A, B, mpc, settings)
    data_h = (
        "/* Generated by quadmpc export-controller: the QP of the exported MPC. Do not edit. */\n"
        "#ifndef QUADMPC_CTRL_DATA_H\n#define QUADMPC_CTRL_DATA_H\n" + "\n".join(parts.values()) + "#endif\n"
    )
    vars_ = variables(mpc, data, settings)
    config = _config(mpc, data, settings)
    config_h = _config_header(config, vars_)
    key = _digest(
        data_h,
        config_h,
        json.dumps([dataclasses.astuple(v) for v in vars_]),
        str(fmi),
        *((source_dir() / f).read_text() for f in (*CORE_SOURCES, LAYER[fmi], *HEADER_FILES)),
    )
    guid = "{" + str(uuid.UUID(key[:32])) + "}"
    law = control_law_hash(parts, config)
    what = "Exponentially parametrized MPC (eq. 25)" if settings.kind == "parametrized" else "Full MPC (eqs. 8-21)"
    desc = (
        f"{what} of the quadrotor ('Parametrized Model Predictive Control to Quadrotor'), exported from "
        f"scenario '{sc.name}' ({settings.kind}); QP of {data.nz} variables and {len(data.c_lo)} rows solved "
        f"by a dual active-set method in C. {SAMPLING} Fixed at export: everything but angle_limit_deg."
    )
    md = model_description(
        vars_,
        fmi,
        MODEL_IDENTIFIER,
        guid,
        desc,
        "quadmpc export-controller",
        (*CORE_SOURCES, LAYER[fmi]),
        sc.duration,
        sc.tau_s,
        _record(mpc, data, settings, law, reference_hash(sc)),
    )
    return {
        "block_config.h": block_config(vars_, MODEL_IDENTIFIER, guid, sc.tau_s, False, fmi),
        "ctrl_config.h": config_h,
        "ctrl_data.h": data_h,
        "modelDescription.xml": md,
    }


def build_controller_fmu(mpc: MPC, settings: ExportSettings, output: str | os.PathLike) -> Path:
    """Generate the data of `mpc`, compile ctrl_src/ around it and write the FMU (with sources)."""
    files = generate_sources(mpc, settings)
    return build_fmu(
        output,
        MODEL_IDENTIFIER,
        settings.fmi_version,
        (*CORE_SOURCES, LAYER[settings.fmi_version]),
        HEADER_FILES,
        files,
    )


def build_controller_library(mpc: MPC, settings: ExportSettings, workdir: str | os.PathLike) -> Path:
    """The same sources as a plain shared library with every function visible (ctypes tests
    call ctrl_solve_qp on recorded QPs)."""
    import shutil

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    for f in (*SOURCE_FILES, *HEADER_FILES):
        shutil.copy(source_dir() / f, workdir / f)
    for name, text in generate_sources(mpc, dataclasses.replace(settings, fmi_version=2)).items():
        (workdir / name).write_text(text)
    lib = workdir / "libquadmpc_ctrl.so"
    compile_library(workdir, SOURCE_FILES, lib)
    return lib


def _hover_only(setup) -> None:
    """The controller FMU carries the hover prediction's constant QP: refuse prediction = "ltv"."""
    if getattr(setup.mpc, "prediction", "hover") != "hover":
        raise ExportError(
            f'[controller] prediction = "{setup.mpc.prediction}": the controller FMU exports the '
            'hover prediction only (its QP is constant); use prediction = "hover" for the export'
        )


def export_settings(
    scenario: Scenario, kind: str, plant_fmu: str | os.PathLike, setup, estimator=None, **fixed
) -> ExportSettings:
    """The settings of exporting `setup` (cosim.build.build_controller) of `scenario`."""
    est = estimator if estimator is not None else setup.estimator
    return ExportSettings(
        scenario=scenario,
        kind=kind,
        plant_fmu=Path(plant_fmu).name,
        estimator=None if est is None else estimator_data(est),
        loop=loop_data(setup.controller, setup.mpc),
        **fixed,
    )


def refuse_unexportable(scenario: Scenario) -> None:
    """One line for what the controller FMU has no C side for yet."""
    prediction = getattr(scenario, "prediction", "hover")
    if prediction not in (None, "hover"):
        raise ExportError(
            f"prediction = {prediction!r}: the controller FMU predicts with the hover model only "
            "(its time-varying prediction has no C side yet)"
        )


def export_controller(
    scenario: Scenario,
    kind: str,
    plant_fmu: str | os.PathLike,
    output: str | os.PathLike,
    use_reference_table: bool = False,
    predict_one_sample: bool = False,
    setup=None,
    estimator=None,
    fmi_version: int = 2,
    noise_inputs: bool = False,
) -> Path:
    """`quadmpc export-controller`: the MPC of `scenario` (and its estimator, or the one given)
    as an FMI 2.0 or 3.0 co-simulation FMU."""
    from cosim.build import build_controller

    check_fmi_version(fmi_version)
    refuse_unexportable(scenario)
    setup = setup or build_controller(scenario, kind, plant_fmu)
    _hover_only(setup)  # a per-controller [controller.<kind>] prediction too
    settings = export_settings(
        scenario,
        kind,
        plant_fmu,
        setup,
        estimator,
        use_reference_table=use_reference_table,
        predict_one_sample=predict_one_sample,
        noise_inputs=noise_inputs,
        fmi_version=fmi_version,
    )
    return build_controller_fmu(setup.mpc, settings, output)


def _loads(path: Path, guid: str) -> bool:
    """A cached controller FMU is whole: its archive reads back, its modelDescription carries the
    expected GUID and its library is there (else it is rebuilt)."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            if z.testzip() is not None:
                return False
            names = set(z.namelist())
            md = z.read("modelDescription.xml").decode()
    except (OSError, KeyError, zipfile.BadZipFile, UnicodeDecodeError, EOFError):
        return False
    return guid in md and any(n.startswith("binaries/") and n.endswith(f"/{MODEL_IDENTIFIER}.so") for n in names)


def cached_controller_fmu(
    scenario: Scenario,
    kind: str,
    plant_fmu: str | os.PathLike,
    setup,
    use_reference_table: bool = False,
    fmi_version: int = 2,
) -> Path:
    """The controller FMU of this scenario and MPC from the cache (QUADMPC_CACHE), exported on
    first use, by one process at a time (cosim.fmu.locked_build), and again when the cached file
    does not read back whole."""
    refuse_unexportable(scenario)
    _hover_only(setup)
    settings = export_settings(
        scenario,
        kind,
        plant_fmu,
        setup,  # a preview needs the embedded references
        use_reference_table=use_reference_table or bool(scenario.preview),
        fmi_version=check_fmi_version(fmi_version),
    )
    files = generate_sources(setup.mpc, settings)
    digest = _digest(*files.values())[:16]
    guid = read_guid(files["modelDescription.xml"])
    tag = "" if fmi_version == 2 else "fmi3-"
    path = cache_dir() / f"{MODEL_IDENTIFIER}-{tag}{digest}.fmu"

    def build(p: Path) -> None:
        build_fmu(p, MODEL_IDENTIFIER, fmi_version, (*CORE_SOURCES, LAYER[fmi_version]), HEADER_FILES, files)

    return locked_build(path, build, lambda p: _loads(p, guid))


def read_guid(model_description_xml: str) -> str:
    import re

    m = re.search(r'(?:guid|instantiationToken)="([^"]+)"', model_description_xml)
    return m.group(1) if m else ""


def expected_record(scenario: Scenario, kind: str, plant_fmu: str | os.PathLike, setup) -> dict:
    """The record a controller FMU exported for this run would carry (its control law's hash)."""
    settings = export_settings(scenario, kind, plant_fmu, setup, use_reference_table=bool(scenario.preview))
    data = controller_data(setup.mpc)
    est = settings.estimator
    A, B = (setup.mpc.lin.A, setup.mpc.lin.B) if est is None else (est.A, est.B)
    parts = _data_parts(data, scenario.reference_array(scenario.times()), A, B, setup.mpc, settings)
    return _record(
        setup.mpc, data, settings, control_law_hash(parts, _config(setup.mpc, data, settings)), reference_hash(scenario)
    )


def check_exported_for(
    path: str | os.PathLike, scenario: Scenario, kind: str, plant_fmu: str | os.PathLike, setup
) -> None:
    """Raise ExportError unless the controller FMU at `path` computes this run's control law (its
    recorded hash; where it differs, the first recorded settings that do are named)."""
    rec = read_record(path)
    if rec is None or "controller_hash" not in rec:
        raise ExportError(
            f"{path} carries no quadmpc export record with a control-law hash: re-export it "
            f"(quadmpc export-controller {scenario.name})"
        )
    want = expected_record(scenario, kind, plant_fmu, setup)
    if rec.get("predict_one_sample"):
        raise ExportError(
            f"{path} plans one sample ahead (predict_one_sample, for Jacobi engines): "
            "this loop applies each command at once; export it without --predict-one-sample"
        )
    if rec.get("use_reference_table") and rec.get("reference_hash") != want["reference_hash"]:
        raise ExportError(
            f"{path} follows the references embedded from scenario '{rec.get('scenario')}', "
            f"not those of '{scenario.name}'"
        )
    if rec["controller_hash"] == want["controller_hash"]:
        return
    keys = (
        "controller",
        "tau_s",
        "estimator",
        "estimator_settings",
        "mpc_config",
        "plant_parameters",
        "model_overrides",
        "loop",
        "qp_variables",
        "qp_rows",
        "preview",
        "noise_inputs",
    )
    diff = [
        k
        for k in keys
        if json.dumps(rec.get(k), sort_keys=True, default=str) != json.dumps(want.get(k), sort_keys=True, default=str)
    ]
    what = "; ".join(f"{k}: {_short(rec.get(k))} there, {_short(want.get(k))} here" for k in diff[:3])
    raise ExportError(
        f"{path} was exported from scenario '{rec.get('scenario')}' with another control law "
        f"(hash {rec['controller_hash']}, this run's {want['controller_hash']})"
        f"{': ' + what if what else ''}; re-export it for '{scenario.name}' or leave out --controller-fmu"
    )


def _short(v) -> str:
    s = json.dumps(v, sort_keys=True, default=str)
    return s if len(s) <= 60 else s[:57] + "..."


__all__ = [
    "COMMAND_NAMES",
    "MODEL_IDENTIFIER",
    "NOISE_NAMES",
    "REFERENCE_NAMES",
    "SAMPLING",
    "ExportSettings",
    "Variable",
    "build_controller_fmu",
    "build_controller_library",
    "cached_controller_fmu",
    "check_exported_for",
    "control_law_hash",
    "expected_record",
    "export_controller",
    "export_settings",
    "generate_sources",
    "variables",
]

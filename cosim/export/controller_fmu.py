"""The controller FMU: build an FMI 2.0 co-simulation FMU from ctrl_src/ around the controller's
C data (cosim.export.data), with its modelDescription, sources and a cache of exports per scenario."""

import dataclasses
import hashlib
import json
import os
import shutil
import subprocess
import tempfile
import uuid
import zipfile
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr

import numpy as np

from controller import MPC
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
from cosim.fmu import FMUBuildError, cache_dir, fmi_headers_dir, platform_dir
from cosim.scenario import Scenario
from fmu_src.variables import INPUT_NAMES, STATE_UNITS

MODEL_IDENTIFIER = "QuadMPC"
SOURCE_FILES = ("qp.c", "loop.c", "controller.c", "fmi2Functions.c")
HEADER_FILES = ("qp.h", "loop.h", "controller.h")
CFLAGS = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-fPIC")
REFERENCE_NAMES = ("x_ref", "y_ref", "z_ref", "psi_ref")
COMMAND_NAMES = INPUT_NAMES   # the controller's outputs carry the plant's input names
MAX_ITER = DEFAULT_MAX_ITER       # the FMU's QP: the in-process native back-end's defaults
TOL_PRIMAL = DEFAULT_TOL_PRIMAL   # allowed violation of a unit-scaled row


def source_dir() -> Path:
    """The controller FMU's hand-written C sources (a data package like fmu_src)."""
    import ctrl_src

    return Path(list(ctrl_src.__path__)[0])



@dataclass(frozen=True)
class Variable:
    name: str
    vr: int
    type: str            # Real, Integer, Boolean
    causality: str
    variability: str
    description: str
    start: float | int | bool | None = None
    initial: str | None = None
    unit: str | None = None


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


def variables(mpc: MPC, data: ControllerData, settings: ExportSettings) -> list[Variable]:
    """One table: value references, causality and start values; the C enum and the
    modelDescription are both generated from it."""
    sc = settings.scenario
    ny = len(STATE_NAMES)
    est = settings.estimator
    if est is None and data.nx != ny:
        raise ExportError(f"the MPC's state has {data.nx} entries but no estimator is exported: "
                          f"the controller FMU's inputs are the plant's {ny} states")
    if est is not None:
        shapes = {"A": (data.nx, data.nx), "B": (data.nx, data.nu), "C": (ny, data.nx), "L": (data.nx, ny),
                  "y_eq": (ny,)}
        for name, shape in shapes.items():
            if np.shape(getattr(est, name)) != shape:
                raise ExportError(f"estimator.{name} has shape {np.shape(getattr(est, name))}: expected {shape}")
    if settings.predict_one_sample and (est is not None or settings.loop is not None):
        raise ExportError("predict_one_sample is for the MPC on measured states only: with an estimator or "
                          "the offset-free loop the time update would use the delayed command")
    ref0 = sc.reference_array(np.zeros(1))[0]
    v: list[Variable] = []
    for i, (name, unit) in enumerate(zip(STATE_NAMES, STATE_UNITS)):
        v.append(Variable(name, i, "Real", "input", "continuous", f"measured plant state {name}",
                          float(data.x_eq[i]), unit=unit))
    for i, name in enumerate(REFERENCE_NAMES):
        v.append(Variable(name, ny + i, "Real", "input", "continuous",
                          f"reference of {name[:-4]} (held over the horizon)", float(ref0[i]),
                          unit="rad" if name == "psi_ref" else "m"))
    k = ny + data.nref
    for i, name in enumerate(COMMAND_NAMES):
        v.append(Variable(name, k + i, "Real", "output", "discrete", f"rotor {i + 1} speed command u(k)",
                          float(data.u_eq[i]), initial="exact", unit="rad/s"))
    k += data.nu
    v.append(Variable("slack", k, "Real", "output", "discrete",
                      "largest angle-constraint slack of the last QP", 0.0, initial="exact", unit="rad"))
    v.append(Variable("angle_limit_deg", k + 1, "Real", "parameter", "tunable",
                      "bound on |phi|, |theta| (enters the angle rows' bounds only; in (backoff, 85))",
                      float(mpc.config.angle_limit_deg), initial="exact", unit="deg"))
    k += 2
    consts = [("tau_s", sc.tau_s, "s", "controller sample time"),
              ("u_min", mpc.u_min, "rad/s", "lowest rotor command"),
              ("u_max", mpc.u_max, "rad/s", "highest rotor command"),
              ("delta_min", mpc.delta_min, "rad/s", "largest decrease of a command per sample"),
              ("delta_max", mpc.delta_max, "rad/s", "largest increase of a command per sample"),
              ("angle_backoff_deg", mpc.config.angle_backoff_deg, "deg", "internal tightening of the angle limit"),
              ("slack_weight", mpc.config.slack_weight, None, "linear penalty of the angle slack")]
    for j, (name, val, unit, desc) in enumerate(consts):
        v.append(Variable(name, k + j, "Real", "local", "constant", f"{desc} (fixed at export)", float(val),
                          initial="exact", unit=unit))
    v.append(Variable("status", 0, "Integer", "output", "discrete",
                      "last QP: 1 solved, -1 infeasible, -4 iteration limit, -7 not finite (then the shifted "
                      "previous plan is applied), 0 before the first sample", 0, initial="exact"))
    v.append(Variable("iterations", 1, "Integer", "output", "discrete", "active-set changes of the last QP", 0,
                      initial="exact"))
    v.append(Variable("horizon", 2, "Integer", "local", "constant", "prediction horizon N (fixed at export)",
                      int(data.N), initial="exact"))
    v.append(Variable("use_reference_table", 0, "Boolean", "parameter", "fixed",
                      "true: follow the scenario's references sampled at tau_s (embedded at export) instead "
                      "of the reference inputs", bool(settings.use_reference_table), initial="exact"))
    v.append(Variable("predict_one_sample", 1, "Boolean", "parameter", "fixed",
                      "true: plan from the state predicted one sample ahead (eq. 2), for engines that apply "
                      "each output one sample later (Jacobi masters such as libcosim)",
                      bool(settings.predict_one_sample), initial="exact"))
    return v


def _config_header(mpc: MPC, data: ControllerData, settings: ExportSettings, vars_: list[Variable],
                   guid: str) -> str:
    reals = [x for x in vars_ if x.type == "Real"]
    consts = [x for x in reals if x.variability == "constant"]
    enum = ",\n    ".join(f"vr_{x.name} = {x.vr}" for x in vars_
                          if x.name not in STATE_NAMES and x.name not in REFERENCE_NAMES)
    names = ", ".join(f'"{x.name}"' for x in reals if x.causality == "input")
    starts = ", ".join(format(float(x.start), ".17g") for x in reals if x.causality == "input")
    cfg = mpc.config
    return f"""/* Generated by quadmpc export-controller: sizes and settings of this export. Do not edit. */
#ifndef QUADMPC_CTRL_CONFIG_H
#define QUADMPC_CTRL_CONFIG_H

#define CTRL_MODEL_IDENTIFIER "{MODEL_IDENTIFIER}"
#define CTRL_GUID "{guid}"
#define CTRL_NZ {data.nz}          /* QP variables */
#define CTRL_NROWS {len(data.c_lo)}     /* constraint rows (simple bounds first) */
#define CTRL_NDYN {data.n_dyn}      /* leading rows whose bounds depend on xi(k), u(k-1) */
#define CTRL_NGU {max(1, len(data.G))}       /* distinct rows of G among them */
#define CTRL_NX {data.nx}          /* MPC state */
#define CTRL_NY {len(STATE_NAMES)}          /* measured plant states (inputs) */
#define CTRL_EST {0 if settings.estimator is None else 1}           /* linear estimator exported */
#define CTRL_EST_NYAW {0 if settings.estimator is None else len(settings.estimator.yaw_pairs)}
#define CTRL_EST_YAW_INDEX {0 if settings.estimator is None else int(settings.estimator.yaw_index)}
#define CTRL_LOOP {0 if settings.loop is None else 1}          /* LoopController around the MPC */
#define CTRL_LOOP_YAW {1 if settings.loop is not None and settings.loop.yaw else 0}
#define CTRL_LOOP_NYAW {len(settings.loop.yaw_pairs) if settings.loop is not None and settings.loop.yaw else 0}
#define CTRL_LOOP_OFFSET {1 if settings.loop is not None and settings.loop.Md is not None else 0}
#define CTRL_LOOP_VIRTUAL {1 if settings.loop is not None and settings.loop.omega_h else 0}
#define CTRL_LOOP_OMEGA_H {float((settings.loop.omega_h if settings.loop is not None else None) or 0.0)!r}
#define CTRL_EST_OMEGA_H {float((settings.estimator.omega_h if settings.estimator is not None else None) or 0.0)!r}
#define CTRL_NU {data.nu}
#define CTRL_NREF {data.nref}
#define CTRL_N {data.N}
#define CTRL_NSLACK {data.n_slack}
#define CTRL_NREFTAB {settings.scenario.n_steps}
#define CTRL_TAU_S {settings.scenario.tau_s!r}
#define CTRL_U_MIN {float(mpc.u_min)!r}
#define CTRL_U_MAX {float(mpc.u_max)!r}
#define CTRL_ANGLE_LIMIT_DEG {float(cfg.angle_limit_deg)!r}
#define CTRL_ANGLE_BACKOFF_DEG {float(cfg.angle_backoff_deg)!r}
#define CTRL_USE_REFERENCE_TABLE {1 if settings.use_reference_table else 0}
#define CTRL_PREDICT_ONE_SAMPLE {1 if settings.predict_one_sample else 0}
#define CTRL_MAX_ITER {MAX_ITER}
#define CTRL_TOL_PRIMAL {TOL_PRIMAL!r}
#define CTRL_FIRST_CONSTANT {consts[0].vr}
#define CTRL_N_CONSTANTS {len(consts)}

/* value references (inputs: 0 .. CTRL_NX + CTRL_NREF - 1, the states then the references) */
typedef enum {{
    {enum}
}} CtrlValueReference;

static const char *const ctrl_input_names[{len(STATE_NAMES) + data.nref}] = {{ {names} }};
static const double ctrl_input_start[{len(STATE_NAMES) + data.nref}] = {{ {starts} }};
static const double ctrl_constants[{len(consts)}] = {{ {", ".join(format(float(x.start), ".17g") for x in consts)} }};

#endif
"""


def _data_header(data: ControllerData, ref_table: np.ndarray, A: np.ndarray, B: np.ndarray,
                 est: EstimatorData | None = None, loop: LoopData | None = None) -> str:
    d = data
    parts = ["/* Generated by quadmpc export-controller: the QP of the exported MPC. Do not edit. */\n"
             "#ifndef QUADMPC_CTRL_DATA_H\n#define QUADMPC_CTRL_DATA_H\n"]
    for name, arr in (("ctrl_x_eq", d.x_eq), ("ctrl_u_eq", d.u_eq), ("ctrl_Rinv", d.Rinv), ("ctrl_M", d.M),
                      ("ctrl_c_lo", d.c_lo), ("ctrl_c_hi", d.c_hi), ("ctrl_dc_lo", d.dc_lo),
                      ("ctrl_dc_hi", d.dc_hi), ("ctrl_G", d.G), ("ctrl_F_x", d.F_x), ("ctrl_F_r", d.F_r),
                      ("ctrl_f_c", d.f_c), ("ctrl_to_moves", d.to_moves), ("ctrl_row_scale", d.row_scale),
                      ("ctrl_ref_table", ref_table), ("ctrl_A", A), ("ctrl_B", B)):
        parts.append(_c_array("double", name, arr))
    parts.append(_c_array("unsigned char", "ctrl_has_lo", d.has_lo, fmt=""))
    parts.append(_c_array("unsigned char", "ctrl_has_hi", d.has_hi, fmt=""))
    parts.append(_c_array("int", "ctrl_row_src", d.row_src, fmt=""))
    parts.append(_c_array("int", "ctrl_G_row", d.G_row, fmt=""))
    if est is not None:
        ILC = np.eye(est.A.shape[0]) - est.L @ est.C      # predict-then-correct as one map (loop.h)
        W = np.hstack([ILC @ est.A, ILC @ est.B, est.L])
        for name, arr in (("ctrl_est_W", W), ("ctrl_est_y_eq", est.y_eq)):
            parts.append(_c_array("double", name, arr))
        if est.yaw_pairs:
            parts.append(_c_array("int", "ctrl_est_yaw_pairs", np.asarray(est.yaw_pairs).ravel(), fmt=""))
    if loop is not None and loop.yaw:
        parts.append(_c_array("int", "ctrl_loop_yaw_pairs", np.asarray(loop.yaw_pairs).ravel(), fmt=""))
    if loop is not None and loop.Md is not None:
        for name, arr in (("ctrl_loop_Md", loop.Md), ("ctrl_loop_t_lo", loop.t_lo), ("ctrl_loop_t_hi", loop.t_hi)):
            parts.append(_c_array("double", name, arr))
    parts.append("#endif\n")
    return "\n".join(parts)


def _model_description(vars_: list[Variable], guid: str, settings: ExportSettings, mpc: MPC,
                       data: ControllerData) -> str:
    sc = settings.scenario
    record = {"scenario": sc.name, "scenario_source": str(sc.source), "controller": settings.kind,
              "estimator": "none" if settings.estimator is None else settings.estimator.kind,
              "estimator_settings": None if settings.estimator is None else settings.estimator.settings,
              "plant_fmu": settings.plant_fmu,
              "tau_s": sc.tau_s, "qp_variables": data.nz, "qp_rows": int(len(data.c_lo)),
              "mpc_config": json.loads(json.dumps(dataclasses.asdict(mpc.config), default=str)),
              "delta_min": mpc.delta_min, "delta_max": mpc.delta_max, "u_max": mpc.u_max,
              "model_overrides": sc.model,
              "loop": None if settings.loop is None else {"yaw_frame": settings.loop.yaw,
                                                          "input_target": settings.loop.Md is not None,
                                                          "virtual_input_omega_h": settings.loop.omega_h}, "solver": "dual active set (Goldfarb-Idnani), ctrl_src/qp.c"}
    rows = []
    for x in sorted(vars_, key=lambda x: ({"Real": 0, "Integer": 1, "Boolean": 2}[x.type], x.vr)):
        attrs = f'name={quoteattr(x.name)} valueReference="{x.vr}" causality="{x.causality}" ' \
                f'variability="{x.variability}"'
        if x.initial:
            attrs += f' initial="{x.initial}"'
        attrs += f" description={quoteattr(x.description)}"
        start = "" if x.start is None else (f' start="{"true" if x.start else "false"}"' if x.type == "Boolean"
                                            else f' start="{format(x.start, ".17g") if x.type == "Real" else int(x.start)}"')
        unit = f' unit="{x.unit}"' if x.unit else ""
        rows.append(f"    <ScalarVariable {attrs}>\n      <{x.type}{start}{unit if x.type == 'Real' else ''}/>\n"
                    f"    </ScalarVariable>")
    order = sorted(vars_, key=lambda x: ({"Real": 0, "Integer": 1, "Boolean": 2}[x.type], x.vr))
    outputs = [str(i + 1) for i, x in enumerate(order) if x.causality == "output"]
    units = sorted({x.unit for x in vars_ if x.unit})
    unit_defs = "\n".join(f'    <Unit name="{u}"/>' for u in units)
    what = "Exponentially parametrized MPC (eq. 25)" if settings.kind == "parametrized" else "Full MPC (eqs. 8-21)"
    desc = (f"{what} of the quadrotor ('Parametrized Model Predictive Control to Quadrotor'), exported from "
            f"scenario '{sc.name}' ({settings.kind}); QP of {data.nz} variables and {len(data.c_lo)} rows solved by a dual active-set method in C. Fixed at export: everything but "
            f"angle_limit_deg.")
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="{MODEL_IDENTIFIER}" guid="{guid}"
  description={quoteattr(desc)} generationTool="quadmpc export-controller" variableNamingConvention="flat"
  numberOfEventIndicators="0">
  <CoSimulation modelIdentifier="{MODEL_IDENTIFIER}" canHandleVariableCommunicationStepSize="true"
    canInterpolateInputs="false" canBeInstantiatedOnlyOncePerProcess="false" canGetAndSetFMUstate="false"
    canSerializeFMUstate="false" canNotUseMemoryManagementFunctions="false" providesDirectionalDerivative="false">
    <SourceFiles>
{chr(10).join(f'      <File name="{f}"/>' for f in SOURCE_FILES)}
    </SourceFiles>
  </CoSimulation>
  <UnitDefinitions>
{unit_defs}
  </UnitDefinitions>
  <LogCategories>
    <Category name="logStatusWarning" description="QP failures (the shifted plan applied)"/>
    <Category name="logStatusError" description="refused calls and invalid inputs"/>
    <Category name="logCalls" description="function calls"/>
  </LogCategories>
  <DefaultExperiment startTime="0" stopTime="{sc.duration!r}" stepSize="{sc.tau_s!r}"/>
  <VendorAnnotations>
    <Tool name="quadmpc">
      <Export>{escape(json.dumps(record, sort_keys=True))}</Export>
    </Tool>
  </VendorAnnotations>
  <ModelVariables>
{chr(10).join(rows)}
  </ModelVariables>
  <ModelStructure>
    <Outputs>
{chr(10).join(f'      <Unknown index="{i}"/>' for i in outputs)}
    </Outputs>
  </ModelStructure>
</fmiModelDescription>
"""


def generate_sources(mpc: MPC, settings: ExportSettings) -> dict[str, str]:
    """The generated files of one export: ctrl_config.h, ctrl_data.h, modelDescription.xml."""
    if not isinstance(mpc, MPC):   # a wrapper transforms states or commands the C step would not
        raise ExportError(f"the controller is a {type(mpc).__name__}, not an MPC: only the MPC itself "
                          "(with a linear estimator) is exported")
    sc = settings.scenario
    if sc.preview:
        raise ExportError("scenario.preview = true: the controller FMU takes the current reference only")
    data = controller_data(mpc)
    ref_table = sc.reference_array(sc.times())
    est = settings.estimator
    A, B = (mpc.lin.A, mpc.lin.B) if est is None else (est.A, est.B)
    data_h = _data_header(data, ref_table, A, B, est, settings.loop)
    vars_ = variables(mpc, data, settings)
    key = hashlib.sha256(data_h.encode())
    key.update(json.dumps([dataclasses.astuple(v) for v in vars_]).encode())
    for f in (*SOURCE_FILES, *HEADER_FILES):
        key.update((source_dir() / f).read_bytes())
    guid = "{" + str(uuid.UUID(key.hexdigest()[:32])) + "}"
    return {"ctrl_config.h": _config_header(mpc, data, settings, vars_, guid), "ctrl_data.h": data_h,
            "modelDescription.xml": _model_description(vars_, guid, settings, mpc, data)}


def _compile(src: Path, out: Path, extra: tuple[str, ...] = ()) -> None:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise FMUBuildError("no C compiler found: install gcc or set CC")
    cmd = [cc, *CFLAGS, *extra, "-shared", "-I", str(src), "-I", str(fmi_headers_dir()),
           *(str(src / f) for f in SOURCE_FILES), "-o", str(out), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise FMUBuildError(f"compiling the controller failed:\n{' '.join(cmd)}\n{proc.stderr}")


def build_controller_fmu(mpc: MPC, settings: ExportSettings, output: str | os.PathLike) -> Path:
    """Generate the data of `mpc`, compile ctrl_src/ around it and write the FMU (with sources)."""
    output = Path(output)
    files = generate_sources(mpc, settings)
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        for f in (*SOURCE_FILES, *HEADER_FILES):
            shutil.copy(source_dir() / f, t / f)
        for name, text in files.items():
            (t / name).write_text(text)
        lib = t / f"{MODEL_IDENTIFIER}.so"
        _compile(t, lib, ("-fvisibility=hidden",))
        output.parent.mkdir(parents=True, exist_ok=True)
        partial = output.with_name(output.name + ".part")
        with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as z:
            z.write(t / "modelDescription.xml", "modelDescription.xml")
            z.write(lib, f"binaries/{platform_dir(2)}/{MODEL_IDENTIFIER}.so")
            for f in (*SOURCE_FILES, *HEADER_FILES, "ctrl_config.h", "ctrl_data.h"):
                z.write(t / f, f"sources/{f}")
        partial.replace(output)
    return output


def build_controller_library(mpc: MPC, settings: ExportSettings, workdir: str | os.PathLike) -> Path:
    """The same sources as a plain shared library with every function visible (ctypes tests
    call ctrl_solve_qp on recorded QPs)."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    for f in (*SOURCE_FILES, *HEADER_FILES):
        shutil.copy(source_dir() / f, workdir / f)
    for name, text in generate_sources(mpc, settings).items():
        (workdir / name).write_text(text)
    lib = workdir / "libquadmpc_ctrl.so"
    _compile(workdir, lib)
    return lib


def export_controller(scenario: Scenario, kind: str, plant_fmu: str | os.PathLike, output: str | os.PathLike,
                      use_reference_table: bool = False, predict_one_sample: bool = False, setup=None,
                      estimator=None) -> Path:
    """`quadmpc export-controller`: the MPC of `scenario` (and its estimator, or the one given)
    as an FMI 2.0 co-simulation FMU."""
    from cosim.build import build_controller

    setup = setup or build_controller(scenario, kind, plant_fmu)
    est = estimator if estimator is not None else setup.estimator
    settings = ExportSettings(scenario=scenario, kind=kind, plant_fmu=Path(plant_fmu).name,
                              use_reference_table=use_reference_table, predict_one_sample=predict_one_sample,
                              estimator=None if est is None else estimator_data(est),
                              loop=loop_data(setup.controller, setup.mpc))
    return build_controller_fmu(setup.mpc, settings, output)


def cached_controller_fmu(scenario: Scenario, kind: str, plant_fmu: str | os.PathLike, setup,
                          use_reference_table: bool = False) -> Path:
    """The controller FMU of this scenario and MPC from the cache (QUADMPC_CACHE), exported on first use."""
    settings = ExportSettings(scenario=scenario, kind=kind, plant_fmu=Path(plant_fmu).name,
                              use_reference_table=use_reference_table,
                              estimator=None if setup.estimator is None else estimator_data(setup.estimator),
                              loop=loop_data(setup.controller, setup.mpc))
    files = generate_sources(setup.mpc, settings)
    digest = hashlib.sha256("".join(files.values()).encode()).hexdigest()[:16]
    path = cache_dir() / f"{MODEL_IDENTIFIER}-{digest}.fmu"
    if not path.is_file():
        build_controller_fmu(setup.mpc, settings, path)
    return path

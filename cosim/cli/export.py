"""`quadmpc export-controller` and `export-system`: the MPC as an FMU, plant + controller as SSP."""
from __future__ import annotations

from pathlib import Path

from cosim.cli.common import UsageError, fmu_file, writable_dir


def _load_for_export(args):
    """The scenario, the plant FMU and the output file, each checked before anything is built."""
    from cosim.scenario import ScenarioError, load_scenario

    try:
        sc = load_scenario(args.scenario)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    out = Path(args.output)
    if out.is_dir():
        raise UsageError(f"--output {out}: is a directory, give the file's name")
    writable_dir(out.parent, "--output")
    return sc, fmu_file(args.fmu)


def _cmd_export_controller(args) -> int:
    from cosim.export import ExportError, export_controller

    sc, plant = _load_for_export(args)
    try:
        out = export_controller(sc, args.controller, plant, args.output, use_reference_table=args.reference_table,
                                predict_one_sample=args.predict_one_sample)
    except ExportError as exc:
        raise UsageError(str(exc)) from None
    print(f"wrote {out}")
    return 0


def _cmd_export_system(args) -> int:
    from cosim.export import ExportError, export_system

    sc, plant = _load_for_export(args)
    try:
        out = export_system(sc, plant, args.output, kind=args.controller)
    except ExportError as exc:
        raise UsageError(str(exc)) from None
    print(f"wrote {out}")
    return 0


def add_parser(sub) -> None:
    ec = sub.add_parser("export-controller", help="export the scenario's MPC as an FMI 2.0 co-simulation FMU",
                        description="Generate C data from the configured MPC (its QP, first-move rows, limits) and "
                                    "compile ctrl_src/ (a dual active-set QP solver, the MPC step, an FMI 2.0 layer) "
                                    "into a co-simulation FMU with sources. Inputs: the 12 plant states and "
                                    "x_ref, y_ref, z_ref, psi_ref; outputs: omega1..4, status, iterations, slack.")
    ec.add_argument("scenario", help="packaged scenario name (e.g. paper) or path to a .toml file")
    ec.add_argument("--output", "-o", default="QuadMPC.fmu", help="where to write the FMU (default: %(default)s)")
    ec.add_argument("--controller", choices=("parametrized", "full"), default="parametrized",
                    help="which MPC of the scenario (default: %(default)s)")
    ec.add_argument("--fmu", help="plant FMU whose parameters the MPC uses (default: the cached build of fmu_src/)")
    ec.add_argument("--reference-table", action="store_true",
                    help="follow the scenario's references (embedded, sampled at tau_s) instead of the reference inputs")
    ec.add_argument("--predict-one-sample", action="store_true",
                    help="plan from the state predicted one sample ahead: for engines that apply each output one "
                         "sample later (parallel/Jacobi stepping)")
    ec.set_defaults(func=_cmd_export_controller)
    es = sub.add_parser("export-system", help="write plant FMU + controller FMU as an SSP 1.0 closed loop",
                        description="Write System.ssp: SystemStructure.ssd connecting the plant's 12 states to the "
                                    "controller and its 4 commands to the plant, both FMUs under resources/. The "
                                    "controller follows the scenario's references and compensates the one-sample "
                                    "delay of parallel stepping; run it at step tau_s.")
    es.add_argument("scenario", help="packaged scenario name (e.g. paper) or path to a .toml file")
    es.add_argument("--output", "-o", default="System.ssp", help="where to write the SSP (default: %(default)s)")
    es.add_argument("--controller", choices=("parametrized", "full"), default="parametrized",
                    help="which MPC of the scenario (default: %(default)s)")
    es.add_argument("--fmu", help="the plant FMU to package (default: the cached build of fmu_src/)")
    es.set_defaults(func=_cmd_export_system)

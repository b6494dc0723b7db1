"""`quadmpc export-controller` and `export-system`: the MPC as an FMU, plant + controller as SSP."""

from __future__ import annotations

from pathlib import Path

from cosim.cli.common import UsageError, fmu_file, regular_output, writable_dir


def _steps(text: str) -> int:
    import argparse

    try:
        v = int(text)
    except ValueError:
        v = 0
    if not 1 <= v <= 1000:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer in 1..1000")
    return v


def _load_for_export(args):
    """The scenario, the plant FMU and the output file, each checked before anything is built."""
    from cosim.scenario import ScenarioError, load_scenario

    try:
        sc = load_scenario(args.scenario)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    out = regular_output(Path(args.output), "--output")
    if out.is_dir():
        raise UsageError(f"--output {out}: is a directory, give the file's name")
    writable_dir(out.parent, "--output")
    plant = fmu_file(args.fmu, fmi_version=args.fmi_version)
    if args.fmu and args.fmi_version is not None:
        from fmpy import read_model_description

        have = int(read_model_description(str(plant)).fmiVersion.split(".")[0])
        if have != args.fmi_version:
            raise UsageError(
                f"--fmi-version {args.fmi_version}: --fmu {args.fmu} is an FMI {have}.0 FMU "
                f"(build one with: quadmpc fmu build --fmi-version {args.fmi_version})"
            )
    return sc, plant


def _cmd_export_controller(args) -> int:
    from cosim.export import ExportError, export_controller

    sc, plant = _load_for_export(args)
    try:
        out = export_controller(
            sc,
            args.controller,
            plant,
            args.output,
            use_reference_table=args.reference_table,
            predict_one_sample=args.predict_one_sample,
            fmi_version=args.fmi_version or 2,
        )
    except ExportError as exc:
        raise UsageError(str(exc)) from None
    print(f"wrote {out}")
    return 0


def _cmd_export_system(args) -> int:
    from cosim.export import ExportError, export_system

    sc, plant = _load_for_export(args)
    try:
        out = export_system(sc, plant, args.output, kind=args.controller, steps_per_sample=args.steps_per_sample)
    except ExportError as exc:
        raise UsageError(str(exc)) from None
    print(f"wrote {out}")
    return 0


def add_parser(sub) -> None:
    ec = sub.add_parser(
        "export-controller",
        help="export the scenario's MPC as an FMI 2.0 or 3.0 co-simulation FMU",
        description="Generate C data from the configured MPC (its QP, first-move rows, limits) and "
        "compile ctrl_src/ (a dual active-set QP solver, the MPC step, the estimator and "
        "loop, an FMI 2.0 or 3.0 layer) into a co-simulation FMU with sources. Inputs: the "
        "12 plant states and x_ref, y_ref, z_ref, psi_ref; outputs: omega1..4, status, "
        "iterations, slack. It samples at k tau_s whatever the communication step.",
    )
    ec.add_argument("scenario", help="packaged scenario name (e.g. paper) or path to a .toml file")
    ec.add_argument("--output", "-o", default="QuadMPC.fmu", help="where to write the FMU (default: %(default)s)")
    ec.add_argument(
        "--controller",
        choices=("parametrized", "full"),
        default="parametrized",
        help="which MPC of the scenario (default: %(default)s)",
    )
    ec.add_argument("--fmu", help="plant FMU whose parameters the MPC uses (default: the cached build of fmu_src/)")
    ec.add_argument(
        "--reference-table",
        action="store_true",
        help="follow the scenario's references (embedded, sampled at tau_s) instead of the reference inputs",
    )
    ec.add_argument(
        "--predict-one-sample",
        action="store_true",
        help="plan from the state predicted one sample ahead: for engines that apply each output one "
        "sample later (parallel/Jacobi stepping)",
    )
    ec.add_argument(
        "--fmi-version",
        type=int,
        choices=(2, 3),
        default=None,
        help="FMI version of the FMU (default: 2; the plant --fmu, if given, must be of it)",
    )
    ec.set_defaults(func=_cmd_export_controller)
    es = sub.add_parser(
        "export-system",
        help="write plant FMU + controller FMU as an SSP 1.0 closed loop",
        description="Write System.ssp: SystemStructure.ssd connecting the plant's 12 states to the "
        "controller, its 4 commands to the plant, and a source FMU of the scenario's "
        "references, disturbances and measurement noise; all FMUs under resources/, of "
        "one FMI version. For engines that step the FMUs in parallel (libcosim, ecos, "
        "OMSimulator): run it at a step of tau_s / --steps-per-sample.",
    )
    es.add_argument("scenario", help="packaged scenario name (e.g. paper) or path to a .toml file")
    es.add_argument("--output", "-o", default="System.ssp", help="where to write the SSP (default: %(default)s)")
    es.add_argument(
        "--controller",
        choices=("parametrized", "full"),
        default="parametrized",
        help="which MPC of the scenario (default: %(default)s)",
    )
    es.add_argument("--fmu", help="the plant FMU to package (default: the cached build of fmu_src/)")
    es.add_argument(
        "--fmi-version",
        type=int,
        choices=(2, 3),
        default=None,
        help="FMI version of all three FMUs (default: 2, or that of --fmu)",
    )
    es.add_argument(
        "--steps-per-sample",
        type=_steps,
        default=10,
        metavar="M",
        help="communication steps per controller sample tau_s, 1..1000 (default: %(default)s): each "
        "command reaches the plant one step late; at 1 the controller plans one sample ahead",
    )
    es.set_defaults(func=_cmd_export_system)

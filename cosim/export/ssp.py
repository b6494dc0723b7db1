"""The closed loop as SSP 1.0: plant FMU + controller FMU (+ the scenario's signal source)
connected in SystemStructure.ssd, FMI 2.0 or 3.0 FMUs, with OMSimulator's fixed-step
vendor annotation beside the standard content.

The engines it is for step every FMU in parallel and exchange values afterwards (Jacobi:
libcosim, ecos, OMSimulator), so a command reaches the plant one communication step after the
measurement it was computed from. The controller samples at k tau_s whatever the step, so the
system runs at a step of tau_s / steps_per_sample (default 10): the delay shrinks to that step
(heavy_windy: 3 mm from our master's loop instead of 7 cm at one step per sample). The
scenario's signals come from a generated source FMU (references, disturbances, measurement
noise), whose outputs at t are their values at t: exactly what the master gives the controller
and the plant. At one step per sample the controller instead follows its embedded reference
table and plans from the state predicted one sample ahead (a reference signal would reach it a
sample late); a scenario with preview = true also takes its references from that table."""

import os
import tempfile
import zipfile
from pathlib import Path
from xml.sax.saxutils import quoteattr

from controller.model import STATE_NAMES
from cosim.export.controller_fmu import (
    COMMAND_NAMES,
    MODEL_IDENTIFIER,
    NOISE_NAMES,
    REFERENCE_NAMES,
    export_controller,
)
from cosim.export.data import ExportError
from cosim.export.signals_fmu import MODEL_IDENTIFIER as SIGNALS_IDENTIFIER
from cosim.export.signals_fmu import build_signals_fmu, signal_table
from cosim.scenario import Scenario
from fmu_src.variables import DISTURBANCE_NAMES

OMS_NAMESPACE = "https://raw.githubusercontent.com/OpenModelica/OMSimulator/master/schema/oms.xsd"


def _connectors(names_kinds) -> str:
    return "\n".join(
        f'          <ssd:Connector name="{n}" kind="{k}"><ssc:Real/></ssd:Connector>' for n, k in names_kinds
    )


def _component(name: str, source: str, names_kinds, bindings: str = "") -> str:
    return f"""      <ssd:Component name="{name}" type="application/x-fmu-sharedlibrary" source="{source}">
        <ssd:Connectors>
{_connectors(names_kinds)}
        </ssd:Connectors>{bindings}
      </ssd:Component>"""


def _ssd(
    scenario: Scenario, plant_md, signals: tuple[str, ...], plant_src: str, ctrl_src: str, signals_src: str, step: float
) -> str:
    """SystemStructure.ssd: the plant's 12 states feed the controller, its 4 commands the plant;
    the source's references and noise the controller, its disturbances the plant."""
    noise = [n for n in signals if n in NOISE_NAMES]
    refs = [n for n in signals if n in REFERENCE_NAMES]
    dist = [n for n in signals if n in DISTURBANCE_NAMES]
    plant_c = (
        [(n, "output") for n in STATE_NAMES] + [(n, "input") for n in COMMAND_NAMES] + [(n, "input") for n in dist]
    )
    ctrl_c = [(n, "input") for n in (*STATE_NAMES, *refs, *noise)] + [(n, "output") for n in COMMAND_NAMES]
    conns = (
        [("plant", n, "controller", n) for n in STATE_NAMES]
        + [("controller", n, "plant", n) for n in COMMAND_NAMES]
        + [("signals", n, "plant", n) for n in dist]
        + [("signals", n, "controller", n) for n in (*refs, *noise)]
    )
    # the scenario's plant parameters, and the initial states that differ from the FMU's start
    # values (some engines, libcosim among them, do not set outputs from a parameter set)
    start = {
        v.name: float(v.start) for v in plant_md.modelVariables if v.start is not None and v.type in ("Real", "Float64")
    }
    values = dict(scenario.plant)
    values.update({k: float(x) for k, x in zip(STATE_NAMES, scenario.initial_state) if start.get(k) != float(x)})
    params = "\n".join(
        f'                <ssv:Parameter name="{k}"><ssv:Real value="{float(v)!r}"/></ssv:Parameter>'
        for k, v in values.items()
    )
    bindings = (
        ""
        if not values
        else f"""
        <ssd:ParameterBindings>
          <ssd:ParameterBinding>
            <ssd:ParameterValues>
              <ssv:ParameterSet version="1.0" name="scenario">
                <ssv:Parameters>
{params}
                </ssv:Parameters>
              </ssv:ParameterSet>
            </ssd:ParameterValues>
          </ssd:ParameterBinding>
        </ssd:ParameterBindings>"""
    )
    comps = [
        _component("plant", plant_src, plant_c, bindings),
        _component("controller", ctrl_src, ctrl_c),
        _component("signals", signals_src, [(n, "output") for n in signals]),
    ]
    lines = "\n".join(
        f'      <ssd:Connection startElement="{a}" startConnector="{b}" endElement="{c}" endConnector="{d}"/>'
        for a, b, c, d in conns
    )
    what = (
        f"quadrotor plant, MPC (sampling at tau_s = {scenario.tau_s} s) and the signals of scenario "
        f"{scenario.name}, for a fixed communication step of {step!r} s"
    )
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<ssd:SystemStructureDescription version="1.0" name={quoteattr(scenario.name)}
  xmlns:ssd="http://ssp-standard.org/SSP1/SystemStructureDescription"
  xmlns:ssc="http://ssp-standard.org/SSP1/SystemStructureCommon"
  xmlns:ssv="http://ssp-standard.org/SSP1/SystemStructureParameterValues"
  xmlns:oms="{OMS_NAMESPACE}"
  generationTool="quadmpc export-system">
  <ssd:System name="closed_loop" description={quoteattr(what)}>
    <ssd:Elements>
{chr(10).join(comps)}
    </ssd:Elements>
    <ssd:Connections>
{lines}
    </ssd:Connections>
    <ssd:Annotations>
      <ssc:Annotation type="org.openmodelica">
        <oms:Annotations>
          <oms:SimulationInformation>
            <oms:FixedStepMaster description="oms-ma" stepSize="{step!r}" relativeTolerance="1e-06"/>
          </oms:SimulationInformation>
        </oms:Annotations>
      </ssc:Annotation>
    </ssd:Annotations>
  </ssd:System>
  <ssd:DefaultExperiment startTime="0" stopTime="{scenario.duration!r}">
    <ssd:Annotations>
      <ssc:Annotation type="org.openmodelica">
        <oms:Annotations>
          <oms:SimulationInformation resultFile="{scenario.name}_res.csv" bufferSize="1"/>
        </oms:Annotations>
      </ssc:Annotation>
    </ssd:Annotations>
  </ssd:DefaultExperiment>
</ssd:SystemStructureDescription>
"""


def export_system(
    scenario: Scenario,
    plant_fmu: str | os.PathLike,
    output: str | os.PathLike,
    kind: str = "parametrized",
    fmi_version: int | None = None,
    steps_per_sample: int = 10,
) -> Path:
    """`quadmpc export-system`: plant FMU + controller FMU + the scenario's signal source as an
    SSP 1.0 archive with SystemStructure.ssd, all FMUs of the plant's FMI version, for Jacobi
    engines stepping at tau_s / steps_per_sample (the step the OMSimulator annotation gives)."""
    from fmpy import read_model_description

    if not (isinstance(steps_per_sample, int) and 1 <= steps_per_sample <= 1000):
        raise ExportError(f"steps_per_sample = {steps_per_sample!r}: expected an integer in 1..1000")
    plant_md = read_model_description(str(plant_fmu))
    version = int(plant_md.fmiVersion.split(".")[0])
    if fmi_version is not None and fmi_version != version:
        raise ExportError(
            f"--fmi-version {fmi_version}: the plant FMU {plant_fmu} is FMI {version}.0 "
            f"(build one with quadmpc fmu build --fmi-version {fmi_version})"
        )
    signals, _ = signal_table(scenario)
    ahead = steps_per_sample == 1  # a whole sample of delay: plan one sample ahead
    table = ahead or bool(scenario.preview)  # references the controller must know in advance
    if table:
        signals = tuple(n for n in signals if n not in REFERENCE_NAMES)
    noise = any(n in NOISE_NAMES for n in signals)
    output = Path(output)
    with tempfile.TemporaryDirectory() as tmp:
        ctrl = export_controller(
            scenario,
            kind,
            plant_fmu,
            Path(tmp) / f"{MODEL_IDENTIFIER}.fmu",
            use_reference_table=table,
            predict_one_sample=ahead,
            noise_inputs=noise,
            fmi_version=version,
        )
        src = build_signals_fmu(scenario, Path(tmp) / f"{SIGNALS_IDENTIFIER}.fmu", version)
        ssd = _ssd(
            scenario,
            plant_md,
            signals,
            "resources/Quadrotor.fmu",
            f"resources/{MODEL_IDENTIFIER}.fmu",
            f"resources/{SIGNALS_IDENTIFIER}.fmu",
            scenario.tau_s / steps_per_sample,
        )
        output.parent.mkdir(parents=True, exist_ok=True)
        fd, partial_name = tempfile.mkstemp(prefix=f".{output.name}.", suffix=".part", dir=output.parent)
        os.close(fd)
        partial = Path(partial_name)
        try:
            with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as z:
                z.writestr("SystemStructure.ssd", ssd)
                z.write(plant_fmu, "resources/Quadrotor.fmu")
                z.write(ctrl, f"resources/{MODEL_IDENTIFIER}.fmu")
                z.write(src, f"resources/{SIGNALS_IDENTIFIER}.fmu")
            os.chmod(partial, 0o644)
            os.replace(partial, output)
        except BaseException:
            partial.unlink(missing_ok=True)
            raise
    return output

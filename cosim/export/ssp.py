"""The closed loop as SSP 1.0: plant FMU + controller FMU connected in SystemStructure.ssd."""

import os
import tempfile
import zipfile
from pathlib import Path
from xml.sax.saxutils import quoteattr

from controller.model import STATE_NAMES
from cosim.export.controller_fmu import (
    COMMAND_NAMES,
    MODEL_IDENTIFIER,
    export_controller,
)
from cosim.export.data import ExportError
from cosim.scenario import Scenario

# ------------------------------------------------------------------ the closed loop as SSP 1.0

def _ssd(scenario: Scenario, plant_md, ctrl_md, plant_src: str, ctrl_src: str) -> str:
    """SystemStructure.ssd: the plant's 12 states feed the controller, its 4 commands the plant."""
    def connectors(md, names_kinds):
        out = []
        for name, kind in names_kinds:
            out.append(f'          <ssd:Connector name="{name}" kind="{kind}"><ssc:Real/></ssd:Connector>')
        return "\n".join(out)

    plant_c = [(n, "output") for n in STATE_NAMES] + [(n, "input") for n in COMMAND_NAMES]
    ctrl_c = [(n, "input") for n in STATE_NAMES] + [(n, "output") for n in COMMAND_NAMES]
    conns = [("plant", n, "controller", n) for n in STATE_NAMES] + \
            [("controller", n, "plant", n) for n in COMMAND_NAMES]
    # the scenario's plant parameters, and the initial states that differ from the FMU's start
    # values (some engines, libcosim among them, do not set outputs from a parameter set)
    start = {v.name: float(v.start) for v in plant_md.modelVariables if v.start is not None and v.type == "Real"}
    values = dict(scenario.plant)
    values.update({k: float(x) for k, x in zip(STATE_NAMES, scenario.initial_state) if start.get(k) != float(x)})
    params = "\n".join(f'                <ssv:Parameter name="{k}"><ssv:Real value="{float(v)!r}"/></ssv:Parameter>'
                       for k, v in values.items())
    bindings = "" if not values else f"""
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
    lines = "\n".join(f'      <ssd:Connection startElement="{a}" startConnector="{b}" endElement="{c}" '
                      f'endConnector="{d}"/>' for a, b, c, d in conns)
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<ssd:SystemStructureDescription version="1.0" name={quoteattr(scenario.name)}
  xmlns:ssd="http://ssp-standard.org/SSP1/SystemStructureDescription"
  xmlns:ssc="http://ssp-standard.org/SSP1/SystemStructureCommon"
  xmlns:ssv="http://ssp-standard.org/SSP1/SystemStructureParameterValues"
  generationTool="quadmpc export-system">
  <ssd:System name="closed_loop" description={quoteattr(f"quadrotor plant and parametrized MPC of scenario {scenario.name}, coupled every tau_s = {scenario.tau_s} s")}>
    <ssd:Elements>
      <ssd:Component name="plant" type="application/x-fmu-sharedlibrary" source="{plant_src}">
        <ssd:Connectors>
{connectors(plant_md, plant_c)}
        </ssd:Connectors>{bindings}
      </ssd:Component>
      <ssd:Component name="controller" type="application/x-fmu-sharedlibrary" source="{ctrl_src}">
        <ssd:Connectors>
{connectors(ctrl_md, ctrl_c)}
        </ssd:Connectors>
      </ssd:Component>
    </ssd:Elements>
    <ssd:Connections>
{lines}
    </ssd:Connections>
  </ssd:System>
  <ssd:DefaultExperiment startTime="0" stopTime="{scenario.duration!r}"/>
</ssd:SystemStructureDescription>
"""


def export_system(scenario: Scenario, plant_fmu: str | os.PathLike, output: str | os.PathLike,
                  kind: str = "parametrized") -> Path:
    """`quadmpc export-system`: plant FMU + controller FMU as an SSP 1.0 archive with
    SystemStructure.ssd. The controller follows the scenario's references (embedded at tau_s) and
    plans from the state predicted one sample ahead, since an engine stepping both FMUs in parallel
    (Jacobi, as libcosim) applies each command one sample after it was computed."""
    from fmpy import read_model_description

    if scenario.disturbances:
        raise ExportError("scenario [disturbance] entries cannot be exported: the system has no source for "
                          "the plant's disturbance inputs")
    output = Path(output)
    with tempfile.TemporaryDirectory() as tmp:
        ctrl = export_controller(scenario, kind, plant_fmu, Path(tmp) / f"{MODEL_IDENTIFIER}.fmu",
                                 use_reference_table=True, predict_one_sample=True)
        ssd = _ssd(scenario, read_model_description(str(plant_fmu)), read_model_description(str(ctrl)),
                   "resources/Quadrotor.fmu", f"resources/{MODEL_IDENTIFIER}.fmu")
        output.parent.mkdir(parents=True, exist_ok=True)
        partial = output.with_name(output.name + ".part")
        with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr("SystemStructure.ssd", ssd)
            z.write(plant_fmu, "resources/Quadrotor.fmu")
            z.write(ctrl, f"resources/{MODEL_IDENTIFIER}.fmu")
        partial.replace(output)
    return output

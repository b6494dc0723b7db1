"""Any plant FMU that offers model exchange with directional derivatives, as the continuous
model x_dot = f(x, u) and its exact Jacobians df/dx, df/du: the controller asks the FMU itself
instead of knowing its equations. FMI 2.0 and 3.0, loaded with fmpy (the controller reads an
FMU; it never runs a co-simulation)."""

from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
from collections.abc import Mapping, Sequence

import numpy as np


@contextlib.contextmanager
def kept_cwd():
    """Restore the working directory around fmpy's library loading: fmpy changes into the FMU's
    binaries folder to load it and, when the load fails, stays there (a folder removed next)."""
    try:
        cwd = os.getcwd()
    except OSError:  # already in a removed folder: nothing to keep
        cwd = None
    try:
        yield
    finally:
        if cwd is not None:
            os.chdir(cwd)  # unconditionally: the folder fmpy left may itself be gone (getcwd would raise)


def _provides_directional_derivatives(path: str, fmi_version: int, me) -> bool:
    """The ModelExchange flag (fmpy reads it for FMI 2.0 only; FMI 3.0 spells it in the plural)."""
    if fmi_version == 2:
        return bool(me.providesDirectionalDerivative)
    import xml.etree.ElementTree as ET
    import zipfile

    with zipfile.ZipFile(path) as z:
        root = ET.fromstring(z.read("modelDescription.xml"))
    el = root.find("ModelExchange")
    return el is not None and el.get("providesDirectionalDerivatives") in ("true", "1")


class FMUModelError(ValueError):
    """The FMU cannot serve as a model: no model exchange, no directional derivatives, or a call failed."""


class FMUModel:
    """f(x, u) and (df/dx, df/du) of an FMU's model exchange at any (x, u).

    States are the FMU's continuous states in its ModelStructure order; inputs are `inputs`
    (default: every Real input of the FMU, in value-reference order)."""

    def __init__(
        self,
        path: str | os.PathLike,
        parameters: Mapping[str, float] | None = None,
        inputs: Sequence[str] | None = None,
    ):
        from fmpy import extract, read_model_description

        self.path = str(path)
        md = read_model_description(self.path)
        self.fmi_version = int(md.fmiVersion.split(".")[0])
        me = md.modelExchange
        if me is None or not _provides_directional_derivatives(self.path, self.fmi_version, me):
            raise FMUModelError(f"{self.path}: the FMU must offer model exchange with directional derivatives")
        self.md = md
        by_name = {v.name: v for v in md.modelVariables}
        self.derivative_vrs = [d.variable.valueReference for d in md.derivatives]
        self.state_names = tuple(d.variable.derivative.name for d in md.derivatives)
        self.state_vrs = [by_name[n].valueReference for n in self.state_names]
        if inputs is None:
            inputs = [v.name for v in md.modelVariables if v.causality == "input"]
        unknown = [n for n in inputs if n not in by_name or by_name[n].causality != "input"]
        if unknown:
            raise FMUModelError(f"{self.path}: {unknown[0]!r} is not an input of the FMU")
        self.input_names = tuple(inputs)
        self.input_vrs = [by_name[n].valueReference for n in inputs]
        self.parameters = dict(parameters or {})
        self._dir = extract(self.path)
        try:
            with kept_cwd():
                self._open(md, by_name)
        except Exception:
            shutil.rmtree(self._dir, ignore_errors=True)
            raise

    def _open(self, md, by_name) -> None:
        ident = md.modelExchange.modelIdentifier
        if self.fmi_version == 2:
            from fmpy.fmi2 import FMU2Model

            self._fmu = FMU2Model(guid=md.guid, unzipDirectory=self._dir, modelIdentifier=ident, instanceName="model")
            self._fmu.instantiate()
            self._fmu.setupExperiment(startTime=0.0)
            self._set = self._fmu.setReal
        else:
            from fmpy.fmi3 import FMU3Model

            self._fmu = FMU3Model(guid=md.guid, unzipDirectory=self._dir, modelIdentifier=ident, instanceName="model")
            self._fmu.instantiate()
            self._set = self._fmu.setFloat64
        if self.parameters:
            missing = [k for k in self.parameters if k not in by_name]
            if missing:
                raise FMUModelError(f"{self.path}: the FMU has no parameter {missing[0]!r}")
            self._set(
                [by_name[k].valueReference for k in self.parameters], [float(v) for v in self.parameters.values()]
            )
        if self.fmi_version == 2:
            self._fmu.enterInitializationMode()
            self._fmu.exitInitializationMode()
            self._fmu.newDiscreteStates()
        else:
            self._fmu.enterInitializationMode(startTime=0.0)
            self._fmu.exitInitializationMode()
            self._fmu.updateDiscreteStates()
        self._fmu.enterContinuousTimeMode()
        self.nx, self.nu = len(self.state_vrs), len(self.input_vrs)
        self._x = (ctypes.c_double * self.nx)()
        self._dx = (ctypes.c_double * self.nx)()

    def _at(self, x: np.ndarray, u: np.ndarray) -> None:
        x, u = np.asarray(x, float), np.asarray(u, float)
        if x.shape != (self.nx,) or u.shape != (self.nu,):
            raise ValueError(f"x must have {self.nx} entries and u {self.nu}, got {x.shape} and {u.shape}")
        self._x[:] = x.tolist()
        self._fmu.setContinuousStates(self._x, self.nx)
        self._set(self.input_vrs, u.tolist())

    def derivatives(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """f(x, u) from the FMU."""
        self._at(x, u)
        if self.fmi_version == 2:
            self._fmu.getDerivatives(self._dx, self.nx)
        else:
            self._fmu.getContinuousStateDerivatives(self._dx, self.nx)
        return np.array(self._dx[:])

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(df/dx, df/du) at (x, u): one directional derivative per state and input (exact in the FMU)."""
        self._at(x, u)
        knowns = self.state_vrs + self.input_vrs
        J = np.empty((self.nx, len(knowns)))
        for j, k in enumerate(knowns):
            J[:, j] = self._fmu.getDirectionalDerivative(self.derivative_vrs, [k], [1.0])
        return J[:, : self.nx], J[:, self.nx :]

    def close(self) -> None:
        if getattr(self, "_fmu", None) is not None:
            try:
                self._fmu.terminate()
            finally:
                self._fmu.freeInstance()
                self._fmu = None
                shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> FMUModel:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

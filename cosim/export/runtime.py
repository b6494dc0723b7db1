"""The controller FMU behind the MPC's step interface, so that MasterAlgorithm runs
plant FMU <-> controller FMU unchanged: each step sets the 12 states and the reference, lets the
FMU take one sample (doStep over tau_s) and reads the four commands it holds over that step."""
from __future__ import annotations

import ctypes
import dataclasses
import os
import shutil
import time
from pathlib import Path
from typing import Callable

import numpy as np

from controller.model import STATE_NAMES
from controller.mpc import MPC, SolveInfo
from cosim.export.controller_fmu import COMMAND_NAMES, REFERENCE_NAMES
from cosim.scenario import Scenario

STATUS = {0: "not solved", 1: "optimal", -1: "infeasible", -4: "iteration_limit", -7: "not finite"}


class ControllerFMUError(RuntimeError):
    """An FMI call on the controller FMU returned an error status (its log says why)."""


class ControllerFMU:
    """Drives an exported controller FMU like `MPC`: `step(xi, y_ref)`, `last`, `reset()`.

    `mpc` is the Python MPC the FMU was exported from: it supplies the settings the master
    records (config, limits, horizon); the commands come from the FMU alone."""

    def __init__(self, path: str | os.PathLike, mpc: MPC, tau_s: float, instance_name: str = "controller"):
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import (
            FMU2Slave,
            calloc,
            fmi2CallbackAllocateMemoryTYPE,
            fmi2CallbackFreeMemoryTYPE,
            fmi2CallbackFunctions,
            fmi2CallbackLoggerTYPE,
            free,
        )

        self.path = Path(path)
        try:
            self.md = read_model_description(str(self.path))
        except Exception as exc:
            raise ControllerFMUError(f"{self.path}: not a readable FMU ({exc})") from None
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        missing = [n for n in (*STATE_NAMES, *REFERENCE_NAMES, *COMMAND_NAMES, "status", "iterations", "slack",
                               "tau_s", "angle_limit_deg") if n not in self.vr]
        if missing or self.md.coSimulation is None:
            raise ControllerFMUError(f"{self.path} is not a controller FMU exported by quadmpc "
                                     f"(no variable {missing[0] if missing else 'for co-simulation'})")
        start = {v.name: v.start for v in self.md.modelVariables}
        if abs(float(start["tau_s"]) - tau_s) > 1e-12 * tau_s:
            raise ControllerFMUError(f"{self.path} samples at tau_s = {start['tau_s']} s, the scenario at {tau_s} s")
        self.config = dataclasses.replace(mpc.config, solver="fmu (ctrl_src dual active set)")
        self.N, self.m, self.n = mpc.N, mpc.m, len(STATE_NAMES)   # it takes the 12 measured states
        self.delta_min, self.delta_max, self.u_min, self.u_max = mpc.delta_min, mpc.delta_max, mpc.u_min, mpc.u_max
        self.n_variables = mpc.n_variables
        self.tau_s = tau_s
        self.log: list[tuple[int, str]] = []
        self._dir = extract(str(self.path))
        self._slave = FMU2Slave(guid=self.md.guid, unzipDirectory=self._dir,
                                modelIdentifier=self.md.coSimulation.modelIdentifier, instanceName=instance_name)
        self._closed = False

        def logger(env, instance, status, category, message):
            self.log.append((int(status), (message or b"").decode(errors="replace")))

        self._callbacks = fmi2CallbackFunctions()
        self._callbacks.logger = fmi2CallbackLoggerTYPE(logger)
        self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        try:
            self._slave.instantiate(callbacks=self._callbacks)
        except Exception as exc:
            self._slave.freeLibrary()
            shutil.rmtree(self._dir, ignore_errors=True)
            self._closed = True
            raise ControllerFMUError(f"cannot instantiate {self.path}: {exc}") from None
        dll, self._c = self._slave.dll, self._slave.component
        vrp, dp, ip = ctypes.POINTER(ctypes.c_uint), ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int)
        self._set = dll["fmi2SetReal"]
        self._get = dll["fmi2GetReal"]
        self._geti = dll["fmi2GetInteger"]
        self._do = dll["fmi2DoStep"]
        self._set.argtypes = self._get.argtypes = [ctypes.c_void_p, vrp, ctypes.c_size_t, dp]
        self._geti.argtypes = [ctypes.c_void_p, vrp, ctypes.c_size_t, ip]
        self._do.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int]
        for f in (self._set, self._get, self._geti, self._do):
            f.restype = ctypes.c_int
        ins = [*STATE_NAMES, *REFERENCE_NAMES]
        outs = [*COMMAND_NAMES, "slack"]
        self._vr_in = (ctypes.c_uint * len(ins))(*[self.vr[n] for n in ins])
        self._vr_out = (ctypes.c_uint * len(outs))(*[self.vr[n] for n in outs])
        self._vr_int = (ctypes.c_uint * 2)(self.vr["status"], self.vr["iterations"])
        self._in, self._out = np.zeros(len(ins)), np.zeros(len(outs))
        self._int = (ctypes.c_int * 2)()
        self._in_p, self._out_p = self._in.ctypes.data_as(dp), self._out.ctypes.data_as(dp)
        self._n_in, self._n_out = len(ins), len(outs)
        self._n_x = len(STATE_NAMES)
        self.last = SolveInfo()
        self._initialise()

    def _check(self, status: int, call: str) -> None:
        if status > 1:
            errs = [m for s, m in self.log if s >= 3]
            raise ControllerFMUError(f"{call} returned status {status}: {errs[-1] if errs else 'no message logged'}")

    def _initialise(self) -> None:
        s = self._slave
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        s.exitInitializationMode()
        self.time, self._stepped = 0.0, False
        self._k = 0

    def set_angle_limit(self, deg: float) -> None:
        """The one parameter that changes without re-export (it scales the angle rows' bounds)."""
        vr = (ctypes.c_uint * 1)(self.vr["angle_limit_deg"])
        self._check(self._set(self._c, vr, 1, (ctypes.c_double * 1)(deg)), "fmi2SetReal(angle_limit_deg)")

    def reset(self) -> None:
        """Back to hover, cold solver: fmi2Reset and a new initialisation."""
        if self._stepped:
            self._slave.reset()
            self._initialise()

    @property
    def previous_command(self) -> np.ndarray:
        return self._out[:self.m].copy()

    def step(self, xi, y_ref, u_prev=None) -> np.ndarray:
        """One controller sample: state xi (12,), reference y_ref (4,); returns u(k) [rad/s]."""
        if u_prev is not None:
            raise ValueError("the controller FMU keeps u(k-1) itself (its last output): u_prev cannot be given")
        t0 = time.perf_counter()
        self._in[:self._n_x] = xi
        self._in[self._n_x:] = y_ref
        self._check(self._set(self._c, self._vr_in, self._n_in, self._in_p), "fmi2SetReal")
        t_next = (self._k + 1) * self.tau_s
        self._check(self._do(self._c, self.time, t_next - self.time, 1), "fmi2DoStep")
        self._check(self._get(self._c, self._vr_out, self._n_out, self._out_p), "fmi2GetReal")
        self._check(self._geti(self._c, self._vr_int, 2, self._int), "fmi2GetInteger")
        self.time, self._k, self._stepped = t_next, self._k + 1, True
        st = int(self._int[0])
        self.last = SolveInfo(status=STATUS.get(st, f"status {st}"), ok=st == 1, iterations=int(self._int[1]),
                              step_time=time.perf_counter() - t0, slack=float(self._out[self.m]),
                              fallback=st != 1)
        self.last.solve_time = self.last.step_time
        return self._out[:self.m].copy()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._slave.freeInstance()
        finally:
            self._slave.freeLibrary()
            shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> "ControllerFMU":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class JacobiCoupling:
    """The controller as an engine that steps plant and controller in parallel sees it (libcosim's
    fixed-step algorithm): the command computed at sample k is applied over sample k+1, and over
    the first sample the controller's initial output u_eq. Lets MasterAlgorithm run the exported
    SSP system the way such an engine does."""

    def __init__(self, controller: ControllerFMU, u_initial):
        self.c = controller
        self.config, self.N, self.m, self.n = controller.config, controller.N, controller.m, controller.n
        self.n_variables = controller.n_variables
        self.delta_min, self.delta_max, self.u_max = controller.delta_min, controller.delta_max, controller.u_max
        self.u0 = np.asarray(u_initial, dtype=float).copy()
        self.reset()

    def reset(self) -> None:
        self.c.reset()
        self._next = self.u0.copy()

    def step(self, xi, y_ref, u_prev=None) -> np.ndarray:
        u, self._next = self._next, self.c.step(xi, y_ref, u_prev)
        self.last = self.c.last
        return u


# ---------------------------------------------------------------- the two-FMU loop

def run_scenario_fmu(fmu_path: str | Path, scenario: Scenario, controller_fmu: str | Path | None = None,
                     kind: str = "parametrized", progress: Callable[[int, int], None] | None = None):
    """Fly `scenario` with the controller FMU in the loop (plant FMU <-> controller FMU): the
    given FMU, or the `kind` MPC of the scenario exported into the cache on first use."""
    from cosim.build import build_controller
    from cosim.export.controller_fmu import cached_controller_fmu
    from cosim.fmu import Plant
    from cosim.master import MasterAlgorithm

    setup = build_controller(scenario, kind, fmu_path)
    path = Path(controller_fmu) if controller_fmu else cached_controller_fmu(scenario, kind, fmu_path, setup)
    with ControllerFMU(path, setup.mpc, scenario.tau_s) as ctrl, \
            Plant(fmu_path, parameters=scenario.plant, initial_state=scenario.initial_state) as plant:
        return MasterAlgorithm(plant, ctrl, scenario, name="fmu", progress=progress).run()


def run_system(fmu_path: str | Path, controller_fmu: str | Path, scenario: Scenario, kind: str = "parametrized"):
    """Our master on the exported SSP system's coupling (both FMUs stepped in parallel, each
    command applied from the next sample on): the run libcosim's must reproduce."""
    from cosim.build import build_controller
    from cosim.fmu import Plant
    from cosim.master import MasterAlgorithm

    setup = build_controller(scenario, kind, fmu_path)
    with ControllerFMU(controller_fmu, setup.mpc, scenario.tau_s) as ctrl, \
            Plant(fmu_path, parameters=scenario.plant, initial_state=scenario.initial_state) as plant:
        return MasterAlgorithm(plant, JacobiCoupling(ctrl, setup.lin.u_eq), scenario, name="system",
                               progress=None).run()

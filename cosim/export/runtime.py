"""The controller FMU behind the MPC's step interface, so that MasterAlgorithm runs
plant FMU <-> controller FMU unchanged: each step sets the 12 states and the reference, lets the
FMU take one sample (doStep over tau_s) and reads the four commands it holds over that step."""

from __future__ import annotations

import ctypes
import dataclasses
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controller.fmu_model import kept_cwd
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

        self.path = Path(path)
        try:
            self.md = read_model_description(str(self.path))
        except Exception as exc:
            raise ControllerFMUError(f"{self.path}: not a readable FMU ({exc})") from None
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        missing = [
            n
            for n in (
                *STATE_NAMES,
                *REFERENCE_NAMES,
                *COMMAND_NAMES,
                "status",
                "iterations",
                "slack",
                "tau_s",
                "angle_limit_deg",
            )
            if n not in self.vr
        ]
        if missing or self.md.coSimulation is None:
            raise ControllerFMUError(
                f"{self.path} is not a controller FMU exported by quadmpc "
                f"(no variable {missing[0] if missing else 'for co-simulation'})"
            )
        self.fmi_version = int(self.md.fmiVersion.split(".")[0])
        start = {v.name: v.start for v in self.md.modelVariables}
        if abs(float(start["tau_s"]) - tau_s) > 1e-12 * tau_s:
            raise ControllerFMUError(f"{self.path} samples at tau_s = {start['tau_s']} s, the scenario at {tau_s} s")
        self.config = dataclasses.replace(mpc.config, solver="fmu (ctrl_src dual active set)")
        self.N, self.m, self.n = mpc.N, mpc.m, len(STATE_NAMES)  # it takes the 12 measured states
        self.delta_min, self.delta_max, self.u_min, self.u_max = mpc.delta_min, mpc.delta_max, mpc.u_min, mpc.u_max
        self.n_variables = mpc.n_variables
        self.tau_s = tau_s
        self.log: list[tuple[int, str]] = []
        self._dir = extract(str(self.path))
        self._closed = False
        try:
            with kept_cwd():  # fmpy changes into the binaries folder and stays there if loading fails
                self._instantiate(instance_name)
        except Exception as exc:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._closed = True
            raise ControllerFMUError(f"cannot instantiate {self.path}: {exc}") from None
        ins = [*STATE_NAMES, *REFERENCE_NAMES]
        outs = [*COMMAND_NAMES, "slack"]
        self._vr_in = (ctypes.c_uint * len(ins))(*[self.vr[n] for n in ins])
        self._vr_out = (ctypes.c_uint * len(outs))(*[self.vr[n] for n in outs])
        self._vr_int = (ctypes.c_uint * 2)(self.vr["status"], self.vr["iterations"])
        dp = ctypes.POINTER(ctypes.c_double)
        self._in, self._out = np.zeros(len(ins)), np.zeros(len(outs))
        self._int = (ctypes.c_int * 2)()
        self._in_p, self._out_p = self._in.ctypes.data_as(dp), self._out.ctypes.data_as(dp)
        self._n_in, self._n_out = len(ins), len(outs)
        self._n_x = len(STATE_NAMES)
        self.last = SolveInfo()
        self._initialise()

    @staticmethod
    def check_readable(path: Path) -> None:
        """Raise ControllerFMUError unless `path` is a controller FMU exported by quadmpc."""
        from fmpy import read_model_description

        try:
            md = read_model_description(str(path))
        except Exception as exc:
            raise ControllerFMUError(f"{path}: not a readable FMU ({exc})") from None
        names = {v.name for v in md.modelVariables}
        missing = [n for n in (*STATE_NAMES, *REFERENCE_NAMES, *COMMAND_NAMES, "status", "tau_s") if n not in names]
        if missing or md.coSimulation is None:
            raise ControllerFMUError(
                f"{path} is not a controller FMU exported by quadmpc "
                f"(no variable {missing[0] if missing else 'for co-simulation'})"
            )

    def _instantiate(self, instance_name: str) -> None:
        """Load and instantiate (FMI 2.0 or 3.0), and bind the per-sample calls with ctypes."""
        vrp, dp, ip = ctypes.POINTER(ctypes.c_uint), ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int)
        ident = self.md.coSimulation.modelIdentifier

        def record(status, message):
            self.log.append((int(status), (message or b"").decode(errors="replace")))

        if self.fmi_version == 2:
            from fmpy.fmi2 import (
                FMU2Slave,
                calloc,
                fmi2CallbackAllocateMemoryTYPE,
                fmi2CallbackFreeMemoryTYPE,
                fmi2CallbackFunctions,
                fmi2CallbackLoggerTYPE,
                free,
            )

            self._slave = FMU2Slave(
                guid=self.md.guid, unzipDirectory=self._dir, modelIdentifier=ident, instanceName=instance_name
            )
            self._callbacks = fmi2CallbackFunctions()
            self._callbacks.logger = fmi2CallbackLoggerTYPE(lambda env, inst, st, cat, msg: record(st, msg))
            self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
            self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
            try:
                self._slave.instantiate(callbacks=self._callbacks)
            except Exception:
                self._slave.freeLibrary()
                raise
            dll = self._slave.dll
            set_, get, geti, do = dll["fmi2SetReal"], dll["fmi2GetReal"], dll["fmi2GetInteger"], dll["fmi2DoStep"]
            set_.argtypes = get.argtypes = [ctypes.c_void_p, vrp, ctypes.c_size_t, dp]
            geti.argtypes = [ctypes.c_void_p, vrp, ctypes.c_size_t, ip]
            do.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int]
            self._set = lambda c, vr, n, v: set_(c, vr, n, v)
            self._get = lambda c, vr, n, v: get(c, vr, n, v)
            self._geti = lambda c, vr, n, v: geti(c, vr, n, v)
            self._do = lambda c, t, h: do(c, t, h, 1)
        else:
            from fmpy.fmi3 import FMU3Slave

            self._slave = FMU3Slave(
                guid=self.md.guid, unzipDirectory=self._dir, modelIdentifier=ident, instanceName=instance_name
            )
            try:
                self._slave.instantiate(logMessage=lambda env, st, cat, msg: record(st, msg))
            except Exception:
                self._slave.freeLibrary()
                raise
            dll = self._slave.dll
            set_, get, geti, do = dll["fmi3SetFloat64"], dll["fmi3GetFloat64"], dll["fmi3GetInt32"], dll["fmi3DoStep"]
            set_.argtypes = get.argtypes = [ctypes.c_void_p, vrp, ctypes.c_size_t, dp, ctypes.c_size_t]
            geti.argtypes = [ctypes.c_void_p, vrp, ctypes.c_size_t, ip, ctypes.c_size_t]
            bp = ctypes.POINTER(ctypes.c_bool)
            do.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_bool, bp, bp, bp, dp]
            flags, last = (ctypes.c_bool(), ctypes.c_bool(), ctypes.c_bool()), ctypes.c_double()
            refs = [ctypes.byref(f) for f in flags] + [ctypes.byref(last)]
            self._set = lambda c, vr, n, v: set_(c, vr, n, v, n)
            self._get = lambda c, vr, n, v: get(c, vr, n, v, n)
            self._geti = lambda c, vr, n, v: geti(c, vr, n, v, n)
            self._do = lambda c, t, h: do(c, t, h, True, *refs)
        for f in (set_, get, geti, do):
            f.restype = ctypes.c_int
        self._c = self._slave.component

    def _check(self, status: int, call: str) -> None:
        if status > 1:
            errs = [m for s, m in self.log if s >= 3]
            raise ControllerFMUError(f"{call} returned status {status}: {errs[-1] if errs else 'no message logged'}")

    def _initialise(self) -> None:
        s = self._slave
        if self.fmi_version == 2:
            s.setupExperiment(startTime=0.0)
            s.enterInitializationMode()
        else:
            s.enterInitializationMode(startTime=0.0)
        s.exitInitializationMode()
        self.time, self._stepped = 0.0, False
        self._k = 0

    def set_angle_limit(self, deg: float) -> None:
        """The one parameter that changes without re-export (it scales the angle rows' bounds)."""
        vr = (ctypes.c_uint * 1)(self.vr["angle_limit_deg"])
        self._check(
            self._set(self._c, vr, 1, (ctypes.c_double * 1)(deg)), f"fmi{self.fmi_version}SetReal(angle_limit_deg)"
        )

    def reset(self) -> None:
        """Back to hover, cold solver: fmi2Reset and a new initialisation."""
        if self._stepped:
            self._slave.reset()
            self._initialise()

    @property
    def previous_command(self) -> np.ndarray:
        return self._out[: self.m].copy()

    def step(self, xi, y_ref, u_prev=None) -> np.ndarray:
        """One controller sample: state xi (12,), reference y_ref (4,); returns u(k) [rad/s]."""
        if u_prev is not None:
            raise ValueError("the controller FMU keeps u(k-1) itself (its last output): u_prev cannot be given")
        return self.advance(xi, y_ref, (self._k + 1) * self.tau_s)

    def advance(self, xi, y_ref, t_end: float) -> np.ndarray:
        """Set the inputs, doStep from the FMU's time to t_end (the samples in between taken at their
        own instants on these inputs) and return the command it then outputs [rad/s]."""
        t0 = time.perf_counter()
        self._in[: self._n_x] = xi
        r = np.asarray(y_ref, dtype=float)
        self._in[self._n_x :] = r[0] if r.ndim == 2 else r  # a preview: the FMU reads its embedded table
        v = self.fmi_version
        self._check(self._set(self._c, self._vr_in, self._n_in, self._in_p), f"fmi{v}SetReal")
        self._check(self._do(self._c, self.time, t_end - self.time), f"fmi{v}DoStep")
        self._check(self._get(self._c, self._vr_out, self._n_out, self._out_p), f"fmi{v}GetReal")
        self._check(self._geti(self._c, self._vr_int, 2, self._int), f"fmi{v}GetInteger")
        self.time, self._stepped = t_end, True
        self._k = int(round(t_end / self.tau_s))
        st = int(self._int[0])
        self.last = SolveInfo(
            status=STATUS.get(st, f"status {st}"),
            ok=st == 1,
            iterations=int(self._int[1]),
            step_time=time.perf_counter() - t0,
            slack=float(self._out[self.m]),
            fallback=st != 1,
        )
        self.last.solve_time = self.last.step_time
        return self._out[: self.m].copy()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._slave.freeInstance()
        finally:
            self._slave.freeLibrary()
            shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> ControllerFMU:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------- the two-FMU loop


def run_scenario_fmu(
    fmu_path: str | Path,
    scenario: Scenario,
    controller_fmu: str | Path | None = None,
    kind: str = "parametrized",
    progress: Callable[[int, int], None] | None = None,
    fmi_version: int | None = None,
):
    """Fly `scenario` with the controller FMU in the loop (plant FMU <-> controller FMU): the
    given FMU (checked to compute this scenario's control law), or the `kind` MPC of the scenario
    exported into the cache on first use (of the plant's FMI version unless fmi_version is given)."""
    from cosim.build import build_controller
    from cosim.export.controller_fmu import cached_controller_fmu, check_exported_for
    from cosim.fmu import Plant
    from cosim.master import MasterAlgorithm

    setup = build_controller(scenario, kind, fmu_path)
    if controller_fmu:
        path = Path(controller_fmu)
        ControllerFMU.check_readable(path)
        check_exported_for(path, scenario, kind, fmu_path, setup)
    else:
        if fmi_version is None:
            from fmpy import read_model_description

            fmi_version = int(read_model_description(str(fmu_path)).fmiVersion.split(".")[0])
        path = cached_controller_fmu(scenario, kind, fmu_path, setup, fmi_version=fmi_version)
    with (
        ControllerFMU(path, setup.mpc, scenario.tau_s) as ctrl,
        Plant(fmu_path, parameters=scenario.plant, initial_state=scenario.initial_state) as plant,
    ):
        return MasterAlgorithm(plant, ctrl, scenario, name="fmu", progress=progress).run()


@dataclass
class SystemRun:
    """The exported system's loop as a Jacobi engine runs it: the plant's state at each sample
    time t_k (n, 12) and the command the controller output after its sample k (n, 4)."""

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    completed: bool
    stop_reason: str = "completed"


def run_system(
    fmu_path: str | Path,
    controller_fmu: str | Path,
    scenario: Scenario,
    kind: str = "parametrized",
    steps_per_sample: int = 10,
) -> SystemRun:
    """The exported SSP system's coupling replayed by us (cosim.export.ssp): plant and controller
    stepped in parallel at tau_s / steps_per_sample and their values exchanged after each step,
    the scenario's signals held at each sample (the source FMU's table): the run libcosim's, ecos'
    and OMSimulator's must reproduce."""
    from cosim.build import build_controller
    from cosim.fmu import Plant

    setup = build_controller(scenario, kind, fmu_path)
    n, M, tau = scenario.n_steps, int(steps_per_sample), scenario.tau_s
    ref = scenario.reference_array(scenario.times())
    dist = scenario.disturbance_array(scenario.times())
    noise = scenario.measurement_noise(n)
    X, U = np.full((n, 12), np.nan), np.full((n, 4), np.nan)
    completed, reason = True, "completed"
    with (
        ControllerFMU(controller_fmu, setup.mpc, tau) as ctrl,
        Plant(fmu_path, parameters=scenario.plant, initial_state=scenario.initial_state) as plant,
    ):
        u_applied = _initial_command(ctrl)
        try:
            for j in range(n * M):
                k, first = divmod(j, M)[0], j % M == 0
                x = plant.state().copy()
                if first:
                    X[k] = x
                    plant.set_disturbance(dist[k])
                y = x + noise[k] if noise is not None else x
                u_next = ctrl.advance(y, ref[k], (j + 1) * tau / M)
                if first:
                    U[k] = u_next
                plant.step_to(u_applied, (j + 1) * tau / M)
                u_applied = u_next
        except Exception as exc:  # noqa: BLE001 - the run keeps what it has and says why it stopped
            completed, reason = False, f"{type(exc).__name__}: {exc}"
    m = int(np.count_nonzero(~np.isnan(U[:, 0])))
    return SystemRun(t=scenario.times()[:m], x=X[:m], u=U[:m], completed=completed, stop_reason=reason)


def _initial_command(ctrl: ControllerFMU) -> np.ndarray:
    """The controller FMU's outputs after initialisation (what an engine applies before its first sample)."""
    vr = (ctypes.c_uint * 4)(*[ctrl.vr[n] for n in COMMAND_NAMES])
    out = (ctypes.c_double * 4)()
    ctrl._check(ctrl._get(ctrl._c, vr, 4, out), "GetReal")
    return np.array(out[:])

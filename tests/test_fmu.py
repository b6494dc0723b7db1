"""The plant FMU: validation, physics, accuracy, FMI semantics, a C host, bad input."""

from __future__ import annotations

import ctypes
import math
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description, simulate_fmu
from fmpy.validation import validate_fmu
from scipy.integrate import solve_ivp

from cosim import fmu as fmu_mod
from cosim.fmu import Plant, PlantError

G = 9.81
OK, WARNING, DISCARD, ERROR = 0, 1, 2, 3


class RawFMU:
    """The FMI 2.0 C API through ctypes, returning raw status codes (for call-order tests)."""

    LOGGER = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_char_p)

    class Callbacks(ctypes.Structure):
        _fields_ = [
            ("logger", ctypes.c_void_p),
            ("allocateMemory", ctypes.c_void_p),
            ("freeMemory", ctypes.c_void_p),
            ("stepFinished", ctypes.c_void_p),
            ("componentEnvironment", ctypes.c_void_p),
        ]

    def __init__(self, path, kind=1):
        self.md = read_model_description(str(path))
        self.dir = extract(str(path))
        self.lib = ctypes.CDLL(str(Path(self.dir) / "binaries" / fmu_mod.platform_dir() / "Quadrotor.so"))
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.messages: list[tuple[int, str]] = []
        self._log = self.LOGGER(lambda env, name, status, cat, msg: self.messages.append((status, msg.decode())))
        libc = ctypes.CDLL(None)
        self.cb = self.Callbacks(
            ctypes.cast(self._log, ctypes.c_void_p).value,
            ctypes.cast(libc.calloc, ctypes.c_void_p).value,
            ctypes.cast(libc.free, ctypes.c_void_p).value,
            None,
            None,
        )
        f = self.lib.fmi2Instantiate
        f.restype = ctypes.c_void_p
        f.argtypes = [
            ctypes.c_char_p,
            ctypes.c_int,
            ctypes.c_char_p,
            ctypes.c_char_p,
            ctypes.c_void_p,
            ctypes.c_int,
            ctypes.c_int,
        ]
        self.c = f(b"raw", kind, self.md.guid.encode(), b"", ctypes.byref(self.cb), 0, 0)
        assert self.c

    def call(self, name, *args):
        f = getattr(self.lib, name)
        f.restype = ctypes.c_int
        return f(ctypes.c_void_p(self.c), *args)

    def set(self, name, value):
        vr = (ctypes.c_uint * 1)(self.vr[name] if isinstance(name, str) else name)
        return self.call("fmi2SetReal", vr, ctypes.c_size_t(1), (ctypes.c_double * 1)(value))

    def get(self, name):
        vr = (ctypes.c_uint * 1)(self.vr[name] if isinstance(name, str) else name)
        out = (ctypes.c_double * 1)()
        return self.call("fmi2GetReal", vr, ctypes.c_size_t(1), out), out[0]

    def init(self):
        assert self.call("fmi2SetupExperiment", 0, ctypes.c_double(0), ctypes.c_double(0), 0, ctypes.c_double(0)) == OK
        assert self.call("fmi2EnterInitializationMode") == OK
        return self.call("fmi2ExitInitializationMode")

    def do_step(self, t, h):
        return self.call("fmi2DoStep", ctypes.c_double(t), ctypes.c_double(h), 1)

    def last_error(self):
        errs = [m for s, m in self.messages if s >= ERROR]
        return errs[-1] if errs else ""

    def free(self):
        f = self.lib.fmi2FreeInstance
        f.restype = None
        f(ctypes.c_void_p(self.c))
        shutil.rmtree(self.dir, ignore_errors=True)


# ---------------------------------------------------------------- structure and validation


def test_fmpy_validation_finds_no_problem(fmu_path):
    assert validate_fmu(str(fmu_path)) == []
    fmpy_cli = Path(sys.executable).with_name("fmpy")
    assert subprocess.run([str(fmpy_cli), "validate", str(fmu_path)], capture_output=True).returncode == 0


def test_fmu_carries_its_sources_and_rebuilds_with_fmpy_compile(fmu_path, tmp_path):
    names = zipfile.ZipFile(fmu_path).namelist()
    for f in (
        "sources/model.c",
        "sources/instance.c",
        "sources/model.h",
        "sources/fmi2Functions.c",
        "sources/variables.h",
        "sources/variables.c",
        "modelDescription.xml",
        f"binaries/{fmu_mod.platform_dir()}/Quadrotor.so",
    ):
        assert f in names
    md = read_model_description(str(fmu_path))
    assert md.coSimulation.canGetAndSetFMUstate and md.coSimulation.canSerializeFMUstate
    assert md.buildConfigurations[0].sourceFileSets[0].sourceFiles == [
        "model.c",
        "instance.c",
        "variables.c",
        "fmi2Functions.c",
    ]
    # strip the binary, rebuild from sources with fmpy's CMake project, and fly it
    src_only = tmp_path / "src_only.fmu"
    with zipfile.ZipFile(fmu_path) as zin, zipfile.ZipFile(src_only, "w") as zout:
        for n in names:
            if not n.startswith("binaries/"):
                zout.writestr(n, zin.read(n))
    from fmpy.build import build_platform_binary

    unz = tmp_path / "unz"
    with zipfile.ZipFile(src_only) as z:
        z.extractall(unz)
    (tmp_path / "cmake").mkdir()
    build_platform_binary(unz, build_dir=tmp_path / "cmake")
    assert (unz / "binaries" / fmu_mod.platform_dir() / "Quadrotor.so").is_file()
    res = simulate_fmu(str(unz), stop_time=1.0, output_interval=0.5)
    assert abs(res["z"][-1] - 10.0) < 1e-9


def test_only_fmi2_symbols_are_exported(fmu_path, tmp_path):
    with zipfile.ZipFile(fmu_path) as z:
        z.extractall(tmp_path)
    so = tmp_path / "binaries" / fmu_mod.platform_dir() / "Quadrotor.so"
    out = subprocess.run(["nm", "-D", "--defined-only", str(so)], capture_output=True, text=True).stdout
    syms = [line.split()[-1] for line in out.splitlines() if line.strip()]
    assert syms and all(s.startswith("fmi2") for s in syms), syms
    assert "fmi2CancelStep" in syms and len(syms) == 44


def test_model_description_matches_c_sources(fmu_path):
    """Names, value references and start values of the XML are those the compiled C reports."""
    with zipfile.ZipFile(fmu_path) as z:
        table = re.search(
            r"variable_names\[N_VARIABLES\] = \{(.*?)\};", z.read("sources/variables.c").decode(), re.S
        ).group(1)
    c_names = re.findall(r'"(\w+)"', table)
    md = read_model_description(str(fmu_path))
    assert c_names[0] == "time"  # declared in FMI 3.0 only
    assert [(v.name, v.valueReference) for v in md.modelVariables] == [(n, i) for i, n in enumerate(c_names)][1:]
    raw = RawFMU(fmu_path)
    try:
        assert raw.init() == OK
        for v in md.modelVariables:
            status, value = raw.get(v.name)
            assert status == OK
            if v.start is not None:
                assert value == pytest.approx(float(v.start), rel=1e-15), v.name
        assert raw.get("omega_hover")[1] == pytest.approx(math.sqrt(0.486 * G / (4 * 2.9842e-5)), rel=1e-14)
    finally:
        raw.free()


# ---------------------------------------------------------------- physics


def test_hover_holds_equilibrium_for_10_s(fmu_path):
    with Plant(fmu_path) as p:
        x0 = p.state().copy()
        u = np.full(4, p.get_real(["omega_hover"])[0])
        worst = 0.0
        for _ in range(200):
            p.step(u, 0.05)
            worst = max(worst, float(np.max(np.abs(p.state() - x0))))
        assert worst < 1e-9


def test_free_fall(fmu_path):
    with Plant(fmu_path) as p:
        for k in range(1, 21):
            p.step(np.zeros(4), 0.05)
            t = 0.05 * k
            x = p.state()
            assert abs(x[4] - (10 - G * t * t / 2)) < 1e-9
            assert abs(x[5] + G * t) < 1e-9
            assert np.all(np.abs(np.delete(x, [4, 5])) < 1e-12)


def _torque_response(fmu_path, d2, Jr=0.0):
    """Fly 0.5 s with squared rotor speeds hover^2 + d2 (a pure torque when d2 sums to 0).

    Jr = 0 removes the rotor gyroscopic coupling, which is physical but not 'pure'."""
    with Plant(fmu_path, parameters={"Jr": Jr}) as p:
        h2 = p.get_real(["omega_hover"])[0] ** 2
        u = np.sqrt(h2 + np.asarray(d2, float))
        for _ in range(10):
            p.step(u, 0.05)
        return p.state().copy()


def test_pure_roll_pitch_yaw_torques_excite_their_own_axes(fmu_path):
    k = 400.0  # rad^2/s^2
    roll = _torque_response(fmu_path, [0, -k, 0, k])  # tau_phi = 2 l b k > 0
    assert roll[6] > 0 and roll[7] > 0
    assert np.all(np.abs(roll[[8, 9, 10, 11]]) < 1e-12)
    assert roll[2] < 0 and abs(roll[0]) < 1e-12  # y <- -phi
    pitch = _torque_response(fmu_path, [-k, 0, k, 0])  # tau_theta = 2 l b k > 0
    assert pitch[8] > 0 and pitch[9] > 0
    assert np.all(np.abs(pitch[[6, 7, 10, 11]]) < 1e-12)
    assert pitch[0] > 0 and abs(pitch[2]) < 1e-12  # x <- theta
    yaw = _torque_response(fmu_path, [-k, k, -k, k])  # tau_psi = 4 d k > 0
    assert yaw[10] > 0 and yaw[11] > 0
    assert np.all(np.abs(yaw[[0, 2, 6, 7, 8, 9]]) < 1e-12)
    assert abs(yaw[4] - 10) < 1e-9  # thrust unchanged
    # gyroscopic term: rolling with Om = w1 - w2 + w3 - w4 > 0 gives tau_theta = +Jr Om p > 0
    gyro = _torque_response(fmu_path, [0, -k, 0, k], Jr=2.8385e-5)
    assert gyro[9] > 0 and abs(gyro[9]) < 1e-3 * abs(gyro[7])


def _aggressive_inputs(hover, n=100, seed=None):
    """Piecewise-constant commands every 50 ms: thrust, roll, pitch and yaw all moving at once,
    with roll and pitch swinging to about 28 deg (their torque has zero mean, so they stay bounded)."""
    t = (np.arange(n) + 0.5) * 0.05
    base = hover + 10 * np.sin(2 * np.pi * 0.4 * t)
    roll, pitch = 1.5 * np.cos(2 * np.pi * 0.5 * t), 1.5 * np.cos(2 * np.pi * 0.8 * t)
    yaw = 3 * np.cos(2 * np.pi * 0.3 * t)
    return np.stack([base - pitch - yaw, base - roll + yaw, base + pitch - yaw, base + roll + yaw], axis=1)


def test_rk4_matches_dop853_of_the_same_equations(fmu_path, model):
    """5 s of aggressive commands: the FMU's RK4 against solve_ivp of the CasADi model."""
    U = _aggressive_inputs(model.params.omega_hover)
    x = np.zeros(12)
    x[4] = 10.0
    worst, max_angle = 0.0, 0.0
    with Plant(fmu_path) as p:
        for u in U:
            sol = solve_ivp(
                lambda t, s, u=u: model.derivatives(s, u), (0, 0.05), x, method="DOP853", rtol=1e-11, atol=1e-12
            )
            x = sol.y[:, -1]
            p.step(u, 0.05)
            worst = max(worst, float(np.max(np.abs(p.state() - x))))
            max_angle = max(max_angle, float(np.max(np.abs(x[[6, 8]]))))
    print(f"RK4 vs DOP853 over 5 s (attitude up to {math.degrees(max_angle):.1f} deg): max state diff {worst:.2e}")
    assert max_angle > math.radians(25), "the input sequence must be aggressive"
    assert worst < 1e-6, worst


def test_co_simulation_and_model_exchange_agree(fmu_path):
    start = {"omega1": 199.0, "omega2": 199.6, "omega3": 200.9, "omega4": 200.3, "psi_dot": 0.2}
    me = simulate_fmu(
        str(fmu_path),
        fmi_type="ModelExchange",
        solver="CVode",
        stop_time=2.0,
        output_interval=0.05,
        relative_tolerance=1e-12,
        start_values=start,
        output=list(fmu_mod.STATE_NAMES),
    )
    with Plant(fmu_path, initial_state={"psi_dot": 0.2}) as p:
        u = np.array([start[f"omega{i}"] for i in range(1, 5)])
        cs = [p.state().copy()]
        for _ in range(40):
            p.step(u, 0.05)
            cs.append(p.state().copy())
    cs = np.array(cs)
    me_x = np.stack([me[n] for n in fmu_mod.STATE_NAMES], axis=1)
    assert me_x.shape == cs.shape
    assert np.max(np.abs(cs[:, 8])) > 0.05  # the vehicle really moved
    print(f"CS (RK4) vs ME + CVODE over 2 s: max state diff {np.max(np.abs(me_x - cs)):.2e}")
    assert np.max(np.abs(me_x - cs)) < 1e-6


def test_rotor_lag_and_saturation(fmu_path):
    with Plant(fmu_path, parameters={"tau_rotor": 0.05}) as p:
        p.step(np.full(4, 240.0), 0.05)
        w = p.get_real(["omega1_actual"])[0]
        hover = p.get_real(["omega_hover"])[0]
        assert w == pytest.approx(240 - (240 - hover) * math.exp(-1), abs=1e-6)  # first-order lag
    with Plant(fmu_path) as p:
        p.step(np.array([300.0, -5.0, 250.0, 200.0]), 0.05)
        np.testing.assert_array_equal(p.get_real([f"omega{i}_actual" for i in range(1, 5)]), [250, 0, 250, 200])
        warnings = [r for r in p.log if r.status == WARNING]
        assert len(warnings) == 2 and "omega1" in warnings[0].message and "omega2" in warnings[1].message
        assert all(r.category == "logStatusWarning" for r in warnings)


# ---------------------------------------------------------------- FMU state and instances


def test_get_set_and_serialized_state_roll_back_exactly(fmu_path):
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(fmu_path))
    d = extract(str(fmu_path))
    s = FMU2Slave(guid=md.guid, unzipDirectory=d, modelIdentifier="Quadrotor")
    vr = {v.name: v.valueReference for v in md.modelVariables}
    xs = [vr[n] for n in fmu_mod.STATE_NAMES]
    us = [vr[f"omega{i}"] for i in range(1, 5)]
    s.instantiate()
    s.setupExperiment(startTime=0)
    s.enterInitializationMode()
    s.exitInitializationMode()
    U = _aggressive_inputs(199.85, n=40)
    t = 0.0
    for u in U[:20]:
        s.setReal(us, list(u))
        s.doStep(t, 0.05)
        t += 0.05
    state = s.getFMUstate()
    blob = s.serializeFMUstate(state)

    def run(t):
        for u in U[20:]:
            s.setReal(us, list(u))
            s.doStep(t, 0.05)
            t += 0.05
        return np.array(s.getReal(xs))

    first = run(t)
    s.setFMUstate(state)
    second = run(t)
    s.setFMUstate(s.deSerializeFMUstate(blob))
    third = run(t)
    np.testing.assert_array_equal(first, second)
    np.testing.assert_array_equal(first, third)
    s.freeFMUstate(state)
    s.terminate()
    s.freeInstance()
    shutil.rmtree(d, ignore_errors=True)


def test_two_instances_are_independent(fmu_path):
    with Plant(fmu_path, instance_name="a") as a, Plant(fmu_path, instance_name="b", parameters={"m": 0.6}) as b:
        hover = a.get_real(["omega_hover"])[0]
        for _ in range(20):
            a.step(np.full(4, hover), 0.05)
            b.step(np.array([199.0, 200.0, 201.0, 200.0]), 0.05)
        assert np.max(np.abs(a.state() - np.r_[0, 0, 0, 0, 10, 0, 0, 0, 0, 0, 0, 0])) < 1e-9
        assert b.state()[8] > 0.1 and a.parameters()["m"] == 0.486 and b.parameters()["m"] == 0.6


# ---------------------------------------------------------------- outside Python


@pytest.fixture(scope="module")
def c_host(fmu_path, tmp_path_factory):
    return fmu_mod.build_c_host(fmu_path, tmp_path_factory.mktemp("host"))


def test_c_host_program_flies_the_fmu(c_host):
    exe, so, guid = c_host
    out = subprocess.run([str(exe), str(so), guid, "200", "--time"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "plant cost per 50 ms doStep" in out.stdout
    print(out.stdout)


@pytest.mark.skipif(shutil.which("valgrind") is None, reason="valgrind is not installed")
def test_c_host_200_runs_under_valgrind_no_leak_no_invalid_access(c_host):
    """200 instantiate/fly/free cycles, each with a refused call: one leaked byte per cycle
    would show as 200 lost (the misuse cases run under valgrind in test_fmu_hardening.py)."""
    exe, so, guid = c_host
    out = subprocess.run(
        [
            "valgrind",
            "--leak-check=full",
            "--errors-for-leak-kinds=definite,indirect,possible",
            "--error-exitcode=9",
            "-q",
            str(exe),
            str(so),
            guid,
            "200",
        ],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "ok: 200 repeats" in out.stdout


# ---------------------------------------------------------------- bad input: an error, never a crash


@pytest.fixture
def raw(fmu_path):
    r = RawFMU(fmu_path)
    yield r
    r.free()  # freeing after an error must be clean


@pytest.mark.parametrize("name", ["omega1", "omega4", "F_ext_x", "tau_ext_psi"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_input_is_refused(raw, name, value):
    assert raw.init() == OK
    assert raw.set(name, value) == ERROR
    assert name in raw.last_error() and "not finite" in raw.last_error()


@pytest.mark.parametrize(
    "name,value",
    [
        ("m", 0.0),
        ("m", -1.0),
        ("l", 0.0),
        ("b", -1e-5),
        ("Ixx", 0.0),
        ("Iyy", -1.0),
        ("Izz", 0.0),
        ("max_step", 0.0),
        ("omega_max", 0.0),
        ("Jr", -1.0),
        ("tau_rotor", -0.1),
    ],
)
def test_invalid_parameter_is_refused_at_exit_of_initialisation(raw, name, value):
    assert raw.set(name, value) == OK
    assert raw.init() == ERROR
    assert f"parameter {name} " in raw.last_error()


def test_nan_parameter_is_refused(raw):
    assert raw.set("m", math.nan) == ERROR and "m = nan" in raw.last_error()


@pytest.mark.parametrize("h", [0.0, -0.05, math.nan])
def test_do_step_with_non_positive_step_size(raw, h):
    assert raw.init() == OK
    assert raw.do_step(0.0, h) == ERROR
    assert "communicationStepSize" in raw.last_error()


def test_do_step_at_wrong_communication_point(raw):
    assert raw.init() == OK
    assert raw.do_step(0.0, 0.05) == OK
    assert raw.do_step(0.0, 0.05) == ERROR
    assert "currentCommunicationPoint" in raw.last_error()


def test_unknown_value_reference(raw):
    assert raw.init() == OK
    assert raw.get(9999)[0] == ERROR and "unknown value reference 9999" in raw.last_error()


def test_unknown_value_reference_on_set(raw):
    assert raw.set(4242, 1.0) == ERROR and "unknown value reference 4242" in raw.last_error()


def test_do_step_before_initialisation(raw):
    assert raw.do_step(0.0, 0.05) == ERROR
    assert "fmi2DoStep: not allowed in state Instantiated" in raw.last_error()


def test_fixed_parameter_after_initialisation(raw):
    assert raw.init() == OK
    assert raw.set("m", 0.5) == ERROR
    assert "m (vr 33) is a fixed parameter" in raw.last_error()


def test_calculated_variable_cannot_be_set(raw):
    assert raw.set("omega_hover", 200.0) == ERROR and "omega_hover" in raw.last_error()


def test_euler_singularity_is_an_error(raw):
    assert raw.set("theta", math.radians(80)) == OK
    assert raw.set("theta_dot", 1.0) == OK
    assert raw.init() == OK
    assert raw.do_step(0.0, 0.05) == OK  # 80 -> 82.9 deg; the next step crosses 85 deg
    assert raw.do_step(0.05, 0.05) == ERROR
    assert "singularity" in raw.last_error() and "theta" in raw.last_error()
    # after the error only get, reset and free are accepted
    assert raw.do_step(0.1, 0.05) == ERROR and "not allowed in state Error" in raw.last_error()
    assert raw.get("theta")[0] == OK


def test_singular_initial_state_is_refused(raw):
    assert raw.set("theta", math.radians(89.9)) == OK
    assert raw.init() == ERROR and "singularity" in raw.last_error()


def test_diverging_state_is_an_error(raw):
    assert raw.set("x", 9.999e5) == OK
    assert raw.set("x_dot", 1e3) == OK
    assert raw.init() == OK
    assert raw.do_step(0.0, 1.0) == ERROR
    assert "state x = " in raw.last_error() and "diverged" in raw.last_error()


def test_reset_after_error_gives_a_usable_instance(raw):
    assert raw.do_step(0.0, 0.05) == ERROR
    assert raw.call("fmi2Reset") == OK
    assert raw.init() == OK and raw.do_step(0.0, 0.05) == OK


def test_wrong_guid_is_refused(fmu_path):
    md = read_model_description(str(fmu_path))
    r = RawFMU(fmu_path)
    try:
        f = r.lib.fmi2Instantiate
        c = f(b"x", 1, b"{not-this-fmu}", b"", ctypes.byref(r.cb), 0, 0)
        assert c is None and "GUID" in r.messages[-1][1]
        assert md.guid in r.messages[-1][1]
    finally:
        r.free()


def test_model_exchange_refuses_rotor_lag(fmu_path):
    r = RawFMU(fmu_path, kind=0)
    try:
        assert r.set("tau_rotor", 0.05) == OK
        assert r.init() == ERROR and "co-simulation only" in r.last_error()
    finally:
        r.free()


def test_plant_wrapper_raises_with_the_fmu_message(fmu_path):
    with pytest.raises(PlantError, match="parameter m = -1 is invalid"):
        Plant(fmu_path, parameters={"m": -1.0})
    with Plant(fmu_path) as p:
        with pytest.raises(PlantError, match="omega3 = nan is not finite"):
            p.step(np.array([200, 200, np.nan, 200.0]), 0.05)

"""The FMU under a hostile or careless importer (issue 9, items 4-9): each case is refused
with fmi2Error and a message that names the cause, never a hang, a crash, a leak or a silent
wrong value. Cases that could hang run in a subprocess with a timeout."""

from __future__ import annotations

import json
import math
import shutil
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Model, FMU2Slave

from cosim import fmu as fmu_mod
from cosim.fmu import Plant, PlantError

OK, WARNING, ERROR = 0, 1, 3
TESTS = Path(__file__).parent


def run_isolated(code: str, fmu_path, timeout: float = 60.0) -> dict:
    """Run `code` (which has `raw` = RawFMU of the FMU and fills the dict `out`) in its own process."""
    script = (
        textwrap.dedent("""
        import json, sys
        sys.path.insert(0, {tests!r})
        from test_fmu import RawFMU
        raw = RawFMU({fmu!r})
        out = {{}}
    """).format(tests=str(TESTS), fmu=str(fmu_path))
        + textwrap.dedent(code)
        + "\nprint(json.dumps(out))\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------- 4. bounded sub-step count


def test_do_step_needing_too_many_sub_steps_is_refused_without_hanging(fmu_path):
    """max_step = 1e-12 (5e10 sub-steps), 1e-300 (the count overflows a long) and h = 1e6 s."""
    out = run_isolated(
        f"""
        raw.free()
        for max_step, h in ((1e-12, 0.05), (1e-300, 0.05), (1e-3, 1e6)):
            raw = RawFMU({str(fmu_path)!r})
            assert raw.set("max_step", max_step) == 0
            out[repr((max_step, h))] = (raw.init(), raw.do_step(0.0, h), raw.last_error())
            raw.free()
    """,
        fmu_path,
        timeout=30,
    )
    assert len(out) == 3
    for case, (init, step, msg) in out.items():
        assert init == OK and step == ERROR, case
        assert "sub-steps" in msg and "at most 1000000" in msg and "max_step" in msg, msg


def test_largest_allowed_step_still_runs(fmu_path):
    with Plant(fmu_path, parameters={"max_step": 0.05}) as p:
        p.step(np.full(4, p.get_real(["omega_hover"])[0]), 0.05 * 1e6 * (1 - 1e-9))  # just under the bound
        assert abs(p.state()[4] - 10.0) < 1e-4  # 50 000 s of hover: rounding only


# ---------------------------------------------------------------- 5. stiff rotor lag, exact


def test_rotor_lag_is_the_exact_exponential(fmu_path):
    with Plant(fmu_path, parameters={"tau_rotor": 0.05}) as p:
        hover = p.get_real(["omega_hover"])[0]
        p.step(np.full(4, 240.0), 0.05)
        w = p.get_real(["omega1_actual"])[0]
        assert w == pytest.approx(240 - (240 - hover) * math.exp(-1), abs=1e-12)


def test_stiff_rotor_lag_is_exact_and_stable(fmu_path, model):
    """tau_rotor = 0.1 ms, 10 times shorter than an RK4 sub-step: the rotor reaches the command
    and the body agrees with DOP853 of the same equations fed the exact exponential lag."""
    from scipy.integrate import solve_ivp

    tau, u = 1e-4, np.array([210.0, 209.0, 210.0, 211.0])
    with Plant(fmu_path, parameters={"tau_rotor": tau}) as p:
        w0 = p.get_real(["omega_hover"])[0]
        for _ in range(2):
            p.step(u, 0.05)
        x_fmu, w_fmu = p.state().copy(), p.get_real([f"omega{i}_actual" for i in range(1, 5)])
    omega = lambda t: u + (w0 - u) * np.exp(-t / tau)  # noqa: E731
    x = np.r_[0, 0, 0, 0, 10.0, 0, 0, 0, 0, 0, 0, 0]
    for a, b, ms in ((0.0, 0.004, 2e-5), (0.004, 0.1, np.inf)):
        x = solve_ivp(
            lambda t, s: model.derivatives(s, omega(t)), (a, b), x, method="DOP853", rtol=1e-12, atol=1e-13, max_step=ms
        ).y[:, -1]
    np.testing.assert_allclose(w_fmu, u, rtol=0, atol=1e-9)  # exp(-500): the rotor has arrived
    assert x_fmu[4] > 10.0 + 1e-3  # climbing
    print(f"stiff lag, FMU vs DOP853: max state diff {np.max(np.abs(x_fmu - x)):.2e}")
    assert np.max(np.abs(x_fmu - x)) < 1e-9


# ---------------------------------------------------------------- 6. g <= 0, non-finite hover speed


@pytest.mark.parametrize(
    "params,named", [({"g": -9.81}, "g = -9.81"), ({"g": 0.0}, "g = 0"), ({"m": 1e300, "b": 1e-300}, "hover speed")]
)
def test_parameters_without_a_finite_hover_speed_are_refused(raw_fmu, params, named):
    for k, v in params.items():
        assert raw_fmu.set(k, v) == OK
    assert raw_fmu.get("omega_hover")[0] == ERROR or named.startswith("g = 0")
    raw_fmu.call("fmi2Reset")
    for k, v in params.items():
        assert raw_fmu.set(k, v) == OK
    assert raw_fmu.init() == ERROR
    assert named in raw_fmu.last_error(), raw_fmu.last_error()


@pytest.fixture
def raw_fmu(fmu_path):
    sys.path.insert(0, str(TESTS))
    from test_fmu import RawFMU

    r = RawFMU(fmu_path)
    yield r
    r.free()


# ---------------------------------------------------------------- 7. restored states are validated


def _slave(fmu_path, cls=FMU2Slave):
    md = read_model_description(str(fmu_path))
    d = extract(str(fmu_path))
    s = cls(guid=md.guid, unzipDirectory=d, modelIdentifier="Quadrotor")
    s.instantiate()
    s.setupExperiment(startTime=0)
    s.enterInitializationMode()
    s.exitInitializationMode()
    return s, d


def _close(s, d):
    s.freeInstance()
    s.freeLibrary()
    shutil.rmtree(d, ignore_errors=True)


def test_crafted_serialized_state_with_negative_mass_is_refused(fmu_path):
    s, d = _slave(fmu_path)
    try:
        blob = bytearray(s.serializeFMUstate(s.getFMUstate()))
        at = bytes(blob).index(struct.pack("d", 0.486))
        blob[at : at + 8] = struct.pack("d", -1.0)
        with pytest.raises(FMICallException):
            s.deSerializeFMUstate(bytes(blob))
        s.doStep(0.0, 0.05)  # refused, not broken: the instance keeps its state
        # the untouched bytes still restore, and the instance flies on
        s2, d2 = _slave(fmu_path)
        try:
            blob[at : at + 8] = struct.pack("d", 0.486)
            s2.setFMUstate(s2.deSerializeFMUstate(bytes(blob)))
            s2.doStep(0.0, 0.05)
        finally:
            _close(s2, d2)
    finally:
        _close(s, d)


def test_model_exchange_state_is_refused_by_a_co_simulation_instance(fmu_path):
    me, dme = _slave(fmu_path, FMU2Model)
    cs, dcs = _slave(fmu_path)
    try:
        blob = me.serializeFMUstate(me.getFMUstate())
        with pytest.raises(FMICallException):
            cs.deSerializeFMUstate(blob)
        cs.doStep(0.0, 0.05)  # the refused state left the instance as it was: it flies on
    finally:
        _close(me, dme)
        _close(cs, dcs)


def test_refused_state_message_names_the_interface(raw_fmu, fmu_path):
    assert raw_fmu.init() == OK
    state = __import__("ctypes").c_void_p()
    ct = __import__("ctypes")
    assert raw_fmu.call("fmi2GetFMUstate", ct.byref(state)) == OK
    size = ct.c_size_t()
    assert raw_fmu.call("fmi2SerializedFMUstateSize", state, ct.byref(size)) == OK
    buf = (ct.c_char * size.value)()
    assert raw_fmu.call("fmi2SerializeFMUstate", state, buf, size) == OK
    blob = bytearray(buf.raw)
    blob[8:12] = struct.pack("I", 0)  # interface type field: model exchange
    restored = ct.c_void_p()
    assert (
        raw_fmu.call("fmi2DeSerializeFMUstate", (ct.c_char * size.value).from_buffer(blob), size, ct.byref(restored))
        == ERROR
    )
    assert "model-exchange" in raw_fmu.last_error() and "co-simulation" in raw_fmu.last_error()
    assert "keeps its state" in raw_fmu.last_error() and raw_fmu.do_step(0.0, 0.05) == OK


# ---------------------------------------------------------------- 9. messages and statuses


def test_messages_print_the_digits_that_matter_and_a_warning_has_warning_status(raw_fmu):
    assert raw_fmu.init() == OK
    assert raw_fmu.set("omega1", math.nextafter(250.0, 300.0)) == WARNING
    warning = [m for s, m in raw_fmu.messages if s == WARNING][-1]
    assert "omega1 = 250.00000000000003 rad/s is outside [0, omega_max = 250]" in warning
    assert raw_fmu.set("omega1", 260.0) == OK  # still saturated the same way: no new warning
    assert raw_fmu.do_step(0.0, 0.05) == OK
    assert raw_fmu.do_step(0.1, 0.05) == ERROR
    assert "currentCommunicationPoint = 0.1 does not match the FMU's time 0.05" in raw_fmu.last_error()


def test_plant_accepts_the_saturation_warning_and_keeps_it_in_its_log(fmu_path):
    with Plant(fmu_path) as p:
        p.step(np.array([300.0, 200, 200, 200]), 0.05)
        assert [r.status for r in p.log if "saturates" in r.message] == [WARNING]
    with pytest.raises(PlantError, match="g = -9.81"):
        Plant(fmu_path, parameters={"g": -9.81})


# ---------------------------------------------------------------- the C host: misuse under valgrind


@pytest.fixture(scope="module")
def c_host(fmu_path, tmp_path_factory):
    return fmu_mod.build_c_host(fmu_path, tmp_path_factory.mktemp("host"))


def test_c_host_misuse_cases(c_host):
    exe, so, guid = c_host
    out = subprocess.run([str(exe), str(so), guid, "misuse"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "misuse: 0 failed" in out.stdout


@pytest.mark.skipif(shutil.which("valgrind") is None, reason="valgrind is not installed")
def test_c_host_misuse_cases_under_valgrind_no_error_no_byte_lost(c_host):
    exe, so, guid = c_host
    out = subprocess.run(
        [
            "valgrind",
            "--leak-check=full",
            "--show-leak-kinds=all",
            "--errors-for-leak-kinds=all",
            "--error-exitcode=9",
            str(exe),
            str(so),
            guid,
            "misuse",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "misuse: 0 failed" in out.stdout
    assert "ERROR SUMMARY: 0 errors" in out.stderr
    assert "All heap blocks were freed -- no leaks are possible" in out.stderr


def test_model_exchange_logs_the_saturation_warning_too(fmu_path):
    sys.path.insert(0, str(TESTS))
    from test_fmu import RawFMU

    me = RawFMU(fmu_path, kind=0)
    try:
        assert me.init() == OK
        assert me.set("omega2", -3.0) == WARNING
        assert [m for s, m in me.messages if s == WARNING] == [
            "t = 0: omega2 = -3 rad/s is outside [0, omega_max = 250]; the rotor saturates"
        ]
    finally:
        me.free()

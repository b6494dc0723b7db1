"""The FMI 3.0 plant: validation, the full API, the same states as the FMI 2.0 build, the C host
under valgrind, Plant behind one interface, and `quadmpc run --fmi-version 3`."""

from __future__ import annotations

import csv
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description, simulate_fmu
from fmpy.validation import validate_fmu

from cosim import cli
from cosim import fmu as fmu_mod
from cosim.fmu import Plant, PlantError
from fmu_src import generate
from fmu_src.variables import STATE_NAMES

WARNING = 1


def _aggressive_inputs(hover, n=100):
    t = (np.arange(n) + 0.5) * 0.05
    base = hover + 10 * np.sin(2 * np.pi * 0.4 * t)
    roll, pitch, yaw = (
        1.5 * np.cos(2 * np.pi * 0.5 * t),
        1.5 * np.cos(2 * np.pi * 0.8 * t),
        3 * np.cos(2 * np.pi * 0.3 * t),
    )
    return np.stack([base - pitch - yaw, base - roll + yaw, base + pitch - yaw, base + roll + yaw], axis=1)


def test_fmi3_fmu_validates_and_carries_its_sources(fmu3_path):
    assert validate_fmu(str(fmu3_path)) == []
    fmpy_cli = Path(sys.executable).with_name("fmpy")
    assert subprocess.run([str(fmpy_cli), "validate", str(fmu3_path)], capture_output=True).returncode == 0
    md = read_model_description(str(fmu3_path))
    assert md.fmiVersion == "3.0" and md.coSimulation and md.modelExchange
    assert md.modelVariables[0].name == "time" and md.modelVariables[0].causality == "independent"
    names = zipfile.ZipFile(fmu3_path).namelist()
    assert "sources/buildDescription.xml" in names and f"binaries/{fmu_mod.platform_dir(3)}/Quadrotor.so" in names
    assert md.buildConfigurations[0].sourceFileSets[0].sourceFiles == list(generate.sources(3))
    with zipfile.ZipFile(fmu3_path) as z:
        for rel, text in generate.generated_files(3).items():
            assert z.read(rel).decode() == text, rel


def test_all_75_fmi3_functions_are_exported_and_resolved(fmu3_path, tmp_path):
    from fmpy.fmi3 import FMU3Model, FMU3Slave

    with zipfile.ZipFile(fmu3_path) as z:
        z.extractall(tmp_path)
    so = tmp_path / "binaries" / fmu_mod.platform_dir(3) / "Quadrotor.so"
    out = subprocess.run(["nm", "-D", "--defined-only", str(so)], capture_output=True, text=True).stdout
    syms = sorted(line.split()[-1] for line in out.splitlines() if line.strip())
    assert len(syms) == 75 and all(s.startswith("fmi3") for s in syms), syms
    md = read_model_description(str(fmu3_path))
    for cls in (FMU3Slave, FMU3Model):  # fmpy binds every function of the interface when it loads
        f = cls(guid=md.guid, unzipDirectory=str(tmp_path), modelIdentifier="Quadrotor")
        f.freeLibrary()


def test_same_inputs_give_the_same_states_as_fmi2(fmu_path, fmu3_path):
    U = _aggressive_inputs(200.0)
    traj = {}
    for v, path in ((2, fmu_path), (3, fmu3_path)):
        with Plant(path, initial_state={"psi_dot": 0.1}) as p:
            assert p.fmi_version == v
            traj[v] = np.array([(p.step(u, 0.05), p.state().copy())[1] for u in U])
    assert np.max(np.abs(traj[2][:, [6, 8]])) > 0.3  # the flight is aggressive
    assert np.max(np.abs(traj[3] - traj[2])) <= 1e-12


def test_model_exchange_fmi3_matches_fmi2(fmu_path, fmu3_path):
    start = {"omega1": 199.0, "omega2": 199.6, "omega3": 200.9, "omega4": 200.3, "psi_dot": 0.2}
    res = [
        simulate_fmu(
            str(p),
            fmi_type="ModelExchange",
            solver="CVode",
            stop_time=2.0,
            output_interval=0.05,
            relative_tolerance=1e-10,
            start_values=start,
            output=list(STATE_NAMES),
        )
        for p in (fmu_path, fmu3_path)
    ]
    x2, x3 = (np.stack([r[n] for n in STATE_NAMES], axis=1) for r in res)
    assert np.max(np.abs(x2[:, 8])) > 0.05
    assert np.max(np.abs(x3 - x2)) <= 1e-12


def test_plant_fmi3_refuses_bad_input_and_warns_on_saturation(fmu3_path):
    with pytest.raises(PlantError, match="fmi3ExitInitializationMode: parameter m = -1 is invalid"):
        Plant(fmu3_path, parameters={"m": -1.0})
    with Plant(fmu3_path) as p:
        p.step(np.array([300.0, 200, 200, 200]), 0.05)
        assert [r.status for r in p.log if "saturates" in r.message] == [WARNING]
        with pytest.raises(PlantError, match="omega3 = nan is not finite"):
            p.step(np.array([200, 200, np.nan, 200.0]), 0.05)


@pytest.mark.skipif(shutil.which("valgrind") is None, reason="valgrind is not installed")
def test_c_host_runs_fmi3_with_misuse_under_valgrind(fmu3_path, tmp_path):
    exe, so, token = fmu_mod.build_c_host(fmu3_path, tmp_path)
    out = subprocess.run(
        [
            "valgrind",
            "--leak-check=full",
            "--show-leak-kinds=all",
            "--errors-for-leak-kinds=all",
            "--error-exitcode=9",
            str(exe),
            str(so),
            token,
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "fmi3 host: 2 repeats, 0 failed" in out.stdout
    assert "ERROR SUMMARY: 0 errors" in out.stderr and "All heap blocks were freed" in out.stderr


def _columns(path: Path) -> dict[str, np.ndarray]:
    with open(path) as f:
        rows = list(csv.reader(f))
    return {h: np.array([r[i] for r in rows[1:]]) for i, h in enumerate(rows[0])}


def test_cli_run_with_fmi3_gives_the_fmi2_results(fmu_path, fmu3_path, tmp_path, monkeypatch):
    monkeypatch.setenv("QUADMPC_CACHE", str(tmp_path / "cache"))
    for v, built in ((2, fmu_path), (3, fmu3_path)):  # the session's builds of these sources, as cached
        fmu_mod.default_fmu_path(v).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(built, fmu_mod.default_fmu_path(v))
    short = tmp_path / "short.toml"  # the paper's controllers, a step in x and y within 4 s
    short.write_text(
        '[scenario]\nname = "short"\nduration = 4.0\ntau_s = 0.05\n'
        "[reference.x]\nsteps = [[0.5, 2.0]]\n[reference.y]\nsteps = [[1.0, -1.0]]\n"
    )
    for v in (2, 3):
        assert (
            cli.main(
                [
                    "run",
                    str(short),
                    "--fmi-version",
                    str(v),
                    "--out",
                    str(tmp_path / f"v{v}"),
                    "--quiet",
                    "--no-figures",
                    "--controller",
                    "parametrized",
                ]
            )
            == 0
        )
    assert cli.main(["run", str(short), "--fmi-version", "3", "--fmu", "x.fmu", "--quiet"]) == 2
    for kind in ("parametrized",):
        a, b = _columns(tmp_path / "v2" / f"{kind}.csv"), _columns(tmp_path / "v3" / f"{kind}.csv")
        signals = [h for h in a if not h.startswith(("step_time", "solve_time", "plant_time"))]
        assert len(a["time [s]"]) == 80 and float(a["x [m]"][-1]) > 0.5  # the vehicle has moved
        for h in signals:
            np.testing.assert_array_equal(a[h], b[h], err_msg=h)


def test_variable_dependencies_from_the_api_are_those_of_the_model_structure(fmu3_path):
    import ctypes
    import xml.etree.ElementTree as ET

    from fmpy.fmi3 import FMU3Model

    with zipfile.ZipFile(fmu3_path) as z:
        root = ET.fromstring(z.read("modelDescription.xml"))
    declared = {
        int(el.get("valueReference")): [int(d) for d in el.get("dependencies").split()]
        for el in root.findall("ModelStructure/ContinuousStateDerivative")
    }
    md = read_model_description(str(fmu3_path))
    d = extract(str(fmu3_path))
    m = FMU3Model(guid=md.guid, unzipDirectory=d, modelIdentifier="Quadrotor")
    m.instantiate()
    try:
        count, deps = m.dll.fmi3GetNumberOfVariableDependencies, m.dll.fmi3GetVariableDependencies
        count.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.POINTER(ctypes.c_size_t)]
        deps.argtypes = [ctypes.c_void_p, ctypes.c_uint32] + [ctypes.c_void_p] * 4 + [ctypes.c_size_t]
        assert len(declared) == 12
        for vr, expected in declared.items():
            n = ctypes.c_size_t()
            assert count(m.component, vr, ctypes.byref(n)) == 0
            arrays = [(t * n.value)() for t in (ctypes.c_size_t, ctypes.c_uint32, ctypes.c_size_t, ctypes.c_int)]
            assert deps(m.component, vr, *arrays, n.value) == 0
            assert list(arrays[1]) == expected and set(arrays[3]) <= {5}  # fmi3Dependent
        assert count(m.component, 33, ctypes.byref(n)) == 3  # m: a parameter, not a state derivative
    finally:
        m.freeInstance()
        shutil.rmtree(d, ignore_errors=True)

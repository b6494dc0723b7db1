"""Directional derivatives of the plant (FMI 2.0 and 3.0) and the controller's linear model
built from them alone: exact against central differences, the declared dependencies, the
CasADi A and B, and the paper scenario flown with it."""

from __future__ import annotations

import dataclasses
import sys
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import pytest

from controller import LinearModel, QuadrotorModel
from controller.fmu_model import FMUModel, FMUModelError
from cosim.build import build_controller, run_scenario
from fmu_src import variables as V

DRAG = {"A_x": 5.567e-4, "A_y": 5.567e-4, "A_z": 6.354e-4}  # every term of eq. (1) active


@pytest.fixture(params=[2, 3], ids=["fmi2", "fmi3"])
def any_fmu(request, fmu_path, fmu3_path):
    return fmu_path if request.param == 2 else fmu3_path


def _point(seed=3):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=12) * 0.4
    x[4] = 10.0
    u = np.r_[200 + rng.normal(size=4) * 8, rng.normal(size=3) * 0.5, rng.normal(size=3) * 0.01]
    return x, u


def test_directional_derivatives_match_central_differences(any_fmu):
    x, u = _point()
    with FMUModel(any_fmu, parameters=DRAG) as f:  # inputs: rotors and the six disturbances
        assert f.input_names == (*V.INPUT_NAMES, *V.DISTURBANCE_NAMES)
        A, B = f.jacobians(x, u)
        J = np.hstack([A, B])
        z = np.r_[x, u]
        fd = np.empty_like(J)
        for j in range(z.size):
            h = 1e-6 * max(1.0, abs(z[j]))
            zp, zm = z.copy(), z.copy()
            zp[j] += h
            zm[j] -= h
            fd[:, j] = (f.derivatives(zp[:12], zp[12:]) - f.derivatives(zm[:12], zm[12:])) / (2 * h)
    scale = np.maximum(np.abs(fd), 1.0)
    rel = np.max(np.abs(J - fd) / scale)
    print(f"directional derivatives vs central differences: max relative difference {rel:.2e}")
    assert rel <= 1e-6
    assert np.count_nonzero(J) > 60  # the point is generic: most couplings are active


def test_declared_dependencies_are_the_jacobian_pattern(any_fmu):
    """ModelStructure lists, for each state derivative, exactly the states and inputs it moves with."""
    with zipfile.ZipFile(any_fmu) as z:
        root = ET.fromstring(z.read("modelDescription.xml"))
    x, u = _point(seed=5)
    with FMUModel(any_fmu, parameters=DRAG) as f:
        A, B = f.jacobians(x, u)
        knowns = f.state_vrs + f.input_vrs
        names = {vr: n for n, vr in V.VR.items()}
        if f.fmi_version == 2:
            listed = [v for v in V.VARIABLES if v.group != "time"]
            by_index = {i: V.VR[v.name] for i, v in enumerate(listed, 1)}
            declared = [
                {by_index[int(i)] for i in el.get("dependencies").split()}
                for el in root.find("ModelStructure/Derivatives")
            ]
        else:
            declared = [
                {int(i) for i in el.get("dependencies").split()}
                for el in root.findall("ModelStructure/ContinuousStateDerivative")
            ]
    J = np.hstack([A, B])
    for i, deps in enumerate(declared):
        actual = {knowns[j] for j in np.flatnonzero(J[i])}
        assert actual == deps, (i, sorted(names[k] for k in actual ^ deps))


def test_linear_model_from_the_fmu_alone_equals_the_casadi_model(any_fmu):
    for overrides in ({}, {"m": 0.6, "Jr": 0.0}):
        lin = LinearModel.from_fmu(any_fmu, 0.05, parameters=overrides)
        ref = QuadrotorModel.from_fmu(any_fmu, overrides).discretize(0.05)
        for name in ("A", "B", "Ac", "Bc", "u_eq", "x_eq"):
            assert np.max(np.abs(getattr(lin, name) - getattr(ref, name))) <= 1e-9, (name, overrides)
        assert lin.params == ref.params


def test_a_given_trim_point_is_checked(fmu_path):
    x = np.zeros(12)
    x[4] = 10.0
    lin = LinearModel.from_fmu(fmu_path, 0.05, trim=(x, np.full(4, V.HOVER)))
    assert lin.u_eq[0] == V.HOVER
    with pytest.raises(ValueError, match="not an equilibrium"):
        LinearModel.from_fmu(fmu_path, 0.05, trim=(x, np.full(4, 210.0)))
    with pytest.raises(FMUModelError, match="not an input"):
        FMUModel(fmu_path, inputs=["m"])


def test_directional_derivative_refuses_what_it_does_not_define(fmu_path):
    sys.path.insert(0, str(Path(__file__).parent))
    import ctypes

    from test_fmu import RawFMU

    raw = RawFMU(fmu_path, kind=0)
    try:
        assert raw.init() == 0
        unk = (ctypes.c_uint * 1)(V.VR["z_ddot"])
        out = (ctypes.c_double * 1)()
        seed = (ctypes.c_double * 1)(1.0)
        k = (ctypes.c_uint * 1)(V.VR["m"])
        assert raw.call("fmi2GetDirectionalDerivative", unk, ctypes.c_size_t(1), k, ctypes.c_size_t(1), seed, out) == 3
        assert "known 33 (m) is not a state or an input" in raw.last_error()
    finally:
        raw.free()


def test_paper_scenario_with_the_controller_built_from_the_fmu_alone(fmu_path, paper):
    """12 s of the paper scenario (hover, then the x step at 10 s): the same flight to 1e-6."""
    short = dataclasses.replace(paper, duration=12.0)
    fmu_sc = dataclasses.replace(short, model_source="fmu")
    assert build_controller(fmu_sc, "parametrized", fmu_path).lin.Ac is not None
    for kind in ("full", "parametrized"):
        a, b = run_scenario(fmu_path, short, kind), run_scenario(fmu_path, fmu_sc, kind)
        assert a.completed and b.completed and np.max(np.abs(a.x[:, 0])) > 1.0
        diff = max(np.max(np.abs(a.x - b.x)), np.max(np.abs(a.u - b.u)))
        print(f"{kind}: casadi vs fmu linear model, max state/command difference {diff:.2e}")
        assert diff <= 1e-6


def test_the_controller_reads_the_fmu_without_cosim():
    """controller/ never imports cosim/: LinearModel.from_fmu loads the FMU with fmpy itself."""
    import subprocess

    code = (
        "import sys, controller, controller.model, controller.fmu_model; "
        "bad = [m for m in sys.modules if m == 'cosim' or m.startswith('cosim.')]; print(bad); assert not bad"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_scenario_key_model_source(tmp_path):
    from cosim.scenario import ScenarioError, load_scenario

    f = tmp_path / "s.toml"
    f.write_text('[scenario]\nduration = 2.0\ntau_s = 0.05\n[model]\nsource = "fmu"\nm = 0.5\n')
    sc = load_scenario(str(f))
    assert sc.model_source == "fmu" and sc.model == {"m": 0.5}
    f.write_text('[scenario]\nduration = 2.0\ntau_s = 0.05\n[model]\nsource = "simulink"\n')
    with pytest.raises(ScenarioError, match=r"model\.source: = 'simulink': allowed casadi, fmu"):
        load_scenario(str(f))

"""prediction = "ltv" with solver = "native": the parametrized MPC's whole real-time iteration in C
(ctrl_src/ltv_step.c) against its Python reference (LTVMPC.build + DAQP), on a closed loop and on
the QPs where the angle box, the slack and the fallback act; its library's cache checks."""

from __future__ import annotations

import shutil
from dataclasses import replace

import numpy as np
import pytest
from test_ltv import TAU, eight_jets  # (pytest puts tests/ on the path: no package)

from controller import ExponentialBasis, MPCConfig
from controller.flatness import Flatness
from controller.ltv import LTVMPC, FeedforwardWindow


def _pair(model, **config):
    """The Python reference (DAQP) and the C step (exact sensitivities, and the default midpoint ones)."""
    cfg = MPCConfig(parametrization=ExponentialBasis(), solver="daqp", **config)
    lin = model.discretize(TAU)
    ref = LTVMPC(model, lin, cfg)
    exact = LTVMPC(model, lin, replace(cfg, solver="native", solver_options={"jacobians": "exact"}))
    midpoint = LTVMPC(model, lin, replace(cfg, solver="native"))
    return ref, exact, midpoint


def test_the_c_step_flies_the_python_steps_commands(fmu_path, model):
    """The figure-eight at 30 deg on the plant, flown by the Python step with both C steps beside it on
    the same inputs (each keeping its own plan): exact sensitivities give the same commands to
    1e-8 rad/s, the midpoint ones to 1e-3 rad/s."""
    from cosim.fmu import Plant

    ref, exact, midpoint = _pair(model, angle_limit_deg=30.0)
    N, n = ref.N, 60
    J = eight_jets(np.arange(n + N + 1) * TAU)
    ff = Flatness(model.params)(J)
    gaps = {"exact": 0.0, "midpoint": 0.0}
    with Plant(fmu_path, initial_state=ff.x[0]) as plant:
        for k in range(n):
            x = plant.state()
            w = FeedforwardWindow(ff.x[k : k + N + 1], ff.u[k : k + N])
            u = ref.step(x, J[k + 1 : k + 1 + N, :, 0], feedforward=w)
            for name, m in (("exact", exact), ("midpoint", midpoint)):
                gaps[name] = max(
                    gaps[name], float(np.max(np.abs(m.step(x, J[k + 1 : k + 1 + N, :, 0], feedforward=w) - u)))
                )
                assert m.last.ok and m.last.status == "optimal"
            plant.step_to(u, (k + 1) * TAU)
    assert np.allclose(exact.plan, ref.plan, atol=1e-8)
    assert gaps["exact"] < 1e-8 and gaps["midpoint"] < 1e-3, gaps
    assert np.degrees(np.max(np.abs(ff.x[:n, [6, 8]]))) > 20  # a flight well off the hover model


def test_the_c_step_solves_the_binding_soft_and_failing_qps_as_the_python_step(model):
    """A 5 deg box: from hover with a 10 m step (angle and rate rows active, warm starts), from a tilt
    beyond the box (the hard QP infeasible: the soft one with its slack), and with a previous command
    the rate limit cannot leave inside the rotor range (no QP: the shifted plan's, clipped)."""
    ref, exact, _ = _pair(model, angle_limit_deg=5.0)
    hover = np.r_[0.0, 0, 0, 0, 10, 0, 0, 0, 0, 0, 0, 0]
    y = np.array([10.0, 0.0, 10.0, 0.0])
    for m in (ref, exact):
        m.reset()
    changes = 0
    for k in range(8):  # the step: the box binds within a few samples
        x = hover + np.r_[0.1 * k, 0.2 * k, 0, 0, 0, 0, 0.01 * k, 0.05, 0, 0, 0, 0]
        u = ref.step(x, y)
        assert np.max(np.abs(exact.step(x, y) - u)) < 1e-8 and exact.last.ok
        changes += exact.last.iterations
    assert changes > 0  # active sets changed between the warm starts
    assert np.max(np.abs(ref.plan - exact.plan)) < 1e-8
    tilted = hover + np.r_[0, 0, 0, 0, 0, 0, np.radians(9.0), 1.0, 0, 0, 0, 0]
    u = ref.step(tilted, y)
    assert np.max(np.abs(exact.step(tilted, y) - u)) < 1e-6
    assert ref.last.slack > 1e-3 and exact.last.slack == pytest.approx(ref.last.slack, rel=1e-6, abs=1e-9)
    plan = exact.plan
    up = np.full(4, model.params.omega_max + 40.0)  # 40 rad/s above u_max, 22.7 rad/s of rate per sample
    u = ref.step(hover, y, u_prev=up)
    assert ref.last.fallback and not ref.last.ok
    assert np.allclose(exact.step(hover, y, u_prev=up), u, rtol=0, atol=1e-8)
    assert exact.last.fallback and not exact.last.ok and exact.last.status == "infeasible"
    assert np.array_equal(exact.plan, plan)  # kept, to be shifted on


def test_the_c_step_names_bad_inputs_and_options(model):
    _, exact, _ = _pair(model)
    x = np.r_[0.0, 0, 0, 0, 10, 0, 0, 0, 0, 0, 0, 0]
    bad = x.copy()
    bad[7] = np.nan
    with pytest.raises(ValueError, match=r"xi\[7\] is not finite"):
        exact.step(bad, np.zeros(4))
    with pytest.raises(ValueError, match="y_ref or the feed-forward contains a non-finite value"):
        exact.step(x, np.array([0.0, np.inf, 10.0, 0.0]))
    with pytest.raises(ValueError, match="u_prev contains a non-finite value"):
        exact.step(x, np.zeros(4), u_prev=np.array([1.0, 2.0, np.nan, 3.0]))
    with pytest.raises(ValueError, match=r"y_ref has shape \(3,\)"):
        exact.step(x, np.zeros(3))
    lin = model.discretize(TAU)
    for options, match in (
        ({"jacobians": "fd"}, r"solver_options\['jacobians'\] = 'fd': 'midpoint'"),
        ({"warm": 1}, r"unknown native setting\(s\) 'warm' with prediction = 'ltv'"),
    ):
        with pytest.raises(ValueError, match=match):
            LTVMPC(model, lin, MPCConfig(prediction="ltv", solver="native", solver_options=options))


def test_a_foreign_or_truncated_ltv_library_is_built_again(tmp_path, monkeypatch):
    """The LTV library is cached like the others (controller.native): another library copied over it
    (it would load, but has none of its symbols) or a cut-off copy is rebuilt, not loaded."""
    from controller import loop_native, ltv_native, native

    monkeypatch.setattr(ltv_native, "_lib", None)
    monkeypatch.setattr(loop_native, "_lib", None)
    monkeypatch.setenv("QUADMPC_CACHE", str(tmp_path / "foreign"))
    target = native.library_path("ltv", ltv_native.SOURCES, ltv_native.HEADERS)
    target.parent.mkdir()
    shutil.copy(loop_native.library_path(), target)  # a real, loadable library of the wrong kind
    assert ltv_native.library().ltv_step_run is not None
    assert target.stem.encode() in target.read_bytes()  # the rebuilt file, with its key
    monkeypatch.setenv("QUADMPC_CACHE", str(tmp_path / "cut"))
    monkeypatch.setattr(ltv_native, "_lib", None)
    target = ltv_native.library_path()
    data = target.read_bytes()
    target.unlink()  # a new file, as a copy cut off by a full disk
    target.write_bytes(data[: len(data) // 2])
    assert ltv_native.library().ltv_linearise is not None and target.stat().st_size == len(data)


def test_the_c_side_reads_the_parameters_in_their_order(monkeypatch):
    """ctrl_src/ltv_model.h's enum is held to controller.ltv_model.PARAMETERS (QuadrotorParameters'
    fields): a reordered table is refused before any library is loaded."""
    from controller import ltv_native

    ltv_native.check_parameter_order()
    names = list(ltv_native.PARAMETERS)
    names[4], names[5] = names[5], names[4]
    monkeypatch.setattr(ltv_native, "PARAMETERS", tuple(names))
    with pytest.raises(RuntimeError, match="ltv_model.h reads the parameters as"):
        ltv_native.check_parameter_order()

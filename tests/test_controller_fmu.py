"""The parametrized MPC as its own FMU (issue 12): its QP solver against DAQP, its commands
against the Python controller over the paper run, the two-FMU loop, the SSP system in libcosim,
its FMI error handling, and the C host under valgrind."""

from __future__ import annotations

import ctypes
import dataclasses
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
from kkt import kkt_certificate

from controller import MPC
from controller.solvers.base import BIG
from cosim.build import build_controller
from cosim.export import (
    ExportSettings,
    build_controller_host,
    build_controller_library,
    export_controller,
    export_system,
)
from cosim.export.runtime import ControllerFMU, ControllerFMUError, run_scenario_fmu, run_system
from cosim.fmu import Plant
from cosim.master import MasterAlgorithm

# DAQP stops once no row is violated by more than primal_tol (default 1e-6): at the angle
# bounds that moves p by up to 1e-3. The reference here is DAQP solving to 1e-12.
TIGHT = {"primal_tol": 1e-12, "dual_tol": 1e-12}


@pytest.fixture(scope="module")
def setup(fmu_path, paper):
    return build_controller(paper, "parametrized", fmu_path)


@pytest.fixture(scope="module")
def ctrl_fmu(setup, paper, fmu_path, tmp_path_factory):
    return export_controller(
        paper, "parametrized", fmu_path, tmp_path_factory.mktemp("ctrl") / "QuadMPC.fmu", setup=setup
    )


@pytest.fixture(scope="module")
def python_run(setup, paper, fmu_path):
    """The paper run with the Python MPC (DAQP to 1e-12) and the QP of each of its steps."""
    mpc = MPC(setup.lin, dataclasses.replace(setup.mpc.config, solver="daqp", solver_options=TIGHT))
    with Plant(fmu_path, parameters=paper.plant, initial_state=paper.initial_state) as plant:
        res = MasterAlgorithm(plant, mpc, paper, name="parametrized").run()
    assert res.completed and len(res) == 1200
    u_prev = np.vstack([mpc.lin.u_eq, res.u[:-1]])
    qps = [_qp_of(mpc, res.x[k], res.ref[k], u_prev[k]) for k in range(len(res))]
    return mpc, res, qps


def _qp_of(mpc, xi, y_ref, u_prev):
    """f, lo, hi of the QP MPC.step solves at (xi, y_ref, u_prev): eqs. 9 and 17 on mpc.qp."""
    qp, dx = mpc.qp, np.asarray(xi, float) - mpc.lin.x_eq
    f = qp.Fd @ np.concatenate([dx, np.tile(y_ref, mpc.N)]) + qp.f_c
    g = qp.G @ np.concatenate([dx, np.asarray(u_prev, float) - mpc.lin.u_eq])
    return f, np.clip(qp.c_lo + g, -BIG, BIG), np.clip(qp.c_hi + g, -BIG, BIG)


def test_commands_equal_python_controller_at_every_step(python_run, ctrl_fmu, setup, paper):
    _, res, _ = python_run
    with ControllerFMU(ctrl_fmu, setup.mpc, paper.tau_s) as c:
        u = np.array([c.step(res.x[k], res.ref[k]) for k in range(len(res))])
        assert c.last.status == "optimal"
    assert np.max(np.abs(u - res.u)) <= 1e-6


def test_two_fmu_loop_equals_python_master_run(python_run, ctrl_fmu, fmu_path, paper):
    _, res, _ = python_run
    fmu_run = run_scenario_fmu(fmu_path, paper, controller_fmu=ctrl_fmu)
    assert fmu_run.completed and len(fmu_run) == len(res)
    assert np.max(np.abs(fmu_run.x - res.x)) <= 1e-6
    assert np.max(np.abs(fmu_run.u - res.u)) <= 1e-6
    assert np.degrees(np.max(np.abs(fmu_run.x[:, [6, 8]]))) <= 5.001  # the angle limit holds (5.0000 deg)


def _daqp(qp, f, lo, hi):
    import daqp

    m = daqp.Model()
    m.setup(
        np.ascontiguousarray(qp.H),
        f,
        np.ascontiguousarray(qp.A),
        np.concatenate([np.clip(qp.z_ub, -BIG, BIG), hi]),
        np.concatenate([np.clip(qp.z_lb, -BIG, BIG), lo]),
    )
    m.settings = dict(TIGHT)
    z, _, flag, _ = m.solve()
    return np.array(z), flag


def test_qp_solutions_agree_with_daqp(python_run, setup, paper, tmp_path):
    """All 1,200 recorded QPs warm-started in sequence, plus soft (slack in use) and infeasible ones.
    Where they differ by more than 1e-8, DAQP's point violates a row (the QP is ill-conditioned
    along nearly parallel angle rows) and ours is certified optimal by its KKT conditions."""
    mpc, _, qps = python_run
    qp = mpc.qp
    lib = ctypes.CDLL(str(build_controller_library(setup.mpc, ExportSettings(paper, "parametrized", "x"), tmp_path)))
    work = ctypes.create_string_buffer(lib.ctrl_sizeof())
    lib.ctrl_reset(work)
    dp = ctypes.POINTER(ctypes.c_double)
    z, it = np.zeros(qp.H.shape[0]), ctypes.c_int()
    rows, sides = (ctypes.c_int * qp.H.shape[0])(), (ctypes.c_int * qp.H.shape[0])()

    def solve(f, lo, hi):
        LO = np.clip(np.concatenate([qp.z_lb, lo]), -BIG, BIG)
        HI = np.clip(np.concatenate([qp.z_ub, hi]), -BIG, BIG)
        st = lib.ctrl_solve_qp(
            work,
            f.ctypes.data_as(dp),
            LO.ctypes.data_as(dp),
            HI.ctypes.data_as(dp),
            z.ctypes.data_as(dp),
            ctypes.byref(it),
        )
        return st, z.copy(), LO, HI

    A = np.vstack([np.eye(qp.H.shape[0]), qp.A])
    agree, certified = 0, 0
    for f, lo, hi in qps:
        st, zc, LO, HI = solve(f, lo, hi)
        zd, flag = _daqp(qp, f, lo, hi)
        assert st == 1 and flag > 0
        if np.max(np.abs(zc - zd)) <= 1e-8:
            agree += 1
            continue
        n = lib.ctrl_active_set(work, rows, sides)
        zx, viol, signs = kkt_certificate(qp, f, LO, HI, np.array(rows[:n]), np.array(sides[:n], float))
        assert viol <= 1e-12 and signs and np.max(np.abs(zc - zx)) <= 1e-10
        assert np.max(np.maximum(LO - A @ zd, A @ zd - HI)) > 1e-12  # DAQP's point is the infeasible one
        assert np.max(np.abs(zc - zd)) <= 1e-7
        certified += 1
    assert agree >= 1150 and agree + certified == len(qps)
    print(f"QPs within 1e-8 of DAQP: {agree}; certified where DAQP's point is infeasible: {certified}")
    # soft: tilted beyond the limit, the slack must carry the angle rows
    f0, lo0, hi0 = qps[300]
    xi = np.array(mpc.lin.x_eq)
    xi[6] = np.radians(8.0)
    xi[7] = 1.0
    mpc.step(xi, [1.0, 0.0, 10.0, 0.0], u_prev=mpc.lin.u_eq)
    assert mpc.last.ok and mpc.last.slack > 1e-3
    f, lo, hi = _qp_of(mpc, xi, [1.0, 0.0, 10.0, 0.0], mpc.lin.u_eq)
    st, zc, _, _ = solve(f, lo, hi)
    zd, flag = _daqp(qp, f, lo, hi)
    assert st == 1 and zc[-qp.n_slack :].max() > 1e-3
    assert np.max(np.abs(zc - zd)) <= 1e-8
    # infeasible: the previous command 400 rad/s cannot come down to u_max = 250 within one rate step
    mpc.step(mpc.lin.x_eq, [0.0, 0.0, 10.0, 0.0], u_prev=np.full(4, 400.0))
    assert not mpc.last.ok
    f, lo, hi = _qp_of(mpc, mpc.lin.x_eq, [0.0, 0.0, 10.0, 0.0], np.full(4, 400.0))
    st, _, _, _ = solve(f, lo, hi)
    _, flag = _daqp(qp, f, lo, hi)
    assert st == -1 and flag == -1
    st, zc, _, _ = solve(f0, lo0, hi0)  # and it recovers on the next feasible QP
    assert st == 1 and np.max(np.abs(zc - _daqp(qp, f0, lo0, hi0)[0])) <= 1e-8


def test_angle_limit_parameter_without_reexport(ctrl_fmu, setup, python_run, paper):
    _, res, _ = python_run
    mpc4 = MPC(
        setup.lin, dataclasses.replace(setup.mpc.config, angle_limit_deg=4.0, solver="daqp", solver_options=TIGHT)
    )
    idx = range(190, 330)  # the x step at 10 s drives the pitch to its limit
    with ControllerFMU(ctrl_fmu, setup.mpc, paper.tau_s) as c:
        c.set_angle_limit(4.0)
        u_prev, u4, diffs = mpc4.lin.u_eq, [], []
        for k in idx:
            u_f = c.step(res.x[k], res.ref[k])
            u_p = mpc4.step(res.x[k], res.ref[k], u_prev=u_prev)
            u_prev = u_f
            u4.append(u_f)
            diffs.append(np.max(np.abs(u_f - u_p)))
        with pytest.raises(ControllerFMUError, match="angle_limit_deg = 90 is invalid"):
            c.set_angle_limit(90.0)
    assert max(diffs) <= 1e-6
    assert np.max(np.abs(np.array(u4) - res.u[list(idx)])) > 0.1  # the limit does change the commands


def test_fmi_errors_nan_call_order_absurd_references(ctrl_fmu, setup, paper):
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(ctrl_fmu)) == []
    with ControllerFMU(ctrl_fmu, setup.mpc, paper.tau_s) as c:
        # absurd references: clean status, finite command within the rotor limits
        for ref in ([1e9, -1e9, 1e9, 1e3], [0.0, 0.0, -1e12, 0.0]):
            for _ in range(3):
                u = c.step(setup.lin.x_eq, ref)
                assert np.all(np.isfinite(u)) and np.all((u >= 0.0) & (u <= setup.mpc.u_max + 1e-9))
                assert c.last.status in ("optimal", "infeasible", "iteration_limit", "not finite")
        x = setup.lin.x_eq.copy()
        x[3] = np.nan
        with pytest.raises(ControllerFMUError, match="input y_dot = nan is not finite"):
            c.step(x, [0.0, 0.0, 10.0, 0.0])
        # after an error only reset / free are allowed: wrong call order is refused with a message
        with pytest.raises(ControllerFMUError, match="fmi2SetReal: not allowed in state Error"):
            c.step(setup.lin.x_eq, [0.0, 0.0, 10.0, 0.0])
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(ctrl_fmu))
    d = extract(str(ctrl_fmu))
    try:
        s = FMU2Slave(guid=md.guid, unzipDirectory=d, modelIdentifier=md.coSimulation.modelIdentifier)
        s.instantiate()
        with pytest.raises(Exception, match="fmi2DoStep"):
            s.doStep(0.0, 0.05)  # before initialisation
        s.freeInstance()
    finally:
        shutil.rmtree(d, ignore_errors=True)


def test_ssp_system_in_libcosim_matches_our_master(fmu_path, paper, tmp_path, python_run):
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    from controller.model import STATE_NAMES

    ssp = export_system(paper, fmu_path, tmp_path / "System.ssp", steps_per_sample=1)  # plans one sample ahead
    with zipfile.ZipFile(ssp) as z:
        names = z.namelist()
        z.extractall(tmp_path / "sys")
    assert {
        "SystemStructure.ssd",
        "resources/Quadrotor.fmu",
        "resources/QuadMPC.fmu",
        "resources/QuadSignals.fmu",
    } <= set(names)
    log_output_level(CosimLogLevel.ERROR)
    ex = CosimExecution.from_ssp_file(str(tmp_path / "sys"), step_size=int(round(paper.tau_s * 1e9)))
    obs = CosimObserver.create_last_value()
    ex.add_observer(obs)
    p = ex.slave_index_from_instance_name("plant")
    vr = {v.name.decode(): v.reference for v in ex.slave_variables(p)}
    refs = [vr[n] for n in STATE_NAMES]
    X = []
    for _ in range(paper.n_steps - 1):
        assert ex.step(1)
        X.append(obs.last_real_values(p, refs))
    ours = run_system(fmu_path, tmp_path / "sys" / "resources" / "QuadMPC.fmu", paper, steps_per_sample=1)
    assert ours.completed
    assert np.max(np.abs(np.array(X) - ours.x[1:])) <= 1e-9
    # and it is the paper's flight: the one-sample prediction keeps it close to the undelayed loop
    _, res, _ = python_run
    assert np.max(np.abs(ours.x[:, [0, 2, 4]] - res.x[:, [0, 2, 4]])) < 0.02


def test_c_host_under_valgrind(ctrl_fmu, python_run, tmp_path):
    if not shutil.which("valgrind"):
        pytest.skip("valgrind is not installed (apt-get install valgrind)")
    _, res, _ = python_run
    exe, so, guid = build_controller_host(ctrl_fmu, tmp_path)
    np.hstack([res.x, res.ref])[:200].tofile(tmp_path / "in.bin")
    proc = subprocess.run(
        [
            "valgrind",
            "--leak-check=full",
            "--errors-for-leak-kinds=all",
            "--error-exitcode=3",
            str(exe),
            str(so),
            guid,
            str(tmp_path / "in.bin"),
            "16",
            str(tmp_path / "out.bin"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "ERROR SUMMARY: 0 errors" in proc.stderr
    assert "All heap blocks were freed" in proc.stderr
    u = np.fromfile(tmp_path / "out.bin").reshape(-1, 4)
    assert np.max(np.abs(u - res.u[:200])) <= 1e-6


def test_cli_export_and_bad_input(tmp_path, capsys, monkeypatch, fmu_path):
    from cosim.cli import main

    for sub in ("export-controller", "export-system"):
        with pytest.raises(SystemExit) as exc:
            main([sub, "--help"])
        assert exc.value.code == 0
    assert main(["export-controller", "paper", "-o", str(tmp_path / "Q.fmu"), "--fmu", str(fmu_path)]) == 0
    assert (tmp_path / "Q.fmu").is_file()
    bad = tmp_path / "bad.toml"
    bad.write_text("[scenario]\nname = 'b'\nduration = 1.0\ntau_s = 0.05\npreview = true\n[estimator]\nkind = 'none'\n")
    assert main(["export-controller", str(bad), "-o", str(tmp_path / "B.fmu"), "--fmu", str(fmu_path)]) == 2
    err = capsys.readouterr().err
    assert "preview" in err and "Traceback" not in err
    assert main(["run", "paper", "--controller", "full", "--controller-fmu", "x.fmu"]) == 2
    capsys.readouterr()
    assert (
        main(
            [
                "run",
                "paper",
                "--controller",
                "fmu",
                "--controller-fmu",
                str(fmu_path),
                "--out",
                str(tmp_path / "r"),
                "--fmu",
                str(fmu_path),
            ]
        )
        == 2
    )  # the plant FMU is no controller
    err = capsys.readouterr().err
    assert "is not a controller FMU exported by quadmpc" in err and "Traceback" not in err


def test_linear_estimator_with_yaw_rotation_runs_in_the_fmu(setup, python_run, paper, fmu_path, tmp_path, ctrl_fmu):
    """A steady-state Kalman filter (matrices) exported with the MPC: the FMU's commands on noisy
    measurements equal the Python MPC fed by the same filter written out in numpy."""
    from scipy.linalg import solve_discrete_are

    from cosim.export import EstimatorData

    _, res, _ = python_run
    lin = setup.lin
    n, m = lin.B.shape
    C = np.eye(n)
    Q, R = 1e-4 * np.eye(n), 1e-3 * np.eye(n)
    P = solve_discrete_are(lin.A.T, C.T, Q, R)
    L = P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
    wh = float(lin.u_eq[0])
    est = EstimatorData(
        A=lin.A, B=lin.B, C=C, L=L, y_eq=np.asarray(lin.x_eq), yaw_pairs=((0, 2), (1, 3)), yaw_index=10, omega_h=wh
    )
    fmu_e = export_controller(paper, "parametrized", fmu_path, tmp_path / "QuadMPC_kf.fmu", setup=setup, estimator=est)
    rng = np.random.default_rng(7)
    idx = range(180, 360)
    Y = res.x[list(idx)] + rng.normal(0.0, 1e-3, (len(idx), n))
    Y[:, 10] += 0.3  # a yaw angle, so that the frame turns
    mpc = MPC(lin, dataclasses.replace(setup.mpc.config, solver="daqp", solver_options=TIGHT))
    s, u_prev, u_py = np.zeros(n), lin.u_eq.copy(), []

    def turn(v, c, sn, pairs):
        v = v.copy()
        for i, j in pairs:
            v[i], v[j] = c * v[i] + sn * v[j], -sn * v[i] + c * v[j]
        return v

    for j, k in enumerate(idx):
        c, sn = np.cos(Y[j, 10]), np.sin(Y[j, 10])
        pairs = ((0, 2), (1, 3))
        e = turn(Y[j] - lin.x_eq, c, sn, pairs)
        if j == 0:  # starts from the first measurement
            s = Y[0] - lin.x_eq
        else:
            xm = lin.A @ turn(s, c, sn, pairs) + lin.B @ ((u_prev**2 + wh**2) / (2 * wh) - lin.u_eq)
            s = turn(xm + L @ (e - C @ xm), c, -sn, pairs)  # back to the inertial frame
        u_prev = mpc.step(lin.x_eq + s, res.ref[k], u_prev=u_prev)
        u_py.append(u_prev)
    with ControllerFMU(fmu_e, setup.mpc, paper.tau_s) as c:
        u_fmu = np.array([c.step(Y[j], res.ref[k]) for j, k in enumerate(idx)])
    assert np.max(np.abs(u_fmu - np.array(u_py))) <= 1e-6
    from types import SimpleNamespace

    from cosim.export import estimator_data

    duck = estimator_data(SimpleNamespace(A=lin.A, B=lin.B, C=C, L=L, x_eq=lin.x_eq, yaw_pairs=((1, 3), (12, 13))))
    assert duck.yaw_pairs == ((1, 3),) and np.array_equal(duck.L, L) and duck.omega_h is None
    md = zipfile.ZipFile(fmu_e).read("modelDescription.xml").decode()
    assert '"estimator": "kalman"' in md
    with ControllerFMU(ctrl_fmu, setup.mpc, paper.tau_s) as c:  # without it, the noise reaches the commands
        u_raw = np.array([c.step(Y[j], res.ref[k]) for j, k in enumerate(idx)])
    assert np.max(np.abs(u_raw - u_fmu)) > 1e-3


def test_kalman_offset_free_loop_in_the_fmu_equals_the_python_loop(fmu_path, tmp_path):
    """heavy_windy_noisy: heavier plant, wind, measurement noise; Kalman filter of state and six
    disturbances, offset-free MPC on the augmented model, yaw frame, virtual input. The FMU
    (all of it in C) flies it as the Python loop does."""
    from cosim.build import run_scenario
    from cosim.scenario import load_scenario

    sc = dataclasses.replace(load_scenario("heavy_windy_noisy"), duration=25.0)
    tight = dataclasses.replace(sc, controller={**sc.controller, "solver": "daqp", "solver_options": TIGHT})
    setup = build_controller(sc, "parametrized", fmu_path)
    assert setup.estimator is not None and setup.controller is not setup.mpc and setup.mpc.n == 18
    ctrl = export_controller(sc, "parametrized", fmu_path, tmp_path / "QuadMPC_of.fmu", setup=setup)
    py = run_scenario(fmu_path, tight, "parametrized")
    fr = run_scenario_fmu(fmu_path, sc, controller_fmu=ctrl)
    assert py.completed and fr.completed and len(fr) == len(py) == 500
    assert np.max(np.abs(fr.u - py.u)) <= 1e-6
    assert np.max(np.abs(fr.x - py.x)) <= 1e-6
    md = zipfile.ZipFile(ctrl).read("modelDescription.xml").decode()
    assert '"estimator": "kalman"' in md and '"input_target": true' in md


def test_controller_fmu_whose_library_cannot_load_keeps_the_working_directory(
    ctrl_fmu, setup, paper, tmp_path, monkeypatch
):
    """fmpy changes into the FMU's binaries folder to load it and stays there when loading fails
    (a folder removed next): the caller's working directory must survive (issue 18, item 15)."""
    broken = tmp_path / "broken.fmu"
    with zipfile.ZipFile(ctrl_fmu) as src, zipfile.ZipFile(broken, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            dst.writestr(item, b"not a shared library" if item.filename.endswith(".so") else data)
    here = tmp_path / "here"
    here.mkdir()
    monkeypatch.chdir(here)
    with pytest.raises(ControllerFMUError, match="cannot instantiate"):
        ControllerFMU(broken, setup.mpc, paper.tau_s)
    assert Path.cwd() == here

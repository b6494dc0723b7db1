"""The exported closed loop at parity with the Python one (issue 20) and the controller FMU's
hardening (issue 18, items 12, 13, 20-22): the heavy_windy system (estimator, disturbances) in
libcosim and ecos against `quadmpc run --controller fmu`, the FMI 3.0 controller against the
FMI 2.0 pair, the sampling instants whatever the step, declared dependencies, implausible
measurements, failing QPs, foreign controller FMUs, FMU-state calls, the cache, and
LinearModel.from_fmu on an FMU that is not the quadrotor."""

from __future__ import annotations

import ctypes
import dataclasses
import multiprocessing
import shutil
import subprocess
import warnings
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import pytest

from controller.model import STATE_NAMES
from cosim.build import build_controller
from cosim.export import export_controller, export_system
from cosim.export.runtime import ControllerFMU, ControllerFMUError, run_scenario_fmu, run_system
from cosim.scenario import load_scenario


@pytest.fixture(scope="module")
def paper_short(paper):
    return dataclasses.replace(paper, duration=12.0)


@pytest.fixture(scope="module")
def paper_setup(fmu_path, paper):
    return build_controller(paper, "parametrized", fmu_path)


@pytest.fixture(scope="module")
def ctrl2(paper, fmu_path, paper_setup, tmp_path_factory):
    return export_controller(
        paper, "parametrized", fmu_path, tmp_path_factory.mktemp("c2") / "QuadMPC.fmu", setup=paper_setup
    )


def _outputs_declare_dependencies(md_xml: bytes) -> bool:
    root = ET.fromstring(md_xml)
    outs = root.findall("ModelStructure/Outputs/Unknown") or root.findall("ModelStructure/Output")
    return bool(outs) and all(o.get("dependencies") is not None for o in outs)


# ---------------------------------------------------------------- the system in other engines


def test_heavy_windy_system_in_libcosim_and_ecos_matches_the_fmu_loop(fmu_path, tmp_path):
    """Estimator, offset-free loop, wind and gust: the SSP's source FMU carries references and
    disturbances; libcosim and ecos reproduce our replay of its coupling to rounding, and the
    system flies within 0.03 m and 0.5 deg of `quadmpc run heavy_windy --controller fmu`."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    sc, M = load_scenario("heavy_windy"), 10
    ssp = export_system(sc, fmu_path, tmp_path / "System.ssp", steps_per_sample=M)
    with zipfile.ZipFile(ssp) as z:
        z.extractall(tmp_path / "sys")
        ssd = z.read("SystemStructure.ssd").decode()
    res = tmp_path / "sys" / "resources"
    assert {p.name for p in res.iterdir()} == {"Quadrotor.fmu", "QuadMPC.fmu", "QuadSignals.fmu"}
    for fmu in res.iterdir():  # every FMU declares its outputs' dependencies
        assert _outputs_declare_dependencies(zipfile.ZipFile(fmu).read("modelDescription.xml")), fmu.name
    assert '<oms:FixedStepMaster description="oms-ma" stepSize="0.005"' in ssd
    assert 'startElement="signals" startConnector="F_ext_x" endElement="plant"' in ssd
    assert 'startElement="signals" startConnector="z_ref" endElement="controller"' in ssd

    ours = run_system(fmu_path, res / "QuadMPC.fmu", sc, steps_per_sample=M)
    assert ours.completed and len(ours.x) == sc.n_steps
    log_output_level(CosimLogLevel.ERROR)
    ex = CosimExecution.from_ssp_file(str(tmp_path / "sys"), step_size=int(round(sc.tau_s / M * 1e9)))
    obs = CosimObserver.create_last_value()
    ex.add_observer(obs)
    p = ex.slave_index_from_instance_name("plant")
    vr = {v.name.decode(): v.reference for v in ex.slave_variables(p)}
    X = []
    for _ in range(sc.n_steps - 1):
        assert ex.step(M)
        X.append(obs.last_real_values(p, [vr[n] for n in STATE_NAMES]))
    d_libcosim = float(np.max(np.abs(np.array(X) - ours.x[1:])))
    print(f"libcosim vs our replay of the system: {d_libcosim:.2e}")
    assert d_libcosim <= 1e-9

    fmu_run = run_scenario_fmu(fmu_path, sc)
    assert fmu_run.completed
    d_pos = float(np.max(np.abs(ours.x[:, [0, 2, 4]] - fmu_run.x[:, [0, 2, 4]])))
    d_ang = float(np.degrees(np.max(np.abs(ours.x[:, [6, 8, 10]] - fmu_run.x[:, [6, 8, 10]]))))
    print(f"system vs --controller fmu: {d_pos:.4f} m, {d_ang:.4f} deg")
    assert d_pos <= 0.03 and d_ang <= 0.5
    assert np.max(np.abs(fmu_run.x[:, 0] - 5.0)[-100:]) < 0.05  # it is the flight: x holds its 5 m

    try:
        import ecospy  # its wheel's engine needs the TBB runtime (Debian: libtbb12; .ci/run installs it)
    except (ImportError, OSError) as exc:
        pytest.skip(f"ecos is not usable here: {exc}")
    ecospy.EcosLib.set_log_level("warn")
    sim = ecospy.EcosSimulation(ssp_path=str(ssp), step_size=sc.tau_s / M)
    sim.init(parameter_set="scenario")  # ecos applies a named parameter set only
    E = []
    for _ in range(sc.n_steps - 1):
        sim.step(M)
        E.append([sim.get_real(f"plant::{n}") for n in STATE_NAMES])
    sim.terminate()
    d_ecos = float(np.max(np.abs(np.array(E) - ours.x[1:])))
    print(f"ecos vs our replay of the system: {d_ecos:.2e}")
    assert d_ecos <= 1e-9


def test_every_packaged_scenario_exports_and_preview_flies_from_the_table(fmu_path, tmp_path, paper):
    from cosim.build import run_scenario
    from cosim.export import ExportError
    from cosim.scenario.files import packaged_scenarios as packaged_names

    for name in packaged_names():
        sc = load_scenario(name)
        if sc.prediction == "ltv":  # circle, eight, step30: no C side for it, said in one line
            with pytest.raises(ExportError, match="prediction = 'ltv': the controller FMU predicts with the hover"):
                export_system(sc, fmu_path, tmp_path / f"{name}.ssp")
            continue
        ssp = export_system(sc, fmu_path, tmp_path / f"{name}.ssp")
        assert zipfile.is_zipfile(ssp)
    # preview: the controller FMU previews its embedded references as the Python MPC does
    sc = dataclasses.replace(paper, duration=14.0, preview=True)
    tight = dataclasses.replace(
        sc, controller={**sc.controller, "solver": "daqp", "solver_options": {"primal_tol": 1e-12, "dual_tol": 1e-12}}
    )
    py, fr = run_scenario(fmu_path, tight, "parametrized"), run_scenario_fmu(fmu_path, sc)
    assert py.completed and fr.completed
    assert np.max(np.abs(fr.u - py.u)) <= 1e-6
    held = run_scenario(fmu_path, dataclasses.replace(tight, preview=False), "parametrized")
    assert np.max(np.abs(held.u - py.u)) > 1e-2  # the preview does change the commands


# ---------------------------------------------------------------- FMI 3.0


def test_fmi3_controller_validates_and_flies_like_the_fmi2_pair(fmu_path, paper_short, tmp_path):
    from fmpy.validation import validate_fmu

    from cosim.fmu import ensure_fmu

    c3 = export_controller(paper_short, "parametrized", fmu_path, tmp_path / "QuadMPC3.fmu", fmi_version=3)
    assert validate_fmu(str(c3)) == []
    md = zipfile.ZipFile(c3).read("modelDescription.xml")
    assert b'fmiVersion="3.0"' in md and _outputs_declare_dependencies(md)
    assert "sources/buildDescription.xml" in zipfile.ZipFile(c3).namelist()
    plant3 = ensure_fmu(fmi_version=3)
    assert _outputs_declare_dependencies(zipfile.ZipFile(plant3).read("modelDescription.xml"))
    r3 = run_scenario_fmu(plant3, paper_short, controller_fmu=c3)
    r2 = run_scenario_fmu(fmu_path, paper_short)
    assert r2.completed and r3.completed and len(r2) == len(r3) == paper_short.n_steps
    print(f"FMI 3 pair vs FMI 2 pair: commands {np.max(np.abs(r3.u - r2.u)):.2e}")
    assert np.max(np.abs(r3.u - r2.u)) <= 1e-9


# ---------------------------------------------------------------- sampling semantics


def _slave(fmu):
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(fmu))
    d = extract(str(fmu))
    s = FMU2Slave(guid=md.guid, unzipDirectory=d, modelIdentifier=md.coSimulation.modelIdentifier)
    s.instantiate(loggingOn=False)
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    s.exitInitializationMode()
    return s, {v.name: v.valueReference for v in md.modelVariables}, d


@pytest.mark.parametrize("h", [0.12, 0.03])
def test_samples_fall_at_k_tau_whatever_the_step(ctrl2, paper_setup, h):
    """doStep(t, h) computes every sample k tau_s in [t, t + h) on the inputs held since t: the
    outputs equal a reference instance stepped at tau_s and given, at each sample, the inputs
    the other held then (h = 0.12 spans 2-3 samples; 0.03 places samples between points)."""
    tau, rng = 0.05, np.random.default_rng(3)
    x_eq = paper_setup.lin.x_eq
    s, vr, d = _slave(ctrl2)
    r, _, d2 = _slave(ctrl2)
    ins = [vr[n] for n in STATE_NAMES] + [vr[n] for n in ("x_ref", "y_ref", "z_ref", "psi_ref")]
    outs = [vr[n] for n in ("omega1", "omega2", "omega3", "omega4")]
    try:
        t, k, ref_u, seen = 0.0, 0, r.getReal(outs), []
        for j in range(12):
            u_in = np.r_[x_eq + rng.normal(0, 0.05, 12), 1.0, 0.5, 10.0, 0.0]
            s.setReal(ins, list(u_in))
            t_next = round((j + 1) * h, 12)
            while k * tau < t_next - 1e-9 * tau:  # the samples this step holds its inputs over
                r.setReal(ins, list(u_in))
                r.doStep(k * tau, tau)
                ref_u = r.getReal(outs)
                seen.append(round(k * tau, 9))
                k += 1
            s.doStep(t, t_next - t)
            t = t_next
            assert s.getReal(outs) == ref_u  # bit for bit: the same samples on the same inputs
        assert seen == [round(i * tau, 9) for i in range(k)] and k == int(np.ceil(12 * h / tau - 1e-9))
    finally:
        for slave, dd in ((s, d), (r, d2)):
            slave.terminate()
            slave.freeInstance()
            shutil.rmtree(dd, ignore_errors=True)
    md = zipfile.ZipFile(ctrl2).read("modelDescription.xml").decode()
    assert "Samples at t0 + k tau_s exactly, whatever the communication step" in md


def test_fmu_compliance_checker_default_run(ctrl2, fmu_path):
    exe = shutil.which("fmuCheck.linux64") or (lambda p: p if Path(p).is_file() else None)(
        "/work/tools/bin/fmuCheck.linux64"
    )
    if not exe:
        pytest.skip("the FMI Compliance Checker (fmuCheck.linux64) is not installed")
    for fmu in (ctrl2, fmu_path):
        proc = subprocess.run([exe, str(fmu)], capture_output=True, text=True)
        log = proc.stderr + proc.stdout
        assert "\t0 Error(s)" in log and "FATAL" not in log, log[-800:]


# ---------------------------------------------------------------- hardening of the controller FMU


def test_implausible_measurements_are_refused_by_name(ctrl2, paper_setup, paper, fmu_path):
    from controller.measurement import ImplausibleMeasurement

    x = paper_setup.lin.x_eq.copy()
    for bad in (1e50, 1e9):
        with ControllerFMU(ctrl2, paper_setup.mpc, paper.tau_s) as c:
            c.step(x, [0.0, 0.0, 10.0, 0.0])
            y = x.copy()
            y[0] = bad
            with pytest.raises(ControllerFMUError, match=r"input x = 1e\+(50|09) m is implausible.*1e\+06 m"):
                c.step(y, [0.0, 0.0, 10.0, 0.0])
    # the Python loop: the filter and the MPC refuse it too, the estimate untouched
    est = build_controller(load_scenario("heavy_windy"), "parametrized", fmu_path).estimator
    est.reset(x)
    before = est.estimate
    y = x.copy()
    y[2] = 1e9
    with pytest.raises(ImplausibleMeasurement, match="y = 1e\\+09 m is implausible"):
        est.update(y, paper_setup.lin.u_eq)
    assert np.array_equal(est.estimate, before)
    y = x.copy()
    y[6] = 1e50
    with pytest.raises(ValueError, match="phi = 1e\\+50 rad is implausible"):
        paper_setup.mpc.step(y, [0.0, 0.0, 10.0, 0.0])
    paper_setup.mpc.reset()


def test_a_controller_that_cannot_solve_says_so(fmu_path, paper, tmp_path):
    """Hard angle limits and a start tilted 20 deg: no QP is feasible. The FMU's doStep warns at
    each such sample and errs once the previous plan is used up (horizon samples); both loops
    stop there and say why."""
    from cosim.build import run_scenario

    sc = dataclasses.replace(
        paper,
        duration=6.0,
        controller={**paper.controller, "soft_constraints": False},
        initial_state=np.r_[paper.initial_state[:6], np.radians(20.0), paper.initial_state[7:]],
        # 20 deg is beyond the default loss of control (3 x the 5 deg limit): not here
        loss_of_control=dataclasses.replace(paper.loss_of_control, tilt_multiple=10.0),
    )
    setup = build_controller(sc, "parametrized", fmu_path)
    fmu = export_controller(sc, "parametrized", fmu_path, tmp_path / "Hard.fmu", setup=setup)
    r = run_scenario_fmu(fmu_path, sc, controller_fmu=fmu)
    assert not r.completed and "no QP solved for 50 samples since t = 0" in r.stop_reason, r.stop_reason
    assert len(r) == 49 and set(r.status) == {"infeasible"}
    with ControllerFMU(fmu, setup.mpc, sc.tau_s) as c:
        c.step(r.x[0], r.ref[0])
        assert c.last.status == "infeasible"
        assert any(s == 1 and "the previous plan shifted by 1 samples is applied" in m for s, m in c.log)
    py = run_scenario(fmu_path, sc, "parametrized")
    assert not py.completed and py.stop_reason.startswith("controller failed at t = 2.45 s: no QP solved for 50")
    assert len(py) == 49


def test_fmu_state_calls_are_refused_and_the_instance_goes_on(ctrl2, paper_setup):
    s, vr, d = _slave(ctrl2)
    try:
        from fmpy.fmi2 import fmi2FMUstate

        state = fmi2FMUstate()
        f = s.dll["fmi2GetFMUstate"]
        f.argtypes, f.restype = [ctypes.c_void_p, ctypes.POINTER(fmi2FMUstate)], ctypes.c_int
        assert f(s.component, ctypes.byref(state)) == 3  # fmi2Error
        s.setReal([vr[n] for n in STATE_NAMES], list(paper_setup.lin.x_eq))
        s.doStep(0.0, 0.05)  # still usable: no Error state
        assert s.getInteger([vr["status"]]) == [1]
    finally:
        s.terminate()
        s.freeInstance()
        shutil.rmtree(d, ignore_errors=True)


def test_a_controller_fmu_from_another_scenario_is_refused(ctrl2, fmu_path, capsys, tmp_path):
    from cosim.cli import main

    yaw = dataclasses.replace(load_scenario("yaw"), duration=1.0)
    from cosim.export import ExportError

    with pytest.raises(ExportError, match="exported from scenario 'paper' with another control law"):
        run_scenario_fmu(fmu_path, yaw, controller_fmu=ctrl2)
    assert (
        main(
            [
                "run",
                "yaw",
                "--controller",
                "fmu",
                "--controller-fmu",
                str(ctrl2),
                "--fmu",
                str(fmu_path),
                "--out",
                str(tmp_path / "r"),
                "--no-figures",
                "-q",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "exported from scenario 'paper'" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def _export_into_cache(cache: str, q) -> None:
    import os

    os.environ["QUADMPC_CACHE"] = cache
    try:
        from cosim.export import cached_controller_fmu
        from cosim.fmu import ensure_fmu

        sc = dataclasses.replace(load_scenario("paper"), duration=1.0)
        f = ensure_fmu()
        p = cached_controller_fmu(sc, "parametrized", f, build_controller(sc, "parametrized", f))
        with zipfile.ZipFile(p) as z:
            q.put(z.testzip() is None)
    except BaseException as exc:  # noqa: BLE001 - reported to the parent
        q.put(f"{type(exc).__name__}: {exc}")


def test_controller_fmu_cache_rebuilds_a_broken_entry_and_builds_once_under_concurrency(
    fmu_path, tmp_path, monkeypatch
):
    from cosim.export import cached_controller_fmu

    cache = tmp_path / "cache"
    shutil.copy(fmu_path, tmp_path / "plant.fmu")
    ctx = multiprocessing.get_context("spawn")
    for _ in range(2):  # two processes export the same entry at once
        q = ctx.Queue()
        procs = [ctx.Process(target=_export_into_cache, args=(str(cache), q)) for _ in range(2)]
        for p in procs:
            p.start()
        results = [q.get(timeout=120) for _ in procs]
        for p in procs:
            p.join(60)
        assert results == [True, True], results
        assert not list(cache.glob("*.part")) and not list(cache.glob(".*.part"))
        for f in cache.glob("QuadMPC-*.fmu"):
            f.unlink()
    monkeypatch.setenv("QUADMPC_CACHE", str(cache))
    sc = dataclasses.replace(load_scenario("paper"), duration=1.0)
    setup = build_controller(sc, "parametrized", fmu_path)
    path = cached_controller_fmu(sc, "parametrized", fmu_path, setup)
    data = path.read_bytes()
    for broken in (data[: len(data) // 2], b"", b"not a zip"):
        path.write_bytes(broken)
        again = cached_controller_fmu(sc, "parametrized", fmu_path, setup)
        assert again == path and zipfile.ZipFile(again).testzip() is None
        with ControllerFMU(again, setup.mpc, sc.tau_s) as c:
            c.step(setup.lin.x_eq, [0.0, 0.0, 10.0, 0.0])
            assert c.last.status == "optimal"


# ---------------------------------------------------------------- LinearModel.from_fmu on another FMU


def _oscillator(tmp_path: Path, wrong: bool = False) -> Path:
    from cosim.fmu import fmi_headers_dir

    src = Path(__file__).parent / "fmus"
    d = tmp_path / ("wrong" if wrong else "right")
    (d / "binaries" / "linux64").mkdir(parents=True)
    cc = shutil.which("cc") or shutil.which("gcc")
    if not cc:
        pytest.skip("no C compiler")
    subprocess.run(
        [
            cc,
            "-std=c99",
            "-shared",
            "-fPIC",
            "-O1",
            f"-DWRONG_JACOBIAN={int(wrong)}",
            "-I",
            str(fmi_headers_dir()),
            str(src / "oscillator.c"),
            "-o",
            str(d / "binaries" / "linux64" / "Oscillator.so"),
        ],
        check=True,
    )
    fmu = tmp_path / f"Oscillator{'_wrong' if wrong else ''}.fmu"
    with zipfile.ZipFile(fmu, "w") as z:
        z.write(src / "oscillator.xml", "modelDescription.xml")
        z.write(d / "binaries" / "linux64" / "Oscillator.so", "binaries/linux64/Oscillator.so")
    return fmu


def test_from_fmu_defaults_come_from_the_fmu_and_its_derivatives_are_checked(tmp_path, fmu_path):
    from controller import LinearModel

    osc = _oscillator(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a right Jacobian passes without a warning
        lin = LinearModel.from_fmu(osc, 0.1)
        quad = LinearModel.from_fmu(fmu_path, 0.05)
    assert np.allclose(lin.x_eq, [1.0, 0.0]) and np.allclose(lin.u_eq, [2.0])  # F = k p at rest
    assert np.allclose(lin.Ac, [[0.0, 1.0], [-2.0, -0.5]]) and np.allclose(lin.Bc, [[0.0], [1.0]])
    assert lin.params is None and quad.B.shape == (12, 4)  # the quadrotor: its four rotors
    wrong = _oscillator(tmp_path, wrong=True)
    with pytest.warns(RuntimeWarning, match=r"differ from central finite differences .* by up to 0\.0(8|9|1)"):
        LinearModel.from_fmu(wrong, 0.1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        LinearModel.from_fmu(wrong, 0.1, check_derivatives=False)
    with pytest.raises(ValueError, match=r"trim = \(x_eq, u_eq\) must have 2 states \(p, v\) and 1 inputs"):
        LinearModel.from_fmu(osc, 0.1, trim=(np.zeros(3), np.zeros(1)))


def test_export_cli_options_are_checked(tmp_path, capsys, fmu_path):
    from cosim.cli import main

    for bad in ("0", "1001", "x"):
        with pytest.raises(SystemExit) as exc:
            main(["export-system", "paper", "--steps-per-sample", bad, "-o", str(tmp_path / "S.ssp")])
        assert exc.value.code == 2
        assert "--steps-per-sample" in capsys.readouterr().err
    assert (
        main(["export-system", "paper", "--fmi-version", "3", "--fmu", str(fmu_path), "-o", str(tmp_path / "S.ssp")])
        == 2
    )
    err = capsys.readouterr().err
    assert "is an FMI 2.0 FMU" in err and "Traceback" not in err
    assert main(["export-controller", "paper", "--fmi-version", "3", "-o", str(tmp_path / "Q3.fmu")]) == 0
    assert b'fmiVersion="3.0"' in zipfile.ZipFile(tmp_path / "Q3.fmu").read("modelDescription.xml")


def test_omsimulator_runs_the_system_like_our_replay(fmu_path, paper, tmp_path):
    """Where OMSimulator is installed (it is not on PyPI): it loads the SSP through its
    FixedStepMaster annotation and reproduces our replay of the coupling."""
    import csv
    import os

    exe = shutil.which("OMSimulator") or next(
        (p for p in ("/work/tools/opt/omsimulator/bin/OMSimulator",) if Path(p).is_file()), None
    )
    if not exe:
        pytest.skip("OMSimulator is not installed")
    sc = dataclasses.replace(load_scenario("heavy_windy"), duration=8.0)
    ssp = export_system(sc, fmu_path, tmp_path / "hw.ssp")
    env = {**os.environ, "LD_LIBRARY_PATH": str(Path(exe).parent.parent / "lib")}
    proc = subprocess.run(
        [exe, str(ssp), f"--stopTime={sc.duration}", "--resultFile=hw.csv"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0 and "warning:" not in out and "error:" not in out, out[-1500:]
    with open(tmp_path / "hw.csv") as f:
        rows = list(csv.reader(f))
    head, data = rows[0], np.array(rows[1:], dtype=float)
    cols = [head.index(f"{sc.name}.closed_loop.plant.{n}") for n in STATE_NAMES]
    last = {
        int(round(t / sc.tau_s)): r
        for t, r in zip(data[:, 0], data[:, cols])
        if abs(t / sc.tau_s - round(t / sc.tau_s)) < 1e-6 and round(t / sc.tau_s) < sc.n_steps
    }
    with zipfile.ZipFile(ssp) as z:
        z.extract("resources/QuadMPC.fmu", tmp_path)
    ours = run_system(fmu_path, tmp_path / "resources" / "QuadMPC.fmu", sc)
    k = sorted(last)
    d = float(np.max(np.abs(np.array([last[i] for i in k]) - ours.x[k])))
    print(f"OMSimulator vs our replay: {d:.2e} over {len(k)} samples")
    assert len(k) == sc.n_steps and d <= 1e-9

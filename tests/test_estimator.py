"""Issue 8: the disturbance estimator, offset-free MPC, the yaw frame, loss of control, and the
scenarios that show them on the real FMU (each flown once per session)."""

from __future__ import annotations

import json
import math
import textwrap

import numpy as np
import pytest

from controller import MPC, MPCConfig
from controller.estimator import EstimatorConfig, KalmanDisturbanceEstimator
from controller.offset_free import (
    AUGMENTED_NAMES,
    DISTURBANCE_STATES,
    LoopController,
    augment,
    from_virtual,
    input_target,
    to_virtual,
    virtual_limits,
    wrap_angle,
    yaw_frame,
)
from cosim import cli
from cosim.build import run_scenario
from cosim.figures import plot_results
from cosim.results import ESTIMATE_COLUMNS, read_csv, read_summary, write_results
from cosim.scenario import ScenarioError, load_scenario

HOLD = 15.0  # s: holds at least this long are checked over their last 2 s (issue 8)


@pytest.fixture(scope="module")
def lin(model):
    return model.discretize(0.05)


@pytest.fixture(scope="module")
def lin_a(lin):
    return augment(lin)


# ---------------------------------------------------------------- the linear pieces


def test_augmented_model_adds_constant_accelerations(lin, lin_a):
    n = 12
    assert lin_a.A.shape == (18, 18) and lin_a.B.shape == (18, 4) and len(AUGMENTED_NAMES) == 18
    assert np.array_equal(lin_a.A[:n, :n], lin.A) and np.array_equal(lin_a.B[:n], lin.B)
    assert np.array_equal(lin_a.A[n:, n:], np.eye(6)) and not lin_a.A[n:, :n].any()
    tau = lin.tau_s
    for j, i in enumerate(DISTURBANCE_STATES):  # a held acceleration a: v += a tau, p += a tau^2 / 2
        col = lin_a.A[:n, n + j]
        assert col[i] == pytest.approx(tau, rel=1e-12)
        assert col[i - 1] == pytest.approx(tau**2 / 2, rel=1e-12)


def test_input_target_is_an_exact_steady_state(lin_a):
    M = input_target(lin_a)
    rng = np.random.default_rng(0)
    n = 12
    A, B, Bd = lin_a.A[:n, :n], lin_a.B[:n], lin_a.A[:n, n:]
    for _ in range(3):
        d = rng.normal(size=6)
        du = M[:, n:] @ d
        # the steady state with the regulated outputs at 0: (A - I) x_s + B du + Bd d = 0
        x_s = np.linalg.lstsq(A - np.eye(n), -(B @ du + Bd @ d), rcond=None)[0]
        assert np.allclose((A - np.eye(n)) @ x_s + B @ du + Bd @ d, 0, atol=1e-10)
    assert not M[:, :n].any()
    # z_dd = -1 m/s^2 needs more collective thrust on all four rotors, nothing else
    du = M[:, n:] @ np.array([0, 0, -1.0, 0, 0, 0])
    assert np.all(du > 0) and np.ptp(du) < 1e-9


@pytest.mark.parametrize("d", [[0.3, -0.2, -1.5, 0.5, -0.4, 0.0], [0, 0, 0, 0, 0, 0.2]])
def test_kalman_filter_recovers_constant_disturbances(lin, lin_a, d):
    """Exact measurements of the linear model (psi stays 0, or x-y stay 0 while psi turns:
    the linear truth is the yaw-frame model only then)."""
    est = KalmanDisturbanceEstimator(lin)
    assert est.A.shape == (18, 18) and est.B.shape == (18, 4) and est.C.shape == (12, 18)
    assert est.L.shape == (18, 12) and np.max(np.abs(np.linalg.eigvals(est.A_L))) < 1
    d = np.array(d, dtype=float)
    s = np.concatenate([np.zeros(12), d])  # truth, deviations
    est.reset(lin.x_eq)
    u = lin.u_eq.copy()
    for _ in range(400):
        s = lin_a.A @ s
        est_x = est.update(lin.x_eq + s[:12], u)
    assert np.allclose(est_x[12:], d, atol=1e-6), est_x[12:]


def test_kalman_filter_estimates_turn_with_the_yaw(lin, lin_a):
    """Flown at psi = 0.8 rad, the same body-frame motion gives the inertial estimate turned by psi."""
    psi = 0.8
    c, s_ = math.cos(psi), math.sin(psi)
    est = KalmanDisturbanceEstimator(lin)
    d_body = np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])  # along the turned x axis
    s = np.concatenate([np.zeros(12), d_body])
    est.reset()
    for _ in range(400):
        s = lin_a.A @ s
        y = lin.x_eq + s[:12]
        y[10] += psi
        for i, j in ((0, 2), (1, 3)):
            y[i], y[j] = c * s[i] - s_ * s[j], s_ * s[i] + c * s[j]
        xh = est.update(y, lin.u_eq)
    assert xh[12:14] == pytest.approx([0.3 * c, 0.3 * s_], abs=1e-6)


def test_yaw_frame_is_a_rotation_and_wraps_the_short_way():
    x = np.zeros(18)
    x[[0, 1, 2, 3, 10, 12, 13]] = [3.0, 1.0, -4.0, 0.5, 3.1, 0.2, -0.1]
    r = np.array([5.0, 2.0, 10.0, -3.1])
    xr, rr = yaw_frame(x, r, 3.1)
    e, er = np.hypot(x[0] - r[0], x[2] - r[1]), np.hypot(xr[0] - rr[0], xr[2] - rr[1])
    assert er == pytest.approx(e, rel=1e-12)
    assert np.hypot(xr[12], xr[13]) == pytest.approx(np.hypot(0.2, -0.1))
    assert rr[3] - xr[10] == pytest.approx(2 * math.pi - 6.2)  # 0.083 rad, not -6.2
    assert wrap_angle(6.2) == pytest.approx(6.2 - 2 * math.pi)
    # a preview reference turns row by row, the input untouched (pure function)
    rN = np.tile(r, (5, 1))
    _, rrN = yaw_frame(x, rN, 3.1)
    assert np.allclose(rrN, rr) and r[3] == -3.1


def test_virtual_input_makes_thrust_exactly_affine(model):
    p = model.params
    h = p.omega_hover
    omega = np.array([0.0, 120.0, h, 249.0])
    nu = to_virtual(omega, h)
    assert np.allclose(from_virtual(nu, h), omega, atol=1e-9) and to_virtual(h, h) == pytest.approx(h)
    # b omega^2 = b omega_h^2 + 2 b omega_h (nu - omega_h): the hover slope, exactly, at any speed
    assert np.allclose(p.b * omega**2, p.b * h**2 + 2 * p.b * h * (nu - h), rtol=1e-12)
    lo, hi, dlo, dhi = virtual_limits(0.0, 250.0, -22.7, 12.8, h)
    assert from_virtual(lo, h) == pytest.approx(0.0, abs=1e-6) and from_virtual(hi, h) == pytest.approx(250.0)
    assert dlo < 0 < dhi and abs(dlo) < 22.7


@pytest.mark.parametrize("kind", ["full", "parametrized"])
def test_offset_free_mpc_leaves_no_offset_on_the_linear_model(lin_a, kind):
    from controller.basis import ExponentialBasis

    cfg = MPCConfig(parametrization=None if kind == "full" else ExponentialBasis())
    M = input_target(lin_a)
    # yaw=False: the linear truth here is the psi = 0 model (the yaw frame is tested on the FMU)
    ctl = LoopController(MPC(lin_a, cfg, u_target=M), yaw=False, input_offset=None if kind == "full" else M)
    d = np.array([0.2, -0.15, -1.0, 0.3, -0.2, 0.1])
    x = lin_a.x_eq.copy()
    x[12:] = d
    ref = np.array([1.0, -1.0, 10.5, 0.3])
    for _ in range(1000):  # the yaw settles slowest (its torque is small)
        u = ctl.step(x, ref)
        x = lin_a.x_eq + lin_a.A @ (x - lin_a.x_eq) + lin_a.B @ (u - lin_a.u_eq)
    assert np.abs(x[[0, 2, 4]] - ref[:3]).max() < 1e-4 and abs(x[10] - 0.3) < 1e-4


def test_estimator_config_is_validated():
    with pytest.raises(ValueError, match="disturbance_std"):
        EstimatorConfig(disturbance_std=(0.1,) * 4).validated()
    with pytest.raises(ValueError, match="measurement_std"):
        EstimatorConfig(measurement_std=(0.0,) * 12).validated()


# ---------------------------------------------------------------- closed loop on the FMU


def _fly(fmu_path, name):
    sc = load_scenario(name)
    return sc, {k: run_scenario(fmu_path, sc, k) for k in ("full", "parametrized")}


@pytest.fixture(scope="module")
def heavy_windy(fmu_path):
    return _fly(fmu_path, "heavy_windy")


@pytest.fixture(scope="module")
def heavy_windy_noisy(fmu_path):
    return _fly(fmu_path, "heavy_windy_noisy")


@pytest.mark.parametrize("kind", ["full", "parametrized"])
def test_c_loop_equals_the_python_reference(heavy_windy, fmu_path, kind):
    """The filter update and the offset-free wrapper run in C (ctrl_src/loop.c): on the heavy,
    windy flight's measurements (mass error, wind, gust, yaw frame, virtual input) they give the
    Python reference's estimates and commands to round-off."""
    from cosim.build import build_controller

    sc, runs = heavy_windy
    r = runs[kind]
    a, b = build_controller(sc, kind, fmu_path), build_controller(sc, kind, fmu_path)
    n = a.mpc.n
    a.estimator.reset(r.x[0])
    b.estimator.reset(r.x[0])
    worst_x = worst_u = 0.0
    clipped = 0
    for k in range(1, len(r)):
        xa = a.estimator.update(r.x[k], r.u[k - 1])
        xb = b.estimator.update_python(r.x[k], r.u[k - 1])
        worst_x = max(worst_x, float(np.max(np.abs(xa - xb) / (1.0 + np.abs(xb)))))
        ua = a.controller.step(xa[:n], r.ref[k])
        ub = b.controller.step_python(xa[:n], r.ref[k])  # the same state into both wrappers
        worst_u = max(worst_u, float(np.max(np.abs(ua - ub))))
        clipped += int(a.mpc.last.fallback)
    assert worst_x <= 1e-12 and worst_u <= 1e-9
    assert abs(xa[14]) > 0.5 and clipped == 0  # the 20 % heavier plant shows as d_z_dd [m/s^2]


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the no-compiler fallbacks say so
def test_without_a_compiler_the_loop_runs_its_python_steps(fmu_path, tmp_path, monkeypatch, capsys):
    """The C filter and wrapper are a speed-up: where loop.c cannot be built (no compiler), a DAQP run
    with the Kalman filter, offset-free MPC and yaw frame flies on `update_python` / `step_python`
    and writes the flight of the C loop (commands and estimates to round-off)."""
    from controller import loop_native

    f = tmp_path / "s.toml"
    f.write_text(
        "[scenario]\nduration = 1.5\n[reference.x]\nsteps = [[0.2, 1.0]]\n[reference.psi]\n"
        "steps = [[0.5, 0.6]]\n[controller]\nhorizon = 10\n"
    )
    args = ["run", str(f), "--solver", "daqp", "--fmu", str(fmu_path), "--no-figures", "--quiet"]
    assert cli.main([*args, "--out", str(tmp_path / "c")]) == 0
    monkeypatch.setenv("QUADMPC_CACHE", str(tmp_path / "empty"))
    monkeypatch.setenv("PATH", str(tmp_path))  # no cc, no gcc
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setattr(loop_native, "_lib", None)
    from controller import native

    monkeypatch.setattr(native, "_said", set())
    with pytest.warns(RuntimeWarning, match="runs its Python (update|step)"):  # said once each
        assert cli.main([*args, "--out", str(tmp_path / "py")]) == 0
    capsys.readouterr()
    assert not list((tmp_path / "empty").glob("libquadmpc_loop*.so"))
    for kind in ("full", "parametrized"):
        a, b = read_csv(tmp_path / "c" / f"{kind}.csv"), read_csv(tmp_path / "py" / f"{kind}.csv")
        # turning towards psi = 0.6 rad (the full MPC's input-rate weight turns it more gently: 0.046 rad)
        assert len(a) == len(b) == 30 and a["psi"][-1] > 0.03
        u = [f"omega{i}" for i in range(1, 5)]
        est = [c.partition(" [")[0] for c in ESTIMATE_COLUMNS]
        assert max(np.max(np.abs(a[c] - b[c])) for c in u) < 1e-8
        assert max(np.max(np.abs(a[c] - b[c])) for c in est) < 1e-9
    # solver "auto" (the default) picks native for the parametrized MPC: here it says once that it
    # flies on daqp instead, and does
    monkeypatch.setattr(native, "_said", set())
    with pytest.warns(RuntimeWarning, match='solver = "auto": the parametrized MPC runs on daqp.*C compiler'):
        assert cli.main([*args[:2], "--controller", "parametrized", *args[4:], "--out", str(tmp_path / "auto")]) == 0
    assert read_summary(tmp_path / "auto")["controllers"]["parametrized"]["solver"] == "daqp"


def test_the_c_steps_refuse_sizes_their_buffers_do_not_hold():
    """KalmanStep / LoopStep hand addresses to C code that indexes by the sizes and pairs given:
    an index pair outside the state, more measurements than states, or a yaw frame without psi or
    four references is a ValueError here, not a read or write past an array there."""
    from controller.loop_native import KalmanStep, LoopStep

    W, x_eq, u_eq = np.zeros((18, 18 + 4 + 12)), np.zeros(18), np.zeros(4)
    KalmanStep(W, x_eq, u_eq, 12, [0, 2, 1, 3, 12, 13], 10, None)  # the estimator's own
    for pairs, n_y, yaw in (([0, 2, 12, 18], 12, 10), ([0, 2, 1], 12, 10), ([13, 2], 12, 10), ([0, 2], 12, 12)):
        with pytest.raises(ValueError, match="KalmanStep"):
            KalmanStep(W, x_eq, u_eq, n_y, pairs, yaw, None)
    with pytest.raises(ValueError, match="KalmanStep"):
        KalmanStep(np.zeros((10, 10 + 4 + 12)), np.zeros(10), u_eq, 12, [0, 2], 10, None)
    LoopStep(18, 4, True, [0, 2, 1, 3, 12, 13], np.zeros((4, 6)), np.zeros(4), np.zeros(4), 14)
    for kw in (
        dict(pairs=[0, 12]),
        dict(pairs=[0, 2], n=10),
        dict(pairs=[0, 2], n_ref=3),
        dict(pairs=[0, 2], Md=np.zeros((4, 20))),
        dict(pairs=[0, 2], t_lo=np.zeros(3)),
        dict(pairs=[0, 2], scaled_from=-1),
    ):
        args = dict(n=12, n_u=4, yaw=True, Md=np.zeros((4, 6)), t_lo=np.zeros(4), t_hi=np.zeros(4), scaled_from=6)
        args.update(kw)
        with pytest.raises(ValueError, match="LoopStep"):
            LoopStep(**args)


def _hold_windows(sc):
    """(start, end, channel index) of each per-channel hold of at least HOLD seconds."""
    t = sc.times()
    ref = sc.reference_array(t)
    out = []
    for j in range(3):
        change = np.r_[True, ref[1:, j] != ref[:-1, j]]
        starts = list(np.flatnonzero(change)) + [len(t)]
        for a, b in zip(starts[:-1], starts[1:]):
            t1 = t[b - 1] + sc.tau_s if b == len(t) else t[b]
            if t1 - t[a] >= HOLD - 1e-9:
                out.append((t1 - 2.0, t1, j))
    return out


def _max_hold_error(sc, r):
    worst = 0.0
    for a, b, j in _hold_windows(sc):
        sel = (r.t >= a - 1e-9) & (r.t < b)
        worst = max(worst, float(np.abs(r.x[sel, 2 * j] - r.ref[sel, j]).max()))
    return worst


@pytest.mark.parametrize("kind", ["full", "parametrized"])
def test_heavy_windy_has_no_offset_once_settled(heavy_windy, kind):
    sc, runs = heavy_windy
    r = runs[kind]
    assert r.completed and len(r) == 1000
    assert len(_hold_windows(sc)) == 5  # x from 15 s, y before and after 20 s, z before 25 s and after 30 s
    err = _max_hold_error(sc, r)
    print(f"{kind}: worst |error| in the last 2 s of the holds {err:.4f} m")
    assert err <= 0.02
    assert np.degrees(np.abs(r.x[:, [6, 8]])).max() <= 5.05
    # without the disturbance model z sat 4.3 m low (issue 8): the estimate carries the extra weight
    assert r.estimate[-1, 14] < -1.0 and r.estimate[-1, 12] == pytest.approx(0.3 / 0.5832, rel=0.05)


@pytest.mark.parametrize("kind", ["full", "parametrized"])
def test_heavy_windy_with_measurement_noise(heavy_windy_noisy, kind):
    sc, runs = heavy_windy_noisy
    r = runs[kind]
    assert sc.measurement_std[0] == 0.01 and r.completed
    err = _max_hold_error(sc, r)
    ang = np.degrees(np.abs(r.x[:, [6, 8]])).max()
    print(f"{kind}: with noise worst hold error {err:.4f} m, max angle {ang:.3f} deg")
    assert err <= 0.05 and ang <= 5.15


def test_results_carry_estimates_per_hold_errors_and_the_disturbance_figure(heavy_windy, tmp_path):
    _, runs = heavy_windy
    summary = write_results(list(runs.values()), tmp_path)
    tab = read_csv(tmp_path / "parametrized.csv")
    assert tab.units["d_z_dd_hat"] == "m/s^2" and tab.units["psi_hat"] == "rad"
    assert np.allclose(tab["d_x_dd_hat"], runs["parametrized"].estimate[:, 12])
    s = summary["controllers"]["parametrized"]
    last = s["holds"][-1]
    assert (last["start"], last["end"]) == (30.0, 50.0)
    assert max(last["max_abs_error"][c] for c in ("x", "y", "z")) < 0.02
    assert set(s["final_disturbance_estimate"]) == {c.partition("_hat")[0] for c in ESTIMATE_COLUMNS[12:]}
    files = plot_results(tmp_path)
    assert tmp_path / "fig6_disturbances.png" in files and (tmp_path / "fig6_disturbances.png").stat().st_size > 10_000


def test_yaw_then_x_step_settles_in_both_controllers(fmu_path):
    sc, runs = _fly(fmu_path, "yaw")
    for kind, r in runs.items():
        late = r.t >= 25.0  # 10 s after the x step at 15 s
        print(
            f"{kind}: from 25 s max |y| {np.abs(r.x[late, 2]).max():.4f} m, |x - 5| "
            f"{np.abs(r.x[late, 0] - 5).max():.4f} m"
        )
        assert np.abs(r.x[late, 2]).max() <= 0.02, kind
        assert np.abs(r.x[late, 0] - 5).max() <= 0.02, kind
        assert abs(r.x[-1, 10] - 0.5) < 0.01
        # no growing oscillation: the y swing in the last 5 s is below the one 5 s earlier
        mid = (r.t >= 20.0) & (r.t < 25.0)
        assert np.ptp(r.x[late, 2]) <= np.ptp(r.x[mid, 2]) + 1e-4, kind


def _write(tmp_path, name, body):
    f = tmp_path / f"{name}.toml"
    f.write_text(textwrap.dedent(body))
    return f


def test_psi_reference_across_pi_turns_the_short_way(fmu_path, tmp_path):
    f = _write(
        tmp_path,
        "wrap",
        """
        [scenario]
        duration = 10.0
        [initial_state]
        psi = 3.1
        [reference.psi]
        initial = 3.1
        steps = [[1.0, -3.1]]
        """,
    )
    r = run_scenario(fmu_path, load_scenario(f), "parametrized")
    turned = np.abs(r.x[:, 10] - 3.1).max()
    print(f"psi reference 3.1 -> -3.1 rad: the vehicle turned {turned:.3f} rad")
    assert r.completed and turned <= 0.2, turned
    # ends at -3.1 rad, the same heading as 3.18 (settled: 0.0025 rad at 10 s; without the terminal
    # cost the yaw swings through the target, 0.009 rad at 6 s, 0.021 at 8 s, 0.013 at 10 s)
    assert abs(wrap_angle(r.x[-1, 10] + 3.1)) < 0.01


def test_paper_scenario_has_no_estimator_and_no_back_off(paper_runs, model):
    from controller import rotor_rate_limits

    r = paper_runs["parametrized"]
    assert r.estimate is None and r.config["estimator"] == "none" and not r.config["offset_free"]
    assert not r.config["virtual_input"] and not r.config["yaw_frame"]  # the paper's loop as it was
    f = paper_runs["full"]
    assert f.config["virtual_input"] and f.config["angle_backoff_deg"] == 0.0
    assert np.degrees(np.abs(f.x[:, [6, 8]])).max() <= 5.05
    du = np.diff(f.u, axis=0)  # the rotor's own rate limits hold in omega
    lo, hi = rotor_rate_limits(model.params, 0.05)
    assert lo <= du.min() and du.max() <= hi, (du.min(), du.max(), lo, hi)


def test_loss_of_control_stops_the_run_and_says_why(fmu_path, tmp_path, capsys):
    f = _write(
        tmp_path,
        "lost",
        """
        [scenario]
        duration = 10.0
        [loss_of_control]
        attitude_deg = 3.0
        [reference.x]
        steps = [[1.0, 10.0]]
        """,
    )
    out = tmp_path / "out"
    assert cli.main(["run", str(f), "--controller", "parametrized", "--out", str(out), "--quiet", "--no-figures"]) != 0
    assert "loss of control" in capsys.readouterr().err
    s = read_summary(out)["controllers"]["parametrized"]
    assert s["completed"] is False and "attitude" in s["stop_reason"] and "3 deg envelope" in s["stop_reason"]
    assert 1.0 < s["stop_time"] < 5.0 and s["max_abs_theta_deg"] <= 3.0


def test_diverging_position_error_is_a_loss_of_control(fmu_path, tmp_path):
    f = _write(
        tmp_path,
        "far",
        """
        [scenario]
        duration = 4.0
        [loss_of_control]
        position_error_m = 2.0
        [reference.x]
        steps = [[1.0, 3.0]]
        """,
    )
    r = run_scenario(fmu_path, load_scenario(f), "parametrized")
    assert not r.completed and "position error 3.00 m beyond 2 m" in r.stop_reason and r.stop_time == 1.0


@pytest.mark.parametrize(
    "body,match",
    [
        ("[estimator]\nkind = 'ekf'\n", r"estimator\.kind: = 'ekf': allowed kalman, none"),
        ("[estimator]\nkind = 'none'\n[controller]\noffset_free = true\n", r"controller\.offset_free: .*kalman"),
        ("[estimator]\ndisturbance_std = [0.1, 0.1]\n", r"estimator\.disturbance_std: must be an array of 6"),
        ("[measurement]\nx_std = -0.1\n", r"measurement\.x_std: = -0.1 is out of range"),
        ("[measurement]\nspeed_std = 0.1\n", r"measurement\.speed_std: unknown key"),
        ("[loss_of_control]\nattitude_deg = 95.0\n", r"loss_of_control\.attitude_deg: = 95.0 is out of range"),
    ],
)
def test_bad_estimator_measurement_and_loss_sections(tmp_path, body, match):
    f = tmp_path / "bad.toml"
    f.write_text("[scenario]\nduration = 2.0\n" + body)
    with pytest.raises(ScenarioError, match=match):
        load_scenario(f)


def test_random_flights_short(fmu_path, capsys, tmp_path):
    out = tmp_path / "rob.json"
    rc = cli.main(
        [
            "robustness",
            "--flights",
            "8",
            "--duration",
            "4",
            "--seed",
            "3",
            "--out",
            str(out),
            "--quiet",
            "--no-airframes",
        ]
    )
    text = capsys.readouterr().out
    counts = json.loads(out.read_text())["counts"]
    print(text)
    assert rc == 0 and counts["flights"] == 8
    assert counts["exceptions"] == 0 and counts["nan"] == 0 and counts["losses_of_control_unreported"] == 0
    assert "worst steady-state error" in text and "beyond m g tan(5 deg)" in text

"""prediction = "ltv": the flatness feed-forward, the relinearised discrete model, the real-time
iteration against an independent IPOPT solution, and short flights on the plant FMU."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from controller import ExponentialBasis, MPCConfig, QuadrotorModel
from controller.flatness import Flatness
from controller.ltv import LTVMPC, FeedforwardWindow
from controller.ltv_model import DiscreteModel, dynamics, parameter_vector
from controller.offset_free import DISTURBANCE_STATES

TAU = 0.05


def circle_jets(t, R=5.0, period=7.0, z0=10.0, psi_amp=0.0):
    """(n, 4, 5): a horizontal circle about (-R, 0, z0) (starting at the origin) and psi = psi_amp sin(t/2)."""
    w = 2 * np.pi / period
    t = np.asarray(t, float)
    J = np.zeros((t.size, 4, 5))
    for k in range(5):
        J[:, 0, k] = R * w**k * np.cos(w * t + k * np.pi / 2)
        J[:, 1, k] = R * w**k * np.sin(w * t + k * np.pi / 2)
        J[:, 3, k] = psi_amp * 0.5**k * np.sin(0.5 * t + k * np.pi / 2)
    J[:, 0, 0] -= R
    J[:, 2, 0] = z0
    return J


def eight_jets(t, ax=5.0, ay=2.5, az=2.0, period=10.0, z0=10.0):
    """(n, 4, 5): the issue's figure-eight x = 5 sin(wt), y = 2.5 sin(2wt), z = 10 + 2 sin(wt), period 10 s."""
    w = 2 * np.pi / period
    t = np.asarray(t, float)
    J = np.zeros((t.size, 4, 5))
    for k in range(5):
        J[:, 0, k] = ax * w**k * np.sin(w * t + k * np.pi / 2)
        J[:, 1, k] = ay * (2 * w) ** k * np.sin(2 * w * t + k * np.pi / 2)
        J[:, 2, k] = az * w**k * np.sin(w * t + k * np.pi / 2)
    J[:, 2, 0] += z0
    return J


@pytest.fixture(scope="module")
def drag_model(model):
    return QuadrotorModel(replace(model.params, A_x=5.567e-4, A_y=5.567e-4, A_z=6.354e-4))


@pytest.mark.parametrize("jets", [circle_jets, eight_jets])
@pytest.mark.parametrize("with_drag", [False, True])
def test_flatness_feedforward_flies_the_reference_exactly(model, drag_model, jets, with_drag):
    """f(x_ff, u_ff) + B_d d equals the feed-forward states' time derivative along the reference
    (residual ~1e-12), and that derivative is the states' own (central differences in time)."""
    mdl = drag_model if with_drag else model
    fl = Flatness(mdl.params)
    t = np.linspace(0.0, 10.0, 41)
    J = jets(t) if jets is eight_jets else jets(t, psi_amp=0.6)
    d = np.array([0.1, -0.2, 0.3, 0.5, -0.4, 0.2])
    for dist in (None, d):
        ff = fl(J, dist)
        f = mdl.derivatives(ff.x, ff.u)
        if dist is not None:
            f[:, list(DISTURBANCE_STATES)] += dist
        assert np.max(np.abs(f - ff.xdot)) < 1e-9
        assert np.degrees(np.max(np.abs(ff.x[:, [6, 8]]))) > (20 if jets is eight_jets else 5)  # not a hover
    h = 1e-5
    tp = J if jets is eight_jets else None
    a = fl(jets(t + h) if tp is not None else jets(t + h, psi_amp=0.6))
    b = fl(jets(t - h) if tp is not None else jets(t - h, psi_amp=0.6))
    assert np.max(np.abs((a.x - b.x) / (2 * h) - fl(J).xdot)) < 1e-6


def test_flatness_disturbance_sensitivities_match_finite_differences(model):
    fl = Flatness(model.params)
    J = eight_jets(np.linspace(0, 10, 11))
    d = np.array([0.1, -0.2, 0.3, 0.5, -0.4, 0.2])
    ff = fl(J, d, sensitivities=True)
    for j in range(6):
        e = np.zeros(6)
        e[j] = 1e-6
        a, b = fl(J, d + e), fl(J, d - e)
        assert np.allclose((a.u - b.u) / 2e-6, ff.du_dd[:, :, j], atol=1e-5)
        assert np.allclose((a.x - b.x) / 2e-6, ff.dx_dd[:, :, j], atol=1e-7)


def test_flatness_refuses_a_reference_beyond_the_rotors(model):
    fl = Flatness(model.params)
    J = circle_jets(np.linspace(0, 1, 5), R=5.0, period=1.0)  # 197 m/s^2: far beyond the thrust
    with pytest.raises(ValueError, match="cannot be flown at t = 0 s"):
        fl(J).check(model.params, np.linspace(0, 1, 5))


def test_newton_euler_prediction_model_equals_the_euler_lagrange_model(model, drag_model):
    """ltv_model.dynamics (the plant's form) and QuadrotorModel.f (Euler-Lagrange) are the same eq. (1)."""
    import casadi as ca

    rng = np.random.default_rng(3)
    for mdl in (model, drag_model):
        p = parameter_vector(mdl.params)
        for _ in range(20):
            x = rng.normal(size=12) * 0.6
            u = 200 + 20 * rng.normal(size=4)
            d = rng.normal(size=6)
            f_ne = np.asarray(ca.evalf(dynamics(ca.DM(x), ca.DM(u), ca.DM(d), ca.DM(p)))).ravel()
            f_el = mdl.derivatives(x, u)
            f_el[list(DISTURBANCE_STATES)] += d
            assert np.allclose(f_ne, f_el, rtol=0, atol=1e-11 * max(1.0, np.abs(f_el).max()))


def test_discrete_jacobians_equal_finite_differences_and_the_compiled_ones(model, fmu_path):
    """A_i, B_i along a rollout: the CasADi functions against central differences of F, and the C
    library (ctrl_src/ltv_model.c, hand-written) against the CasADi functions; F itself against the
    plant FMU."""
    from controller.ltv_native import CompiledLinearisation
    from cosim.fmu import Plant

    dm = DiscreteModel(model, TAU)
    rng = np.random.default_rng(1)
    N = 6
    x0 = np.r_[0, 0.5, 0, -0.3, 10, 0.1, 0.2, 0.8, -0.1, -0.6, 0.3, 0.4]
    U = 200 + 8 * rng.normal(size=(N, 4))
    d = 0.1 * rng.normal(size=6)
    X = np.vstack([x0, dm.rollout(x0, U, d)])
    _, A, B = dm.jacobians(X[:-1], U, d)
    h = 1e-6
    for i in (0, N - 1):
        for j in range(12):
            e = np.zeros(12)
            e[j] = h
            fd = (dm.step(X[i] + e, U[i], d) - dm.step(X[i] - e, U[i], d)) / (2 * h)
            assert np.allclose(fd, A[i][:, j], atol=1e-7)
        for j in range(4):
            e = np.zeros(4)
            e[j] = h * 100
            fd = (dm.step(X[i], U[i] + e, d) - dm.step(X[i], U[i] - e, d)) / (200 * h)
            assert np.allclose(fd, B[i][:, j], atol=1e-8)
    c = CompiledLinearisation(N, dm.p, TAU, dm.substeps, 3)
    assert c.linearise(X[:-1], U, d) == 0
    assert np.allclose(c.Fx, X[1:], atol=1e-12) and np.allclose(c.A, A, atol=1e-12) and np.allclose(c.B, B, atol=1e-12)
    E = rng.normal(size=(N, 4, 3))
    g0, defect = rng.normal(size=12), rng.normal(size=(N, 12))
    g, ref = np.zeros((12, 3)), []
    g[:, 0] = g0
    for i in range(N):
        g = A[i] @ g + B[i] @ E[i]
        g[:, 0] += defect[i]
        ref.append(g)
    assert np.allclose(c.propagate(E, g0, defect), np.array(ref), atol=1e-12)
    # the full MPC's block-triangular prediction and its O(N^2) condensed cost against dense products
    cf = CompiledLinearisation(N, dm.p, TAU, dm.substeps, None)
    cf.linearise(X[:-1], U, d)
    du = rng.normal(size=(N, 4))
    G = cf.propagate_full(du, g0, defect).copy()
    Psi = np.zeros((N, 12, 4 * N))
    for i in range(N):
        Psi[i] = (A[i] @ Psi[i - 1] if i else 0) + np.eye(12)[:, :12] @ np.zeros((12, 4 * N))
        Psi[i][:, 4 * i : 4 * i + 4] = B[i]
    assert np.allclose(G[:, :, 1:], Psi, atol=1e-12)
    W = np.diag(rng.uniform(0, 2, 12))
    P = rng.normal(size=(12, 12))
    P = P @ P.T
    q = rng.normal(size=(N, 12))
    H, f = cf.condense_full(W, P, q)
    Wi = [W] * (N - 1) + [W + P]
    H_ref = sum(Psi[i].T @ Wi[i] @ Psi[i] for i in range(N))
    f_ref = sum(Psi[i].T @ q[i] for i in range(N))
    assert np.allclose(H, H_ref, atol=1e-10) and np.allclose(f, f_ref, atol=1e-10)
    # one sample of F against the plant's own RK4 at 1 ms (no disturbance)
    with Plant(fmu_path, initial_state=x0) as plant:
        plant.step_to(U[0], TAU)
        assert np.max(np.abs(plant.state() - dm.step(x0, U[0]))) < 1e-4


@pytest.fixture(scope="module")
def eight_ff(model):
    return Flatness(model.params)


@pytest.mark.parametrize("kind", ["full", "parametrized"])
@pytest.mark.parametrize("terminal", [False, True])
def test_real_time_iteration_converges_to_the_ipopt_solution(model, eight_ff, kind, terminal):
    """On fixed states along the figure-eight (perturbed; and one with a 6 m jump of the reference
    where the angle box and the rate limits bind), the RTI repeated at the same state lands on
    the nonlinear MPC's solution by IPOPT (same cost, constraints and discrete model, multiple
    shooting) within 1e-6 rad/s; one RTI step's first move is printed beside it. The parametrized
    MPC both ways: its Python step on DAQP and its C step (solver = "native", whose real-time step
    takes the sample's midpoint partials; solve_converged is exact)."""
    from controller.nmpc import ipopt_plan

    N = 20
    cfg = MPCConfig(
        horizon=N,
        angle_limit_deg=30.0,
        solver="daqp",
        terminal_cost=terminal,
        parametrization=ExponentialBasis() if kind == "parametrized" else None,
    )
    lin = model.discretize(TAU)
    mpc = LTVMPC(model, lin, cfg)
    native = LTVMPC(model, lin, replace(cfg, solver="native")) if kind == "parametrized" else None
    for k0, pert, jump in (
        (10, np.r_[0.3, 0, -0.2, 0.5, 0.1, 0, 0.05, 0, -0.05, 0.2, 0.1, 0], 0.0),
        (40, np.zeros(12), 6.0),
    ):
        t = (k0 + np.arange(N + 1)) * TAU
        J = eight_jets(t)
        ff = eight_ff(J)
        w = FeedforwardWindow(ff.x, ff.u[:N])
        r = J[1:, :, 0] + np.array([jump, 0, 0, 0])
        x0, u_prev = ff.x[0] + pert, ff.u[0]
        mpc.reset()
        u_one = mpc.step(x0, r, u_prev=u_prev, feedforward=w)
        mpc.reset()
        plan, its = mpc.solve_converged(x0, r, u_prev=u_prev, feedforward=w, tol=1e-11, max_iter=60)
        u_t, x_t = mpc.targets(w, np.zeros(6))
        ref = ipopt_plan(mpc, x0, r, u_t, x_t, u_prev)
        gap = float(np.max(np.abs(plan[0] - ref[0])))
        print(
            f"{kind} terminal={terminal} k0={k0}: converged RTI ({its} QPs) - IPOPT first move {gap:.2e} rad/s; "
            f"one RTI step {np.max(np.abs(u_one - ref[0])):.3g} rad/s"
        )
        assert gap < 1e-6
        if native is not None:
            native.reset()
            u_one = native.step(x0, r, u_prev=u_prev, feedforward=w)
            native.reset()
            plan, its = native.solve_converged(x0, r, u_prev=u_prev, feedforward=w, tol=1e-11, max_iter=60)
            gap = float(np.max(np.abs(plan[0] - ref[0])))
            print(
                f"  native: converged ({its} QPs) - IPOPT {gap:.2e} rad/s; one RTI step (midpoint partials) "
                f"{np.max(np.abs(u_one - ref[0])):.3g} rad/s"
            )
            assert gap < 1e-6
        if jump:  # the constraints bind there: the check covers the active-set case
            assert np.max(np.abs(np.diff(np.vstack([u_prev, ref]), axis=0))) > 0.99 * min(-mpc.delta_min, mpc.delta_max)


def _fly(fmu_path, model, kind, jets, duration, angle=30.0, **config):
    """Fly the LTV MPC with preview and the flatness feed-forward on the plant FMU; returns t, X, reference."""
    from cosim.fmu import Plant

    N = 50
    cfg = MPCConfig(
        angle_limit_deg=angle,  # solver auto: the parametrized MPC's C step, the full's DAQP
        parametrization=ExponentialBasis() if kind == "parametrized" else None,
        **config,
    )
    mpc = LTVMPC(model, model.discretize(TAU), cfg)
    n = int(round(duration / TAU))
    J = jets(np.arange(n + N + 1) * TAU)
    ff = Flatness(model.params)(J)
    X = np.zeros((n, 12))
    with Plant(fmu_path, initial_state=ff.x[0]) as plant:
        for k in range(n):
            X[k] = plant.state()
            w = FeedforwardWindow(ff.x[k : k + N + 1], ff.u[k : k + N])
            u = mpc.step(X[k], J[k + 1 : k + 1 + N, :, 0], feedforward=w)
            assert mpc.last.ok
            plant.step_to(u, (k + 1) * TAU)
    return np.arange(n) * TAU, X, J[:n, :, 0]


@pytest.mark.parametrize("kind", ["parametrized", "full"])
def test_ltv_tracks_the_figure_eight_on_the_plant(fmu_path, model, kind):
    """Short version of the issue's figure-eight at 30 deg (1.5 periods, RMS over the second half
    period on): far inside 0.10 m (full) / 0.20 m (parametrized); the tilt stays <= 30.1 deg."""
    t, X, ref = _fly(fmu_path, model, kind, eight_jets, 12.0 if kind == "parametrized" else 7.0)
    e = np.linalg.norm(X[:, [0, 2, 4]] - ref[:, :3], axis=1)
    rms = float(np.sqrt(np.mean(e[t >= 2.0] ** 2)))
    assert rms < (0.2 if kind == "parametrized" else 0.1) / 4, rms
    assert np.degrees(np.max(np.abs(X[:, [6, 8]]))) <= 30.1


def test_ltv_parametrized_step_at_30_degrees(fmu_path, model):
    """20 m x + y and +5 m z at once with a 30 deg box: <= 30.1 deg, |psi| <= 0.2 rad, within 0.05 m
    of the target at the end of the hold. Q_u = 0.1 (measured on the 20 m steps: with the paper's
    Q_u = 1 the rotor effort that holds psi at 30 deg of roll costs more than the yaw error, and the
    full MPC yaws by 0.6-1.1 rad; at 0.1 both stay within 8.5 deg)."""

    def steps(t):
        J = np.zeros((t.size, 4, 5))
        on = t >= 1.0
        J[:, 0, 0], J[:, 1, 0], J[:, 2, 0] = 20.0 * on, 20.0 * on, 10.0 + 5.0 * on
        return J

    t, X, ref = _fly(fmu_path, model, "parametrized", steps, 9.0, Q_u=(0.1,) * 4)
    assert np.degrees(np.max(np.abs(X[:, [6, 8]]))) <= 30.1
    assert np.max(np.abs(X[:, 10])) <= 0.2
    assert np.max(np.linalg.norm(X[t >= 7.0][:, [0, 2, 4]] - ref[t >= 7.0][:, :3], axis=1)) <= 0.05
    assert np.degrees(np.max(np.abs(X[:, [6, 8]]))) > 20  # it did use the larger box


def test_prediction_is_validated_and_the_hover_mpc_refuses_ltv(model):
    from controller import MPC

    with pytest.raises(ValueError, match=r"MPCConfig.prediction = 'lpv' is invalid: one of hover, ltv"):
        MPCConfig(prediction="lpv").validated()
    with pytest.raises(ValueError, match=r"MPCConfig.solver = 'osqp' is invalid: auto or daqp with prediction"):
        MPCConfig(prediction="ltv", solver="osqp").validated()
    # auto: the parametrized MPC's whole step in C (controller.ltv_step), the full one's QP on DAQP
    assert MPCConfig(prediction="ltv").validated().solver == "native"
    assert MPCConfig(prediction="ltv", parametrization=None).validated().solver == "daqp"
    with pytest.raises(ValueError, match=r"MPCConfig.solver = 'native' is invalid: auto or daqp for the full MPC"):
        MPCConfig(prediction="ltv", solver="native", parametrization=None).validated()
    with pytest.raises(ValueError, match="use controller.ltv.LTVMPC"):
        MPC(model.discretize(TAU), MPCConfig(prediction="ltv"))


def _scenario(text: str):
    import tomllib

    from cosim.scenario.parse import parse_scenario

    return parse_scenario(tomllib.loads(text), "t.toml")


@pytest.mark.parametrize(
    "text, match",
    [
        (
            '[scenario]\nduration = 1.0\n[controller]\nprediction = "lpv"\n',
            r"t.toml: controller.prediction: = 'lpv': allowed hover, ltv",
        ),
        (
            "[scenario]\nduration = 1.0\n[controller.full]\nprediction = 1\n",
            r"controller.full.prediction: must be a string",
        ),
        (
            '[scenario]\nduration = 1.0\n[controller]\nprediction = "ltv"\nvirtual_input = true\n',
            r"controller.virtual_input: = true does not go with the full controller's prediction = \"ltv\"",
        ),
        (
            "[scenario]\nduration = 1.0\n[controller]\n[controller.parametrized]\n"
            'prediction = "ltv"\nvirtual_input = true\n',
            r"controller.parametrized.virtual_input: = true does not go with the parametrized",
        ),
        (
            '[scenario]\nduration = 1.0\n[model]\nsource = "fmu"\n[controller]\nprediction = "ltv"\n',
            r"model.source: = \"fmu\" does not go with the full controller's prediction = \"ltv\"",
        ),
    ],
)
def test_prediction_key_errors_name_the_key(text, match):
    from cosim.scenario import ScenarioError

    with pytest.raises(ScenarioError, match=match):
        _scenario(text)


def test_prediction_defaults_keep_the_paper_on_hover():
    from cosim.scenario import load_scenario

    paper = load_scenario("paper")
    assert {paper.mpc_config(k).prediction for k in ("full", "parametrized")} == {"hover"}
    sc = _scenario('[scenario]\nduration = 1.0\n[controller.parametrized]\nprediction = "ltv"\n')
    assert sc.mpc_config("parametrized").prediction == "ltv" and sc.mpc_config("full").prediction == "hover"
    assert sc.virtual_input == {"full": True, "parametrized": False}  # the Kalman default, off with ltv


def test_ltv_scenario_flies_through_the_master_with_the_kalman_filter(fmu_path):
    """[controller] prediction = "ltv" in a scenario file: the build makes the LTV MPC and the
    estimator predicting with its model, the master passes the feed-forward; a 20 m + 5 m step in a
    30 deg box completes within 30.1 deg (short version of step30)."""
    from controller.ltv import LTVMPC
    from controller.ltv_estimator import NonlinearDisturbanceEstimator
    from cosim.build import build_controller, run_scenario

    sc = _scenario("""
[scenario]
duration = 6.0
preview = true
[reference.x]
steps = [[1.0, 20.0]]
[reference.y]
steps = [[1.0, 20.0]]
[reference.z]
initial = 10.0
steps = [[1.0, 15.0]]
[controller]
prediction = "ltv"
angle_limit_deg = 30.0
Q_u = [0.1, 0.1, 0.1, 0.1]
""")
    setup = build_controller(sc, "parametrized", fmu_path)
    assert isinstance(setup.controller, LTVMPC) and isinstance(setup.estimator, NonlinearDisturbanceEstimator)
    res = run_scenario(fmu_path, sc, "parametrized")
    assert res.completed and not res.fallback.any()
    assert res.config["prediction"] == "ltv" and res.config["virtual_input"] is False
    assert 20 < np.degrees(np.max(np.abs(res.x[:, [6, 8]]))) <= 30.1
    assert np.max(np.abs(res.x[:, 10])) <= 0.2
    assert np.max(np.abs(res.estimate[-20:, 12:])) < 0.05  # d_hat holds what the model misses: nothing


def test_bench_rows_put_ltv_beside_hover_and_one_ipopt_solve_beside_one_rti(fmu_path):
    """cosim.bench.ltv on the paper's first x step (parametrized): hover and ltv closed loops, the
    LTV step's CPU replay flying the same commands, and IPOPT beside one RTI at 3 states."""
    from cosim.bench.ltv import ltv_rows
    from cosim.scenario import load_scenario

    rows, ratios = ltv_rows(
        fmu_path,
        load_scenario("paper"),
        quick=True,
        log=lambda m: None,
        kinds=("parametrized",),
        quick_s=(11.0, 6.0),
        others=(),
    )
    by = {r["case"]: r for r in rows if "paper" in r["case"]}
    hover = by["ours: parametrized MPC, prediction hover, paper"]
    ltv = by["ours: parametrized MPC, prediction ltv, paper"]
    assert hover["completed"] and ltv["completed"] and ltv["fallbacks"] == 0
    assert ltv["max_tilt_deg"] <= 5.05
    cpu = by["ours: parametrized MPC, prediction ltv, paper, step CPU"]
    assert cpu["max_u0_diff"] <= 1e-9 and cpu["n"] == 220  # the replay flies the same commands
    ip = next(r for r in rows if r["solver"] == "ipopt")
    assert ip["n"] == 3 and ip["median_s"] > 0 and ip["rti_cpu_median_s"] > 0
    assert ip["max_u0_diff"] < 1.0  # one RTI step is near the converged NMPC
    ratio = ratios["ltv_over_hover_parametrized_paper (step median)"]
    assert ratio == pytest.approx(ltv["median_s"] / hover["median_s"])


def test_the_controller_fmu_export_refuses_the_ltv_prediction(fmu_path, tmp_path):
    from cosim.export import ExportError
    from cosim.export.controller_fmu import export_controller

    sc = _scenario('[scenario]\nduration = 1.0\n[controller]\nprediction = "ltv"\n')
    with pytest.raises(ExportError, match="prediction = 'ltv': the controller FMU predicts with the hover model only"):
        export_controller(sc, "parametrized", fmu_path, tmp_path / "c.fmu")
    one = _scenario('[scenario]\nduration = 1.0\n[controller.parametrized]\nprediction = "ltv"\n')
    with pytest.raises(ExportError, match='prediction = "ltv": the controller FMU exports the hover prediction only'):
        export_controller(one, "parametrized", fmu_path, tmp_path / "c.fmu")


def test_ltv_offset_free_holds_a_heavier_plant_without_preview(fmu_path):
    """Kalman filter, no preview (the feed-forward is hover at the held reference): a plant 24 %
    heavier than the model. The input target must include the estimated disturbance (exactly, in
    the squared rotor speeds); without it the parametrized MPC's modes decayed to the model's hover
    and it held 8 m off the target."""
    from cosim.build import run_scenario

    sc = _scenario("""
[scenario]
duration = 12.0
[plant]
m = 0.6024
[reference.y]
steps = [[1.0, -3.0]]
[reference.z]
initial = 10.0
steps = [[1.0, 11.0]]
[controller]
prediction = "ltv"
""")
    res = run_scenario(fmu_path, sc, "parametrized")
    assert res.completed
    err = np.linalg.norm(res.x[-20:, [0, 2, 4]] - res.ref[-20:, :3], axis=1)
    assert err.max() < 0.02, err.max()
    assert res.estimate[-1, 14] == pytest.approx(-9.81 * (0.6024 / 0.486 - 1), abs=0.05)  # d_z_dd: T/m_p - T/m

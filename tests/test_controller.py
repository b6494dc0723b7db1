"""The MPC library: model against the FMU, prediction, QP, parametrization, solvers, errors."""

from __future__ import annotations

import ctypes
import shutil

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Model

from controller import MPC, ExponentialBasis, MPCConfig, QuadrotorModel, prediction_matrices, rotor_rate_limits
from controller.qp import build_qp, selection
from cosim.fmu import Plant

DEG = np.pi / 180


@pytest.fixture(scope="module")
def lin(model):
    return model.discretize(0.05)


# ---------------------------------------------------------------- model against the FMU


def test_casadi_dynamics_equal_fmu_model_exchange_derivatives(fmu_path, model):
    md = read_model_description(str(fmu_path))
    d = extract(str(fmu_path))
    fmu = FMU2Model(guid=md.guid, unzipDirectory=d, modelIdentifier="Quadrotor")
    fmu.instantiate()
    fmu.setupExperiment(startTime=0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    fmu.enterContinuousTimeMode()
    vr = {v.name: v.valueReference for v in md.modelVariables}
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (1000, 12)) * np.r_[[5, 2] * 3, [1.2, 5] * 3]
    U = rng.uniform(0, 250, (1000, 4))
    F = model.derivatives(X, U)
    P = ctypes.POINTER(ctypes.c_double)
    worst = 0.0
    dx = np.zeros(12)
    for x, u, f in zip(X, U, F):
        xc = np.ascontiguousarray(x)
        fmu.setReal([vr[f"omega{i}"] for i in range(1, 5)], list(u))
        fmu.setContinuousStates(xc.ctypes.data_as(P), 12)
        fmu.getDerivatives(dx.ctypes.data_as(P), 12)
        worst = max(worst, float(np.max(np.abs(dx - f) / np.maximum(1.0, np.abs(f)))))
    fmu.terminate()
    fmu.freeInstance()
    shutil.rmtree(d, ignore_errors=True)
    assert worst < 1e-9, worst


def test_parameters_come_from_the_model_description(fmu_path, model):
    md = read_model_description(str(fmu_path))
    start = {v.name: float(v.start) for v in md.modelVariables if v.causality == "parameter"}
    assert model.params.m == start["m"] and model.params.Jr == start["Jr"]
    heavy = QuadrotorModel.from_fmu(fmu_path, {"m": 0.6})
    assert heavy.params.m == 0.6 and heavy.params.omega_hover > model.params.omega_hover
    with pytest.raises(ValueError, match="unknown plant parameter 'mass'"):
        QuadrotorModel.from_fmu(fmu_path, {"mass": 1.0})


def test_hover_is_an_equilibrium_and_linearisation_has_the_papers_chains(model):
    x_eq, u_eq = model.equilibrium()
    assert np.max(np.abs(model.derivatives(x_eq, u_eq))) < 1e-12
    Ac, Bc = model.linearize()
    g = model.params.g
    assert Ac[1, 8] == pytest.approx(g) and Ac[3, 6] == pytest.approx(-g)  # x <- theta, y <- -phi
    assert np.all(Bc[5] > 0)  # z <- thrust
    assert Bc[7, 3] > 0 > Bc[7, 1] and Bc[9, 2] > 0 > Bc[9, 0]  # roll, pitch torques


def test_discrete_model_matches_finite_differences_of_fmu_do_step(fmu_path, model, lin):
    """Central differences of one 50 ms doStep of the nonlinear FMU about hover."""

    def step(x0, u):
        with Plant(fmu_path, initial_state=x0) as p:
            p.step(u, 0.05)
            return p.state().copy()

    A_fd = np.zeros((12, 12))
    B_fd = np.zeros((12, 4))
    for i in range(12):
        h = 1e-4
        e = np.zeros(12)
        e[i] = h
        A_fd[:, i] = (step(lin.x_eq + e, lin.u_eq) - step(lin.x_eq - e, lin.u_eq)) / (2 * h)
    for j in range(4):
        h = 1e-2
        e = np.zeros(4)
        e[j] = h
        B_fd[:, j] = (step(lin.x_eq, lin.u_eq + e) - step(lin.x_eq, lin.u_eq - e)) / (2 * h)
    assert np.max(np.abs(A_fd - lin.A)) < 1e-6
    assert np.max(np.abs(B_fd - lin.B)) < 1e-6 * max(1.0, np.abs(lin.B).max())


def test_discretize_refuses_a_non_equilibrium(model):
    x = np.zeros(12)
    x[8] = 0.1
    with pytest.raises(ValueError, match="not an equilibrium"):
        model.discretize(0.05, x_eq=x)
    with pytest.raises(ValueError, match="tau_s"):
        model.discretize(0.0)


# ---------------------------------------------------------------- prediction and QP


def test_prediction_equals_step_by_step_simulation(lin):
    N = 50
    Phi, Psi = prediction_matrices(lin.A, lin.B, N)
    rng = np.random.default_rng(2)
    x0, U = rng.normal(size=12), rng.normal(size=(N, 4))
    pred = (Phi @ x0 + Psi @ U.ravel()).reshape(N, 12)
    x, sim = x0, []
    for u in U:
        x = lin.A @ x + lin.B @ u
        sim.append(x)
    np.testing.assert_allclose(pred, np.array(sim), rtol=1e-10, atol=1e-10)


def test_hessian_symmetric_positive_definite(lin):
    for par in (None, ExponentialBasis()):
        H = MPC(lin, MPCConfig(parametrization=par)).qp.H
        assert np.array_equal(H, H.T)
        assert np.linalg.eigvalsh(H).min() > 0


def test_cost_matrices_reproduce_the_cost_function(lin):
    """1/2 v'Hv + F'v + const equals sum ||C_r xi - y_d||_Qy^2 + ||u - u_eq||_Qu^2 (eqs. 7-13)."""
    N = 10
    mpc = MPC(lin, MPCConfig(horizon=N, parametrization=None, soft_constraints=False))
    rng = np.random.default_rng(5)
    xi = lin.x_eq + rng.normal(size=12) * 0.1
    yd = rng.normal(size=(N, 4)) + [0, 0, 10, 0]
    Phi, Psi = prediction_matrices(lin.A, lin.B, N)
    Qy, Qu = np.diag([50, 50, 100, 100.0]), np.eye(4)

    def J(v):
        X = (Phi @ (xi - lin.x_eq) + Psi @ v).reshape(N, 12) + lin.x_eq
        e = X[:, [0, 2, 4, 10]] - yd
        return np.einsum("ij,jk,ik->", e, Qy, e) + np.einsum("ij,jk,ik->", v.reshape(N, 4), Qu, v.reshape(N, 4))

    f = mpc.qp.Fd @ np.r_[xi - lin.x_eq, yd.ravel()] + mpc.qp.f_c
    v1, v2 = rng.normal(size=4 * N), rng.normal(size=4 * N)
    q = lambda v: 0.5 * v @ mpc.qp.H @ v + f @ v  # noqa: E731
    assert (q(v1) - q(v2)) == pytest.approx(J(v1) - J(v2), rel=1e-9)


def test_basis_matrix_follows_eq_22():
    b = ExponentialBasis(n_e=2, alpha=0.1, beta=5)
    lam = b.rates(4)[0]
    assert lam == pytest.approx([-20.0, -2 / (0.1 * 6)])
    P = b.matrix(50, 4, 0.05)
    assert P.shape == (200, 8)
    assert P[0:4].sum(axis=1) == pytest.approx(np.full(4, 2.0))  # i = 0: u(k) = sum p
    assert P[4 * 3 + 2, 4] == pytest.approx(np.exp(-20 * 3 * 0.05))  # rotor 3, mode 1, i = 3
    assert np.count_nonzero(P[:, :2][1::4]) == 0  # rotor 1's columns only on rotor 1
    with pytest.raises(ValueError, match="beta"):
        ExponentialBasis(beta=1.0)
    with pytest.raises(ValueError, match="alpha"):
        ExponentialBasis(alpha=0)
    with pytest.raises(ValueError, match="n_e"):
        ExponentialBasis(n_e=0)


def _closed_loop_states(fmu_path, lin, n=200, par=None):
    """States visited by a closed loop through the paper's x/y/z steps (for solver comparisons)."""
    mpc = MPC(lin, MPCConfig(parametrization=par))
    refs, states, prevs = [], [], []
    with Plant(fmu_path) as p:
        for k in range(n):
            t = k * 0.05
            r = np.array([10.0 if t >= 0.5 else 0.0, 10.0 if t >= 3 else 0.0, 10.0 if t < 6 else 0.0, 0.0])
            x = p.state().copy()
            states.append(x)
            refs.append(r)
            prevs.append(mpc.previous_command)
            p.step(mpc.step(x, r), 0.05)
    return states, refs, prevs


@pytest.fixture(scope="module")
def loop_full(fmu_path, lin):
    return _closed_loop_states(fmu_path, lin)


def _u0_sequence(lin, cfg, loop, require_ok=True):
    """u0 at every recorded state; with require_ok=False also which QPs the back-end solved."""
    mpc = MPC(lin, cfg)
    out, ok = [], []
    for x, r, up in zip(*loop):
        out.append(mpc.step(x, r, u_prev=up))
        ok.append(mpc.last.ok)
        if require_ok:
            assert mpc.last.ok, mpc.last.status
    return np.array(out) if require_ok else (np.array(out), np.array(ok))


@pytest.fixture(scope="module")
def u0_full_daqp(lin, loop_full):
    return _u0_sequence(lin, MPCConfig(parametrization=None, solver="daqp"), loop_full)


# OSQP needs 0.1-12 s per QP here (see solvers/osqp_solver.py): the tests take QPs spread
# over the loop, the transients included; `quadmpc bench --agreement` checks all 200.
SAMPLE = {"qpoases": slice(None, None, 4), "osqp": slice(3, None, 25)}


def _sampled(loop, solver):
    return tuple(list(v)[SAMPLE[solver]] for v in loop)


@pytest.mark.parametrize("solver", ["qpoases", "osqp"])
def test_full_qp_back_ends_agree_with_daqp_on_u0(lin, loop_full, u0_full_daqp, solver):
    other = _u0_sequence(lin, MPCConfig(parametrization=None, solver=solver), _sampled(loop_full, solver))
    ref = u0_full_daqp[SAMPLE[solver]]
    assert len(other) >= 8
    assert np.max(np.abs(ref - other)) < 1e-3


@pytest.mark.parametrize("solver", ["qpoases", "osqp"])
def test_parametrized_qp_back_ends_agree_with_daqp_on_u0(lin, loop_full, solver):
    par = ExponentialBasis()
    loop = _sampled(loop_full, solver)
    ref = _u0_sequence(lin, MPCConfig(parametrization=par, solver="daqp"), loop)
    other = _u0_sequence(lin, MPCConfig(parametrization=par, solver=solver), loop)
    assert np.max(np.abs(ref - other)) < 1e-3


def test_parametrized_optimum_is_the_full_qp_restricted_to_span_P(lin):
    """Solve min over v = P p of the full QP by hand (unconstrained: a linear solve) and with
    constraints inactive, compare with the reduced QP (eq. 25)."""
    par = ExponentialBasis()
    full = MPC(lin, MPCConfig(parametrization=None, soft_constraints=False))
    red = MPC(lin, MPCConfig(parametrization=par, soft_constraints=False))
    xi = lin.x_eq.copy()
    r = np.array([0.05, -0.05, 10.02, 0.01])  # small move: no constraint active
    u = red.step(xi, r)
    P = red.P
    f = full.qp.Fd @ np.r_[xi - lin.x_eq, np.tile(r, 50)] + full.qp.f_c
    p = np.linalg.solve(P.T @ full.qp.H @ P, -P.T @ f)
    np.testing.assert_allclose(u, lin.u_eq + (P @ p)[:4], atol=1e-8)


def test_hard_constraints_hold_on_the_prediction(lin, loop_full):
    for par in (None, ExponentialBasis()):
        mpc = MPC(lin, MPCConfig(parametrization=par, soft_constraints=False))
        for x, r, up in list(zip(*loop_full))[::10]:
            mpc.step(x, r, u_prev=up)
            if not mpc.last.ok:
                continue  # the nonlinear plant may leave the box by a hair: the hard QP is then infeasible
            ang = mpc.predict(x)[:, [6, 8]]
            assert np.abs(ang).max() <= 5 * DEG + 1e-6  # DAQP's feasibility tolerance: ~3e-7 rad seen
            U = lin.u_eq + mpc.plan.reshape(50, 4)
            assert U.min() >= -1e-7 and U.max() <= 250 + 1e-7
            rates = np.diff(np.vstack([up, U]), axis=0)
            assert rates.min() >= mpc.delta_min - 1e-7 and rates.max() <= mpc.delta_max + 1e-7


def test_soft_constraints_are_exact_where_the_hard_qp_is_feasible(lin, loop_full):
    for par in (None, ExponentialBasis()):
        hard = MPC(lin, MPCConfig(parametrization=par, soft_constraints=False))
        soft = MPC(lin, MPCConfig(parametrization=par, soft_constraints=True))
        compared = 0
        for x, r, up in zip(*loop_full):
            uh, us = hard.step(x, r, u_prev=up), soft.step(x, r, u_prev=up)
            if hard.last.ok:
                compared += 1
                assert np.max(np.abs(uh - us)) < 1e-3  # within solver tolerance: up to 3.1e-4 rad/s seen
                assert soft.last.slack < 1e-9
        assert compared > 150


def test_soft_constraints_keep_flying_when_hard_is_infeasible(lin):
    x = lin.x_eq.copy()
    x[8], x[9] = 6 * DEG, 1.0  # outside the box and pitching away fast: no hard solution exists
    hard = MPC(lin, MPCConfig(soft_constraints=False))
    hard.step(x, [0, 0, 10, 0])
    assert not hard.last.ok and hard.last.fallback
    soft = MPC(lin, MPCConfig())
    u = soft.step(x, [0, 0, 10, 0])
    assert soft.last.ok and not soft.last.fallback and soft.last.slack > 0
    assert u[2] < u[0]  # pitches back: rotor 3 slower than rotor 1


def test_full_mpc_solves_the_hard_qp_first_with_the_soft_qps_answer(lin, loop_full):
    """DAQP's hard_first (default on for the full MPC): the QP without slacks first, the soft one
    only where that is infeasible; the same commands as solving the soft QP every step, fewer
    active-set iterations in the worst step, and the soft answer outside the box."""
    first = MPC(lin, MPCConfig(parametrization=None))
    soft = MPC(lin, MPCConfig(parametrization=None, solver_options={"hard_first": 0}))
    assert first.solver._hard_on and not soft.solver._hard_on  # (the all-rows hard model is set up on first need)
    its = {"first": [], "soft": []}
    for x, r, up in zip(*loop_full):
        ua, ub = first.step(x, r, u_prev=up), soft.step(x, r, u_prev=up)
        assert first.last.ok and soft.last.ok
        np.testing.assert_allclose(ua, ub, atol=1e-8, rtol=0)
        its["first"].append(first.last.iterations)
        its["soft"].append(soft.last.iterations)
    assert max(its["first"]) < max(its["soft"])
    x = lin.x_eq.copy()
    x[8], x[9] = 6 * DEG, 1.0  # no hard solution exists: the soft QP decides
    exact = MPC(lin, MPCConfig(parametrization=None, solver_options={"relax_infeasible": 0}))
    for m in (first, soft, exact):
        m.reset()
    ua, ub, ue = first.step(x, [0, 0, 10, 0]), soft.step(x, [0, 0, 10, 0]), exact.step(x, [0, 0, 10, 0])
    assert first.last.ok and first.last.slack > 0 and exact.last.ok
    np.testing.assert_allclose(ue, ub, atol=1e-8, rtol=0)  # hard first, then the soft QP: its answer
    assert exact.last.slack == pytest.approx(soft.last.slack, abs=1e-10)
    # by default (relax_infeasible) the angle bounds are relaxed instead (issue 17): the soft QP's
    # slack within 1/8 of it (or 1e-4 rad) and a command of the QP relaxed by that much
    assert soft.last.slack - 1e-9 <= first.last.slack <= soft.last.slack + max(soft.last.slack / 8, 1e-4)
    assert np.abs(ua - ub).max() < 5.0


def test_daqp_rejects_a_bad_hard_first_option(lin):
    with pytest.raises(ValueError, match="hard_first"):
        MPC(lin, MPCConfig(parametrization=None, solver_options={"hard_first": 2}))


def test_fallback_applies_the_shifted_previous_plan(lin):
    mpc = MPC(lin, MPCConfig(soft_constraints=False))
    mpc.step(lin.x_eq, [1, 0, 10, 0])
    plan = mpc.plan.copy()
    x = lin.x_eq.copy()
    x[6] = 10 * DEG
    u = mpc.step(x, [1, 0, 10, 0])
    assert mpc.last.fallback
    np.testing.assert_allclose(u, np.clip(lin.u_eq + plan[4:8], 0, 250))


def test_preview_reference(lin):
    mpc = MPC(lin, MPCConfig())
    const = mpc.step(lin.x_eq, [1, 0, 10, 0])
    mpc.reset()
    prev = mpc.step(lin.x_eq, np.tile([1, 0, 10, 0], (50, 1)))
    np.testing.assert_allclose(const, prev)
    mpc.reset()
    late = np.tile([0, 0, 10, 0.0], (50, 1))
    late[30:, 0] = 1.0
    u_late = mpc.step(lin.x_eq, late)
    assert abs(u_late[2] - u_late[0]) < abs(const[2] - const[0])  # a step seen later moves less now


def test_rate_limits_from_rotor_physics(model):
    lo, hi = rotor_rate_limits(model.params, 0.05)
    p = model.params
    assert hi == pytest.approx(p.d * (250**2 - p.omega_hover**2) / p.Jr * 0.05)
    assert lo == pytest.approx(-p.d * p.omega_hover**2 / p.Jr * 0.05)
    assert -23 < lo < -22 and 12 < hi < 13.5


# ---------------------------------------------------------------- invalid configuration


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("horizon", 0, "horizon"),
        ("horizon", 2.5, "horizon"),
        ("Q_y", (1, 2, 3), "Q_y"),
        ("Q_u", (1, 1, 0, 1), "Q_u"),
        ("Q_u", np.diag([1, 1, 1, -1.0]), "Q_u"),
        ("Q_y", (1, -1, 1, 1), "Q_y"),
        ("u_max", -1.0, "u_max"),
        ("u_min", -5.0, "u_min"),
        ("angle_limit_deg", 0, "angle_limit_deg"),
        ("delta_max", 0.0, "delta_max"),
        ("delta_min", 1.0, "delta_min"),
        ("solver", "gurobi", "solver"),
        ("parametrization", "exp", "parametrization"),
    ],
)
def test_invalid_configuration_names_the_field(lin, field, value, match):
    with pytest.raises(ValueError, match=match):
        MPC(lin, MPCConfig(**{field: value}))


def test_u_bounds_must_contain_hover(lin):
    with pytest.raises(ValueError, match="hover command"):
        MPC(lin, MPCConfig(u_max=150.0))


def test_invalid_step_arguments(lin):
    mpc = MPC(lin, MPCConfig())
    with pytest.raises(ValueError, match="xi has shape"):
        mpc.step(np.zeros(11), [0, 0, 10, 0])
    x = lin.x_eq.copy()
    x[3] = np.nan
    with pytest.raises(ValueError, match=r"xi\[3\] = nan"):
        mpc.step(x, [0, 0, 10, 0])
    with pytest.raises(ValueError, match="y_ref has shape"):
        mpc.step(lin.x_eq, np.zeros((49, 4)))
    with pytest.raises(ValueError, match="tau_s"):
        QuadrotorModel(lin.params).discretize(-1)


def test_selection_matrices_are_the_corrected_C_r_and_C_c():
    C_r, C_c = selection((0, 2, 4, 10), 12), selection((6, 8), 12)
    assert C_r.shape == (4, 12) and C_c.shape == (2, 12)
    assert list(np.argmax(C_r, axis=1)) == [0, 2, 4, 10] and list(np.argmax(C_c, axis=1)) == [6, 8]
    assert build_qp is not None


# ---------------------------------------------------------------- hardening (issue 9, items 1-3)


@pytest.mark.parametrize(
    "changes,match",
    [
        ({"slack_weight": float("inf")}, "slack_weight"),
        ({"slack_weight": float("nan")}, "slack_weight"),
        ({"slack_weight": 0.0}, "slack_weight"),
        ({"Q_u": (1e300,) * 4}, "Q_u"),
        ({"Q_y": ("a", "b", "c", "d")}, "Q_y"),
        ({"Q_y": (50, 50, np.inf, 100)}, "Q_y"),
        ({"Q_u": [[1, 2], [3, 4]]}, "Q_u"),
        ({"horizon": 1001}, "horizon"),
        ({"horizon": True}, "horizon"),
        ({"angle_limit_deg": "5"}, "angle_limit_deg"),
        ({"angle_limit_deg": np.nan}, "angle_limit_deg"),
        ({"u_min": np.nan}, "u_min"),
        ({"u_max": np.inf}, "u_max"),
        ({"delta_max": np.inf}, "delta_max"),
        ({"delta_min": -np.inf}, "delta_min"),
        ({"angle_backoff_deg": 5.0}, "angle_backoff_deg"),
        ({"soft_constraints": "yes"}, "soft_constraints"),
        ({"solver_options": ["iter_limit"]}, "solver_options"),
        ({"solver": "daqp", "solver_options": {"foo": 1}}, "unknown DAQP setting.*'foo'"),
        ({"solver": "daqp", "solver_options": {"iter_limit": "many"}}, r"solver_options\['iter_limit'\]"),
        ({"solver_options": {"foo": 1}}, "unknown native setting.*'foo'"),  # auto: native for the parametrized MPC
        ({"solver": "fastest"}, "solver.*one of auto, daqp, native"),
        ({"solver": "osqp", "solver_options": {"foo": 1}}, "solver_options.*OSQP.*foo"),
        ({"solver": "qpoases", "solver_options": {"foo": 1}}, "solver_options.*qpoases.*foo"),
    ],
)
def test_every_config_field_is_validated(lin, changes, match):
    with pytest.raises(ValueError, match=match):
        MPC(lin, MPCConfig(**changes))


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"n_e": [1, 2, 3]}, "n_e"),
        ({"alpha": [0.1, 0.2]}, "alpha"),
        ({"n_e": "two"}, "n_e"),
        ({"n_e": 1.5}, "n_e"),
        ({"alpha": np.inf}, "alpha"),
        ({"beta": np.nan}, "beta"),
    ],
)
def test_basis_errors_name_the_field(lin, kwargs, match):
    with pytest.raises(ValueError, match=match):
        MPC(lin, MPCConfig(parametrization=ExponentialBasis(**kwargs)))


def test_per_rotor_basis_lists_of_the_right_length_work(lin):
    mpc = MPC(lin, MPCConfig(parametrization=ExponentialBasis(n_e=[1, 2, 2, 3], alpha=[0.1, 0.1, 0.2, 0.2])))
    assert mpc.n_variables == 8 + 2
    assert np.all(np.isfinite(mpc.step(lin.x_eq, [1, 0, 10, 0]))) and mpc.last.ok


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # the check that refuses them
@pytest.mark.parametrize("value", [1e308, 1e200, 1e20, -1e308])
def test_huge_states_give_a_clean_error_or_a_finite_command(lin, value):
    for par in (None, ExponentialBasis()):
        mpc = MPC(lin, MPCConfig(parametrization=par))
        try:
            u = mpc.step(np.full(12, value), [0, 0, 10, 0])
        except ValueError as exc:
            assert "xi" in str(exc)
            continue
        assert np.all(np.isfinite(u)) and np.all(u >= mpc.u_min) and np.all(u <= mpc.u_max)


def test_a_non_finite_solution_never_leaves_step(lin):
    """Whatever a back-end returns, the command is finite: a NaN solution marked optimal is
    replaced by the shifted previous plan and reported as a fallback."""
    from controller.solvers.base import QPResult

    mpc = MPC(lin, MPCConfig(solver="daqp"))  # (native checks its solution in C, tests/test_native.py)
    mpc.step(lin.x_eq, [1, 0, 10, 0])
    plan = mpc.plan.copy()
    nan = QPResult(np.full(mpc.n_variables, np.nan), True, "optimal", 1, 0.0, 0.0)
    mpc.solver.solve_w = lambda w, f_extra=None: nan
    u = mpc.step(lin.x_eq, [1, 0, 10, 0])
    assert np.all(np.isfinite(u)) and mpc.last.fallback and mpc.last.status == "non-finite solution"
    np.testing.assert_allclose(u, lin.u_eq + plan[4:8])


def test_nonfinite_u_prev_and_reference_are_refused(lin):
    mpc = MPC(lin, MPCConfig())
    with pytest.raises(ValueError, match="u_prev"):
        mpc.step(lin.x_eq, [0, 0, 10, 0], u_prev=[200, 200, np.nan, 200])
    with pytest.raises(ValueError, match="y_ref"):
        mpc.step(lin.x_eq, [0, np.inf, 10, 0])
    with pytest.raises(ValueError, match="y_ref"):
        mpc.step(lin.x_eq, np.full((50, 4), np.nan))


def test_long_horizons_build_or_are_refused_with_the_reason(lin):
    """The structured build (no Kronecker products) scales: the parametrized MPC at N = 600 and
    the full one at N = 200 build and solve; above the documented limits the refusal says why."""
    from controller.mpc import MAX_HORIZON, MAX_HORIZON_FULL

    for N, par in ((600, ExponentialBasis()), (200, None)):
        mpc = MPC(lin, MPCConfig(horizon=N, parametrization=par))
        assert mpc.qp.Psi.shape == (12 * N, 4 * N)
        u = mpc.step(lin.x_eq, [1, 0, 10, 0])
        assert mpc.last.ok and np.all(np.isfinite(u)) and abs(u[2] - u[0]) > 0.1  # pitches towards x = 1
    with pytest.raises(ValueError, match=r"horizon.*\[1, 1000\].*N\^2"):
        MPCConfig(horizon=MAX_HORIZON + 1).validated()
    with pytest.raises(ValueError, match=r"horizon.*at most 400 for the full MPC.*N\^3"):
        MPCConfig(horizon=MAX_HORIZON_FULL + 1, parametrization=None).validated()


# ---------------------------------------------------------------- row reduction (issue 13)


def test_row_reduction_removes_only_implied_rows_and_keeps_every_command(lin, loop_full):
    """reduce_rows: 600 -> 224 rows for the paper's parametrized QP; every dropped side is implied
    (an LP over the kept constant rows cannot exceed it); commands identical within 1e-9 rad/s."""
    from scipy.optimize import linprog

    from controller.qp import reduce_rows

    par = ExponentialBasis()
    red = MPC(lin, MPCConfig(parametrization=par))
    full = MPC(lin, MPCConfig(parametrization=par, remove_redundant_rows=False))
    assert full.qp.A.shape[0] == 600 and red.qp.A.shape[0] == 224 and red.qp.rows_removed == 376
    assert reduce_rows(red.qp).A.shape[0] == 224  # a fixed point
    # the kept constant rows of the reduced QP, as A_ub z <= b_ub in the 8 parameters
    const = ~np.any(red.qp.G != 0, axis=1)
    const[red.qp.angle_rows] = False
    Ak, lo, hi = red.qp.A[const][:, :8], red.qp.c_lo[const], red.qp.c_hi[const]
    A_ub = np.vstack([Ak[np.isfinite(hi)], -Ak[np.isfinite(lo)]])
    b_ub = np.r_[hi[np.isfinite(hi)], -lo[np.isfinite(lo)]]
    rows = full.qp.A[400:][::9, :8]  # a sample of the input-bound rows
    for a, b in zip(rows, full.qp.c_hi[400:][::9]):
        s = np.linalg.norm(a)  # late rows are tiny (e^(-20 t)): scale for the LP
        res = linprog(-a / s, A_ub=A_ub, b_ub=b_ub, bounds=(None, None))
        assert res.status == 0 and -res.fun * s <= b + 1e-7
    u_red = _u0_sequence(lin, MPCConfig(parametrization=par), loop_full)
    u_all = _u0_sequence(lin, MPCConfig(parametrization=par, remove_redundant_rows=False), loop_full)
    assert np.max(np.abs(u_red - u_all)) <= 1e-9


def test_daqp_layout_solves_the_unreduced_qp(lin, loop_full):
    """The MPC's DAQP workspace (reduced rows, moving rows as upper bounds, one buffer, the full
    MPC's hard QP solved first) gives, from a cold start, the command of a one-shot DAQP solve of
    the soft QP with all the paper's rows."""
    import daqp

    from controller.solvers.base import finite

    for par in (ExponentialBasis(), None):
        mpc = MPC(lin, MPCConfig(parametrization=par))
        qp = MPC(lin, MPCConfig(parametrization=par, remove_redundant_rows=False)).qp
        H, A = np.ascontiguousarray(qp.H), np.ascontiguousarray(qp.A)
        for x, r, up in list(zip(*loop_full))[::20]:
            dx = x - lin.x_eq
            f = qp.Fd @ np.r_[dx, np.tile(r, 50)] + qp.f_c
            g = qp.G @ np.r_[dx, up - lin.u_eq]
            one = daqp.Model()  # a one-shot solve at the MPC's primal_tol
            one.setup(H, f, A, np.r_[finite(qp.z_ub), finite(qp.c_hi + g)], np.r_[finite(qp.z_lb), finite(qp.c_lo + g)])
            one.settings = {"primal_tol": 1e-9}
            z = one.solve()[0]
            mpc.reset()
            np.testing.assert_allclose(mpc.step(x, r, u_prev=up), lin.u_eq + qp.to_moves[:4] @ z, atol=1e-9, rtol=0)


def test_reset_cold_starts_the_solver_like_a_fresh_one(lin, loop_full):
    mpc = MPC(lin, MPCConfig())
    for x, r, up in list(zip(*loop_full))[:30]:
        mpc.step(x, r, u_prev=up)
    mpc.reset()
    fresh = MPC(lin, MPCConfig())
    x, r, up = [v[30] for v in loop_full]
    u1, u2 = mpc.step(x, r, u_prev=up), fresh.step(x, r, u_prev=up)
    assert mpc.last.iterations == fresh.last.iterations
    np.testing.assert_allclose(u1, u2, atol=1e-12)


def test_command_line_runs_with_one_blas_thread_unless_the_user_chose(tmp_path):
    """quadmpc sets one BLAS thread before numpy loads (children inherit it); a value the user
    set is kept, and a program that already imported numpy is left alone."""
    import os
    import subprocess
    import sys

    code = (
        "import os, sys; from cosim import cli; cli.one_blas_thread(); import numpy; "
        "print(os.environ.get('OPENBLAS_NUM_THREADS'), os.environ.get('OMP_NUM_THREADS'))"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["1", "1"]
    out = subprocess.run(
        [sys.executable, "-c", code],
        env={**env, "OPENBLAS_NUM_THREADS": "2"},
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.split() == ["2", "1"]
    late = (
        "import os, numpy; from cosim import cli; cli.one_blas_thread(); print(os.environ.get('OPENBLAS_NUM_THREADS'))"
    )
    out = subprocess.run([sys.executable, "-c", late], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["None"]


def test_generic_solve_after_bind_matches_the_hot_path(lin):
    """solver.solve(f, lo, hi) with the QP's own vectors gives what MPC.step's solve_w gives."""
    mpc = MPC(lin, MPCConfig())
    x = lin.x_eq.copy()
    x[0], x[8] = -1.0, 0.05
    r = np.array([0.0, 0.0, 10.0, 0.0])
    u = mpc.step(x, r)
    qp, dx = mpc.qp, x - lin.x_eq
    f = qp.Fd @ np.r_[dx, np.tile(r, 50)] + qp.f_c
    g = qp.G @ np.r_[dx, np.zeros(4)]
    mpc.solver.reset()
    res = mpc.solver.solve(f, qp.c_lo + g, qp.c_hi + g)
    np.testing.assert_allclose(lin.u_eq + mpc.first_move @ res.z, u, atol=1e-9)
    np.testing.assert_allclose(mpc.step(x, r, u_prev=lin.u_eq), u, atol=1e-9)  # and back on the hot path


def test_offset_free_input_bound_rows_reduced_for_a_moving_target(lin):
    """The offset-free parametrized QP's input-bound rows move with the target u_s(d): the ones
    implied for every target inside the rotor range are dropped (416 -> 232 rows); the commands
    equal the unreduced QP's, and a target outside that range solves the unreduced QP."""
    from controller.offset_free import augment, input_target

    lin_a = augment(lin)
    M = input_target(lin_a)
    red = MPC(lin_a, MPCConfig(), u_target=M)
    full = MPC(lin_a, MPCConfig(remove_redundant_rows=False), u_target=M)
    assert red.qp.A.shape[0] < 0.6 * full.qp.A.shape[0] and red._guard is not None
    rng = np.random.default_rng(3)
    x = lin_a.x_eq.copy()
    for k in range(60):  # a wandering state and disturbance, warm-started
        x[:12] = lin.x_eq + rng.normal(0, 0.02, 12) * (1 + k % 7)
        x[12:] = rng.normal(0, 0.3, 6)
        r = [rng.uniform(-5, 5), rng.uniform(-5, 5), 10 + rng.uniform(-5, 5), 0.0]
        ua, ub = red.step(x, r, u_prev=lin.u_eq), full.step(x, r, u_prev=lin.u_eq)
        assert red.last.ok and full.last.ok
        np.testing.assert_allclose(ua, ub, atol=1e-7, rtol=0)
    assert red._solver_all is None
    x[12:] = 0.0
    x[14] = -6.0  # d_z_dd = -6 m/s^2: a target beyond the reduced range
    du_s = M @ (x - lin_a.x_eq)
    assert np.any(du_s > red.u_max - lin.u_eq - 2.5)
    ua, ub = red.step(x, [0, 0, 10, 0], u_prev=lin.u_eq), full.step(x, [0, 0, 10, 0], u_prev=lin.u_eq)
    assert red._solver_all is not None
    assert red.last.ok == full.last.ok
    np.testing.assert_allclose(ua, ub, atol=1e-7, rtol=0)

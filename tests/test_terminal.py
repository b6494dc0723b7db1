"""Issue 8, beyond the paper: the terminal cost that keeps short horizons stable and the angle
margin for a plant with less torque per input than the model (MPCConfig.terminal_cost,
MPCConfig.torque_uncertainty)."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from controller import MPC, MPCConfig
from controller.mpc import angle_margin, terminal_weight
from controller.offset_free import LoopController, augment, input_target
from cosim.build import run_scenario
from cosim.scenario import ScenarioError, load_scenario

Q_Y = np.diag([50.0, 50.0, 100.0, 100.0])


@pytest.fixture(scope="module")
def lin(model):
    return model.discretize(0.05)


def _lqr_gain(lin):
    C_r = np.zeros((4, 12))
    C_r[np.arange(4), [0, 2, 4, 10]] = 1.0
    Q = C_r.T @ Q_Y @ C_r
    P = solve_discrete_are(lin.A, lin.B, Q, np.eye(4))
    return np.linalg.solve(np.eye(4) + lin.B.T @ P @ lin.B, lin.B.T @ P @ lin.A), P - Q


def test_terminal_weight_is_the_lqr_cost_to_go(lin):
    C_r = np.zeros((4, 12))
    C_r[np.arange(4), [0, 2, 4, 10]] = 1.0
    P_N = terminal_weight(lin.A, lin.B, C_r, Q_Y, np.eye(4))
    _, ref = _lqr_gain(lin)
    assert np.allclose(P_N, ref) and np.linalg.eigvalsh(P_N).min() > -1e-9


@pytest.mark.parametrize("N", [1, 5])
def test_short_mpc_with_terminal_cost_is_the_infinite_horizon_lqr(lin, N):
    """Away from every constraint, the full MPC with the cost-to-go P_N is the LQR at any N."""
    K, _ = _lqr_gain(lin)
    mpc = MPC(lin, MPCConfig(horizon=N, parametrization=None, terminal_cost=True))
    dx = np.zeros(12)
    dx[[0, 2, 4, 10]] = [0.01, -0.01, 0.005, 0.002]
    ref = lin.x_eq[[0, 2, 4, 10]]
    u = mpc.step(lin.x_eq + dx, ref, lin.u_eq)
    assert mpc.last.ok and mpc.last.slack == 0.0
    assert np.allclose(u - lin.u_eq, -K @ dx, atol=1e-7), (u - lin.u_eq, -K @ dx)
    # without it a horizon of one step sees almost none of the position error
    bare = MPC(lin, MPCConfig(horizon=N, parametrization=None)).step(lin.x_eq + dx, ref, lin.u_eq)
    assert not np.allclose(bare - lin.u_eq, -K @ dx, atol=1e-4)


def test_terminal_cost_is_taken_about_the_disturbed_steady_state(lin):
    """Offset-free: with a constant disturbance and a reference, the short MPC is the LQR on the
    deviation from the steady state (x_s, u_s) that holds the reference under the disturbance."""
    lin_a = augment(lin)
    M = input_target(lin_a)
    K, _ = _lqr_gain(lin)
    mpc = MPC(lin_a, MPCConfig(horizon=5, parametrization=None, terminal_cost=True), u_target=M)
    d = np.array([0.02, -0.01, -0.05, 0.01, -0.01, 0.002])
    x = lin_a.x_eq.copy()
    x[12:] = d
    ref = lin.x_eq[[0, 2, 4, 10]] + np.array([0.01, 0.0, 0.0, 0.0])
    ctl = LoopController(mpc, yaw=False)
    for _ in range(600):  # the linear truth with the disturbance: it settles
        u = ctl.step(x, ref)
        x = lin_a.x_eq + lin_a.A @ (x - lin_a.x_eq) + lin_a.B @ (u - lin_a.u_eq)
    assert np.abs(x[[0, 2, 4, 10]] - ref).max() < 1e-6
    u_s = lin.u_eq + M @ (x - lin_a.x_eq)
    x_s = x.copy()
    dx = np.zeros(18)
    dx[[0, 2]] = [0.003, -0.002]  # a small step off the steady state: the LQR answers
    u = MPC(lin_a, MPCConfig(horizon=5, parametrization=None, terminal_cost=True), u_target=M).step(x_s + dx, ref, u_s)
    assert np.allclose(u - u_s, -K @ dx[:12], atol=1e-7)


def _step_scenario(tmp_path, N, terminal):
    f = tmp_path / f"short{N}{terminal}.toml"
    f.write_text(
        textwrap.dedent(f"""
        [scenario]
        duration = 12.0
        [reference.x]
        steps = [[1.0, 1.0]]
        [controller]
        horizon = {N}
        terminal_cost = {str(terminal).lower()}
        """)
    )
    return load_scenario(f)


@pytest.mark.parametrize("N", [5, 10])
@pytest.mark.parametrize("kind", ["full", "parametrized"])
def test_short_horizons_settle_a_1_m_step_on_the_fmu(fmu_path, tmp_path, N, kind):
    sc = _step_scenario(tmp_path, N, True)
    assert sc.mpc_config(kind).terminal_cost
    r = run_scenario(fmu_path, sc, kind)
    late = r.t >= 8.0
    err = max(np.abs(r.x[late, 0] - 1.0).max(), np.abs(r.x[late, 2]).max())
    print(
        f"N = {N} {kind}: from 8 s max |x - 1|, |y| = {err:.2e} m, x in [{r.x[:, 0].min():.3f}, "
        f"{r.x[:, 0].max():.3f}] m, max angle {np.degrees(np.abs(r.x[:, [6, 8]])).max():.3f} deg"
    )
    assert r.completed and err <= 0.01
    assert r.x[:, 0].max() < 1.3 and r.x[:, 0].min() > -0.05


def test_without_terminal_cost_a_short_horizon_does_not_settle(fmu_path, tmp_path):
    r = run_scenario(fmu_path, _step_scenario(tmp_path, 10, False), "full")
    late = r.t >= 8.0
    assert np.abs(r.x[late, 0] - 1.0).max() > 0.5  # the limit cycle of issue 8


def test_angle_margin_is_the_torque_error_of_one_rate_limited_move(lin):
    C_c = np.zeros((2, 12))
    C_c[[0, 1], [6, 8]] = 1.0
    lo, hi = -22.7, 12.8
    b = abs(lin.B[6, 3])  # roll: rotors 2 (-) and 4 (+)
    assert angle_margin(lin.B, C_c, lo, hi, 0.1) == pytest.approx(0.1 * b * (hi - lo), rel=1e-12)
    assert angle_margin(lin.B, C_c, lo, hi, 0.0) == 0.0
    m0 = MPC(lin, MPCConfig(parametrization=None, horizon=5))
    m1 = MPC(lin, MPCConfig(parametrization=None, horizon=5, torque_uncertainty=0.1))
    assert m0.angle_margin == 0.0
    assert m1.angle_margin == pytest.approx(angle_margin(lin.B, C_c, m1.delta_min, m1.delta_max, 0.1))
    # the angle rows' bounds move in by exactly the margin
    rows = m0.qp.angle_rows
    assert np.allclose(
        m0.qp.c_hi[rows][np.isfinite(m0.qp.c_hi[rows])] - m1.angle_margin,
        m1.qp.c_hi[rows][np.isfinite(m1.qp.c_hi[rows])],
    )


@pytest.mark.parametrize(
    "fields, match",
    [
        ({"torque_uncertainty": 1.0}, "torque_uncertainty"),
        ({"torque_uncertainty": -0.1}, "torque_uncertainty"),
        ({"torque_uncertainty": 0.9, "angle_limit_deg": 1.0}, "torque_uncertainty.*leaves no room"),
        ({"terminal_cost": "yes"}, "terminal_cost"),
    ],
)
def test_bad_terminal_and_margin_fields(lin, fields, match):
    with pytest.raises(ValueError, match=match):
        MPC(lin, MPCConfig(parametrization=None, horizon=5, **fields))


def test_scenario_defaults_and_keys(tmp_path):
    paper = load_scenario("paper")
    new = load_scenario("heavy_windy")
    for kind in ("full", "parametrized"):
        assert not paper.mpc_config(kind).terminal_cost and paper.mpc_config(kind).torque_uncertainty == 0.0
        assert new.mpc_config(kind).terminal_cost
        # the full MPC's margin covers +-30 % inertia (issue 17, tests/test_robust.py)
        assert new.mpc_config(kind).torque_uncertainty == (0.3 if kind == "full" else 0.15)
        assert new.virtual_input[kind]  # no per-scenario switch any more
        assert paper.mpc_config(kind).slack_weight == 1e7 and new.mpc_config(kind).slack_weight == 1e9
    f = tmp_path / "bad.toml"
    f.write_text("[scenario]\nduration = 2.0\n[controller]\nterminal_cost = 1\n")
    with pytest.raises(ScenarioError, match="controller.terminal_cost"):
        load_scenario(f)


FLIGHT_181 = {  # random flight 181 of `quadmpc robustness` (seed 1), full precision
    "scenario": {"name": "random_181", "duration": 20.0, "tau_s": 0.05},
    "plant": {
        "m": 0.49174806980595154,
        "Ixx": 0.003454947296087255,
        "Iyy": 0.002782802055658765,
        "Izz": 0.008957792804518827,
    },
    "disturbance": [
        {"kind": k, "axis": a, "shape": "step", "start": 1.6146752326298253, "amplitude": v}
        for k, a, v in (
            ("force", "x", -0.1455699525229907),
            ("force", "y", 0.17635302779884893),
            ("force", "z", -0.4844839564044874),
            ("torque", "phi", -0.009302869002607614),
            ("torque", "theta", -0.0029465147989774752),
            ("torque", "psi", 0.0032343474680735524),
        )
    ],
    "reference": {
        "x": {"initial": 0.0, "steps": [[2.1095618532258618, -10.294157663626123]]},
        "y": {"initial": 0.0, "steps": [[2.1095618532258618, 15.980834360686423]]},
        "z": {"initial": 10.0, "steps": [[2.1095618532258618, -5.30015711898991]]},
        "psi": {"initial": 0.0, "steps": [[2.1095618532258618, -0.9090325738781306]]},
    },
}


def test_angle_penalty_outweighs_the_terminal_cost(fmu_path):
    """A 19 m trip at the angle limit with -27 % pitch inertia: with the paper's slack weight 1e7
    the full MPC traded its angle bound for the cost-to-go of the remaining 13 m error and tilted
    to 20.9 deg (measured; chaotic: rounding the flight's numbers to 6 digits gave 5.21 deg); the
    default of new scenarios, 1e9, keeps the L-infinity penalty exact (5.18 deg measured with
    torque_uncertainty 0.1, 5.09 deg with the default 0.15)."""
    from cosim.scenario import parse_scenario

    sc = parse_scenario(FLIGHT_181, "flight 181")
    assert sc.mpc_config("full").slack_weight == 1e9
    r = run_scenario(fmu_path, sc, "full")
    peak = np.degrees(np.abs(r.x[:, [6, 8]])).max()
    print(f"flight 181, full MPC: max angle {peak:.3f} deg, largest slack {np.degrees(r.slack.max()):.3f} deg")
    assert r.completed and peak < 5.5 and np.degrees(r.slack.max()) < 1.0


def test_cli_refuses_a_margin_with_no_room_left(tmp_path, capsys):
    from cosim import cli

    f = tmp_path / "tight.toml"
    f.write_text("[scenario]\nduration = 2.0\n[controller]\nangle_limit_deg = 1.0\ntorque_uncertainty = 0.9\n")
    assert cli.main(["run", str(f), "--out", str(tmp_path / "out"), "--quiet", "--no-figures"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "controller.torque_uncertainty" in err[0] and "no room" in err[0], err
    assert not (tmp_path / "out").exists()

"""Issue 17, beyond the paper: a full MPC that survives model error (input-rate weight Q_du, rate
reserve, angle margin), a speed the angle box can brake (max_speed), solves that stay short on
infeasible QPs (relaxation of the angle bounds), and honest verdicts (completed, completed with
violations, lost, stopped) with loss of control on tilt and yaw rate."""
from __future__ import annotations

import json

import numpy as np
import pytest

from controller import MPC, MPCConfig
from controller.mpc import speed_bounds, speed_steps
from controller.qp import build_qp, selection
from cosim import cli
from cosim.build import run_scenario
from cosim.scenario import ScenarioError, load_scenario, parse_scenario

ISSUE_PLANT = {"m": 0.6024, "Ixx": 2.83e-3, "Iyy": 3.30e-3, "Izz": 9.48e-3}   # issue 17's lighter airframe
# the full MPC as it flew before issue 17 (the paper's slack weighting, no rate weight, reserve or speed bound)
BEFORE = {"Q_du": [0.0] * 4, "rate_reserve": 0.0, "torque_uncertainty": 0.15, "max_speed": "none",
          "slack_quadratic": 100.0}


@pytest.fixture(scope="module")
def lin(model):
    return model.discretize(0.05)


def _peak(r) -> float:
    return float(np.degrees(np.abs(r.x[:, [6, 8]])).max())


# ------------------------------------------------------------------ keys, defaults, validation

@pytest.mark.parametrize("body, match", [
    ("[controller]\nQ_du = [1.0, 1.0]\n", r"controller\.Q_du: needs 4 weights"),
    ("[controller]\nQ_du = [1.0, -1.0, 1.0, 1.0]\n", r"controller\.Q_du\[1\]: = -1.0 is out of range"),
    ("[controller]\nrate_reserve = 1.0\n", r"controller\.rate_reserve: = 1.0 is out of range \[0, 1\)"),
    ("[controller.full]\nrate_reserve = -0.1\n", r"controller\.full\.rate_reserve: = -0.1 is out of range"),
    ("[controller]\nmax_speed = \"fast\"\n", r"controller\.max_speed: = 'fast': allowed a speed"),
    ("[controller]\nmax_speed = 0.0\n", r"controller\.max_speed: = 0.0 is out of range \(0, 1000\]"),
    ("[controller]\nmax_speed = true\n", r"controller\.max_speed: must be a number"),
    ("[controller]\nslack_quadratic = 0.0\n", r"controller\.slack_quadratic: = 0.0 is out of range"),
    ("[loss_of_control]\ntilt_multiple = 1.0\n", r"loss_of_control\.tilt_multiple: = 1.0 is out of range \(1, 100\]"),
    ("[loss_of_control]\nyaw_rate = 0\n", r"loss_of_control\.yaw_rate: = 0 is out of range"),
])
def test_bad_robustness_keys(tmp_path, body, match):
    f = tmp_path / "bad.toml"
    f.write_text("[scenario]\nduration = 2.0\n" + body)
    with pytest.raises(ScenarioError, match=match):
        load_scenario(f)


@pytest.mark.parametrize("fields, match", [
    ({"Q_du": (1.0, 1.0, 1.0)}, "Q_du"), ({"Q_du": (-1.0, 0.0, 0.0, 0.0)}, "Q_du"),
    ({"rate_reserve": 1.0}, "rate_reserve"), ({"max_speed": "slow"}, "max_speed"), ({"max_speed": -2.0}, "max_speed"),
    ({"slack_quadratic": 0.0}, "slack_quadratic"),
])
def test_bad_mpc_config_fields(lin, fields, match):
    with pytest.raises(ValueError, match=f"MPCConfig.{match}"):
        MPC(lin, MPCConfig(parametrization=None, horizon=5, **fields))


def test_defaults_of_new_scenarios_and_the_papers():
    paper, new = load_scenario("paper"), load_scenario("heavy_windy")
    for kind in ("full", "parametrized"):
        p, n = paper.mpc_config(kind), new.mpc_config(kind)
        assert (p.max_speed, p.rate_reserve, p.slack_quadratic, tuple(p.Q_du)) == (None, 0.0, 100.0, (0.0,) * 4)
        assert n.max_speed == "auto" and n.slack_quadratic == n.slack_weight == 1e9
    full, par = new.mpc_config("full"), new.mpc_config("parametrized")
    assert tuple(full.Q_du) == (30.0,) * 4 and full.rate_reserve == 0.5 and full.torque_uncertainty == 0.3
    assert tuple(par.Q_du) == (0.0,) * 4 and par.rate_reserve == 0.0 and par.torque_uncertainty == 0.15
    # set in [controller], a key counts for both controllers
    sc = parse_scenario({"scenario": {"duration": 1.0}, "controller": {"rate_reserve": 0.2, "max_speed": "none"}})
    assert sc.mpc_config("full").rate_reserve == 0.2 and sc.mpc_config("full").max_speed is None
    assert paper.loss_of_control.tilt_multiple == 3.0 and paper.loss_of_control.yaw_rate == pytest.approx(2 * np.pi)


# ------------------------------------------------------------------ the QP terms

def test_input_rate_weight_is_the_cost_of_the_moves_differences(lin):
    """1/2 z'Hz + f'z with Q_du grows by exactly sum_i (v_i - v_{i-1})' Q_du (v_i - v_{i-1}),
    v_{-1} = u(k-1) - u_eq, over the QP without it, for any moves z (full and parametrized)."""
    rng = np.random.default_rng(4)
    N, m, n = 6, 4, 12
    Q = np.diag([3.0, 5.0, 7.0, 11.0])
    C_r, C_c = selection((0, 2, 4, 10), n), selection((6, 8), n)
    args = (lin.A, lin.B, lin.x_eq, lin.u_eq, N, np.diag([50.0, 50.0, 100.0, 100.0]), np.eye(m), C_r, C_c,
            -np.ones(2), np.ones(2), np.zeros(m), np.full(m, 250.0), np.full(m, -20.0), np.full(m, 12.0))
    P = MPCConfig().parametrization.matrix(N, m, lin.tau_s)
    for basis in (None, P):
        plain = build_qp(*args, P=basis, soft=False)
        rated = build_qp(*args, P=basis, soft=False, Q_du=Q)
        dx, ref, du_prev = rng.normal(size=n), rng.normal(size=N * 4), rng.normal(size=m)
        for _ in range(3):
            z = rng.normal(size=plain.H.shape[0])
            v = (plain.to_moves @ z).reshape(N, m)
            d = np.diff(np.vstack([du_prev, v]), axis=0)
            extra = float(np.einsum("ij,jk,ik->", d, Q, d)) - du_prev @ Q @ du_prev   # the constant is z-free

            def cost(qp):
                f = qp.Fd @ np.r_[dx, ref] + qp.f_c + (0.0 if qp.Fu is None else qp.Fu @ du_prev)
                return 0.5 * z @ qp.H @ z + f @ z
            assert cost(rated) - cost(plain) == pytest.approx(extra, rel=1e-9, abs=1e-6)


def test_rate_reserve_tightens_every_move_but_the_first(lin):
    a = MPC(lin, MPCConfig(parametrization=None, horizon=6, soft_constraints=False, remove_redundant_rows=False))
    b = MPC(lin, MPCConfig(parametrization=None, horizon=6, soft_constraints=False, remove_redundant_rows=False,
                           rate_reserve=0.5))
    rows = slice(a.qp.angle_rows.stop, a.qp.angle_rows.stop + 6 * 4)
    assert np.allclose(b.qp.c_hi[rows][:4], a.qp.c_hi[rows][:4])
    assert np.allclose(b.qp.c_hi[rows][4:], 0.5 * a.qp.c_hi[rows][4:])
    assert np.allclose(b.qp.c_lo[rows][4:], 0.5 * a.qp.c_lo[rows][4:])


def test_speed_bound_is_the_braking_the_box_leaves_against_the_disturbance(lin):
    """auto: x_dot + T d_x within g lim T (and y), T the horizon: in a tailwind d the speed toward
    it is bounded by (a - d) T, the speed against it by (a + d) T."""
    from controller.offset_free import augment

    lin_a = augment(lin)
    lim, T = np.radians(4.76), 2.5
    C_v, v_max = speed_bounds(lin_a, lim, T, "auto")
    assert v_max == pytest.approx(np.full(2, 9.81 * lim * T), rel=1e-3)
    d = np.zeros(18)
    d[13] = 0.6                                         # d_y_dd: a tailwind along +y [m/s^2]
    for vy, ok in ((v_max[1] - 0.6 * T - 1e-3, True), (v_max[1] - 0.6 * T + 1e-3, False),
                   (-v_max[1] - 0.6 * T + 1e-3, True), (-v_max[1] - 0.6 * T - 1e-3, False)):
        x = d.copy()
        x[3] = vy
        assert (abs(C_v[1] @ x) <= v_max[1]) == ok
    assert np.flatnonzero(speed_steps(50)).tolist() == [9, 19, 29, 39, 49]
    C_n, v_n = speed_bounds(lin, lim, T, 3.0)
    assert v_n.tolist() == [3.0, 3.0] and not np.any(C_n[:, 12:])


def test_relaxation_gives_the_soft_qps_least_slack(lin):
    """A state the angle box cannot hold (rolling at 100 deg/s at the limit): the hard-first QP is
    infeasible, and relaxing the angle bounds finds the soft QP's slack within 1/8 of its bracket,
    with rotor commands of the same QP."""
    cfg = dict(parametrization=None, horizon=20, slack_weight=1e9, slack_quadratic=1e9)
    soft = MPC(lin, MPCConfig(**cfg, solver_options={"relax_infeasible": 0}))
    relax = MPC(lin, MPCConfig(**cfg))
    xi = lin.x_eq.copy()
    xi[6], xi[7] = np.radians(4.9), np.radians(100.0)
    ref = np.array([0.0, 0.0, 10.0, 0.0])
    u_soft, u_relax = soft.step(xi, ref), relax.step(xi, ref)
    s, r = soft.last.slack, relax.last.slack
    print(f"soft QP slack {np.degrees(s):.4f} deg ({soft.last.iterations} iterations), relaxed "
          f"{np.degrees(r):.4f} deg ({relax.last.iterations} iterations), |du| {np.abs(u_soft - u_relax).max():.3g}")
    assert s > 1e-3 and relax.solver.relaxed_solves == 1
    assert s - 1e-9 <= r <= s * 1.13
    assert np.abs(u_soft - u_relax).max() < 5.0 and np.all(np.isfinite(u_relax))


# ------------------------------------------------------------------ on the plant FMU

def _doc(plant, ref, duration, controller=None, dist=(), loss=None):
    d = {"scenario": {"name": "robust", "duration": duration}, "plant": plant, "reference": ref,
         "disturbance": list(dist), "controller": dict(controller or {})}
    if loss:
        d["loss_of_control"] = loss
    return d


def test_full_mpc_holds_the_box_on_the_issues_lighter_airframe(fmu_path, monkeypatch):
    """m +24 %, roll/pitch inertia -26 / -14 %, yaw +24 %, steps in y and x and a turn. Before, the
    full MPC's infeasible QPs went to the soft QP, whose exact-penalty weights made DAQP cycle
    (3900 iterations) and the roll oscillation grew: lost at 3 x the limit. Relaxing the angle
    bounds instead keeps it flying (5.47 deg); the defaults of new scenarios keep it in the box."""
    from controller.solvers import daqp_solver

    ref = {"x": {"steps": [[3.9, -9.7]]}, "y": {"steps": [[3.35, -17.1]]}, "psi": {"steps": [[6.65, 0.456]]}}
    old = parse_scenario(_doc(ISSUE_PLANT, ref, 8.0, {"full": BEFORE}), "before")
    relaxed = run_scenario(fmu_path, old, "full")
    now = run_scenario(fmu_path, parse_scenario(_doc(ISSUE_PLANT, ref, 8.0), "now"), "full")
    monkeypatch.setitem(daqp_solver.OWN_SETTINGS, "relax_infeasible", 0)
    before = run_scenario(fmu_path, old, "full")
    print(f"issue's airframe, full MPC: before {_peak(before):.2f} deg ({before.stop_reason}, "
          f"{before.iterations.max()} iterations), relaxation only {_peak(relaxed):.3f} deg, now {_peak(now):.3f} deg")
    assert not before.completed and "envelope" in before.stop_reason and before.iterations.max() > 1000
    assert relaxed.completed and 5.05 < _peak(relaxed) < 6.0 and relaxed.iterations.max() < 400
    assert now.completed and _peak(now) <= 5.05 and np.abs(now.x[:, 11]).max() < 1.0


@pytest.mark.parametrize("kind", ["full", "parametrized"])
def test_tailwind_step_does_not_run_away(fmu_path, kind):
    """A 20 m y step with a steady 0.3 N tailwind along it (76 % of what the box holds): the
    horizon could not see the braking and both MPCs ran 47-50 m past the target; with the speed
    bound (here about 0.4-0.5 m/s: the box leaves 0.16-0.2 m/s^2 of braking) the overshoot stays
    under 1 m."""
    d = _doc({}, {"y": {"steps": [[0.5, 20.0]]}}, 70.0,
             dist=[{"kind": "force", "axis": "y", "shape": "step", "start": 0.0, "amplitude": 0.3}])
    r = run_scenario(fmu_path, parse_scenario(d, "tailwind"), kind)
    y = r.x[:, 2]
    print(f"tailwind, {kind}: overshoot {y.max() - 20:.3f} m, top speed {r.x[:, 3].max():.2f} m/s, "
          f"|y - 20| at 70 s {abs(y[-1] - 20):.3f} m")
    assert r.completed and y.max() - 20.0 <= 1.0 and abs(y[-1] - 20.0) < 0.05


def test_verdicts_in_the_summary_and_exit_status(fmu_path, tmp_path, capsys):
    """Roll inertia -25 %: before, the full MPC peaked at 5.26 deg: completed with violations
    (exit 3), and how far and when; a yaw-rate limit below the turn's rate: lost (exit 1), and the
    parametrized MPC is flown all the same."""
    f = tmp_path / "viol.toml"
    f.write_text(json_to_toml(_doc({"Ixx": 0.75 * 3.8278e-3, "Iyy": 0.75 * 3.8278e-3},
                                   {"y": {"steps": [[0.5, 10.0]]}}, 2.5, {"full": BEFORE})))
    out = tmp_path / "viol"
    assert cli.main(["run", str(f), "--controller", "full", "--out", str(out), "--quiet", "--no-figures"]) == 3
    text = capsys.readouterr().out
    s = json.loads((out / "summary.json").read_text())["controllers"]["full"]
    v = s["violations"][0]
    assert s["verdict"] == "completed with violations" and s["completed"] and v["what"] == "|phi|"
    assert v["beyond_limit_deg"] == pytest.approx(s["max_abs_phi_deg"] - 5.0) and 0.05 < v["beyond_limit_deg"] < 1.0
    assert 0.5 < v["first_time_s"] <= v["peak_time_s"] < 2.5 and v["steps_beyond"] >= 1
    assert "completed with violations" in text and f"at t = {v['peak_time_s']:g} s" in text
    g = tmp_path / "spin.toml"
    g.write_text(json_to_toml(_doc({}, {"psi": {"steps": [[0.2, 1.0]]}}, 2.0, loss={"yaw_rate": 0.1})))
    out = tmp_path / "spin"
    assert cli.main(["run", str(g), "--out", str(out), "--quiet", "--no-figures", "--jobs", "1"]) == 1
    summary = json.loads((out / "summary.json").read_text())["controllers"]
    assert set(summary) == {"full", "parametrized"}
    for kind, s in summary.items():
        assert s["verdict"] == "lost" and "yaw rate" in s["stop_reason"] and s["stop_time"] < 2.0, (kind, s)


def json_to_toml(doc: dict) -> str:
    """The few scenario documents above as TOML text (tables of numbers, strings, arrays)."""
    lines = []

    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(float(v))

    def table(name, tab):
        scalars = {k: v for k, v in tab.items() if not isinstance(v, dict)}
        if scalars or not tab:
            lines.append(f"[{name}]")
            lines.extend(f"{k} = {value(v)}" for k, v in scalars.items())
        for k, v in tab.items():
            if isinstance(v, dict):
                table(f"{name}.{k}", v)

    for name, tab in doc.items():
        if name == "disturbance":
            for d in tab:
                lines.append("[[disturbance]]")
                lines.extend(f"{k} = {value(v)}" for k, v in d.items())
        else:
            table(name, tab)
    return "\n".join(lines) + "\n"


def test_robustness_campaign_reports_verdicts_per_controller(fmu_path):
    from cosim.bench.robustness import AIRFRAMES, format_counts, run_flights

    rep = run_flights(fmu_path, n=2, duration=3.0, seed=5, airframes=False)
    c = rep.counts()
    assert sum(c["verdicts"].values()) == 2 and set(c["by_controller"]) == {"parametrized", "full"}
    assert "within both" in format_counts(c)
    from cosim.bench.robustness import airframe_scenarios
    from controller.model import QuadrotorParameters

    cases = {name: r for name, _, r in airframe_scenarios(QuadrotorParameters.from_fmu(fmu_path))}
    assert len(cases) == len(AIRFRAMES) and "issue_lighter_frame" in cases
    assert cases["issue_lighter_frame"][0] == pytest.approx(1.24, abs=0.01)
    assert any(r[0] > 1 and max(r[1:3]) < 1 for r in cases.values())    # lighter roll/pitch, heavier body


def test_exported_full_mpc_carries_the_rate_weight_and_the_speed_bound(fmu_path, tmp_path):
    """The full MPC of a new scenario (input-rate weight, rate reserve, speed rows) as a controller
    FMU flies as the Python loop does, and its angle-limit parameter moves the speed bound with it
    (g T per rad)."""
    import dataclasses

    from cosim.build import build_controller
    from cosim.export import export_controller
    from cosim.export.runtime import run_scenario_fmu

    tight = {"primal_tol": 1e-12, "dual_tol": 1e-12}
    sc = parse_scenario(_doc({"m": 0.55}, {"x": {"steps": [[0.5, 8.0]]}}, 5.0,
                             dist=[{"kind": "force", "axis": "x", "shape": "step", "start": 0.0, "amplitude": 0.2}]),
                        "export")
    setup = build_controller(sc, "full", fmu_path)
    cfg = setup.mpc.config
    assert setup.mpc.qp.Fu is not None and cfg.max_speed == "auto" and setup.mpc.qp.kept_slacks == 2
    ctrl = export_controller(sc, "full", fmu_path, tmp_path / "Full.fmu", setup=setup)
    py = run_scenario(fmu_path, dataclasses.replace(sc, full_overrides={**sc.full_overrides, "solver": "daqp",
                                                                         "solver_options": tight}), "full")
    fr = run_scenario_fmu(fmu_path, sc, controller_fmu=ctrl, kind="full")
    print(f"full MPC as FMU: max |du| {np.max(np.abs(fr.u - py.u)):.2e} rad/s over {len(fr)} steps")
    assert py.completed and fr.completed and len(fr) == len(py) == 100
    assert np.max(np.abs(fr.u - py.u)) <= 1e-6
    lim = np.radians(cfg.angle_limit_deg - cfg.angle_backoff_deg) - setup.mpc.angle_margin
    assert setup.mpc.output_limit_rate[:2] == pytest.approx(setup.mpc.speed_limit / lim)

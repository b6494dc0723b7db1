"""Co-simulation: the paper scenario end to end on the FMU, mismatch and wind, bad scenario
files, interrupted runs, the CLI."""

from __future__ import annotations

import dataclasses
import json
import textwrap

import numpy as np
import pytest

from cosim import cli
from cosim.build import build_controller, run_scenario
from cosim.results import read_csv, read_summary, summarize, write_results
from cosim.scenario import Disturbance, ScenarioError, load_scenario

LIMIT = 5.05  # deg: the 5 deg box plus the project's tolerance for the nonlinear plant


@pytest.mark.parametrize("kind", ["full", "parametrized"])
def test_paper_scenario_meets_the_constraints_and_tracks(paper_runs, kind):
    r = paper_runs[kind]
    assert r.completed and len(r) == 1200
    ang = np.degrees(np.abs(r.x[:, [6, 8]]))
    assert ang.max() <= LIMIT, ang.max()
    assert r.u.min() >= 0 and r.u.max() <= 250
    before_40 = (r.t >= 39.0) & (r.t < 40.0)
    assert np.all(np.abs(r.x[before_40][:, [0, 2]] - 10) < 0.05)  # x, y settled at 10 m
    end = r.t >= 59.0
    assert np.all(np.abs(r.x[end][:, [0, 2, 4]]) < 0.05)  # x, y, z settled at 0
    assert np.abs(r.x[:, 10]).max() < np.radians(1)  # psi stays near 0
    assert not r.fallback.any()


def test_full_and_parametrized_responses_are_close(paper_runs):
    a, b = paper_runs["full"], paper_runs["parametrized"]
    d = np.abs(a.x[:, [0, 2, 4]] - b.x[:, [0, 2, 4]]).max(axis=0)
    # measured: at most x 1.51 m, y 1.51 m, z 0.12 m, during the transients, where the full MPC
    # overshoots more (2.2 m against 1.1 m); the RMS distance is what says "similar" (docs/explanation/paper.md)
    assert np.all(d < 2.0), d
    rms = np.sqrt(np.mean((a.x[:, [0, 2, 4]] - b.x[:, [0, 2, 4]]) ** 2, axis=0))
    assert np.all(rms < 0.5), rms


def test_parametrized_is_much_cheaper_per_step(paper_runs):
    # no wall-clock threshold: the number of QP variables is what the parametrization buys
    assert paper_runs["full"].n_variables == 202 and paper_runs["parametrized"].n_variables == 10


def test_summary_metrics(paper_runs):
    s = summarize(paper_runs["parametrized"])
    assert s["completed"] and s["constraints_held"]
    assert s["max_abs_theta_deg"] == pytest.approx(np.degrees(np.abs(paper_runs["parametrized"].x[:, 8])).max())
    xs = s["steps_response"]["x"]
    assert [e["time"] for e in xs] == [10.0, 40.0]
    assert 8 < xs[0]["settling_time"] < 13 and 2 < xs[0]["rise_time"] < 5
    assert s["fallback_steps"] == 0 and s["step_time_s"]["median"] > 0


def _variant(sc, **changes):
    return dataclasses.replace(sc, **changes)


def test_heavier_plant_and_wind_step_keep_the_constraints(fmu_path, paper, tmp_path):
    sc = _variant(
        paper,
        duration=30.0,
        plant={"m": 0.486 * 1.2},
        disturbances=(
            Disturbance("force", "x", "step", 15.0, float("inf"), 0.3),
            Disturbance("force", "y", "gust", 22.0, 2.0, -0.5),
        ),
    )
    runs = [run_scenario(fmu_path, sc, k) for k in ("full", "parametrized")]
    summary = write_results(runs, tmp_path)
    for r in runs:
        s = summary["controllers"][r.controller]
        assert r.completed
        assert s["constraints_held"], (r.controller, s["max_abs_phi_deg"], s["max_abs_theta_deg"])
        assert max(s["max_abs_phi_deg"], s["max_abs_theta_deg"]) <= LIMIT
        assert s["max_rotor_speed"] <= 250 and s["min_rotor_speed"] >= 0
    # the heavier plant sits below the altitude reference (no integral action): the result shows it
    assert runs[1].x[int(14 / 0.05), 4] < 9.9


def test_controller_model_mismatch_is_one_line(fmu_path, paper):
    m = build_controller(_variant(paper, model={"m": 0.6}), "parametrized", fmu_path)
    assert m.model.params.m == 0.6 and m.lin.u_eq[0] > 210


# ---------------------------------------------------------------- bad scenario files

BASE = """
[scenario]
duration = 2.0
tau_s = 0.05
"""


@pytest.mark.parametrize(
    "body,match",
    [
        ("[scenario]\nduration = 2.0\ncolour = 'red'\n", r"scenario\.colour: unknown key"),
        ("[scenario]\nduration = 'long'\n", r"scenario\.duration: must be a number"),
        ("[scenario]\nduration = -1.0\n", r"scenario\.duration: = -1.0 is out of range"),
        ("[scenario]\nduration = 2.0\ntau_s = 0.0\n", r"scenario\.tau_s: = 0.0 is out of range \[0.0001, 1\]"),
        ("[scenario]\nduration = 2.03\n", r"scenario\.duration: .* whole number of tau_s"),
        (BASE + "[reference.x]\nsteps = [[1.0]]\n", r"reference\.x\.steps\[0\]: must be \[t, value\]"),
        (BASE + "[reference.x]\nsteps = [[5.0, 1.0]]\n", r"reference\.x\.steps\[0\] time: = 5.0 is out of range"),
        (BASE + "[reference.q]\ninitial = 1.0\n", r"reference\.q: unknown key"),
        (BASE + "[reference.x]\ntype = 'spline'\n", r"reference\.x\.type: = 'spline'"),
        (BASE + "[controller]\nhorizon = 0\n", r"controller\.horizon: = 0 is out of range"),
        (BASE + "[controller]\nhorizon = 2.5\n", r"controller\.horizon: must be an integer"),
        (BASE + "[controller]\nQ_y = [1.0, 2.0]\n", r"controller\.Q_y: needs 4 weights"),
        (BASE + "[controller]\nsolver = 'cplex'\n", r"\[controller\] MPCConfig\.solver = 'cplex'"),
        (BASE + "[controller.parametrization]\nbeta = 0.5\n", r"controller\.parametrization\.beta: = 0.5"),
        (BASE + "[plant]\nm = 0.0\n", r"plant\.m: = 0.0 is out of range \(0, 1e\+06\]"),
        (BASE + "[plant]\nmass = 1.0\n", r"plant\.mass: unknown key"),
        (BASE + "[initial_state]\ntheta = 2.0\n", r"initial_state\.theta: = 2.0 is out of range"),
        (BASE + "[[disturbance]]\nkind = 'wind'\n", r"disturbance\[0\]\.kind: = 'wind'"),
        (BASE + "[[disturbance]]\nkind = 'force'\naxis = 'phi'\n", r"disturbance\[0\]\.axis: = 'phi'"),
        (
            BASE + "[[disturbance]]\nkind = 'force'\naxis = 'x'\nshape = 'gust'\n",
            r"disturbance\[0\]\.duration: is required",
        ),
        ("[scenario\nduration = 1\n", r"not valid TOML"),
    ],
)
def test_bad_scenario_is_rejected_with_file_and_key(tmp_path, body, match, capsys):
    f = tmp_path / "bad.toml"
    f.write_text(body)
    with pytest.raises(ScenarioError, match=match) as exc:
        load_scenario(f)
    assert str(f) in str(exc.value)
    out = tmp_path / "out"
    assert cli.main(["run", str(f), "--out", str(out), "--quiet"]) == 2
    assert "quadmpc: error:" in capsys.readouterr().err
    assert not out.exists()  # nothing misleading written


def test_unknown_scenario_name():
    with pytest.raises(ScenarioError, match="no scenario 'nope'.*paper"):
        load_scenario("nope")


def test_ramps_and_waypoints(tmp_path):
    f = tmp_path / "r.toml"
    f.write_text(
        BASE
        + textwrap.dedent("""
        [reference.x]
        type = "ramps"
        ramps = [[0.5, 1.5, 2.0]]
        [reference.y]
        type = "waypoints"
        waypoints = [[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]]
    """)
    )
    sc = load_scenario(f)
    R = sc.reference_array(np.array([0.0, 0.5, 1.0, 1.5, 1.9]))
    np.testing.assert_allclose(R[:, 0], [0, 0, 1, 2, 2])
    np.testing.assert_allclose(R[:, 1], [0, 0.5, 1, 0.5, 0.1])
    np.testing.assert_allclose(R[:, 2], 10)


# ---------------------------------------------------------------- runs that stop part-way


def test_interrupted_run_leaves_readable_partial_results(fmu_path, paper, tmp_path):
    def interrupt(k, n):
        if k >= 200:
            raise KeyboardInterrupt

    r = run_scenario(fmu_path, _variant(paper, duration=20.0), "parametrized", progress=interrupt)
    assert not r.completed and "interrupted" in r.stop_reason
    assert 200 <= len(r) < 400 and r.stop_time == pytest.approx(len(r) * 0.05)
    write_results([r], tmp_path)
    tab = read_csv(tmp_path / "parametrized.csv")
    assert len(tab) == len(r) and np.all(np.isfinite(tab["x"]))
    s = read_summary(tmp_path)["controllers"]["parametrized"]
    assert s["completed"] is False and s["stop_time"] == pytest.approx(r.stop_time)


def test_plant_error_part_way_keeps_results_and_says_why(fmu_path, paper, tmp_path, capsys):
    f = tmp_path / "flip.toml"
    f.write_text(
        BASE.replace("2.0", "6.0")
        + textwrap.dedent("""
        [loss_of_control]
        attitude_deg = 89.0   # let it flip into the plant's Euler singularity (the default 60 deg stops it earlier)
        tilt_multiple = 100.0 # and 3 x the angle limit
        [[disturbance]]
        kind = "torque"
        axis = "theta"
        shape = "step"
        start = 1.0
        amplitude = 0.9
    """)
    )
    out = tmp_path / "out"
    assert cli.main(["run", str(f), "--controller", "parametrized", "--out", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "stopped at t =" in err and "singularity" in err
    tab = read_csv(out / "parametrized.csv")
    assert 20 < len(tab) < 120
    s = json.loads((out / "summary.json").read_text())["controllers"]["parametrized"]
    assert not s["completed"] and "singularity" in s["stop_reason"]


# ---------------------------------------------------------------- the command line


def test_cli_run_writes_csv_summary_and_five_figures(fmu_path, tmp_path, capsys):
    f = tmp_path / "short.toml"
    f.write_text(BASE.replace("2.0", "3.0") + "[reference.x]\nsteps = [[0.5, 1.0]]\n")
    out = tmp_path / "out"
    assert cli.main(["run", str(f), "--out", str(out), "--fmu", str(fmu_path), "--quiet"]) == 0
    names = {p.name for p in out.iterdir()}
    assert {
        "full.csv",
        "parametrized.csv",
        "summary.json",
        "fig2a_xy.png",
        "fig2b_z_psi.png",
        "fig3_angles.png",
        "fig4_solve_time.png",
        "fig5_rotors.png",
        "fig6_disturbances.png",
    } <= names
    header = (out / "full.csv").read_text().splitlines()[0]
    assert header.startswith("time [s],x_ref [m],y_ref [m],z_ref [m],psi_ref [rad],x [m],x_dot [m/s]")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["versions"]["fmpy"] and summary["versions"]["solver_version"]
    assert set(summary["controllers"]) == {"full", "parametrized"}
    for p in out.glob("*.png"):
        p.unlink()
    assert cli.main(["plot", str(out)]) == 0
    assert len(list(out.glob("fig*.png"))) == 6  # a new scenario has the Kalman filter: fig6_disturbances too


def test_cli_help_for_every_subcommand(capsys):
    for args in (
        ["--help"],
        ["run", "--help"],
        ["plot", "--help"],
        ["fmu", "build", "--help"],
        ["fmu", "validate", "--help"],
        ["compare", "--help"],
        ["bench", "--help"],
    ):
        with pytest.raises(SystemExit) as exc:
            cli.main(args)
        assert exc.value.code == 0
        assert "usage: quadmpc" in capsys.readouterr().out


def test_cli_unknown_solver_is_a_usage_error(capsys):
    assert cli.main(["run", "paper", "--solver", "gurobi", "--quiet"]) == 2
    assert "--solver 'gurobi' is not known" in capsys.readouterr().err

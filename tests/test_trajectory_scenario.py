"""[trajectory] in scenario files: parsing and its errors, Scenario.reference_derivatives for every
reference kind, the packaged scenarios' references unchanged, the figures' psi and rotor limits,
and a short closed-loop flight of the circle on the FMU."""

from __future__ import annotations

import copy
import hashlib
import json
import math
from importlib import resources

import matplotlib.axes
import numpy as np
import pytest
import tomllib

from controller.trajectory import Spline, circle, lemniscate
from cosim import cli
from cosim.scenario import ScenarioError, load_scenario, packaged_scenarios, parse_scenario

CIRCLE = {"type": "circle", "centre": [-2.0, 0.0, 10.0], "radius": 2.0, "period": 4.0, "start": 0.5, "loops": 2}
EIGHT = {"type": "lemniscate", "centre": [0.0, 0.0, 10.0], "amplitude": [5.0, 2.5, 2.0], "period": 10.0}
SNAP = {
    "type": "minimum_snap",
    "waypoints": [[0.0, 0.0, 0.0, 10.0, 0.0], [2.0, 3.0, 1.0, 11.0, 0.5], [5.0, 0.0, 0.0, 10.0, 0.0]],
}


def doc(trajectory: dict | None = None, duration: float = 6.0, **sections) -> dict:
    d = {"scenario": {"duration": duration}, **copy.deepcopy(sections)}
    if trajectory is not None:
        d["trajectory"] = copy.deepcopy(trajectory)
    return d


def test_trajectories_parse_into_the_controller_shapes():
    sc = parse_scenario(doc(CIRCLE, reference={"psi": {"steps": [[1.0, 0.3]]}}), "c.toml")
    assert sc.preview is True  # the default with a trajectory
    t = np.linspace(0.0, 6.0, 121)
    D = sc.reference_derivatives(t)
    assert D.shape == (121, 4, 5)
    want = circle([-2.0, 0.0, 10.0], 2.0, 4.0, start=0.5, loops=2).derivatives(t)
    assert np.array_equal(D[:, :3], want)
    assert np.array_equal(D[:, 3, 0], np.where(t >= 1.0 - 1e-9, 0.3, 0.0)) and np.all(D[:, 3, 1:] == 0)
    assert np.array_equal(sc.reference_array(t), D[:, :, 0])
    assert all(sc.references[c].step_events() == [] for c in ("x", "y", "z"))
    assert not parse_scenario(doc(CIRCLE, scenario={"duration": 6.0, "preview": False}), "c.toml").preview

    e = parse_scenario(doc(EIGHT), "e.toml").reference_derivatives(t)
    assert np.array_equal(e[:, :3], lemniscate([0.0, 0.0, 10.0], [5.0, 2.5, 2.0], 10.0).derivatives(t))
    s = parse_scenario(doc(SNAP), "s.toml")
    w = np.array(SNAP["waypoints"])
    assert np.array_equal(
        s.reference_derivatives(t),
        Spline.through(w[:, 0], w[:, 1:], "minimum_snap", ("x", "y", "z", "psi")).derivatives(t),
    )
    assert parse_scenario(doc(dict(SNAP, type="minimum_jerk")), "j.toml").trajectory.shape.order == 3


def test_per_channel_kinds_have_their_derivatives():
    """Steps: none; ramps and waypoints: the slope between their points, nothing above it."""
    sc = parse_scenario(
        doc(
            reference={
                "x": {"steps": [[1.0, 2.0]]},
                "y": {"type": "ramps", "ramps": [[1.0, 3.0, 4.0], [4.0, 5.0, -1.0]]},
                "z": {"type": "waypoints", "waypoints": [[1.0, 10.0], [2.0, 12.0], [4.0, 11.0]]},
                "psi": {"type": "waypoints", "waypoints": [[0.0, 0.5], [2.0, 0.5], [2.0, 1.0]]},
            }
        ),
        "p.toml",
    )
    t = np.array([0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.5, 5.5])
    D = sc.reference_derivatives(t)
    assert np.array_equal(D[:, :, 0], sc.reference_array(t))
    assert np.all(D[:, 0, 1:] == 0)
    assert np.allclose(D[:, 1, 1], [0, 0, 2, 2, 2, 2, 0, 0, -5, 0])
    assert np.allclose(D[:, 2, 1], [0, 0, 2, 2, -0.5, -0.5, -0.5, -0.5, 0, 0])
    assert np.all(D[:, 3, 1] == 0)  # a jump, not a slope
    assert np.all(D[:, :, 2:] == 0)


# the sha256 of reference_array at 4001 times from -1 s to duration + 1 s and the sample times,
# computed by the code before [trajectory] existed: adding trajectories changes none of them
REFERENCE_DIGESTS = {
    "heavy_windy": "d15f686d5f806851",
    "heavy_windy_noisy": "d15f686d5f806851",
    "paper": "7e9ff5504179ca6e",
    "yaw": "2e8d559766074d17",
}


@pytest.mark.parametrize("name", sorted(REFERENCE_DIGESTS))
def test_existing_scenarios_references_unchanged(name):
    sc = load_scenario(name)
    t = np.r_[np.linspace(-1.0, sc.duration + 1.0, 4001), sc.times()]
    R = sc.reference_array(t)
    assert hashlib.sha256(np.ascontiguousarray(R).tobytes()).hexdigest()[:16] == REFERENCE_DIGESTS[name]
    assert sc.trajectory is None and sc.preview is False
    D = sc.reference_derivatives(t)
    assert np.array_equal(D[:, :, 0], R)
    assert np.all(D[:, :, 2:] == 0)


def test_packaged_trajectories():
    assert {"circle", "eight", "step30"} <= set(packaged_scenarios())
    for name in ("circle", "eight", "step30"):
        sc = load_scenario(name)
        assert sc.mpc_config("full").angle_limit_deg == 30.0
    c, e = load_scenario("circle"), load_scenario("eight")
    for sc, period in ((c, 7.0), (e, 10.0)):
        p = sc.trajectory.shape.phase
        assert sc.preview and p.period == period and (p.end - p.start - p.ramp) / period >= 3  # 3+ turns
        assert sc.trajectory.end <= sc.duration
        t = sc.times()
        D = sc.reference_derivatives(t)
        assert np.allclose(D[0, :3, 0], [0.0, 0.0, 10.0])  # from the hover point
        tilt = np.degrees(np.arctan2(np.hypot(D[:, 0, 2], D[:, 1, 2]), 9.81 + D[:, 2, 2]))
        assert 23.5 < tilt.max() < 25.0  # similar demand, inside 30 deg
    assert np.allclose(np.abs(e.reference_array(e.times())[:, :3] - [0, 0, 10]).max(axis=0), [5.0, 2.5, 2.0], atol=1e-3)


BAD = [  # (trajectory table or whole document, what the message must name)
    ({"centre": [0, 0, 10]}, "trajectory.type: is required"),
    (dict(CIRCLE, type="spiral"), "trajectory.type: = 'spiral': allowed circle"),
    (dict(CIRCLE, radius=0.0), "trajectory.radius"),
    (dict(CIRCLE, radius="2"), "trajectory.radius: must be a number"),
    ({k: v for k, v in CIRCLE.items() if k != "radius"}, "trajectory.radius: is required"),
    (dict(CIRCLE, amplitude=[1, 1, 1]), "trajectory.amplitude: not a key of type = 'circle'"),
    (dict(CIRCLE, speed=1.0), "trajectory.speed: unknown key for type = 'circle'"),
    (dict(CIRCLE, centre=[0, 0]), "trajectory.centre: must be an array of 3"),
    (dict(CIRCLE, centre=[0, 0, 1e5]), r"trajectory.centre\[2\]"),
    (dict(CIRCLE, period=0.1), "trajectory.period: = 0.1 s is shorter than 4 samples"),
    (dict(CIRCLE, ramp=9.0), "trajectory.ramp: = 9 s is longer than loops x period = 8 s"),
    (dict(CIRCLE, ramp=0.0), "trajectory.ramp"),
    (dict(CIRCLE, loops=-1), "trajectory.loops"),
    (dict(CIRCLE, start=6.0), "trajectory.start: = 6 s is not before scenario.duration"),
    (dict(CIRCLE, plane="xx"), "trajectory.plane: = 'xx': allowed xy, xz, yz"),
    (dict(CIRCLE, direction="left"), "trajectory.direction"),
    (dict(CIRCLE, phase_deg=720.0), "trajectory.phase_deg"),
    (dict(EIGHT, amplitude=[0, 0, 0]), "trajectory.amplitude: is all 0"),
    (dict(EIGHT, amplitude=[1, -1, 0]), r"trajectory.amplitude\[1\]"),
    (dict(EIGHT, harmonics=[1, 2.5, 1]), "trajectory.harmonics: .* integers only"),
    (dict(EIGHT, harmonics=[1, 0, 1]), r"trajectory.harmonics\[1\]"),
    (dict(SNAP, waypoints=[[0.0, 0.0, 0.0, 10.0]]), "trajectory.waypoints: has 1 rows"),
    (dict(SNAP, waypoints=[[0.0, 0.0, 10.0], [1.0, 1.0, 10.0]]), r"trajectory.waypoints\[0\]: must be \[t, x, y, z\]"),
    (
        dict(SNAP, waypoints=[[0.0, 0, 0, 10, 0], [1.0, 1, 0, 10]]),
        r"trajectory.waypoints\[1\]: must be \[t, x, y, z, psi\]",
    ),
    (dict(SNAP, waypoints=[[1.0, 0, 0, 10], [1.0, 1, 0, 10]]), r"trajectory.waypoints\[1\]: times must increase"),
    (dict(SNAP, waypoints=[[0.0, 0, 0, 10], [9.0, 1, 0, 10]]), r"trajectory.waypoints\[1\] time"),
    (dict(SNAP, waypoints=[[0.0, 0, 0, 10, 0], [1.0, 1, 0, 10, 7.0]]), r"trajectory.waypoints\[1\] psi"),
    (dict(SNAP, waypoints="a"), "trajectory.waypoints: must be an array"),
    (dict(SNAP, radius=1.0), "trajectory.radius: not a key of type = 'minimum_snap'"),
    (doc(CIRCLE, reference={"x": {"steps": [[1.0, 1.0]]}}), "reference.x: x follows .trajectory."),
    (doc(SNAP, reference={"psi": {"initial": 0.1}}), "reference.psi: psi follows .trajectory."),
    ({"scenario": {"duration": 6.0}, "trajectory": 5}, "trajectory: must be a table"),
]


@pytest.mark.parametrize("bad, names", BAD, ids=[b[1][:40] for b in BAD])
def test_bad_trajectory_keys_are_refused_naming_the_key(bad, names):
    data = bad if "scenario" in bad else doc(bad)
    with pytest.raises(ScenarioError, match=names):
        parse_scenario(data, "t.toml")


@pytest.mark.parametrize(
    "body, names",
    [
        (
            "[trajectory]\ntype = 'circle'\ncentre = [0.0, 0.0, 10.0]\nperiod = 4.0\n",
            "t.toml: trajectory.radius: is required",
        ),
        (
            "[trajectory]\ntype = 'lemniscate'\ncentre = [0.0, 0.0, 10.0]\namplitude = [1.0, 1.0]\nperiod = 4.0\n",
            "t.toml: trajectory.amplitude: must be an array of 3",
        ),
        (
            "[trajectory]\ntype = 'minimum_jerk'\nwaypoints = [[0.0, 0.0, 0.0, 10.0], [0.5, 'a', 0.0, 10.0]]\n",
            r"t.toml: trajectory.waypoints\[1\] x: must be a number",
        ),
    ],
)
def test_cli_exits_2_with_one_line(fmu_path, tmp_path, capsys, body, names):
    f = tmp_path / "t.toml"
    f.write_text("[scenario]\nduration = 2.0\n" + body)
    rc = cli.main(["run", str(f), "--out", str(tmp_path / "out"), "--fmu", str(fmu_path), "--quiet"])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("quadmpc: error: ") and __import__("re").search(names, lines[0]), lines[0]


def test_short_circle_flight_completes(fmu_path):
    """The packaged circle, its first 3 s from a 2 s ramp, flown by the parametrized MPC on the FMU."""
    from cosim.build import run_scenario

    data = tomllib.loads((resources.files("cosim.scenario.packaged") / "circle.toml").read_text())
    data["scenario"]["duration"] = 3.0
    data["controller"]["horizon"] = 20
    data["trajectory"].update(start=0.0, ramp=2.0)
    sc = parse_scenario(data, "circle.toml")
    res = run_scenario(fmu_path, sc, "parametrized")
    assert res.completed, res.stop_reason
    assert len(res) == 60 and np.array_equal(res.ref, sc.reference_array(sc.times()))
    moved = res.ref[-1, :2] - res.ref[0, :2]
    assert np.linalg.norm(moved) > 0.1  # the reference left its start point ...
    assert np.dot(res.x[-1, [0, 2]] - res.x[0, [0, 2]], moved) > 0  # ... and the vehicle followed it
    assert np.degrees(np.abs(res.x[:, [6, 8]])).max() <= 30.05


# ---------------------------------------------------------------- figures (issue 17, item 8)


@pytest.fixture
def drawn(monkeypatch):
    """What the figures draw, all in this process: (axes, label, y data) of each line and the y of
    each horizontal line."""
    monkeypatch.setattr("os.cpu_count", lambda: 1)  # no forked child draws half of them
    lines, hlines = [], []
    plot, axhline = matplotlib.axes.Axes.plot, matplotlib.axes.Axes.axhline

    def rec_plot(self, *args, **kw):
        out = plot(self, *args, **kw)
        lines.append((self, kw.get("label"), np.asarray(out[0].get_ydata(), float)))
        return out

    def rec_axhline(self, y=0, *args, **kw):
        hlines.append(float(y))
        return axhline(self, y, *args, **kw)

    monkeypatch.setattr(matplotlib.axes.Axes, "plot", rec_plot)
    monkeypatch.setattr(matplotlib.axes.Axes, "axhline", rec_axhline)
    return lines, hlines


def test_figures_draw_psi_on_its_references_branch_and_the_rotors_own_limits(tmp_path, drawn):
    """A psi reference of -178 deg flown as 183 deg (one turn the other way) is drawn at -177 deg;
    fig3 and fig5 dash the limits the run recorded (quadmpc plot redraws a run this way): a 30 deg
    box and rotors saturating at 240 rad/s, not the virtual input's bound 244.8 or the defaults."""
    from cosim.figures import plot_results
    from cosim.results import COLUMNS

    n = 20
    row = {c.partition(" [")[0]: np.zeros(n) for c in COLUMNS}
    row["time"] = np.arange(n) * 0.05
    row["z"] = row["z_ref"] = np.full(n, 10.0)
    row["x"] = row["step_time"] = np.linspace(1e-4, 2e-4, n)
    row["psi_ref"] = np.full(n, math.radians(-178.0))
    row["psi"] = np.full(n, math.radians(183.0)) + np.linspace(0, 0.01, n)
    for i in range(1, 5):
        row[f"omega{i}"] = np.full(n, 200.0)
    text = (
        ",".join(COLUMNS)
        + "\n"
        + "\n".join(
            ",".join(repr(float(row[c.partition(" [")[0]][k])) if "status" not in c else "ok" for c in COLUMNS)
            for k in range(n)
        )
    )
    (tmp_path / "parametrized.csv").write_text(text + "\n")
    config = {"angle_limit_deg": 30.0, "u_max": 244.8, "virtual_input": True, "rotor_limits": [0.0, 240.0]}
    (tmp_path / "summary.json").write_text(json.dumps({"controllers": {"parametrized": {"config": config}}}))
    plot_results(tmp_path)
    lines, hlines = drawn
    psi = {label: y for ax, label, y in lines if ax.get_ylabel().startswith("psi")}
    assert np.allclose(psi["reference"], -178.0) and np.allclose(psi["Parametrized MPC"], -177.0, atol=0.6)
    assert hlines[:4] == [-30.0, 30.0, -30.0, 30.0]  # fig3, both axes
    assert sorted(set(hlines[4:])) == [0.0, 240.0] and len(hlines) == 12  # fig5: 2 on each of 4 axes


def test_run_gives_the_figures_the_rotors_own_limits(fmu_path, tmp_path, monkeypatch):
    """On the virtual input (the default of new scenarios) the MPC's bound is nu's, 244.8 rad/s for
    rotors saturating at 240 rad/s: the run records and passes on the plant's [0, 240]."""
    from cosim import figures

    jobs = []
    monkeypatch.setattr(figures, "plot_results", lambda **job: jobs.append(job))
    f = tmp_path / "v.toml"
    f.write_text("[scenario]\nduration = 0.5\n[plant]\nomega_max = 240.0\n[controller]\nhorizon = 10\n")
    out = tmp_path / "out"
    assert (
        cli.main(
            [
                "run",
                str(f),
                "--controller",
                "parametrized",
                "--jobs",
                "1",
                "--out",
                str(out),
                "--fmu",
                str(fmu_path),
                "--quiet",
            ]
        )
        == 0
    )
    config = json.loads((out / "summary.json").read_text())["controllers"]["parametrized"]["config"]
    assert config["virtual_input"] and config["u_max"] > 244.0 and config["rotor_limits"] == [0.0, 240.0]
    assert len(jobs) == 1 and list(jobs[0]["rotor_limits"]) == [0.0, 240.0]

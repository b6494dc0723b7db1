"""Parameter sweeps: sweep files, workers that reuse plant and controller, the local pool and
Dask giving the same table, nothing lost when a worker dies, hangs or the sweep is interrupted."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cosim.compare import compare_sweeps
from cosim.sweep import check_same_plant, run_many
from cosim.sweep import worker as sweepworker
from cosim.sweep.file import SweepError, load_sweep, parse_sweep
from cosim.sweep.table import TableWriter, read_rows

SHORT = """
[sweep]
name = "short"
timeout = 120.0

[base.scenario]
duration = 3.0
[base.reference.x]
steps = [[0.5, 1.0]]
[base.controller]
horizon = 20
[[base.disturbance]]
kind = "force"
axis = "x"
amplitude = 0.0
"""


def sweep_file(tmp_path: Path, axes: str, head: str = SHORT, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(head + axes)
    return p


MASS_CTL = """
[[axis]]
key = "plant.m"
values = [0.46, 0.52]
[[axis]]
key = "controller"
values = ["full", "parametrized"]
"""


def raw_rows(table: Path) -> list[dict]:
    with open(table, newline="") as f:
        return list(csv.DictReader(f))


# ---------------------------------------------------------------- sweep files


@pytest.mark.parametrize(
    "axes, expected",
    [
        ('[[axis]]\nkey = "plant.mass"\nvalues = [0.5]\n', "plant.mass: unknown key"),
        ('[[axis]]\nkey = "plant.m"\nvalues = [0.5, -1.0]\n', "axis plant.m = -1.0: plant.m: = -1.0 is out of range"),
        (
            '[[axis]]\nkey = "disturbance.3.amplitude"\nvalues = [0.1]\n',
            "axis disturbance.3.amplitude = 0.1: disturbance has 1 element(s): no index 3",
        ),
        (
            '[[axis]]\nkey = "disturbance.0.amplitude"\nvalues = [0.1, 99.0]\n',
            "axis disturbance.0.amplitude = 99.0: disturbance[0].amplitude: = 99.0 is out of range [-20, 20]",
        ),
        ('[[axis]]\nkey = "controller.horizon"\nvalues = [20, 2.5]\n', "axis controller.horizon = 2.5"),
        ('[[axis]]\nkey = "controller"\nvalues = ["full", "fast"]\n', "value 'fast': allowed full, parametrized"),
        ('[[axis]]\nkey = "plant.m"\nvalues = [0.5]\nstart = 0.4\n', "give exactly one of values"),
        ('[[axis]]\nkey = "plant.m"\nstart = 0.4\nstop = 0.5\nnum = 0\n', "axis[0] (plant.m).num: must be an integer"),
        ('[[axis]]\nkey = "plant.m"\nsample = "lhs"\nlow = 0.5\nhigh = 0.4\nnum = 3\n', "low = 0.5 must be below high"),
        (
            '[[axis]]\nkey = "plant.m"\nvalues = [0.4, 0.5]\ngroup = "g"\n[[axis]]\nkey = "plant.Ixx"\n'
            'values = [0.004]\ngroup = "g"\n',
            "zipped axes need the same number of values (plant.m has 2, plant.Ixx has 1)",
        ),
        ('[[axis]]\nkey = "plant.m"\nvalues = [0.5, 0.5]\n', "repeats point 0"),
        ('[[axis]]\nkey = "scenario.duration.x"\nvalues = [1.0]\n', "scenario.duration = 3.0 is a value"),
        ('[[axis]]\nkey = "plant.m"\nvalue = [0.5]\n', "axis[0].value: unknown key"),
        ("", "give at least one [[axis]]"),
        ("[[axis]\n", "not valid TOML"),
    ],
)
def test_bad_sweep_files_name_the_axis_and_value(tmp_path, axes, expected):
    with pytest.raises(SweepError) as err:
        load_sweep(sweep_file(tmp_path, axes))
    assert expected in str(err.value)
    assert str(err.value).startswith(str(tmp_path / "s.toml"))


def test_bad_sweep_file_on_the_command_line_is_one_line_and_exit_2(tmp_path, capsys):
    from cosim.cli import main

    f = sweep_file(tmp_path, '[[axis]]\nkey = "plant.m"\nvalues = [0.5, 0.0]\n')
    assert main(["sweep", str(f), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "axis plant.m = 0.0" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()  # nothing ran, nothing written
    assert main(["sweep", str(tmp_path / "missing.toml")]) == 2
    assert main(["sweep", str(tmp_path)]) == 2  # a directory
    (tmp_path / "bin.toml").write_bytes(b"[sweep]\n\xff\xfe")
    assert main(["sweep", str(tmp_path / "bin.toml")]) == 2  # not UTF-8 text
    err = capsys.readouterr().err
    assert "is a directory, not a sweep file" in err and "is not UTF-8" in err and "Traceback" not in err
    assert main(["sweep", str(f), "--workers", "0"]) == 2


def test_axes_expand_as_grid_zip_ranges_and_latin_hypercube():
    doc = {
        "sweep": {"name": "x", "seed": 7},
        "base": {"scenario": {"duration": 1.0}, "disturbance": [{"kind": "force", "axis": "y", "amplitude": 0.0}]},
        "axis": [
            {"key": "plant.m", "values": [0.45, 0.5, 0.55]},
            {"key": "controller.horizon", "start": 10, "stop": 30, "num": 3},
            {"key": "controller", "values": ["full", "parametrized"]},
        ],
    }
    sw = parse_sweep(doc)
    assert len(sw.points) == 18
    assert {p.settings["controller.horizon"] for p in sw.points} == {10, 20, 30}  # integers stay integers
    p = next(p for p in sw.points if p.settings == {"plant.m": 0.55, "controller.horizon": 30, "controller": "full"})
    assert p.data["plant"]["m"] == 0.55 and p.data["controller"]["horizon"] == 30 and p.controller == "full"
    assert len({q.id for q in sw.points}) == 18
    assert [q.id for q in parse_sweep(doc).points] == [q.id for q in sw.points]  # stable ids
    # zipped: side by side
    doc["sweep"]["combine"] = "zip"
    doc["axis"] = [{"key": "plant.m", "values": [0.45, 0.5]}, {"key": "disturbance.0.amplitude", "values": [0.1, 0.2]}]
    sw = parse_sweep(doc)
    assert [(q.settings["plant.m"], q.data["disturbance"][0]["amplitude"]) for q in sw.points] == [
        (0.45, 0.1),
        (0.5, 0.2),
    ]
    # Latin hypercube: each axis's range cut into num strata, one sample in each; reproducible by seed
    del doc["sweep"]["combine"]
    doc["axis"] = [
        {"key": "plant.m", "sample": "lhs", "low": 0.4, "high": 0.6, "num": 8},
        {"key": "controller.parametrization.beta", "sample": "lhs", "low": 2.0, "high": 10.0, "num": 8},
        {"key": "controller", "values": ["full", "parametrized"]},
    ]
    sw = parse_sweep(doc)
    assert len(sw.points) == 16
    m = np.array([q.settings["plant.m"] for q in sw.points if q.controller == "full"])
    beta = np.array([q.settings["controller.parametrization.beta"] for q in sw.points if q.controller == "full"])
    assert sorted(np.floor((m - 0.4) / 0.2 * 8).astype(int)) == list(range(8))
    assert sorted(np.floor((beta - 2.0) / 8.0 * 8).astype(int)) == list(range(8))
    again = parse_sweep(doc)
    assert [q.settings for q in again.points] == [q.settings for q in sw.points]
    doc["sweep"]["seed"] = 8
    assert [q.settings for q in parse_sweep(doc).points] != [q.settings for q in sw.points]


def test_sweep_table_errors_name_the_key():
    base = {"scenario": {"duration": 1.0}}
    for sweep, expected in [
        ({"maps": ["speed"]}, "sweep.maps: = ['speed']: a list of metrics from"),
        ({"combine": "cross"}, "sweep.combine: = 'cross': allowed grid"),
        ({"seed": -1}, "sweep.seed: must be a non-negative integer"),
        ({"timeout": 0}, "sweep.timeout: = 0.0 must be > 0 s"),
        ({"name": "a b"}, "sweep.name: = 'a b'"),
        ({"scenario": "nope"}, "no packaged scenario 'nope'"),
        ({"colour": 1}, "sweep.colour: unknown key"),
    ]:
        with pytest.raises(SweepError, match=expected.replace("[", r"\[").replace("(", r"\(")):
            parse_sweep({"sweep": sweep, "base": base, "axis": [{"key": "plant.m", "values": [0.5]}]})


def test_shipped_examples():
    sw = load_sweep("mass_wind")
    assert [len(a.values) for a in sw.axes] == [3, 3, 2] and len(sw.points) == 18
    assert {p.data["disturbance"][0]["amplitude"] for p in sw.points} == {0.0, 0.1, 0.2}
    sw = load_sweep("mass_estimator")
    assert len(sw.points) == 12 and {p.data["estimator"]["kind"] for p in sw.points} == {"none", "kalman"}
    sw = load_sweep("beta_horizon")
    assert len(sw.points) == 12 and {p.controller for p in sw.points} == {"parametrized"}
    assert sw.maps == ("overshoot_x", "settling_time_x", "max_abs_theta_deg")


# ---------------------------------------------------------------- workers


def test_reused_plant_and_controller_give_the_fresh_run(fmu_path, tmp_path):
    """A worker's second visit of a point, after another mass and controller ran on the same
    plant instance and cached controllers, reproduces a fresh run_scenario exactly."""
    from cosim.build import run_scenario
    from cosim.scenario import parse_scenario

    sw = load_sweep(sweep_file(tmp_path, MASS_CTL))
    tasks = [
        {
            "id": p.id,
            "index": p.index,
            "controller": p.controller,
            "settings": p.settings,
            "data": p.data,
            "fmu": str(fmu_path),
            "timeout": None,
            "keep_dir": None,
        }
        for p in sw.points
    ]
    first = sweepworker.run_point(tasks[3])
    for t in tasks[:3]:
        sweepworker.run_point(t)
    again = sweepworker.run_point(tasks[3])
    sc = parse_scenario(sw.points[3].data)
    assert sweepworker.state().controller(sc, sw.points[3].controller, str(fmu_path))[1]  # a cache hit
    fresh = run_scenario(fmu_path, parse_scenario(sw.points[3].data), sw.points[3].controller)
    ref = sweepworker._metrics(fresh)
    assert first["status"] == again["status"] == "completed" and first["steps"] == 60
    for k in ("rms_error_x", "rms_error_z", "max_abs_theta_deg", "steady_error_z", "max_rotor_speed"):
        assert again[k] == first[k] == ref[k], k
    # the heavier plant sags below the reference: the plant really got its mass
    rows = {t["settings"]["plant.m"]: sweepworker.run_point(t) for t in tasks if t["controller"] == "parametrized"}
    assert rows[0.52]["steady_error_z"] < rows[0.46]["steady_error_z"] - 0.05


@pytest.mark.parametrize("fixture", ["fmu_path", "fmu3_path"])
def test_plant_reset_starts_a_new_experiment(request, fixture):
    from cosim.fmu import Plant

    x0 = np.zeros(12)
    x0[4] = 3.0
    with Plant(request.getfixturevalue(fixture), parameters={"m": 0.6}) as p:
        hover = p.get_real(["omega_hover"])[0]
        for k in range(20):
            p.step_to(np.full(4, hover + 5.0), (k + 1) * 0.05)
        p.set_disturbance(np.array([0.3, 0, 0, 0, 0, 0]))
        assert p.state()[4] > 10.0
        p.reset({"m": 0.45}, x0)
        assert p.time == 0.0 and np.array_equal(p.state(), x0)
        assert p.parameters()["m"] == 0.45 and p.get_real(["F_ext_x"])[0] == 0.0
        h = p.get_real(["omega_hover"])[0]
        assert abs(h - np.sqrt(0.45 * 9.81 / (4 * p.parameters()["b"]))) < 1e-9  # sqrt(m g / 4 b)
        for k in range(20):
            p.step_to(np.full(4, h), (k + 1) * 0.05)
        assert np.max(np.abs(p.state() - x0)) < 1e-9  # hovers: the new mass is the one flown


def test_dask_gives_the_pool_table_and_both_cut_a_hanging_point(fmu_path, tmp_path, monkeypatch):
    """Same table from the pool and from a 2-worker Dask LocalCluster; a point that hangs (in
    both) is cut by its timeout, recorded, and not rerun unless asked to (--retry timeout)."""
    axes = MASS_CTL.replace("[0.46, 0.52]", "[0.46, 0.49, 0.52]")
    sw = load_sweep(sweep_file(tmp_path, axes))
    hung = sw.points[1].id
    monkeypatch.setenv(sweepworker.HANG_ENV, hung)
    pool = run_many(sw.points, fmu_path, tmp_path / "pool", sw.axis_keys, workers=2, timeout=2.0, keep_runs=True)
    dask = run_many(sw.points, fmu_path, tmp_path / "dask", sw.axis_keys, workers=2, dask="local", timeout=2.0)
    assert pool.counts == dask.counts == {"completed": 5, "timeout": 1}
    _, rows = read_rows(tmp_path / "pool" / "sweep.csv")
    bad = [r for r in rows if r["status"] != "completed"]
    assert [r["id"] for r in bad] == [hung] and "worker killed" in bad[0]["stop_reason"]
    for p in sw.points:  # --keep-runs: each finished point's CSV and summary
        assert (tmp_path / "pool" / "runs" / p.id / f"{p.controller}.csv").is_file() == (p.id != hung)
    assert run_many(sw.points, fmu_path, tmp_path / "pool", sw.axis_keys).skipped == 6  # a result: not rerun
    assert len(dask.where) == 3 and all(a.startswith("tcp://127.0.0.1:") for a in dask.where)  # loopback only
    changes, only_a, only_b = compare_sweeps(tmp_path / "pool", tmp_path / "dask", atol=0.0)
    assert changes == [] and only_a == only_b == []
    _, rows = read_rows(tmp_path / "dask" / "sweep.csv")
    assert sorted(int(r["index"]) for r in rows) == [0, 1, 2, 3, 4, 5]
    assert "Dask worker was ended" in next(r["stop_reason"] for r in rows if r["status"] == "timeout")
    monkeypatch.delenv(sweepworker.HANG_ENV)  # retried on request: its new row is the one read
    st = run_many(sw.points, fmu_path, tmp_path / "pool", sw.axis_keys, retry=("timeout",))
    assert st.skipped == 5 and st.counts == {"completed": 1}
    _, rows = read_rows(tmp_path / "pool" / "sweep.csv")
    assert len(rows) == 6 and {r["status"] for r in rows} == {"completed"}


def test_dask_batches_stream_rows_and_lose_only_the_hung_and_the_killed_point(fmu_path, tmp_path, monkeypatch):
    """Two Dask tasks of three points: in one the second point hangs, in the other the second
    kills its worker. The first point of each comes back although its task never finishes (rows
    stream as points end), the hung one is cut by its timeout, the killed one is recorded as
    crashed, the third of each is sent again and flown; every point is in the table once."""
    axes = MASS_CTL.replace("[0.46, 0.52]", "[0.46, 0.49, 0.52]")
    sw = load_sweep(sweep_file(tmp_path, axes))
    hung, victim = sw.points[1].id, sw.points[4].id
    monkeypatch.setenv(sweepworker.HANG_ENV, hung)
    monkeypatch.setenv(sweepworker.KILL_ENV, victim)
    order = []
    st = run_many(
        sw.points,
        fmu_path,
        tmp_path / "o",
        sw.axis_keys,
        workers=2,
        dask="local",
        timeout=4.0,
        dask_batch=3,
        progress=lambda row: order.append((row["id"], row["status"])),
    )
    assert st.counts == {"completed": 4, "timeout": 1, "crashed": 1}
    rows = raw_rows(tmp_path / "o" / "sweep.csv")
    assert sorted(r["id"] for r in rows) == sorted(p.id for p in sw.points)  # each point exactly once
    status = {r["id"]: r for r in rows}
    assert status[hung]["status"] == "timeout" and "Dask worker was ended" in status[hung]["stop_reason"]
    assert status[victim]["status"] == "crashed" and "was lost" in status[victim]["stop_reason"]
    ids = [i for i, _ in order]
    assert ids.index(sw.points[0].id) < ids.index(hung)  # streamed before its task was cut
    assert {status[p.id]["status"] for p in sw.points if p.id not in (hung, victim)} == {"completed"}


def test_dask_batches_fall_to_single_points():
    from cosim.sweep import BATCH, batches

    tasks = list(range(240))
    sizes = [len(b) for b in batches(tasks, 2)]
    assert [x for b in batches(tasks, 2) for x in b] == tasks  # consecutive, none lost or repeated
    assert max(sizes) == BATCH and sizes == sorted(sizes, reverse=True) and sizes[-2:] == [1, 1]
    assert [len(b) for b in batches(tasks[:7], 2, size=3)] == [3, 3, 1]


def test_killed_worker_loses_only_its_point_and_a_rerun_completes(fmu_path, tmp_path, monkeypatch):
    axes = MASS_CTL.replace("[0.46, 0.52]", "[0.46, 0.49, 0.52]")
    sw = load_sweep(sweep_file(tmp_path, axes))
    victim = sw.points[2].id
    monkeypatch.setenv(sweepworker.KILL_ENV, victim)
    st = run_many(sw.points, fmu_path, tmp_path / "o", sw.axis_keys, workers=2)
    assert st.counts == {"completed": 5, "crashed": 1}
    rows = raw_rows(tmp_path / "o" / "sweep.csv")
    crashed = [r for r in rows if r["status"] == "crashed"]
    assert [r["id"] for r in crashed] == [victim] and "signal 9" in crashed[0]["stop_reason"]
    monkeypatch.delenv(sweepworker.KILL_ENV)
    st = run_many(sw.points, fmu_path, tmp_path / "o", sw.axis_keys, workers=2)
    assert st.skipped == 5 and st.counts == {"completed": 1}
    rows = raw_rows(tmp_path / "o" / "sweep.csv")
    completed = [r["id"] for r in rows if r["status"] == "completed"]
    assert sorted(completed) == sorted(p.id for p in sw.points)  # every point once, none run twice
    _, last = read_rows(tmp_path / "o" / "sweep.csv")
    assert len(last) == 6 and {r["status"] for r in last} == {"completed"}


def test_ctrl_c_keeps_the_table_and_the_rerun_resumes(fmu_path, tmp_path):
    axes = MASS_CTL.replace("[0.46, 0.52]", "[0.46, 0.49, 0.52]")
    f = sweep_file(tmp_path, axes)
    sw = load_sweep(f)
    out = tmp_path / "o"
    table = out / "sweep.csv"
    cmd = [
        sys.executable,
        "-m",
        "cosim.cli",
        "sweep",
        str(f),
        "--out",
        str(out),
        "--workers",
        "1",
        "--fmu",
        str(fmu_path),
        "--no-figures",
    ]
    env = {**os.environ, sweepworker.HANG_ENV: sw.points[2].id}  # holds the sweep at its third point
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for _ in range(600):
            if table.is_file() and len(raw_rows(table)) >= 2:
                break
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130
    assert "resume with: quadmpc sweep" in err and str(out) in err and "Traceback" not in err
    assert [r["status"] for r in raw_rows(table)] == ["completed", "completed"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "skipped 2 of 6 points" in res.stdout
    ids = [r["id"] for r in raw_rows(table)]
    assert sorted(ids) == sorted(p.id for p in sw.points)  # each point exactly once
    for name, change in (("same.fmu", b""), ("other.fmu", b"/* changed */\n")):  # rezipped, one source edited
        with zipfile.ZipFile(fmu_path) as src, zipfile.ZipFile(tmp_path / name, "w") as dst:
            for n in src.namelist():
                dst.writestr(n, src.read(n) + (change if n.endswith(".c") else b""))
    check_same_plant(out, tmp_path / "same.fmu")  # new zip timestamps, same plant: accepted
    with pytest.raises(ValueError, match="rows flown on another FMU"):
        check_same_plant(out, tmp_path / "other.fmu")


# ---------------------------------------------------------------- tables, compare, figures


def _table(path: Path, rows: list[dict]) -> Path:
    with TableWriter(path, ["plant.m", "disturbance.0.amplitude", "controller"]) as w:
        for r in rows:
            w.append(r)
    return path


def _rows(shift=0.0, fail=None):
    out = []
    grid = [(m, d, c) for m in (0.45, 0.5) for d in (0.0, 0.1) for c in ("full", "parametrized")]
    for i, (m, d, c) in enumerate(grid):
        ok = i != fail
        out.append(
            {
                "id": f"p{i}",
                "index": i,
                "controller": c,
                "plant.m": m,
                "disturbance.0.amplitude": d,
                "status": "completed" if ok else "stopped",
                "stop_reason": "completed" if ok else "plant error",
                "steps": 60,
                "steady_error_x": (d * 1.5 + (shift if i == 3 else 0.0)) if ok else None,
                "steady_error_z": 10 * (0.486 - m),
                "max_abs_theta_deg": 4.9 + d,
                "wall_time": 0.1 * i,
            }
        )
    return out


def test_compare_two_sweep_tables(tmp_path):
    from cosim.cli import main

    a = _table(tmp_path / "a" / "sweep.csv", _rows())
    b = _table(tmp_path / "b" / "sweep.csv", _rows(shift=0.01))
    c = _table(tmp_path / "c" / "sweep.csv", _rows(fail=5))
    changes, only_a, only_b = compare_sweeps(a, b)
    assert [(ch.id, [m[0] for m in ch.metrics]) for ch in changes] == [("p3", ["steady_error_x"])]
    assert abs(changes[0].metrics[0][3] + 0.01) < 1e-12
    assert main(["compare", str(a), str(a)]) == 0
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b")]) == 1
    assert main(["compare", str(a), str(b), "--atol", "0.02"]) == 0
    assert main(["compare", str(a), str(b), "--atol", "-1"]) == 2
    assert main(["compare", str(a), str(b), "--tol", "x=1"]) == 2
    changes, _, _ = compare_sweeps(a, c)
    assert [(ch.id, ch.status) for ch in changes] == [("p5", ("completed", "stopped"))]
    other = _table(tmp_path / "d" / "sweep.csv", [dict(r, id="q" + r["id"]) for r in _rows()])
    assert main(["compare", str(a), str(other)]) == 2


def test_table_survives_a_half_written_line(tmp_path):
    t = _table(tmp_path / "sweep.csv", _rows()[:2])
    with open(t, "a") as f:
        f.write("p9,9,full,0.5")  # a writer killed mid-line
    _table(t, _rows()[2:4])
    _, rows = read_rows(t)
    assert [r["id"] for r in rows] == ["p0", "p1", "p2", "p3"]


def test_figures_mark_the_failed_points(tmp_path):
    from cosim.sweep.figures import plot_sweep

    _table(tmp_path / "sweep.csv", _rows(fail=2))
    files = plot_sweep(tmp_path)
    assert [f.name for f in files] == [
        "metrics_vs_axes.png",
        "map_steady_error_x.png",
        "map_steady_error_z.png",
        "map_max_abs_theta_deg.png",
    ]
    assert all(f.stat().st_size > 10000 for f in files)


def test_failures_become_rows_with_their_reason(fmu_path, tmp_path):
    sw = load_sweep(sweep_file(tmp_path, MASS_CTL))
    p = sw.points[1]
    task = {
        "id": p.id,
        "index": p.index,
        "controller": p.controller,
        "settings": p.settings,
        "data": p.data,
        "fmu": str(fmu_path),
        "timeout": 1e-9,
        "keep_dir": None,
    }
    row = sweepworker.run_point(task)  # the loop cuts itself at its first check
    assert row["status"] == "timeout" and row["stop_reason"].startswith("timeout: still running after")
    row = sweepworker.run_point({**task, "timeout": None, "fmu": str(tmp_path / "no.fmu")})
    assert row["status"] == "error" and "no.fmu" in row["stop_reason"]


def test_controller_cache_key_ignores_only_plant_side_settings():
    base = {"scenario": {"duration": 3.0, "tau_s": 0.05}, "plant": {"m": 0.5}, "controller": {"horizon": 20}}
    key = sweepworker.controller_key
    same = [
        {**base, "plant": {"m": 0.6}},
        {**base, "disturbance": [{"kind": "force"}]},
        {**base, "scenario": {"duration": 9.0, "tau_s": 0.05}},
        {**base, "initial_state": {"z": 3.0}},
    ]
    assert all(key(d, "full", "f.fmu") == key(base, "full", "f.fmu") for d in same)
    other = [
        {**base, "controller": {"horizon": 30}},
        {**base, "model": {"m": 0.6}},
        {**base, "scenario": {"duration": 3.0, "tau_s": 0.1}},
        {**base, "estimator": {"kind": "kalman"}},
    ]
    assert len({key(d, "full", "f.fmu") for d in [base, *other]}) == 5
    assert key(base, "full", "f.fmu") != key(base, "parametrized", "f.fmu")


def test_one_writer_per_table(tmp_path):
    from cosim.sweep.table import TableError

    t = tmp_path / "sweep.csv"
    with TableWriter(t, ["plant.m"]):
        with pytest.raises(TableError, match="another running sweep"):
            TableWriter(t, ["plant.m"])
    with pytest.raises(TableError, match="another sweep's table"):
        TableWriter(t, ["plant.Ixx"])
    TableWriter(t, ["plant.m"]).close()


def test_bench_sweep_throughput_reports_points_per_minute_and_ratios(fmu_path):
    from cosim.bench import sweep_lines, sweep_throughput

    sw = sweep_throughput(fmu_path, quick=True, log=lambda m: None, points=2, with_dask=False)  # Dask: above
    assert [r["case"] for r in sw["rows"]] == ["local pool, 1 worker", "local pool, 2 workers"]
    assert all(r["completed"] == 2 and r["points_per_minute"] > 0 for r in sw["rows"])
    r = sw["ratios"]
    assert r["2 workers / 1 worker"] > 0 and r["2 workers / 1 worker from CPU per point"] > 0
    o = sw["overhead"]
    assert 0 < o["in_worker_median_s"] < o["loop_mean_s"] * 10 and o["overhead_fraction"] > 0
    text = "\n".join(sweep_lines({"sweep": sw}))
    assert text.count("points/min") == 2 and "ratio 2 workers / 1 worker" in text


def test_progress_bar_counts_done_failed_left_and_is_silent_when_disabled(capsys):
    from cosim.sweep import Progress

    bar = Progress(5, enabled=True, already=2)
    bar({"status": "completed"})
    bar({"status": "timeout"})
    err = capsys.readouterr().err
    assert "4/5" in err and "1 failed" in err and "\n" not in err  # one line, redrawn
    bar.close()
    assert capsys.readouterr().err.endswith("\n")  # an unfinished bar ends its line
    quiet = Progress(5, enabled=False)
    quiet({"status": "completed"})
    quiet.close()
    assert capsys.readouterr().err == ""

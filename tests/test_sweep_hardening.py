"""Sweeps under the faults of the second hardening round (issue 18): threads sharing a worker,
a row cut in its last column, two sweeps on one --out, limits refused by arithmetic, a disk that
fills mid-sweep, figures of tables with holes, Dask's log lines beside the progress bar."""

from __future__ import annotations

import errno
import io
import logging
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from cosim.sweep import worker as sweepworker
from cosim.sweep.file import SweepError, load_sweep, parse_sweep
from cosim.sweep.table import TableWriter, finished_ids, read_rows

sys.path.insert(0, str(Path(__file__).parent))
from test_sweep import MASS_CTL, SHORT, _rows, _table, raw_rows, sweep_file  # noqa: E402


def _tasks(sw, fmu_path, timeout=None) -> list[dict]:
    return [
        {
            "id": p.id,
            "index": p.index,
            "controller": p.controller,
            "settings": p.settings,
            "data": p.data,
            "fmu": str(fmu_path),
            "timeout": timeout,
            "keep_dir": None,
        }
        for p in sw.points
    ]


COMPARED = (
    "status",
    "steps",
    "rms_error_x",
    "rms_error_z",
    "max_abs_theta_deg",
    "steady_error_x",
    "steady_error_z",
    "max_rotor_speed",
    "min_rotor_speed",
    "max_rate_per_step",
)


def test_two_threads_of_one_worker_fly_as_two_processes(fmu_path, tmp_path):
    """A Dask worker runs a task in each of its threads at once: each thread gets its own plant
    instance and controllers, and the rows equal those of one thread flying the points in turn
    (before: one shared FMU instance, 'communicationStepSize = -0.4 must be finite')."""
    sw = load_sweep(sweep_file(tmp_path, MASS_CTL.replace("[0.46, 0.52]", "[0.46, 0.48, 0.50, 0.52]")))
    tasks = _tasks(sw, fmu_path)
    alone = {t["id"]: sweepworker.run_point(t) for t in tasks}
    out: dict = {}
    start = threading.Barrier(2)

    def fly(share: list[dict]) -> None:
        start.wait()
        for t in share:
            out[t["id"]] = sweepworker.run_point(t)

    threads = [threading.Thread(target=fly, args=(tasks[k::2],)) for k in range(2)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(120)
    assert len(out) == len(tasks)
    for pid, row in out.items():
        assert row["status"] == "completed", row["stop_reason"]
        for k in COMPARED:
            assert row[k] == alone[pid][k], (pid, k)
    mine = [st for st in sweepworker.all_states() if str(fmu_path) in st.plants]
    assert len({id(st.plants[str(fmu_path)]) for st in mine}) >= 3  # main thread + the two: an instance each


def test_a_row_cut_in_its_last_column_is_not_finished_and_is_flown_again(tmp_path):
    """A writer killed inside a row's last column leaves as many columns as a whole row: without
    its newline it is no point's row (before: counted as finished, then cut: a point lost)."""
    t = _table(tmp_path / "sweep.csv", [{**r, "worker": "node:12345"} for r in _rows()[:3]])
    data = t.read_bytes()
    assert data.endswith(b",node:12345\r\n")
    t.write_bytes(data[:-5])  # the third row cut inside its last cell ("node:12"), the newline gone
    assert len(raw_rows(t)) == 3  # as many columns as a whole row: only the newline tells
    assert finished_ids(t) == {"p0", "p1"}
    _, rows = read_rows(t)
    assert [r["id"] for r in rows] == ["p0", "p1"]
    _table(t, [_rows()[2]])  # the rerun flies p2 again; the partial line is gone
    _, rows = read_rows(t)
    assert [r["id"] for r in rows] == ["p0", "p1", "p2"] and t.read_bytes().endswith(b"\r\n")
    with TableWriter(t, ["plant.m", "disturbance.0.amplitude", "controller"]) as w:
        w.append({**_rows()[3], "stop_reason": "line one\nline two\r\nthree"})  # a reason with line breaks
    _, rows = read_rows(t)
    assert rows[-1]["stop_reason"] == "line one line two three" and t.read_bytes().count(b"\n") == 5


class _FullDisk:
    """A file whose device fills after `room` more bytes: the write that crosses it stores what
    fits, then fails with ENOSPC (as a full file system does); everything else is the real file."""

    def __init__(self, f, room: int):
        self._f, self.room = f, room

    def write(self, data):
        if len(data) <= self.room:
            self.room -= len(data)
            return self._f.write(data)
        self._f.write(data[: self.room])
        self._f.flush()
        self.room = 0
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()


def test_disk_full_mid_sweep_keeps_a_whole_table_and_says_how_to_resume(fmu_path, tmp_path, monkeypatch, capsys):
    """The disk fills while the third row is written (fault injection: the table's file stores
    part of the line, then ENOSPC). The sweep stops with one line naming the table and the cause
    and the command that resumes, the table ends with its last whole row, and the resumed sweep
    completes it (before: internal error: OSError [Errno 28], half a row left behind)."""
    import builtins

    from cosim.cli import main
    from cosim.sweep import table as table_mod

    f = sweep_file(tmp_path, MASS_CTL.replace("[0.46, 0.52]", "[0.46, 0.49, 0.52]"))
    out = tmp_path / "o"
    real_open = builtins.open

    def filling_open(path, mode="r", *args, **kwargs):
        fobj = real_open(path, mode, *args, **kwargs)
        if Path(path).name == "sweep.csv" and ("a" in mode or "w" in mode):
            return _FullDisk(fobj, 1900)  # the header (650 bytes) and two rows (~470 bytes each) fit
        return fobj

    monkeypatch.setattr(table_mod, "open", filling_open, raising=False)
    cmd = ["sweep", str(f), "--out", str(out), "--workers", "1", "--fmu", str(fmu_path), "--no-figures"]
    assert main(cmd) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "internal error" not in err and "Traceback" not in err
    assert f"cannot append to {out / 'sweep.csv'} (No space left on device)" in err
    assert "of 6 points are in" in err and f"resume with: quadmpc sweep {f} --out {out}" in err
    data = (out / "sweep.csv").read_bytes()
    assert data.endswith(b"\r\n") and 1 <= len(raw_rows(out / "sweep.csv")) < 6
    kept = {r["id"]: r for r in raw_rows(out / "sweep.csv")}
    monkeypatch.undo()
    assert main(cmd) == 0
    rows = raw_rows(out / "sweep.csv")
    assert sorted(r["id"] for r in rows) == sorted(p.id for p in load_sweep(f).points)  # each once
    assert all(r == kept[r["id"]] for r in rows if r["id"] in kept)  # none rewritten


def test_second_sweep_on_the_same_out_is_refused_before_it_touches_it(fmu_path, tmp_path, capsys):
    """While one sweep runs (held by a point that hangs until its timeout cuts it), another
    sweep file on the same --out is refused with one line and exit 2 before it writes anything:
    the first's plan is unchanged and it ends with all its points and its figures."""
    from cosim.cli import main

    f1 = sweep_file(tmp_path, MASS_CTL)
    f2 = sweep_file(tmp_path, MASS_CTL.replace("[0.46, 0.52]", "[0.47, 0.51]"), name="other.toml")
    sw = load_sweep(f1)
    out = tmp_path / "o"
    env = {**os.environ, sweepworker.HANG_ENV: sw.points[1].id}
    first = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cosim.cli",
            "sweep",
            str(f1),
            "--out",
            str(out),
            "--workers",
            "1",
            "--fmu",
            str(fmu_path),
            "--timeout",
            "3",
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        for _ in range(600):
            if (out / "sweep.csv").is_file() and len(raw_rows(out / "sweep.csv")) >= 1:
                break
            time.sleep(0.1)
        plan = (out / "sweep.json").read_bytes()
        assert first.poll() is None
        assert main(["sweep", str(f2), "--out", str(out), "--fmu", str(fmu_path)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "another quadmpc sweep" in err and str(out) in err
        assert f"pid {first.pid}" in err and "internal error" not in err
        assert (out / "sweep.json").read_bytes() == plan
        stdout, stderr = first.communicate(timeout=120)
    finally:
        if first.poll() is None:  # a failed assertion: SIGTERM first, so it ends its hung worker too
            first.terminate()
            try:
                first.wait(30)
            except subprocess.TimeoutExpired:
                first.kill()
    assert first.returncode == 1, stderr
    assert "short: 4 of 4 points" in stdout and "figures: " in stdout
    hung = next(line for line in stdout.splitlines() if sw.points[1].id in line)
    assert ": timeout: no result" in hung and "timeout: timeout:" not in stdout  # said once


@pytest.mark.parametrize("value", ["inf", "1e308", "nan", "0", "-1", "1e6000"])
def test_timeout_out_of_range_is_refused_with_the_range(tmp_path, capsys, value):
    from cosim.cli import main

    f = sweep_file(tmp_path, '[[axis]]\nkey = "plant.m"\nvalues = [0.5]\n')
    assert main(["sweep", str(f), "--timeout", value, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--timeout" in err and "(0, 1e+06] s" in err and "internal error" not in err
    assert not (tmp_path / "o").exists()


def test_limits_are_checked_by_arithmetic_before_anything_is_built(tmp_path):
    """sweep.timeout = 1e308 names its range; a 1e5 x 1e5 grid and a 90,000-point sweep are
    refused from their sizes alone, before a point is built or validated (before: MemoryError,
    or minutes of validation)."""
    with pytest.raises(SweepError, match=r"sweep.timeout: = 1e\+308 is out of range \(0, 1e\+06\] s"):
        load_sweep(
            sweep_file(
                tmp_path,
                '[[axis]]\nkey = "plant.m"\nvalues = [0.5]\n',
                head=SHORT.replace("timeout = 120.0", "timeout = 1e308"),
            )
        )
    grid = {
        "sweep": {"name": "g"},
        "base": {"scenario": {"duration": 1.0}},
        "axis": [
            {"key": "plant.m", "start": 0.4, "stop": 0.6, "num": 300},
            {"key": "controller.horizon", "values": list(range(10, 310))},
        ],
    }
    with pytest.raises(SweepError, match=r"300 x 300 = 90,000 points: at most 20,000 in one sweep"):
        parse_sweep(grid)
    grid["axis"] = [
        {"key": "plant.m", "start": 0.4, "stop": 0.6, "num": 100000},
        {"key": "plant.Ixx", "start": 0.004, "stop": 0.006, "num": 100000},
    ]
    with pytest.raises(SweepError, match=r"100,000 x 100,000 = 10,000,000,000 points: at most 20,000"):
        parse_sweep(grid)
    grid["axis"] = [{"key": "plant.m", "sample": "lhs", "low": 0.4, "high": 0.6, "num": 90000}]
    with pytest.raises(SweepError, match=r"90,000 points"):
        parse_sweep(grid)


def _captured_figures(monkeypatch) -> list:
    from matplotlib.figure import Figure

    figs = []
    save = Figure.savefig

    def keep(self, path, *args, **kwargs):
        figs.append((Path(path).name, self))
        return save(self, path, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", keep)
    return figs


def test_figure_means_are_not_skewed_by_missing_points(tmp_path, monkeypatch):
    """One point of a grid did not complete: the mean line over the other axes skips that axis
    value (a mean of fewer points is drawn hollow with its count k/n) instead of dipping; a
    metric no completed point has a value for gets no panel and no map."""
    from cosim.sweep.figures import axis_means, plot_sweep

    rows = _rows(fail=None)
    for r in rows:  # steady_error_x = 1.5 d, and a metric that is NaN at every point
        r["settling_time_x"] = None
        r["controller"] = "full"
        r["steady_error_x"] = 1.5 * r["disturbance.0.amplitude"] + 0.1
    rows = [r for r in rows if r["index"] % 2 == 0]  # one controller: 2 masses x 2 winds
    rows[3] = {**rows[3], "status": "stopped", "stop_reason": "plant error", "steady_error_x": None}
    _table(tmp_path / "sweep.csv", rows)
    figs = _captured_figures(monkeypatch)
    files = plot_sweep(tmp_path)
    names = [f.name for f in files]
    assert "metrics_vs_axes.png" in names and "map_steady_error_x.png" in names
    _, table = read_rows(tmp_path / "sweep.csv")
    xs, means, held, of = axis_means(table, "plant.m", "steady_error_x")
    assert list(xs) == [0.45, 0.5] and list(held) == [2, 1] and list(of) == [2, 2]
    assert means[0] == pytest.approx(0.175) and means[1] == pytest.approx(0.1)  # the partial mean: a false dip
    fig = dict(figs)["metrics_vs_axes.png"]
    labels = [ax.get_ylabel() for ax in fig.axes if ax.get_ylabel()]
    assert not any("settling_time_x" in lbl for lbl in labels)  # NaN everywhere: no panel
    ax = next(a for a in fig.axes if a.get_ylabel().startswith("steady_error_x"))  # its column: plant.m
    solid = [ln for ln in ax.get_lines() if ln.get_linestyle() == "-"]
    assert len(solid) == 1
    y = np.asarray(solid[0].get_ydata(), float)
    assert y[0] == pytest.approx(0.175) and np.isnan(y[1])  # not joined to the mean of 1 of 2 points
    assert any(t.get_text() == "1/2" for t in ax.texts)
    rows2 = [{**r, "max_abs_theta_deg": None} for r in rows]
    _table(tmp_path / "b" / "sweep.csv", rows2)
    assert "map_max_abs_theta_deg.png" not in [f.name for f in plot_sweep(tmp_path / "b")]


def test_dask_log_lines_never_land_on_the_progress_bar(monkeypatch):
    """A log line of distributed's while the bar is drawn starts a line of its own."""
    pytest.importorskip("distributed")
    from cosim.cli.sweep import _logs_off_the_bar
    from cosim.sweep import Progress

    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    log = logging.getLogger("distributed.scheduler")
    handler = logging.StreamHandler(sys.stderr)
    root = logging.getLogger("distributed")
    root.addHandler(handler)
    try:
        bar = Progress(4, enabled=True)
        with _logs_off_the_bar(bar, dask=True):
            bar({"status": "completed"})
            log.error("Task x marked as failed because 1 workers died")
            bar({"status": "completed"})
            bar.note("dashboard http://127.0.0.1:8787/status")
        bar.close()
    finally:
        root.removeHandler(handler)
    lines = err.getvalue().split("\n")
    assert any(line == "Task x marked as failed because 1 workers died" for line in lines)
    assert "quadmpc sweep: dashboard http://127.0.0.1:8787/status" in lines
    assert all("marked as failed" not in line or "sweep:" not in line for line in lines)


def test_keep_runs_go_under_out_whatever_the_workers_directory(fmu_path, tmp_path, monkeypatch):
    """A relative --out is made absolute before the points leave: a worker whose working
    directory is elsewhere (a `dask worker` started in another folder) writes OUT/runs/<id>/."""
    sw = load_sweep(sweep_file(tmp_path, MASS_CTL))
    monkeypatch.chdir(tmp_path)
    calls = []

    class Recorder:
        def __init__(self, *a):
            pass

        def run(self, tasks, on_row, stats):
            calls.append(tasks)

    monkeypatch.setattr("cosim.sweep.pool.LocalPool", Recorder)
    from cosim.sweep import run_many

    run_many(sw.points, fmu_path, "rel/out", sw.axis_keys, keep_runs=True)
    keep = {t["keep_dir"] for t in calls[-1]}
    assert keep == {str(tmp_path / "rel" / "out" / "runs")}

"""quadmpc compare (exit codes, baselines), the fmpy replay cross-check, quadmpc bench --quick."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cosim import cli
from cosim.compare import compare_runs, replay_with_fmpy
from cosim.results import read_csv, write_results

BASELINE = Path(__file__).parent / "baselines" / "paper"


@pytest.fixture(scope="module")
def paper_dir(paper_runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    write_results(list(paper_runs.values()), out)
    return out


def test_paper_scenario_reproduces_the_stored_baseline(paper_dir):
    """A change that alters the closed loop fails here, naming the signal and the time.

    Refresh on purpose: quadmpc run paper --out out/paper &&
    quadmpc compare out/paper tests/baselines/paper --update-baseline"""
    diffs = compare_runs(paper_dir, BASELINE, atol=1e-6)
    moved = [
        f"{d.run}: {d.signal} moved by {d.max_abs:.3g} {d.unit} at t = {d.at_time:.2f} s" for d in diffs if not d.ok
    ]
    assert not moved, "closed loop differs from tests/baselines/paper:\n" + "\n".join(moved)
    assert len(diffs) >= 2 * 20


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_compare_identical_runs_exit_0(paper_dir, capsys):
    assert cli.main(["compare", str(paper_dir), str(paper_dir)]) == 0
    assert "agree within tolerance" in capsys.readouterr().out


def test_compare_slightly_different_runs_exit_1_and_say_where(paper_dir, tmp_path, capsys):
    b = _copy(paper_dir, tmp_path / "b")
    lines = (b / "parametrized.csv").read_text().splitlines()
    header = lines[0].split(",")
    col = header.index("theta [rad]")
    row = 1 + 600  # t = 30 s
    cells = lines[row].split(",")
    cells[col] = repr(float(cells[col]) + 1e-4)
    lines[row] = ",".join(cells)
    (b / "parametrized.csv").write_text("\n".join(lines) + "\n")
    fig = tmp_path / "overlay.png"
    assert cli.main(["compare", str(paper_dir), str(b), "--figure", str(fig)]) == 1
    out = capsys.readouterr().out
    assert "first theta in parametrized by 0.0001 at t = 30.00 s" in out
    assert fig.is_file() and fig.stat().st_size > 10000
    # a tolerance for that signal makes them agree
    assert cli.main(["compare", str(paper_dir), str(b), "--tol", "theta=2e-4"]) == 0
    assert cli.main(["compare", str(paper_dir), str(b), "--atol", "1e-3"]) == 0


def test_compare_two_csv_files(paper_dir):
    assert cli.main(["compare", str(paper_dir / "full.csv"), str(paper_dir / "full.csv")]) == 0
    assert cli.main(["compare", str(paper_dir / "full.csv"), str(paper_dir / "parametrized.csv")]) == 1


@pytest.mark.parametrize("damage", ["missing", "time_base", "signals", "garbage", "one_side"])
def test_compare_unusable_input_exit_2(paper_dir, tmp_path, damage, capsys):
    b = _copy(paper_dir, tmp_path / "b")
    p = b / "full.csv"
    lines = p.read_text().splitlines()
    if damage == "missing":
        b = tmp_path / "does_not_exist"
    elif damage == "time_base":
        p.write_text("\n".join(lines[:500]) + "\n")
    elif damage == "signals":
        p.write_text("\n".join(",".join(line.split(",")[:-3]) for line in lines) + "\n")
    elif damage == "garbage":
        p.write_text("not,a\nresult")
    else:
        (b / "parametrized.csv").unlink()
    assert cli.main(["compare", str(paper_dir), str(b)]) == 2
    assert "unusable input" in capsys.readouterr().err


def test_replay_through_fmpy_simulate_reproduces_the_run(paper_dir, fmu_path, tmp_path, capsys):
    worst = replay_with_fmpy(paper_dir / "parametrized.csv", fmu_path, tmp_path / "replay")
    assert worst < 1e-12, worst  # measured: exactly 0 (same step sizes, same held commands)
    assert (
        cli.main(["fmu", "replay", str(paper_dir / "full.csv"), "--fmu", str(fmu_path), "--work", str(tmp_path / "r2")])
        == 0
    )
    assert "within 1e-09" in capsys.readouterr().out


def test_bench_quick_writes_valid_json_and_csv(fmu_path, tmp_path, capsys):
    out = tmp_path / "bench"
    assert (
        cli.main(
            [
                "bench",
                "--quick",
                "--solvers",
                "daqp,qpoases",
                "--out",
                str(out),
                "--fmu",
                str(fmu_path),
                "--quiet",
                "--no-sweep",
                "--no-ltv",
            ]
        )
        == 0
    )  # the sweep section: tests/test_sweep.py; LTV: test_ltv.py
    report = json.loads((out / "bench.json").read_text())
    cases = {r["case"] for r in report["rows"]}
    assert {"ours: parametrized MPC, daqp", "ours: full MPC, daqp", "ours: parametrized MPC, qpoases"} <= cases
    for r in report["rows"]:
        if "median_s" in r:
            assert 0 < r["median_s"] <= r["p99_s"] <= r["max_s"]
    mean = {r["case"]: r["mean_s"] for r in report["rows"] if "mean_s" in r}  # the ratio is of the rows' means
    assert report["ratios"]["full_over_parametrized (daqp, mean)"] == pytest.approx(
        mean["ours: full MPC, daqp"] / mean["ours: parametrized MPC, daqp"], rel=1e-12
    )  # (no timing threshold)
    for kind in ("parametrized", "full"):  # MPC.step replayed on its own closed loop (the full one on nu)
        lim = next(
            r
            for r in report["rows"]
            if r["case"] == f"solver limit: {kind} MPC.step (daqp) vs bare DAQP (unreduced QP)"
        )
        assert lim["max_u0_diff"] <= 1e-6
        # --quick replays once: each step's least CPU time over the repeats is its only one
        assert (lim["cpu_least_median_s"], lim["cpu_least_max_s"]) == (lim["cpu_median_s"], lim["cpu_max_s"])
    for kind in ("parametrized", "full"):  # the loop with the Kalman filter, and its replay against bare DAQP
        loop = next(
            r for r in report["rows"] if r["case"] == f"ours: {kind} MPC + Kalman estimator (paper+kalman), daqp"
        )
        assert loop["completed"] and loop["fallbacks"] == 0
        lim = next(r for r in report["rows"] if r["case"].startswith(f"solver limit: {kind} estimator"))
        assert lim["max_u0_diff"] <= 1e-9 and lim["ratio_to_bare"] > 0  # the replay flies the same commands
        assert report["ratios"][f"{kind}_estimator_step_over_bare_daqp (median)"] == lim["ratio_to_bare"]
    assert report["paper"][0]["mean_s"] == 1.3 and report["paper"][1]["mean_s"] == 3.7e-3
    pc = report["plant_cost"]
    assert all(pc[k] > 0 for k in ("c_host_per_step_s", "fmpy_fmu2slave_per_step_s", "lean_plant_per_step_s"))
    assert read_csv(out / "bench.csv")["median_s"].shape[0] == len(report["rows"]) + 2
    md = (out / "bench.md").read_text()
    assert md.startswith("| case | QP variables |") and "parametrized MPC, daqp" in md
    wall = next(r for r in report["rows"] if r["mode"] == "wall")  # `quadmpc run paper` as a subprocess
    for j in (1, 2):
        assert {"imports", "flights + files", "figures", "full loop", "parametrized loop"} <= set(
            wall[f"breakdown_jobs{j}"]
        )
    assert wall["run_wall_s"] > wall["breakdown_jobs2"]["total"]  # from outside: the interpreter's start too
    assert wall["jobs2_over_jobs1"] == pytest.approx(wall["run_wall_s"] / wall["run_wall_jobs1_s"], rel=1e-12)
    text = capsys.readouterr().out
    assert "paper: full MPC" in text and "ratio full_over_parametrized" in text and "--jobs 2 breakdown" in text
    blas = report["machine"]["blas_threads"]  # this test process loaded numpy before the CLI ran: its own count
    assert f"BLAS threads in this process {blas or '?'} " in text and (blas is None or blas >= 1)


def test_quadmpc_console_script_runs(tmp_path):
    exe = Path(sys.executable).with_name("quadmpc")
    if not exe.exists():
        pytest.skip("console script not installed in this environment")
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "bench" in out.stdout and "compare" in out.stdout
    np.testing.assert_equal(out.stderr, "")


def test_figures_drawn_by_a_forked_child_equal_the_serial_ones(paper_dir, tmp_path, monkeypatch):
    """plot_results(jobs=2) draws every second figure in a forked child: the same files, byte for
    byte, as drawing all in this process; a child that fails leaves its figures to the parent."""
    from cosim import figures

    serial, forked = tmp_path / "serial", tmp_path / "forked"
    shutil.copytree(paper_dir, serial)
    shutil.copytree(paper_dir, forked)
    files1 = figures.plot_results(serial, jobs=1)
    files2 = figures.plot_results(forked, jobs=2)
    assert [p.name for p in files1] == [p.name for p in files2] and len(files1) == 5
    for a, b in zip(files1, files2):
        assert a.read_bytes() == b.read_bytes()
    for p in files2:
        p.unlink()
    pid, in_parent = os.getpid(), []
    real = figures._solve_time

    def child_fails(*args):
        if os.getpid() != pid:
            raise RuntimeError("drawing failed in the child")
        in_parent.append(args[-1])
        return real(*args)

    monkeypatch.setattr(figures, "_solve_time", child_fails)  # fig4: the child's (tasks 1, 3, ...)
    files3 = figures.plot_results(forked, jobs=2)
    assert all(p.is_file() for p in files3) and in_parent == [forked / "fig4_solve_time.png"]
    assert (forked / "fig4_solve_time.png").read_bytes() == (serial / "fig4_solve_time.png").read_bytes()


def test_a_signal_while_drawing_is_raised_once_the_figures_are_written(paper_dir, tmp_path, monkeypatch):
    """Ctrl-C while the figures are drawn: raised inside matplotlib's weakref callbacks it would be
    printed as a traceback and lost, so it waits for the figures and is raised after them."""
    import signal

    from cosim import figures
    from cosim.interrupts import SignalGuard

    out = tmp_path / "o"
    shutil.copytree(paper_dir, out)
    real = figures._solve_time

    def interrupted(*args):  # fig4, not the last figure
        os.kill(os.getpid(), signal.SIGINT)
        return real(*args)

    monkeypatch.setattr(figures, "_solve_time", interrupted)
    with SignalGuard() as guard, pytest.raises(KeyboardInterrupt):
        figures.plot_results(out, jobs=1)
    assert guard.received == signal.SIGINT
    assert sorted(p.name for p in out.glob("*.png")) == [
        "fig2a_xy.png",
        "fig2b_z_psi.png",
        "fig3_angles.png",
        "fig4_solve_time.png",
        "fig5_rotors.png",
    ]

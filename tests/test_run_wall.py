"""`quadmpc run` without time lost outside the loop (issue 13): the second controller flown in a
forked child gives the files of a run one after the other, its failures are reported the same
way, and the hover linearisation comes from a cache keyed by its inputs, bit for bit."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from cosim import cli

SHORT = "[scenario]\nduration = 1.5\n[reference.x]\nsteps = [[0.2, 1.0]]\n[controller]\nhorizon = 10\n"
TIMING_COLUMNS = ("step_time [s]", "solve_time [s]", "plant_time [s]")


def _rows_without_timing(path):
    rows = list(csv.reader(path.open()))
    keep = [i for i, h in enumerate(rows[0]) if h not in TIMING_COLUMNS]
    return [[r[i] for i in keep] for r in rows]


MEASURED = {
    "wall_time_s",
    "step_time_s",
    "solve_time_s",
    "plant_time_s",
    "first_step_time_s",
    "real_time_factor",
    "mean_step_time_ratio",
    "fmu",
}  # clocks, and where the FMU file lies


def _summary_without_timing(path):
    def strip(d):
        return {k: strip(v) if isinstance(v, dict) else v for k, v in d.items() if k not in MEASURED}

    return strip(json.loads(path.read_text()))


@pytest.mark.skipif(not hasattr(os, "fork"), reason="the child is forked")
def test_two_jobs_write_the_files_of_one_after_the_other(fmu_path, tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text(SHORT)
    outs = {j: tmp_path / f"j{j}" for j in (1, 2)}
    for j, out in outs.items():
        figures = [] if j == 2 else ["--no-figures"]  # the child also draws them
        assert (
            cli.main(
                [
                    "run",
                    str(f),
                    "--out",
                    str(out),
                    "--fmu",
                    str(fmu_path),
                    "--quiet",
                    "--timing",
                    "--jobs",
                    str(j),
                    *figures,
                ]
            )
            == 0
        )
        err = capsys.readouterr().err
        assert f"timing [s, {j} process{'es' if j == 2 else ''}]: imports" in err and "full loop" in err
    for c in ("full", "parametrized"):
        a, b = _rows_without_timing(outs[1] / f"{c}.csv"), _rows_without_timing(outs[2] / f"{c}.csv")
        assert len(a) == 31 and a == b  # every state, command and iteration count, as text
    assert _summary_without_timing(outs[1] / "summary.json") == _summary_without_timing(outs[2] / "summary.json")
    assert sorted(p.name for p in outs[2].glob("*.png")) == [
        "fig2a_xy.png",
        "fig2b_z_psi.png",
        "fig3_angles.png",
        "fig4_solve_time.png",
        "fig5_rotors.png",
        "fig6_disturbances.png",
    ]  # a Kalman scenario


def test_jobs_out_of_range_is_refused(fmu_path, tmp_path, capsys):
    rc = cli.main(["run", "paper", "--out", str(tmp_path), "--fmu", str(fmu_path), "--jobs", "3"])
    assert rc == 2 and "--jobs 3: allowed 1" in capsys.readouterr().err


def test_cached_linearisation_is_bit_for_bit_and_keyed_by_its_inputs(model, tmp_path):
    from cosim.lincache import hover_linearisation, key

    fresh = model.discretize(0.05)
    first = hover_linearisation(model, 0.05, cache=tmp_path)  # computed and stored
    (entry,) = tmp_path.glob("lin-*.npz")
    again = hover_linearisation(model, 0.05, cache=tmp_path)  # read back
    for name in ("A", "B", "x_eq", "u_eq", "Ac", "Bc"):
        assert np.array_equal(getattr(first, name), getattr(fresh, name))
        assert getattr(again, name).tobytes() == getattr(fresh, name).tobytes()
    assert again.params == model.params and again.tau_s == 0.05
    from controller import QuadrotorModel

    heavier = QuadrotorModel(model.params.with_overrides({"m": model.params.m * 1.1}))
    assert len({key(model, 0.05), key(model, 0.02), key(heavier, 0.05)}) == 3
    assert not np.allclose(hover_linearisation(heavier, 0.05, cache=tmp_path).B, fresh.B)
    entry.write_bytes(b"not a zip")  # a damaged entry is computed again
    assert np.array_equal(hover_linearisation(model, 0.05, cache=tmp_path).A, fresh.A)


def test_a_cached_run_loads_neither_casadi_nor_scipy(fmu_path, tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(SHORT + '[estimator]\nkind = "none"\n')  # as paper.toml: the Kalman filter needs scipy's DARE
    code = (
        "import sys; from cosim import cli; rc = cli.main(sys.argv[1:]); "
        "print(sorted(m for m in ('casadi', 'scipy', 'matplotlib') if m in sys.modules)); sys.exit(rc)"
    )
    env = dict(os.environ, QUADMPC_CACHE=str(tmp_path / "cache"))
    loaded = []
    for i in range(2):  # the first run fills the cache
        p = subprocess.run(
            [
                sys.executable,
                "-c",
                code,
                "run",
                str(f),
                "--out",
                str(tmp_path / f"o{i}"),
                "--fmu",
                str(fmu_path),
                "--quiet",
                "--no-figures",
            ],
            env=env,
            capture_output=True,
            text=True,
        )
        assert p.returncode == 0, p.stderr
        loaded.append(p.stdout.strip().splitlines()[-1])
    assert loaded == ["['casadi', 'scipy']", "[]"]


@pytest.mark.skipif(not hasattr(os, "fork"), reason="the child is forked")
def test_a_first_run_that_stops_keeps_the_child_run(fmu_path, tmp_path, capsys, monkeypatch):
    # --controller both flies both whatever happens to the first (issue 17): the child's run (bigger
    # than a pipe's buffer) is collected and written beside the stopped one, the figures drawn
    from controller import MPC

    step, calls = MPC.step, []

    def failing_full_step(self, *a, **k):
        if self.config.parametrization is None:
            calls.append(1)
            if len(calls) > 5:
                raise FloatingPointError("full MPC broke")
        return step(self, *a, **k)

    monkeypatch.setattr(MPC, "step", failing_full_step)
    f = tmp_path / "s.toml"
    f.write_text(SHORT.replace("1.5", "30.0"))  # a parametrized result bigger than a pipe's buffer
    out = tmp_path / "out"
    rc = cli.main(["run", str(f), "--out", str(out), "--fmu", str(fmu_path), "--quiet", "--jobs", "2"])
    err = capsys.readouterr().err
    assert (
        rc == 1
        and "full run stopped at t = 0.25 s" in err
        and "FloatingPointError" in (out / "full.error.log").read_text()
    )
    summary = json.loads((out / "summary.json").read_text())["controllers"]
    assert set(summary) == {"full", "parametrized"}
    assert summary["full"]["verdict"] == "stopped" and summary["parametrized"]["verdict"] == "completed"
    assert (out / "parametrized.csv").exists() and (out / "fig3_angles.png").is_file()


def test_the_command_line_runs_numpy_on_one_blas_thread_and_leaves_a_users_alone():
    # asked from OpenBLAS itself, not from the environment variables
    base = {
        k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
    }

    def threads(code, **env):
        p = subprocess.run(
            [sys.executable, "-c", code + "; from cosim.bench import blas_threads; print(blas_threads())"],
            env={**base, **env},
            capture_output=True,
            text=True,
            check=True,
        )
        return p.stdout.split()[-1]

    cli_first = "from cosim import cli; cli.one_blas_thread(); import numpy"
    own = threads("import numpy")  # a user's program: numpy's own choice
    if own == "None":
        pytest.skip("numpy's BLAS is not an OpenBLAS this test can ask")
    assert threads(cli_first) == "1"
    if int(own) > 1:  # OpenBLAS caps a request at the cores it sees
        assert threads(cli_first, OPENBLAS_NUM_THREADS="2") == "2"  # the user's setting wins
    assert threads("import numpy; from cosim import cli; cli.one_blas_thread()") == own  # too late: unchanged


@pytest.mark.skipif(not hasattr(os, "fork"), reason="the child is forked")
def test_one_controller_with_two_jobs_draws_in_the_child(fmu_path, tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text(SHORT)
    outs = {j: tmp_path / f"j{j}" for j in (1, 2)}
    for j, out in outs.items():
        figures = [] if j == 2 else ["--no-figures"]
        assert (
            cli.main(
                [
                    "run",
                    str(f),
                    "--controller",
                    "parametrized",
                    "--out",
                    str(out),
                    "--fmu",
                    str(fmu_path),
                    "--quiet",
                    "--timing",
                    "--jobs",
                    str(j),
                    *figures,
                ]
            )
            == 0
        )
        assert f"timing [s, {j} process" in capsys.readouterr().err
    assert _rows_without_timing(outs[1] / "parametrized.csv") == _rows_without_timing(outs[2] / "parametrized.csv")
    assert sorted(p.name for p in outs[2].glob("*.png")) == [
        "fig2a_xy.png",
        "fig2b_z_psi.png",
        "fig3_angles.png",
        "fig4_solve_time.png",
        "fig5_rotors.png",
        "fig6_disturbances.png",
    ]

"""Inputs inside the old documented ranges that failed deep inside (issue 18, items 16-19): the
exponential basis checked for collinear or vanishing modes, the estimator's standard deviations
narrowed to where the filter exists, compare's unreadable tables, broken pipes and the
robustness command's options, each one line naming the field or file and exit 2."""

from __future__ import annotations

import itertools
import subprocess
import sys

import numpy as np
import pytest

from controller import MPC, ExponentialBasis, MPCConfig
from controller.estimator import EstimatorConfig, KalmanDisturbanceEstimator
from cosim import cli
from cosim.scenario import ScenarioError, parse_scenario


def _one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "internal error" not in err and "Traceback" not in err
    return lines[0]


@pytest.fixture(scope="module")
def lin(model):
    return model.discretize(0.05)


def _doc(**sections) -> dict:
    doc = {"scenario": {"duration": 1.0}, "estimator": {"kind": "none"}}
    doc.update(sections)
    return doc


# ---------------------------------------------------------------- the exponential basis (item 18)


@pytest.mark.parametrize(
    "controller,field,allowed",
    [
        ({"horizon": 5, "parametrization": {"n_e": 20}}, "n_e", "allowed n_e in [1, 5] at horizon N = 5"),
        ({"parametrization": {"alpha": 1e-6}}, "alpha", "allowed alpha in [0.0028, 1e+02] s at horizon N = 50"),
        ({"parametrization": {"n_e": 12}}, "n_e", "allowed n_e in [1, 8] at horizon N = 50"),
    ],
)
def test_a_degenerate_basis_names_its_field_and_range(controller, field, allowed):
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(_doc(controller=controller), "s.toml")
    msg = str(exc.value)
    assert f"s.toml: controller.parametrization.{field} = " in msg and allowed in msg, msg
    assert "Q_y" not in msg


def test_the_basis_check_guards_the_library_too(lin):
    from controller.basis import BasisError

    with pytest.raises(BasisError, match=r"ExponentialBasis.n_e: = 20: more modes per rotor than the horizon"):
        MPC(lin, MPCConfig(horizon=5, parametrization=ExponentialBasis(n_e=20)))
    with pytest.raises(BasisError, match="ExponentialBasis.alpha"):
        MPC(lin, MPCConfig(parametrization=ExponentialBasis(n_e=[1, 2, 2, 2], alpha=[0.1, 0.1, 1e-6, 0.1])))


@pytest.mark.parametrize("N,n_e,alpha", [(5, 5, 0.1), (50, 8, 0.1), (50, 2, 0.0028), (20, 2, 100.0)])
def test_the_edges_of_the_allowed_ranges_build_and_solve(lin, N, n_e, alpha):
    """What the messages allow is real: at the edge the basis is within MAX_CONDITION, the QP's
    Hessian is positive definite and a step solves (measured: every basis below 1e6 flew)."""
    from controller.basis import MAX_CONDITION, condition

    b = ExponentialBasis(n_e=n_e, alpha=alpha)
    assert condition(n_e, alpha, 2.0, N, 0.05) <= MAX_CONDITION
    mpc = MPC(lin, MPCConfig(horizon=N, parametrization=b, solver="daqp"))
    u = mpc.step(lin.x_eq, [1.0, 0.0, 10.0, 0.0])
    assert mpc.last.ok and np.all(np.isfinite(u))


def test_the_basis_condition_sees_collinear_and_vanishing_modes():
    from controller.basis import condition

    assert condition(2, 0.1, 2.0, 50, 0.05) < 10  # the paper's basis
    assert condition(6, 0.1, 2.0, 5, 0.05) == np.inf  # more modes than steps
    assert condition(2, 1e-6, 2.0, 50, 0.05) == np.inf  # both equal the first move
    assert condition(1, 1e-6, 2.0, 50, 0.05) == 1.0  # one such mode alone is a basis


# ---------------------------------------------------------------- the estimator (item 19)


@pytest.mark.parametrize(
    "field,value",
    [("process_std", 1e6), ("disturbance_std", 1e-300), ("measurement_std", 1e6), ("disturbance_std", 1e-13)],
)
def test_estimator_deviations_outside_the_working_range_name_the_field(field, value):
    from controller.estimator import STD_RANGES

    n = 6 if field == "disturbance_std" else 12
    lo, hi = STD_RANGES[field]
    with pytest.raises(
        ScenarioError, match=rf"s.toml: estimator.{field}\[0\]: = .* is out of range \[{lo:g}, {hi:g}\]"
    ):
        parse_scenario({"scenario": {"duration": 1.0}, "estimator": {field: [value] * n}}, "s.toml")
    with pytest.raises(ValueError, match=rf"EstimatorConfig.{field}\[0\]"):
        EstimatorConfig(**{field: (value,) * n}).validated()


def test_the_corners_of_the_allowed_ranges_give_a_stable_filter(lin):
    """Every corner of the box (each field's entries all at one end), at the default tau_s."""
    from controller.estimator import STD_RANGES

    sizes = {"measurement_std": 12, "process_std": 12, "disturbance_std": 6}
    for corner in itertools.product((0, 1), repeat=3):
        cfg = EstimatorConfig(**{f: (STD_RANGES[f][c],) * sizes[f] for f, c in zip(sizes, corner)})
        est = KalmanDisturbanceEstimator(lin, cfg)
        assert np.all(np.isfinite(est.L)) and np.max(np.abs(np.linalg.eigvals(est.A_L))) < 1.0


def test_the_doubling_fallback_solves_the_same_riccati_equation(lin):
    from controller.estimator import _doubling

    est = KalmanDisturbanceEstimator(lin)
    P = _doubling(est.A, est.C, est.Q, est.R)
    assert P is not None and np.allclose(P, est.P, rtol=1e-8, atol=1e-14 * np.abs(est.P).max())


# ---------------------------------------------------------------- compare (item 16)


def test_compare_of_unreadable_tables_is_one_line(tmp_path, capsys):
    cases = {
        "latin1.csv": b"time,x\n0,\xe9\n",
        "binary.csv": bytes(range(256)) * 8,
        "huge-field.csv": b"time,x\n0," + b"1" * 140_000 + b"\n",
        "no-index.csv": b"id,controller,status,x\na,full,completed,1\n",
        "sweep-huge.csv": b"index,id,controller,status\n0,a,full," + b"x" * 140_000 + b"\n",
    }
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        rc = cli.main(["compare", str(tmp_path / name), str(tmp_path / name)])
        line = _one_line(capsys.readouterr().err)
        assert rc == 2 and str(tmp_path / name) in line, line
    assert (
        "no index column"
        in (
            cli.main(["compare", str(tmp_path / "no-index.csv"), str(tmp_path / "no-index.csv")]),
            capsys.readouterr().err,
        )[1]
    )


def test_a_reader_that_goes_away_ends_the_command_quietly(tmp_path):
    """`quadmpc compare ... | head`: the pipe closes before the output is written."""
    a = tmp_path / "a.csv"
    a.write_text("time,x\n" + "".join(f"{k * 0.05!r},{k}\n" for k in range(20)))
    for argv in (["compare", str(a), str(a), "-v"], ["--help"]):
        proc = subprocess.Popen(
            [sys.executable, "-m", "cosim.cli", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE
        )
        proc.stdout.close()  # the reader is gone before the first line
        err = proc.stderr.read().decode()
        assert proc.wait(timeout=60) in (0, 1) and "Traceback" not in err and "internal error" not in err, err
        assert "BrokenPipe" not in err and "Exception ignored" not in err


# ---------------------------------------------------------------- robustness (item 17)


@pytest.mark.parametrize(
    "args,says",
    [
        (["--seed", "-1"], "--seed = -1"),
        (["--seed", str(2**64)], "--seed = "),
        (["--fmu", "MISSING"], "--fmu MISSING: no such file"),
        (["--fmu", "TEXT"], "--fmu TEXT: not an FMU"),
        (["--fmu", "DIR"], "--fmu DIR: is a directory"),
        (["--out", "/proc/quadmpc.json"], "--out /proc/quadmpc.json"),
        (["--out", "DIR"], "--out DIR: is a directory"),
        (["--out", "TEXT/x.json"], "--out TEXT/x.json"),
    ],
)
def test_robustness_options_are_checked_before_any_flight(args, says, tmp_path, capsys, monkeypatch):
    import cosim.bench.robustness as rob

    monkeypatch.setattr(rob, "run_flights", lambda *a, **k: pytest.fail("flew before checking its options"))
    (tmp_path / "t.txt").write_text("not an FMU")
    subst = {"MISSING": str(tmp_path / "missing.fmu"), "TEXT": str(tmp_path / "t.txt"), "DIR": str(tmp_path)}

    def fill(s: str) -> str:
        for k, v in subst.items():
            s = s.replace(k, v)
        return s

    rc = cli.main(["robustness", "--flights", "1", "--duration", "3", *map(fill, args)])
    line = _one_line(capsys.readouterr().err)
    assert rc == 2 and fill(says) in line, line


def test_robustness_writes_its_outcomes_to_a_relative_out(fmu_path, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc = cli.main(
        ["robustness", "--flights", "1", "--duration", "2.5", "--fmu", str(fmu_path), "--out", "new/r.json", "--quiet"]
    )
    assert rc in (0, 1) and (tmp_path / "new" / "r.json").is_file()
    assert "internal error" not in capsys.readouterr().err


# ---------------------------------------------------------------- found by the probe


@pytest.mark.parametrize("value", ["Ixx = 1e-300", "m = 1e-300", "g = 1e-300"])
def test_a_model_the_controller_cannot_be_built_on_is_one_line_naming_it(value, fmu_path, tmp_path, capsys):
    """[model] values inside their ranges on which the linearisation, the input target or the
    terminal cost's Riccati equation fail numerically: exit 2 naming the [model] key, no log."""
    (tmp_path / "m.toml").write_text(f"[scenario]\nduration = 0.5\n[controller]\nhorizon = 10\n[model]\n{value}\n")
    rc = cli.main(
        [
            "run",
            str(tmp_path / "m.toml"),
            "--fmu",
            str(fmu_path),
            "--out",
            str(tmp_path / "o"),
            "--quiet",
            "--no-figures",
            "--jobs",
            "1",
        ]
    )
    line = _one_line(capsys.readouterr().err)
    assert rc == 2 and f"m.toml: model.{value.split()[0]}: the full controller cannot be built" in line, line


def test_compare_refuses_a_tolerance_for_no_signal_and_a_directory_as_figure(fmu_path, tmp_path, capsys):
    a = tmp_path / "a.csv"
    a.write_text("time,x\n0.0,1.0\n0.05,2.0\n")
    for args, says in (
        (["--tol", "nosuch=1"], "--tol nosuch: no such signal"),
        (["--tol", "=1"], "--tol '=1'"),
        (["--figure", str(tmp_path)], f"--figure {tmp_path}: is a directory"),
    ):
        rc = cli.main(["compare", str(a), str(a), *args])
        line = _one_line(capsys.readouterr().err)
        assert rc == 2 and says in line, line


def test_bench_repeats_and_special_files_are_refused_up_front(tmp_path, capsys):
    import os

    rc = cli.main(["bench", "--quick", "--repeats", "1000000000", "--out", str(tmp_path / "b")])
    assert rc == 2 and "--repeats 1000000000: must be in [1, 1000]" in _one_line(capsys.readouterr().err)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    for args, says in (
        (["run", str(fifo)], "not a regular file"),
        (["robustness", "--fmu", str(fifo)], f"--fmu {fifo}: not a regular file"),
    ):
        rc = cli.main(args)
        line = _one_line(capsys.readouterr().err)
        assert rc == 2 and says in line, line


def test_spline_waypoints_too_close_to_solve_name_the_key():
    doc = {
        "scenario": {"duration": 2.0},
        "estimator": {"kind": "none"},
        "trajectory": {
            "type": "minimum_snap",
            "waypoints": [[0.0, 0.0, 0.0, 10.0], [1e-300, 1.0, 0.0, 10.0], [1.0, 0.0, 0.0, 10.0]],
        },
    }
    with _no_warnings():
        with pytest.raises(ScenarioError, match=r"s.toml: trajectory.waypoints: .*singular.*1e-300 s apart"):
            parse_scenario(doc, "s.toml")


class _no_warnings:
    """No warning escapes the block (a CLI would print it as a second line)."""

    def __enter__(self):
        import warnings

        self._cm = warnings.catch_warnings(record=True)
        self.caught = self._cm.__enter__()
        warnings.simplefilter("always")
        return self

    def __exit__(self, *exc):
        self._cm.__exit__(*exc)
        assert not self.caught, [str(w.message) for w in self.caught]
        return False


def test_outputs_are_never_renamed_over_a_device_or_fifo(tmp_path, capsys, fmu_path):
    """An output written beside its name and renamed over it must not replace a special file
    (as root, `quadmpc fmu build -o /dev/null` replaced /dev/null with the FMU)."""
    import os

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    for args in (
        ["fmu", "build", "-o", str(fifo)],
        ["robustness", "--flights", "1", "--out", str(fifo)],
        ["export-controller", "paper", "--fmu", str(fmu_path), "-o", str(fifo)],
    ):
        rc = cli.main(args)
        line = _one_line(capsys.readouterr().err)
        assert rc == 2 and f"{fifo}: not a regular file" in line, line
        assert not fifo.is_file() and fifo.exists()


def test_replay_refuses_uneven_times_and_counts_a_nan_as_a_difference(tmp_path, fmu_path, capsys):
    import csv

    run = tmp_path / "r"
    assert (
        cli.main(
            [
                "run",
                "paper",
                "--controller",
                "parametrized",
                "--fmu",
                str(fmu_path),
                "--out",
                str(run),
                "--quiet",
                "--no-figures",
            ]
        )
        == 0
    )
    rows = list(csv.reader(open(run / "parametrized.csv")))[:30]
    for name, edit in (
        ("dup", lambda r: r[3].__setitem__(0, r[2][0])),
        ("huge", lambda r: r[3].__setitem__(0, "1e308")),
    ):
        bad = [list(r) for r in rows]
        edit(bad)
        with open(tmp_path / f"{name}.csv", "w", newline="") as f:
            csv.writer(f).writerows(bad)
        rc = cli.main(
            ["fmu", "replay", str(tmp_path / f"{name}.csv"), "--fmu", str(fmu_path), "--work", str(tmp_path / "w")]
        )
        line = _one_line(capsys.readouterr().err)
        assert rc == 2 and "column 'time', row 3" in line, line
    nan = [list(r) for r in rows]
    nan[5][rows[0].index("x [m]")] = "nan"
    with open(tmp_path / "nan.csv", "w", newline="") as f:
        csv.writer(f).writerows(nan)
    rc = cli.main(["fmu", "replay", str(tmp_path / "nan.csv"), "--fmu", str(fmu_path), "--work", str(tmp_path / "w")])
    assert rc == 1 and "largest state difference inf" in capsys.readouterr().out

"""The command line under bad input, misuse and signals (issue 9, items 10-14): every case ends
with its documented exit status and one clear line naming the file, key or option, never a
traceback; runs that stop keep what they computed, and no temporary folder is left behind."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import pytest

from cosim import cli
from cosim.cli import run as cli_run

SHORT = "[scenario]\nduration = 1.0\n[controller]\nhorizon = 10\n"


def _run_cli(args, capsys) -> tuple[int, str]:
    """cosim.cli.main in-process: (exit status, stderr); any escaping exception fails the test."""
    rc = cli.main([str(a) for a in args])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return rc, err


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture(scope="module")
def short_run(fmu_path, tmp_path_factory):
    """A real 1 s parametrized run: result files to corrupt and compare."""
    d = tmp_path_factory.mktemp("short")
    (d / "s.toml").write_text(SHORT)
    out = d / "out"
    assert (
        cli.main(
            [
                "run",
                str(d / "s.toml"),
                "--controller",
                "parametrized",
                "--out",
                str(out),
                "--fmu",
                str(fmu_path),
                "--quiet",
                "--no-figures",
            ]
        )
        == 0
    )
    return out


def _unwritable_dirs(tmp_path: Path) -> list[Path]:
    """Directories nobody may create files in, root included (sysfs refuses new entries)."""
    if os.geteuid() == 0:
        return [Path("/sys/quadmpc-test-out")] if Path("/sys/kernel").is_dir() else []
    d = tmp_path / "locked"
    d.mkdir()
    d.chmod(0o500)
    return [d / "out"]


# ---------------------------------------------------------------- malformed scenario files

B = "[scenario]\nduration = 2.0\n"
MALFORMED = [  # (id, file content, what the message must name)
    ("syntax", "[scenario\nduration = 1\n", "not valid TOML"),
    ("duplicate-key", "[scenario]\nduration = 1.0\nduration = 2.0\n", "not valid TOML"),
    ("utf16", "\ufeff[scenario]\nduration = 1.0\n".encode("utf-16"), "not UTF-8"),
    ("latin1", "[scenario]\nname = 'caf\xe9'\nduration = 1.0\n".encode("latin-1"), "not UTF-8"),
    ("binary", bytes(range(256)) * 4, "not UTF-8"),
    ("nul-byte", b"[scenario]\nduration = 1.0\n\x00\n", "NUL"),
    ("oversized", B + "# padding\n" * 120_000, "too large"),
    ("nested", "x = " + "[" * 5000 + "]" * 5000 + "\n", "nested too deeply"),
    ("empty", "", "scenario.duration: is required"),
    ("huge-int", "[scenario]\nduration = 1" + "0" * 400 + "\n", "scenario.duration"),
    ("inf", "[scenario]\nduration = inf\n", "scenario.duration"),
    ("nan", "[scenario]\nduration = nan\n", "scenario.duration"),
    ("string", "[scenario]\nduration = '10'\n", "scenario.duration: must be a number"),
    ("bool", "[scenario]\nduration = true\n", "scenario.duration: must be a number"),
    ("date", "[scenario]\nduration = 1979-05-27\n", "scenario.duration: must be a number"),
    ("tiny-tau", "[scenario]\nduration = 1.0\ntau_s = 1e-300\n", "scenario.tau_s"),
    ("memory", "[scenario]\nduration = 86400.0\ntau_s = 0.0001\n", "GiB"),
    ("memory-preview", "[scenario]\nduration = 86400.0\npreview = true\n", "scenario.preview"),
    ("scenario-not-table", "scenario = 5\n", "scenario: must be a table"),
    ("scenario-array", "[[scenario]]\nduration = 1.0\n", "scenario: must be a table"),
    ("unknown-table", B + "[wind]\nspeed = 3.0\n", "wind: unknown key"),
    ("unknown-key", B + "colour = 'red'\n", "scenario.colour: unknown key"),
    ("name-type", "[scenario]\nname = 5\nduration = 1.0\n", "scenario.name: must be a string"),
    ("name-path", "[scenario]\nname = '../../etc'\nduration = 1.0\n", "scenario.name"),
    ("name-empty", "[scenario]\nname = ''\nduration = 1.0\n", "scenario.name"),
    ("preview-type", B + "preview = 'yes'\n", "scenario.preview: must be true or false"),
    ("initial-range", B + "[initial_state]\ntheta = 2.0\n", "initial_state.theta"),
    ("initial-key", B + "[initial_state]\nw = 1.0\n", "initial_state.w: unknown key"),
    ("initial-array", "initial_state = [1.0, 2.0]\n" + B, "initial_state: must be a table"),
    ("plant-range", B + "[plant]\nm = 1e7\n", "plant.m"),
    ("plant-negative", B + "[plant]\nJr = -1.0\n", "plant.Jr"),
    ("plant-key", B + "[plant]\nmass = 1.0\n", "plant.mass: unknown key"),
    ("model-heavy", B + "[model]\nm = 1.0\n", "model.m: the hover speed"),
    ("model-d0", B + "[model]\nd = 0.0\n", "model.d"),
    ("model-g-negative", B + "[model]\ng = -9.81\n", "model.g"),
    ("model-Jr0", B + "[model]\nJr = 0.0\n", "model.Jr"),
    ("plant-g0", B + "[plant]\ng = 0.0\n", "plant.g"),
    ("plant-weak-rotors", B + "[plant]\nb = 1e-6\n", "plant.b: the hover speed"),
    ("plant-omega-max", B + "[plant]\nomega_max = 150.0\n", "plant.omega_max"),
    ("plant-max-step", B + "[plant]\nmax_step = 1e-12\n", "plant.max_step"),
    ("u-max-above-rotor", B + "[controller]\nu_max = 300.0\n", "controller.u_max"),
    ("u-max-below-hover", B + "[controller.full]\nu_max = 150.0\n", "controller.full.u_max"),
    ("steps-type", B + "[reference.x]\nsteps = 'a'\n", "reference.x.steps: must be an array"),
    ("steps-value", B + "[reference.x]\nsteps = [[1.0, 'a']]\n", "reference.x.steps[0] value"),
    ("steps-order", B + "[reference.x]\nsteps = [[1.5, 1.0], [1.0, 2.0]]\n", "reference.x.steps[1]"),
    ("reference-not-table", B + "[reference]\nx = 3\n", "reference.x: must be a table"),
    ("ramp-backwards", B + "[reference.y]\ntype = 'ramps'\nramps = [[1.5, 1.0, 2.0]]\n", "reference.y.ramps[0]"),
    ("disturbance-table", B + "[disturbance]\nkind = 'force'\n", "disturbance: must be an array"),
    (
        "disturbance-amplitude",
        B + "[[disturbance]]\nkind = 'force'\naxis = 'x'\namplitude = 1e3\n",
        "disturbance[0].amplitude",
    ),
    ("disturbance-kind", B + "[[disturbance]]\naxis = 'x'\n", "disturbance[0].kind"),
    ("horizon-zero", B + "[controller]\nhorizon = 0\n", "controller.horizon"),
    ("horizon-huge", B + "[controller]\nhorizon = 1" + "0" * 30 + "\n", "controller.horizon"),
    ("weights-type", B + "[controller]\nQ_y = [1.0, 2.0, 'a', 4.0]\n", "controller.Q_y[2]"),
    ("weights-inf", B + "[controller]\nQ_u = [inf, 1.0, 1.0, 1.0]\n", "controller.Q_u[0]"),
    ("slack-inf", B + "[controller]\nslack_weight = inf\n", "controller.slack_weight"),
    ("Q_u-zero", B + "[controller]\nQ_u = [0.0, 0.0, 0.0, 0.0]\n", "Q_u"),
    ("n_e-length", B + "[controller.parametrization]\nn_e = [1, 2, 3]\n", "controller.parametrization.n_e"),
    ("alpha-length", B + "[controller.parametrization]\nalpha = [0.1, 0.2]\n", "controller.parametrization.alpha"),
    ("delta-sign", B + "[controller]\ndelta_min = 5.0\n", "delta_min"),
    ("solver-type", B + "[controller]\nsolver = 5\n", "controller.solver: must be a string"),
    ("override-not-table", B + "[controller]\nfull = 3\n", "controller.full: must be a table"),
    ("override-key", B + "[controller.full]\nparametrization = 1\n", "controller.full.parametrization"),
]


def test_at_least_thirty_kinds_of_malformed_file():
    assert len(MALFORMED) >= 30 and len({m[0] for m in MALFORMED}) == len(MALFORMED)


@pytest.mark.parametrize("body,names", [m[1:] for m in MALFORMED], ids=[m[0] for m in MALFORMED])
def test_malformed_scenario_exits_2_naming_file_and_key(fmu_path, tmp_path, capsys, body, names):
    f = tmp_path / "bad.toml"
    f.write_bytes(body if isinstance(body, bytes) else body.encode())
    out = tmp_path / "out"
    rc, err = _run_cli(["run", f, "--out", out, "--fmu", fmu_path, "--quiet"], capsys)
    line = _one_error_line(err)
    assert rc == 2 and line.startswith("quadmpc: error: ") and str(f) in line and names in line, line
    assert not out.exists()  # refused before anything ran or was written


# ---------------------------------------------------------------- --out, --fmu and result files


def test_out_that_cannot_hold_results_is_refused_before_running(fmu_path, tmp_path, capsys, monkeypatch):
    import cosim.build as build

    monkeypatch.setattr(build, "run_scenario", lambda *a, **k: pytest.fail("ran despite an unusable --out"))
    f = tmp_path / "s.toml"
    f.write_text(SHORT)
    a_file = tmp_path / "taken"
    a_file.write_text("not a directory")
    for out, says in (
        (a_file, "is a file, not a directory"),
        (a_file / "sub" / "dir", f"{a_file} is a file"),
        *((d, "cannot write there") for d in _unwritable_dirs(tmp_path)),
    ):
        rc, err = _run_cli(["run", f, "--out", out, "--fmu", fmu_path, "--quiet"], capsys)
        line = _one_error_line(err)
        assert rc == 2 and f"--out {out}" in line and says in line, line
    assert a_file.read_text() == "not a directory"


def test_results_go_to_a_fallback_directory_when_writing_fails_after_the_run(fmu_path, tmp_path, capsys, monkeypatch):
    from cosim import results

    f = tmp_path / "s.toml"
    f.write_text(SHORT)
    out = tmp_path / "out"
    real = results.write_csv

    def disk_full_in_out(res, path):
        if Path(path).parent == out:
            raise OSError(28, "No space left on device")
        return real(res, path)

    monkeypatch.setattr(results, "write_csv", disk_full_in_out)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    rc, err = _run_cli(
        ["run", f, "--controller", "parametrized", "--out", out, "--fmu", fmu_path, "--quiet", "--no-figures"], capsys
    )
    assert rc == 1 and f"cannot write to {out}: No space left on device" in err
    fallback = Path(err.split("results written to ")[1].split("/ instead")[0])
    assert fallback.parent == tmp_path and fallback.name.startswith("quadmpc-results-")
    summary = json.loads((fallback / "summary.json").read_text())
    assert summary["controllers"]["parametrized"]["completed"] and summary["controllers"]["parametrized"]["steps"] == 20
    assert len(list(csv.reader((fallback / "parametrized.csv").open()))) == 21


def _not_an_fmu(tmp_path: Path) -> dict[str, Path]:
    text = tmp_path / "text.fmu"
    text.write_text("hello")
    empty_zip = tmp_path / "empty.fmu"
    with zipfile.ZipFile(empty_zip, "w") as z:
        z.writestr("readme.txt", "no model description")
    return {
        "no such file": tmp_path / "missing.fmu",
        "is a directory": tmp_path,
        "an FMU is a zip archive": text,
        "not a usable FMU": empty_zip,
    }


def test_fmu_that_is_missing_or_not_an_fmu(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text(SHORT)
    for says, bad in _not_an_fmu(tmp_path).items():
        for args, option in (
            (["run", f, "--out", tmp_path / "o", "--fmu", bad], "--fmu"),
            (["fmu", "validate", bad], "validate"),
            (["fmu", "replay", f, "--fmu", bad, "--work", tmp_path / "w"], "--fmu"),
            (["export-controller", f, "--fmu", bad, "-o", tmp_path / "c.fmu"], "--fmu"),
            (["export-system", f, "--fmu", bad, "-o", tmp_path / "s.ssp"], "--fmu"),
        ):
            rc, err = _run_cli(args, capsys)
            line = _one_error_line(err)
            assert rc == 2 and f"{option} {bad}" in line and says in line, line
    assert not (tmp_path / "o").exists() and not (tmp_path / "c.fmu").exists()


def test_export_refuses_the_controller_fmu_as_plant_and_a_directory_as_output(fmu_path, tmp_path, capsys):
    """The controller FMU has the plant's variable names with the causalities swapped: refused by name."""
    f = tmp_path / "s.toml"
    f.write_text(SHORT)
    ctrl = tmp_path / "c.fmu"
    assert _run_cli(["export-controller", f, "--fmu", fmu_path, "-o", ctrl], capsys)[0] == 0
    for args in (
        ["export-system", f, "--fmu", ctrl, "-o", tmp_path / "s.ssp"],
        ["run", f, "--fmu", ctrl, "--out", tmp_path / "o"],
    ):
        rc, err = _run_cli(args, capsys)
        line = _one_error_line(err)
        assert rc == 2 and f"--fmu {ctrl}: not the quadrotor plant FMU ('x' is an input" in line, line
    for cmd in ("export-controller", "export-system"):
        rc, err = _run_cli([cmd, f, "--fmu", fmu_path, "-o", tmp_path], capsys)
        assert rc == 2 and f"--output {tmp_path}: is a directory" in _one_error_line(err)
    assert not (tmp_path / "s.ssp").exists() and not (tmp_path / "o").exists()


def _header_only(path: Path, source: Path) -> Path:
    path.write_text(source.read_text().splitlines()[0] + "\n")
    return path


def test_replay_and_compare_of_header_only_csvs(short_run, fmu_path, tmp_path, capsys):
    head = _header_only(tmp_path / "head.csv", short_run / "parametrized.csv")
    rc, err = _run_cli(["fmu", "replay", head, "--fmu", fmu_path, "--work", tmp_path / "w"], capsys)
    assert rc == 2 and f"{head}: 0 data rows" in _one_error_line(err)
    rc, err = _run_cli(["compare", head, head], capsys)
    assert rc == 2 and f"{head}: 0 data rows" in _one_error_line(err)


def test_compare_refuses_bad_time_column_corrupt_summary_and_unwritable_figure(short_run, tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(short_run, a)
    shutil.copytree(short_run, b)
    assert _run_cli(["compare", a, b], capsys)[0] == 0
    rows = list(csv.reader((a / "parametrized.csv").open()))
    rows[3][0] = "soon"
    with (tmp_path / "t.csv").open("w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    rc, err = _run_cli(["compare", tmp_path / "t.csv", a / "parametrized.csv"], capsys)
    assert rc == 2 and "column 'time', row 3: 'soon' is not a number" in _one_error_line(err)
    (b / "summary.json").write_text('{"controllers": {"parametrized": ')
    rc, err = _run_cli(["compare", a, b], capsys)
    assert rc == 2 and f"{b / 'summary.json'}: not valid JSON" in _one_error_line(err)
    shutil.copy(a / "summary.json", b / "summary.json")
    for fig, says in (
        (tmp_path / "nowhere" / "f.png", "is not a directory"),
        (tmp_path, "is a directory"),
        (tmp_path / "f.xyz", "unknown image format"),
    ):
        rc, err = _run_cli(["compare", a, b, "--figure", fig], capsys)
        assert rc == 2 and f"--figure {fig}" in _one_error_line(err) and says in err, err
    rc, err = _run_cli(["compare", a, b, "--atol", "nan"], capsys)
    assert rc == 2 and "--atol = nan is out of range" in err


def test_plot_of_corrupt_or_header_only_csv(short_run, tmp_path, capsys):
    d = tmp_path / "d"
    d.mkdir()
    _header_only(d / "parametrized.csv", short_run / "parametrized.csv")
    rc, err = _run_cli(["plot", d], capsys)
    assert rc == 2 and "parametrized.csv: 0 data rows" in _one_error_line(err)
    (d / "parametrized.csv").write_bytes(bytes(range(256)) * 8)
    rc, err = _run_cli(["plot", d], capsys)
    assert rc == 2 and "parametrized.csv: not a result CSV" in _one_error_line(err)
    rows = (short_run / "parametrized.csv").read_text().splitlines()
    (d / "parametrized.csv").write_text("\n".join(rows[:5] + [rows[5][:40]]) + "\n")  # cut off mid-row
    rc, err = _run_cli(["plot", d], capsys)
    assert rc == 2 and "parametrized.csv: row 5 has" in _one_error_line(err)
    assert not list(d.glob("*.png"))


# ---------------------------------------------------------------- failures keep their cause


def test_a_bug_in_the_loop_is_logged_with_its_traceback(fmu_path, tmp_path, capsys, monkeypatch):
    from controller import MPC

    step, calls = MPC.step, []

    def failing_step(self, *a, **k):
        calls.append(1)
        if len(calls) > 5:
            return {}["missing"]  # a KeyError deep in the controller
        return step(self, *a, **k)

    monkeypatch.setattr(MPC, "step", failing_step)
    f = tmp_path / "s.toml"
    f.write_text(SHORT)
    out = tmp_path / "out"
    rc, err = _run_cli(
        ["run", f, "--controller", "parametrized", "--out", out, "--fmu", fmu_path, "--quiet", "--no-figures"], capsys
    )
    log = out / "parametrized.error.log"
    assert rc == 1 and f"traceback in {log}" in err and "KeyError" in err
    text = log.read_text()
    assert "Traceback (most recent call last)" in text and "failing_step" in text
    assert len(list(csv.reader((out / "parametrized.csv").open()))) == 1 + 5  # the 5 good steps kept


@pytest.mark.parametrize(
    "jobs", ["1", pytest.param("2", marks=pytest.mark.skipif(not hasattr(os, "fork"), reason="the child is forked"))]
)
def test_a_failure_while_building_the_controller_keeps_the_first_run(fmu_path, tmp_path, capsys, monkeypatch, jobs):
    """Also with --jobs 2, where the parametrized run is the forked child's: reported alike."""
    import cosim.build as build

    real = build.build_controller

    def broken_for_parametrized(sc, kind, *a, **k):
        if kind == "parametrized":
            raise RuntimeError("basis exploded")
        return real(sc, kind, *a, **k)

    monkeypatch.setattr(build, "build_controller", broken_for_parametrized)
    f = tmp_path / "s.toml"
    f.write_text(SHORT)
    out = tmp_path / "out"
    rc, err = _run_cli(["run", f, "--out", out, "--fmu", fmu_path, "--quiet", "--no-figures", "--jobs", jobs], capsys)
    assert rc == 1 and "parametrized run failed before its first step: RuntimeError: basis exploded" in err
    log = (out / "parametrized.error.log").read_text()
    assert log.startswith("parametrized: RuntimeError: basis exploded") and "broken_for_parametrized" in log
    assert json.loads((out / "summary.json").read_text())["controllers"]["full"]["completed"]


# ---------------------------------------------------------------- interruptions


def test_interrupt_while_the_second_controller_is_set_up_keeps_the_first(fmu_path, tmp_path, capsys, monkeypatch):
    import cosim.build as build

    real = build.build_controller

    def ctrl_c_for_parametrized(sc, kind, *a, **k):
        if kind == "parametrized":
            raise KeyboardInterrupt
        return real(sc, kind, *a, **k)

    monkeypatch.setattr(build, "build_controller", ctrl_c_for_parametrized)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    f = tmp_path / "s.toml"
    f.write_text(SHORT)
    out = tmp_path / "out"
    rc, err = _run_cli(["run", f, "--out", out, "--fmu", fmu_path, "--quiet"], capsys)
    assert rc == 130 and f"results so far in {out}/" in err
    assert len(list(csv.reader((out / "full.csv").open()))) == 21
    assert set(json.loads((out / "summary.json").read_text())["controllers"]) == {"full"}
    assert not list((tmp_path / "tmp").iterdir())  # the plant's extraction folder is gone


def test_plant_removes_its_extraction_folder_on_every_exit(fmu_path, tmp_path, monkeypatch):
    from fmpy.fmi2 import FMU2Slave

    from cosim.fmu import Plant, PlantError

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    with pytest.raises(PlantError):
        Plant(fmu_path, parameters={"m": -1.0})
    with Plant(fmu_path) as plant:
        assert Path(plant._unzipdir).parent == tmp_path
    monkeypatch.setattr(FMU2Slave, "instantiate", lambda self, **k: (_ for _ in ()).throw(KeyboardInterrupt))
    with pytest.raises(KeyboardInterrupt):
        Plant(fmu_path)
    assert not list(tmp_path.iterdir())


def _steps(path: Path) -> int:
    return len(list(csv.reader(path.open()))) - 1


@pytest.mark.parametrize("sig,status", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_during_the_second_controller_keeps_the_first_and_cleans_up(fmu_path, tmp_path, sig, status):
    # a real process and a real signal, sent once the first controller's CSV is on disk
    f = tmp_path / "long.toml"
    f.write_text(
        "[scenario]\nduration = 300.0\n[reference.x]\nsteps = [[1.0, 1.0]]\n[controller.full]\nhorizon = 20\n"
    )  # a long run that stays cheap per step
    out, tmp = tmp_path / "out", tmp_path / "tmp"
    tmp.mkdir()
    env = dict(os.environ, TMPDIR=str(tmp))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cosim.cli",
            "run",
            str(f),
            "--out",
            str(out),
            "--fmu",
            str(fmu_path),
            "--quiet",
            "--no-figures",
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while not (out / "full.csv").exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.005)
        assert proc.poll() is None, "the run ended before the signal could be sent"
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == status, err
    assert "Traceback" not in err and f"results so far in {out}/" in err
    assert _steps(out / "full.csv") == 6000  # the first run, complete
    summary = json.loads((out / "summary.json").read_text())["controllers"]
    assert summary["full"]["completed"] and summary["full"]["steps"] == 6000
    if "parametrized" in summary:  # the signal landed in the loop: the partial run is kept
        name = "SIGTERM" if sig == signal.SIGTERM else "SIGINT"
        assert not summary["parametrized"]["completed"] and name in summary["parametrized"]["stop_reason"]
        assert _steps(out / "parametrized.csv") == summary["parametrized"]["steps"] < 6000
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]  # no half-written file
    assert not list(tmp.iterdir())  # no extraction folder left in TMPDIR


def test_sigterm_in_the_loop_keeps_the_partial_run_and_exits_143(fmu_path, tmp_path, capsys, monkeypatch):
    # a real SIGTERM to this process, delivered while the master is stepping the second controller
    class KillAt:
        def __init__(self, label, enabled=True):
            self.label = label

        def __call__(self, k, n):
            if self.label == "parametrized" and k >= 10:
                os.kill(os.getpid(), signal.SIGTERM)

        def end_line(self):
            pass

    monkeypatch.setattr(cli_run, "Progress", KillAt)
    f = tmp_path / "s.toml"
    f.write_text(SHORT.replace("1.0", "3.0"))
    out = tmp_path / "out"
    before = signal.getsignal(signal.SIGTERM)
    rc, err = _run_cli(["run", f, "--out", out, "--fmu", fmu_path, "--quiet", "--no-figures"], capsys)
    assert rc == 143 and "interrupted (SIGTERM)" in err
    assert signal.getsignal(signal.SIGTERM) is before  # the CLI's handler is gone again
    s = json.loads((out / "summary.json").read_text())["controllers"]
    assert s["full"]["completed"] and _steps(out / "full.csv") == 60
    p = s["parametrized"]
    assert not p["completed"] and p["stop_reason"] == "interrupted (SIGTERM)"
    assert 10 <= _steps(out / "parametrized.csv") == p["steps"] < 60


def test_other_output_options_are_checked_before_the_work(fmu_path, tmp_path, capsys, monkeypatch):
    import cosim.bench as bench
    import cosim.fmu as fmu

    monkeypatch.setattr(bench, "run_bench", lambda *a, **k: pytest.fail("benchmarked despite an unusable --out"))
    monkeypatch.setattr(fmu, "build_fmu", lambda *a, **k: pytest.fail("built despite an unusable --output"))
    a_file = tmp_path / "taken"
    a_file.write_text("x")
    for args, option in (
        (["bench", "--quick", "--fmu", fmu_path, "--out", a_file], f"--out {a_file}"),
        (["fmu", "build", "--output", a_file / "Q.fmu"], f"--output {a_file}"),
        (["fmu", "replay", a_file, "--fmu", fmu_path, "--work", a_file], f"--work {a_file}"),
        (["compare", tmp_path, a_file, "--update-baseline"], f"--update-baseline {a_file}: is a file"),
        (["compare", a_file, a_file, "--tol", "x=-1"], "--tol x = -1.0 is out of range"),
    ):
        rc, err = _run_cli(args, capsys)
        assert rc == 2 and option in _one_error_line(err), err


def test_an_unforeseen_error_is_one_line_and_a_log(tmp_path, capsys, monkeypatch):
    import cosim.figures as figures

    monkeypatch.setattr(figures, "plot_results", lambda out: 1 / 0)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    rc, err = _run_cli(["plot", tmp_path], capsys)
    line = _one_error_line(err)
    assert rc == 1 and "internal error: ZeroDivisionError" in line
    (log,) = (tmp_path / "tmp").glob("quadmpc-error-*.log")
    assert str(log) in line and "Traceback (most recent call last)" in log.read_text()


def test_no_c_compiler_is_one_line_and_exit_1(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    rc, err = _run_cli(["fmu", "build", "--output", tmp_path / "Q.fmu"], capsys)
    line = _one_error_line(err)
    assert rc == 1 and "no-such-cc" in line and not (tmp_path / "Q.fmu").exists()


def test_a_signal_inside_a_held_section_is_raised_at_its_end():
    from cosim.interrupts import SignalGuard, Terminated, held

    done = []
    with SignalGuard() as guard:
        with pytest.raises(Terminated):
            with held():
                os.kill(os.getpid(), signal.SIGTERM)
                for _ in range(1000):  # the handler has run by now: it must not cut this short
                    pass
                done.append("finished")
        assert done == ["finished"] and guard.exit_status == 143
        with pytest.raises(KeyboardInterrupt):  # outside a held section: at once
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):
                pass
            done.append("not reached")
    assert done == ["finished"]


def test_a_path_the_system_refuses_is_a_usage_error(tmp_path, capsys):
    long = "a" * 5000
    for args in (["run", long + ".toml"], ["run", "paper", "--fmu", long], ["plot", long], ["compare", long, long]):
        rc, err = _run_cli(args, capsys)
        line = _one_error_line(err)
        assert rc == 2 and "File name too long" in line and len(line) < 200, line


def test_replay_of_a_csv_without_the_commands(short_run, fmu_path, tmp_path, capsys):
    rows = list(csv.reader((short_run / "parametrized.csv").open()))
    keep = [j for j, h in enumerate(rows[0]) if not h.startswith("omega3")]
    with (tmp_path / "cut.csv").open("w", newline="") as fh:
        csv.writer(fh).writerows([[r[j] for j in keep] for r in rows])
    rc, err = _run_cli(["fmu", "replay", tmp_path / "cut.csv", "--fmu", fmu_path, "--work", tmp_path / "w"], capsys)
    assert rc == 2 and "cut.csv: no 'omega3' column" in _one_error_line(err)


@pytest.mark.parametrize(
    "argv",
    [
        ["fmu", "build", "--fmi-version", "7"],
        ["run", "paper", "--controller", "fmux"],
        ["robustness", "--seed", "abc"],
        ["run"],
        [],
    ],
)
def test_argument_errors_are_one_line(argv, capsys):
    """argparse's own refusals (bad choice, bad type, missing argument) follow the one-line rule too."""
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith("quadmpc") and "error:" in line and "--help" in line


@pytest.mark.parametrize("flights", ["0", "100000000000"])
def test_robustness_flight_count_is_bounded_before_anything_runs(flights, capsys):
    assert cli.main(["robustness", "--flights", flights, "--quiet"]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "--flights" in line and "[1, 100000]" in line

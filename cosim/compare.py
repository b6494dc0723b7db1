"""Regression comparison of two runs, baselines, and the cross-tool replay of a run's commands
through `fmpy simulate` (the FMU must behave the same under another master)."""

from __future__ import annotations

import csv
import math
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controller.model import STATE_NAMES
from cosim.results import INPUT_COLUMNS, REF_COLUMNS, STATE_COLUMNS, ResultFileError, Table, read_csv, read_summary
from fmu_src.variables import INPUT_NAMES

TIMING = ("step_time", "solve_time", "plant_time", "iterations")  # machine-dependent: not compared
BASELINE_COLUMNS = ("time [s]", *REF_COLUMNS, *STATE_COLUMNS, *INPUT_COLUMNS, "slack [rad]", "fallback [-]")


class CompareError(Exception):
    """The inputs cannot be compared (missing files, different signals or time bases): exit 2."""


@dataclass
class SignalDiff:
    run: str
    signal: str
    unit: str
    max_abs: float
    at_time: float
    tolerance: float

    @property
    def ok(self) -> bool:
        return self.max_abs <= self.tolerance


def _pairs(a: Path, b: Path) -> list[tuple[str, Path, Path]]:
    if a.is_file() and b.is_file():
        return [(a.stem, a, b)]
    if a.is_dir() and b.is_dir():
        names = sorted({p.name for p in a.glob("*.csv")} & {p.name for p in b.glob("*.csv")})
        only = sorted({p.name for p in a.glob("*.csv")} ^ {p.name for p in b.glob("*.csv")})
        if not names:
            raise CompareError(f"{a} and {b} have no result CSV in common")
        if only:
            raise CompareError(f"result files present on one side only: {', '.join(only)}")
        return [(Path(n).stem, a / n, b / n) for n in names]
    for p in (a, b):
        if not p.exists():
            raise CompareError(f"{p}: no such file or directory")
    raise CompareError(f"compare two directories or two CSV files, not {a} and {b}")


REPLAYED = ("time", *STATE_NAMES, *INPUT_NAMES)  # what a replay reads


def _read(p: Path, numeric: tuple[str, ...] = ("time",)) -> Table:
    """A result CSV with at least one row and the `numeric` columns, else CompareError."""
    try:
        return read_csv(p, min_rows=1, numeric=numeric)
    except ResultFileError as exc:
        raise CompareError(str(exc)) from None


def compare_runs(
    a: str | Path, b: str | Path, atol: float = 1e-9, rtol: float = 0.0, per_signal: dict | None = None
) -> list[SignalDiff]:
    """Per run and signal: the largest |A - B| and when it occurs, against atol + rtol |B|."""
    per_signal = per_signal or {}
    out = []
    for run, pa, pb in _pairs(Path(a), Path(b)):
        ta, tb = _read(pa), _read(pb)
        sig_a = [n for n in ta.names if n not in TIMING and ta[n].dtype != object]
        sig_b = [n for n in tb.names if n not in TIMING and tb[n].dtype != object]
        if set(sig_a) != set(sig_b):
            diff = sorted(set(sig_a) ^ set(sig_b))
            raise CompareError(f"{run}: the signals differ ({', '.join(diff)} on one side only)")
        if len(ta) != len(tb) or not np.allclose(ta["time"], tb["time"], rtol=0, atol=1e-9):
            raise CompareError(
                f"{run}: different time bases ({len(ta)} rows from {ta['time'][0]:g} s against "
                f"{len(tb)} rows from {tb['time'][0]:g} s)"
            )
        for n in sig_a:
            if n == "time":
                continue
            d = np.abs(ta[n] - tb[n])
            d = np.where(np.isnan(ta[n]) & np.isnan(tb[n]), 0.0, d)
            d = np.where(np.isnan(d), np.inf, d)
            k = int(np.argmax(d))
            tol = per_signal.get(n, atol + rtol * float(np.max(np.abs(tb[n])) if len(tb) else 0.0))
            out.append(SignalDiff(run, n, ta.units.get(n, ""), float(d[k]), float(ta["time"][k]), tol))
    return out


def _flatten(d, prefix=""):
    out = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            out.update(_flatten(v, f"{prefix}{i}."))
    elif isinstance(d, (int, float)) and not isinstance(d, bool):
        out[prefix[:-1]] = float(d)
    return out


def compare_summaries(a: Path, b: Path) -> dict[str, tuple[float, float, float]]:
    """Every numeric summary metric: (A, B, A - B), timing and version entries included as information."""
    fa, fb = Path(a) / "summary.json", Path(b) / "summary.json"
    if not (fa.is_file() and fb.is_file()):
        return {}
    try:
        sa, sb = _flatten(read_summary(a)), _flatten(read_summary(b))
    except ResultFileError as exc:
        raise CompareError(str(exc)) from None
    return {k: (sa[k], sb[k], sa[k] - sb[k]) for k in sorted(set(sa) & set(sb)) if ".config." not in k}


def overlay_figure(a: Path, b: Path, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pairs = _pairs(Path(a), Path(b))
    sig = [
        ("x", "x [m]", 1),
        ("y", "y [m]", 1),
        ("z", "z [m]", 1),
        ("phi", "phi [deg]", 180 / math.pi),
        ("theta", "theta [deg]", 180 / math.pi),
        ("omega1", "omega1 [rad/s]", 1),
    ]
    fig, axes = plt.subplots(len(sig), 1, figsize=(9, 1.9 * len(sig)), sharex=True)
    for run, pa, pb in pairs:
        ta, tb = _read(pa), _read(pb)
        for ax, (n, lab, s) in zip(axes, sig):
            ax.plot(ta["time"], ta[n] * s, lw=1.2, label=f"A {run}")
            ax.plot(tb["time"], tb[n] * s, lw=1.0, ls="--", label=f"B {run}")
            ax.set_ylabel(lab)
            ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    axes[0].set_title(f"A = {a}   B = {b}")
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def update_baseline(run_dir: Path, baseline_dir: Path) -> list[Path]:
    """Store a run's physical signals (no timing) as the baseline, in full precision (repr, the
    shortest exact round trip), so that a run of unchanged code compares equal at --atol 0."""
    baseline_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for src in sorted(Path(run_dir).glob("*.csv")):
        t = _read(src)
        keep = [c for c in BASELINE_COLUMNS if c.partition(" [")[0] in t]
        with open(baseline_dir / src.name, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(keep)
            cols = [t[c.partition(" [")[0]] for c in keep]
            for row in zip(*cols):
                w.writerow([repr(float(v)) for v in row])
        written.append(baseline_dir / src.name)
    if (Path(run_dir) / "summary.json").is_file():
        shutil.copy(Path(run_dir) / "summary.json", baseline_dir / "summary.json")
    return written


# ---------------------------------------------------------------- cross-tool replay


def write_replay_input(run_csv: Path, path: Path) -> tuple[float, float]:
    """The run's rotor commands as an fmpy input CSV holding each u_k over [t_k, t_k+1): a
    zero-order hold written as two rows at every switching time (fmpy applies the value after
    such an event), so no interpolation blends neighbouring commands."""
    t = _read(run_csv, REPLAYED)
    _check_fixed_steps(run_csv, t["time"])
    U = np.column_stack([t[f"omega{i}"] for i in range(1, 5)]).tolist()
    times = t["time"].tolist()
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time", *INPUT_NAMES])
        for k, tk in enumerate(times):
            if k:
                w.writerow([repr(tk), *map(repr, U[k - 1])])
            w.writerow([repr(tk), *map(repr, U[k])])
    tau = float(t["time"][1] - t["time"][0]) if len(t) > 1 else 0.05
    return tau, float(t["time"][-1] + tau)


def _check_fixed_steps(run_csv: Path, time: np.ndarray) -> None:
    """A replay holds each command for one tau_s: the times must be finite and evenly spaced."""
    if len(time) < 2:
        return
    with np.errstate(all="ignore"):
        steps = np.diff(time)
        tau = float(steps[0])
        bad = np.flatnonzero(~(np.abs(steps - tau) <= 1e-6 * abs(tau)) | ~(steps > 0))
    if bad.size or not np.all(np.isfinite(time)):
        k = int(bad[0]) + 1 if bad.size else int(np.flatnonzero(~np.isfinite(time))[0])
        raise CompareError(
            f"{run_csv}: column 'time', row {k + 1}: {time[k]:g} s after {time[k - 1]:g} s breaks the "
            f"fixed steps of {tau:g} s from the first rows (a replay holds each command one step)"
        )


def replay_with_fmpy(run_csv: Path, fmu_path: Path, work: Path) -> float:
    """Replay through the `fmpy simulate` command line; the largest state difference from the run."""
    work.mkdir(parents=True, exist_ok=True)
    inp, outp = work / "replay_input.csv", work / "replay_output.csv"
    tau, stop = write_replay_input(run_csv, inp)
    t = _read(run_csv, REPLAYED)
    start = []
    for n in STATE_NAMES:
        start += [n, repr(float(t[n][0]))]
    fmpy_cli = Path(sys.executable).with_name("fmpy")
    # fmpy simulate gets the FMU unpacked by us, in a folder removed however this call ends
    # (the child, killed on Ctrl-C or SIGTERM, would leave its own extraction in /tmp)
    with tempfile.TemporaryDirectory(prefix="quadmpc-replay-") as unzipped:
        from fmpy import extract

        extract(str(fmu_path), unzipdir=unzipped)
        cmd = [
            str(fmpy_cli) if fmpy_cli.exists() else "fmpy",
            "simulate",
            str(Path(unzipped).resolve()),
            "--interface-type",
            "CoSimulation",
            "--input-file",
            str(inp),
            "--step-size",
            repr(tau),
            "--output-interval",
            repr(tau),
            "--stop-time",
            repr(stop),
            "--output-file",
            str(outp),
            "--start-values",
            *start,
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:  # its last line: the exception (the traceback above it is fmpy's)
        last = (proc.stderr.strip().splitlines() or ["no message"])[-1]
        raise CompareError(f"fmpy simulate failed on {run_csv}: {last[:300]}")
    with open(outp) as f:
        rows = list(csv.reader(f))
    head = [h.strip('"') for h in rows[0]]
    data = np.array([[float(v) for v in r] for r in rows[1:]])
    worst = 0.0
    for n in STATE_NAMES:
        col = data[: len(t), head.index(n)]
        ref = t[n][: len(col)]
        d = np.abs(col - ref)
        d = np.where(np.isnan(col) & np.isnan(ref), 0.0, np.where(np.isnan(d), np.inf, d))  # NaN on one side differs
        worst = max(worst, float(np.max(d)) if d.size else 0.0)
    return worst


# ---------------------------------------------------------------- sweep tables


@dataclass
class PointChange:
    """One point whose result differs between two sweep tables."""

    id: str
    settings: str
    status: tuple  # (A, B)
    metrics: list  # (name, A, B, A - B) beyond tolerance


class _NotSweepTable(CompareError):
    """Not a sweep table at all (no id and status columns, or not a CSV): maybe a run's CSV."""


def _sweep_rows(p: Path) -> tuple[list[str], list[dict]]:
    """cosim.sweep.table.read_rows, with any file that is not a sweep table (not UTF-8, a field
    beyond the csv module's limit, no index column) a CompareError naming it."""
    from cosim.sweep.table import TableError, read_rows

    try:
        names, rows = read_rows(p)
    except TableError as exc:
        raise _NotSweepTable(str(exc)) from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise _NotSweepTable(f"{p}: not a sweep table ({str(exc)[:80]})") from None
    except KeyError as exc:  # a header with id and status but not the other columns rows are keyed by
        raise CompareError(f"{p}: not a sweep table (no {exc.args[0]} column)") from None
    missing = [c for c in ("index", "id", "status", "controller") if c not in names]
    if missing:
        raise CompareError(f"{p}: not a sweep table (no {missing[0]} column)")
    return names, rows


def is_sweep_table(p: str | Path) -> bool:
    """A sweep table (sweep.csv, or a directory holding one) rather than a run's results."""
    p = Path(p)
    if p.is_dir():
        p = p / "sweep.csv"
    if not p.is_file():
        return False
    try:
        _sweep_rows(p)
    except _NotSweepTable:
        return False
    except CompareError:  # a sweep table's header with something missing: compare_sweeps says what
        return True
    return True


def compare_sweeps(
    a: str | Path, b: str | Path, atol: float = 1e-9, rtol: float = 0.0
) -> tuple[list[PointChange], list[str], list[str]]:
    """Points of two sweep tables matched by id (the hash of their settings): those whose
    status or any metric (timing excluded) differs beyond atol + rtol |B|, and the ids found
    on one side only. No point in common: CompareError."""
    from cosim.sweep.table import METRIC_NAMES, as_float

    def load(p):
        p = Path(p)
        return _sweep_rows(p / "sweep.csv" if p.is_dir() else p)

    (na, ra), (nb, rb) = load(a), load(b)
    da, db = {r["id"]: r for r in ra}, {r["id"]: r for r in rb}
    common = [i for i in da if i in db]
    if not common:
        raise CompareError(f"{a} and {b} have no point in common (different sweeps or settings)")
    axes = na[3 : na.index("status")]
    metrics = [m for m in ("stop_time", "steps", *METRIC_NAMES) if m in na and m in nb]
    changes = []
    for i in common:
        pa, pb = da[i], db[i]
        bad = []
        for m in metrics:
            va, vb = as_float(pa[m]), as_float(pb[m])
            if math.isnan(va) and math.isnan(vb):
                continue
            d = va - vb
            if math.isnan(d) or abs(d) > atol + rtol * abs(vb):
                bad.append((m, va, vb, d))
        if bad or pa["status"] != pb["status"]:
            settings = ", ".join(f"{k} = {pa[k]}" for k in ("controller", *axes))
            changes.append(PointChange(i, settings, (pa["status"], pb["status"]), bad))
    return changes, [i for i in da if i not in db], [i for i in db if i not in da]


__all__ = [
    "CompareError",
    "SignalDiff",
    "compare_runs",
    "compare_summaries",
    "overlay_figure",
    "replay_with_fmpy",
    "update_baseline",
    "write_replay_input",
    "PointChange",
    "compare_sweeps",
    "is_sweep_table",
]

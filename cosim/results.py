"""Result files: one CSV per controller (header names units) and summary.json; reading back."""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import platform
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np

from controller.offset_free import DISTURBANCE_NAMES, DISTURBANCE_UNITS, wrap_angle
from cosim.master import RunResult
from fmu_src.variables import STATE_NAMES, STATE_UNITS

REF_COLUMNS = ("x_ref [m]", "y_ref [m]", "z_ref [m]", "psi_ref [rad]")
STATE_COLUMNS = tuple(f"{n} [{u}]" for n, u in zip(STATE_NAMES, STATE_UNITS))
INPUT_COLUMNS = tuple(f"omega{i} [rad/s]" for i in range(1, 5))
INFO_COLUMNS = (
    "step_time [s]",
    "solve_time [s]",
    "plant_time [s]",
    "iterations [-]",
    "status [-]",
    "slack [rad]",
    "fallback [-]",
)
COLUMNS = ("time [s]", *REF_COLUMNS, *STATE_COLUMNS, *INPUT_COLUMNS, *INFO_COLUMNS)
# with an estimator: its estimate after the update at t_k, then the estimated disturbances
ESTIMATE_COLUMNS = (
    *(f"{n}_hat [{u}]" for n, u in zip(STATE_NAMES, STATE_UNITS)),
    *(f"{n}_hat [{u}]" for n, u in zip(DISTURBANCE_NAMES, DISTURBANCE_UNITS)),
)
SETTLE_BAND = 0.05  # m: the tolerance of "settled" for position steps
ANGLE_TOLERANCE_DEG = 0.05  # the project's tolerance on the angle box (the nonlinear plant against the model)
VERDICTS = ("completed", "completed with violations", "lost", "stopped")
HOLD_MIN_S = 4.0  # s: references constant at least this long count as a hold
HOLD_WINDOW_S = 2.0  # s: the steady-state error of a hold is taken over its last 2 s
CHUNK = 10_000  # rows converted to text at a time: memory stays flat for long runs


class ResultFileError(ValueError):
    """A result CSV or summary.json that cannot be read back; the message names the file and why."""


@contextlib.contextmanager
def _atomic(path: Path):
    """Write to a hidden sibling, then rename: a reader (or an interrupted run) never sees half a file."""
    part = path.with_name(f".{path.name}.part")
    try:
        with open(part, "w", newline="") as f:
            yield f
        os.replace(part, path)
    finally:
        part.unlink(missing_ok=True)


def write_csv(res: RunResult, path: Path) -> Path:
    """Numbers in full precision (repr), so a replay reproduces the run exactly."""
    cols = (res.t, res.ref, res.x, res.u, res.step_time, res.solve_time, res.plant_time)
    with _atomic(path) as f:
        w = csv.writer(f)
        w.writerow(COLUMNS + (ESTIMATE_COLUMNS if res.estimate is not None else ()))
        for a in range(0, len(res), CHUNK):
            numeric = np.column_stack([c[a : a + CHUNK] for c in cols]).tolist()
            iters, slack = res.iterations[a : a + CHUNK].tolist(), res.slack[a : a + CHUNK].tolist()
            fb = res.fallback[a : a + CHUNK].astype(int).tolist()
            est = res.estimate[a : a + CHUNK].tolist() if res.estimate is not None else None
            for k, row in enumerate(numeric):  # Python floats: repr is the shortest exact round trip
                extra = list(map(repr, est[k])) if est is not None else []
                w.writerow([*map(repr, row), iters[k], res.status[a + k], repr(slack[k]), fb[k], *extra])
    return path


@dataclass
class Table:
    """A result CSV read back: columns by their name without the unit."""

    columns: dict
    units: dict

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __contains__(self, name: str) -> bool:
        return name in self.columns

    def __len__(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0

    @property
    def names(self) -> list[str]:
        return list(self.columns)


def read_csv(path: str | Path, min_rows: int = 0, numeric: tuple[str, ...] = ()) -> Table:
    """A result CSV; ResultFileError if it is unreadable, ragged, has fewer than `min_rows`
    data rows or a non-numeric entry in one of the `numeric` columns."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = [r for r in csv.reader(f) if r]
    except OSError as exc:
        raise ResultFileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise ResultFileError(f"{path}: not a result CSV ({exc})") from None
    if not rows:
        raise ResultFileError(f"{path}: empty file")
    header = rows[0]
    for i, r in enumerate(rows[1:]):
        if len(r) != len(header):
            raise ResultFileError(f"{path}: row {i + 1} has {len(r)} fields, the header {len(header)}")
    if len(rows) - 1 < min_rows:
        raise ResultFileError(f"{path}: {len(rows) - 1} data rows (a header only?), at least {min_rows} needed")
    names, units = [], {}
    for h in header:
        name, _, unit = h.partition(" [")
        names.append(name)
        units[name] = unit.rstrip("]")
    cols = {}
    for j, n in enumerate(names):
        vals = [r[j] for r in rows[1:]]
        try:
            cols[n] = np.array([float(v) for v in vals])
        except ValueError:
            cols[n] = np.array(vals, dtype=object)
    for n in numeric:
        if n not in cols:
            raise ResultFileError(f"{path}: no {n!r} column")
        if cols[n].dtype == object:
            bad = next(i for i, v in enumerate(cols[n]) if not _is_float(v))
            raise ResultFileError(f"{path}: column {n!r}, row {bad + 1}: {str(cols[n][bad])[:30]!r} is not a number")
    return Table(cols, units)


def _is_float(v: str) -> bool:
    try:
        float(v)
        return True
    except ValueError:
        return False


def _step_metrics(t, y, events, end_time):
    """Rise (10-90 %) and settling (within SETTLE_BAND until the next step) time of each step."""
    out = []
    for i, (ts, a, b) in enumerate(events):
        t_next = events[i + 1][0] if i + 1 < len(events) else end_time
        sel = (t >= ts) & (t < t_next)
        tt, yy = t[sel], y[sel]
        if len(tt) == 0:
            continue
        d = b - a
        frac = (yy - a) / d
        t10 = tt[np.argmax(frac >= 0.1)] if np.any(frac >= 0.1) else math.nan
        t90 = tt[np.argmax(frac >= 0.9)] if np.any(frac >= 0.9) else math.nan
        outside = np.abs(yy - b) > SETTLE_BAND
        if not outside.any():
            settle = 0.0
        elif outside[-1]:
            settle = math.nan  # never settled before the next step
        else:
            settle = float(tt[np.flatnonzero(outside)[-1] + 1] - ts)
        overshoot = float(max(0.0, np.max((yy - b) * np.sign(d))))
        out.append(
            {
                "time": ts,
                "from": a,
                "to": b,
                "rise_time": float(t90 - t10),
                "settling_time": settle,
                "overshoot": overshoot,
            }
        )
    return out


def holds(t: np.ndarray, ref: np.ndarray, y: np.ndarray, end_time: float, tau_s: float) -> list[dict]:
    """Steady-state errors per hold: for each stretch of at least HOLD_MIN_S over which the x, y, z
    and psi references are all constant, the largest |error| per channel in its last HOLD_WINDOW_S."""
    if len(t) == 0:
        return []
    change = np.r_[True, np.any(ref[1:] != ref[:-1], axis=1)]
    starts = np.flatnonzero(change)
    out = []
    for i, a in enumerate(starts):
        b = starts[i + 1] if i + 1 < len(starts) else len(t)
        t0, t1 = float(t[a]), float(t[b - 1] + tau_s) if b == len(t) else float(t[b])
        if t1 - t0 < HOLD_MIN_S - 1e-9:
            continue
        sel = slice(a, b)
        win = t[sel] >= t1 - HOLD_WINDOW_S - 1e-9
        e = np.abs(y[sel][win] - ref[sel][win])
        e[:, 3] = np.abs(wrap_angle(y[sel][win][:, 3] - ref[sel][win][:, 3]))
        out.append(
            {
                "start": t0,
                "end": t1,
                "reference": {c: float(ref[a, j]) for j, c in enumerate(("x", "y", "z", "psi"))},
                "window_s": HOLD_WINDOW_S,
                "max_abs_error": {c: float(e[:, j].max()) for j, c in enumerate(("x", "y", "z", "psi"))},
            }
        )
    return out


def timing_stats(v: np.ndarray) -> dict:
    """mean, median, p99 and max of per-iteration times (None for an empty run)."""
    if len(v) == 0:
        return {"mean": None, "median": None, "p99": None, "max": None}
    med, p99, top = np.percentile(v, (50, 99, 100))  # one partial sort for all three
    return {"mean": float(np.mean(v)), "median": float(med), "p99": float(p99), "max": float(top)}


def verdict(res: RunResult) -> tuple[str, list[dict]]:
    """What became of a run (one of VERDICTS) and its violations: "lost" when it stopped on a loss of
    control, "stopped" when something else cut it short (an error, Ctrl-C), else "completed with
    violations" when a peak angle went beyond the limit plus ANGLE_TOLERANCE_DEG (each violation:
    which angle, how far beyond the limit, when its peak and its first step beyond were, for how
    long), else "completed"."""
    limit = float(res.config.get("angle_limit_deg", 5.0))
    violations = []
    if len(res):
        ang = np.degrees(np.abs(res.x[:, [6, 8]]))
        for j, name in enumerate(("phi", "theta")):
            over = np.flatnonzero(ang[:, j] > limit + ANGLE_TOLERANCE_DEG)
            if over.size:
                k = int(np.argmax(ang[:, j]))
                violations.append(
                    {
                        "what": f"|{name}|",
                        "limit_deg": limit,
                        "tolerance_deg": ANGLE_TOLERANCE_DEG,
                        "peak_deg": float(ang[k, j]),
                        "beyond_limit_deg": float(ang[k, j] - limit),
                        "peak_time_s": float(res.t[k]),
                        "first_time_s": float(res.t[over[0]]),
                        "steps_beyond": int(over.size),
                    }
                )
    if not res.completed:
        return ("lost" if res.stop_reason.startswith("loss of control") else "stopped"), violations
    return ("completed with violations" if violations else "completed"), violations


def verdict_text(name: str, v: str, violations: list[dict], stop_reason: str = "") -> str:
    """One line for the CLI: the verdict, the reason of a stop and each violation's amount and time."""
    parts = [f"{name}: {v}"]
    if v in ("lost", "stopped"):
        parts[0] += f" ({stop_reason})"
    for e in violations:
        parts.append(
            f"{e['what']} peaked at {e['peak_deg']:.3f} deg, {e['beyond_limit_deg']:.3f} deg beyond the "
            f"{e['limit_deg']:g} deg limit at t = {e['peak_time_s']:g} s ({e['steps_beyond']} steps beyond "
            f"limit + {e['tolerance_deg']:g} deg from t = {e['first_time_s']:g} s)"
        )
    return "; ".join(parts)


def summarize(res: RunResult, detail: bool = True) -> dict:
    """The numbers a reader of a run wants first (all SI, angles also in degrees). detail=False
    leaves out the per-hold errors, the psi step, the plant's timing, the final position and
    estimate and the configuration (what a sweep's row does not hold: its cost per point)."""
    sc = res.scenario
    limit = float(res.config.get("angle_limit_deg", 5.0))
    out = {
        "controller": res.controller,
        "solver": res.solver,
        "n_variables": res.n_variables,
        "completed": res.completed,
        "stop_reason": res.stop_reason,
        "stop_time": res.stop_time,
        "steps": len(res),
        "wall_time_s": res.wall_time,
    }
    out["verdict"], out["violations"] = verdict(res)
    if len(res) == 0:
        return out
    e = res.x[:, [0, 2, 4, 10]] - res.ref
    out["rms_error"] = {c: float(np.sqrt(np.mean(e[:, i] ** 2))) for i, c in enumerate(("x", "y", "z", "psi"))}
    out["steps_response"] = {
        c: _step_metrics(res.t, res.x[:, [0, 2, 4, 10][i]], sc.references[c].step_events(), sc.duration)
        for i, c in enumerate(("x", "y", "z", "psi")[: 4 if detail else 3])
    }
    if detail:
        out["holds"] = holds(res.t, res.ref, res.x[:, [0, 2, 4, 10]], sc.duration, sc.tau_s)
    if res.estimate is not None and detail:
        out["final_disturbance_estimate"] = {n: float(v) for n, v in zip(DISTURBANCE_NAMES, res.estimate[-1, 12:])}
    ang = np.degrees(np.abs(res.x[:, [6, 8]]))
    out["max_abs_phi_deg"] = float(ang[:, 0].max())
    out["max_abs_theta_deg"] = float(ang[:, 1].max())
    out["angle_limit_deg"] = limit
    out["max_angle_violation_deg"] = float(max(0.0, ang.max() - limit))
    out["constraints_held"] = bool(ang.max() <= limit + ANGLE_TOLERANCE_DEG)
    out["min_rotor_speed"] = float(res.u.min())
    out["max_rotor_speed"] = float(res.u.max())
    du = np.diff(res.u, axis=0)
    out["max_rate_per_step"] = float(np.abs(du).max()) if len(du) else 0.0
    out["step_time_s"] = timing_stats(res.step_time)
    out["solve_time_s"] = timing_stats(res.solve_time)
    out["soft_constraint_steps"] = int(np.count_nonzero(res.slack > 1e-9))
    out["fallback_steps"] = int(np.count_nonzero(res.fallback))
    if not detail:
        return out
    out["final_position"] = {"x": float(res.x[-1, 0]), "y": float(res.x[-1, 2]), "z": float(res.x[-1, 4])}
    out["plant_time_s"] = timing_stats(res.plant_time)
    out["first_step_time_s"] = float(res.step_time[0])
    out["real_time_factor"] = float(res.t[-1] + sc.tau_s) / res.wall_time if res.wall_time > 0 else None
    out["config"] = _jsonable(res.config)
    return out


def _jsonable(v):
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (np.floating, np.integer)):
        return _jsonable(v.item())  # a numpy NaN becomes None like a Python one
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def versions(solver: str) -> dict:
    def ver(pkg):
        try:
            return metadata.version(pkg)
        except metadata.PackageNotFoundError:
            return None

    pkg = {"daqp": "daqp", "osqp": "osqp", "native": "quadmpc"}.get(solver, "casadi")  # native: ctrl_src/qp.c
    return {
        "quadmpc": ver("quadmpc"),
        "fmpy": ver("fmpy"),
        "casadi": ver("casadi"),
        "numpy": ver("numpy"),
        "solver": solver,
        "solver_package": pkg,
        "solver_version": ver(pkg),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor() or None,
    }


def write_results(results: list[RunResult], out: Path, fmu_path: Path | None = None) -> dict:
    """<controller>.csv for each run and summary.json for all of them."""
    out.mkdir(parents=True, exist_ok=True)
    for r in results:
        write_csv(r, out / f"{r.controller}.csv")
    return write_summary(results, out, fmu_path)


def write_summary(results: list[RunResult], out: Path, fmu_path: Path | None = None) -> dict:
    """summary.json for the runs so far (rewritten as each controller finishes)."""
    summary = {
        "scenario": results[0].scenario.name if results else None,
        "scenario_source": results[0].scenario.source if results else None,
        "fmu": str(fmu_path) if fmu_path else None,
        "versions": versions(results[0].solver if results else "daqp"),
        "controllers": {},
    }
    for r in results:
        summary["controllers"][r.controller] = _jsonable(summarize(r))
    if len(results) == 2 and all(len(r) for r in results):
        a, b = results
        m = min(len(a), len(b))
        d = np.abs(a.x[:m][:, [0, 2, 4, 10]] - b.x[:m][:, [0, 2, 4, 10]])
        summary["full_vs_parametrized"] = {
            "max_abs_difference": {c: float(d[:, i].max()) for i, c in enumerate(("x", "y", "z", "psi"))},
            "mean_step_time_ratio": float(np.mean(a.step_time[:m]) / np.mean(b.step_time[:m]))
            if a.controller == "full"
            else float(np.mean(b.step_time[:m]) / np.mean(a.step_time[:m])),
        }
    with _atomic(out / "summary.json") as f:
        json.dump(summary, f, indent=2, allow_nan=False)
    return summary


def read_summary(out: Path) -> dict:
    """summary.json of a result directory; ResultFileError if it is unreadable or not JSON."""
    path = Path(out) / "summary.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ResultFileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ResultFileError(f"{path}: not valid JSON ({str(exc)[:80]})") from None
    if not isinstance(data, dict):
        raise ResultFileError(f"{path}: not a quadmpc summary (a JSON object expected)")
    return data


class ResultWriter:
    """Writes each run into `out` as soon as it finishes (its CSV, the summary so far and, for a
    run stopped by an exception, <controller>.error.log with the traceback). If `out` stops
    accepting files, everything is written to a new fallback directory instead and
    `fallback_reason` says why. Signals are held while a file is written, so none is cut short."""

    def __init__(self, out: Path, fmu_path: Path | None = None, fallback_parent: Path | None = None):
        self.out, self.fmu_path, self.fallback_parent = Path(out), fmu_path, fallback_parent
        self.results: list[RunResult] = []
        self.logs: dict[str, str] = {}  # controller -> error text
        self.summary: dict = {}
        self.fallback_reason: str | None = None
        self._written: set[str] = set()

    def add(self, res: RunResult) -> None:
        self.results.append(res)
        if res.traceback:
            self.logs[res.controller] = f"{res.controller} run: {res.stop_reason}\n\n{res.traceback}"
        self.flush()

    def add_error(self, controller: str, text: str) -> Path:
        """Record a failure outside the loop (e.g. while building the controller); its log path."""
        self.logs[controller] = text
        self.flush()
        return self.error_log(controller)

    def error_log(self, controller: str) -> Path:
        return self.out / f"{controller}.error.log"

    def flush(self) -> None:
        from cosim.interrupts import held

        with held():
            try:
                self._write_all()
            except OSError as exc:
                if self.fallback_reason is not None:
                    raise
                import tempfile

                self.fallback_reason = f"cannot write to {self.out}: {exc.strerror or exc}"
                parent = self.fallback_parent or Path(tempfile.gettempdir())
                self.out, self._written = Path(tempfile.mkdtemp(prefix="quadmpc-results-", dir=parent)), set()
                self._write_all()

    def _write_all(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        for r in self.results:
            if r.controller not in self._written:
                write_csv(r, self.out / f"{r.controller}.csv")
                self._written.add(r.controller)
                if r.controller not in self.logs:  # an earlier run's log would be taken for this one's
                    self.error_log(r.controller).unlink(missing_ok=True)
        for c, text in self.logs.items():
            if f"{c}.error.log" not in self._written:
                with _atomic(self.error_log(c)) as f:
                    f.write(text)
                self._written.add(f"{c}.error.log")
        if self.results:
            self.summary = write_summary(self.results, self.out, self.fmu_path)

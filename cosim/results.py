"""Result files: one CSV per controller (header names units) and summary.json; reading back."""
from __future__ import annotations

import csv
import json
import math
import platform
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np

from fmu_src.variables import STATE_NAMES, STATE_UNITS
from cosim.master import RunResult

REF_COLUMNS = ("x_ref [m]", "y_ref [m]", "z_ref [m]", "psi_ref [rad]")
STATE_COLUMNS = tuple(f"{n} [{u}]" for n, u in zip(STATE_NAMES, STATE_UNITS))
INPUT_COLUMNS = tuple(f"omega{i} [rad/s]" for i in range(1, 5))
INFO_COLUMNS = ("step_time [s]", "solve_time [s]", "plant_time [s]", "iterations [-]", "status [-]",
                "slack [rad]", "fallback [-]")
COLUMNS = ("time [s]", *REF_COLUMNS, *STATE_COLUMNS, *INPUT_COLUMNS, *INFO_COLUMNS)
SETTLE_BAND = 0.05  # m: the tolerance of "settled" for position steps


def write_csv(res: RunResult, path: Path) -> Path:
    """Numbers in full precision (repr), so a replay reproduces the run exactly."""
    numeric = np.column_stack([res.t, res.ref, res.x, res.u, res.step_time, res.solve_time, res.plant_time]).tolist()
    iters, slack, fb = res.iterations.tolist(), res.slack.tolist(), res.fallback.astype(int).tolist()
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        for k, row in enumerate(numeric):  # Python floats: repr is the shortest exact round trip
            w.writerow([*map(repr, row), iters[k], res.status[k], repr(slack[k]), fb[k]])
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


def read_csv(path: str | Path) -> Table:
    path = Path(path)
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise ValueError(f"{path}: empty file")
    header = rows[0]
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
    return Table(cols, units)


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
        out.append({"time": ts, "from": a, "to": b, "rise_time": float(t90 - t10), "settling_time": settle,
                    "overshoot": overshoot})
    return out


def timing_stats(v: np.ndarray) -> dict:
    """mean, median, p99 and max of per-iteration times (None for an empty run)."""
    if len(v) == 0:
        return {"mean": None, "median": None, "p99": None, "max": None}
    return {"mean": float(np.mean(v)), "median": float(np.median(v)), "p99": float(np.percentile(v, 99)),
            "max": float(np.max(v))}


def summarize(res: RunResult) -> dict:
    """The numbers a reader of a run wants first (all SI, angles also in degrees)."""
    sc = res.scenario
    limit = float(res.config.get("angle_limit_deg", 5.0))
    out = {"controller": res.controller, "solver": res.solver, "n_variables": res.n_variables,
           "completed": res.completed, "stop_reason": res.stop_reason, "stop_time": res.stop_time,
           "steps": len(res), "wall_time_s": res.wall_time}
    if len(res) == 0:
        return out
    e = res.x[:, [0, 2, 4, 10]] - res.ref
    out["rms_error"] = {c: float(np.sqrt(np.mean(e[:, i] ** 2))) for i, c in enumerate(("x", "y", "z", "psi"))}
    out["steps_response"] = {c: _step_metrics(res.t, res.x[:, [0, 2, 4, 10][i]], sc.references[c].step_events(),
                                              sc.duration)
                             for i, c in enumerate(("x", "y", "z", "psi"))}
    ang = np.degrees(np.abs(res.x[:, [6, 8]]))
    out["max_abs_phi_deg"] = float(ang[:, 0].max())
    out["max_abs_theta_deg"] = float(ang[:, 1].max())
    out["angle_limit_deg"] = limit
    out["max_angle_violation_deg"] = float(max(0.0, ang.max() - limit))
    out["constraints_held"] = bool(ang.max() <= limit + 0.05)  # the project's 0.05 deg tolerance
    out["min_rotor_speed"] = float(res.u.min())
    out["max_rotor_speed"] = float(res.u.max())
    du = np.diff(res.u, axis=0)
    out["max_rate_per_step"] = float(np.abs(du).max()) if len(du) else 0.0
    out["final_position"] = {"x": float(res.x[-1, 0]), "y": float(res.x[-1, 2]), "z": float(res.x[-1, 4])}
    out["step_time_s"] = timing_stats(res.step_time)
    out["solve_time_s"] = timing_stats(res.solve_time)
    out["plant_time_s"] = timing_stats(res.plant_time)
    out["first_step_time_s"] = float(res.step_time[0])
    out["soft_constraint_steps"] = int(np.count_nonzero(res.slack > 1e-9))
    out["fallback_steps"] = int(np.count_nonzero(res.fallback))
    out["real_time_factor"] = float(res.t[-1] + sc.tau_s) / res.wall_time if res.wall_time > 0 else None
    out["config"] = _jsonable(res.config)
    return out


def _jsonable(v):
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def versions(solver: str) -> dict:
    def ver(pkg):
        try:
            return metadata.version(pkg)
        except metadata.PackageNotFoundError:
            return None

    pkg = {"daqp": "daqp", "osqp": "osqp"}.get(solver, "casadi")
    return {"quadmpc": ver("quadmpc"), "fmpy": ver("fmpy"), "casadi": ver("casadi"), "numpy": ver("numpy"),
            "solver": solver, "solver_package": pkg, "solver_version": ver(pkg), "python": platform.python_version(),
            "machine": platform.machine(), "processor": platform.processor() or None}


def write_results(results: list[RunResult], out: Path, fmu_path: Path | None = None) -> dict:
    """<controller>.csv for each run and summary.json for all of them."""
    out.mkdir(parents=True, exist_ok=True)
    summary = {"scenario": results[0].scenario.name if results else None,
               "scenario_source": results[0].scenario.source if results else None,
               "fmu": str(fmu_path) if fmu_path else None,
               "versions": versions(results[0].solver if results else "daqp"),
               "controllers": {}}
    for r in results:
        write_csv(r, out / f"{r.controller}.csv")
        summary["controllers"][r.controller] = _jsonable(summarize(r))
    if len(results) == 2 and all(len(r) for r in results):
        a, b = results
        m = min(len(a), len(b))
        d = np.abs(a.x[:m][:, [0, 2, 4, 10]] - b.x[:m][:, [0, 2, 4, 10]])
        summary["full_vs_parametrized"] = {
            "max_abs_difference": {c: float(d[:, i].max()) for i, c in enumerate(("x", "y", "z", "psi"))},
            "mean_step_time_ratio": float(np.mean(a.step_time[:m]) / np.mean(b.step_time[:m]))
            if a.controller == "full" else float(np.mean(b.step_time[:m]) / np.mean(a.step_time[:m])),
        }
    with open(out / "summary.json", "w") as f:
        json.dump(summary, f, indent=2, allow_nan=False)
    return summary


def read_summary(out: Path) -> dict:
    with open(Path(out) / "summary.json") as f:
        return json.load(f)

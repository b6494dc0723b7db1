"""The sweep table: one CSV row per point (id, settings, status, stop reason, summary metrics),
appended and flushed as each point finishes, never rewritten; read back keeping the last row
of each id. CSV rather than Parquet: rows are appended one at a time (a Parquet file cannot
be appended to row by row), pandas and spreadsheets open it as is, and pyarrow would add a
large dependency for tables of at most a few thousand rows."""

from __future__ import annotations

import csv
import fcntl
import io
import math
import os
from pathlib import Path

HEAD = ("id", "index", "controller")
STATUS = ("completed", "stopped", "error", "timeout", "crashed")
RETRIED = ("crashed",)  # the worker died, not the point's own result: a rerun tries it again
TAIL = (("status", ""), ("verdict", ""), ("stop_reason", ""), ("stop_time", "s"), ("steps", "-"))
METRICS = (  # (name, unit): from cosim.results.summarize, plus steady-state errors
    ("max_abs_phi_deg", "deg"),
    ("max_abs_theta_deg", "deg"),
    ("max_angle_violation_deg", "deg"),
    ("constraints_held", "-"),
    ("rms_error_x", "m"),
    ("rms_error_y", "m"),
    ("rms_error_z", "m"),
    ("rms_error_psi", "rad"),
    ("steady_error_x", "m"),
    ("steady_error_y", "m"),
    ("steady_error_z", "m"),
    ("settling_time_x", "s"),
    ("settling_time_y", "s"),
    ("settling_time_z", "s"),
    ("overshoot_x", "m"),
    ("overshoot_y", "m"),
    ("overshoot_z", "m"),
    ("min_rotor_speed", "rad/s"),
    ("max_rotor_speed", "rad/s"),
    ("max_rate_per_step", "rad/s"),
    ("soft_constraint_steps", "-"),
    ("fallback_steps", "-"),
)
TIMING = (  # machine-dependent: recorded, never compared
    ("step_time_median", "s"),
    ("step_time_p99", "s"),
    ("step_time_max", "s"),
    ("solve_time_median", "s"),
    ("wall_time", "s"),
    ("point_time", "s"),
    ("point_cpu", "s"),
    ("worker", ""),
)
TIMING_NAMES = tuple(n for n, _ in TIMING)
METRIC_NAMES = tuple(n for n, _ in METRICS)
DEFAULT_MAPS = ("steady_error_x", "steady_error_z", "max_abs_theta_deg")  # 2-D maps unless sweep.maps says
STEADY_WINDOW = 2.0  # s: steady-state error = mean(y - y_ref) over the last 2 s of the run


class TableError(ValueError):
    """A sweep table cannot be read or appended to (wrong columns, not a sweep table)."""


def _label(name: str, unit: str) -> str:
    return f"{name} [{unit}]" if unit else name


def columns(axis_keys: list[str]) -> list[str]:
    """The header of a sweep table with these axes (axis columns carry the dotted key)."""
    return [*HEAD, *(k for k in axis_keys if k != "controller"), *(_label(n, u) for n, u in (*TAIL, *METRICS, *TIMING))]


def name_of(label: str) -> str:
    return label.partition(" [")[0]


def check_table(path: Path, axis_keys: list[str]) -> None:
    """Raise TableError if PATH exists and was written by a sweep with other columns."""
    path = Path(path)
    if path.is_file() and path.stat().st_size:
        with open(path, newline="") as f:
            head = next(csv.reader(f), [])
        if head != columns(axis_keys):
            raise TableError(f"{path} holds another sweep's table (its columns differ): choose another --out")


class TableWriter:
    """Appends rows to DIR/sweep.csv, one line per finished point, each written whole by
    unbuffered writes: a write that fails (disk full) is taken back to the end of the last
    complete line and raised as OSError, so the table is never left with half a row."""

    def __init__(self, path: Path, axis_keys: list[str]):
        self.path = Path(path)
        self.header = columns(axis_keys)
        self.names = [name_of(h) for h in self.header]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "ab", buffering=0)
        try:  # one writer per table: a second sweep into the same directory would interleave rows
            fcntl.flock(self._f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._f.close()
            raise TableError(f"{self.path} is being written by another running sweep") from None
        try:
            _drop_partial_line(self.path)
            if self.path.stat().st_size == 0:
                self._write(self.header)
            else:
                check_table(self.path, axis_keys)
        except BaseException:
            self._f.close()
            raise

    def _write(self, cells: list[str]) -> None:
        buf = io.StringIO()
        csv.writer(buf).writerow(cells)
        data = buf.getvalue().encode()
        fd = self._f.fileno()
        start = os.fstat(fd).st_size
        try:
            view = memoryview(data)
            while view:
                n = self._f.write(view)
                if not n:
                    raise OSError(28, os.strerror(28))
                view = view[n:]
        except OSError:
            try:
                os.ftruncate(fd, start)  # shrinking needs no space: the table ends with its last whole row
            except OSError:
                pass
            raise

    def append(self, row: dict) -> None:
        from cosim.interrupts import held

        with held():  # Ctrl-C or SIGTERM waits for the end of the line (under the CLI's signal guard)
            self._write([_cell(row.get(n)) for n in self.names])

    def close(self) -> None:
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _drop_partial_line(path: Path) -> None:
    """A writer killed mid-line leaves a line without its newline: cut it (it is no point's row)."""
    with open(path, "rb+") as f:
        f.seek(0, os.SEEK_END)
        size = f.tell()
        if size == 0:
            return
        f.seek(size - 1)
        if f.read(1) == b"\n":
            return
        f.seek(0)
        data = f.read()
        f.truncate(data.rfind(b"\n") + 1)


def _cell(v) -> str:
    """A table cell; line breaks (in a stop reason) become spaces, so every row is one line and
    a row cut short is recognised by its missing newline."""
    if v is None:
        return ""
    if isinstance(v, bool):
        return str(int(v))
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)
    return " ".join(str(v).splitlines())


def read_rows(path: str | Path, last_only: bool = True) -> tuple[list[str], list[dict]]:
    """(column names without units, rows as dicts of strings); with last_only, the last row
    of each id (a crashed point retried later appears twice in the file)."""
    path = Path(path)
    try:
        with open(path, newline="") as f:
            text = f.read()
    except OSError as exc:
        raise TableError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise TableError(f"{path}: not a sweep table (not UTF-8 text)") from None
    if not text.endswith("\n"):  # the last line was cut short (its writer died in it): no row
        text = text[: text.rfind("\n") + 1]
    lines = list(csv.reader(io.StringIO(text)))
    if not lines or "id" not in lines[0] or "status" not in [name_of(h) for h in lines[0]]:
        raise TableError(f"{path}: not a sweep table (no id and status columns)")
    names = [name_of(h) for h in lines[0]]
    rows = [dict(zip(names, r)) for r in lines[1:] if len(r) == len(names)]
    if last_only:
        by_id = {}
        for r in rows:
            by_id[r["id"]] = r
        rows = sorted(by_id.values(), key=lambda r: int(r["index"]) if r["index"].isdigit() else 0)
    return names, rows


def finished_ids(path: str | Path, retry: tuple[str, ...] = ()) -> set[str]:
    """Points a rerun skips: every id whose last row is a result of the point itself, except
    those whose status is in `retry` (e.g. timeout, after raising the timeout)."""
    if not Path(path).is_file():
        return set()
    _, rows = read_rows(path)
    return {r["id"] for r in rows if r["status"] not in (*RETRIED, *retry)}


def as_float(s: str) -> float:
    try:
        return float(s)
    except (TypeError, ValueError):
        return math.nan

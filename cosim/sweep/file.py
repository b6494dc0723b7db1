"""Sweep files (TOML): a base scenario and axes over any scenario key, expanded into points.

Axes address scenario keys by dotted path (``plant.m``, ``controller.parametrization.beta``,
``disturbance.0.amplitude``, ``initial_state.z``); each point edits a copy of the scenario's
TOML data and re-runs the scenario validator, so new scenario sections need no sweep changes.
The key ``controller`` alone selects the controller kind (full or parametrized)."""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import tomllib

from cosim.build import CONTROLLERS
from cosim.scenario import ScenarioError, _read_text, parse_scenario
from cosim.sweep.table import DEFAULT_MAPS, METRIC_NAMES

CONTROLLER_KEY = "controller"  # the axis that picks the controller kind, not a scenario key
SAMPLERS = ("uniform", "lhs")
MAX_TIMEOUT = 1e6  # s: the longest point timeout (11.6 days; a system wait takes at most 24.8 days)
MAX_POINTS = 20_000  # points in one sweep: each is validated (0.3-1.3 ms) before any flies
_SWEEP_KEYS = {"name", "description", "scenario", "combine", "seed", "timeout", "controller", "maps"}
_AXIS_KEYS = {"key", "values", "start", "stop", "num", "log", "sample", "low", "high", "integer", "group"}


class SweepError(ValueError):
    """A sweep file is unusable; the message names the file, the axis and the value."""


@dataclass(frozen=True)
class Axis:
    """One swept key and the values it takes (already expanded: lists, ranges and samples)."""

    key: str
    values: tuple
    group: str | None = None  # axes of one group are zipped; groups are combined as a grid


@dataclass(frozen=True)
class Point:
    """One co-simulation of a sweep: its settings (axis key -> value), the controller kind,
    the resolved scenario TOML data, and a stable id hashed from the last two."""

    index: int
    id: str
    controller: str
    settings: dict
    data: dict = field(repr=False)


@dataclass(frozen=True)
class Sweep:
    name: str
    description: str
    source: str
    base: dict = field(repr=False)
    axes: tuple
    points: tuple
    timeout: float | None = None
    maps: tuple = DEFAULT_MAPS  # metrics drawn as 2-D maps over the first two numeric axes

    @property
    def axis_keys(self) -> list[str]:
        return [a.key for a in self.axes]


def point_id(data: dict, controller: str) -> str:
    """12 hex digits of the SHA-256 of the resolved settings (canonical JSON): the same
    settings give the same id across runs and versions, any change gives another."""
    blob = json.dumps(
        {"controller": controller, "scenario": data}, sort_keys=True, separators=(",", ":"), allow_nan=True
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def set_path(data: dict, key: str, value: Any) -> None:
    """Set a dotted path in TOML data: tables are created as needed, array elements
    (``disturbance.0``) must exist. Raises KeyError with a reason."""
    parts = key.split(".")
    if any(p == "" for p in parts):
        raise KeyError(f"{key!r} is not a dotted path such as plant.m")
    node: Any = data
    for depth, p in enumerate(parts):
        last = depth == len(parts) - 1
        where = ".".join(parts[:depth]) or "the scenario"
        if isinstance(node, list):
            if not p.isdigit():
                raise KeyError(f"{where} is an array: the next part must be an index, got {p!r}")
            i = int(p)
            if i >= len(node):
                raise KeyError(f"{where} has {len(node)} element(s): no index {i}")
            if last:
                node[i] = value
            else:
                node = node[i]
        elif isinstance(node, dict):
            if last:
                node[p] = value
            else:
                if p not in node:
                    node[p] = {}
                node = node[p]
        else:
            raise KeyError(f"{where} = {node!r} is a value, not a table or an array")


def _merge(base: dict, over: dict) -> dict:
    """Deep merge of TOML tables; arrays and values from `over` replace those of `base`."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _base_data(sw: dict, base_over: dict, src: str, here: Path) -> tuple[dict, str]:
    """The base scenario's TOML data: a packaged name or a path (relative to the sweep file),
    with [base] merged on top; or [base] alone when no scenario is named."""
    name = sw.get("scenario")
    if name is None:
        if not base_over:
            raise SweepError(
                f"{src}: sweep.scenario: give a scenario (packaged name or .toml path) or an inline [base]"
            )
        return copy.deepcopy(base_over), f"{src} [base]"
    if not isinstance(name, str):
        raise SweepError(f"{src}: sweep.scenario: must be a string, got {name!r}")
    p = Path(name) if Path(name).is_absolute() else here / name
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise SweepError(f"{src}: sweep.scenario: no such scenario file {p}")
        text, source = _text(p), str(p)
    else:
        res = resources.files("cosim.scenario.packaged") / f"{name}.toml"
        if not res.is_file():
            raise SweepError(f"{src}: sweep.scenario: no packaged scenario {name!r} and no file {p}")
        text, source = res.read_text(), f"{name}.toml"
    return _merge(_loads(text, source), base_over), source


def _number(v, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise SweepError(f"{where}: must be a finite number, got {v!r}")
    return v


def _expand_values(ax: dict, where: str) -> tuple[list, bool]:
    """The values of one axis; True if they are to be drawn (sampled axes fill in later)."""
    forms = [f for f in ("values", "start", "sample") if f in ax]
    if len(forms) != 1:
        raise SweepError(
            f"{where}: give exactly one of values = [...], start/stop/num, or sample = "
            f"{' | '.join(SAMPLERS)} with low/high/num"
        )
    integer = ax.get("integer", False)
    if not isinstance(integer, bool):
        raise SweepError(f"{where}.integer: must be true or false, got {integer!r}")
    log = ax.get("log", False)
    if not isinstance(log, bool):
        raise SweepError(f"{where}.log: must be true or false, got {log!r}")
    if "values" in ax:
        for k in ("stop", "num", "low", "high", "log"):
            if k in ax:
                raise SweepError(f"{where}.{k}: does not go with values = [...]")
        vals = ax["values"]
        if not isinstance(vals, list) or not vals:
            raise SweepError(f"{where}.values: must be a non-empty array, got {vals!r}")
        return list(vals), False
    num = ax.get("num")
    if isinstance(num, bool) or not isinstance(num, int) or not 1 <= num <= 100000:
        raise SweepError(f"{where}.num: must be an integer in [1, 100000], got {num!r}")
    if "start" in ax:
        if "stop" not in ax:
            raise SweepError(f"{where}.stop: is required with start")
        a, b = _number(ax["start"], f"{where}.start"), _number(ax["stop"], f"{where}.stop")
        if log and (a <= 0 or b <= 0):
            raise SweepError(f"{where}: log = true needs start and stop > 0, got {a!r}, {b!r}")
        import numpy as np

        vals = (np.geomspace(a, b, num) if log else np.linspace(a, b, num)).tolist()
        if integer or (isinstance(a, int) and isinstance(b, int) and all(float(v).is_integer() for v in vals)):
            vals = [int(round(v)) for v in vals]
        return vals, False
    kind = ax["sample"]
    if kind not in SAMPLERS:
        raise SweepError(f"{where}.sample: = {kind!r}: allowed {', '.join(SAMPLERS)}")
    for k in ("low", "high"):
        if k not in ax:
            raise SweepError(f"{where}.{k}: is required with sample")
    lo, hi = _number(ax["low"], f"{where}.low"), _number(ax["high"], f"{where}.high")
    if not lo < hi:
        raise SweepError(f"{where}: low = {lo!r} must be below high = {hi!r}")
    if log and lo <= 0:
        raise SweepError(f"{where}: log = true needs low > 0, got {lo!r}")
    return [("sample", kind, lo, hi, log, integer)] * num, True


def _draw(samples: list[tuple[int, list]], seed: int) -> dict[int, list]:
    """Fill the sampled axes of one group jointly: a Latin hypercube over all of them (lhs:
    each axis's range cut into num strata, one point per stratum) or independent uniforms."""
    import numpy as np
    from scipy.stats import qmc

    n = len(samples[0][1])
    kinds = {spec[0][1] for _, spec in samples}
    d = len(samples)
    if kinds == {"lhs"}:
        u = qmc.LatinHypercube(d=d, seed=np.random.default_rng(seed)).random(n)
    else:
        u = np.random.default_rng(seed).random((n, d))
    out = {}
    for j, (i, spec) in enumerate(samples):
        _, kind, lo, hi, log, integer = spec[0]
        col = np.exp(np.log(lo) + u[:, j] * (np.log(hi) - np.log(lo))) if log else lo + u[:, j] * (hi - lo)
        out[i] = [int(round(v)) for v in col] if integer else [float(v) for v in col]
    return out


_INDEX = re.compile(r"\[(\d+)\]")


def _names_axis(message: str, key: str) -> bool:
    """Does a scenario error ('disturbance[0].amplitude: ...') concern the axis key?"""
    head = _INDEX.sub(r".\1", message.split(":", 1)[0]).strip()
    return head == key or head.startswith(key + ".") or key.startswith(head + ".")


def parse_sweep(doc: dict, source: str = "<sweep>", here: Path | None = None) -> Sweep:
    """Validate a parsed sweep document, expand its axes and validate every point."""
    here = here or Path(".")
    src = source
    for k in doc:
        if k not in ("sweep", "base", "axis"):
            raise SweepError(f"{src}: {k}: unknown section (allowed: sweep, base, axis)")
    sw = doc.get("sweep", {})
    if not isinstance(sw, dict):
        raise SweepError(f"{src}: sweep: must be a table")
    for k in sw:
        if k not in _SWEEP_KEYS:
            raise SweepError(f"{src}: sweep.{k}: unknown key (allowed: {', '.join(sorted(_SWEEP_KEYS))})")
    base_over = doc.get("base", {})
    if not isinstance(base_over, dict):
        raise SweepError(f"{src}: base: must be a table (a scenario document or overrides)")
    base, base_source = _base_data(sw, base_over, src, here)
    combine = sw.get("combine", "grid")
    if combine not in ("grid", "zip"):
        raise SweepError(f"{src}: sweep.combine: = {combine!r}: allowed grid (every combination), zip (side by side)")
    seed = sw.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise SweepError(f"{src}: sweep.seed: must be a non-negative integer, got {seed!r}")
    timeout = sw.get("timeout")
    if timeout is not None:
        if isinstance(timeout, bool) or not isinstance(timeout, (int, float)):
            raise SweepError(f"{src}: sweep.timeout: must be a number of seconds, got {timeout!r}")
        if timeout <= 0 and math.isfinite(timeout):
            raise SweepError(f"{src}: sweep.timeout: = {float(timeout)!r} must be > 0 s")
        if not 0 < timeout <= MAX_TIMEOUT:  # inf, nan, 1e308
            raise SweepError(f"{src}: sweep.timeout: = {timeout!r} is out of range (0, {MAX_TIMEOUT:g}] s")
        timeout = float(timeout)
    default_kind = sw.get("controller", "parametrized")
    if default_kind not in CONTROLLERS:
        raise SweepError(f"{src}: sweep.controller: = {default_kind!r}: allowed {', '.join(CONTROLLERS)}")
    maps = sw.get("maps", list(DEFAULT_MAPS))
    if not isinstance(maps, list) or any(m not in METRIC_NAMES for m in maps):
        raise SweepError(f"{src}: sweep.maps: = {maps!r}: a list of metrics from {', '.join(METRIC_NAMES)}")
    name = sw.get("name", Path(source).stem)
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise SweepError(f"{src}: sweep.name: = {name!r}: letters, digits, '_', '-', '.' only")

    raw_axes = doc.get("axis", [])
    if not isinstance(raw_axes, list) or not raw_axes:
        raise SweepError(f'{src}: axis: give at least one [[axis]] with key = "plant.m" (for example)')
    axes_vals, sampled, groups, keys = [], [], [], []
    for i, ax in enumerate(raw_axes):
        where = f"{src}: axis[{i}]"
        if not isinstance(ax, dict):
            raise SweepError(f"{where}: must be a table ([[axis]])")
        for k in ax:
            if k not in _AXIS_KEYS:
                raise SweepError(f"{where}.{k}: unknown key (allowed: {', '.join(sorted(_AXIS_KEYS))})")
        key = ax.get("key")
        if not isinstance(key, str) or not key:
            raise SweepError(f'{where}.key: must be a dotted scenario key such as "plant.m", got {key!r}')
        if key in keys:
            raise SweepError(f"{where}.key: {key!r} is swept twice")
        keys.append(key)
        vals, drawn = _expand_values(ax, f"{where} ({key})")
        if key == CONTROLLER_KEY:
            if drawn:
                raise SweepError(f"{where} ({key}): the controller kind takes values = [...], not samples")
            for v in vals:
                if v not in CONTROLLERS:
                    raise SweepError(f"{where} ({key}): value {v!r}: allowed {', '.join(CONTROLLERS)}")
        g = ax.get("group")
        if g is not None and not isinstance(g, str):
            raise SweepError(f"{where}.group: must be a string, got {g!r}")
        if g is None and drawn:
            g = "<samples>"  # sampled axes are drawn jointly (one Latin hypercube)
        if g is None and combine == "zip":
            g = "<zip>"
        axes_vals.append(vals)
        groups.append(g)
        if drawn:
            sampled.append(i)
    # draw the samples, group by group, from the sweep's seed
    for gi, g in enumerate(dict.fromkeys(groups[i] for i in sampled)):
        members = [(i, axes_vals[i]) for i in sampled if groups[i] == g]
        if len({len(v) for _, v in members}) != 1:
            raise SweepError(
                f"{src}: axes {', '.join(keys[i] for i, _ in members)}: sampled together, so they need the same num"
            )
        for i, vals in _draw(members, seed + gi).items():
            axes_vals[i] = vals
    axes = tuple(Axis(k, tuple(v), g) for k, v, g in zip(keys, axes_vals, groups))

    # combine: each group zipped (equal lengths), then the product of groups and lone axes
    blocks: list[list[int]] = []
    seen: dict[str, int] = {}
    for i, g in enumerate(groups):
        if g is None:
            blocks.append([i])
        elif g in seen:
            blocks[seen[g]].append(i)
        else:
            seen[g] = len(blocks)
            blocks.append([i])
    sizes = []
    for b in blocks:
        lengths = {len(axes_vals[i]) for i in b}
        if len(lengths) != 1:
            detail = ", ".join(f"{keys[i]} has {len(axes_vals[i])}" for i in b)
            raise SweepError(f"{src}: zipped axes need the same number of values ({detail})")
        sizes.append(lengths.pop())
    total = math.prod(sizes)  # counted before any point is built: a 1e5 x 1e5 grid is refused at once
    if total > MAX_POINTS:
        shown = " x ".join(f"{n:,}" for n in sizes) + " = " if len(sizes) > 1 else ""
        raise SweepError(
            f"{src}: {shown}{total:,} points: at most {MAX_POINTS:,} in one sweep (every point is "
            "validated before any flies); split it into several sweep files, each with its own --out"
        )
    block_rows = [[{keys[i]: axes_vals[i][j] for i in b} for j in range(n)] for b, n in zip(blocks, sizes)]
    combos = [dict(kv for part in prod for kv in part.items()) for prod in itertools.product(*block_rows)]

    points, ids = [], {}
    for n, settings in enumerate(combos):
        data = copy.deepcopy(base)
        kind = settings.get(CONTROLLER_KEY, default_kind)
        for key, value in settings.items():
            if key == CONTROLLER_KEY:
                continue
            try:
                set_path(data, key, value)
            except KeyError as exc:
                raise SweepError(f"{src}: axis {key} = {value!r}: {exc.args[0]}") from None
        try:
            parse_scenario(data, "<point>")
        except ScenarioError as exc:
            msg = str(exc).removeprefix("<point>: ")
            culprit = next((k for k in settings if k != CONTROLLER_KEY and _names_axis(msg, k)), None)
            if culprit is not None:
                raise SweepError(f"{src}: axis {culprit} = {settings[culprit]!r}: {msg}") from None
            shown = ", ".join(f"{k} = {v!r}" for k, v in settings.items())
            raise SweepError(f"{src}: point {n} ({shown}): {msg} (base scenario {base_source})") from None
        pid = point_id(data, kind)
        if pid in ids:
            shown = ", ".join(f"{k} = {v!r}" for k, v in settings.items())
            raise SweepError(f"{src}: point {n} ({shown}) repeats point {ids[pid]}: an axis lists a value twice")
        ids[pid] = n
        points.append(Point(index=n, id=pid, controller=kind, settings=settings, data=data))
    desc = sw.get("description", "")
    return Sweep(
        name=name,
        description=desc if isinstance(desc, str) else "",
        source=source,
        base=base,
        axes=axes,
        points=tuple(points),
        timeout=timeout,
        maps=tuple(maps),
    )


def _loads(text: str, source: str) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{source}: not valid TOML: {exc}") from None
    except RecursionError:
        raise SweepError(f"{source}: not valid TOML: arrays or tables nested too deeply") from None


def _text(p: Path) -> str:
    """A sweep or scenario file as UTF-8 text (binary and oversized files refused)."""
    try:
        return _read_text(p)
    except ScenarioError as exc:
        raise SweepError(str(exc).replace("scenario file", "sweep or scenario file")) from None


def packaged_sweeps() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("cosim.sweep.packaged").iterdir() if p.name.endswith(".toml"))


def load_sweep(path: str | Path) -> Sweep:
    """A sweep file by path, or a packaged example by name (cosim/sweep/packaged/NAME.toml)."""
    p = Path(path)
    if not p.is_file():
        res = resources.files("cosim.sweep.packaged") / f"{p.stem}.toml"
        if p.suffix in ("", ".toml") and p.parent == Path(".") and not p.exists() and res.is_file():
            text, source, here = res.read_text(), f"{p.stem}.toml", Path(".")
        else:
            what = "is a directory, not a" if p.is_dir() else "no such"
            raise SweepError(f"{p}: {what} sweep file (packaged examples: {', '.join(packaged_sweeps())})")
    else:
        text, source, here = _text(p), str(p), p.parent
    return parse_sweep(_loads(text, source), source, here)


# The sweep file's keys as the reference shows them (docs/gen_reference.py): types, defaults and
# ranges of what parse_sweep above enforces; tests/test_docs.py checks the names against
# _SWEEP_KEYS / _AXIS_KEYS and the ranges against the parser.
def _sweep_schema() -> tuple:
    from cosim.scenario.schema import COMPUTED, REQUIRED, Key

    return (
        Key(
            "sweep.name",
            "string",
            COMPUTED,
            "names the default output folder out/sweeps/<name>: letters, digits, '_', '-', '.'",
            default_doc="the file's name without .toml",
        ),
        Key("sweep.description", "string", "", "free text"),
        Key(
            "sweep.scenario",
            "string",
            COMPUTED,
            "the base scenario: a packaged name (paper) or a .toml path relative to the sweep file",
            default_doc="required unless [base] is a whole scenario",
        ),
        Key(
            "sweep.combine",
            "string",
            "grid",
            "how axes without a group combine: grid (every combination) or zip (side by side, same lengths)",
            choices=("grid", "zip"),
        ),
        Key("sweep.seed", "integer", 0, "seed of the sampled axes (each group draws from seed + its index)", low=0.0),
        Key(
            "sweep.timeout",
            "number",
            COMPUTED,
            "seconds a point may run before it is cut (--timeout overrides)",
            "s",
            0.0,
            MAX_TIMEOUT,
            low_open=True,
            default_doc="600 (the command line's)",
        ),
        Key(
            "sweep.controller",
            "string",
            "parametrized",
            "the controller of points that no `controller` axis sets",
            choices=CONTROLLERS,
        ),
        Key(
            "sweep.maps",
            "array",
            list(DEFAULT_MAPS),
            "metrics of the table drawn as 2-D maps over the first two numeric axes",
            choices=METRIC_NAMES,
        ),
        Key(
            "axis.key",
            "string",
            REQUIRED,
            "the swept scenario key as a dotted path into the scenario's TOML "
            "(plant.m, disturbance.0.amplitude), or `controller` for the controller kind",
        ),
        Key(
            "axis.values",
            "array",
            COMPUTED,
            "the values, as given (one of values, start/stop/num, sample)",
            default_doc="one of values, start, sample",
        ),
        Key(
            "axis.start",
            "number",
            COMPUTED,
            "first value of an evenly spaced range (with stop, num)",
            default_doc="one of values, start, sample",
        ),
        Key("axis.stop", "number", COMPUTED, "last value of the range", default_doc="required with start"),
        Key(
            "axis.num",
            "integer",
            COMPUTED,
            "number of values of a range or of samples",
            "",
            1.0,
            100000.0,
            default_doc="required with start or sample",
        ),
        Key("axis.log", "boolean", False, "geometric spacing (range) or log-uniform draws (sample); needs values > 0"),
        Key(
            "axis.sample",
            "string",
            COMPUTED,
            "draw num values in [low, high]: lhs (one Latin hypercube over all sampled axes of a group) or uniform",
            choices=SAMPLERS,
            default_doc="one of values, start, sample",
        ),
        Key("axis.low", "number", COMPUTED, "lower end of the sampled interval", default_doc="required with sample"),
        Key(
            "axis.high",
            "number",
            COMPUTED,
            "upper end of the sampled interval (above low)",
            default_doc="required with sample",
        ),
        Key("axis.integer", "boolean", False, "round the range's or the samples' values to integers"),
        Key(
            "axis.group",
            "string",
            COMPUTED,
            "axes with the same group are zipped; groups combine as a grid",
            default_doc='none (zip with combine = "zip")',
        ),
    )


SWEEP_SCHEMA: tuple = _sweep_schema()

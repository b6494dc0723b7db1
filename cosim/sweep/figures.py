"""Figures of a sweep table: each metric against each numeric axis, a 2-D map over the first
two numeric axes, one panel (or colour) per value of the other axes such as the controller;
points that did not complete are marked with a red x. A mean is drawn only over every point it
stands for (a mean of fewer is marked with its count k/n, as a missing point would otherwise make
a false dip), and a metric no completed point has a value for gets no panel."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from cosim.sweep.table import DEFAULT_MAPS, METRICS, TIMING_NAMES, as_float, read_rows

LINE_METRICS = (
    "max_abs_phi_deg",
    "max_abs_theta_deg",
    "steady_error_x",
    "steady_error_z",
    "rms_error_z",
    "settling_time_x",
)
UNITS = dict(METRICS)


def _axes_of(names: list[str]) -> list[str]:
    """The axis columns of a table: between the fixed head (id, index, controller) and status."""
    return names[3 : names.index("status")]


def _numeric(rows: list[dict], key: str) -> bool:
    return bool(rows) and all(not math.isnan(as_float(r[key])) for r in rows)


def _has_values(rows: list[dict], metric: str) -> bool:
    """Does any completed point have a finite value of this metric?"""
    return any(r["status"] == "completed" and math.isfinite(as_float(r[metric])) for r in rows)


def axis_means(rows: list[dict], axis: str, metric: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For each value of `axis`: the mean of `metric` over the points that completed with a
    finite value, how many those are, and how many points have that axis value. A mean of fewer
    points than its neighbours is not comparable with them (one point missing can make a false
    dip), so the caller draws the line only where the counts are equal."""
    xs = sorted({as_float(r[axis]) for r in rows} - {math.nan})
    means, held, of = [], [], []
    for v in xs:
        at = [r for r in rows if as_float(r[axis]) == v]
        vals = [as_float(r[metric]) for r in at if r["status"] == "completed"]
        vals = [y for y in vals if math.isfinite(y)]
        means.append(float(np.mean(vals)) if vals else math.nan)
        held.append(len(vals))
        of.append(len(at))
    return np.array(xs), np.array(means), np.array(held), np.array(of)


def _series(rows: list[dict], cats: list[str]) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for r in rows:
        out.setdefault(", ".join(f"{k} = {r[k]}" for k in cats) or "all", []).append(r)
    return out


def _label(m: str) -> str:
    return f"{m} [{UNITS[m]}]" if UNITS.get(m, "-") != "-" else m


def plot_sweep(out: str | Path, line_metrics=LINE_METRICS, map_metrics=None) -> list[Path]:
    """Write OUT/figures/metrics_vs_axes.png and, with two or more numeric axes,
    OUT/figures/map_<metric>.png (metrics: the sweep file's sweep.maps); returns the files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    names, rows = read_rows(out / "sweep.csv")
    plan = out / "sweep.json"
    title = out.name
    if plan.is_file():  # the current sweep's points only, should the table hold others too
        meta = json.loads(plan.read_text())
        ids = {p["id"] for p in meta["points"]}
        rows = [r for r in rows if r["id"] in ids]
        map_metrics = map_metrics or meta.get("maps")
        title = meta.get("name", title)
    map_metrics = map_metrics or DEFAULT_MAPS
    axes = _axes_of(names)
    num = [a for a in axes if _numeric(rows, a)]
    cats = ["controller"] + [a for a in axes if a not in num]
    cats = [c for c in cats if len({r[c] for r in rows}) > 1]
    figdir = out / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    written = []
    series = _series(rows, cats)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    # a metric no completed point has a value for (NaN everywhere) gets no panel
    metrics = [m for m in line_metrics if m in names and m not in TIMING_NAMES and _has_values(rows, m)]
    partial_seen = False
    if num and metrics:
        fig, grid = plt.subplots(
            len(metrics), len(num), figsize=(max(6.5, 4.2 * len(num)), 2.3 * len(metrics)), squeeze=False, sharex="col"
        )
        for j, a in enumerate(num):
            for i, m in enumerate(metrics):
                ax = grid[i][j]
                for c, (label, rs) in enumerate(series.items()):
                    ok = [r for r in rs if r["status"] == "completed"]
                    x = np.array([as_float(r[a]) for r in ok])
                    y = np.array([as_float(r[m]) for r in ok])
                    col = colors[c % len(colors)]
                    ax.plot(x, y, "o", ms=3, alpha=0.6, color=col, label=label if i == 0 and j == 0 else None)
                    xs, means, held, of = axis_means(rs, a, m)
                    if len(xs) > 1:
                        full = held == of
                        ax.plot(xs, np.where(full, means, np.nan), "-", lw=1, color=col)
                        part = ~full & (held > 0)
                        if part.any():  # a mean of fewer points than the others: shown as such, not joined
                            partial_seen = True
                            ax.plot(xs[part], means[part], "o", ms=6, mfc="none", color=col)
                            for xv, yv, k, n in zip(xs[part], means[part], held[part], of[part]):
                                ax.annotate(
                                    f"{k}/{n}",
                                    (xv, yv),
                                    textcoords="offset points",
                                    xytext=(4, 4),
                                    fontsize=6,
                                    color=col,
                                )
                    bad = [as_float(r[a]) for r in rs if r["status"] != "completed"]
                    if bad:
                        ax.plot(
                            bad,
                            [0.03] * len(bad),
                            "x",
                            color="red",
                            ms=7,
                            mew=2,
                            transform=ax.get_xaxis_transform(),
                            label="not completed" if (i == 0 and j == 0 and c == 0) else None,
                        )
                ax.grid(True, alpha=0.3)
                if j == 0:
                    ax.set_ylabel(_label(m), fontsize=8)
                if i == len(metrics) - 1:
                    ax.set_xlabel(a)
        grid[0][0].legend(fontsize=7)
        note = "; hollow k/n: a mean of the k of n points with a value" if partial_seen else ""
        fig.suptitle(f"sweep {title}: {len(rows)} points, mean over the other axes as lines{note}", fontsize=10)
        fig.tight_layout()
        p = figdir / "metrics_vs_axes.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        written.append(p)
    if len(num) >= 2:
        a, b = num[0], num[1]
        av = sorted({as_float(r[a]) for r in rows})
        bv = sorted({as_float(r[b]) for r in rows})
        for m in (m for m in map_metrics if m in names and _has_values(rows, m)):
            fig, panels = plt.subplots(
                1, len(series), figsize=(max(6.0, 4.4 * len(series) + 0.8), 4.0), squeeze=False, layout="constrained"
            )
            vals = [as_float(r[m]) for r in rows if r["status"] == "completed"]
            finite = [v for v in vals if not math.isnan(v)]
            lim = (min(finite), max(finite)) if finite else (0.0, 1.0)
            im = None
            partial_seen = False
            for ax, (label, rs) in zip(panels[0], series.items()):
                z = np.full((len(bv), len(av)), np.nan)
                failed = np.zeros_like(z, dtype=bool)
                counts = {}
                for ia, x in enumerate(av):
                    for ib, y in enumerate(bv):
                        cell = [r for r in rs if as_float(r[a]) == x and as_float(r[b]) == y]
                        good = [as_float(r[m]) for r in cell if r["status"] == "completed"]
                        good = [v for v in good if not math.isnan(v)]
                        if cell and len(good) == len(cell):  # a mean over every point of the cell, or none
                            z[ib, ia] = float(np.mean(good))
                        elif cell:
                            counts[ib, ia] = (len(good), len(cell))
                        failed[ib, ia] = any(r["status"] != "completed" for r in cell)
                im = ax.imshow(z, origin="lower", aspect="auto", vmin=lim[0], vmax=lim[1], cmap="viridis")
                for ib in range(len(bv)):
                    for ia in range(len(av)):
                        if failed[ib, ia]:
                            ax.plot(ia, ib, "x", color="red", ms=12, mew=2.5)
                        if (ib, ia) in counts and len(av) * len(bv) <= 400:
                            partial_seen = True
                            k, n = counts[ib, ia]
                            ax.text(ia, ib - 0.3, f"{k}/{n}", ha="center", va="center", fontsize=6, color="k")
                        elif not np.isnan(z[ib, ia]) and len(av) * len(bv) <= 64:
                            bright = (z[ib, ia] - lim[0]) > 0.6 * (lim[1] - lim[0])
                            ax.text(
                                ia,
                                ib,
                                f"{z[ib, ia]:.3g}",
                                ha="center",
                                va="center",
                                fontsize=7,
                                color="k" if bright else "w",
                            )
                ax.set_xticks(range(len(av)), [f"{v:g}" for v in av], fontsize=7)
                ax.set_yticks(range(len(bv)), [f"{v:g}" for v in bv], fontsize=7)
                ax.set_xlabel(a)
                ax.set_ylabel(b)
                ax.set_title("" if label == "all" else label, fontsize=9)
            fig.colorbar(im, ax=panels[0].tolist(), label=_label(m))
            extra = " (mean over the other numeric axes)" if len(num) > 2 else ""
            note = "; k/n: no colour, only k of the cell's n points have a value" if partial_seen else ""
            fig.suptitle(f"{m} over {a} x {b}{extra}\nred x: not completed{note}", fontsize=10)
            p = figdir / f"map_{m}.png"
            fig.savefig(p, dpi=90)
            plt.close(fig)
            written.append(p)
    return written

"""The paper's Figures 2-5 from result CSVs: full MPC red, parametrized blue, references dotted;
with a moving reference also the flown path against it."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402

from controller.offset_free import wrap_angle  # noqa: E402
from cosim.interrupts import held  # noqa: E402
from cosim.results import ResultFileError, Table, read_csv, read_summary  # noqa: E402
from fmu_src.variables import INPUT_NAMES, PARAMETERS  # noqa: E402

COLORS = {"full": "tab:red", "parametrized": "tab:blue"}
LABELS = {"full": "MPC (full)", "parametrized": "Parametrized MPC"}


PNG = {"compress_level": 1}  # zlib's fastest: 13 instead of 18.5 ms a figure to encode, files ~20 % larger
PLOTTED = ("time", "x", "y", "z", "psi", "phi", "theta", "step_time", *INPUT_NAMES)


def _layout(fig, rows: int, title_on_top: bool = False) -> None:
    """Fixed margins instead of tight_layout, which measures every tick label (about 0.35 s a
    figure, more than drawing it)."""
    h = fig.get_figheight()
    fig.subplots_adjust(
        left=0.1,
        right=0.98,
        bottom=0.5 / h,
        top=1 - (0.55 if title_on_top else 0.4) / h,
        hspace=0.12 if rows > 1 else 0.2,
        wspace=0.22,
    )


def _load(out: Path) -> dict[str, Table]:
    """The run CSVs of `out`; ResultFileError names a file that is corrupt, empty or lacks a plotted column."""
    runs = {
        c: read_csv(out / f"{c}.csv", min_rows=1, numeric=PLOTTED)
        for c in ("full", "parametrized")
        if (out / f"{c}.csv").is_file()
    }
    if not runs:
        raise FileNotFoundError(f"{out}: no full.csv or parametrized.csv to plot")
    return runs


def _shown(tab: Table, name: str) -> np.ndarray:
    """The column as drawn: psi on its reference's branch (reference + the wrapped error), so that
    a psi that turned once round (183 deg) is drawn beside its reference (-177 deg), not 360 deg off."""
    if name == "psi" and "psi_ref" in tab:
        return tab["psi_ref"] + wrap_angle(tab["psi"] - tab["psi_ref"])
    return tab[name]


def _pair(runs, names, ylabels, title, path, scales=(1.0, 1.0), limits=None, ref=True):
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 2.6 * len(names)), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, name, ylab, scale in zip(axes, names, ylabels, scales):
        first = next(iter(runs.values()))
        if ref and f"{name}_ref" in first:
            ax.plot(first["time"], first[f"{name}_ref"] * scale, "k:", lw=1.5, label="reference")
        for c, tab in runs.items():
            ax.plot(tab["time"], _shown(tab, name) * scale, color=COLORS[c], lw=1.2, label=LABELS[c])
        if limits is not None:
            for lim in limits:
                ax.axhline(lim, color="k", ls="--", lw=1)
        ax.set_ylabel(ylab)
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[0].set_title(title, y=1.0)  # a fixed position: matplotlib skips measuring the axes for it
    axes[-1].set_xlabel("time [s]")
    _layout(fig, len(names))
    fig.savefig(path, dpi=110, pil_kwargs=PNG)
    plt.close(fig)
    return path


OMEGA_MAX = next(p.start for p in PARAMETERS if p.name == "omega_max")  # the FMU's default, rad/s
MOVING = 0.1  # a reference that changes at more than this fraction of the samples moves (not steps)


def run_limits(out: Path) -> tuple[float | None, tuple[float, float] | None]:
    """(angle_limit_deg, rotor_limits) as the runs in `out` recorded them in summary.json, else None."""
    try:
        controllers = read_summary(out).get("controllers", {})
    except ResultFileError:
        return None, None
    angle = rotor = None
    for s in controllers.values():
        cfg = s.get("config", {}) if isinstance(s, dict) else {}
        angle = angle if angle is not None else cfg.get("angle_limit_deg")
        lim = cfg.get("rotor_limits")
        if rotor is None and isinstance(lim, list) and len(lim) == 2:
            rotor = (float(lim[0]), float(lim[1]))
    return angle, rotor


def moving_reference(tab: Table) -> bool:
    """Whether x_ref or y_ref changes at more than MOVING of the samples: a trajectory, not steps."""
    cols = [f"{c}_ref" for c in ("x", "y", "z")]
    if len(tab) < 2 or not all(c in tab and tab[c].dtype.kind == "f" for c in cols):
        return False
    return any(np.mean(np.diff(tab[c]) != 0) > MOVING for c in cols[:2])


def plot_results(
    out: str | Path,
    angle_limit_deg: float | None = None,
    rotor_limits: tuple[float, float] | None = None,
    jobs: int | None = None,
) -> list[Path]:
    """Write fig2a_xy.png, fig2b_z_psi.png, fig3_angles.png, fig4_solve_time.png, fig5_rotors.png,
    fig6_disturbances.png when the runs had an estimator and fig7_path.png when the reference moves.
    Limits not given are the runs' own (summary.json: the angle box and the rotor's [0, omega_max]
    the plant saturates to, not the controller's bounds on a virtual input), else 5 deg and the
    FMU's default. With jobs = 2 (the default where fork exists and there are 2 cores) a forked
    child draws half of them: Agg draws on one core."""
    out = Path(out)
    runs = _load(out)
    if angle_limit_deg is None or rotor_limits is None:
        angle, rotor = run_limits(out)
        angle_limit_deg = angle_limit_deg if angle_limit_deg is not None else (angle if angle is not None else 5.0)
        rotor_limits = rotor_limits if rotor_limits is not None else (rotor or (0.0, OMEGA_MAX))
    deg = 180 / np.pi
    tasks = [
        (out / "fig2a_xy.png", lambda p: _pair(runs, ["x", "y"], ["x [m]", "y [m]"], "Fig. 2a: positions x and y", p)),
        (
            out / "fig2b_z_psi.png",
            lambda p: _pair(
                runs, ["z", "psi"], ["z [m]", "psi [deg]"], "Fig. 2b: altitude z and yaw psi", p, scales=(1.0, deg)
            ),
        ),
        (
            out / "fig3_angles.png",
            lambda p: _pair(
                runs,
                ["phi", "theta"],
                ["phi [deg]", "theta [deg]"],
                f"Fig. 3: roll and pitch, limits +-{angle_limit_deg:g} deg dashed",
                p,
                scales=(deg, deg),
                limits=(-angle_limit_deg, angle_limit_deg),
                ref=False,
            ),
        ),
        (out / "fig4_solve_time.png", lambda p: _solve_time(runs, p)),
        (out / "fig5_rotors.png", lambda p: _rotors(runs, rotor_limits, p)),
    ]
    if any("d_x_dd_hat" in tab for tab in runs.values()):
        tasks.append((out / "fig6_disturbances.png", lambda p: _disturbances(runs, p)))
    if any(moving_reference(tab) for tab in runs.values()):
        tasks.append((out / "fig7_path.png", lambda p: _path(runs, p)))
    with held():  # a Ctrl-C raised inside matplotlib's weakref callbacks is only printed and lost: after them
        _draw(tasks, jobs)
    return [p for p, _ in tasks]


# axes per figure: drawing time goes with the number of axes (their ticks and labels)
AXES = {
    "fig2a_xy.png": 2,
    "fig2b_z_psi.png": 2,
    "fig3_angles.png": 2,
    "fig4_solve_time.png": 1,
    "fig5_rotors.png": 4,
    "fig6_disturbances.png": 6,
    "fig7_path.png": 2,
}


def _split(tasks: list) -> tuple[list, list]:
    """Two lists of tasks with about equal numbers of axes (heaviest first to the lighter side)."""
    sides: tuple[list, list] = ([], [])
    load = [0, 0]
    for task in sorted(tasks, key=lambda t: -AXES.get(t[0].name, 1)):
        i = 0 if load[0] <= load[1] else 1
        sides[i].append(task)
        load[i] += AXES.get(task[0].name, 1)
    return sides


def _draw(tasks: list, jobs: int | None) -> None:
    """Draw each (path, draw) task, about half of them (by axes) in a forked child when jobs > 1.
    A child that fails leaves its figures to the parent, so an error surfaces here as without it."""
    if jobs is None:
        jobs = 2 if hasattr(os, "fork") and (os.cpu_count() or 1) > 1 else 1
    if jobs < 2 or len(tasks) < 2:
        for p, draw in tasks:
            draw(p)
        return
    mine, theirs = _split(tasks)
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:  # the child: draw, report by exit status only
        code = 1
        try:
            for p, draw in theirs:
                draw(p)
            code = 0
        finally:
            os._exit(code)
    try:
        for p, draw in mine:
            draw(p)
    finally:
        _, status = os.waitpid(pid, 0)
    if not (os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0):
        for p, draw in theirs:  # redraw here: the error, if any, is raised
            draw(p)


def _solve_time(runs, path: Path) -> Path:
    """Fig. 4: the controller time per iteration, log scale."""
    fig, ax = plt.subplots(figsize=(8, 3.6))
    for c, tab in runs.items():
        ax.semilogy(
            tab["time"],
            np.maximum(tab["step_time"], 1e-7) * 1e3,
            color=COLORS[c],
            lw=0.8,
            label=f"{LABELS[c]} (median {np.median(tab['step_time']) * 1e3:.3g} ms)",
        )
    ax.set_xlabel("time [s]")
    ax.set_ylabel("controller time per iteration [ms]")
    ax.set_title("Fig. 4: computation time of each MPC iteration", y=1.0)
    ax.yaxis.set_minor_locator(matplotlib.ticker.NullLocator())  # decades only: fewer tick artists
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    _layout(fig, 1)
    fig.savefig(path, dpi=110, pil_kwargs=PNG)
    plt.close(fig)
    return path


def _rotors(runs, rotor_limits: tuple[float, float], path: Path) -> Path:
    """Fig. 5: the four rotor speed commands with the rotor's own limits."""
    fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
    for i, ax in enumerate(axes.ravel()):
        for c, tab in runs.items():
            ax.plot(tab["time"], tab[f"omega{i + 1}"], color=COLORS[c], lw=1.0, label=LABELS[c])
        for lim in rotor_limits:
            ax.axhline(lim, color="k", ls="--", lw=1)
        ax.set_ylabel(f"omega{i + 1} [rad/s]")
        ax.grid(True, alpha=0.3)
        if i >= 2:
            ax.set_xlabel("time [s]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"Fig. 5: rotor speed commands, rotor limits {rotor_limits[0]:g} and {rotor_limits[1]:g} rad/s dashed")
    _layout(fig, 2, title_on_top=True)
    fig.savefig(path, dpi=110, pil_kwargs=PNG)
    plt.close(fig)
    return path


def _disturbances(runs, path: Path) -> Path:
    """The estimator's six constant-disturbance estimates over time (runs with an estimator)."""
    names = [
        ("d_x_dd_hat", "d_x_dd [m/s^2]"),
        ("d_phi_dd_hat", "d_phi_dd [rad/s^2]"),
        ("d_y_dd_hat", "d_y_dd [m/s^2]"),
        ("d_theta_dd_hat", "d_theta_dd [rad/s^2]"),
        ("d_z_dd_hat", "d_z_dd [m/s^2]"),
        ("d_psi_dd_hat", "d_psi_dd [rad/s^2]"),
    ]
    fig, axes = plt.subplots(3, 2, figsize=(10, 8), sharex=True)
    for ax, (col, ylab) in zip(axes.ravel(), names):
        for c, tab in runs.items():
            if col in tab:
                ax.plot(tab["time"], tab[col], color=COLORS[c], lw=1.0, label=LABELS[c])
        ax.set_ylabel(ylab)
        ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Estimated disturbances: constant accelerations (x, y, z inertial; phi, theta, psi body)")
    _layout(fig, 3, title_on_top=True)
    fig.savefig(path, dpi=110, pil_kwargs=PNG)
    plt.close(fig)
    return path


def _path(runs, path: Path) -> Path:
    """The flown path against the reference: from above (x-y) and from the side (x-z), equal scales."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    first = next(iter(runs.values()))
    for ax, (a, b) in zip(axes, (("x", "y"), ("x", "z"))):
        ax.plot(first[f"{a}_ref"], first[f"{b}_ref"], "k:", lw=1.5, label="reference")
        for c, tab in runs.items():
            ax.plot(tab[a], tab[b], color=COLORS[c], lw=1.0, label=LABELS[c])
        ax.set_xlabel(f"{a} [m]")
        ax.set_ylabel(f"{b} [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Path: from above (x-y) and from the side (x-z), reference dotted")
    _layout(fig, 1, title_on_top=True)
    fig.savefig(path, dpi=110, pil_kwargs=PNG)
    plt.close(fig)
    return path

"""`quadmpc bench` rows of prediction = "ltv": each controller's closed loop with the relinearising
prediction side by side with the hover prediction's on the same scenario (the paper's, and the
figure-eight where it is packaged), the LTV step's CPU time replayed on the closed loop's states,
and one real-time iteration beside one IPOPT solve of the nonlinear MPC at the same states."""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Callable

import numpy as np

from cosim.bench.rows import _stats, closed_loop_row
from cosim.build import build_controller, run_scenario
from cosim.master import MasterAlgorithm, RunResult
from cosim.scenario import Scenario, ScenarioError, load_scenario, parse_scenario

KINDS = ("parametrized", "full")


def with_prediction(sc: Scenario, prediction: str, duration: float | None = None) -> Scenario:
    """`sc` with [controller] prediction set for both controllers (the virtual input, which serves
    the hover prediction only, left to its default), shortened to `duration` if given."""
    raw = json.loads(json.dumps(sc.raw))
    ctl = raw.setdefault("controller", {})
    ctl["prediction"] = prediction
    for tab in (ctl, *(ctl.get(kind) for kind in KINDS)):
        if isinstance(tab, dict):
            if tab is not ctl:
                tab.pop("prediction", None)
            if prediction == "ltv":
                tab.pop("virtual_input", None)
    raw.setdefault("scenario", {})["name"] = f"{sc.name}+{prediction}"
    out = parse_scenario(raw, f"{sc.source} with [controller] prediction = \"{prediction}\"")
    return out if duration is None else dataclasses.replace(out, duration=min(duration, out.duration))


def tracking(res: RunResult) -> dict:
    """RMS and largest position error, largest tilt and |psi| of a run."""
    e = np.linalg.norm(res.x[:, [0, 2, 4]] - res.ref[:, :3], axis=1)
    return {"rms_position_error_m": float(np.sqrt(np.mean(e ** 2))), "max_tilt_deg": float(np.degrees(
        np.max(np.abs(res.x[:, [6, 8]])))), "max_abs_psi_rad": float(np.max(np.abs(res.x[:, 10])))}


def _windows(sc: Scenario, mpc, n: int):
    """The master's reference window and feed-forward of each step (MasterAlgorithm's own code)."""
    N, tau = mpc.N, sc.tau_s
    if not sc.preview:
        return (lambda k: sc.reference_array(np.array([k * tau]))[0]), (lambda k: None)
    t_prev = (np.arange(n)[:, None] + np.arange(1, N + 1)[None, :]) * tau
    ref_prev = sc.reference_array(t_prev.ravel()).reshape(n, N, 4)
    if getattr(mpc, "prediction", "hover") != "ltv":     # the hover prediction takes no feed-forward
        return (lambda k: ref_prev[k]), (lambda k: None)
    ff = MasterAlgorithm(None, mpc, sc)._feedforward(np.arange(n) * tau)
    return (lambda k: ref_prev[k]), (lambda k: ff.window(k, N))


def replay_cpu(fmu_path: Path, sc: Scenario, kind: str, run: RunResult) -> tuple[np.ndarray, float, object]:
    """The controller's step CPU time (thread_time) at each step of `run`, flown again on its
    recorded controller inputs in order (the same plans, so the same QPs); and the largest |u - run's
    u|. The master's reference window and feed-forward are made before the clock starts. The hover
    prediction's controller keeps its own previous command (its C loop takes no u_prev), the LTV
    MPC is given the run's."""
    setup = build_controller(sc, kind, fmu_path)
    ctl, mpc = setup.controller, setup.mpc
    ltv = getattr(mpc, "prediction", "hover") == "ltv"
    n = len(run)
    ref, ff = _windows(sc, mpc, n)
    ys = run.x if run.estimate is None else run.estimate[:, :mpc.n]
    ctl.reset()
    t = np.empty(n)
    du = 0.0
    for k in range(n):
        r = ref(k)
        if ltv:
            up, w = (run.u[k - 1] if k else None), ff(k)
            c0 = time.thread_time()
            u = mpc.step(ys[k], r, u_prev=up, feedforward=w)
        else:
            c0 = time.thread_time()
            u = ctl.step(ys[k], r)
        t[k] = time.thread_time() - c0
        du = max(du, float(np.max(np.abs(u - run.u[k]))))
    return t, du, (setup, ref, ff, ys)


def ipopt_row(kind: str, run: RunResult, replay, cpu: np.ndarray, idx: np.ndarray, case: str) -> dict:
    """One IPOPT solve of the nonlinear MPC (controller.nmpc) at the closed loop's states idx, beside
    the real-time iteration's CPU time at the same steps; the first moves' largest gap."""
    from controller.nmpc import ipopt_plan

    (setup, ref, ff, ys) = replay
    mpc = setup.mpc
    times, gaps = [], []
    for k in idx:
        x0, d, r, w, up = mpc._inputs(ys[k], ref(k), run.u[k - 1] if k else None, ff(k))
        u_t, x_t = mpc.targets(w, d)
        t0 = time.thread_time()
        plan = ipopt_plan(mpc, x0, r, u_t, x_t, up, d, tol=1e-8)
        times.append(time.thread_time() - t0)
        gaps.append(float(np.max(np.abs(plan[0] - run.u[k]))))
    rti = cpu[idx]
    return {"case": case, "controller": kind, "solver": "ipopt", "mode": f"{len(idx)} closed-loop states",
            "n_variables": 4 * mpc.N if kind == "full" else mpc.n_z_u, **_stats(np.array(times)),
            "rti_cpu_median_s": float(np.median(rti)),
            "ipopt_over_rti (median)": float(np.median(times) / np.median(rti)),
            "max_u0_diff": float(np.max(gaps)), "note": "max_u0_diff: one RTI step's u(k) against IPOPT's first move"}


def ltv_rows(fmu_path: Path, paper: Scenario, quick: bool = False, log: Callable[[str], None] = print,
             kinds: tuple[str, ...] = KINDS, quick_s: tuple[float, float] = (14.0, 22.0),
             others: tuple[str, ...] = ("eight",)) -> tuple[list, dict]:
    """The LTV rows and their ratios to the hover rows (see the module's docstring) on the paper
    scenario and the packaged `others`; `quick`: their first quick_s seconds, 3 IPOPT solves (on the
    last scenario)."""
    rows, ratios = [], {}
    scenarios = [paper]
    for name in others:
        try:
            scenarios.append(load_scenario(name))
        except ScenarioError:
            log(f"no packaged scenario {name!r} here: its LTV rows are left out")
    for base in scenarios:
        short = (quick_s[0] if base is paper else quick_s[1]) if quick else None
        for kind in kinds:
            res, cpu_rows = {}, {}
            for pred in ("hover", "ltv"):
                log(f"prediction {pred}: {kind} MPC on {base.name} ...")
                sc = with_prediction(base, pred, short)
                res[pred] = run_scenario(fmu_path, sc, kind)
                row = closed_loop_row(res[pred], f"ours: {kind} MPC, prediction {pred}, {base.name}")
                row.update(tracking(res[pred]), prediction=pred, scenario=base.name, stop_reason=res[pred].stop_reason)
                rows.append(row)
                log(f"prediction {pred}: {kind} MPC's step replayed for its CPU time on {base.name} ...")
                cpu, du, replay = replay_cpu(fmu_path, sc, kind, res[pred])
                cpu_rows[pred] = {"case": f"ours: {kind} MPC, prediction {pred}, {base.name}, step CPU",
                                  "controller": kind, "solver": res[pred].solver, "prediction": pred,
                                  "mode": f"{len(cpu)} replayed steps (thread_time)",
                                  "n_variables": row["n_variables"], **_stats(cpu), "max_u0_diff": du}
                rows.append(cpu_rows[pred])
            hover_row, ltv_row = (next(r for r in rows if r["case"] == f"ours: {kind} MPC, prediction {p}, {base.name}")
                                  for p in ("hover", "ltv"))
            ratios[f"ltv_over_hover_{kind}_{base.name} (step median)"] = ltv_row["median_s"] / hover_row["median_s"]
            ratios[f"ltv_over_hover_{kind}_{base.name} (step CPU median)"] = (
                cpu_rows["ltv"]["median_s"] / cpu_rows["hover"]["median_s"])
            if base is scenarios[-1]:
                idx = np.unique(np.linspace(len(cpu) // 5, len(cpu) - 1, 3 if quick else 8).astype(int))
                log(f"one IPOPT solve of the nonlinear MPC at {len(idx)} states ({kind}, {base.name}) ...")
                rows.append(ipopt_row(kind, res["ltv"], replay, cpu, idx,
                                      f"nonlinear MPC by IPOPT (one solve) beside one RTI step, {kind}, {base.name}"))
                ratios[f"ipopt_over_rti_{kind}_{base.name} (median)"] = rows[-1]["ipopt_over_rti (median)"]
    return rows, ratios

"""`quadmpc bench`: all rows on the paper scenario, side by side with the paper's figures and as
ratios, printed as a table and written as bench.json, bench.csv and bench.md."""
from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path
from typing import Callable

import numpy as np

from controller import MPC
from cosim.bench.machine import machine
from cosim.bench.rows import (
    FULL_START_OFF,
    _fmt,
    build_time_row,
    closed_loop_row,
    controller_fmu_row,
    cvxpy_row,
    estimator_rows,
    osqp_agreement,
    plant_cost,
    replay_row,
    run_wall_row,
    solver_limit_row,
)
from cosim.bench.robust_rows import independent_full_qp_row, model_error_rows, robust_lines
from cosim.bench.sweep_rate import sweep_lines
from cosim.build import build_controller, run_scenario
from cosim.results import versions
from cosim.scenario import Scenario, load_scenario

PAPER = [  # section 5 and the conclusion: Simulink + qpOASES on an Intel i7 2.4 GHz, Matlab 2014a
    {"case": "paper: full MPC (Simulink, qpOASES)", "controller": "full", "mean_s": 1.3, "max_s": 7.5},
    {"case": "paper: parametrized MPC (Simulink, qpOASES)", "controller": "parametrized", "mean_s": 3.7e-3,
     "max_s": 15e-3},
]


def run_bench(fmu_path: Path, quick: bool = False, solvers=("daqp", "native", "qpoases", "osqp"),
              log: Callable[[str], None] = print, scenario: Scenario | None = None, repeats: int | None = None,
              agreement: bool = False, ltv: bool = True) -> dict:
    sc = scenario or load_scenario("paper")
    if quick:  # the first x step only, a few seconds of work
        sc = dataclasses.replace(sc, duration=14.0)
    n_replay = 12 if quick else 60
    rows: list[dict] = []
    ref_runs = {}
    plan = [("parametrized", s) for s in solvers] + [("full", s) for s in solvers if s != "osqp"]
    for kind, solver in plan:
        log(f"closed loop: {kind} MPC with {solver} ...")
        res = run_scenario(fmu_path, sc, kind, solver=solver)
        rows.append(closed_loop_row(res, f"ours: {kind} MPC, {solver}"))
        if solver == "daqp":
            ref_runs[kind] = res
    # steps spread over the run, the transients after each reference step included
    for kind in ("full", "parametrized"):
        ref = ref_runs[kind]
        idx = np.unique(np.linspace(0, len(ref) - 1, n_replay).astype(int))
        extra = [("qpoases_cold", "qpOASES cold start every step (the paper's setting)")]
        if kind == "full" and "osqp" in solvers:
            extra.append(("osqp", "OSQP (rescaled), full QP"))
        for solver, label in extra:
            log(f"replayed QPs: {kind} MPC with {solver} ...")
            m = build_controller(sc, kind, fmu_path, solver).controller  # takes and returns rotor speeds
            rows.append(replay_row(m, ref, idx, f"ours: {kind} MPC, {label}", kind))
    limits = {}
    for kind in ("parametrized", "full"):
        log(f"solver limit: {kind} MPC.step (daqp) against a bare DAQP solve ...")
        setup = build_controller(sc, kind, fmu_path, "daqp")
        m = setup.mpc
        limits[kind] = solver_limit_row(m, ref_runs[kind], repeats=repeats or (1 if quick else 3),
                                        omega_h=getattr(setup.controller, "omega_h", None),
                                        case=f"solver limit: {kind} MPC.step (daqp) vs bare DAQP (unreduced QP)")
        rows.append(limits[kind])
        if kind == "full":   # what the shifted start and the working rows buy: the same row without them
            log("solver limit: full MPC.step with DAQP's own warm start on all rows ...")
            opts = {**m.config.solver_options, **FULL_START_OFF}
            plain = MPC(m.lin, dataclasses.replace(m.config, solver_options=opts))
            rows.append(solver_limit_row(plain, ref_runs[kind], repeats=repeats or (1 if quick else 3),
                                         omega_h=getattr(setup.controller, "omega_h", None),
                                         case="solver limit: full MPC.step, DAQP's own warm start, all rows"))
            log("solver limit: full MPC.step against an independent formulation of the full QP (bare DAQP) ...")
            rows.append(independent_full_qp_row(m, ref_runs[kind], getattr(setup.controller, "omega_h", None),
                                                repeats=repeats or (1 if quick else 3)))
    log("full MPC on airframes off the model (today and before issue 17), replayed ...")
    rows.extend(model_error_rows(fmu_path, repeats=repeats or (1 if quick else 3),
                                 airframes=("issue_lighter_frame",) if quick else None))
    for kind in ("parametrized", "full"):
        log(f"estimator in the loop: {kind} MPC (daqp) + Kalman filter against a bare DAQP solve ...")
        setup = build_controller(sc, kind, fmu_path, "daqp")
        rows.extend(estimator_rows(fmu_path, sc, kind, setup.mpc, ref_runs[kind], repeats=repeats or (1 if quick else 3),
                                   plain_omega_h=getattr(setup.controller, "omega_h", None)))
    if "native" in solvers:   # the project's own C solver: the same rows, side by side with the bare DAQP solve
        for kind in ("parametrized", "full"):
            log(f"solver limit: {kind} MPC.step with native against a bare DAQP solve ...")
            setup = build_controller(sc, kind, fmu_path, "native")
            omega_h = getattr(setup.controller, "omega_h", None)
            limits[f"{kind}_native"] = solver_limit_row(
                setup.mpc, ref_runs[kind], repeats=repeats or (1 if quick else 3), omega_h=omega_h,
                case=f"solver limit: {kind} MPC.step (native) vs bare DAQP (unreduced QP)")
            rows.append(limits[f"{kind}_native"])
            log(f"estimator in the loop: {kind} MPC (native) + Kalman filter against a bare DAQP solve ...")
            rows.extend(estimator_rows(fmu_path, sc, kind, setup.mpc, ref_runs[kind],
                                       repeats=repeats or (1 if quick else 3), plain_omega_h=omega_h, solver="native"))
    rows.append(build_time_row(m.lin))
    log("quadmpc run paper: wall time of the command (--jobs 2 and 1) ...")
    rows.append(run_wall_row(fmu_path, repeats=1 if quick else 3))
    log("controller FMU in the C host ...")
    rows.append(controller_fmu_row(fmu_path, sc, ref_runs["parametrized"], repeats=2 if quick else 5))
    log("replayed QPs: CVXPY full QP ...")
    m_full = build_controller(sc, "full", fmu_path).controller
    idx = np.unique(np.linspace(0, len(ref_runs["full"]) - 1, max(6, n_replay // 3)).astype(int))
    rows.append(cvxpy_row(m_full, ref_runs["full"], idx))

    def mean_of(case):
        return next((r["mean_s"] for r in rows if r["case"] == case and "mean_s" in r), None)

    par, full = mean_of("ours: parametrized MPC, daqp"), mean_of("ours: full MPC, daqp")
    cvx = next((r.get("mean_s") for r in rows if r["solver"] == "cvxpy/osqp"), None)
    cold_full = mean_of("ours: full MPC, qpOASES cold start every step (the paper's setting)")
    cold_par = mean_of("ours: parametrized MPC, qpOASES cold start every step (the paper's setting)")
    cfmu = next((r.get("median_s") for r in rows if r["solver"] == "ctrl_src dual active set"), None)
    py_par = next((r["median_s"] for r in rows if r["case"] == "ours: parametrized MPC, daqp"), None)
    ratios = {
        "python_mpc_step_over_controller_fmu_c_host (parametrized, median)": (py_par / cfmu) if cfmu else None,
        "full_over_parametrized (daqp, mean)": full / par,
        "paper_full_over_ours_full (daqp)": PAPER[0]["mean_s"] / full,
        "paper_parametrized_over_ours_parametrized (daqp)": PAPER[1]["mean_s"] / par,
        "paper_full_over_parametrized": PAPER[0]["mean_s"] / PAPER[1]["mean_s"],
        "qpoases_cold_full_over_parametrized": (cold_full / cold_par) if cold_full and cold_par else None,
        "cvxpy_full_over_ours_full (daqp)": (cvx / full) if cvx else None,
        "parametrized_step_over_bare_daqp (median)": limits["parametrized"]["ratio_to_bare"],
        "full_step_over_bare_daqp (median)": limits["full"]["ratio_to_bare"],
    }
    ind = next((r for r in rows if r["case"].startswith("independent full QP")), None)
    if ind:
        ratios["full_step_over_independent_full_qp_bare_daqp (median CPU)"] = ind["ratio_to_bare"]
    for kind in ("parametrized", "full"):
        if f"{kind}_native" in limits:
            ratios[f"{kind}_native_step_over_bare_daqp (median)"] = limits[f"{kind}_native"]["ratio_to_bare"]
    for r in rows:
        if "ratio_to_bare" in r and "estimator" in r["case"]:
            tag = "" if r["solver"] == "daqp" else f"_{r['solver']}"
            ratios[f"{r['controller']}{tag}_estimator_step_over_bare_daqp (median)"] = r["ratio_to_bare"]
    if ltv:   # prediction = "ltv" beside "hover" (cosim.bench.ltv)
        from cosim.bench.ltv import ltv_rows

        more, more_ratios = ltv_rows(fmu_path, sc, quick, log)
        rows.extend(more)
        ratios.update(more_ratios)
    log("plant cost per step ...")
    report = {"scenario": sc.name, "duration_s": sc.duration, "quick": quick, "machine": machine(),
              "versions": versions("daqp"), "paper": PAPER, "rows": rows, "ratios": ratios,
              "plant_cost": plant_cost(fmu_path, steps=600 if quick else 3000)}
    if agreement:
        report["osqp_agreement"] = osqp_agreement(fmu_path, log=log)
    return report


def table(report: dict) -> str:
    head = (f"{'case':<70} {'vars':>5} {'median':>10} {'p99':>10} {'max':>10} {'mean':>10} {'first':>10} {'RTF':>7} "
            f"{'fails':>5} {'max|du0|':>9}")
    lines = [head, "-" * len(head)]
    for p in report["paper"]:
        lines.append(f"{p['case']:<70} {'':>5} {'-':>10} {'-':>10} {_fmt(p['max_s']):>10} {_fmt(p['mean_s']):>10} "
                     f"{'-':>10} {'-':>7}")
    for r in report["rows"]:
        if "build_wall_s" in r:
            lines.append(f"{r['case']:<70} {r['n_variables']:>5} wall {_fmt(r['build_wall_s'])}, CPU {_fmt(r['build_cpu_s'])}")
            continue
        if "run_wall_s" in r:
            lines += run_wall_lines(r)
            continue
        if "median_s" not in r:
            lines.append(f"{r['case']:<70} {r['mode']}")
            continue
        rtf = f"{r['real_time_factor']:.0f}x" if "real_time_factor" in r else "-"
        name = r["case"] + ("" if r["mode"] == "closed loop" else f" [{r['mode']}]")
        du = f"{r['max_u0_diff']:.2g}" if "max_u0_diff" in r else "-"
        lines.append(f"{name[:70]:<70} {r['n_variables']:>5} {_fmt(r['median_s']):>10} {_fmt(r['p99_s']):>10} "
                     f"{_fmt(r['max_s']):>10} {_fmt(r['mean_s']):>10} {_fmt(r['first_s']):>10} {rtf:>7} "
                     f"{r.get('fallbacks', 0):>5} {du:>9}")
        if "rms_position_error_m" in r:
            lines.append(f"{'':<4}{r['stop_reason']}; RMS position error {r['rms_position_error_m']:.3f} m, tilt "
                         f"{r['max_tilt_deg']:.2f} deg, |psi| {r['max_abs_psi_rad']:.3f} rad")
        if "ipopt_over_rti (median)" in r:
            lines.append(f"{'':<4}one RTI step (CPU, same states) median {_fmt(r['rti_cpu_median_s'])}: IPOPT / RTI "
                         f"{r['ipopt_over_rti (median)']:.0f}x; max|du0| = one RTI's u(k) against IPOPT's first move")
        if "ratio_to_bare" in r:
            lo, hi = r["ratio_spread"]
            lines.append(f"{'':<4}ratio to bare DAQP {r['ratio_to_bare']:.2f} (repeats {lo:.2f}..{hi:.2f}); bare "
                         f"median {_fmt(r['bare_median_s'])}, p99 {_fmt(r['bare_p99_s'])}, max {_fmt(r['bare_max_s'])}; "
                         f"step CPU median {_fmt(r['cpu_median_s'])}, p99 {_fmt(r['cpu_p99_s'])}, max "
                         f"{_fmt(r['cpu_max_s'])}; rows {r['rows']} of {r['rows_unreduced']}")
            lines.append(f"{'':<4}p99 / median: wall {r['p99_s'] / r['median_s']:.2f}, CPU (thread_time) "
                         f"{r['cpu_p99_s'] / r['cpu_median_s']:.2f}; each step's least CPU over the repeats "
                         f"(host noise removed): median {_fmt(r['cpu_least_median_s'])}, p99 "
                         f"{_fmt(r['cpu_least_p99_s'])} ({r['cpu_least_p99_s'] / r['cpu_least_median_s']:.2f}x), "
                         f"max {_fmt(r['cpu_least_max_s'])} at step {r['cpu_least_worst_step']}")
            if "worst_cpu_step" in r:
                lines.append(f"{'':<4}worst step CPU {_fmt(r['cpu_max_s'])} at step {r['worst_cpu_step']} "
                             f"({r['worst_cpu_iterations']} {r['solver']} iterations); iterations mean "
                             f"{r['iterations_mean']:.1f}, max {r['iterations_max']}")
        elif r.get("mode") == "closed loop" and r.get("solver") in ("daqp", "native"):
            est = "estimator" in r["case"]
            lim = next((x for x in report["rows"] if "ratio_to_bare" in x and x["controller"] == r["controller"]
                        and ("estimator" in x["case"]) == est and x.get("solver", "daqp") == r["solver"]), None)
            if lim:
                lines[-1] += f"  [{lim['ratio_to_bare']:.2f}x bare]"
    lines.append("fails: QPs the back-end did not solve (the MPC then applies its shifted plan); max|du0|: "
                 "largest difference of u(k) from DAQP's on replayed QPs [rad/s]")
    lines.append("")
    for k, v in report["ratios"].items():
        lines.append(f"ratio {k}: {_fmt(v, '')}")
    pl = [r for r in report["rows"] if r.get("case") == "ours: parametrized MPC, daqp"]
    if pl:
        r = pl[0]
        lines.append(f"plant (fmpy ctypes doStep) median {_fmt(r['plant_median_s'])} per step; controller share of the "
                     f"loop {100 * r['controller_share']:.0f} % (parametrized, daqp)")
    pc = report.get("plant_cost", {})
    if pc:
        lines.append("plant per 50 ms step (median): "
                     + ", ".join(f"{k.replace('_per_step_s', '').replace('_', ' ')} {_fmt(v)}" for k, v in pc.items()))
    for kind, a in report.get("osqp_agreement", {}).items():
        lines.append(f"OSQP agreement, {kind} MPC: {a['qps']} QPs, max |u0_OSQP - u0_DAQP| {a['max_u0_diff']:.2g} "
                     f"rad/s, {a['failed']} failed: {'within' if a['agree'] else 'BEYOND'} 1e-3 rad/s "
                     f"({_fmt(a['wall_s'])})")
    lines += robust_lines(report)
    lines += sweep_lines(report)
    m = report["machine"]
    lines.append(f"machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}; BLAS threads in this process "
                 f"{m.get('blas_threads') or '?'} (the CLI sets one unless OPENBLAS_NUM_THREADS/OMP_NUM_THREADS is set)")
    return "\n".join(lines)


def run_wall_lines(r: dict) -> list[str]:
    """The `quadmpc run` wall-time row and its breakdown (median seconds of --timing's phases)."""
    def parts(b: dict) -> str:
        return ", ".join(f"{k} {v:.2f}" for k, v in b.items() if k != "total")

    lo, hi = r["run_wall_spread"]
    lo1, hi1 = r["run_wall_jobs1_spread"]
    return [f"{r['case'][:70]:<70} {'':>5} median {_fmt(r['run_wall_s'])} ({lo:.2f}..{hi:.2f} s over {r['repeats']}) "
            f"with --jobs 2; {_fmt(r['run_wall_jobs1_s'])} ({lo1:.2f}..{hi1:.2f}) with --jobs 1: ratio "
            f"{r['jobs2_over_jobs1']:.2f}; CPU of all its processes {r['run_cpu_s']:.2f} s / {r['run_cpu_jobs1_s']:.2f} s",
            f"{'':<4}--jobs 2 breakdown [s]: {parts(r['breakdown_jobs2'])}",
            f"{'':<4}--jobs 1 breakdown [s]: {parts(r['breakdown_jobs1'])}"]


def markdown_table(report: dict) -> str:
    """The table of docs/benchmarks.md (against the paper), as bench.md, which that page includes."""
    def f(v):
        if v is None:
            return "–"
        return f"{v * 1e6:.1f} µs" if v < 1e-3 else (f"{v * 1e3:.2f} ms" if v < 1 else f"{v:.2f} s")

    bold = ("ours: parametrized MPC, daqp", "ours: full MPC, daqp")
    lines = ["| case | QP variables | median | p99 | max | mean | real-time factor | failed QPs |",
             "|---|---|---|---|---|---|---|---|"]
    for p in report["paper"]:
        nv = "200" if p["controller"] == "full" else "8"
        lines.append(f"| {p['case']} | {nv} | – | – | {f(p['max_s'])} | **{f(p['mean_s'])}** | – | – |")
    for r in report["rows"]:
        if "build_wall_s" in r:
            lines.append(f"| {r['case']} | {r['n_variables']} | – | – | – | {f(r['build_wall_s'])} (wall) | – | – |")
            continue
        if "run_wall_s" in r:
            lines.append(f"| {r['case']} | – | {f(r['run_wall_s'])} (wall, --jobs 2; --jobs 1: "
                         f"{f(r['run_wall_jobs1_s'])}) | – | – | – | – | – |")
            continue
        if "median_s" not in r:
            lines.append(f"| {r['case']} | – | – | – | – | – | – | {r['mode']} |")
            continue
        mode = "" if r["mode"] == "closed loop" else f" ({r['mode']})"
        rtf = f"{r['real_time_factor']:.0f}×" if "real_time_factor" in r else "–"
        du = f", u0 within {r['max_u0_diff']:.2g} rad/s of DAQP" if r.get("max_u0_diff") is not None else ""
        mean = f"**{f(r['mean_s'])}**" if r["case"] in bold else f(r["mean_s"])
        lines.append(f"| {r['case'].replace('ours: ', '')}{mode} | {r['n_variables']} | {f(r['median_s'])} | "
                     f"{f(r['p99_s'])} | {f(r['max_s'])} | {mean} | {rtf} | {r.get('fallbacks', 0)}{du} |")
    ra, pc, m = report["ratios"], report.get("plant_cost", {}), report["machine"]

    def x(k):
        return f"{ra[k]:.0f}×" if ra.get(k) else "–"

    lines += ["", f"Ratios: full / parametrized (DAQP, mean) **{ra['full_over_parametrized (daqp, mean)']:.1f}×**; "
              f"paper / ours: full **{x('paper_full_over_ours_full (daqp)')}**, parametrized "
              f"**{x('paper_parametrized_over_ours_parametrized (daqp)')}**; full / parametrized with qpOASES "
              f"cold-started **{x('qpoases_cold_full_over_parametrized')}** (paper: {x('paper_full_over_parametrized')}); "
              f"CVXPY / ours (full QP) **{x('cvxpy_full_over_ours_full (daqp)')}**; Python `MPC.step` / the controller "
              f"FMU in the C host (parametrized, median) "
              f"**{x('python_mpc_step_over_controller_fmu_c_host (parametrized, median)')}**."]
    if pc:
        lines.append(f"Plant per 50 ms step (median): {f(pc.get('c_host_per_step_s'))} in the C host, "
                     f"{f(pc.get('lean_plant_per_step_s'))} through the lean ctypes slave, "
                     f"{f(pc.get('fmpy_fmu2slave_per_step_s'))} through fmpy's FMU2Slave calls.")
    lines.append(f"Machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}; "
                 f"{'quick run' if report['quick'] else 'full run'} of the {report['scenario']} scenario.")
    return "\n".join(lines) + "\n"


def write_report(report: dict, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench.md").write_text(markdown_table(report))
    with open(out / "bench.json", "w") as f:
        json.dump(report, f, indent=2)
    keys = ["case", "controller", "solver", "mode", "n_variables", "median_s", "p99_s", "max_s", "mean_s", "first_s",
            "n", "iterations_mean", "iterations_max", "wall_s", "real_time_factor", "plant_median_s",
            "controller_share", "fallbacks", "max_u0_diff", "ratio_to_bare", "bare_median_s", "cpu_median_s",
            "cpu_p99_s", "cpu_max_s", "cpu_least_median_s", "cpu_least_p99_s", "cpu_least_max_s", "build_wall_s",
            "build_cpu_s", "run_wall_s", "run_wall_jobs1_s", "run_cpu_s", "run_cpu_jobs1_s"]
    with open(out / "bench.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([k + (" [s]" if k.endswith("_s") else "") for k in keys])
        for p in report["paper"]:
            w.writerow([p["case"], p["controller"], "qpOASES (Simulink)", "paper", "", "", "", p["max_s"], p["mean_s"]]
                       + [""] * (len(keys) - 9))
        for r in report["rows"]:
            w.writerow([r.get(k, "") for k in keys])
    return [out / "bench.json", out / "bench.csv", out / "bench.md"]

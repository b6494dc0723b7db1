"""The sweep's throughput: points per minute with 1 and 2 local workers and a Dask LocalCluster."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from cosim.bench.rows import _fmt

SWEEP_POINTS = 240   # points of the bench's sweep (see sweep_throughput)


def sweep_throughput(fmu_path: Path, quick: bool = False, log: Callable[[str], None] = print,
                     points: int | None = None, with_dask: bool = True) -> dict:
    """Points per minute of `quadmpc sweep` on the paper scenario (parametrized MPC, plant mass
    varied) with 1 and 2 local workers and a 2-worker Dask LocalCluster, measured side by side;
    and the per-point overhead beyond the co-simulation loop itself (1 worker)."""
    import tempfile

    from cosim.sweep import run_many
    from cosim.sweep.file import parse_sweep
    from cosim.sweep.table import as_float, read_rows

    # 240 points: a sweep of hundreds of points is what users run, and there the fixed costs
    # (worker start, each worker's first controller build and FMU load, the cluster's first
    # dispatch) weigh per point as little as they do for them; 24 points made the ratio a
    # start-up race. About 10 s with 1 worker, 5 s with 2 (quiet host), x 3 repeats x 3 cases.
    k = points or (8 if quick else SWEEP_POINTS)
    sw = parse_sweep({"sweep": {"name": "throughput", "scenario": "paper", "controller": "parametrized"},
                      "axis": [{"key": "plant.m", "start": 0.47, "stop": 0.50, "num": k}]})
    configs = [("local pool, 1 worker", 1, None), ("local pool, 2 workers", 2, None),
               ("Dask LocalCluster, 2 workers", 2, "local")][: 3 if with_dask else 2]
    best: dict = {}
    every: dict = {c[0]: [] for c in configs}   # points/min of each repeat, in order
    one = None
    for rep in range(1 if quick else 3):   # interleaved, best of the repeats: load on a shared host only slows
        for label, n, dask in (configs if rep % 2 == 0 else configs[::-1]):   # each order once: drift cancels
            log(f"sweep throughput: {k} points, {label} ({rep + 1}) ...")
            with tempfile.TemporaryDirectory() as tmp:
                try:
                    st = run_many(sw.points, fmu_path, tmp, sw.axis_keys, workers=n, dask=dask)
                except RuntimeError as exc:  # e.g. Dask not installed
                    best[label] = {"case": label, "workers": n, "note": str(exc)}
                    continue
                _, table = read_rows(Path(tmp) / "sweep.csv")
            loop = np.array([as_float(r["wall_time"]) for r in table])
            point = np.array([as_float(r["point_time"]) for r in table])
            cpu = np.array([as_float(r["point_cpu"]) for r in table])
            row = {"case": label, "workers": n, "points": k, "completed": st.counts.get("completed", 0),
                   "startup_s": st.startup_s, "run_s": st.run_s, "points_per_minute": 60.0 * k / st.run_s,
                   "points_per_minute_with_startup": 60.0 * k / (st.startup_s + st.run_s),
                   "loop_mean_s": float(loop.mean()), "cpu_per_point_median_s": float(np.median(cpu)),
                   # what it costs beyond the points: the coordinating process (client, and for a
                   # LocalCluster the scheduler), and the workers' time between points
                   "coordinator_cpu_per_point_s": st.run_cpu_s / k,
                   "in_worker_beyond_loop_median_s": float(np.median(point - loop)),   # parse, reset, cache, summary
                   "workers_busy": float(point.sum() / (n * st.run_s)), "repeats": rep + 1}
            every[label].append(row["points_per_minute"])
            if label in best and best[label].get("points_per_minute", 0) >= row["points_per_minute"]:
                best[label]["repeats"] = rep + 1
                continue
            best[label] = row
            if n == 1 and dask is None:
                extra = point - loop   # parse, reset, controller from the cache (built once), summary
                one = {"loop_mean_s": float(loop.mean()),
                       "in_worker_median_s": float(np.median(extra)),
                       "dispatch_and_recording_per_point_s": max(0.0, (st.run_s - point.sum()) / k),
                       "controller_build_s": float(extra.max() - np.median(extra)),
                       "all_in_per_point_s": (st.run_s - loop.sum()) / k}
                # steady state: what each further point costs beyond its co-simulation loop
                one["overhead_per_point_s"] = one["in_worker_median_s"] + one["dispatch_and_recording_per_point_s"]
                one["overhead_fraction"] = one["overhead_per_point_s"] / one["loop_mean_s"]
                one["all_in_fraction"] = one["all_in_per_point_s"] / one["loop_mean_s"]
    rows = [best[c[0]] for c in configs if c[0] in best]
    for r in rows:
        r["points_per_minute_each"] = every[r["case"]]
    # the same ratio within each repeat (runs next to each other): its spread shows the host's load
    paired = [d / p for d, p in zip(every.get("Dask LocalCluster, 2 workers", []), every["local pool, 2 workers"])]
    ppm = {r["case"]: r.get("points_per_minute") for r in rows}
    cpu = {r["case"]: r.get("cpu_per_point_median_s") for r in rows}
    allin = {r["case"]: r.get("points_per_minute_with_startup") for r in rows}
    p1, p2, d2 = (ppm.get(c) for c in ("local pool, 1 worker", "local pool, 2 workers", "Dask LocalCluster, 2 workers"))
    c1, c2, cd = (cpu.get(c) for c in ("local pool, 1 worker", "local pool, 2 workers", "Dask LocalCluster, 2 workers"))
    return {"points": k, "scenario": "paper (60 s), parametrized MPC, plant.m from 0.47 to 0.50 kg", "rows": rows,
            "overhead": one, "ratios": {
                "2 workers / 1 worker": p2 / p1 if p1 and p2 else None,
                "Dask 2 workers / local pool 2 workers": d2 / p2 if d2 and p2 else None,
                "Dask / local pool within each repeat": paired or None,
                "Dask / local pool with the start-up (workers, cluster) counted":
                    allin.get("Dask LocalCluster, 2 workers") / allin["local pool, 2 workers"]
                    if allin.get("Dask LocalCluster, 2 workers") and allin.get("local pool, 2 workers") else None,
                # what the CPU cost per point allows where each worker has a free core
                "2 workers / 1 worker from CPU per point": 2 * c1 / c2 if c1 and c2 else None,
                "Dask / local pool from CPU per point": c2 / cd if c2 and cd else None}}


def sweep_lines(report: dict) -> list[str]:
    """The sweep-throughput section of the text table."""
    sw = report.get("sweep")
    if not sw:
        return []
    lines = ["", f"sweep throughput ({sw['points']} points: {sw['scenario']}; best of "
                 f"{max((r.get('repeats', 1) for r in sw['rows']), default=1)} interleaved runs):"]
    for r in sw["rows"]:
        if "points_per_minute" not in r:
            lines.append(f"  {r['case']:<30} not run: {r['note']}")
            continue
        lines.append(f"  {r['case']:<30} {r['points_per_minute']:8.0f} points/min  CPU {r['cpu_per_point_median_s'] * 1e3:.0f} "
                     f"ms per point  (start-up {r['startup_s']:.2f} s, {r['run_s']:.2f} s for the points, loop "
                     f"{r['loop_mean_s'] * 1e3:.0f} ms each + {r['in_worker_beyond_loop_median_s'] * 1e3:.1f} ms around it in "
                     f"the worker; coordinator CPU {r['coordinator_cpu_per_point_s'] * 1e3:.1f} ms per point, workers busy "
                     f"{100 * min(1.0, r['workers_busy']):.0f} %)")
    for k, v in sw["ratios"].items():
        shown = ", ".join(f"{x:.3g}" for x in v) if isinstance(v, list) else _fmt(v, '')
        lines.append(f"  ratio {k}: {shown}")
    lines.append("  (wall-clock loop time above its CPU time: the workers waited for a core, i.e. the host was busy)")
    o = sw.get("overhead")
    if o:
        lines.append(f"  per-point overhead beyond the loop (1 worker): {o['overhead_per_point_s'] * 1e3:.1f} ms = "
                     f"{100 * o['overhead_fraction']:.1f} % of a {o['loop_mean_s'] * 1e3:.0f} ms paper run (in the "
                     f"worker: median {o['in_worker_median_s'] * 1e3:.1f} ms; dispatch and recording "
                     f"{o['dispatch_and_recording_per_point_s'] * 1e3:.1f} ms); with the one controller build "
                     f"({o['controller_build_s'] * 1e3:.0f} ms) spread over the {sw['points']} points: "
                     f"{100 * o['all_in_fraction']:.1f} %")
    return lines

"""Benchmarks and the robustness campaign: machine.py the host, rows.py each measured row,
sweep_rate.py the sweep's throughput, report.py `quadmpc bench` as a table and files,
robustness.py random flights."""
from cosim.bench.machine import blas_threads, machine
from cosim.bench.report import PAPER, markdown_table, run_bench, run_wall_lines, table, write_report
from cosim.bench.rows import (build_time_row, closed_loop_row, controller_fmu_row, cvxpy_row, estimator_rows,
                              osqp_agreement, plant_cost, replay_row, run_wall_row, solver_limit_row, with_estimator)
from cosim.bench.sweep_rate import sweep_lines, sweep_throughput

__all__ = ["PAPER", "blas_threads", "build_time_row", "closed_loop_row", "controller_fmu_row", "cvxpy_row",
           "estimator_rows", "machine", "markdown_table", "osqp_agreement", "plant_cost", "replay_row", "run_bench",
           "run_wall_lines", "run_wall_row", "solver_limit_row", "sweep_lines", "sweep_throughput", "table",
           "with_estimator", "write_report"]

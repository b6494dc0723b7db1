"""The full MPC's worst step (issue 13): DAQP started from the last active set shifted one
horizon step, and the hard QP solved on its working rows first. Same commands as DAQP's own
warm start on every row, fewer iterations, fewer rows per iteration."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controller import MPC, MPCConfig
from controller.offset_free import to_virtual
from cosim.build import build_controller

OFF = {"shifted_start": 0, "working_steps": 0}   # DAQP's own warm start on the hard QP with all its rows
JUMP = 800                                        # t = 40 s: x, y and z references step at once


@pytest.fixture(scope="module")
def full(fmu_path, paper):
    return build_controller(paper, "full", fmu_path)


@pytest.fixture(scope="module")
def replay(full, paper_runs):
    """The paper run's 1,200 steps replayed by the full MPC with `options` added to its DAQP
    settings: commands, iterations and the MPC (on the virtual input, as the loop runs it)."""
    res = paper_runs["full"]
    U = to_virtual(res.u, full.controller.omega_h)
    u_prev = np.vstack([full.mpc.lin.u_eq, U[:-1]])

    def run(options: dict, steps=range(len(res))):
        cfg = full.mpc.config
        mpc = MPC(full.mpc.lin, dataclasses.replace(cfg, solver_options={**cfg.solver_options, **options}))
        u, its = [], []
        for k in steps:
            u.append(mpc.step(res.x[k], res.ref[k], u_prev=u_prev[k]))
            assert mpc.last.ok
            its.append(mpc.last.iterations)
        return np.array(u), np.array(its), mpc
    return run, U


def test_earlier_maps_each_constraint_onto_itself_one_step_earlier(full):
    qp, m, N = full.mpc.qp, full.mpc.m, full.mpc.N
    nz, e = qp.H.shape[0], qp.earlier
    assert e.shape == (nz + qp.A.shape[0],)
    moves = np.arange(N * m)
    assert np.array_equal(e[moves], np.where(moves >= m, moves - m, -1))      # bounds of the moves
    assert np.array_equal(e[N * m:nz], np.arange(N * m, nz))                  # slack bounds: no step
    rows = np.flatnonzero(e[nz:] >= 0)
    assert rows.size == qp.A.shape[0] - 2 * 2 - m                             # all but the first step's rows
    prev = e[nz + rows] - nz
    # block Toeplitz: the same constraint a step later sees the moves one step later
    assert np.array_equal(qp.A[rows, m:N * m], qp.A[prev, :N * m - m])
    assert np.array_equal(qp.A[rows, N * m:], qp.A[prev, N * m:])              # the same slack
    assert np.array_equal(qp.c_lo[rows], qp.c_lo[prev]) and np.array_equal(qp.c_hi[rows], qp.c_hi[prev])
    assert MPC(full.mpc.lin, MPCConfig()).qp.earlier is None     # parametrized: p is no move per step


def test_earlier_survives_dropped_rows(full):
    """Rate limits wider than the rotor range are implied by the bounds: reduce_rows drops those
    rows, and the map then points at the kept rows only."""
    cfg = dataclasses.replace(full.mpc.config, delta_min=-1e4, delta_max=1e4)
    mpc = MPC(full.mpc.lin, cfg)
    qp, m, N = mpc.qp, mpc.m, mpc.N
    nz = qp.H.shape[0]
    assert qp.rows_removed == (N - 1) * m
    rows = np.flatnonzero(qp.earlier[nz:] >= 0)
    prev = qp.earlier[nz + rows] - nz
    assert rows.size == qp.A.shape[0] - 2 * 2 - m and np.all(prev < qp.A.shape[0])
    assert np.array_equal(qp.A[rows, m:N * m], qp.A[prev, :N * m - m])


def test_same_commands_fewer_iterations_fewer_rows(replay):
    run, U = replay
    u0, it0, _ = run(OFF)
    u1, it1, mpc = run({})
    assert np.max(np.abs(u1 - u0)) <= 1e-6 and np.max(np.abs(u1 - U)) <= 1e-6
    assert it1.mean() <= 0.4 * it0.mean()                 # measured 4.9 against 18.2
    after = slice(JUMP + 1, JUMP + 90)                    # the angles ride their limits after the jump
    assert it0[after].max() >= 100 and it1[after].max() <= 90
    assert it1[JUMP] <= it0[JUMP]                         # the jump itself starts from an empty set
    s = mpc.solver
    assert s.full_row_solves == 0                         # the working rows held every step
    assert s._bu_w.size <= 0.3 * s._bu_h.size             # and are 136 of the hard QP's 504 constraints


def test_violated_working_rows_fall_back_to_all_rows(replay):
    """With only the first step's constraints in the working set, later rate limits are
    violated at some steps: the QP with all rows is solved there, with the same commands."""
    run, U = replay
    steps = range(150, 420)                               # the x and y steps at 10 and 20 s
    u0, _, _ = run(OFF, steps)
    u1, _, mpc = run({"working_steps": 1}, steps)
    assert mpc.solver.full_row_solves > 0
    assert np.max(np.abs(u1 - u0)) <= 1e-6


def test_shifted_start_on_the_soft_qp(replay):
    """Without hard_first the soft QP (slacks in) starts from the shifted set: same commands."""
    run, _ = replay
    steps = range(780, 900)
    u0, it0, _ = run({**OFF, "hard_first": 0}, steps)
    u1, it1, _ = run({"hard_first": 0}, steps)
    assert np.max(np.abs(u1 - u0)) <= 1e-6 and it1.sum() < it0.sum()


@pytest.mark.parametrize("options, message", [({"shifted_start": 2}, "shifted_start"),
                                              ({"working_steps": -2}, "working_steps")])
def test_bad_start_options_are_refused(full, options, message):
    with pytest.raises(ValueError, match=message):
        MPC(full.mpc.lin, dataclasses.replace(full.mpc.config, solver_options=options))


def test_shifted_start_needs_moves_per_step(full):
    with pytest.raises(ValueError, match="shifted_start"):
        MPC(full.mpc.lin, MPCConfig(solver_options={"shifted_start": 1}))   # parametrized: no step map


class _Refuses:
    """A DAQP model that answers 'overdetermined initial active set' (exit flag -6) once, to the
    first solve started from a given working set."""

    def __init__(self, model):
        self.model, self.refused, self.seeded = model, False, False

    def update(self, **data):
        self.seeded = "sense" in data
        return self.model.update(**data)

    def solve(self):
        x, fval, flag, info = self.model.solve()
        if self.seeded and not self.refused:
            self.refused = True
            return x, fval, -6, info
        return x, fval, flag, info


def test_a_start_daqp_refuses_is_dropped_for_the_empty_set(full, paper_runs):
    res = paper_runs["full"]
    U = to_virtual(res.u, full.controller.omega_h)
    u_prev = np.vstack([full.mpc.lin.u_eq, U[:-1]])
    mpc = MPC(full.mpc.lin, full.mpc.config)
    for k in range(JUMP + 1):
        mpc.step(res.x[k], res.ref[k], u_prev=u_prev[k])
    mpc.solver._work = refusing = _Refuses(mpc.solver._work)
    u = mpc.step(res.x[JUMP + 1], res.ref[JUMP + 1], u_prev=u_prev[JUMP + 1])
    assert refusing.refused and mpc.last.ok
    assert mpc.solver.full_row_solves == 0           # retried on the working rows from the empty set
    assert np.max(np.abs(u - U[JUMP + 1])) <= 1e-6

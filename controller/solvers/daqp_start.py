"""Where DAQP starts each MPC step: the last step's active set shifted one horizon step, unless
that set stood still (then DAQP's own working set, already factorised, is the better start)."""
from __future__ import annotations

import numpy as np


def depths(earlier: np.ndarray) -> np.ndarray:
    """The horizon step of each constraint: how often QPData.earlier can be applied to it
    (0 for the first step and for constraints without a step)."""
    me = np.arange(earlier.size)
    depth = np.zeros(earlier.size, dtype=int)
    e = earlier.copy()
    live = (e >= 0) & (e != me)
    while live.any():
        depth += live
        e = np.where(live, earlier[np.maximum(e, 0)], -1)
        live &= e >= 0
    return depth


class ShiftedStart:
    """For one DAQP model whose rows' upper / lower bounds stand for the constraint sides `up` /
    `lo` of a QP (2 c + 1 for a lower side, -1 for none; c as in QPData.earlier): the working set
    (DAQP's sense: 1 upper, 3 lower active) of the last solution moved one step on."""

    def __init__(self, earlier: np.ndarray, up: np.ndarray, lo: np.ndarray):
        rows = up.size
        where = np.full(2 * earlier.size, -1)
        sense = np.zeros(2 * earlier.size, dtype=np.intc)
        for side, value in ((up, 1), (lo, 3)):
            ok = side >= 0
            where[side[ok]], sense[side[ok]] = np.arange(rows)[ok], value

        def moved(side):
            c = np.where(side >= 0, earlier[np.maximum(side, 0) // 2], -1)
            t = np.where(c >= 0, 2 * c + side % 2, 0)
            return np.where(c >= 0, where[t], -1), np.where(c >= 0, sense[t], 0).astype(np.intc)
        (self._r_up, self._s_up), (self._r_lo, self._s_lo) = moved(up), moved(lo)
        self._seed = np.zeros(rows, dtype=np.intc)
        self._last = np.zeros(rows, dtype=np.int8)     # the active pattern (+1 upper, -1 lower) seen last

    def reset(self) -> None:
        self._last[:] = 0

    def seed(self, lam: np.ndarray) -> np.ndarray | None:
        """The sense array to start from after a solution with multipliers `lam`; None when
        DAQP's own working set is the better start: nothing active, or the same active set as
        the step before (a set standing still in the horizon, e.g. held by a steady state)."""
        pattern = np.sign(lam).astype(np.int8)
        still = np.array_equal(pattern, self._last)
        self._last = pattern
        act = np.flatnonzero(pattern)
        if still or act.size == 0:
            return None
        up = pattern[act] > 0
        rows = np.where(up, self._r_up[act], self._r_lo[act])
        seed = self._seed
        seed[:] = 0
        ok = rows >= 0
        seed[rows[ok]] = np.where(up, self._s_up[act], self._s_lo[act])[ok]
        return seed

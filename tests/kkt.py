"""Optimality certificates for tests: the exact KKT point of a QP on a given active set."""

from __future__ import annotations

import numpy as np


def kkt_certificate(qp, f, LO, HI, rows, sides):
    """The exact solution on an active set (KKT system, refined in long double): its largest
    violation of any row and whether every multiplier has the sign of its side."""
    A = np.vstack([np.eye(qp.H.shape[0]), qp.A])
    Aw, b, k = A[rows], np.where(sides > 0, HI[rows], LO[rows]), len(rows)
    K = np.block([[qp.H, Aw.T], [Aw, np.zeros((k, k))]])
    rhs = np.concatenate([-f, b])
    x = np.linalg.solve(K, rhs)
    KL, rL = K.astype(np.longdouble), rhs.astype(np.longdouble)
    for _ in range(4):
        x = x + np.linalg.solve(K, (rL - KL @ x.astype(np.longdouble)).astype(float))
    z, lam = x[: qp.H.shape[0]], x[qp.H.shape[0] :]
    return z, float(np.max(np.maximum(LO - A @ z, A @ z - HI))), bool(np.all(lam * sides >= 0))

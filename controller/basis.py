"""Exponential parametrization of the command sequence (eqs. 22-24)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np


@dataclass(frozen=True)
class ExponentialBasis:
    """u_j(k+i) = u_eq_j + sum_l exp(lambda_l^j i tau_s) p_l^j (eq. 22), i = 0 .. N-1, with
    lambda_l^j = -2 / (alpha_j ((l - 1) beta + 1)) (eq. 23).

    The basis starts at i = 0, so the first applied move is sum_l p_l and is free (the
    paper's eq. 22 leaves the starting index open). It parametrizes the deviation from the
    hover command, so every mode decays back to hover, not to a stopped rotor.

    n_e: exponentials per rotor (int, or one per rotor); alpha: settling time(s) [s];
    beta > 1 spreads the modes: mode l is ((l-1) beta + 1) times slower than the first.
    The default beta = 2 was chosen by a sweep on the paper scenario: the closed-loop tracking
    cost (Q_y-weighted ISE) rises monotonically with beta (74,742 at 2, 78,594 at 10, 79,924 at
    30; x overshoot 1.07 m to 2.22 m); below 2 the gain is under 0.5 % while the two modes turn
    collinear and the angle peak creeps above 5 deg (README, "Choosing beta")."""

    n_e: int | Sequence[int] = 2
    alpha: float | Sequence[float] = 0.1
    beta: float = 2.0

    def __post_init__(self):
        n_e = np.atleast_1d(np.asarray(self.n_e))
        alpha = np.atleast_1d(np.asarray(self.alpha, dtype=float))
        if not np.all(np.equal(np.mod(n_e, 1), 0)) or np.any(n_e < 1):
            raise ValueError(f"ExponentialBasis.n_e = {self.n_e!r}: each must be an integer >= 1")
        if np.any(~np.isfinite(alpha)) or np.any(alpha <= 0):
            raise ValueError(f"ExponentialBasis.alpha = {self.alpha!r}: settling times must be > 0 s")
        if not (np.isfinite(self.beta) and self.beta > 1):
            raise ValueError(f"ExponentialBasis.beta = {self.beta!r} must be > 1 (eq. 23)")

    def per_input(self, n_u: int) -> tuple[np.ndarray, np.ndarray]:
        n_e = np.broadcast_to(np.atleast_1d(np.asarray(self.n_e, dtype=int)), (n_u,))
        alpha = np.broadcast_to(np.atleast_1d(np.asarray(self.alpha, dtype=float)), (n_u,))
        return n_e, alpha

    def rates(self, n_u: int) -> list[np.ndarray]:
        """lambda_l^j [1/s] for each rotor j (eq. 23)."""
        n_e, alpha = self.per_input(n_u)
        return [-2.0 / (alpha[j] * (np.arange(n_e[j]) * self.beta + 1.0)) for j in range(n_u)]

    def n_p(self, n_u: int) -> int:
        """Size of the parameter vector p (eq. 24)."""
        return int(np.sum(self.per_input(n_u)[0]))

    def matrix(self, N: int, n_u: int, tau_s: float) -> np.ndarray:
        """P (N n_u x n_p) with u~ - u_eq = P p; row block i holds exp(lambda i tau_s) (eq. 22)."""
        i = np.arange(N)[:, None]
        P = np.zeros((N * n_u, self.n_p(n_u)))
        col = 0
        for j, lam in enumerate(self.rates(n_u)):
            P[j::n_u, col:col + lam.size] = np.exp(lam[None, :] * i * tau_s)
            col += lam.size
        return P
